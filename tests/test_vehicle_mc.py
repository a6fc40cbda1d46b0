"""The vehicle Monte Carlo (experiments/monte_carlo.py) and the vehicle benchmark
(experiments/bench_vehicle.py) run headless in quick mode and write what they promise."""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from test_benchmarks import assert_distance_to_peak

from jglocal import params
from jglocal.closed_loop import RunMetrics
from jglocal.params import GRAVITY
from tuning.config import ScenarioConfig
from tuning.scenarios import sample_scenarios

#: end-to-end runs of minutes: CI runs them after the default run (D21)
pytestmark = pytest.mark.heavy

ROOT = Path(__file__).resolve().parents[1]
COUNT = 16  # Monte Carlo scenarios in the quick run (the named ones run alongside)
SEED = 3
#: The stated margin (docs/design.md#D20): the estimated belief's fractions within tolerance
#: (position, and position with heading) are at most this far below the nominal belief's.
MARGIN = 0.02


def run_script(name: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, str(ROOT / "experiments" / name), *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT, check=False,
    )


@pytest.fixture(scope="module")
def mc(tmp_path_factory):
    out = tmp_path_factory.mktemp("monte_carlo")
    proc = run_script("monte_carlo.py", "--out", str(out), "--quick", "--count", str(COUNT),
                      "--seed", str(SEED), "--belief", "all", "--patch-fraction", "0.5")
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((out / "mc_summary.json").read_text())
    return out, proc, summary


def test_monte_carlo_writes_files(mc):
    out, proc, _ = mc
    for name in ("mc_distributions.png", "mc_friction.png", "mc_summary.csv", "mc_metrics.npz"):
        assert (out / name).stat().st_size > 500, name
    assert "max_path_error" in proc.stdout and "within" in proc.stdout


def test_monte_carlo_summary_is_ordered_and_counted(mc):
    _, _, summary = mc
    cfg = summary["config"]
    assert cfg["count"] == COUNT and cfg["seed"] == SEED and cfg["dt"] == 2e-3
    assert cfg["num_steps"] == math.ceil(cfg["duration_s"] / cfg["dt"] - 1e-9)
    assert [(r["controller"], r["belief"]) for r in summary["runs"]] == [
        ("vehicle_weights", "true"), ("vehicle_weights", "nominal"),
        ("vehicle_weights", "estimated")]
    assert cfg["patch_fraction"] == 0.5
    for run in summary["runs"]:
        assert run["count"] == COUNT
        assert 0.0 <= run["fraction_within_pose_tol"] <= run["fraction_within_tol"] <= 1.0
        assert 0.0 <= run["fraction_status_nonzero"] <= 1.0
        assert sum(row["count"] for row in run["by_friction"]) == COUNT
        assert set(run["metrics"]) == set(RunMetrics._fields)
        for name, q in run["metrics"].items():
            values = [q["median"], q["p90"], q["p99"], q["max"], q["mean"]]
            assert all(math.isfinite(v) and v >= 0 for v in values), name
            # percentiles are monotone; the 1e-15 absorbs interpolation rounding
            assert q["median"] <= q["p90"] + 1e-15 <= q["p99"] + 2e-15 <= q["max"] + 3e-15, name
            assert q["mean"] <= q["max"] + 1e-15, name
        assert run["metrics"]["rms_path_error"]["max"] <= run["metrics"]["max_path_error"]["max"]
        assert run["wall_s"] > 0
    assert summary["compile_s"] > 0


def test_monte_carlo_dry_beats_ice(mc):
    """Dry concrete on every wheel tracks far better than ice on every wheel (the quick
    maneuver asks for ~0.1 g, more than ice's 0.05 friction coefficient can give)."""
    _, _, summary = mc
    for run in summary["runs"]:
        dry, ice = run["named"]["uniform_dry_concrete"], run["named"]["uniform_ice"]
        assert dry["status"] == 0 and ice["status"] == 0
        assert 10 * dry["max_path_error"] < ice["max_path_error"]
        assert dry["peak_slip"] < ice["peak_slip"]


def test_monte_carlo_belief_plumbing(mc):
    """On uniform dry concrete with static loads the true road *is* the nominal belief, so
    both controllers run the same closed loop: the metrics agree to rounding (vmapped versus
    broadcast belief, 1e-9 relative)."""
    _, _, summary = mc
    true_run, nominal_run, _ = summary["runs"]
    a, b = true_run["named"]["uniform_dry_concrete"], nominal_run["named"]["uniform_dry_concrete"]
    for name in RunMetrics._fields:
        assert a[name] == pytest.approx(b[name], rel=1e-9, abs=1e-15), name
    # ... and on ice they differ: the nominal controller's allocation believes in dry concrete
    assert true_run["named"]["uniform_ice"]["peak_slip"] != pytest.approx(
        nominal_run["named"]["uniform_ice"]["peak_slip"], rel=1e-6)


def test_monte_carlo_surface_changes_and_belief_comparison(mc):
    """A seeded half of the scenarios cross an ice patch; every run's breakdown counts them;
    the estimated belief's comparison rows are the differences of the runs' own numbers."""
    out, proc, summary = mc
    patched = np.load(out / "mc_metrics.npz")["patched"]
    assert patched.shape == (COUNT,) and 0 < patched.sum() < COUNT
    for run in summary["runs"]:
        rows = {r["what"]: r for r in run["by_surface_change"]}
        assert rows["an ice patch mid-run"]["count"] == int(patched.sum())
        assert rows["no surface change"]["count"] == COUNT - int(patched.sum())
    runs = {r["belief"]: r for r in summary["runs"]}
    rows = {r["estimated_vs"]: r for r in summary["belief_comparison"]}
    assert set(rows) == {"nominal", "true"}
    for other, row in rows.items():
        assert row["within_tol_pp"] == pytest.approx(
            100 * (runs["estimated"]["fraction_within_tol"] - runs[other]["fraction_within_tol"]))
        assert row["median_max_path_error_ratio"] == pytest.approx(
            runs["estimated"]["metrics"]["max_path_error"]["median"]
            / runs[other]["metrics"]["max_path_error"]["median"])
    assert "estimated against nominal belief" in proc.stdout
    # the patch changes what the knowing controller does (it is told about the ice)
    data = np.load(out / "mc_metrics.npz")
    slip_true = data["vehicle_weights__true__peak_slip"]
    assert np.median(slip_true[patched]) > np.median(slip_true[~patched])


def assert_within_margin(summary) -> None:
    runs = {r["belief"]: r for r in summary["runs"]}
    est, nominal = runs["estimated"], runs["nominal"]
    for key in ("fraction_within_tol", "fraction_within_pose_tol"):
        assert est[key] >= nominal[key] - MARGIN, (key, est[key], nominal[key])


def test_monte_carlo_estimated_belief_within_the_margin_of_the_nominal(mc):
    assert_within_margin(mc[2])


@pytest.mark.slow
def test_monte_carlo_estimated_belief_margin_at_full_scale(tmp_path):
    """The margin on 256 full-scale scenarios (the diagonal maneuver at time scale 1, a quarter
    with an ice patch): the quick run's compressed maneuver is too gentle to separate the
    beliefs. About 60 s."""
    proc = run_script("monte_carlo.py", "--out", str(tmp_path), "--count", "256", "--seed", "11",
                      "--belief", "all", "--patch-fraction", "0.25", "--time-scale", "1")
    assert proc.returncode == 0, proc.stderr[-3000:]
    summary = json.loads((tmp_path / "mc_summary.json").read_text())
    assert_within_margin(summary)
    runs = {r["belief"]: r for r in summary["runs"]}
    # and the run is one where the beliefs differ: the nominal loses the heading somewhere
    assert runs["nominal"]["fraction_within_pose_tol"] < runs["true"]["fraction_within_pose_tol"]


def test_monte_carlo_npz_matches_summary_and_seed(mc):
    out, _, summary = mc
    data = np.load(out / "mc_metrics.npz")
    named = list(data["named_scenarios"])
    assert "uniform_ice" in named and "split_left_ice" in named
    for run in summary["runs"]:
        key = f"{run['controller']}__{run['belief']}"
        for name in (*RunMetrics._fields, "status"):
            assert data[f"{key}__{name}"].shape == (COUNT,), name
            assert data[f"{key}__named__{name}"].shape == (len(named),), name
        err = data[f"{key}__max_path_error"]
        assert np.median(err) == pytest.approx(run["metrics"]["max_path_error"]["median"],
                                               rel=1e-12)
        tol = summary["config"]["tol_max_path_error_m"]
        assert np.mean(err <= tol) == pytest.approx(run["fraction_within_tol"])
        heading_ok = data[f"{key}__max_heading_error"] <= summary["config"][
            "tol_max_heading_error_rad"]
        assert np.mean((err <= tol) & heading_ok) == pytest.approx(
            run["fraction_within_pose_tol"])
        assert np.all(data[f"{key}__peak_torque"] <= 6.0 + 1e-9)  # the torque limit
    # The scenarios are the seeded draws of tuning.scenarios.sample_scenarios.
    F_N = float(params.default_vehicle().m) * GRAVITY / 4.0
    expect = jax.jit(sample_scenarios, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(SEED), COUNT, ScenarioConfig(), F_N)
    assert data["c1"].shape == (COUNT, 4)
    np.testing.assert_allclose(data["c1"], np.asarray(expect.coeffs.c1), rtol=1e-12)
    np.testing.assert_allclose(data["F_N"], np.asarray(expect.F_N), rtol=1e-12)
    assert np.all(data["mu_peak"] > 0) and np.all(data["mu_peak"] < 1.4)


def test_monte_carlo_csv_matches_json(mc):
    out, _, summary = mc
    with open(out / "mc_summary.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(summary["runs"]) * len(RunMetrics._fields)
    by_key = {(r["controller"], r["belief"], r["metric"]): r for r in rows}
    for run in summary["runs"]:
        for name, q in run["metrics"].items():
            row = by_key[(run["controller"], run["belief"], name)]
            assert float(row["p90"]) == pytest.approx(q["p90"], rel=1e-12)
            assert int(row["count"]) == COUNT


def test_monte_carlo_scheduled_lower_layer(mc, tmp_path):
    """``--lower-layer scheduled`` runs the same scenarios with the scheduled lower layer, over
    whole blocks of redesigns (the quick maneuver's 750 steps become 760), and says so."""
    proc = run_script("monte_carlo.py", "--out", str(tmp_path), "--quick", "--count",
                      str(COUNT), "--seed", str(SEED), "--belief", "true", "--patch-fraction",
                      "0.5", "--lower-layer", "scheduled")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "scheduled lower layer" in proc.stdout
    summary = json.loads((tmp_path / "mc_summary.json").read_text())
    fixed = mc[2]
    assert summary["config"]["lower_layer"] == "scheduled"
    assert summary["config"]["schedule_every"] == 20
    assert fixed["config"]["lower_layer"] == "fixed" and fixed["config"]["schedule_every"] is None
    assert summary["config"]["num_steps"] == 20 * -(-fixed["config"]["num_steps"] // 20)
    (run,) = summary["runs"]
    assert run["belief"] == "true" and run["fraction_status_nonzero"] == 0.0
    fixed_true = fixed["runs"][0]
    assert fixed_true["belief"] == "true"
    # a different controller on the same roads: the peak torques differ (the extra 10 steps of
    # hold at the end do not reach them), the tracking stays close
    a = run["named"]["uniform_dry_concrete"]
    b = fixed_true["named"]["uniform_dry_concrete"]
    assert a["peak_torque"] != pytest.approx(b["peak_torque"], rel=1e-6)
    assert a["max_path_error"] < 2 * b["max_path_error"] + 1e-3
    assert summary["config"]["schedule_limits"]["estimated"]["omega_min"] == 20.0


def test_monte_carlo_runs_the_estimated_belief_scheduled_at_its_own_floor(monkeypatch):
    """``estimated_batch`` (what ``--belief estimated`` runs) passes the schedule through and
    leaves the speed floor to the estimated loop's default, ``ESTIMATED_LIMITS``."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import monte_carlo

    from jglocal import estimated_loop

    seen = {}

    def fake(*args, **kwargs):
        seen.update(kwargs)
        return "metrics", "status"

    monkeypatch.setattr(estimated_loop, "estimated_metrics", fake)
    out = monte_carlo.estimated_batch("x0", "traj", "chassis", "keys", "roads", "ctrl",
                                      beliefs=None, dt=0.002, num_steps=760, chunk_size=8,
                                      scheduled=True, schedule_every=20)
    assert out == ("metrics", "status")
    assert seen["scheduled"] is True and seen["schedule_every"] == 20
    assert "limits" not in seen and seen["mesh"] is None and seen["num_steps"] == 760


def test_monte_carlo_rejects_bad_count(tmp_path):
    proc = run_script("monte_carlo.py", "--out", str(tmp_path), "--quick", "--count", "0",
                      timeout=120)
    assert proc.returncode != 0 and "--count" in proc.stderr


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = run_script("bench_vehicle.py", "--quick", "--out", str(out), "--gradient", "2")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads((out / "bench_vehicle.json").read_text()), proc


def test_bench_vehicle_gradient_rules_agree_and_the_hand_written_one_keeps_less(bench):
    """``--gradient``: the hand-written reverse rule of the Rosenbrock step and JAX's autodiff of
    it give the same gradient of the vehicle objective, and the hand-written one needs less
    of XLA's temporary memory (a compiled figure, not a timing)."""
    result, proc = bench
    g = result["gradient"]
    assert g["scenarios"] == 2 and g["num_steps"] == result["num_steps"]
    assert g["max_relative_gradient_difference"] < 1e-9
    assert g["hand_written"]["temp_GiB"] < g["autodiff"]["temp_GiB"] / 2
    assert g["speedup"] == pytest.approx(g["autodiff"]["seconds"] / g["hand_written"]["seconds"])
    assert g["forward"]["temp_GiB"] < g["hand_written"]["temp_GiB"]  # no tape to keep
    assert "hand-written rule:" in proc.stdout


def test_bench_vehicle_reports_throughputs(bench):
    result, proc = bench
    assert result["dt_s"] == 2e-3
    assert result["num_steps"] == math.ceil(result["duration_s"] / result["dt_s"] - 1e-9)
    assert result["num_steps"] >= 100
    base = result["baseline"]
    assert base["vehicle_seconds_per_s"] > 0 and base["scenarios_timed"] >= 1
    assert base["intervals_per_scenario"] == result["num_steps"]
    # solve_ivp takes at least one step and one RHS call per interval
    assert base["mean_internal_steps_per_scenario"] >= result["num_steps"]
    assert base["mean_nfev_per_scenario"] >= result["num_steps"]
    rows = result["jglocal"]
    assert [r["batch"] for r in rows] == [1, 16]
    for r in rows:
        assert r["vehicle_seconds_per_s"] > 0 and r["seconds"] > 0 and r["compile_s"] >= 0
        assert r["ratio_vs_baseline"] == pytest.approx(
            r["vehicle_seconds_per_s"] / base["vehicle_seconds_per_s"], rel=1e-9)
        assert r["vehicle_seconds_per_s"] == pytest.approx(
            r["batch"] * result["duration_s"] / r["seconds"], rel=1e-9)
        assert r["total_steps"] == r["batch"] * result["num_steps"]
        assert r["finite_metrics"] and r["fraction_status_ok"] == 1.0
        assert_distance_to_peak(r, result["matmul_peak"])
        # item 5, on by default: the frozen Jacobian timed beside the default, its metrics
        # moved by well under the agreement tolerance, its ratios consistent
        f = r["frozen"]
        assert f["jacobian_every"] == 10 and f["fraction_status_ok"] == 1.0
        assert f["speedup_vs_exact"] == pytest.approx(
            f["exact_seconds_interleaved"] / f["seconds"], rel=1e-9)
        assert f["ratio_vs_baseline"] == pytest.approx(
            f["vehicle_seconds_per_s"] / base["vehicle_seconds_per_s"], rel=1e-9)
        assert 0 < f["max_change_max_path_error_m"] < 1e-3
        assert 0 <= f["max_change_final_error_m"] < 1e-3
    assert "x baseline" in proc.stdout and "dt = 2 ms" in proc.stdout
    assert "jacobian_every = 10 (opt-in)" in proc.stdout
    assert "matmul peak" in proc.stdout and "GFLOP/s" in proc.stdout


def test_bench_vehicle_baseline_agrees_with_jax(bench):
    """Two independent integrators (adaptive Radau per ZOH interval, fixed-step Rosenbrock) of the
    same closed loop land within the benchmark's stated tolerance (at most 1 mm)."""
    result, _ = bench
    agree = result["agreement"]
    assert 0 < agree["tol_m"] <= 1e-3
    assert agree["ok"] is True
    for key in ("max_final_position_diff_m", "max_abs_diff_max_path_error_m",
                "max_abs_diff_final_error_m"):
        assert 0.0 <= agree[key] <= agree["tol_m"], key


@pytest.mark.parametrize("value, ok", [("10", True), ("0", False), ("-2", False)])
def test_monte_carlo_takes_a_positive_jacobian_every(value, ok, tmp_path, capsys):
    """``--jacobian-every K`` reaches the run's config (the opt-in frozen Jacobian, D14);
    zero or negative is a usage error that names the flag."""
    sys.path.insert(0, str(ROOT / "experiments"))
    import monte_carlo

    argv = ["--out", str(tmp_path), "--quick", "--jacobian-every", value]
    if ok:
        assert monte_carlo.parse_args(argv).jacobian_every == int(value)
        return
    with pytest.raises(SystemExit) as exc:
        monte_carlo.parse_args(argv)
    assert exc.value.code == 2 and "--jacobian-every must be positive" in capsys.readouterr().err
