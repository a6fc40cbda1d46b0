"""The closed-loop vehicle objective (``objective_kind = "vehicle"``, docs/design.md#D15).

The same weights as the Section V objective (Q_i, R_i, r_g, r_pg through
:mod:`tuning.parametrize`) are scored on a maneuver of the whole vehicle
(:mod:`jglocal.closed_loop`) over a batch of friction scenarios:

* the lower layer is designed once, on the nominal D8 plant at the Sec. V operating point, from
  the weights (a fixed design: the scheduled one redesigns inside the rollout and is left to
  evaluation, it is too costly to differentiate at every step);
* each scenario runs the maneuver on its road, with the controller's belief the true road
  (``belief = "true"``: a friction estimator is assumed), the nominal dry road, or
  ``"estimated"``: the controller runs on the sensors of ``[sensors]`` and learns the road as
  it drives (:mod:`jglocal.estimated_loop`, D20). With ``vehicle.tune_estimator`` the
  estimator's own rates (:data:`ESTIMATOR_NAMES`: the force observer's random-walk intensity
  and the friction bank's memory) are tuned with the weights, in log coordinates
  (``TunableParams.est``). Training draws one noise realization (key ``seed``) that every
  training scenario shares (common random numbers: the loss is a deterministic function of the
  parameters, so Adam follows a gradient, not a sample of one, and a resumed run repeats);
  the held-out evaluation draws a fresh key per scenario;
* per scenario, smooth terms (all differentiable, no exact metric in the loss):
  ``path``: RMS position error / ``path_scale_m``; ``heading``: RMS heading error /
  ``heading_scale_rad``; ``slip``: soft peak (:func:`soft_peak` over time and wheels) of
  ``|lambda_i| / lambda_peak,i`` (slip relative to the friction peak of the wheel's surface),
  penalized above ``slip_limit``; ``torque``: RMS torque / ``torque_scale``;
* aggregated over scenarios as configured in ``[objective]`` (mean, soft worst case, CVaR),
  plus a hard goal on the step ratio ``dt * rho(A_cl) <= 4`` (D13), so the optimizer cannot
  exploit the integrator instead of the vehicle.

Gradients flow from these terms through the ``lax.scan`` of Rosenbrock steps, the gain matrix
and the Riccati solutions (implicit gradient) to the weights.

Held-out scenarios are scored with the exact metrics of :func:`jglocal.closed_loop.run_metrics`
for the initial, the paper's Fig. 4 and the tuned weights. Figures: the maneuver's path and
per-wheel slip on three named roads (dry concrete, ice, split friction) for the initial and
tuned weights, and the held-out distributions.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

import jglocal
from jglocal import closed_loop, friction, trajectory
from jglocal import estimated_loop as el
from jglocal.friction import Scenario
from jglocal.hlqr import design_traced
from jglocal.params import Plant, Vehicle, Weights, static_normal_load
from jglocal.upper import default_tracking
from jglocal.vehicle import Road, rest_state, road_from_scenario, uniform_road
from tuning import report
from tuning.config import TunerConfig
from tuning.objectives import base
from tuning.objectives.base import Evaluation, Objective, Problem, aggregate_of
from tuning.parametrize import TunableParams, to_weights

#: The estimator's rates tuned with the weights (``TunableParams.est``, logs, in this order):
#: the force observer's random-walk intensity (N^2/s) and the friction bank's memory (s).
ESTIMATOR_NAMES = ("force_rate", "bank_memory")

__all__ = ["NAME", "INITIAL", "build", "VehicleAux", "VehicleTerms", "VehicleSetup",
           "vehicle_setup", "vehicle_loss", "soft_peak", "spectral_radius_estimate",
           "VEHICLE_METRICS",
           "NAMED_ROADS", "evaluate_weights", "vehicle_summary", "format_vehicle_table",
           "ESTIMATOR_NAMES", "estimation_of", "initial_estimator", "estimator_record"]

NAME = "vehicle"
INITIAL = "vehicle"  # jglocal.vehicle_weights(): scaled for the closed-loop vehicle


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
    requirements: Array
    failed: Array


class VehicleTerms(NamedTuple):
    """Per-scenario terms: RMS path error (m), RMS heading error (rad), soft peak slip ratio,
    RMS torque (N m), soft maxima over time of the path error (m), of ``|sin(heading error)|``
    and of ``|T|`` over wheels (N m), run or design failed, and the scenario's loss."""

    path: Array
    heading: Array
    slip_peak: Array
    rms_torque: Array
    max_path: Array
    max_heading: Array
    peak_torque: Array
    failed: Array
    loss: Array


def requirement_values(t: VehicleTerms) -> dict:
    """Per-scenario values of the vehicle requirement metrics (surrogates in training; the
    units of the exact :class:`~jglocal.closed_loop.RunMetrics`, scaled to mm and mrad)."""
    return {"path_error_mm": 1e3 * t.path, "max_path_error_mm": 1e3 * t.max_path,
            "heading_error_mrad": 1e3 * t.max_heading, "peak_torque_Nm": t.peak_torque}


def exact_requirement_values(res: dict) -> dict:
    """The same metrics, exact, from :func:`evaluate_weights`' per-scenario results."""
    return {"path_error_mm": 1e3 * np.asarray(res["rms_path_error"]),
            "max_path_error_mm": 1e3 * np.asarray(res["max_path_error"]),
            "heading_error_mrad": 1e3 * np.asarray(res["max_heading_error"]),
            "peak_torque_Nm": np.asarray(res["peak_torque"])}


class VehicleSetup(NamedTuple):
    """Static pieces of the vehicle objective, built once from the config."""

    traj: trajectory.Trajectory
    vehicle: Vehicle
    x0: Array
    nominal_road: Road
    num_steps: int
    tau: float = 0.01
    estimation: el.Estimation | None = None  # belief "estimated": sensors and default rates


def vehicle_setup(cfg: TunerConfig, vehicle: Vehicle) -> VehicleSetup:
    """Maneuver, start state and step count of ``cfg.vehicle`` for ``vehicle`` (the design
    plant's: one description of the robot serves both layers); the plant's tire lag is the
    robot's ``tau_x`` and the nominal road is ``road.surface``."""
    traj = trajectory.maneuver(cfg.vehicle.maneuver)
    num_steps = closed_loop.num_steps_for(traj, cfg.vehicle.dt)
    tau = float(cfg.robot.tire_lag[0])
    estimation = None
    if cfg.vehicle.belief == "estimated":
        estimation = el.Estimation.default()._replace(sensors=cfg.sensors.sensors(cfg.vehicle.dt))
        el.check_estimation(estimation, cfg.vehicle.dt)
    return VehicleSetup(traj=traj, vehicle=vehicle, x0=rest_state(),
                        nominal_road=uniform_road(cfg.road.surface, vehicle, tau=tau),
                        num_steps=num_steps, tau=tau, estimation=estimation)


def initial_estimator(setup: VehicleSetup) -> Array:
    """``TunableParams.est`` at the default rates (logs of :data:`ESTIMATOR_NAMES`)."""
    est = setup.estimation
    return jnp.log(jnp.asarray([est.observer.force_rate, est.bank.memory], dtype=float))


def estimation_of(log_rates: Array | None, setup: VehicleSetup) -> el.Estimation:
    """The :class:`~jglocal.estimated_loop.Estimation` the loop runs with: the setup's, with
    the rates ``exp(log_rates)`` (``TunableParams.est``; none: the defaults). Pure and
    differentiable."""
    est = setup.estimation
    if log_rates is None:
        return est
    rate, memory = jnp.exp(log_rates[0]), jnp.exp(log_rates[1])
    return est._replace(observer=est.observer._replace(force_rate=rate),
                        bank=est.bank._replace(memory=memory))


def estimator_record(log_rates: Array | None, setup: VehicleSetup) -> dict:
    """``{name: value}`` of :data:`ESTIMATOR_NAMES` at ``exp(log_rates)`` (none: the
    defaults), for gains.json."""
    logs = initial_estimator(setup) if log_rates is None else log_rates
    return dict(zip(ESTIMATOR_NAMES, map(float, jnp.exp(jnp.asarray(logs))), strict=True))


def _rates(result) -> dict:
    """The estimator's log-rates of the initial and the tuned parameters of a fit result."""
    return {"initial": result.initial_params.est, "tuned": result.best_params.est}


def _training_key(cfg: TunerConfig) -> Array:
    return jax.random.key(cfg.seed)


def _heldout_keys(cfg: TunerConfig, count: int) -> Array:
    """One noise key per held-out scenario (the nominal one riding first included)."""
    seed = cfg.seed + cfg.scenarios.heldout_seed_offset
    return jax.random.split(jax.random.fold_in(jax.random.key(seed), 1), count)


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


def _controller(weights, gain: Array, nominal: Plant, belief: Road,
                cfg: TunerConfig) -> closed_loop.Controller:
    """The fixed-design controller with lower-layer ``gain`` and the road ``belief``."""
    return closed_loop.Controller(
        tracking=default_tracking(), gain=gain, weights=weights, design_plant=nominal,
        torque_limit=jnp.asarray(cfg.robot.torque_limit, dtype=float), belief=belief,
    )


def soft_peak(x: Array, temperature: float) -> Array:
    """Smooth maximum of ``x`` over all its samples: the softmax-weighted mean
    ``sum_i softmax(x / T)_i x_i`` (docs/design.md#D15). It lies between the mean and the
    maximum, equals the maximum of a flat signal, and sits about ``T / 2`` below a smooth
    interior peak of a finely sampled one (about ``T`` below a maximum on the record's edge),
    however many samples there are. (A log-sum-exp,
    ``T logsumexp(x / T)``, lies up to ``T log N`` above the maximum: on the default
    maneuver's 4 x 2,501 slip samples that was 0.46 at the slip temperature, ten times the
    peak it stood for, and it grew by ``T log 2`` each time the step was halved.)"""
    x = x.reshape(-1)
    return jnp.sum(jax.nn.softmax(x / temperature) * x)


def _terms(weights: Weights, gain: Array, dstatus: Array, scenario: Scenario,
           problem: Problem, setup: VehicleSetup, est: Array | None = None) -> VehicleTerms:
    """One scenario's terms; ``est``: the estimator's log-rates (``TunableParams.est``)."""
    vc = problem.config.vehicle
    road = road_from_scenario(scenario, setup.tau)
    belief = road if vc.belief == "true" else setup.nominal_road
    ctrl = _controller(weights, gain, problem.nominal, belief, problem.config)
    if vc.belief == "estimated":  # the belief supplies only loads and tire lags
        run, _ = el.simulate_estimated_core(setup.x0, setup.traj, setup.vehicle, road, ctrl,
                                            estimation_of(est, setup),
                                            _training_key(problem.config), vc.dt,
                                            setup.num_steps)
    else:
        run = closed_loop.simulate_core(setup.x0, setup.traj, setup.vehicle, road, ctrl,
                                        jnp.asarray(vc.dt, dtype=float), 1, setup.num_steps,
                                        False)
    e = run.x[:, :2] - run.ref[:, :2]
    path = jnp.sqrt(jnp.mean(jnp.sum(e * e, axis=-1)) + 1e-12)
    dphi = run.x[:, 2] - run.ref[:, 2]
    heading = jnp.sqrt(jnp.mean(jnp.sin(dphi) ** 2) + 1e-12)
    ratio = jnp.abs(run.slip) / friction.peak_slip(road.coeffs)
    slip_peak = soft_peak(ratio, vc.slip_temperature)
    rms_torque = jnp.sqrt(jnp.mean(run.torque ** 2))
    soft = (vc.path_weight * path / vc.path_scale_m
            + vc.heading_weight * heading / vc.heading_scale_rad
            + vc.torque_weight * rms_torque / vc.torque_scale)
    hard = vc.slip_weight * jax.nn.softplus((slip_peak - vc.slip_limit) / 0.1)
    failed = (run.status != 0) | (dstatus != 0)
    return VehicleTerms(
        path=path, heading=heading, slip_peak=slip_peak, rms_torque=rms_torque,
        max_path=soft_peak(jnp.sqrt(jnp.sum(e * e, axis=-1) + 1e-12), 1e-4),
        max_heading=soft_peak(jnp.abs(jnp.sin(dphi)), 1e-5),
        peak_torque=soft_peak(jnp.abs(run.torque), 0.01), failed=failed, loss=soft + hard)


def _design(params: TunableParams, problem: Problem):
    weights = to_weights(params, problem.spec)
    d = design_traced(problem.nominal, weights)
    return weights, d.F, d.diagnostics.status, d.A_cl


def vehicle_loss(params: TunableParams, scenarios: Scenario, problem: Problem,
                 setup: VehicleSetup, bounds: Array | None = None
                 ) -> tuple[Array, tuple[VehicleAux, Array]]:
    """Aggregated vehicle loss over a batch of scenarios plus the requirements' penalty
    (``bounds [R]``; none: no penalty), its summaries and the requirements' values ``[R]``."""
    cfg = problem.config
    weights, gain, dstatus, A_cl = _design(params, problem)
    ratio_dt = cfg.vehicle.dt * spectral_radius_estimate(A_cl)
    # A sharp softplus (scale 0.05): negligible below the limit (1e-4 at the vehicle weights'
    # 3.45), steep above it.
    step_penalty = cfg.objective.penalty_weight * jax.nn.softplus(
        (ratio_dt - closed_loop.MAX_STEP_RATIO) / 0.05)
    batch = base.with_nominal_first(problem, scenarios)
    count = int(jnp.shape(batch.lam0)[0])

    def one(s, given, est):
        (w, g), est = base.gradient_guard(given, est)
        return _terms(w, g, dstatus, s, problem, setup, est)

    t, nominal = base.split_nominal(jax.vmap(one)(
        batch, base.per_scenario((weights, gain), count), base.per_scenario(params.est, count)))
    hard, soft, values = base.requirement_penalty(problem, requirement_values(t),
                                             requirement_values(nominal), bounds)
    aux = VehicleAux(path_mm=1e3 * jnp.mean(t.path), worst_path_mm=1e3 * jnp.max(t.path),
                     heading_mrad=1e3 * jnp.mean(t.heading), slip_ratio=jnp.mean(t.slip_peak),
                     rms_torque=jnp.mean(t.rms_torque), step_ratio=ratio_dt,
                     requirements=hard, failed=jnp.sum(t.failed))
    return aggregate_of(cfg, t.loss) + step_penalty + hard + soft, (aux, values)


# ------------------------------------------------------------------ held-out exact evaluation
#: (field of RunMetrics, label, unit scale, unit)
VEHICLE_METRICS = (
    ("rms_path_error", "RMS path error", 1e3, "mm"),
    ("max_path_error", "max path error", 1e3, "mm"),
    ("final_error", "final error", 1e3, "mm"),
    ("max_heading_error", "max heading error", 1e3, "mrad"),
    ("peak_slip", "peak |slip|", 1.0, "-"),
    ("peak_torque", "peak |T|", 1.0, "N m"),
    ("rms_torque", "RMS torque", 1.0, "N m"),
)

NAMED_ROADS = ("uniform_dry_concrete", "uniform_ice", "split_left_ice")


def _eval_controller(weights: Weights, cfg: TunerConfig, setup: VehicleSetup,
                     nominal: Plant) -> closed_loop.Controller:
    return closed_loop.make_controller(weights, setup.nominal_road, design_plant=nominal,
                                       torque_limit=cfg.robot.torque_limit)


def evaluate_weights(weights: Weights, scenarios: Scenario, cfg: TunerConfig,
                     setup: VehicleSetup, nominal: Plant, progress=None,
                     estimator: Array | None = None) -> dict:
    """Exact metrics of ``cfg.vehicle``'s maneuver for each scenario: a dict of numpy ``[S]``
    arrays (the :class:`~jglocal.closed_loop.RunMetrics` fields and ``status``). Under the
    estimated belief the loop runs with the rates ``estimator`` (``TunableParams.est``; none:
    the defaults) and one noise key per scenario (:func:`_heldout_keys`)."""
    roads = jax.vmap(lambda sc: road_from_scenario(sc, setup.tau))(scenarios)
    mesh = _local_mesh()
    if cfg.vehicle.belief == "estimated":
        count = int(np.shape(scenarios.lam0)[0])
        metrics, status = el.estimated_metrics(
            setup.x0, setup.traj, setup.vehicle, roads,
            _eval_controller(weights, cfg, setup, nominal), _heldout_keys(cfg, count),
            est=estimation_of(estimator, setup), dt=cfg.vehicle.dt,
            num_steps=setup.num_steps, mesh=mesh, progress=progress)
        return {**metrics._asdict(), "status": status}
    metrics, status = closed_loop.simulate_many(
        setup.x0, setup.traj, setup.vehicle, roads,
        _eval_controller(weights, cfg, setup, nominal), dt=cfg.vehicle.dt,
        num_steps=setup.num_steps, belief_is_road=cfg.vehicle.belief == "true",
        mesh=mesh, progress=progress)
    return {**metrics._asdict(), "status": status}


def _local_mesh():
    """The scenario mesh of this process's own devices where it has several (the CPU split per
    core of ``tune-gains``, the GPUs of a node), else None: the held-out evaluation runs on
    each process alone (D18), its batch split over that process's devices."""
    from jglocal import distributed

    devices = jax.local_devices()
    return distributed.scenario_mesh(devices) if len(devices) > 1 else None


def vehicle_summary(results: dict[str, dict], tolerance_m: float = 0.05) -> list[dict]:
    """Rows ``{weights, metric, unit, median, p90, worst, mean}`` plus, per weight set, the
    fraction of scenarios whose max path error is within ``tolerance_m`` and the failures."""
    rows = []
    for name, res in results.items():
        for field, label, scale, unit in VEHICLE_METRICS:
            v = np.asarray(res[field], dtype=float) * scale
            rows.append({"weights": name, "metric": label, "unit": unit,
                         "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                         "worst": float(np.max(v)), "mean": float(np.mean(v))})
        within = np.asarray(res["max_path_error"]) <= tolerance_m
        rows.append({"weights": name, "metric": f"within {1e3 * tolerance_m:.0f} mm",
                     "unit": "fraction", "median": float(np.mean(within)),
                     "p90": float("nan"), "worst": float("nan"),
                     "mean": float(np.mean(within))})
        rows.append({"weights": name, "metric": "flagged runs", "unit": "count",
                     "median": float(np.sum(np.asarray(res["status"]) != 0)),
                     "p90": float("nan"), "worst": float("nan"), "mean": float("nan")})
    return rows


def format_vehicle_table(rows: list[dict]) -> str:
    """A fixed-width text table of :func:`vehicle_summary` rows."""
    head = f"{'weights':<10} {'metric':<20} {'unit':<9} {'median':>10} {'p90':>10} {'worst':>10}"
    lines = [head, "-" * len(head)]

    def f(x):
        return f"{x:10.4g}" if np.isfinite(x) else f"{'':>10}"

    for r in rows:
        lines.append(f"{r['weights']:<10} {r['metric']:<20} {r['unit']:<9} {f(r['median'])} "
                     f"{f(r['p90'])} {f(r['worst'])}")
    return "\n".join(lines)


def evaluate_with_nominal(problem: Problem, setup: VehicleSetup, weights: Weights,
                          estimator: Array | None = None) -> tuple[dict, dict]:
    """:func:`evaluate_weights` on the held-out batch with the nominal road riding first:
    ``(held-out results, nominal results)`` (the nominal one's arrays have one entry)."""
    res = evaluate_weights(weights, base.with_nominal_first(problem, problem.heldout, np),
                           problem.config, setup, problem.nominal, estimator=estimator)
    return ({k: np.asarray(v)[1:] for k, v in res.items()},
            {k: np.asarray(v)[:1] for k, v in res.items()})


def exact_values(problem: Problem, setup: VehicleSetup, params: TunableParams
                 ) -> tuple[dict, dict]:
    """The exact requirement values of ``params`` (held-out per scenario, nominal)."""
    return base.requirement_pair(exact_requirement_values, *evaluate_with_nominal(
        problem, setup, to_weights(params, problem.spec), params.est))


def _evaluate(problem: Problem, setup: VehicleSetup, result, say=print) -> Evaluation:
    cfg = problem.config
    t0 = time.perf_counter()
    weights = {"initial": to_weights(result.initial_params, problem.spec),
               "fig4": jglocal.paper_weights("fig4"),
               "tuned": to_weights(result.best_params, problem.spec)}
    # under the estimated belief each set runs with its own estimator rates (Fig. 4 and the
    # initial set with the defaults)
    rates = {**_rates(result), "fig4": None}

    def one(pair):
        say(f"tune-gains: held-out evaluation ({cfg.scenarios.heldout} scenarios)")
        return evaluate_with_nominal(problem, setup, *pair)

    both = base.evaluate_sets({k: (w, rates[k]) for k, w in weights.items()}, one)
    results = {name: held for name, (held, _) in both.items()}
    values = {name: base.requirement_pair(exact_requirement_values, *pair)
              for name, pair in both.items()}
    rows = vehicle_summary(results)
    say(f"tune-gains: held-out evaluation ({cfg.scenarios.heldout} scenarios, seed "
        f"{cfg.seed + cfg.scenarios.heldout_seed_offset}, exact metrics, maneuver "
        f"{cfg.vehicle.maneuver}) in {time.perf_counter() - t0:.1f} s")
    extra = {}
    if cfg.vehicle.belief == "estimated":
        extra["estimator"] = {
            "tuned_with_weights": cfg.vehicle.tune_estimator,
            **{name: estimator_record(r, setup) for name, r in _rates(result).items()},
            "sensors": {f: dict(zip(("noise", "bias", "period_s"), map(float, spec),
                                    strict=True))
                        for f, spec in zip(type(setup.estimation.sensors)._fields,
                                           setup.estimation.sensors, strict=True)},
            "noise_keys": "training: one key (seed) shared by every scenario; held-out: one "
                          "key per scenario"}
    return Evaluation(weights=weights, results=results, rows=rows,
                      table=format_vehicle_table(rows), extra=extra,
                      seconds=time.perf_counter() - t0, requirement_values=values)


# ------------------------------------------------------------------------------------ figures
#: One compiled program for the figure's metrics (eagerly, each of their operations is a
#: dispatch of its own, for every run).
_run_metrics = jax.jit(closed_loop.run_metrics)


def plot_vehicle_paths(weights: dict[str, Weights], cfg: TunerConfig, setup: VehicleSetup,
                       nominal: Plant, path: Path, rates: dict | None = None) -> dict:
    """Path (X, Y) with the reference, and per-wheel |slip| over time, of the maneuver on
    :data:`NAMED_ROADS` for each weight set (under the estimated belief with its estimator
    rates ``rates[name]``, none: the defaults, and one fixed noise key). Returns the runs'
    metrics (for gains.json)."""
    plt = report.pyplot()
    named = friction.named_scenarios(static_normal_load(setup.vehicle.m))
    fig, axes = plt.subplots(2, len(NAMED_ROADS), figsize=(5 * len(NAMED_ROADS), 8))
    summary = {}
    for col, road_name in enumerate(NAMED_ROADS):
        road = road_from_scenario(named[road_name], setup.tau)
        ax_p, ax_s = axes[0, col], axes[1, col]
        for k, (name, w) in enumerate(weights.items()):
            ctrl = _eval_controller(w, cfg, setup, nominal)
            if cfg.vehicle.belief == "true":
                ctrl = ctrl._replace(belief=road)
            if cfg.vehicle.belief == "estimated":
                run, _ = el.simulate_estimated(
                    setup.x0, setup.traj, setup.vehicle, road, ctrl,
                    key=_heldout_keys(cfg, 1)[0], dt=cfg.vehicle.dt, num_steps=setup.num_steps,
                    est=estimation_of((rates or {}).get(name), setup))
            else:
                run = closed_loop.simulate(setup.x0, setup.traj, setup.vehicle, road, ctrl,
                                           dt=cfg.vehicle.dt, num_steps=setup.num_steps)
            x, ref, t = np.asarray(run.x), np.asarray(run.ref), np.asarray(run.t)
            status = closed_loop.RunStatus.describe(run.status)
            # a flagged run says so in the legend (a refused step freezes the state after it)
            label = name if status == "OK" else f"{name} ({status})"
            if k == 0:
                ax_p.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
            ax_p.plot(x[:, 0], x[:, 1], color=f"C{k}", label=label)
            ax_s.plot(t, np.max(np.abs(np.asarray(run.slip)), axis=1), color=f"C{k}",
                      label=label)
            summary[f"{road_name}/{name}"] = {
                **{k2: float(v) for k2, v in _run_metrics(run)._asdict().items()},
                "status": status}
        ax_p.set_title(f"{cfg.vehicle.maneuver} on {road_name} ({cfg.vehicle.belief} belief)")
        ax_p.set_xlabel("X (m)")
        ax_p.set_ylabel("Y (m)")
        ax_p.axis("equal")
        ax_p.legend(fontsize=8)
        ax_s.set_yscale("log")
        ax_s.set_xlabel("t (s)")
        ax_s.set_ylabel("max over wheels |slip| (-)")
    report.write_figure(fig, path)
    return summary


def plot_vehicle_distributions(results: dict[str, dict], path: Path) -> None:
    """Held-out CDFs of RMS path error, peak slip and RMS torque for each weight set."""
    plt = report.pyplot()
    fields = (("rms_path_error", "RMS path error (m)"), ("peak_slip", "peak |slip| (-)"),
              ("rms_torque", "RMS torque (N m)"))
    fig, axes = plt.subplots(1, len(fields), figsize=(5 * len(fields), 4))
    for ax, (field, label) in zip(axes, fields, strict=True):
        for k, (name, res) in enumerate(results.items()):
            v = np.sort(np.asarray(res[field], dtype=float))
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", color=f"C{k}",
                    label=name)
        report.log_x(ax)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of held-out scenarios")
        ax.legend(fontsize=8)
    report.write_figure(fig, path)


def _report(problem: Problem, setup: VehicleSetup, objective: Objective, out: Path, result,
            evaluation: Evaluation) -> tuple[str, ...]:
    cfg = problem.config
    maneuver_metrics = plot_vehicle_paths(
        {k: evaluation.weights[k] for k in ("initial", "tuned")}, cfg, setup, problem.nominal,
        out / "paths.png", rates=_rates(result))
    head = {"plant": "jglocal.vehicle default vehicle on friction scenarios; lower layer "
                     f"designed on the {report.PLANT_LABEL}",
            "maneuver": cfg.vehicle.maneuver}
    report.write_gains(out / "gains.json", objective, result,
                       evaluation._replace(extra={**evaluation.extra,
                                                  "maneuver_metrics": maneuver_metrics}), head)
    report.write_tables(out, evaluation)
    report.plot_loss(objective, result.history, out / "loss.png")
    plot_vehicle_distributions(evaluation.results, out / "heldout_distributions.png")
    return ("gains.json", "history.csv", "heldout_table.txt", "loss.png", "paths.png",
            "heldout_distributions.png")


def _readable(v: float) -> str:
    """Three significant digits below 100, whole numbers above: path errors run from 0.2 mm
    (dry roads) to over 1,000 mm (ice)."""
    return f"{v:.3g}" if abs(v) < 100 else f"{v:.0f}"


def _progress(row: dict) -> str:
    return (f"path {_readable(row['path_mm'])} mm (worst {_readable(row['worst_path_mm'])}) "
            f"heading {_readable(row['heading_mrad'])} mrad slip/peak {row['slip_ratio']:.2f} "
            f"T {row['rms_torque']:.2f} N m dt*rho {row['step_ratio']:.2f}")


def build(problem: Problem) -> Objective:
    """The vehicle objective on ``problem`` (under the estimated belief with
    ``vehicle.tune_estimator``, the start gets the estimator's default rates as
    ``TunableParams.est``)."""
    setup = vehicle_setup(problem.config, problem.nominal.vehicle)
    vc = problem.config.vehicle
    if vc.belief == "estimated" and vc.tune_estimator and problem.initial_params.est is None:
        problem = problem._replace(
            initial_params=problem.initial_params._replace(est=initial_estimator(setup)))

    def terms(params, scenario):
        weights, gain, dstatus, _ = _design(params, problem)
        return _terms(weights, gain, dstatus, scenario, problem, setup, params.est)

    def loss(params, scenarios, bounds=None):
        return vehicle_loss(params, scenarios, problem, setup, bounds)

    obj = Objective(
        name=NAME, problem=problem, terms=terms, loss=loss, aux_fields=VehicleAux._fields,
        progress=_progress,
        curves=(("path_mm", "mean RMS path error (mm)", 1.0),
                ("heading_mrad", "mean RMS heading error (mrad)", 1.0),
                ("slip_ratio", "soft peak slip / friction-peak slip (-)", 1.0),
                ("rms_torque", "mean RMS torque (N m)", 1.0)),
        evaluate=lambda result, say=print: _evaluate(problem, setup, result, say),
        exact=lambda params: exact_values(problem, setup, params),
        report=lambda out, result, ev: _report(problem, setup, obj, Path(out), result, ev),
        compiler_options=closed_loop.COMPILER_OPTIONS,
    )
    return obj
