"""Plant identification from the Section V table (tuning/identify.py, docs/design.md#D17)."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jglocal import hlqr, params
from jglocal import regulation as reg
from tuning import identify as idf

#: end-to-end runs of minutes: CI runs them after the default run (D21)
pytestmark = pytest.mark.heavy

GRID = reg.COARSE_GRID  # the properties below do not need the fine grid
DESIGN = idf.reading("design")
#: Batches of 8 starts on the coarse grid: the shapes of the experiment's quick run (8 cases x
#: 1 start), so the fits compile once for the whole module (run in-process below).
BATCH = 8


@pytest.fixture(scope="module")
def theta_default():
    return jnp.asarray(idf.default_theta())


@pytest.fixture(scope="module")
def table_fn():
    return jax.jit(lambda th, rd: idf.table(th, rd, GRID))


def test_design_reading_is_the_library_design(theta_default):
    """The identification's closed loop, under the project's own reading, is hlqr's eq. (9)
    gain, and its table is the regulation module's exact metrics on the default plant."""
    plant = idf.plant_of(idf.to_physical(theta_default), DESIGN)
    for name in idf.FIGURES:
        A_cl, F, r, ok = idf.closed_loop(plant, params.paper_weights(name), DESIGN)
        assert float(jnp.max(jnp.abs(r))) == 0.0  # D7: a feed-forward holds x*
        d = hlqr.design(params.default_plant(), params.paper_weights(name))
        assert bool(ok)
        np.testing.assert_allclose(F, d.F, rtol=0, atol=1e-10 * float(jnp.max(jnp.abs(d.F))))
        np.testing.assert_allclose(A_cl, d.A_cl, rtol=0,
                                   atol=1e-10 * float(jnp.max(jnp.abs(d.A_cl))))
    T = idf.table(theta_default, DESIGN, reg.QUICK_GRID)
    for fi, name in enumerate(idf.FIGURES):
        _, r = reg.response(params.default_plant(), params.paper_weights(name), reg.QUICK_GRID)
        m = reg.step_metrics(r)
        np.testing.assert_allclose(T.rise_ms[fi], 1e3 * m.rise_time, rtol=1e-9)
        np.testing.assert_allclose(T.overshoot_pct[fi], m.overshoot, rtol=1e-9)


def test_parameters_stay_in_their_ranges_and_round_trip():
    rng = np.random.default_rng(0)
    lo = np.array([p.lo for p in idf.PARAMS])
    hi = np.array([p.hi for p in idf.PARAMS])
    p = lo + (hi - lo) * rng.uniform(0.01, 0.99, (5, len(idf.PARAMS)))
    np.testing.assert_allclose(idf.to_physical(jnp.asarray(idf.to_theta(p))), p, rtol=1e-12)
    extreme = np.asarray(idf.to_physical(jnp.array([[-40.0] * 12, [40.0] * 12])))
    slack = 1e-12 * np.maximum(np.abs(lo), np.abs(hi))
    assert np.all(extreme >= lo - slack) and np.all(extreme <= hi + slack)
    bad = p[0].copy()
    bad[idf.PARAM_NAMES.index("tau_y")] = 1.0
    with pytest.raises(ValueError, match="tau_y"):
        idf.to_theta(bad)
    with pytest.raises(ValueError, match="unknown reading 'ring'"):
        idf.reading("ring")
    with pytest.raises(ValueError, match="unknown reading"):
        idf.default_cases(["design", "eq_13"])


def test_table_is_blind_to_offsets_and_to_the_scaling_direction(theta_default, table_fn):
    """D17: b does not enter the D7 regulation, and (omega c, I_w / c, m / c) leaves every
    coefficient of eq. (4) and the gains unchanged. The Gauss-Newton analysis sees both."""
    base = table_fn(theta_default, DESIGN)
    p = np.asarray(idf.to_physical(theta_default)).copy()
    q = p.copy()
    q[idf.PARAM_NAMES.index("b_x")], q[idf.PARAM_NAMES.index("b_y")] = -900.0, 1500.0
    moved = table_fn(jnp.asarray(idf.to_theta(q)), DESIGN)
    # (the round trip through theta moves the other parameters by rounding, cond(P) ~ 1e9)
    np.testing.assert_allclose(moved.rise_ms, base.rise_ms, rtol=1e-8)
    np.testing.assert_allclose(moved.overshoot_pct, base.overshoot_pct, rtol=1e-8)
    # without D7's feed-forward the offsets do enter (through f), and move the table
    no_ff = idf.reading("no_feedforward")
    a, b = table_fn(theta_default, no_ff), table_fn(jnp.asarray(idf.to_theta(q)), no_ff)
    assert np.nanmax(np.abs(np.asarray(a.rise_ms) / np.asarray(b.rise_ms) - 1)) > 1e-2
    z = np.asarray(idf.local_coordinates(jnp.asarray(p))) + 0.7 * idf.invariant_direction()
    scaled = table_fn(idf.to_theta_jnp(jnp.asarray(z)), DESIGN)
    np.testing.assert_allclose(scaled.rise_ms, base.rise_ms, rtol=1e-7)
    np.testing.assert_allclose(scaled.overshoot_pct, base.overshoot_pct, rtol=1e-7)
    # ... and a real change does move it (the test above could fail)
    z[idf.PARAM_NAMES.index("tau_x")] += 0.2
    changed = table_fn(idf.to_theta_jnp(jnp.asarray(z)), DESIGN)
    assert np.max(np.abs(np.asarray(changed.rise_ms) / np.asarray(base.rise_ms) - 1)) > 1e-2

    ident = idf.identifiability(theta_default, DESIGN, idf.paper_table(), segments=GRID)
    J = ident.jacobian
    assert np.linalg.norm(J @ idf.invariant_direction()) < 1e-6 * np.linalg.norm(J)
    for name in ("b_x", "b_y", "m", "I_w", "omega"):
        assert math.isinf(ident.free[idf.PARAM_NAMES.index(name)]), name
    for name in ("tau_x", "tau_y", "r"):  # seen by the table (r = (r/(I_w omega))(I_w omega))
        assert math.isfinite(ident.free[idf.PARAM_NAMES.index(name)]), name
    assert np.sum(ident.eigenvalues < 1e-10 * ident.eigenvalues.max()) == 3


def test_every_reading_changes_the_table(theta_default, table_fn):
    """Each alternative switches one decision of docs/design.md and moves the 16 numbers."""
    base = table_fn(theta_default, DESIGN)
    for name in idf.READINGS:
        if name == "design":
            continue
        T = table_fn(theta_default, idf.reading(name))
        change = max(np.max(np.abs(np.asarray(T.rise_ms) / np.asarray(base.rise_ms) - 1)),
                     np.max(np.abs(np.asarray(T.overshoot_pct) - np.asarray(base.overshoot_pct))
                            / 100))
        assert change > 1e-3, name
    T = table_fn(theta_default, idf.reading("rise_0_100"))  # a metric reading: rise times only
    np.testing.assert_allclose(T.overshoot_pct, base.overshoot_pct, rtol=1e-12)
    assert np.all(np.asarray(T.rise_ms) > np.asarray(base.rise_ms))


def test_loss_gradient_matches_central_differences(theta_default):
    """The loss's gradient through design, rollout and surrogates, at one point."""
    target = idf.paper_table()
    f = jax.jit(lambda th: idf.loss(th, DESIGN, target, 0.02, GRID))
    g = np.asarray(jax.jit(jax.grad(lambda th: idf.loss(th, DESIGN, target, 0.02, GRID)))(
        theta_default))
    h = 1e-5
    fd = np.array([(float(f(theta_default.at[k].add(h))) - float(f(theta_default.at[k].add(-h))))
                   / (2 * h) for k in range(len(idf.PARAMS))])
    assert np.all(g[[idf.PARAM_NAMES.index("b_x"), idf.PARAM_NAMES.index("b_y")]] == 0)
    # (central differences carry the solvers' rounding, ~1e-7 of the largest entry here)
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6 * np.max(np.abs(fd)))


#: A plant away from the default (and inside every range) whose table the fit must recover.
TRUE_PLANT = {"m": 20.0, "r": 0.04, "I_w": 0.002, "omega": 25.0, "tau_x": 0.008, "tau_y": 0.03,
              "S_tx": 800.0, "S_ty": 1500.0, "b_x": 0.0, "b_y": 0.0, "omega_dot": 0.0,
              "phi_dot": 0.0}


def _groups(p: dict) -> np.ndarray:
    """The combinations eq. (4) and the gains depend on (D17)."""
    return np.array([p["tau_x"], p["tau_y"], p["S_tx"], p["S_ty"],
                     p["r"] / (p["I_w"] * p["omega"]), 1 / (p["I_w"] * p["omega"]),
                     1 / (p["m"] * p["r"] * p["omega"])])


def test_inverse_problem_recovers_a_known_plant():
    """Generate the table of a known plant, start elsewhere, recover its responses and the
    combinations of parameters the responses determine."""
    true = np.array([TRUE_PLANT[n] for n in idf.PARAM_NAMES])
    theta_true = jnp.asarray(idf.to_theta(true))
    target = idf.table(theta_true, DESIGN, GRID)
    # 8 starts, each fitted parameter 20-50 % off (signs seeded); the offsets and rates, which
    # the true plant has at 0, are held there (D17: the offsets do not enter)
    rng = np.random.default_rng(7)
    free = np.array([p.name not in ("b_x", "b_y") + idf.RATES for p in idf.PARAMS])
    factors = np.where(free, np.exp(rng.choice([-1, 1], (BATCH, 12))
                                    * rng.uniform(np.log(1.2), np.log(1.5), (BATCH, 12))), 1.0)
    theta0 = jnp.asarray(idf.to_theta(true * factors))
    rd = idf.stack_readings(["design"] * BATCH)
    start_loss = idf.exact_losses(theta0, rd, target, GRID)
    fit = idf.fit_gradient(theta0, rd, target, steps=100, temperature=(0.02, 0.002),
                           segments=GRID, free=free)
    assert np.all(fit.loss < 0.1 * start_loss)  # Adam finds the basin ...
    pol = idf.polish(fit.theta, rd, target, iterations=12, segments=GRID, free=free)
    assert np.all(np.diff(pol.history, axis=0) <= 0)
    best = int(np.argmin(pol.loss))
    assert np.sum(pol.loss < 1e-12) >= BATCH // 2  # ... and Gauss-Newton steps land
    recovered = idf.table(jnp.asarray(pol.theta[best]), DESIGN, GRID)
    np.testing.assert_allclose(recovered.rise_ms, target.rise_ms, rtol=1e-6)
    np.testing.assert_allclose(recovered.overshoot_pct, target.overshoot_pct, rtol=1e-6)
    found = dict(zip(idf.PARAM_NAMES, np.asarray(idf.to_physical(jnp.asarray(pol.theta[best]))),
                     strict=True))
    # the table determines the combinations, not m, I_w and omega one by one (D17)
    np.testing.assert_allclose(_groups(found), _groups(TRUE_PLANT), rtol=1e-4)



#: A point the least-squares polish once walked into: stable local loops, an unstable network
#: (+160 /s), and finite metrics on its diverging record (reading no_self_coupling).
UNSTABLE_PLANT = {"m": 9.42, "r": 0.0309, "I_w": 0.00848, "omega": 12.04, "tau_x": 0.00611,
                  "tau_y": 0.00347, "S_tx": 821.4, "S_ty": 641.6, "b_x": 52.6, "b_y": 52.6,
                  "omega_dot": 99.9, "phi_dot": -1.999}


def test_a_failed_closed_loop_has_no_residuals_to_improve():
    rd = idf.reading("no_self_coupling")
    theta = jnp.asarray(idf.to_theta([UNSTABLE_PLANT[n] for n in idf.PARAM_NAMES]))
    T = idf.table(theta, rd, GRID)
    assert not bool(jnp.any(T.ok))
    assert np.all(np.isfinite(np.asarray(T.rise_ms)))  # the record alone would look fine
    assert np.all(np.isnan(np.asarray(idf.exact_residuals(theta, rd, idf.paper_table(), GRID))))
    assert math.isinf(float(idf.exact_loss(theta, rd, idf.paper_table(), GRID)))


def test_polish_in_chunks_equals_polish_of_the_parts():
    """11 starts run as a full chunk of 8 and a padded one of 3: the same as running 8 and 3."""
    target = idf.paper_table()
    theta0 = idf.sample_starts(jax.random.PRNGKey(5), 11)
    rd = idf.stack_readings(["design"] * 11)
    part = jax.tree_util.tree_map(lambda x: x[8:], rd)
    whole = idf.polish(theta0, rd, target, iterations=2, segments=GRID)
    tail = idf.polish(theta0[8:], part, target, iterations=2, segments=GRID)
    np.testing.assert_array_equal(whole.theta[8:], tail.theta)
    np.testing.assert_array_equal(whole.loss[8:], tail.loss)
    assert np.any(whole.theta[:8] != theta0[:8])  # the first chunk moved too


def test_evolution_never_gets_worse_and_holds_fixed_parameters():
    target = idf.paper_table()
    theta0 = jnp.asarray(idf.sample_starts(jax.random.PRNGKey(2), BATCH))
    rd = idf.stack_readings(["design"] * BATCH)
    free = np.array([p.name not in idf.RATES for p in idf.PARAMS])
    start = idf.exact_losses(theta0, rd, target, GRID)
    es = idf.fit_evolution(jax.random.PRNGKey(3), theta0, rd, target, generations=6,
                           segments=GRID, free=free)
    h = np.vstack([np.where(np.isfinite(start), start, np.inf), es.history])
    assert np.all(h[1:] <= h[:-1])  # (an infeasible start stays at inf until a child is found)
    assert es.loss[0] < start[0]  # from the default plant, six generations find better
    np.testing.assert_array_equal(es.theta[:, ~free], np.asarray(theta0)[:, ~free])


def test_identify_plant_quick(tmp_path, monkeypatch):
    """The experiment (in-process: it shares this module's compiled fits) writes every case,
    every start with both methods, and the figures."""
    import sys

    from test_experiments import ROOT

    monkeypatch.syspath_prepend(str(ROOT / "experiments"))
    sys.modules.pop("identify_plant", None)
    import identify_plant

    assert identify_plant.main(["--out", str(tmp_path), "--quick"]) == 0
    result = json.loads((tmp_path / "identify_plant.json").read_text())
    assert set(result["cases"]) == set(idf.READINGS) | {"design_rates_fixed"}
    assert len(result["cases"]) == BATCH  # the shapes this module's other fits share
    for label, case in result["cases"].items():
        assert len(case["starts"]) == 1, label
        for s in case["starts"]:
            assert {"start", "gradient", "evolution"} <= set(s)
        best = case["best"]
        assert best["loss"] == min(min(s["gradient"]["loss"], s["evolution"]["polished_loss"])
                                   for s in case["starts"])
        # the reported table is the reported fit's (not another start's or method's)
        res = [r["residual_rise"] ** 2 + r["residual_overshoot"] ** 2 for r in best["rows"]]
        assert np.sum(res) / 16 == pytest.approx(best["loss"], rel=1e-9)
        assert best["evolution_best_loss"] == min(s["evolution"]["loss"] for s in case["starts"])
        assert {(r["figure"], r["wheel"], r["signal"]) for r in best["rows"]} == set(
            reg.PAPER_METRICS)
        for r in best["rows"]:
            paper = reg.PAPER_METRICS[(r["figure"], r["wheel"], r["signal"])]
            assert (r["paper_rise_ms"], r["paper_overshoot_pct"]) == paper
        assert set(best["identifiability"]["params"]) == set(idf.PARAM_NAMES)
    fixed = result["cases"]["design_rates_fixed"]
    for s in fixed["starts"]:
        for method, key in (("gradient", "params"), ("gradient", "adam_params"),
                            ("evolution", "params"), ("evolution", "polished_params")):
            for rate in idf.RATES:
                assert s[method][key][rate] == pytest.approx(0.0, abs=1e-9), (method, key)
    for rate in idf.RATES:
        assert fixed["best"]["identifiability"]["params"][rate]["held"]
    for name in ("identify_plant_responses.png", "identify_plant_identifiability.png",
                 "identify_plant_convergence.png", "identify_plant.md"):
        assert (tmp_path / name).stat().st_size > 500, name

    with pytest.raises(SystemExit) as err:
        identify_plant.main(["--out", str(tmp_path), "--starts", "0"])
    assert err.value.code == 2
