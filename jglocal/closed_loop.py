"""Closed-loop simulation of the vehicle: upper layer + hierarchical LQR lower layer + plant.

One scenario, one maneuver; batch with ``jax.vmap`` (over roads, controllers or
trajectories); jitted at this boundary. Time stepping is ``lax.scan`` with the L-stable
Rosenbrock method :func:`jglocal.rollout.rosenbrock2_step` at a fixed step ``dt`` (default
:data:`DEFAULT_DT` = 2 ms; tests/test_vehicle.py shows that halving it changes the path by
less than 10 % of the tracking error). The lower layer (the hierarchical LQR torque loop, where the
stiffness is) acts continuously inside the integrated field; the upper layer is a sampled
controller that runs once per step (``1 / dt`` = 500 Hz by default, zero-order hold), as upper
layers do on real vehicles. The scheduled variant holds its lower-layer gains for
``schedule_every`` steps between redesigns.

Outputs are plain arrays, time axis first. A step that would produce a non-finite state is
not taken (the state keeps its last finite value, time moves on) and ``status`` carries
:attr:`RunStatus.NONFINITE`: never NaN in the state.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import _xla, runtime
from jglocal.lower import (
    ScheduleLimits,
    design_gain,
    feedforward,
    schedule_point,
    torque_command,
    wheel_coordinates,
)
from jglocal.params import (
    Plant,
    Vehicle,
    Weights,
    check_plant,
    check_weights,
    is_concrete,
    strong_floats,
)
from jglocal.rollout import rosenbrock2_factored_step, rosenbrock2_factors, rosenbrock2_step
from jglocal.status import StatusFlags
from jglocal.trajectory import Trajectory, check_trajectory, reference_at
from jglocal.upper import TrackingGains, UpperCommand, upper_layer
from jglocal.vehicle import (
    KINEMATIC,
    Road,
    check_road,
    check_vehicle,
    local_road,
    outputs,
    vehicle_field,
)

__all__ = [
    "Controller",
    "VehicleRun",
    "RunMetrics",
    "DEFAULT_DT",
    "RunStatus",
    "closed_loop_field",
    "lower_layer_torque",
    "make_controller",
    "DEFAULT_TORQUE_LIMIT",
    "simulate",
    "run_metrics",
    "num_steps_for",
    "scheduled_steps",
    "step_ratio",
    "MAX_STEP_RATIO",
    "simulate_many",
    "compile_many",
    "TorqueStats",
    "torque_stats",
    "step_convergence",
    "COMPILER_OPTIONS",
]

DEFAULT_DT = 2e-3  # s; see the module docstring and tests/test_vehicle.py (step halving)

#: XLA options the vehicle simulations (here, and the vehicle tuner's step) are compiled with:
#: on CPU, no YNNPACK fusions. XLA CPU hands each tiny product of the step (the 14-state
#: Jacobian's solves, the controller's gains) to YNNPACK as a kernel of its own; its own
#: emitters fuse them with their neighbours (docs/design.md#D14 "Compiled without YNNPACK").
#: Other backends ignore the option. jaxlib releases before 0.9 have neither the YNNPACK
#: fusions nor the option, and their XLA rejects an option it does not know, so there the
#: dictionary is empty (docs/design.md#D14-no-ynn). JAX takes compiler options on a top-level
#: jit only: the jitted simulations here are entry points (their inputs are validated on the
#: host); inside another trace use :func:`simulate_core`.
COMPILER_OPTIONS = ({"xla_cpu_experimental_ynn_fusion_type": ""}
                    if runtime.jaxlib_release() >= (0, 9) else {})


class RunStatus(StatusFlags):
    """Bit flags of ``VehicleRun.status`` (0 = OK; :meth:`describe` names them)."""

    #: A step would have produced a non-finite state; it was not taken.
    NONFINITE = 1
    #: A scheduled redesign failed; the previous gains were kept.
    DESIGN_FAILED = 2
    #: ``dt * (fastest lower-layer pole) > MAX_STEP_RATIO``: the results are not trusted.
    STEP_TOO_LONG = 4
    #: A step changed a wheel's spin by more than twice what the torque limit and a tire force
    #: of 1.5 times the largest normal load could in one step (an integrator failure, not
    #: physics); it was not taken.
    #: Checked by :mod:`jglocal.estimated_loop` (docs/design.md#D20).
    DIVERGED = 8


#: Largest ``dt * rho(A_cl)`` (rho: spectral radius of the lower layer's design closed loop)
#: for which a run is trusted. L-stability keeps a longer step bounded, but a torque loop far
#: faster than the step runs into its limit every step and the result is the integrator's:
#: the paper's Fig. 4 weights (rho = 7.2e4 rad/s) leave a 2 m straight ~1 m off at dt = 2 ms
#: (ratio 143) and track to micrometres at 31 us (ratio 2.2). vehicle_weights: 3.2 at 2 ms,
#: metrics within 1 % of dt = 0.25 ms; at ratio 6 to 12 the path is within 7-20 % but peak
#: torques are up to 2x off (experiments/maneuvers.py, maneuvers_dt_check.json).
MAX_STEP_RATIO = 4.0


class Controller(NamedTuple):
    """Everything the two layers need (a pytree; vmappable over any leaf).

    tracking: upper-layer gains; gain: ``[N, 4N]`` fixed lower-layer network gain (eq. 9);
    weights and design_plant: used by the scheduled variant, which redesigns on
    ``design_plant`` at the current operating point; torque_limit: ``T_max`` [N m];
    belief: the road the controller assumes (allocation limits and slip references).
    """

    tracking: TrackingGains
    gain: Array
    weights: Weights
    design_plant: Plant
    torque_limit: Array | float
    belief: Road


class VehicleRun(NamedTuple):
    """A simulated run (T steps). ``t [T+1]``; ``x [T+1, 6 + 2N]`` plant states;
    ``ref [T+1, 3]`` reference poses; ``torque [T+1, N]``, ``slip [T+1, N]``,
    ``F_ref [T+1, N]``, ``slip_ref [T+1, N]`` evaluated at each sample; ``status`` scalar int
    (0 = OK, else :class:`RunStatus` bits)."""

    t: Array
    x: Array
    ref: Array
    torque: Array
    slip: Array
    F_ref: Array
    slip_ref: Array
    status: Array


def lower_layer_torque(x: Array, cmd: UpperCommand, vehicle: Vehicle, road: Road,
                       ctrl: Controller, gain: Array, phi_s: Array) -> Array:
    """``[N]`` lower-layer torques at plant state ``x`` for the upper layer's command ``cmd``."""
    out = outputs(x, vehicle, road)
    F = x[6 + road.F_N.shape[0]:]
    xw = wheel_coordinates(F, out.slip, phi_s, vehicle.alpha)
    xw_ref = wheel_coordinates(cmd.F_ref, cmd.slip_ref, phi_s, vehicle.alpha)
    return torque_command(gain, xw, xw_ref, feedforward(cmd.F_ref, vehicle.r, vehicle.alpha),
                          ctrl.torque_limit)


def closed_loop_field(x: Array, cmd: UpperCommand, vehicle: Vehicle, road: Road,
                      ctrl: Controller, gain: Array, phi_s: Array) -> Array:
    """``dx/dt`` of the plant under the continuous lower layer, for a held upper-layer
    command ``cmd`` (the upper layer is sampled once per step: module docstring)."""
    T = lower_layer_torque(x, cmd, vehicle, road, ctrl, gain, phi_s)
    return vehicle_field(x, T, vehicle, road)


def design_closed_loop(ctrl: Controller) -> Array:
    """``A_net + B F [4N, 4N]``: the eq. (4) design model under the controller's fixed gain
    (traced; the spectral radius of this matrix sets how short the step must be)."""
    from jglocal.linearize import linearize

    lin = linearize(ctrl.design_plant)
    return lin.A_net + lin.B @ ctrl.gain


def step_ratio(ctrl: Controller, dt: float) -> float:
    """``dt`` times the spectral radius of :func:`design_closed_loop` (eager, numpy); a run
    with a ratio above :data:`MAX_STEP_RATIO` gets :attr:`RunStatus.STEP_TOO_LONG`."""
    A = np.asarray(design_closed_loop(ctrl))
    return float(dt) * float(np.max(np.abs(np.linalg.eigvals(A))))


def _flag_step(status, ctrl, dt):
    """Add :attr:`RunStatus.STEP_TOO_LONG` (and warn) when the step is too long for the lower
    layer."""
    if not is_concrete(ctrl, dt):
        return status
    ratio = step_ratio(ctrl, dt)
    if ratio <= MAX_STEP_RATIO:
        return status
    import warnings

    warnings.warn(f"dt = {float(dt):.3g} s is too long for this lower layer: dt * rho(A_cl) = "
                  f"{ratio:.3g} > {MAX_STEP_RATIO} (its fastest pole is {ratio / float(dt):.3g} "
                  f"rad/s); use dt <= {MAX_STEP_RATIO * float(dt) / ratio:.2g} s. The run is "
                  "flagged STEP_TOO_LONG.", stacklevel=3)
    return status | RunStatus.STEP_TOO_LONG


def num_steps_for(traj: Trajectory, dt: float = DEFAULT_DT) -> int:
    """Steps that cover the trajectory's last waypoint."""
    return int(np.ceil(float(np.asarray(traj.t)[-1]) / dt - 1e-9))


def _check_time(traj, dt) -> None:
    check_trajectory(traj)
    if is_concrete(dt) and not (np.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"dt must be finite and > 0, got {float(dt)}")


def _check(x0, traj, vehicle, road, ctrl, dt, num_steps, schedule_every) -> None:
    check_vehicle(vehicle)
    N = np.shape(road.F_N)[0] if np.ndim(road.F_N) == 1 else -1
    if N < 1:
        raise ValueError(f"road.F_N must be a 1-D [N] array, got shape {np.shape(road.F_N)}")
    check_road(road, N)
    check_road(ctrl.belief, N, name="controller.belief")
    _check_time(traj, dt)
    check_plant(ctrl.design_plant)
    check_weights(ctrl.weights, N)
    if tuple(np.shape(x0)) != (6 + 2 * N,):
        raise ValueError(f"x0 must have shape ({6 + 2 * N},), got {np.shape(x0)}")
    if tuple(np.shape(ctrl.gain)) != (N, 4 * N):
        raise ValueError(f"controller.gain must have shape ({N}, {4 * N}), got "
                         f"{np.shape(ctrl.gain)}")
    if not (isinstance(num_steps, int) and num_steps >= 1):
        raise ValueError(f"num_steps must be a positive int, got {num_steps!r}")
    if not (isinstance(schedule_every, int) and schedule_every >= 1):
        raise ValueError(f"schedule_every must be a positive int, got {schedule_every!r}")
    if is_concrete(x0, ctrl, dt):
        if not np.all(np.isfinite(np.asarray(x0))):
            raise ValueError("x0 contains non-finite values")
        T_max = np.asarray(ctrl.torque_limit, dtype=float)
        if not (np.all(np.isfinite(T_max)) and np.all(T_max >= 0)):
            raise ValueError(f"controller.torque_limit must be finite and >= 0, got {T_max}")
        if not np.all(np.isfinite(np.asarray(ctrl.gain))):
            raise ValueError("controller.gain contains non-finite values (a failed design?)")


DEFAULT_LIMITS = ScheduleLimits()


def scheduled_steps(num_steps: int, schedule_every: int) -> int:
    """The steps a scheduled run takes: ``num_steps`` rounded up to whole blocks of
    ``schedule_every`` (each block starts with a redesign)."""
    return int(schedule_every) * -(-int(num_steps) // int(schedule_every))


def simulate(x0: Array, traj: Trajectory, vehicle: Vehicle, road: Road, ctrl: Controller, *,
             dt: float = DEFAULT_DT, num_steps: int | None = None, scheduled: bool = False,
             schedule_every: int = 20, limits: ScheduleLimits = DEFAULT_LIMITS,
             jacobian_every: int = 1) -> VehicleRun:
    """Simulate the closed loop from ``x0 [6 + 2N]`` for ``num_steps`` steps of ``dt``.

    ``num_steps`` defaults to the trajectory's duration. ``scheduled`` redesigns the lower layer
    every ``schedule_every`` steps at :func:`jglocal.lower.schedule_point` of the current state
    (``num_steps`` is rounded up to a multiple of it); otherwise ``ctrl.gain`` is used
    throughout. Inputs are validated in Python (errors name the quantity); vmap over scenarios
    with :func:`simulate_many` (metrics only) or ``jax.vmap`` of :func:`simulate_core`.

    ``jacobian_every = k > 1`` (opt-in) factors each step's ``W`` only every ``k`` steps (and
    at every redesign) and reuses it in between: a W-method stays second order for any ``W``.
    At ``k = 10`` about 1.6x faster per step at batch 1,024; on the diagonal maneuver the
    max path errors of 1,024 Monte Carlo roads moved by at most 0.15 mm (final errors 0.9 mm),
    and on the step-halving cases the path and heading hold the default's criteria while the
    peak slip at split-friction corners moves up to 1.4x the default step's own error (D14
    "Frozen Jacobian"). The default, 1, is the method the step-halving tests hold to its
    accuracy.
    """
    _check_time(traj, dt)
    if num_steps is None:
        num_steps = num_steps_for(traj, dt)
    _check(x0, traj, vehicle, road, ctrl, dt, num_steps, schedule_every)
    _check_jacobian_every(jacobian_every)
    if not scheduled:
        schedule_every = num_steps
    num_blocks = -(-num_steps // schedule_every)
    run = _simulate(x0, traj, vehicle, road, ctrl, jnp.asarray(dt), num_blocks,
                    schedule_every, scheduled, limits, int(jacobian_every))
    return run._replace(status=_flag_step(run.status, ctrl, dt))


@partial(jax.jit, static_argnums=(6, 7, 8, 9, 10), compiler_options=COMPILER_OPTIONS)
def _simulate(x0, traj, vehicle, road, ctrl, dt, num_blocks, block_len, scheduled, limits,
              jacobian_every=1):
    return simulate_core(x0, traj, vehicle, road, ctrl, dt, num_blocks, block_len, scheduled,
                         limits, jacobian_every)


def simulate_core(x0, traj, vehicle, road, ctrl, dt, num_blocks: int, block_len: int,
                  scheduled: bool, limits: ScheduleLimits = DEFAULT_LIMITS,
                  jacobian_every: int = 1) -> VehicleRun:
    """The traced simulation (no validation): ``num_blocks * block_len`` steps. Pure;
    vmappable; differentiable (reverse mode, D14) in every float leaf of ``ctrl``, ``road``
    and ``vehicle``. ``jacobian_every = k > 1`` reuses each Rosenbrock step's factored ``W``
    for ``k`` steps (and refreshes it at every redesign): opt-in, D14 "Frozen Jacobian"."""
    N = road.F_N.shape[0]
    x0 = jnp.asarray(x0, dtype=dt.dtype)
    num_steps = num_blocks * block_len
    # The step times and the references do not depend on the state: they are computed before
    # the time-step scan, all at once, and read by each step (D14 "References outside the
    # loop"). The times are the running sum t_{k+1} = t_k + dt the loop used to carry.
    t_end, ts = jax.lax.scan(lambda t, _: (t + dt, t), jnp.zeros((), dt.dtype), None,
                             length=num_steps)
    refs = jax.vmap(partial(reference_at, traj))(ts)
    per_block = jax.tree_util.tree_map(
        lambda a: a.reshape((num_blocks, block_len) + a.shape[1:]), (ts, refs))

    def gains_at(x):
        if not scheduled:
            return ctrl.gain, jnp.zeros((), dt.dtype), jnp.zeros((), jnp.int32)
        op = schedule_point(x[6:6 + N], x[2], x[5], limits)
        gain, status = design_gain(ctrl.design_plant._replace(op=op), ctrl.weights)
        return gain, op.phi, status

    def sample(x, t, ref, gain, phi_s):
        cmd = upper_layer(x, ref, ctrl.tracking, vehicle, local_road(ctrl.belief, x, vehicle))
        # computed once per step: XLA would fuse the allocation into the field's consumers and
        # recompute it there, a third of the step's kernel time (D14 "The upper layer's
        # command, computed once"); the step time is unknown to the compiler and unbatched
        cmd = _xla.materialize(cmd, t)
        T = lower_layer_torque(x, cmd, vehicle, road, ctrl, gain, phi_s)
        slip = outputs(x, vehicle, road).slip
        return cmd, (x, t, ref.pose, T, slip, cmd.F_ref, cmd.slip_ref)

    def fields(cmd, gain, phi_s):
        """The loop's field under ``cmd``, and the one W's Jacobian is taken of: the loop
        without the torque limit. Where the limit is active the exact Jacobian has no feedback
        and the step turns explicit on the stiff slip mode (chatter between +/-T_max). The
        Rosenbrock method is second order for any W (a W-method)."""
        field = partial(closed_loop_field, cmd=cmd, vehicle=vehicle, road=road, ctrl=ctrl,
                        gain=gain, phi_s=phi_s)
        unlimited = partial(closed_loop_field, cmd=cmd, vehicle=vehicle, road=road,
                            ctrl=ctrl._replace(torque_limit=jnp.inf), gain=gain, phi_s=phi_s)
        return field, unlimited

    # Status flags are recorded per step and reduced after the scans, not carried: an integer
    # bit set in the scan carry made XLA's CPU compiler crash (segfault) under reverse-mode
    # differentiation (jax 0.10.2).
    def step(x, t_ref, gain, phi_s, factors=None):
        """One step: on the Jacobian at ``x``, or on the given ``factors`` of an earlier
        one (the frozen Jacobian)."""
        cmd, rec = sample(x, *t_ref, gain, phi_s)
        field, unlimited = fields(cmd, gain, phi_s)
        if factors is None:
            x_next = rosenbrock2_step(field, x, dt, jacobian_of=unlimited, kinematic=KINEMATIC)
        else:
            x_next = rosenbrock2_factored_step(field, x, dt, factors, kinematic=KINEMATIC)
        ok = jnp.all(jnp.isfinite(x_next))
        return jnp.where(ok, x_next, x), (rec, ok)

    def factors_at(x, t_ref, gain, phi_s):
        """W's factors from the Jacobian the step at ``x`` would use."""
        cmd, _ = sample(x, *t_ref, gain, phi_s)
        _, unlimited = fields(cmd, gain, phi_s)
        return rosenbrock2_factors(jax.jacfwd(unlimited)(x), dt, kinematic=KINEMATIC)

    def frozen_group(x, t_ref, gain, phi_s):
        """Steps on one factorization, from the Jacobian at the group's first state."""
        first = jax.tree_util.tree_map(lambda a: a[0], t_ref)
        factors = factors_at(x, first, gain, phi_s)
        return jax.lax.scan(partial(step, gain=gain, phi_s=phi_s, factors=factors), x, t_ref)

    def frozen_block(x, t_ref, gain, phi_s):
        """A block's steps in groups of ``jacobian_every`` (the last one shorter where the
        block is not a multiple): a redesign starts a group, so its gains' Jacobian is used."""
        groups, rest = divmod(block_len, jacobian_every)
        head = jax.tree_util.tree_map(
            lambda a: a[:groups * jacobian_every].reshape(
                (groups, jacobian_every) + a.shape[1:]), t_ref)
        x, out = jax.lax.scan(partial(frozen_group, gain=gain, phi_s=phi_s), x, head)
        out = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), out)
        if rest:
            tail = jax.tree_util.tree_map(lambda a: a[groups * jacobian_every:], t_ref)
            x, last = frozen_group(x, tail, gain, phi_s)
            out = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), out, last)
        return x, out

    def block(carry, t_ref):
        x, gain_prev, phi_prev = carry
        gain, phi_s, dstatus = gains_at(x)
        failed = (dstatus != 0) | ~jnp.all(jnp.isfinite(gain))
        gain = jnp.where(failed, gain_prev, gain)
        phi_s = jnp.where(failed, phi_prev, phi_s)
        if jacobian_every == 1:
            x, (recs, ok) = jax.lax.scan(partial(step, gain=gain, phi_s=phi_s), x, t_ref)
        else:
            x, (recs, ok) = frozen_block(x, t_ref, gain, phi_s)
        return (x, gain, phi_s), (recs, ok, failed)

    init = (x0, jnp.asarray(ctrl.gain, dt.dtype), jnp.zeros((), dt.dtype))
    (x_end, gain_end, phi_end), (recs, ok, failed) = jax.lax.scan(block, init, per_block)
    status = (jnp.where(jnp.all(ok), 0, int(RunStatus.NONFINITE))
              + jnp.where(jnp.any(failed), int(RunStatus.DESIGN_FAILED), 0)).astype(jnp.int32)
    recs = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), recs)
    _, last = sample(x_end, t_end, reference_at(traj, t_end), gain_end, phi_end)
    x, t, ref, T, slip, F_ref, slip_ref = (
        jnp.concatenate([a, b[None]], axis=0) for a, b in zip(recs, last, strict=True)
    )
    return VehicleRun(t=t, x=x, ref=ref, torque=T, slip=slip, F_ref=F_ref, slip_ref=slip_ref,
                      status=status)


class RunMetrics(NamedTuple):
    """Scalar summaries of a run: position error RMS and max (m), final position error (m),
    max heading error (rad), peak ``|slip|``, peak ``|T|`` (N m), RMS torque (N m)."""

    rms_path_error: Array
    max_path_error: Array
    final_error: Array
    max_heading_error: Array
    peak_slip: Array
    peak_torque: Array
    rms_torque: Array


def run_metrics(run: VehicleRun) -> RunMetrics:
    """Exact (non-smooth) metrics of a run; vmappable."""
    e = jnp.linalg.norm(run.x[:, :2] - run.ref[:, :2], axis=-1)
    dphi = run.x[:, 2] - run.ref[:, 2]
    e_phi = jnp.abs(jnp.arctan2(jnp.sin(dphi), jnp.cos(dphi)))
    return RunMetrics(
        rms_path_error=jnp.sqrt(jnp.mean(e ** 2)),
        max_path_error=jnp.max(e),
        final_error=e[-1],
        max_heading_error=jnp.max(e_phi),
        peak_slip=jnp.max(jnp.abs(run.slip)),
        peak_torque=jnp.max(jnp.abs(run.torque)),
        rms_torque=jnp.sqrt(jnp.mean(run.torque ** 2)),
    )


#: Default torque limit per wheel [N m]: 1.27x what the peak friction on dry concrete can react
#: (r sin(alpha) mu_peak F_N = 0.05 * 0.707 * 1.090 * 122.6 = 4.7 N m; D14).
DEFAULT_TORQUE_LIMIT = 6.0


class TorqueStats(NamedTuple):
    """Torque summaries of a run: peak ``|T|`` and RMS ``T`` over samples and wheels (N m, as
    in :class:`RunMetrics`), the fraction of (sample, wheel) pairs at the torque limit, and
    torque sign reversals per second (mean over wheels)."""

    peak_torque: Array
    rms_torque: Array
    saturation_fraction: Array
    torque_reversals_per_s: Array


def torque_stats(run: VehicleRun, torque_limit: Array | float = DEFAULT_TORQUE_LIMIT, *,
                 at_limit: float = 0.999, band: float = 0.05) -> TorqueStats:
    """Torque statistics of a run against ``torque_limit`` (scalar or ``[N]``); vmappable.

    A sample is at the limit when ``|T| >= at_limit * T_max``. A reversal is a change of sign
    between a wheel's successive samples outside the band ``|T| <= band * T_max`` (from above
    ``+band T_max`` to below ``-band T_max`` or back; flicker near zero is ignored), counted
    per wheel and divided by the run's duration: both small for a smooth loop, large for
    bang-bang."""
    return _torque_stats(jnp.asarray(run.torque), jnp.asarray(run.t), torque_limit, at_limit,
                         band)


@jax.jit
def _torque_stats(T, t, torque_limit, at_limit, band) -> TorqueStats:
    T_max = jnp.asarray(torque_limit, T.dtype)
    sign = jnp.where(T > band * T_max, 1, jnp.where(T < -band * T_max, -1, 0))
    # For each sample, the index of the wheel's latest signed sample before it (-1: none).
    index = jnp.where(sign != 0, jnp.arange(T.shape[0])[:, None], -1)
    before = jnp.concatenate([jnp.full_like(index[:1], -1),
                              jax.lax.cummax(index, axis=0)[:-1]])
    previous = jnp.take_along_axis(sign, jnp.maximum(before, 0), axis=0)
    flips = (sign != 0) & (before >= 0) & (previous != sign)
    return TorqueStats(
        peak_torque=jnp.max(jnp.abs(T)),
        rms_torque=jnp.sqrt(jnp.mean(T ** 2)),
        saturation_fraction=jnp.mean((jnp.abs(T) >= at_limit * T_max).astype(T.dtype)),
        torque_reversals_per_s=jnp.mean(jnp.sum(flips, axis=0).astype(T.dtype))
        / (t[-1] - t[0]),
    )


def _metric_floats(run: VehicleRun) -> dict:
    return {k: float(v) for k, v in run_metrics(run)._asdict().items()}


def step_convergence(x0: Array, traj: Trajectory, vehicle: Vehicle, road: Road,
                     controllers: Mapping[str, Controller], dts: Sequence[float], *,
                     measure: Callable[[VehicleRun], Mapping[str, float]] | None = None,
                     keys: Sequence[str] = ("rms_path_error",), rtol: float = 0.1,
                     atol: float = 1e-4, scheduled: bool = False, schedule_every: int = 20,
                     limits: ScheduleLimits = DEFAULT_LIMITS,
                     ) -> tuple[list[dict], dict[str, VehicleRun]]:
    """Whether runs have converged in the step ``dt`` (D13): each controller simulated on
    ``traj`` (its whole duration) at every step of ``dts``, coarsest first.

    Returns rows, per controller and step in order, ``{"controller", "dt", **measure(run),
    "converged"}`` (``measure`` defaults to the :func:`run_metrics` fields as floats), and each
    controller's run at the finest step (numpy). ``converged``, the same on every row of a
    controller: for every key in ``keys``, ``|coarsest - finest| <= rtol * |finest| + atol``.
    Runs above :data:`MAX_STEP_RATIO` warn and carry ``STEP_TOO_LONG`` as in :func:`simulate`.
    """
    dts = [float(dt) for dt in dts]
    if len(dts) < 2 or not all(a > b > 0 for a, b in zip(dts[:-1], dts[1:], strict=False)):
        raise ValueError(f"dts must be >= 2 positive steps, strictly decreasing; got {dts}")
    measure = _metric_floats if measure is None else measure
    rows, finest = [], {}
    for name, ctrl in controllers.items():
        per = []
        for dt in dts:
            run = jax.device_get(simulate(x0, traj, vehicle, road, ctrl, dt=dt,
                                          scheduled=scheduled, schedule_every=schedule_every,
                                          limits=limits))
            per.append({"controller": name, "dt": dt, **measure(run)})
        missing = [k for k in keys if k not in per[0]]
        if missing:
            raise KeyError(f"step_convergence: measure gives no {missing} (it gives "
                           f"{list(per[0])[2:]})")
        converged = all(abs(per[0][k] - per[-1][k]) <= rtol * abs(per[-1][k]) + atol
                        for k in keys)
        rows += [{**row, "converged": bool(converged)} for row in per]
        finest[name] = run
    return rows, finest


def make_controller(weights: Weights, belief: Road, *, design_plant: Plant | None = None,
                    tracking: TrackingGains | None = None,
                    torque_limit: float = DEFAULT_TORQUE_LIMIT) -> Controller:
    """A controller with the fixed lower layer designed once on ``design_plant`` (default: the
    default plant (D8) at the Sec. V operating point, omega_i = 20 rad/s, phi = phi_dot = 0).
    Raises if that design fails (:func:`jglocal.hlqr.design` names the wheel).

    Float leaves of the weights, gains and plant that are weakly typed (Python floats, or
    arrays made from them such as ``jnp.full(shape, 10.0)``) become strongly typed float
    arrays, so that controllers of the same shapes share one compiled simulation (a weak leaf
    where another controller has a strong one retraces and recompiles it)."""
    from jglocal.hlqr import design
    from jglocal.params import default_plant
    from jglocal.upper import default_tracking

    design_plant = default_plant() if design_plant is None else design_plant
    d = design(design_plant, weights)
    return strong_floats(
        Controller(tracking=default_tracking() if tracking is None else tracking,
                   gain=d.F, weights=weights, design_plant=design_plant,
                   torque_limit=jnp.asarray(torque_limit, dtype=float), belief=belief))


def _many_batch(x0, traj, vehicle, roads, beliefs, ctrl, dt, num_blocks, block_len, scheduled,
                limits, jacobian_every=1):
    """``(RunMetrics [B], status [B])`` over roads ``[B, N]``; with ``beliefs`` (also
    ``[B, N]``) scenario b's controller believes in ``beliefs[b]``, else in ``ctrl.belief``."""
    def one(road, belief=None):
        c = ctrl if belief is None else ctrl._replace(belief=belief)
        run = simulate_core(x0, traj, vehicle, road, c, dt, num_blocks, block_len, scheduled,
                            limits, jacobian_every)
        return run_metrics(run), run.status

    if beliefs is None:
        return jax.vmap(one)(roads)
    return jax.vmap(one)(roads, beliefs)


_many = jax.jit(_many_batch, static_argnums=(7, 8, 9, 10, 11),
                compiler_options=COMPILER_OPTIONS)

#: One sharded program per mesh, static configuration and belief kind (built on first use).
_SHARDED: dict = {}


def _sharded_many(mesh, static: tuple, with_beliefs: bool):
    """``jit(shard_map(...))`` of :func:`_many_batch` on ``mesh``: roads and beliefs split over
    its devices, the rest replicated (:func:`jglocal.distributed.shard_batched`)."""
    from jglocal import distributed

    key = (mesh, static, with_beliefs)
    if key not in _SHARDED:
        def batch(roads, beliefs, x0, traj, vehicle, ctrl, dt):
            return _many_batch(x0, traj, vehicle, roads, beliefs, ctrl, dt, *static)

        _SHARDED[key] = distributed.shard_batched(batch, 2, 5, mesh,
                                                  compiler_options=COMPILER_OPTIONS)
    return _SHARDED[key]


def _sharded_call(mesh, batch, roads, x0, traj, vehicle, ctrl, dt) -> tuple:
    """``(mapped, batched, shared)``: what :func:`simulate_many` and :func:`compile_many` hand
    to :func:`jglocal.distributed.map_sharded` and ``compile_sharded`` on ``mesh``."""
    return (_sharded_many(mesh, batch.static, batch.beliefs is not None), (roads, batch.beliefs),
            (jnp.asarray(x0, dtype=float), traj, vehicle, ctrl, jnp.asarray(dt, dtype=float)))


def _batch_size(roads: Road, name: str) -> int:
    B = int(np.shape(roads.F_N)[0]) if np.ndim(roads.F_N) == 2 else -1
    if B < 1:
        raise ValueError(f"{name}.F_N must be [B, N] (a batch of roads), got "
                         f"{np.shape(roads.F_N)}")
    for k, leaf in enumerate(jax.tree_util.tree_leaves(roads)):
        if not np.all(np.isfinite(np.asarray(leaf))):
            raise ValueError(f"{name} leaf {k} contains non-finite values (scenario "
                             f"{int(np.argwhere(~np.isfinite(np.asarray(leaf)))[0, 0])})")
    if np.any(np.asarray(roads.F_N) < 0) or np.any(np.asarray(roads.tau) <= 0):
        raise ValueError(f"{name}: normal loads must be >= 0 and relaxation times > 0")
    return B


class _Batch(NamedTuple):
    """What :func:`simulate_many` and :func:`compile_many` derive from their arguments."""

    size: int
    chunk: int
    beliefs: Road | None
    static: tuple  # num_blocks, block_len, scheduled, limits, jacobian_every


def _prepare(x0, traj, vehicle, roads, ctrl, beliefs, dt, num_steps, scheduled,
             schedule_every, limits, chunk_size, belief_is_road, jacobian_every=1) -> _Batch:
    """Validate a batch call; the chunk size and the static arguments of :func:`_many`."""
    B = _batch_size(roads, "roads")
    if belief_is_road:
        if beliefs is not None:
            raise ValueError("pass beliefs or belief_is_road=True, not both")
        beliefs = roads
    elif beliefs is not None:
        if _batch_size(beliefs, "beliefs") != B:
            raise ValueError(f"beliefs must have the batch size of roads ({B}), got "
                             f"{np.shape(beliefs.F_N)[0]}")
        check_road(jax.tree_util.tree_map(lambda a: a[0], beliefs), np.shape(roads.F_N)[1],
                   name="beliefs[0]")
    first = jax.tree_util.tree_map(lambda a: a[0], roads)
    _check_time(traj, dt)
    if num_steps is None:
        num_steps = num_steps_for(traj, dt)
    _check(x0, traj, vehicle, first, ctrl, dt, num_steps, schedule_every)
    if int(chunk_size) < 1:
        raise ValueError(f"chunk_size must be >= 1, got {chunk_size!r}")
    _check_jacobian_every(jacobian_every)
    if not scheduled:
        schedule_every = num_steps
    num_blocks = -(-num_steps // schedule_every)
    return _Batch(B, min(int(chunk_size), B), beliefs,
                  (num_blocks, schedule_every, bool(scheduled), limits, int(jacobian_every)))


def _check_jacobian_every(jacobian_every) -> None:
    if isinstance(jacobian_every, bool) or not isinstance(jacobian_every, (int, np.integer)) \
            or jacobian_every < 1:
        raise ValueError(f"jacobian_every must be a positive int (steps per Jacobian; 1: every "
                         f"step), got {jacobian_every!r}")


def _chunk(tree, start: int, chunk: int):
    """Leaves ``[start:start + chunk]``, the last chunk padded with copies of its first road
    (one compiled shape serves every chunk); ``None`` stays ``None``."""
    if tree is None:
        return None
    part = jax.tree_util.tree_map(lambda a: np.asarray(a)[start:start + chunk], tree)
    n = int(np.shape(jax.tree_util.tree_leaves(part)[0])[0])
    if n == chunk:
        return part
    return jax.tree_util.tree_map(
        lambda a: np.concatenate([a, np.repeat(a[:1], chunk - n, axis=0)]), part)


def simulate_many(x0: Array, traj: Trajectory, vehicle: Vehicle, roads: Road, ctrl: Controller,
                  *, beliefs: Road | None = None, dt: float = DEFAULT_DT,
                  num_steps: int | None = None, scheduled: bool = False,
                  schedule_every: int = 20, limits: ScheduleLimits = DEFAULT_LIMITS,
                  chunk_size: int = 1024, belief_is_road: bool = False,
                  mesh: jax.sharding.Mesh | None = None,
                  progress=None, jacobian_every: int = 1) -> tuple[RunMetrics, np.ndarray]:
    """Metrics of one maneuver on a batch of roads (every leaf of ``roads`` is ``[B, N]``).

    What the controller believes about the road (its allocation limits and slip references):
    ``beliefs``, a batch of roads like ``roads``, gives scenario b the belief ``beliefs[b]``
    (e.g. a nominal road broadcast to ``[B, N]``, or an estimate per scenario);
    ``belief_is_road`` is ``beliefs=roads`` (each scenario's own road: a friction estimator is
    assumed); with neither, every scenario keeps ``ctrl.belief``.

    One vmapped, jitted simulation per chunk of ``chunk_size`` roads (the last chunk is padded,
    so one compilation serves all; :func:`compile_many` compiles it ahead of time); only
    :class:`RunMetrics` and the status come back, so 10,000 scenarios fit in memory.
    With a ``mesh`` of several devices (:func:`jglocal.distributed.scenario_mesh`: every device
    of every process, D18, or this process's own) each chunk, rounded up to a multiple of its
    devices, is split over them (each device simulates its own scenarios; per scenario the
    same simulation, equal to the unsharded one up to rounding), and every process gets every
    scenario's metrics (every process must call it with the same inputs).
    ``progress(done, total)`` is called after each chunk. ``jacobian_every`` as in
    :func:`simulate` (opt-in, about 1.6x faster). Returns ``(RunMetrics with [B] leaves,
    status [B])`` as numpy arrays.
    """
    batch = _prepare(x0, traj, vehicle, roads, ctrl, beliefs, dt, num_steps, scheduled,
                     schedule_every, limits, chunk_size, belief_is_road, jacobian_every)
    B, chunk = batch.size, batch.chunk
    if mesh is not None and mesh.devices.size > 1:
        from jglocal import distributed

        metrics, status = distributed.map_sharded(
            *_sharded_call(mesh, batch, roads, x0, traj, vehicle, ctrl, dt), chunk=chunk,
            mesh=mesh, progress=progress)
        return metrics, _flag_step(status, ctrl, dt)
    metrics, status = [], []
    for start in range(0, B, chunk):
        n = min(chunk, B - start)
        m, st = _many(jnp.asarray(x0, dtype=float), traj, vehicle, _chunk(roads, start, chunk),
                      _chunk(batch.beliefs, start, chunk), ctrl, jnp.asarray(dt, dtype=float),
                      *batch.static)
        metrics.append(jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[:n], m))
        status.append(np.asarray(st)[:n])
        if progress is not None:
            progress(start + n, B)
    merged = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *metrics)
    return merged, _flag_step(np.concatenate(status), ctrl, dt)


def compile_many(x0: Array, traj: Trajectory, vehicle: Vehicle, roads: Road, ctrl: Controller,
                 *, beliefs: Road | None = None, dt: float = DEFAULT_DT,
                 num_steps: int | None = None, scheduled: bool = False,
                 schedule_every: int = 20, limits: ScheduleLimits = DEFAULT_LIMITS,
                 chunk_size: int = 1024, belief_is_road: bool = False,
                 mesh: jax.sharding.Mesh | None = None, jacobian_every: int = 1) -> float:
    """Compile, ahead of time, what :func:`simulate_many` runs for the same arguments (the
    chunk simulation, sharded over ``mesh`` where it has several devices, and the eager
    step-ratio check) and return the seconds it took; nothing is simulated. A later
    :func:`simulate_many` call whose arguments have the same shapes and dtypes (any roads,
    beliefs and controller values) and the same options reuses the executable: compile time
    can be reported apart from run time."""
    import time

    batch = _prepare(x0, traj, vehicle, roads, ctrl, beliefs, dt, num_steps, scheduled,
                     schedule_every, limits, chunk_size, belief_is_road, jacobian_every)
    start = time.perf_counter()
    if mesh is not None and mesh.devices.size > 1:
        from jglocal import distributed

        distributed.compile_sharded(
            *_sharded_call(mesh, batch, roads, x0, traj, vehicle, ctrl, dt), chunk=batch.chunk,
            mesh=mesh)
    else:
        _many.lower(jnp.asarray(x0, dtype=float), traj, vehicle, _chunk(roads, 0, batch.chunk),
                    _chunk(batch.beliefs, 0, batch.chunk), ctrl, jnp.asarray(dt, dtype=float),
                    *batch.static).compile()
    if is_concrete(ctrl, dt):
        step_ratio(ctrl, dt)  # its first (eager) call compiles the design linearization
    return time.perf_counter() - start
