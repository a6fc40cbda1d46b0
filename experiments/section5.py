"""Reproduce the paper's Section V (Figs. 4 and 5) on the default plant (D8).

Writes to ``--out``:

* ``section5_fig4.png``, ``section5_fig5.png``: forces (a, b) and slips (c, d) of the odd and
  even wheels, x in blue and y in red (solid), references dotted (x yellow, y purple), as the
  paper describes its figures;
* ``section5_metrics.json`` (records ``figure, wheel, signal, rise_time_ms, overshoot_pct,
  paper_rise_time_ms, paper_overshoot_pct`` plus settling time) and ``section5_metrics.csv``;
* ``section5_diagnostics.json``: the D6 diagnostics of both designs.

The plant is an assumption (D8: the paper gives no values), so the numbers are not expected to
match the paper's; the table puts them side by side.

Usage::

    python experiments/section5.py --out results/section5 [--quick]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.hlqr import DesignStatus  # noqa: E402
from tuning.objectives.section5 import nominal_run  # noqa: E402

FIGURES = ("fig4", "fig5")
X_COLOR, Y_COLOR = "tab:blue", "tab:red"
X_REF_COLOR, Y_REF_COLOR = "gold", "tab:purple"
PLANT_NOTE = ("default plant (D8, assumed: m = 50 kg, r = 0.05 m, omega = 20 rad/s, "
              "dry concrete)")


def run_figure(plant, name: str, segments) -> tuple[list[dict], dict, object]:
    """Sec. V with the paper's ``name`` weights (validated design, D7 regulation, exact
    metrics): the metric records next to the paper's values, the D6 diagnostics and the
    response."""
    run = nominal_run(jglocal.paper_weights(name), plant, segments)
    records = []
    for rec in run.records:
        paper_rise, paper_os = reg.PAPER_METRICS[(name, rec["wheel"], rec["signal"])]
        records.append({"figure": name, **rec, "paper_rise_time_ms": paper_rise,
                        "paper_overshoot_pct": paper_os})
    diag = run.design.diagnostics._asdict()
    diagnostics = {k: float(v) for k, v in diag.items() if k not in ("local_status", "status")}
    diagnostics["status"] = DesignStatus.describe(diag["status"])
    return records, diagnostics, run.response


def plot_figure(r, name: str, path: Path, zoom_ms: float) -> None:
    t_ms = r.t * 1e3
    x, x_star = r.x, r.x_star
    fig, axes = common.pyplot().subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    panels = [
        ("(a) driving force, odd wheel", 0, 0, "F [N]"),
        ("(b) driving force, even wheel", 1, 0, "F [N]"),
        ("(c) slip, odd wheel (first 1 ms clipped)", 0, 2, "slip ratio [-]"),
        ("(d) slip, even wheel (first 1 ms clipped)", 1, 2, "slip ratio [-]"),
    ]
    for ax, (title, wheel, col, ylabel) in zip(axes.flat, panels, strict=True):
        ax.plot(t_ms, x[:, wheel, col], color=X_COLOR, lw=1.4, label="x")
        ax.plot(t_ms, x[:, wheel, col + 1], color=Y_COLOR, lw=1.4, label="y")
        ax.axhline(x_star[wheel, col], color=X_REF_COLOR, ls=":", lw=2, label="x reference")
        ax.axhline(x_star[wheel, col + 1], color=Y_REF_COLOR, ls=":", lw=2, label="y reference")
        ax.set_xlim(0, zoom_ms)
        if col == 2:  # slips jump in the first ~0.2 ms; frame the rest (the spike is clipped)
            late = x[(t_ms > 1.0) & (t_ms < zoom_ms), wheel, col:col + 2]
            lo, hi = min(late.min(), x_star[wheel, col:col + 2].min()), late.max()
            pad = 0.15 * (hi - lo + 1e-9)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(title)
        ax.set_xlabel("time [ms]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"Section V, {name} weights, {PLANT_NOTE}", fontsize=10)
    common.save_figure(fig, path)


def write_outputs(out: Path, records: list[dict], diagnostics: dict) -> None:
    common.write_json(out / "section5_metrics.json", records)
    common.write_json(out / "section5_diagnostics.json", diagnostics)
    common.write_csv(out / "section5_metrics.csv", records)


def print_table(records: list[dict], diagnostics: dict) -> None:
    print("Section V on the default plant (D8, assumed). Rise time 10-90 % [ms], overshoot [%].")
    print(f"{'fig':5} {'wheel':5} {'sig':3} {'rise':>8} {'paper':>8} {'OS %':>8} {'paper':>8}"
          f" {'settle':>8}")
    for rec in records:
        print(f"{rec['figure']:5} {rec['wheel']:5} {rec['signal']:3} {rec['rise_time_ms']:8.3f} "
              f"{rec['paper_rise_time_ms']:8.3f} {rec['overshoot_pct']:8.2f} "
              f"{rec['paper_overshoot_pct']:8.2f} {rec['settling_time_ms']:8.2f}")
    for name, diag in diagnostics.items():
        print(f"{name}: global residual {diag['global_residual']:.2e}, min eig Q_total "
              f"{diag['min_eig_Q_total']:.3g}, spectral abscissa "
              f"{diag['spectral_abscissa']:.2f} rad/s, status {diag['status']}")


def main(argv=None) -> int:
    parser = common.parser(__doc__, "coarser time grid (seconds)")
    parser.add_argument("--zoom-ms", type=float, default=60.0, help="time axis of the plots")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    segments = reg.QUICK_GRID if args.quick else reg.DEFAULT_GRID
    plant = jglocal.default_plant()
    records, diagnostics = [], {}
    start = time.perf_counter()
    for name in FIGURES:
        recs, diagnostics[name], r = run_figure(plant, name, segments)
        records += recs
        plot_figure(r, name, args.out / f"section5_{name}.png", args.zoom_ms)
    elapsed = time.perf_counter() - start

    write_outputs(args.out, records, diagnostics)
    print_table(records, diagnostics)
    print(f"wrote {args.out} in {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
