"""Gradient-based tuning against gradient-free baselines at equal wall-clock budget.

Three tuners minimize the SAME objective (the loss of :func:`tuning.objectives.build`, default
:class:`tuning.config.ObjectiveConfig`) over the SAME training scenarios
(:func:`tuning.scenarios.training_scenarios`, seed ``--seed``) from the SAME start (the paper's
Fig. 5 weights, 14 log-weights of :mod:`tuning.parametrize`, ``sharing="paper"``,
``q_form="diag"``), each for ``--budget-s`` seconds of wall clock:

* ``adam``: :func:`tuning.train.make_step` (one ``value_and_grad`` over the batch per step),
  optimizer :func:`tuning.train.make_optimizer` (clip + Adam, constant learning rate: a
  wall-clock budget fixes no step count for a schedule);
* ``random_search``: candidates ``theta0 + sigma * N(0, I)`` around the start, one jitted
  forward evaluation of the objective each; keep the best;
* ``fd_descent``: the same optimizer fed by central differences, ``h = 1e-2`` on each of the 14
  log-weights: 28 forward evaluations per step, plus 1 at the iterate for its loss (29 calls
  of the same compiled forward as random search).

Every curve is the best loss seen so far (non-finite losses are ignored) against (a) wall time
and (b) rollouts. Counting: one rollout = one scenario's design plus forward Sec. V simulation;
a forward objective evaluation costs S rollouts (S = scenarios), a ``value_and_grad`` is
counted as the S forward rollouts it needs, although reverse mode also runs a backward pass
costing about 2-3 forward passes (the measured ratio is in the JSON); the wall-time axis
includes that cost. Compile time is EXCLUDED from the budget: each method's jitted functions
are called once before its clock starts. All curves start at the loss of the common start
(t = 0, 0 rollouts).

Writes to ``--out``: ``tuner_baselines.png``, ``tuner_baselines.json`` (curves, settings,
timings), ``tuner_baselines.csv`` (final numbers).

Usage::

    python experiments/tuner_baselines.py --out results/baselines [--quick] [--budget-s 30]
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import NamedTuple

from jglocal import runtime

runtime.configure()  # float64 for the design and its gradients (D13)

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from tuning import objectives  # noqa: E402
from tuning.config import ConfigError, TunerConfig, config_from_dict, config_to_dict  # noqa: E402
from tuning.train import init_state, make_optimizer, make_step  # noqa: E402

PLANT_NOTE = "default plant (D8, assumed: m = 50 kg, r = 0.05 m, omega = 20 rad/s)"
METHODS = ("adam", "random_search", "fd_descent")
FD_STEP = 1e-2


class Curve:
    """Best-loss-so-far record: one point per iteration (wall s, rollouts, loss, best)."""

    def __init__(self, loss0: float):
        self.best = loss0
        self.points = [(0.0, 0, loss0, loss0)]

    def add(self, t: float, rollouts: int, loss: float) -> None:
        if math.isfinite(loss) and loss < self.best:
            self.best = loss
        self.points.append((t, rollouts, loss, self.best))

    def as_dict(self) -> dict:
        t, n, loss, best = zip(*self.points, strict=True)
        return {"wall_s": list(t), "rollouts": list(n), "loss": list(loss), "best_loss": list(best)}


def run_adam(state, step, scenarios, S, budget, loss0) -> tuple[Curve, int]:
    curve = Curve(loss0)
    start, it = time.perf_counter(), 0
    while time.perf_counter() - start < budget:
        state, m = step(state, scenarios)
        loss = float(m.loss)  # blocks; the loss is that of the parameters before the step
        it += 1
        curve.add(time.perf_counter() - start, it * S, loss)
    return curve, it


def run_random_search(fwd, theta0, S, budget, sigma, seed, loss0) -> tuple[Curve, int]:
    rng = np.random.default_rng(seed)
    curve = Curve(loss0)
    start, it = time.perf_counter(), 0
    while time.perf_counter() - start < budget:
        candidate = theta0 + sigma * rng.standard_normal(theta0.shape[0])
        loss = float(fwd(jnp.asarray(candidate)))
        it += 1
        curve.add(time.perf_counter() - start, it * S, loss)
    return curve, it


def fd_points(theta: jax.Array, h: float) -> jax.Array:
    """``[2P + 1, P]``: theta + h e_j, theta - h e_j (j = 1..P), then theta itself."""
    E = h * jnp.eye(theta.shape[0])
    return jnp.concatenate([theta + E, theta - E, theta[None]], axis=0)


def make_fd_step(fwd, optimizer, unravel, h: float):
    """``(theta, opt_state) -> (theta, opt_state, loss_at_theta)``: a central-difference
    gradient from 2P + 1 calls of the compiled forward ``fwd`` (dispatched without waiting;
    reusing ``fwd`` saves a compile, and a vmapped batch gains little here: D13),
    then the optimizer update (non-finite gradients skipped by ``apply_if_finite``, as in the
    Adam tuner)."""

    @jax.jit
    def apply(theta, opt_state, losses):
        P = theta.shape[0]
        grad = (losses[:P] - losses[P:2 * P]) / (2 * h)
        grad = jnp.where(jnp.all(jnp.isfinite(losses)), grad, jnp.nan)
        params = unravel(theta)
        updates, opt_state = optimizer.update(unravel(grad), opt_state, params)
        theta_new, _ = ravel_pytree(optax.apply_updates(params, updates))
        return theta_new, opt_state, losses[-1]

    def fd_step(theta, opt_state):
        losses = jnp.stack([fwd(p) for p in fd_points(theta, h)])
        return apply(theta, opt_state, losses)

    return fd_step


def run_fd(fd_step, theta0, opt_state, S, budget, loss0) -> tuple[Curve, int]:
    curve = Curve(loss0)
    theta = theta0
    start, it = time.perf_counter(), 0
    per_step = 2 * theta0.shape[0] + 1
    while time.perf_counter() - start < budget:
        theta, opt_state, loss = fd_step(theta, opt_state)
        loss = float(loss)
        it += 1
        curve.add(time.perf_counter() - start, it * per_step * S, loss)
    return curve, it


def time_call(fn, *args, repeats: int = 2) -> tuple[float, float]:
    """``(first call s, mean of the next calls s)``: the first call includes compilation."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(repeats):
        jax.block_until_ready(fn(*args))
    return first, (time.perf_counter() - t0) / repeats


def plot_curves(curves: dict[str, dict], S: int, budget: float, path: Path) -> None:
    fig, axes = common.pyplot().subplots(1, 2, figsize=(12, 4.6), constrained_layout=True)
    for k, (name, c) in enumerate(curves.items()):
        axes[0].step(c["wall_s"], c["best_loss"], where="post", color=f"C{k}", label=name)
        axes[1].step(np.maximum(c["rollouts"], 1), c["best_loss"], where="post", color=f"C{k}",
                     label=name)
    axes[0].set_xlabel("wall time [s] (compile excluded)")
    axes[1].set_xlabel(f"rollouts (scenario simulations; {S} per objective evaluation)")
    axes[1].set_xscale("log")
    for ax in axes:
        ax.set_ylabel("best training loss so far")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(f"Tuners at equal wall-clock budget ({budget:g} s each, same objective and "
                 f"{S} training scenarios), {PLANT_NOTE}", fontsize=10)
    common.save_figure(fig, path)


# ------------------------------------------------------------------------------------- setup
def build_parser():
    parser = common.parser(__doc__, "small run: 8 scenarios, 4 s per method")
    parser.add_argument("--budget-s", type=float, help="wall-clock seconds per method "
                        "(default 30, quick 4)")
    parser.add_argument("--count", type=int, help="training scenarios (default 32, quick 8)")
    parser.add_argument("--seed", type=int, default=0, help="training-scenario seed")
    parser.add_argument("--learning-rate", type=float, default=0.1,
                        help="Adam learning rate on log-weights (Adam and FD descent)")
    parser.add_argument("--sigma", type=float, default=1.0,
                        help="random-search spread on each log-weight")
    return parser


def run_config(args, parser) -> tuple[TunerConfig, float]:
    """The default objective and scenario distribution with this run's seed, scenario count
    and a constant learning rate (a wall-clock budget fixes no step count for a schedule), and
    the budget per method (s)."""
    budget = args.budget_s if args.budget_s is not None else (4.0 if args.quick else 30.0)
    if not budget > 0:
        parser.error(f"--budget-s must be > 0, got {budget}")
    data = config_to_dict(TunerConfig())  # default distribution and objective
    data["seed"] = args.seed
    data["scenarios"]["count"] = args.count if args.count is not None else (
        8 if args.quick else 32)
    data["optimizer"].update(learning_rate=args.learning_rate, schedule="constant")
    try:
        return config_from_dict(data), budget  # validates, naming the key
    except ConfigError as err:
        parser.error(str(err))


class Tuners(NamedTuple):
    """The compiled pieces every method uses, from one objective."""

    params0: object
    theta0: jax.Array
    scenarios: object
    optimizer: object
    fwd: object  # theta -> loss (jitted)
    step: object  # Adam step (tuning.train.make_step)
    fd_step: object  # central-difference step (make_fd_step)


def make_tuners(cfg: TunerConfig) -> Tuners:
    obj = objectives.build(cfg)
    params0, scenarios = obj.problem.initial_params, obj.problem.training
    optimizer = make_optimizer(cfg.optimizer, total_steps=1)
    theta0, unravel = ravel_pytree(params0)

    def loss_of_theta(theta):
        return obj.loss(unravel(theta), scenarios)[0]

    fwd = jax.jit(loss_of_theta)
    return Tuners(params0, theta0, scenarios, optimizer, fwd, make_step(obj, optimizer),
                  make_fd_step(fwd, optimizer, unravel, FD_STEP))


def warm_up(t: Tuners) -> tuple[float, float, dict]:
    """Compile every jitted function and time one call of each, before any clock starts
    (compile time is not budgeted): the start's loss, the compile time (s) and the costs."""
    first_fwd, forward_s = time_call(t.fwd, t.theta0)
    loss0 = float(t.fwd(t.theta0))
    first_step, step_s = time_call(t.step, init_state(t.params0, t.optimizer), t.scenarios)
    first_fd, fd_s = time_call(t.fd_step, t.theta0, t.optimizer.init(t.params0), repeats=1)
    # The Adam step is one value_and_grad plus a negligible optimizer update.
    cost = {"forward_s": forward_s, "value_and_grad_s": step_s, "fd_step_s": fd_s,
            "grad_over_forward": step_s / forward_s}
    return loss0, first_fwd + first_step + first_fd, cost


def run_methods(t: Tuners, S: int, budget: float, sigma: float, seed: int,
                loss0: float) -> tuple[dict, dict]:
    """Each method for ``budget`` s of wall clock: its best-loss curve and iteration count."""
    runs = {
        "adam": lambda: run_adam(init_state(t.params0, t.optimizer), t.step, t.scenarios, S,
                                 budget, loss0),
        "random_search": lambda: run_random_search(t.fwd, np.asarray(t.theta0), S, budget,
                                                   sigma, seed, loss0),
        "fd_descent": lambda: run_fd(t.fd_step, t.theta0, t.optimizer.init(t.params0), S,
                                     budget, loss0),
    }
    curves, iterations = {}, {}
    for name in METHODS:
        curve, iterations[name] = runs[name]()
        curves[name] = curve.as_dict()
    return curves, iterations


# ------------------------------------------------------------------------------------ output
def print_summary(rows: list[dict], cost: dict, budget: float, compile_s: float, S: int,
                  P: int, loss0: float, out: Path) -> None:
    print(f"Tuners at equal wall clock ({budget:g} s each, compile excluded: {compile_s:.1f} s "
          f"spent compiling first), {S} training scenarios, {P} log-weights, {PLANT_NOTE}.")
    print(f"cost: forward {1e3 * cost['forward_s']:.1f} ms, value_and_grad "
          f"{1e3 * cost['value_and_grad_s']:.1f} ms ({cost['grad_over_forward']:.1f}x forward)")
    print(f"{'method':14} {'iters':>6} {'rollouts':>9} {'best loss':>10}   (initial {loss0:.4g})")
    for r in rows:
        print(f"{r['method']:14} {r['iterations']:6d} {r['rollouts']:9d} "
              f"{r['final_best_loss']:10.4g}")
    print(f"wrote {out}")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cfg, budget = run_config(args, parser)
    opt_cfg = cfg.optimizer
    tuners = make_tuners(cfg)
    S, P = cfg.scenarios.count, tuners.theta0.shape[0]
    loss0, compile_s, cost = warm_up(tuners)
    curves, iterations = run_methods(tuners, S, budget, args.sigma, args.seed, loss0)

    rows = [{"method": m, "iterations": iterations[m], "rollouts": curves[m]["rollouts"][-1],
             "wall_s": curves[m]["wall_s"][-1], "initial_loss": loss0,
             "final_best_loss": curves[m]["best_loss"][-1]} for m in METHODS]
    data = {
        "plant": PLANT_NOTE, "budget_s": budget, "scenarios": S, "parameters": P,
        "seed": args.seed, "quick": args.quick, "initial_loss": loss0,
        "settings": {"learning_rate": opt_cfg.learning_rate,
                     "optimizer": f"clip({opt_cfg.clip_norm}) + {opt_cfg.name}, constant "
                     "learning rate, non-finite steps skipped",
                     "random_search_sigma": args.sigma,
                     "fd_step": FD_STEP, "fd_evaluations_per_step": 2 * P + 1},
        "rollout_counting": (
            "one rollout = one scenario design + forward Sec. V simulation; forward "
            f"objective = {S} rollouts; adam step (value_and_grad) counted as its {S} forward "
            "rollouts (reverse mode adds a backward pass of ~2-3 forward passes: see "
            "cost.grad_over_forward); fd step = (2P + 1) S rollouts"),
        "config": config_to_dict(cfg),
        "compile_excluded_s": compile_s,  # first calls (compile + one run each), not budgeted
        "cost": cost,
        "curves": curves,
        "final": rows,
    }
    common.write_json(args.out / "tuner_baselines.json", data, allow_nan=True)
    common.write_csv(args.out / "tuner_baselines.csv", rows)
    plot_curves(curves, S, budget, args.out / "tuner_baselines.png")
    print_summary(rows, cost, budget, compile_s, S, P, loss0, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
