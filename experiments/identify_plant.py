"""Which plant did the paper use? Fit the plant to the paper's Section V table (D17).

The paper prints 16 numbers (rise time and overshoot of F_x and F_y, odd and even wheel, Figs. 4
and 5) and the weights behind them, but no plant parameters. This script fits the twelve open
parameters (mass, wheel radius and inertia, wheel speed, tire lags, stiffnesses and offsets per
axis, wheel acceleration and yaw rate; each inside a stated range) to those 16 numbers with both
figures' weights at once, for every reading of the paper's ambiguous points (docs/design.md,
D17), from the same seeded starts by two methods: Adam through the whole differentiable
pipeline (surrogate metrics annealed towards the exact ones) and a gradient-free evolution
strategy on the exact metrics. Only the paper's 16 numbers and its printed weights enter.

Writes to ``--out``:

* ``identify_plant.json``: the configuration, the paper's rows and, per case, every start with
  both fits' end points and exact losses, the best fit with its table, residual per row and the
  identifiability of every parameter;
* ``identify_plant.md``: the cases ranked, the best fit's table next to the paper's, the
  identifiability table;
* ``identify_plant_responses.png``: the best fit's responses with the paper's numbers marked;
* ``identify_plant_identifiability.png``: how far each parameter can move before the table
  notices, per case;
* ``identify_plant_convergence.png``: the exact loss of every start, both methods.

``--quick``: every case from the default plant only, a few steps, on the coarse grid (a smoke
test, not a fit).

Usage::

    python experiments/identify_plant.py --out results/identify_plant [--quick]
"""

from __future__ import annotations

import math
import sys

import common

from jglocal import runtime

runtime.configure()  # float64 for the design and its gradients (D13)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import regulation as reg  # noqa: E402
from jglocal.params import paper_weights  # noqa: E402
from tuning import identify as idf  # noqa: E402


def markdown(result: dict) -> str:
    """The cases ranked by their best loss, then the best case's table and identifiability."""
    cases = result["cases"]
    ranked = sorted((c for c in cases.items() if c[1]["best"]), key=lambda c: c[1]["best"]["loss"])
    if not ranked:
        return "No case found a point where both closed loops work and every level is reached.\n"
    lines = ["| case | changes (label) | best loss | RMS residual | method | starts |",
             "|---|---|---|---|---|---|"]
    for label, c in ranked:
        b = c["best"]
        lines.append(f"| {label} | {c['changes']} ({c['decided_by']}) | {b['loss']:.4f} | "
                     f"{b['rms_residual']:.3f} | {b['method']} | {len(c['starts'])} |")
    label, best = ranked[0]
    lines += ["", f"Best case: **{label}**.", "",
              "| figure | wheel | signal | rise (ms) | paper | rel. err. | overshoot (%) | paper "
              "| diff (pp) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in best["best"]["rows"]:
        lines.append(f"| {r['figure']} | {r['wheel']} | {r['signal']} | {r['rise_ms']:.3f} | "
                     f"{r['paper_rise_ms']:.4f} | {100 * r['rise_rel_err']:+.0f} % | "
                     f"{r['overshoot_pct']:.2f} | {r['paper_overshoot_pct']:.3f} | "
                     f"{r['overshoot_diff_pp']:+.1f} |")
    lines += ["", "| parameter | fitted | range | identifiability |", "|---|---|---|---|"]
    ranges = result["config"]["ranges"]
    for name, info in best["best"]["identifiability"]["params"].items():
        lo, hi, unit = ranges[name]
        lines.append(f"| {name} | {best['best']['params'][name]:.4g} {unit} | [{lo:g}, {hi:g}] | "
                     f"{info['verdict']} |")
    return "\n".join(lines) + "\n"


def plot_responses(result: dict, label: str, grid, path) -> None:
    """The best fit's normalized responses, one panel per figure and wheel class, with the
    paper's overshoot as a dashed level and both rise times in the legend."""
    plt = common.pyplot()
    best = result["cases"][label]["best"]
    theta = jnp.asarray(best["theta"])  # exact: a parameter may sit at an end of its range
    rd = idf.reading(result["cases"][label]["reading"])
    plant = idf.plant_of(idf.to_physical(theta), rd)
    rows = {(r["figure"], r["wheel"], r["signal"]): r for r in best["rows"]}
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharex=True)
    t = reg.time_grid(grid) * 1e3
    for fi, name in enumerate(idf.FIGURES):
        A_cl, _, offset, _ = idf.closed_loop(plant, paper_weights(name), rd)
        x, settled = idf.simulate(A_cl, offset, grid)
        z = np.asarray(x[:, :2, :2] / settled[None, :2, :2])  # wheels 1, 2; F_x, F_y
        for wi, wheel in enumerate(idf.WHEELS):
            ax = axes[fi, wi]
            for si, (sig, color) in enumerate(zip(idf.SIGNALS, ("tab:blue", "tab:red"),
                                                  strict=True)):
                row = rows[(name, wheel, sig)]
                ax.plot(t, z[:, wi, si], color=color,
                        label=f"{sig}: rise {row['rise_ms']:.2f} ms "
                              f"(paper {row['paper_rise_ms']:.2f}), overshoot "
                              f"{row['overshoot_pct']:.1f} % (paper "
                              f"{row['paper_overshoot_pct']:.1f})")
                ax.axhline(1 + row["paper_overshoot_pct"] / 100, color=color, ls="--", lw=0.8)
            ax.axhline(1.0, color="0.5", lw=0.6)
            ax.set_xlim(0, 30)
            ax.set_title(f"{name} weights, {wheel} wheel")
            ax.set_ylabel("F / settled F (normalized step)")
            ax.legend(fontsize=7, loc="lower right")
    for ax in axes[1]:
        ax.set_xlabel("time (ms)")
    fig.suptitle(f"Best fit to the paper's table ({label}); dashed: the paper's overshoot level")
    fig.tight_layout()
    common.save_figure(fig, path)


def plot_identifiability(result: dict, path) -> None:
    """A case x parameter map of how far each parameter can move, the others compensating,
    before the table notices (log10 of the move in local units; "-": never, "edge": pressed
    against an end of its range)."""
    plt = common.pyplot()
    cases = [(k, c) for k, c in result["cases"].items() if c["best"]]
    names = list(idf.PARAM_NAMES)
    grid = np.full((len(cases), len(names)), np.nan)
    fig, ax = plt.subplots(figsize=(12, 0.55 * len(cases) + 2.2))
    for i, (_, c) in enumerate(cases):
        info = c["best"]["identifiability"]["params"]
        for j, n in enumerate(names):
            move, edge = info[n]["free"], info[n]["at_edge"]
            if info[n]["held"]:
                text = "held"
            elif edge:
                text = "edge"
            elif math.isfinite(move):
                grid[i, j] = math.log10(max(move, 1e-6))
                text = f"{move:.2g}"
            else:
                text = "-"
            ax.text(j, i, text, ha="center", va="center", fontsize=7)
    im = ax.imshow(grid, cmap="viridis_r", vmin=-3, vmax=1, aspect="auto")
    ax.set_xticks(np.arange(len(names)), names, rotation=30)
    ax.set_yticks(np.arange(len(cases)), [k for k, _ in cases])
    fig.colorbar(im, ax=ax, label="log10 move (log p for positive parameters, p for signed)")
    tol = cases[0][1]["best"]["identifiability"]["tolerance_rms"] if cases else float("nan")
    ax.set_title("How far each parameter can move, others compensating, before the RMS log "
                 f"residual rises by {tol:g} (first order, at each case's best fit)\n(small: the "
                 "table determines it; -: never; edge: pressed against an end of its range; "
                 "held: not fitted)", fontsize=10)
    fig.tight_layout()
    common.save_figure(fig, path)


def plot_convergence(result: dict, path) -> None:
    """Best loss per case for both methods, with every start's end point."""
    plt = common.pyplot()
    fig, ax = plt.subplots(figsize=(10, 4.5))
    labels = list(result["cases"])
    for ci, label in enumerate(labels):
        kinds = (("gradient", "loss", "o", "gradient (Adam, then polish)"),
                 ("evolution", "loss", "x", "evolution strategy (no gradients)"),
                 ("evolution", "polished_loss", "+", "evolution strategy, then polish"))
        for mi, (method, key, marker, name) in enumerate(kinds):
            losses = [s[method][key] for s in result["cases"][label]["starts"]]
            losses = [v for v in losses if math.isfinite(v)]
            ax.scatter(np.full(len(losses), ci + (mi - 1) * 0.22), losses, marker=marker,
                       color=f"C{mi}", label=name if ci == 0 else None, s=18)
    ax.set_yscale("log")
    ax.set_xticks(range(len(labels)), labels, rotation=20)
    ax.set_ylabel("exact loss (mean squared log residual)")
    default = result["cases"].get("design", {}).get("default_plant_loss")
    if default is not None and math.isfinite(default):
        ax.axhline(default, color="0.4", ls="--", lw=0.8,
                   label="the default plant (D8), design reading")
    ax.set_title("Every start's end point (exact loss, evaluation grid): gradient fit and "
                 "gradient-free cross-check")
    ax.legend()
    fig.tight_layout()
    common.save_figure(fig, path)


def main(argv=None) -> int:
    p = common.parser(__doc__, "every case from the default plant, a few steps, coarse grid")
    p.add_argument("--starts", type=int, help="starts per case (default 16; quick 1)")
    p.add_argument("--steps", type=int, help="Adam steps (default 300; quick 8)")
    p.add_argument("--polish", type=int, help="Levenberg-Marquardt iterations (30; quick 2)")
    p.add_argument("--generations", type=int, help="evolution generations (150; quick 4)")
    p.add_argument("--readings", help=f"comma-separated, from {', '.join(idf.READINGS)}")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    quick = args.quick
    for name in ("starts", "steps", "polish", "generations"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1")
    try:
        cases = idf.default_cases(args.readings.split(",") if args.readings else None)
    except ValueError as err:
        p.error(str(err))
    # quick: one grid for everything (each grid is its own compilation)
    eval_grid = reg.COARSE_GRID if quick else reg.DEFAULT_GRID
    result = idf.identify(
        cases, starts=args.starts or (1 if quick else 16),
        steps=args.steps or (8 if quick else 300),
        polish_iterations=args.polish or (2 if quick else 30),
        generations=args.generations or (4 if quick else 150), seed=args.seed,
        fit_grid=reg.COARSE_GRID if quick else reg.QUICK_GRID, eval_grid=eval_grid)
    out = args.out
    common.write_json(out / "identify_plant.json", result, allow_nan=True)
    text = markdown(result)
    (out / "identify_plant.md").write_text(text)
    fitted = [k for k, c in result["cases"].items() if c["best"]]
    if not fitted:
        print(text)
        return 1
    best = min(fitted, key=lambda k: result["cases"][k]["best"]["loss"])
    plot_responses(result, best, eval_grid, out / "identify_plant_responses.png")
    plot_identifiability(result, out / "identify_plant_identifiability.png")
    plot_convergence(result, out / "identify_plant_convergence.png")
    print(text)
    b = result["cases"][best]["best"]
    worst = max(b["rows"], key=lambda r: abs(r["residual_rise"]) + abs(r["residual_overshoot"]))
    print(f"best: {best}, RMS log residual {b['rms_residual']:.3f}; farthest row "
          f"{worst['figure']} {worst['wheel']} {worst['signal']}: rise {worst['rise_ms']:.2f} ms "
          f"vs {worst['paper_rise_ms']:.2f}, overshoot {worst['overshoot_pct']:.1f} % vs "
          f"{worst['paper_overshoot_pct']:.1f}")
    print(f"wrote {out / 'identify_plant.json'}, identify_plant.md and three figures "
          f"({result['config']['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
