"""Headline result: tune the paper's weights over friction scenarios, judge them on held-out ones.

Tunes the hierarchical-LQR weights with :func:`tuning.train.fit` (Adam on the systune-style
surrogate objective of :mod:`tuning.objective`, default scenario distribution) starting from the
paper's Fig. 5 weights (and, with ``--from-fig4``, from Fig. 4 too). Then every weight set --
the paper's Fig. 4 and Fig. 5 and the tuned one(s) -- is evaluated with EXACT step metrics
(:func:`tuning.objectives.section5.evaluate_weights`, fine default grid) on the SAME held-out
scenarios, drawn with seed
``seed + heldout_seed_offset`` (never the training seed) and without the named scenarios.

Writes to ``--out``:

* ``tune_paper_table.json`` / ``.csv``: :func:`tuning.objectives.section5.summary_table` records
  (weights x wheel class x signal x metric: median, worst, not-reached count);
* ``tune_paper_table.md``: the same as a markdown table, medians and worst cases side by side;
* ``tune_paper_verdict.json``: per (wheel, signal, metric), whether the tuned weights beat the
  paper's Fig. 4 (and Fig. 5) weights on the median and on the worst case. Computed here from the
  per-scenario metrics with lower = better for all three metrics and a conservative convention:
  a response that never reaches the metric's level, or a scenario whose design fails, counts as
  +infinity (so a worst case is only "beaten" if the tuned weights have no such response);
* ``tune_paper_run.json``: config (TOML text and dict), seeds, training summary, the weights,
  exact Sec. V metrics on the nominal plant, the tuned design's D6 diagnostics, timings;
* ``tune_paper_history.csv``: the training history;
* figures ``tune_paper_heldout.png`` (held-out distributions per wheel class, signal and
  metric), ``tune_paper_responses.png`` (Sec. V responses on the nominal plant),
  ``tune_paper_loss.png`` (training loss curve).

The plant is the default vehicle (D8, an assumption: the paper gives no values); the scenarios
change its tires (surface mixtures, slip, load transfer, relaxation times).

Usage::

    python experiments/tune_paper.py --out results/tune_paper [--quick] [--from-fig4]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.hlqr import DesignStatus  # noqa: E402
from jglocal.params import static_normal_load  # noqa: E402
from tuning import report  # noqa: E402
from tuning.config import (  # noqa: E402
    ConfigError,
    TunerConfig,
    WeightsConfig,
    config_from_dict,
    config_to_dict,
    dumps_toml,
)
from tuning.io import versions, write_history  # noqa: E402
from tuning.objectives import section5 as ev  # noqa: E402
from tuning.scenarios import heldout_scenarios  # noqa: E402
from tuning.train import fit, tuned_weights  # noqa: E402

PLANT_NOTE = "default plant (D8, assumed: m = 50 kg, r = 0.05 m, omega = 20 rad/s)"
WHEELS = {"odd": [0, 2], "even": [1, 3]}  # 0-based wheel rows of each class
SIGNALS = {"Fx": 0, "Fy": 1}
METRIC_LABELS = {"rise_time_ms": "rise [ms]", "overshoot_pct": "overshoot [%]",
                 "settling_time_ms": "settling [ms]"}
FULL = {"count": 64, "steps": 300, "heldout": 1024}
QUICK = {"count": 8, "steps": 10, "heldout": 32}


def as_arrays(w):
    """Weights with every leaf a float64 array, so all weight sets share one compiled evaluator
    (the paper's scalars are Python floats, the tuned ones arrays: a retrace otherwise)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), w)


# ---------------------------------------------------------------------------------- verdict
def _pooled(res: ev.ScenarioMetrics, metric: str, wheel: str, signal: str) -> np.ndarray:
    """Metric values of one wheel class and signal, pooled over scenarios and wheels; failed
    designs and never-reached levels are +inf (worse than any finite value)."""
    values = np.array(getattr(res, metric)[:, WHEELS[wheel], SIGNALS[signal]], dtype=float)
    values[res.status != 0] = np.inf
    values[~np.isfinite(values)] = np.inf
    return values.ravel()


def verdict(results: dict[str, ev.ScenarioMetrics], challenger: str, baseline: str) -> dict:
    """Does ``challenger`` beat ``baseline`` (strictly lower) on median and worst case, per
    (wheel, signal, metric)? Also returns the numbers the comparison used."""
    rows = []
    for wheel in WHEELS:
        for signal in SIGNALS:
            for metric in ev.METRICS:
                a = _pooled(results[challenger], metric, wheel, signal)
                b = _pooled(results[baseline], metric, wheel, signal)
                med_a, med_b = float(np.median(a)), float(np.median(b))
                worst_a, worst_b = float(np.max(a)), float(np.max(b))
                rows.append({
                    "wheel": wheel, "signal": signal, "metric": metric,
                    f"{challenger}_median": med_a, f"{baseline}_median": med_b,
                    "beats_on_median": bool(med_a < med_b),
                    f"{challenger}_worst": worst_a, f"{baseline}_worst": worst_b,
                    "beats_on_worst": bool(worst_a < worst_b),
                    f"{challenger}_not_reached_or_failed": int(np.sum(~np.isfinite(a))),
                    f"{baseline}_not_reached_or_failed": int(np.sum(~np.isfinite(b))),
                })
    return {
        "challenger": challenger, "baseline": baseline,
        "median_wins": sum(r["beats_on_median"] for r in rows),
        "worst_wins": sum(r["beats_on_worst"] for r in rows),
        "comparisons": len(rows),
        "rows": rows,
    }


# ---------------------------------------------------------------------------- nominal plant
def nominal_runs(plant, weights: dict) -> tuple[dict, dict, dict]:
    """Sec. V on the nominal plant for every weight set in one compiled, vmapped call (fine
    default grid): responses, exact metrics of wheels 1 and 2, gains and D6 diagnostics."""
    names = list(weights)
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *weights.values())

    def one(w):
        d, r = reg.response(plant, w, reg.DEFAULT_GRID)
        return d, r, reg.step_metrics(r)

    d, r, m = jax.jit(jax.vmap(one))(stacked)
    responses, metrics, designs = {}, {}, {}
    for k, n in enumerate(names):
        responses[n] = (np.asarray(r.t[k]), np.asarray(r.x[k]), np.asarray(r.x_star[k]))
        metrics[n] = {
            f"{wheel}_{signal}": {
                "rise_time_ms": 1e3 * float(m.rise_time[k, wi, si]),
                "overshoot_pct": float(m.overshoot[k, wi, si]),
                "settling_time_ms": 1e3 * float(m.settling_time[k, wi, si]),
            }
            for wheel, wi in reg.REPORTED_WHEELS.items() for signal, si in reg.SIGNALS.items()
        }
        # Largest |torque| over time and wheels (N m, about the operating point): the objective
        # does not penalize it by default (torque_weight = 0), so it is reported here.
        metrics[n]["peak_torque_Nm"] = float(np.max(np.abs(np.asarray(r.u[k]))))
        diag = d.diagnostics
        designs[n] = {
            "F_l": np.asarray(d.F_l[k]).tolist(), "F_u": np.asarray(d.F_u[k]).tolist(),
            "F_pu": np.asarray(d.F_pu[k]).tolist(),
            "diagnostics": {
                "global_riccati_residual": float(diag.global_residual[k]),
                "min_eig_Q_total": float(diag.min_eig_Q_total[k]),
                "min_eig_R_total": float(diag.min_eig_R_total[k]),
                "spectral_abscissa": float(diag.spectral_abscissa[k]),
                "local_residual": float(diag.local_residual[k]),
                "status": DesignStatus.describe(int(diag.status[k])),
            },
        }
    return responses, metrics, designs


def plot_responses(responses: dict, path: Path, zoom_ms: float = 60.0) -> None:
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True, sharex=True)
    styles = ["-", "--", "-.", ":"]
    for k, (name, (t, x, x_star)) in enumerate(responses.items()):
        for row, (wheel, wi) in enumerate(reg.REPORTED_WHEELS.items()):
            for col, (signal, si) in enumerate(reg.SIGNALS.items()):
                ax = axes[row, col]
                ax.plot(t * 1e3, x[:, wi, si], styles[k % 4], color=f"C{k}", lw=1.3, label=name)
                if k == 0:
                    ax.axhline(float(x_star[wi, si]), color="gray", ls=":", lw=1,
                               label="reference")
                    ax.set_title(f"{signal}, {wheel} wheel (wheel {wi + 1})", fontsize=9)
    for ax in axes.flat:
        ax.set_xlim(0, zoom_ms)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("force [N]")
    for ax in axes[1]:
        ax.set_xlabel("time [ms]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"Sec. V regulation (D7) on the nominal {PLANT_NOTE}, dry concrete",
                 fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------- tables
def markdown_table(rows: list[dict], names: list[str], heldout: int, seed: int) -> str:
    keyed = {(r["weights"], r["wheel"], r["signal"], r["metric"]): r for r in rows}

    def cell(r, field):
        text = f"{r[field]:.3g}"
        return text + (f" ({r['not_reached']} n/r)" if r["not_reached"] and field == "worst"
                       else "")

    head = ["wheel", "signal", "metric"] + [f"{n} median" for n in names] + [
        f"{n} worst" for n in names]
    lines = [
        f"Exact metrics on {heldout} held-out friction scenarios (seed {seed}), {PLANT_NOTE}. "
        "Wheels of a class pooled; lower is better.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for wheel in WHEELS:
        for signal in SIGNALS:
            for metric in ev.METRICS:
                rs = [keyed[(n, wheel, signal, metric)] for n in names]
                cells = [wheel, signal, METRIC_LABELS[metric]]
                cells += [cell(r, "median") for r in rs] + [cell(r, "worst") for r in rs]
                lines.append("| " + " | ".join(cells) + " |")
    failed = {n: next(r for r in rows if r["weights"] == n)["failed_designs"] for n in names}
    lines += ["", "n/r: responses that never reached the level within the 200 ms horizon "
              "(excluded from median and worst here, counted as +inf in the verdict). "
              f"Failed designs per weight set: {failed}."]
    return "\n".join(lines) + "\n"


def write_csv(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


# ---------------------------------------------------------------------------------- figures
def plot_heldout(results: dict[str, ev.ScenarioMetrics], path: Path, heldout: int) -> None:
    """Box plots: rows = metrics, columns = (wheel class, signal), one box per weight set."""
    names = list(results)
    combos = [(w, s) for w in WHEELS for s in SIGNALS]
    fig, axes = plt.subplots(len(ev.METRICS), len(combos), figsize=(15, 9),
                             constrained_layout=True)
    for i, metric in enumerate(ev.METRICS):
        for j, (wheel, signal) in enumerate(combos):
            ax = axes[i, j]
            data, labels = [], []
            for n in names:
                res = results[n]
                v = getattr(res, metric)[res.status == 0][:, WHEELS[wheel], SIGNALS[signal]]
                v = v.ravel()
                finite = v[np.isfinite(v)]
                data.append(finite if finite.size else np.array([np.nan]))
                labels.append(n + (f"\n({v.size - finite.size} n/r)" if finite.size < v.size
                                   else ""))
            ax.boxplot(data, tick_labels=labels, showfliers=True, whis=(0, 100))
            if metric != "overshoot_pct":
                ax.set_yscale("log")
            ax.set_title(f"{wheel} wheel {signal}: {METRIC_LABELS[metric]}", fontsize=9)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
    fig.suptitle(f"Exact metrics on {heldout} held-out friction scenarios (whiskers: min/max), "
                 f"{PLANT_NOTE}, tires per scenario", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_loss(histories: dict[str, list[dict]], path: Path, count: int) -> None:
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for k, (name, hist) in enumerate(histories.items()):
        steps = [r["step"] for r in hist]
        color = f"C{k}"
        ax.plot(steps, [r["loss"] for r in hist], color=color, lw=1, alpha=0.6,
                label=f"{name}: loss")
        ax.plot(steps, [r["best_loss"] for r in hist], color=color, ls="--",
                label=f"{name}: best")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"aggregated surrogate loss ({count} training scenarios)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Tuning loss, {PLANT_NOTE}", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--quick", action="store_true",
                        help=f"tiny run (count {QUICK['count']}, steps {QUICK['steps']}, "
                        f"heldout {QUICK['heldout']}; under a minute)")
    parser.add_argument("--count", type=int, help=f"training scenarios (full: {FULL['count']})")
    parser.add_argument("--steps", type=int, help=f"optimizer steps (full: {FULL['steps']})")
    parser.add_argument("--heldout", type=int,
                        help=f"held-out scenarios (full: {FULL['heldout']})")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--from-fig4", action="store_true",
                        help="also tune from the Fig. 4 weights (reported as 'tuned_fig4')")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    size = dict(QUICK if args.quick else FULL)
    for key in size:
        if getattr(args, key) is not None:
            size[key] = getattr(args, key)

    data = config_to_dict(TunerConfig())  # the default distribution, objective and optimizer
    data.update(seed=args.seed, steps=size["steps"])
    data["weights"]["init"] = "fig5"
    data["scenarios"].update(count=size["count"], heldout=size["heldout"])
    try:
        cfg = config_from_dict(data)  # validates, naming the key
    except ConfigError as err:
        parser.error(str(err))
    heldout_seed = cfg.seed + cfg.scenarios.heldout_seed_offset
    if heldout_seed == cfg.seed:
        raise SystemExit("held-out seed must differ from the training seed")
    plant = jglocal.default_plant()
    timings = {}

    runs = {"tuned": cfg}
    if args.from_fig4:
        runs["tuned_fig4"] = cfg.replace(weights=WeightsConfig(init="fig4"))
    fits = {}
    for name, run_cfg in runs.items():
        t0 = time.perf_counter()
        fits[name] = fit(run_cfg, progress=not args.quiet)
        timings[f"fit_{name}_s"] = time.perf_counter() - t0
        r = fits[name]
        print(f"{name}: from {run_cfg.weights.init}, {r.steps_done} steps "
              f"({r.skipped} skipped{', stopped early' if r.stopped_early else ''}), "
              f"best training loss {r.best_loss:.4g} (initial {r.history[0]['loss']:.4g}), "
              f"compile {r.compile_s:.1f} s, run {r.run_s:.1f} s", file=sys.stderr)

    weights = {"fig4": jglocal.paper_weights("fig4"), "fig5": jglocal.paper_weights("fig5")}
    weights.update({name: tuned_weights(r) for name, r in fits.items()})
    weights = {n: as_arrays(w) for n, w in weights.items()}

    t0 = time.perf_counter()
    heldout = heldout_scenarios(cfg.scenarios, cfg.seed, static_normal_load(plant.vehicle.m))
    results = {n: ev.evaluate_weights(w, heldout, plant) for n, w in weights.items()}
    timings["evaluate_s"] = time.perf_counter() - t0
    rows = ev.summary_table(results)
    names = list(weights)

    verdicts = {"convention": "lower is better; never-reached levels and failed designs count "
                "as +inf; 'beats' is strict", "heldout_scenarios": size["heldout"],
                "heldout_seed": heldout_seed, "training_seed": cfg.seed}
    for name in fits:
        verdicts[f"{name}_vs_fig4"] = verdict(results, name, "fig4")
        verdicts[f"{name}_vs_fig5"] = verdict(results, name, "fig5")

    t0 = time.perf_counter()
    responses, nominal, designs = nominal_runs(plant, weights)
    plot_responses(responses, args.out / "tune_paper_responses.png")
    plot_heldout(results, args.out / "tune_paper_heldout.png", size["heldout"])
    plot_loss({f"{n} (from {fits[n].config.weights.init})": fits[n].history for n in fits},
              args.out / "tune_paper_loss.png", size["count"])
    timings["nominal_and_figures_s"] = time.perf_counter() - t0

    (args.out / "tune_paper_table.json").write_text(json.dumps(rows, indent=2))
    write_csv(args.out / "tune_paper_table.csv", rows)
    (args.out / "tune_paper_table.md").write_text(
        markdown_table(rows, names, size["heldout"], heldout_seed))
    (args.out / "tune_paper_verdict.json").write_text(json.dumps(verdicts, indent=2))
    write_history(args.out / "tune_paper_history.csv", fits["tuned"].history)
    run = {
        "plant": PLANT_NOTE,
        "training_seed": cfg.seed, "heldout_seed": heldout_seed,
        "sizes": size, "quick": args.quick,
        "config": config_to_dict(cfg), "config_toml": dumps_toml(cfg),
        "training": {n: {"init": r.config.weights.init, "best_loss": r.best_loss,
                         "initial_loss": r.history[0]["loss"], "steps_done": r.steps_done,
                         "skipped": r.skipped, "stopped_early": r.stopped_early,
                         "compile_s": r.compile_s, "run_s": r.run_s}
                     for n, r in fits.items()},
        "weights": {n: report.weights_to_json(w) for n, w in weights.items()},
        "nominal_metrics": nominal,
        "nominal_designs": designs,
        "failed_designs_heldout": {n: int(np.sum(res.status != 0)) for n, res in results.items()},
        "timings_s": timings,
        "versions": versions(),
    }
    (args.out / "tune_paper_run.json").write_text(json.dumps(run, indent=2, allow_nan=True))

    print(f"Held-out evaluation: {size['heldout']} scenarios (seed {heldout_seed}; training "
          f"seed {cfg.seed}, {size['count']} scenarios), exact metrics, {PLANT_NOTE}.")
    print(ev.format_table(rows))
    print("\nNominal plant, exact Sec. V metrics (rise ms / overshoot % / settling ms), "
          "peak |torque|:")
    for n, m in nominal.items():
        print(f"  {n:10} " + "  ".join(
            f"{k} {v['rise_time_ms']:.2f}/{v['overshoot_pct']:.1f}/{v['settling_time_ms']:.1f}"
            for k, v in m.items() if isinstance(v, dict)) + f"  |T| {m['peak_torque_Nm']:.3g} N m")
    for name in fits:
        for base in ("fig4", "fig5"):
            v = verdicts[f"{name}_vs_{base}"]
            print(f"verdict {name} vs {base}: beats on median {v['median_wins']}/"
                  f"{v['comparisons']}, on worst case {v['worst_wins']}/{v['comparisons']}")
    print(f"wrote {args.out} (" + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main())
