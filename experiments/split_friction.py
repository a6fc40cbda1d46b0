"""Split friction: accelerating from rest with the left wheels on ice and the right on dry concrete.

The case glocal coordination exists for: the wheels on each side can transmit very different
forces, and an uncoordinated lower layer turns the difference into a yaw moment. The vehicle
(:func:`jglocal.params.default_vehicle`, 50 kg, an assumption) drives the straight maneuver of
:mod:`jglocal.trajectory` from rest on ``friction.named_scenarios(m g / 4)["split_left_ice"]``
(wheels 1 FL and 4 RL on ice); the controller knows the road. Controllers (hierarchical LQR
lower layer, :mod:`jglocal.closed_loop`):

* ``glocal``: :func:`jglocal.params.vehicle_weights` (all four global weights 0.01, the paper's);
* ``glocal_strong``: the same with global weights 1.0 (stronger coupling between the wheels);
* ``local_only``: global weights 0 (``r_g = r_pg = 0``: every wheel on its own);
* ``tuned``: weights from ``--gains PATH`` (a ``tune-gains`` output), else tuned here with the
  vehicle objective on the straight maneuver (``--tune``; in-process, as ``tune-gains`` does:
  :func:`tuning.train.fit`, the held-out evaluation and the report, into ``tune_vehicle/``),
  else left out with the reason recorded;
* ``tuned_local_only``: the tuned weights with the global weights set to 0 (with a tuned row
  only), which separates what the tuned *coupling* does from what its local weights do;
* ``paper_fig4``: the paper's Fig. 4 weights (table only: they saturate the torque).

Each runs with the lower layer designed once (``fixed``) and gain-scheduled (``scheduled``).
Consistency checks, both run for every controller: the mirrored road (``split_right_ice``) must
flip the sign of the yaw; and the road rotated by 180 degrees (``split_right_ice`` driven
backwards, ``split_right_ice_reverse``) must give the same yaw and the opposite lateral drift
exactly, since the plant and the controller are symmetric under that rotation.

Writes to ``--out``:

* ``split_friction_metrics.json`` / ``.csv``: per (scenario, controller, lower_layer): yaw
  deviation (max ``|phi|``, final ``phi``, rad), lateral drift (max ``|Y|``, final ``Y``, m), every
  :class:`jglocal.closed_loop.RunMetrics` field, peak ``|slip|`` per wheel, status;
* ``split_friction_verdict.json``: per lower layer and controller, the ratios local_only /
  controller of max ``|phi|``, final ``|phi|``, max ``|Y|`` and final ``|Y|`` (> 1: the controller
  yaws or drifts less) and the percentage reductions, computed from the table; for the tuned
  weights, the same ratios without / with their coupling; the mirror and rotation checks; the
  tuned weights' source (or null and why); a time-step check (``dt_check``: glocal and Fig. 4
  weights at dt and dt / 4, main scenario, fixed lower layer,
  :func:`jglocal.closed_loop.step_convergence`);
* figures ``split_friction_yaw.png`` (yaw and Y over time per controller),
  ``split_friction_path.png`` (X, Y path with Y magnified, heading arrows),
  ``split_friction_slip.png`` (per-wheel slip), ``split_friction_mirror.png`` (the checks).

Usage::

    python experiments/split_friction.py --out results/split_friction [--quick]
        [--gains PATH | --tune {auto,require,off}]
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 and the XLA CPU workaround, before any JAX computation

import common  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import closed_loop as cl  # noqa: E402
from jglocal import friction, params  # noqa: E402
from jglocal import trajectory as tr  # noqa: E402
from jglocal import vehicle as vh  # noqa: E402

plt = common.pyplot()

LOWER_LAYERS = {"fixed": False, "scheduled": True}
SCHEDULE_EVERY = 20  # steps between redesigns of the scheduled lower layer
MAIN, MIRROR, ROTATED = "split_left_ice", "split_right_ice", "split_right_ice_reverse"
BASELINE = "local_only"
PLOTTED = ("glocal", "glocal_strong", "local_only", "tuned")  # paper_fig4: table only
COLORS = {"glocal": "tab:blue", "glocal_strong": "tab:green", "local_only": "tab:red",
          "tuned": "tab:purple", "paper_fig4": "0.4"}
WHEEL_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")
ARROW_EVERY_S = 0.5
VERDICT_METRICS = ("max_abs_yaw", "final_abs_yaw", "max_abs_Y", "final_abs_Y")
NOTE = "50 kg mecanum chassis (assumed), wheels 1 and 4 (left) on ice, controller knows the road"
FULL = {"distance": 2.0, "duration": 4.0, "hold": 1.0, "tune_steps": 60, "tune_scenarios": 16}
QUICK = {"distance": 1.0, "duration": 2.0, "hold": 0.5, "tune_steps": 2, "tune_scenarios": 2}


def build_parser():
    parser = common.parser(__doc__, "a shorter run (seconds)")
    parser.add_argument("--gains", type=Path, help="gains.json of a tune-gains run (tuned row)")
    parser.add_argument("--tune", choices=["auto", "require", "off"], default="auto",
                        help="without --gains: tune in-process with the vehicle objective; auto "
                             "records why when that is unavailable, require fails instead")
    parser.add_argument("--tune-steps", type=int, help="in-process tuning steps")
    parser.add_argument("--tune-scenarios", type=int, help="in-process training scenarios")
    parser.add_argument("--tune-timeout", type=float, default=3600.0,
                        help="seconds the in-process tuning may take (checked after each "
                             "optimizer step)")
    return parser


# -------------------------------------------------------------------------------- tuned row
class TuneFailed(Exception):
    """The in-process tuning gave no weights; the message says why."""


def tune(cfg, tune_dir: Path, timeout_s: float) -> Path:
    """What ``tune-gains`` does (``tuning.cli.run``), in-process and quiet: fit (checkpoints
    and ``history.csv`` in ``tune_dir``), held-out evaluation, report. Returns the path of
    ``gains.json``; raises :class:`TuneFailed` with the reason."""
    from tuning import objectives, train
    from tuning.config import dumps_toml

    tune_dir.mkdir(parents=True, exist_ok=True)
    (tune_dir / "config.toml").write_text(dumps_toml(cfg))
    start = time.perf_counter()

    def stop_at_timeout(step, state, row):
        if time.perf_counter() - start > timeout_s:
            raise KeyboardInterrupt  # fit writes a checkpoint and raises Interrupted

    try:
        with warnings.catch_warnings():
            # quiet, as tune-gains --quiet in a child process was: its held-out comparison
            # warns that the Fig. 4 weights need a shorter step (this script's table says so)
            warnings.simplefilter("ignore", UserWarning)
            objective = objectives.build(cfg)
            result = train.fit(cfg, objective, tune_dir, progress=False,
                               callback=stop_at_timeout)
            objective.report(tune_dir, result, objective.evaluate(result, lambda msg: None))
    except train.Interrupted as stop:
        raise TuneFailed(f"tuning did not finish in {timeout_s:g} s (stopped at step "
                         f"{stop.result.steps_done}; checkpoint in {tune_dir})") from None
    except Exception as exc:  # a failed tuning leaves the experiment without a tuned row
        raise TuneFailed(f"tuning failed: {type(exc).__name__}: {exc}") from exc
    if not (tune_dir / "gains.json").is_file():
        raise TuneFailed(f"tuning wrote no gains.json to {tune_dir}")
    return tune_dir / "gains.json"


def tuned_weights(args, out: Path, sizes: dict) -> tuple[params.Weights | None, dict]:
    """The tuned weights and a record of where they came from (``weights`` None: no row).

    Without ``--gains`` the weights are tuned here with the vehicle objective on the straight
    maneuver (:func:`tune`); its ``gains.json`` supplies them."""
    from tuning import report
    from tuning.config import ConfigError, config_from_dict

    if args.gains is not None:
        data = json.loads(Path(args.gains).read_text())
        record = {"source": f"--gains {args.gains}"}
        if "config" in data:
            record["trained_on_split_left_ice"] = trained_on_main(config_from_dict(data["config"]))
        return report.load_weights(args.gains), record
    if args.tune == "off":
        return None, {"source": None, "reason": "--tune off"}
    steps = args.tune_steps or sizes["tune_steps"]
    count = args.tune_scenarios or sizes["tune_scenarios"]
    spec = {"objective_kind": "vehicle", "steps": steps, "checkpoint_every": min(steps, 10),
            "scenarios": {"count": count, "heldout": count}, "vehicle": {"maneuver": "straight"}}
    tune_dir = out / "tune_vehicle"
    record = {"source": "tuning.train.fit, vehicle objective (in-process, as tune-gains)",
              "config": spec, "out": str(tune_dir)}
    print(f"tuning the vehicle objective in-process ({steps} steps, {count} scenarios) -> "
          f"{tune_dir}", flush=True)
    try:
        cfg = config_from_dict(spec)
        gains = tune(cfg, tune_dir, args.tune_timeout)
    except ConfigError as exc:
        reason = f"tune-gains has no vehicle objective: {exc}"
    except TuneFailed as exc:
        reason = str(exc)
    else:
        record["trained_on_split_left_ice"] = trained_on_main(cfg)
        return report.load_weights(gains), record
    if args.tune == "require":
        raise SystemExit(f"split_friction: --tune require: {reason}")
    return None, {**record, "source": None, "reason": reason}


def trained_on_main(cfg) -> bool:
    """Whether a tuner config's training batch contains the main scenario (the named scenarios
    replace the first ``round(named_fraction * count)`` draws, cycled): then the tuned row is
    an in-sample result."""
    from tuning.scenarios import named_batch

    names, _ = named_batch(cfg.scenarios, 1.0)
    n_named = int(round(cfg.scenarios.named_fraction * cfg.scenarios.count))
    return MAIN in {names[k % len(names)] for k in range(n_named)}


def controller_weights(args, sizes: dict) -> tuple[dict, params.Weights | None, dict, float]:
    """Every controller's weights (module docstring), the tuned ones (or None), their record
    and the seconds the tuning took."""
    weights = {"glocal": params.vehicle_weights(),
               "glocal_strong": params.vehicle_weights(r_global=1.0),
               "local_only": params.vehicle_weights(r_global=0.0)}
    t_tune = time.perf_counter()
    tuned, record = tuned_weights(args, args.out, sizes)
    t_tune = time.perf_counter() - t_tune
    if tuned is not None:
        weights["tuned"] = tuned
        # the same weights without coupling: how much of "tuned" is glocal coordination
        weights["tuned_local_only"] = tuned._replace(r_g1=0.0, r_g2=0.0, r_pg1=0.0, r_pg2=0.0)
        from tuning.report import weights_to_json

        record["weights"] = weights_to_json(tuned)
    else:
        print(f"note: no tuned row ({record['reason']})")
    weights["paper_fig4"] = params.paper_weights("fig4")
    return weights, tuned, record, t_tune


# ------------------------------------------------------------------------------- simulation
def build_cases(sizes: dict) -> tuple[dict, dict]:
    """Roads and trajectories of the main, mirrored and rotated scenarios."""
    F_N = params.static_normal_load(params.default_vehicle().m)
    named = friction.named_scenarios(F_N)
    roads = {MAIN: vh.road_from_scenario(named[MAIN]),
             MIRROR: vh.road_from_scenario(named[MIRROR])}
    roads[ROTATED] = roads[MIRROR]
    d = sizes["distance"]
    forward = tr.straight(distance=d, duration=sizes["duration"], hold=sizes["hold"])
    trajs = {MAIN: forward, MIRROR: forward,
             ROTATED: tr.straight(distance=-d, duration=sizes["duration"], hold=sizes["hold"])}
    return roads, trajs


def run_one(traj, road, weights, scheduled: bool) -> cl.VehicleRun:
    ctrl = cl.make_controller(weights, road)
    run = cl.simulate(vh.rest_state(), traj, params.default_vehicle(), road, ctrl,
                      scheduled=scheduled, schedule_every=SCHEDULE_EVERY)
    return jax.device_get(run)


def pose_deviation(run: cl.VehicleRun) -> dict:
    """Yaw deviation (rad) and lateral drift (m) of a run whose reference keeps ``phi = Y =
    0``: max ``|.|``, final and signed peak values, and the final X."""
    x = np.asarray(run.x)
    return {"max_abs_yaw": float(np.max(np.abs(x[:, 2]))), "final_yaw": float(x[-1, 2]),
            "peak_yaw": float(x[np.argmax(np.abs(x[:, 2])), 2]),
            "max_abs_Y": float(np.max(np.abs(x[:, 1]))), "final_Y": float(x[-1, 1]),
            "peak_Y": float(x[np.argmax(np.abs(x[:, 1])), 1]),
            "final_X": float(x[-1, 0])}


def row_for(scenario: str, controller: str, lower: str, run: cl.VehicleRun) -> dict:
    peak = np.max(np.abs(np.asarray(run.slip)), axis=0)
    return {
        "scenario": scenario, "controller": controller, "lower_layer": lower,
        **pose_deviation(run),
        **{k: float(v) for k, v in cl.run_metrics(run)._asdict().items()},
        **{f"peak_slip_w{i + 1}": float(v) for i, v in enumerate(peak)},
        "status": cl.RunStatus.describe(int(run.status)),
    }


def simulate_all(trajs: dict, roads: dict, weights: dict) -> tuple[dict, list[dict]]:
    """Every (scenario, controller, lower layer) run and its table row."""
    runs, records = {}, []
    for scen in (MAIN, MIRROR, ROTATED):
        for name in weights:
            for lower, scheduled in LOWER_LAYERS.items():
                run = run_one(trajs[scen], roads[scen], weights[name], scheduled)
                runs[(scen, name, lower)] = run
                records.append(row_for(scen, name, lower, run))
    return runs, records


def step_check(traj, road, weights: dict, dts: list[float]) -> list[dict]:
    """Each controller on the main scenario (fixed lower layer) at every step in ``dts``
    (coarsest first); ``converged``: the coarsest step's max |yaw| and max |Y| are within 10 %
    (+ 1e-4 rad or m) of the finest step's."""
    def measure(run):
        dev = pose_deviation(run)
        return {"max_abs_yaw": dev["max_abs_yaw"], "max_abs_Y": dev["max_abs_Y"],
                "rms_path_error": float(cl.run_metrics(run).rms_path_error)}

    ctrls = {name: cl.make_controller(w, road) for name, w in weights.items()}
    rows, _ = cl.step_convergence(vh.rest_state(), traj, params.default_vehicle(), road, ctrls,
                                  dts, measure=measure, keys=("max_abs_yaw", "max_abs_Y"),
                                  rtol=0.1, atol=1e-4)
    return rows


def verdict(records: list[dict], controllers: list[str]) -> dict:
    """Ratios local_only / controller and reductions (%) on the main scenario, from the table."""
    rows = {(r["controller"], r["lower_layer"]): r for r in records if r["scenario"] == MAIN}
    out = {}
    for lower in LOWER_LAYERS:
        base = rows[(BASELINE, lower)]
        per = {}
        for name in controllers:
            if name == BASELINE:
                continue
            r = rows[(name, lower)]
            entry = {}
            for k in VERDICT_METRICS:
                value, ref = _metric(r, k), _metric(base, k)
                entry[k] = value
                entry[f"{BASELINE}_{k}"] = ref
                entry[f"{k}_ratio"] = ref / value if value > 0 else None
                entry[f"{k}_reduction_pct"] = 100.0 * (1.0 - value / ref) if ref > 0 else None
            entry["peak_torque"] = r["peak_torque"]
            entry[f"{BASELINE}_peak_torque"] = base["peak_torque"]
            per[name] = entry
        out[lower] = per
    return out


def _metric(row: dict, key: str) -> float:
    if key == "final_abs_yaw":
        return abs(row["final_yaw"])
    if key == "final_abs_Y":
        return abs(row["final_Y"])
    return row[key]


def symmetry_checks(records: list[dict], runs: dict,
                    controllers: list[str]) -> tuple[list[dict], list[dict]]:
    """Mirror (the peak yaw, signed, must flip) and 180-degree rotation (same yaw, opposite Y
    at every sample) checks."""
    rows = {(r["scenario"], r["controller"], r["lower_layer"]): r for r in records}
    mirror, rotation = [], []
    for name in controllers:
        for lower in LOWER_LAYERS:
            left, right = rows[(MAIN, name, lower)], rows[(MIRROR, name, lower)]
            mirror.append({
                "controller": name, "lower_layer": lower,
                "peak_yaw_left_ice": left["peak_yaw"], "peak_yaw_right_ice": right["peak_yaw"],
                "yaw_sign_flips": bool(np.sign(left["peak_yaw"]) == -np.sign(right["peak_yaw"])
                                       != 0),
                "yaw_magnitude_ratio_right_over_left": right["max_abs_yaw"] / left["max_abs_yaw"],
                "peak_Y_left_ice": left["peak_Y"], "peak_Y_right_ice": right["peak_Y"],
                "Y_sign_flips": bool(np.sign(left["peak_Y"]) == -np.sign(right["peak_Y"]) != 0),
            })
            a = np.asarray(runs[(MAIN, name, lower)].x)
            c = np.asarray(runs[(ROTATED, name, lower)].x)
            rotation.append({
                "controller": name, "lower_layer": lower,
                "max_yaw_difference": float(np.max(np.abs(a[:, 2] - c[:, 2]))),
                "max_Y_sum": float(np.max(np.abs(a[:, 1] + c[:, 1]))),
                "max_X_sum": float(np.max(np.abs(a[:, 0] + c[:, 0]))),
            })
    return mirror, rotation


def summary_text(v: dict, mirror: list[dict]) -> str:
    parts = []
    for lower, per in v.items():
        for name, e in per.items():
            if name == "paper_fig4":
                continue
            parts.append(f"{lower} lower layer, {name}: max |yaw| {e['max_abs_yaw']:.4f} rad vs "
                         f"{e[f'{BASELINE}_max_abs_yaw']:.4f} local-only (ratio "
                         f"{e['max_abs_yaw_ratio']:.2f}, {e['max_abs_yaw_reduction_pct']:+.1f} %),"
                         f" max |Y| {1e3 * e['max_abs_Y']:.2f} mm vs "
                         f"{1e3 * e[f'{BASELINE}_max_abs_Y']:.2f} mm (ratio "
                         f"{e['max_abs_Y_ratio']:.2f})")
    flips = sum(m["yaw_sign_flips"] for m in mirror)
    failed = sorted({m["controller"] for m in mirror if not m["yaw_sign_flips"]})
    parts.append(f"mirrored road flips the peak yaw's sign in {flips} of {len(mirror)} runs"
                 + (f" (not: {', '.join(failed)})" if failed else ""))
    return "; ".join(parts)


def result_record(v: dict, mirror, rotation, dt_rows, sizes, tuned, tuned_record,
                  t_tune: float) -> dict:
    """``split_friction_verdict.json``."""
    coord = v["fixed"]["glocal"]
    return {
        "scenario": MAIN, "baseline": BASELINE,
        "maneuver": {"kind": "straight", **{k: sizes[k] for k in ("distance", "duration",
                                                                  "hold")}},
        "note": NOTE,
        "ratio_definition": f"{BASELINE} / controller: > 1 means the controller yaws or drifts "
                            "less than local-only; reduction_pct = 100 (1 - controller / "
                            f"{BASELINE})",
        "by_lower_layer": v,
        "glocal_reduces_yaw": bool(all(v[lo]["glocal"]["max_abs_yaw_ratio"] > 1
                                       for lo in LOWER_LAYERS)),
        "glocal_reduces_drift": bool(all(v[lo]["glocal"]["max_abs_Y_ratio"] > 1
                                         for lo in LOWER_LAYERS)),
        "glocal_yaw_reduction_pct_fixed": coord["max_abs_yaw_reduction_pct"],
        "glocal_strong_yaw_reduction_pct_fixed":
            v["fixed"]["glocal_strong"]["max_abs_yaw_reduction_pct"],
        "tuned_coupling": None if tuned is None else {
            lo: {"yaw_ratio_without_over_with_coupling":
                 v[lo]["tuned_local_only"]["max_abs_yaw"] / v[lo]["tuned"]["max_abs_yaw"],
                 "drift_ratio_without_over_with_coupling":
                 v[lo]["tuned_local_only"]["max_abs_Y"] / v[lo]["tuned"]["max_abs_Y"]}
            for lo in LOWER_LAYERS},
        "summary": summary_text(v, mirror),
        "dt_check": dt_rows,
        "mirror_check": mirror,
        "rotation_check": rotation,
        "tuned": tuned_record if tuned is not None else None,
        "tuned_note": tuned_record,
        "tune_wall_s": t_tune,
    }


# ------------------------------------------------------------------------------------ figures
def plot_yaw(runs, controllers, path: Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), constrained_layout=True)
    for name in controllers:
        for lower, ls in (("fixed", "-"), ("scheduled", "--")):
            run = runs[(MAIN, name, lower)]
            t, x = np.asarray(run.t), np.asarray(run.x)
            label = f"{name}, {lower}"
            axes[0].plot(t, np.rad2deg(x[:, 2]), color=COLORS[name], ls=ls, label=label)
            axes[1].plot(t, 1e3 * x[:, 1], color=COLORS[name], ls=ls, label=label)
    axes[0].set_ylabel("yaw phi [deg]")
    axes[1].set_ylabel("lateral drift Y [mm]")
    for ax in axes:
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle(f"Split friction, straight from rest (reference phi = Y = 0). {NOTE}",
                 fontsize=10)
    common.save_figure(fig, path, dpi=100)


def plot_path(runs, controllers, path: Path, dt: float) -> None:
    fig, ax = plt.subplots(figsize=(12, 5), constrained_layout=True)
    every = max(1, int(round(ARROW_EVERY_S / dt)))
    ref = np.asarray(runs[(MAIN, controllers[0], "fixed")].ref)
    ax.plot(ref[:, 0], 1e3 * ref[:, 1], "k--", lw=1, label="reference")
    for name in controllers:
        x = np.asarray(runs[(MAIN, name, "fixed")].x)
        ax.plot(x[:, 0], 1e3 * x[:, 1], color=COLORS[name], label=name)
        p = x[::every]
        ax.quiver(p[:, 0], 1e3 * p[:, 1], np.cos(p[:, 2]), np.sin(p[:, 2]),
                  color=COLORS[name], angles="uv", scale=25, width=0.003)
    ax.set_xlabel("X [m]")
    ax.set_ylabel("Y [mm] (magnified)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Path, fixed lower layer; arrows: heading every {ARROW_EVERY_S} s (true angle,"
                 f" not magnified). {NOTE}", fontsize=9)
    common.save_figure(fig, path, dpi=100)


def plot_slip(runs, controllers, path: Path) -> None:
    fig, axes = plt.subplots(1, len(controllers), figsize=(4.2 * len(controllers), 4),
                             constrained_layout=True, sharey=True, squeeze=False)
    for ax, name in zip(axes[0], controllers, strict=True):
        run = runs[(MAIN, name, "fixed")]
        t = np.asarray(run.t)
        for i in range(4):
            surface = "ice" if i in friction.LEFT_WHEELS else "dry"
            ax.plot(t, np.asarray(run.slip)[:, i], color=WHEEL_COLORS[i],
                    label=f"wheel {i + 1} ({surface})")
            ax.plot(t, np.asarray(run.slip_ref)[:, i], color=WHEEL_COLORS[i], ls=":", lw=0.9)
        ax.set_title(name)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("slip [-] (dotted: reference)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"Per-wheel slip, fixed lower layer. {NOTE}", fontsize=10)
    common.save_figure(fig, path, dpi=100)


def plot_mirror(runs, controllers, path: Path) -> None:
    fig, axes = plt.subplots(1, len(controllers), figsize=(4.2 * len(controllers), 4),
                             constrained_layout=True, squeeze=False)
    for ax, name in zip(axes[0], controllers, strict=True):
        for scen, sign, ls, label in ((MAIN, 1, "-", "left ice"),
                                      (MIRROR, -1, "--", "right ice, yaw negated"),
                                      (ROTATED, 1, ":", "right ice, reversing")):
            run = runs[(scen, name, "fixed")]
            ax.plot(np.asarray(run.t), sign * np.rad2deg(np.asarray(run.x)[:, 2]), ls=ls,
                    lw=1.6, label=label)
        ax.set_title(name)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("yaw [deg]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Symmetry checks, fixed lower layer: the mirrored road flips the yaw (equal\n"
                 "size only if the lower layer were mirror-symmetric); the road rotated by 180 "
                 "degrees reproduces it", fontsize=9)
    common.save_figure(fig, path, dpi=100)


# --------------------------------------------------------------------------------------- main
def write_outputs(out: Path, result: dict, records: list[dict], runs: dict, weights) -> None:
    common.write_json(out / "split_friction_verdict.json", result)
    common.write_json(out / "split_friction_metrics.json", records)
    common.write_csv(out / "split_friction_metrics.csv", records)
    plotted = [c for c in PLOTTED if c in weights]
    plot_yaw(runs, plotted, out / "split_friction_yaw.png")
    plot_path(runs, plotted, out / "split_friction_path.png", cl.DEFAULT_DT)
    plot_slip(runs, plotted, out / "split_friction_slip.png")
    plot_mirror(runs, [c for c in ("glocal", "local_only") if c in weights],
                out / "split_friction_mirror.png")


def print_report(records: list[dict], result: dict, quick: bool) -> None:
    print(f"Split friction ({'quick' if quick else 'full'}): {NOTE}.")
    print(f"{'scenario':24} {'controller':16} {'lower':9} {'max|phi|':>9} {'phi end':>9} "
          f"{'max|Y| mm':>10} {'Y end mm':>9} {'rms err':>8} {'T pk':>6} status")
    for r in records:
        print(f"{r['scenario']:24} {r['controller']:16} {r['lower_layer']:9} "
              f"{r['max_abs_yaw']:9.4f} {r['final_yaw']:9.4f} {1e3 * r['max_abs_Y']:10.2f} "
              f"{1e3 * r['final_Y']:9.2f} {r['rms_path_error']:8.4f} {r['peak_torque']:6.2f} "
              f"{r['status']}")
    print("verdict:", result["summary"])
    for r in result["dt_check"]:
        print(f"time-step check, {r['controller']:10} dt {1e3 * r['dt']:.2f} ms: max |yaw| "
              f"{r['max_abs_yaw']:.4f} rad, max |Y| {1e3 * r['max_abs_Y']:.2f} mm -> "
              f"{'converged' if r['converged'] else 'NOT converged'}")
    for c in result["rotation_check"]:
        print(f"rotation check, {c['controller']:16} {c['lower_layer']:9}: max yaw difference "
              f"{c['max_yaw_difference']:.2e} rad, max Y sum {c['max_Y_sum']:.2e} m")


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    sizes = QUICK if args.quick else FULL
    start = time.perf_counter()

    roads, trajs = build_cases(sizes)
    weights, tuned, tuned_record, t_tune = controller_weights(args, sizes)
    controllers = list(weights)
    runs, records = simulate_all(trajs, roads, weights)
    dt_rows = step_check(trajs[MAIN], roads[MAIN],
                         {k: weights[k] for k in ("glocal", "paper_fig4")},
                         [cl.DEFAULT_DT, cl.DEFAULT_DT / 4])
    v = verdict(records, controllers)
    mirror, rotation = symmetry_checks(records, runs, controllers)
    result = result_record(v, mirror, rotation, dt_rows, sizes, tuned, tuned_record, t_tune)
    write_outputs(args.out, result, records, runs, weights)
    elapsed = time.perf_counter() - start
    print_report(records, result, args.quick)
    print(f"wrote {args.out} in {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
