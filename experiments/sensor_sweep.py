"""Sensor requirements: how the estimated belief tracks as one sensor gets noisier.

How good must a robot's encoders (or its torque sensing, IMU or velocity sensor) be for the
estimated belief (docs/design.md#D20: force observer, velocity filter, dead reckoning,
friction bank) to track? For each noise level of one sensor, the others at their defaults
(D19), the estimated closed loop drives the same seeded Monte Carlo roads
(:func:`tuning.scenarios.sample_scenarios`, as ``experiments/monte_carlo.py`` draws them)
with the same noise keys, so that the levels differ in that sensor's noise alone. Per level
it reports the median and p90 of the max path error, the fraction of runs within ``--tol``
and the fraction flagged (a non-zero status, :class:`jglocal.closed_loop.RunStatus`, with the
flags named), and marks the default level.

The sensors' noise levels are traced leaves (D19 "Traced noise"): the loop compiles for the
first level and every further level runs on that program. Each level's wall time and the XLA
compilations it triggered (counted by a ``jax.monitoring`` listener) are printed and written.

Writes to ``--out``: ``sensor_sweep.json`` (per level the statistics, the wall time and, per
scenario, the max path error and status), ``sensor_sweep.csv`` (the statistics) and
``sensor_sweep.png`` (max path error against the noise level, median and p90, and the
fractions within tolerance and flagged).

``--quick``: 16 scenarios, 3 levels, the maneuver compressed by ``--time-scale 0.3`` (as
``monte_carlo.py --quick``); seconds after the compile.

Usage::

    python experiments/sensor_sweep.py --out results/sensors [--quick] [--sensor encoder]
        [--levels 0.003 0.01 0.03 0.1] [--count 256] [--seed 0] [--maneuver diagonal]
        [--patch-fraction 0] [--tol 0.05] [--chunk 256]
"""

from __future__ import annotations

import sys
import time

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from monte_carlo import add_patches, draw_roads  # noqa: E402

from jglocal import closed_loop, estimated_loop, params, sensors, trajectory, vehicle  # noqa: E402
from tuning.config import ScenarioConfig  # noqa: E402
from tuning.report import log_x, log_y  # noqa: E402

plt = common.pyplot()

QUICK_COUNT = 16
QUICK_TIME_SCALE = 0.3
#: Noise levels swept by default, as multiples of the sensor's default std (D19).
DEFAULT_FACTORS = (0.3, 1.0, 2.0, 5.0, 10.0)
QUICK_FACTORS = (1.0, 3.0, 10.0)
#: The ``jax.monitoring`` event of one XLA compilation.
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
UNITS = {"encoder": "rad/s", "torque": "N m", "imu_accel": "m/s^2", "imu_yaw_rate": "rad/s",
         "body_velocity": "m/s"}


def build_parser():
    p = common.parser(__doc__, f"{QUICK_COUNT} scenarios, {len(QUICK_FACTORS)} levels, the "
                               f"maneuver time-scaled by {QUICK_TIME_SCALE}")
    p.add_argument("--sensor", default="encoder", choices=sensors.Sensors._fields,
                   help="the sensor whose noise std is swept (default encoder)")
    p.add_argument("--levels", type=float, nargs="+", default=None,
                   help="noise std levels, in the sensor's units (default: "
                        + ", ".join(f"{f:g}" for f in DEFAULT_FACTORS)
                        + " x its default std; --quick: "
                        + ", ".join(f"{f:g}" for f in QUICK_FACTORS) + " x)")
    p.add_argument("--count", type=int, default=None,
                   help=f"Monte Carlo scenarios (default 256, --quick {QUICK_COUNT})")
    p.add_argument("--seed", type=int, default=0, help="scenario and noise seed")
    p.add_argument("--maneuver", default="diagonal", choices=sorted(trajectory.MANEUVERS))
    p.add_argument("--time-scale", type=float, default=None,
                   help=f"maneuver time scale (default 1, --quick {QUICK_TIME_SCALE})")
    p.add_argument("--patch-fraction", type=float, default=0.0,
                   help="fraction of the roads with an ice patch mid-run (as monte_carlo.py)")
    p.add_argument("--tol", type=float, default=0.05,
                   help="tracking tolerance on the max path error [m]")
    p.add_argument("--chunk", type=int, default=256, help="scenarios per vmapped call")
    return p


def parse_args(argv):
    parser = build_parser()
    args = parser.parse_args(argv)
    default = float(getattr(sensors.default_sensors(), args.sensor).noise)
    if args.levels is None:
        factors = QUICK_FACTORS if args.quick else DEFAULT_FACTORS
        args.levels = [f * default for f in factors]
    if args.count is None:
        args.count = QUICK_COUNT if args.quick else 256
    if args.time_scale is None:
        args.time_scale = QUICK_TIME_SCALE if args.quick else 1.0
    for name in ("count", "chunk", "tol", "time_scale"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got "
                         f"{getattr(args, name)}")
    if not 0.0 <= args.patch_fraction <= 1.0:
        parser.error(f"--patch-fraction must be in [0, 1], got {args.patch_fraction}")
    bad = [v for v in args.levels if not (np.isfinite(v) and v >= 0)]
    if bad:
        parser.error(f"--levels must be finite and >= 0 (a noise std), got {bad}")
    args.levels = sorted(set(args.levels))
    args.default_level = default
    return args


def with_noise(est: estimated_loop.Estimation, sensor: str, level: float):
    """``est`` with ``sensor``'s noise std set to ``level`` (its bias and period kept)."""
    spec = getattr(est.sensors, sensor)._replace(noise=level)
    return est._replace(sensors=est.sensors._replace(**{sensor: spec}))


def flag_counts(status: np.ndarray) -> dict:
    """``{flags: runs}`` of the flagged runs (:class:`jglocal.closed_loop.RunStatus` names)."""
    names = [closed_loop.RunStatus.describe(v) for v in status if v != 0]
    return {name: names.count(name) for name in sorted(set(names))}


def sweep(args) -> tuple[list[dict], int]:
    """Per level (``args.levels``) its statistics and per-scenario results, and how many of
    the roads have an ice patch."""
    chassis = params.default_vehicle()
    nominal = vehicle.uniform_road("dry_concrete", chassis)
    # the controller's own belief gives only its static loads; the curves come from its bank
    ctrl = closed_loop.make_controller(params.vehicle_weights(), nominal)
    traj = trajectory.time_scaled(trajectory.maneuver(args.maneuver), args.time_scale)
    _, roads, _, _ = draw_roads(args.seed, args.count, ScenarioConfig(), chassis)
    roads = jax.tree_util.tree_map(lambda a: a[:args.count], roads)  # no named scenarios
    x_extent = float(np.ptp(np.asarray(traj.pose)[:, 0])) or 1.0
    roads, patched = add_patches(roads, args.seed, args.count, args.patch_fraction, x_extent,
                                 float(chassis.l_x))
    keys = jax.random.split(jax.random.key(args.seed), args.count)
    base = estimated_loop.Estimation.default()
    rows = []
    compiles = []  # XLA compilations, as jax.monitoring reports them

    def on_event(event: str, seconds: float, **_) -> None:
        if event == COMPILE_EVENT:
            compiles.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(on_event)
    for level in args.levels:
        start, before = time.perf_counter(), len(compiles)
        metrics, status = estimated_loop.estimated_metrics(
            vehicle.rest_state(), traj, chassis, roads, ctrl, keys,
            est=with_noise(base, args.sensor, level), chunk_size=min(args.chunk, args.count))
        wall = time.perf_counter() - start
        err = np.asarray(metrics.max_path_error)
        status = np.asarray(status)
        row = {"level": float(level), "is_default": bool(np.isclose(level, args.default_level)),
               "median_max_path_error": float(np.median(err)),
               "p90_max_path_error": float(np.percentile(err, 90)),
               "fraction_within_tol": float(np.mean(err <= args.tol)),
               "fraction_within_tol_patched": (float(np.mean(err[patched] <= args.tol))
                                               if patched.any() else None),
               "fraction_flagged": float(np.mean(status != 0)),
               "flags": flag_counts(status),
               "wall_s": wall, "compilations": len(compiles) - before,
               "compile_s": float(sum(compiles[before:]))}
        rows.append({**row, "max_path_error": err.tolist(), "status": status.tolist()})
        print(f"  {args.sensor} noise {level:9.4g} {UNITS[args.sensor]:6s}: max path error "
              f"median {row['median_max_path_error'] * 1e3:7.1f} mm, p90 "
              f"{row['p90_max_path_error'] * 1e3:7.1f} mm, within {args.tol * 1e3:g} mm "
              f"{row['fraction_within_tol']:6.1%}"
              + (f" ({row['fraction_within_tol_patched']:.0%} of those with a patch)"
                 if patched.any() else "")
              + f", flagged {row['fraction_flagged']:5.1%}"
              + "".join(f" {name} {n}" for name, n in row["flags"].items()) + "  "
              f"({wall:5.1f} s, {row['compilations']} compilations)"
              + ("  <- default" if row["is_default"] else ""), flush=True)
    return rows, int(patched.sum())


def plot(rows: list[dict], args, path):
    levels = np.array([r["level"] for r in rows])
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.2))
    for key, label, style in (("median_max_path_error", "median", "o-"),
                              ("p90_max_path_error", "p90", "s--")):
        ax.plot(levels, [r[key] * 1e3 for r in rows], style, label=label)
    ax.axhline(args.tol * 1e3, color="0.5", lw=0.8, ls=":",
               label=f"tolerance {args.tol * 1e3:g} mm")
    bx.plot(levels, [100 * r["fraction_within_tol"] for r in rows], "o-",
            label=f"within {args.tol * 1e3:g} mm")
    bx.plot(levels, [100 * r["fraction_flagged"] for r in rows], "x--",
            label="flagged (non-zero status)")
    for a in (ax, bx):
        a.axvline(args.default_level, color="C2", lw=0.8, label="default level (D19)")
        if levels.min() > 0:
            a.set_xlim(levels.min() / 1.25, levels.max() * 1.25)  # the default line shows
            log_x(a)
        a.set_xlabel(f"{args.sensor} noise std [{UNITS[args.sensor]}]")
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    ax.set_ylabel("max path error [mm]")
    log_y(ax)  # a run that leaves the path sits metres above the millimetres of the others
    bx.set_ylabel("% of scenarios")
    bx.set_ylim(-3, 103)
    fig.suptitle(f"estimated belief, {args.count} Monte Carlo roads, {args.maneuver} maneuver "
                 f"(time scale {args.time_scale:g}): {args.sensor} noise swept, other sensors "
                 "at their defaults", fontsize=10)
    fig.tight_layout()
    return common.save_figure(fig, path)


def main(argv=None) -> int:
    args = parse_args(argv)
    print(f"sensor sweep: {args.sensor} noise at {len(args.levels)} levels on {args.count} "
          f"Monte Carlo roads ({args.maneuver}, time scale {args.time_scale:g}, seed "
          f"{args.seed}, patch fraction {args.patch_fraction:g}); default level "
          f"{args.default_level:g} {UNITS[args.sensor]}")
    rows, patched = sweep(args)
    out = args.out
    summary = [{**{k: v for k, v in r.items() if k not in ("max_path_error", "status")},
                "flags": ";".join(f"{name}:{n}" for name, n in r["flags"].items())}
               for r in rows]
    common.write_json(out / "sensor_sweep.json", {
        "sensor": args.sensor, "units": UNITS[args.sensor], "default_level": args.default_level,
        "count": args.count, "seed": args.seed, "maneuver": args.maneuver,
        "time_scale": args.time_scale, "tol": args.tol,
        "patch_fraction": args.patch_fraction, "patched": patched,
        "levels": rows})
    common.write_csv(out / "sensor_sweep.csv", summary)
    print(f"wrote {out / 'sensor_sweep.json'}, {out / 'sensor_sweep.csv'} and "
          f"{plot(rows, args, out / 'sensor_sweep.png')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
