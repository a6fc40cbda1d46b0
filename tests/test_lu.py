"""The LU helpers behind the Rosenbrock step and the one-problem CARE (jglocal._lu, D14):
the permutation built once per factorization gives JAX's own solves, to the last bit."""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import jax.scipy.linalg as jsl  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from jglocal import _lu  # noqa: E402


def matrices(n, count, seed=0):
    """Random matrices whose LU needs row swaps: a small leading diagonal forces a pivot in
    every column, and a reversed identity moves every row."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((count, n, n))
    A[:, np.arange(n), np.arange(n)] *= 1e-3
    A[0] = np.eye(n)[::-1] + 1e-3 * A[0]
    return jnp.asarray(A)


@pytest.mark.parametrize("n", [1, 4, 8, 14])
def test_solves_equal_jax_lu_solve_bit_for_bit(n):
    A = matrices(n, 16, seed=n)
    rng = np.random.default_rng(100 + n)
    b, B = jnp.asarray(rng.standard_normal((16, n))), jnp.asarray(rng.standard_normal((16, n, 3)))
    factor = jax.jit(jax.vmap(_lu.lu_factor))
    lu, perm, inv = factor(A)
    lu_ref, piv = jax.vmap(jsl.lu_factor)(A)
    np.testing.assert_array_equal(lu, lu_ref)
    # the permutation: A[perm] = L U, and inv inverts it
    L = jnp.tril(lu, -1) + jnp.eye(n)
    U = jnp.triu(lu)
    np.testing.assert_allclose(jnp.take_along_axis(A, perm[:, :, None], axis=1), L @ U,
                               rtol=0, atol=1e-12 * float(jnp.max(jnp.abs(A))))
    np.testing.assert_array_equal(jnp.take_along_axis(perm, inv, axis=1),
                                  np.broadcast_to(np.arange(n), (16, n)))
    if n > 1:
        assert np.any(np.asarray(perm) != np.arange(n))  # pivoting really happened
    for trans in (0, 1):
        for rhs in (b, B):
            solve = jax.vmap(lambda f0, f1, f2, r, t=trans: _lu.lu_solve((f0, f1, f2), r, t))
            ours = jax.jit(solve)(lu, perm, inv, rhs)
            ref = jax.vmap(lambda f0, f1, r, t=trans: jsl.lu_solve((f0, f1), r, trans=t))(
                lu_ref, piv, rhs)
            np.testing.assert_array_equal(ours, ref)


def test_gradient_through_factor_and_solves_matches_solve():
    A = matrices(6, 1, seed=3)[0] + 2 * jnp.eye(6)
    b = jnp.arange(1.0, 7.0)

    def ours(A, b):
        f = _lu.lu_factor(A)
        return jnp.sum(jnp.sin(_lu.lu_solve(f, b) + _lu.lu_solve(f, b, trans=1)))

    def ref(A, b):
        return jnp.sum(jnp.sin(jnp.linalg.solve(A, b) + jnp.linalg.solve(A.T, b)))

    for i in (0, 1):
        np.testing.assert_allclose(jax.grad(ours, argnums=i)(A, b), jax.grad(ref, argnums=i)(A, b),
                                   rtol=1e-11, atol=1e-13)


def test_bad_trans_is_refused():
    with pytest.raises(ValueError, match="trans"):
        _lu.lu_solve(_lu.lu_factor(jnp.eye(2)), jnp.ones(2), trans=2)
