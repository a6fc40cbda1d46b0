"""The nonlinear plant: a planar rigid body on four mecanum wheels with slip.

Derivation and assumptions: docs/vehicle_model.md.

State (flat ``[6 + 2N]`` vector, see :class:`VehicleState`)::

    x = [X, Y, phi, Vx, Vy, phi_dot, omega_1..omega_N, F_1..F_N]

with the pose and velocity in the world frame, wheel spins ``omega_i`` (rad/s) and each wheel's
tire force ``F_i`` (N) along the direction the rollers can transmit. Wheel i sits at body
position ``p_i = (l_x P_i0, l_y P_i1)`` with ``P = friction.WHEEL_POSITIONS`` (1 front-left,
2 front-right, 3 rear-right, 4 rear-left) and rollers at ``alpha`` (45 degrees) whose
handedness is ``s_i = (-1)^i``: the diagonal pairs (1, 3) and (2, 4) share a roller orientation,
which is the (-1)^i pattern of eq. (4) (D10). A roller spins freely about its own
axis, so the ground force on wheel i is along the body-frame unit vector
``e_i = (sin alpha, s_i cos alpha)``; with that sign a positive force drives the vehicle forward.

Equations (docs/vehicle_model.md derives them)::

    v_c,i    = R(phi)^T V + phi_dot x p_i                (contact-point velocity, body frame)
    v_t,i    = e_i . v_c,i                               (ground speed along the force direction)
    v_w,i    = r omega_i sin(alpha)                      (wheel's circumferential speed, same axis)
    lambda_i = (v_w - v_t) / sqrt(max(v_w^2, v_t^2) + v_eps^2)       (sign-aware slip ratio)
    tau_i dF_i/dt  = F_N,i mu_i(lambda_i) - F_i          (eq. 3 with the Burckhardt curve)
    I_w domega_i/dt = T_i - r sin(alpha) F_i             (eq. 1: torque minus tire reaction)
    m dV/dt  = R(phi) sum_i F_i e_i
    I_z d phi_dot/dt = sum_i F_i (p_i x e_i)

The slip ratio is the usual ``(v_w - v_t) / max(|v_w|, |v_t|)`` with the denominator kept above
``v_eps``: it lies in [-1, 1] unless a wheel spins against the motion (then up to +/-2), is 0
at pure rolling and is well defined at standstill
(``lambda = 0`` there, no division by zero). Normal loads are static (``m g / N`` unless a
road sets them) with optional load transfer from the body acceleration when ``h_cg > 0``.

All functions are pure jnp, jittable and vmappable over roads and states.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import friction
from jglocal.params import (
    Vehicle,
    default_vehicle,
    is_concrete,
    static_normal_load,
    wheel_signs,
)

__all__ = [
    "Road",
    "Patch",
    "PATCH_EDGE",
    "patch_weights",
    "road_mu",
    "local_road",
    "contact_points_world",
    "VehicleState",
    "road_from_scenario",
    "uniform_road",
    "check_vehicle",
    "check_road",
    "check_patch",
    "pack",
    "unpack",
    "rest_state",
    "rolling_state",
    "wheel_positions",
    "force_directions",
    "force_map",
    "contact_speeds",
    "slip_ratio",
    "normal_loads",
    "vehicle_field",
    "PlantOutputs",
    "outputs",
    "inverse_kinematics",
    "forward_kinematics",
    "kinetic_energy",
    "rotation",
]


class Patch(NamedTuple):
    """A change of surface along the way (docs/design.md#D20): a band of the world across
    ``x_start <= X <= x_end`` (m, world X of a wheel's contact point) where wheel i stands on
    ``coeffs[i]`` instead of the road's own curve (an ice patch: every wheel ``ice``; a patch
    under one side only: the other wheels keep the road's coefficients). ``x_start, x_end``
    are scalars (a batch adds a leading axis); both must be finite (a batch with and without
    patches puts the empty ones far away, e.g. at 1e9 m)."""

    coeffs: friction.Burckhardt
    x_start: Array
    x_end: Array


#: Width [m] of the logistic edge of a :class:`Patch`: the surface changes over ~1 cm, so the
#: plant's field stays smooth (Rosenbrock steps and gradients see no jump).
PATCH_EDGE = 2e-3


class Road(NamedTuple):
    """What each wheel stands on (every field ``[N]``): Burckhardt curves ``coeffs``, static
    normal loads ``F_N`` [N] and tire relaxation times ``tau`` [s]; ``patch`` an optional
    :class:`Patch` (a surface change along the way; ``None``: the same road everywhere)."""

    coeffs: friction.Burckhardt
    F_N: Array
    tau: Array
    patch: Patch | None = None


class VehicleState(NamedTuple):
    """The state, unpacked: ``pose [3] = (X, Y, phi)``, ``twist [3] = (Vx, Vy, phi_dot)`` in
    the world frame, ``omega [N]`` wheel spins, ``F [N]`` tire forces along ``e_i``."""

    pose: Array
    twist: Array
    omega: Array
    F: Array


#: Nominal tire relaxation time [s] of the plant: D8's tau_x (the eq. (4) design model keeps
#: its separate tau_x = 0.01 s and tau_y = 0.02 s; the plant has one force per wheel).
TAU_NOMINAL = 0.01


def road_from_scenario(scenario: friction.Scenario, tau: float = TAU_NOMINAL) -> Road:
    """The road of a friction scenario: its per-wheel curves and loads, ``tau * tau_scale``.
    (The scenario's operating slip ``lam0`` is a design quantity; the plant does not use it.)"""
    return Road(
        coeffs=friction.Burckhardt(*(jnp.asarray(c, dtype=float) for c in scenario.coeffs)),
        F_N=jnp.asarray(scenario.F_N, dtype=float),
        tau=tau * jnp.asarray(scenario.tau_scale, dtype=float),
    )


def uniform_road(surfaces="dry_concrete", vehicle: Vehicle | None = None,
                 tau: float = TAU_NOMINAL) -> Road:
    """A road from one surface name (all wheels) or one name per wheel, static loads m g / 4.
    An unknown surface raises ``ValueError`` naming it."""
    vehicle = default_vehicle() if vehicle is None else vehicle
    F_N = static_normal_load(vehicle.m)
    return road_from_scenario(friction.scenario(surfaces, F_N=F_N), tau=tau)


# ----------------------------------------------------------------------------------------------
# Validation (Python, before tracing)


def _finite_positive(name: str, value, *, allow_zero: bool = False) -> None:
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    ok = arr >= 0 if allow_zero else arr > 0
    if not np.all(ok):
        where = "" if arr.ndim == 0 else f" (wheel {int(np.argwhere(~ok)[0, 0]) + 1})"
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(f"{name} must be {bound}{where}, got {arr}")


def check_vehicle(vehicle: Vehicle) -> None:
    """Every constant scalar and finite; masses, lengths, inertias positive (``h_cg >= 0``)."""
    for field in Vehicle._fields:
        if np.ndim(getattr(vehicle, field)) != 0:
            raise ValueError(f"vehicle.{field} must be a scalar")
    if not is_concrete(vehicle):
        return
    for field in ("m", "I_z", "r", "I_w", "l_x", "l_y", "v_eps"):
        _finite_positive(f"vehicle.{field}", getattr(vehicle, field))
    _finite_positive("vehicle.h_cg", vehicle.h_cg, allow_zero=True)
    a = float(vehicle.alpha)
    if not (0.0 < a < np.pi / 2):
        raise ValueError(f"vehicle.alpha (roller angle) must be in (0, pi/2), got {a}")


def check_road(road: Road, num_wheels: int = 4, name: str = "road") -> None:
    """Shapes ``[N]``; friction coefficients finite with ``c1, c2 > 0``, ``c3 >= 0``; normal
    loads ``>= 0`` (a lifted wheel, ``F_N = 0``, is allowed: it transmits no force); ``tau > 0``.
    ``name`` prefixes the errors (``"controller.belief"`` for the controller's road)."""
    for field, value in (("F_N", road.F_N), ("tau", road.tau)):
        if tuple(np.shape(value)) != (num_wheels,):
            raise ValueError(f"{name}.{field} must have shape ({num_wheels},), got "
                             f"{np.shape(value)}")
    _check_curves(road.coeffs, num_wheels, f"{name}.coeffs")
    if is_concrete(road):
        _finite_positive(f"{name}.F_N (normal load)", road.F_N, allow_zero=True)
        _finite_positive(f"{name}.tau (tire relaxation time)", road.tau)
    if road.patch is not None:
        check_patch(road.patch, num_wheels, name=f"{name}.patch")


def _check_curves(coeffs: friction.Burckhardt, num_wheels: int, name: str) -> None:
    """Per-wheel Burckhardt coefficients: shapes ``[N]``; ``c1, c2 > 0``, ``c3 >= 0``."""
    for k, v in zip(friction.Burckhardt._fields, coeffs, strict=True):
        if tuple(np.shape(v)) != (num_wheels,):
            raise ValueError(f"{name}.{k} must have shape ({num_wheels},), got {np.shape(v)}")
    if not is_concrete(coeffs):
        return
    _finite_positive(f"{name}.c1", coeffs.c1)
    _finite_positive(f"{name}.c2", coeffs.c2)
    _finite_positive(f"{name}.c3", coeffs.c3, allow_zero=True)


def check_patch(patch: Patch, num_wheels: int = 4, name: str = "road.patch") -> None:
    """Patch coefficients ``[N]`` like a road's; ``x_start <= x_end``, both finite scalars."""
    if not isinstance(patch, Patch):
        raise TypeError(f"{name} must be a jglocal.vehicle.Patch or None, got "
                        f"{type(patch).__name__}")
    _check_curves(patch.coeffs, num_wheels, f"{name}.coeffs")
    for k in ("x_start", "x_end"):
        if np.ndim(getattr(patch, k)) != 0:
            raise ValueError(f"{name}.{k} must be a scalar, got shape "
                             f"{np.shape(getattr(patch, k))}")
    if not is_concrete(patch):
        return
    a, b = float(patch.x_start), float(patch.x_end)
    if not (np.isfinite(a) and np.isfinite(b)):
        raise ValueError(f"{name}.x_start and x_end must be finite (put an unused patch far "
                         f"away, e.g. at 1e9 m), got {a}, {b}")
    if a > b:
        raise ValueError(f"{name}.x_start = {a} must be <= x_end = {b}")


# ----------------------------------------------------------------------------------------------
# State packing


#: The state's first ``KINEMATIC`` components (the pose) have the next ``KINEMATIC`` (the world
#: twist) as their rates, ``d pose/dt = twist`` exactly: :func:`vehicle_field` says so, and the
#: Rosenbrock step eliminates them (``rosenbrock2_step(..., kinematic=KINEMATIC)``, D14).
KINEMATIC = 3


def pack(state: VehicleState) -> Array:
    """``VehicleState -> [6 + 2N]``."""
    return jnp.concatenate([jnp.asarray(state.pose), jnp.asarray(state.twist),
                            jnp.asarray(state.omega), jnp.asarray(state.F)])


def unpack(x: Array) -> VehicleState:
    """``[6 + 2N] -> VehicleState``."""
    N = (x.shape[-1] - 6) // 2
    return VehicleState(pose=x[..., 0:3], twist=x[..., 3:6], omega=x[..., 6:6 + N],
                        F=x[..., 6 + N:6 + 2 * N])


def rest_state(pose=(0.0, 0.0, 0.0), num_wheels: int = 4) -> Array:
    """At rest at ``pose``: zero velocity, wheel spin and tire force."""
    z = jnp.zeros((num_wheels,))
    return pack(VehicleState(jnp.asarray(pose, dtype=float), jnp.zeros(3), z, z))


def rolling_state(vehicle: Vehicle, pose, twist, num_wheels: int = 4) -> Array:
    """Moving with world ``twist`` at ``pose``, every wheel rolling without slip (zero force)."""
    pose = jnp.asarray(pose, dtype=float)
    twist = jnp.asarray(twist, dtype=float)
    body = rotation(pose[2]).T @ twist[:2]
    omega = inverse_kinematics(vehicle, jnp.concatenate([body, twist[2:3]]))
    return pack(VehicleState(pose, twist, omega, jnp.zeros((num_wheels,))))


# ----------------------------------------------------------------------------------------------
# Geometry


def rotation(phi: Array) -> Array:
    """``R(phi) [2, 2]``: body to world."""
    c, s = jnp.cos(phi), jnp.sin(phi)
    return jnp.stack([jnp.stack([c, -s]), jnp.stack([s, c])])


def wheel_positions(vehicle: Vehicle) -> Array:
    """``[N, 2]`` wheel contact points in the body frame (numbering of
    :data:`jglocal.friction.WHEEL_POSITIONS`)."""
    P = jnp.asarray(friction.WHEEL_POSITIONS)
    return P * jnp.stack([jnp.asarray(vehicle.l_x), jnp.asarray(vehicle.l_y)])


def force_directions(vehicle: Vehicle) -> Array:
    """``[N, 2]`` body-frame unit vectors ``e_i = (sin alpha, s_i cos alpha)`` along which wheel
    i transmits force: the axis of the roller in contact (it rolls freely across that axis)."""
    s = jnp.asarray(wheel_signs(len(friction.WHEEL_POSITIONS)))
    a = jnp.asarray(vehicle.alpha)
    return jnp.stack([jnp.full_like(s, 1.0) * jnp.sin(a), s * jnp.cos(a)], axis=-1)


def force_map(vehicle: Vehicle) -> Array:
    """``M [3, N]``: body wrench ``(F_x, F_y, M_z) = M F`` of tire forces ``F [N]``."""
    e = force_directions(vehicle)
    p = wheel_positions(vehicle)
    moment = p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0]
    return jnp.stack([e[:, 0], e[:, 1], moment])


def contact_speeds(vehicle: Vehicle, state: VehicleState) -> tuple[Array, Array]:
    """``(v_w [N], v_t [N])``: the wheels' circumferential speeds and the ground speeds of their
    contact points, both along the force directions ``e_i`` (m/s)."""
    phi, phi_dot = state.pose[2], state.twist[2]
    v_body = rotation(phi).T @ state.twist[:2]
    # v_t = e . (v_body + phi_dot z x p) = e . v_body + phi_dot (p x e), the wrench map's rows.
    v_t = force_map(vehicle).T @ jnp.concatenate([v_body, phi_dot[None]])
    v_w = vehicle.r * state.omega * jnp.sin(vehicle.alpha)
    return v_w, v_t


def slip_ratio(v_w: Array, v_t: Array, v_eps) -> Array:
    """Sign-aware slip ``(v_w - v_t) / sqrt(max(v_w^2, v_t^2) + v_eps^2)``.

    Zero at pure rolling and at standstill; positive when the wheel drives (spins faster than
    the ground moves), negative when it brakes; in [-1, 1] while wheel and ground move the same
    way, up to +/-2 when a wheel spins against the motion (the friction curve is then
    extrapolated, mu(2) > 0 on every surface). The kink of ``max`` sits where ``v_w^2 = v_t^2``:
    at ``v_w = v_t`` it multiplies a zero numerator, so the slip stays differentiable there.
    """
    den = jnp.sqrt(jnp.maximum(v_w * v_w, v_t * v_t) + v_eps * v_eps)
    return (v_w - v_t) / den


def normal_loads(vehicle: Vehicle, road: Road, F: Array) -> Array:
    """``[N]`` normal loads: the static ``road.F_N`` plus, when ``h_cg > 0``, the quasi-static
    transfer of the body acceleration ``a`` (the tire forces' resultant over the mass, from the
    force states, so nothing is implicit)::

        F_N,i = road.F_N,i - m h (a_x p_x,i / (4 l_x) + a_y p_y,i / (4 l_y))

    (p: the front/left signs of D10). The transfer is additive, so whatever the static loads
    the total is theirs (the weight, for a road of ``m g / 4`` per wheel) and the load changes
    balance the pitch and roll moments ``m a h`` exactly. A wheel whose load would go negative
    lifts: its load is 0, and the others are scaled so that the total still equals the static
    total (the moments are then only approximate: a lifted wheel is outside the quasi-static
    model, D14)."""
    a_body = (force_map(vehicle)[:2] @ F) / vehicle.m
    P = jnp.asarray(friction.WHEEL_POSITIONS)
    mh = vehicle.m * vehicle.h_cg
    loads = road.F_N - mh * (a_body[0] * P[:, 0] / (4.0 * vehicle.l_x)
                             + a_body[1] * P[:, 1] / (4.0 * vehicle.l_y))
    lifted = jnp.maximum(loads, 0.0)
    total, kept = jnp.sum(road.F_N), jnp.sum(lifted)
    scale = jnp.where(kept > 0, total / jnp.where(kept > 0, kept, 1.0), 0.0)
    return jnp.where(jnp.any(loads < 0), lifted * scale, loads)


class PlantOutputs(NamedTuple):
    """Quantities derived from a state (each ``[N]`` unless noted): slip ratio, normal load,
    steady-state force ``F_N mu(lambda)``, speeds ``v_w, v_t``, and the body-frame wrench
    ``[3]`` of the tire forces."""

    slip: Array
    F_N: Array
    F_ss: Array
    v_w: Array
    v_t: Array
    wrench: Array


def outputs(x: Array, vehicle: Vehicle, road: Road) -> PlantOutputs:
    """Slip, loads, steady-state tire forces and the body wrench at state ``x [6 + 2N]``."""
    state = unpack(x)
    v_w, v_t = contact_speeds(vehicle, state)
    lam = slip_ratio(v_w, v_t, vehicle.v_eps)
    F_N = normal_loads(vehicle, road, state.F)
    F_ss = F_N * road_mu(road, x, vehicle, lam)
    return PlantOutputs(slip=lam, F_N=F_N, F_ss=F_ss, v_w=v_w, v_t=v_t,
                        wrench=force_map(vehicle) @ state.F)


def vehicle_field(x: Array, T: Array, vehicle: Vehicle, road: Road) -> Array:
    """``dx/dt`` of the plant at state ``x [6 + 2N]`` under wheel torques ``T [N]`` (N m)."""
    state = unpack(x)
    out = outputs(x, vehicle, road)
    F_dot = (out.F_ss - state.F) / road.tau  # eq. (3), nonlinear F_bar (D12)
    omega_dot = (T - vehicle.r * jnp.sin(vehicle.alpha) * state.F) / vehicle.I_w  # eq. (1)
    acc_world = rotation(state.pose[2]) @ out.wrench[:2] / vehicle.m
    yaw_acc = out.wrench[2] / vehicle.I_z
    return jnp.concatenate([state.twist, acc_world, yaw_acc[None], omega_dot, F_dot])


# ----------------------------------------------------------------------------------------------
# Surface changes along the way (D20)


def contact_points_world(x: Array, vehicle: Vehicle) -> Array:
    """``[N, 2]`` world positions of the wheels' contact points at state ``x``."""
    state = unpack(x)
    return state.pose[:2] + wheel_positions(vehicle) @ rotation(state.pose[2]).T


def patch_weights(road: Road, x: Array, vehicle: Vehicle) -> Array:
    """``[N]`` how much of wheel i stands on ``road.patch`` (0 off it, 1 on it, a logistic edge
    of width :data:`PATCH_EDGE` at each end); zeros when the road has no patch."""
    if road.patch is None:
        return jnp.zeros_like(road.F_N)
    X = contact_points_world(x, vehicle)[:, 0]
    p = road.patch
    return (jax.nn.sigmoid((X - p.x_start) / PATCH_EDGE)
            * jax.nn.sigmoid((p.x_end - X) / PATCH_EDGE))


def road_mu(road: Road, x: Array, vehicle: Vehicle, lam: Array) -> Array:
    """``[N]`` friction coefficients at slips ``lam`` under each wheel at state ``x``: the
    road's curve, blended into the patch's by :func:`patch_weights`."""
    base = friction.mu(road.coeffs, lam)
    if road.patch is None:
        return base
    w = patch_weights(road, x, vehicle)
    return (1.0 - w) * base + w * friction.mu(road.patch.coeffs, lam)


def local_road(road: Road, x: Array, vehicle: Vehicle) -> Road:
    """The road as it is under the wheels at state ``x``, without a patch: each wheel gets the
    patch's coefficients where it is mostly on the patch (what a controller that knows the road
    believes). The road itself when it has no patch."""
    if road.patch is None:
        return road
    on = patch_weights(road, x, vehicle) > 0.5
    coeffs = friction.Burckhardt(*(jnp.where(on, b, a) for a, b in
                                   zip(road.coeffs, road.patch.coeffs, strict=True)))
    return Road(coeffs=coeffs, F_N=road.F_N, tau=road.tau)


# ----------------------------------------------------------------------------------------------
# Kinematics and energy


def inverse_kinematics(vehicle: Vehicle, body_twist: Array) -> Array:
    """Wheel speeds ``omega [N]`` that roll without slip at body twist ``(v_x, v_y, phi_dot)``:
    ``r omega_i sin(alpha) = v_t,i`` (for alpha = 45 degrees the textbook
    ``omega_i = (v_x + s_i v_y + phi_dot (s_i x_i - y_i)) / r``)."""
    return force_map(vehicle).T @ body_twist / (vehicle.r * jnp.sin(vehicle.alpha))


def forward_kinematics(vehicle: Vehicle, omega: Array) -> Array:
    """Least-squares body twist ``(v_x, v_y, phi_dot)`` of wheel speeds ``omega [N]`` (the
    pseudo-inverse of :func:`inverse_kinematics`)."""
    J = force_map(vehicle).T / (vehicle.r * jnp.sin(vehicle.alpha))  # [N, 3]
    return jnp.linalg.solve(J.T @ J, J.T @ omega)


def kinetic_energy(x: Array, vehicle: Vehicle) -> Array:
    """Translational, yaw and wheel-spin kinetic energy [J]."""
    state = unpack(x)
    return 0.5 * (vehicle.m * jnp.sum(state.twist[:2] ** 2) + vehicle.I_z * state.twist[2] ** 2
                  + vehicle.I_w * jnp.sum(state.omega ** 2))
