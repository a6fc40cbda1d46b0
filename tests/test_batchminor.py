"""Batch-minor small-matrix kernels (jglocal._batchminor) and the batched CARE built on them
(docs/design.md#D13, "batch-minor").

Oracles: numpy's solve, slogdet and Cholesky per matrix; the unbatched solver (the code that
runs outside ``vmap``) for the batched one.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jglocal import _batchminor as bm
from jglocal import riccati
from jglocal.riccati import CareStatus, solve_care

jax.config.update("jax_enable_x64", True)


def minor(X):
    return jnp.asarray(np.moveaxis(X, 0, -1))


def major(X):
    return np.moveaxis(np.asarray(X), -1, 0)


def hard_matrices(rng, n, count):
    """Random matrices, plus ones that need pivoting: a zero (1,1) entry, a permutation, a
    tiny leading entry, and a badly scaled one."""
    M = rng.standard_normal((count, n, n))
    M[0, 0, 0] = 0.0
    M[1] = np.eye(n)[rng.permutation(n)]
    M[2, 0, 0] = 1e-14
    M[3] = np.diag(10.0 ** rng.uniform(-6, 6, n)) @ M[3]
    return M


@pytest.mark.parametrize("n", [2, 4, 8])
def test_gauss_jordan_matches_numpy(n):
    rng = np.random.default_rng(n)
    M = hard_matrices(rng, n, 64)
    rhs = rng.standard_normal((64, n, 3))
    X, logdet = jax.jit(bm.gauss_jordan)(minor(M), minor(rhs))
    X_ref = np.linalg.solve(M, rhs)
    cond = np.linalg.cond(M)
    err = np.abs(major(X) - X_ref).max(axis=(1, 2)) / np.abs(X_ref).max(axis=(1, 2))
    # Backward stable like LU with partial pivoting: forward error within cond * eps * n.
    assert np.all(err <= 10 * n * cond * np.finfo(float).eps), err.max()
    _, ld_ref = np.linalg.slogdet(M)
    np.testing.assert_allclose(np.asarray(logdet), ld_ref, rtol=0, atol=1e-10 * n)
    inv, _ = jax.jit(bm.inverse_and_logdet)(minor(M))
    assert np.abs(major(inv) @ M - np.eye(n)).max(axis=(1, 2)).max() < 1e-8


@pytest.mark.parametrize("n", [1, 3, 4, 8])
def test_exchange_inverse_matches_numpy_and_elimination(n):
    # inverse_and_logdet works in place (Gauss-Jordan exchanges) and undoes its row and
    # column relabelling at the end: the pivoting cases of hard_matrices exercise both.
    rng = np.random.default_rng(10 + n)
    M = hard_matrices(rng, n, 64) if n > 1 else rng.standard_normal((64, 1, 1))
    inv, logdet = jax.jit(bm.inverse_and_logdet)(minor(M))
    ref = np.linalg.inv(M)
    cond = np.linalg.cond(M)
    err = np.abs(major(inv) - ref).max(axis=(1, 2)) / np.abs(ref).max(axis=(1, 2))
    assert np.all(err <= 10 * n * cond * np.finfo(float).eps), err.max()
    np.testing.assert_allclose(np.asarray(logdet), np.linalg.slogdet(M)[1], rtol=0,
                               atol=1e-10 * n)
    # The same pivots as elimination against an appended identity, so the same answer to
    # rounding (it is the same arithmetic, stored in half the space).
    X, ld = jax.jit(bm.gauss_jordan)(minor(M), minor(np.broadcast_to(np.eye(n), M.shape)))
    np.testing.assert_allclose(major(inv), major(X), rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    np.testing.assert_allclose(np.asarray(logdet), np.asarray(ld), rtol=0, atol=1e-13)


@pytest.mark.parametrize("n", [4, 10])
def test_rolled_elimination_is_the_unrolled_one_bit_for_bit(n):
    """solve_rolled (a loop over pivot columns, for batches of one) takes the pivots and the
    arithmetic of the unrolled solve, so a looped and a vmapped single-input CARE agree: on a
    batch and on each member alone, the same bits."""
    rng = np.random.default_rng(20 + n)
    M = hard_matrices(rng, n, 32)
    rhs = rng.standard_normal((32, n, 2))
    unrolled = np.asarray(jax.jit(bm.solve)(minor(M), minor(rhs)))
    np.testing.assert_array_equal(np.asarray(jax.jit(bm.solve_rolled)(minor(M), minor(rhs))),
                                  unrolled)
    one = jax.jit(bm.solve_rolled)
    for j in range(0, 32, 7):
        np.testing.assert_array_equal(np.asarray(one(minor(M[j:j + 1]), minor(rhs[j:j + 1]))),
                                      unrolled[..., j:j + 1])


def test_gauss_jordan_singular_or_nan_is_not_finite():
    M = np.stack([np.ones((4, 4)), np.full((4, 4), np.nan), np.eye(4)])
    X, _ = jax.jit(bm.inverse_and_logdet)(minor(M))
    finite = np.asarray(bm.all_finite(X))
    assert finite.tolist() == [False, False, True]
    np.testing.assert_array_equal(major(X)[2], np.eye(4))


def test_products_norms_and_cholesky_match_numpy():
    rng = np.random.default_rng(3)
    X, Y = rng.standard_normal((2, 32, 5, 5))
    Z = rng.standard_normal((32, 5, 2))
    np.testing.assert_allclose(major(bm.mm(minor(X), minor(Z))), X @ Z, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(major(bm.tr(minor(X))), np.swapaxes(X, 1, 2))
    np.testing.assert_allclose(bm.norm1(minor(X)), np.linalg.norm(X, 1, axis=(1, 2)), rtol=1e-14)
    np.testing.assert_allclose(bm.norm_fro(minor(X)), np.linalg.norm(X, axis=(1, 2)),
                               rtol=1e-14)
    np.testing.assert_array_equal(bm.max_abs(minor(X)), np.abs(X).max(axis=(1, 2)))

    S = X @ np.swapaxes(X, 1, 2)  # PD
    S[1] = np.diag([1.0, 1, 1, 1, 0])  # PSD, singular
    S[2] = np.diag([1.0, 1, -1e-9, 1, 1])  # indefinite
    S[3, 2, 3] = S[3, 3, 2] = np.nan
    S[4] = -Y[4] @ Y[4].T  # negative definite
    expected = []
    for M in S:
        try:
            L = np.linalg.cholesky(M)
            expected.append(bool(np.all(np.isfinite(L)) and np.all(np.diag(L) > 0)))
        except np.linalg.LinAlgError:
            expected.append(False)
    assert expected[:5] == [True, False, False, False, False]
    assert np.asarray(bm.cholesky_ok(minor(S))).tolist() == expected


def wheel_problems(count, seed=0):
    """Wheel-like 4 x 1 problems (the tuner's kind, with Q and R varied) and two failures:
    one not stabilizable, one with R < 0."""
    rng = np.random.default_rng(seed)
    A = -np.abs(rng.standard_normal((count, 4, 4))) * np.eye(4) + 0.3 * rng.standard_normal(
        (count, 4, 4))
    B = rng.standard_normal((count, 4, 1))
    Q = np.einsum("bi,ij->bij", 10.0 ** rng.uniform(0, 5, (count, 4)), np.eye(4))
    R = 10.0 ** rng.uniform(0, 2, (count, 1, 1))
    A[0] = np.diag([1.0, -1, -1, -1])  # unstable mode the input cannot reach
    B[0] = np.array([[0.0], [1], [1], [1]])
    R[1] = -1.0
    return A, B, Q, R


_flat = jax.jit(jax.vmap(lambda a, b, q, r: solve_care(a, b, q, r, check=False)))


def _looped(A, B, Q, R):
    single = jax.jit(lambda a, b, q, r: solve_care(a, b, q, r, check=False))
    return [single(*(x[k] for x in (A, B, Q, R))) for k in range(len(A))]


def test_batched_solve_equals_unbatched_solve_member_by_member():
    A, B, Q, R = wheel_problems(24)
    batched = _flat(A, B, Q, R)
    looped = _looped(A, B, Q, R)
    status = np.asarray(batched.status)
    assert status[0] in (CareStatus.NOT_CONVERGED, CareStatus.NOT_STABILIZING)
    assert status[1] == CareStatus.INVALID_INPUT
    assert np.all(status[2:] == CareStatus.OK)
    for k, sol in enumerate(looped):
        assert int(sol.status) == status[k]
        if status[k] == CareStatus.OK:
            assert int(sol.iterations) == int(batched.iterations[k])
            P = np.asarray(sol.P)
            assert np.abs(np.asarray(batched.P[k]) - P).max() / np.abs(P).max() < 1e-13
        else:
            assert np.all(np.isnan(np.asarray(batched.P[k])))


def test_nested_vmap_and_unbatched_arguments_fold_into_one_batch():
    """Scenarios x wheels (the tuner's nesting), with Q shared by all (in_axes None): the
    inner rule broadcasts it, the outer rule folds the scenario axis into the batch. (24
    problems, as every ``_flat`` call in this file: one compiled program for all.)"""
    A, B, _, R = wheel_problems(26, seed=1)
    A, B, R = (x[2:].reshape((12, 2) + x.shape[1:]) for x in (A, B, R))
    Q = np.diag([1e5, 1e5, 10.0, 10.0])
    inner = jax.vmap(lambda a, b, q, r: solve_care(a, b, q, r, check=False),
                     in_axes=(0, 0, None, 0))
    nested = jax.jit(jax.vmap(inner, in_axes=(0, 0, None, 0)))(A, B, Q, R)
    assert nested.P.shape == (12, 2, 4, 4) and nested.status.shape == (12, 2)
    assert np.all(np.asarray(nested.status) == CareStatus.OK)
    flat = _flat(*(x.reshape((24,) + x.shape[2:]) for x in (A, B)),
                 np.broadcast_to(Q, (24, 4, 4)), R.reshape(24, 1, 1))
    np.testing.assert_array_equal(np.asarray(nested.status).ravel(), np.asarray(flat.status))
    np.testing.assert_allclose(np.asarray(nested.P).reshape(24, 4, 4), np.asarray(flat.P),
                               rtol=1e-13, atol=0)


def test_chunked_batch_equals_one_batch(monkeypatch):
    """Chunks of at most 8 over 30 problems (4 chunks of 8, the last padded by 2) give each
    problem its own answer: the first 24 as in one batch of 24, the 6 repeated ones alike."""
    A, B, Q, R = wheel_problems(24, seed=2)
    whole = _flat(A, B, Q, R)
    more = [jnp.concatenate([x, x[:6]]) for x in (A, B, Q, R)]
    monkeypatch.setattr(riccati, "_CPU_CHUNK", 8)

    def solve(a, b, q, r):
        return solve_care(a, b, q, r, check=False)

    # The chunk size is read when the batching rule is traced, and JAX caches batched traces
    # by batch size: a batch of 30 is traced here with chunks of 8 unless some earlier trace
    # of that size is reused, which this assertion would catch (a lax.map is a scan).
    assert "scan[" in str(jax.make_jaxpr(jax.vmap(solve))(*more))
    chunked = jax.jit(jax.vmap(solve))(*more)
    for part, ref in ((slice(0, 24), slice(0, 24)), (slice(24, 30), slice(0, 6))):
        np.testing.assert_array_equal(np.asarray(chunked.status[part]),
                                      np.asarray(whole.status[ref]))
        np.testing.assert_array_equal(np.asarray(chunked.iterations[part]),
                                      np.asarray(whole.iterations[ref]))
        np.testing.assert_allclose(np.asarray(chunked.P[part]), np.asarray(whole.P[ref]),
                                   rtol=1e-13, atol=0)


def test_gradient_under_nested_vmap_equals_unbatched_gradient():
    """The backward pass's Lyapunov solve runs batch-minor under vmap too."""
    A, B, Q, R = wheel_problems(8, seed=3)
    A, B, Q, R = (x[2:] for x in (A, B, Q, R))
    rng = np.random.default_rng(4)
    W = rng.standard_normal((6, 4, 4))

    def loss(a, b, q, r, w):
        return jnp.sum(w * solve_care(a, b, q, r, check=False).P) / 1e3

    g = jax.grad(loss, argnums=(0, 1, 2, 3))
    nested = jax.jit(jax.vmap(jax.vmap(g)))(*(x.reshape((3, 2) + x.shape[1:])
                                              for x in (A, B, Q, R, W)))
    single = jax.jit(g)
    for k in range(6):
        ref = single(A[k], B[k], Q[k], R[k], W[k])
        for j in range(4):
            got = np.asarray(nested[j]).reshape((6,) + ref[j].shape)[k]
            assert np.abs(got - ref[j]).max() <= 1e-10 * np.abs(ref[j]).max(), (k, "ABQR"[j])
