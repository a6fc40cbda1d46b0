"""The README's API example runs as printed (the front door must not rot)."""

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_api_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)  # noqa: S102
    d, info, g = namespace["d"], namespace["info"], namespace["g"]
    assert d.F.shape == (4, 16) and d.A_cl.shape == (16, 16)
    assert int(d.diagnostics.status) == 0
    assert np.all(np.isfinite(np.asarray(info.rise_time)))
    assert np.all(np.isfinite(np.asarray(g.Q)))
    assert np.allclose(namespace["P1"], d.P_local[0], rtol=1e-10)


def test_readme_vehicle_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert len(blocks) >= 2, "README has no vehicle example"
    namespace: dict = {}
    exec(compile(blocks[0].split("lin = ")[0] + blocks[1], "README.md", "exec"),  # noqa: S102
         namespace)
    run, sched, m = namespace["run"], namespace["sched"], namespace["m"]
    assert int(run.status) == 0 and int(sched.status) == 0
    assert np.all(np.isfinite(np.asarray(run.x)))
    assert 0 < float(m.rms_path_error) < 1.0 and float(m.peak_torque) <= 6.0


def test_readme_estimation_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    block = next(b for b in blocks if "estimation.estimate" in b)
    namespace: dict = {}
    exec(compile(blocks[0].split("lin = ")[0] + blocks[1] + block, "README.md", "exec"),  # noqa: S102
         namespace)
    est, F_true = namespace["est"], np.asarray(namespace["F_true"])
    assert est.F.shape == F_true.shape and np.all(np.isfinite(np.asarray(est.F_std)))
    err = np.abs(np.asarray(est.F) - F_true)[100:]  # after 0.2 s
    assert np.mean(err < 3 * np.asarray(est.F_std)[100:]) > 0.99
    # the sweep over encoder noise: one value per level, the error growing with the noise
    errors = np.asarray(namespace["errors"])
    assert errors.shape == (4,) and np.all(np.diff(errors) > 0), errors


def test_readme_estimated_loop_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    block = next(b for b in blocks if "simulate_estimated" in b)
    vehicle_block = next(b for b in blocks if "closed_loop.simulate(" in b)
    namespace: dict = {}
    exec(compile(blocks[0].split("lin = ")[0] + vehicle_block.split("sched = ")[0] + block,  # noqa: S102
                 "README.md", "exec"), namespace)
    run, limit, truth = namespace["run"], np.asarray(namespace["limit"]), namespace["truth"]
    assert int(run.status) == 0
    from jglocal.closed_loop import run_metrics

    assert float(run_metrics(run).max_path_error) < 0.02   # what the comment says, with room
    on_ice = np.asarray(truth) < 0.1
    assert on_ice.any() and (limit[on_ice] < 0.1).any()    # it learned the patch somewhere
    assert np.all(limit[0] <= 0.05 + 1e-12)                # and claimed nothing at the start


@pytest.mark.heavy
def test_readme_tuner_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    tuner = next(b for b in blocks if "objectives.build" in b)
    namespace: dict = {}
    exec(compile(tuner, "README.md", "exec"), namespace)  # noqa: S102
    result, evaluation, tuned = namespace["result"], namespace["evaluation"], namespace["tuned"]
    assert result.steps_done == 3 and np.isfinite(result.best_loss)
    assert {r["weights"] for r in evaluation.rows} == {"initial", "fig4", "fig5", "tuned"}
    assert "tuned median" in evaluation.table
    np.testing.assert_allclose(np.asarray(tuned.Q), np.asarray(evaluation.weights["tuned"].Q))


def test_readme_quick_start_has_two_command_lines():
    text = README.read_text()
    quick = text.split("## Quick start", 1)[1].split("##", 1)[0]
    commands = re.findall(r"```bash\n(.*?)```", quick, flags=re.S)[0].strip().splitlines()
    assert len(commands) == 2
    assert "tune-gains" in commands[0] and "pytest" in commands[1]


def test_readme_config_block_is_the_embedded_default():
    import tomllib

    from tuning.config import TunerConfig, config_from_dict

    blocks = re.findall(r"```toml\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README shows no TOML defaults"
    assert config_from_dict(tomllib.loads(blocks[0])) == TunerConfig()


@pytest.mark.heavy
def test_readme_tune_your_own_robot_walkthrough_runs(tmp_path, capsys):
    """The walkthrough's robot.toml and command, on a small budget (3 steps, 4 training and 8
    held-out scenarios): the robot and road reach the design, the scenarios stay on the listed
    surfaces, and the verdict decides the exit status."""
    import json
    import tomllib

    from tuning import cli

    section = README.read_text().split("## Tune your own robot", 1)[1].split("\n## ", 1)[0]
    toml = re.findall(r"```toml\n(.*?)```", section, flags=re.S)[0]
    assert "wet_asphalt" in toml and tomllib.loads(toml)["robot"]["mass"] == 20.0
    (tmp_path / "robot.toml").write_text(toml)
    command = re.findall(r"`(tune-gains --config robot.toml --out [^`]+)`", section)[0]
    argv = command.split()[1:]
    argv[argv.index("--out") + 1] = str(tmp_path / "my-robot")
    argv[argv.index("--config") + 1] = str(tmp_path / "robot.toml")
    rc = cli.main([*argv, "--steps", "3", "--scenarios", "4", "--heldout", "8", "--quiet"])
    out = tmp_path / "my-robot"
    verdict = json.loads((out / "requirements.json").read_text())
    assert rc == (0 if verdict["all_hard_met"] else 3)
    assert [r["metric"] for r in verdict["rows"]] == ["overshoot_pct", "decay_rate"]
    assert verdict["summary"] in capsys.readouterr().err
    gains = json.loads((out / "gains.json").read_text())
    assert gains["robot"]["mass"] == 20.0 and gains["robot"]["wheel_radius"] == 0.04
    plant = gains["plant"]
    assert plant["m_kg"] == 20.0 and plant["surface"] == "wet_asphalt"
    assert plant["normal_load_N"] == pytest.approx(20 * 9.81 / 4)
    assert plant["targets_x_star"][1][0] == pytest.approx(58.8, abs=0.1)  # not 200 N
    assert gains["config"]["road"]["surfaces"] == ["wet_asphalt", "wet_cobblestone", "snow"]
