"""Small dense matrices in batch-minor layout: ``[rows, cols, batch]``.

XLA on CPU runs a batch of small matrix products or LU factorizations (the layout ``vmap``
gives, ``[batch, rows, cols]``) as one small kernel per matrix: for the 4 x 4 and 8 x 8
matrices of the wheel Riccati equations that is microseconds per matrix, almost all of it
overhead. With the batch in the last axis every operation below is an elementwise vector
operation over the batch, unrolled over the (static, small) matrix dimensions, and XLA fuses
them into a few loops: an 8 x 8 product is ~0.08 us per matrix against ~0.1-0.2 us batched,
an 8 x 8 inverse with partial pivoting ~0.7-1.0 us against LAPACK's ~1.5 us (D13, "batch-minor").

Everything here is pure and jittable; shapes are static. Dimensions are unrolled in Python,
so these are for small matrices only (n up to ~16).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array


def to_minor(X: Array) -> Array:
    """``[batch, ...] -> [..., batch]``."""
    return jnp.moveaxis(X, 0, -1)


def to_major(X: Array) -> Array:
    """``[..., batch] -> [batch, ...]``."""
    return jnp.moveaxis(X, -1, 0)


def eye(n: int, like: Array) -> Array:
    """``I_n`` broadcast over the batch of ``like`` (``[n, n, batch]``)."""
    return jnp.broadcast_to(jnp.eye(n, dtype=like.dtype)[:, :, None], (n, n, like.shape[-1]))


def tr(X: Array) -> Array:
    """Transpose of each matrix."""
    return jnp.swapaxes(X, 0, 1)


def mm(X: Array, Y: Array) -> Array:
    """``X @ Y`` per batch member, ``[r, k, b] x [k, c, b] -> [r, c, b]``, unrolled over ``k``
    (a sum of outer products: one fused loop, where a reduction over a leading axis is not)."""
    out = X[:, 0, None, :] * Y[None, 0, :, :]
    for k in range(1, X.shape[1]):
        out = out + X[:, k, None, :] * Y[None, k, :, :]
    return out


def _sum0(X: Array) -> Array:
    out = X[0]
    for i in range(1, X.shape[0]):
        out = out + X[i]
    return out


def _max0(X: Array) -> Array:
    out = X[0]
    for i in range(1, X.shape[0]):
        out = jnp.maximum(out, X[i])
    return out


def max_abs(X: Array) -> Array:
    """``max |X_ij|`` per batch member (NaN if any entry is NaN)."""
    return _max0(_max0(jnp.abs(X)))


def all_finite(X: Array) -> Array:
    """Every entry finite, per batch member."""
    return jnp.all(jnp.isfinite(X.reshape(-1, X.shape[-1])), axis=0)


def norm1(X: Array) -> Array:
    """Matrix 1-norm (largest column sum of magnitudes) per batch member."""
    return _max0(_sum0(jnp.abs(X)))


def norm_fro(X: Array) -> Array:
    """Frobenius norm per batch member."""
    return jnp.sqrt(_sum0(_sum0(X * X)))


def gauss_jordan(M: Array, rhs: Array) -> tuple[Array, Array]:
    """``M^{-1} rhs`` and ``log |det M|`` by Gauss-Jordan elimination with partial pivoting.

    ``M: [n, n, b]``, ``rhs: [n, c, b]``. Rows are never swapped: at column ``k`` the row of
    largest magnitude among those not yet used is gathered as the pivot row, and every other
    row is eliminated against it; the solution's row ``k`` is read, at the end, from the row
    that held column ``k``'s pivot. A singular or non-finite ``M`` gives non-finite output.
    """
    n = M.shape[0]
    A = jnp.concatenate([M, rhs], axis=1)
    used = jnp.zeros((n, M.shape[-1]), bool)
    rows = jnp.arange(n)[:, None]
    logdet = jnp.zeros(M.shape[-1], M.dtype)
    pivots = []
    for k in range(n):
        candidates = jnp.where(used, -1.0, jnp.abs(A[:, k, :]))
        p = jnp.argmax(candidates, axis=0)
        onehot = rows == p[None, :]
        pivot_row = jnp.take_along_axis(A, p[None, None, :], axis=0)[0]
        pk = pivot_row[k]
        logdet = logdet + jnp.log(jnp.abs(pk))
        pivot_row = pivot_row / pk[None, :]
        # Eliminate, and put the normalized pivot row in its place. Blending with a 0/1 mask
        # is exact, and XLA on CPU runs it twice as fast as `jnp.where` here.
        mask = onehot[:, None, :].astype(A.dtype)
        A = (A - A[:, k, None, :] * pivot_row[None]) * (1 - mask) + mask * pivot_row[None]
        used = used | onehot
        pivots.append(p)
    order = jnp.stack(pivots)  # [n, b]: the row holding column k's pivot
    X = jnp.take_along_axis(A[:, n:, :], order[:, None, :], axis=0)
    return X, logdet


def inverse_and_logdet(M: Array) -> tuple[Array, Array]:
    """``M^{-1}`` and ``log |det M|`` by in-place Gauss-Jordan exchanges with partial pivoting.

    With ``y = M x``, exchanging at ``(r, k)`` makes row ``r`` give ``x_k`` and column ``k`` take
    ``y_r``: ``B[r, k] = 1 / p``, ``B[r, j] = -B[r, j] / p``, ``B[i, k] = B[i, k] / p`` and
    ``B[i, j] -= B[i, k] B[r, j] / p`` elsewhere, ``p = B[r, k]``. One exchange per column, at
    the unused row of largest magnitude in it (the pivots :func:`gauss_jordan` takes), leaves
    ``B[r_k, k'] = M^{-1}[k, r_k']``: a row gather and a column gather undo the relabelling.
    Each step updates ``n x n`` entries where elimination against an appended identity updates
    ``n x 2n``: an 8 x 8 inverse in ~1.0 us per matrix against ~1.5 (D13). A singular or
    non-finite ``M`` gives non-finite output.
    """
    n, b = M.shape[0], M.shape[-1]
    B = M
    used = jnp.zeros((n, b), bool)
    rows = jnp.arange(n)[:, None]
    logdet = jnp.zeros(b, M.dtype)
    pivots = []
    for k in range(n):
        col = B[:, k, :]
        p = jnp.argmax(jnp.where(used, -1.0, jnp.abs(col)), axis=0)
        onehot = rows == p[None, :]
        pivot_row = jnp.take_along_axis(B, p[None, None, :], axis=0)[0]
        pk = pivot_row[k]
        logdet = logdet + jnp.log(jnp.abs(pk))
        inv_pk = 1.0 / pk
        scaled = pivot_row * inv_pk[None, :]
        B = (B - col[:, None, :] * scaled[None]).at[:, k, :].set(col * inv_pk[None, :])
        # Row r, blended in with a 0/1 mask (exact; faster than `jnp.where` on XLA CPU).
        mask = onehot[:, None, :].astype(M.dtype)
        B = B * (1 - mask) + mask * (-scaled).at[k].set(inv_pk)[None]
        used = used | onehot
        pivots.append(p)
    order = jnp.stack(pivots)  # [n, b]: r_k, the row that took column k's pivot
    X = jnp.take_along_axis(B, order[:, None, :], axis=0)  # X[k, k'] = M^{-1}[k, r_k']
    slots = jnp.arange(n)
    where_from = jnp.sum(slots[:, None, None] * (order[:, None, :] == slots[None, :, None]),
                         axis=0)  # [n, b]: the k' with r_k' = m
    return jnp.take_along_axis(X, where_from[None, :, :], axis=1), logdet


def solve(M: Array, rhs: Array) -> Array:
    """``M^{-1} rhs`` (:func:`gauss_jordan`)."""
    return gauss_jordan(M, rhs)[0]


def cholesky_ok(M: Array) -> Array:
    """The Cholesky factorization of each (symmetric) ``M`` succeeds: finite with a positive
    diagonal, the test ``jnp.linalg.cholesky`` gives (unrolled: ``n^3 / 6`` vector ops)."""
    n = M.shape[0]
    L = [[None] * n for _ in range(n)]
    ok = jnp.ones(M.shape[-1], bool)
    for j in range(n):
        d = M[j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        ok = ok & (d > 0)  # False for NaN
        L[j][j] = jnp.sqrt(jnp.where(d > 0, d, 1.0))
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s = s - L[i][k] * L[j][k]
            L[i][j] = s / L[j][j]
    return ok


def solve_rolled(M: Array, rhs: Array) -> Array:
    """:func:`solve` with the elimination as a loop over pivot columns instead of unrolled.

    The same pivots and arithmetic (bit for bit), one loop trip per column. For a batch of
    one, where each unrolled step is a few kernel dispatches, it is the faster form (the
    single-input CARE path's 10 x 10 Lyapunov system: 76 -> 36 us; compile 0.47 -> 0.18 s);
    over a batch of 1,024 it is 2x slower than :func:`solve` (D13).
    """
    n, b = M.shape[0], M.shape[-1]
    rows = jnp.arange(n)[:, None]

    def body(k, state):
        A, used, order = state
        col = jax.lax.dynamic_index_in_dim(A, k, axis=1, keepdims=False)  # [n, b]
        p = jnp.argmax(jnp.where(used, -1.0, jnp.abs(col)), axis=0)
        onehot = rows == p[None, :]
        pivot_row = jnp.take_along_axis(A, p[None, None, :], axis=0)[0]
        pivot_row = pivot_row / jax.lax.dynamic_index_in_dim(pivot_row, k, axis=0,
                                                            keepdims=False)[None, :]
        mask = onehot[:, None, :].astype(A.dtype)
        A = (A - col[:, None, :] * pivot_row[None]) * (1 - mask) + mask * pivot_row[None]
        return A, used | onehot, jax.lax.dynamic_update_index_in_dim(
            order, p.astype(order.dtype), k, axis=0)

    A, _, order = jax.lax.fori_loop(
        0, n, body, (jnp.concatenate([M, rhs], axis=1), jnp.zeros((n, b), bool),
                     jnp.zeros((n, b), jnp.int32)))
    return jnp.take_along_axis(A[:, n:, :], order[:, None, :], axis=0)
