"""Tests of the closed-loop vehicle objective (``tune-gains --objective vehicle``): config
validation, the objective's gradient against finite differences, a training step that compiles
once and lowers the loss, the friction belief, and (slow) the CLI end to end.

The objective runs a whole closed-loop maneuver per scenario, so the tests use a short maneuver
(a 0.2 m straight in 0.3 s plus a 0.1 s hold, 200 steps) and two scenarios.
"""

from __future__ import annotations

import csv
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jglocal
from jglocal import closed_loop, trajectory
from jglocal.params import static_normal_load
from tuning import cli, objectives, train
from tuning.config import ConfigError, config_from_dict
from tuning.objectives import initial_weights
from tuning.objectives.vehicle import (
    soft_peak,
    spectral_radius_estimate,
    vehicle_loss,
    vehicle_setup,
)


def make_cfg(**over):
    data = {"objective_kind": "vehicle", "steps": 3, "scenarios": {"count": 2, "heldout": 4},
            "optimizer": {"learning_rate": 0.2, "schedule": "constant"}}
    for key, value in over.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    return config_from_dict(data)


def static_load(plant) -> float:
    return static_normal_load(plant.vehicle.m, plant.num_wheels)


#: The tuning problems of the configs used here (built once per config).
_PROBLEMS: dict = {}


def vehicle_objective(params, scenarios, nominal, spec, cfg, setup):
    """The vehicle loss with config ``cfg`` on the test's short maneuver ``setup``."""
    if cfg not in _PROBLEMS:
        with jax.ensure_compile_time_eval():  # may be first called while jit traces
            _PROBLEMS[cfg] = objectives.build_problem(cfg, nominal, default_init="vehicle")
    loss, (aux, _) = vehicle_loss(params, scenarios, _PROBLEMS[cfg], setup)
    return loss, aux


@pytest.fixture(scope="module")
def problem():
    cfg = make_cfg()
    p = objectives.build_problem(cfg, default_init="vehicle")
    setup = vehicle_setup(cfg, p.nominal.vehicle)._replace(
        traj=trajectory.straight(distance=0.2, duration=0.3, hold=0.1), num_steps=200)
    return cfg, p.nominal, p.spec, p.initial_params, p.training, setup


# ------------------------------------------------------------------------------------- config
def test_vehicle_config_defaults_and_auto_init():
    cfg = make_cfg()
    assert cfg.objective_kind == "vehicle" and cfg.vehicle.maneuver == "diagonal"
    w = initial_weights(cfg)  # "auto" means the vehicle weights for this objective
    np.testing.assert_allclose(np.asarray(w.Q), np.asarray(jglocal.vehicle_weights().Q))
    section5 = initial_weights(config_from_dict({}))
    np.testing.assert_allclose(np.asarray(section5.Q),
                               np.asarray(jglocal.paper_weights("fig5").Q))


@pytest.mark.parametrize(("section", "key", "value", "named"), [
    ("vehicle", "maneuver", "figure_eight", "vehicle.maneuver"),
    ("vehicle", "belief", "psychic", "vehicle.belief"),
    ("vehicle", "dt", -1e-3, "vehicle.dt"),
    ("robot", "torque_limit", -1.0, "robot.torque_limit"),
    ("vehicle", "torque_limit", 3.0, "robot.torque_limit"),  # moved: the message says where
    ("vehicle", "path_scale_m", 0.0, "vehicle.path_scale_m"),
    ("vehicle", "wheels", 3, "vehicle.wheels"),
    ("weights", "init", "fig6", "weights.init"),
])
def test_bad_vehicle_config_names_the_key(section, key, value, named):
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        make_cfg(**{section: {key: value}})


def test_bad_objective_flag_is_rejected_before_anything_runs(tmp_path, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--objective", "figure_eight", "--out", str(tmp_path / "x")])
    assert not (tmp_path / "x").exists()


# ---------------------------------------------------------------------------------- objective
@pytest.fixture(scope="module")
def value_and_grad(problem):
    cfg, nominal, spec, params0, scenarios, setup = problem

    def f(p):
        return vehicle_objective(p, scenarios, nominal, spec, cfg, setup)

    return jax.jit(jax.value_and_grad(f, has_aux=True)), jax.jit(lambda p: f(p)[0])


@pytest.mark.heavy
def test_objective_is_finite_and_its_summaries_are_consistent(problem, value_and_grad):
    cfg, nominal, spec, params0, scenarios, setup = problem
    (loss, aux), grads = value_and_grad[0](params0)
    assert np.isfinite(float(loss)) and float(loss) > 0
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grads))
    assert int(aux.failed) == 0
    assert 0 < float(aux.path_mm) <= float(aux.worst_path_mm)
    # With two scenarios the aux mean and max give both RMS path errors; scenario 0's direct
    # simulation must be one of them (1e-6 relative: the objective adds 1e-12 under its sqrt).
    w = initial_weights(cfg)
    road = jax.tree_util.tree_map(lambda a: a[0], jax.vmap(jglocal.vehicle.road_from_scenario)(
        scenarios))
    ctrl = closed_loop.make_controller(w, road, torque_limit=cfg.robot.torque_limit)
    run = closed_loop.simulate(setup.x0, setup.traj, setup.vehicle, road, ctrl,
                               num_steps=setup.num_steps)
    e = np.linalg.norm(np.asarray(run.x[:, :2] - run.ref[:, :2]), axis=1)
    rms0 = 1e3 * np.sqrt(np.mean(e ** 2))
    worst, best = float(aux.worst_path_mm), 2 * float(aux.path_mm) - float(aux.worst_path_mm)
    assert min(abs(rms0 - worst), abs(rms0 - best)) <= 1e-6 * rms0


@pytest.mark.heavy
def test_objective_gradient_matches_finite_differences(problem, value_and_grad):
    """Directional derivative along a random direction in parameter space vs a 5-point central
    difference (h = 1e-2 on log-weights: the forward solve's ~1e-9 relative noise, D13,
    swamps narrower steps). Tolerance 2 %: the stencil's O(h^4) error and the saturating clip."""
    cfg, nominal, spec, params0, scenarios, setup = problem
    vg, value = value_and_grad
    flat0, unravel = jax.flatten_util.ravel_pytree(params0)
    direction = jax.random.normal(jax.random.PRNGKey(3), flat0.shape)
    direction = direction / jnp.linalg.norm(direction)
    (_, _), grads = vg(params0)
    analytic = float(jnp.dot(jax.flatten_util.ravel_pytree(grads)[0], direction))
    h = 1e-2

    def at(s):
        return float(value(unravel(flat0 + s * direction)))

    fd = (-at(2 * h) + 8 * at(h) - 8 * at(-h) + at(-2 * h)) / (12 * h)
    assert abs(analytic) > 1e-6  # the weights move the loss at all
    assert analytic == pytest.approx(fd, rel=2e-2, abs=1e-8)


def test_soft_peak_stays_below_the_max_and_does_not_grow_with_the_samples():
    """The soft peak of the vehicle terms (D15) is the softmax-weighted mean: never above the
    maximum, about T / 2 below a smooth peak, and the same however finely the signal is sampled
    (a log-sum-exp would lie up to T log N above the maximum and grow with N)."""
    T = 0.05
    values = []
    for n in (501, 2001, 8001):
        t = np.linspace(0.0, 5.0, n)
        # four wheels, the highest peak 0.9 on wheel 2; a smooth bump of width 0.2 s
        x = jnp.asarray(np.stack([h * np.exp(-((t - c) / 0.2) ** 2)
                                  for h, c in ((0.5, 1.0), (0.7, 2.0), (0.9, 3.0), (0.2, 4.0))],
                                 axis=1))
        v = float(soft_peak(x, T))
        assert float(jnp.mean(x)) < v <= float(jnp.max(x))
        assert float(jnp.max(x)) - v < T
        values.append(v)
    assert max(values) - min(values) < 1e-3 * T
    # a flat signal's soft peak is its value
    assert float(soft_peak(jnp.full((100, 4), 0.3), T)) == pytest.approx(0.3, rel=1e-12)


def test_progress_line_keeps_small_path_errors_readable():
    from tuning.objectives.vehicle import _progress

    row = dict(path_mm=0.2022, worst_path_mm=0.2045, heading_mrad=0.0746, slip_ratio=0.03,
               rms_torque=0.36, step_ratio=3.43)
    assert "path 0.202 mm (worst 0.204) heading 0.0746 mrad" in _progress(row)
    assert "(worst 517)" in _progress({**row, "worst_path_mm": 517.3})
    assert "(worst 1234)" in _progress({**row, "worst_path_mm": 1234.4})


@pytest.mark.heavy
def test_soft_peaks_are_near_the_exact_maxima_and_do_not_move_with_the_step(problem):
    """On the short maneuver, the soft peaks of the smooth path error and torque sit within
    their temperature below the run's exact maxima (a log-sum-exp put them up to T log N above),
    the slip peak is below its maximum, and halving the step moves the slip peak by a small
    fraction of its temperature (a log-sum-exp moved it by T log 2 = 0.035 per halving)."""
    from tuning.objectives import vehicle as vo

    cfg, nominal, spec, params0, scenarios, setup = problem
    p = objectives.build_problem(cfg, nominal, default_init="vehicle")
    weights, gain, dstatus, _ = vo._design(params0, p)
    scenario = jax.tree_util.tree_map(lambda a: a[0], scenarios)
    road = jglocal.vehicle.road_from_scenario(scenario, setup.tau)
    ctrl = vo._controller(weights, gain, p.nominal, road, cfg)  # the one _terms builds
    slip = {}
    for dt, steps in ((cfg.vehicle.dt, setup.num_steps), (cfg.vehicle.dt / 2, 2 * setup.num_steps)):
        p_dt = p._replace(config=make_cfg(vehicle={"dt": dt}))
        terms = jax.jit(lambda s, p_dt=p_dt, steps=steps: vo._terms(
            weights, gain, dstatus, s, p_dt, setup._replace(num_steps=steps)))(scenario)
        run = closed_loop.simulate_core(setup.x0, setup.traj, setup.vehicle, road, ctrl,
                                        jnp.asarray(dt), 1, steps, False)
        exact = closed_loop.run_metrics(run)
        for soft, peak, T in ((terms.max_path, exact.max_path_error, 1e-4),
                              (terms.peak_torque, exact.peak_torque, 0.01)):
            assert float(peak) - T < float(soft) <= float(peak) * (1 + 1e-9)
        # The slip ratio's start transient is a brief spike above a lower plateau, which the
        # softmax weights count by its duration: between the mean and the maximum, nearer the
        # maximum than a plain mean.
        ratio = np.abs(np.asarray(run.slip)) / np.asarray(jglocal.friction.peak_slip(road.coeffs))
        assert 0.5 * (np.mean(ratio) + np.max(ratio)) < float(terms.slip_peak) <= np.max(ratio)
        slip[dt] = float(terms.slip_peak)
    assert abs(slip[cfg.vehicle.dt] - slip[cfg.vehicle.dt / 2]) < 0.1 * cfg.vehicle.slip_temperature


@pytest.mark.heavy
def test_training_step_compiles_once_and_lowers_the_loss(problem):
    cfg, nominal, spec, params0, scenarios, setup = problem
    # Small Adam steps (0.02 on log-weights): each step follows the gradient's sign, so a
    # descent direction lowers this non-convex loss only for steps this short.
    optimizer = train.make_optimizer(make_cfg(optimizer={"learning_rate": 0.02}).optimizer, 4)
    traces = []

    def loss_fn(p, s):
        traces.append(1)
        return vehicle_objective(p, s, nominal, spec, cfg, setup)

    @jax.jit
    def step(state, s):
        (loss, aux), g = jax.value_and_grad(loss_fn, has_aux=True)(state.params, s)
        updates, opt_state = optimizer.update(g, state.opt_state, state.params)
        return state._replace(params=jax.tree_util.tree_map(jnp.add, state.params, updates),
                              opt_state=opt_state, step=state.step + 1), loss

    state = train.init_state(params0, optimizer)
    losses = []
    for _ in range(4):
        state, loss = step(state, scenarios)
        losses.append(float(loss))
    assert len(traces) == 1
    assert losses[-1] < losses[0]


@pytest.mark.heavy
def test_belief_matters_on_ice(problem):
    """A controller that believes the road is dry concrete asks ice for forces it cannot
    give: its slip peaks relative to the ice's friction peak exceed the informed one's."""
    cfg, nominal, spec, params0, scenarios, setup = problem
    ice = jglocal.friction.scenario("ice", F_N=static_load(nominal))
    batch = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), ice)
    out = {}
    for belief in ("true", "nominal"):
        c = make_cfg(vehicle={"belief": belief})
        _, aux = vehicle_objective(params0, batch, nominal, spec, c, setup)
        out[belief] = float(aux.slip_ratio)
    assert out["nominal"] > out["true"]


# ---------------------------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_cli_vehicle_objective_end_to_end(tmp_path):
    out = tmp_path / "run"
    code = cli.main(["--objective", "vehicle", "--steps", "2", "--scenarios", "2",
                     "--heldout", "4", "--out", str(out), "--quiet"])
    assert code == 0
    for name in ("gains.json", "history.csv", "config.toml", "heldout_table.txt",
                 "heldout_summary.json", "loss.png", "paths.png", "heldout_distributions.png"):
        assert (out / name).stat().st_size > 100, name
    gains = json.loads((out / "gains.json").read_text())
    assert gains["objective_kind"] == "vehicle" and gains["maneuver"] == "diagonal"
    assert {r["weights"] for r in gains["heldout_summary"]} == {"initial", "fig4", "tuned"}
    rows = list(csv.DictReader((out / "history.csv").open()))
    assert len(rows) == 2 and "path_mm" in rows[0]
    assert all(np.isfinite(float(r["loss"])) for r in rows)
    # The paper's Fig. 4 weights saturate the motors on the vehicle (bang-bang torque).
    peak = next(r for r in gains["heldout_summary"]
                if r["weights"] == "fig4" and r["metric"] == "peak |T|")
    assert peak["median"] == pytest.approx(gains["config"]["robot"]["torque_limit"])
    assert "vehicle" in (out / "config.toml").read_text()


@pytest.mark.slow
def test_cli_tunes_the_estimator_rates_with_the_weights(tmp_path):
    """``belief = "estimated"`` end to end: the estimator's rates move with the weights, and
    gains.json reports them (tuned = the checkpoint's best, in log coordinates) with the
    sensor model the loop ran on."""
    cfg = tmp_path / "est.toml"
    cfg.write_text('no_regret = false\n[vehicle]\nbelief = "estimated"\n'
                   '[sensors]\nencoder_noise = 0.02\n'
                   '[optimizer]\nschedule = "constant"\nlearning_rate = 0.05\n')
    out = tmp_path / "run"
    code = cli.main(["--objective", "vehicle", "--config", str(cfg), "--steps", "3",
                     "--scenarios", "2", "--heldout", "4", "--out", str(out), "--quiet"])
    assert code == 0
    gains = json.loads((out / "gains.json").read_text())
    est = gains["estimator"]
    assert est["tuned_with_weights"] is True
    assert est["sensors"]["encoder"]["noise"] == pytest.approx(0.02)
    ckpt = np.load(out / "checkpoint.npz")
    np.testing.assert_allclose([est["tuned"]["force_rate"], est["tuned"]["bank_memory"]],
                               np.exp(ckpt["best_3"]), rtol=1e-12)
    # the optimizer moved the rates (TrainState.params.est, the fourth state leaf)
    moved = np.exp(ckpt["state_3"])
    assert not np.allclose(moved, [est["initial"]["force_rate"], est["initial"]["bank_memory"]],
                           rtol=1e-3)
    assert {r["weights"] for r in gains["heldout_summary"]} == {"initial", "fig4", "tuned"}
    assert (out / "paths.png").stat().st_size > 100


#: jitted, one compilation for both weights (run eagerly, every operation of the repeated
#: squaring and of its gradient would compile on its own)
_radius_estimate = jax.jit(spectral_radius_estimate)
_radius_estimate_grad = jax.jit(jax.grad(spectral_radius_estimate))


@pytest.mark.parametrize("name", ["vehicle", "fig4"])
def test_spectral_radius_estimate_bounds_the_step_ratio(name):
    """The objective's smooth bound on the design closed loop's spectral radius is an upper
    bound within 15 % of the eigenvalue radius (power 64), with a finite gradient, so the
    STEP_TOO_LONG hard goal sees what closed_loop.step_ratio sees."""
    w = jglocal.vehicle_weights() if name == "vehicle" else jglocal.paper_weights("fig4")
    road = jglocal.vehicle.uniform_road("dry_concrete")
    ctrl = closed_loop.make_controller(w, road)
    A = closed_loop.design_closed_loop(ctrl)
    rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A)))))
    est = float(_radius_estimate(A))
    assert rho <= est <= 1.15 * rho
    assert closed_loop.step_ratio(ctrl, 2e-3) == pytest.approx(2e-3 * rho)
    g = _radius_estimate_grad(A)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0


@pytest.mark.heavy
def test_objective_reports_the_step_ratio(problem, value_and_grad):
    cfg, nominal, spec, params0, scenarios, setup = problem
    (_, aux), _ = value_and_grad[0](params0)
    ctrl = closed_loop.make_controller(initial_weights(cfg), setup.nominal_road)
    exact = closed_loop.step_ratio(ctrl, cfg.vehicle.dt)
    assert exact <= float(aux.step_ratio) <= 1.15 * exact


# --------------------------------------------------------------------- the estimated belief
#: A gentle straight (0.1 m in 0.5 s, 0.1 s hold: 300 steps) on dry concrete and wet asphalt,
#: where the maneuver is feasible: on ice the wheels spin whatever the controller does, and
#: the loss of a spinning wheel is too rough for finite differences to follow.
EST_TRAJ = dict(distance=0.1, duration=0.5, hold=0.1)


@pytest.fixture(scope="module")
def estimated():
    from tuning.objectives import vehicle as vo

    cfg = make_cfg(vehicle={"belief": "estimated"})
    objective = objectives.build(cfg)
    p = objective.problem
    setup = vehicle_setup(cfg, p.nominal.vehicle)._replace(
        traj=trajectory.straight(**EST_TRAJ), num_steps=300)
    F_N = static_load(p.nominal)
    batch = jax.tree_util.tree_map(
        lambda *a: jnp.stack(a), *(jglocal.friction.scenario(s, F_N=F_N)
                                   for s in ("dry_concrete", "wet_asphalt")))

    def f(params):
        loss, (aux, _) = vo.vehicle_loss(params, batch, p, setup)
        return loss, aux

    return dict(cfg=cfg, problem=p, setup=setup, batch=batch, vo=vo,
                value_and_grad=jax.jit(jax.value_and_grad(f, has_aux=True)),
                value=jax.jit(lambda q: f(q)[0]))


def test_estimated_belief_starts_from_the_default_estimator_rates(estimated):
    from jglocal import estimated_loop as el

    est = np.asarray(estimated["problem"].initial_params.est)
    np.testing.assert_allclose(np.exp(est), [el.LOOP_FORCE_RATE,
                                             el.Estimation.default().bank.memory])
    # without tune_estimator the start carries no estimator leaves: only the weights are tuned
    off = objectives.build(make_cfg(vehicle={"belief": "estimated", "tune_estimator": False}))
    assert off.problem.initial_params.est is None
    # the other beliefs carry none either
    plain = objectives.build(make_cfg())
    assert plain.problem.initial_params.est is None
    # every vehicle objective's step compiles with the vehicle simulations' options (D14)
    for objective in (off, plain):
        assert objective.compiler_options == closed_loop.COMPILER_OPTIONS


@pytest.mark.heavy
def test_estimated_objective_at_the_default_rates_is_the_untuned_estimator(estimated):
    """The loss with ``est`` at the default rates equals the loss with no ``est`` at all (the
    estimator's defaults), and moving a rate moves the loss."""
    p, value = estimated["problem"], estimated["value"]
    with_est = float(value(p.initial_params))
    without = float(value(p.initial_params._replace(est=None)))
    assert with_est == pytest.approx(without, rel=1e-12)
    moved = p.initial_params._replace(est=p.initial_params.est + jnp.asarray([1.0, 0.0]))
    assert abs(float(value(moved)) - with_est) > 1e-6 * with_est


@pytest.mark.heavy
def test_estimated_objective_gradient_in_the_estimator_rates_matches_central_differences(
        estimated):
    """The gradient reaches the estimator's rates through the noisy loop (one key shared by
    the training scenarios): each component against a central difference (h = 1e-4 in log
    rate), and the weights' part along a random direction (5-point stencil, h = 1e-2)."""
    p, vg, value = estimated["problem"], estimated["value_and_grad"], estimated["value"]
    params0 = p.initial_params
    (loss, aux), grads = vg(params0)
    assert np.isfinite(float(loss)) and int(aux.failed) == 0
    h = 1e-4
    for i in range(2):
        e = jnp.zeros(2).at[i].set(h)
        fd = (float(value(params0._replace(est=params0.est + e)))
              - float(value(params0._replace(est=params0.est - e)))) / (2 * h)
        assert abs(float(grads.est[i])) > 1e-8
        assert float(grads.est[i]) == pytest.approx(fd, rel=1e-3)
    weights_only = params0._replace(est=None)
    flat0, unravel = jax.flatten_util.ravel_pytree(weights_only)
    direction = jax.random.normal(jax.random.PRNGKey(5), flat0.shape)
    direction = direction / jnp.linalg.norm(direction)
    analytic = float(jnp.dot(jax.flatten_util.ravel_pytree(grads._replace(est=None))[0],
                             direction))
    hw = 1e-2

    def at(s):
        return float(value(unravel(flat0 + s * direction)._replace(est=params0.est)))

    fd = (-at(2 * hw) + 8 * at(hw) - 8 * at(-hw) + at(-2 * hw)) / (12 * hw)
    assert analytic == pytest.approx(fd, rel=2e-2, abs=1e-8)


@pytest.mark.heavy
def test_estimated_training_step_moves_the_rates_and_lowers_the_loss(estimated):
    p, vg = estimated["problem"], estimated["value_and_grad"]
    optimizer = train.make_optimizer(make_cfg(optimizer={"learning_rate": 0.02}).optimizer, 4)
    state = train.init_state(p.initial_params, optimizer)
    losses = []
    for _ in range(4):
        (loss, _), g = vg(state.params)
        updates, opt_state = optimizer.update(g, state.opt_state, state.params)
        state = state._replace(params=jax.tree_util.tree_map(jnp.add, state.params, updates),
                               opt_state=opt_state)
        losses.append(float(loss))
    assert losses[-1] < losses[0]
    assert np.all(np.abs(np.asarray(state.params.est - p.initial_params.est)) > 1e-3)


@pytest.mark.heavy
def test_estimated_heldout_evaluation_runs_each_scenario_with_its_own_key_and_rates(
        estimated):
    """evaluate_weights under the estimated belief equals simulate_estimated scenario by
    scenario, with the held-out key of its index and the given rates."""
    from jglocal import estimated_loop as el

    cfg, p, setup, vo = (estimated[k] for k in ("cfg", "problem", "setup", "vo"))
    w = initial_weights(cfg)
    rates = p.initial_params.est + jnp.asarray([0.5, -0.5])
    res = vo.evaluate_weights(w, estimated["batch"], cfg, setup, p.nominal, estimator=rates)
    keys = vo._heldout_keys(cfg, 2)
    data = np.asarray(jax.random.key_data(keys))
    assert not np.array_equal(data[0], data[1])  # each scenario draws its own noise
    est = vo.estimation_of(rates, setup)
    assert float(est.observer.force_rate) == pytest.approx(el.LOOP_FORCE_RATE * np.exp(0.5))
    ctrl = closed_loop.make_controller(w, setup.nominal_road, design_plant=p.nominal,
                                       torque_limit=cfg.robot.torque_limit)
    for k in range(2):
        sc = jax.tree_util.tree_map(lambda a, k=k: a[k], estimated["batch"])
        road = jglocal.vehicle.road_from_scenario(sc, setup.tau)
        run, _ = el.simulate_estimated(setup.x0, setup.traj, setup.vehicle, road, ctrl,
                                       key=keys[k], est=est, dt=cfg.vehicle.dt,
                                       num_steps=setup.num_steps)
        m = closed_loop.run_metrics(run)
        assert res["rms_path_error"][k] == pytest.approx(float(m.rms_path_error), rel=1e-9)
        assert res["status"][k] == int(run.status)
    assert res["rms_path_error"][0] != res["rms_path_error"][1]


@pytest.mark.parametrize(("over", "named"), [
    ({"sensors": {"encoder_period": 3e-3}}, "sensors.encoder_period"),
    ({"sensors": {"body_velocity_noise": -0.1}}, "sensors.body_velocity_noise"),
    ({"sensors": {"encoder_period": 0.0}}, "sensors.encoder_period"),
    ({"vehicle": {"belief": "estimated", "dt": 3e-3}}, "sensors.encoder_period"),
    ({"vehicle": {"belief": "estimated", "dt": 4e-3}, "sensors": {"encoder_period": 4e-3}},
     "sensors.body_velocity_period"),
    ({"sensors": {"imu_period": 1e-3}}, "sensors.imu_period"),
])
def test_bad_sensor_config_names_the_key(over, named):
    """Each bad setting is named by its config key; the unused torque sensor follows the step
    (a 4 ms step with sensor periods that are multiples of it loads)."""
    over = {**over, "vehicle": {"belief": "estimated", **over.get("vehicle", {})}}
    with pytest.raises(ConfigError, match=named.replace(".", r"\.")):
        make_cfg(**over)


def test_sensor_periods_that_fit_the_step_load():
    cfg = make_cfg(vehicle={"belief": "estimated", "dt": 4e-3},
                   sensors={"encoder_period": 4e-3, "body_velocity_period": 2e-2})
    sensors = cfg.sensors.sensors(cfg.vehicle.dt)
    assert sensors.torque.period == sensors.imu_accel.period == 4e-3


def test_gradient_guard_drops_only_the_scenario_whose_gradient_explodes():
    """Per scenario under vmap: a cotangent whose log-sensitivity norm (x * dL/dx, and dL/dl
    for entries given as logs) is above GRADIENT_LIMIT, or not finite, becomes zero; the
    others pass unchanged, and values are untouched."""
    from tuning.objectives import base

    def loss(x, log_rate, scale):
        def one(xi, li, si):
            g, lg = base.gradient_guard(xi, li)
            return si * (jnp.sum(g ** 2) + lg)

        S = scale.shape[0]
        return jnp.sum(jax.vmap(one)(base.per_scenario(x, S), base.per_scenario(log_rate, S),
                                     scale))

    x, log_rate = jnp.asarray([1.0, 2.0]), jnp.asarray(0.3)
    scale = jnp.asarray([1.0, 3.0, 1e12, jnp.inf])
    # jitted: run eagerly, every operation of the loss and its gradient would compile on its own
    value, (gx, gl) = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(x, log_rate, scale)
    assert float(value) == np.inf  # the values are the loss's own
    kept = 1.0 + 3.0
    np.testing.assert_allclose(np.asarray(gx), np.asarray(2 * x * kept))
    assert float(gl) == pytest.approx(kept)
    # the norm is in log-sensitivities: the same loss of entries in units 1e6 times smaller
    # (raw gradient 1e6 times larger, above the limit) still passes
    def rescaled(y):
        return 1e12 * jnp.sum(base.gradient_guard(y)[0] ** 2)

    y = x * 1e-6
    np.testing.assert_allclose(np.asarray(jax.jit(jax.grad(rescaled))(y)), np.asarray(2e12 * y))
