"""Monte Carlo over friction: one maneuver on 10,000 seeded friction scenarios, vmapped.

Every scenario is a draw of :func:`tuning.scenarios.sample_scenarios` (the tuner's held-out
distribution, :class:`tuning.config.ScenarioConfig` defaults: per wheel a mixture of two
surfaces from dry concrete to ice, an operating slip, a relaxation-time multiplier, and per
vehicle a static longitudinal/lateral load transfer of up to 20 %), turned into a plant road by
``jax.vmap(vehicle.road_from_scenario)``. The named scenarios of
:func:`tuning.scenarios.named_batch` (each surface on all wheels, split friction, one wheel on
ice) run in the same batch as fixed reference points; they are reported apart and never enter
the distribution's statistics.

The closed loop is :mod:`jglocal.closed_loop` with the fixed lower layer of
``make_controller(params.vehicle_weights(), belief)`` (``--gains`` adds the tuned weights of a
``tune-gains`` output) on the default chassis (no dynamic load transfer), Rosenbrock steps of
``dt = 2 ms``, from rest. What the controller believes about the road (``--belief``):

* ``true``: each scenario's own per-wheel curves and loads (a perfect friction estimator;
  the default, as in the library's experiments, :mod:`jglocal.upper`);
* ``nominal``: dry concrete with static loads on every wheel, whatever the road is (an unaware
  controller): the robustness of the lower layer to a wrong friction model;
* ``both``: the two above, on the same scenarios.

The belief follows the road inside the vmap (``closed_loop.simulate_many`` only vmaps the road),
so the simulation is this script's own ``jax.jit(jax.vmap(...))`` of
``closed_loop.simulate_core`` over (road, belief) pairs (the nominal belief broadcast), compiled
once ahead of time for every belief and controller, run in chunks of ``--chunk`` scenarios (the
last chunk is padded), metrics only (:func:`jglocal.closed_loop.run_metrics`), so memory stays
flat.

Writes to ``--out``:

* ``mc_metrics.npz``: per scenario (``[count]``) every :class:`~jglocal.closed_loop.RunMetrics`
  field and the status of each run (keys ``<controller>__<belief>__<metric>``, the named
  scenarios under ``<controller>__<belief>__named__<metric>``), and the scenarios (``c1, c2, c3,
  F_N, tau_scale, lam0, mu_peak [count, 4]``, ``named_scenarios``);
* ``mc_summary.json`` and ``mc_summary.csv``: per run the median, p90, p99, max and mean of each
  metric, the fraction of scenarios whose max path error is within ``--tol`` (and, the pose
  fraction, whose max heading error is also within ``--tol-heading``: position alone flatters
  a controller that lets the vehicle spin), the fraction with a non-zero status, a breakdown by
  the lowest per-wheel peak friction, and the named scenarios' metrics;
* ``mc_distributions.png`` (histograms and CDFs of max path error, peak slip, peak torque) and
  ``mc_friction.png`` (max path error against the lowest per-wheel peak friction).

The maneuver defaults to ``diagonal`` (2 m at 45 degrees in 4 s plus a 1 s hold, heading
fixed): only wheels 2 and 4 can push along that direction, so the outcome hangs on two
wheels' grip (straight and square ask all four; square runs 12 s). At 5 s it costs 2500
steps: 10,000 scenarios took 3 to 5 minutes per belief on the 2 shared cores (measured 308 s at
a load average of 6 and 189 s as it fell; ``--belief both``: 8.6 minutes in all). ``--quick``
runs 64 scenarios on the same maneuver compressed by ``--time-scale 0.3`` (times by 0.3, every
coordinate by 0.09: the same accelerations, so the same friction demand, in 1.5 s): under a
second of simulation after a compile of 5 to 10 s.

Usage::

    python experiments/monte_carlo.py --out results/monte_carlo [--quick] [--count 10000]
        [--seed 0] [--maneuver diagonal] [--belief true|nominal|both] [--tol 0.05]
        [--tol-heading 0.1]
        [--gains results/tune-gains/gains.json] [--chunk 1024]
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import sys
import time
from functools import partial
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import closed_loop, friction, params, trajectory, vehicle  # noqa: E402
from jglocal.closed_loop import RunMetrics  # noqa: E402
from tuning.config import ScenarioConfig  # noqa: E402
from tuning.scenarios import named_batch, sample_scenarios  # noqa: E402

METRICS = RunMetrics._fields
BELIEFS = ("true", "nominal")
#: Bins of the lowest per-wheel peak friction coefficient ``min_i mu_peak,i`` (snow 0.19, wet
#: cobblestone 0.38, wet asphalt 0.80, dry concrete 1.09 on the D12 curves).
FRICTION_BINS = ((0.0, 0.2, "a wheel on ice/snow"), (0.2, 0.6, "a wheel on wet ground"),
                 (0.6, np.inf, "every wheel grippy"))
QUICK_COUNT = 64
QUICK_TIME_SCALE = 0.3


def scaled_maneuver(name: str, time_scale: float = 1.0) -> trajectory.Trajectory:
    """The named maneuver with waypoint times scaled by ``s`` and every coordinate (headings
    too) by ``s**2``: velocities scale by ``s``, accelerations (the friction demand) do not."""
    traj = trajectory.maneuver(name)
    if time_scale == 1.0:
        return traj
    s = float(time_scale)
    return trajectory.Trajectory(t=jnp.asarray(traj.t) * s, pose=jnp.asarray(traj.pose) * s * s)


@partial(jax.jit, static_argnums=(7,))
def _batch(x0, traj, chassis, roads, beliefs, ctrl, dt, num_steps: int):
    """``(RunMetrics [B], status [B])`` of the fixed-gain closed loop on roads ``[B, N]``,
    scenario b's controller believing in road ``beliefs[b]`` (one compiled function serves
    every belief and every controller of the same shapes)."""

    def one(road, belief):
        run = closed_loop.simulate_core(x0, traj, chassis, road, ctrl._replace(belief=belief),
                                        dt, 1, num_steps, False)
        return closed_loop.run_metrics(run), run.status

    return jax.vmap(one)(roads, beliefs)


def compile_batch(x0, traj, chassis, roads, ctrl, *, dt: float, num_steps: int, chunk: int):
    """The simulation of one chunk of ``min(chunk, B)`` scenarios, compiled ahead of time."""
    part = jax.tree_util.tree_map(lambda a: a[:min(chunk, int(roads.F_N.shape[0]))], roads)
    return _batch.lower(x0, traj, chassis, part, part, ctrl, jnp.asarray(dt, dtype=float),
                        num_steps).compile()


def run_batch(compiled, x0, traj, chassis, roads, beliefs, ctrl, *, dt: float, chunk: int,
              label: str) -> dict:
    """Metrics of every road in chunks of ``chunk`` (the compiled shape; the last chunk is
    padded with copies of its first scenario). ``beliefs`` has the leading axis of ``roads``.
    Returns numpy ``[B]`` arrays per metric and ``status``, and the wall time."""
    B = int(roads.F_N.shape[0])
    chunk = min(chunk, B)
    dt_arr = jnp.asarray(dt, dtype=float)
    outs, statuses = [], []
    start = time.perf_counter()
    for lo in range(0, B, chunk):
        part, bel = (jax.tree_util.tree_map(lambda a, lo=lo: np.asarray(a)[lo:lo + chunk], t)
                     for t in (roads, beliefs))
        n = int(part.F_N.shape[0])
        if n < chunk:
            part, bel = (jax.tree_util.tree_map(
                lambda a, n=n: np.concatenate([a, np.repeat(a[:1], chunk - n, axis=0)]), t)
                for t in (part, bel))
        m, st = compiled(x0, traj, chassis, part, bel, ctrl, dt_arr)
        outs.append(jax.tree_util.tree_map(lambda a, n=n: np.asarray(a)[:n], m))
        statuses.append(np.asarray(st)[:n])
        done, elapsed = lo + n, time.perf_counter() - start
        print(f"  {label}: {done:6d}/{B} scenarios, {elapsed:6.1f} s, "
              f"ETA {elapsed / done * (B - done):6.1f} s", flush=True)
    wall_s = time.perf_counter() - start
    merged = jax.tree_util.tree_map(lambda *a: np.concatenate(a), *outs)
    result = {k: getattr(merged, k) for k in METRICS}
    result["status"] = np.concatenate(statuses)
    return {"per_scenario": result, "wall_s": wall_s, "padded_scenarios": -(-B // chunk) * chunk}


def quantiles(values: np.ndarray) -> dict:
    v = np.asarray(values, dtype=float)
    return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
            "p99": float(np.percentile(v, 99)), "max": float(np.max(v)),
            "mean": float(np.mean(v))}


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    """Spearman rank correlation (ties broken by order; continuous draws have none)."""
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    if np.std(ra) == 0 or np.std(rb) == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def summarize(per: dict, count: int, mu_peak: np.ndarray, named_names: list[str],
              tol: float, tol_heading: float) -> dict:
    """Statistics of the first ``count`` (Monte Carlo) scenarios; the named ones apart."""
    mc = {k: v[:count] for k, v in per.items()}
    err = mc["max_path_error"]
    within = err <= tol
    mu_peak = mu_peak[:count]
    mu_min = mu_peak.min(axis=1)
    by_friction = []
    for lo, hi, what in FRICTION_BINS:
        sel = (mu_min >= lo) & (mu_min < hi)
        row = {"mu_min_lo": lo, "mu_min_hi": None if np.isinf(hi) else hi, "what": what,
               "count": int(sel.sum())}
        if sel.any():
            row.update(median_max_path_error=float(np.median(err[sel])),
                       p90_max_path_error=float(np.percentile(err[sel], 90)),
                       fraction_within_tol=float(np.mean(within[sel])))
        by_friction.append(row)
    per_wheel = {"within_tol": mu_peak[within].mean(axis=0).tolist() if within.any() else None,
                 "outside_tol": mu_peak[~within].mean(axis=0).tolist()
                 if (~within).any() else None}
    named = {name: {k: float(per[k][count + i]) for k in METRICS} | {
        "status": int(per["status"][count + i])} for i, name in enumerate(named_names)}
    return {
        "count": int(count),
        "fraction_within_tol": float(np.mean(within)),
        "fraction_within_pose_tol": float(np.mean(within & (mc["max_heading_error"]
                                                            <= tol_heading))),
        "fraction_status_nonzero": float(np.mean(mc["status"] != 0)),
        "metrics": {k: quantiles(mc[k]) for k in METRICS},
        "by_friction": by_friction,
        "spearman_mu_min_vs_max_path_error": spearman(mu_min, err),
        "mean_mu_peak_per_wheel": per_wheel,
        "named": named,
    }


def plot_distributions(runs: list[dict], tol: float, path: Path) -> None:
    panels = (("max_path_error", "max path error [m]", True),
              ("peak_slip", "peak |slip| [-]", True),
              ("peak_torque", "peak |torque| [N m]", False))
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), constrained_layout=True)
    for col, (key, label, log) in enumerate(panels):
        values = [np.maximum(r["mc"][key], 1e-7) for r in runs]
        lo, hi = min(v.min() for v in values), max(v.max() for v in values)
        bins = np.geomspace(lo, hi * 1.0001, 60) if log else np.linspace(lo, hi * 1.0001, 60)
        for r, v in zip(runs, values, strict=True):
            axes[0, col].hist(v, bins=bins, histtype="step", lw=1.5, label=r["label"])
            x = np.sort(v)
            axes[1, col].plot(x, np.arange(1, x.size + 1) / x.size, lw=1.5, label=r["label"])
        for row in (0, 1):
            ax = axes[row, col]
            if log:
                ax.set_xscale("log")
            if key == "max_path_error":
                ax.axvline(tol, color="k", ls=":", lw=1.2, label=f"tol {tol:g} m")
            ax.set_xlabel(label)
            ax.grid(alpha=0.3)
        axes[0, col].set_yscale("log")
        axes[0, col].set_ylabel("scenarios")
        axes[1, col].set_ylabel("fraction of scenarios (CDF)")
    axes[0, 0].legend(fontsize=8)
    axes[1, 0].legend(fontsize=8, loc="lower right")
    fig.suptitle(runs[0]["title"], fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_friction(runs: list[dict], mu_peak: np.ndarray, tol: float, path: Path) -> None:
    """Max path error against the lowest per-wheel peak friction, one panel per run."""
    mu_min = mu_peak.min(axis=1)
    fig, axes = plt.subplots(1, len(runs), figsize=(6.5 * len(runs), 4.8), sharey=True,
                             squeeze=False, constrained_layout=True)
    for ax, r in zip(axes[0], runs, strict=True):
        err = np.maximum(r["mc"]["max_path_error"], 1e-7)
        ax.scatter(mu_min, err, s=3, alpha=0.35, color="tab:blue")
        ax.axhline(tol, color="k", ls=":", lw=1.2, label=f"tol {tol:g} m")
        ax.set_yscale("log")
        ax.set_xlabel("lowest per-wheel peak friction coefficient, min_i mu_peak,i")
        ax.set_title(f"{r['label']}: {np.mean(r['mc']['max_path_error'] <= tol):.1%} within tol",
                     fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0, 0].set_ylabel("max path error [m]")
    fig.suptitle(runs[0]["title"], fontsize=9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--quick", action="store_true",
                        help=f"{QUICK_COUNT} scenarios, maneuver time-scaled by "
                             f"{QUICK_TIME_SCALE} (seconds after the compile)")
    parser.add_argument("--count", type=int, default=None,
                        help="Monte Carlo scenarios (default 10000, --quick 64)")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument("--maneuver", default="diagonal", choices=sorted(trajectory.MANEUVERS))
    parser.add_argument("--time-scale", type=float, default=None,
                        help="maneuver time scale s (coordinates by s^2; default 1, --quick 0.3)")
    parser.add_argument("--belief", default="true", choices=(*BELIEFS, "both"),
                        help="the road the controller assumes (module docstring)")
    parser.add_argument("--tol", type=float, default=0.05,
                        help="tracking tolerance on the max path error [m]")
    parser.add_argument("--tol-heading", type=float, default=0.1,
                        help="heading tolerance [rad] of the pose fraction (with --tol)")
    parser.add_argument("--gains", type=Path, default=None,
                        help="a tune-gains gains.json: also run its tuned weights")
    parser.add_argument("--chunk", type=int, default=1024, help="scenarios per vmapped call")
    args = parser.parse_args(argv)
    count = args.count if args.count is not None else (QUICK_COUNT if args.quick else 10_000)
    time_scale = args.time_scale if args.time_scale is not None else (
        QUICK_TIME_SCALE if args.quick else 1.0)
    for name, value, ok in (("--count", count, count >= 1), ("--chunk", args.chunk,
                            args.chunk >= 1), ("--tol", args.tol, args.tol > 0),
                            ("--tol-heading", args.tol_heading, args.tol_heading > 0),
                            ("--time-scale", time_scale, time_scale > 0)):
        if not ok:
            parser.error(f"{name} must be positive, got {value}")
    args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    chassis = params.default_vehicle()
    F_N = params.static_normal_load(chassis.m)
    cfg = ScenarioConfig()
    random = jax.jit(sample_scenarios, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(args.seed), count, cfg, F_N)
    named_names, named = named_batch(cfg, F_N)
    scenarios = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), random, named)
    roads = jax.vmap(vehicle.road_from_scenario)(scenarios)
    roads = jax.tree_util.tree_map(np.asarray, roads)
    for k, leaf in enumerate(jax.tree_util.tree_leaves(roads)):
        if not np.all(np.isfinite(leaf)):
            raise ValueError(f"road leaf {k} has non-finite values")
    mu_peak = np.asarray(friction.mu(scenarios.coeffs, friction.peak_slip(scenarios.coeffs)))
    traj = scaled_maneuver(args.maneuver, time_scale)
    trajectory.check_trajectory(traj)
    dt = closed_loop.DEFAULT_DT
    num_steps = closed_loop.num_steps_for(traj, dt)
    x0 = vehicle.rest_state()
    nominal_road = vehicle.uniform_road("dry_concrete", chassis)

    controllers = {"vehicle_weights": params.vehicle_weights()}
    if args.gains is not None:
        from tuning.report import load_weights

        controllers["tuned"] = load_weights(args.gains)
    beliefs = BELIEFS if args.belief == "both" else (args.belief,)
    duration = trajectory.duration(traj)
    title = (f"{args.maneuver} (time scale {time_scale:g}, {duration:g} s, {num_steps} steps of "
             f"{dt * 1e3:g} ms), {count} friction scenarios (seed {args.seed}); "
             "default chassis, fixed lower layer")
    print(f"Monte Carlo: {title}; {len(named_names)} named scenarios alongside")

    B = count + len(named_names)
    belief_roads = {"true": roads, "nominal": jax.tree_util.tree_map(
        lambda a: np.broadcast_to(np.asarray(a), (B, *np.shape(a))), nominal_road)}
    ctrls = {cname: closed_loop.make_controller(w, nominal_road)
             for cname, w in controllers.items()}
    start = time.perf_counter()
    compiled = compile_batch(x0, traj, chassis, roads, next(iter(ctrls.values())), dt=dt,
                             num_steps=num_steps, chunk=args.chunk)
    compile_s = time.perf_counter() - start
    print(f"  compiled the vmapped simulation of {min(args.chunk, B)} scenarios in "
          f"{compile_s:.1f} s", flush=True)
    runs, summaries = [], []
    for cname, ctrl in ctrls.items():
        for belief in beliefs:
            label = f"{cname}, belief {belief}"
            r = run_batch(compiled, x0, traj, chassis, roads, belief_roads[belief], ctrl, dt=dt,
                          chunk=args.chunk, label=label)
            s = summarize(r["per_scenario"], count, mu_peak, named_names, args.tol,
                          args.tol_heading)
            s.update(controller=cname, belief=belief, wall_s=r["wall_s"],
                     padded_scenarios=r["padded_scenarios"],
                     vehicle_seconds_per_s=B * duration / r["wall_s"])
            summaries.append(s)
            runs.append({"label": label, "title": title, "per": r["per_scenario"],
                         "mc": {k: v[:count] for k, v in r["per_scenario"].items()},
                         "key": f"{cname}__{belief}"})
            print(f"  {label}: simulated in {r['wall_s']:.1f} s "
                  f"({s['vehicle_seconds_per_s']:.0f} vehicle-s/s)", flush=True)

    arrays = {"c1": scenarios.coeffs.c1, "c2": scenarios.coeffs.c2, "c3": scenarios.coeffs.c3,
              "F_N": scenarios.F_N, "tau_scale": scenarios.tau_scale, "lam0": scenarios.lam0}
    arrays = {k: np.asarray(v)[:count] for k, v in arrays.items()}
    arrays["mu_peak"] = mu_peak[:count]
    arrays["named_scenarios"] = np.asarray(named_names)
    for r in runs:
        for k, v in r["per"].items():
            arrays[f"{r['key']}__{k}"] = v[:count]
            arrays[f"{r['key']}__named__{k}"] = v[count:]
    np.savez_compressed(args.out / "mc_metrics.npz", **arrays)

    total_s = time.perf_counter() - t_start
    summary = {
        "config": {"count": count, "seed": args.seed, "maneuver": args.maneuver,
                   "time_scale": time_scale, "duration_s": duration, "dt": dt,
                   "num_steps": num_steps, "tol_max_path_error_m": args.tol,
                   "tol_max_heading_error_rad": args.tol_heading,
                   "beliefs": list(beliefs), "controllers": list(controllers),
                   "gains": None if args.gains is None else str(args.gains),
                   "chunk": args.chunk, "quick": args.quick,
                   "scenario_config": dataclasses.asdict(cfg),
                   "named_scenarios": named_names,
                   "chassis": "default_vehicle() (h_cg = 0: static loads)",
                   "initial_state": "rest at the origin"},
        "wall_time_s": total_s,
        "compile_s": compile_s,
        "runs": summaries,
    }
    (args.out / "mc_summary.json").write_text(json.dumps(summary, indent=2))
    with open(args.out / "mc_summary.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["controller", "belief", "metric", "median", "p90", "p99", "max", "mean",
                         "fraction_within_tol", "fraction_within_pose_tol",
                         "fraction_status_nonzero", "count"])
        for s in summaries:
            for k in METRICS:
                q = s["metrics"][k]
                writer.writerow([s["controller"], s["belief"], k, q["median"], q["p90"],
                                 q["p99"], q["max"], q["mean"], s["fraction_within_tol"],
                                 s["fraction_within_pose_tol"], s["fraction_status_nonzero"],
                                 s["count"]])
    plot_distributions(runs, args.tol, args.out / "mc_distributions.png")
    plot_friction(runs, mu_peak[:count], args.tol, args.out / "mc_friction.png")

    print(f"\n{'run':34} {'metric':18} {'median':>10} {'p90':>10} {'p99':>10} {'max':>10}")
    for s in summaries:
        name = f"{s['controller']}, belief {s['belief']}"
        for k in ("max_path_error", "rms_path_error", "final_error", "max_heading_error",
                  "peak_slip", "peak_torque"):
            q = s["metrics"][k]
            print(f"{name:34} {k:18} {q['median']:10.4g} {q['p90']:10.4g} {q['p99']:10.4g} "
                  f"{q['max']:10.4g}")
        print(f"{name:34} within {args.tol:g} m: {s['fraction_within_tol']:.1%} (and heading "
              f"within {args.tol_heading:g} rad: {s['fraction_within_pose_tol']:.1%}), "
              f"status != 0: "
              f"{s['fraction_status_nonzero']:.1%}, Spearman(mu_min, max path error) "
              f"{s['spearman_mu_min_vs_max_path_error']:+.2f}")
        for row in s["by_friction"]:
            if row["count"]:
                print(f"{'':34}   {row['what']:22} n = {row['count']:5d}: median max path "
                      f"error {row['median_max_path_error']:.3g} m, within tol "
                      f"{row['fraction_within_tol']:.1%}")
        dry, ice = s["named"]["uniform_dry_concrete"], s["named"]["uniform_ice"]
        print(f"{'':34}   named: dry concrete {dry['max_path_error']:.3g} m, ice "
              f"{ice['max_path_error']:.3g} m, split left ice "
              f"{s['named']['split_left_ice']['max_path_error']:.3g} m (max path error)")
    print(f"wrote {args.out} in {total_s:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
