"""Headline result: tune the paper's weights over friction scenarios, judge them on held-out ones.

Tunes the hierarchical-LQR weights with :func:`tuning.train.fit` (Adam on the systune-style
surrogate objective of :mod:`tuning.objectives.section5`, default scenario distribution)
starting from the paper's Fig. 5 weights (and, with ``--from-fig4``, from Fig. 4 too). Then every
weight set -- the paper's Fig. 4 and Fig. 5 and the tuned one(s) -- is evaluated with EXACT step
metrics (:func:`tuning.objectives.section5.evaluate_heldout`, fine default grid) on the SAME
held-out scenarios, drawn with seed ``seed + heldout_seed_offset`` (never the training seed)
and without the named scenarios (D15).

Writes to ``--out``:

* ``tune_paper_table.json`` / ``.csv``: :func:`tuning.objectives.section5.summary_table` records
  (weights x wheel class x signal x metric: median, worst, not-reached count);
* ``tune_paper_table.md``: the same as a markdown table, medians and worst cases side by side
  (:func:`tuning.objectives.section5.markdown_table`);
* ``tune_paper_verdict.json``: per (wheel, signal, metric), whether the tuned weights beat the
  paper's Fig. 4 (and Fig. 5) weights on the median and on the worst case
  (:func:`tuning.objectives.section5.verdict`: lower = better for all three metrics, and a
  response that never reaches the metric's level, or a scenario whose design fails, counts as
  +infinity, so a worst case is only "beaten" if the tuned weights have no such response);
* ``tune_paper_run.json``: config (TOML text and dict), seeds, training summary, the weights,
  exact Sec. V metrics on the nominal plant, the designs' gains and D6 diagnostics, timings;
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

import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402
import numpy as np  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.hlqr import DesignStatus  # noqa: E402
from jglocal.params import WHEEL_CLASSES  # noqa: E402
from tuning import objectives, report  # noqa: E402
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
from tuning.train import fit, tuned_weights  # noqa: E402

PLANT_NOTE = "default plant (D8, assumed: m = 50 kg, r = 0.05 m, omega = 20 rad/s)"
FULL = {"count": 64, "steps": 300, "heldout": 1024}
QUICK = {"count": 8, "steps": 10, "heldout": 32}
BASELINES = ("fig4", "fig5")  # the paper's weight sets every tuned one is judged against


# ------------------------------------------------------------------------- command line, config
def build_parser():
    parser = common.parser(__doc__, f"tiny run (count {QUICK['count']}, steps {QUICK['steps']}, "
                           f"heldout {QUICK['heldout']}; under a minute)")
    parser.add_argument("--count", type=int, help=f"training scenarios (full: {FULL['count']})")
    parser.add_argument("--steps", type=int, help=f"optimizer steps (full: {FULL['steps']})")
    parser.add_argument("--heldout", type=int,
                        help=f"held-out scenarios (full: {FULL['heldout']})")
    parser.add_argument("--seed", type=int, default=0, help="training seed")
    parser.add_argument("--from-fig4", action="store_true",
                        help="also tune from the Fig. 4 weights (reported as 'tuned_fig4')")
    parser.add_argument("--quiet", action="store_true", help="no progress line")
    return parser


def run_config(args, parser) -> tuple[TunerConfig, dict]:
    """The default tuner config (without the no-regret guards) with this run's sizes and seed,
    starting from Fig. 5."""
    size = dict(QUICK if args.quick else FULL)
    size.update({k: getattr(args, k) for k in size if getattr(args, k) is not None})
    data = config_to_dict(TunerConfig())  # the default distribution, objective and optimizer
    # The objective's own trade-offs, unguarded: the no-regret guards of tune-gains would keep
    # every metric at the start's (README, "What the default run decides").
    data.update(seed=args.seed, steps=size["steps"], no_regret=False)
    data["weights"]["init"] = "fig5"
    data["scenarios"].update(count=size["count"], heldout=size["heldout"])
    try:
        cfg = config_from_dict(data)  # validates, naming the key
    except ConfigError as err:
        parser.error(str(err))
    if heldout_seed(cfg) == cfg.seed:
        raise SystemExit("held-out seed must differ from the training seed")
    return cfg, size


def heldout_seed(cfg: TunerConfig) -> int:
    return cfg.seed + cfg.scenarios.heldout_seed_offset


# ------------------------------------------------------------------------------------ tuning
def fit_runs(cfg: TunerConfig, from_fig4: bool, quiet: bool, timings: dict):
    """Tune from Fig. 5 (``tuned``) and, with ``from_fig4``, from Fig. 4 (``tuned_fig4``).
    Returns the first run's :class:`~tuning.objectives.Problem` (its held-out batch does not
    depend on the start) and the :class:`~tuning.train.FitResult` of each run."""
    runs = {"tuned": cfg}
    if from_fig4:
        runs["tuned_fig4"] = cfg.replace(weights=WeightsConfig(init="fig4"))
    problem, fits = None, {}
    for name, run_cfg in runs.items():
        t0 = time.perf_counter()
        objective = objectives.build(run_cfg)
        problem = problem or objective.problem
        r = fits[name] = fit(run_cfg, objective, progress=not quiet)
        timings[f"fit_{name}_s"] = time.perf_counter() - t0
        print(f"{name}: from {run_cfg.weights.init}, {r.steps_done} steps "
              f"({r.skipped} skipped{', stopped early' if r.stopped_early else ''}), "
              f"best training loss {r.best_loss:.4g} (initial {r.history[0]['loss']:.4g}), "
              f"compile {r.compile_s:.1f} s, run {r.run_s:.1f} s", file=sys.stderr)
    return problem, fits


def training_record(r) -> dict:
    return {"init": r.config.weights.init, "best_loss": r.best_loss,
            "initial_loss": r.history[0]["loss"], "steps_done": r.steps_done,
            "skipped": r.skipped, "stopped_early": r.stopped_early,
            "compile_s": r.compile_s, "run_s": r.run_s}


def verdicts(results: dict, fits: dict, cfg: TunerConfig) -> dict:
    out = {"convention": ev.VERDICT_CONVENTION, "heldout_scenarios": cfg.scenarios.heldout,
           "heldout_seed": heldout_seed(cfg), "training_seed": cfg.seed}
    for name in fits:
        for base in BASELINES:
            out[f"{name}_vs_{base}"] = ev.verdict(results, name, base)
    return out


def nominal_records(plant, weights: dict) -> tuple[dict, dict]:
    """Exact Sec. V metrics (plus the peak |torque|) and the design record (gains, D6
    diagnostics with the status in words) of each weight set on the nominal plant."""
    metrics, designs = {}, {}
    for name, w in weights.items():
        run = ev.nominal_run(w, plant)
        metrics[name] = {**run.metrics, "peak_torque_Nm": run.peak_torque_Nm}
        designs[name] = report.design_to_json(plant, ev.as_arrays(w))
        diag = designs[name]["diagnostics"]
        diag["status"] = DesignStatus.describe(diag["status"])
    return metrics, designs


# ----------------------------------------------------------------------------------- figures
def plot_heldout(results: dict[str, ev.ScenarioMetrics], path: Path, heldout: int) -> None:
    """Box plots: rows = metrics, columns = (wheel class, signal), one box per weight set."""
    plt = common.pyplot()
    combos = [(w, s) for w in WHEEL_CLASSES for s in reg.SIGNALS]
    fig, axes = plt.subplots(len(ev.METRICS), len(combos), figsize=(15, 9),
                             constrained_layout=True)
    for i, metric in enumerate(ev.METRICS):
        for j, (wheel, signal) in enumerate(combos):
            ax = axes[i, j]
            data, labels = [], []
            for n, res in results.items():
                v = ev.class_values(res, metric, wheel, signal)
                finite = v[np.isfinite(v)]
                data.append(finite if finite.size else np.array([np.nan]))
                labels.append(n + (f"\n({v.size - finite.size} n/r)" if finite.size < v.size
                                   else ""))
            ax.boxplot(data, tick_labels=labels, showfliers=True, whis=(0, 100))
            if metric != "overshoot_pct":
                ax.set_yscale("log")
            ax.set_title(f"{wheel} wheel {signal}: {ev.METRIC_LABELS[metric]}", fontsize=9)
            ax.tick_params(labelsize=8)
            ax.grid(alpha=0.3)
    fig.suptitle(f"Exact metrics on {heldout} held-out friction scenarios (whiskers: min/max), "
                 f"{PLANT_NOTE}, tires per scenario", fontsize=10)
    common.save_figure(fig, path)


def plot_loss(fits: dict, path: Path, count: int) -> None:
    """Loss and best loss per optimizer step of every run."""
    plt = common.pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for k, (name, r) in enumerate(fits.items()):
        steps = [row["step"] for row in r.history]
        label = f"{name} (from {r.config.weights.init})"
        ax.plot(steps, [row["loss"] for row in r.history], color=f"C{k}", lw=1, alpha=0.6,
                label=f"{label}: loss")
        ax.plot(steps, [row["best_loss"] for row in r.history], color=f"C{k}", ls="--",
                label=f"{label}: best")
    ax.set_xlabel("optimizer step")
    ax.set_ylabel(f"aggregated surrogate loss ({count} training scenarios)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Tuning loss, {PLANT_NOTE}", fontsize=10)
    common.save_figure(fig, path)


# ------------------------------------------------------------------------------------ output
def write_tables(out: Path, rows: list[dict], cfg: TunerConfig) -> None:
    common.write_json(out / "tune_paper_table.json", rows)
    common.write_csv(out / "tune_paper_table.csv", rows)
    caption = (f"Exact metrics on {cfg.scenarios.heldout} held-out friction scenarios (seed "
               f"{heldout_seed(cfg)}), {PLANT_NOTE}. Wheels of a class pooled; lower is better.")
    (out / "tune_paper_table.md").write_text(ev.markdown_table(rows, caption))


def print_summary(rows, nominal, verdict_data, fits, cfg, size, out, timings) -> None:
    print(f"Held-out evaluation: {size['heldout']} scenarios (seed {heldout_seed(cfg)}; "
          f"training seed {cfg.seed}, {size['count']} scenarios), exact metrics, {PLANT_NOTE}.")
    print(ev.format_table(rows))
    print("\nNominal plant, exact Sec. V metrics (rise ms / overshoot % / settling ms), "
          "peak |torque|:")
    for n, m in nominal.items():
        print(f"  {n:10} " + "  ".join(
            f"{k} {v['rise_time_ms']:.2f}/{v['overshoot_pct']:.1f}/{v['settling_time_ms']:.1f}"
            for k, v in m.items() if isinstance(v, dict)) + f"  |T| {m['peak_torque_Nm']:.3g} N m")
    for name in fits:
        for base in BASELINES:
            v = verdict_data[f"{name}_vs_{base}"]
            print(f"verdict {name} vs {base}: beats on median {v['median_wins']}/"
                  f"{v['comparisons']}, on worst case {v['worst_wins']}/{v['comparisons']}")
    print(f"wrote {out} (" + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()) + ")")


# -------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    cfg, size = run_config(args, parser)
    timings = {}
    problem, fits = fit_runs(cfg, args.from_fig4, args.quiet, timings)
    weights = {n: jglocal.paper_weights(n) for n in BASELINES}
    weights.update({name: tuned_weights(r) for name, r in fits.items()})

    t0 = time.perf_counter()
    results = ev.evaluate_heldout(problem, weights)
    timings["evaluate_s"] = time.perf_counter() - t0
    rows = ev.summary_table(results)
    verdict_data = verdicts(results, fits, cfg)

    t0 = time.perf_counter()
    nominal, designs = nominal_records(problem.nominal, weights)
    ev.plot_responses(problem.nominal, weights, args.out / "tune_paper_responses.png")
    plot_heldout(results, args.out / "tune_paper_heldout.png", size["heldout"])
    plot_loss(fits, args.out / "tune_paper_loss.png", size["count"])
    timings["nominal_and_figures_s"] = time.perf_counter() - t0

    write_tables(args.out, rows, cfg)
    common.write_json(args.out / "tune_paper_verdict.json", verdict_data)
    write_history(args.out / "tune_paper_history.csv", fits["tuned"].history)
    common.write_json(args.out / "tune_paper_run.json", {
        "plant": PLANT_NOTE,
        "training_seed": cfg.seed, "heldout_seed": heldout_seed(cfg),
        "sizes": size, "quick": args.quick,
        "config": config_to_dict(cfg), "config_toml": dumps_toml(cfg),
        "training": {n: training_record(r) for n, r in fits.items()},
        "weights": {n: report.weights_to_json(w) for n, w in weights.items()},
        "nominal_metrics": nominal,
        "nominal_designs": designs,
        "failed_designs_heldout": {n: int(np.sum(res.status != 0)) for n, res in results.items()},
        "timings_s": timings,
        "versions": versions(),
    })
    print_summary(rows, nominal, verdict_data, fits, cfg, size, args.out, timings)
    return 0


if __name__ == "__main__":
    sys.exit(main())
