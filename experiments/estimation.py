"""Estimation in the loop: an ice patch and split friction, known, estimated, nominal belief.

The vehicle (:func:`jglocal.params.default_vehicle`) drives the ``straight`` maneuver (2 m in
4 s and a 1 s hold) from rest with the lower layer of ``params.vehicle_weights()``, in two
cases:

* ``ice_patch``: dry concrete with an ice patch across the road from X = 0.3 m to 0.8 m
  (:class:`jglocal.vehicle.Patch`), which the wheels cross while the vehicle accelerates;
* ``split_friction``: the left wheels (1 and 4) on ice, the right on dry concrete, all the way.

and three beliefs:

* ``known``: the controller is told the road under each wheel at every step (the patch too);
* ``estimated``: it is told nothing; it runs on the default sensors (D19) through
  :func:`jglocal.estimated_loop.simulate_estimated` (force observer, velocity filter, dead
  reckoning, friction bank, D20), seeded by ``--seed``;
* ``nominal``: it assumes dry concrete everywhere.

each with two lower layers: ``fixed`` (one design, D14) and ``scheduled`` (redesigned every
20 steps at the schedule point of what the controller knows: the plant's state for known and
nominal (wheel speeds held at >= 5 rad/s), the estimated state for the estimated belief (at
>= 20 rad/s, ``estimated_loop.ESTIMATED_LIMITS``)). Every run of a case lasts the same
whole number of those blocks (the maneuver's steps rounded up), so their metrics cover the
same time.

Writes to ``--out``:

* ``estimation.json``: per case and belief every :class:`jglocal.closed_loop.RunMetrics` field
  and the run's status (the estimated loop may flag ``DIVERGED``: a step it refused, D20);
  under ``scheduled`` the same for the scheduled lower layer; for the estimated runs (fixed
  lower layer), per wheel and per stretch of constant surface, the convergence time of
  the bank's peak estimate (first time its posterior mean is within 25 % of the true peak, and
  the fraction of the rest of the stretch it stays there) and of the controller's limit (first
  time it is within [0.8, 1.25] of the true peak); the force and slip estimation errors (RMS,
  and the RMS of the force error over its reported standard deviation);
* ``estimation.csv``: the tracking table (case x belief x lower layer);
* ``estimation_<case>.png``: per wheel, true against estimated force (with the +/- 2 std band),
  slip and peak friction (true, posterior mean, the controller's limit) over time, and the
  tracking error of the three beliefs (the scheduled lower layer dashed).

``--quick`` runs the same cases on the maneuver compressed in time by 0.5 (positions by 0.25,
the same accelerations, :func:`jglocal.trajectory.time_scaled`), the patch moved with it.

Usage::

    python experiments/estimation.py --out results/estimation [--quick] [--seed 0]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 and the XLA CPU workaround, before any JAX computation

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import closed_loop as cl  # noqa: E402
from jglocal import estimated_loop as el  # noqa: E402
from jglocal import friction, params  # noqa: E402
from jglocal import trajectory as tr  # noqa: E402
from jglocal import vehicle as vh  # noqa: E402

N = 4
BELIEFS = ("known", "estimated", "nominal")
LOWER_LAYERS = ("fixed", "scheduled")
SCHEDULE_EVERY = 20  # steps between redesigns of the scheduled lower layer (40 ms at 2 ms)
CASES = ("ice_patch", "split_friction")
PATCH = (0.3, 0.8)  # m, world X of the ice patch (full run)
WITHIN = 0.25       # "converged": the posterior mean within 25 % of the true peak
FAR = 1e9           # m: where a road without a patch keeps its unused one (one compile)


def build_parser():
    p = common.parser(__doc__, "the maneuver compressed in time by 0.5 (a few seconds)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensors' noise")
    return p


def roads(scale: float, vehicle) -> dict:
    """The two cases' roads, both with a patch (the split road's far away)."""
    dry = vh.uniform_road("dry_concrete", vehicle)
    ice = friction.Burckhardt(*(jnp.full(N, c) for c in friction.surface("ice")))
    a, b = (scale * x for x in PATCH)
    split = vh.road_from_scenario(friction.named_scenarios(float(dry.F_N[0]))["split_left_ice"])
    return {
        "ice_patch": dry._replace(patch=vh.Patch(ice, jnp.asarray(a), jnp.asarray(b))),
        "split_friction": split._replace(patch=vh.Patch(split.coeffs, jnp.asarray(FAR),
                                                        jnp.asarray(FAR))),
    }


def run_case(traj, vehicle, road, nominal, seed: int) -> dict:
    """``{(belief, lower layer): (run, trace or None)}``."""
    weights = params.vehicle_weights()
    x0 = vh.rest_state()
    steps = cl.scheduled_steps(cl.num_steps_for(traj, cl.DEFAULT_DT), SCHEDULE_EVERY)
    out = {}
    for layer in LOWER_LAYERS:
        sched = dict(scheduled=layer == "scheduled", schedule_every=SCHEDULE_EVERY,
                     num_steps=steps)
        out["known", layer] = (cl.simulate(x0, traj, vehicle, road,
                                           cl.make_controller(weights, road), **sched), None)
        out["nominal", layer] = (cl.simulate(x0, traj, vehicle, road,
                                             cl.make_controller(weights, nominal), **sched),
                                 None)
        out["estimated", layer] = el.simulate_estimated(x0, traj, vehicle, road,
                                                        cl.make_controller(weights, nominal),
                                                        key=jax.random.key(seed), **sched)
    return out


def stretches(peak_true: np.ndarray) -> list[tuple[int, int]]:
    """``[start, end)`` step ranges over which a wheel's true peak friction is constant."""
    change = np.nonzero(np.abs(np.diff(peak_true)) > 1e-6 * np.abs(peak_true).max())[0] + 1
    edges = [0, *change.tolist(), peak_true.size]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:], strict=True) if b - a > 1]


def convergence(run: cl.VehicleRun, trace: el.EstimatedTrace) -> list[dict]:
    t = np.asarray(run.t)
    rows = []
    for i in range(N):
        true = np.asarray(trace.peak_true[:, i])
        mean = np.asarray(trace.peak_mean[:, i])
        limit = np.asarray(trace.peak_limit[:, i])
        for a, b in stretches(true):
            near = np.abs(mean[a:b] - true[a]) <= WITHIN * true[a]
            lim = (limit[a:b] >= 0.8 * true[a]) & (limit[a:b] <= 1.25 * true[a])
            first = int(np.argmax(near)) if near.any() else None
            first_lim = int(np.argmax(lim)) if lim.any() else None
            rows.append({
                "wheel": i + 1, "t_start": float(t[a]), "t_end": float(t[b - 1]),
                "true_peak": float(true[a]),
                "mean_converged_after_s": None if first is None else float(t[a + first] - t[a]),
                "mean_stays_within": None if first is None else float(near[first:].mean()),
                "limit_converged_after_s": None if first_lim is None
                else float(t[a + first_lim] - t[a]),
                "final_mean": float(mean[b - 1]), "final_limit": float(limit[b - 1]),
            })
    return rows


def estimation_errors(run: cl.VehicleRun, trace: el.EstimatedTrace) -> dict:
    F = np.asarray(run.x[:, 6 + N:])
    dF = np.asarray(trace.F_hat) - F
    ds = np.asarray(trace.slip_hat) - np.asarray(run.slip)
    return {"force_rms_N": float(np.sqrt(np.mean(dF ** 2))),
            "force_rms_over_std": float(np.sqrt(np.mean((dF / np.asarray(trace.F_std)) ** 2))),
            "force_peak_N": float(np.abs(F).max()),
            "slip_rms": float(np.sqrt(np.mean(ds ** 2))),
            "slip_rms_over_std": float(np.sqrt(np.mean((ds / np.asarray(trace.slip_std)) ** 2))),
            "pose_drift_m": float(np.linalg.norm(np.asarray(trace.pose_hat[-1, :2]
                                                            - run.x[-1, :2])))}


def metrics_of(run) -> dict:
    m = cl.run_metrics(run)
    return {**{k: float(v) for k, v in m._asdict().items()}, "status": int(run.status)}


def plot_case(name: str, runs: dict, path: Path) -> None:
    plt = common.pyplot()
    run, trace = runs["estimated", "fixed"]
    t = np.asarray(run.t)
    fig = plt.figure(figsize=(15, 10.5), layout="constrained")
    grid = fig.add_gridspec(4, N)
    F = np.asarray(run.x[:, 6 + N:])
    for i in range(N):
        ax = fig.add_subplot(grid[0, i])
        Fh, s = np.asarray(trace.F_hat[:, i]), np.asarray(trace.F_std[:, i])
        ax.fill_between(t, Fh - 2 * s, Fh + 2 * s, color="C1", alpha=0.2, lw=0,
                        label="estimate +/- 2 std")
        ax.plot(t, Fh, color="C1", lw=0.6, label="estimated")
        ax.plot(t, F[:, i], color="k", lw=1.0, label="true")
        ax.set_title(f"wheel {i + 1}: tire force [N]")
        ax = fig.add_subplot(grid[1, i])
        ax.plot(t, np.asarray(trace.slip_hat[:, i]), color="C1", lw=0.6, label="estimated")
        ax.plot(t, np.asarray(run.slip[:, i]), color="k", lw=1.0, label="true")
        ax.set_title(f"wheel {i + 1}: slip")
        ax.set_ylim(-0.3, 0.3)
        ax = fig.add_subplot(grid[2, i])
        ax.plot(t, np.asarray(trace.peak_true[:, i]), color="k", lw=1.2, label="true peak")
        ax.plot(t, np.asarray(trace.peak_mean[:, i]), color="C0", lw=1.0,
                label="posterior mean")
        ax.plot(t, np.asarray(trace.peak_limit[:, i]), color="C3", lw=1.0,
                label="controller's limit")
        ax.set_title(f"wheel {i + 1}: peak friction")
        ax.set_ylim(0, 1.3)
        ax.set_xlabel("t [s]")
        if i == 0:
            for row in (0, 1, 2):
                fig.axes[row].legend(fontsize=7, loc="best")
    ax = fig.add_subplot(grid[3, :])
    for k, belief in enumerate(BELIEFS):
        for layer, style in zip(LOWER_LAYERS, ("-", "--"), strict=True):
            r = runs[belief, layer][0]
            e = np.linalg.norm(np.asarray(r.x[:, :2] - r.ref[:, :2]), axis=-1)
            flag = "" if int(r.status) == 0 else f", {cl.RunStatus.describe(r.status)}"
            ax.plot(np.asarray(r.t), 1e3 * e, color=f"C{k}", ls=style, lw=1.0,
                    label=f"{belief} belief, {layer} lower layer (max {1e3 * e.max():.1f} mm"
                          f"{flag})")
    ax.set_yscale("log")
    ax.set_ylabel("position error [mm]")
    ax.set_xlabel("t [s]")
    ax.legend(fontsize=8, ncol=2)
    fig.suptitle(f"{name}: what the controller estimates (default sensors) against the truth")
    common.save_figure(fig, path)


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    scale = 0.5 if args.quick else 1.0
    vehicle = params.default_vehicle()
    traj = tr.straight() if not args.quick else tr.time_scaled(tr.straight(), scale)
    nominal = vh.uniform_road("dry_concrete", vehicle)
    result = {"config": {"quick": args.quick, "seed": args.seed, "time_scale": scale,
                         "patch_x_m": [scale ** 2 * x for x in PATCH],
                         "maneuver": "straight", "within": WITHIN,
                         "schedule_every": SCHEDULE_EVERY,
                         "schedule_limits": {
                             "known_nominal": cl.DEFAULT_LIMITS._asdict(),
                             "estimated": el.ESTIMATED_LIMITS._asdict()}}, "cases": {}}
    table = []
    for case, road in roads(scale ** 2, vehicle).items():
        runs = run_case(traj, vehicle, road, nominal, args.seed)
        record = {b: metrics_of(runs[b, "fixed"][0]) for b in BELIEFS}
        record["scheduled"] = {b: metrics_of(runs[b, "scheduled"][0]) for b in BELIEFS}
        run, trace = runs["estimated", "fixed"]
        record["convergence"] = convergence(run, trace)
        record["estimation_errors"] = estimation_errors(run, trace)
        result["cases"][case] = record
        for layer in LOWER_LAYERS:
            for b in BELIEFS:
                m = record[b] if layer == "fixed" else record["scheduled"][b]
                table.append({"case": case, "belief": b, "lower_layer": layer, **m})
        plot_case(case, runs, args.out / f"estimation_{case}.png")
    common.write_json(args.out / "estimation.json", result)
    common.write_csv(args.out / "estimation.csv", table)
    print(f"{'case':16} {'belief':10} {'lower layer':11} {'max path error':>15} {'final':>9} "
          f"{'max heading':>12} {'peak slip':>10}  status")
    for row in table:
        print(f"{row['case']:16} {row['belief']:10} {row['lower_layer']:11} "
              f"{row['max_path_error'] * 1e3:12.1f} mm "
              f"{row['final_error'] * 1e3:6.1f} mm {row['max_heading_error']:9.3f} rad "
              f"{row['peak_slip']:10.3f}  {cl.RunStatus.describe(row['status'])}")
    for case, record in result["cases"].items():
        print(f"{case}: convergence of the bank's peak (posterior mean within "
              f"{WITHIN:.0%} of the truth), per wheel and stretch:")
        for c in record["convergence"]:
            after = c["mean_converged_after_s"]
            print(f"  wheel {c['wheel']} from {c['t_start']:.2f} s on mu_peak "
                  f"{c['true_peak']:.3f}: "
                  + ("not reached" if after is None else
                     f"after {after:.3f} s, then within {c['mean_stays_within']:.0%}")
                  + f"; the limit ends at {c['final_limit']:.3f}")
        e = record["estimation_errors"]
        print(f"  force error RMS {e['force_rms_N']:.2f} N ({e['force_rms_over_std']:.2f} std), "
              f"slip error RMS {e['slip_rms']:.4f} ({e['slip_rms_over_std']:.2f} std), "
              f"dead-reckoning drift {1e3 * e['pose_drift_m']:.1f} mm")
    print(f"wrote {args.out} in {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
