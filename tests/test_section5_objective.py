"""The Section V objective's held-out evaluation as a library (``tuning.objectives.section5``):
evaluating named weight sets on a problem's held-out batch, pooling per wheel class, the summary
and markdown tables, the conservative verdict, and the exact metrics on the nominal plant.

The table and verdict tests run on hand-made :class:`ScenarioMetrics` (numpy only, no
compilation); the evaluation tests share one tiny problem (4 held-out scenarios) and the quick
Sec. V grid.
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import jglocal
from jglocal import regulation as reg
from jglocal.params import WHEEL_CLASSES, Weights
from tuning.config import ObjectiveConfig, ScenarioConfig, TunerConfig
from tuning.objectives import build_problem
from tuning.objectives import section5 as ev

CASES = [(w, s, m) for w in WHEEL_CLASSES for s in reg.SIGNALS for m in ev.METRICS]


def synthetic(rise: np.ndarray, status=None) -> ev.ScenarioMetrics:
    """Metrics ``[S, 4, 2]`` with ``rise`` as every metric (rise, overshoot, settling)."""
    rise = np.asarray(rise, dtype=float)
    S = rise.shape[0]
    status = np.zeros(S, dtype=int) if status is None else np.asarray(status)
    return ev.ScenarioMetrics(rise, rise.copy(), rise.copy(), -np.ones(S), status, np.ones(S),
                             np.ones(S))


@pytest.fixture
def two_sets():
    """``a`` and ``b`` on 3 scenarios: b = a + 1 everywhere, except one never-reached
    response of a (scenario 0, wheel 3, F_x) and one failed design of b (scenario 2)."""
    base = np.arange(3 * 4 * 2, dtype=float).reshape(3, 4, 2)
    a = base.copy()
    a[0, 2, 0] = np.nan
    return {"a": synthetic(a), "b": synthetic(base + 1.0, status=[0, 0, 2])}


# --------------------------------------------------------------------------------- pooling
def test_class_values_pool_the_wheels_of_a_class_over_successful_designs(two_sets):
    a, b = two_sets["a"], two_sets["b"]
    odd_fx = ev.class_values(a, "rise_time_ms", "odd", "Fx")
    expected = a.rise_time_ms[:, [0, 2], 0].ravel()
    np.testing.assert_array_equal(odd_fx, expected)  # wheels 1 and 3 (rows 0, 2), NaN kept
    assert np.isnan(odd_fx).sum() == 1
    even_fy = ev.class_values(b, "settling_time_ms", "even", "Fy")
    np.testing.assert_array_equal(even_fy, b.settling_time_ms[:2][:, [1, 3], 1].ravel())


def test_conservative_values_count_failures_and_never_reached_as_inf(two_sets):
    a = ev.conservative_values(two_sets["a"], "rise_time_ms", "odd", "Fx")
    b = ev.conservative_values(two_sets["b"], "rise_time_ms", "odd", "Fx")
    assert a.shape == b.shape == (6,)  # every scenario, both wheels
    assert np.isposinf(a).sum() == 1 and np.isposinf(b[-2:]).all() and np.isfinite(b[:4]).all()
    assert np.isnan(two_sets["a"].rise_time_ms[0, 2, 0])  # the input is left alone


# ---------------------------------------------------------------------------------- tables
def test_summary_table_medians_worst_and_counts(two_sets):
    rows = ev.summary_table(two_sets)
    assert len(rows) == 2 * (len(CASES) + 1)  # and a peak-torque row per weight set
    keyed = {(r["weights"], r["wheel"], r["signal"], r["metric"]): r for r in rows}
    torque = keyed[("b", "all", "-", "peak_torque_Nm")]
    assert torque["median"] == 1.0 and torque["scenarios"] == 2  # failed designs left out
    r = keyed[("a", "odd", "Fx", "rise_time_ms")]
    values = ev.class_values(two_sets["a"], "rise_time_ms", "odd", "Fx")
    finite = values[np.isfinite(values)]
    assert r["median"] == np.median(finite) and r["worst"] == finite.max()
    assert (r["not_reached"], r["scenarios"], r["failed_designs"]) == (1, 3, 0)
    r = keyed[("b", "even", "Fy", "overshoot_pct")]
    assert (r["not_reached"], r["scenarios"], r["failed_designs"]) == (0, 2, 1)


def test_markdown_and_text_tables(two_sets):
    rows = ev.summary_table(two_sets)
    md = ev.markdown_table(rows, caption="held-out, D8 plant")
    lines = md.splitlines()
    assert lines[0] == "held-out, D8 plant"
    table = [line for line in lines if line.startswith("| ")]
    assert len(table) == 1 + len(CASES)
    assert table[0] == ("| wheel | signal | metric | a median | b median | a worst | b worst |")
    assert table[1].startswith("| odd | Fx | rise [ms] |") and "(1 n/r)" in table[1]
    assert "Failed designs per weight set: {'a': 0, 'b': 1}." in md
    assert not ev.markdown_table(rows).startswith("\n")  # no caption: the table comes first
    text = ev.format_table(rows).splitlines()
    assert len(text) == 2 + len(CASES) + 1 + 2  # and the peak-torque line and its legend
    assert "a median" in text[0] and "*" in text[2] and "peak_torque_Nm" in text[-3]


# --------------------------------------------------------------------------------- verdict
def test_verdict_is_strict_and_conservative(two_sets):
    v = ev.verdict(two_sets, "a", "b")
    assert (v["challenger"], v["baseline"], v["comparisons"]) == ("a", "b", len(CASES))
    assert [(r["wheel"], r["signal"], r["metric"]) for r in v["rows"]] == CASES
    for r in v["rows"]:
        assert r["beats_on_median"] == (r["a_median"] < r["b_median"])
        assert r["beats_on_worst"] == (r["a_worst"] < r["b_worst"])
    # b's failed design makes its worst case +inf everywhere; a's lone never-reached response
    # makes a's odd F_x worst +inf too, and inf < inf is no win.
    odd_fx = [r for r in v["rows"] if (r["wheel"], r["signal"]) == ("odd", "Fx")]
    assert all(r["a_worst"] == np.inf and not r["beats_on_worst"] for r in odd_fx)
    assert all(r["a_not_reached_or_failed"] == 1 for r in odd_fx)
    assert v["worst_wins"] == len(CASES) - len(odd_fx)
    # Pooled odd F_x, sorted: a [0, 8, 12, 16, 20, inf], b [1, 5, 9, 13, inf, inf]: the
    # +inf entries move the medians (14 and 11), so a loses there although a < b pointwise.
    assert (odd_fx[0]["a_median"], odd_fx[0]["b_median"]) == (14.0, 11.0)
    assert v["median_wins"] == sum(r["beats_on_median"] for r in v["rows"])
    assert v["median_wins"] == len(CASES) - len(odd_fx)
    same = ev.verdict({"a": two_sets["a"], "c": two_sets["a"]}, "a", "c")
    assert same["median_wins"] == same["worst_wins"] == 0  # a tie is not a win
    assert "strict" in ev.VERDICT_CONVENTION and "+inf" in ev.VERDICT_CONVENTION


# ------------------------------------------------------------------- held-out, nominal plant
@pytest.fixture(scope="module")
def problem():
    cfg = TunerConfig(steps=1, scenarios=ScenarioConfig(count=4, heldout=4),
                      objective=ObjectiveConfig(grid="quick"))
    return build_problem(cfg)


@pytest.fixture(scope="module")
def heldout(problem):
    weights = {"fig4": jglocal.paper_weights("fig4"), "fig5": jglocal.paper_weights("fig5")}
    return weights, ev.evaluate_heldout(problem, weights, reg.QUICK_GRID)


def test_evaluate_heldout_is_evaluate_weights_on_the_heldout_batch(problem, heldout):
    weights, results = heldout
    assert list(results) == ["fig4", "fig5"]
    direct = ev.evaluate_weights(weights["fig5"], problem.heldout, problem.nominal,
                                 reg.QUICK_GRID)
    for got, want in zip(results["fig5"], direct, strict=True):
        np.testing.assert_array_equal(got, want)
    res = results["fig4"]
    assert res.rise_time_ms.shape == (4, 4, 2) and res.status.shape == (4,)
    assert np.all(res.status == 0) and np.all(res.abscissa < 0)
    rows = ev.summary_table(results)
    assert all(r["scenarios"] == 4 for r in rows)


def test_as_arrays_gives_one_compilation_for_float_and_array_weights():
    w = jglocal.paper_weights("fig4")
    a = ev.as_arrays(w)
    assert all(isinstance(x, jax.Array) and x.dtype == np.float64
               for x in jax.tree_util.tree_leaves(a))
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(w)
    assert float(a.r_g1) == w.r_g1


def test_unchecked_nominal_run_designs_on_strong_floats(problem, monkeypatch):
    """The unchecked nominal run hands its traced design strong float leaves, as
    ``jglocal.hlqr.design`` does, so both run one compiled design (a weak leaf, which the
    problem's nominal plant has, compiles a second one). The weights are the paper's Python
    floats."""
    weak = [leaf for leaf in jax.tree_util.tree_leaves(problem.nominal)
            if jax.numpy.asarray(leaf).weak_type]
    assert weak  # the case is real: the nominal plant has weak leaves
    seen = []
    real = ev._design

    def spy(plant, weights):
        seen.extend(jax.numpy.asarray(x).weak_type
                    for x in jax.tree_util.tree_leaves((plant, weights)))
        return real(plant, weights)

    monkeypatch.setattr(ev, "_design", spy)
    ev.nominal_metrics(jglocal.paper_weights("fig4"), problem.nominal)
    assert seen and not any(seen)


def test_nominal_run_matches_the_regulation_module():
    plant = jglocal.default_plant()
    w = jglocal.paper_weights("fig4")
    run = ev.nominal_run(w, plant, reg.QUICK_GRID)
    # The reference: the regulation module's own response and metrics, jitted (the same
    # computation as eager op-by-op dispatch, at a third of its cost; test_rollout's loop
    # reference compiles this very jax.jit(reg.response)).
    d, r = jax.jit(reg.response, static_argnums=2)(plant, w, reg.QUICK_GRID)
    m = jax.jit(reg.step_metrics)(r)
    assert [(rec["wheel"], rec["signal"]) for rec in run.records] == [
        (wheel, signal) for wheel in reg.REPORTED_WHEELS for signal in reg.SIGNALS]
    for rec in run.records:
        wi, si = reg.REPORTED_WHEELS[rec["wheel"]], reg.SIGNALS[rec["signal"]]
        np.testing.assert_allclose(rec["rise_time_ms"], 1e3 * float(m.rise_time[wi, si]),
                                   rtol=1e-9)
        np.testing.assert_allclose(rec["overshoot_pct"], float(m.overshoot[wi, si]), rtol=1e-9)
    np.testing.assert_allclose(run.response.x, np.asarray(r.x), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(run.design.F, np.asarray(d.F), rtol=1e-12)
    assert run.peak_torque_Nm == pytest.approx(float(np.max(np.abs(np.asarray(r.u)))))
    assert int(run.design.diagnostics.status) == 0
    assert set(run.metrics) == {"odd_Fx", "odd_Fy", "even_Fx", "even_Fy"}
    assert set(run.metrics["odd_Fx"]) == set(ev.METRICS)


def test_nominal_run_validates_and_nominal_metrics_keeps_its_format():
    plant = jglocal.default_plant()
    w = jglocal.paper_weights("fig5")
    bad = w._replace(R=-w.R)
    with pytest.raises(ValueError, match="R"):
        ev.nominal_run(bad, plant, reg.QUICK_GRID)
    traced = ev.nominal_run(bad, plant, reg.QUICK_GRID, check=False)  # no raise: a status
    assert int(traced.design.diagnostics.status) != 0
    m = ev.nominal_metrics(w, plant)  # the default grid, as gains.json has it
    assert set(m) == {"odd_Fx", "odd_Fy", "even_Fx", "even_Fy"}
    assert all(set(v) == set(ev.METRICS) for v in m.values())
    assert isinstance(w, Weights) and m["odd_Fx"]["rise_time_ms"] > 0
