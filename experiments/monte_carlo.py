"""Monte Carlo over friction: one maneuver on 10,000 seeded friction scenarios, vmapped.

Every scenario is a draw of :func:`tuning.scenarios.sample_scenarios` (the tuner's held-out
distribution, :class:`tuning.config.ScenarioConfig` defaults: per wheel a mixture of two
surfaces from dry concrete to ice, an operating slip, a relaxation-time multiplier, and per
vehicle a static longitudinal/lateral load transfer of up to 20 %), turned into a plant road by
``jax.vmap(vehicle.road_from_scenario)``. The named scenarios of
:func:`tuning.scenarios.named_batch` (each surface on all wheels, split friction, one wheel on
ice) run in the same batch as fixed reference points; they are reported apart and never enter
the distribution's statistics.

The closed loop is :mod:`jglocal.closed_loop` with the fixed (or, ``--lower-layer
scheduled``, the scheduled) lower layer of ``make_controller(params.vehicle_weights(),
belief)`` (``--gains`` adds the tuned weights of a ``tune-gains`` output) on the default
chassis (no dynamic load transfer), Rosenbrock steps of ``dt = 2 ms``, from rest. What the
controller believes about the road (``--belief``):

* ``true``: each scenario's own per-wheel curves and loads (a perfect friction estimator;
  the default, as in the library's experiments, :mod:`jglocal.upper`);
* ``nominal``: dry concrete with static loads on every wheel, whatever the road is (an unaware
  controller): the robustness of the lower layer to a wrong friction model;
* ``estimated``: told nothing; it runs on the default sensors and learns the road as it
  drives (:func:`jglocal.estimated_loop.estimated_metrics`: force observer, velocity filter,
  dead reckoning, friction bank, docs/design.md#D20), each scenario with its own noise seed;
* ``both``: true and nominal, on the same scenarios; ``all``: the three.

``--patch-fraction F`` gives a seeded fraction F of the Monte Carlo scenarios an ice patch
mid-run: a band of world X, crossed by the wheels of one axle (front or rear, drawn), that
starts 10 to 60 % of the maneuver's X range past that axle's start and is 15 to 35 % of it
long, ice under every wheel (:class:`jglocal.vehicle.Patch`). The true belief is told about it
(each wheel's curve where it stands); the summary breaks every run down by surface change.

The simulation is :func:`jglocal.closed_loop.simulate_many` with a belief per scenario
(``beliefs``: the scenarios' own roads, or the nominal road broadcast to the batch), compiled
once ahead of time (:func:`jglocal.closed_loop.compile_many`) for every belief and controller,
run in chunks of ``--chunk`` scenarios (the last chunk is padded), metrics only
(:func:`jglocal.closed_loop.run_metrics`), so memory stays flat.

Writes to ``--out``:

* ``mc_metrics.npz``: per scenario (``[count]``) every :class:`~jglocal.closed_loop.RunMetrics`
  field and the status of each run (keys ``<controller>__<belief>__<metric>``, the named
  scenarios under ``<controller>__<belief>__named__<metric>``), and the scenarios (``c1, c2, c3,
  F_N, tau_scale, lam0, mu_peak [count, 4]``, ``named_scenarios``, ``patched [count]``);
* ``mc_summary.json`` and ``mc_summary.csv``: per run the median, p90, p99, max and mean of each
  metric, the fraction of scenarios whose max path error is within ``--tol`` (and, the pose
  fraction, whose max heading error is also within ``--tol-heading``: position alone flatters
  a controller that lets the vehicle spin), the fraction with a non-zero status, a breakdown by
  the lowest per-wheel peak friction and by surface change, and the named scenarios' metrics;
  with the estimated belief, ``belief_comparison``: its within-tolerance fractions minus the
  nominal's and the true's (percentage points) and its median and p90 max path error over
  theirs;
* ``mc_distributions.png`` (histograms and CDFs of max path error, peak slip, peak torque) and
  ``mc_friction.png`` (max path error against the lowest per-wheel peak friction).

The maneuver defaults to ``diagonal`` (2 m at 45 degrees in 4 s plus a 1 s hold, heading
fixed): only wheels 2 and 4 can push along that direction, so the outcome hangs on two
wheels' grip (straight and square ask all four; square runs 12 s). At 5 s it costs 2500
steps: 10,000 scenarios took 3 to 5 minutes per belief on the 2 shared cores (measured 308 s at
a load average of 6 and 189 s as it fell; ``--belief both``: 8.6 minutes in all). ``--quick``
runs 64 scenarios on the same maneuver compressed by ``--time-scale 0.3``
(:func:`jglocal.trajectory.time_scaled`: times by 0.3, every coordinate by 0.09: the same
accelerations, so the same friction demand, in 1.5 s): under a second of simulation after a
compile of 5 to 10 s.

With more than one JAX device (a GPU node with several GPUs, forced CPU devices, or a cluster
joined with ``--coordinator HOST:PORT --num-processes N --process-id K`` or the environment
of :mod:`jglocal.distributed`, docs/design.md#D18) each chunk is sharded over every device of
every process (``simulate_many(..., mesh=...)``, ``--chunk`` rounded up to a multiple
of the devices) and the metrics gathered back; only process 0 prints and writes ``--out``.
Every scenario's metrics are those of the one-device run (the same per-scenario simulation)
to rounding; except for the estimated belief's chaotic runs (a wheel spinning on ice), which
the batch shape alone moves (docs/design.md#D18).

``--lower-layer scheduled`` runs every belief with the scheduled lower layer (redesigned every
20 steps, D14) instead of the fixed one: at the plant's state for the true and nominal
beliefs (wheel speeds held at >= 5 rad/s), at the estimated state for the estimated one (held
at >= 20 rad/s, ``estimated_loop.ESTIMATED_LIMITS``, D20).

Usage::

    python experiments/monte_carlo.py --out results/monte_carlo [--quick] [--count 10000]
        [--seed 0] [--maneuver diagonal] [--belief true|nominal|estimated|both|all]
        [--patch-fraction 0] [--lower-layer fixed|scheduled] [--tol 0.05]
        [--tol-heading 0.1]
        [--gains results/tune-gains/gains.json] [--chunk 1024] [--jacobian-every 1]
        [--coordinator HOST:PORT --num-processes N --process-id K]
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from functools import partial
from pathlib import Path

from jglocal import runtime

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import (  # noqa: E402
    closed_loop,
    distributed,
    estimated_loop,
    friction,
    params,
    trajectory,
    vehicle,
)
from jglocal.closed_loop import RunMetrics  # noqa: E402
from tuning.config import ScenarioConfig  # noqa: E402
from tuning.report import log_x, log_y  # noqa: E402
from tuning.scenarios import named_batch, sample_scenarios  # noqa: E402

plt = common.pyplot()

METRICS = RunMetrics._fields
BELIEFS = ("true", "nominal", "estimated")
BELIEF_SETS = {"both": ("true", "nominal"), "all": BELIEFS}
#: Where a road without a surface change keeps its (unused) patch [m]: every road of a batch
#: has one, so that all share one compiled simulation.
FAR = 1e9
#: Bins of the lowest per-wheel peak friction coefficient ``min_i mu_peak,i`` (snow 0.19, wet
#: cobblestone 0.38, wet asphalt 0.80, dry concrete 1.09 on the D12 curves).
FRICTION_BINS = ((0.0, 0.2, "a wheel on ice/snow"), (0.2, 0.6, "a wheel on wet ground"),
                 (0.6, np.inf, "every wheel grippy"))
QUICK_COUNT = 64
QUICK_TIME_SCALE = 0.3
LOWER_LAYERS = ("fixed", "scheduled")
SCHEDULE_EVERY = 20  # steps between redesigns of the scheduled lower layer (40 ms at 2 ms)
#: Metrics of the printed table (every one goes to the files).
PRINTED = ("max_path_error", "rms_path_error", "final_error", "max_heading_error", "peak_slip",
           "peak_torque")
CSV_FIELDS = ("median", "p90", "p99", "max", "mean")
CSV_FRACTIONS = ("fraction_within_tol", "fraction_within_pose_tol", "fraction_status_nonzero",
                 "count")


def build_parser():
    parser = common.parser(__doc__, f"{QUICK_COUNT} scenarios, maneuver time-scaled by "
                                    f"{QUICK_TIME_SCALE} (seconds after the compile)")
    parser.add_argument("--count", type=int, default=None,
                        help="Monte Carlo scenarios (default 10000, --quick 64)")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument("--maneuver", default="diagonal", choices=sorted(trajectory.MANEUVERS))
    parser.add_argument("--time-scale", type=float, default=None,
                        help="maneuver time scale s (coordinates by s^2; default 1, --quick 0.3)")
    parser.add_argument("--belief", default="true", choices=(*BELIEFS, *BELIEF_SETS),
                        help="the road the controller assumes (module docstring)")
    parser.add_argument("--patch-fraction", type=float, default=0.0,
                        help="fraction of the Monte Carlo scenarios whose road changes mid-run "
                             "(an ice patch across the path; module docstring)")
    parser.add_argument("--lower-layer", default="fixed", choices=LOWER_LAYERS,
                        help="the fixed lower layer, or the scheduled one (redesigned every "
                             f"{SCHEDULE_EVERY} steps at what the controller knows)")
    parser.add_argument("--tol", type=float, default=0.05,
                        help="tracking tolerance on the max path error [m]")
    parser.add_argument("--tol-heading", type=float, default=0.1,
                        help="heading tolerance [rad] of the pose fraction (with --tol)")
    parser.add_argument("--gains", type=Path, default=None,
                        help="a tune-gains gains.json: also run its tuned weights")
    parser.add_argument("--chunk", type=int, default=1024, help="scenarios per vmapped call")
    parser.add_argument("--jacobian-every", type=int, default=1, metavar="K",
                        help="the true and nominal beliefs' Rosenbrock steps factor W every K "
                             "steps and reuse it in between (opt-in, about 1.6x faster at 10; "
                             "docs/design.md#D14 'Frozen Jacobian'); the estimated belief "
                             "always refreshes it every step")
    distributed.add_arguments(parser)
    return parser


def parse_args(argv):
    """The arguments, with ``count`` and ``time_scale`` resolved for ``--quick``."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.count is None:
        args.count = QUICK_COUNT if args.quick else 10_000
    if args.time_scale is None:
        args.time_scale = QUICK_TIME_SCALE if args.quick else 1.0
    for name in ("count", "chunk", "tol", "tol_heading", "time_scale", "jacobian_every"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be positive, got "
                         f"{getattr(args, name)}")
    if not 0.0 <= args.patch_fraction <= 1.0:
        parser.error(f"--patch-fraction must be in [0, 1], got {args.patch_fraction}")
    return args


def add_patches(roads, seed: int, count: int, fraction: float, x_extent: float,
                axle: float):
    """Every road with a :class:`jglocal.vehicle.Patch`: a seeded ``fraction`` of the first
    ``count`` (Monte Carlo) roads get ice on every wheel over a band of world X that the wheels
    of one axle (front or rear, drawn; ``axle`` = l_x, m) drive through: it starts U(0.1, 0.6)
    and is U(0.15, 0.35) long, both times ``x_extent`` (the maneuver's X range), past that
    axle's starting point. The others (and the named scenarios) keep their own curves there
    and the band far away. Returns the roads and the ``[B]`` mask of patched ones."""
    B = np.shape(roads.F_N)[0]
    rng = np.random.default_rng([seed, 12])
    patched = np.zeros(B, dtype=bool)
    patched[:count] = rng.random(count) < fraction
    start = rng.choice([-axle, axle], B) + x_extent * rng.uniform(0.1, 0.6, B)
    end = start + x_extent * rng.uniform(0.15, 0.35, B)
    ice = friction.surface("ice")
    coeffs = friction.Burckhardt(*(np.where(patched[:, None], c_ice, np.asarray(c))
                                   for c_ice, c in zip(ice, roads.coeffs, strict=True)))
    patch = vehicle.Patch(coeffs=coeffs, x_start=np.where(patched, start, FAR),
                          x_end=np.where(patched, end, FAR))
    return roads._replace(patch=patch), patched


def draw_roads(seed: int, count: int, cfg: ScenarioConfig, chassis):
    """``count`` seeded draws and the named scenarios after them: the scenarios, their plant
    roads (numpy), the named scenarios' names and every wheel's peak friction coefficient."""
    F_N = params.static_normal_load(chassis.m)
    random = jax.jit(sample_scenarios, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(seed), count, cfg, F_N)
    named_names, named = named_batch(cfg, F_N)
    scenarios = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), random, named)
    roads = jax.tree_util.tree_map(np.asarray, jax.vmap(vehicle.road_from_scenario)(scenarios))
    mu_peak = np.asarray(friction.mu(scenarios.coeffs, friction.peak_slip(scenarios.coeffs)))
    return scenarios, roads, named_names, mu_peak


def controllers(gains: Path | None, belief) -> dict:
    """The fixed-gain controllers compared (``vehicle_weights``, and ``tuned`` with
    ``--gains``), each believing ``belief`` until a run gives it its own."""
    weights = {"vehicle_weights": params.vehicle_weights()}
    if gains is not None:
        from tuning.report import load_weights

        weights["tuned"] = load_weights(gains)
    return {name: closed_loop.make_controller(w, belief) for name, w in weights.items()}


def run_batch(simulate, roads, beliefs, ctrl, label: str) -> dict:
    """Metrics of every road (``simulate``: :func:`jglocal.closed_loop.simulate_many` with the
    maneuver and the mesh bound), scenario b believing ``beliefs[b]``:
    numpy ``[B]`` arrays per metric and ``status``, and the wall time."""
    start = time.perf_counter()

    def progress(done: int, total: int) -> None:
        elapsed = time.perf_counter() - start
        if distributed.is_main():
            print(f"  {label}: {done:6d}/{total} scenarios, {elapsed:6.1f} s, "
                  f"ETA {elapsed / done * (total - done):6.1f} s", flush=True)

    metrics, status = simulate(roads, ctrl, beliefs=beliefs, progress=progress)
    per = {k: getattr(metrics, k) for k in METRICS}
    per["status"] = status
    return {"per_scenario": per, "wall_s": time.perf_counter() - start}


def estimated_batch(x0, traj, chassis, keys, roads, ctrl, *, beliefs, dt, num_steps,
                    chunk_size, scheduled=False, schedule_every=SCHEDULE_EVERY, progress=None):
    """The estimated belief's metrics (:func:`jglocal.estimated_loop.estimated_metrics`): the
    controller's own belief (the nominal road) gives only its static loads; the curves come
    from its friction bank. With more than one device, every chunk is sharded over every
    device of every process (D18)."""
    mesh = distributed.scenario_mesh() if jax.device_count() > 1 else None
    return estimated_loop.estimated_metrics(x0, traj, chassis, roads, ctrl, keys, dt=dt,
                                            num_steps=num_steps, chunk_size=chunk_size,
                                            scheduled=scheduled,
                                            schedule_every=schedule_every, mesh=mesh,
                                            progress=progress)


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
              tol: float, tol_heading: float, patched: np.ndarray | None = None) -> dict:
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
    pose_ok = within & (mc["max_heading_error"] <= tol_heading)
    patched = np.zeros(count, dtype=bool) if patched is None else patched
    by_patch = [{"what": what, "count": int(sel.sum()),
                 "fraction_within_tol": float(np.mean(within[sel])) if sel.any() else None,
                 "fraction_within_pose_tol": float(np.mean(pose_ok[sel])) if sel.any() else None,
                 "median_max_path_error": float(np.median(err[sel])) if sel.any() else None}
                for what, sel in (("no surface change", ~patched),
                                  ("an ice patch mid-run", patched))]
    return {
        "count": int(count),
        "by_surface_change": by_patch,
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


def run_config(args, cfg, named_names, beliefs, ctrls, duration, num_steps, dt) -> dict:
    """The ``config`` record of ``mc_summary.json``."""
    return {"count": args.count, "seed": args.seed, "maneuver": args.maneuver,
            "time_scale": args.time_scale, "duration_s": duration, "dt": dt,
            "num_steps": num_steps, "tol_max_path_error_m": args.tol,
            "tol_max_heading_error_rad": args.tol_heading,
            "beliefs": list(beliefs), "controllers": list(ctrls),
            "patch_fraction": args.patch_fraction, "lower_layer": args.lower_layer,
            "schedule_every": SCHEDULE_EVERY if args.lower_layer == "scheduled" else None,
            "schedule_limits": {"true_nominal": closed_loop.DEFAULT_LIMITS._asdict(),
                                "estimated": estimated_loop.ESTIMATED_LIMITS._asdict()}
            if args.lower_layer == "scheduled" else None,
            "gains": None if args.gains is None else str(args.gains),
            "chunk": args.chunk, "quick": args.quick, "jacobian_every": args.jacobian_every,
            "scenario_config": dataclasses.asdict(cfg),
            "named_scenarios": named_names,
            "chassis": "default_vehicle() (h_cg = 0: static loads)",
            "initial_state": "rest at the origin"}


# -------------------------------------------------------------------------------- outputs
def write_npz(path: Path, scenarios, mu_peak, named_names, runs, count: int,
              patched: np.ndarray) -> None:
    """Per scenario every metric of every run and the scenarios themselves."""
    c = scenarios.coeffs
    arrays = {"c1": c.c1, "c2": c.c2, "c3": c.c3, "F_N": scenarios.F_N,
              "tau_scale": scenarios.tau_scale, "lam0": scenarios.lam0}
    arrays = {k: np.asarray(v)[:count] for k, v in arrays.items()}
    arrays["mu_peak"] = mu_peak[:count]
    arrays["named_scenarios"] = np.asarray(named_names)
    arrays["patched"] = np.asarray(patched)[:count]
    for r in runs:
        for k, v in r["per"].items():
            arrays[f"{r['key']}__{k}"] = v[:count]
            arrays[f"{r['key']}__named__{k}"] = v[count:]
    np.savez_compressed(path, **arrays)


def compare_beliefs(summaries: list[dict]) -> list[dict]:
    """Per controller, the estimated belief against the nominal and the true one: differences
    of the within-tolerance fractions (percentage points, estimated minus the other) and ratios
    of the median and p90 max path errors (estimated over the other)."""
    rows = []
    by = {(s["controller"], s["belief"]): s for s in summaries}
    for (cname, belief), est in by.items():
        if belief != "estimated":
            continue
        for other in ("nominal", "true"):
            o = by.get((cname, other))
            if o is None:
                continue
            q_e, q_o = est["metrics"]["max_path_error"], o["metrics"]["max_path_error"]
            rows.append({
                "controller": cname, "estimated_vs": other,
                "within_tol_pp": 100 * (est["fraction_within_tol"] - o["fraction_within_tol"]),
                "within_pose_tol_pp": 100 * (est["fraction_within_pose_tol"]
                                             - o["fraction_within_pose_tol"]),
                "median_max_path_error_ratio": q_e["median"] / max(q_o["median"], 1e-300),
                "p90_max_path_error_ratio": q_e["p90"] / max(q_o["p90"], 1e-300)})
    return rows


def write_csv(path: Path, summaries: list[dict]) -> None:
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["controller", "belief", "metric", *CSV_FIELDS, *CSV_FRACTIONS])
        for s in summaries:
            for k in METRICS:
                writer.writerow([s["controller"], s["belief"], k,
                                 *(s["metrics"][k][f] for f in CSV_FIELDS),
                                 *(s[f] for f in CSV_FRACTIONS)])


def print_table(summaries: list[dict], tol: float, tol_heading: float) -> None:
    print(f"\n{'run':34} {'metric':18} {'median':>10} {'p90':>10} {'p99':>10} {'max':>10}")
    for s in summaries:
        name = f"{s['controller']}, belief {s['belief']}"
        for k in PRINTED:
            q = s["metrics"][k]
            print(f"{name:34} {k:18} {q['median']:10.4g} {q['p90']:10.4g} {q['p99']:10.4g} "
                  f"{q['max']:10.4g}")
        print(f"{name:34} within {tol:g} m: {s['fraction_within_tol']:.1%} (and heading "
              f"within {tol_heading:g} rad: {s['fraction_within_pose_tol']:.1%}), "
              f"status != 0: {s['fraction_status_nonzero']:.1%}, Spearman(mu_min, max path "
              f"error) {s['spearman_mu_min_vs_max_path_error']:+.2f}")
        for row in s["by_friction"]:
            if row["count"]:
                print(f"{'':34}   {row['what']:22} n = {row['count']:5d}: median max path "
                      f"error {row['median_max_path_error']:.3g} m, within tol "
                      f"{row['fraction_within_tol']:.1%}")
        for row in s["by_surface_change"]:
            if row["count"] and any(r["count"] for r in s["by_surface_change"][1:]):
                print(f"{'':34}   {row['what']:22} n = {row['count']:5d}: within tol "
                      f"{row['fraction_within_tol']:.1%}, with heading "
                      f"{row['fraction_within_pose_tol']:.1%}")
        named = {k: v["max_path_error"] for k, v in s["named"].items()}
        print(f"{'':34}   named: dry concrete {named['uniform_dry_concrete']:.3g} m, ice "
              f"{named['uniform_ice']:.3g} m, split left ice {named['split_left_ice']:.3g} m "
              "(max path error)")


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
            if key == "max_path_error":
                ax.axvline(tol, color="k", ls=":", lw=1.2, label=f"tol {tol:g} m")
            if log:
                log_x(ax)  # legible over a narrow range too
            ax.set_xlabel(label)
            ax.grid(alpha=0.3)
        log_y(axes[0, col])
        axes[0, col].set_ylabel("scenarios")
        axes[1, col].set_ylabel("fraction of scenarios (CDF)")
    axes[0, 0].legend(fontsize=8)
    axes[1, 0].legend(fontsize=8, loc="lower right")
    fig.suptitle(runs[0]["title"], fontsize=10)
    common.save_figure(fig, path)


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
        ax.set_xlabel("lowest per-wheel peak friction coefficient, min_i mu_peak,i [-]")
        ax.set_title(f"{r['label']}: {np.mean(r['mc']['max_path_error'] <= tol):.1%} within tol",
                     fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
    axes[0, 0].set_ylabel("max path error [m]")
    fig.suptitle(runs[0]["title"], fontsize=9)
    common.save_figure(fig, path)


# ----------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        distributed.join_from_args(args)  # a cluster, if one is asked for (D18)
    except distributed.ClusterError as err:
        print(f"monte_carlo.py: error: {err}", file=sys.stderr)
        return 2
    main_process = distributed.is_main()
    say = print if main_process else (lambda *a, **k: None)
    if main_process:
        args.out.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    count, chassis, cfg = args.count, params.default_vehicle(), ScenarioConfig()
    scenarios, roads, named_names, mu_peak = draw_roads(args.seed, count, cfg, chassis)
    traj = trajectory.time_scaled(trajectory.maneuver(args.maneuver), args.time_scale)
    x_extent = float(np.ptp(np.asarray(traj.pose)[:, 0])) or 1.0
    roads, patched = add_patches(roads, args.seed, count, args.patch_fraction, x_extent,
                                 float(chassis.l_x))
    dt, duration = closed_loop.DEFAULT_DT, trajectory.duration(traj)
    num_steps = closed_loop.num_steps_for(traj, dt)
    if args.lower_layer == "scheduled":  # whole blocks, as the scheduled simulations run them
        num_steps = closed_loop.scheduled_steps(num_steps, SCHEDULE_EVERY)
    nominal_road = vehicle.uniform_road("dry_concrete", chassis)
    ctrls = controllers(args.gains, nominal_road)
    beliefs = BELIEF_SETS.get(args.belief, (args.belief,))
    title = (f"{args.maneuver} (time scale {args.time_scale:g}, {duration:g} s, {num_steps} "
             f"steps of {dt * 1e3:g} ms), {count} friction scenarios (seed {args.seed}); "
             f"default chassis, {args.lower_layer} lower layer")
    say(f"Monte Carlo: {title}; {len(named_names)} named scenarios alongside")

    B = count + len(named_names)
    belief_roads = {"true": roads, "nominal": jax.tree_util.tree_map(
        lambda a: np.broadcast_to(np.asarray(a), (B, *np.shape(a))), nominal_road)}
    bound = {"dt": dt, "num_steps": num_steps, "chunk_size": args.chunk,
             "scheduled": args.lower_layer == "scheduled", "schedule_every": SCHEDULE_EVERY,
             "jacobian_every": args.jacobian_every}
    devices = jax.device_count()
    # with several devices, every chunk over every device of every process (D18)
    mesh = distributed.scenario_mesh() if devices > 1 else None
    simulate = partial(closed_loop.simulate_many, vehicle.rest_state(), traj, chassis,
                       mesh=mesh, **bound)
    compile_s = closed_loop.compile_many(vehicle.rest_state(), traj, chassis, roads,
                                         next(iter(ctrls.values())), beliefs=roads, mesh=mesh,
                                         **bound)
    where = (f", sharded over {devices} devices of {jax.process_count()} process(es)"
             if devices > 1 else "")
    say(f"  compiled the vmapped simulation of {min(args.chunk, B)} scenarios{where} in "
        f"{compile_s:.1f} s", flush=True)
    step = min(args.chunk, B)  # scenarios per chunk, rounded up to a multiple of the devices
    step = devices * -(-step // devices)
    runs, summaries = [], []
    keys = jax.random.split(jax.random.fold_in(jax.random.key(args.seed), 7), B)
    for (cname, ctrl), belief in ((c, b) for c in ctrls.items() for b in beliefs):
        label = f"{cname}, belief {belief}"
        if belief == "estimated":  # on sensors and estimates, D20
            exact = {k: v for k, v in bound.items() if k != "jacobian_every"}
            r = run_batch(partial(estimated_batch, vehicle.rest_state(), traj, chassis, keys,
                                  **exact), roads, None, ctrl, label)
        else:
            r = run_batch(simulate, roads, belief_roads[belief], ctrl, label)
        s = summarize(r["per_scenario"], count, mu_peak, named_names, args.tol, args.tol_heading,
                      patched[:count])
        s.update(controller=cname, belief=belief, wall_s=r["wall_s"],
                 padded_scenarios=-(-B // step) * step,
                 vehicle_seconds_per_s=B * duration / r["wall_s"])
        summaries.append(s)
        runs.append({"label": label, "title": title, "per": r["per_scenario"],
                     "mc": {k: v[:count] for k, v in r["per_scenario"].items()},
                     "key": f"{cname}__{belief}"})
        say(f"  {label}: simulated in {r['wall_s']:.1f} s "
            f"({s['vehicle_seconds_per_s']:.0f} vehicle-s/s)", flush=True)

    if not main_process:  # process 0 writes the outputs
        return 0

    comparison = compare_beliefs(summaries)
    write_npz(args.out / "mc_metrics.npz", scenarios, mu_peak, named_names, runs, count,
              patched)
    total_s = time.perf_counter() - t_start
    common.write_json(args.out / "mc_summary.json", {
        "config": run_config(args, cfg, named_names, beliefs, ctrls, duration, num_steps, dt),
        "wall_time_s": total_s, "compile_s": compile_s, "devices": devices,
        "processes": jax.process_count(), "runs": summaries,
        "belief_comparison": comparison})
    write_csv(args.out / "mc_summary.csv", summaries)
    plot_distributions(runs, args.tol, args.out / "mc_distributions.png")
    plot_friction(runs, mu_peak[:count], args.tol, args.out / "mc_friction.png")
    print_table(summaries, args.tol, args.tol_heading)
    for row in comparison:
        print(f"{row['controller']}: estimated against {row['estimated_vs']} belief: within tol "
              f"{row['within_tol_pp']:+.1f} pp, with heading {row['within_pose_tol_pp']:+.1f} pp,"
              f" median max path error x{row['median_max_path_error_ratio']:.2f}")
    print(f"wrote {args.out} in {total_s:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
