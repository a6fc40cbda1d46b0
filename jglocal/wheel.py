"""The wheel model, eq. (4), and the wheel network, eq. (6), as JAX vector fields.

For wheel i (1-based) with ``s_i = (-1)^i``, ``theta_i = alpha + s_i phi``,
``C1 = r sin(alpha) / I_w`` and ``C2 = 1 / (m r sin(alpha))`` (D11)::

    dF_x/dt      = (-F_x + S_tx lambda_x + b_x) / tau_x
    dF_y/dt      = (-F_y + S_ty lambda_y + b_y) / tau_y
    dlambda_x/dt = a31 F_x + a33 lambda_x + T / (omega I_w) + c31 Fagg_x + cot(theta) phi_dot / s
    dlambda_y/dt = a42 F_y + a44 lambda_y + T / (omega I_w) + c42 Fagg_y - tan(theta) phi_dot / s

with ``a31 = -C1 / (omega sin theta)``, ``a33 = -(omega_dot/omega + cot(theta) phi_dot / s)``,
``a42 = C1 s / (omega cos theta)``, ``a44 = -(omega_dot/omega - tan(theta) phi_dot / s)``,
``c31 = -C2 / (omega sin theta)``, ``c42 = C2 s / (omega cos theta)``, and the aggregate force
``Fagg_i = sum_j Gamma_ij F_j`` (the force part of ``x_agg,i = sum_j Gamma_ij x_j``) over
*all* wheels, j = i included (D1: every wheel's force accelerates the one body; the coupling
block depends on the receiving wheel i).

The field is written once, as printed; its Jacobian (``jglocal.linearize``, D2) gives the
matrices of eq. (5). The singular operating points (omega_i = 0, sin or cos of theta_i = 0)
are rejected by :func:`jglocal.params.check_plant`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from jglocal.params import OperatingPoint, Plant, Tire, Vehicle, wheel_signs

__all__ = ["wheel_field", "network_field"]


def wheel_field(
    x: Array,
    u: Array,
    x_agg: Array,
    tau: Array,
    S_t: Array,
    b: Array,
    omega: Array,
    omega_dot: Array,
    s: Array,
    phi: Array,
    phi_dot: Array,
    vehicle: Vehicle,
) -> Array:
    """Eq. (4) for one wheel.

    Args:
      x: ``[4]`` state ``[F_x, F_y, lambda_x, lambda_y]`` (N, N, -, -).
      u: ``[1]`` torque ``T_i`` (N m).
      x_agg: ``[4]`` aggregate ``sum_j Gamma_ij x_j``; only its forces enter (N).
      tau, S_t, b: ``[2]`` tire parameters of this wheel, axes (x, y).
      omega, omega_dot, s: this wheel's speed, acceleration and sign ``(-1)^i``.
      phi, phi_dot: vehicle heading and yaw rate.

    Returns:
      ``[4]`` time derivative of ``x``.
    """
    F, lam = x[:2], x[2:]
    theta = vehicle.alpha + s * phi
    sin_t, cos_t = jnp.sin(theta), jnp.cos(theta)
    cot_t, tan_t = cos_t / sin_t, sin_t / cos_t
    C1 = vehicle.r * jnp.sin(vehicle.alpha) / vehicle.I_w
    C2 = 1.0 / (vehicle.m * vehicle.r * jnp.sin(vehicle.alpha))

    F_dot = (-F + S_t * lam + b) / tau  # eq. (3), rows 1-2 of A_ii and f_i
    a31 = -C1 / (omega * sin_t)
    a33 = -(omega_dot / omega + cot_t * phi_dot / s)
    a42 = C1 * s / (omega * cos_t)
    a44 = -(omega_dot / omega - tan_t * phi_dot / s)
    c31 = -C2 / (omega * sin_t)
    c42 = C2 * s / (omega * cos_t)
    drive = u[0] / (omega * vehicle.I_w)  # B_ii: the same torque drives both slip components
    lam_x_dot = a31 * F[0] + a33 * lam[0] + drive + c31 * x_agg[0] + cot_t * phi_dot / s
    lam_y_dot = a42 * F[1] + a44 * lam[1] + drive + c42 * x_agg[1] - tan_t * phi_dot / s
    return jnp.concatenate([F_dot, jnp.stack([lam_x_dot, lam_y_dot])])


def _per_wheel(tire: Tire, op: OperatingPoint):
    s = jnp.asarray(wheel_signs(jnp.shape(op.omega)[0]))
    return tire.tau, tire.S_t, tire.b, op.omega, op.omega_dot, s


def network_field(x: Array, u: Array, plant: Plant) -> Array:
    """Eq. (6): the vector field of all N wheels.

    Args:
      x: ``[N, 4]`` wheel states; u: ``[N, 1]`` torques; plant: parameters and operating point.

    Returns:
      ``[N, 4]`` time derivative.
    """
    x_agg = plant.Gamma @ x  # [N, 4]: sum_j Gamma_ij x_j (D1)
    field = jax.vmap(wheel_field, in_axes=(0, 0, 0, 0, 0, 0, 0, 0, 0, None, None, None))
    return field(
        x, u, x_agg, *_per_wheel(plant.tire, plant.op), plant.op.phi, plant.op.phi_dot,
        plant.vehicle,
    )


def wheel_fields_split(plant: Plant):
    """Per-wheel field as a function of ``(x_i, u_i, x_agg_i)`` for wheel index ``i``.

    Used by the linearization to separate the local block ``a_i`` (Jacobian in ``x_i``) from the
    interconnection block ``a_ij`` (Jacobian in the aggregate), D1/D3.
    """
    tau, S_t, b, omega, omega_dot, s = _per_wheel(plant.tire, plant.op)

    def field_i(i, x_i, u_i, x_agg_i):
        return wheel_field(
            x_i, u_i, x_agg_i, tau[i], S_t[i], b[i], omega[i], omega_dot[i], s[i],
            plant.op.phi, plant.op.phi_dot, plant.vehicle,
        )

    return field_i
