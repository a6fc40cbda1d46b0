"""Several processes as one JAX program (jglocal.distributed, docs/design.md#D18).

The main test starts a real cluster: 2 local processes (this file run as a script), each with 2
forced CPU devices, gloo collectives, the coordinator on 127.0.0.1 at a free port. Each joins
through ``experiments/monte_carlo.py``'s own flags, runs a small Monte Carlo (sharded over the
4 devices of both processes), the estimated belief's batch on four roads (one per device) and
then one tuning step on a 4-scenario batch (the global mesh: each device holds one scenario).
The test compares all three with the single-process results it computes itself, per scenario
and per history column, to rounding (``rtol 1e-10``; 1e-9 for the estimated runs), checks that
only process 0 wrote, and resumes the cluster's checkpoint here, on one process and one device,
to the result of an uninterrupted single-process run. The processes run in their own process
groups and are killed on failure and on timeout.

The other tests check the settings: where each comes from, and the errors that name a bad one.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))  # monte_carlo.py and its common.py

PROCESSES = 2
DEVICES_PER_PROCESS = 2
MC_ARGS = ("--quick", "--count", "6", "--chunk", "4", "--seed", "5")  # 6 + 9 named roads
TIMEOUT_S = 300  # the whole cluster run, generous on 2 busy cores (it took 120 s with the
#                  estimated belief, 57-90 s without)
RTOL, ATOL = 1e-10, 1e-12  # summation order; headings of symmetric roads are ~1e-16 rad


def tuning_config(steps: int):
    """One tiny tuning run: 4 scenarios (one per device), a constant learning rate (so that
    a 1-step run resumed to 2 steps is the 2-step run), the coarse default scoring grid."""
    from tuning.config import config_from_dict

    return config_from_dict({"steps": steps, "seed": 2,
                             "scenarios": {"count": PROCESSES * DEVICES_PER_PROCESS,
                                           "heldout": 4},
                             "optimizer": {"schedule": "constant"}})


#: Surfaces of the estimated-belief check: grippy ones, where a run is not chaotic. On ice a
#: spinning wheel makes the estimated loop sensitive to rounding: the batch shape alone (a chunk
#: of 2 against 4 on one device) moves an ice road's final error by a few per cent (D18).
ESTIMATED_SURFACES = ("dry_concrete", "dry_asphalt", "wet_asphalt", "wet_cobblestone")


def estimated_metrics(mesh=None):
    """The estimated belief with the scheduled lower layer (a design inside the sharded
    program) on the four roads above, 300 steps of the straight run, one key each; sharded over
    ``mesh`` if given."""
    import jax
    import jax.numpy as jnp

    from jglocal import closed_loop, estimated_loop, params, trajectory, vehicle

    veh = params.default_vehicle()
    roads = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *(
        vehicle.uniform_road(name, veh) for name in ESTIMATED_SURFACES))
    ctrl = closed_loop.make_controller(params.vehicle_weights(),
                                       vehicle.uniform_road("dry_concrete", veh))
    keys = jax.random.split(jax.random.key(9), len(ESTIMATED_SURFACES))
    metrics, status = estimated_loop.estimated_metrics(
        vehicle.rest_state(), trajectory.straight(), veh, roads, ctrl, keys, num_steps=300,
        scheduled=True, schedule_every=20, chunk_size=len(ESTIMATED_SURFACES), mesh=mesh)
    return {**metrics._asdict(), "status": status}


def _leaves(tree) -> list[np.ndarray]:
    import jax

    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


# --------------------------------------------------------------------------- the worker
def worker(coordinator: str, process_id: int, out: Path) -> int:
    """One process of the cluster: the Monte Carlo entry point joins it from its flags, then
    the estimated belief's batch and one tuning step through the Python API on the cluster
    already joined."""
    from jglocal import runtime

    runtime.configure()
    import monte_carlo

    flags = ["--coordinator", coordinator, "--num-processes", str(PROCESSES),
             "--process-id", str(process_id)]
    t0 = time.perf_counter()
    code = monte_carlo.main([*MC_ARGS, "--out", str(out / "mc"), *flags])
    mc_s = time.perf_counter() - t0
    if code != 0:
        return code
    import jax

    from jglocal import distributed
    from tuning import objectives, train

    # the estimated belief's Monte Carlo batch, sharded over the 4 devices of both processes
    est = estimated_metrics(distributed.scenario_mesh())
    np.savez(out / f"estimated{process_id}.npz", **est)

    cfg = tuning_config(1)
    objective = objectives.build(cfg)
    training = objective.problem.training
    result = train.fit(cfg, objective, out / "tune", progress=False)
    info = {"process_index": jax.process_index(), "process_count": jax.process_count(),
            "devices": jax.device_count(), "local_devices": jax.local_device_count(),
            "training_addressable": all(x.is_fully_addressable
                                        for x in jax.tree_util.tree_leaves(training)),
            "training_devices": len(jax.tree_util.tree_leaves(training)[0].sharding.device_set),
            "is_main": distributed.is_main()}
    # Every process writes what it computed (the test's own files; the run's outputs are
    # process 0's alone).
    (out / f"info{process_id}.json").write_text(json.dumps(info))
    print(f"worker {process_id}: Monte Carlo {mc_s:.1f} s, tuning step "
          f"{time.perf_counter() - t0 - mc_s:.1f} s", flush=True)
    np.savez(out / f"fit{process_id}.npz", *_leaves(result.params),
             history=np.asarray([[row[k] for k in ("loss", "grad_norm", "best_loss")]
                                 for row in result.history]),
             bounds=np.asarray(result.bounds))
    return 0


# --------------------------------------------------------------------------- the cluster
def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _kill(procs) -> None:
    for p in procs:
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGKILL)  # the process and anything it started
            except ProcessLookupError:
                pass
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass


@contextlib.contextmanager
def cluster(out: Path, command=None):
    """Start the processes (``command(k, coordinator)``: process k's argv; default: this
    file's worker); yields ``wait()``, which waits for all of them (at most TIMEOUT_S
    from the start) and returns ``[(exit code, output)]``. Every process is gone when the
    block is left, whatever happened (each runs in its own process group, killed as one)."""
    from jglocal import runtime

    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    flags += [f"--xla_force_host_platform_device_count={DEVICES_PER_PROCESS}",
              runtime.CPU_SCHEDULER_FLAG]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COORDINATOR",
                                                                    "JAX_NUM_PROCESSES",
                                                                    "JAX_PROCESS_ID",
                                                                    "SLURM_", "OMPI_"))}
    env.update(XLA_FLAGS=" ".join(dict.fromkeys(flags)), MPLBACKEND="Agg",
               JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    coordinator = f"127.0.0.1:{_free_port()}"
    procs, logs = [], []
    out.mkdir(parents=True, exist_ok=True)
    deadline = time.monotonic() + TIMEOUT_S

    def wait():
        codes = [p.poll() for p in procs]
        # Until all are done, one fails (the others would wait for it in a collective until
        # their own timeouts), or the time is up.
        while None in codes and not any(codes) and time.monotonic() < deadline:
            time.sleep(0.2)
            codes = [p.poll() for p in procs]
        _kill(procs)
        texts = []
        for log in logs:
            log.seek(0)
            texts.append(log.read())
        if None in codes and not any(codes):
            pytest.fail(f"the cluster did not finish in {TIMEOUT_S} s; output:\n"
                        + "\n".join(t[-3000:] for t in texts))
        return list(zip([p.returncode for p in procs], texts, strict=True))

    try:
        for k in range(PROCESSES):
            logs.append(open(out / f"log{k}.txt", "w+"))  # noqa: SIM115 (closed below)
            argv = ([sys.executable, __file__, "worker", coordinator, str(k), str(out)]
                    if command is None else command(k, coordinator))
            procs.append(subprocess.Popen(
                argv,
                cwd=ROOT, env=env, stdout=logs[-1], stderr=subprocess.STDOUT,
                start_new_session=True))
        yield wait
    finally:
        _kill(procs)
        for log in logs:
            log.close()


@pytest.mark.heavy
def test_two_processes_match_one(tmp_path):
    """The cluster runs while this process computes the single-process references (on 2
    shared cores 57-90 s in all, measured; 93 s one after the other)."""
    import jax
    import monte_carlo

    from jglocal import closed_loop
    from tuning import objectives, train

    assert jax.process_count() == 1 and jax.device_count() == 1
    t0 = time.perf_counter()
    cfg2 = tuning_config(2)
    with cluster(tmp_path / "cluster") as wait:
        # ---- here on one process and one device: the Monte Carlo and a 2-step tuning run
        assert monte_carlo.main([*MC_ARGS, "--out", str(tmp_path / "mc1")]) == 0
        objective = objectives.build(cfg2)
        reference = train.fit(cfg2, objective, tmp_path / "ref", progress=False)
        est_reference = estimated_metrics()
        runs = wait()
    cluster_s = time.perf_counter() - t0
    out = tmp_path / "cluster"
    for k, (code, text) in enumerate(runs):
        assert code == 0, f"process {k} exited {code}:\n{text[-4000:]}"
    infos = [json.loads((out / f"info{k}.json").read_text()) for k in range(PROCESSES)]
    for k, info in enumerate(infos):
        assert info == {"process_index": k, "process_count": PROCESSES,
                        "devices": PROCESSES * DEVICES_PER_PROCESS,
                        "local_devices": DEVICES_PER_PROCESS, "training_addressable": False,
                        "training_devices": PROCESSES * DEVICES_PER_PROCESS,
                        "is_main": k == 0}
    # Only process 0 printed the Monte Carlo's table and wrote the outputs.
    assert "max_path_error" in runs[0][1] and "max_path_error" not in runs[1][1]
    assert "sharded over 4 devices of 2 process(es)" in runs[0][1]
    assert sorted(p.name for p in (out / "tune").iterdir()) == ["checkpoint.npz",
                                                                 "history.csv"]

    # ---- the Monte Carlo: every scenario's metrics and status
    one, two = (np.load(d / "mc_metrics.npz") for d in (tmp_path / "mc1", out / "mc"))
    assert sorted(one.files) == sorted(two.files)
    metrics = [k for k in one.files if "__" in k]
    assert len(metrics) == 2 * (len(closed_loop.RunMetrics._fields) + 1)
    for key in one.files:
        a, b = one[key], two[key]
        assert a.shape == b.shape, key
        if a.dtype.kind == "f":
            np.testing.assert_allclose(b, a, rtol=RTOL, atol=ATOL, err_msg=key)
        else:
            np.testing.assert_array_equal(b, a, err_msg=key)
    assert one["vehicle_weights__true__max_path_error"].shape == (6,)
    summary = json.loads((out / "mc" / "mc_summary.json").read_text())
    assert summary["devices"] == 4 and summary["processes"] == 2

    # ---- the estimated belief sharded over both processes: every process got every road's
    # metrics, those of the one-device run
    for k in range(PROCESSES):
        with np.load(out / f"estimated{k}.npz") as est:
            assert sorted(est.files) == sorted(est_reference)
            for name, want in est_reference.items():
                assert est[name].shape == (len(ESTIMATED_SURFACES),), name
                np.testing.assert_allclose(est[name], want, rtol=1e-9, atol=ATOL, err_msg=name)
    assert np.all(est_reference["status"] == 0)

    # ---- the tuning step: the same loss, gradient norm and no-regret bounds on every process
    for k in range(PROCESSES):
        with np.load(out / f"fit{k}.npz") as fit:
            np.testing.assert_allclose(fit["history"][0], [reference.history[0][c] for c in
                                                           ("loss", "grad_norm", "best_loss")],
                                       rtol=RTOL)
            np.testing.assert_allclose(fit["bounds"], reference.bounds, rtol=RTOL)
    # ... and the cluster's checkpoint resumes here to the uninterrupted 2-step run.
    shutil.copytree(out / "tune", tmp_path / "resumed")
    resumed = train.fit(cfg2, objective, tmp_path / "resumed", resume=True, progress=False)
    assert resumed.steps_done == 2 and len(resumed.history) == 2
    for column in ("loss", "grad_norm", "best_loss"):
        np.testing.assert_allclose([r[column] for r in resumed.history],
                                   [r[column] for r in reference.history], rtol=RTOL,
                                   err_msg=column)
    for a, b in zip(_leaves(resumed.params), _leaves(reference.params), strict=True):
        np.testing.assert_allclose(a, b, rtol=RTOL, atol=1e-14)
    moved = [np.max(np.abs(a - b)) for a, b in zip(_leaves(reference.params),
                                                    _leaves(reference.initial_params),
                                                    strict=True)]
    assert max(moved) > 1e-6  # the steps did move the weights: the comparison has teeth
    print(f"cluster and references {cluster_s:.1f} s, total {time.perf_counter() - t0:.1f} s; "
          + "; ".join(t.strip().splitlines()[-1] for _, t in runs))


@pytest.mark.slow
def test_tune_gains_on_two_processes(tmp_path):
    """The whole ``tune-gains`` run (fit, held-out evaluation, verdict, report) on the 2-process
    cluster gives the one-process run's tuned weights and held-out table; process 1 writes and
    prints nothing, and both exit with the run's code (2-3 min on 2 busy cores)."""
    from tuning import cli
    from tuning.report import load_weights

    args = ["--steps", "2", "--scenarios", "4", "--heldout", "4", "--quiet"]

    def command(k, coordinator):
        return [sys.executable, "-m", "tuning.cli", *args, "--out", str(tmp_path / "two"),
                "--coordinator", coordinator, "--num-processes", str(PROCESSES),
                "--process-id", str(k)]

    with cluster(tmp_path / "logs", command) as wait:
        code = cli.main([*args, "--out", str(tmp_path / "one")])
        runs = wait()
    assert [c for c, _ in runs] == [code, code], "\n".join(t[-3000:] for _, t in runs)
    assert "tune-gains:" in runs[0][1] and "tune-gains:" not in runs[1][1]
    one, two = (sorted(p.name for p in (tmp_path / d).iterdir()) for d in ("one", "two"))
    assert one == two and "gains.json" in two
    for which in ("tuned", "initial"):
        a, b = (load_weights(tmp_path / d / "gains.json", which=which) for d in ("one", "two"))
        for x, y in zip(_leaves(a), _leaves(b), strict=True):
            np.testing.assert_allclose(y, x, rtol=RTOL)
    rows = [json.loads((tmp_path / d / "heldout_summary.json").read_text())
            for d in ("one", "two")]
    # Exact metrics of the same held-out batch and (to rounding) the same weights.
    assert _keys(rows[0]) == _keys(rows[1])
    np.testing.assert_allclose(_numbers(rows[1]), _numbers(rows[0]), rtol=1e-8)


def _keys(tree) -> list:
    if isinstance(tree, dict):
        return [(k, _keys(v)) for k, v in sorted(tree.items())]
    if isinstance(tree, list):
        return [_keys(v) for v in tree]
    return tree if isinstance(tree, str) else type(tree).__name__


def _numbers(tree) -> list[float]:
    if isinstance(tree, dict):
        return [x for _, v in sorted(tree.items()) for x in _numbers(v)]
    if isinstance(tree, list):
        return [x for v in tree for x in _numbers(v)]
    return [] if isinstance(tree, str) or tree is None else [float(tree)]


# --------------------------------------------------------------------------- the settings
def test_no_cluster_unless_asked():
    from jglocal.distributed import resolve

    assert resolve(environ={}) is None
    assert resolve(environ={"SLURM_STEP_NUM_TASKS": "1", "SLURM_PROCID": "0"}) is None
    assert resolve(environ={"OMPI_COMM_WORLD_SIZE": "1"}) is None


def test_settings_from_flags_and_environment():
    from jglocal.distributed import resolve

    s = resolve("node01:1234", 4, 3, environ={})
    assert (s.coordinator, s.num_processes, s.process_id) == ("node01:1234", 4, 3)
    assert s.sources == {"coordinator": "--coordinator", "num_processes": "--num-processes",
                         "process_id": "--process-id"}
    env = {"JAX_COORDINATOR_ADDRESS": "[fe80::1]:99", "JAX_NUM_PROCESSES": "2",
           "JAX_PROCESS_ID": "1"}
    s = resolve(environ=env)
    assert (s.coordinator, s.num_processes, s.process_id) == ("[fe80::1]:99", 2, 1)
    s = resolve(None, None, 0, environ=env)  # a flag wins over the environment
    assert s.process_id == 0 and s.sources["process_id"] == "--process-id"
    # A SLURM step of several tasks: JAX's own detection supplies what is not given.
    s = resolve(environ={"SLURM_STEP_NUM_TASKS": "2"})
    assert s == (None, None, None, {})


@pytest.mark.parametrize("args, env, names", [
    (("127.0.0.1:5000", 2, 2), {}, ["--process-id = 2", "--num-processes = 2"]),
    (("127.0.0.1:5000", 2, -1), {}, ["--process-id = -1"]),
    (("127.0.0.1:5000", 0, 0), {}, ["--num-processes = 0"]),
    (("localhost", 2, 0), {}, ["--coordinator = 'localhost'", "HOST:PORT"]),
    (("host:99999", 2, 0), {}, ["port 99999"]),
    ((None, None, None), {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two",
                          "JAX_PROCESS_ID": "0"}, ["JAX_NUM_PROCESSES = 'two'"]),
    ((None, None, None), {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "2",
                          "JAX_PROCESS_ID": "5"}, ["JAX_PROCESS_ID = 5"]),
    (("h:1", None, 0), {}, ["--num-processes (or JAX_NUM_PROCESSES)"]),
])
def test_bad_settings_are_named(args, env, names):
    from jglocal.distributed import ClusterError, resolve

    with pytest.raises(ClusterError) as err:
        resolve(*args, environ=env)
    for name in names:
        assert name in str(err.value)


def test_entry_points_refuse_bad_settings(tmp_path, capsys, monkeypatch):
    """Both entry points exit 2 naming the setting, before joining anything."""
    import monte_carlo

    from tuning import cli

    for var in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(var, raising=False)
    bad = ["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"]
    assert cli.main(["--out", str(tmp_path / "tg"), "--quiet", *bad]) == 2
    assert "--process-id = 2 is not below --num-processes = 2" in capsys.readouterr().err
    assert not (tmp_path / "tg").exists()
    assert monte_carlo.main(["--out", str(tmp_path / "mc"), "--quick",
                             "--coordinator", "127.0.0.1", "--num-processes", "2",
                             "--process-id", "0"]) == 2
    assert "--coordinator = '127.0.0.1' is not HOST:PORT" in capsys.readouterr().err
    assert not (tmp_path / "mc").exists()


# ------------------------------------------------------------- several CPU devices, one pool
def test_configure_widens_the_cpu_pool_for_several_devices(monkeypatch):
    """With N forced CPU devices, runtime.configure sizes the XLA CPU pool to the usable cores
    plus N (PJRT_NPROC), so that N devices' batched LAPACK kernels cannot take every pool
    thread while waiting for their own tasks (D18); a user's setting is kept, and one device
    keeps XLA's default."""
    from jglocal import runtime

    cores = len(os.sched_getaffinity(0))
    monkeypatch.setenv(runtime.CPU_POOL_ENV, "")  # restored (to unset) after the test
    for flags, preset, expected in (
            ("--xla_force_host_platform_device_count=3", None, str(cores + 3)),
            ("--foo --xla_force_host_platform_device_count=2", "7", "7"),
            ("", None, None), ("--xla_force_host_platform_device_count=1", None, None)):
        monkeypatch.setenv("XLA_FLAGS", flags)
        if preset is None:
            monkeypatch.delenv(runtime.CPU_POOL_ENV, raising=False)
        else:
            monkeypatch.setenv(runtime.CPU_POOL_ENV, preset)
        runtime.configure()
        assert os.environ.get(runtime.CPU_POOL_ENV) == expected, flags
        assert runtime.CPU_SCHEDULER_FLAG in os.environ["XLA_FLAGS"]
    assert runtime.cpu_devices_requested("--xla_force_host_platform_device_count=4 -x") == 4
    assert runtime.cpu_devices_requested("--xla_force_host_platform_device_count=oops") == 1


def _devices_in_a_fresh_process(code: str, xla_flags: str = "") -> list[str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("XLA_FLAGS", "PJRT_NPROC", "JAX_NUM_CPU_DEVICES")}
    env.update(JAX_PLATFORMS="cpu", **({"XLA_FLAGS": xla_flags} if xla_flags else {}))
    out = subprocess.run([sys.executable, "-c", "import os\nfrom jglocal import runtime\n"
                          + code + "\nimport jax\nprint(len(jax.devices()), "
                          "os.environ.get('PJRT_NPROC'))"],
                         env=env, capture_output=True, text=True, timeout=120, check=True)
    return out.stdout.split()


def test_configure_splits_the_cpu_into_one_device_per_core():
    """runtime.configure(cpu_devices=...) in a process whose backend has not started: "auto"
    gives one device per usable core (and the widened pool of D18), a count in XLA_FLAGS is the
    user's and wins over "auto", an integer is taken as given (over XLA_FLAGS too, as JAX
    itself does), and no argument leaves one device."""
    cores = len(os.sched_getaffinity(0))
    pool = str(2 * cores) if cores > 1 else "None"
    assert _devices_in_a_fresh_process("runtime.configure(cpu_devices='auto')") == [
        str(cores), pool]
    assert _devices_in_a_fresh_process("runtime.configure()") == ["1", "None"]
    forced = "--xla_force_host_platform_device_count=3"
    assert _devices_in_a_fresh_process("runtime.configure(cpu_devices='auto')", forced) == [
        "3", str(cores + 3)]
    assert _devices_in_a_fresh_process("runtime.configure(cpu_devices=1)", forced) == [
        "1", "None"]


def test_cpu_device_settings_are_checked():
    """In a session whose backend has started, "auto" keeps its devices (a CLI's main() called
    from a notebook or a test), the same count is accepted, another count is an error that says
    why; the command-line value is "auto" or a positive integer."""
    import jax

    from jglocal import runtime

    have = len(jax.devices("cpu"))
    runtime.configure(cpu_devices="auto")
    runtime.configure(cpu_devices=have)
    assert len(jax.devices("cpu")) == have
    with pytest.raises(RuntimeError, match=f"cpu_devices = {have + 1} asked for after JAX's "
                       f"CPU backend started with {have} device"):
        runtime.configure(cpu_devices=have + 1)
    with pytest.raises(ValueError, match="cpu_devices must be 'auto' or a positive integer"):
        runtime.configure(cpu_devices=0)
    assert runtime.parse_cpu_devices("auto") == "auto"
    assert runtime.parse_cpu_devices("3") == 3
    for bad in ("0", "-2", "two", ""):
        with pytest.raises(ValueError, match="'auto' or a positive integer"):
            runtime.parse_cpu_devices(bad)


def test_training_scenarios_use_the_largest_device_count_that_divides_them():
    """The tuner shards its training batch over every device when their number divides it,
    else (one process) over the first k, k the largest divisor of the count not above the
    device count."""
    from tuning.scenarios import training_devices

    devices = [f"d{i}" for i in range(4)]
    for count, used in ((32, 4), (30, 3), (33, 3), (31, 1), (2, 2), (4, 4), (6, 3)):
        assert training_devices(count, devices) == devices[:used], count
    assert training_devices(33, devices[:2]) == devices[:1]
    assert training_devices(5, devices[:1]) == devices[:1]


MESH_RUN = """
import json
from jglocal import runtime
runtime.configure()
import jax
import numpy as np
from jglocal import closed_loop as cl, distributed, params, trajectory as tr, vehicle as vh

chassis = params.default_vehicle()
roads = [vh.uniform_road(s, chassis) for s in
         ("dry_concrete", "ice", ("dry_concrete", "ice", "ice", "dry_concrete"))]
batch = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *roads)
ctrl = cl.make_controller(params.vehicle_weights(), vh.uniform_road("dry_concrete", chassis))
traj = tr.time_scaled(tr.maneuver("diagonal"), 0.1)
mesh = distributed.scenario_mesh()
out = {"devices": len(jax.devices())}
# The unsharded reference of both kinds runs one program (beliefs batched): "ctrl", no
# beliefs, is every scenario believing ctrl.belief, given here as a batch of that belief.
nominal = jax.tree_util.tree_map(lambda a: np.stack([np.asarray(a)] * 3), ctrl.belief)
for belief in ("road", "ctrl"):  # beliefs batched like the roads, or none (ctrl.belief)
    kw = {"belief_is_road": belief == "road", "chunk_size": 2}  # 3 roads: padded chunks
    one, s1 = cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl, chunk_size=2,
                               beliefs=batch if belief == "road" else nominal)
    seconds = cl.compile_many(vh.rest_state(), traj, chassis, batch, ctrl, mesh=mesh, **kw)
    done = []
    split, s2 = cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl, mesh=mesh,
                                 progress=lambda d, t: done.append((d, t)), **kw)
    out[belief] = {"one": [np.asarray(x).tolist() for x in one], "split": [
        np.asarray(x).tolist() for x in split], "status": [s1.tolist(), s2.tolist()],
        "compile_s": seconds, "progress": done}
out["programs"] = len(cl._SHARDED)
out["reference_programs"] = cl._many._cache_size()
print(json.dumps(out))
"""


def test_simulate_many_on_a_mesh_equals_one_device():
    """``closed_loop.simulate_many(..., mesh=...)`` (the Monte Carlo's and the vehicle tuner's
    held-out evaluation's sharded path) on 2 forced CPU devices of a fresh process: each
    scenario's metrics are the unsharded run's up to rounding, with batched beliefs and
    without (against the unsharded run given ctrl.belief as each scenario's belief: one
    reference program for both), for a batch that does not divide into the devices' chunks
    (3 roads, chunks of 2 rounded up to the mesh); one sharded program per belief kind,
    progress per chunk."""
    env = {k: v for k, v in os.environ.items() if k not in ("PJRT_NPROC", "JAX_NUM_CPU_DEVICES")}
    flags = " ".join(f for f in env.get("XLA_FLAGS", "").split()
                     if not f.startswith("--xla_force_host_platform_device_count"))
    env.update(JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"{flags} --xla_force_host_platform_device_count=2".strip())
    proc = subprocess.run([sys.executable, "-c", MESH_RUN], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2 and out["programs"] == 2 and out["reference_programs"] == 1
    for belief in ("road", "ctrl"):
        run = out[belief]
        assert run["status"][0] == run["status"][1] == [0, 0, 0]
        assert run["compile_s"] > 0 and run["progress"] == [[2, 3], [3, 3]]
        for a, b in zip(run["split"], run["one"], strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-15)
    # the batched belief (each road's own) and ctrl's dry belief differ on ice: the check
    # compares runs that are not all the same
    assert not np.allclose(out["road"]["one"], out["ctrl"]["one"], rtol=1e-6)


@pytest.mark.heavy
def test_two_cpu_devices_finish_a_large_sharded_batch(tmp_path):
    """The hang D18 records: a Monte Carlo of 512 scenarios sharded over 2 CPU devices of one
    process (256 each: the time step's batched LAPACK kernels run on the pool) never returned on a
    2-core machine with XLA's default pool; the entry point's runtime.configure widens it. The
    run must finish and report its 2 devices; the process group is killed on every path."""
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split()
             if not f.startswith("--xla_force_host_platform_device_count")]
    env = {k: v for k, v in os.environ.items() if k != "PJRT_NPROC"}
    env.update(XLA_FLAGS=" ".join([*flags, "--xla_force_host_platform_device_count=2"]),
               JAX_PLATFORMS="cpu", MPLBACKEND="Agg")
    argv = [sys.executable, str(ROOT / "experiments" / "monte_carlo.py"), "--out",
            str(tmp_path / "mc"), "--count", "512", "--chunk", "512", "--time-scale", "0.3",
            "--belief", "true"]
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        output, _ = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        _kill([proc])
        output, _ = proc.communicate()
        pytest.fail(f"the 2-device Monte Carlo did not finish in 240 s:\n{output[-3000:]}")
    finally:
        _kill([proc])
    assert proc.returncode == 0, output[-3000:]
    assert "512 scenarios, sharded over 2 devices" in output


if __name__ == "__main__":
    if len(sys.argv) != 5 or sys.argv[1] != "worker":
        sys.exit("usage: test_distributed.py worker HOST:PORT PROCESS_ID OUT")
    sys.exit(worker(sys.argv[2], int(sys.argv[3]), Path(sys.argv[4])))

