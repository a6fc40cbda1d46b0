"""What every tuning run writes, whatever its objective: ``gains.json``, the held-out tables,
the loss figure, and the helpers objectives use for their own figures.

Every file is written atomically (:mod:`tuning.io`). ``gains.json`` holds the objective's name,
the tuned and initial weights, the gains ``F_l,i, F_u,i, F_pu,i`` and the network gain of the
tuned design on the nominal plant with its D6 diagnostics (docs/design.md#D6), the held-out
summary, training facts, the full config and the package versions, plus what the objective adds
(:attr:`tuning.objectives.Evaluation.extra`). matplotlib is imported lazily, with the Agg
backend.
"""

from __future__ import annotations

import io
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jglocal.hlqr import design
from jglocal.params import Weights, static_normal_load
from tuning.config import config_to_dict, dumps_toml
from tuning.io import atomic_write_bytes, atomic_write_text, versions

__all__ = ["PLANT_LABEL", "plant_label", "robot_record", "plant_record",
           "weights_to_json", "weights_from_json", "load_weights",
           "design_to_json", "gains_record", "write_gains", "write_tables", "plot_loss",
           "pyplot", "write_figure"]

#: How figures and records name the design plant (docs/design.md#D8: an assumption).
PLANT_LABEL = "default plant, docs/design.md#D8 (assumed)"

GLOBAL_WEIGHTS = ("r_g1", "r_g2", "r_pg1", "r_pg2")


def weights_to_json(w: Weights) -> dict:
    return {"Q": np.asarray(w.Q).tolist(), "R": np.asarray(w.R).tolist(),
            **{k: float(getattr(w, k)) for k in GLOBAL_WEIGHTS}}


def weights_from_json(data: dict) -> Weights:
    """Inverse of :func:`weights_to_json`."""
    return Weights(Q=jnp.asarray(data["Q"], dtype=float), R=jnp.asarray(data["R"], dtype=float),
                   **{k: float(data[k]) for k in GLOBAL_WEIGHTS})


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


def plant_label(problem) -> str:
    """How figures and records name the plant: the default plant (an assumption, D8) or the
    user's robot by its numbers."""
    from tuning.config import RoadConfig, RobotConfig

    cfg = problem.config
    if cfg.robot == RobotConfig() and (cfg.road.surface, cfg.road.slip) == \
            (RoadConfig().surface, RoadConfig().slip):
        return PLANT_LABEL
    r = cfg.robot
    return (f"robot {r.mass:g} kg, wheels r = {r.wheel_radius:g} m, I_w = {r.wheel_inertia:g} "
            f"kg m^2, on {cfg.road.surface.replace('_', ' ')} at slip {cfg.road.slip:g}")


def robot_record(cfg) -> dict:
    """The ``[robot]`` keys by value (what ``gains.json`` records as ``"robot"``)."""
    return {k: (list(v) if isinstance(v, tuple) else v)
            for k, v in config_to_dict(cfg)["robot"].items()}


def plant_record(problem) -> dict:
    """The numbers the design used (``gains.json``'s ``"plant"``): m, r, I_w, alpha, tire lags,
    operating point, ``S_t`` and ``b`` per wheel and axis, static normal load, nominal surface
    and operating slip, the Sec. V references and the assumption behind them."""
    p, cfg = problem.nominal, problem.config
    v = p.vehicle
    return {
        "label": plant_label(problem),
        "m_kg": float(v.m), "r_m": float(v.r), "I_w_kg_m2": float(v.I_w),
        "alpha_rad": float(v.alpha),
        "tau_s": np.asarray(p.tire.tau).tolist(), "S_t_N": np.asarray(p.tire.S_t).tolist(),
        "b_N": np.asarray(p.tire.b).tolist(),
        "omega_rad_s": np.asarray(p.op.omega).tolist(), "phi_rad": float(p.op.phi),
        "phi_dot_rad_s": float(p.op.phi_dot),
        "normal_load_N": static_normal_load(v.m, p.num_wheels),
        "surface": cfg.road.surface, "slip": cfg.road.slip,
        "targets_x_star": np.asarray(problem.targets).tolist(),
        "state_order": ["F_x (N)", "F_y (N)", "lambda_x (-)", "lambda_y (-)"],
        "assumed": "the paper gives no plant values: these are the robot's keys (docs/design.md"
                   "#D8 defaults where not given)",
    }


def gains_record(objective, result, evaluation) -> dict:
    """The part of ``gains.json`` every objective writes."""
    cfg = objective.problem.config
    return {
        "objective_kind": objective.name,
        "robot": robot_record(cfg),
        "plant": plant_record(objective.problem),
        "tuned_weights": weights_to_json(evaluation.weights["tuned"]),
        "initial_weights": weights_to_json(evaluation.weights["initial"]),
        "tuned_design": design_to_json(objective.problem.nominal, evaluation.weights["tuned"]),
        "heldout_summary": evaluation.rows,
        "heldout_seed": cfg.seed + cfg.scenarios.heldout_seed_offset,
        "training": {"best_loss": result.best_loss, "steps_done": result.steps_done,
                     "skipped_steps": result.skipped, "stopped_early": result.stopped_early,
                     "compile_s": result.compile_s, "run_s": result.run_s},
        "wall_time_s": {"fit": result.run_s, "compile": result.compile_s,
                        "evaluate": evaluation.seconds},
        "config": config_to_dict(result.config),
        "config_toml": dumps_toml(result.config),
        "versions": versions(),
    }


def write_gains(path: Path, objective, result, evaluation, head: dict | None = None) -> None:
    """``gains.json``: ``head`` (what the objective puts first), :func:`gains_record`, then the
    evaluation's ``extra`` records."""
    data = {**(head or {}), **gains_record(objective, result, evaluation), **evaluation.extra}
    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=True))


def export_controller(problem, weights):
    """``(schedule, None)``: the lower layer of ``weights`` on the problem's design plant as a
    :class:`jglocal_rt.GainSchedule` at ``[export]``'s rate and wheel speeds (D16), or
    ``(None, reason)`` when the export is refused (the sampled loop is unstable there, or a
    design fails)."""
    from jglocal import export
    from jglocal.riccati import CareError

    cfg = problem.config
    robot = cfg.robot.robot()
    info = {"objective_kind": cfg.objective_kind, "weights": "tuned", "plant": plant_label(problem),
            "surface": cfg.road.surface, "slip": cfg.road.slip,
            "design_wheel_speed_rad_s": robot.wheel_speed, "mass_kg": robot.mass}
    try:
        schedule = export.export_schedule(
            problem.nominal, weights, control_rate_hz=cfg.export.control_rate_hz,
            wheel_speeds=cfg.export.wheel_speeds or None, torque_limit=robot.torque_limit,
            info=info)
    except (export.ExportError, CareError) as err:
        return None, str(err)
    return schedule, None


def write_exports(out: Path, schedule, formats) -> tuple[str, ...]:
    """``controller.h`` (``"c"``) and ``controller.npz`` (``"npz"``) in ``out``, atomically."""
    from jglocal import export

    written = []
    if "c" in formats:
        atomic_write_text(Path(out) / "controller.h", export.c_header(schedule))
        written.append("controller.h")
    if "npz" in formats:
        buf = io.BytesIO()
        schedule.save_npz(buf)
        atomic_write_bytes(Path(out) / "controller.npz", buf.getvalue())
        written.append("controller.npz")
    return tuple(written)


def write_tables(out: Path, evaluation) -> None:
    """``heldout_table.txt`` and ``heldout_summary.json``."""
    atomic_write_text(Path(out) / "heldout_table.txt", evaluation.table + "\n")
    atomic_write_text(Path(out) / "heldout_summary.json", json.dumps(evaluation.rows, indent=2))


def pyplot():
    """``matplotlib.pyplot`` with the Agg backend (nothing is ever shown)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def log_x(ax) -> None:
    """A logarithmic x axis (call it after plotting) whose labels stay legible over a narrow
    range: below three decades, labelled ticks at 1, 2 and 5 times the powers of ten in plain
    numbers, the minor ticks unlabelled; above, matplotlib's own powers of ten. (Left to itself,
    matplotlib labels every minor tick when an axis spans less than about a decade, and the
    labels overlap.)"""
    _log_axis(ax, "x")


def log_y(ax) -> None:
    """:func:`log_x` for the y axis."""
    _log_axis(ax, "y")


def _log_axis(ax, which: str) -> None:
    from matplotlib import ticker

    getattr(ax, f"set_{which}scale")("log")
    lo, hi = getattr(ax, f"get_{which}lim")()
    if hi > 1e3 * lo:  # over three decades matplotlib labels the powers of ten: legible
        return
    axis = getattr(ax, f"{which}axis")
    axis.set_major_locator(ticker.LogLocator(base=10.0, subs=(1.0, 2.0, 5.0), numticks=30))
    axis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(ticker.NullFormatter())


def write_figure(fig, path: Path) -> None:
    """Save a figure atomically as PNG and close it."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    pyplot().close(fig)
    atomic_write_bytes(Path(path), buf.getvalue())


def plot_loss(objective, history: list[dict], path: Path) -> None:
    """The training loss and best loss, and the objective's :attr:`curves`, per step."""
    plt = pyplot()
    steps = [r["step"] for r in history]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    axes[0].plot(steps, [r["loss"] for r in history], label="loss")
    axes[0].plot(steps, [r["best_loss"] for r in history], "--", label="best")
    axes[0].set_xlabel("step")
    axes[0].set_ylabel("aggregated loss (training scenarios)")
    axes[0].legend()
    axes[0].grid(alpha=0.3)
    for column, label, scale in objective.curves:
        axes[1].plot(steps, [scale * r[column] for r in history], label=label)
    axes[1].set_xlabel("step")
    axes[1].legend()
    axes[1].grid(alpha=0.3)
    fig.suptitle(f"Tuning ({objective.name} objective) on training scenarios, "
                 f"{plant_label(objective.problem)}", fontsize=10)
    write_figure(fig, path)
