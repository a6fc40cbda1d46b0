"""Jacobian linearization of the wheel network (D2): eq. (4) -> eqs. (5)-(6).

Everything here is ``jax.jacfwd`` of :mod:`jglocal.wheel`'s vector field at an operating
point; no matrix is typed by hand (the analytic matrices of D11 are the test oracle).

The network matrix is assembled as D3 reads eq. (6)::

    A_net = blkdiag(a_1, ..., a_N) + A_c,    A_c = [Gamma_ij a_ij]_{i,j},    B = blkdiag(b_i)

with ``a_i`` the Jacobian of wheel i's field in its own state, ``a_ij`` the Jacobian in the
aggregate ``sum_j Gamma_ij x_j`` (it depends on the receiving wheel only, D1) and ``b_i`` the
Jacobian in the torque.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jglocal.params import N_INPUTS, N_STATES, Plant, check_plant, is_concrete, singular_heading
from jglocal.wheel import network_field, wheel_fields_split

__all__ = ["LinearNetwork", "linearize", "block_diag", "assemble_coupling"]


class LinearNetwork(NamedTuple):
    """Linearized network (eqs. 5-6) at an operating point.

    a: ``[N, 4, 4]`` local blocks ``a_i``; b: ``[N, 4, 1]`` input blocks ``b_i``;
    a_c: ``[N, 4, 4]`` interconnection blocks ``a_ij`` (receiving wheel i);
    f: ``[N, 4]`` the field at ``x = 0, u = 0`` (eq. 4's ``f_i`` plus coupling of nothing);
    A_net: ``[4N, 4N]``; A_c: ``[4N, 4N]``; B: ``[4N, N]``;
    op_ok: scalar bool, False at a singular operating point (the in-jit status, D11).
    """

    a: Array
    b: Array
    a_c: Array
    f: Array
    A_net: Array
    A_c: Array
    B: Array
    op_ok: Array


def block_diag(blocks: Array) -> Array:
    """``[N, p, q] -> [N p, N q]`` block-diagonal matrix."""
    N, p, q = blocks.shape
    eye = jnp.eye(N, dtype=blocks.dtype)
    return jnp.einsum("ij,iab->iajb", eye, blocks).reshape(N * p, N * q)


def assemble_coupling(Gamma: Array, a_c: Array) -> Array:
    """``A_c = [Gamma_ij a_ij]``: block (i, j) is ``Gamma_ij`` times receiving wheel i's block."""
    N, n, _ = a_c.shape
    return jnp.einsum("ij,iab->iajb", Gamma, a_c).reshape(N * n, N * n)


def linearize(plant: Plant) -> LinearNetwork:
    """Linearize eq. (6) at ``plant.op`` by ``jax.jacfwd`` (D2). Pure and jittable.

    Eq. (4) is affine in ``(x, u)`` at a fixed operating point, so the expansion point for
    ``(x, u)`` does not matter; it is ``0``. The plant is validated first
    (:func:`~jglocal.params.check_plant`: shapes always; singular operating points and other
    bad values when concrete); inside jit, ``op_ok`` is the status.
    """
    check_plant(plant)
    if is_concrete(plant):
        return _linearize_jit(plant)
    return _linearize(plant)


def _linearize(plant: Plant) -> LinearNetwork:
    N = plant.num_wheels
    field_i = wheel_fields_split(plant)
    x0 = jnp.zeros((N_STATES,))
    u0 = jnp.zeros((N_INPUTS,))

    def blocks(i):
        a = jax.jacfwd(field_i, argnums=1)(i, x0, u0, x0)
        b = jax.jacfwd(field_i, argnums=2)(i, x0, u0, x0)
        a_c = jax.jacfwd(field_i, argnums=3)(i, x0, u0, x0)
        return a, b, a_c

    a, b, a_c = jax.vmap(blocks)(jnp.arange(N))
    f = network_field(jnp.zeros((N, N_STATES)), jnp.zeros((N, N_INPUTS)), plant)
    A_c = assemble_coupling(plant.Gamma, a_c)
    A_net = block_diag(a) + A_c
    B = block_diag(b)
    finite = jnp.all(jnp.isfinite(A_net)) & jnp.all(jnp.isfinite(B)) & jnp.all(jnp.isfinite(f))
    op_ok = finite & jnp.all(plant.op.omega != 0) & ~jnp.any(
        singular_heading(plant.vehicle, plant.op)
    )
    return LinearNetwork(a=a, b=b, a_c=a_c, f=f, A_net=A_net, A_c=A_c, B=B, op_ok=op_ok)


_linearize_jit = jax.jit(_linearize)  # eager callers compile once instead of op by op


def network_jacobian(plant: Plant) -> tuple[Array, Array]:
    """``(d f / d x, d f / d u)`` of the whole network field, flattened to ``[4N, 4N]`` and
    ``[4N, N]``: an independent route to ``(A_net, B)`` used as a cross-check."""
    N = plant.num_wheels

    def flat(xf, uf):
        return network_field(xf.reshape(N, N_STATES), uf.reshape(N, N_INPUTS), plant).reshape(-1)

    xf = jnp.zeros((N * N_STATES,))
    uf = jnp.zeros((N * N_INPUTS,))
    return jax.jacfwd(flat, argnums=0)(xf, uf), jax.jacfwd(flat, argnums=1)(xf, uf)
