"""The closed loop on what the robot measures: ``belief = "estimated"`` (docs/design.md#D20).

:mod:`jglocal.closed_loop` gives the controller the plant's state and a road to believe in.
Here the controller sees only its sensors (:mod:`jglocal.sensors`) and what it estimates
from them, and learns the road as it drives:

* **lower layer** (continuous, like the plant): each wheel's tire force comes from a
  steady-state Kalman-Bucy observer on eq. (1), ``I_w d omega/dt = T - r sin(alpha) F``,
  with the force a random walk of intensity ``force_rate`` (the same model as the sampled
  filter of :mod:`jglocal.estimation`; its gains in closed form, :func:`observer_gains`),
  driven by the commanded torque and corrected by the encoder. The observer is integrated with
  the plant (it is as fast as the torque loop, so it has to be). The slip is the observer's
  wheel speed against the estimated ground speed of the contact point;
* **upper layer** (sampled once per step): the pose is dead reckoning (the heading integrates
  the IMU's yaw rate, the position the estimated body velocity), the body velocity is the IMU +
  velocity-sensor filter of :mod:`jglocal.estimation`, and the road is the friction bank of
  :mod:`jglocal.friction_estimation`: allocation limits and slip references use its
  conservative curve, per wheel, updated every step from the estimated force and slip.

The encoder's noise is drawn once per encoder period and held (what a sampled encoder feeds
a fast torque loop); the other sensors are sampled at their periods. The plant runs exactly the
commanded torque, so the observer uses the command (the torque sensor, which the offline
filter uses, is not needed here). Noise comes from one ``jax.random`` key per run.

The lower layer is fixed (``ctrl.gain``) or *scheduled*: redesigned every ``schedule_every``
steps (the run rounded up to whole blocks), as :func:`jglocal.closed_loop.simulate` does, but
at :func:`jglocal.lower.schedule_point` of the *estimated* state: the observer's wheel speeds,
the dead-reckoned heading and the gyro's yaw rate over the last step (at the start, the
initial state's, from which every estimate starts). The design plant is the controller's (its
tire model is the design plant's in both loops: docs/design.md#D20 says why it does not follow
the bank).

Everything is pure, jittable, vmappable over scenarios and keys and differentiable in the
estimator's rates and the bank's knobs.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import friction
from jglocal import friction_estimation as fe
from jglocal import sensors as sn
from jglocal import vehicle as vh
from jglocal.closed_loop import (
    DEFAULT_DT,
    Controller,
    RunMetrics,
    RunStatus,
    VehicleRun,
    _batch_size,
    _check,
    _check_time,
    _chunk,
    _flag_step,
    num_steps_for,
    run_metrics,
    scheduled_steps,
)
from jglocal.estimation import (
    EstimatorConfig,
    check_config,
    slip_estimate,
    velocity_predict,
    velocity_update,
)
from jglocal.lower import (
    ScheduleLimits,
    design_gain,
    feedforward,
    schedule_point,
    torque_command,
    wheel_coordinates,
)
from jglocal.params import OperatingPoint, Vehicle
from jglocal.rollout import rosenbrock2_step
from jglocal.trajectory import Trajectory, reference_at
from jglocal.upper import upper_layer

__all__ = ["ObserverGains", "observer_gains", "Estimation", "EstimatedTrace", "check_estimation",
           "simulate_estimated", "simulate_estimated_core", "estimated_metrics",
           "ENCODER_STD_FLOOR", "LOOP_FORCE_RATE", "SLIP_TRUST", "ESTIMATED_LIMITS"]

#: The loop's default force random-walk intensity [N^2/s], 20 times below the offline filter's
#: (``EstimatorConfig``): the lower layer feeds the force estimate back with up to 0.33 N m per
#: N (wheels 2 and 4 of ``vehicle_weights``), so the observer's noise becomes torque noise.
#: Chosen on 48 Monte Carlo roads of the diagonal maneuver, 30 % with an ice patch (D20).
LOOP_FORCE_RATE = 1e4

#: Slip uncertainty [-] at which the lower layer feeds back half of the estimated slip error
#: (``trust = s^2 / (s^2 + slip_std^2)``); chosen with ``LOOP_FORCE_RATE`` (D20).
SLIP_TRUST = 5e-3

#: Where the scheduled lower layer of the estimated belief stops following the state (the
#: default ``limits``): wheel speeds below 20 rad/s, the fixed design's speed, are held at it.
#: A design at a lower speed feeds the slip error back harder, and the estimated slip is
#: noisiest at low speed: with the known belief's floor of 5 rad/s the wheels spun (median
#: peak slip 0.27 against 0.03 fixed) and 9 points fewer runs stayed within 5 cm on 256 Monte
#: Carlo roads; at 20 rad/s it is within about a point of the fixed layer there, and 0.4
#: points above it on the 10,000 (docs/design.md#D20).
ESTIMATED_LIMITS = ScheduleLimits(omega_min=20.0)

#: The observer is designed for an encoder noise of at least this (rad/s): a noiseless
#: encoder would ask for infinitely fast gains.
ENCODER_STD_FLOOR = 1e-3


class ObserverGains(NamedTuple):
    """Steady-state Kalman-Bucy observer of one wheel's ``(omega, F)``: gains ``L_omega``
    [1/s] and ``L_F`` [N s/rad per s], and the stationary standard deviations of both
    estimates."""

    L_omega: Array
    L_F: Array
    omega_std: Array
    F_std: Array


def observer_gains(vehicle: Vehicle, force_rate, encoder_std, encoder_period) -> ObserverGains:
    """Closed form of the filter Riccati equation of ``d omega/dt = -c F + T / I_w``,
    ``dF/dt = w`` (intensity ``force_rate``), ``y = omega + v`` (intensity
    ``encoder_std^2 * encoder_period``), ``c = r sin(alpha) / I_w``. In ``z = -c F`` it is a
    double integrator with acceleration intensity ``q = c^2 force_rate``, whose gains are
    ``(sqrt(2) (q/R)^(1/4), (q/R)^(1/2))`` and whose covariance has
    ``P_omega = sqrt(2) q^(1/4) R^(3/4)``, ``P_z = sqrt(2) q^(3/4) R^(1/4)``
    (tests check it against scipy's ``solve_continuous_are``)."""
    c = vehicle.r * jnp.sin(vehicle.alpha) / vehicle.I_w
    q = c * c * force_rate
    std = jnp.maximum(encoder_std, ENCODER_STD_FLOOR)
    R = std * std * encoder_period
    w = (q / R) ** 0.25
    return ObserverGains(L_omega=jnp.sqrt(2.0) * w, L_F=-(w * w) / c,
                         omega_std=jnp.sqrt(jnp.sqrt(2.0) * q ** 0.25 * R ** 0.75),
                         F_std=jnp.sqrt(jnp.sqrt(2.0) * q ** 0.75 * R ** 0.25) / c)


class Estimation(NamedTuple):
    """What the estimated belief runs on: the sensors (noise the plant's measurements get and
    the filters assume), the force observer's rates, the friction bank and its curves
    (:func:`jglocal.friction_estimation.bank_surfaces`)."""

    sensors: sn.Sensors
    observer: EstimatorConfig
    bank: fe.BankConfig
    surfaces: friction.Burckhardt

    @staticmethod
    def default() -> Estimation:
        """Default sensors (D19), observer and bank (D20), every known surface in the bank."""
        return Estimation(sensors=sn.default_sensors(),
                          observer=EstimatorConfig(force_rate=LOOP_FORCE_RATE),
                          bank=fe.BankConfig(), surfaces=fe.bank_surfaces())


class EstimatedTrace(NamedTuple):
    """What the controller believed at each sample (``[T+1, ...]``, wheels last): estimated
    force ``F_hat`` and its std ``F_std``, slip ``slip_hat`` and ``slip_std``, the bank's peak
    friction (posterior ``peak_mean``, and ``peak_limit`` the controller uses,
    :func:`jglocal.friction_estimation.peak_bounds`), the true peak
    friction under each wheel ``peak_true`` (the patch counted), the posterior ``prob
    [T+1, N, K]``, the estimated pose ``pose_hat [T+1, 3]``, body velocity ``velocity_hat
    [T+1, 2]`` and wheel speeds ``omega_hat [T+1, N]``, and ``design_point``: the operating
    point the lower layer's gains in force at each sample were designed at (the design plant's
    for the fixed layer; leaves with a leading time axis)."""

    F_hat: Array
    F_std: Array
    slip_hat: Array
    slip_std: Array
    peak_mean: Array
    peak_limit: Array
    peak_true: Array
    prob: Array
    pose_hat: Array
    velocity_hat: Array
    omega_hat: Array
    design_point: OperatingPoint


def _noise(key, k, every, shape, std, dtype):
    """Gaussian noise of one sample period: the same draw for the ``every`` steps it holds."""
    return std * jax.random.normal(jax.random.fold_in(key, k // every), shape, dtype)


def simulate_estimated_core(x0, traj, vehicle, road, ctrl: Controller, est: Estimation, key,
                            dt: float, num_steps: int, schedule_every: int | None = None,
                            limits: ScheduleLimits | None = None,
                            ) -> tuple[VehicleRun, EstimatedTrace]:
    """The traced simulation (no validation): ``num_steps`` steps of ``dt`` (scheduled:
    rounded up to whole blocks of ``schedule_every``, as in :mod:`jglocal.closed_loop`).
    ``dt``, the sensors' periods (static data of ``est.sensors``), ``schedule_every`` (None:
    the fixed lower layer ``ctrl.gain``; an int: redesign every that many steps, module
    docstring) and ``limits`` (None: :data:`ESTIMATED_LIMITS`) are Python values (they fix the
    sample steps and the loop's structure); everything else may be traced, the sensors' noise
    and bias levels included.
    Pure; vmappable over roads, keys and controllers; differentiable (reverse mode, D14) in
    every float leaf."""
    every = dict(zip(sn.Sensors._fields, _sample_steps(est, dt), strict=True))
    limits = ESTIMATED_LIMITS if limits is None else limits
    N = road.F_N.shape[0]
    dt = jnp.asarray(dt, dtype=float)
    dtype = dt.dtype
    s = est.sensors
    keys = dict(zip(sn.Sensors._fields, jax.random.split(key, len(sn.Sensors._fields)),
                    strict=True))
    rs = vehicle.r * jnp.sin(vehicle.alpha)
    gains = observer_gains(vehicle, jnp.asarray(est.observer.force_rate, dtype),
                           s.encoder.noise, every["encoder"] * dt)
    var_enc_obs = gains.omega_std ** 2
    var_acc = jnp.maximum(jnp.asarray(s.imu_accel.noise, dtype), 1e-9) ** 2
    var_yaw = jnp.maximum(jnp.asarray(s.imu_yaw_rate.noise, dtype), 1e-9) ** 2
    var_vel = jnp.maximum(jnp.asarray(s.body_velocity.noise, dtype), 1e-9) ** 2
    M = vh.force_map(vehicle)
    F_N_belief = ctrl.belief.F_N
    F_std = jnp.broadcast_to(gains.F_std, (N,))
    # what a step may do to a wheel's spin: the torque limit and a tire force of 1.5 times the
    # largest normal load, twice over (a physical step stays far inside: < 1 rad/s here)
    spin_bound = (2.0 * dt * (ctrl.torque_limit + rs * 1.5 * jnp.max(road.F_N)) / vehicle.I_w)

    def field(z, T_fn, omega_noise):
        """Plant and observer: ``z = [x (6 + 2N), omega_hat (N), F_hat (N)]``."""
        x, om_hat, F_hat = z[:6 + 2 * N], z[6 + 2 * N:6 + 3 * N], z[6 + 3 * N:]
        T = T_fn(om_hat, F_hat)
        e = x[6:6 + N] + omega_noise - om_hat
        d_om = (T - rs * F_hat) / vehicle.I_w + gains.L_omega * e
        d_F = gains.L_F * e
        return jnp.concatenate([vh.vehicle_field(x, T, vehicle, road), d_om, d_F])

    def step(carry, k, gain, phi_s):
        z, v, Pv, pose, bank, _ = carry
        x, om_hat, F_hat = z[:6 + 2 * N], z[6 + 2 * N:6 + 3 * N], z[6 + 3 * N:]
        t = k * dt
        state = vh.unpack(x)
        # what the sensors report at step k
        psi = state.twist[2] + s.imu_yaw_rate.bias + _noise(
            keys["imu_yaw_rate"], k, every["imu_yaw_rate"], (), s.imu_yaw_rate.noise, dtype)
        v_true = vh.rotation(state.pose[2]).T @ state.twist[:2]
        v_meas = v_true + s.body_velocity.bias + _noise(
            keys["body_velocity"], k, every["body_velocity"], (2,), s.body_velocity.noise,
            dtype)
        om_noise = s.encoder.bias + _noise(keys["encoder"], k, every["encoder"], (N,),
                                           s.encoder.noise, dtype)
        # the filters subtract the biases of their sensor model (calibration, D19)
        psi_c = psi - s.imu_yaw_rate.bias
        v, Pv = velocity_update(v, Pv, v_meas - s.body_velocity.bias,
                                (k % every["body_velocity"]) == 0, var_vel)
        v_t_hat = v @ M[:2] + psi_c * M[2]
        slip_hat, slip_std = slip_estimate(om_hat, jnp.broadcast_to(var_enc_obs, (N,)), v, Pv,
                                           psi_c, var_yaw, vehicle)
        bank = fe.bank_update(bank, est.bank, est.surfaces, dt, slip_hat, slip_std, F_hat,
                              F_std, F_N_belief)
        peaks = fe.peak_bounds(bank, est.bank, est.surfaces)
        belief = vh.Road(coeffs=fe.belief_coeffs(bank, est.bank, est.surfaces),
                         F_N=F_N_belief, tau=ctrl.belief.tau)
        # the upper layer on the estimated state
        twist_hat = jnp.concatenate([vh.rotation(pose[2]) @ v, psi_c[None]])
        x_hat = jnp.concatenate([pose, twist_hat, om_hat, F_hat])
        ref = reference_at(traj, t)
        cmd = upper_layer(x_hat, ref, ctrl.tracking, vehicle, belief)
        ff = feedforward(cmd.F_ref, vehicle.r, vehicle.alpha)
        trust = SLIP_TRUST ** 2 / (SLIP_TRUST ** 2 + slip_std ** 2)
        xw_ref = wheel_coordinates(cmd.F_ref, cmd.slip_ref, phi_s, vehicle.alpha)

        def torque(om_h, F_h, limit=ctrl.torque_limit):
            # the slip error counts as far as the slip is known: at low speed the estimated
            # ground speed's error is a large slip error, and the loop would feed it back
            slip = vh.slip_ratio(rs * om_h, v_t_hat, vehicle.v_eps)
            slip = cmd.slip_ref + (slip - cmd.slip_ref) * trust
            xw = wheel_coordinates(F_h, slip, phi_s, vehicle.alpha)
            return torque_command(gain, xw, xw_ref, ff, limit)

        f = partial(field, T_fn=torque, omega_noise=om_noise)
        unlimited = partial(field, T_fn=partial(torque, limit=jnp.inf), omega_noise=om_noise)
        z_next = rosenbrock2_step(f, z, dt, jacobian_of=unlimited, kinematic=vh.KINEMATIC)
        ok = jnp.all(jnp.isfinite(z_next))
        # a finite step can still be garbage: the wheels' spin cannot change faster than the
        # torque limit and the largest tire force allow (DIVERGED, D20)
        sane = jnp.all(jnp.abs(z_next[6:6 + N] - x[6:6 + N]) <= spin_bound)
        z_next = jnp.where(ok & sane, z_next, z)
        # the IMU reports each step's mean acceleration and yaw rate (delta-velocity and
        # delta-angle outputs): the tire forces move within a step, so a sample at its start
        # would integrate to a velocity that lags
        x_next = z_next[:6 + 2 * N]
        phi1 = x_next[2]
        v1 = vh.rotation(phi1).T @ x_next[3:5]
        psi_mean = (phi1 - state.pose[2]) / dt
        J = jnp.array([[0.0, -1.0], [1.0, 0.0]], dtype)
        a_mean = (v1 - v_true) / dt + psi_mean * (J @ (0.5 * (v_true + v1)))
        a_meas = a_mean + _noise(keys["imu_accel"], k, 1, (2,), s.imu_accel.noise, dtype)
        psi_meas = psi_mean + _noise(jax.random.fold_in(keys["imu_yaw_rate"], 1), k, 1, (),
                                     s.imu_yaw_rate.noise, dtype)
        v_next, Pv_next = velocity_predict(v, Pv, a_meas, psi_meas, dt, var_acc, var_yaw)
        pose_next = pose + dt * jnp.concatenate(
            [vh.rotation(pose[2] + 0.5 * dt * psi_meas) @ (0.5 * (v + v_next)), psi_meas[None]])
        local = vh.local_road(road, x, vehicle)
        rec = (x, t, ref.pose, torque(om_hat, F_hat), vh.outputs(x, vehicle, road).slip,
               cmd.F_ref, cmd.slip_ref, F_hat, slip_hat, slip_std, peaks.mean, peaks.limit,
               friction.peak_friction(local.coeffs), jnp.exp(bank.log_p), x_hat[:3], v, om_hat)
        return (z_next, v_next, Pv_next, pose_next, bank, psi_meas), (rec, ok, sane)

    # the steps: num_steps, or with the scheduled layer whole blocks (closed_loop's rounding)
    if schedule_every is None:
        block_len, total = num_steps + 1, num_steps
    else:
        block_len = int(schedule_every)
        total = scheduled_steps(num_steps, block_len)
    fixed = OperatingPoint(*(jnp.asarray(a, dtype) for a in ctrl.design_plant.op))

    def design_at(carry):
        """The gains for the next block and the heading they were designed at: the fixed ones
        (at ``phi_s = 0``, as :mod:`jglocal.closed_loop` runs them), or a redesign at the
        estimated state's schedule point (``failed``: it did not succeed)."""
        if schedule_every is None:
            return (jnp.asarray(ctrl.gain, dtype), fixed, jnp.zeros((), dtype),
                    jnp.zeros((), bool))
        z, _, _, pose, _, yaw = carry
        op = schedule_point(z[6 + 2 * N:6 + 3 * N], pose[2], yaw, limits)
        gain, status = design_gain(ctrl.design_plant._replace(op=op), ctrl.weights)
        return gain, op, op.phi, (status != 0) | ~jnp.all(jnp.isfinite(gain))

    def block(carry, ks):
        inner, gain_prev, op_prev, phi_prev = carry
        gain, op, phi_s, failed = design_at(inner)
        # the scheduled layer's last block holds only the record of the final sample: it keeps
        # the gains in force (its design is not used, and its failure does not count)
        keep = failed | (ks[0] >= total)
        gain = jnp.where(keep, gain_prev, gain)
        op = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, b, a), op, op_prev)
        phi_s = jnp.where(keep, phi_prev, phi_s)
        inner, (recs, ok, sane) = jax.lax.scan(partial(step, gain=gain, phi_s=phi_s), inner,
                                               ks)
        point = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, ks.shape + a.shape), op)
        return (inner, gain, op, phi_s), (recs, ok, sane, point, failed & (ks[0] < total))

    x0 = jnp.asarray(x0, dtype)
    state0 = vh.unpack(x0)
    z0 = jnp.concatenate([x0, state0.omega, jnp.zeros((N,), dtype)])
    v0 = vh.rotation(state0.pose[2]).T @ state0.twist[:2]
    Pv0 = jnp.asarray(est.observer.velocity_std0, dtype) ** 2 * jnp.eye(2, dtype=dtype)
    bank0 = fe.bank_init(est.bank, est.surfaces, N, dtype)
    carry0 = ((z0, v0, Pv0, state0.pose, bank0, state0.twist[2]),
              jnp.asarray(ctrl.gain, dtype), fixed, jnp.zeros((), dtype))
    # the scan runs one extra step to record the last sample (its state update is discarded);
    # the scheduled layer runs it in a block of its own, padded, and drops the padding
    samples = total + 1
    num_blocks = -(-samples // block_len)
    ks = jnp.arange(num_blocks * block_len).reshape(num_blocks, block_len)
    _, (recs, ok, sane, point, failed) = jax.lax.scan(block, carry0, ks)
    recs, ok, sane, point = jax.tree_util.tree_map(
        lambda a: a.reshape((-1,) + a.shape[2:])[:samples], (recs, ok, sane, point))
    (x, t, ref, T, slip, F_ref, slip_ref, F_hat, slip_hat, slip_std, peak_mean, peak_limit,
     peak_true, prob, pose_hat, v_hat, om_hat) = recs
    status = (jnp.where(jnp.all(ok[:-1]), 0, int(RunStatus.NONFINITE))
              + jnp.where(jnp.all(sane[:-1] | ~ok[:-1]), 0, int(RunStatus.DIVERGED))
              + jnp.where(jnp.any(failed), int(RunStatus.DESIGN_FAILED), 0)
              ).astype(jnp.int32)
    run = VehicleRun(t=t, x=x, ref=ref, torque=T, slip=slip, F_ref=F_ref, slip_ref=slip_ref,
                     status=status)
    trace = EstimatedTrace(F_hat=F_hat, F_std=jnp.broadcast_to(F_std, F_hat.shape),
                           slip_hat=slip_hat, slip_std=slip_std, peak_mean=peak_mean,
                           peak_limit=peak_limit, peak_true=peak_true, prob=prob,
                           pose_hat=pose_hat, velocity_hat=v_hat, omega_hat=om_hat,
                           design_point=point)
    return run, trace


def check_estimation(est: Estimation, dt: float) -> None:
    """Sensors (:func:`jglocal.sensors.check_sensors`), observer rates
    (:func:`jglocal.estimation.check_config`) and bank (:func:`check_bank`), naming the bad
    quantity."""
    if not isinstance(est, Estimation):
        raise TypeError(f"est must be a jglocal.estimated_loop.Estimation, got "
                        f"{type(est).__name__}")
    sn.check_sensors(est.sensors, dt)
    for name in ("imu_accel", "imu_yaw_rate"):
        period = float(getattr(est.sensors, name).period)
        if abs(period - float(dt)) > 1e-9 * float(dt):
            raise ValueError(f"{name}.period = {period:g} s: in the closed loop the IMU reports "
                             f"every step's mean (dt = {float(dt):g} s); set its period to dt")
    check_config(est.observer)
    fe.check_bank(est.bank, est.surfaces)


def _sample_steps(est: Estimation, dt: float) -> tuple:
    """Steps per sample of each sensor (static: they fix which steps draw new noise)."""
    return tuple(sn.steps_per_sample(spec.period, dt) for spec in est.sensors)


@partial(jax.jit, static_argnums=(6, 8, 9, 10))
def _simulate(x0, traj, vehicle, road, ctrl, est, num_steps, key, dt, schedule_every, limits):
    return simulate_estimated_core(x0, traj, vehicle, road, ctrl, est, key, dt, num_steps,
                                   schedule_every, limits)


def _arrays(est: Estimation) -> Estimation:
    """``est`` with every leaf a float array: the sensors' noise and bias levels, the observer's
    rates, the bank and its curves. The sensors' periods are static data of the tree
    (:class:`jglocal.sensors.SensorSpec`), so each set of periods compiles its own loop and
    every noise level shares it (docs/design.md#D19 "Traced noise")."""
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=float), est)


def simulate_estimated(x0: Array, traj: Trajectory, vehicle: Vehicle, road: vh.Road,
                       ctrl: Controller, *, key: Array, est: Estimation | None = None,
                       dt: float = DEFAULT_DT, num_steps: int | None = None,
                       scheduled: bool = False, schedule_every: int = 20,
                       limits: ScheduleLimits | None = None,
                       ) -> tuple[VehicleRun, EstimatedTrace]:
    """Simulate the closed loop on sensors and estimates (module docstring) from
    ``x0 [6 + 2N]``. ``ctrl`` is a controller of :func:`jglocal.closed_loop.make_controller`:
    its fixed gain, or with ``scheduled`` a redesign every ``schedule_every`` steps at the
    estimated state (within ``limits``, default :data:`ESTIMATED_LIMITS`: wheel speeds held
    at >= 20 rad/s); its ``belief`` supplies only the static normal loads
    and relaxation times (the curves come from the bank). ``key`` seeds every sensor's noise.
    Inputs are validated in Python, errors naming the quantity."""
    est = Estimation.default() if est is None else est
    _check_time(traj, dt)
    if num_steps is None:
        num_steps = num_steps_for(traj, dt)
    _check(x0, traj, vehicle, road, ctrl, dt, num_steps, schedule_every)
    check_estimation(est, dt)
    limits = _limits(scheduled, limits)
    run, trace = _simulate(x0, traj, vehicle, road, ctrl, _arrays(est), num_steps, key,
                           float(dt), _schedule(scheduled, schedule_every), limits)
    return run._replace(status=_flag_step(run.status, ctrl, dt)), trace


def estimated_metrics(x0, traj, vehicle, roads: vh.Road, ctrl: Controller, keys: Array, *,
                      est: Estimation | None = None, dt: float = DEFAULT_DT,
                      num_steps: int | None = None, scheduled: bool = False,
                      schedule_every: int = 20, limits: ScheduleLimits | None = None,
                      chunk_size: int = 256, mesh: jax.sharding.Mesh | None = None,
                      progress=None) -> tuple[RunMetrics, Array]:
    """``(RunMetrics [B], status [B])`` (numpy) of the estimated belief on a batch of roads
    ``[B, N]`` with one key per scenario (``keys [B]``), vmapped in chunks of ``chunk_size``
    (metrics only, so memory stays flat; the last chunk is padded), validated and flagged
    (``STEP_TOO_LONG``) as :func:`jglocal.closed_loop.simulate_many` does; ``scheduled``,
    ``schedule_every`` and ``limits`` as in :func:`simulate_estimated`. With a ``mesh``
    (:func:`jglocal.distributed.scenario_mesh`: every device of every process, D18) each chunk,
    rounded up to a multiple of its devices, is split over them, and every process gets every
    scenario's metrics (every process must call it with the same inputs).
    ``progress(done, total)`` is called after each chunk."""
    est = Estimation.default() if est is None else est
    _check_time(traj, dt)
    if num_steps is None:
        num_steps = num_steps_for(traj, dt)
    B = _batch_size(roads, "roads")
    _check(x0, traj, vehicle, jax.tree_util.tree_map(lambda a: a[0], roads), ctrl, dt,
           num_steps, schedule_every)
    check_estimation(est, dt)
    if np.shape(keys)[0] != B:
        raise ValueError(f"keys must have one key per road ({B}), got {np.shape(keys)[0]}")
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
    arrays = _arrays(est)
    limits = _limits(scheduled, limits)
    schedule = _schedule(scheduled, schedule_every)
    if mesh is not None:
        from jglocal import distributed

        data, impl = _key_data(keys)
        mapped = _sharded(mesh, num_steps, float(dt), schedule, limits, impl)
        metrics, status = distributed.map_sharded(
            mapped, (roads, data), (jnp.asarray(x0, dtype=float), traj, vehicle, ctrl, arrays),
            chunk=int(chunk_size), mesh=mesh, progress=progress)
        return metrics, _flag_step(status, ctrl, dt)
    chunk = min(int(chunk_size), B)
    metrics, status = [], []
    for start in range(0, B, chunk):
        n = min(chunk, B - start)
        # the last chunk is padded (closed_loop's padding; keys by repeating the first)
        k = keys[start:start + n]
        k = jnp.concatenate([k, jnp.repeat(k[:1], chunk - n, axis=0)]) if n < chunk else k
        m, st = _metrics_chunk(x0, traj, vehicle, _chunk(roads, start, chunk), ctrl, arrays,
                               num_steps, k, float(dt), schedule, limits)
        metrics.append(jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[:n], m))
        status.append(np.asarray(st)[:n])
        if progress is not None:
            progress(start + n, B)
    merged = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *metrics)
    return merged, _flag_step(np.concatenate(status), ctrl, dt)


def _schedule(scheduled, schedule_every) -> int | None:
    """The core's ``schedule_every``: None for the fixed lower layer."""
    return int(schedule_every) if scheduled else None


def _limits(scheduled, limits) -> ScheduleLimits:
    """The core's ``limits``: the default for None, and for the fixed layer (which does not use
    them) always the default, so that it compiles one loop whatever is passed."""
    return ESTIMATED_LIMITS if limits is None or not scheduled else limits


def _metrics_batch(x0, traj, vehicle, roads, ctrl, est, num_steps, keys, dt, schedule_every,
                   limits):
    def one(road, key):
        run, _ = simulate_estimated_core(x0, traj, vehicle, road, ctrl, est, key, dt, num_steps,
                                         schedule_every, limits)
        return run_metrics(run), run.status

    return jax.vmap(one)(roads, keys)


_metrics_chunk = jax.jit(_metrics_batch, static_argnums=(6, 8, 9, 10))


def _key_data(keys):
    """Host ``(data, impl)`` of a batch of keys: typed keys as their raw data and their
    implementation (a global array is built from numpy), raw ``uint32`` keys as they are."""
    if jnp.issubdtype(jnp.asarray(keys).dtype, jax.dtypes.prng_key):
        return np.asarray(jax.random.key_data(keys)), jax.random.key_impl(keys)
    return np.asarray(keys), None


#: One sharded program per mesh and static configuration (built on first use).
_SHARDED: dict = {}


def _sharded(mesh, num_steps, dt, schedule_every, limits, impl):
    """``jit(shard_map(...))`` of the metrics batch on ``mesh``: roads and key data split over
    its devices, the rest replicated (:func:`jglocal.distributed.shard_batched`)."""
    from jglocal import distributed

    cache_key = (mesh, num_steps, dt, schedule_every, limits, impl)
    if cache_key not in _SHARDED:
        def batch(roads, key_data, x0, traj, vehicle, ctrl, est):
            keys = key_data if impl is None else jax.random.wrap_key_data(key_data, impl=impl)
            return _metrics_batch(x0, traj, vehicle, roads, ctrl, est, num_steps, keys, dt,
                                  schedule_every, limits)

        _SHARDED[cache_key] = distributed.shard_batched(batch, 2, 5, mesh)
    return _SHARDED[cache_key]
