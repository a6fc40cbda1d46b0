"""Evaluation and outputs of a vehicle-objective tuning run (``tune-gains --objective vehicle``).

Held-out scenarios are scored with the exact (non-smooth) metrics of
:func:`jglocal.closed_loop.run_metrics` on the fine simulation, for the initial, the paper's
Fig. 4 and the tuned weights. Figures: the maneuver's path and per-wheel slip on three named
roads (dry concrete, ice, split friction) for each weight set, and the held-out distributions.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

import jglocal
from jglocal import closed_loop, friction
from jglocal.params import Weights
from jglocal.vehicle import road_from_scenario
from tuning.config import TunerConfig
from tuning.report import gains_record, write_figure
from tuning.train import FitResult, atomic_write_text
from tuning.vehicle_objective import vehicle_setup

__all__ = ["VEHICLE_METRICS", "evaluate_vehicle", "vehicle_summary", "format_vehicle_table",
           "write_vehicle_gains", "plot_vehicle_paths", "plot_vehicle_distributions",
           "NAMED_ROADS"]

#: (field of RunMetrics, label, unit scale, unit)
VEHICLE_METRICS = (
    ("rms_path_error", "RMS path error", 1e3, "mm"),
    ("max_path_error", "max path error", 1e3, "mm"),
    ("final_error", "final error", 1e3, "mm"),
    ("max_heading_error", "max heading error", 1e3, "mrad"),
    ("peak_slip", "peak |slip|", 1.0, "-"),
    ("peak_torque", "peak |T|", 1.0, "N m"),
    ("rms_torque", "RMS torque", 1.0, "N m"),
)

NAMED_ROADS = ("uniform_dry_concrete", "uniform_ice", "split_left_ice")


def _controller(weights: Weights, cfg: TunerConfig, setup) -> closed_loop.Controller:
    return closed_loop.make_controller(weights, setup.nominal_road,
                                       torque_limit=cfg.vehicle.torque_limit)


def evaluate_vehicle(weights: Weights, scenarios: friction.Scenario, cfg: TunerConfig,
                     progress=None) -> dict:
    """Exact metrics of ``cfg.vehicle``'s maneuver for each scenario: a dict of numpy ``[S]``
    arrays (the :class:`~jglocal.closed_loop.RunMetrics` fields and ``status``)."""
    import jax

    setup = vehicle_setup(cfg)
    roads = jax.vmap(road_from_scenario)(scenarios)
    ctrl = _controller(weights, cfg, setup)
    metrics, status = closed_loop.simulate_many(
        setup.x0, setup.traj, setup.chassis, roads, ctrl, dt=cfg.vehicle.dt,
        num_steps=setup.num_steps, belief_is_road=cfg.vehicle.belief == "true",
        progress=progress)
    return {**metrics._asdict(), "status": status}


def vehicle_summary(results: dict[str, dict], tolerance_m: float = 0.05) -> list[dict]:
    """Rows ``{weights, metric, unit, median, p90, worst, mean}`` plus, per weight set, the
    fraction of scenarios whose max path error is within ``tolerance_m`` and the failures."""
    rows = []
    for name, res in results.items():
        for field, label, scale, unit in VEHICLE_METRICS:
            v = np.asarray(res[field], dtype=float) * scale
            rows.append({"weights": name, "metric": label, "unit": unit,
                         "median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                         "worst": float(np.max(v)), "mean": float(np.mean(v))})
        within = np.asarray(res["max_path_error"]) <= tolerance_m
        rows.append({"weights": name, "metric": f"within {1e3 * tolerance_m:.0f} mm",
                     "unit": "fraction", "median": float(np.mean(within)),
                     "p90": float("nan"), "worst": float("nan"),
                     "mean": float(np.mean(within))})
        rows.append({"weights": name, "metric": "flagged runs", "unit": "count",
                     "median": float(np.sum(np.asarray(res["status"]) != 0)),
                     "p90": float("nan"), "worst": float("nan"), "mean": float("nan")})
    return rows


def format_vehicle_table(rows: list[dict]) -> str:
    """A fixed-width text table of :func:`vehicle_summary` rows."""
    head = f"{'weights':<10} {'metric':<20} {'unit':<9} {'median':>10} {'p90':>10} {'worst':>10}"
    lines = [head, "-" * len(head)]
    for r in rows:
        def f(x):
            return f"{x:10.4g}" if np.isfinite(x) else f"{'':>10}"
        lines.append(f"{r['weights']:<10} {r['metric']:<20} {r['unit']:<9} {f(r['median'])} "
                     f"{f(r['p90'])} {f(r['worst'])}")
    return "\n".join(lines)


def write_vehicle_gains(path: Path, result: FitResult, plant, weights: dict[str, Weights],
                        maneuver_metrics: dict, rows: list[dict],
                        extra: dict | None = None) -> None:
    """``gains.json`` of a vehicle run (same layout as the section5 one): weights, the tuned
    fixed design's gains and D6 diagnostics, the maneuver on the named roads, the held-out
    summary, training facts, config and versions."""
    data = {
        "objective_kind": "vehicle",
        "plant": "jglocal.vehicle default chassis on friction scenarios; lower layer designed "
                 "on the SPEC D8 plant (assumed: the paper gives no values)",
        "maneuver": result.config.vehicle.maneuver,
        **gains_record(result, plant, weights, rows),
        "maneuver_metrics": maneuver_metrics,
    }
    data.update(extra or {})
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=True))


def plot_vehicle_paths(weights: dict[str, Weights], cfg: TunerConfig, path: Path) -> dict:
    """Path (X, Y) with the reference, and per-wheel |slip| over time, of the maneuver on
    :data:`NAMED_ROADS` for each weight set. Returns the runs' metrics (for gains.json)."""
    from tuning.report import _pyplot

    plt = _pyplot()
    setup = vehicle_setup(cfg)
    F_N = float(setup.chassis.m) * jglocal.params.GRAVITY / 4
    named = friction.named_scenarios(F_N)
    fig, axes = plt.subplots(2, len(NAMED_ROADS), figsize=(5 * len(NAMED_ROADS), 8))
    summary = {}
    for col, road_name in enumerate(NAMED_ROADS):
        road = road_from_scenario(named[road_name])
        ax_p, ax_s = axes[0, col], axes[1, col]
        for k, (name, w) in enumerate(weights.items()):
            ctrl = _controller(w, cfg, setup)
            if cfg.vehicle.belief == "true":
                ctrl = ctrl._replace(belief=road)
            run = closed_loop.simulate(setup.x0, setup.traj, setup.chassis, road, ctrl,
                                       dt=cfg.vehicle.dt, num_steps=setup.num_steps)
            x, ref, t = np.asarray(run.x), np.asarray(run.ref), np.asarray(run.t)
            if k == 0:
                ax_p.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="reference")
            ax_p.plot(x[:, 0], x[:, 1], color=f"C{k}", label=name)
            ax_s.plot(t, np.max(np.abs(np.asarray(run.slip)), axis=1), color=f"C{k}",
                      label=name)
            summary[f"{road_name}/{name}"] = {
                k2: float(v) for k2, v in closed_loop.run_metrics(run)._asdict().items()}
        ax_p.set_title(f"{cfg.vehicle.maneuver} on {road_name}")
        ax_p.set_xlabel("X (m)")
        ax_p.set_ylabel("Y (m)")
        ax_p.axis("equal")
        ax_p.legend(fontsize=8)
        ax_s.set_yscale("log")
        ax_s.set_xlabel("t (s)")
        ax_s.set_ylabel("max over wheels |slip|")
    write_figure(fig, path)
    return summary


def plot_vehicle_distributions(results: dict[str, dict], path: Path) -> None:
    """Held-out CDFs of RMS path error, peak slip and RMS torque for each weight set."""
    from tuning.report import _pyplot

    plt = _pyplot()
    fields = (("rms_path_error", "RMS path error (m)"), ("peak_slip", "peak |slip|"),
              ("rms_torque", "RMS torque (N m)"))
    fig, axes = plt.subplots(1, len(fields), figsize=(5 * len(fields), 4))
    for ax, (field, label) in zip(axes, fields, strict=True):
        for k, (name, res) in enumerate(results.items()):
            v = np.sort(np.asarray(res[field], dtype=float))
            ax.step(v, np.arange(1, v.size + 1) / v.size, where="post", color=f"C{k}",
                    label=name)
        ax.set_xscale("log")
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of held-out scenarios")
        ax.legend(fontsize=8)
    write_figure(fig, path)
