"""Tire forces, slips and body velocity from what the sensors measure (docs/design.md#D19).

Two Kalman filters run side by side on the simulation's time grid, both pure ``lax.scan``,
jittable, vmappable and differentiable in their rates:

* **per wheel, the spin and the tire force**: state ``(omega_i, F_i)`` with eq. (1) of the
  paper, ``I_w d omega/dt = T - r sin(alpha) F``, driven by the measured torque (averaged over
  each step), and the tire
  force a random walk of intensity ``force_rate`` [N^2/s] (the filter's one tuning knob: how
  fast it lets the force move; the unknown input of an unknown-input observer). The encoder
  is its measurement. The force's random walk enters the spin through the integrated process
  noise
  ``q [[c^2 dt^3 / 3, -c dt^2 / 2], [-c dt^2 / 2, dt]]``, ``c = r sin(alpha) / I_w``;
* **the body velocity** in the body frame, ``dv/dt = a - phi_dot J v`` (``J`` the 90 degree
  rotation), predicted from the IMU's acceleration and yaw rate, corrected by the
  body-velocity sensor (odometry or optical flow) at its own rate.

The slip of each wheel then follows from the estimated wheel speed and the estimated ground
speed of its contact point (the plant's own ``slip_ratio``), with a first-order standard
deviation from the two filters' covariances (taken as independent).

What the filters cannot know. A torque bias and a tire force enter eq. (1) the same way, so an
uncalibrated torque bias ``b`` reads as a force offset ``b / (r sin alpha)``; an encoder bias
as a spin offset. The filters subtract the biases of the sensor model they are given
(calibration); the tests show both effects. A force is only seen through the spin it changes:
at constant speed and constant torque the estimate still converges (eq. (1) balances), but a
slip that barely changes leaves the friction curve unexcited: that is the friction estimator's
problem (:mod:`jglocal.friction_estimation`, docs/design.md#D20), not this module's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import sensors as sn
from jglocal import vehicle as vh
from jglocal.params import Vehicle, is_concrete

__all__ = ["EstimatorConfig", "Estimate", "check_config", "estimate", "velocity_predict",
           "velocity_update", "slip_estimate"]


class EstimatorConfig(NamedTuple):
    """The filters' own rates (differentiable: pass arrays to tune them).

    force_rate: random-walk intensity of each tire force [N^2/s]: the larger, the faster the
      force estimate follows a change and the noisier it is. ``2e5`` lets the force move by
      about ``sqrt(2e5 * 0.01) = 45 N`` in 10 ms, the tires' relaxation time scale.
    force_std0, omega_std0: initial standard deviations of the force [N] and spin [rad/s].
    velocity_std0: initial standard deviation of each body-velocity component [m/s].
    """

    force_rate: float | Array = 2e5
    force_std0: float | Array = 200.0
    omega_std0: float | Array = 1.0
    velocity_std0: float | Array = 1.0


class Estimate(NamedTuple):
    """Estimates at each step (after that step's measurements) and their standard deviations.

    omega, omega_std, F, F_std, slip, slip_std: ``[T+1, N]``; velocity ``[T+1, 2]`` and
    velocity_cov ``[T+1, 2, 2]``: body-frame velocity.
    """

    omega: Array
    omega_std: Array
    F: Array
    F_std: Array
    velocity: Array
    velocity_cov: Array
    slip: Array
    slip_std: Array


def check_config(config: EstimatorConfig) -> None:
    """Raise ``ValueError`` naming the field unless every rate and initial spread is finite
    and > 0 (concrete values only; traced values are the caller's)."""
    for name, value in zip(EstimatorConfig._fields, config, strict=True):
        if not is_concrete(value):
            continue
        v = np.asarray(value, dtype=float)
        if v.ndim != 0:
            raise ValueError(f"EstimatorConfig.{name} must be a scalar (one value for every "
                             f"wheel), got shape {v.shape}")
        if not (math.isfinite(float(v)) and float(v) > 0):
            raise ValueError(f"EstimatorConfig.{name} must be finite and > 0, got {float(v)}")


def _floor(std):
    """A noiseless sensor still needs a positive variance in the filter (numerically)."""
    return jnp.maximum(std, 1e-9)


def velocity_predict(v: Array, Pv: Array, accel: Array, yaw_rate: Array, dt,
                     var_accel, var_yaw) -> tuple[Array, Array]:
    """One step of the body-velocity filter: ``dv/dt = a - phi_dot J v`` (``J`` the 90 degree
    rotation) from the IMU's acceleration ``[2]`` and yaw rate, whose noise variances per
    sample are ``var_accel`` and ``var_yaw``. Returns the predicted mean and covariance."""
    J = jnp.array([[0.0, -1.0], [1.0, 0.0]], v.dtype)
    eye2 = jnp.eye(2, dtype=v.dtype)
    Fv = eye2 - dt * yaw_rate * J
    Jv = J @ v
    v_next = Fv @ v + dt * accel
    Pv_next = Fv @ Pv @ Fv.T + dt * dt * (var_accel * eye2 + var_yaw * jnp.outer(Jv, Jv))
    return v_next, Pv_next


def velocity_update(v: Array, Pv: Array, y: Array, fresh, var_velocity) -> tuple[Array, Array]:
    """Correct the body velocity with a sample ``y [2]`` of the velocity sensor (noise variance
    ``var_velocity`` per axis) where ``fresh``; unchanged otherwise."""
    eye2 = jnp.eye(2, dtype=v.dtype)
    S = Pv + var_velocity * eye2
    K = Pv @ jnp.linalg.inv(S)
    v_new = v + K @ (y - v)
    P_new = (eye2 - K) @ Pv
    P_new = 0.5 * (P_new + P_new.T)
    return jnp.where(fresh, v_new, v), jnp.where(fresh, P_new, Pv)


def slip_estimate(omega: Array, omega_var: Array, v: Array, Pv: Array, yaw_rate: Array,
                  var_yaw, vehicle: Vehicle) -> tuple[Array, Array]:
    """Slip ``[N]`` from estimated wheel spins ``omega [N]`` (variances ``omega_var``) and body
    velocity ``v [2]`` (covariance ``Pv``) at yaw rate ``yaw_rate`` (noise variance ``var_yaw``),
    with its first-order standard deviation (the two estimates taken as independent)."""
    rs = vehicle.r * jnp.sin(vehicle.alpha)
    M = vh.force_map(vehicle)                                    # [3, N]
    v_w = rs * omega
    v_t = v @ M[:2] + yaw_rate * M[2]
    slip = vh.slip_ratio(v_w, v_t, vehicle.v_eps)
    d_vw, d_vt = jax.vmap(jax.grad(vh.slip_ratio, argnums=(0, 1)), in_axes=(0, 0, None))(
        v_w, v_t, vehicle.v_eps)
    var_vw = rs * rs * omega_var
    var_vt = jnp.einsum("in,ij,jn->n", M[:2], Pv, M[:2]) + var_yaw * M[2] ** 2
    return slip, jnp.sqrt(d_vw**2 * var_vw + d_vt**2 * var_vt)


def estimate(meas: sn.Measurements, vehicle: Vehicle, sensors: sn.Sensors, dt: float,
             config: EstimatorConfig | None = None) -> Estimate:
    """Run both filters over ``meas`` (from :func:`jglocal.sensors.measure`). ``sensors`` is
    the noise model the filters assume (and whose biases they subtract); it may differ from
    the sensors that produced ``meas``. Pure and jittable: ``dt`` and the sensors' periods are
    static, their noise and bias levels may be traced (:class:`jglocal.sensors.SensorSpec`),
    as may ``config``; validated in Python where the values are concrete.

    Each step predicts from the previous one with the torque, acceleration and yaw rate of
    both ends averaged (the plant's lower layer is continuous feedback, so its torque moves
    within a step), then corrects with the step's fresh encoder and velocity samples."""
    config = EstimatorConfig() if config is None else config
    sn.check_sensors(sensors, dt)
    check_config(config)
    dtype = meas.omega.dtype
    n = meas.omega.shape[-1]
    rs = vehicle.r * jnp.sin(vehicle.alpha)  # wheel speed per rad/s along the force axis
    c = rs / vehicle.I_w
    b = dt / vehicle.I_w
    q = jnp.asarray(config.force_rate, dtype)
    A = jnp.array([[1.0, -c * dt], [0.0, 1.0]], dtype)
    Qf = q * jnp.stack([jnp.stack([c * c * dt**3 / 3, -c * dt**2 / 2]),
                        jnp.stack([-c * dt**2 / 2, jnp.asarray(dt, dtype)])])
    # the averaged torque of two samples has half a sample's noise variance
    Qt = jnp.zeros((2, 2), dtype).at[0, 0].set((b * _floor(sensors.torque.noise)) ** 2 / 2)
    Q_wheel = Qf + Qt
    r_enc = _floor(sensors.encoder.noise) ** 2
    r_vel = _floor(sensors.body_velocity.noise) ** 2
    s_acc = _floor(sensors.imu_accel.noise) ** 2
    s_yaw = _floor(sensors.imu_yaw_rate.noise) ** 2
    eye2 = jnp.eye(2, dtype=dtype)

    def wheel_update(s, P, y, fresh):
        S = P[:, 0, 0] + r_enc                                   # [N]
        K = P[:, :, 0] / S[:, None]                              # [N, 2]
        s_new = s + K * (y - s[:, 0])[:, None]
        P_new = P - K[:, :, None] * K[:, None, :] * S[:, None, None]
        return jnp.where(fresh, s_new, s), jnp.where(fresh, P_new, P)


    def predict(s, P, v, Pv, prev, now):
        """From step k to k + 1 with the inputs of both ends averaged (trapezoid): the plant's
        lower layer is continuous feedback, so its torque moves within a step."""
        T = 0.5 * (prev[0] + now[0]) - sensors.torque.bias
        s = s @ A.T + jnp.stack([b * T, jnp.zeros_like(T)], axis=-1)
        P = A @ P @ A.T + Q_wheel
        a = 0.5 * (prev[1] + now[1]) - sensors.imu_accel.bias
        psi = 0.5 * (prev[2] + now[2]) - sensors.imu_yaw_rate.bias
        # the IMU inputs are means of two samples: half a sample's noise variance each
        v, Pv = velocity_predict(v, Pv, a, psi, dt, s_acc / 2, s_yaw / 2)
        return s, P, v, Pv

    def update(s, P, v, Pv, now):
        _, _, _, omega_y, vel_y, f_enc, f_vel = now
        s, P = wheel_update(s, P, omega_y - sensors.encoder.bias, f_enc)
        v, Pv = velocity_update(v, Pv, vel_y - sensors.body_velocity.bias, f_vel, r_vel)
        return s, P, v, Pv

    def step(carry, inputs):
        prev, now = inputs
        s, P, v, Pv = update(*predict(*carry, prev, now), now)
        return (s, P, v, Pv), (s, P, v, Pv)

    s0 = jnp.zeros((n, 2), dtype)
    P0 = jnp.broadcast_to(jnp.diag(jnp.stack([jnp.asarray(config.omega_std0, dtype) ** 2,
                                              jnp.asarray(config.force_std0, dtype) ** 2])),
                          (n, 2, 2))
    v0 = jnp.zeros(2, dtype)
    Pv0 = jnp.asarray(config.velocity_std0, dtype) ** 2 * eye2
    # inputs per step: torque, accel, yaw rate (averaged over a step), then what is measured
    xs = (meas.torque, meas.accel, meas.yaw_rate, meas.omega, meas.velocity,
          meas.fresh_encoder, meas.fresh_body_velocity)
    first = jax.tree.map(lambda a: a[0], xs)
    state0 = update(s0, P0, v0, Pv0, first)
    _, traj = jax.lax.scan(step, state0, (jax.tree.map(lambda a: a[:-1], xs),
                                          jax.tree.map(lambda a: a[1:], xs)))
    s, P, v, Pv = (jnp.concatenate([x0[None], x]) for x0, x in zip(state0, traj, strict=True))
    psi = meas.yaw_rate - sensors.imu_yaw_rate.bias

    slip, slip_std = jax.vmap(slip_estimate, in_axes=(0, 0, 0, 0, 0, None, None))(
        s[..., 0], P[..., 0, 0], v, Pv, psi, s_yaw, vehicle)
    return Estimate(omega=s[..., 0], omega_std=jnp.sqrt(P[..., 0, 0]), F=s[..., 1],
                    F_std=jnp.sqrt(P[..., 1, 1]), velocity=v, velocity_cov=Pv, slip=slip,
                    slip_std=slip_std)
