"""Differentiable continuous-time algebraic Riccati (CARE) and Lyapunov solvers.

Problem. Find the stabilizing solution ``P = P^T`` of::

    F(P; A, B, Q, R) = A^T P + P A - P B R^{-1} B^T P + Q = 0          (care_residual)

with ``A - B R^{-1} B^T P`` Hurwitz, for ``(A, B)`` stabilizable, ``R > 0``, ``Q = Q^T >= 0``
and no unobservable mode of ``(Q, A)`` on the imaginary axis.

Forward solve (never differentiated through):

1. the scaled Newton iteration for the matrix sign function of the Hamiltonian
   ``H = [[A, -G], [-Q, -A^T]]``, ``G = B R^{-1} B^T``, with determinant scaling
   (Byers 1987; Kenney & Laub 1995). ``W = sign(H)`` annihilates the stable invariant subspace
   ``span [I; P]``: ``[W12; W22 + I] P = -[W11 + I; W21]``, solved by normal equations (no QR:
   D13 notes QR + triangular solves can deadlock under vmap(grad) on CPU);
2. Newton-Kleinman refinement steps ``A_cl^T dP + dP A_cl = -F(P)``, which restore full
   accuracy (quadratic convergence) even where step 1 lost digits to conditioning. Up to 5
   states in float64 their Lyapunov equations are solved directly, with a Lyapunov
   certificate that ``A_cl`` is Hurwitz (D13 "Direct refinement"); otherwise as below.

Only LU factorizations and matrix products are used: no Schur form and no non-symmetric
eigendecomposition, so it runs natively on GPU and batches with ``vmap``.

With ``method="root_locus"``, single-input problems (``m = 1``, ``n <= 5``, float64) skip step
1: the optimal poles come from the symmetric root locus, Ackermann's formula gives their gain,
and Newton-Kleinman steps with directly solved Lyapunov equations refine it
(:mod:`jglocal._care_siso`, D13 "single-input path"); a member this path cannot certify is
solved by steps 1-2 as well, and the better certified answer kept.

Lyapunov equations ``A^T X + X A + C = 0`` (A Hurwitz) are solved by the sign function of
``[[A^T, C], [0, -A]]`` (Roberts 1980), whose (1,2) block converges to ``2 X``: O(n^3) per
iteration, so the 16-state network is cheap (a Kronecker solve would be O(n^6)).

Gradient: a single ``custom_vjp`` from the implicit function theorem on ``F(P, theta) = 0``
(docs/design.md#D13): with ``A_cl = A - G P`` and the cotangent ``P_bar``, solve the adjoint
Lyapunov equation ``A_cl Y + Y A_cl^T = P_bar`` and pull ``-Y`` back through ``F``'s dependence on
``(A, B, Q, R)``. One Lyapunov solve per backward pass.

Status (inside jit; see :class:`CareStatus`): the solution is returned with a status code, and
``P`` is NaN whenever the status is not OK, so a failed design cannot be used silently.
Called eagerly (concrete arrays), :func:`solve_care` raises instead.
"""

from __future__ import annotations

import enum
from functools import cache, partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import _batchminor as bm
from jglocal import _care_siso as siso
from jglocal import _lu
from jglocal.params import is_concrete

__all__ = [
    "CareStatus",
    "CareSolution",
    "CareError",
    "care_residual",
    "relative_residual",
    "solve_lyapunov",
    "solve_care",
]


class CareStatus(enum.IntEnum):
    """Status codes returned inside jit (``CareSolution.status``)."""

    OK = 0
    #: The Hamiltonian sign iteration did not converge: eigenvalues on or near the imaginary
    #: axis, i.e. (A, B) not stabilizable or (Q, A) with unobservable imaginary-axis modes.
    NOT_CONVERGED = 1
    #: A solution was found but ``A - B R^{-1} B^T P`` is not Hurwitz (or not finite): no
    #: stabilizing solution exists, typically (A, B) not stabilizable.
    NOT_STABILIZING = 2
    #: ``R`` not positive definite, ``Q`` not symmetric positive semidefinite, or a non-finite
    #: input.
    INVALID_INPUT = 3
    #: The refined solution's relative residual exceeds ``residual_tol``.
    INACCURATE = 4

    @classmethod
    def describe(cls, status) -> str:
        """``"OK"`` or the code's name and what it means (:data:`STATUS_HINT`)."""
        code = cls(int(status))
        return "OK" if code == cls.OK else f"{code.name}: {STATUS_HINT[code]}"


class CareError(ValueError):
    """No stabilizing CARE solution (raised by eager calls; inside jit see ``status``)."""


class CareSolution(NamedTuple):
    """Result of :func:`solve_care`.

    P: ``[n, n]`` stabilizing solution (NaN where ``status != 0``);
    status: int32 :class:`CareStatus`; residual: relative residual (:func:`relative_residual`);
    iterations: sign iterations used.
    """

    P: Array
    status: Array
    residual: Array
    iterations: Array


def _solve_r(R: Array, X: Array) -> Array:
    """``R^{-1} X``; a division when ``R`` is 1 x 1 (single-input wheels: no LU call)."""
    return X / R[0, 0] if R.shape == (1, 1) else jnp.linalg.solve(R, X)


def care_residual(P: Array, A: Array, B: Array, Q: Array, R: Array) -> Array:
    """``F(P) = A^T P + P A - P B R^{-1} B^T P + Q`` (the optimality condition)."""
    PB = P @ B
    return A.T @ P + P @ A - PB @ _solve_r(R, PB.T) + Q


def relative_residual(P: Array, A: Array, B: Array, Q: Array, R: Array) -> Array:
    """``||F(P)|| / (2 ||A^T P|| + ||P G P|| + ||Q||)`` in Frobenius norm: the residual judged
    against the scale of its own terms, never by an absolute threshold (D13)."""
    PB = P @ B
    PGP = PB @ _solve_r(R, PB.T)
    scale = 2 * jnp.linalg.norm(A.T @ P) + jnp.linalg.norm(PGP) + jnp.linalg.norm(Q)
    res = jnp.linalg.norm(care_residual(P, A, B, Q, R))
    return res / jnp.maximum(scale, jnp.finfo(P.dtype).tiny)


def _tol(dtype) -> float:
    """Stopping tolerance of the sign iterations: 10 sqrt(eps). The iteration stagnates at
    about cond * eps (~1e-11 at the paper's weights), so a tighter test would never pass; one
    extra step after the test, then Newton-Kleinman refinement, supply the last digits."""
    return float(10 * np.sqrt(jnp.finfo(dtype).eps))


def _lu_inverse_and_logdet(Z: Array) -> tuple[Array, Array]:
    lu, perm, inv_perm = _lu.lu_factor(Z)
    inv = _lu.lu_solve((lu, perm, inv_perm), jnp.eye(Z.shape[0], dtype=Z.dtype))
    logabsdet = jnp.sum(jnp.log(jnp.abs(jnp.diag(lu))))
    return inv, logabsdet


def _sign_iteration(Z0: Array, max_iter: int, tol: float, C0: Array | None = None,
                    extra_step: bool = True):
    """Scaled Newton iteration ``Z <- (mu Z + (mu Z)^{-1}) / 2``, ``mu = |det Z|^{-1/n}``.

    With ``C0`` given, also carries the Lyapunov (1,2) block ``C <- (mu C + E^{-1} C E^{-T} / mu)
    / 2`` of ``sign([[E, C], [0, -E^T]])`` without forming the 2n x 2n matrix.
    Returns ``(Z, C, iterations, converged)``.
    """
    n = Z0.shape[0]
    carry_c = C0 is not None  # static: the CARE's own iteration carries no (1,2) block
    C0 = jnp.zeros((0, 0), Z0.dtype) if C0 is None else C0

    def cond(state):
        _, _, k, delta = state
        return (k < max_iter) & (delta > tol)

    def body(state):
        Z, C, k, _ = state
        Zinv, logdet = _lu_inverse_and_logdet(Z)
        # Determinant scaling accelerates the early iterations; it tends to 1 near convergence.
        mu = jnp.exp(-logdet / n)
        mu = jnp.where(jnp.isfinite(mu) & (mu > 0), mu, 1.0)
        Z_new = 0.5 * (mu * Z + Zinv / mu)
        C_new = 0.5 * (mu * C + (Zinv @ C @ Zinv.T) / mu) if carry_c else C
        delta = jnp.linalg.norm(Z_new - Z, 1) / jnp.maximum(jnp.linalg.norm(Z_new, 1), 1.0)
        delta = jnp.where(jnp.isfinite(delta), delta, 0.0)  # stop: non-finite handled by caller
        return Z_new, C_new, k + 1, delta

    init = (Z0, C0, jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, Z0.dtype))
    Z, C, k, delta = jax.lax.while_loop(cond, body, init)
    # One more step after the stopping test: quadratic convergence squares the error. (The
    # CARE skips it when Newton-Kleinman refinement follows, which supplies the last digits.)
    if extra_step:
        Z, C, k, _ = body((Z, C, k, delta))
    converged = (delta <= tol) & jnp.all(jnp.isfinite(Z)) & jnp.all(jnp.isfinite(C))
    return Z, C, k, converged


def _lyapunov(A: Array, C: Array, max_iter: int, extra_step: bool = True
              ) -> tuple[Array, Array]:
    """``A^T X + X A + C = 0`` for Hurwitz ``A``; returns ``(X, A_is_hurwitz)``.

    ``sign([[A^T, C], [0, -A]]) = [[-I, 2X], [0, I]]``; ``A`` is Hurwitz iff ``sign(A^T) = -I``.
    """
    tol = _tol(A.dtype)
    E, C_inf, _, converged = _sign_iteration(A.T, max_iter, tol, C0=C, extra_step=extra_step)
    n = A.shape[0]
    hurwitz = converged & (jnp.max(jnp.abs(E + jnp.eye(n, dtype=E.dtype))) < 1e-3)
    return 0.5 * C_inf, hurwitz


def solve_lyapunov(A: Array, C: Array, *, max_iter: int = 100) -> Array:
    """Solve ``A^T X + X A + C = 0`` for Hurwitz ``A`` (sign-function method). Jittable.

    Returns NaN if ``A`` is not Hurwitz (the equation then has no meaning for LQR).
    """
    A = jnp.asarray(A)
    C = jnp.asarray(C, dtype=A.dtype)
    if A.ndim != 2 or A.shape[0] != A.shape[1] or C.shape != A.shape:
        raise ValueError(f"solve_lyapunov: A and C must be square and equal in shape, got "
                         f"{A.shape} and {C.shape}")
    return _solve_lyapunov_jit(A, C, int(max_iter))


@partial(jax.jit, static_argnums=2)
def _solve_lyapunov_jit(A, C, max_iter):
    X, ok = _lyapunov(A, C, max_iter)
    return jnp.where(ok, X, jnp.nan)


def _input_tol(dtype) -> float:
    """Relative tolerance of the symmetry/definiteness checks: 1e-10 in float64, ~1e-4 in
    float32 (never below rounding of the dtype)."""
    return max(1e-10, 1e3 * float(jnp.finfo(dtype).eps))


def _positive_definite(M: Array) -> Array:
    """In-jit: the Cholesky factorization of ``M`` succeeds (finite, positive diagonal)."""
    L = jnp.linalg.cholesky(M)
    return jnp.all(jnp.isfinite(L)) & jnp.all(jnp.diag(L) > 0)


def _validity(A: Array, B: Array, Q: Array, R: Array) -> Array:
    """In-jit check: R > 0 (Cholesky succeeds), Q symmetric PSD, everything finite.

    Q is PSD to the tolerance ``tol * max|Q|`` iff ``Q / max|Q| + tol I`` is positive definite,
    which one Cholesky factorization tests: 10x cheaper than the smallest eigenvalue
    (``eigvalsh``) on the batched 4x4 wheel problems, and the same test (D13)."""
    tol = _input_tol(Q.dtype)
    scale = jnp.max(jnp.abs(Q))
    scale = jnp.where(scale > 0, scale, 1.0)  # Q = 0 is PSD; the scaled test below says so
    sym = jnp.max(jnp.abs(Q - Q.T)) <= tol * scale
    eye = jnp.eye(Q.shape[0], dtype=Q.dtype)
    psd = _positive_definite(0.5 * (Q + Q.T) / scale + tol * eye)  # scaled: no underflow
    r_pd = _positive_definite(0.5 * (R + R.T)) & (
        jnp.max(jnp.abs(R - R.T)) <= tol * jnp.max(jnp.abs(R))
    )
    finite = jnp.all(jnp.isfinite(A)) & jnp.all(jnp.isfinite(B)) & jnp.all(jnp.isfinite(Q)) & (
        jnp.all(jnp.isfinite(R))
    )
    return finite & sym & psd & r_pd


#: Near the rounding floor (relative residual below ``_NEAR_FLOOR`` times the refinement's
#: 100 eps target) a Newton-Kleinman step must gain ``_FLOOR_GAIN`` to earn another; above it,
#: a factor 2 (D13).
_NEAR_FLOOR = 1e3
_FLOOR_GAIN = 0.1
_REFINE_PROGRESS = 0.5


def _still_converging(res_new, res, target):
    """Whether the refinement takes another step after one that took ``res`` to ``res_new``.
    Quadratic convergence cuts the residual by orders of magnitude per step until it meets its
    rounding floor; there a step changes it by a random factor of order one, so near the floor
    a step that does not gain 10x has met it (a factor 2 would keep some members stepping at
    random, and a batch runs as many steps as its slowest member: D13)."""
    gain = jnp.where(res_new < _NEAR_FLOOR * target, _FLOOR_GAIN, _REFINE_PROGRESS)
    return res_new < gain * res


def _direct_refinement(A) -> bool:
    """Static: the sign path's Newton-Kleinman steps solve their Lyapunov equations directly
    (float64, at most :data:`_MINOR_MAX_N` states; D13 "Direct refinement")."""
    return A.shape[0] <= _MINOR_MAX_N and A.dtype == jnp.float64


def _refinement_lyapunov(A_cl, C, max_iter):
    """One problem: ``A_cl^T dP + dP A_cl + C = 0`` and the certificate that ``A_cl`` is
    Hurwitz. Directly (:func:`_direct_refinement`): the ``n(n+1)/2`` unknowns by LAPACK's LU,
    with a second right-hand side ``I`` whose solution must be positive definite (Lyapunov's
    theorem); else by the sign function."""
    if not _direct_refinement(A_cl):
        return _lyapunov(A_cl, C, max_iter, extra_step=False)
    n = A_cl.shape[0]
    K = siso.lyapunov_operator_map(n, A_cl.dtype) @ A_cl.reshape(-1)  # one product
    K = K.reshape(n * (n + 1) // 2, -1)
    rhs = -siso.vech(jnp.stack([C, jnp.eye(n, dtype=C.dtype)], axis=2))
    X = siso.unvech(_lu.lu_solve(_lu.lu_factor(K), rhs), n)
    Y = X[:, :, 1:]
    return X[:, :, 0], (bm.cholesky_ok(Y) & bm.all_finite(Y))[0]


def _refinement_lyapunov_bm(A_cl, C, max_iter):
    """:func:`_refinement_lyapunov` on ``[n, n, b]`` arrays: the direct solve by Gauss-Jordan
    elimination with partial pivoting, as a loop over the pivot columns
    (:func:`jglocal._batchminor.solve_rolled`: unrolled, 5 % faster per solve but 0.6 s more
    compile for every program that designs; D13 "Direct refinement")."""
    if not _direct_refinement(A_cl):
        return _lyapunov_bm(A_cl, C, max_iter, extra_step=False)
    return _lyapunov_certified_bm(A_cl, C, rolled=True)


def _lyapunov_certified_bm(A, C, *, rolled: bool = False):
    """``A^T X + X A + C = 0`` solved directly (:func:`jglocal._care_siso.lyapunov_solve`),
    with a second right-hand side ``I`` whose solution ``Y`` must be positive definite: by
    Lyapunov's theorem, the certificate that ``A`` is Hurwitz. ``[n, n, b]`` arrays."""
    X, Y = siso.lyapunov_solve(A, [C, bm.eye(A.shape[0], A)], rolled=rolled)
    return X, bm.cholesky_ok(Y) & bm.all_finite(Y)


def _care_sign(A, B, Q, R, max_iter, refine, residual_tol):
    """The sign-function solve (module docstring, steps 1-2), one problem."""
    n = A.shape[0]
    dtype = A.dtype
    G = B @ _solve_r(R, B.T)
    H = jnp.block([[A, -G], [-Q, -A.T]])
    W, _, iters, converged = _sign_iteration(H, max_iter, _tol(dtype), extra_step=refine == 0)
    eye = jnp.eye(n, dtype=dtype)
    M = jnp.concatenate([W[:n, n:], W[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([W[:n, :n] + eye, W[n:, :n]], axis=0)
    P = jnp.linalg.solve(M.T @ M, M.T @ rhs)
    P = 0.5 * (P + P.T)

    # Newton-Kleinman refinement, A_cl^T dP + dP A_cl + F(P) = 0, until the relative residual
    # reaches ~100 eps, stops improving, or `refine` steps are spent. Quadratic convergence
    # cuts the residual by orders of magnitude per step until it meets its rounding floor;
    # a step that does not halve it (near the floor: gain 10x, _still_converging) has met
    # that floor, so the loop stops there (D13) and keeps the better of the two iterates. The
    # floor is often above 100 eps: on the tuner's wheels it is ~1e-13, reached in one step
    # (the second, gaining less than 10x, ends the loop), where the target alone ran all 4
    # steps. (A looser target, 1e-12, saved that second step but left P short of its floor,
    # and a vmapped design then differed from a looped one by 1e-12 instead of by rounding:
    # D13.)
    target = 100 * jnp.finfo(dtype).eps

    def refine_cond(state):
        _, _, k, res, go = state
        return (k < refine) & go & (res > target)

    def refine_body(state):
        P, _, k, res, _ = state
        # dP is a correction ~1e-8 of P, so it needs few digits: solved directly up to 5
        # states (D13 "Direct refinement"); by the sign function above that, without its
        # extra squaring step (its stopping test already leaves dP ~1e-14 accurate).
        dP, hurwitz = _refinement_lyapunov(A - G @ P, care_residual(P, A, B, Q, R),
                                           max_iter)
        P_new = P + 0.5 * (dP + dP.T)
        res_new = relative_residual(P_new, A, B, Q, R)
        accept = hurwitz & (res_new < res)  # False for a NaN residual
        go = hurwitz & _still_converging(res_new, res, target)
        return (jnp.where(accept, P_new, P), hurwitz, k + 1, jnp.where(accept, res_new, res),
                go)

    P, hurwitz, _, _, _ = jax.lax.while_loop(
        refine_cond, refine_body,
        (P, jnp.asarray(True), jnp.asarray(0, jnp.int32), jnp.asarray(jnp.inf, dtype),
         jnp.asarray(True)),
    )
    # The closed loop of the returned P must be Hurwitz. Each refinement step is a
    # Newton-Kleinman step, and its Lyapunov solve certifies that the closed loop it starts
    # from is Hurwitz (sign(A_cl^T) = -I); by Kleinman's theorem (1968) the step's result is
    # then stabilizing too, so the last step's certificate covers the returned P (its result,
    # or its start where the step was not accepted) without a solve of its own (D13). Only
    # with no refinement is a separate check needed.
    if refine == 0:
        _, hurwitz = _lyapunov(A - G @ P, jnp.zeros_like(P), max_iter)

    return _solution(P, iters, _validity(A, B, Q, R), converged,
                     hurwitz & jnp.all(jnp.isfinite(P)), relative_residual(P, A, B, Q, R),
                     residual_tol)


def _solution(P, iters, valid, converged, stabilizing, residual, residual_tol) -> CareSolution:
    """The status (first failed test wins) and ``P`` (NaN unless OK), both layouts alike."""
    status = jnp.select(
        [~valid, ~converged, ~stabilizing, ~(residual <= residual_tol)],
        [CareStatus.INVALID_INPUT, CareStatus.NOT_CONVERGED, CareStatus.NOT_STABILIZING,
         CareStatus.INACCURATE],
        default=CareStatus.OK,
    ).astype(jnp.int32)
    P = jnp.where(status == CareStatus.OK, P, jnp.nan)
    return CareSolution(P=P, status=status, residual=residual, iterations=iters)


# ---------------------------------------------------------------------------------------------
# Batched solves in batch-minor layout (D13, "batch-minor"). Under `vmap`, the forward solve and
# the backward pass's Lyapunov solve run the same algorithm as above on `[n, n, batch]` arrays
# (jglocal._batchminor): each step a handful of fused vector loops over the batch instead of
# one small XLA kernel per matrix. The while loops mask members that have stopped, exactly as
# `vmap` of a while loop does, so a member takes the same steps either way; only the order of
# summation inside the products differs (rounding). Unbatched calls keep the code above (with
# method="root_locus" they run the batch-minor code below on a batch of one).


def _solve_r_bm(R: Array, X: Array) -> Array:
    return X / R[0, 0][None, None] if R.shape[:2] == (1, 1) else bm.solve(R, X)


def _care_residual_bm(P, A, B, Q, R):
    PB = bm.mm(P, B)
    return bm.mm(bm.tr(A), P) + bm.mm(P, A) - bm.mm(PB, _solve_r_bm(R, bm.tr(PB))) + Q


def _relative_residual_bm(P, A, B, Q, R):
    PB = bm.mm(P, B)
    PGP = bm.mm(PB, _solve_r_bm(R, bm.tr(PB)))
    AtP = bm.mm(bm.tr(A), P)
    scale = 2 * bm.norm_fro(AtP) + bm.norm_fro(PGP) + bm.norm_fro(Q)
    res = bm.norm_fro(AtP + bm.tr(AtP) - PGP + Q)
    return res / jnp.maximum(scale, jnp.finfo(P.dtype).tiny)


def _sign_iteration_bm(Z0, max_iter: int, tol: float, C0=None, extra_step: bool = True):
    """:func:`_sign_iteration` on ``[n, n, b]`` arrays, with per-member stopping."""
    n, b = Z0.shape[0], Z0.shape[-1]
    carry_c = C0 is not None
    C0 = jnp.zeros((0, 0, b), Z0.dtype) if C0 is None else C0

    def step(Z, C):
        Zinv, logdet = bm.inverse_and_logdet(Z)
        mu = jnp.exp(-logdet / n)
        mu = jnp.where(jnp.isfinite(mu) & (mu > 0), mu, 1.0)
        Z_new = 0.5 * (mu * Z + Zinv / mu)
        C_new = 0.5 * (mu * C + bm.mm(bm.mm(Zinv, C), bm.tr(Zinv)) / mu) if carry_c else C
        delta = bm.norm1(Z_new - Z) / jnp.maximum(bm.norm1(Z_new), 1.0)
        return Z_new, C_new, jnp.where(jnp.isfinite(delta), delta, 0.0)

    def active(k, delta):
        return (k < max_iter) & (delta > tol)

    def body(state):
        Z, C, k, delta = state
        go = active(k, delta)
        Z_new, C_new, delta_new = step(Z, C)
        return (jnp.where(go, Z_new, Z), jnp.where(go, C_new, C), k + go.astype(k.dtype),
                jnp.where(go, delta_new, delta))

    init = (Z0, C0, jnp.zeros(b, jnp.int32), jnp.full(b, jnp.inf, Z0.dtype))
    Z, C, k, delta = jax.lax.while_loop(lambda s: jnp.any(active(s[2], s[3])), body, init)
    if extra_step:  # every member, as in the unbatched code
        Z, C, _ = step(Z, C)
        k = k + 1
    converged = (delta <= tol) & bm.all_finite(Z) & bm.all_finite(C)
    return Z, C, k, converged


def _lyapunov_bm(A, C, max_iter: int, extra_step: bool = True):
    """:func:`_lyapunov` on ``[n, n, b]`` arrays."""
    E, C_inf, _, converged = _sign_iteration_bm(bm.tr(A), max_iter, _tol(A.dtype), C0=C,
                                                extra_step=extra_step)
    hurwitz = converged & (bm.max_abs(E + bm.eye(A.shape[0], A)) < 1e-3)
    return 0.5 * C_inf, hurwitz


def _validity_bm(A, B, Q, R):
    tol = _input_tol(Q.dtype)
    scale = bm.max_abs(Q)
    scale = jnp.where(scale > 0, scale, 1.0)
    sym = bm.max_abs(Q - bm.tr(Q)) <= tol * scale
    psd = bm.cholesky_ok(0.5 * (Q + bm.tr(Q)) / scale + tol * bm.eye(Q.shape[0], Q))
    r_pd = bm.cholesky_ok(0.5 * (R + bm.tr(R))) & (bm.max_abs(R - bm.tr(R)) <= tol * bm.max_abs(R))
    finite = bm.all_finite(A) & bm.all_finite(B) & bm.all_finite(Q) & bm.all_finite(R)
    return finite & sym & psd & r_pd


def _hamiltonian_bm(A, B, Q, R):
    """``G = B R^{-1} B^T`` and the Hamiltonian ``[[A, -G], [-Q, -A^T]]``, batch-minor."""
    G = bm.mm(B, _solve_r_bm(R, bm.tr(B)))
    return G, jnp.concatenate([jnp.concatenate([A, -G], axis=1),
                               jnp.concatenate([-Q, -bm.tr(A)], axis=1)], axis=0)


def _care_sign_bm(A, B, Q, R, max_iter, refine, residual_tol):
    """:func:`_care_sign` on ``[n, n, b]`` arrays (the same steps and tests)."""
    n, b = A.shape[0], A.shape[-1]
    dtype = A.dtype
    G, H = _hamiltonian_bm(A, B, Q, R)
    W, _, iters, converged = _sign_iteration_bm(H, max_iter, _tol(dtype), extra_step=refine == 0)
    eye = bm.eye(n, A)
    M = jnp.concatenate([W[:n, n:], W[n:, n:] + eye], axis=0)
    rhs = -jnp.concatenate([W[:n, :n] + eye, W[n:, :n]], axis=0)
    Mt = bm.tr(M)
    P = bm.solve(bm.mm(Mt, M), bm.mm(Mt, rhs))
    P = 0.5 * (P + bm.tr(P))
    target = 100 * jnp.finfo(dtype).eps

    def refining(k, res, go):
        return (k < refine) & go & (res > target)

    def refine_body(state):
        P, hurwitz, k, res, go = state
        on = refining(k, res, go)
        dP, hurwitz_new = _refinement_lyapunov_bm(A - bm.mm(G, P),
                                                  _care_residual_bm(P, A, B, Q, R), max_iter)
        P_new = P + 0.5 * (dP + bm.tr(dP))
        res_new = _relative_residual_bm(P_new, A, B, Q, R)
        accept = hurwitz_new & (res_new < res)
        go_new = hurwitz_new & _still_converging(res_new, res, target)
        return (jnp.where(on & accept, P_new, P), jnp.where(on, hurwitz_new, hurwitz),
                k + on.astype(k.dtype), jnp.where(on & accept, res_new, res),
                jnp.where(on, go_new, go))

    P, hurwitz, _, _, _ = jax.lax.while_loop(
        lambda s: jnp.any(refining(s[2], s[3], s[4])), refine_body,
        (P, jnp.ones(b, bool), jnp.zeros(b, jnp.int32), jnp.full(b, jnp.inf, dtype),
         jnp.ones(b, bool)),
    )
    if refine == 0:
        _, hurwitz = _lyapunov_bm(A - bm.mm(G, P), jnp.zeros_like(P), max_iter)

    return _solution(P, iters, _validity_bm(A, B, Q, R), converged,
                     hurwitz & bm.all_finite(P), _relative_residual_bm(P, A, B, Q, R),
                     residual_tol)


# ---------------------------------------------------------------------------------------------
# Single-input CAREs by the symmetric root locus (D13, "single-input path"; jglocal._care_siso):
# the optimal poles from the return-difference equation, Ackermann's gain, then Newton-Kleinman
# steps whose Lyapunov equations are solved directly. No sign iteration of the 2n x 2n
# Hamiltonian, the cost of the solve above. A member that this path cannot certify (roots not
# found, closed loop not certified Hurwitz, residual above _SISO_ACCEPT) is solved by the sign
# function as well, and the better certified answer kept: the choice depends on the member
# alone, never on the rest of its batch.

#: A single-input answer with a relative residual at most this is kept without a sign-function
#: solve. Below it the residual measures rounding, not the solution: on the wide benchmark batch
#: the two paths' P agree to 2e-16 where their residuals differ 30x (5e-10 and 2e-11: D13).
_SISO_ACCEPT = 1e-8


def _siso_eligible(A, B, refine: int) -> bool:
    """Static: one input, float64, at most :data:`_MINOR_MAX_N` states, refinement allowed
    (``refine=0`` asks for the sign function's answer as it is)."""
    return B.shape[1] == 1 and A.shape[0] <= _MINOR_MAX_N and A.dtype == jnp.float64 and (
        refine >= 1)


def _care_siso_bm(A, B, Q, R, max_iter, refine, residual_tol):
    """Single-input CARE on ``[n, n, b]`` arrays; falls back per member (see above)."""
    b = A.shape[-1]
    dtype = A.dtype
    bvec, r = B[:, 0], R[0, 0]
    valid = _validity_bm(A, B, Q, R)
    gain, root_iters, roots_ok = siso.initial_gain(A, bvec, Q, r)

    def newton_kleinman(k, C_of_k):
        """Lyapunov solve for the closed loop of gain ``k`` with right-hand side ``C``, and
        the certificate that the closed loop is Hurwitz (``A_k^T Y + Y A_k + I = 0``, Y > 0)."""
        return _lyapunov_certified_bm(A - bvec[:, None] * k[None, :], C_of_k)

    # The first step from the root-locus gain: P is that gain's cost.
    P, hurwitz = newton_kleinman(gain, Q + r[None, None] * gain[:, None] * gain[None, :])
    res = _relative_residual_bm(P, A, B, Q, R)
    res = jnp.where(hurwitz & bm.all_finite(P), res, jnp.inf)
    target = 100 * jnp.finfo(dtype).eps

    def refining(k, res, go):
        # The first step solved for P itself, so its rounding is relative to P; a step in the
        # correction form (right-hand side F(P)) always follows while refinement is allowed.
        # Stopping after the first step whenever it happened to reach the target let a batch
        # member and the same problem alone stop at different steps (1e-13 apart, D13).
        return (k < refine) & go & ((res > target) | (k == 1))

    def refine_body(state):
        P, hurwitz, k, res, go = state
        on = refining(k, res, go)
        dP, hurwitz_new = newton_kleinman(bm.mm(bm.tr(bvec[:, None]), P)[0] / r[None],
                                          _care_residual_bm(P, A, B, Q, R))
        P_new = P + dP
        res_new = _relative_residual_bm(P_new, A, B, Q, R)
        # Near the floor the residual is rounding: it cannot tell the first step's P from the
        # correction's, which is the more accurate (its rounding is relative to dP), and
        # comparing them let a member and the same problem alone keep different iterates
        # (1.6e-12 apart on a random system whose residuals were 1e-15 and 6e-15). So the
        # first correction is kept whenever its residual is near the floor.
        accept = hurwitz_new & ((res_new < res) | (
            (k == 1) & (res_new < _NEAR_FLOOR * target)))
        # The root-locus gain starts Newton-Kleinman in its quadratic phase: a step that
        # gains less than 10x has met the rounding floor, and so has a residual within
        # _NEAR_FLOOR of the target (where the sign function's refinement, whose start may be
        # far off, asks for a gain of 10x: D13).
        go_new = hurwitz_new & (res_new < _FLOOR_GAIN * res) & (res_new > _NEAR_FLOOR * target)
        return (jnp.where(on & accept, P_new, P), jnp.where(on, hurwitz_new, hurwitz),
                k + on.astype(k.dtype), jnp.where(on & accept, res_new, res),
                jnp.where(on, go_new, go))

    P, hurwitz, _, res, _ = jax.lax.while_loop(
        lambda s: jnp.any(refining(s[2], s[3], s[4])), refine_body,
        (P, hurwitz, jnp.ones(b, jnp.int32), res, hurwitz))
    stabilizing = hurwitz & bm.all_finite(P)
    fast = _solution(P, root_iters, valid, roots_ok, stabilizing, res, residual_tol)
    fast_ok = fast.status == CareStatus.OK
    need = valid & ~(fast_ok & (res <= _SISO_ACCEPT))

    def with_sign_function():
        sign = _care_sign_bm(A, B, Q, R, max_iter, refine, residual_tol)
        use = need & (~fast_ok | ((sign.status == CareStatus.OK) & (sign.residual < res)))
        return jax.tree.map(lambda s, f: jnp.where(use, s, f), sign, fast)

    return jax.lax.cond(jnp.any(need), with_sign_function, lambda: fast)


def _care_forward_bm(A, B, Q, R, max_iter, refine, residual_tol, method="sign"):
    """The batch-minor forward solve: the single-input path where asked for, else the sign
    function."""
    if method == "root_locus":  # eligibility checked by solve_care (_check_method)
        return _care_siso_bm(A, B, Q, R, max_iter, refine, residual_tol)
    return _care_sign_bm(A, B, Q, R, max_iter, refine, residual_tol)


def _care_forward(A, B, Q, R, max_iter, refine, residual_tol, method="sign"):
    """The one-problem forward solve. On the single-input path it runs the batch-minor code
    on a batch of one, so a member of a batch and the same problem alone take the same
    arithmetic (D13)."""
    if method == "root_locus":  # eligibility checked by solve_care (_check_method)
        sol = _care_siso_bm(*(x[..., None] for x in (A, B, Q, R)), max_iter, refine,
                            residual_tol)
        return jax.tree.map(lambda x: x[..., 0], sol)
    return _care_sign(A, B, Q, R, max_iter, refine, residual_tol)


#: Batch-minor solves on CPU run in chunks of this many problems (a `lax.map` over chunks):
#: the working set of a chunk stays in cache. At 4,096 tuner wheels in one process, chunks of
#: 128 / 1,024: the single-input path 4.2 / 4.9 us per solve, the sign function 10.1 / 13.9
#: (D13, "CPU chunks of 128"; unchunked, the sign function once took 35-40).
_CPU_CHUNK = 128


def _in_chunks(fn, args):
    """``fn(*args)`` on batch-minor ``args``, on CPU in the fewest chunks of at most
    :data:`_CPU_CHUNK` problems, all of one size (the last padded with copies of the last
    problem: fewer than one per chunk, where chunks of exactly ``_CPU_CHUNK`` padded the
    tuner's 4,100 wheels to 5,120). Each problem's result does not depend on its chunk: the
    loops mask members that have stopped."""
    b = args[0].shape[-1]
    if b <= _CPU_CHUNK or jax.default_backend() != "cpu":
        return fn(*args)
    n_chunks = -(-b // _CPU_CHUNK)
    size = -(-b // n_chunks)
    pad = n_chunks * size - b
    if pad:
        args = [jnp.concatenate([x, jnp.repeat(x[..., -1:], pad, axis=-1)], axis=-1)
                for x in args]
    chunks = [jnp.moveaxis(x.reshape(x.shape[:-1] + (n_chunks, size)), -2, 0) for x in args]
    out = jax.lax.map(lambda c: fn(*c), chunks)
    return jax.tree.map(
        lambda y: jnp.moveaxis(y, 0, -2).reshape(y.shape[1:-1] + (n_chunks * size,))[..., :b],
        out)


#: Largest state dimension solved batch-minor under ``vmap``. Above it, plain ``vmap`` of the
#: one-problem code is faster and compiles in a fraction of the time: the unrolled kernels
#: grow with n. Batches of 1,024 random systems here, us per solve (batch-minor / vmap):
#: n = 4: 43 / 86, n = 5: 30 / 37, n = 6: 75 / 62, n = 8: 170 / 95 (D13).
_MINOR_MAX_N = 5


def _batched(major_fn, minor_fn):
    """``major_fn`` (one problem), batched under ``vmap`` by ``minor_fn`` (batch-minor).

    Returns a ``custom_vmap`` function of the unbatched arguments. Its batching rule moves
    the batch axis last and calls a second ``custom_vmap`` function of batch-minor
    arguments, whose own rule folds any further (outer) ``vmap`` axis into the same batch
    axis: nested vmaps (scenarios x wheels) become one batch. Outputs: a pytree of
    per-member matrices and per-member scalars, every leaf batched.
    """

    def all_batched(out):
        return out, jax.tree.map(lambda _: True, out)

    @jax.custom_batching.custom_vmap
    def minor(*args):
        return _in_chunks(minor_fn, args)

    @minor.def_vmap
    def _minor_rule(axis_size, in_batched, *args):
        # args: [axis, ..., b] (batched) or [..., b]; fold `axis` into the batch axis.
        b = next(x.shape[-1] for x, bt in zip(args, in_batched, strict=True) if bt)
        folded = [
            (jnp.moveaxis(x, 0, -1) if bt
             else jnp.broadcast_to(x[..., None], x.shape + (axis_size,))).reshape(
                 x.shape[1:-1] + (b * axis_size,) if bt else x.shape[:-1] + (b * axis_size,))
            for x, bt in zip(args, in_batched, strict=True)
        ]
        return all_batched(jax.tree.map(
            lambda x: jnp.moveaxis(x.reshape(x.shape[:-1] + (b, axis_size)), -1, 0),
            minor(*folded)))

    @jax.custom_batching.custom_vmap
    def major(*args):
        return major_fn(*args)

    @major.def_vmap
    def _major_rule(axis_size, in_batched, *args):
        full = [x if bt else jnp.broadcast_to(x, (axis_size,) + x.shape)
                for x, bt in zip(args, in_batched, strict=True)]
        if full[0].shape[-1] > _MINOR_MAX_N:
            return all_batched(jax.vmap(major_fn)(*full))
        return all_batched(jax.tree.map(lambda x: bm.to_major(x) if x.ndim > 1 else x,
                                        minor(*(bm.to_minor(x) for x in full))))

    return major


@cache
def _care_batchable(max_iter: int, refine: int, residual_tol: float, method: str = "sign"):
    return _batched(
        lambda A, B, Q, R: _care_forward(A, B, Q, R, max_iter, refine, residual_tol, method),
        lambda A, B, Q, R: _care_forward_bm(A, B, Q, R, max_iter, refine, residual_tol,
                                            method)
    )


@cache
def _lyapunov_batchable(max_iter: int):
    return _batched(lambda A, C: _lyapunov(A, C, max_iter),
                    lambda A, C: _lyapunov_bm(A, C, max_iter))


def _lyapunov_direct_bm(A, C):
    """``A^T X + X A + C = 0`` (symmetric ``C``) by the direct solve of jglocal._care_siso."""
    return siso.lyapunov_solve(A, [C])[0]


@cache
def _lyapunov_direct_batchable():
    return _batched(lambda A, C: _lyapunov_direct_bm(A[..., None], C[..., None])[..., 0],
                    _lyapunov_direct_bm)


@partial(jax.custom_vjp, nondiff_argnums=(4, 5, 6, 7))
def _care(A, B, Q, R, max_iter, refine, residual_tol, method):
    return _care_batchable(max_iter, refine, residual_tol, method)(A, B, Q, R)


def _care_fwd(A, B, Q, R, max_iter, refine, residual_tol, method):
    sol = _care_batchable(max_iter, refine, residual_tol, method)(A, B, Q, R)
    return sol, (sol.P, A, B, Q, R)


def _care_bwd(max_iter, refine, residual_tol, method, saved, ct):
    P, A, B, Q, R = saved
    # The forward pass returns sym(P), so only the symmetric part of the cotangent is seen;
    # symmetrizing keeps dL/dQ symmetric. (residual/status/iterations are diagnostics with no
    # gradient: their cotangents are ignored.)
    P_bar = 0.5 * (ct.P + ct.P.T)
    G = B @ _solve_r(R, B.T)
    A_cl = A - G @ P
    # Adjoint of L(X) = A_cl^T X + X A_cl is L^T(Y) = A_cl Y + Y A_cl^T; solve L^T(Y) = P_bar.
    if method == "root_locus":  # solved directly, batch-minor even for one problem (D13)
        Y = _lyapunov_direct_batchable()(A_cl.T, -P_bar)
    else:
        Y, _ = _lyapunov_batchable(max_iter)(A_cl.T, -P_bar)
    _, pullback = jax.vjp(lambda a, b, q, r: care_residual(P, a, b, q, r), A, B, Q, R)
    return pullback(-Y)


_care.defvjp(_care_fwd, _care_bwd)
# Compiled once per shape/dtype/options for eager callers; inlined inside a caller's jit.
_care_jit = jax.jit(_care, static_argnums=(4, 5, 6, 7))


def _check_shapes(A, B, Q, R) -> None:
    for name, M in (("A", A), ("B", B), ("Q", Q), ("R", R)):
        if M.ndim != 2:
            raise ValueError(f"solve_care: {name} must be a 2-D matrix, got shape {M.shape}")
    n, m = B.shape
    if A.shape != (n, n):
        raise ValueError(f"solve_care: A must be square [n, n] with n = B.shape[0] = {n}, "
                         f"got A {A.shape}, B {B.shape}")
    if Q.shape != (n, n):
        raise ValueError(f"solve_care: Q must have shape {(n, n)}, got {Q.shape}")
    if R.shape != (m, m):
        raise ValueError(f"solve_care: R must have shape {(m, m)}, got {R.shape}")


def _check_values(A, B, Q, R) -> None:
    """The host's value checks, which name the offending matrix. An eager call runs them only
    when the solve's own in-jit check (:func:`_validity`, the same tests and tolerances) has
    flagged its input: valid input then costs no host check at all (D13 "Eager checks")."""
    for name, M in (("A", A), ("B", B), ("Q", Q), ("R", R)):
        if not np.isfinite(M).all():
            raise ValueError(f"solve_care: {name} contains non-finite values")
    Qn, Rn = np.asarray(Q), np.asarray(R)
    tol = _input_tol(Q.dtype)
    q_scale = max(float(np.abs(Qn).max()), 1e-300)
    if float(np.abs(Qn - Qn.T).max()) > tol * q_scale:
        raise ValueError("solve_care: Q must be symmetric")
    if float(np.linalg.eigvalsh(Qn + Qn.T)[0]) < -2 * tol * q_scale:  # eigenvalues of 2 sym(Q)
        raise ValueError("solve_care: Q must be positive semidefinite")
    if Rn.shape == (1, 1):  # one input: R is a number
        if not float(Rn[0, 0]) > 0:
            raise ValueError("solve_care: R must be positive definite")
        return
    if float(np.abs(Rn - Rn.T).max()) > tol * max(float(np.abs(Rn).max()), 1e-300):
        raise ValueError("solve_care: R must be symmetric")
    if not float(np.linalg.eigvalsh(Rn + Rn.T)[0]) > 0:
        raise ValueError("solve_care: R must be positive definite")


METHODS = ("sign", "root_locus")


def _check_method(method, A, B, dtype, refine) -> None:
    """``method`` is known, and ``"root_locus"`` only where the single-input path applies
    (``A`` already cast to ``dtype``)."""
    if method not in METHODS:
        raise ValueError(f"solve_care: method must be one of {METHODS}, got {method!r}")
    if method == "root_locus" and not _siso_eligible(A, B, int(refine)):
        raise ValueError(
            "solve_care: method='root_locus' needs one input (B is n x 1), at most "
            f"{_MINOR_MAX_N} states, float64 and refine >= 1; got B {tuple(B.shape)}, "
            f"{jnp.dtype(dtype).name}, refine={refine}. Use method='sign'.")


def solve_care(
    A,
    B,
    Q,
    R,
    *,
    max_iter: int = 100,
    refine: int = 4,
    residual_tol: float | None = None,
    check: bool = True,
    method: str = "sign",
) -> CareSolution:
    """Stabilizing solution of ``A^T P + P A - P B R^{-1} B^T P + Q = 0``.

    Args:
      A: ``[n, n]``; B: ``[n, m]``; Q: ``[n, n]`` symmetric PSD; R: ``[m, m]`` positive definite.
      max_iter: cap on sign iterations (static). ~10 are typical at the paper's weights.
      refine: most Newton-Kleinman steps (static): after the sign iteration, or on the
        single-input path counting the first solve from the root-locus gain (D13); they stop
        early at the rounding floor. ``refine=0`` returns the sign iteration's answer as is.
      residual_tol: largest accepted :func:`relative_residual` (default ``1e-6`` in float64,
        ``1e-3`` in float32).
      check: validate shapes in Python before the solve and, when the call is eager, raise
        instead of returning a failed status: a ``ValueError`` that names the matrix for an
        invalid value (found by the solve's own in-jit check, then named by the host's),
        :class:`CareError` for a problem without a stabilizing solution.
      method: ``"sign"`` (default): the sign function of the Hamiltonian, then
        Newton-Kleinman. ``"root_locus"``: for one input, at most 5 states and float64 only,
        the single-input path (D13): about 3x faster on large batches of varied problems,
        the sign function kept as its fallback, but about 2.7x the compile time, so it is
        not the default (inside the tuner's designs it is no faster).

    Returns:
      :class:`CareSolution`. Jittable and vmappable; differentiable in ``(A, B, Q, R)`` by
      implicit differentiation (reverse mode). Inside jit, inspect ``status``.

    Stabilizable-but-uncontrollable systems are handled (the sign function only needs the
    Hamiltonian to have no imaginary-axis eigenvalues).
    """
    if is_concrete(A, B, Q, R):
        # Eager call: convert on the host. Four jnp conversions and casts would each be a
        # dispatch of their own, several times the cost of a 4x4 solve (batch-1 latency).
        A, B, Q, R = (np.asarray(M) for M in (A, B, Q, R))
        if A.dtype == B.dtype == Q.dtype == R.dtype and A.dtype in (np.float32, np.float64):
            # One float dtype: what jnp.result_type would say, for 1 us instead of 20.
            dtype = jax.dtypes.canonicalize_dtype(A.dtype)
        else:
            dtype = jnp.result_type(A, B, Q, R, jnp.float32)
        A, B, Q, R = (np.asarray(M, dtype=dtype) for M in (A, B, Q, R))
    else:
        A, B, Q, R = jnp.asarray(A), jnp.asarray(B), jnp.asarray(Q), jnp.asarray(R)
        dtype = jnp.result_type(A, B, Q, R, jnp.float32)
        A, B, Q, R = (M.astype(dtype) for M in (A, B, Q, R))
    if check:
        _check_shapes(A, B, Q, R)
    _check_method(method, A, B, dtype, refine)
    if residual_tol is None:
        residual_tol = 1e-6 if dtype == jnp.float64 else 1e-3
    sol = _care_jit(A, B, Q, R, int(max_iter), int(refine), float(residual_tol), method)
    if check and is_concrete(sol):
        status = int(np.asarray(sol.status))  # int(array) alone costs 8 us more
        if status == CareStatus.INVALID_INPUT:
            _check_values(A, B, Q, R)  # raises the ValueError that names the matrix
        if status != CareStatus.OK:
            residual = float(sol.residual)
            detail = f"; relative residual {residual:.3g}" if np.isfinite(residual) else ""
            raise CareError(
                f"solve_care: no stabilizing solution ({CareStatus(status).name}){detail}. "
                + STATUS_HINT[CareStatus(status)]
            )
    return sol


STATUS_HINT = {
    CareStatus.NOT_CONVERGED: "The Hamiltonian has eigenvalues on the imaginary axis: "
    "(A, B) is not stabilizable or (Q, A) has unobservable imaginary-axis modes.",
    CareStatus.NOT_STABILIZING: "A - B R^-1 B^T P is not Hurwitz: (A, B) is not stabilizable "
    "(in float32, also a sign of too little precision for this problem's conditioning).",
    CareStatus.INVALID_INPUT: "R must be positive definite and Q symmetric positive semidefinite.",
    CareStatus.INACCURATE: "The problem is too ill-conditioned for this precision (use float64).",
}
