"""LU factorization with the row permutation built once per factorization (D14).

``jax.scipy.linalg.lu_solve`` turns LAPACK's pivots into a permutation in every call, with a
``while`` loop of ``n`` row swaps. On CPU each trip of that loop is a handful of tiny
kernels (a microsecond or two each, whatever the batch), so for the vehicle's 14 x 14
Rosenbrock matrices the two loops of a step cost about eight times its LU factorization
(profiled in one forward pass of the vehicle objective: 0.64 of 1.77 s of kernel time).
Here the permutation and its inverse are built once, from the pivots, by ``n`` unrolled
elementwise steps that XLA fuses into one kernel, and each solve applies one with a gather.
The triangular solves, and so the results, are JAX's own (equal to the last bit).

Pure, jittable, vmappable and differentiable (the factorization by JAX's own rule).
"""

from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array
from jax.lax import linalg as lax_linalg


def _follow(piv: Array, order) -> Array:
    """Where each index ends after LAPACK's row swaps (row i with row piv[i], i = 0, 1, ...),
    followed in ``order``: elementwise over the index vector, so XLA fuses the ``n`` steps."""
    pos = jnp.arange(piv.shape[-1], dtype=piv.dtype)
    for i in order:
        p = piv[i]
        pos = jnp.where(pos == i, p, jnp.where(pos == p, i, pos))
    return pos


def lu_factor(A: Array) -> tuple[Array, Array, Array]:
    """``(lu, perm, inv)`` with ``A[perm] = L U`` (``L`` unit lower, ``U`` upper, packed in
    ``lu``) and ``inv`` the inverse permutation."""
    lu, piv = jsl.lu_factor(A)
    n = A.shape[-1]
    # perm[k]: the row that ends in position k, found by following position k back through
    # the swaps; inv[k]: where row k ends, following it forwards.
    return lu, _follow(piv, range(n - 1, -1, -1)), _follow(piv, range(n))


def lu_solve(factors: tuple[Array, Array], b: Array, trans: int = 0) -> Array:
    """``A^{-1} b`` (``trans=0``) or ``A^{-T} b`` (``trans=1``) from :func:`lu_factor`;
    ``b`` is a vector ``[n]`` or a matrix ``[n, k]``."""
    lu, perm, inv = factors
    x = b[:, None] if b.ndim == 1 else b
    if trans == 0:
        x = x[perm]
        x = lax_linalg.triangular_solve(lu, x, left_side=True, lower=True, unit_diagonal=True)
        x = lax_linalg.triangular_solve(lu, x, left_side=True, lower=False)
    elif trans == 1:
        x = lax_linalg.triangular_solve(lu, x, left_side=True, lower=False, transpose_a=True)
        x = lax_linalg.triangular_solve(lu, x, left_side=True, lower=True, transpose_a=True,
                                        unit_diagonal=True)
        x = x[inv]
    else:
        raise ValueError(f"lu_solve: trans must be 0 or 1, got {trans}")
    return x[:, 0] if b.ndim == 1 else x
