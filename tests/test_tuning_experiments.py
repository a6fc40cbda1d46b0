"""The tuning experiment scripts run headless in quick mode and write what they promise."""

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

#: end-to-end runs of minutes: CI runs them after the default run (D21)
pytestmark = pytest.mark.heavy

ROOT = Path(__file__).resolve().parents[1]
WEIGHT_SETS = ("fig4", "fig5", "tuned")
WHEELS = ("odd", "even")
SIGNALS = ("Fx", "Fy")
METRICS = ("rise_time_ms", "overshoot_pct", "settling_time_ms")


def run_script(name: str, out: Path, *args: str, timeout: int = 300):
    env = dict(os.environ, MPLBACKEND="Agg")
    proc = subprocess.run(
        [sys.executable, str(ROOT / "experiments" / name), "--out", str(out), "--quick", *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def assert_png(path: Path) -> None:
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", path
    assert path.stat().st_size > 5000, path


def test_tune_paper_quick(tmp_path):
    proc = run_script("tune_paper.py", tmp_path, "--quiet")
    rows = json.loads((tmp_path / "tune_paper_table.json").read_text())
    keys = {(r["weights"], r["wheel"], r["signal"], r["metric"]) for r in rows}
    assert keys == {(n, w, s, m) for n in WEIGHT_SETS for w in WHEELS for s in SIGNALS
                    for m in METRICS} | {(n, "all", "-", "peak_torque_Nm") for n in WEIGHT_SETS}
    assert len(rows) == 3 * (2 * 2 * 3 + 1)
    for r in rows:
        assert math.isfinite(r["median"]) and r["median"] >= 0, r
        assert r["worst"] >= r["median"], r
        assert r["scenarios"] + r["failed_designs"] == 32
    with open(tmp_path / "tune_paper_table.csv") as fh:
        assert len(list(csv.DictReader(fh))) == len(rows)

    md = (tmp_path / "tune_paper_table.md").read_text()
    table = [line for line in md.splitlines() if line.startswith("| ")]
    assert len(table) == 1 + 12  # header + wheel x signal x metric
    assert all(f"{n} median" in table[0] and f"{n} worst" in table[0] for n in WEIGHT_SETS)
    assert "D8" in md

    verdict = json.loads((tmp_path / "tune_paper_verdict.json").read_text())
    assert verdict["heldout_seed"] != verdict["training_seed"]
    v = verdict["tuned_vs_fig4"]
    assert v["comparisons"] == len(v["rows"]) == 12
    for r in v["rows"]:  # computed from the numbers it reports, not asserted
        assert r["beats_on_median"] == (r["tuned_median"] < r["fig4_median"])
        assert r["beats_on_worst"] == (r["tuned_worst"] < r["fig4_worst"])
    assert v["median_wins"] == sum(r["beats_on_median"] for r in v["rows"])

    run = json.loads((tmp_path / "tune_paper_run.json").read_text())
    assert run["training"]["tuned"]["steps_done"] >= 1
    assert set(run["nominal_metrics"]) == set(WEIGHT_SETS)
    assert all(set(run["nominal_metrics"][n]) == {"odd_Fx", "odd_Fy", "even_Fx", "even_Fy",
                                                  "peak_torque_Nm"} for n in WEIGHT_SETS)
    assert run["nominal_designs"]["fig4"]["diagnostics"]["status"] == "OK"  # in words
    assert "D8" in run["plant"]
    for name in ("tune_paper_heldout.png", "tune_paper_responses.png", "tune_paper_loss.png"):
        assert_png(tmp_path / name)
    assert "verdict tuned vs fig4" in proc.stdout and "median" in proc.stdout


def test_sensitivity_quick(tmp_path):
    proc = run_script("sensitivity.py", tmp_path)
    data = json.loads((tmp_path / "sensitivity.json").read_text())
    assert len(data["rows"]) == 12 and len(data["columns"]) == 14
    assert data["columns"][0] == "log Q_odd[0]" and data["columns"][-1] == "log r_pg2"
    assert "D8" in data["plant"]
    for name in ("fig4", "fig5"):
        fig = data["figures"][name]
        S = np.asarray(fig["matrix"], dtype=float)
        J = np.asarray(fig["jacobian"], dtype=float)
        values = np.asarray(fig["surrogate_values"], dtype=float)
        assert S.shape == J.shape == (12, 14)
        assert np.all(np.isfinite(S)) and np.abs(S).max() > 0
        np.testing.assert_allclose(S * values[:, None], J, rtol=1e-12, atol=1e-300)
        chk = fig["fd_check"]  # one column of jacrev against 5-point finite differences
        assert chk["passed"] and chk["max_abs_error"] < 1e-4
        assert data["columns"][chk["column"]] == chk["weight"]
        np.testing.assert_allclose(chk["jacrev"], S[:, chk["column"]], rtol=1e-12)
        np.testing.assert_allclose(chk["finite_difference"], S[:, chk["column"]], rtol=0,
                                   atol=1e-4)
        assert len(fig["top3"]) == 12 and all(len(t) == 3 for t in fig["top3"].values())
        assert_png(tmp_path / f"sensitivity_{name}.png")
    assert "top 3" in proc.stdout and "FD check" in proc.stdout


def test_tuner_baselines_quick(tmp_path):
    proc = run_script("tuner_baselines.py", tmp_path, "--budget-s", "2")
    data = json.loads((tmp_path / "tuner_baselines.json").read_text())
    assert set(data["curves"]) == {"adam", "random_search", "fd_descent"}
    for name, c in data["curves"].items():
        best = np.asarray(c["best_loss"], dtype=float)
        assert len(best) >= 2, name  # the start plus at least one iteration
        assert np.all(np.isfinite(best)), name
        assert np.all(np.diff(best) <= 0), name  # best-so-far never increases
        assert np.all(np.diff(c["rollouts"]) > 0) and np.all(np.diff(c["wall_s"]) >= 0)
        assert best[0] == data["initial_loss"]
        assert c["wall_s"][-1] < data["budget_s"] + 30  # stopped near the budget
    per_step = np.diff(data["curves"]["fd_descent"]["rollouts"])
    assert np.all(per_step == (2 * 14 + 1) * data["scenarios"])
    assert np.all(np.diff(data["curves"]["adam"]["rollouts"]) == data["scenarios"])
    assert data["cost"]["grad_over_forward"] > 0
    assert_png(tmp_path / "tuner_baselines.png")
    assert "best loss" in proc.stdout


def test_pareto_quick(tmp_path):
    """Two balances, the default balance and the paper's weights, all measured on held-out
    scenarios; the figure is written."""
    run_script("pareto.py", tmp_path)
    data = json.loads((tmp_path / "pareto.json").read_text())
    assert (data["x"], data["y"]) == ("rise_time_ms", "overshoot_pct")
    labels = [p["label"] for p in data["points"]]
    assert labels == ["w = 0.25", "w = 0.75", "default tuned", "paper fig4", "paper fig5"]
    for p in data["points"]:
        assert math.isfinite(p["rise_time_ms"]) and p["rise_time_ms"] > 0, p
        assert math.isfinite(p["overshoot_pct"]) and p["overshoot_pct"] >= 0, p
    assert_png(tmp_path / "pareto.png")
