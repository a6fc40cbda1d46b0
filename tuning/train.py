"""The tuning loop: an optax-shaped ``TrainState``, a pure jitted ``step``, and :func:`fit`.

``step(state, scenarios)`` computes one ``value_and_grad`` of the aggregated objective over
the whole scenario batch, clips the gradient, applies the optimizer and returns metrics as
aux outputs. Non-finite losses or gradients are skipped and counted, never applied
(``optax.apply_if_finite``). :func:`fit` runs steps with checkpoints written atomically
(temporary file, then rename), early stopping on a plateau, a progress line and clean handling
of Ctrl-C (a checkpoint is written, then :class:`Interrupted` is raised). Resuming from a
checkpoint restores the exact state, so a resumed run reproduces the uninterrupted one.

Scaling: when more than one JAX device is visible the scenario batch is sharded along its
leading axis over a 1-D mesh (``jax.sharding``); parameters are replicated, XLA inserts the
reductions, and the result equals the single-device run (up to summation order).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import jglocal
from jglocal.friction import Scenario
from jglocal.params import Plant
from tuning.config import (
    OptimizerConfig,
    TunerConfig,
    config_from_dict,
    dumps_toml,
    initial_weights,
)
from tuning.objective import ObjectiveAux, objective
from tuning.parametrize import TunableParams, WeightSpec, init_params, to_weights
from tuning.scenarios import static_load, training_scenarios

__all__ = [
    "TrainState",
    "StepMetrics",
    "Interrupted",
    "FitResult",
    "make_optimizer",
    "init_state",
    "make_step",
    "shard_scenarios",
    "fit",
    "HISTORY_FIELDS",
]

CHECKPOINT = "checkpoint.npz"


class TrainState(NamedTuple):
    """params: current parameters; opt_state: optax state; step: optimizer steps taken
    (skipped ones included); skipped: steps whose loss or gradient was not finite."""

    params: TunableParams
    opt_state: Any
    step: jax.Array
    skipped: jax.Array


class StepMetrics(NamedTuple):
    """Aux outputs of one step: loss, objective summaries (:class:`ObjectiveAux`, or
    :class:`tuning.vehicle_objective.VehicleAux` for the vehicle objective), gradient norm,
    finiteness."""

    loss: jax.Array
    aux: ObjectiveAux
    grad_norm: jax.Array
    finite: jax.Array


class Interrupted(Exception):  # noqa: N818 (reads as what happened)
    """Raised by :func:`fit` after Ctrl-C, once the checkpoint and history are on disk."""

    def __init__(self, result: FitResult):
        super().__init__(f"interrupted at step {result.steps_done}; checkpoint written")
        self.result = result


def make_optimizer(cfg: OptimizerConfig, total_steps: int) -> optax.GradientTransformation:
    """``apply_if_finite(chain(clip_by_global_norm, <optimizer>(schedule)))``."""
    lr = cfg.learning_rate
    if cfg.schedule == "constant":
        schedule = optax.constant_schedule(lr)
    elif cfg.schedule == "cosine":
        schedule = optax.cosine_decay_schedule(lr, max(total_steps, 1), alpha=0.05)
    else:
        warmup = min(cfg.warmup_steps, max(total_steps - 1, 0))
        schedule = optax.warmup_cosine_decay_schedule(
            lr * 0.1, lr, warmup, max(total_steps, warmup + 1), end_value=lr * 0.05
        )
    base = {"adam": optax.adam, "adamw": optax.adamw, "sgd": optax.sgd}[cfg.name](schedule)
    chain = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), base)
    return optax.apply_if_finite(chain, max_consecutive_errors=10**9)


def init_state(params: TunableParams, optimizer: optax.GradientTransformation) -> TrainState:
    return TrainState(params=params, opt_state=optimizer.init(params),
                      step=jnp.asarray(0, jnp.int32), skipped=jnp.asarray(0, jnp.int32))


def make_step(nominal: Plant, spec: WeightSpec, cfg: TunerConfig,
              optimizer: optax.GradientTransformation) -> Callable:
    """The jitted ``step(state, scenarios) -> (state, StepMetrics)``. It compiles once per
    scenario-batch shape."""
    ocfg = cfg.objective
    if cfg.objective_kind == "vehicle":
        from tuning.vehicle_objective import vehicle_objective, vehicle_setup

        vsetup = vehicle_setup(cfg)

        def loss_fn(params, scenarios):
            return vehicle_objective(params, scenarios, nominal, spec, cfg, vsetup)
    else:
        def loss_fn(params, scenarios):
            return objective(params, scenarios, nominal, spec, ocfg)

    def step(state: TrainState, scenarios: Scenario):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, scenarios)
        finite = jnp.isfinite(loss) & jnp.all(jnp.asarray(
            [jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)]))
        # A NaN loss with finite gradients must not be applied either: poison the gradient.
        grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, jnp.nan), grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1,
                               skipped=state.skipped + (~finite).astype(jnp.int32))
        metrics = StepMetrics(loss=loss, aux=aux, grad_norm=optax.tree.norm(grads),
                              finite=finite)
        return new_state, metrics

    return jax.jit(step)


def shard_scenarios(scenarios: Scenario, devices=None) -> Scenario:
    """Place the scenario batch across ``devices`` (all by default) along its leading axis."""
    devices = jax.devices() if devices is None else devices
    count = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    if len(devices) == 1:
        return scenarios
    if count % len(devices):
        raise ValueError(f"scenarios.count = {count} must be a multiple of the number of "
                         f"devices ({len(devices)}) to shard the scenario batch")
    mesh = Mesh(np.asarray(devices), ("scenarios",))
    sharding = NamedSharding(mesh, PartitionSpec("scenarios"))
    return jax.device_put(scenarios, sharding)


#: history.csv columns of the section5 objective (the vehicle objective has its own aux fields).
HISTORY_FIELDS = ("step", "loss", "best_loss", "rise_ms", "overshoot_pct", "worst_overshoot_pct",
                  "settling_ms", "peak_torque", "margin", "hard", "failed", "grad_norm",
                  "finite", "elapsed_s")


class FitResult(NamedTuple):
    """Outcome of :func:`fit`. ``best_params`` have the lowest training loss seen."""

    config: TunerConfig
    spec: WeightSpec
    initial_params: TunableParams
    params: TunableParams
    best_params: TunableParams
    best_loss: float
    history: list[dict]
    steps_done: int
    skipped: int
    stopped_early: bool
    compile_s: float
    run_s: float


# ------------------------------------------------------------------------------- checkpoints
def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates 0600 files; give outputs the usual umask-based permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a reader sees the old or the new file, whole)."""
    _atomic_write_bytes(Path(path), text.encode())


def save_checkpoint(directory: Path, state: TrainState, best_params: TunableParams,
                    meta: dict) -> Path:
    """Atomically write ``directory/checkpoint.npz`` (state leaves, best params, metadata)."""
    import io

    arrays = {f"state_{k}": np.asarray(x) for k, x in
              enumerate(jax.tree_util.tree_leaves(state))}
    arrays.update({f"best_{k}": np.asarray(x) for k, x in
                   enumerate(jax.tree_util.tree_leaves(best_params))})
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path = Path(directory) / CHECKPOINT
    _atomic_write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(directory: Path, like_state: TrainState, like_params: TunableParams):
    """Restore ``(state, best_params, meta)`` saved by :func:`save_checkpoint`."""
    path = Path(directory) / CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint to resume from: {path}")
    with np.load(path) as data:
        meta = json.loads(bytes(data["meta"]).decode())
        s_leaves, s_def = jax.tree_util.tree_flatten(like_state)
        b_leaves, b_def = jax.tree_util.tree_flatten(like_params)
        state = jax.tree_util.tree_unflatten(
            s_def, [jnp.asarray(data[f"state_{k}"], dtype=jnp.asarray(x).dtype)
                    for k, x in enumerate(s_leaves)])
        best = jax.tree_util.tree_unflatten(
            b_def, [jnp.asarray(data[f"best_{k}"]) for k in range(len(b_leaves))])
    return state, best, meta


def read_checkpoint_config(directory: Path) -> TunerConfig:
    """The config a checkpoint was written with (resume runs with it)."""
    import tomllib

    with np.load(Path(directory) / CHECKPOINT) as data:
        meta = json.loads(bytes(data["meta"]).decode())
    return config_from_dict(tomllib.loads(meta["config_toml"]))


# ---------------------------------------------------------------------------------- the loop
class Progress:
    """One status line: step, loss, best loss, a metric summary, rate and ETA (stderr)."""

    def __init__(self, total: int, enabled: bool, stream=None, every_s: float = 0.5):
        self.total, self.enabled = total, enabled
        self.stream = stream or sys.stderr
        self.every_s = every_s
        self.last = 0.0
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, row: dict, rate: float, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self.last < self.every_s:
            return
        self.last = now
        left = self.total - row["step"]
        eta = left / rate if rate > 0 else float("nan")
        if "rise_ms" in row:
            summary = (f"rise {row['rise_ms']:.2f} ms OS {row['overshoot_pct']:.1f}% (worst "
                       f"{row['worst_overshoot_pct']:.0f}%) margin {row['margin']:.1f}/s")
        else:
            summary = (f"path {row['path_mm']:.1f} mm (worst {row['worst_path_mm']:.0f}) "
                       f"heading {row['heading_mrad']:.1f} mrad slip/peak "
                       f"{row['slip_ratio']:.2f} T {row['rms_torque']:.2f} N m dt*rho "
                       f"{row['step_ratio']:.2f}")
        line = (f"step {row['step']:5d}/{self.total} loss {row['loss']:.4g} best "
                f"{row['best_loss']:.4g} | {summary} | {rate:.2f} step/s ETA {eta:4.0f} s")
        if self.tty:
            self.stream.write("\r" + line.ljust(120))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _row(step: int, metrics: StepMetrics, best: float, elapsed: float) -> dict:
    """One history row: step, losses, every aux field (in its order), gradient norm,
    finiteness and elapsed time (the keys are the history.csv columns)."""
    aux = {k: (int(v) if k == "failed" else float(v)) for k, v in metrics.aux._asdict().items()}
    return {
        "step": step, "loss": float(metrics.loss), "best_loss": best, **aux,
        "grad_norm": float(metrics.grad_norm), "finite": bool(metrics.finite),
        "elapsed_s": elapsed,
    }


def setup(cfg: TunerConfig, nominal: Plant | None = None):
    """Everything a run derives from its config: nominal plant, spec, initial parameters,
    training scenarios (sharded over the visible devices) and the optimizer."""
    nominal = jglocal.default_plant() if nominal is None else nominal
    spec = WeightSpec(sharing=cfg.weights.sharing, q_form=cfg.weights.q_form,
                      num_wheels=nominal.num_wheels)
    params0 = init_params(initial_weights(cfg), spec)
    scenarios = shard_scenarios(training_scenarios(cfg.scenarios, cfg.seed, static_load(nominal)))
    optimizer = make_optimizer(cfg.optimizer, cfg.steps)
    return nominal, spec, params0, scenarios, optimizer


def fit(
    cfg: TunerConfig,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, TrainState, dict], None] | None = None,
    nominal: Plant | None = None,
) -> FitResult:
    """Run the tuner. With ``out_dir``, checkpoints (every ``cfg.checkpoint_every`` steps, at
    the end and on Ctrl-C) and ``history.csv`` go there; ``resume=True`` continues from its
    checkpoint. ``callback(step, state, row)`` runs after each step (it may raise
    ``KeyboardInterrupt``, which is handled exactly like Ctrl-C)."""
    out = Path(out_dir) if out_dir is not None else None
    nominal, spec, params0, scenarios, optimizer = setup(cfg, nominal)
    step_fn = make_step(nominal, spec, cfg, optimizer)
    state = init_state(params0, optimizer)
    best_params, best_loss, since_best, history = params0, math.inf, 0, []
    if resume:
        if out is None:
            raise ValueError("resume needs out_dir")
        state, best_params, meta = load_checkpoint(out, state, params0)
        best_loss, since_best, history = meta["best_loss"], meta["since_best"], meta["history"]
    start_step = int(state.step)
    bar = Progress(cfg.steps, progress)
    stopped_early = False
    compile_s = 0.0
    t_start = time.perf_counter()
    elapsed0 = history[-1]["elapsed_s"] if history else 0.0

    def meta():
        return {"best_loss": best_loss, "since_best": since_best, "history": history,
                "config_toml": dumps_toml(cfg), "versions": versions()}

    def checkpoint():
        if out is not None:
            save_checkpoint(out, state, best_params, meta())
            write_history(out / "history.csv", history)

    try:
        with _deferred_sigint() as sigint:
            for k in range(start_step, cfg.steps):
                t0 = time.perf_counter()
                new_state, metrics = step_fn(state, scenarios)
                metrics = jax.device_get(metrics)  # blocks until the step is done
                if k == start_step:
                    compile_s = time.perf_counter() - t0
                loss = float(metrics.loss)
                tolerance = cfg.optimizer.min_delta * abs(
                    best_loss if math.isfinite(best_loss) else loss)
                improved = bool(metrics.finite) and loss < best_loss - tolerance
                # Commit the step in plain assignments (no blocking call in between), so that a
                # Ctrl-C leaves state, best and history consistent with each other. The step's
                # loss belongs to the parameters *before* its update.
                if improved:
                    best_loss, best_params, since_best = loss, state.params, 0
                else:
                    since_best += 1
                state = new_state
                row = _row(k + 1, metrics, best_loss, elapsed0 + time.perf_counter() - t_start)
                history.append(row)
                done = k + 1 - start_step
                busy = max(time.perf_counter() - t_start - compile_s, 1e-9)
                rate = done / busy if done > 1 else 0
                bar.update(row, rate, force=(k + 1 == cfg.steps))
                if callback is not None:
                    callback(k + 1, state, row)
                if out is not None and (k + 1) % cfg.checkpoint_every == 0:
                    checkpoint()
                if since_best >= cfg.optimizer.patience:
                    stopped_early = True
                    break
                if sigint.requested:  # Ctrl-C during the step: stop here, consistently
                    raise KeyboardInterrupt
    except KeyboardInterrupt:
        bar.close()
        checkpoint()
        raise Interrupted(_result(cfg, spec, params0, state, best_params, best_loss, history,
                                  stopped_early, compile_s, t_start)) from None
    bar.close()
    checkpoint()
    return _result(cfg, spec, params0, state, best_params, best_loss, history, stopped_early,
                   compile_s, t_start)


class _SigintFlag:
    requested = False


@contextlib.contextmanager
def _deferred_sigint():
    """Ctrl-C (SIGINT) sets a flag that the loop reads after each step, instead of raising
    wherever the interpreter happens to be: a KeyboardInterrupt raised inside a finalizer or a
    library callback can be swallowed ("Exception ignored in ..."), and one raised between the
    loop's assignments would tear them. A second Ctrl-C raises at once (a step that hangs can
    still be stopped). Outside the main thread nothing is installed."""
    flag = _SigintFlag()
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def handler(signum, frame):
        if flag.requested:
            raise KeyboardInterrupt
        flag.requested = True

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGINT, previous)


def _result(cfg, spec, params0, state, best_params, best_loss, history, stopped_early,
            compile_s, t_start) -> FitResult:
    return FitResult(
        config=cfg, spec=spec, initial_params=params0, params=state.params,
        best_params=best_params, best_loss=best_loss, history=history,
        steps_done=int(state.step), skipped=int(state.skipped), stopped_early=stopped_early,
        compile_s=compile_s, run_s=time.perf_counter() - t_start,
    )


def write_history(path: Path, history: list[dict]) -> None:
    """``history.csv``, written atomically."""
    fields = list(history[0]) if history else list(HISTORY_FIELDS)
    lines = [",".join(fields)]
    for row in history:
        lines.append(",".join(str(row[f]) for f in fields))
    atomic_write_text(path, "\n".join(lines) + "\n")


def versions() -> dict:
    import matplotlib

    return {"jglocal": jglocal.__version__, "jax": jax.__version__, "numpy": np.__version__,
            "optax": optax.__version__, "matplotlib": matplotlib.__version__,
            "python": sys.version.split()[0]}


def tuned_weights(result: FitResult):
    """The best weights found, as :class:`jglocal.params.Weights`."""
    return to_weights(result.best_params, result.spec)
