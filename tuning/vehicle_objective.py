"""The closed-loop vehicle objective (``tune-gains --objective vehicle``).

The same weights as the Section V objective (Q_i, R_i, r_g, r_pg through
:mod:`tuning.parametrize`) are scored on a maneuver of the whole vehicle
(:mod:`jglocal.closed_loop`) over a batch of friction scenarios:

* the lower layer is designed once, on the nominal D8 plant at the Sec. V operating point, from
  the weights (a fixed design: the scheduled one redesigns inside the rollout and is left to
  evaluation, it is too costly to differentiate at every step);
* each scenario runs the maneuver on its road, with the controller's belief either the true
  road (``belief = "true"``: a friction estimator is assumed) or the nominal dry road;
* per scenario, smooth terms (all differentiable, no exact metric in the loss):
  ``path``: RMS position error / ``path_scale_m``; ``heading``: RMS heading error /
  ``heading_scale_rad``; ``slip``: soft peak (log-sum-exp over time and wheels) of
  ``|lambda_i| / lambda_peak,i`` (slip relative to the friction peak of the wheel's surface),
  penalized above ``slip_limit``; ``torque``: RMS torque / ``torque_scale``;
* aggregated over scenarios as configured in ``[objective]`` (mean, soft worst case, CVaR).

Gradients flow from these terms through the ``lax.scan`` of Rosenbrock steps, the gain matrix
and the Riccati solutions (implicit gradient) to the weights.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jglocal import closed_loop, friction, trajectory
from jglocal.friction import Scenario
from jglocal.hlqr import design_from_linear
from jglocal.linearize import linearize
from jglocal.params import Plant
from jglocal.upper import default_tracking
from jglocal.vehicle import Road, default_chassis, rest_state, road_from_scenario, uniform_road
from tuning.config import TunerConfig
from tuning.objective import aggregate
from tuning.parametrize import TunableParams, WeightSpec, to_weights

__all__ = ["VehicleAux", "VehicleSetup", "vehicle_setup", "vehicle_objective", "design_for",
           "controller_for", "roads_of"]


class VehicleAux(NamedTuple):
    """Summaries next to the loss (means over scenarios unless noted): RMS path error (mm),
    worst scenario's RMS path error (mm), RMS heading error (mrad), soft peak slip relative to
    the friction peak, RMS torque (N m), ``dt`` times the (estimated) fastest pole of the
    lower layer's design closed loop, scenarios whose run or design failed."""

    path_mm: Array
    worst_path_mm: Array
    heading_mrad: Array
    slip_ratio: Array
    rms_torque: Array
    step_ratio: Array
    failed: Array


class VehicleSetup(NamedTuple):
    """Static pieces of the vehicle objective, built once from the config."""

    traj: trajectory.Trajectory
    chassis: object
    x0: Array
    nominal_road: Road
    num_steps: int


def vehicle_setup(cfg: TunerConfig) -> VehicleSetup:
    """Maneuver, chassis, start state and step count of ``cfg.vehicle``."""
    chassis = default_chassis()
    traj = trajectory.maneuver(cfg.vehicle.maneuver)
    num_steps = closed_loop.num_steps_for(traj, cfg.vehicle.dt)
    return VehicleSetup(traj=traj, chassis=chassis, x0=rest_state(),
                        nominal_road=uniform_road("dry_concrete", chassis), num_steps=num_steps)


def roads_of(scenarios: Scenario) -> Road:
    """Batched roads of a batch of scenarios (leading axis)."""
    return jax.vmap(road_from_scenario)(scenarios)


def design_for(weights, nominal: Plant) -> tuple[Array, Array, Array]:
    """Fixed lower-layer gain ``F [N, 4N]`` of ``weights`` on ``nominal``, its design status,
    and the design closed loop ``A_cl = A_net + B F`` (traced; no validation)."""
    d = design_from_linear(linearize(nominal), weights, jnp.asarray(nominal.K),
                           jnp.asarray(nominal.Gamma))
    return d.F, d.diagnostics.status, d.A_cl


def spectral_radius_estimate(A: Array, power: int = 64) -> Array:
    """``||A^k||_F^(1/k)`` with ``k = power`` (a power of two): an upper bound on the spectral
    radius that tends to it as k grows, and smooth where ``eigvals`` is not (repeated
    eigenvalues: odd and even wheels pair up). Repeated squaring of a matrix renormalized at
    every step, with the logarithms of the norms carried along: the entries of ``A`` span
    ``1e-2 .. 1e5`` here, and the plain 64th power underflows."""
    log_norm = jnp.log(jnp.linalg.norm(A))  # log ||A^(2^j)||, j = 0
    B = A / jnp.linalg.norm(A)
    k = 1
    while k < power:
        B = B @ B
        nB = jnp.linalg.norm(B)
        log_norm = 2.0 * log_norm + jnp.log(nB)
        B = B / nB
        k *= 2
    return jnp.exp(log_norm / power)


def controller_for(weights, gain: Array, nominal: Plant, belief: Road,
                   cfg: TunerConfig) -> closed_loop.Controller:
    """The fixed-design controller with lower-layer ``gain`` and the road ``belief``."""
    return closed_loop.Controller(
        tracking=default_tracking(), gain=gain, weights=weights, design_plant=nominal,
        torque_limit=jnp.asarray(cfg.vehicle.torque_limit, dtype=float), belief=belief,
    )


def _soft_max(x: Array, temperature: float) -> Array:
    return temperature * jax.nn.logsumexp(x.reshape(-1) / temperature)


def vehicle_objective(params: TunableParams, scenarios: Scenario, nominal: Plant,
                      spec: WeightSpec, cfg: TunerConfig, setup: VehicleSetup
                      ) -> tuple[Array, VehicleAux]:
    """Aggregated vehicle loss over a batch of scenarios and its summaries."""
    vc = cfg.vehicle
    weights = to_weights(params, spec)
    roads = roads_of(scenarios)
    dt = jnp.asarray(vc.dt, dtype=float)
    gain, dstatus, A_cl = design_for(weights, nominal)
    ratio_dt = dt * spectral_radius_estimate(A_cl)
    # Hard goal: the step must resolve the lower layer (closed_loop.MAX_STEP_RATIO), or the
    # optimizer could exploit the integrator instead of the vehicle.
    # A sharp softplus (scale 0.05): negligible below the limit (1e-4 at the vehicle weights'
    # 3.45), steep above it.
    step_penalty = cfg.objective.penalty_weight * jax.nn.softplus(
        (ratio_dt - closed_loop.MAX_STEP_RATIO) / 0.05)

    def one(road: Road):
        belief = road if vc.belief == "true" else setup.nominal_road
        ctrl = controller_for(weights, gain, nominal, belief, cfg)
        run = closed_loop.simulate_core(setup.x0, setup.traj, setup.chassis, road, ctrl, dt, 1,
                                        setup.num_steps, False)
        e = run.x[:, :2] - run.ref[:, :2]
        path = jnp.sqrt(jnp.mean(jnp.sum(e * e, axis=-1)) + 1e-12)
        dphi = run.x[:, 2] - run.ref[:, 2]
        heading = jnp.sqrt(jnp.mean(jnp.sin(dphi) ** 2) + 1e-12)
        ratio = jnp.abs(run.slip) / friction.peak_slip(road.coeffs)
        slip_peak = _soft_max(ratio, vc.slip_temperature)
        rms_torque = jnp.sqrt(jnp.mean(run.torque ** 2))
        soft = (vc.path_weight * path / vc.path_scale_m
                + vc.heading_weight * heading / vc.heading_scale_rad
                + vc.torque_weight * rms_torque / vc.torque_scale)
        hard = vc.slip_weight * jax.nn.softplus((slip_peak - vc.slip_limit) / 0.1)
        failed = (run.status != 0) | (dstatus != 0)
        return soft + hard, (path, heading, slip_peak, rms_torque, failed)

    losses, (path, heading, slip_peak, rms_torque, failed) = jax.vmap(one)(roads)
    loss = aggregate(losses, cfg.objective.aggregate, alpha=cfg.objective.cvar_alpha,
                     temperature=cfg.objective.worst_temperature) + step_penalty
    aux = VehicleAux(path_mm=1e3 * jnp.mean(path), worst_path_mm=1e3 * jnp.max(path),
                     heading_mrad=1e3 * jnp.mean(heading), slip_ratio=jnp.mean(slip_peak),
                     rms_torque=jnp.mean(rms_torque), step_ratio=ratio_dt,
                     failed=jnp.sum(failed))
    return loss, aux
