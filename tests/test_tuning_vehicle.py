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
from tuning.objectives.vehicle import vehicle_loss, vehicle_setup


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


@pytest.mark.parametrize("name", ["vehicle", "fig4"])
def test_spectral_radius_estimate_bounds_the_step_ratio(name):
    """The objective's smooth bound on the design closed loop's spectral radius is an upper
    bound within 15 % of the eigenvalue radius (power 64), with a finite gradient, so the
    STEP_TOO_LONG hard goal sees what closed_loop.step_ratio sees."""
    from tuning.objectives.vehicle import spectral_radius_estimate

    w = jglocal.vehicle_weights() if name == "vehicle" else jglocal.paper_weights("fig4")
    road = jglocal.vehicle.uniform_road("dry_concrete")
    ctrl = closed_loop.make_controller(w, road)
    A = closed_loop.design_closed_loop(ctrl)
    rho = float(np.max(np.abs(np.linalg.eigvals(np.asarray(A)))))
    est = float(spectral_radius_estimate(A))
    assert rho <= est <= 1.15 * rho
    assert closed_loop.step_ratio(ctrl, 2e-3) == pytest.approx(2e-3 * rho)
    g = jax.grad(spectral_radius_estimate)(A)
    assert np.all(np.isfinite(np.asarray(g))) and float(jnp.linalg.norm(g)) > 0


def test_objective_reports_the_step_ratio(problem, value_and_grad):
    cfg, nominal, spec, params0, scenarios, setup = problem
    (_, aux), _ = value_and_grad[0](params0)
    ctrl = closed_loop.make_controller(initial_weights(cfg), setup.nominal_road)
    exact = closed_loop.step_ratio(ctrl, cfg.vehicle.dt)
    assert exact <= float(aux.step_ratio) <= 1.15 * exact
