"""Every experiment script runs headless in quick mode and writes what it promises."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def run_script(name: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, str(ROOT / "experiments" / name), *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT, check=False,
    )


def test_section5_quick(tmp_path):
    proc = run_script("section5.py", "--out", str(tmp_path), "--quick")
    assert proc.returncode == 0, proc.stderr[-2000:]
    records = json.loads((tmp_path / "section5_metrics.json").read_text())
    assert len(records) == 8
    keys = {"figure", "wheel", "signal", "rise_time_ms", "overshoot_pct",
            "paper_rise_time_ms", "paper_overshoot_pct"}
    assert all(keys <= set(r) for r in records)
    assert {(r["figure"], r["wheel"], r["signal"]) for r in records} == {
        (f, w, s) for f in ("fig4", "fig5") for w in ("odd", "even") for s in ("Fx", "Fy")
    }
    for r in records:
        assert r["rise_time_ms"] > 0 and r["overshoot_pct"] >= 0
    fig4_odd_fx = next(r for r in records if (r["figure"], r["wheel"], r["signal"])
                       == ("fig4", "odd", "Fx"))
    assert fig4_odd_fx["paper_rise_time_ms"] == pytest.approx(2.2108)
    for name in ("section5_fig4.png", "section5_fig5.png", "section5_metrics.csv"):
        assert (tmp_path / name).stat().st_size > 500
    diag = json.loads((tmp_path / "section5_diagnostics.json").read_text())
    assert diag["fig4"]["global_residual"] < 1e-10 and diag["fig4"]["status"] == "OK"
    assert "rise" in proc.stdout and "paper" in proc.stdout
