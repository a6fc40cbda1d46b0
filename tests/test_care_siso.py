"""The single-input CARE path (jglocal._care_siso; docs/design.md#D13, "single-input path").

Oracles: scipy's ``solve_continuous_lyapunov`` and ``solve_continuous_are``, numpy's
characteristic polynomial (``np.poly``) and roots (``np.roots``), eigenvalues of the placed
closed loop. Each piece runs batch-minor on a batch of random problems, one compile per shape.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg as sl  # noqa: E402

from jglocal import _batchminor as bm  # noqa: E402
from jglocal import _care_siso as siso  # noqa: E402
from jglocal import riccati  # noqa: E402
from jglocal.linearize import linearize  # noqa: E402
from jglocal.params import default_plant  # noqa: E402
from jglocal.riccati import CareStatus, solve_care  # noqa: E402


def hurwitz_batch(count, n, seed):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((count, n, n))
    shift = np.max(np.linalg.eigvals(A).real, axis=1) + rng.uniform(0.1, 2.0, count)
    return A - shift[:, None, None] * np.eye(n)


def siso_batch(count, n, seed):
    """Random single-input problems with Q and R over several decades."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((count, n, n)) + rng.uniform(-2, 1, (count, 1, 1)) * np.eye(n)
    B = rng.standard_normal((count, n, 1))
    Q = np.einsum("bi,ij->bij", 10.0 ** rng.uniform(-1, 5, (count, n)), np.eye(n))
    R = 10.0 ** rng.uniform(-1, 2, (count, 1, 1))
    return A, B, Q, R


def relative_residual(P, A, B, Q, R):
    """numpy copy of the solver's relative residual (D13)."""
    PGP = P @ B @ np.linalg.solve(R, B.T) @ P
    F = A.T @ P + P @ A - PGP + Q
    return np.linalg.norm(F) / (2 * np.linalg.norm(A.T @ P) + np.linalg.norm(PGP)
                                + np.linalg.norm(Q))


def minor(x):
    return bm.to_minor(jnp.asarray(x))


@pytest.mark.parametrize("n", [2, 4, 5])
def test_direct_lyapunov_solve_matches_scipy(n):
    A = hurwitz_batch(32, n, seed=n)
    rng = np.random.default_rng(10 + n)
    C = rng.standard_normal((32, n, n))
    C = C + np.swapaxes(C, 1, 2)
    X, Y = jax.jit(lambda a, c: siso.lyapunov_solve(a, [c, bm.eye(n, a)]))(minor(A), minor(C))
    X, Y = np.asarray(bm.to_major(X)), np.asarray(bm.to_major(Y))
    for j in range(32):
        ref = sl.solve_continuous_lyapunov(A[j].T, -C[j])
        assert np.abs(X[j] - ref).max() <= 1e-11 * np.abs(ref).max()
        # the certificate: A Hurwitz, so A^T Y + Y A + I = 0 has a positive definite Y
        assert np.linalg.eigvalsh(Y[j]).min() > 0


def test_lyapunov_certificate_rejects_a_matrix_that_is_not_hurwitz():
    """One eigenvalue in the right half-plane: Y is not positive definite. Eigenvalues +-1
    (their sum is 0): the map is singular and the certificate non-finite. Both fail the
    Cholesky test that the solver uses."""
    unstable = np.diag([-1.0, -2.0, 0.5, -3.0])
    saddle = np.diag([-1.0, 1.0, -2.0, -3.0])
    stable = np.diag([-1.0, -2.0, -0.5, -3.0])
    A = np.stack([unstable, saddle, stable])
    (Y,) = siso.lyapunov_solve(minor(A), [bm.eye(4, minor(A))])
    assert np.asarray(bm.cholesky_ok(Y)).tolist() == [False, False, True]
    assert not np.all(np.isfinite(np.asarray(Y[..., 1])))


def test_root_locus_polynomial_is_the_hamiltonians_characteristic_polynomial():
    """D(s^2) = (-1)^n det(sI - H) for H = [[A, -b b^T / r], [-Q, -A^T]]."""
    A, B, Q, R = siso_batch(16, 4, seed=1)
    D = jax.jit(lambda a, b, q, r: siso.root_locus_polynomial(a, b, q, r))(
        minor(A), minor(B[:, :, 0]), minor(Q), jnp.asarray(R[:, 0, 0]))
    D = np.stack([np.asarray(d) for d in D])  # [n + 1, batch], low to high
    for j in range(16):
        H = np.block([[A[j], -B[j] @ B[j].T / R[j, 0, 0]], [-Q[j], -A[j].T]])
        ref = np.poly(H)[::-1]  # low to high, degree 8; odd coefficients vanish
        scale = np.abs(ref).max()
        assert np.abs(ref[1::2]).max() <= 1e-10 * scale
        assert np.abs(D[:, j] - ref[::2]).max() <= 1e-10 * scale


def test_polynomial_roots_over_decades():
    """Quartics with real roots and conjugate pairs whose magnitudes span 1e-3 to 1e6."""
    rng = np.random.default_rng(2)
    roots = []
    for _ in range(64):
        mags = 10.0 ** rng.uniform(-3, 6, 2)
        angle = rng.uniform(0, np.pi)
        pair = mags[0] * np.exp(1j * angle)
        roots.append([pair, np.conj(pair), -mags[1], mags[1] * rng.uniform(0.5, 2)])
    roots = np.array(roots)
    coef = np.stack([np.real(np.poly(r))[::-1] for r in roots], axis=1)  # [5, batch]
    z, iters, ok = jax.jit(siso.polynomial_roots)([jnp.asarray(c) for c in coef])
    z = np.stack([np.asarray(x) for x in z], axis=1)
    assert np.all(np.asarray(ok)) and np.asarray(iters).max() < siso.ROOT_MAX_ITER
    for j in range(64):
        for r in roots[j]:
            assert np.abs(z[j] - r).min() <= 1e-9 * abs(r)


def test_ackermann_places_the_poles():
    A, B, _, _ = siso_batch(16, 4, seed=3)
    rng = np.random.default_rng(4)
    poles = -10.0 ** rng.uniform(-1, 2, (16, 4))
    alpha = [jnp.asarray(np.stack([np.poly(p)[::-1][i] for p in poles])) for i in range(5)]
    k = jax.jit(siso.ackermann)(minor(A), minor(B[:, :, 0]), alpha)
    k = np.asarray(k).T
    for j in range(16):
        # Ackermann's formula gives A - B k the characteristic polynomial alpha. Compared as
        # coefficients: the eigenvalues of a cluster (poles within a few % of each other, as
        # in member 3) move by ~1e-7 relative for a rounding-level change in k, e.g. from one
        # XLA release to the next.
        placed = np.poly(A[j] - B[j] @ k[j][None])[::-1]
        wanted = np.poly(poles[j])[::-1]
        scale = np.abs(wanted) + np.abs(wanted).max() * 1e-3
        assert np.all(np.abs(placed - wanted) <= 1e-9 * scale), (j, placed, wanted)


def test_initial_gain_is_the_optimal_gain():
    A, B, Q, R = siso_batch(32, 4, seed=5)
    k, _, ok = jax.jit(siso.initial_gain)(minor(A), minor(B[:, :, 0]), minor(Q),
                                          jnp.asarray(R[:, 0, 0]))
    assert np.all(np.asarray(ok))
    for j in range(32):
        P = sl.solve_continuous_are(A[j], B[j], Q[j], R[j])
        ref = (B[j].T @ P)[0] / R[j, 0, 0]
        assert np.abs(np.asarray(k[:, j]) - ref).max() <= 1e-6 * np.abs(ref).max()


def tuner_wheels(count, seed=0):
    """The tuner's wheels: the default plant's linearization on each surface."""
    from jglocal.friction import SURFACES

    rng = np.random.default_rng(seed)
    plants = [linearize(default_plant(name)) for name in SURFACES]
    picks = rng.integers(0, len(plants), count)
    wheels = rng.integers(0, 4, count)
    A = np.stack([np.asarray(plants[p].a[w]) for p, w in zip(picks, wheels, strict=True)])
    B = np.stack([np.asarray(plants[p].b[w]) for p, w in zip(picks, wheels, strict=True)])
    Q = np.broadcast_to(np.diag([1e5, 1e5, 10.0, 10.0]), (count, 4, 4)).copy()
    R = np.full((count, 1, 1), 10.0)
    return A, B, Q, R


#: The batched root-locus solve the tests below share, always called on 48 problems: one
#: compiled program for the file.
_root_locus_batch = jax.jit(jax.vmap(lambda a, b, q, r: solve_care(
    a, b, q, r, check=False, method="root_locus")))


def test_single_input_path_answers_without_the_sign_function(monkeypatch):
    """With the sign-function solve replaced by one that fails every member, the tuner's
    wheels and random single-input problems are still solved to scipy's answer: the
    single-input path answered them. A stabilizable but uncontrollable member, which
    Ackermann's formula cannot place, then fails: it needs the sign function, and with the real
    one it is solved (the fallback)."""
    def failing_sign(A, B, Q, R, *options):
        # no sign iteration at all: the program under test compiles without it
        b = A.shape[-1]
        return riccati.CareSolution(
            P=jnp.full(A.shape, jnp.nan, A.dtype),
            status=jnp.full(b, CareStatus.NOT_CONVERGED, jnp.int32),
            residual=jnp.full(b, jnp.inf, A.dtype), iterations=jnp.zeros(b, jnp.int32))

    A1, B1, Q1, R1 = tuner_wheels(24)
    A2, B2, Q2, R2 = siso_batch(24, 4, seed=6)
    A, B, Q, R = (np.concatenate([x, y]) for x, y in ((A1, A2), (B1, B2), (Q1, Q2), (R1, R2)))
    A[-1] = np.diag([1.0, -1.0, -1.0, -1.0])  # unstable mode reached; a stable one is not
    B[-1] = np.array([[1.0], [0.0], [1.0], [1.0]])

    real = _root_locus_batch(A, B, Q, R)
    monkeypatch.setattr(riccati, "_care_sign_bm", failing_sign)
    # a residual_tol of its own: a trace of its own (the batching rule's traces are cached by
    # shape and options), which sees the failing sign function
    fast = jax.jit(jax.vmap(lambda a, b, q, r: solve_care(
        a, b, q, r, check=False, residual_tol=1.02e-6, method="root_locus")))(A, B, Q, R)
    assert np.all(np.asarray(real.status) == CareStatus.OK)
    status = np.asarray(fast.status)
    assert status[-1] == CareStatus.NOT_CONVERGED
    assert np.all(status[:-1] == CareStatus.OK)
    for j in range(len(A)):
        P = np.asarray(real.P[j])
        assert relative_residual(P, A[j], B[j], Q[j], R[j]) <= 1e-11, j
        ref = sl.solve_continuous_are(A[j], B[j], Q[j], R[j])
        if relative_residual(ref, A[j], B[j], Q[j], R[j]) <= 1e-13:  # where scipy is accurate
            assert np.abs(P - ref).max() <= 1e-8 * np.abs(ref).max(), j
        if j < len(A) - 1:
            assert np.abs(np.asarray(fast.P[j]) - P).max() <= 1e-14 * np.abs(P).max(), j


def test_lightly_damped_poles_are_left_to_the_sign_function():
    """An oscillator damped at ratio 1e-7 with Q = 0: the optimal closed loop keeps those
    poles, closer to the imaginary axis than the single-input path accepts
    (``MIN_DAMPING``), so the answer is the sign function's (the gain is 0, P = 0)."""
    zeta = 1e-7
    A = np.array([[0.0, 1.0], [-1.0, -2 * zeta]])
    B = np.array([[0.0], [1.0]])
    k, _, ok = siso.initial_gain(minor(A[None]), minor(B[None, :, 0]), minor(np.zeros((1, 2, 2))),
                                 jnp.ones(1))
    assert not bool(ok[0])
    sol = solve_care(A, B, np.zeros((2, 2)), np.eye(1), method="root_locus")
    assert int(sol.status) == CareStatus.OK
    assert np.abs(np.asarray(sol.P)).max() < 1e-8


def test_root_locus_batched_equals_looped_member_by_member():
    """A vmapped and a looped root-locus solve take the same steps: same status and
    iterations, P to rounding; the not stabilizable member and R < 0 fail alike."""
    from test_batchminor import wheel_problems

    A, B, Q, R = wheel_problems(48, seed=5)

    def solve(a, b, q, r):
        return solve_care(a, b, q, r, check=False, method="root_locus")

    batched = _root_locus_batch(A, B, Q, R)
    status = np.asarray(batched.status)
    assert status[1] == CareStatus.INVALID_INPUT and status[0] != CareStatus.OK
    assert np.all(status[2:] == CareStatus.OK)
    for k in range(len(A)):
        # eager calls: solve_care's own compiled one-problem program, which
        # test_method_is_checked compiles too (one compile for the file, not two)
        sol = solve(A[k], B[k], Q[k], R[k])
        assert int(sol.status) == status[k]
        if status[k] == CareStatus.OK:
            assert int(sol.iterations) == int(batched.iterations[k])
            P = np.asarray(sol.P)
            assert np.abs(np.asarray(batched.P[k]) - P).max() <= 1e-13 * np.abs(P).max(), k


def test_method_is_checked():
    A, B, Q, R = siso_batch(1, 4, seed=7)
    A, B, Q, R = A[0], B[0], Q[0], R[0]
    with pytest.raises(ValueError, match="method must be one of"):
        solve_care(A, B, Q, R, method="schur")
    two = np.concatenate([B, B[::-1]], axis=1)
    with pytest.raises(ValueError, match="root_locus.*one input"):
        solve_care(A, two, Q, np.eye(2), method="root_locus")
    with pytest.raises(ValueError, match="root_locus.*float64"):
        solve_care(*(x.astype(np.float32) for x in (A, B, Q, R)), method="root_locus")
    with pytest.raises(ValueError, match="refine >= 1"):
        solve_care(A, B, Q, R, method="root_locus", refine=0)
    # both methods give the stabilizing solution
    P1 = np.asarray(solve_care(A, B, Q, R).P)
    P2 = np.asarray(solve_care(A, B, Q, R, method="root_locus").P)
    assert np.abs(P1 - P2).max() <= 1e-10 * np.abs(P1).max()
