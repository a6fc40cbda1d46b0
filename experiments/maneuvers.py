"""The vehicle's named maneuvers on dry concrete and on ice, fixed vs gain-scheduled lower layer.

Every maneuver of :data:`jglocal.trajectory.MANEUVERS` -- straight, diagonal (the mecanum party
trick: 45 degrees without turning), rotate in place, and a square with a 90 degree heading change
at each corner -- is simulated on the nonlinear plant (:mod:`jglocal.vehicle`, default 50 kg
chassis, an assumption) under the full glocal controller
(:func:`jglocal.closed_loop.make_controller` with :func:`jglocal.params.vehicle_weights`; the
controller believes the true road). The lower layer is the core's hierarchical LQR either
designed once at the Sec. V operating point (``fixed``) or redesigned every 20 steps at the
current ``(omega_i, phi, phi_dot)`` (``scheduled``). The paper's Fig. 4 weights
(:func:`jglocal.params.paper_weights`, gains ~6e5 N m per unit) run as a third controller with
the fixed lower layer; with the lower layer that stiff, the result depends on the time step,
so both controllers are also run on the straight maneuver (dry concrete) at finer steps and the
table says whether each has converged.

Writes to ``--out``:

* ``maneuvers_metrics.json`` / ``.csv``: one row per (maneuver, surface, controller,
  lower_layer) with every :class:`jglocal.closed_loop.RunMetrics` field, the fraction of samples
  at the torque limit and torque sign reversals per second and per wheel
  (:func:`jglocal.closed_loop.torque_stats`), the duration and the simulation status;
* ``maneuvers_lower_layer.json``: scheduled vs fixed per (maneuver, surface): both values and
  the ratio scheduled / fixed of each metric (null where the fixed value is rounding noise);
* ``maneuvers_paths_<surface>.png``: one panel per maneuver, reference dashed, actual solid
  (fixed) and dotted (scheduled), heading arrows every 0.5 s;
* ``maneuvers_timeseries_<surface>.png``: per maneuver (rows), position and heading error,
  per-wheel slip and per-wheel torque over time (fixed lower layer; scheduled error dashed);
* ``maneuvers_dt_check.json``: straight on dry concrete, fixed lower layer, vehicle weights and
  Fig. 4 weights at the default step and finer ones (quick: dt / 4; full: down to dt / 256): the
  metrics at each step and whether the default step's path error is within 10 % (+ 0.1 mm) of
  the finest one's (``converged``, :func:`jglocal.closed_loop.step_convergence`);
* ``maneuvers_paper_fig4.png``: torque and slip of the vehicle weights and of the paper's Fig. 4
  weights at the default step and at the finest step of the check, straight on dry concrete;
* with ``--gif``: ``maneuvers_square_dry_concrete.gif``, an animation of the square.

``--quick`` runs the same maneuvers at about half the size and time (accelerations of the same
order), the Fig. 4 controller on the straight run on dry concrete only, and one finer step.
All runs share one simulation length (the longest maneuver; metrics cover each maneuver's own
duration) and waypoint count (:func:`jglocal.trajectory.padded`), so each lower layer compiles
once.

Usage::

    python experiments/maneuvers.py --out results/maneuvers [--quick] [--gif]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 and the XLA CPU workaround, before any JAX computation

import common  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import closed_loop as cl  # noqa: E402
from jglocal import params  # noqa: E402
from jglocal import trajectory as tr  # noqa: E402
from jglocal import vehicle as vh  # noqa: E402

plt = common.pyplot()

SURFACES = ("dry_concrete", "ice")
LOWER_LAYERS = {"fixed": False, "scheduled": True}
SCHEDULE_EVERY = 20  # steps between redesigns of the scheduled lower layer (40 ms at 2 ms)
ARROW_EVERY_S = 0.5
WHEEL_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")  # wheels 1 FL .. 4 RL
#: Below these fixed-layer values a scheduled / fixed ratio compares rounding noise (e.g. the
#: heading error of a straight run, ~1e-16 rad): no ratio is given.
RATIO_FLOOR = {"rms_path_error": 1e-6, "max_path_error": 1e-6, "final_error": 1e-6,
               "max_heading_error": 1e-6, "saturation_fraction": 0.0}
METRIC_KEYS = (*cl.RunMetrics._fields, "saturation_fraction", "torque_reversals_per_s")
CHASSIS_NOTE = "50 kg mecanum chassis (assumed), controller knows the road"

#: Quick mode: the same maneuvers at about half the size and time.
QUICK_MANEUVERS = {
    "straight": lambda: tr.straight(distance=1.0, duration=2.0, hold=0.5),
    "diagonal": lambda: tr.diagonal(distance=1.0, duration=2.0, hold=0.5),
    "rotate": lambda: tr.rotate_in_place(angle=np.pi / 2, duration=1.5, hold=0.5),
    "square": lambda: tr.square(side=0.5, leg_time=1.0, turn_time=0.75, hold=0.5),
}


def build_maneuvers(quick: bool) -> dict[str, tr.Trajectory]:
    builders = QUICK_MANEUVERS if quick else {name: tr.MANEUVERS[name] for name in tr.MANEUVERS}
    return {name: builders[name]() for name in tr.MANEUVERS}


def build_jobs(maneuvers, quick: bool) -> list[tuple[str, str, str, str]]:
    """(maneuver, surface, controller, lower layer) of every run: the vehicle weights
    everywhere with both lower layers, the Fig. 4 weights with the fixed one (quick: only
    straight on dry concrete)."""
    jobs = [(name, s, "vehicle", lower) for name in maneuvers for s in SURFACES
            for lower in LOWER_LAYERS]
    fig4_cases = [("straight", "dry_concrete")] if quick else \
        [(name, s) for name in maneuvers for s in SURFACES]
    return jobs + [(name, s, "paper_fig4", "fixed") for name, s in fig4_cases]


def truncate(run: cl.VehicleRun, num_steps: int) -> cl.VehicleRun:
    """The first ``num_steps`` steps of a run (``num_steps + 1`` samples; status kept)."""
    return run._replace(**{f: np.asarray(getattr(run, f))[:num_steps + 1]
                           for f in cl.VehicleRun._fields if f != "status"})


def simulate(traj, road, weights, scheduled: bool, num_steps: int, steps_own: int,
             dt: float = cl.DEFAULT_DT):
    """One run on ``road`` (the controller believes it), cut to its own ``steps_own`` steps."""
    ctrl = cl.make_controller(weights, road)
    run = cl.simulate(vh.rest_state(), traj, params.default_vehicle(), road, ctrl, dt=dt,
                      num_steps=num_steps, scheduled=scheduled, schedule_every=SCHEDULE_EVERY)
    return truncate(jax.device_get(run), steps_own)


def simulate_jobs(maneuvers, roads, weights, jobs, dt: float) -> dict:
    """Every job's run. All share the waypoint count and the simulation length (the longest
    maneuver, rounded up to whole redesign blocks), so each lower layer compiles once; each
    run is cut to its own maneuver's steps."""
    K = max(int(np.shape(traj.t)[0]) for traj in maneuvers.values())
    own_steps = {name: cl.num_steps_for(traj, dt) for name, traj in maneuvers.items()}
    num_steps = -(-max(own_steps.values()) // SCHEDULE_EVERY) * SCHEDULE_EVERY
    padded = {name: tr.padded(traj, K) for name, traj in maneuvers.items()}
    return {(name, surface, controller, lower): simulate(
        padded[name], roads[surface], weights[controller], LOWER_LAYERS[lower], num_steps,
        own_steps[name]) for name, surface, controller, lower in jobs}


def run_numbers(run: cl.VehicleRun) -> dict:
    """Every :class:`~jglocal.closed_loop.RunMetrics` field and the torque statistics."""
    stats = cl.torque_stats(run, cl.DEFAULT_TORQUE_LIMIT)
    return {k: float(v) for k, v in {**cl.run_metrics(run)._asdict(),
                                     **stats._asdict()}.items()}


def step_check(traj, road, weights: dict, dts: list[float]) -> tuple[list[dict], dict]:
    """Each controller on ``traj`` (fixed lower layer, believing ``road``) at every step in
    ``dts``; ``converged``: the coarsest step's RMS path error is within 10 % + 0.1 mm of the
    finest step's (the same test as step halving in tests/test_vehicle.py, looser)."""
    ctrls = {name: cl.make_controller(w, road) for name, w in weights.items()}
    return cl.step_convergence(
        vh.rest_state(), traj, params.default_vehicle(), road, ctrls, dts,
        measure=lambda run: {"final_X": float(run.x[-1, 0]), **run_numbers(run)},
        keys=("rms_path_error",), rtol=0.1, atol=1e-4)


def row_for(maneuver, surface, controller, lower, run) -> dict:
    return {"maneuver": maneuver, "surface": surface, "controller": controller,
            "lower_layer": lower, **run_numbers(run), "duration_s": float(run.t[-1]),
            "status": cl.RunStatus.describe(int(run.status))}


def compare_lower_layers(records: list[dict], maneuvers) -> list[dict]:
    """Scheduled vs fixed per (maneuver, surface): both values and their ratio (None where the
    fixed value is rounding noise, :data:`RATIO_FLOOR`)."""
    by_key = {(r["maneuver"], r["surface"], r["controller"], r["lower_layer"]): r
              for r in records}
    comparison = []
    for name in maneuvers:
        for surface in SURFACES:
            f = by_key[(name, surface, "vehicle", "fixed")]
            s = by_key[(name, surface, "vehicle", "scheduled")]
            entry = {"maneuver": name, "surface": surface}
            for k in METRIC_KEYS:
                entry[f"{k}_fixed"] = f[k]
                entry[f"{k}_scheduled"] = s[k]
                floor = RATIO_FLOOR.get(k, 0.0)
                entry[f"{k}_ratio"] = s[k] / f[k] if f[k] > floor else None
            comparison.append(entry)
    return comparison


def write_tables(out: Path, records, comparison, dt_rows, dt: float) -> None:
    common.write_json(out / "maneuvers_metrics.json", records)
    common.write_csv(out / "maneuvers_metrics.csv", records)
    common.write_json(out / "maneuvers_lower_layer.json", {
        "note": "scheduled / fixed lower layer, same maneuver, surface and vehicle weights; "
                f"scheduled redesigns every {SCHEDULE_EVERY} steps of {dt} s",
        "rows": comparison,
    })
    common.write_json(out / "maneuvers_dt_check.json", dt_rows)


# ------------------------------------------------------------------------------------ figures
def plot_paths(runs, surface: str, path: Path, dt: float) -> None:
    names = list(tr.MANEUVERS)
    fig, axes = plt.subplots(2, 2, figsize=(11, 10), constrained_layout=True)
    every = max(1, int(round(ARROW_EVERY_S / dt)))
    for ax, name in zip(axes.flat, names, strict=True):
        fixed, sched = runs[(name, surface, "vehicle", "fixed")], \
            runs[(name, surface, "vehicle", "scheduled")]
        ref, x = np.asarray(fixed.ref), np.asarray(fixed.x)
        ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1.2, label="reference")
        ax.plot(x[:, 0], x[:, 1], color="tab:blue", lw=1.6, label="fixed lower layer")
        xs = np.asarray(sched.x)
        ax.plot(xs[:, 0], xs[:, 1], color="tab:orange", ls=":", lw=1.8,
                label="scheduled lower layer")
        pts = np.concatenate([ref[:, :2], x[:, :2], xs[:, :2]])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        half = 0.5 * max(float(np.max(hi - lo)), 0.5) * 1.15  # a point (rotate) gets 0.5 m
        centre = 0.5 * (lo + hi)
        arrow = 0.12 * half
        for pose, color in ((ref[::every], "0.55"), (x[::every], "tab:blue")):
            ax.quiver(pose[:, 0], pose[:, 1], arrow * np.cos(pose[:, 2]),
                      arrow * np.sin(pose[:, 2]), color=color, angles="xy", scale_units="xy",
                      scale=1.0, width=0.004)
        m = cl.run_metrics(fixed)
        ax.set_title(f"{name}: rms error {1e3 * float(m.rms_path_error):.1f} mm, "
                     f"max heading error {np.rad2deg(float(m.max_heading_error)):.1f} deg",
                     fontsize=9)
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_xlabel("X [m]")
        ax.set_ylabel("Y [m]")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(f"Maneuvers on {surface} (heading arrows every {ARROW_EVERY_S} s; grey: "
                 f"reference). {CHASSIS_NOTE}", fontsize=10)
    common.save_figure(fig, path, dpi=100)


def plot_timeseries(runs, surface: str, path: Path) -> None:
    names = list(tr.MANEUVERS)
    fig, axes = plt.subplots(len(names), 3, figsize=(14, 3.0 * len(names)),
                             constrained_layout=True, squeeze=False)
    for row, name in zip(axes, names, strict=True):
        fixed = runs[(name, surface, "vehicle", "fixed")]
        sched = runs[(name, surface, "vehicle", "scheduled")]
        ax, ax_phi = row[0], row[0].twinx()
        for run, ls, lower in ((fixed, "-", "fixed"), (sched, "--", "scheduled")):
            t, x, ref = np.asarray(run.t), np.asarray(run.x), np.asarray(run.ref)
            e = np.linalg.norm(x[:, :2] - ref[:, :2], axis=1)
            dphi = np.arctan2(np.sin(x[:, 2] - ref[:, 2]), np.cos(x[:, 2] - ref[:, 2]))
            ax.plot(t, 1e3 * e, color="tab:blue", ls=ls, label=f"position, {lower}")
            ax_phi.plot(t, np.rad2deg(dphi), color="tab:red", ls=ls, label=f"heading, {lower}")
        ax.set_ylabel(f"{name}\nposition error [mm]", color="tab:blue")
        ax_phi.set_ylabel("heading error [deg]", color="tab:red")
        if name == names[0]:
            lines = ax.get_lines() + ax_phi.get_lines()
            ax.legend(lines, [ln.get_label() for ln in lines], fontsize=7, loc="best")
        t = np.asarray(fixed.t)
        for i in range(4):
            row[1].plot(t, np.asarray(fixed.slip)[:, i], color=WHEEL_COLORS[i],
                        label=f"wheel {i + 1}")
            row[1].plot(t, np.asarray(fixed.slip_ref)[:, i], color=WHEEL_COLORS[i], ls=":",
                        lw=0.9)
            row[2].plot(t, np.asarray(fixed.torque)[:, i], color=WHEEL_COLORS[i],
                        label=f"wheel {i + 1}")
        row[1].set_ylabel("slip [-] (dotted: reference)")
        row[2].set_ylabel("torque [N m]")
        for ax in row:
            ax.grid(alpha=0.3)
    axes[0, 2].legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    fig.suptitle(f"Tracking error, per-wheel slip and torque on {surface} (slip and torque: "
                 f"fixed lower layer). {CHASSIS_NOTE}", fontsize=10)
    common.save_figure(fig, path, dpi=90)


def plot_paper_fig4(runs, finest: dict, dt_rows: list[dict], path: Path) -> None:
    key_v = ("straight", "dry_concrete", "vehicle", "fixed")
    key_p = ("straight", "dry_concrete", "paper_fig4", "fixed")
    dt_fine = dt_rows[-1]["dt"]
    converged = {r["controller"]: r["converged"] for r in dt_rows}
    panels = ((runs[key_v], f"vehicle weights, dt = {1e3 * cl.DEFAULT_DT:g} ms"),
              (runs[key_p], f"paper Fig. 4 weights, dt = {1e3 * cl.DEFAULT_DT:g} ms"),
              (finest["paper_fig4"], f"paper Fig. 4 weights, dt = {1e6 * dt_fine:.3g} us"))
    fig, axes = plt.subplots(2, 3, figsize=(16, 7), constrained_layout=True, sharex=True)
    for col, (run, label) in enumerate(panels):
        t = np.asarray(run.t)
        for i in range(4):
            axes[0, col].plot(t, np.asarray(run.torque)[:, i], color=WHEEL_COLORS[i], lw=0.8,
                              label=f"wheel {i + 1}")
            axes[1, col].plot(t, np.asarray(run.slip)[:, i], color=WHEEL_COLORS[i], lw=0.8)
        at_limit = 100 * float(cl.torque_stats(run, cl.DEFAULT_TORQUE_LIMIT).saturation_fraction)
        m = cl.run_metrics(run)
        axes[0, col].set_title(f"{label}\n{at_limit:.0f} % of samples "
                               f"at the {cl.DEFAULT_TORQUE_LIMIT:g} N m limit, rms path error "
                               f"{1e3 * float(m.rms_path_error):.3g} mm", fontsize=9)
        axes[0, col].set_ylabel("torque [N m]")
        axes[1, col].set_ylabel("slip [-]")
        axes[1, col].set_xlabel("time [s]")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    verdict = {True: "converged", False: "NOT converged"}
    fig.suptitle("Straight on dry concrete, fixed lower layer. At the default step the vehicle "
                 f"weights are {verdict[converged['vehicle']]} in dt, the Fig. 4 weights "
                 f"{verdict[converged['paper_fig4']]} (maneuvers_dt_check.json)", fontsize=10)
    common.save_figure(fig, path, dpi=100)


def write_gif(run: cl.VehicleRun, path: Path, fps: int = 12) -> None:
    """The chassis (0.5 x 0.4 m box, wheel 1 marked) driving the maneuver over its reference."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    chassis = params.default_vehicle()
    lx, ly = float(chassis.l_x), float(chassis.l_y)
    box = np.array([[lx, ly], [-lx, ly], [-lx, -ly], [lx, -ly], [lx, ly]])
    t, x, ref = np.asarray(run.t), np.asarray(run.x), np.asarray(run.ref)
    frames = np.arange(0, t.shape[0], max(1, int(round(1.0 / (fps * (t[1] - t[0]))))))
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1)
    trace, = ax.plot([], [], color="tab:blue", lw=1.5)
    body, = ax.plot([], [], color="tab:blue", lw=2)
    ghost, = ax.plot([], [], color="0.6", lw=1)
    nose, = ax.plot([], [], "o", color="tab:red", ms=4)
    pad = lx + 0.1
    ax.set_xlim(min(x[:, 0].min(), ref[:, 0].min()) - pad, max(x[:, 0].max(),
                                                            ref[:, 0].max()) + pad)
    ax.set_ylim(min(x[:, 1].min(), ref[:, 1].min()) - pad, max(x[:, 1].max(),
                                                            ref[:, 1].max()) + pad)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    title = ax.set_title("")

    def outline(pose):
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pts = box @ np.array([[c, s], [-s, c]]) + pose[:2]
        return pts[:, 0], pts[:, 1]

    def draw(k):
        trace.set_data(x[:k + 1, 0], x[:k + 1, 1])
        body.set_data(*outline(x[k, :3]))
        ghost.set_data(*outline(ref[k]))
        front = x[k, :2] + np.array([np.cos(x[k, 2]), np.sin(x[k, 2])]) * lx
        nose.set_data([front[0]], [front[1]])
        title.set_text(f"square on dry concrete, t = {t[k]:.1f} s")
        return trace, body, ghost, nose, title

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)


# --------------------------------------------------------------------------------------- main
def print_report(records, comparison, dt_rows, quick: bool) -> None:
    print(f"Maneuvers ({'quick' if quick else 'full'}), {CHASSIS_NOTE}.")
    print(f"{'maneuver':9} {'surface':13} {'controller':11} {'lower':9} {'rms mm':>8} "
          f"{'max mm':>8} {'final mm':>9} {'hdg deg':>8} {'slip':>7} {'T pk':>6} {'T rms':>6} "
          f"{'sat %':>6} status")
    for r in records:
        print(f"{r['maneuver']:9} {r['surface']:13} {r['controller']:11} {r['lower_layer']:9} "
              f"{1e3 * r['rms_path_error']:8.2f} {1e3 * r['max_path_error']:8.2f} "
              f"{1e3 * r['final_error']:9.2f} {np.rad2deg(r['max_heading_error']):8.3f} "
              f"{r['peak_slip']:7.4f} {r['peak_torque']:6.3f} {r['rms_torque']:6.3f} "
              f"{100 * r['saturation_fraction']:6.1f} {r['status']}")
    print("scheduled / fixed (rms path error, max heading error):")
    for c in comparison:
        ratios = [c["rms_path_error_ratio"], c["max_heading_error_ratio"]]
        text = ", ".join("n/a" if v is None else f"{v:.3f}" for v in ratios)
        print(f"  {c['maneuver']:9} {c['surface']:13} {text}")
    print("time-step check (straight, dry concrete, fixed lower layer):")
    for r in dt_rows:
        print(f"  {r['controller']:11} dt {1e3 * r['dt']:8.5f} ms: rms path error "
              f"{1e3 * r['rms_path_error']:9.4f} mm, peak slip {r['peak_slip']:.4f}, rms torque "
              f"{r['rms_torque']:.3f} N m, at limit {100 * r['saturation_fraction']:5.1f} %"
              f" -> {'converged' if r['converged'] else 'NOT converged'}")


def main(argv=None) -> int:
    parser = common.parser(__doc__, "shorter maneuvers, Fig. 4 weights on one run only (seconds)")
    parser.add_argument("--gif", action="store_true", help="also animate the square (GIF)")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    dt = cl.DEFAULT_DT
    start = time.perf_counter()
    maneuvers = build_maneuvers(args.quick)
    roads = {s: vh.uniform_road(s, params.default_vehicle()) for s in SURFACES}
    weights = {"vehicle": params.vehicle_weights(), "paper_fig4": params.paper_weights("fig4")}
    divisors = (4,) if args.quick else (4, 16, 64, 256)
    dt_rows, finest = step_check(maneuvers["straight"], roads["dry_concrete"], weights,
                                 [dt, *(dt / k for k in divisors)])
    runs = simulate_jobs(maneuvers, roads, weights, build_jobs(maneuvers, args.quick), dt)
    records = [row_for(*key, run) for key, run in runs.items()]
    t_sim = time.perf_counter() - start

    comparison = compare_lower_layers(records, maneuvers)
    write_tables(args.out, records, comparison, dt_rows, dt)
    for surface in SURFACES:
        plot_paths(runs, surface, args.out / f"maneuvers_paths_{surface}.png", dt)
        plot_timeseries(runs, surface, args.out / f"maneuvers_timeseries_{surface}.png")
    plot_paper_fig4(runs, finest, dt_rows, args.out / "maneuvers_paper_fig4.png")
    if args.gif:
        write_gif(runs[("square", "dry_concrete", "vehicle", "fixed")],
                  args.out / "maneuvers_square_dry_concrete.gif")
    elapsed = time.perf_counter() - start
    print_report(records, comparison, dt_rows, args.quick)
    print(f"wrote {args.out} in {elapsed:.1f} s ({t_sim:.1f} s simulating, incl. compile)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
