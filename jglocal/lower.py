"""The lower layer (Sec. III-A, LL) on the nonlinear plant: the core's hierarchical LQR.

The design model is eq. (4) (four states per wheel, world-frame components of force and
slip); the plant has one force ``F_i`` and one slip ``lambda_i`` per wheel, along the
direction ``e_i`` the rollers transmit (:mod:`jglocal.vehicle`). The controller reads the
plant in the design model's coordinates (docs/vehicle_model.md, "Coordinates")::

    x_i = [F_i cos theta_i, F_i sin theta_i, lambda_i cos theta_i, lambda_i sin theta_i],
    theta_i = alpha + s_i phi_s

where ``phi_s`` is the heading the gains were designed for (0 for the fixed design). The map
is a per-wheel scaling of the plant's scalar force and slip onto eq. (4)'s two components
(at phi_s = 0 both get 1/sqrt(2)); it is not a body- or world-frame decomposition, because eq.
(4)'s components are not those of the physical force either (docs/vehicle_model.md,
"Coordinates"). The controller applies eq. (9) in error coordinates (D7) with a
steady-state feed-forward from eq. (1)::

    T = sat(T_ff + F (x - x*)),   T_ff,i = r sin(alpha) F*_i,   |T_i| <= T_max

Two variants: ``fixed`` (one design at the Sec. V operating point, omega_i = 20 rad/s,
phi = phi_dot = 0) and ``scheduled`` (a design at the current operating point, recomputed every
few integration steps; :func:`schedule_point` keeps it away from eq. (4)'s singular points).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal.hlqr import design_traced
from jglocal.params import OperatingPoint, Plant, Weights, wheel_signs

__all__ = [
    "ScheduleLimits",
    "wheel_coordinates",
    "feedforward",
    "torque_command",
    "schedule_point",
    "design_gain",
]


class ScheduleLimits(NamedTuple):
    """Where the scheduled design stops following the state: wheel speeds below
    ``omega_min`` (rad/s) are held at it (eq. 4 divides by omega_i), headings are wrapped into
    [-pi, pi) and clipped to ``+/- phi_max`` (eq. 4 is singular where sin or cos of
    alpha + s_i phi vanishes, i.e. at phi = +/-45 degrees for alpha = 45 degrees), and yaw
    rates to ``+/- phi_dot_max`` (rad/s)."""

    omega_min: float = 5.0
    phi_max: float = float(np.deg2rad(30.0))
    phi_dot_max: float = 2.0


def wheel_coordinates(F: Array, slip: Array, phi_s: Array, alpha) -> Array:
    """``[N, 4]`` design-model state of each wheel from the plant's force and slip ``[N]``."""
    s = jnp.asarray(wheel_signs(F.shape[0]))
    theta = alpha + s * phi_s
    c, sn = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([F * c, F * sn, slip * c, slip * sn], axis=-1)


def feedforward(F_ref: Array, r, alpha) -> Array:
    """Steady-spin torque of eq. (1): ``T_ff,i = r sin(alpha) F*_i`` (``omega_dot = 0``)."""
    return r * jnp.sin(alpha) * F_ref


def torque_command(gain: Array, x_wheels: Array, x_ref: Array, T_ff: Array,
                   T_max: Array | float) -> Array:
    """``[N]`` saturated torques ``clip(T_ff + F (x - x*), -T_max, T_max)``; ``gain [N, 4N]``.
    ``T_max = 0`` is allowed and means no torque (the vehicle coasts)."""
    T = T_ff + gain @ (x_wheels - x_ref).reshape(-1)
    return jnp.clip(T, -T_max, T_max)


def schedule_point(omega: Array, phi: Array, phi_dot: Array,
                   limits: ScheduleLimits) -> OperatingPoint:
    """The operating point the scheduled design uses for the plant's ``(omega, phi, phi_dot)``.

    The wheel speed enters as ``|omega_i|``: with the sign-aware slip of the plant, a torque
    moves the slip by ``+1 / (I_w |omega_i|)`` in either driving direction, whereas eq. (4)'s
    ``B = 1 / (omega_i I_w)`` would flip the sign of the gains when a wheel turns backwards
    (docs/vehicle_model.md).
    """
    w = jnp.maximum(jnp.abs(omega), limits.omega_min)
    ph = jnp.clip(jnp.arctan2(jnp.sin(phi), jnp.cos(phi)), -limits.phi_max, limits.phi_max)
    pd = jnp.clip(phi_dot, -limits.phi_dot_max, limits.phi_dot_max)
    return OperatingPoint(omega=w, omega_dot=jnp.zeros_like(w), phi=ph, phi_dot=pd)


def design_gain(plant: Plant, weights: Weights) -> tuple[Array, Array]:
    """Network gain ``F [N, 4N]`` of the hierarchical design at ``plant.op`` and its status
    (0 = OK, else :class:`jglocal.hlqr.DesignStatus` bits). Pure, jittable, vmappable."""
    d = design_traced(plant, weights)
    return d.F, d.diagnostics.status
