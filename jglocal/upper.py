"""The upper layer (Sec. III-A, UL): position and orientation tracking, force allocation, slip
references.

1. Tracking: a PD law with acceleration feed-forward in the world frame,
   ``a* = a_d + k_p (p_d - p) + k_d (v_d - v)`` and the same on the heading (wrapped error),
   gives a body-frame wrench ``w* = (m R^T a*_xy, I_z a*_phi)``.
2. Allocation: per-wheel force references through the mecanum force map ``M [3, N]``
   (:func:`jglocal.vehicle.force_map`) by weighted least squares with friction-aware limits:
   ``f = W M^T (M W M^T + eps I)^{-1} w*`` with ``W = diag(f_max^2)``, so a wheel on a slippery
   surface is asked for proportionally less, then scaled uniformly so that
   ``|f_i| <= f_max,i = rho mu_peak,i F_N,i`` (the wrench keeps its direction when the road
   cannot deliver its size).
3. Slip references: ``lambda*_i = mu_i^{-1}(f_i / F_N,i)`` on the rising branch of the wheel's
   Burckhardt curve (Newton's method from the tangent at 0, a fixed number of steps).

The controller's knowledge of the road is an argument (``belief``): the default experiments
give it the true per-wheel curves (a friction estimator is assumed; docs/vehicle_model.md).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jglocal import friction
from jglocal.params import Vehicle
from jglocal.trajectory import Reference
from jglocal.vehicle import Road, force_map, rotation, unpack

__all__ = [
    "TrackingGains",
    "default_tracking",
    "wrench_command",
    "friction_limits",
    "allocate",
    "slip_reference",
    "UpperCommand",
    "upper_layer",
]


class TrackingGains(NamedTuple):
    """PD gains ``k_p`` [1/s^2] and ``k_d`` [1/s] for position (both axes) and heading, and the
    friction margin ``rho`` in (0, 1] of the allocation limits."""

    kp_pos: Array | float
    kd_pos: Array | float
    kp_phi: Array | float
    kd_phi: Array | float
    rho: Array | float


def default_tracking(omega_n: float = 3.0, zeta: float = 1.0, rho: float = 0.9) -> TrackingGains:
    """Critically damped ``omega_n = 3`` rad/s on position and heading; ``rho = 0.9``."""
    return TrackingGains(kp_pos=omega_n ** 2, kd_pos=2 * zeta * omega_n, kp_phi=omega_n ** 2,
                         kd_phi=2 * zeta * omega_n, rho=rho)


def _wrap(angle: Array) -> Array:
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def wrench_command(x: Array, ref: Reference, gains: TrackingGains, vehicle: Vehicle) -> Array:
    """Body-frame wrench ``[3] = (F_x, F_y, M_z)`` that tracks ``ref`` from state ``x``."""
    state = unpack(x)
    e_pos = ref.pose[:2] - state.pose[:2]
    e_vel = ref.vel[:2] - state.twist[:2]
    acc = ref.acc[:2] + gains.kp_pos * e_pos + gains.kd_pos * e_vel
    e_phi = _wrap(ref.pose[2] - state.pose[2])
    yaw_acc = ref.acc[2] + gains.kp_phi * e_phi + gains.kd_phi * (ref.vel[2] - state.twist[2])
    force_body = rotation(state.pose[2]).T @ (vehicle.m * acc)
    return jnp.concatenate([force_body, (vehicle.I_z * yaw_acc)[None]])


def friction_limits(road: Road, rho) -> Array:
    """``[N]`` allocation limits ``rho mu_peak F_N`` (N) on the road ``road``."""
    lam_peak = friction.peak_slip(road.coeffs)
    return rho * friction.mu(road.coeffs, lam_peak) * road.F_N


def allocate(wrench: Array, M: Array, f_max: Array, eps: float = 1e-9) -> Array:
    """Per-wheel force references ``f [N]`` for a body ``wrench [3]`` (module docstring, 2).

    ``eps`` (relative to the largest limit) keeps the weighted normal matrix invertible when
    wheels have no grip (``f_max = 0``: lifted wheels get ``f = 0``).
    """
    scale = jnp.maximum(jnp.max(f_max), 1e-12)
    W = (f_max / scale) ** 2
    normal = (M * W) @ M.T + eps * jnp.eye(M.shape[0], dtype=M.dtype)
    f = W * (M.T @ _solve3(normal, wrench))
    ratio = jnp.abs(f) / jnp.maximum(f_max, 1e-12)
    shrink = jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.max(ratio), 1e-12))
    return f * shrink


def _solve3(A: Array, b: Array) -> Array:
    """``A^{-1} b`` for a 3x3 ``A`` by the adjugate: elementwise, so a vmapped batch runs as
    vector operations instead of one small LAPACK call per matrix (A is symmetric positive
    definite here, well conditioned by the ``eps`` shift)."""
    c0 = jnp.cross(A[1], A[2])
    c1 = jnp.cross(A[2], A[0])
    c2 = jnp.cross(A[0], A[1])
    det = jnp.dot(A[0], c0)
    return (c0 * b[0] + c1 * b[1] + c2 * b[2]) / det


def slip_reference(f: Array, F_N: Array, coeffs: friction.Burckhardt,
                   iterations: int = 12) -> Array:
    """``[N]`` slip that makes ``F_N mu(lambda) = f`` on the rising branch (sign-aware).

    ``|f|`` above the curve's peak maps to the peak slip (from below, to within 0.1 %: at the
    peak ``mu' = 0`` and Newton converges only linearly); ``F_N = 0`` maps to 0.

    Differentiated implicitly (D14): the first ``iterations - 1`` Newton steps run without
    derivatives and only the last is differentiated, with its starting point held. At a root
    of ``g = mu(lambda) - |f| / F_N`` that step's derivative is the implicit function theorem's,
    ``d lambda = -dg / g'``, which autodiff through every step also converges to; the value is
    the same ``iterations``-step Newton either way, and reverse mode no longer keeps and
    retraces the other steps.
    """
    lam_peak = friction.peak_slip(coeffs)
    mu_peak = friction.mu(coeffs, lam_peak)
    target = jnp.clip(jnp.abs(f) / jnp.maximum(F_N, 1e-9), 0.0, mu_peak)

    def step(lam, target, coeffs, lam_peak):  # every iterate is clipped to [0, peak]
        value, slope = friction.mu_and_slope_rising(coeffs, lam)
        return jnp.clip(lam - (value - target) / jnp.maximum(slope, 1e-6), 0.0, lam_peak)

    # Newton starts from the tangent at 0's slip (differentiated only without Newton steps)
    lam = jnp.clip(target / jnp.maximum(friction.dmu(coeffs, 0.0), 1e-9), 0.0, lam_peak)
    if iterations > 0:
        held = jax.lax.stop_gradient((lam, target, coeffs, lam_peak))
        lam = held[0]
        for _ in range(iterations - 1):  # mu is concave on [0, peak]: Newton converges
            lam = step(lam, *held[1:])
        lam = step(lam, target, coeffs, lam_peak)
    return jnp.sign(f) * jnp.where(F_N > 0, lam, 0.0)


class UpperCommand(NamedTuple):
    """The upper layer's output: body ``wrench [3]``, force references ``F_ref [N]`` (along
    each wheel's force direction) and slip references ``slip_ref [N]``."""

    wrench: Array
    F_ref: Array
    slip_ref: Array


def upper_layer(x: Array, ref: Reference, gains: TrackingGains, vehicle: Vehicle,
                belief: Road) -> UpperCommand:
    """Tracking, allocation and slip references on the road the controller believes in."""
    w = wrench_command(x, ref, gains, vehicle)
    f = allocate(w, force_map(vehicle), friction_limits(belief, gains.rho))
    lam = slip_reference(f, belief.F_N, belief.coeffs)
    return UpperCommand(wrench=w, F_ref=f, slip_ref=lam)
