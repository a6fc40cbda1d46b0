"""Trade-off curve between two metrics of the Sec. V objective, by sweeping the balance of
their soft goals.

Each point of the curve is a tuning run (``tuning.train.fit``, the same scenarios, no guards:
``no_regret = false``) whose objective weighs metric X by ``w`` and metric Y by ``1 - w``
(every other soft goal as configured), scored with exact metrics on the held-out scenarios
(median over scenarios of the worst wheel class and signal, the way a requirement reads them,
docs/design.md#D15). The paper's Fig. 4 and Fig. 5 weights and the default tuned weights (the
default objective's balance) are marked on the same axes.

Outputs in ``--out``: ``pareto.json`` (every point: the balance, the two metrics, the training
loss) and ``pareto.png``. ``--quick``: 2 balances, 4 training and 8 held-out scenarios, a few
steps (a smoke test, not a curve).
"""

from __future__ import annotations

import dataclasses
import sys

import common

from jglocal import runtime

runtime.configure()  # float64 for the design and its gradients (D13)

import numpy as np  # noqa: E402

import jglocal  # noqa: E402
from tuning import objectives, train  # noqa: E402
from tuning import requirements as rq  # noqa: E402
from tuning.config import ScenarioConfig, TunerConfig  # noqa: E402
from tuning.parametrize import init_params  # noqa: E402

#: metric -> (the ObjectiveConfig weight that pulls on it, axis label)
METRICS = {"rise_time_ms": ("rise_weight", "rise time (ms)"),
           "overshoot_pct": ("overshoot_weight", "overshoot (%)"),
           "settling_time_ms": ("settling_weight", "settling time (ms)"),
           "peak_torque_Nm": ("torque_weight", "peak |T - T*| (N m)")}


def base_config(quick: bool, steps: int | None) -> TunerConfig:
    scen = ScenarioConfig(count=4, heldout=8) if quick else ScenarioConfig(count=16, heldout=64)
    return TunerConfig(steps=steps or (4 if quick else 60), no_regret=False, scenarios=scen)


def point(problem_cfg: TunerConfig, x: str, y: str, w: float | None) -> TunerConfig:
    """The config of balance ``w`` (None: the default objective)."""
    if w is None:
        return problem_cfg
    o = problem_cfg.objective
    changes = {METRICS[x][0]: float(w), METRICS[y][0]: float(1.0 - w)}
    return problem_cfg.replace(objective=dataclasses.replace(o, **changes))


def measure(objective, params, x: str, y: str) -> tuple[float, float]:
    """Held-out medians of the worst wheel class and signal of metrics ``x`` and ``y`` of the
    tunable parameters ``params``."""
    batch, nominal = objective.exact(params)
    return tuple(float(rq.value_of(rq.Requirement(m, 0.0, "max", over="median"), batch,
                                   nominal)) for m in (x, y))


def sweep(cfg: TunerConfig, x: str, y: str, balances) -> list[dict]:
    """One tuning run per balance (and one with the default objective); each point measured."""
    rows = []
    for w in [*balances, None]:
        run_cfg = point(cfg, x, y, w)
        objective = objectives.build(run_cfg)
        result = train.fit(run_cfg, objective, progress=False)
        vx, vy = measure(objective, result.best_params, x, y)
        rows.append({"balance": w, "label": "default tuned" if w is None else f"w = {w:g}",
                     x: vx, y: vy, "best_loss": result.best_loss})
        print(f"{rows[-1]['label']:>14}: {x} {vx:10.4g}   {y} {vy:10.4g}", flush=True)
    for name in ("fig4", "fig5"):
        vx, vy = measure(objective, init_params(jglocal.paper_weights(name),
                                                objective.problem.spec), x, y)
        rows.append({"balance": None, "label": f"paper {name}", x: vx, y: vy,
                     "best_loss": None})
    return rows


def plot(rows: list[dict], x: str, y: str, path) -> None:
    plt = common.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 5), constrained_layout=True)
    curve = [r for r in rows if r["balance"] is not None]
    ax.plot([r[x] for r in curve], [r[y] for r in curve], "o-", label="tuned, swept balance")
    for r in curve:
        ax.annotate(r["label"], (r[x], r[y]), fontsize=7, xytext=(4, 4),
                    textcoords="offset points")
    marks = {"default tuned": ("*", "C2"), "paper fig4": ("s", "C3"), "paper fig5": ("D", "C4")}
    for r in rows:
        if r["label"] in marks:
            shape, color = marks[r["label"]]
            ax.plot(r[x], r[y], shape, color=color, ms=10, label=r["label"])
    ax.set_xlabel(f"{METRICS[x][1]}, held-out median of the worst wheel class")
    ax.set_ylabel(f"{METRICS[y][1]}, held-out median of the worst wheel class")
    ax.set_title("Trade-off by the balance of two soft goals; default plant (D8, assumed)",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    common.save_figure(fig, path)


def main(argv=None) -> int:
    p = common.parser(__doc__, "2 balances, tiny batches, 4 steps (seconds after compiling)")
    p.add_argument("--x", choices=sorted(METRICS), default="rise_time_ms")
    p.add_argument("--y", choices=sorted(METRICS), default="overshoot_pct")
    p.add_argument("--points", type=int, default=5, help="balances in (0, 1) (full mode)")
    p.add_argument("--steps", type=int, help="optimizer steps per point")
    args = p.parse_args(argv)
    if args.x == args.y:
        p.error("--x and --y must differ")
    balances = (0.25, 0.75) if args.quick else np.linspace(0.1, 0.9, max(args.points, 2))
    rows = sweep(base_config(args.quick, args.steps), args.x, args.y, balances)
    common.write_json(args.out / "pareto.json", {"x": args.x, "y": args.y, "points": rows},
                      allow_nan=True)
    plot(rows, args.x, args.y, args.out / "pareto.png")
    print(f"wrote {args.out / 'pareto.json'} and pareto.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
