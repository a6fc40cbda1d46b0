"""Vehicle benchmark: simulated vehicle-seconds per wall-second.

Measures, in one run and each as a ratio against a baseline timed in the same run (the
machine is shared and noisy):

1. **Ours**: ``closed_loop.simulate_many`` (one ``jax.jit(jax.vmap(...))`` of the closed loop
   per chunk of 1024 scenarios, metrics only) on B = 1, 1024 and 10,000 friction scenarios
   (``--sizes``; ``--quick``: 1 and 16). Each scenario is a draw of
   :func:`tuning.scenarios.sample_scenarios` (seed 0, default :class:`~tuning.config.
   ScenarioConfig`); the maneuver is ``diagonal`` (2 m at 45 degrees in 4 s, 1 s hold: 5
   vehicle-seconds) integrated by Rosenbrock steps of ``dt = 2 ms``, 2500 per scenario, from rest;
   the controller is ``make_controller(params.vehicle_weights(), dry concrete)`` (one belief for
   all roads, ``simulate_many``'s default). Compile time is reported apart (the first call
   minus the steady-state time at the same chunk shape); steady-state times are medians of
   ``--repeats`` calls (1 for batches above a chunk, whose shape is already compiled). A batch
   that is not a multiple of the chunk pads its last chunk (10,000 runs 10 chunks, 10,240
   simulations); only the B requested scenarios count as simulated vehicle-seconds.
2. **Baseline**, what a scipy user would write for the same closed loop: a Python loop over
   scenarios and over the 2 ms intervals; at the start of each interval the upper layer
   (tracking, allocation, slip references) is evaluated from the sampled state and held, and
   ``scipy.integrate.solve_ivp`` integrates the plant under the continuous lower layer
   (``closed_loop.closed_loop_field``, what the Rosenbrock steps integrate) across the interval.
   That is the same zero-order hold as the JAX simulation; a single ``solve_ivp`` over the
   horizon cannot hold a command sampled from the state at the interval starts. To make the
   baseline as fast as it can be, the right-hand side and its Jacobian (``jax.jacfwd``) are
   jitted JAX functions of one scenario (25 and 60 us a call on an idle core, mostly
   dispatch; printed), the upper layer is jitted too, and each interval starts from the
   previous interval's last step size. The method is ``Radau`` with ``rtol = 1e-3``,
   ``atol = 1e-6``: the closed loop is stiff (slip loops of ~1e4 rad/s under the wheel
   controller at low speed), so explicit methods would need many steps per interval. Measured
   with ``--compare-methods`` (one scenario, the full maneuver; final-position error against
   Radau at rtol 1e-8; the JAX path: 6.4e-8 m)::

       method  rtol   us/interval  steps/interval  final position error
       Radau   1e-3       2052          3.0             4.7e-10 m
       Radau   1e-4       3256          5.0             4.6e-11 m
       BDF     1e-3       1960          6.9             3.2e-06 m
       BDF     1e-4       3584         13.6             3.8e-07 m
       LSODA   1e-3       2102         29.1             7.2e-08 m
       LSODA   1e-4       2227         33.5             2.1e-08 m

   At rtol 1e-3 the three cost the same within 5 %; Radau is the most accurate of them (BDF
   is 50 times less accurate than the JAX path), so it is the baseline; loosening it further
   buys little, as most of an interval's cost is solve_ivp's per-call setup and the ~24 RHS
   calls. It is timed on a few scenarios (``--baseline-scenarios``, default 3, quick 1) and its
   per-scenario cost extrapolated linearly to every B (a Python loop has no batching gain);
   its setup (jit compiles) is outside the timed region.
3. **Agreement**: the baseline's scenarios are rerun with ``closed_loop.simulate`` (untimed):
   the largest final-position difference, and the differences in the max and final path
   errors against ``simulate_many``'s metrics, must be within ``AGREEMENT_TOL_M``.

4. **Gradient** (``--gradient S``, off by default: two gradients to compile, about a
   minute): one value-and-gradient of the tuner's vehicle objective
   (:func:`tuning.objectives.vehicle.vehicle_loss`, the default config with ``S`` training
   scenarios and this run's maneuver) with the Rosenbrock step's hand-written reverse rule
   (docs/design.md#D14) and with JAX's autodiff of the same step (``J`` passed as a matrix),
   compiled side by side and timed alternately in this process (with the loss alone, the
   forward pass); their ratio, XLA's temporaries for each, and the largest relative
   difference of their gradients (over the largest gradient entry). All three are compiled
   with the options the tuner's step uses (``closed_loop.COMPILER_OPTIONS``).
5. **Frozen Jacobian** (``--jacobian-every K``, default 10; 0: off): at every batch,
   ``simulate_many(..., jacobian_every=K)`` (opt-in: each step's ``W`` factored every K steps
   and reused in between, docs/design.md#D14 "Frozen Jacobian") timed in alternation with the
   default call on the same roads (``common.median_times``), its ratio against the baseline
   and the default, and the largest change of any scenario's max and final path error.

Writes the figures (every one printed, and the settings) to ``--out`` as
``bench_vehicle.json`` too.

Usage::

    python -u experiments/bench_vehicle.py --out results/bench [--quick] [--sizes 1 1024 10000]
        [--baseline-scenarios N] [--compare-methods] [--gradient S] [--jacobian-every K]

The plant and chassis are the library's defaults (assumptions: the paper gives no values). No
test asserts these timings.
"""

from __future__ import annotations

import os
import sys
import time

# One BLAS thread, set before numpy loads: the baseline's LAPACK calls are on 14x14 matrices,
# where threads only cost (bench_core, bench_tuning: multithreaded OpenBLAS next to JAX's
# thread pool slowed small scipy solves ~100x on this 2-core machine and flattered the ratios).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from jglocal import runtime  # noqa: E402

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402
import flopcount  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jglocal import closed_loop, params, trajectory, vehicle  # noqa: E402
from jglocal.trajectory import reference_at  # noqa: E402
from jglocal.upper import UpperCommand, upper_layer  # noqa: E402
from tuning.config import ScenarioConfig  # noqa: E402
from tuning.scenarios import sample_scenarios  # noqa: E402

#: Baseline and JAX final positions and path-error metrics must agree to this (m). Both
#: integrators are accurate to ~1e-7 m on the 2 m maneuver; this leaves room for scenarios
#: that saturate the torque, where the two step sequences cross the kinks differently.
AGREEMENT_TOL_M = 1e-4
BASELINE_METHOD, BASELINE_RTOL, BASELINE_ATOL = "Radau", 1e-3, 1e-6
QUICK_TIME_SCALE = 0.3
#: How the simulation's flops are counted (printed and stored with the figures).
FLOP_METHOD = ("counted on the jaxpr of one chunk's jitted simulation (experiments/flopcount.py):"
               " the time scan's body (one Rosenbrock step: field, 14-column Jacobian, LU and "
               "solves, upper layer) times its length, while loops as often as they ran; "
               "dot_general 2MNK, LU 2n^3/3, triangular solve m^2 k, 1 per elementwise op; "
               "XLA's cost_analysis would count the step once and LAPACK as 0. A padded last "
               "chunk counts in full (the machine simulates it)")


def timed(fn, repeats: int):
    """``(median wall time over repeats, the last result)`` (:func:`common.median_time`)."""
    results = []
    seconds = common.median_time(lambda: results.append(fn()) or results[-1], repeats)
    return seconds, results[-1]


# ------------------------------------------------------------------------------------ baseline
class Baseline:
    """``solve_ivp`` per 2 ms interval with the upper layer held (module docstring, 2)."""

    def __init__(self, traj, chassis, ctrl, method=BASELINE_METHOD, rtol=BASELINE_RTOL,
                 atol=BASELINE_ATOL):
        N = 4
        phi_s = jnp.zeros(())
        self.method, self.rtol, self.atol = method, rtol, atol

        def command(x, t, road):
            cmd = upper_layer(x, reference_at(traj, t), ctrl.tracking, chassis, ctrl.belief)
            return jnp.concatenate([cmd.wrench, cmd.F_ref, cmd.slip_ref])

        def field(x, c, road):
            cmd = UpperCommand(wrench=c[:3], F_ref=c[3:3 + N], slip_ref=c[3 + N:])
            return closed_loop.closed_loop_field(x, cmd, chassis, road, ctrl, ctrl.gain, phi_s)

        self.command = jax.jit(command)
        self.field = jax.jit(field)
        self.jac = jax.jit(jax.jacfwd(field))

    def warm_up(self, x0, road) -> dict:
        """Compile the jitted pieces (untimed); return their per-call costs (us)."""
        x = np.asarray(x0, dtype=float)
        c = self.command(x, 0.0, road)
        jax.block_until_ready((self.field(x, c, road), self.jac(x, c, road)))
        cost = {}
        for name, fn in (("rhs_call_us", lambda: np.asarray(self.field(x, c, road))),
                         ("jac_call_us", lambda: np.asarray(self.jac(x, c, road))),
                         ("command_call_us", lambda: np.asarray(self.command(x, 0.0, road)))):
            start = time.perf_counter()
            for _ in range(200):
                fn()
            cost[name] = (time.perf_counter() - start) / 200 * 1e6
        return cost

    def run(self, x0, road, dt: float, num_steps: int):
        """States at the interval boundaries ``[num_steps + 1, 14]`` and solver statistics."""
        from scipy.integrate import solve_ivp

        x = np.asarray(x0, dtype=float)
        xs = [x]
        h = None
        nfev = njev = steps = 0
        for k in range(num_steps):
            c = self.command(x, k * dt, road)

            def fun(_t, y, c=c):
                return np.asarray(self.field(y, c, road))

            def jac(_t, y, c=c):
                return np.asarray(self.jac(y, c, road))

            extra = {} if h is None else {"first_step": h}
            sol = solve_ivp(fun, (0.0, dt), x, method=self.method, rtol=self.rtol,
                            atol=self.atol, jac=jac, **extra)
            if not sol.success:
                raise RuntimeError(f"solve_ivp failed in interval {k}: {sol.message}")
            x = sol.y[:, -1]
            xs.append(x)
            nfev, njev, steps = nfev + sol.nfev, njev + sol.njev, steps + sol.t.size - 1
            h = min(dt, float(np.diff(sol.t)[-1]))
        return np.asarray(xs), {"nfev": int(nfev), "njev": int(njev), "steps": int(steps)}


def path_errors(traj, xs: np.ndarray, dt: float) -> tuple[float, float]:
    """``(max, final)`` position error of sampled states against the reference."""
    t = np.arange(xs.shape[0]) * dt
    ref = np.asarray(jax.vmap(lambda s: reference_at(traj, s).pose)(jnp.asarray(t)))
    e = np.linalg.norm(xs[:, :2] - ref[:, :2], axis=1)
    return float(e.max()), float(e[-1])


def bench_baseline(baseline: Baseline, traj, x0, roads, count: int, dt: float,
                   num_steps: int) -> dict:
    road_of = [jax.tree_util.tree_map(lambda a, k=k: a[k], roads) for k in range(count)]
    costs = baseline.warm_up(x0, road_of[0])
    finals, stats, errors = [], [], []
    start = time.perf_counter()
    for road in road_of:
        xs, st = baseline.run(x0, road, dt, num_steps)
        finals.append(xs[-1])
        stats.append(st)
        errors.append(xs)
    elapsed = time.perf_counter() - start
    errors = [path_errors(traj, xs, dt) for xs in errors]  # untimed
    duration = num_steps * dt
    per_scenario = elapsed / count
    row = {"method": baseline.method, "rtol": baseline.rtol, "atol": baseline.atol,
           "scenarios_timed": count, "seconds_per_scenario": per_scenario,
           "vehicle_seconds_per_s": duration / per_scenario,
           "us_per_interval": per_scenario / num_steps * 1e6,
           "intervals_per_scenario": num_steps,
           "mean_internal_steps_per_scenario": float(np.mean([s["steps"] for s in stats])),
           "mean_nfev_per_scenario": float(np.mean([s["nfev"] for s in stats])),
           "mean_njev_per_scenario": float(np.mean([s["njev"] for s in stats])), **costs}
    print(f"baseline (solve_ivp {baseline.method}, rtol {baseline.rtol:g}, atol "
          f"{baseline.atol:g}, one call per {dt * 1e3:g} ms interval, jitted JAX RHS and "
          f"Jacobian): {row['vehicle_seconds_per_s']:.3f} vehicle-s/s ({per_scenario:.2f} s "
          f"per scenario of {duration:g} s, {row['us_per_interval']:.0f} us per interval, "
          f"{row['mean_internal_steps_per_scenario'] / num_steps:.1f} internal steps, "
          f"{row['mean_nfev_per_scenario'] / num_steps:.1f} RHS and "
          f"{row['mean_njev_per_scenario'] / num_steps:.2f} Jacobian calls per interval; "
          f"RHS {costs['rhs_call_us']:.0f} us, Jacobian {costs['jac_call_us']:.0f} us per call; "
          f"{count} scenarios timed)")
    return {"row": row, "finals": np.asarray(finals), "errors": errors}


def compare_methods(traj, chassis, ctrl, x0, road, dt, num_steps) -> list[dict]:
    """Time every candidate method on one scenario; accuracy against a tight Radau run."""
    ref, _ = Baseline(traj, chassis, ctrl, "Radau", 1e-8, 1e-10).run(x0, road, dt, num_steps)
    run = closed_loop.simulate(x0, traj, chassis, road, ctrl, dt=dt, num_steps=num_steps)
    jax_err = float(np.linalg.norm(np.asarray(run.x[-1, :2]) - ref[-1, :2]))
    print(f"method comparison (1 scenario, {num_steps} intervals); JAX Rosenbrock final position "
          f"vs a Radau rtol 1e-8 reference: {jax_err:.2e} m")
    rows = []
    for method, rtol in (("Radau", 1e-3), ("Radau", 1e-4), ("BDF", 1e-3), ("BDF", 1e-4),
                         ("LSODA", 1e-3), ("LSODA", 1e-4)):
        b = Baseline(traj, chassis, ctrl, method, rtol, rtol * 1e-3)
        b.warm_up(x0, road)
        start = time.perf_counter()
        xs, st = b.run(x0, road, dt, num_steps)
        elapsed = time.perf_counter() - start
        err = float(np.linalg.norm(xs[-1, :2] - ref[-1, :2]))
        rows.append({"method": method, "rtol": rtol, "atol": rtol * 1e-3,
                     "us_per_interval": elapsed / num_steps * 1e6,
                     "final_position_error_vs_reference_m": err, **st})
        print(f"  {method:6} rtol {rtol:g}: {elapsed / num_steps * 1e6:6.0f} us per interval, "
              f"{st['steps'] / num_steps:5.1f} steps per interval, final position error "
              f"{err:.1e} m")
    return [{"jax_final_position_error_vs_reference_m": jax_err}, *rows]


# ------------------------------------------------------------------------------------- jglocal
def chunk_flops(x0, traj, chassis, roads, ctrl, dt: float, num_steps: int, b: int) -> dict:
    """Flops of one chunk of ``b`` scenarios of ``simulate_many`` (its jitted batch function,
    :mod:`flopcount`: the time scan's body times its length, LAPACK by textbook counts)."""
    head = jax.tree_util.tree_map(lambda a: np.asarray(a)[:b], roads)
    batch = closed_loop._prepare(x0, traj, chassis, head, ctrl, None, dt, num_steps, False, 20,
                                 closed_loop.DEFAULT_LIMITS, b, False)

    def run(r):  # the function _many compiles (a jit with compiler options does not nest)
        return closed_loop._many_batch(jnp.asarray(x0, dtype=float), traj, chassis, r, None,
                                       ctrl, jnp.asarray(dt, dtype=float), *batch.static)

    return flopcount.count_flops(run, head)


def bench_jax(x0, traj, chassis, roads, ctrl, sizes, chunk: int, repeats: int,
              baseline_rate: float, dt: float, num_steps: int,
              peak: dict, jacobian_every: int = 0) -> tuple[list[dict], dict]:
    """Timing rows per batch size, and each batch's metrics (numpy, for the agreement)."""
    duration = num_steps * dt
    compiled, batch_metrics, counted = {}, {}, {}
    rows = []
    for B in sizes:
        part = jax.tree_util.tree_map(lambda a, B=B: np.asarray(a)[:B], roads)
        b = min(B, chunk)

        def call(r=part, **options):
            return closed_loop.simulate_many(x0, traj, chassis, r, ctrl, dt=dt,
                                             num_steps=num_steps, chunk_size=chunk, **options)

        first_s = t = None
        if b not in compiled:  # compile time: first call minus steady state, one chunk
            head = jax.tree_util.tree_map(lambda a, b=b: a[:b], part)
            start = time.perf_counter()
            jax.block_until_ready(call(head))
            first_s = time.perf_counter() - start
            steady, out = timed(lambda head=head: call(head), repeats)
            compiled[b] = max(first_s - steady, 0.0)
            t = steady if B <= chunk else None
        if t is None:
            t, out = timed(call, repeats if B <= chunk else max(1, repeats // 3))
        metrics, status = out
        batch_metrics[B] = metrics
        if b not in counted:
            counted[b] = chunk_flops(x0, traj, chassis, roads, ctrl, dt, num_steps, b)
        n_chunks = -(-B // chunk)
        dist = common.distance_to_peak(counted[b]["total"] * n_chunks, t, peak)
        rate = B * duration / t
        rows.append({"batch": B, "seconds": t, "vehicle_seconds_per_s": rate,
                     "ratio_vs_baseline": rate / baseline_rate,
                     "compile_s": compiled[b], "first_call_s": first_s, "chunks": n_chunks,
                     "simulated_with_padding": n_chunks * b,
                     "steps_per_scenario": num_steps, "total_steps": B * num_steps,
                     "us_per_scenario_step": t / (B * num_steps) * 1e6,
                     "baseline_seconds_extrapolated": B * duration / baseline_rate,
                     "fraction_status_ok": float(np.mean(np.asarray(status) == 0)),
                     "finite_metrics": bool(np.all(np.isfinite(metrics.max_path_error))),
                     "flops_by_kind_per_chunk": counted[b], **dist})
        how = f"{n_chunks} chunks of {b}, " if n_chunks > 1 else ""
        print(f"jglocal simulate_many B = {B:6d}: {rate:10.1f} vehicle-s/s = "
              f"{rate / baseline_rate:8.0f} x baseline  ({how}{t:.2f} s, "
              f"{rows[-1]['us_per_scenario_step']:.2f} us per scenario-step; compile "
              f"{compiled[b]:.1f} s at chunk {b})", flush=True)
        c = counted[b]
        print(f"    {dist['flops'] / 1e9:.3f} GFLOP ({c['total'] / (b * num_steps) / 1e3:.1f} "
              f"kFLOP per scenario-step: matmul {c['matmul'] / c['total']:.0%}, LAPACK "
              f"{c['lapack'] / c['total']:.0%}, elementwise {c['elementwise'] / c['total']:.0%}"
              f"): {dist['gflops']:.3f} GFLOP/s = {dist['fraction_of_peak']:.4f} of the "
              f"{peak['gflops']:.1f} GFLOP/s matmul peak", flush=True)
        if jacobian_every:
            rows[-1]["frozen"] = bench_frozen(call, part, metrics, B, b, jacobian_every,
                                              repeats if B <= chunk else 1, baseline_rate,
                                              duration)
    return rows, batch_metrics


def bench_frozen(call, part, metrics, B: int, b: int, k: int, repeats: int,
                 baseline_rate: float, duration: float) -> dict:
    """``simulate_many(..., jacobian_every=k)`` on the batch ``part``, timed in alternation
    with the default ``call`` (item 5), and how far its metrics moved from ``metrics``."""
    def frozen(r=part):
        return call(r, jacobian_every=k)

    head = jax.tree_util.tree_map(lambda a: a[:b], part)
    start = time.perf_counter()
    jax.block_until_ready(frozen(head))  # compiles the frozen program at the chunk shape
    first_s = time.perf_counter() - start
    out = frozen()
    times = common.median_times({"exact": call, "frozen": frozen}, repeats)
    got, status = out
    moved = {name: float(np.max(np.abs(np.asarray(getattr(got, name))
                                       - np.asarray(getattr(metrics, name)))))
             for name in ("max_path_error", "final_error")}
    rate = B * duration / times["frozen"]
    row = {"jacobian_every": k, "seconds": times["frozen"],
           "exact_seconds_interleaved": times["exact"], "vehicle_seconds_per_s": rate,
           "ratio_vs_baseline": rate / baseline_rate,
           "speedup_vs_exact": times["exact"] / times["frozen"], "first_call_s": first_s,
           "fraction_status_ok": float(np.mean(np.asarray(status) == 0)),
           **{f"max_change_{name}_m": v for name, v in moved.items()}}
    print(f"    jacobian_every = {k}: {rate:10.1f} vehicle-s/s = {row['ratio_vs_baseline']:8.0f} "
          f"x baseline, {row['speedup_vs_exact']:.2f} x the default in alternation "
          f"({times['frozen']:.2f} s against {times['exact']:.2f} s); max path error moved by "
          f"<= {moved['max_path_error']:.1e} m, final error by <= {moved['final_error']:.1e} m"
          f"; status ok {row['fraction_status_ok']:.0%}", flush=True)
    return row


class _AutodiffRosenbrock:
    """While active, the closed loop's Rosenbrock steps take ``J`` as a matrix, so JAX
    differentiates the step itself (the Jacobian column by column, the LU): the baseline of
    the hand-written reverse rule (D14). Only tracing inside the block sees it."""

    def __enter__(self):
        from jglocal import estimated_loop, rollout

        self._modules = (closed_loop, estimated_loop)
        self._step = rollout.rosenbrock2_step

        def autodiff_step(field, x, dt, J=None, *, jacobian_of=None, kinematic=0):
            if J is None:
                J = jax.jacfwd(field if jacobian_of is None else jacobian_of)(x)
            return self._step(field, x, dt, J=J, kinematic=kinematic)

        for module in self._modules:
            module.rosenbrock2_step = autodiff_step
        return self

    def __exit__(self, *exc):
        for module in self._modules:
            module.rosenbrock2_step = self._step
        return False


def bench_gradient(count: int, traj, repeats: int) -> dict:
    """Value-and-gradient of the vehicle objective over ``count`` scenarios on ``traj``, the
    hand-written reverse rule against autodiff of the step (module docstring, item 4)."""
    import contextlib

    from tuning import objectives
    from tuning.config import config_from_dict
    from tuning.objectives import vehicle as vo

    cfg = config_from_dict({"objective_kind": "vehicle", "scenarios": {"count": count}})
    problem = objectives.build(cfg).problem
    setup = vo.vehicle_setup(cfg, problem.nominal.vehicle)
    setup = setup._replace(traj=traj, num_steps=closed_loop.num_steps_for(traj, cfg.vehicle.dt))
    params0 = problem.initial_params

    def loss(q):
        return vo.vehicle_loss(q, problem.training, problem, setup)[0]

    compiled, grads, out = {}, {}, {}
    for name in ("hand_written", "autodiff"):
        t0 = time.perf_counter()
        with _AutodiffRosenbrock() if name == "autodiff" else contextlib.nullcontext():
            c = jax.jit(jax.value_and_grad(loss)).lower(params0).compile(
                compiler_options=closed_loop.COMPILER_OPTIONS)
        _, g = jax.block_until_ready(c(params0))
        compiled[name], grads[name] = c, g
        out[name] = {"compile_s": time.perf_counter() - t0,
                     "temp_GiB": c.memory_analysis().temp_size_in_bytes / 2 ** 30}
    t0 = time.perf_counter()
    forward = jax.jit(loss).lower(params0).compile(compiler_options=closed_loop.COMPILER_OPTIONS)
    jax.block_until_ready(forward(params0))
    out["forward"] = {"compile_s": time.perf_counter() - t0,
                      "temp_GiB": forward.memory_analysis().temp_size_in_bytes / 2 ** 30}
    timed_fns = {**compiled, "forward": forward}
    times = {name: [] for name in timed_fns}
    for _ in range(repeats):  # alternately: the machine's speed drifts
        for name, c in timed_fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(c(params0))
            times[name].append(time.perf_counter() - t0)
    for name in timed_fns:
        out[name]["seconds"] = float(np.median(times[name]))
        out[name]["seconds_all"] = times[name]
    pairs = list(zip(jax.tree_util.tree_leaves(grads["hand_written"]),
                     jax.tree_util.tree_leaves(grads["autodiff"]), strict=True))
    scale = max(float(np.max(np.abs(np.asarray(b)))) for _, b in pairs)  # 0 only if all are
    diff = max(float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) for a, b in pairs) / max(
        scale, np.finfo(float).tiny)
    out.update(scenarios=count, num_steps=setup.num_steps, max_relative_gradient_difference=diff,
               speedup=out["autodiff"]["seconds"] / out["hand_written"]["seconds"],
               gradient_over_forward=out["hand_written"]["seconds"] / out["forward"]["seconds"],
               memory_ratio=out["autodiff"]["temp_GiB"] / out["hand_written"]["temp_GiB"])
    print(f"\ngradient of the vehicle objective, {count} scenarios x {setup.num_steps} steps "
          f"(median of {repeats}, alternately):")
    for name in timed_fns:
        print(f"  {name:>12}: {out[name]['seconds']:.3f} s, XLA temporaries "
              f"{out[name]['temp_GiB']:.2f} GiB (compile and first call "
              f"{out[name]['compile_s']:.0f} s)")
    print(f"  hand-written rule: {out['speedup']:.2f}x faster, {out['memory_ratio']:.1f}x less "
          f"memory, {out['gradient_over_forward']:.1f}x the forward; gradients agree to "
          f"{diff:.1e} relative")
    return out


def build_parser():
    parser = common.parser(__doc__, f"batches 1 and 16, maneuver time-scaled by "
                                    f"{QUICK_TIME_SCALE}")
    parser.add_argument("--sizes", type=int, nargs="+", help="scenario batch sizes")
    parser.add_argument("--maneuver", default="diagonal", choices=sorted(trajectory.MANEUVERS))
    parser.add_argument("--time-scale", type=float, default=None,
                        help="maneuver time scale (default 1, --quick 0.3)")
    parser.add_argument("--baseline-scenarios", type=int, default=None,
                        help="scenarios the baseline is timed on (default 3, --quick 1)")
    parser.add_argument("--repeats", type=int, default=None, help="timed calls per batch")
    parser.add_argument("--chunk", type=int, default=1024, help="scenarios per vmapped call")
    parser.add_argument("--compare-methods", action="store_true",
                        help="also time Radau/BDF/LSODA at two tolerances (minutes)")
    parser.add_argument("--seed", type=int, default=0, help="scenario seed")
    parser.add_argument("--jacobian-every", type=int, default=10, metavar="K",
                        help="also time simulate_many(..., jacobian_every=K) in alternation "
                             "with the default (item 5; 0: off)")
    parser.add_argument("--gradient", type=int, default=0, metavar="S",
                        help="also time the vehicle objective's gradient over S scenarios, "
                             "hand-written reverse rule vs autodiff (item 4; about a minute)")
    return parser


def draw_roads(seed: int, count: int, chassis):
    """``count`` seeded friction scenarios as plant roads (numpy ``[count, 4]`` leaves)."""
    scenarios = jax.jit(sample_scenarios, static_argnums=(1, 2, 3))(
        jax.random.PRNGKey(seed), count, ScenarioConfig(), params.static_normal_load(chassis.m))
    return jax.tree_util.tree_map(np.asarray, jax.vmap(vehicle.road_from_scenario)(scenarios))


def agreement(base: dict, batch_metrics: dict, sizes, n_base: int, x0, traj, chassis, roads,
              ctrl, dt: float, num_steps: int) -> dict:
    """The baseline's scenarios through both JAX paths (untimed, after the timings so that no
    compile is cached for them): final positions and path-error metrics."""
    covering = [B for B in sizes if B >= n_base]
    if covering:  # the timed batches start with the baseline's scenarios
        metrics = batch_metrics[min(covering)]
    else:
        head = jax.tree_util.tree_map(lambda a: a[:n_base], roads)
        metrics, _ = closed_loop.simulate_many(x0, traj, chassis, head, ctrl, dt=dt,
                                               num_steps=num_steps)
    d_final = d_max = d_fin_err = 0.0
    for k in range(n_base):
        road = jax.tree_util.tree_map(lambda a, k=k: a[k], roads)
        run = closed_loop.simulate(x0, traj, chassis, road, ctrl, dt=dt, num_steps=num_steps)
        d_final = max(d_final, float(np.linalg.norm(np.asarray(run.x[-1, :2])
                                                    - base["finals"][k, :2])))
        e_max, e_fin = base["errors"][k]
        d_max = max(d_max, abs(e_max - float(metrics.max_path_error[k])))
        d_fin_err = max(d_fin_err, abs(e_fin - float(metrics.final_error[k])))
    worst = max(d_final, d_max, d_fin_err)
    print(f"agreement baseline vs JAX on {n_base} scenario(s): final position {d_final:.1e} m, "
          f"max path error {d_max:.1e} m, final error {d_fin_err:.1e} m "
          f"({'within' if worst <= AGREEMENT_TOL_M else 'OUTSIDE'} {AGREEMENT_TOL_M:g} m)")
    return {"max_final_position_diff_m": d_final, "max_abs_diff_max_path_error_m": d_max,
            "max_abs_diff_final_error_m": d_fin_err, "tol_m": AGREEMENT_TOL_M,
            "ok": worst <= AGREEMENT_TOL_M, "scenarios": n_base}


def print_table(result: dict) -> None:
    base, rate = result["baseline"], result["baseline"]["vehicle_seconds_per_s"]
    print(f"\n{'batch':>6} {'wall s':>9} {'vehicle-s/s':>12} {'x baseline':>11} "
          f"{'compile s':>10} {'us/step':>8} {'baseline s (extrap.)':>21}")
    print(f"{'base':>6} {base['seconds_per_scenario']:9.2f} {rate:12.3f} {1.0:11.1f} "
          f"{'':>10} {base['us_per_interval']:8.0f} {'per scenario':>21}")
    for row in result["jglocal"]:
        print(f"{row['batch']:6d} {row['seconds']:9.2f} {row['vehicle_seconds_per_s']:12.1f} "
              f"{row['ratio_vs_baseline']:11.1f} {row['compile_s']:10.1f} "
              f"{row['us_per_scenario_step']:8.2f} {row['baseline_seconds_extrapolated']:21.0f}")
    print(f"dt = {result['dt_s'] * 1e3:g} ms, {result['num_steps']} steps per scenario "
          f"({result['duration_s']:g} vehicle-s); load average "
          f"{result['load_average_start'][0]:.1f} -> {result['load_average_end'][0]:.1f}")
    for row in result["jglocal"]:
        if "frozen" in row:
            f = row["frozen"]
            print(f"{row['batch']:6d} {f['seconds']:9.2f} {f['vehicle_seconds_per_s']:12.1f} "
                  f"{f['ratio_vs_baseline']:11.1f} {'':>10} {'':>8} "
                  f"  jacobian_every = {f['jacobian_every']} (opt-in): "
                  f"{f['speedup_vs_exact']:.2f} x the default")
    at = {row["batch"]: row["ratio_vs_baseline"] for row in result["jglocal"]}
    targets = {1: 100, 1024: 1000}  # issue 11's
    for batch, target in targets.items():
        if batch in at:
            verdict = "met" if at[batch] >= target else "not met"
            print(f"ratio at B = {batch}: {at[batch]:.0f} x baseline (target >= {target} x: "
                  f"{verdict})")
    frozen = {row["batch"]: row["frozen"] for row in result["jglocal"] if "frozen" in row}
    for batch, target in targets.items():
        if batch in frozen:
            r = frozen[batch]["ratio_vs_baseline"]
            print(f"  with jacobian_every = {frozen[batch]['jacobian_every']} (opt-in): "
                  f"{r:.0f} x ({'met' if r >= target else 'not met'})")


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    sizes = tuple(args.sizes) if args.sizes else ((1, 16) if args.quick else (1, 1024, 10_000))
    if min(sizes) < 1:
        parser.error("--sizes must be positive")
    if args.gradient < 0:
        parser.error("--gradient must be a positive scenario count (or 0: off)")
    if args.jacobian_every < 0:
        parser.error("--jacobian-every must be a positive step count (or 0: off)")
    time_scale = args.time_scale or (QUICK_TIME_SCALE if args.quick else 1.0)
    n_base = args.baseline_scenarios or (1 if args.quick else 3)
    repeats = args.repeats or 3

    load_start = os.getloadavg()  # the machine may be shared: record how busy it was
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} "
          f"({len(jax.devices())} device(s)), float64, {os.cpu_count()} CPUs, load average "
          f"{load_start[0]:.1f}")
    chassis = params.default_vehicle()
    ctrl = closed_loop.make_controller(params.vehicle_weights(),
                                       vehicle.uniform_road("dry_concrete", chassis))
    traj = trajectory.time_scaled(trajectory.maneuver(args.maneuver), time_scale)
    dt = closed_loop.DEFAULT_DT
    num_steps = closed_loop.num_steps_for(traj, dt)
    x0 = vehicle.rest_state()
    roads = draw_roads(args.seed, max(max(sizes), n_base), chassis)
    peak = common.matmul_peak()
    print(f"float64 matmul peak, measured now: {peak['gflops']:.1f} GFLOP/s ({peak['size']} x "
          f"{peak['size']} jitted product, {peak['seconds'] * 1e3:.1f} ms)")
    print(f"flops: {FLOP_METHOD}")
    print(f"maneuver {args.maneuver} (time scale {time_scale:g}): {num_steps * dt:g} vehicle-s "
          f"per scenario = {num_steps} Rosenbrock steps of dt = {dt * 1e3:g} ms; "
          f"vehicle_weights, belief dry concrete; scenarios: sample_scenarios seed {args.seed}")

    result = {"device": str(jax.devices()[0]), "quick": args.quick,
              "cpu_count": os.cpu_count(), "load_average_start": load_start,
              "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
              "maneuver": args.maneuver, "time_scale": time_scale, "duration_s": num_steps * dt,
              "dt_s": dt, "num_steps": num_steps, "integrator": "rosenbrock2_step",
              "controller": "make_controller(vehicle_weights(), uniform_road('dry_concrete'))",
              "chunk": args.chunk, "matmul_peak": peak, "flop_method": FLOP_METHOD}
    if args.compare_methods:
        road0 = jax.tree_util.tree_map(lambda a: a[0], roads)
        result["method_comparison"] = compare_methods(traj, chassis, ctrl, x0, road0, dt,
                                                      num_steps)
    base = bench_baseline(Baseline(traj, chassis, ctrl), traj, x0, roads, n_base, dt,
                          num_steps)
    result["baseline"] = base["row"]
    result["jglocal"], batch_metrics = bench_jax(
        x0, traj, chassis, roads, ctrl, sizes, args.chunk, repeats,
        base["row"]["vehicle_seconds_per_s"], dt, num_steps, peak, args.jacobian_every)
    result["agreement"] = agreement(base, batch_metrics, sizes, n_base, x0, traj, chassis,
                                    roads, ctrl, dt, num_steps)
    if args.gradient:
        result["gradient"] = bench_gradient(args.gradient, traj, repeats)
    result["load_average_end"] = os.getloadavg()
    print_table(result)
    print(f"wrote {common.write_json(args.out / 'bench_vehicle.json', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
