"""The README's API example runs as printed (the front door must not rot)."""

import re
from pathlib import Path

import numpy as np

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
