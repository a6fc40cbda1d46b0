"""The core and tuning benchmarks run headless in quick mode and report what they promise
(their correctness fields; tests never assert times: those are for the scripts to print)."""

import json

from test_experiments import run_script


def test_bench_core_quick(tmp_path):
    proc = run_script("bench_core.py", "--quick", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads((tmp_path / "bench_core.json").read_text())
    rows = result["care"]["jglocal"]
    assert [r["batch"] for r in rows] == [1, 64, 256]
    for r in rows:  # every benchmarked solve succeeded, at rounding level
        assert r["fraction_ok"] == 1.0 and r["max_rel_residual"] < 1e-8, r
        assert r["solves_per_s"] > 0 and r["ratio_vs_scipy"] > 0
    grad = result["gradient"]
    assert grad["finite_difference_ratio"] == 28 and grad["time_steps"] == 860
    assert grad["value_and_grad_ms"] > 0 and grad["ratio"] > 0
    assert "x scipy" in proc.stdout and "value-and-grad" in proc.stdout


def test_bench_tuning_quick(tmp_path):
    """One batch size and a two-scenario baseline: the script's whole path, smallest sizes."""
    proc = run_script("bench_tuning.py", "--quick", "--sizes", "16", "--baseline-scenarios", "2",
                      "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads((tmp_path / "bench_tuning.json").read_text())
    base = result["baseline"]
    # the scipy + python-control baseline designs the same gains as jglocal
    assert base["gain_relative_difference_vs_jglocal"] < 1e-9
    assert base["evaluations_per_gradient"] == 29 and base["scenarios_timed"] == 2
    (row,) = result["jglocal"]
    assert row["scenarios"] == 16 and row["finite"] and row["failed_designs"] == 0
    assert row["scenario_gradients_per_s"] > 0 and "x baseline" in proc.stdout
