"""Tests for jglocal.riccati (docs/design.md#D11, #D13).

Reference solvers: scipy's ``solve_continuous_are`` / ``solve_continuous_lyapunov`` (float64),
closed-form scalar LQR, central finite differences, ``jax.test_util.check_grads`` and an
unrolled Newton-Kleinman solver written here (Kronecker-product Lyapunov solves, pure jnp).

Batches go through one jitted, vmapped solve padded to a fixed batch size, so each
(n, m, dtype) compiles once for the whole file.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg as sl  # noqa: E402
from hypothesis import assume, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from jax.test_util import check_grads  # noqa: E402

from jglocal.linearize import linearize  # noqa: E402
from jglocal.params import default_plant, paper_weights, symmetric_plant  # noqa: E402
from jglocal.riccati import (  # noqa: E402
    CareError,
    CareStatus,
    care_residual,
    relative_residual,
    solve_care,
    solve_lyapunov,
)

# Accuracy demanded of every float64 solve against scipy and of its own residual.
RTOL_P = 1e-8
RTOL_RESIDUAL = 1e-8
BATCH = 256  # fixed padded batch size: one compile per (n, m, dtype)


# ----------------------------------------------------------------------------------- helpers
def sym(X):
    return 0.5 * (X + X.T)


def rel(X, Y) -> float:
    """Frobenius relative difference ||X - Y|| / ||Y||."""
    X, Y = np.asarray(X, dtype=np.float64), np.asarray(Y, dtype=np.float64)
    return float(np.linalg.norm(X - Y) / np.linalg.norm(Y))


def np_relative_residual(P, A, B, Q, R) -> float:
    """Independent numpy copy of the relative residual ||F(P)|| / (2||A^T P|| + ||PGP|| + ||Q||)."""
    P, A, B, Q, R = (np.asarray(M, dtype=np.float64) for M in (P, A, B, Q, R))
    PGP = P @ B @ np.linalg.solve(R, B.T) @ P
    F = A.T @ P + P @ A - PGP + Q
    scale = 2 * np.linalg.norm(A.T @ P) + np.linalg.norm(PGP) + np.linalg.norm(Q)
    return float(np.linalg.norm(F) / scale)


def closed_loop(P, A, B, R):
    return np.asarray(A) - np.asarray(B) @ np.linalg.solve(np.asarray(R), np.asarray(B).T) @ P


def pbh_full_rank(A, M, *, columns: bool) -> bool:
    """PBH test at every eigenvalue of A with Re >= 0: rank [A - sI, M] (columns=True,
    stabilizability) or rank [A - sI; M] (columns=False, detectability) equals n."""
    n = A.shape[0]
    for s in np.linalg.eigvals(A):
        if s.real < 0:
            continue
        T = np.hstack([A - s * np.eye(n), M]) if columns else np.vstack([A - s * np.eye(n), M])
        sv = np.linalg.svd(T, compute_uv=False)
        if sv[n - 1] <= 1e-8 * sv[0]:
            return False
    return True


def random_system(rng, n, m, *, psd_q=False):
    """A random (generically controllable) system; A has some unstable eigenvalues for most
    draws. ``psd_q``: Q = C^T C of rank max(1, n/4) (PSD, generically detectable)."""
    A = rng.standard_normal((n, n)) / np.sqrt(n) + rng.uniform(-0.5, 0.5) * np.eye(n)
    B = rng.standard_normal((n, m))
    if psd_q:
        C = rng.standard_normal((max(1, n // 4), n))
        Q = C.T @ C
    else:
        C = rng.standard_normal((n, n)) / np.sqrt(n)
        Q = C.T @ C + 1e-2 * np.eye(n)
    L = rng.standard_normal((m, m))
    R = L @ L.T + 0.5 * np.eye(m)
    return A, B, 0.5 * (Q + Q.T), 0.5 * (R + R.T), C


def random_batch(seed, n, m, count, psd_fraction=0.25):
    rng = np.random.default_rng(seed)
    n_psd = int(psd_fraction * count)
    systems = [random_system(rng, n, m, psd_q=k < n_psd) for k in range(count)]
    A, B, Q, R, C = zip(*systems, strict=True)
    return (*(np.stack(x) for x in (A, B, Q, R)), list(C)), n_psd


def small_random_system(seed=1, n=4, m=1):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n)) / 2
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((n, n))
    return A, B, C.T @ C + 0.1 * np.eye(n), 2.0 * np.eye(m)


def scipy_care(A, B, Q, R, balanced=True):
    """scipy's Schur-method CARE in float64. ``balanced=False`` is ~4x faster on small random
    systems (its extra LAPACK calls dominate there) and as accurate on them."""
    args = (np.asarray(M, dtype=np.float64) for M in (A, B, Q, R))
    return sl.solve_continuous_are(*args, balanced=balanced)


def _solve_unchecked(A, B, Q, R):
    return solve_care(A, B, Q, R, check=False)


_batched_solve = jax.jit(jax.vmap(_solve_unchecked))
_jit_solve = jax.jit(_solve_unchecked)


def _pad(arrays, size):
    """Pad with copies of the first entry, in numpy (eager jnp padding would compile its own
    small kernels for every shape)."""
    arrays = [np.asarray(X) for X in arrays]
    k = arrays[0].shape[0]
    pad = (-k) % size
    return [np.concatenate([X, np.repeat(X[:1], pad, axis=0)]) for X in arrays], k


def solve_batch(A, B, Q, R, size=BATCH):
    """``jit(vmap(solve_care(check=False)))`` padded to a multiple of ``size``; returns numpy
    arrays."""
    arrays, k = _pad((A, B, Q, R), size)
    sol = _batched_solve(*arrays)
    return jax.tree.map(lambda x: np.asarray(x)[:k], sol)


def objective(A, B, Q, R, M, W, scale):
    """Scalar function of P for gradient tests: log tr(M P) + <W, P> / scale, W non-symmetric
    (so the cotangent P_bar is not symmetric)."""
    P = solve_care(A, B, Q, R, check=False).P
    return jnp.log(jnp.trace(M @ P)) + jnp.sum(W * P) / scale


_batched_grad = jax.jit(jax.vmap(jax.grad(objective, argnums=(0, 1, 2, 3))))


def objective_batch(A, B, Q, R, M, W, scale):
    """:func:`objective` of each system of the batch: P from :func:`solve_batch` (the compiled
    batched solve the other tests use, instead of compiling a batched objective as well), the
    rest in numpy."""
    P = solve_batch(A, B, Q, R).P
    return (np.log(np.trace(M @ P, axis1=1, axis2=2))
            + np.sum(W * P, axis=(1, 2)) / np.asarray(scale))


def grad_batch(*args):
    arrays, k = _pad(args, 16)
    return [np.asarray(g)[:k] for g in _batched_grad(*arrays)]


def objective_weights(rng, P_ref):
    n = P_ref.shape[0]
    Mh = rng.standard_normal((n, n))
    M = Mh @ Mh.T + np.eye(n)
    W = rng.standard_normal((n, n))
    return M, W, np.linalg.norm(P_ref)


def unrolled_newton_kleinman(A, B, Q, R, P0, steps=6):
    """Newton-Kleinman in pure jnp, every step a Kronecker-product Lyapunov solve in increment
    form, A_k^T dP + dP A_k + F(P_k) = 0 with A_k = A - G P_k (row-major vec:
    vec(A^T X) = (A^T kron I) vec X, vec(X A) = (I kron A^T) vec X). Differentiated by
    unrolling, independently of the module's custom_vjp."""
    n = A.shape[0]
    G = B @ jnp.linalg.solve(R, B.T)
    eye = jnp.eye(n, dtype=A.dtype)
    P = P0
    for _ in range(steps):
        A_k = A - G @ P
        K = jnp.kron(A_k.T, eye) + jnp.kron(eye, A_k.T)
        F = A.T @ P + P @ A - P @ G @ P + Q
        dP = jnp.linalg.solve(K, -F.reshape(-1)).reshape(n, n)
        P = P + 0.5 * (dP + dP.T)
    return P


# ------------------------------------------------------------------------------ paper systems
def _paper_systems():
    """All 16 (plant, weights, wheel) systems of Sec. V: label -> (A, B, Q, R) in numpy."""
    out = {}
    for plant_name, plant in (("default", default_plant()), ("symmetric", symmetric_plant())):
        lin = jax.jit(linearize)(plant)  # jitted: ~10x faster than eager here
        for fig in ("fig4", "fig5"):
            w = paper_weights(fig)
            for i in range(4):
                out[(plant_name, fig, i)] = tuple(
                    np.asarray(x[i], dtype=np.float64) for x in (lin.a, lin.b, w.Q, w.R)
                )
    return out


@pytest.fixture(scope="module")
def paper():
    return _paper_systems()


def controllability_rank(A, B) -> int:
    """Rank of [B, AB, ..., A^{n-1}B] with each block column normalized (the wheel matrices'
    powers span ~10 decades), singular values cut at 1e-9 of the largest."""
    n = A.shape[0]
    cols, v = [], B
    for _ in range(n):
        cols.append(v / np.linalg.norm(v))
        v = A @ v
    sv = np.linalg.svd(np.hstack(cols), compute_uv=False)
    return int(np.sum(sv > 1e-9 * sv[0]))


# ------------------------------------------------------------------- 1. random systems vs scipy
@pytest.mark.parametrize("n, m, seed, count", [(4, 1, 0, 256), (16, 4, 1, 200)])
def test_random_systems_match_scipy(n, m, seed, count):
    (A, B, Q, R, C), n_psd = random_batch(seed, n, m, count)
    # The draw exercises what it claims: mostly open-loop unstable, all stabilizable, and the
    # PSD-Q systems detectable.
    unstable = np.max(np.linalg.eigvals(A).real, axis=1) > 0
    assert unstable.mean() > 0.75
    assert all(pbh_full_rank(A[k], B[k], columns=True) for k in range(count))
    assert all(pbh_full_rank(A[k], C[k], columns=False) for k in range(n_psd))
    assert n_psd >= 50 and np.all(np.linalg.matrix_rank(Q[:n_psd], hermitian=True) < n)

    # Unpadded: no other test solves (16, 4) systems, so padding 200 to BATCH would only add
    # work, not share a compilation (count = BATCH for (4, 1)).
    sol = solve_batch(A, B, Q, R, size=count)
    assert np.all(sol.status == CareStatus.OK)
    for k in range(count):
        P_ref = scipy_care(A[k], B[k], Q[k], R[k], balanced=False)
        P = sol.P[k]
        assert rel(P, P_ref) < RTOL_P, (k, rel(P, P_ref))
        assert np_relative_residual(P, A[k], B[k], Q[k], R[k]) < RTOL_RESIDUAL, k
        assert sol.residual[k] < RTOL_RESIDUAL, k
        assert np.max(np.abs(P - P.T)) <= 1e-12 * np.max(np.abs(P))  # symmetric
        assert np.min(np.linalg.eigvalsh(P)) > -1e-10 * np.max(np.abs(P))  # PSD
        assert np.max(np.linalg.eigvals(closed_loop(P, A[k], B[k], R[k])).real) < 0  # stabilizing


# -------------------------------------------------------------------- 2. the paper's matrices
def test_paper_wheels_match_scipy(paper):
    # The symmetric plant's odd wheels (index 0, 2) are uncontrollable (rank 2) but
    # stabilizable (D11): the hard case is really exercised. Every other wheel is
    # controllable; the even wheels are open-loop unstable.
    for (plant, _, i), (A, B, _, _) in paper.items():
        expected_rank = 2 if (plant == "symmetric" and i % 2 == 0) else 4
        assert controllability_rank(A, B) == expected_rank, (plant, i)
        assert pbh_full_rank(A, B, columns=True)
        assert (np.max(np.linalg.eigvals(A).real) > 0) == (i % 2 == 1)
    assert max(Q.max() for (_, _, Q, _) in paper.values()) == 1e7  # Fig. 4 even wheels

    labels = list(paper)
    A, B, Q, R = (np.stack([paper[k][j] for k in labels]) for j in range(4))
    batched = solve_batch(A, B, Q, R)
    for k, label in enumerate(labels):
        sol = solve_care(A[k], B[k], Q[k], R[k])  # eager, check=True: raises on failure
        P_ref = scipy_care(A[k], B[k], Q[k], R[k])
        if label[1] == "fig4":
            assert np.linalg.cond(P_ref) > 1e7  # condition ~2e7-5e7 (D13)
        assert int(sol.status) == CareStatus.OK
        assert rel(sol.P, P_ref) < RTOL_P, (label, rel(sol.P, P_ref))
        assert float(sol.residual) < RTOL_RESIDUAL, label
        assert np_relative_residual(sol.P, A[k], B[k], Q[k], R[k]) < RTOL_RESIDUAL, label
        assert np.max(np.linalg.eigvals(closed_loop(np.asarray(sol.P), A[k], B[k], R[k])).real) < 0
        assert batched.status[k] == CareStatus.OK
        assert rel(batched.P[k], sol.P) < 1e-12, label  # vmapped == eager


# -------------------------------------------------------------- 3. closed-form scalar case
# (a, b, q, r): unstable and stable a, large and small gains, and q = 0 on both sides
# (a < 0: P = 0; a > 0: P = 2 a r / b^2, the minimum-energy stabilizer).
SCALAR_CASES = [
    (1.0, 1.0, 1.0, 1.0),
    (-2.0, 0.5, 3.0, 0.7),
    (3.0, 2.0, 0.1, 5.0),
    (-0.5, 3.0, 10.0, 0.01),
    (10.0, 0.1, 1e3, 10.0),
    (2.0, 1.5, 0.0, 1.0),
    (-1.5, 1.0, 0.0, 2.0),
]


def test_scalar_closed_form_and_gradients():
    a, b, q, r = (np.array(c) for c in zip(*SCALAR_CASES, strict=True))
    D = np.sqrt(a**2 + b**2 * q / r)
    P_exact = r * (a + D) / b**2
    dP_dq = 1.0 / (2 * D)
    dP_da = r * (1 + a / D) / b**2
    dP_dr = (a + D) / b**2 - q / (2 * r * D)
    dP_db = -2 * r * (a + D) / b**3 + q / (b * D)

    def p_scalar(a, b, q, r):
        return solve_care(a[None, None], b[None, None], q[None, None], r[None, None],
                          check=False).P[0, 0]

    P, grads = jax.jit(jax.vmap(jax.value_and_grad(p_scalar, argnums=(0, 1, 2, 3))))(a, b, q, r)
    scale = np.maximum(np.abs(P_exact), 1.0)
    np.testing.assert_array_less(np.abs(np.asarray(P) - P_exact) / scale, 1e-12)
    for got, expected, name in zip(grads, (dP_da, dP_db, dP_dq, dP_dr), "abqr", strict=True):
        err = np.abs(np.asarray(got) - expected) / np.maximum(np.abs(expected), 1.0)
        assert np.all(err < 1e-9), (name, got, expected)


@settings(max_examples=40, deadline=None, derandomize=True)
@given(a=st.floats(-5, 5), b=st.floats(0.1, 5), q=st.floats(0, 100), r=st.floats(0.1, 10))
def test_scalar_closed_form_property(a, b, q, r):
    """The scalar identity holds across the stabilizable range; near D = sqrt(a^2 + b^2 q / r)
    = 0 the Hamiltonian's eigenvalues +-D reach the imaginary axis, so D >= 0.05 is assumed."""
    D = np.sqrt(a**2 + b**2 * q / r)
    assume(D >= 0.05)
    P = solve_care(np.array([[a]]), np.array([[b]]), np.array([[q]]), np.array([[r]])).P
    P_exact = r * (a + D) / b**2
    assert abs(float(P[0, 0]) - P_exact) <= 1e-10 * max(P_exact, r / b**2)


# ------------------------------------------------------------------------------ 4. gradients
def _fd_directions(rng, A, B, Q, R):
    """Paths theta(t) for each of A, B, Q, R: A(t) = A0 + t (A0 o E) (relative entry steps,
    sparsity kept), Q(t) = Q0 o exp(t D) and R(t) = R0 o exp(t D) with D symmetric (log
    weights, D13). Returns (path(t) -> (A, B, Q, R), d theta/dt at 0) per matrix."""
    EA, EB = rng.standard_normal(A.shape), rng.standard_normal(B.shape)
    DQ, DR = sym(rng.standard_normal(Q.shape)), sym(rng.standard_normal(R.shape))
    return [
        (lambda t: (A + t * A * EA, B, Q, R), A * EA),
        (lambda t: (A, B + t * B * EB, Q, R), B * EB),
        (lambda t: (A, B, Q * np.exp(t * DQ), R), Q * DQ),
        (lambda t: (A, B, Q, R * np.exp(t * DR)), R * DR),
    ]


def test_gradient_matches_finite_differences(paper):
    """Implicit gradient vs a 5-point central stencil: h = 1e-2 on the log weights Q, R
    (D13: the forward solve's ~1e-12 noise swamps narrow steps) and h = 1e-3 on
    relative entries of A, B (at 1e-2 their h^4 truncation error reaches ~2e-6; measured
    errors at these steps are <= 1e-9)."""
    rng = np.random.default_rng(7)
    systems = [paper[k] for k in paper if k[2] in (0, 1)]  # 8 distinct wheel systems
    A0, B0, Q0, R0 = small_random_system(seed=2)
    systems.append((A0, B0, Q0, R0))
    steps = np.array([1e-3, 1e-3, 1e-2, 1e-2])  # per matrix A, B, Q, R
    offsets, weights = np.array([-2, -1, 1, 2]), np.array([1, -8, 8, -1]) / 12

    rows, extras, tangents = [], [], []
    for A, B, Q, R in systems:
        extra = objective_weights(rng, scipy_care(A, B, Q, R))
        extras.append(extra)
        tangents.append([])
        for (path, tangent), h in zip(_fd_directions(rng, A, B, Q, R), steps, strict=True):
            tangents[-1].append(tangent)
            rows += [path(t * h) + extra for t in offsets]
    cols = [np.stack([row[j] for row in rows]) for j in range(7)]
    f = objective_batch(*cols).reshape(len(systems), 4, 4)
    fd = (f @ weights) / steps  # [system, matrix]

    ad_args = [np.stack([s[j] for s in systems]) for j in range(4)]
    ad_args += [np.stack([e[j] for e in extras]) for j in range(3)]
    grads = grad_batch(*ad_args)
    for s in range(len(systems)):
        for j in range(4):
            ad = float(np.sum(grads[j][s] * tangents[s][j]))
            # Truncation ~h^4 plus noise ~1e-12 / h; derivatives are O(1e-3..10).
            assert abs(ad - fd[s, j]) <= 1e-7 * max(abs(ad), 1e-2), (s, "ABQR"[j], ad, fd[s, j])
            assert np.isfinite(ad)


def test_gradient_check_grads():
    """``jax.test_util.check_grads`` (reverse mode) on a well-conditioned random 4x1 system;
    Q and R symmetrized inside so random tangents stay in the valid set."""
    rng = np.random.default_rng(3)
    A, B, Q, R, _ = random_system(rng, 4, 1)

    def f(A, B, Q, R):
        return solve_care(A, B, 0.5 * (Q + Q.T), 0.5 * (R + R.T), check=False).P

    assert np.linalg.cond(scipy_care(A, B, Q, R)) < 1e3
    # Central differences with eps = 1e-5: O(eps^2) truncation, ~1e-11 noise.
    check_grads(f, (A, B, Q, R), order=1, modes=("rev",), eps=1e-5, atol=1e-7, rtol=1e-7)


def test_implicit_gradient_matches_unrolled_newton_kleinman(paper):
    """The custom_vjp (one adjoint Lyapunov solve) vs reverse-mode AD through 6 unrolled
    Newton-Kleinman steps started from scipy's solution scaled by 1 + 1e-3 (stabilizing: LQR's
    gain margin is infinite upwards)."""
    rng = np.random.default_rng(11)
    systems = [small_random_system(seed=4), paper[("default", "fig4", 1)],
               paper[("symmetric", "fig5", 0)], paper[("default", "fig5", 0)]]
    extras, starts = [], []
    for A, B, Q, R in systems:
        P_ref = scipy_care(A, B, Q, R)
        extras.append(objective_weights(rng, P_ref))
        starts.append((1 + 1e-3) * P_ref)

    def unrolled_objective(A, B, Q, R, M, W, scale, P0):
        P = unrolled_newton_kleinman(A, B, Q, R, P0)
        return jnp.log(jnp.trace(M @ P)) + jnp.sum(W * P) / scale

    unrolled_grad = jax.jit(jax.grad(unrolled_objective, argnums=(0, 1, 2, 3)))
    unrolled_P = jax.jit(unrolled_newton_kleinman)
    ad_args = [np.stack([s[j] for s in systems]) for j in range(4)]
    ad_args += [np.stack([e[j] for e in extras]) for j in range(3)]
    implicit = grad_batch(*ad_args)
    for s, ((A, B, Q, R), extra, P0) in enumerate(zip(systems, extras, starts, strict=True)):
        # Converged (to ~cond(P) eps: 1e-11 at Fig. 4) from a 1e-3 start.
        assert rel(unrolled_P(A, B, Q, R, P0), scipy_care(A, B, Q, R)) < 1e-9
        unrolled = unrolled_grad(A, B, Q, R, *extra, P0)
        # Q is symmetric, so only the symmetric part of dL/dQ is defined (the unrolled path
        # symmetrizes P and returns a symmetric dL/dQ; the custom_vjp passes the asymmetric
        # cotangent of <W, P> straight into the adjoint Lyapunov solve). dL/dA, dB, dR are
        # unaffected: they see Y only through Y + Y^T.
        # Compared as log-sensitivities theta o dL/dtheta, on the scale of the largest one:
        # at Fig. 4, dL/dR is ~1e-4 of the rest and the unrolled Kronecker path (cond ~1e7)
        # carries it to only ~1e-6 relative. Measured: <= 5e-9 at Fig. 4 (system 1), <= 2e-13
        # on the others.
        tol = 1e-7 if s == 1 else 1e-11
        sens = lambda g, j, X: sym(g) * X if j == 2 else g * X  # noqa: E731
        thetas = (A, B, Q, R)
        got = [sens(implicit[j][s], j, thetas[j]) for j in range(4)]
        expected = [sens(np.asarray(unrolled[j]), j, thetas[j]) for j in range(4)]
        scale = max(np.abs(e).max() for e in expected)
        for j in range(4):
            err = np.abs(got[j] - expected[j]).max() / scale
            assert err < tol, (s, "ABQR"[j], err)


# ----------------------------------------------------------------------------- 5. vmap, jit
def test_vmap_equals_loop_and_grad_under_vmap():
    (A, B, Q, R, _), _ = random_batch(5, 4, 1, 8)
    batched = solve_batch(A, B, Q, R)
    rng = np.random.default_rng(5)
    extras = [objective_weights(rng, batched.P[k]) for k in range(8)]
    grads = grad_batch(A, B, Q, R, *(np.stack([e[j] for e in extras]) for j in range(3)))
    single_grad = jax.jit(jax.grad(objective, argnums=(0, 1, 2, 3)))
    for k in range(8):
        sol = solve_care(A[k], B[k], Q[k], R[k])
        assert int(sol.status) == batched.status[k] == CareStatus.OK
        assert int(sol.iterations) == batched.iterations[k]
        # rounding only: the batched and the single kernels sum in different orders (1.3e-13
        # seen once on a loaded machine; the solver's own accuracy is ~1e-12, D13)
        assert rel(batched.P[k], sol.P) < 1e-12
        g = single_grad(A[k], B[k], Q[k], R[k], *extras[k])
        for j in range(4):
            assert rel(grads[j][k], g[j]) < 1e-10, (k, "ABQR"[j])  # rounding only


def test_jit_does_not_retrace_on_new_values():
    traces = []

    @jax.jit
    def solve(A, B, Q, R):
        traces.append(None)  # Python side effect: runs once per trace
        return solve_care(A, B, Q, R)  # default check=True must not raise under trace

    (A, B, Q, R, _), _ = random_batch(6, 4, 1, 3)
    for k in range(3):
        P = solve(A[k], B[k], Q[k], R[k]).P
        assert rel(P, scipy_care(A[k], B[k], Q[k], R[k])) < RTOL_P
    assert len(traces) == 1


# ------------------------------------------------------------------------------ 6. failures
A_UNSTAB = np.diag([1.0, -1.0])  # unstable mode x1 ...
B_UNSTAB = np.array([[0.0], [1.0]])  # ... that the input cannot reach: not stabilizable
I2, R1 = np.eye(2), np.eye(1)
OSCILLATOR = np.array([[0.0, 1.0], [-1.0, 0.0]])  # eigenvalues +-i


def test_not_stabilizable_eager_raises():
    with pytest.raises(CareError, match="NOT_STABILIZING.*not stabilizable"):
        solve_care(A_UNSTAB, B_UNSTAB, I2, R1)


def test_not_stabilizable_under_jit_and_vmap_is_flagged():
    """Inside jit the status says why and P is NaN, never a silent NaN under an OK status; in a
    vmapped batch a failure stays in its own element."""
    sol = _jit_solve(A_UNSTAB, B_UNSTAB, I2, R1)
    assert int(sol.status) == CareStatus.NOT_STABILIZING
    assert np.all(np.isnan(sol.P))

    (A, B, Q, R, _), _ = random_batch(9, 4, 1, 6)
    A[2] = np.diag([1.0, -1.0, -2.0, -3.0])  # mode +1 unreachable from B[2]
    B[2] = np.array([[0.0], [1.0], [1.0], [1.0]])
    sols = solve_batch(A, B, Q, R)
    assert list(sols.status) == [0, 0, CareStatus.NOT_STABILIZING, 0, 0, 0]
    assert np.all(np.isnan(sols.P[2]))
    for k in (0, 1, 3, 4, 5):
        assert rel(sols.P[k], scipy_care(A[k], B[k], Q[k], R[k])) < RTOL_P


@pytest.mark.parametrize("R_bad", [np.zeros((1, 1)), -np.eye(1)])
def test_R_not_positive_definite(R_bad):
    with pytest.raises(ValueError, match="R must be positive definite"):
        solve_care(A_UNSTAB, B_UNSTAB + 1.0, I2, R_bad)
    sol = _jit_solve(A_UNSTAB, B_UNSTAB + 1.0, I2, R_bad)
    assert int(sol.status) == CareStatus.INVALID_INPUT
    assert np.all(np.isnan(sol.P))


@pytest.mark.parametrize(
    "Q_bad, message",
    [(np.array([[1.0, 2.0], [0.0, 1.0]]), "Q must be symmetric"),
     (np.diag([1.0, -1e-3]), "Q must be positive semidefinite")],
)
def test_Q_invalid(Q_bad, message):
    with pytest.raises(ValueError, match=message):
        solve_care(A_UNSTAB, B_UNSTAB + 1.0, Q_bad, R1)
    sol = _jit_solve(A_UNSTAB, B_UNSTAB + 1.0, Q_bad, R1)
    assert int(sol.status) == CareStatus.INVALID_INPUT
    assert np.all(np.isnan(sol.P))


@pytest.mark.parametrize("c, accepted", [(0.5, True), (2.0, False)])
def test_host_and_in_jit_checks_draw_the_psd_line_in_the_same_place(c, accepted):
    """Q = diag(1, -c tol): the eager host check (eigenvalues of Q + Q^T against 2 tol max|Q|)
    and the in-jit Cholesky test (D13) accept it below the tolerance and reject it above."""
    from jglocal.riccati import _input_tol

    Q = np.diag([1.0, -c * _input_tol(np.float64)])
    B = B_UNSTAB + 1.0
    sol = _jit_solve(A_UNSTAB, B, Q, R1)
    assert (int(sol.status) != CareStatus.INVALID_INPUT) == accepted
    if accepted:
        assert np.all(np.isfinite(solve_care(A_UNSTAB, B, Q, R1).P))
    else:
        with pytest.raises(ValueError, match="^solve_care: Q must be positive semidefinite$"):
            solve_care(A_UNSTAB, B, Q, R1)


@pytest.mark.parametrize("r, pattern", [
    (1e-8, None),
    (0.0, "^solve_care: R must be positive definite$"),  # the host check's, not a CareError
    (np.nan, "^solve_care: R contains non-finite"),
])
def test_single_input_R_is_checked_as_a_number(r, pattern):
    R = np.array([[r]])
    if pattern is None:
        assert np.all(np.isfinite(solve_care(A_UNSTAB, B_UNSTAB + 1.0, I2, R).P))
    else:
        with pytest.raises(ValueError, match=pattern):
            solve_care(A_UNSTAB, B_UNSTAB + 1.0, I2, R)


def test_R_not_symmetric():
    R_bad = np.array([[2.0, 1.0], [0.0, 2.0]])
    with pytest.raises(ValueError, match="R must be symmetric"):
        solve_care(A_UNSTAB, np.eye(2), I2, R_bad)


@pytest.mark.parametrize(
    "A, B, Q, R, pattern",
    [
        (np.ones((2, 3)), B_UNSTAB, I2, R1, r"A must be square"),
        (A_UNSTAB, np.ones((3, 1)), I2, R1, r"B \(3, 1\)"),  # B's rows != n: names B
        (A_UNSTAB, B_UNSTAB, I2, np.eye(2), r"R must have shape \(1, 1\)"),
        (A_UNSTAB, B_UNSTAB, np.eye(3), R1, r"Q must have shape \(2, 2\)"),
        (A_UNSTAB, np.ones(2), I2, R1, r"B must be a 2-D matrix"),
        (np.array([[np.nan, 0.0], [0.0, 1.0]]), B_UNSTAB, I2, R1, r"A contains non-finite"),
    ],
)
def test_bad_shapes_and_values_name_the_matrix(A, B, Q, R, pattern):
    with pytest.raises(ValueError, match=pattern):
        solve_care(A, B, Q, R)


def test_eager_value_checks_run_only_when_the_solve_flags_its_input(monkeypatch):
    """An eager call does not repeat the solve's in-jit input check on the host (D13 "Eager
    checks"): valid input runs no host value check; invalid input runs it once, and it names
    the matrix (here Q, indefinite)."""
    from jglocal import riccati

    calls = []
    host = riccati._check_values
    monkeypatch.setattr(riccati, "_check_values", lambda *a: (calls.append(1), host(*a)))
    A, B = np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]])  # a double integrator
    P = solve_care(A, B, I2, R1).P
    assert calls == [] and np.all(np.isfinite(np.asarray(P)))
    with pytest.raises(ValueError, match="Q must be positive semidefinite"):
        solve_care(A, B, np.diag([1.0, -1.0]), R1)
    assert calls == [1]


@pytest.mark.parametrize("B", [np.zeros((2, 1)), 1e-12 * np.ones((2, 1)), B_UNSTAB])
def test_imaginary_axis_hamiltonian_eigenvalues(B):
    """Undamped oscillator with Q = 0: its +-i modes are unobservable, so the Hamiltonian has
    eigenvalues on the imaginary axis and no stabilizing solution exists (B = 0 or 1e-12:
    not stabilizable either; B = [0, 1]: controllable, still no solution)."""
    Q0 = np.zeros((2, 2))
    with pytest.raises(CareError, match="NOT_CONVERGED"):
        solve_care(OSCILLATOR, B, Q0, R1)
    sol = _jit_solve(OSCILLATOR, B, Q0, R1)
    assert int(sol.status) == CareStatus.NOT_CONVERGED
    assert np.all(np.isnan(sol.P))


@pytest.mark.parametrize("which", [0, 1, 2, 3])
def test_non_finite_input_under_jit_is_invalid(which):
    args = [A_UNSTAB.copy(), B_UNSTAB + 1.0, I2.copy(), R1.copy()]
    args[which][0, 0] = np.nan
    sol = _jit_solve(*args)
    assert int(sol.status) == CareStatus.INVALID_INPUT
    assert np.all(np.isnan(sol.P))


def test_residual_tol_inaccurate():
    A, B, Q, R = small_random_system()
    with pytest.raises(CareError, match="INACCURATE"):
        solve_care(A, B, Q, R, residual_tol=1e-30)  # below float64 rounding: cannot pass


def test_residual_helpers_agree():
    A, B, Q, R = small_random_system()
    P = scipy_care(A, B, Q, R)
    F = np.asarray(care_residual(P, A, B, Q, R))
    assert np.linalg.norm(F) < 1e-10 * np.linalg.norm(P)
    P_off = P * (1 + 1e-6)  # residual far above rounding, so the two copies must agree
    ours = float(relative_residual(P_off, A, B, Q, R))
    reference = np_relative_residual(P_off, A, B, Q, R)
    assert reference > 1e-9
    assert abs(ours - reference) <= 1e-6 * reference
    assert float(relative_residual(2 * P, A, B, Q, R)) > 0.1  # a wrong P is seen as wrong


# ------------------------------------------------------------------------------ 7. Lyapunov
_jit_lyapunov = jax.jit(solve_lyapunov)


def random_hurwitz(rng, n):
    M = rng.standard_normal((n, n))
    return M - (np.max(np.linalg.eigvals(M).real) + rng.uniform(0.1, 1.0)) * np.eye(n)


@pytest.mark.parametrize("n", [4, 16])
def test_lyapunov_matches_scipy(n):
    rng = np.random.default_rng(n)
    for k in range(10):
        A = random_hurwitz(rng, n)
        Ch = rng.standard_normal((n, n))
        C = Ch @ Ch.T if k % 2 == 0 else Ch  # symmetric PSD and general right-hand sides
        X = np.asarray(_jit_lyapunov(A, C))
        # scipy: solve_continuous_lyapunov(a, q) solves a X + X a^H = q.
        X_ref = sl.solve_continuous_lyapunov(A.T, -C)
        assert rel(X, X_ref) < 1e-10, (n, k, rel(X, X_ref))
        res = np.linalg.norm(A.T @ X + X @ A + C)
        assert res < 1e-12 * (2 * np.linalg.norm(A) * np.linalg.norm(X) + np.linalg.norm(C))


@pytest.mark.parametrize(
    "A",
    [np.diag([0.5, -1.0, -2.0, -3.0]),  # one unstable eigenvalue
     np.diag([0.0, -1.0, -2.0, -3.0]),  # eigenvalue at 0: the equation is singular
     np.block([[OSCILLATOR, np.zeros((2, 2))], [np.zeros((2, 2)), -np.eye(2)]])],  # +-i
)
def test_lyapunov_non_hurwitz_returns_nan(A):
    X = _jit_lyapunov(A, np.eye(4))
    assert np.all(np.isnan(X))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_lyapunov_operator_map_is_the_operator(n):
    """For one problem the vech operator of ``X -> A^T X + X A`` is one product of a constant
    map with ``vec(A)`` (D13 "Direct refinement"); it must be the batch-minor operator."""
    from jglocal import _care_siso as siso

    A = np.random.default_rng(n).standard_normal((n, n))
    m = n * (n + 1) // 2
    by_map = np.asarray(siso.lyapunov_operator_map(n, jnp.float64) @ A.reshape(-1))
    direct = np.asarray(siso.lyapunov_operator(jnp.asarray(A)[..., None]))[..., 0]
    np.testing.assert_array_equal(by_map.reshape(m, m), direct)


def test_refinement_lyapunov_solves_directly_and_certifies_hurwitz():
    """The default method's Newton-Kleinman steps (D13 "Direct refinement"): for up to 5
    states in float64, ``A^T X + X A + C = 0`` solved directly (one problem: LAPACK's LU;
    batch-minor: Gauss-Jordan), equal to scipy, with the Lyapunov certificate: True exactly
    for the Hurwitz ``A``. Both layouts agree member by member."""
    from jglocal import _batchminor as bm
    from jglocal import riccati

    rng = np.random.default_rng(7)
    stable = [random_hurwitz(rng, 4) for _ in range(3)]
    unstable = [np.diag([0.5, -1.0, -2.0, -3.0]),
                np.block([[OSCILLATOR, np.zeros((2, 2))], [np.zeros((2, 2)), -np.eye(2)]]),
                np.full((4, 4), np.nan)]
    As = np.stack(stable + unstable)
    Ch = rng.standard_normal((len(As), 4, 4))
    Cs = Ch @ np.swapaxes(Ch, 1, 2)
    one = jax.jit(lambda A, C: riccati._refinement_lyapunov(A, C, 100))
    X_bm, ok_bm = jax.jit(lambda A, C: riccati._refinement_lyapunov_bm(A, C, 100))(
        bm.to_minor(jnp.asarray(As)), bm.to_minor(jnp.asarray(Cs)))
    X_bm = np.asarray(bm.to_major(X_bm))
    assert np.asarray(ok_bm).tolist() == [True] * 3 + [False] * 3
    for k, (A, C) in enumerate(zip(As, Cs, strict=True)):
        X, ok = one(A, C)
        assert bool(ok) == (k < 3), k
        if k < 3:
            X_ref = sl.solve_continuous_lyapunov(A.T, -C)
            assert rel(np.asarray(X), X_ref) < 1e-11, (k, rel(np.asarray(X), X_ref))
            assert rel(X_bm[k], X_ref) < 1e-11, (k, rel(X_bm[k], X_ref))
    # Outside its reach (more states, float32) the step keeps the sign-function solve.
    assert riccati._direct_refinement(jnp.zeros((5, 5)))
    assert not riccati._direct_refinement(jnp.zeros((6, 6)))
    assert not riccati._direct_refinement(jnp.zeros((4, 4), jnp.float32))
    A6 = random_hurwitz(rng, 6)
    X6, ok6 = one(A6, np.eye(6))
    assert bool(ok6) and rel(np.asarray(X6), sl.solve_continuous_lyapunov(A6.T, -np.eye(6))) < 1e-8


def test_lyapunov_rejects_bad_shapes():
    with pytest.raises(ValueError, match="square"):
        solve_lyapunov(np.ones((2, 3)), np.ones((2, 3)))


# -------------------------------------------------------------------------------- 8. float32
def test_float32_accurate_when_well_conditioned_and_never_silently_wrong():
    """float32 inputs (no x64 needed) on 256 random 4x1 systems. Where cond(P) < 1e3: status
    OK and relative error < 1e-3 (measured: 175 systems, max error 2.6e-5; 1e3-1e4: 45
    systems, all OK, max 9e-5). Above cond 1e4 float32 may fail (measured: 16 of 36, mostly
    NOT_STABILIZING), but loudly: a non-OK status and P all NaN. Every OK answer has a
    residual within ``residual_tol`` and is within 1e-3 of scipy below cond 1e4, within 1e-2
    above it: on 2,048 such systems (seeds 20-27) 1 to 2 OK answers above cond 1e4 lay
    between 1e-3 and 5.2e-3, from the unbatched and the batch-minor solver alike (D13)."""
    (A, B, Q, R, _), _ = random_batch(8, 4, 1, BATCH, psd_fraction=0.0)
    P_ref = np.stack([scipy_care(*s, balanced=False) for s in zip(A, B, Q, R, strict=True)])
    sol = solve_batch(*(X.astype(np.float32) for X in (A, B, Q, R)))
    assert sol.P.dtype == np.float32
    err = np.array([rel(P, P_ref[k]) if s == CareStatus.OK else np.inf
                    for k, (P, s) in enumerate(zip(sol.P, sol.status, strict=True))])
    good = np.linalg.cond(P_ref) < 1e3
    assert good.sum() > 100
    assert np.all(sol.status[good] == CareStatus.OK)
    assert np.all(err[good] < 1e-3)
    ok = sol.status == CareStatus.OK
    assert np.all(err[ok & (np.linalg.cond(P_ref) < 1e4)] < 1e-3)
    assert np.all(err[ok] < 1e-2)
    assert np.all(sol.residual[ok] <= 1e-3)
    assert np.all(np.isnan(sol.P[~ok]))

    # A small well-conditioned system, eagerly with check=True (raises on failure).
    A1 = np.array([[-1.0, 0.5, 0, 0], [0, -2, 1, 0], [0, 0, 0.5, 1], [0, 0, 0, -1]])
    B1, Q1, R1_ = np.ones((4, 1)), np.eye(4), np.eye(1)
    sol = solve_care(*(X.astype(np.float32) for X in (A1, B1, Q1, R1_)))
    assert sol.P.dtype == jnp.float32
    assert rel(sol.P, scipy_care(A1, B1, Q1, R1_)) < 1e-3


def test_float32_not_accurate_at_paper_weights(paper):
    """D13: float32 is not enough at the paper's weights. Measured: at Fig. 4
    (Q = 1e6 / 1e7 I, cond(P) ~ 2e7-5e7) every wheel reports NOT_CONVERGED, so the failure
    is loud (P NaN; eager calls raise CareError). At Fig. 5 the odd wheels still solve
    (error ~1e-5) while the even wheels report INACCURATE or NOT_STABILIZING."""
    labels = list(paper)
    A, B, Q, R = (np.stack([paper[k][j] for k in labels]).astype(np.float32) for j in range(4))
    sol = solve_batch(A, B, Q, R)
    fig4 = np.array([k[1] == "fig4" for k in labels])
    assert np.all(sol.status[fig4] != CareStatus.OK)
    ok = sol.status == CareStatus.OK
    assert np.all(np.isnan(sol.P[~ok]))
    for k in np.flatnonzero(ok):  # whatever float32 accepts is accurate
        assert rel(sol.P[k], scipy_care(*paper[labels[k]])) < 1e-3, labels[k]
    with pytest.raises(CareError):
        solve_care(A[1], B[1], Q[1], R[1])


# ------------------------------------------------------- regressions (found by this suite)
def test_float32_rank_deficient_Q_accepted():
    """PSD/symmetry tolerances follow the dtype: a rank-1 float32 Q is accepted."""
    rng = np.random.default_rng(3)
    A = -np.eye(4) + 0.3 * rng.standard_normal((4, 4))
    B = rng.standard_normal((4, 1))
    c = rng.standard_normal((1, 4))
    Q = c.T @ c
    Q = 0.5 * (Q + Q.T)
    args = [X.astype(np.float32) for X in (A, B, Q, np.eye(1))]
    sol = solve_care(*args)
    assert rel(sol.P, scipy_care(A, B, Q, np.eye(1))) < 1e-3


def test_grad_wrt_Q_is_symmetric():
    """The VJP symmetrizes the cotangent (the forward returns sym(P)), so dL/dQ is symmetric."""
    A, B, Q, R = small_random_system(seed=4)
    M, W, scale = objective_weights(np.random.default_rng(0), scipy_care(A, B, Q, R))
    gQ = grad_batch(*(X[None] for X in (A, B, Q, R, M, W, np.asarray(scale))))[2][0]
    assert np.max(np.abs(gQ - gQ.T)) <= 1e-12 * np.max(np.abs(gQ))


def test_forward_mode_is_refused():
    """Reverse mode only (custom_vjp): forward mode fails loudly rather than silently
    differentiating through the iterations."""
    A, B, Q, R = small_random_system()
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jacfwd(lambda Q: solve_care(A, B, Q, R, check=False).P)(Q)
