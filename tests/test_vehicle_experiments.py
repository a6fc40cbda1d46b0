"""The vehicle experiments (maneuvers, split friction) run headless in quick mode and write what
they promise, with numbers that hang together."""

import csv
import json
import math
import os
import subprocess
import sys
from itertools import product
from pathlib import Path

import pytest

#: end-to-end runs of minutes: CI runs them after the default run (D21)
pytestmark = pytest.mark.heavy

ROOT = Path(__file__).resolve().parents[1]
MANEUVERS = ("straight", "diagonal", "rotate", "square")  # jglocal.trajectory.MANEUVERS
SURFACES = ("dry_concrete", "ice")
LOWER = ("fixed", "scheduled")
TORQUE_LIMIT = 6.0  # jglocal.closed_loop.DEFAULT_TORQUE_LIMIT, the scripts' torque limit
RUN_METRICS = ("rms_path_error", "max_path_error", "final_error", "max_heading_error",
               "peak_slip", "peak_torque", "rms_torque")
SMOOTH = ("glocal", "glocal_strong", "local_only")  # unsaturated controllers of split_friction


def run_script(name: str, *args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    env = dict(os.environ, MPLBACKEND="Agg")
    return subprocess.run(
        [sys.executable, str(ROOT / "experiments" / name), *args],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT, check=False,
    )


def assert_files(out: Path, names, min_png: int = 10_000) -> None:
    for name in names:
        path = out / name
        assert path.is_file(), f"{name} missing"
        size = path.stat().st_size
        # a PNG with axes, lines and labels is tens of kB; an empty canvas is a few kB
        assert size > (min_png if name.endswith(".png") else 200), f"{name}: {size} bytes"


# ----------------------------------------------------------------------------------- maneuvers
@pytest.fixture(scope="module")
def maneuvers(tmp_path_factory):
    out = tmp_path_factory.mktemp("maneuvers")
    proc = run_script("maneuvers.py", "--out", str(out), "--quick")
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


def test_maneuvers_files_and_table(maneuvers):
    out, proc = maneuvers
    assert_files(out, ["maneuvers_metrics.json", "maneuvers_metrics.csv",
                       "maneuvers_lower_layer.json", "maneuvers_paper_fig4.png",
                       *(f"maneuvers_{kind}_{s}.png" for kind in ("paths", "timeseries")
                         for s in SURFACES)])
    records = json.loads((out / "maneuvers_metrics.json").read_text())
    with open(out / "maneuvers_metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(records)
    assert {"maneuver", "surface", "lower_layer", "status", *RUN_METRICS} <= set(rows[0])
    vehicle = [r for r in records if r["controller"] == "vehicle"]
    keys = [(r["maneuver"], r["surface"], r["lower_layer"]) for r in vehicle]
    assert sorted(keys) == sorted(product(MANEUVERS, SURFACES, LOWER))  # each exactly once
    for r in records:
        # The paper's weights need ~30 us steps: at the default 2 ms simulate flags them.
        assert r["status"] == ("STEP_TOO_LONG" if r["controller"] == "paper_fig4" else "OK"), r
        for k in (*RUN_METRICS, "saturation_fraction", "torque_reversals_per_s"):
            assert math.isfinite(r[k]) and r[k] >= 0, (k, r)
        assert r["peak_torque"] <= TORQUE_LIMIT + 1e-9  # the lower layer saturates at T_max
    assert "scheduled / fixed" in proc.stdout


def test_maneuvers_physics(maneuvers):
    out, _ = maneuvers
    records = json.loads((out / "maneuvers_metrics.json").read_text())
    by = {(r["maneuver"], r["surface"], r["controller"], r["lower_layer"]): r for r in records}
    for name, lower in product(("straight", "diagonal", "square"), LOWER):
        dry = by[(name, "dry_concrete", "vehicle", lower)]
        ice = by[(name, "ice", "vehicle", lower)]
        # ice grips ~20x less (peak mu 0.05 vs 1.17): the reference outruns it, dry tracks it
        assert 10 * dry["rms_path_error"] < ice["rms_path_error"], (name, lower)
        assert dry["max_path_error"] < ice["max_path_error"], (name, lower)
        assert dry["rms_path_error"] < 0.02  # a few mm on dry concrete; 2 cm would be a bug
    for surface, lower in product(SURFACES, LOWER):
        rot = by[("rotate", surface, "vehicle", lower)]
        # a symmetric turn in place moves the centre by rounding error only
        assert rot["max_path_error"] < 1e-6
        assert rot["max_heading_error"] > 1e-4  # but the heading does lag its reference
        straight = by[("straight", surface, "vehicle", lower)]
        assert straight["max_heading_error"] < 1e-9  # a symmetric straight run never turns
    assert ("straight", "dry_concrete", "paper_fig4", "fixed") in by
    # the vehicle weights never reach the torque limit on dry concrete (peak ~1 N m of 6)
    assert by[("straight", "dry_concrete", "vehicle", "fixed")]["saturation_fraction"] == 0.0


def test_maneuvers_time_step_check(maneuvers):
    out, proc = maneuvers
    rows = json.loads((out / "maneuvers_dt_check.json").read_text())
    assert_files(out, ["maneuvers_dt_check.json"])
    for name in ("vehicle", "paper_fig4"):
        per = [r for r in rows if r["controller"] == name]
        assert len(per) >= 2 and per[0]["dt"] == pytest.approx(2e-3)
        assert all(a["dt"] > b["dt"] for a, b in zip(per[:-1], per[1:], strict=True))
        coarse, fine = per[0]["rms_path_error"], per[-1]["rms_path_error"]
        assert all(r["converged"] is (abs(coarse - fine) <= 0.1 * fine + 1e-4) for r in per)
    # the vehicle weights' loop (slip poles of a few hundred rad/s) is resolved at 2 ms
    assert all(r["converged"] for r in rows if r["controller"] == "vehicle")
    table = json.loads((out / "maneuvers_metrics.json").read_text())
    row = next(r for r in table if (r["maneuver"], r["surface"], r["controller"],
                                    r["lower_layer"]) == ("straight", "dry_concrete",
                                                          "paper_fig4", "fixed"))
    first = next(r for r in rows if r["controller"] == "paper_fig4")
    assert first["rms_path_error"] == pytest.approx(row["rms_path_error"], rel=1e-9)
    assert "time-step check" in proc.stdout


def test_maneuvers_lower_layer_comparison(maneuvers):
    out, _ = maneuvers
    records = json.loads((out / "maneuvers_metrics.json").read_text())
    by = {(r["maneuver"], r["surface"], r["controller"], r["lower_layer"]): r for r in records}
    comp = json.loads((out / "maneuvers_lower_layer.json").read_text())["rows"]
    assert sorted((c["maneuver"], c["surface"]) for c in comp) == \
        sorted(product(MANEUVERS, SURFACES))
    for c in comp:
        f = by[(c["maneuver"], c["surface"], "vehicle", "fixed")]
        s = by[(c["maneuver"], c["surface"], "vehicle", "scheduled")]
        for k in RUN_METRICS:
            assert c[f"{k}_fixed"] == f[k] and c[f"{k}_scheduled"] == s[k]
            ratio = c[f"{k}_ratio"]
            if ratio is not None:
                assert ratio == pytest.approx(s[k] / f[k], rel=1e-12)
        assert c["peak_slip_ratio"] is not None  # slips are never rounding noise


# ------------------------------------------------------------------------------ split friction
@pytest.fixture(scope="module")
def split(tmp_path_factory):
    """Quick run with a ``--gains`` file (a stand-in for a tune-gains output: the weights are
    vehicle_weights(r_global=0.02), whose dt * rho(A_cl) = 3.7 is inside the trusted range),
    so the tuned row is exercised without a tuning run."""
    from jglocal import params
    from tuning.report import weights_to_json

    out = tmp_path_factory.mktemp("split")
    gains = out / "gains.json"
    gains.write_text(json.dumps({"tuned_weights":
                                 weights_to_json(params.vehicle_weights(r_global=0.02))}))
    proc = run_script("split_friction.py", "--out", str(out), "--quick", "--gains", str(gains))
    assert proc.returncode == 0, proc.stderr[-3000:]
    records = json.loads((out / "split_friction_metrics.json").read_text())
    verdict = json.loads((out / "split_friction_verdict.json").read_text())
    return out, proc, records, verdict


def test_split_friction_files_and_table(split):
    out, proc, records, verdict = split
    assert_files(out, ["split_friction_metrics.json", "split_friction_metrics.csv",
                       "split_friction_verdict.json", "split_friction_yaw.png",
                       "split_friction_path.png", "split_friction_slip.png",
                       "split_friction_mirror.png"])
    controllers = ("glocal", "glocal_strong", "local_only", "tuned", "tuned_local_only",
                   "paper_fig4")
    scenarios = ("split_left_ice", "split_right_ice", "split_right_ice_reverse")
    keys = sorted((r["scenario"], r["controller"], r["lower_layer"]) for r in records)
    assert keys == sorted(product(scenarios, controllers, LOWER))
    # dt * rho(A_cl) at 2 ms: paper_fig4 143, glocal_strong (r = 1) 46 -> flagged; the rest <= 4.
    flagged = {"paper_fig4", "glocal_strong"}
    for r in records:
        assert r["status"] == ("STEP_TOO_LONG" if r["controller"] in flagged else "OK"), r
        for k in ("max_abs_yaw", "final_yaw", "max_abs_Y", "final_Y", *RUN_METRICS,
                  *(f"peak_slip_w{i}" for i in range(1, 5))):
            assert math.isfinite(r[k]), (k, r)
        assert r["peak_slip"] == pytest.approx(max(r[f"peak_slip_w{i}"] for i in range(1, 5)))
    assert verdict["tuned"] is not None and "--gains" in verdict["tuned"]["source"]
    assert verdict["tuned"]["weights"]["r_g1"] == pytest.approx(0.02)
    assert "verdict:" in proc.stdout


def test_split_friction_physics_and_symmetry(split):
    _, _, records, verdict = split
    by = {(r["scenario"], r["controller"], r["lower_layer"]): r for r in records}
    for name, lower in product(SMOOTH, LOWER):
        left = by[("split_left_ice", name, lower)]
        right = by[("split_right_ice", name, lower)]
        rotated = by[("split_right_ice_reverse", name, lower)]
        # split friction does yaw the vehicle (> 0.1 degree), and the mirrored road yaws it
        # the other way
        assert left["max_abs_yaw"] > 2e-3
        assert left["peak_yaw"] * right["peak_yaw"] < 0, (name, lower)
        # plant and controller are symmetric under a 180 degree rotation: same yaw, opposite Y,
        # up to float64 rounding accumulated over the run (measured ~1e-13)
        assert rotated["final_yaw"] == pytest.approx(left["final_yaw"], abs=1e-9)
        assert rotated["final_Y"] == pytest.approx(-left["final_Y"], abs=1e-9)
        assert rotated["final_X"] == pytest.approx(-left["final_X"], abs=1e-9)
    for check in verdict["rotation_check"]:
        if check["controller"] in SMOOTH:
            assert check["max_yaw_difference"] < 1e-9 and check["max_Y_sum"] < 1e-9
    for check in verdict["mirror_check"]:
        if check["controller"] in SMOOTH:
            assert check["yaw_sign_flips"]
    # the glocal loop is resolved at the default 2 ms step (yaw and drift within 10 %)
    checks = verdict["dt_check"]
    assert {r["controller"] for r in checks} == {"glocal", "paper_fig4"}
    assert all(r["converged"] for r in checks if r["controller"] == "glocal")
    glocal = [r for r in checks if r["controller"] == "glocal"]
    assert glocal[0]["max_abs_yaw"] == pytest.approx(
        by[("split_left_ice", "glocal", "fixed")]["max_abs_yaw"], rel=1e-9)
    # stronger coupling between the wheels (global weights 1.0) reduces the yaw
    for lower in LOWER:
        assert by[("split_left_ice", "glocal_strong", lower)]["max_abs_yaw"] < \
            by[("split_left_ice", "local_only", lower)]["max_abs_yaw"]


def test_split_friction_verdict_matches_table(split):
    _, _, records, verdict = split
    by = {(r["scenario"], r["controller"], r["lower_layer"]): r for r in records}
    assert verdict["baseline"] == "local_only" and verdict["scenario"] == "split_left_ice"
    for lower in LOWER:
        per = verdict["by_lower_layer"][lower]
        assert set(per) == {"glocal", "glocal_strong", "tuned", "tuned_local_only",
                            "paper_fig4"}
        base = by[("split_left_ice", "local_only", lower)]
        for name, entry in per.items():
            row = by[("split_left_ice", name, lower)]
            for k, value, ref in (
                ("max_abs_yaw", row["max_abs_yaw"], base["max_abs_yaw"]),
                ("final_abs_yaw", abs(row["final_yaw"]), abs(base["final_yaw"])),
                ("max_abs_Y", row["max_abs_Y"], base["max_abs_Y"]),
                ("final_abs_Y", abs(row["final_Y"]), abs(base["final_Y"])),
            ):
                assert entry[k] == pytest.approx(value, rel=1e-12)
                assert entry[f"{k}_ratio"] == pytest.approx(ref / value, rel=1e-12)
                assert entry[f"{k}_reduction_pct"] == pytest.approx(100 * (1 - value / ref),
                                                                    rel=1e-9, abs=1e-9)
    reduces = all(by[("split_left_ice", "glocal", lo)]["max_abs_yaw"]
                  < by[("split_left_ice", "local_only", lo)]["max_abs_yaw"] for lo in LOWER)
    assert verdict["glocal_reduces_yaw"] is reduces
    assert verdict["glocal_yaw_reduction_pct_fixed"] == pytest.approx(
        verdict["by_lower_layer"]["fixed"]["glocal"]["max_abs_yaw_reduction_pct"])
    assert isinstance(verdict["summary"], str) and "local-only" in verdict["summary"]
    for lower in LOWER:
        tuned = by[("split_left_ice", "tuned", lower)]
        uncoupled = by[("split_left_ice", "tuned_local_only", lower)]
        assert verdict["tuned_coupling"][lower]["yaw_ratio_without_over_with_coupling"] == \
            pytest.approx(uncoupled["max_abs_yaw"] / tuned["max_abs_yaw"], rel=1e-12)


@pytest.mark.slow
def test_split_friction_tunes_or_says_why(tmp_path):
    """Without --gains the script tunes with the vehicle objective (in-process, as tune-gains:
    fit, evaluation, report into tune_vehicle/); where that fails it still finishes and
    records why."""
    proc = run_script("split_friction.py", "--out", str(tmp_path), "--quick", timeout=1800)
    assert proc.returncode == 0, proc.stderr[-3000:]
    verdict = json.loads((tmp_path / "split_friction_verdict.json").read_text())
    records = json.loads((tmp_path / "split_friction_metrics.json").read_text())
    has_row = any(r["controller"] == "tuned" for r in records)
    if verdict["tuned"] is None:
        assert not has_row and verdict["tuned_note"]["reason"]
        assert "no tuned row" in proc.stdout
    else:
        assert has_row and (tmp_path / "tune_vehicle" / "gains.json").is_file()
