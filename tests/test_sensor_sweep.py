"""The sensor-requirement sweep (experiments/sensor_sweep.py): the estimated belief against one
sensor's noise level, one compiled loop for every level (docs/design.md#D19 "Traced noise")."""

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jglocal import sensors

ROOT = Path(__file__).resolve().parents[1]
COUNT = 8  # Monte Carlo roads of the quick run


def run_script(*args: str, timeout: int = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "experiments" / "sensor_sweep.py"), *args],
                          capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ, MPLBACKEND="Agg"), cwd=ROOT, check=False)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("sensor_sweep")
    proc = run_script("--out", str(out), "--quick", "--count", str(COUNT))
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc, json.loads((out / "sensor_sweep.json").read_text())


@pytest.mark.heavy
def test_sensor_sweep_writes_every_level_and_compiles_the_loop_once(sweep):
    out, proc, result = sweep
    for name in ("sensor_sweep.json", "sensor_sweep.csv", "sensor_sweep.png"):
        assert (out / name).stat().st_size > 0, name
    levels = result["levels"]
    default = sensors.default_sensors().encoder.noise
    assert result["sensor"] == "encoder" and result["default_level"] == default
    assert [r["level"] for r in levels] == pytest.approx([default, 3 * default, 10 * default])
    assert [r["is_default"] for r in levels] == [True, False, False]
    for r in levels:
        assert len(r["max_path_error"]) == len(r["status"]) == COUNT
        err = np.asarray(r["max_path_error"])
        assert r["median_max_path_error"] == pytest.approx(np.median(err))
        assert r["fraction_within_tol"] == pytest.approx(np.mean(err <= result["tol"]))
    # the first level compiles the loop; every further level runs on it (traced noise)
    assert levels[0]["compilations"] > 0
    assert [r["compilations"] for r in levels[1:]] == [0, 0], proc.stdout
    # the same roads and keys: the levels differ in the encoder's noise alone, and ten times
    # the default noise tracks worse than the default
    assert levels[-1]["median_max_path_error"] > levels[0]["median_max_path_error"]
    with open(out / "sensor_sweep.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["level"]) for r in rows] == pytest.approx([r["level"] for r in levels])
    assert "default" in proc.stdout and "compilations" in proc.stdout


@pytest.mark.parametrize("args, message", [
    (("--levels", "-0.01"), "--levels must be finite and >= 0"),
    (("--count", "0"), "--count must be positive"),
    (("--sensor", "lidar"), "invalid choice: 'lidar'"),
])
def test_sensor_sweep_rejects_bad_arguments(args, message, tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "experiments"))
    import sensor_sweep

    with pytest.raises(SystemExit) as exc:
        sensor_sweep.parse_args(["--out", str(tmp_path), *args])
    assert exc.value.code == 2 and message in capsys.readouterr().err


def test_sensor_sweep_default_levels_are_multiples_of_the_default_noise(tmp_path):
    sys.path.insert(0, str(ROOT / "experiments"))
    import sensor_sweep

    args = sensor_sweep.parse_args(["--out", str(tmp_path), "--sensor", "body_velocity"])
    default = sensors.default_sensors().body_velocity.noise
    assert args.levels == pytest.approx([f * default for f in sensor_sweep.DEFAULT_FACTORS])
    assert args.count == 256 and args.time_scale == 1.0
    # the levels are sorted and deduplicated, so the plot's lines run left to right
    args = sensor_sweep.parse_args(["--out", str(tmp_path), "--levels", "0.1", "0.01", "0.1"])
    assert args.levels == [0.01, 0.1]
