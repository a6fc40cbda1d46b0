"""The tuning loop: an optax-shaped ``TrainState``, a pure jitted ``step``, and :func:`fit`.

``step(state, scenarios)`` computes one ``value_and_grad`` of the objective's aggregated loss
(:attr:`tuning.objectives.Objective.loss`) over the whole scenario batch, clips the gradient,
applies the optimizer and returns metrics as aux outputs. Non-finite losses or gradients are
skipped and counted, never applied (``optax.apply_if_finite``); the vehicle objective drops a
single scenario's non-finite or exploding gradient before that (``gradient_guard``, D15), so
such a scenario does not skip the step. :func:`fit` runs steps with
checkpoints written atomically (:mod:`tuning.io`), early stopping on a plateau, a progress line
and clean handling of Ctrl-C (a checkpoint is written, then :class:`Interrupted` is raised).
Resuming from a checkpoint restores the exact state, so a resumed run reproduces the
uninterrupted one. Nothing here depends on which objective is tuned.

Scaling: when more than one JAX device is visible the scenario batch is sharded along its
leading axis over a 1-D mesh (:func:`tuning.scenarios.shard_scenarios`); parameters are
replicated, XLA inserts the reductions, and the result equals the single-device run (up to
summation order). On a cluster (``jax.distributed``, docs/design.md#D18) the mesh spans every
device of every process; every process runs :func:`fit` on the same config, the parameters
stay replicated, results come back to every process whole (:func:`jglocal.distributed.to_host`)
and only process 0 writes checkpoints and history (which a single process can resume).
"""

from __future__ import annotations

import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jglocal import distributed
from jglocal.friction import Scenario
from tuning import requirements as req
from tuning.config import OptimizerConfig, TunerConfig, dumps_toml
from tuning.io import CHECKPOINT, load_checkpoint, save_checkpoint, versions, write_history
from tuning.objectives import Objective, build
from tuning.parametrize import TunableParams, WeightSpec, to_weights

__all__ = [
    "TrainState",
    "StepMetrics",
    "Interrupted",
    "FitResult",
    "make_optimizer",
    "init_state",
    "make_step",
    "fit",
    "training_bounds",
    "start_params",
    "tuned_weights",
]


class TrainState(NamedTuple):
    """params: current parameters; opt_state: optax state; step: optimizer steps taken
    (skipped ones included); skipped: steps whose loss or gradient was not finite; bounds:
    ``[R]`` the requirements' bounds in training (data: the no-regret ones are measured at the
    start; ``inf`` switches a goal off)."""

    params: TunableParams
    opt_state: Any
    step: jax.Array
    skipped: jax.Array
    bounds: jax.Array


class StepMetrics(NamedTuple):
    """Aux outputs of one step: loss, the objective's summaries (its aux NamedTuple), the
    requirements' values ``[R]`` at the parameters before the update, gradient norm,
    finiteness."""

    loss: jax.Array
    aux: Any
    values: jax.Array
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


def init_state(params: TunableParams, optimizer: optax.GradientTransformation,
               bounds=()) -> TrainState:
    return TrainState(params=params, opt_state=optimizer.init(params),
                      step=jnp.asarray(0, jnp.int32), skipped=jnp.asarray(0, jnp.int32),
                      bounds=jnp.asarray(bounds, dtype=float).reshape(-1))


def make_step(objective: Objective, optimizer: optax.GradientTransformation):
    """The jitted ``step(state, scenarios) -> (state, StepMetrics)`` of ``objective`` (with
    its ``compiler_options``). It compiles once per scenario-batch shape."""
    loss_fn = objective.loss

    def step(state: TrainState, scenarios: Scenario):
        (loss, (aux, values)), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            state.params, scenarios, state.bounds)
        finite = jnp.isfinite(loss) & jnp.all(jnp.asarray(
            [jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(grads)]))
        # A NaN loss with finite gradients must not be applied either: poison the gradient.
        grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, jnp.nan), grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = TrainState(params=params, opt_state=opt_state, step=state.step + 1,
                               skipped=state.skipped + (~finite).astype(jnp.int32),
                               bounds=state.bounds)
        metrics = StepMetrics(loss=loss, aux=aux, values=values,
                              grad_norm=optax.tree.norm(grads), finite=finite)
        return new_state, metrics

    return jax.jit(step, compiler_options=objective.compiler_options)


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
    #: ``(training loss, parameters)``: every start's best (by loss), then the parameters every
    #: ``checkpoint_every`` steps (by loss): the candidates the verdict may fall back on.
    candidates: tuple = ()
    #: The requirements' bounds in training (``[R]``; measured for the no-regret default).
    bounds: tuple = ()


# ---------------------------------------------------------------------------------- the loop
class Progress:
    """One status line: step, loss, best loss, a metric summary, rate and ETA (stderr)."""

    def __init__(self, total: int, enabled: bool, summary: Callable[[dict], str] = lambda r: "",
                 stream=None, every_s: float = 0.5):
        self.total, self.enabled, self.summary = total, enabled, summary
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
        eta = f"{left / rate:4.0f} s" if rate > 0 else "   -"  # unknown until measured
        summary = self.summary(row)
        line = (f"step {row['step']:5d}/{self.total} loss {row['loss']:.4g} best "
                f"{row['best_loss']:.4g} | {summary} | {rate:.2f} step/s ETA {eta}")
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


def fit(
    cfg: TunerConfig,
    objective: Objective | None = None,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    callback: Callable[[int, TrainState, dict], None] | None = None,
) -> FitResult:
    """Run the tuner on ``objective`` (default: :func:`tuning.objectives.build` of ``cfg``,
    whose ``objective_kind`` picks it). With ``out_dir``, checkpoints (every
    ``cfg.checkpoint_every`` steps, at the end and on Ctrl-C) and ``history.csv`` go there;
    ``resume=True`` continues from its checkpoint. ``callback(step, state, row)`` runs after
    each step (it may raise ``KeyboardInterrupt``, which is handled exactly like Ctrl-C).

    Requirements: their bounds ride in the state (:class:`TrainState`). Without
    ``[[requirements]]`` (the no-regret default) they are measured first, with one call of the
    compiled step at the initial weights and every goal off: "no worse than the start" in the
    training objective's own terms (surrogates on the training scenarios).

    ``cfg.starts > 1`` runs that many starts one after the other (each with its own checkpoint
    in ``out_dir/start<k>``; ``resume`` continues each where it stopped) and returns the one
    with the lowest best loss; ``FitResult.candidates`` holds every start's best parameters."""
    objective = build(cfg) if objective is None else objective
    if objective.problem.config != cfg:
        raise ValueError("fit: the objective was built from another config than cfg")
    out = Path(out_dir) if out_dir is not None else None
    if resume and out is None:
        raise ValueError("resume needs out_dir")
    problem = objective.problem
    optimizer = make_optimizer(cfg.optimizer, cfg.steps)
    step_fn = make_step(objective, optimizer)
    t0 = time.perf_counter()
    bounds, measured = training_bounds(problem, step_fn, optimizer)
    first_call_s = time.perf_counter() - t0 if measured else 0.0
    results = []
    for k in range(cfg.starts):
        start_dir = out if (out is None or cfg.starts == 1) else out / f"start{k}"
        r = _fit_one(cfg, objective, step_fn, optimizer, start_params(problem, k), bounds,
                     start_dir, resume=resume and (start_dir / CHECKPOINT).exists(),
                     progress=progress, callback=callback)
        results.append(r)
    best = min(results, key=lambda r: r.best_loss if math.isfinite(r.best_loss) else math.inf)
    # Every start's best and its trail (parameters every checkpoint_every steps): the verdict
    # falls back on them, by training loss, when the best breaks a guarded metric.
    candidates = tuple(sorted(((r.best_loss, r.best_params) for r in results), key=_loss_key)
                       + sorted((c for r in results for c in r.candidates), key=_loss_key))
    if out is not None and cfg.starts > 1 and distributed.is_main():
        write_history(out / "history.csv", best.history)
    return best._replace(initial_params=problem.initial_params, candidates=candidates,
                         bounds=tuple(float(b) for b in bounds),
                         compile_s=results[0].compile_s + first_call_s,
                         run_s=sum(r.run_s for r in results) + first_call_s)


def _loss_key(candidate) -> float:
    return candidate[0] if math.isfinite(candidate[0]) else math.inf


def training_bounds(problem, step_fn, optimizer) -> tuple[np.ndarray, bool]:
    """``([R] bounds, measured)``: the requirements' bounds in training. User requirements
    give theirs; the no-regret template's are the values at the initial weights (one call of
    ``step_fn`` with every goal off), with the peak torque at the robot's limit or above."""
    reqs = problem.requirements
    if not problem.no_regret:
        return np.array([r.bound for r in reqs], dtype=float), False
    probe = _beside(init_state(problem.initial_params, optimizer, np.full(len(reqs), np.inf)),
                    problem.training)
    _, metrics = step_fn(probe, problem.training)
    values = np.asarray(distributed.to_host(metrics.values), dtype=float)
    torque_limit = float(problem.config.robot.torque_limit)
    margin = float(problem.config.objective.guard_margin)
    bounds = req.no_regret_bounds(reqs, values, torque_limit, margin)
    return np.where(np.isfinite(bounds), bounds, np.inf), True  # not measurable: no guard


def start_params(problem, k: int) -> TunableParams:
    """Start ``k`` of a multi-start run: the initial weights for ``k = 0``, else seeded uniform
    perturbations of every log-weight by up to ``+- cfg.start_spread``."""
    params0 = problem.initial_params
    if k == 0:
        return params0
    cfg = problem.config
    leaves, treedef = jax.tree_util.tree_flatten(params0)
    keys = jax.random.split(jax.random.PRNGKey(cfg.seed * 7919 + k), len(leaves))
    moved = [x + cfg.start_spread * jax.random.uniform(key, jnp.shape(x), minval=-1.0,
                                                       maxval=1.0, dtype=jnp.asarray(x).dtype)
             for x, key in zip(leaves, keys, strict=True)]
    return jax.tree_util.tree_unflatten(treedef, moved)


def _fit_one(cfg, objective, step_fn, optimizer, params0, bounds, out, *, resume, progress,
             callback) -> FitResult:
    """One start of :func:`fit` (the loop; checkpoints in ``out``)."""
    spec, scenarios = objective.problem.spec, objective.problem.training
    state = _beside(init_state(params0, optimizer, bounds), scenarios)
    best_params, best_loss, since_best, history = params0, math.inf, 0, []
    fields = ("step", "loss", "best_loss", *objective.aux_fields, "grad_norm", "finite",
              "elapsed_s")
    trail = []  # (training loss, parameters) every checkpoint_every steps
    stopped_before = False
    if resume:
        state, best_params, meta = load_checkpoint(out, state, params0)
        state = _beside(state, scenarios)
        best_loss, since_best, history = meta["best_loss"], meta["since_best"], meta["history"]
        stopped_before = bool(meta.get("stopped_early"))
        treedef = jax.tree_util.tree_structure(params0)
        trail = [(loss, jax.tree_util.tree_unflatten(treedef, [jnp.asarray(x) for x in leaves]))
                 for loss, leaves in meta.get("trail", [])]
    # A start that stopped on a plateau stays stopped when its run is resumed.
    start_step = cfg.steps if stopped_before else int(state.step)
    bar = Progress(cfg.steps, progress, objective.progress)
    stopped_early = stopped_before
    compile_s = 0.0
    t_start = time.perf_counter()
    elapsed0 = history[-1]["elapsed_s"] if history else 0.0

    def meta():
        return {"best_loss": best_loss, "since_best": since_best, "history": history,
                "config_toml": dumps_toml(cfg), "versions": versions(),
                "stopped_early": stopped_early,
                "trail": [(loss, [np.asarray(x).tolist() for x in jax.tree_util.tree_leaves(p)])
                          for loss, p in trail]}

    def checkpoint():
        if out is None:
            return
        # Every process takes the snapshot (a collective where a leaf is sharded); process 0
        # writes it, as host numpy a single process can resume from.
        snapshot, best = distributed.to_host((state, best_params))
        if distributed.is_main():
            save_checkpoint(out, snapshot, best, meta())
            write_history(out / "history.csv", history, fields)

    try:
        with _deferred_sigint() as sigint:
            for k in range(start_step, cfg.steps):
                t0 = time.perf_counter()
                new_state, metrics = step_fn(state, scenarios)
                metrics = distributed.to_host(metrics)  # blocks until the step is done
                if k == start_step:
                    compile_s = time.perf_counter() - t0
                loss = float(metrics.loss)
                tolerance = cfg.optimizer.min_delta * abs(
                    best_loss if math.isfinite(best_loss) else loss)
                # The best loss is the lowest finite one seen (never above the current loss);
                # only an improvement by more than min_delta resets the plateau counter.
                lower = bool(metrics.finite) and loss < best_loss
                improved = lower and loss < best_loss - tolerance
                # Commit the step in plain assignments (no blocking call in between), so that a
                # Ctrl-C leaves state, best and history consistent with each other. The step's
                # loss belongs to the parameters *before* its update.
                since_best = 0 if improved else since_best + 1
                if lower:
                    best_loss, best_params = loss, state.params
                if bool(metrics.finite) and (k + 1) % cfg.checkpoint_every == 0:
                    trail.append((loss, state.params))  # a candidate for the verdict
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
                   compile_s, t_start)._replace(candidates=tuple((loss, _local(p))
                                                                 for loss, p in trail))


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


def _beside(state, scenarios):
    """``state`` replicated on the mesh the training ``scenarios`` are sharded over (where they
    are): placed as the step returns it, so that the first step compiles the program every
    later step runs. A state from the host would compile a second one at the second step (10 s
    of the default vehicle tune on 2 CPU devices, docs/design.md#D18 "One program")."""
    sharding = getattr(jax.tree_util.tree_leaves(scenarios)[0], "sharding", None)
    if not isinstance(sharding, jax.sharding.NamedSharding) or sharding.mesh.devices.size == 1:
        return state
    return distributed.replicate(distributed.to_host(state), sharding.mesh)


def _local(tree):
    """``tree`` with every array placed on several devices (the replicated parameters of a
    multi-device or cluster run) as a plain array on this process's default device, so that
    what comes after the fit (the held-out evaluation, the verdict, the report) runs on each
    process alone, once: a replicated input would make each of those programs run on every
    device of the mesh (the same work on each) and compile apart from the one the initial
    weights use; unchanged where nothing is placed so."""
    leaves = jax.tree_util.tree_leaves(tree)
    if all(not isinstance(x, jax.Array) or len(x.sharding.device_set) == 1 for x in leaves):
        return tree
    return jax.tree_util.tree_map(jnp.asarray, distributed.to_host(tree))


def _result(cfg, spec, params0, state, best_params, best_loss, history, stopped_early,
            compile_s, t_start) -> FitResult:
    return FitResult(
        config=cfg, spec=spec, initial_params=params0, params=_local(state.params),
        best_params=_local(best_params), best_loss=best_loss, history=history,
        steps_done=int(state.step), skipped=int(state.skipped), stopped_early=stopped_early,
        compile_s=compile_s, run_s=time.perf_counter() - t_start,
    )


def tuned_weights(result: FitResult):
    """The best weights found, as :class:`jglocal.params.Weights`."""
    return to_weights(result.best_params, result.spec)
