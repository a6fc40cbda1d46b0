"""What a tuning run writes: ``gains.json``, ``history.csv`` and the figures.

Every file is written atomically (temporary file, then rename). ``gains.json`` holds the tuned
weights, the resulting gains ``F_l,i, F_u,i, F_pu,i`` and network gain at the nominal plant, the
SPEC D6 diagnostics, before/after metrics (nominal plant and held-out scenarios, exact), the
full config and the package versions. matplotlib is imported lazily, with the Agg backend.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jglocal import section5 as s5
from jglocal.hlqr import design
from jglocal.params import Weights
from tuning.config import config_to_dict, dumps_toml
from tuning.evaluate import METRICS, ScenarioMetrics
from tuning.train import FitResult, atomic_write_text, versions

__all__ = ["weights_to_json", "weights_from_json", "load_weights", "design_to_json",
           "gains_record", "write_gains", "plot_loss", "plot_responses", "plot_distributions",
           "write_figure"]


def weights_to_json(w: Weights) -> dict:
    return {"Q": np.asarray(w.Q).tolist(), "R": np.asarray(w.R).tolist(),
            **{k: float(getattr(w, k)) for k in ("r_g1", "r_g2", "r_pg1", "r_pg2")}}


def weights_from_json(data: dict) -> Weights:
    """Inverse of :func:`weights_to_json`."""
    return Weights(Q=jnp.asarray(data["Q"], dtype=float), R=jnp.asarray(data["R"], dtype=float),
                   **{k: float(data[k]) for k in ("r_g1", "r_g2", "r_pg1", "r_pg2")})


def load_weights(path: str | Path, which: str = "tuned") -> Weights:
    """The ``which`` (``"tuned"`` or ``"initial"``) weights of a ``gains.json`` written by
    ``tune-gains``; ``ValueError`` names a missing file or key."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"gains file {path} does not exist")
    data = json.loads(path.read_text())
    key = f"{which}_weights"
    if key not in data:
        raise ValueError(f"{path} has no {key!r} entry (keys: {', '.join(sorted(data))})")
    return weights_from_json(data[key])


def design_to_json(plant, w: Weights) -> dict:
    d = design(plant, w)
    diag = d.diagnostics
    return {
        "F_l": np.asarray(d.F_l).tolist(), "F_u": np.asarray(d.F_u).tolist(),
        "F_pu": np.asarray(d.F_pu).tolist(), "F": np.asarray(d.F).tolist(),
        "diagnostics": {
            "global_riccati_residual": float(diag.global_residual),
            "min_eig_Q_total": float(diag.min_eig_Q_total),
            "min_eig_R_total": float(diag.min_eig_R_total),
            "spectral_abscissa": float(diag.spectral_abscissa),
            "local_residual": float(diag.local_residual),
            "status": int(diag.status),
        },
    }


def gains_record(result: FitResult, plant, weights: dict[str, Weights],
                 heldout_rows: list[dict]) -> dict:
    """The part of ``gains.json`` every objective writes: initial and tuned weights, gains and
    D6 diagnostics of the tuned design, the held-out summary, training facts, config and
    versions."""
    return {
        "tuned_weights": weights_to_json(weights["tuned"]),
        "initial_weights": weights_to_json(weights["initial"]),
        "tuned_design": design_to_json(plant, weights["tuned"]),
        "heldout_summary": heldout_rows,
        "training": {"best_loss": result.best_loss, "steps_done": result.steps_done,
                     "skipped_steps": result.skipped, "stopped_early": result.stopped_early,
                     "compile_s": result.compile_s, "run_s": result.run_s},
        "config": config_to_dict(result.config),
        "config_toml": dumps_toml(result.config),
        "versions": versions(),
    }


def write_gains(path: Path, result: FitResult, plant, weights: dict[str, Weights],
                nominal: dict[str, dict], heldout_rows: list[dict], extra: dict | None = None):
    """``gains.json`` of a section5 run: :func:`gains_record` plus the exact before/after
    metrics on the nominal plant."""
    data = {"plant": "SPEC D8 default plant (assumed: the paper gives no values)",
            **gains_record(result, plant, weights, heldout_rows), "nominal_metrics": nominal}
    data.update(extra or {})
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=True))


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_figure(fig, path: Path) -> None:
    """Save a figure atomically as PNG and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    _pyplot().close(fig)
    from tuning.train import _atomic_write_bytes

    _atomic_write_bytes(Path(path), buf.getvalue())


def plot_loss(history: list[dict], path: Path) -> None:
    plt = _pyplot()
    steps = [r["step"] for r in history]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    axes[0].plot(steps, [r["loss"] for r in history], label="loss")
    axes[0].plot(steps, [r["best_loss"] for r in history], "--", label="best")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("aggregated loss (training scenarios)")
    axes[0].legend()
    axes[0].grid(alpha=0.3)
    if history and "path_mm" in history[0]:  # vehicle objective
        axes[1].plot(steps, [r["path_mm"] for r in history], label="mean RMS path error [mm]")
        axes[1].plot(steps, [r["heading_mrad"] for r in history],
                     label="mean RMS heading error [mrad]")
        axes[1].plot(steps, [r["slip_ratio"] for r in history],
                     label="soft peak slip / friction-peak slip")
        axes[1].plot(steps, [r["rms_torque"] for r in history], label="mean RMS torque [N m]")
    else:
        axes[1].plot(steps, [r["rise_ms"] for r in history], label="mean soft rise time [ms]")
        axes[1].plot(steps, [r["overshoot_pct"] / 10 for r in history],
                     label="mean soft overshoot [10 %]")
        axes[1].plot(steps, [r["margin"] / 10 for r in history],
                     label="stability margin [10/s]")
    axes[1].set_xlabel("step")
    axes[1].legend()
    axes[1].grid(alpha=0.3)
    fig.suptitle("Tuning on training scenarios, SPEC D8 plant (assumed)", fontsize=10)
    write_figure(fig, path)


def plot_responses(plant, weights: dict[str, Weights], path: Path, zoom_ms: float = 60) -> None:
    """Sec. V force responses (odd and even wheel, F_x and F_y) for each weight set."""
    import jax

    plt = _pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True, sharex=True)
    styles = ["-", "--", ":", "-."]
    sim = jax.jit(s5.response, static_argnums=2)
    for k, (name, w) in enumerate(weights.items()):
        _, r = sim(plant, w, s5.DEFAULT_GRID)
        t = np.asarray(r.t) * 1e3
        x = np.asarray(r.x)
        for row, (wheel, wi) in enumerate(s5.REPORTED_WHEELS.items()):
            for col, (signal, si) in enumerate(s5.SIGNALS.items()):
                ax = axes[row, col]
                ax.plot(t, x[:, wi, si], styles[k % 4], label=name)
                if k == 0:
                    ax.axhline(float(r.x_star[wi, si]), color="gray", ls=":", lw=1)
                    ax.set_title(f"{signal}, {wheel} wheel")
    for ax in axes.flat:
        ax.set_xlim(0, zoom_ms)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time [ms]")
    axes[0, 0].legend()
    fig.suptitle("Sec. V responses on the nominal plant (SPEC D8, assumed)", fontsize=10)
    write_figure(fig, path)


def plot_distributions(results: dict[str, ScenarioMetrics], path: Path) -> None:
    """Box plots of each exact metric over held-out scenarios, per weight set."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(METRICS), figsize=(14, 4.5), constrained_layout=True)
    names = list(results)
    for ax, metric in zip(axes, METRICS, strict=True):
        data = []
        for n in names:
            v = getattr(results[n], metric)[results[n].status == 0].ravel()
            data.append(v[np.isfinite(v)])
        ax.boxplot(data, tick_labels=names, showfliers=True)
        ax.set_title(metric.replace("_", " "))
        ax.set_yscale("log" if metric != "overshoot_pct" else "linear")
        ax.grid(alpha=0.3)
    fig.suptitle("Held-out friction scenarios (all wheels, F_x and F_y): exact metrics; "
                 "SPEC D8 plant (assumed)", fontsize=10)
    write_figure(fig, path)
