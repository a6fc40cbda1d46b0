"""End-to-end tests of ``tune-gains`` (:mod:`tuning.cli`) on a tiny budget: the outputs of a run,
bad configs (exit 2, nothing written), Ctrl-C and ``--resume`` (exit 130, then the same result
as an uninterrupted run), atomic writes, and ``--resume`` errors.

Runs go through ``tuning.cli.main`` / ``tuning.cli.run`` in this process (compiled functions
are reused between runs); one real ``tune-gains`` process is interrupted with SIGINT.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import jax
import numpy as np
import pytest

import jglocal
from tuning import cli, objectives, train
from tuning import io as tio
from tuning.config import (
    OptimizerConfig,
    ScenarioConfig,
    TunerConfig,
    config_to_dict,
    dumps_toml,
    initial_weights,
    load_config,
)
from tuning.parametrize import TunableParams, WeightSpec, init_params, to_weights

#: What ``tune-gains --steps 3 --scenarios 4 --heldout 8`` resolves to.
TINY = TunerConfig(steps=3, scenarios=ScenarioConfig(count=4, heldout=8))
TINY_ARGS = ["--steps", "3", "--scenarios", "4", "--heldout", "8"]
#: The Ctrl-C / resume pair: 6 steps, interrupted after 3.
RESUMED = TunerConfig(steps=6, scenarios=ScenarioConfig(count=4, heldout=8))
OUTPUTS = ("gains.json", "history.csv", "config.toml", "checkpoint.npz", "heldout_table.txt",
           "heldout_summary.json", "loss.png", "responses.png", "heldout_distributions.png",
           "requirements.json", "requirements.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SIGINT_TEST = "test_sigint_writes_a_checkpoint_and_says_how_to_resume"


def temporaries(directory: Path) -> list[Path]:
    """Leftovers of atomic writes (``.<name>.<random>.tmp``)."""
    return sorted(Path(directory).glob(".*.tmp"))


def history(directory: Path) -> list[dict]:
    with open(Path(directory) / "history.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def tuned_weights(directory: Path) -> dict:
    return json.loads((Path(directory) / "gains.json").read_text())["tuned_weights"]


def snapshot(directory: Path) -> dict:
    """``{name: (bytes, mtime_ns)}`` of every file in ``directory``."""
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in Path(directory).iterdir()}


@pytest.fixture(scope="module", autouse=True)
def shared_steps():
    """``fit`` builds (and compiles, ~10 s) a new jitted step for every run. Runs of the same
    config here share one: the step is a pure function of the objective (its kind, plant,
    parametrization and objective config), the optimizer config and the step count (the
    schedule), and the CLI always uses the default plant, so that key identifies it."""
    cache = {}
    make_step = train.make_step

    def cached_make_step(objective, optimizer):
        cfg = objective.problem.config
        structure = tuple((r.metric, r.sense, r.wheel, r.signal, r.kind, r.over)
                          for r in objective.problem.requirements)  # bounds are data
        key = (objective.name, objective.problem.spec, cfg.objective, cfg.optimizer, cfg.steps,
               structure)
        if key not in cache:
            cache[key] = make_step(objective, optimizer)
        return cache[key]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(train, "make_step", cached_make_step)
        yield cache


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """``tune-gains --steps 3 --scenarios 4 --heldout 8 --export c --export npz --out DIR
    --quiet``, in-process."""
    out = tmp_path_factory.mktemp("tiny") / "run"
    rc = cli.main([*TINY_ARGS, "--export", "c", "--export", "npz", "--out", str(out), "--quiet"])
    return SimpleNamespace(rc=rc, out=out)


# ------------------------------------------------------------------------------ a whole run
@pytest.mark.heavy
def test_run_writes_every_output(tiny_run):
    out = tiny_run.out
    assert tiny_run.rc == 0
    for name in OUTPUTS:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert temporaries(out) == []

    gains = json.loads((out / "gains.json").read_text())
    for key in ("tuned_weights", "initial_weights", "tuned_design", "nominal_metrics",
                "heldout_summary", "training", "config", "config_toml", "versions"):
        assert key in gains, key
    design = gains["tuned_design"]
    for key in ("F_l", "F_u", "F_pu"):
        assert np.asarray(design[key]).shape == (4, 1, 4), key
        assert np.all(np.isfinite(design[key])), key
    diag = design["diagnostics"]
    assert diag["status"] == 0 and diag["spectral_abscissa"] < 0
    assert diag["min_eig_R_total"] > 0 and diag["global_riccati_residual"] < 1e-8
    assert set(gains["nominal_metrics"]) == {"fig4", "fig5", "tuned"}
    assert set(gains["nominal_metrics"]["tuned"]) == {"odd_Fx", "odd_Fy", "even_Fx", "even_Fy"}
    assert {r["weights"] for r in gains["heldout_summary"]} == {"initial", "fig4", "fig5", "tuned"}
    assert gains["robot"]["mass"] == 50.0 and gains["robot"]["tire_lag"] == [0.01, 0.02]
    assert gains["plant"]["S_t_N"][0] == pytest.approx([983.93, 983.93], rel=1e-4)
    assert gains["plant"]["surface"] == "dry_concrete" and gains["plant"]["slip"] == 0.05
    torque = [r for r in gains["heldout_summary"] if r["metric"] == "peak_torque_Nm"]
    assert len(torque) == 4 and all(r["median"] > 0 for r in torque)

    verdict = json.loads((out / "requirements.json").read_text())
    assert verdict["no_regret_default"] and verdict["all_hard_met"]
    assert len(verdict["rows"]) >= 20 and all(r["met"] for r in verdict["rows"])
    assert all(r["scenarios"] + r["failed_designs"] == 8 for r in gains["heldout_summary"])
    assert gains["config"] == config_to_dict(TINY)
    assert {"jglocal", "jax", "numpy", "optax", "python"} <= set(gains["versions"])
    assert gains["training"]["steps_done"] == 3

    # The tuned weights are those of the best parameters in the checkpoint.
    with np.load(out / "checkpoint.npz") as ckpt:
        best = TunableParams(*(ckpt[f"best_{k}"] for k in range(3)))
    expected = to_weights(best, WeightSpec())
    np.testing.assert_allclose(gains["tuned_weights"]["Q"], np.asarray(expected.Q), rtol=1e-14)
    np.testing.assert_allclose(gains["tuned_weights"]["R"], np.asarray(expected.R), rtol=1e-14)

    rows = history(out)
    assert len(rows) == 3
    assert {"step", "loss", "best_loss"} <= set(rows[0])
    assert [int(r["step"]) for r in rows] == [1, 2, 3]
    best = [float(r["best_loss"]) for r in rows]
    assert all(np.isfinite(float(r["loss"])) for r in rows)
    assert best == sorted(best, reverse=True)  # the best loss never grows
    assert all(b <= float(r["loss"]) for b, r in zip(best, rows, strict=True))  # nor exceeds
    assert gains["training"]["best_loss"] == best[-1]

    assert load_config(out / "config.toml") == TINY  # the config round-trips
    for name in ("loss.png", "responses.png", "heldout_distributions.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC) and len(data) > 5000, name
    table = (out / "heldout_table.txt").read_text()
    assert "tuned median" in table and "fig4 worst" in table
    assert sum(line.split()[:1] in (["odd"], ["even"]) for line in table.splitlines()) == 12


# ------------------------------------------------------------------- requirements and verdict
REQUIRED = """
[[requirements]]
metric = "overshoot_pct"
wheel = "even"
signal = "Fx"
max = {even_fx}
over = "median"

[[requirements]]
metric = "rise_time_ms"
max = {rise}
over = "nominal"
"""


@pytest.mark.heavy
@pytest.mark.parametrize("case", ["met", "not met"])
def test_requirements_give_exit_0_or_3_and_the_verdict_rows(tmp_path, capsys, case):
    """Both runs share one compiled step (the same requirement structure; bounds are data):
    a loose pair of bounds is met (exit 0), an impossible rise time is not (exit 3), and every
    output is written either way."""
    rise = 1000.0 if case == "met" else 1e-3
    config = tmp_path / "req.toml"
    config.write_text("steps = 3\n[scenarios]\ncount = 4\nheldout = 8\n"
                      + REQUIRED.format(even_fx=500.0, rise=rise))
    out = tmp_path / "run"
    rc = cli.main(["--config", str(config), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == (0 if case == "met" else 3)
    data = json.loads((out / "requirements.json").read_text())
    assert not data["no_regret_default"] and data["all_hard_met"] == (case == "met")
    rows = data["rows"]
    assert [r["metric"] for r in rows] == ["overshoot_pct", "rise_time_ms"]
    assert rows[0]["max"] == 500.0 and rows[0]["wheel"] == "even" and rows[0]["met"]
    assert rows[1]["met"] == (case == "met") and rows[1]["over"] == "nominal"
    for r in rows:
        assert {"initial", "tuned", "met", "fraction", "kind", "signal"} <= set(r)
        assert np.isfinite(r["initial"]) and np.isfinite(r["tuned"])
    summary = data["summary"]
    assert summary in err
    if case == "met":
        assert summary.startswith("2 of 2 hard requirements met")
    else:
        assert summary.startswith("1 of 2 hard requirements met") and "rise_time_ms" in summary
    for name in ("gains.json", "requirements.png", "heldout_table.txt"):
        assert (out / name).stat().st_size > 500, name


@pytest.mark.heavy
def test_run_exports_the_tuned_lower_layer(tiny_run):
    """gains.json's "controller" is the tuned weights' schedule at the default 50 kHz over a
    quarter, half, once and twice the design wheel speed; controller.h and controller.npz hold
    the same."""
    import jglocal_rt
    from jglocal import export
    from tuning.report import weights_from_json

    out = tiny_run.out
    block = json.loads((out / "gains.json").read_text())["controller"]
    assert block["control_rate_hz"] == 50000.0 and block["wheel_speeds"] == [5.0, 10.0, 20.0, 40.0]
    assert all(r < 1 for r in block["spectral_radius"])
    sched = jglocal_rt.load(out / "gains.json")
    npz = jglocal_rt.load(out / "controller.npz")
    np.testing.assert_array_equal(npz.gains, sched.gains)
    plant = jglocal.default_plant()
    tuned = weights_from_json(json.loads((out / "gains.json").read_text())["tuned_weights"])
    again = export.export_schedule(plant, tuned, control_rate_hz=5e4, torque_limit=6.0)
    np.testing.assert_allclose(sched.gains, again.gains, rtol=1e-9)
    header = (out / "controller.h").read_text()
    assert "#define JGLOCAL_N_SCHEDULE 4" in header and "jglocal_torque(" in header


@pytest.mark.heavy
def test_a_refused_export_exits_4_and_says_the_lowest_stable_rate(tmp_path, capsys):
    """At 1 kHz the paper's Fig. 5 weights (the tuned ones of a 3-step run are next to them)
    are unstable once sampled: every other output is written, the run says why, exit 4."""
    config = tmp_path / "slow.toml"
    config.write_text("[export]\ncontrol_rate_hz = 1000.0\n")
    out = tmp_path / "run"
    rc = cli.main(["--config", str(config), *TINY_ARGS, "--export", "c", "--out", str(out),
                   "--quiet"])
    err = capsys.readouterr().err
    assert rc == 4
    assert "no controller exported: export.control_rate_hz = 1000" in err
    assert "lowest stable rate" in err
    block = json.loads((out / "gains.json").read_text())["controller"]
    assert "control_rate_hz = 1000" in block["error"]
    assert not (out / "controller.h").exists() and (out / "requirements.json").exists()


@pytest.mark.heavy
def test_multi_start_keeps_the_best_start(tmp_path):
    cfg = TINY.replace(starts=2)
    objective = objectives.build(cfg)
    result = train.fit(cfg, objective, tmp_path / "ms", progress=False)
    assert len(result.candidates) == 2
    losses = [c[0] for c in result.candidates]
    assert result.best_loss == min(losses)
    assert (tmp_path / "ms" / "start0" / "checkpoint.npz").is_file()
    assert (tmp_path / "ms" / "start1" / "checkpoint.npz").is_file()
    start1 = train.start_params(objective.problem, 1)
    assert not np.allclose(np.asarray(start1.q), np.asarray(objective.problem.initial_params.q))
    assert tio.read_checkpoint_config(tmp_path / "ms") == cfg


# --------------------------------------------------------------------- output-directory safety
def test_out_refuses_a_directory_tune_gains_did_not_write(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "gains.json").write_text("my own gains")
    assert cli.main([*TINY_ARGS, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not written by tune-gains" in err and str(out) in err
    assert sorted(p.name for p in out.iterdir()) == ["gains.json"]
    assert (out / "gains.json").read_text() == "my own gains"
    # --force does not override that: it only replaces tune-gains' own outputs.
    assert cli.main([*TINY_ARGS, "--out", str(out), "--quiet", "--force"]) == 2
    assert (out / "gains.json").read_text() == "my own gains"


@pytest.mark.heavy
def test_out_keeps_an_earlier_run_unless_forced(tiny_run, tmp_path, capsys):
    out = tmp_path / "again"
    shutil.copytree(tiny_run.out, out)
    before = snapshot(out)
    assert cli.main([*TINY_ARGS, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint of an earlier tune-gains run" in err and f"--resume {out}" in err
    assert snapshot(out) == before  # nothing touched, the checkpoint least of all


@pytest.mark.heavy
def test_force_replaces_an_earlier_run_and_leaves_no_stale_checkpoint(tiny_run, tmp_path):
    out = tmp_path / "forced"
    shutil.copytree(tiny_run.out, out)
    (out / "start0").mkdir()
    (out / "start0" / "checkpoint.npz").write_bytes(b"a stale start of another run")
    assert cli.main([*TINY_ARGS, "--out", str(out), "--quiet", "--force"]) == 0
    assert not (out / "start0" / "checkpoint.npz").exists()
    assert tio.read_checkpoint_config(out) == TINY
    assert (out / "gains.json").stat().st_mtime_ns > (tiny_run.out / "gains.json").stat(
    ).st_mtime_ns


@pytest.mark.heavy
def test_empty_or_new_out_and_forced_rerun_are_accepted(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    died = tmp_path / "died"  # a run that died before its first output
    died.mkdir()
    (died / cli.MARKER).write_text("")
    (died / "config.toml").write_text("")
    for out in (empty, tmp_path / "new", died):
        cli.check_out_dir(out, resume=False, force=False)  # no error
    marked = tmp_path / "marked"
    marked.mkdir()
    (marked / cli.MARKER).write_text("")
    (marked / "checkpoint.npz").write_bytes(b"")
    cli.check_out_dir(marked, resume=False, force=True)
    cli.check_out_dir(marked, resume=True, force=False)
    with pytest.raises(Exception, match="--force"):
        cli.check_out_dir(marked, resume=False, force=False)


def test_print_config_prints_the_full_default_toml(capsys, tmp_path):
    assert cli.main(["--print-config"]) == 0
    text = capsys.readouterr().out
    import tomllib

    from tuning.config import config_from_dict

    assert config_from_dict(tomllib.loads(text)) == TunerConfig()
    for section in ("[weights]", "[scenarios]", "[objective]", "[vehicle]", "[optimizer]"):
        assert section in text
    assert cli.main(["--print-config", "--steps", "7"]) == 0
    assert "steps = 7" in capsys.readouterr().out


def test_unknown_key_suggests_the_closest_known_one(tmp_path, capsys):
    config = tmp_path / "typo.toml"
    config.write_text("[optimizer]\nlearning_rat = 0.1\n")
    assert cli.main(["--config", str(config), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "did you mean 'learning_rate'?" in capsys.readouterr().err


# ------------------------------------------------------------------------------ bad configs
BAD_CONFIGS = {
    "unknown top-level key": ("stepz = 3\n", "stepz"),
    "unknown key in a section": ("[scenarios]\ncout = 4\n", "scenarios.cout"),
    "negative count": ("[scenarios]\ncount = -4\n", "scenarios.count"),
    "unknown aggregate": ('[objective]\naggregate = "median"\n', "objective.aggregate"),
    "wrong type (top level)": ('steps = "ten"\n', "steps"),
    "wrong type (section)": ('[optimizer]\nlearning_rate = "fast"\n', "optimizer.learning_rate"),
    "section not a table": ("scenarios = 4\n", "[scenarios]"),
    "unknown surface": ('[scenarios]\nsurfaces = ["lava"]\n', "scenarios.surfaces"),
    "invalid TOML": ("steps = \n", "invalid TOML"),
}


@pytest.mark.parametrize("case", list(BAD_CONFIGS))
def test_bad_config_file_exits_2_and_writes_nothing(tmp_path, capsys, case):
    text, key = BAD_CONFIGS[case]
    config = tmp_path / "bad.toml"
    config.write_text(text)
    out = tmp_path / "out"
    assert cli.main(["--config", str(config), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "error" in err and key in err, err
    assert not out.exists()


@pytest.mark.parametrize("argv, key", [
    (["--scenarios", "-4"], "scenarios.count"),
    (["--steps", "0"], "steps"),
    (["--heldout", "-1"], "scenarios.heldout"),
    (["--config", "no/such/file.toml"], "not found"),
])
def test_bad_flags_exit_2_and_write_nothing(tmp_path, capsys, argv, key):
    out = tmp_path / "out"
    assert cli.main([*argv, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert key in err, err
    assert not out.exists()


def test_unparsable_flag_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as stop:
        cli.main(["--steps", "ten", "--out", str(out)])
    assert stop.value.code == 2
    assert "--steps" in capsys.readouterr().err
    assert not out.exists()


# ------------------------------------------------------------------------- Ctrl-C and resume
class InterruptOnFetch:
    """A step loss whose conversion raises KeyboardInterrupt: Ctrl-C while ``fit`` waits for
    the step's result (the likeliest moment, since dispatch is asynchronous)."""

    def __init__(self, value):
        self.value = value

    def __float__(self):
        raise KeyboardInterrupt


def interrupt_by_callback(monkeypatch):
    """After step 3 is recorded, from the per-step callback."""

    def callback(step, state, row):
        if step == 3:
            raise KeyboardInterrupt  # fit handles it exactly like Ctrl-C

    return callback, 3


def interrupt_while_waiting(monkeypatch):
    """While step 4 is being fetched: it must not count (3 steps on disk)."""
    make_step = train.make_step  # the shared one

    def interrupting_make_step(*args):
        step, calls = make_step(*args), []

        def step_fn(state, scenarios):
            new_state, metrics = step(state, scenarios)
            calls.append(1)
            if len(calls) == 5:  # call 1 measures the no-regret bounds, then steps 1-4
                metrics = metrics._replace(loss=InterruptOnFetch(metrics.loss))
            return new_state, metrics

        return step_fn

    monkeypatch.setattr(train, "make_step", interrupting_make_step)
    return None, 3


@pytest.fixture(scope="module")
def uninterrupted_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    return SimpleNamespace(rc=cli.run(RESUMED, out, quiet=True), out=out)


@pytest.mark.parametrize("interrupt", [interrupt_by_callback, interrupt_while_waiting],
                         ids=["callback", "while-waiting"])
@pytest.mark.heavy
def test_interrupted_and_resumed_run_equals_uninterrupted_run(uninterrupted_run, tmp_path,
                                                              capsys, monkeypatch, interrupt):
    out_a, out_b = uninterrupted_run.out, tmp_path / "b"
    assert uninterrupted_run.rc == 0

    callback, steps_on_disk = interrupt(monkeypatch)
    assert cli.run(RESUMED, out_b, callback=callback) == 130
    monkeypatch.undo()  # the resumed run is a plain one
    err = capsys.readouterr().err
    assert f"interrupted at step {steps_on_disk}" in err and f"--resume {out_b}" in err
    assert (out_b / "checkpoint.npz").is_file() and not (out_b / "gains.json").exists()
    assert len(history(out_b)) == steps_on_disk
    assert tio.read_checkpoint_config(out_b) == RESUMED
    assert temporaries(out_b) == []

    assert cli.main(["--resume", str(out_b), "--quiet"]) == 0
    for out in (out_a, out_b):
        assert temporaries(out) == []
    rows_a, rows_b = history(out_a), history(out_b)
    assert len(rows_a) == len(rows_b) == RESUMED.steps
    for field in ("step", "loss", "best_loss", "grad_norm", "margin"):
        assert [r[field] for r in rows_a] == [r[field] for r in rows_b], field  # same digits
    w_a, w_b = tuned_weights(out_a), tuned_weights(out_b)
    for key in ("Q", "R", "r_g1", "r_g2", "r_pg1", "r_pg2"):
        np.testing.assert_allclose(w_b[key], w_a[key], rtol=1e-12, err_msg=key)
    gains_a = json.loads((out_a / "gains.json").read_text())
    gains_b = json.loads((out_b / "gains.json").read_text())
    assert gains_b["training"]["steps_done"] == gains_a["training"]["steps_done"] == 6
    assert gains_b["training"]["best_loss"] == gains_a["training"]["best_loss"]
    assert gains_b["config"] == gains_a["config"] == config_to_dict(RESUMED)


@pytest.fixture(scope="module", autouse=True)
def interrupted_process(request, tmp_path_factory):
    """A real ``tune-gains`` process, started when this module starts (if the SIGINT test is
    selected) so that its start-up and compilation overlap the in-process tests. A watcher
    thread sends SIGINT once history.csv (written with every checkpoint, checkpoint_every = 1)
    shows 3 steps, then waits for the exit."""
    if not any(item.name == SIGINT_TEST for item in request.session.items):
        yield None
        return
    root = tmp_path_factory.mktemp("sigint")
    cfg = TunerConfig(steps=2000, checkpoint_every=1,
                      scenarios=ScenarioConfig(count=4, heldout=8),
                      optimizer=OptimizerConfig(patience=10**6))  # no early stop
    (root / "config.toml").write_text(dumps_toml(cfg))
    out = root / "out"
    exe = shutil.which("tune-gains")
    cmd = [exe] if exe else [sys.executable, "-m", "tuning.cli"]
    cmd += ["--config", str(root / "config.toml"), "--out", str(out)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    with open(root / "stdout", "w") as stdout, open(root / "stderr", "w") as stderr:
        proc = subprocess.Popen(cmd, env=env, stdout=stdout, stderr=stderr)
    run = SimpleNamespace(proc=proc, cfg=cfg, root=root, out=out, signalled_at=None)

    def watch():
        deadline = time.monotonic() + 400
        while proc.poll() is None and time.monotonic() < deadline:
            try:
                rows = len(history(out))
            except (FileNotFoundError, ValueError):
                rows = 0
            if rows >= 3:
                run.signalled_at = rows
                proc.send_signal(signal.SIGINT)
                break
            time.sleep(0.05)
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    run.watcher = threading.Thread(target=watch, daemon=True)
    run.watcher.start()
    yield run
    if proc.poll() is None:
        proc.kill()
        proc.wait()


@pytest.mark.heavy
def test_sigint_writes_a_checkpoint_and_says_how_to_resume(interrupted_process):
    run = interrupted_process
    run.watcher.join(timeout=600)
    assert not run.watcher.is_alive()
    stderr = (run.root / "stderr").read_text()
    assert run.signalled_at is not None, f"no 3 steps seen before the deadline:\n{stderr[-3000:]}"
    assert run.proc.returncode == 130, stderr[-3000:]
    assert f"tune-gains --resume {run.out}" in stderr
    # By default a tune-gains process splits the CPU into one device per core (D18) and
    # shards its 4 training scenarios over as many as divide them; the checkpoint such a run
    # wrote loads below in this one-device session.
    cores = len(os.sched_getaffinity(0))
    used = max(k for k in range(1, cores + 1) if run.cfg.scenarios.count % k == 0)
    shown = str(used) if used == cores else f"{used} of {cores}"
    assert f"seed 0, {shown} cpu device(s) ->" in stderr, stderr[:2000]
    assert temporaries(run.out) == []
    assert not (run.out / "gains.json").exists()
    # The checkpoint loads, with the run's config, and is consistent: as many history rows as
    # optimizer steps taken (otherwise a resumed run would lose a row).
    assert tio.read_checkpoint_config(run.out) == run.cfg
    spec = WeightSpec(run.cfg.weights.sharing, run.cfg.weights.q_form)
    params0 = init_params(initial_weights(run.cfg), spec)
    optimizer = train.make_optimizer(run.cfg.optimizer, run.cfg.steps)
    state, best, meta = tio.load_checkpoint(run.out, train.init_state(params0, optimizer),
                                              params0)
    steps = int(state.step)
    assert steps >= run.signalled_at
    assert len(meta["history"]) == steps == len(history(run.out))
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(state))
    assert not np.allclose(np.asarray(state.params.q), np.asarray(params0.q))


# --------------------------------------------------------------------------- atomic outputs
def test_a_failed_rename_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "gains.json"
    tio.atomic_write_text(path, "previous")

    def failing_replace(src, dst):
        raise OSError("simulated crash before the rename")

    monkeypatch.setattr(tio.os, "replace", failing_replace)
    with pytest.raises(OSError, match="simulated"):
        tio.atomic_write_text(path, "new content")
    monkeypatch.undo()
    assert path.read_text() == "previous"
    assert temporaries(tmp_path) == []


def test_a_write_failing_midway_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "history.csv"
    tio.atomic_write_text(path, "previous")
    fdopen = os.fdopen

    class HalfWriter:
        """Writes half the data, then fails (a full disk)."""

        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            self.fh.flush()
            raise OSError("simulated: no space left on device")

    monkeypatch.setattr(tio.os, "fdopen", lambda fd, mode: HalfWriter(fdopen(fd, mode)))
    with pytest.raises(OSError, match="no space"):
        tio.atomic_write_text(path, "a longer new content that does not fit")
    monkeypatch.undo()
    assert path.read_text() == "previous"
    assert temporaries(tmp_path) == []


@pytest.mark.heavy
def test_a_crash_while_checkpointing_keeps_the_previous_checkpoint(tiny_run, tmp_path,
                                                                   monkeypatch):
    out = tmp_path / "run"
    shutil.copytree(tiny_run.out, out)
    before = snapshot(out)
    spec = WeightSpec()
    params0 = init_params(jglocal.paper_weights("fig5"), spec)
    state = train.init_state(params0, train.make_optimizer(TINY.optimizer, TINY.steps))

    def failing_replace(src, dst):
        raise OSError("simulated crash before the rename")

    monkeypatch.setattr(tio.os, "replace", failing_replace)
    with pytest.raises(OSError):
        tio.save_checkpoint(out, state, params0, {"history": []})
    with pytest.raises(OSError):
        tio.write_history(out / "history.csv", [])
    monkeypatch.undo()
    assert snapshot(out) == before  # same files, same bytes, untouched
    assert tio.read_checkpoint_config(out) == TINY


# ---------------------------------------------------------------------------- resume errors
def test_resume_without_checkpoint_exits_2(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli.main(["--resume", str(empty), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no checkpoint" in err and str(empty) in err
    assert list(empty.iterdir()) == []
    missing = tmp_path / "missing"
    assert cli.main(["--resume", str(missing), "--quiet"]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert not missing.exists()


@pytest.mark.parametrize("argv, flag", [
    (["--scenarios", "8"], "--scenarios"),
    (["--seed", "1"], "--seed"),
    (["--heldout", "16"], "--heldout"),
    (["--config", "x.toml"], "--config"),
])
@pytest.mark.heavy
def test_resume_cannot_change_the_run(tiny_run, capsys, argv, flag):
    before = snapshot(tiny_run.out)
    assert cli.main(["--resume", str(tiny_run.out), *argv, "--quiet"]) == 2
    err = capsys.readouterr().err
    assert flag in err and "resume" in err, err
    assert snapshot(tiny_run.out) == before



def test_default_compile_cache_follows_the_environment(monkeypatch, tmp_path):
    """tune-gains keeps compiled programs in $JGLOCAL_COMPILE_CACHE ("off": none), else under
    $XDG_CACHE_HOME, else under ~/.cache."""
    from jglocal import runtime

    monkeypatch.delenv(runtime.COMPILE_CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert runtime.default_compile_cache() == tmp_path / "xdg" / "jglocal" / "xla"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert runtime.default_compile_cache() == tmp_path / "home" / ".cache" / "jglocal" / "xla"
    monkeypatch.setenv(runtime.COMPILE_CACHE_ENV, str(tmp_path / "mine"))
    assert runtime.default_compile_cache() == tmp_path / "mine"
    for off in ("off", "OFF", " off "):
        monkeypatch.setenv(runtime.COMPILE_CACHE_ENV, off)
        assert runtime.default_compile_cache() is None
        assert runtime.default_compile_cache(off) is None  # --compile-cache off
    assert runtime.default_compile_cache(str(tmp_path / "flag")) == tmp_path / "flag"


@pytest.mark.heavy
def test_compile_cache_is_filled_once_and_changes_no_result(tmp_path):
    """Two tune-gains processes with one --compile-cache: the first fills it, the second loads
    every program from it (it writes no entry) and writes the same gains; with
    --compile-cache off nothing is cached, and the gains are the same again."""
    cfg = TunerConfig(steps=2, scenarios=ScenarioConfig(count=2, heldout=4))
    (tmp_path / "config.toml").write_text(dumps_toml(cfg))
    exe = shutil.which("tune-gains")
    base = [exe] if exe else [sys.executable, "-m", "tuning.cli"]
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    env.update(JAX_PLATFORMS="cpu", HOME=str(tmp_path / "home"))
    env.pop("XDG_CACHE_HOME", None)
    env.pop("JGLOCAL_COMPILE_CACHE", None)
    cache = tmp_path / "cache"

    def run(name, *flags):
        proc = subprocess.run([*base, "--config", str(tmp_path / "config.toml"), "--quiet",
                               "--out", str(tmp_path / name), *flags], env=env,
                              capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return json.loads((tmp_path / name / "gains.json").read_text())

    first = run("a", "--compile-cache", str(cache))
    filled = sorted(p.name for p in cache.iterdir())
    assert filled, "the first run cached nothing"
    second = run("b", "--compile-cache", str(cache))
    assert sorted(p.name for p in cache.iterdir()) == filled  # every program was a hit
    off = run("c", "--compile-cache", "off")
    assert not (tmp_path / "home" / ".cache" / "jglocal").exists()
    for other in (second, off):
        for key in ("tuned_weights", "heldout_summary", "controller"):
            assert other[key] == first[key], key
        assert other["training"]["best_loss"] == first["training"]["best_loss"]


def test_log_axes_label_a_narrow_range_legibly():
    """``report.log_x``: over less than three decades, labelled ticks at 1, 2 and 5 per decade
    in plain numbers and no minor labels (matplotlib alone labels every minor tick there, and
    over 0.3-6 N m of the held-out torque CDF they overlapped); over more, matplotlib's powers
    of ten, with no label between them."""
    from tuning import report

    plt = report.pyplot()
    fig, (narrow, wide) = plt.subplots(1, 2)
    narrow.plot([0.31, 6.0], [0, 1])
    wide.plot([1.6e-4, 1.6], [0, 1])
    for ax in (narrow, wide):
        report.log_x(ax)
    fig.canvas.draw()

    def labels(ax, minor=False):
        lo, hi = ax.get_xlim()
        return [t.get_text() for t, x in zip(ax.get_xticklabels(minor=minor),
                                             ax.get_xticks(minor=minor), strict=True)
                if lo <= x <= hi and t.get_text()]

    assert labels(narrow) == ["0.5", "1", "2", "5"]
    assert labels(narrow, minor=True) == []
    assert len(labels(wide)) == 4 and all("10^{" in t for t in labels(wide))
    assert labels(wide, minor=True) == []
    plt.close(fig)
    fig, ax = plt.subplots()  # log_y: the same on the other axis
    ax.plot([0, 1], [13.0, 200.0])
    report.log_y(ax)
    fig.canvas.draw()
    lo, hi = ax.get_ylim()
    assert [t.get_text() for t, y in zip(ax.get_yticklabels(), ax.get_yticks(), strict=True)
            if lo <= y <= hi and t.get_text()] == ["20", "50", "100", "200"]
    plt.close(fig)
