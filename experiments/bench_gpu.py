"""Issue 11's accelerator check in one bounded run: batched CARE, tuner gradients, vehicle sweep.

The script a session runs when it is lent a GPU (about 15 minutes of device time, start
included), prepared and tested here so that the device time goes to measuring. It runs on
JAX's default device, with no code path of its own: on a GPU machine that is the GPU, and here
it is the CPU, which is how its test runs it (``--quick``). Three parts, each timed (medians of
steady-state calls, compile reported apart) and written to ``--out/bench_gpu.json`` as soon as
it is done, so that a run stopped at its time limit keeps what it measured:

1. **care**: ``jax.jit(jax.vmap(solve_care))`` on the tuner's wheels
   (``bench_core.tuner_batch``: friction-varied wheel matrices, ``Q = diag(1e5, 1e5, 10, 10)``,
   ``R = 10``) at ``--care-sizes`` problems, forward and value-and-gradient, in float64 and in
   float32. For float32, the fraction the solver reports OK and the largest relative
   difference of those answers from the float64 ones: that is where float32 is safe
   (docs/design.md#D13).
2. **tuner**: one value-and-gradient of the default Section V objective
   (``bench_tuning.training_batch``, the Fig. 5 weights, the coarse scoring grid) at
   ``--tuner-sizes`` scenarios, float64: scenario-gradients per second.
3. **vehicle**: ``closed_loop.simulate_many`` on ``--vehicle-count`` friction scenarios of the
   diagonal maneuver (``bench_vehicle.draw_roads``, seed 0), in chunks of ``--vehicle-chunk``
   (default: all in one), float64: vehicle-seconds per wall-second and the fraction of runs
   with status 0.

It also prints the device and its float64 and float32 matmul rates, measured in the same run.
A part starts only while the run is inside ``--budget`` seconds; parts skipped for it are
named in the JSON. No CPU baselines are timed here (python-control is not on the GPU machine):
the CPU figures come from ``bench_core.py``, ``bench_tuning.py`` and ``bench_vehicle.py``.

Usage::

    python3 experiments/bench_gpu.py --out results/gpu [--budget 420] [--quick]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import common  # noqa: E402

from jglocal import runtime  # noqa: E402

PARTS = ("care", "tuner", "vehicle")
QUICK = {"care_sizes": (64,), "tuner_sizes": (4,), "vehicle_count": 4, "time_scale": 0.3,
         "repeats": 2, "matmul_sizes": (512, 512)}
FULL = {"care_sizes": (1024, 16384, 65536), "tuner_sizes": (1024, 16384),
        "vehicle_count": 10_000, "time_scale": 1.0, "repeats": 5, "matmul_sizes": (2048, 4096)}


def build_parser():
    p = common.parser(__doc__, "tiny sizes and a short maneuver (how the test runs it on CPU)")
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS),
                   help="which parts to run, in this order")
    p.add_argument("--care-sizes", type=int, nargs="+", help="CARE batch sizes")
    p.add_argument("--tuner-sizes", type=int, nargs="+", help="tuner scenario counts")
    p.add_argument("--vehicle-count", type=int, help="vehicle scenarios (default 10,000)")
    p.add_argument("--vehicle-chunk", type=int, default=None,
                   help="vehicle scenarios per call (default: all of them at once)")
    p.add_argument("--repeats", type=int, help="timed calls per measurement")
    p.add_argument("--budget", type=float, default=420.0,
                   help="seconds after which no further part is started (default 420)")
    return p


def _timed(fn, repeats: int) -> tuple[float, float, object]:
    """``(first call s, median steady-state s, last result)``."""
    import jax

    start = time.perf_counter()
    result = jax.block_until_ready(fn())
    first = time.perf_counter() - start
    steady = common.median_time(fn, repeats)
    return first, steady, result


def bench_care(sizes, repeats: int) -> list[dict]:
    import jax
    import jax.numpy as jnp
    import numpy as np
    from bench_core import tuner_batch

    from jglocal.riccati import solve_care

    def total(A, B, Q, R):
        return jnp.sum(jax.vmap(lambda *m: solve_care(*m, check=False).P)(A, B, Q, R))

    rows = []
    for b in sizes:
        mats = tuner_batch(b)
        ref = None
        for dtype in (jnp.float64, jnp.float32):
            args = tuple(jnp.asarray(m, dtype=dtype) for m in mats)
            forward = jax.jit(jax.vmap(lambda *m: solve_care(*m, check=False)))
            grad = jax.jit(jax.value_and_grad(total, argnums=(0, 2)))
            first, t_fwd, sol = _timed(lambda f=forward, a=args: f(*a), repeats)
            _, t_vg, _ = _timed(lambda g=grad, a=args: g(*a), repeats)
            ok = np.asarray(sol.status) == 0
            P = np.asarray(sol.P, dtype=np.float64)
            row = {"batch": b, "dtype": jnp.dtype(dtype).name, "us_per_solve": t_fwd / b * 1e6,
                   "value_and_grad_us": t_vg / b * 1e6, "value_and_grad_over_forward": t_vg / t_fwd,
                   "compile_s": max(first - t_fwd, 0.0), "fraction_ok": float(ok.mean())}
            if ref is None:
                ref = (P, ok)
            else:  # float32 against the float64 answers, where both are OK
                both = ok & ref[1]
                scale = np.max(np.abs(ref[0]), axis=(1, 2))
                diff = np.max(np.abs(P - ref[0]), axis=(1, 2)) / scale
                row["max_rel_diff_vs_float64"] = float(np.max(diff[both])) if both.any() else None
            rows.append(row)
            diff = row.get("max_rel_diff_vs_float64")
            extra = f", max rel. diff vs float64 {diff:.1e}" if diff is not None else ""
            print(f"  care {row['dtype']:7s} batch {b:6d}: {row['us_per_solve']:8.3f} us per "
                  f"solve, value and gradient {row['value_and_grad_us']:8.3f} us "
                  f"({row['value_and_grad_over_forward']:.2f}x), compile {row['compile_s']:.1f} s,"
                  f" OK {row['fraction_ok']:.1%}{extra}", flush=True)
    return rows


def bench_tuner(sizes, repeats: int) -> list[dict]:
    import jax
    import numpy as np
    from bench_tuning import training_batch

    import jglocal
    from tuning import objectives
    from tuning.config import ObjectiveConfig, TunerConfig
    from tuning.parametrize import WeightSpec, init_params

    nominal = jglocal.default_plant()
    params0 = init_params(jglocal.paper_weights("fig5"), WeightSpec())
    loss = objectives.build(TunerConfig(objective=ObjectiveConfig()), nominal).loss
    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    rows = []
    for S in sizes:
        batch = training_batch(nominal, S)
        first, t, ((value, _), grads) = _timed(lambda b=batch: value_and_grad(params0, b),
                                               repeats)
        finite = bool(np.isfinite(float(value))) and all(
            bool(np.all(np.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
        row = {"scenarios": S, "seconds_per_call": t, "scenario_gradients_per_s": S / t,
               "us_per_scenario_gradient": t / S * 1e6, "compile_s": max(first - t, 0.0),
               "loss": float(value), "finite": finite}
        rows.append(row)
        print(f"  tuner S = {S:6d}: {row['scenario_gradients_per_s']:10.1f} scenario-gradients/s "
              f"({row['us_per_scenario_gradient']:.1f} us each), compile {row['compile_s']:.1f} s,"
              f" loss {row['loss']:.5g}, finite {finite}", flush=True)
    return rows


def bench_vehicle(count: int, chunk: int | None, time_scale: float, repeats: int) -> dict:
    import numpy as np
    from bench_vehicle import draw_roads

    from jglocal import closed_loop, params, trajectory, vehicle

    chassis = params.default_vehicle()
    ctrl = closed_loop.make_controller(params.vehicle_weights(),
                                       vehicle.uniform_road("dry_concrete", chassis))
    traj = trajectory.time_scaled(trajectory.maneuver("diagonal"), time_scale)
    dt = closed_loop.DEFAULT_DT
    steps = closed_loop.num_steps_for(traj, dt)
    roads = draw_roads(0, count, chassis)
    chunk = count if chunk is None else min(chunk, count)
    x0 = vehicle.rest_state()
    compile_s = closed_loop.compile_many(x0, traj, chassis, roads, ctrl, chunk_size=chunk)
    out = []

    def run():
        out.append(closed_loop.simulate_many(x0, traj, chassis, roads, ctrl, chunk_size=chunk))
        return out[-1][1]

    t = common.median_time(run, max(1, repeats // 2) if count > 1024 else repeats)
    metrics, status = out[-1]
    row = {"scenarios": count, "chunk": chunk, "steps": steps, "vehicle_s_per_scenario":
           steps * dt, "seconds": t, "vehicle_s_per_s": count * steps * dt / t,
           "us_per_scenario_step": t / (count * steps) * 1e6, "compile_s": compile_s,
           "fraction_status_ok": float(np.mean(np.asarray(status) == 0)),
           "median_max_path_error_m": float(np.median(metrics.max_path_error))}
    print(f"  vehicle {count} scenarios x {steps} steps (chunks of {chunk}): "
          f"{row['vehicle_s_per_s']:.1f} vehicle-s/s ({row['us_per_scenario_step']:.3f} us per "
          f"scenario-step), compile {compile_s:.1f} s, status OK {row['fraction_status_ok']:.1%},"
          f" median max path error {row['median_max_path_error_m'] * 1e3:.2f} mm", flush=True)
    return row


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    preset = QUICK if args.quick else FULL
    care_sizes = tuple(args.care_sizes or preset["care_sizes"])
    tuner_sizes = tuple(args.tuner_sizes or preset["tuner_sizes"])
    count = args.vehicle_count or preset["vehicle_count"]
    repeats = args.repeats or preset["repeats"]
    for name, values in (("--care-sizes", care_sizes), ("--tuner-sizes", tuner_sizes),
                         ("--vehicle-count", (count,)), ("--repeats", (repeats,))):
        if min(values) < 1:
            parser.error(f"{name} must be positive, got {values}")
    if args.vehicle_chunk is not None and args.vehicle_chunk < 1:
        parser.error(f"--vehicle-chunk must be positive, got {args.vehicle_chunk}")
    if args.budget <= 0:
        parser.error(f"--budget must be positive, got {args.budget}")

    runtime.configure()
    import jax

    start = time.perf_counter()
    device = jax.devices()[0]
    result = {"device": str(device), "platform": device.platform,
              "device_kind": getattr(device, "device_kind", None), "jax": jax.__version__,
              "quick": args.quick, "budget_s": args.budget, "skipped": []}
    print(f"jax {jax.__version__} on {device.platform} ({getattr(device, 'device_kind', '')}), "
          f"{len(jax.devices())} device(s)", flush=True)
    result["matmul"] = {dtype: common.matmul_peak(size, dtype=dtype) for dtype, size in
                        zip(("float64", "float32"), preset["matmul_sizes"], strict=True)}
    print("  matmul: " + ", ".join(f"{k} {v['gflops']:.1f} GFLOP/s"
                                   for k, v in result["matmul"].items()), flush=True)
    out = Path(args.out) / "bench_gpu.json"
    common.write_json(out, result)
    runs = {"care": lambda: bench_care(care_sizes, repeats),
            "tuner": lambda: bench_tuner(tuner_sizes, repeats),
            "vehicle": lambda: bench_vehicle(count, args.vehicle_chunk, preset["time_scale"],
                                             repeats)}
    for part in args.parts:
        elapsed = time.perf_counter() - start
        if elapsed > args.budget:
            print(f"  {part}: skipped ({elapsed:.0f} s > budget {args.budget:.0f} s)")
            result["skipped"].append(part)
        else:
            result[part] = runs[part]()
        result["elapsed_s"] = time.perf_counter() - start
        common.write_json(out, result)  # after each part: a stopped run keeps what it did
    print(f"wrote {out} ({result['elapsed_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
