"""Your own robot and what you require of it: the robot and road descriptions change the design
exactly as the equations say, surface lists are obeyed, the Sec. V references scale with the
robot, requirements parse, normalize, pool and judge as documented, and the no-regret default
never returns weights that end worse than the start on a guarded metric."""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jglocal
from jglocal import friction, regulation
from jglocal.linearize import linearize
from jglocal.params import GRAVITY, Robot, design_plant, static_normal_load
from tuning import objectives
from tuning import requirements as rq
from tuning.config import ConfigError, ScenarioConfig, TunerConfig, config_from_dict
from tuning.scenarios import named_batch, training_scenarios

#: The issue's robot: 20 kg, 0.04 m wheels, 0.002 kg m^2 wheel inertia, on wet asphalt.
SMALL_ROBOT = {"mass": 20.0, "wheel_radius": 0.04, "wheel_inertia": 0.002}


# ------------------------------------------------------------------------ robot, road, targets
def test_a_robot_changes_the_design_exactly_as_eq4_says():
    """The design plant of a 20 kg robot on wet asphalt, linearized by jacfwd, against eq. (4)
    evaluated by hand: C1 = r sin(alpha) / I_w, C2 = 1 / (m r sin(alpha)), B = 1 / (omega I_w),
    and the tire rows' S_t / tau from the wet-asphalt tangent at the robot's own load."""
    robot = Robot(**SMALL_ROBOT, tire_lag=(0.015, 0.03), wheel_speed=25.0)
    plant = design_plant(robot, "wet_asphalt", 0.04)
    lin = linearize(plant)
    m, r, I_w, omega, a = 20.0, 0.04, 0.002, 25.0, np.pi / 4
    F_N = m * GRAVITY / 4
    c1, c2, c3 = friction.surface("wet_asphalt")
    slope = c1 * c2 * np.exp(-c2 * 0.04) - c3
    S_t = F_N * slope
    b = F_N * (c1 * (1 - np.exp(-c2 * 0.04)) - c3 * 0.04 - slope * 0.04)
    np.testing.assert_allclose(np.asarray(plant.tire.S_t), S_t, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(plant.tire.b), b, rtol=1e-12)
    C1, C2 = r * np.sin(a) / I_w, 1.0 / (m * r * np.sin(a))
    for i in range(4):
        s = (-1.0) ** (i + 1)
        A, B = np.asarray(lin.a[i]), np.asarray(lin.b[i])
        np.testing.assert_allclose(A[0, :], [-1 / 0.015, 0, S_t / 0.015, 0], rtol=1e-12)
        np.testing.assert_allclose(A[1, :], [0, -1 / 0.03, 0, S_t / 0.03], rtol=1e-12)
        np.testing.assert_allclose(A[2, 0], -C1 / (omega * np.sin(a)), rtol=1e-12)
        np.testing.assert_allclose(A[3, 1], C1 * s / (omega * np.cos(a)), rtol=1e-12)
        np.testing.assert_allclose(B[:, 0], [0, 0, 1 / (omega * I_w), 1 / (omega * I_w)],
                                   rtol=1e-12)
        np.testing.assert_allclose(np.asarray(lin.a_c[i])[2, 0], -C2 / (omega * np.sin(a)),
                                   rtol=1e-12)
    # ... and the default robot is the default plant, to the last bit.
    default = jglocal.default_plant()
    for x, y in zip(jax.tree_util.tree_leaves(design_plant()),
                    jax.tree_util.tree_leaves(default), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_robot_config_builds_the_problem_and_names_bad_keys():
    cfg = config_from_dict({"robot": SMALL_ROBOT, "road": {"surface": "wet_asphalt"},
                            "scenarios": {"count": 4, "heldout": 8}})
    assert cfg.robot.yaw_inertia == pytest.approx(20.0 * (0.5 ** 2 + 0.4 ** 2) / 12)
    problem = objectives.build_problem(cfg)
    assert float(problem.nominal.vehicle.m) == 20.0 and float(problem.nominal.vehicle.r) == 0.04
    F_N = 20.0 * GRAVITY / 4
    np.testing.assert_allclose(np.asarray(problem.training.F_N).sum(axis=1), 4 * F_N, rtol=1e-12)
    for bad, key in (({"robot": {"mass": 0}}, "robot.mass"),
                     ({"robot": {"tire_lag": [0.01, -0.02]}}, "robot.tire_lag"),
                     ({"robot": {"wheel_radius": -1.0}}, "robot.wheel_radius"),
                     ({"road": {"surface": "lava"}}, "road.surface"),
                     ({"road": {"slip": 1.5}}, "road.slip"),
                     ({"scenarios": {"surfaces": ["ice"]}}, "road.surfaces"),
                     ({"vehicle": {"torque_limit": 2.0}}, "robot.torque_limit")):
        with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
            config_from_dict(bad)


def test_targets_are_the_papers_fraction_of_each_robots_friction_limit():
    default = objectives.build_problem(TunerConfig(scenarios=ScenarioConfig(count=4, heldout=4)))
    np.testing.assert_allclose(np.asarray(default.targets), np.asarray(regulation.targets()),
                               rtol=1e-12)  # 200 N: the paper's, on the default plant
    cfg = config_from_dict({"robot": SMALL_ROBOT, "road": {"surface": "wet_asphalt"},
                            "scenarios": {"count": 4, "heldout": 4}})
    small = objectives.build_problem(cfg)
    limit = static_normal_load(20.0) * float(friction.peak_friction(
        friction.surface("wet_asphalt")))
    force = regulation.PAPER_TARGET_FRACTION * limit
    assert 55 < force < 62  # about 59 N, not 200 N
    np.testing.assert_allclose(np.asarray(small.targets)[:, 1], force, rtol=1e-12)
    fixed = objectives.build_problem(cfg.replace(targets=cfg.targets.__class__(force_N=40.0)))
    np.testing.assert_allclose(np.asarray(fixed.targets)[:, 1], 40.0)


def test_a_surface_list_is_obeyed_exactly():
    cfg = ScenarioConfig(count=16, named_fraction=0.5)
    batch = training_scenarios(cfg, 0, 49.05, surfaces=("wet_asphalt",))
    wet = friction.surface("wet_asphalt")
    for field, value in zip(friction.Burckhardt._fields, wet, strict=True):
        np.testing.assert_allclose(np.asarray(getattr(batch.coeffs, field)), value)
    names, _ = named_batch(cfg, 49.05, ("wet_asphalt",))
    assert names == ["uniform_wet_asphalt"]  # no icy split scenario sneaks in
    names, _ = named_batch(cfg, 49.05, ("wet_asphalt",), ("split_left_ice",))
    assert names == ["uniform_wet_asphalt", "split_left_ice"]  # ... unless asked for


# ------------------------------------------------------------------------------ requirements
PER = {"rise_time_ms": "per_signal", "peak_torque_Nm": "scalar"}


def test_requirement_tables_parse_with_documented_defaults_and_named_errors():
    (r,) = rq.parse_requirements([{"metric": "rise_time_ms", "max": 3}], PER)
    assert (r.wheel, r.signal, r.kind, r.over, r.sense, r.bound) == \
        ("all", "both", "hard", "median", "max", 3.0)
    bad = [({"metric": "speed", "max": 1}, "metric"), ({"metric": "rise_time_ms"}, "max or min"),
           ({"metric": "rise_time_ms", "max": 1, "min": 0}, "max or min"),
           ({"metric": "rise_time_ms", "max": 1, "over": "p50"}, "over"),
           ({"metric": "peak_torque_Nm", "max": 1, "wheel": "odd"}, "do not apply"),
           ({"metric": "rise_time_ms", "max": 1, "colour": "red"}, "colour")]
    for table, words in bad:
        with pytest.raises(ValueError, match=words):
            rq.parse_requirements([table], PER)


def test_pooling_statistics_and_normalization():
    """Within a scenario the class's wheels and signals pool by their worst entry; across
    scenarios the statistic decides; g <= 1 means met, for max and min bounds alike."""
    rng = np.random.default_rng(0)
    values = rng.uniform(1, 10, (7, 4, 2))
    odd_fx = rq.Requirement("rise_time_ms", 5.0, "max", "odd", "Fx", over="p90")
    pooled = rq.worst_of(odd_fx, values)
    np.testing.assert_array_equal(pooled, np.maximum(values[:, 0, 0], values[:, 2, 0]))
    assert rq.value_of(odd_fx, {"rise_time_ms": values}, {}) == np.quantile(pooled, 0.9)
    low = rq.Requirement("rise_time_ms", 5.0, "min", "even", "both", over="worst")
    np.testing.assert_array_equal(rq.worst_of(low, values), values[:, [1, 3]].min(axis=(1, 2)))
    assert rq.value_of(low, {"rise_time_ms": values}, {}) == values[:, [1, 3]].min()
    assert rq.normalized(5.0, odd_fx) == 1.0 and rq.normalized(10.0, odd_fx) == 2.0
    assert rq.normalized(2.5, low) == 1.5 and rq.normalized(7.5, low) == 0.5
    zero = rq.Requirement("rise_time_ms", 0.0, "max")
    assert rq.normalized(0.5, zero) == 1.5  # a zero bound normalizes by 1


def test_penalty_is_zero_inside_and_linear_outside():
    import jax.numpy as jnp

    reqs = (rq.Requirement("rise_time_ms", 2.0, "max"),
            rq.Requirement("peak_torque_Nm", 1.0, "min", kind="soft"))
    # penalty is traced inside the training loss: jitted here too, one compilation for the
    # three values instead of op-by-op dispatch of each.
    penalty = jax.jit(lambda values, bounds: rq.penalty(reqs, values, bounds, 10.0))
    bounds = jnp.asarray([2.0, 1.0])
    hard, soft = penalty(jnp.asarray([1.9, 3.0]), bounds)
    assert float(hard) == 0.0 and float(soft) == pytest.approx(1 - 2.0)
    hard, _ = penalty(jnp.asarray([3.0, 3.0]), bounds)  # g - 1 = 0.5
    assert float(hard) == pytest.approx(10.0 * (0.5 - 0.01))
    off, _ = penalty(jnp.asarray([30.0, 3.0]), jnp.asarray([jnp.inf, 1.0]))
    assert float(off) == 0.0  # an unbounded goal costs nothing
    g = jax.jit(jax.grad(lambda v: penalty(v, bounds)[0]))(jnp.asarray([1.99, 3.0]))
    assert float(g[0]) == 0.0  # and pulls nowhere while met


def test_no_regret_template_and_bounds():
    template = rq.no_regret_template("section5")
    assert len(template) == 25 and all(r.kind == "hard" for r in template)
    assert {r.over for r in template} == {"nominal", "median", "worst"}
    values = np.arange(1.0, 26.0)
    bounds = rq.no_regret_bounds(template, values, torque_limit=6.0)
    np.testing.assert_array_equal(bounds[:-1], values[:-1])
    assert bounds[-1] == 25.0  # peak torque: the initial one, above the limit
    assert rq.no_regret_bounds(template, np.ones(25), 6.0)[-1] == 6.0  # or the limit


def test_no_regret_bounds_stop_at_the_metrics_resolution():
    """A start value at rounding level (the nominal diagonal's heading error, ~4e-13 mrad)
    is bounded by the metric's resolution, not by its own noise; values above it, the
    margin and a start value that is not finite (no bound) are left as they were."""
    template = rq.no_regret_template("vehicle")
    metrics = [r.metric for r in template]
    values = np.array([0.6 if m == "path_error_mm" else 4e-13 if m == "heading_error_mrad"
                       else 0.9 for m in metrics])
    bounds = rq.no_regret_bounds(template, values, torque_limit=6.0)
    for m, v, b in zip(metrics, values, bounds, strict=True):
        if m == "heading_error_mrad":
            assert b == rq.NO_REGRET_FLOOR[m]
        elif m != "peak_torque_Nm":
            assert b == v
    tight = rq.no_regret_bounds(template, values, 6.0, margin=0.1)
    assert tight[metrics.index("path_error_mm")] == pytest.approx(0.54)
    assert tight[metrics.index("heading_error_mrad")] == rq.NO_REGRET_FLOOR["heading_error_mrad"]
    values[metrics.index("heading_error_mrad")] = np.nan
    assert np.isnan(rq.no_regret_bounds(template, values, 6.0)[metrics.index("heading_error_mrad")])
    # the verdict then meets a tuned value that is rounding too
    req = rq.with_bounds(template, bounds)[metrics.index("heading_error_mrad")]
    assert rq._met(req, 9.9e-14) and not rq._met(req, 2e-3)


@pytest.fixture(scope="module")
def tiny_objective():
    return objectives.build(TunerConfig(steps=2, scenarios=ScenarioConfig(count=4, heldout=8)))


def test_no_regret_returns_the_start_when_the_tuned_weights_break_a_guard(tiny_objective):
    """Tuned weights that make every wheel slower (Q scaled down 1e4) break the guarded rise
    times on the held-out evaluation: the judge does not return them but the initial weights,
    whose verdict is all met, and says so."""
    from tuning.train import FitResult

    problem = tiny_objective.problem
    p0 = problem.initial_params
    worse = p0._replace(q=p0.q - np.log(1e4))
    result = FitResult(config=problem.config, spec=problem.spec, initial_params=p0,
                       params=worse, best_params=worse, best_loss=1.0, history=[],
                       steps_done=2, skipped=0, stopped_early=False, compile_s=0.0,
                       run_s=0.0, candidates=((1.0, worse),))
    notes = []
    evaluation = tiny_objective.evaluate(result, notes.append)
    first = rq._verdict_of(rq.exact_requirements(problem, evaluation), evaluation)
    assert not first.all_hard_met  # the case is real
    judged = rq.judge(tiny_objective, result, evaluation, notes.append)
    assert judged.verdict.all_hard_met and "returning the initial weights" in judged.note
    assert any("break" in n for n in notes)
    np.testing.assert_array_equal(np.asarray(judged.result.best_params.q), np.asarray(p0.q))
    for row in judged.verdict.rows:  # the returned weights are the start: equal values
        assert row["tuned"] == pytest.approx(row["initial"], rel=1e-12) or \
            (np.isinf(row["tuned"]) and np.isinf(row["initial"]))


def test_user_requirements_fall_back_to_a_candidate_that_meets_more_of_them():
    """With user requirements, tuned weights that break a hard requirement the start met (Q
    scaled down 1e4: the median settling time goes from 119 to 162 ms) are
    not handed back: the judge returns the candidate meeting the most (here the initial
    weights) and says so; a candidate meeting no more than the tuned weights changes nothing."""
    from tuning.config import config_from_dict
    from tuning.train import FitResult

    cfg = config_from_dict({"steps": 2, "scenarios": {"count": 4, "heldout": 8},
                            "requirements": [{"metric": "settling_time_ms", "max": 140.0},
                                             {"metric": "rise_time_ms", "max": 1e-3,
                                              "over": "nominal"}]})
    objective = objectives.build(cfg)
    problem = objective.problem
    p0 = problem.initial_params
    worse = p0._replace(q=p0.q - np.log(1e4))
    result = FitResult(config=cfg, spec=problem.spec, initial_params=p0, params=worse,
                       best_params=worse, best_loss=1.0, history=[], steps_done=2, skipped=0,
                       stopped_early=False, compile_s=0.0, run_s=0.0,
                       candidates=((1.0, worse), (1.5, worse)))
    notes = []
    evaluation = objective.evaluate(result, notes.append)
    first = rq._verdict_of(rq.exact_requirements(problem, evaluation), evaluation)
    assert [r["met"] for r in first.rows] == [False, False]  # the case is real
    assert first.rows[0]["initial"] <= 140.0  # ... and the start met the first requirement
    judged = rq.judge(objective, result, evaluation, notes.append)
    assert [r["met"] for r in judged.verdict.rows] == [True, False]
    assert not judged.verdict.all_hard_met
    assert "meet 0 of 2" in judged.note and "returning the initial weights, which meet 1" in \
        judged.note
    np.testing.assert_array_equal(np.asarray(judged.result.best_params.q), np.asarray(p0.q))
    # when nothing meets more than the tuned weights, they are returned as they are
    same = result._replace(initial_params=worse, candidates=((1.0, worse),))
    ev_same = objective.evaluate(same, notes.append)
    kept = rq.judge(objective, same, ev_same, notes.append)
    assert kept.note is None and kept.result.best_params is worse


def test_a_level_never_reached_counts_as_the_worst_value_not_a_hole():
    """One scenario whose response never settles (NaN) must not turn a median into NaN: it is
    the worst value for the bound's direction."""
    values = np.array([[[1.0, 2.0]] * 4, [[3.0, 4.0]] * 4, [[np.nan, 5.0]] * 4])  # [3, 4, 2]
    high = rq.Requirement("settling_time_ms", 10.0, "max", over="median")
    assert rq.value_of(high, {"settling_time_ms": values}, {}) == 4.0
    assert np.isposinf(rq.value_of(dataclasses_replace(high, over="worst"),
                                   {"settling_time_ms": values}, {}))
    low = rq.Requirement("settling_time_ms", 0.5, "min", over="median")
    assert rq.value_of(low, {"settling_time_ms": values}, {}) == 1.0
    assert np.isneginf(rq.worst_of(low, values)[2])


def dataclasses_replace(req, **changes):
    import dataclasses

    return dataclasses.replace(req, **changes)


def test_each_distinct_weight_set_is_evaluated_once():
    calls = []
    fig5 = jglocal.paper_weights("fig5")
    out = objectives.base.evaluate_sets(
        {"initial": fig5, "fig4": jglocal.paper_weights("fig4"), "fig5": fig5},
        lambda w: calls.append(w) or len(calls))
    assert out == {"initial": 1, "fig4": 2, "fig5": 1} and len(calls) == 2
