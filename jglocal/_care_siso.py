"""Single-input CAREs in batch-minor layout, without the Hamiltonian's sign function (D13).

For one input (``B = b``, ``R = r``), the closed-loop poles of the optimal regulator are the
stable roots of the return-difference equation (the symmetric root locus)::

    alpha(s) alpha(-s) = a(s) a(-s) + n(-s)^T Q n(s) / r  =: D(s^2)

with ``a(s) = det(sI - A)`` and ``n(s) = adj(sI - A) b`` (both from the Faddeev-LeVerrier
recursion). ``D`` is a polynomial of degree ``n`` in ``z = s^2``; its roots ``z_i`` are found by
the Aberth-Ehrlich iteration (started on the radii of ``D``'s Newton polygon), and the poles are
``s_i = -sqrt(z_i)``. Ackermann's formula places them: ``k^T = e_n^T C^{-1} alpha(A)``,
``C = [b, Ab, ..., A^{n-1} b]``. One Lyapunov solve then gives ``P``:
``A_k^T P + P A_k + Q + r k k^T = 0``, ``A_k = A - b k^T``. ``P`` is the cost of the gain ``k``,
which is stationary at the optimal gain, so an error ``delta`` in ``k`` leaves an error of order
``delta^2`` in ``P``; the same solve is a Newton-Kleinman step from ``k``, and the caller's
refinement continues from it.

Lyapunov equations for ``n <= 5`` are solved directly: ``A^T X + X A`` on symmetric ``X`` is a
linear map of the ``n(n+1)/2`` entries of ``X``'s upper triangle, solved by Gauss-Jordan with
partial pivoting (:func:`jglocal._batchminor.gauss_jordan`). A second
right-hand side ``I`` certifies that ``A`` is Hurwitz (Lyapunov's theorem: ``A^T Y + Y A + I =
0`` has a positive definite solution iff ``A`` is Hurwitz; a singular map, an eigenvalue pair
summing to zero, gives a non-finite ``Y``).

Everything is elementwise over the batch (the last axis) except the gathers of the pivoting;
no loop but the root finder's, which stops per member (and, on a batch of one, the
eliminations', :func:`_solve`). Used by ``solve_care(..., method="root_locus")``.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import _batchminor as bm
from jglocal import _xla

#: The Aberth iteration stops for a member once its largest relative step is below this: the
#: iteration converges cubically, so the roots after that step are at rounding level.
ROOT_TOL = 1e-9
#: Smallest damping ratio ``-Re(s) / |s|`` of a pole the single-input path accepts.
MIN_DAMPING = 1e-6
#: Cap on Aberth iterations (a member that needs more is not converged: the caller falls back).
ROOT_MAX_ITER = 40


def materialize(x: Array) -> Array:
    """``x``, computed once into a buffer of its own (:func:`jglocal._xla.materialize`; the
    predicate, ``x[0, 0]`` is NaN, is unknown to the compiler). For batch-minor arrays, which
    no ``vmap`` batches."""
    return _xla.materialize(x, x.ravel()[0])


def _solve(M: Array, rhs: Array) -> Array:
    """``M^{-1} rhs`` by Gauss-Jordan: unrolled over a batch, as a loop over the pivot columns
    for a batch of one, where each unrolled step is a few kernels of their own (the 10 x 10
    Lyapunov system 76 -> 36 us; over a batch of 1,024 the loop costs 2x). The two give the
    same pivots and the same arithmetic, bit for bit (D13)."""
    return bm.solve_rolled(M, rhs) if M.shape[-1] == 1 else bm.solve(M, rhs)


def _upper_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i, n)]


@functools.cache
def _vech_indices(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-major ``vec`` positions of the upper triangle (``vech``), and for each ``vec``
    position the ``vech`` entry it takes (its inverse, symmetric)."""
    pairs = _upper_pairs(n)
    index = {p: e for e, p in enumerate(pairs)}
    upper = np.array([i * n + j for i, j in pairs])
    full = np.array([index[(min(i, j), max(i, j))] for i in range(n) for j in range(n)])
    return upper, full


def vech(C: Array) -> Array:
    """``[n, n, ...]`` symmetric -> ``[n(n+1)/2, ...]`` upper-triangle entries (row order):
    one gather with constant indices."""
    n = C.shape[0]
    return C.reshape((n * n,) + C.shape[2:])[_vech_indices(n)[0]]


def unvech(x: Array, n: int) -> Array:
    """Inverse of :func:`vech`: a symmetric ``[n, n, ...]`` matrix."""
    return x[_vech_indices(n)[1]].reshape((n, n) + x.shape[1:])


def lyapunov_operator(A: Array) -> Array:
    """The matrix ``[m, m, b]`` of ``X -> A^T X + X A`` on ``vech(X)``, ``m = n(n+1)/2``.

    Each entry is a sum of entries of ``A``, built elementwise over the batch."""
    n = A.shape[0]
    m = n * (n + 1) // 2
    pairs = _upper_pairs(n)
    index = {p: e for e, p in enumerate(pairs)}

    def e(i, j):
        return index[(min(i, j), max(i, j))]

    zero = jnp.zeros_like(A[0, 0])
    rows = []
    for i, j in pairs:
        terms: dict[int, Array] = {}
        for k in range(n):
            # (A^T X)_ij = sum_k A_ki X_kj ; (X A)_ij = sum_k X_ik A_kj
            for col, coef in ((e(k, j), A[k, i]), (e(i, k), A[k, j])):
                terms[col] = coef if col not in terms else terms[col] + coef
        rows.append(jnp.stack([terms.get(col, zero) for col in range(m)]))
    return jnp.stack(rows)


@functools.cache
def _operator_map(n: int) -> np.ndarray:
    """The constant ``[m m, n n]`` matrix taking ``vec(A)`` (row-major) to the row-major
    entries of :func:`lyapunov_operator` of ``A``: each entry is a sum of entries of ``A``."""
    pairs = _upper_pairs(n)
    index = {p: e for e, p in enumerate(pairs)}
    m = len(pairs)
    L = np.zeros((m, m, n * n))
    for row, (i, j) in enumerate(pairs):
        for k in range(n):  # the terms of lyapunov_operator's row (i, j)
            L[row, index[(min(k, j), max(k, j))], k * n + i] += 1.0
            L[row, index[(min(i, k), max(i, k))], k * n + j] += 1.0
    return L.reshape(m * m, n * n)


def lyapunov_operator_map(n: int, dtype) -> Array:
    """:func:`_operator_map` as an array of ``dtype``: for one problem, the operator is then
    one matrix-vector product (one kernel) instead of ``m^2`` small ones."""
    return jnp.asarray(_operator_map(n), dtype=dtype)


def lyapunov_solve(A: Array, Cs: list[Array], *, rolled: bool = False) -> list[Array]:
    """``X`` with ``A^T X + X A + C = 0`` for each symmetric ``C`` in ``Cs`` (``[n, n, b]``).

    One Gauss-Jordan elimination of the ``n(n+1)/2`` unknowns for all right-hand sides; the
    operator is singular, and the output non-finite, when two eigenvalues of ``A`` sum to 0.
    ``rolled``: the elimination as a loop over the pivot columns at any batch size (the same
    bits; less to compile, a little slower over a batch: D13 "Direct refinement").
    """
    n = A.shape[0]
    rhs = -vech(jnp.stack(Cs, axis=2))  # [m, c, b]
    M = lyapunov_operator(A)
    X = bm.solve_rolled(M, rhs) if rolled else _solve(M, rhs)
    full = unvech(X, n)  # [n, n, c, b]
    return [full[:, :, c] for c in range(len(Cs))]


def _charpoly_and_adjugate(A: Array, b: Array) -> tuple[list[Array], Array]:
    """Faddeev-LeVerrier: ``det(sI - A) = sum_i c_i s^i`` (``c_n = 1``) and
    ``adj(sI - A) b = sum_i v_i s^i``; returns ``c`` (``n + 1`` arrays ``[batch]``) and
    ``V = [v_0, ..., v_{n-1}]`` as ``[n, n, batch]`` (column ``i`` is ``v_i``)."""
    n = A.shape[0]
    c = [None] * (n + 1)
    c[n] = jnp.ones_like(A[0, 0])
    v = [None] * n
    v[n - 1] = b
    N = bm.eye(n, A)
    c[n - 1] = -sum(A[i, i] for i in range(n))
    for k in range(2, n + 1):
        # The barrier keeps XLA from fusing the chain N_2, N_3, ... into one kernel that
        # recomputes each N_k for every use (batch of one: 44 -> 17 us; no change batched).
        N = jax.lax.optimization_barrier(bm.mm(A, N) + c[n - k + 1][None, None] * bm.eye(n, A))
        v[n - k] = bm.mm(N, b[:, None])[:, 0]
        c[n - k] = -sum(A[i, j] * N[j, i] for i in range(n) for j in range(n)) / k  # tr(A N_k)
    return c, jnp.stack(v, axis=1)


def root_locus_polynomial(A: Array, b: Array, Q: Array, r: Array) -> list[Array]:
    """Coefficients ``D_0 .. D_n`` (``[batch]`` each) of ``D(z)``, ``D(s^2) = a(s) a(-s) +
    n(-s)^T Q n(s) / r`` (module docstring)."""
    n = A.shape[0]
    c, V = _charpoly_and_adjugate(A, b)
    W = bm.mm(bm.tr(V), bm.mm(Q, V))  # W_ik = v_i^T Q v_k
    D = []
    for j in range(n + 1):
        total = jnp.zeros_like(r)
        for i in range(max(0, 2 * j - n), min(n, 2 * j) + 1):
            k = 2 * j - i
            sign = 1.0 if i % 2 == 0 else -1.0
            term = c[i] * c[k]
            if i < n and k < n:
                term = term + W[i, k] / r
            total = total + sign * term
        D.append(total)
    return D


def _newton_polygon_radii(D: list[Array]) -> list[Array]:
    """Root-magnitude estimates from the upper convex hull of ``(j, log|D_j|)``: ``n`` radii,
    one per unit segment of the hull (its slope is ``-log`` of a root magnitude)."""
    n = len(D) - 1
    tiny = jnp.finfo(D[0].dtype).tiny
    L = [jnp.log(jnp.abs(d) + tiny) for d in D]
    hull = []
    for j in range(n + 1):
        h = L[j]
        for i in range(j):
            for k in range(j + 1, n + 1):
                h = jnp.maximum(h, L[i] + (L[k] - L[i]) * ((j - i) / (k - i)))
        hull.append(h)
    return [jnp.exp(hull[j] - hull[j + 1]) for j in range(n)]


def polynomial_roots(D: list[Array], max_iter: int = ROOT_MAX_ITER, tol: float = ROOT_TOL
                     ) -> tuple[list[Array], Array, Array]:
    """Roots of ``sum_j D_j z^j`` (real ``D``, ``D_n != 0``) by the Aberth-Ehrlich iteration.

    Returns ``(roots, iterations, converged)``: ``n`` complex arrays ``[batch]``, and per member
    the iterations used and whether the last relative step was below ``tol``.
    """
    n = len(D) - 1
    cdtype = jnp.result_type(D[0].dtype, jnp.complex64)
    radii = _newton_polygon_radii(D)
    angles = 2 * np.pi * (np.arange(n) + 0.25) / n + 0.4  # no root starts on the real axis
    z0 = [radii[i].astype(cdtype) * complex(np.cos(angles[i]), np.sin(angles[i]))
          for i in range(n)]
    Dc = [d.astype(cdtype) for d in D]
    b = D[0].shape[0]

    def step(z):
        new, size = [], jnp.zeros(b, D[0].dtype)
        ratios = []
        for zi in z:
            p, dp = Dc[n], jnp.zeros_like(zi)
            for j in range(n - 1, -1, -1):
                dp = dp * zi + p
                p = p * zi + Dc[j]
            ratios.append(p / dp)
        for i, zi in enumerate(z):
            s = sum(1.0 / (zi - z[k]) for k in range(n) if k != i)
            w = ratios[i] / (1.0 - ratios[i] * s)
            new.append(zi - w)
            size = jnp.maximum(size, jnp.abs(w) / jnp.abs(zi))
        return new, jnp.where(jnp.isnan(size), jnp.inf, size)

    def active(k, size):
        return (k < max_iter) & (size > tol)

    def body(state):
        z, k, size = state
        go = active(k, size)
        z_new, size_new = step(z)
        return ([jnp.where(go, a, c) for a, c in zip(z_new, z, strict=True)],
                k + go.astype(k.dtype), jnp.where(go, size_new, size))

    init = (z0, jnp.zeros(b, jnp.int32), jnp.full(b, jnp.inf, D[0].dtype))
    z, k, size = jax.lax.while_loop(lambda s: jnp.any(active(s[1], s[2])), body, init)
    converged = (size <= tol) & jnp.all(jnp.stack([jnp.isfinite(zi) for zi in z]), axis=0)
    return z, k, converged


def _poly_from_roots(s: list[Array]) -> list[Array]:
    """Real coefficients ``alpha_0 .. alpha_n`` of the monic ``prod (x - s_i)`` (real parts:
    the roots come in conjugate pairs)."""
    coef = [jnp.ones_like(s[0])]
    for si in s:
        shifted = [jnp.zeros_like(si)] + coef  # x * poly
        coef = [shifted[j] - si * (coef[j] if j < len(coef) else 0.0)
                for j in range(len(shifted))]
    return [jnp.real(cj) for cj in coef]


def ackermann(A: Array, b: Array, alpha: list[Array]) -> Array:
    """Gain ``k`` (``[n, batch]``) placing the poles of ``A - b k^T`` at the roots of the monic
    ``alpha``: ``k^T = y^T alpha(A)`` with ``C^T y = e_n``, ``C = [b, Ab, ..., A^{n-1} b]``."""
    n = A.shape[0]
    cols = [b]
    for _ in range(n - 1):
        cols.append(bm.mm(A, cols[-1][:, None])[:, 0])
    C = jnp.stack(cols, axis=1)
    e_n = jnp.zeros_like(b).at[n - 1].set(1.0)
    y = _solve(bm.tr(C), e_n[:, None])[:, 0]
    row, k = y, alpha[0][None] * y
    for i in range(1, n + 1):
        row = bm.mm(row[None], A)[0]  # y^T A^i
        k = k + alpha[i][None] * row
    return k


def initial_gain(A: Array, b: Array, Q: Array, r: Array) -> tuple[Array, Array, Array]:
    """The optimal gain from the symmetric root locus, ``(k [n, batch], root iterations,
    roots converged)``; ``k`` may be inaccurate or non-finite where the caller must fall back
    (uncontrollable ``(A, b)``, a failed root search)."""
    D = root_locus_polynomial(A, b, Q, r)
    z, iters, converged = polynomial_roots(D)
    root = [jnp.sqrt(zi) for zi in z]  # principal branch: Re >= 0
    # A pole this close to the imaginary axis cannot be told from one on it (a double root
    # z < 0 splits by ~sqrt(eps) under rounding): the sign function decides those.
    damping = jnp.min(jnp.stack([jnp.real(x) / jnp.abs(x) for x in root]), axis=0)
    alpha = _poly_from_roots([-x for x in root])
    # Materialized: the gain feeds every entry of the closed loop's Lyapunov operator, and fused
    # into them XLA recomputed the whole root-to-gain chain for each (gain + one Lyapunov solve
    # 5.0 us per problem, 2.6 with the gain materialized; batch 1,024, one process).
    gain = materialize(ackermann(A, b, alpha))
    return gain, iters, converged & (damping > MIN_DAMPING)
