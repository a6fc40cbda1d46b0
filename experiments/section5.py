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

import argparse
import csv
import json
import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import jax  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.hlqr import DesignStatus  # noqa: E402

X_COLOR, Y_COLOR = "tab:blue", "tab:red"
X_REF_COLOR, Y_REF_COLOR = "gold", "tab:purple"


def run_figure(plant, name: str, segments):
    weights = jglocal.paper_weights(name)
    d = jglocal.design(plant, weights)  # validates; raises naming the quantity on bad input
    simulate = jax.jit(reg.simulate_regulation, static_argnums=2)
    r = simulate(d, reg.targets(plant.num_wheels), segments)
    m = jax.jit(reg.step_metrics)(r)
    return d, r, m


def plot_figure(r, name: str, path: Path, zoom_ms: float) -> None:
    t_ms = np.asarray(r.t) * 1e3
    x = np.asarray(r.x)
    x_star = np.asarray(r.x_star)
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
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
    fig.suptitle(
        f"Section V, {name} weights, default plant (D8, assumed: m = 50 kg, r = 0.05 m, "
        "omega = 20 rad/s, dry concrete)",
        fontsize=10,
    )
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--quick", action="store_true", help="coarser time grid (seconds)")
    parser.add_argument("--zoom-ms", type=float, default=60.0, help="time axis of the plots")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    segments = reg.QUICK_GRID if args.quick else reg.DEFAULT_GRID
    plant = jglocal.default_plant()
    records, diagnostics = [], {}
    start = time.perf_counter()
    for name in ("fig4", "fig5"):
        d, r, m = run_figure(plant, name, segments)
        plot_figure(r, name, args.out / f"section5_{name}.png", args.zoom_ms)
        diag = d.diagnostics
        diagnostics[name] = {
            "global_residual": float(diag.global_residual),
            "min_eig_Q_total": float(diag.min_eig_Q_total),
            "min_eig_R_total": float(diag.min_eig_R_total),
            "spectral_abscissa": float(diag.spectral_abscissa),
            "local_residual": float(diag.local_residual),
            "status": DesignStatus.describe(int(diag.status)),
        }
        for wheel, wi in reg.REPORTED_WHEELS.items():
            for signal, si in reg.SIGNALS.items():
                paper_rise, paper_os = reg.PAPER_METRICS[(name, wheel, signal)]
                records.append({
                    "figure": name,
                    "wheel": wheel,
                    "signal": signal,
                    "rise_time_ms": float(m.rise_time[wi, si]) * 1e3,
                    "overshoot_pct": float(m.overshoot[wi, si]),
                    "settling_time_ms": float(m.settling_time[wi, si]) * 1e3,
                    "paper_rise_time_ms": paper_rise,
                    "paper_overshoot_pct": paper_os,
                })
    elapsed = time.perf_counter() - start

    (args.out / "section5_metrics.json").write_text(json.dumps(records, indent=2))
    (args.out / "section5_diagnostics.json").write_text(json.dumps(diagnostics, indent=2))
    with open(args.out / "section5_metrics.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)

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
    print(f"wrote {args.out} in {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
