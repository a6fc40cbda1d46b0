"""What a real robot measures: wheel encoders, motor torque, an IMU and a body-velocity sensor,
each with white noise, a constant bias and its own sample period (docs/design.md#D19).

The controller of :mod:`jglocal.closed_loop` reads the plant state: tire forces, slips and the
road. A robot measures none of those. This module turns a simulated run (states and torques
on the simulation's time grid) into what its sensors would report:

=================  =====================================  ===========  ======  ==========
sensor             measures                               noise (std)  bias    period
=================  =====================================  ===========  ======  ==========
``encoder``        wheel spins ``omega_i`` [rad/s]        0.01         0       2 ms
``torque``         motor torques ``T_i`` from current     0.05 N m     0       2 ms
``imu_accel``      body-frame acceleration [m/s^2], 2     0.05         0       2 ms
``imu_yaw_rate``   yaw rate ``phi_dot`` [rad/s]           0.005        0       2 ms
``body_velocity``  body-frame velocity [m/s], 2 axes      0.02         0       10 ms
=================  =====================================  ===========  ======  ==========

(:func:`default_sensors`; the values are typical of a small platform, assumed, not measured:
a 1,000-line quadrature encoder on the motor of a 20:1 geared drive, differenced at 500 Hz
(one count is 0.79 rad/s at the motor, a quantization std of 0.23 rad/s, 0.011 rad/s at the
wheel; a wheel-side encoder of that resolution would be 20 times noisier, and the closed loop on
estimates needs the geared one, docs/design.md#D20), a current-sensed torque, a MEMS IMU,
optical-flow odometry at 100 Hz.) Each sensor samples at its own period, which must be a whole
number of simulation steps, and holds its last sample in between (zero-order hold); ``fresh``
says at which steps a new sample arrived. Noise is Gaussian, independent per sample and
channel, drawn from a ``jax.random`` key: one key gives one realization, reproducibly.

:func:`check_sensors` validates a configuration in Python (negative or non-finite noise, a
non-finite bias, a period that is not a positive whole number of steps), naming the quantity;
:func:`measure` is pure and jittable (and vmappable over keys, runs and noise levels: the
periods are static, the noise and bias levels leaves that may be traced).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import vehicle as vh
from jglocal.params import Vehicle, is_concrete

__all__ = ["SensorSpec", "Sensors", "Measurements", "default_sensors", "noiseless",
           "check_sensors", "steps_per_sample", "measure", "body_acceleration"]


class SensorSpec(NamedTuple):
    """One sensor: ``noise`` the standard deviation of its white noise per sample (in the
    measured quantity's units), ``bias`` a constant offset added to every sample, ``period``
    its sample period [s] (a whole number of simulation steps).

    As a pytree, ``noise`` and ``bias`` are its leaves (scalars: Python numbers or arrays, which
    may be traced, vmapped over or differentiated) and ``period`` is static data, part of the
    tree's structure: it fixes which steps sample, so each period compiles its own program,
    while every noise and bias level shares one (docs/design.md#D19 "Traced noise")."""

    noise: float | Array
    bias: float | Array
    period: float


def _flatten_spec(spec: SensorSpec):
    try:
        period = float(spec.period)
    except (TypeError, ValueError, jax.errors.ConcretizationTypeError):
        raise TypeError(f"SensorSpec.period must be a Python number (static: it fixes the "
                        f"sample steps), got {spec.period!r}") from None
    return (spec.noise, spec.bias), period


jax.tree_util.register_pytree_node(SensorSpec, _flatten_spec,
                                   lambda period, leaves: SensorSpec(*leaves, period))


class Sensors(NamedTuple):
    """The robot's sensors (module docstring)."""

    encoder: SensorSpec
    torque: SensorSpec
    imu_accel: SensorSpec
    imu_yaw_rate: SensorSpec
    body_velocity: SensorSpec


class Measurements(NamedTuple):
    """What the sensors report at each simulation step ``k`` (held between samples).

    omega ``[T+1, N]``, torque ``[T+1, N]``, accel ``[T+1, 2]`` (body frame), yaw_rate
    ``[T+1]``, velocity ``[T+1, 2]`` (body frame); ``fresh_<name>`` ``[T+1]`` booleans: a new
    sample of that sensor arrived at step ``k``.
    """

    omega: Array
    torque: Array
    accel: Array
    yaw_rate: Array
    velocity: Array
    fresh_encoder: Array
    fresh_torque: Array
    fresh_imu_accel: Array
    fresh_imu_yaw_rate: Array
    fresh_body_velocity: Array


def default_sensors() -> Sensors:
    """The table of the module docstring (assumed values, D19)."""
    return Sensors(encoder=SensorSpec(0.01, 0.0, 2e-3), torque=SensorSpec(0.05, 0.0, 2e-3),
                   imu_accel=SensorSpec(0.05, 0.0, 2e-3),
                   imu_yaw_rate=SensorSpec(0.005, 0.0, 2e-3),
                   body_velocity=SensorSpec(0.02, 0.0, 1e-2))


def noiseless(sensors: Sensors) -> Sensors:
    """``sensors`` with every noise and bias set to 0 (periods kept)."""
    return Sensors(*(SensorSpec(0.0, 0.0, s.period) for s in sensors))


def steps_per_sample(period: float, dt: float) -> int:
    """``period / dt`` as a whole number of steps (no check: see :func:`check_sensors`)."""
    return max(1, int(round(float(period) / float(dt))))


def check_sensors(sensors: Sensors, dt: float) -> None:
    """Raise ``ValueError`` naming the bad quantity (e.g. ``encoder.noise``) unless every noise
    is finite and >= 0, every bias finite (both scalars; their values are checked where they
    are concrete, not where they are traced), and every period a positive whole multiple of the
    simulation step ``dt``."""
    if not isinstance(sensors, Sensors):
        raise TypeError(f"sensors must be a jglocal.sensors.Sensors, got {type(sensors).__name__}")
    if not (math.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"the simulation step dt must be finite and > 0, got {dt}")
    for name, spec in zip(Sensors._fields, sensors, strict=True):
        for field in ("noise", "bias"):
            if np.ndim(getattr(spec, field)) != 0:
                raise ValueError(f"{name}.{field} must be a scalar (one value for the sensor's "
                                 f"channels), got shape {np.shape(getattr(spec, field))}")
        if is_concrete(spec.noise):
            noise = float(spec.noise)
            if not (math.isfinite(noise) and noise >= 0):
                raise ValueError(f"{name}.noise must be finite and >= 0, got {noise}")
        if is_concrete(spec.bias):
            bias = float(spec.bias)
            if not math.isfinite(bias):
                raise ValueError(f"{name}.bias must be finite, got {bias}")
        try:
            period = float(spec.period)
        except (TypeError, ValueError, jax.errors.ConcretizationTypeError):
            raise TypeError(f"{name}.period must be a Python number of seconds (static), got "
                            f"{spec.period!r}") from None
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"{name}.period must be finite and > 0 s, got {period}")
        ratio = period / float(dt)
        if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
            raise ValueError(
                f"{name}.period = {period:g} s is not a whole number of simulation steps "
                f"(dt = {float(dt):g} s): period / dt = {ratio:.6g}")


def body_acceleration(x: Array, vehicle: Vehicle) -> Array:
    """``[2]`` body-frame acceleration of the centre of mass, ``R(phi)^T dV/dt`` (what an IMU
    at the centre of mass reads, gravity aside), from the tire forces of state ``x``."""
    state = vh.unpack(x)
    return (vh.force_map(vehicle)[:2] @ state.F) / vehicle.m


def _hold(values: Array, every: int) -> tuple[Array, Array]:
    """Sample ``values [T+1, ...]`` every ``every`` steps (from step 0) and hold in between;
    returns the held record and the fresh-sample mask ``[T+1]``."""
    k = jnp.arange(values.shape[0])
    last = (k // every) * every
    return values[last], (k % every) == 0


def measure(key: Array, x: Array, torque: Array, vehicle: Vehicle, sensors: Sensors,
            dt: float) -> Measurements:
    """What ``sensors`` report along a run: plant states ``x [T+1, 6 + 2N]`` and applied torques
    ``torque [T+1, N]`` on a grid of step ``dt``. Pure, jittable and vmappable: ``dt`` and the
    periods are static; the noise and bias levels may be traced (:class:`SensorSpec`), so a
    sweep over them compiles once. Validated in Python (:func:`check_sensors`)."""
    check_sensors(sensors, dt)
    states = jax.vmap(vh.unpack)(x)
    phi = states.pose[:, 2]
    v_body = jnp.einsum("tji,tj->ti", jax.vmap(vh.rotation)(phi), states.twist[:, :2])
    truth = {
        "encoder": states.omega,
        "torque": torque,
        "imu_accel": jax.vmap(body_acceleration, in_axes=(0, None))(x, vehicle),
        "imu_yaw_rate": states.twist[:, 2],
        "body_velocity": v_body,
    }
    keys = dict(zip(Sensors._fields, jax.random.split(key, len(Sensors._fields)), strict=True))
    held, fresh = {}, {}
    for name, spec in zip(Sensors._fields, sensors, strict=True):
        value = truth[name]
        noisy = value + spec.bias + spec.noise * jax.random.normal(keys[name], value.shape,
                                                                   value.dtype)
        held[name], fresh[name] = _hold(noisy, steps_per_sample(spec.period, dt))
    return Measurements(omega=held["encoder"], torque=held["torque"], accel=held["imu_accel"],
                        yaw_rate=held["imu_yaw_rate"], velocity=held["body_velocity"],
                        **{f"fresh_{name}": fresh[name] for name in Sensors._fields})
