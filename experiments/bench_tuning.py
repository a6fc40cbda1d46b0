"""Tuning benchmark: scenario-gradients per second, against a scipy + python-control baseline.

A *scenario-gradient* is the gradient of one scenario's tuning loss with respect to the 14
log-weights of the paper sharing (Q_odd, Q_even diagonals, R_odd, R_even, r_g1, r_g2, r_pg1,
r_pg2), started from the paper's Fig. 5 weights. Printed, each against a baseline measured in
the same run (machines are noisy):

1. **Baseline** (what a scipy + python-control user would write), per scenario: central finite
   differences over the 14 log-weights (28 loss evaluations, plus 1 for the value); each
   evaluation solves the four local CAREs with ``scipy.linalg.solve_continuous_are``, builds
   the hierarchical gain ``F = -(R_l^{-1} + R_g + R_pg) B^T P_l`` (eq. 9, D5) with
   numpy, simulates the Sec. V error-coordinate regulation (D7) with ``scipy.linalg.expm`` on
   the objective's own scoring grid (``grid_of(cfg)``), runs ``control.step_info`` on each of
   the eight force signals and forms the same loss as :mod:`tuning.objectives.section5` with exact
   metrics in place of the surrogates (rise / 1 ms + overshoot / 10 % + 0.2 settling / 10 ms
   + the hard penalties). The linearized matrices come from ``linearize(with_scenario(...))``,
   computed once per scenario outside the timed region. It is timed on a handful of scenarios
   (4, or 8 without ``--quick``); its rate is scenario-gradients per second.
2. **Ours**: one ``jax.jit(jax.value_and_grad(loss, has_aux=True))`` (the section5 loss)
   over S training scenarios (the tuner's own batch of that size: :mod:`tuning.scenarios`,
   seed 0, a quarter of them the named scenarios) with the
   default :class:`~tuning.config.ObjectiveConfig` (its coarse grid); S = 64, 1024, 8192
   (``--quick``: 16, 64, 256). Compile time is reported separately; steady-state times are
   medians of repeated calls. Batches above ``--chunk`` (default 1024) run as equal chunks
   through the same compiled function and their means are averaged, which is the full-batch
   value and gradient for the default ``aggregate = "mean"`` (one batch of 1024 needs about
   0.74 GiB of XLA temporaries, scored on CPU in chunks of 64 scenarios, D15 "Scenarios in
   chunks"; it needed 1.3 GiB before them and 2.2 GB before earlier changes). On the
   breakdown's batch, the same value-and-gradient is also compiled in one vmapped batch and
   timed alternately with the chunked one (``--scenario-chunk N`` sets the chunk).
3. With ``--with-cli``: the wall time of the default ``tune-gains`` run
   (``tuning.cli.run(TunerConfig(), ...)``, about a minute) and where it goes (compile, steps,
   held-out evaluation, report), from its ``gains.json``.

The plant is the default plant (D8, an assumption: the paper gives no values). No test asserts
these timings. The figures are written to ``--out`` as ``bench_tuning.json`` too.

Usage::

    python experiments/bench_tuning.py --out results/bench [--quick] [--with-cli]
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

# One BLAS thread, set before numpy loads: the baseline's LAPACK calls are on 4x4 and 16x16
# matrices, where threads only cost. On this 2-core machine, once JAX's thread pool is up,
# multithreaded OpenBLAS made scipy's solve_triangular ~300x slower (33 us -> 12 ms) and
# would flatter the ratio; JAX's figures do not change measurably with it.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from jglocal import runtime  # noqa: E402

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402
import flopcount  # noqa: E402
import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.hlqr import design_traced  # noqa: E402
from jglocal.linearize import linearize  # noqa: E402
from jglocal.params import static_normal_load, with_scenario  # noqa: E402
from tuning import objectives  # noqa: E402
from tuning.config import ObjectiveConfig, ScenarioConfig, TunerConfig  # noqa: E402
from tuning.objectives.section5 import grid_of  # noqa: E402
from tuning.parametrize import WeightSpec, group_of_wheel, init_params, to_weights  # noqa: E402
from tuning.scenarios import training_scenarios  # noqa: E402

#: How the gradient's flops are counted (printed and stored with the figures).
FLOP_METHOD = ("counted on the jaxpr of value_and_grad (experiments/flopcount.py): each while "
               "body, while condition and cond branch counted as often as it ran (host "
               "callbacks, one jitted run), each scan body times its length; dot_general 2MNK, "
               "LAPACK by textbook counts (LU 2n^3/3, triangular solve m^2 k, eig 10n^3, eigh "
               "4n^3/3), 1 per elementwise op or reduced element; data movement 0. XLA's "
               "cost_analysis counts loop bodies once and LAPACK custom calls as 0. Counted at "
               "the smallest S and scaled by the designs per call (S + 1 per chunk)")


# ------------------------------------------------------------------------------------ baseline
def _softplus(x: float) -> float:
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


class NumpyScenario:
    """One scenario's linearized network (eqs. 5-6) as numpy arrays, for the baseline.

    a, b: ``[N, 4, 4]``, ``[N, 4, 1]`` local blocks; A_net ``[4N, 4N]``; B ``[4N, N]``;
    K, Gamma ``[N, N]``; x_star ``[N, 4]``.
    """

    def __init__(self, nominal, scenario):
        plant = with_scenario(nominal, scenario)
        lin = linearize(plant)
        self.a, self.b = np.asarray(lin.a), np.asarray(lin.b)
        self.A_net, self.B = np.asarray(lin.A_net), np.asarray(lin.B)
        self.K, self.Gamma = np.asarray(plant.K), np.asarray(plant.Gamma)
        self.x_star = np.asarray(reg.targets(plant.num_wheels))


def baseline_design(sc: NumpyScenario, theta: np.ndarray, groups: np.ndarray):
    """The hierarchical design (Sec. IV, D4-D5) with scipy: ``(F [N, 4N], A_cl [4N, 4N],
    R_total [N, N])`` for the 14 log-weights ``theta`` (ravel order of ``TunableParams``)."""
    import scipy.linalg as sl

    q, log_R, log_r = theta[:8].reshape(2, 4), theta[8:10], theta[10:14]
    r_g1, r_g2, r_pg1, r_pg2 = np.exp(log_r)
    N = sc.a.shape[0]
    P = [sl.solve_continuous_are(sc.a[i], sc.b[i], np.diag(np.exp(q[groups[i]])),
                                 np.array([[np.exp(log_R[groups[i]])]])) for i in range(N)]
    P_l = sl.block_diag(*P)
    R_inv = np.diag(np.exp(-log_R[groups]))
    R_g = r_g1 * sc.K + r_g2 * np.diag(np.diag(sc.K))
    R_pg = r_pg1 * sc.Gamma + r_pg2 * np.diag(np.diag(sc.Gamma))
    R_total = R_inv + R_g + R_pg
    F = -R_total @ sc.B.T @ P_l
    return F, sc.A_net + sc.B @ F, R_total


def baseline_loss(sc: NumpyScenario, theta: np.ndarray, groups: np.ndarray, segments,
                  t: np.ndarray, cfg: ObjectiveConfig) -> float:
    """One scenario's tuning loss, the :mod:`tuning.objectives.section5` terms with exact
    ``control.step_info`` metrics in place of the surrogates (torque weight 0 by default)."""
    import control
    import scipy.linalg as sl

    _, A_cl, R_total = baseline_design(sc, theta, groups)
    e = -sc.x_star.reshape(-1)
    E = [e]
    for dt, steps in segments:  # exact discretization, as jglocal.rollout
        Phi = sl.expm(A_cl * dt)
        for _ in range(steps):
            e = Phi @ e
            E.append(e)
    x = np.asarray(E).reshape(len(E), *sc.x_star.shape) + sc.x_star
    rise, overshoot, settling = [], [], []
    for wheel in range(sc.x_star.shape[0]):
        for col in (0, 1):  # F_x, F_y
            try:
                info = control.step_info(x[:, wheel, col], T=t, yfinal=sc.x_star[wheel, col])
                rise.append(info["RiseTime"])
                overshoot.append(info["Overshoot"])
                settling.append(info["SettlingTime"])
            except IndexError:  # a level never reached within the horizon
                rise.append(np.nan)
                overshoot.append(np.nan)
                settling.append(np.nan)
    abscissa = float(np.max(np.linalg.eigvals(A_cl).real))
    min_eig_R = float(np.min(np.linalg.eigvalsh(0.5 * (R_total + R_total.T))))
    soft = (cfg.rise_weight * np.mean(rise) / (cfg.rise_scale_ms * 1e-3)
            + cfg.overshoot_weight * np.mean(overshoot) / cfg.overshoot_scale_pct
            + cfg.settling_weight * np.mean(settling) / (cfg.settling_scale_ms * 1e-3))
    hard = cfg.penalty_weight * (
        np.mean([_softplus((os - cfg.overshoot_cap_pct) / cfg.overshoot_scale_pct)
                 for os in overshoot])
        + _softplus((abscissa + cfg.margin) / 2.0) + _softplus(-min_eig_R / 1e-3))
    return float(soft + hard)


def baseline_gradient(sc, theta, groups, segments, t, cfg, h: float = 1e-2):
    """Value and central finite-difference gradient: ``1 + 2 * theta.size`` evaluations."""
    value = baseline_loss(sc, theta, groups, segments, t, cfg)
    grad = np.empty_like(theta)
    for k in range(theta.size):
        step = np.zeros_like(theta)
        step[k] = h
        grad[k] = (baseline_loss(sc, theta + step, groups, segments, t, cfg)
                   - baseline_loss(sc, theta - step, groups, segments, t, cfg)) / (2 * h)
    return value, grad


def bench_baseline(nominal, scenarios, count: int, theta: np.ndarray, spec: WeightSpec,
                   cfg: ObjectiveConfig):
    segments = grid_of(cfg)
    t = reg.time_grid(segments)
    groups = group_of_wheel(spec)
    prepared = [NumpyScenario(nominal, jax.tree_util.tree_map(lambda x, i=i: x[i], scenarios))
                for i in range(count)]  # outside the timed region
    # The baseline designs what jglocal designs (same F to rounding), so it times the same work.
    weights = to_weights(init_params(jglocal.paper_weights("fig5"), spec), spec)
    sc0 = jax.tree_util.tree_map(lambda x: x[0], scenarios)
    p0 = with_scenario(nominal, sc0)
    F_jax = np.asarray(design_traced(p0, weights).F)
    F_np = baseline_design(prepared[0], theta, groups)[0]
    f_err = float(np.max(np.abs(F_np - F_jax)) / np.max(np.abs(F_jax)))

    start = time.perf_counter()
    values = [baseline_gradient(sc, theta, groups, segments, t, cfg)[0] for sc in prepared]
    elapsed = time.perf_counter() - start
    rate = count / elapsed
    evaluations = 1 + 2 * theta.size
    print(f"baseline (scipy CARE + expm + control.step_info, central FD, {evaluations} "
          f"evaluations per gradient): {rate:8.3f} scenario-gradients/s "
          f"({elapsed / count * 1e3:.0f} ms per scenario-gradient, "
          f"{elapsed / count / evaluations * 1e3:.1f} ms per evaluation, {count} scenarios; "
          f"gain matches jglocal to {f_err:.1e} relative)")
    return {"scenario_gradients_per_s": rate, "ms_per_scenario_gradient": elapsed / count * 1e3,
            "evaluations_per_gradient": evaluations, "scenarios_timed": count,
            "gain_relative_difference_vs_jglocal": f_err,
            "mean_exact_loss": float(np.nanmean(values))}


# ------------------------------------------------------------------------------------- jglocal
def chunks(scenarios, size: int) -> list:
    """Split a scenario batch along its leading axis into batches of ``size``."""
    count = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    return [jax.tree_util.tree_map(lambda x, k=k: x[k:k + size], scenarios)
            for k in range(0, count, size)]


def mean_of(outs: list):
    """Combine ``((loss, (aux, values)), grads)`` of equal chunks (the objective's loss returns
    its aux and the requirement values): mean loss and gradient (the full-batch ones for
    ``aggregate = "mean"``), failed designs summed; the other aux fields and the values of
    chunk 0."""
    if len(outs) == 1:
        return outs[0]
    loss = sum(o[0][0] for o in outs) / len(outs)
    aux0, values0 = outs[0][0][1]
    aux = aux0._replace(failed=sum(o[0][1][0].failed for o in outs))
    grads = jax.tree_util.tree_map(lambda *gs: sum(gs) / len(gs), *(o[1] for o in outs))
    return (loss, (aux, values0)), grads


def gradient_flops(loss, params0, scenarios) -> dict:
    """Flops of one value-and-grad of ``loss`` on ``scenarios`` (:mod:`flopcount`: loops
    counted as often as they run), and per scenario (the nominal plant rides first in the
    objective's batch, so ``S + 1`` designs)."""
    count = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    flops = flopcount.count_flops(jax.value_and_grad(loss, has_aux=True), params0, scenarios)
    return {**flops, "scenarios": count, "per_design": flops["total"] / (count + 1)}


def bench_jglocal(nominal, batch, sizes, params0, spec: WeightSpec, cfg: ObjectiveConfig,
                  repeats: int, baseline_rate: float, chunk: int, peak: dict,
                  label: str = ""):
    loss = objectives.build(TunerConfig(objective=cfg), nominal).loss
    value_and_grad = jax.jit(jax.value_and_grad(loss, has_aux=True))
    counted = gradient_flops(loss, params0, batch(min(sizes)))
    print(f"flops{label}: {counted['per_design'] / 1e6:.2f} MFLOP per design in one value-and-grad "
          f"(counted at S = {counted['scenarios']}: matmul {counted['matmul'] / 1e6:.1f}, LAPACK "
          f"{counted['lapack'] / 1e6:.1f}, elementwise {counted['elementwise'] / 1e6:.1f}, "
          f"reductions {counted['reduction'] / 1e6:.1f} MFLOP in all; other S: per design "
          f"x (S + 1))")
    if max(sizes) > chunk and cfg.aggregate != "mean":
        raise ValueError("chunked batches need aggregate = 'mean' (the mean of chunk means)")
    rows = []
    for S in sizes:
        size = min(S, chunk)
        if S % size:
            raise ValueError(f"S = {S} is not a multiple of --chunk {chunk}")
        parts = chunks(batch(S), size)

        def call(parts=parts):
            return mean_of([value_and_grad(params0, part) for part in parts])

        start = time.perf_counter()
        (loss, (aux, _)), grads = jax.block_until_ready(call())
        first_s = time.perf_counter() - start
        t = common.median_time(call, repeats if S <= 1024 else max(1, repeats // 2))
        compile_s = max(first_s - t, 0.0)
        rate = S / t
        finite = bool(np.isfinite(float(loss))) and all(
            bool(np.all(np.isfinite(g))) for g in jax.tree_util.tree_leaves(grads))
        # per chunk the objective designs size + 1 plants (the nominal first)
        dist = common.distance_to_peak(counted["per_design"] * (size + 1) * len(parts), t, peak)
        rows.append({"scenarios": S, "chunks": len(parts), "seconds_per_call": t,
                     "scenario_gradients_per_s": rate, "ratio_vs_baseline": rate / baseline_rate,
                     "compile_s": compile_s, "first_call_s": first_s, "loss": float(loss),
                     "finite": finite, "failed_designs": int(aux.failed), **dist})
        how = f"{len(parts)} chunks of {size}; " if len(parts) > 1 else ""
        print(f"jglocal value_and_grad(objective){label}, S = {S:5d}: {rate:9.1f} "
              f"scenario-gradients/s "
              f"= {rate / baseline_rate:7.0f} x baseline  ({how}{t:.3f} s per call; compile "
              f"{compile_s:.1f} s; loss {float(loss):.4g}, finite {finite}, "
              f"{int(aux.failed)} failed designs)")
        print(f"    {dist['flops'] / 1e9:.3f} GFLOP per call: {dist['gflops']:.2f} GFLOP/s = "
              f"{dist['fraction_of_peak']:.4f} of the {peak['gflops']:.1f} GFLOP/s matmul peak")
    return rows, counted


def stage_losses(objective, spec: WeightSpec, cfg: ObjectiveConfig) -> dict:
    """The objective's pipeline cut after each stage, as batch losses ``(params, scenarios)
    -> scalar`` (the mean over the batch, the nominal plant first as in the objective) that
    read every output of the stage, so that their gradients run its whole backward pass:
    design (the four local CAREs, the hierarchical gain and its diagnostics), + discretization
    (each grid segment's one-step map, :func:`jglocal.rollout.segment_maps`), + rollout (the
    scans and the torques), and the full objective (+ the surrogates, the hard terms and the
    aggregation)."""
    import jax.numpy as jnp

    from jglocal.rollout import segment_maps
    from tuning.objectives.base import map_scenarios, with_nominal_first

    problem = objective.problem
    segments = grid_of(cfg)
    x_star = problem.targets if problem.targets is not None else reg.targets(
        problem.nominal.num_wheels)

    def designed(params, scenario):
        d = design_traced(with_scenario(problem.nominal, scenario), to_weights(params, spec))
        return d, (jnp.sum(d.A_cl) + jnp.sum(d.F) + d.diagnostics.spectral_abscissa
                   + d.diagnostics.min_eig_R_total)

    def design_only(params, scenario):
        return designed(params, scenario)[1]

    def discretized(params, scenario):
        d, value = designed(params, scenario)
        return value + sum(jnp.sum(Phi) for Phi in segment_maps(d.A_cl, segments))

    def rolled_out(params, scenario):
        d, value = designed(params, scenario)
        r = reg.simulate_regulation(d, x_star, segments)
        return value + jnp.sum(r.x) + jnp.sum(r.u)

    def batched(stage):
        def loss(params, scenarios):
            batch = with_nominal_first(problem, scenarios)
            # scored as the objective scores them (on CPU in chunks, D15), so that the
            # differences between stages are of like with like
            return jnp.mean(map_scenarios(lambda sc: stage(params, sc), batch))
        return loss

    return {"design": batched(design_only), "discretization": batched(discretized),
            "rollout": batched(rolled_out),
            "surrogates": lambda params, scenarios: objective.loss(params, scenarios)[0]}


STAGE_LABELS = {"design": "design (4 CAREs, gain)", "discretization": "discretization (maps)",
                "rollout": "rollout (scans, torques)", "surrogates": "surrogates, hard terms, loss"}


def breakdown(nominal, scenarios, params0, spec: WeightSpec, cfg: ObjectiveConfig,
              repeats: int) -> dict:
    """Where a scenario-gradient's time goes: the jitted forward pass and value-and-grad of
    each truncated pipeline (:func:`stage_losses`) on the same ``S`` scenarios, timed (medians
    of interleaved calls) and differenced: a stage's forward cost is its pipeline's forward
    time minus the previous one's, its backward cost the same difference of value-and-grad
    minus forward. Differences of noisy medians: a small stage can come out slightly negative
    on a busy machine."""
    S = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    objective = objectives.build(TunerConfig(objective=cfg), nominal)
    stages = stage_losses(objective, spec, cfg)
    calls = {}
    for name, fn in stages.items():
        fwd, vag = jax.jit(fn), jax.jit(jax.value_and_grad(fn))
        jax.block_until_ready((fwd(params0, scenarios), vag(params0, scenarios)))
        calls[("fwd", name)] = lambda f=fwd: f(params0, scenarios)
        calls[("vag", name)] = lambda g=vag: g(params0, scenarios)
    times = common.median_times(calls, repeats)  # interleaved: the machine's speed drifts
    cum_fwd = {name: times[("fwd", name)] / S for name in stages}
    cum_vag = {name: times[("vag", name)] / S for name in stages}
    rows, prev_f, prev_g = [], 0.0, 0.0
    total = cum_vag["surrogates"]
    for name in stages:
        f, g = cum_fwd[name] - prev_f, cum_vag[name] - prev_g
        rows.append({"stage": name, "forward_us": f * 1e6, "backward_us": (g - f) * 1e6,
                     "us": g * 1e6, "share": g / total})
        prev_f, prev_g = cum_fwd[name], cum_vag[name]
    backward = total - cum_fwd["surrogates"]
    print(f"\nwhere a scenario-gradient goes (S = {S}, {cfg.grid} grid; us per scenario; "
          f"jitted forward and value-and-grad of the pipeline cut after each stage, "
          f"differenced):")
    print(f"{'stage':30} {'forward':>9} {'backward':>9} {'both':>9} {'share':>7}")
    for r in rows:
        print(f"{STAGE_LABELS[r['stage']]:30} {r['forward_us']:9.1f} {r['backward_us']:9.1f} "
              f"{r['us']:9.1f} {r['share']:7.1%}")
    print(f"{'backward, all stages':30} {'':>9} {backward * 1e6:9.1f} {'':>9} "
          f"{backward / total:7.1%}")
    print(f"{'total (value-and-grad)':30} {cum_fwd['surrogates'] * 1e6:9.1f} {backward * 1e6:9.1f} "
          f"{total * 1e6:9.1f} {1:7.1%}")
    return {"scenarios": S, "grid": cfg.grid, "stages": rows,
            "backward_us": backward * 1e6, "total_us": total * 1e6,
            "backward_share": backward / total,
            "cumulative_forward_us": {k: v * 1e6 for k, v in cum_fwd.items()},
            "cumulative_value_and_grad_us": {k: v * 1e6 for k, v in cum_vag.items()}}


def bench_training_bounds(nominal, scenarios, params0, cfg: ObjectiveConfig,
                          repeats: int) -> dict:
    """The headline times the objective with every requirement off (``bounds`` None), as
    the no-regret bounds are before they are measured. ``tune-gains`` trains with them in
    force, and then the gradient also runs through the requirements' sharper surrogates
    (D15). This times both on the same ``S`` scenarios, interleaved; the bounds are the
    start's own requirement values (the no-regret bounds with no margin)."""
    S = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    objective = objectives.build(TunerConfig(objective=cfg), nominal)
    _, (_, values) = jax.jit(objective.loss)(params0, scenarios)
    values = np.asarray(values)
    bounds = jax.numpy.asarray(np.where(np.isfinite(values), values, np.inf))
    off = jax.jit(jax.value_and_grad(lambda p, s: objective.loss(p, s)[0]))
    on = jax.jit(jax.value_and_grad(lambda p, s, b: objective.loss(p, s, b)[0]))
    jax.block_until_ready((off(params0, scenarios), on(params0, scenarios, bounds)))
    times = common.median_times({"off": lambda: off(params0, scenarios),
                                 "on": lambda: on(params0, scenarios, bounds)}, repeats)
    out = {"scenarios": S, "requirements": int(values.size),
           "bounded": int(np.isfinite(values).sum()),
           "off_us": times["off"] / S * 1e6, "on_us": times["on"] / S * 1e6,
           "on_over_off": times["on"] / times["off"]}
    print(f"\nas tune-gains trains (S = {S}; its {out['bounded']} no-regret bounds in force, "
          f"interleaved calls): {out['on_us']:.0f} us per scenario-gradient against "
          f"{out['off_us']:.0f} with every requirement off ({out['on_over_off']:.2f}x: the "
          f"gradient also runs through the requirements' sharper surrogates)")
    return out


def bench_chunks(nominal, scenarios, params0, cfg: ObjectiveConfig, repeats: int) -> dict:
    """The objective's value-and-gradient as it runs (on CPU, batches above
    ``SCENARIO_CHUNK`` scored in chunks: :func:`tuning.objectives.base.map_scenarios`, D15
    "Scenarios in chunks") against the same in one vmapped batch, compiled side by side and
    timed alternately on the same ``S`` scenarios; their losses and gradients agree to
    rounding. Where the batch fits in one chunk (or off CPU) both are one batch."""
    from tuning.objectives import base as objective_base

    S = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    chunk = objective_base.SCENARIO_CHUNK
    objective = objectives.build(TunerConfig(objective=cfg), nominal)
    # two function objects: JAX keys its traces by the function
    as_run = jax.jit(jax.value_and_grad(lambda p, s: objective.loss(p, s)[0]))
    whole = jax.jit(jax.value_and_grad(lambda p, s: objective.loss(p, s)[0]))
    out_run = jax.device_get(as_run(params0, scenarios))
    previous = objective_base.SCENARIO_CHUNK
    objective_base.SCENARIO_CHUNK = S + 1  # while `whole` traces: one batch
    try:
        out_whole = jax.device_get(whole(params0, scenarios))
    finally:
        objective_base.SCENARIO_CHUNK = previous
    g_run, g_whole = (np.asarray(ravel_pytree(o[1])[0]) for o in (out_run, out_whole))
    times = common.median_times({"chunks": lambda: as_run(params0, scenarios),
                                 "one batch": lambda: whole(params0, scenarios)}, repeats)
    chunks = -(-(S + 1) // chunk) if jax.default_backend() == "cpu" else 1  # nominal first
    res = {"scenarios": S, "scenario_chunk": chunk, "chunks": chunks,
           "chunked_us": times["chunks"] / S * 1e6, "one_batch_us": times["one batch"] / S * 1e6,
           "speedup": times["one batch"] / times["chunks"],
           "loss_relative_difference": abs(float(out_run[0]) - float(out_whole[0]))
           / abs(float(out_whole[0])),
           "gradient_difference_of_max": float(np.max(np.abs(g_run - g_whole))
                                               / np.max(np.abs(g_whole)))}
    how = (f"in {chunks} chunks of at most {chunk}" if chunks > 1
           else f"in one batch too (S + 1 <= {chunk} or not on CPU)")
    print(f"\nscored {how} (D15 \"Scenarios in chunks\"), S = {S}: {res['chunked_us']:.0f} "
          f"us per scenario-gradient against {res['one_batch_us']:.0f} in one vmapped batch "
          f"({res['speedup']:.2f}x, interleaved calls; loss "
          f"{res['loss_relative_difference']:.1e} relative, gradient "
          f"{res['gradient_difference_of_max']:.1e} of its largest entry)")
    return res


# ------------------------------------------------------------------------------------- the CLI
def bench_cli():
    from tuning import cli

    cfg = TunerConfig()
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        code = cli.run(cfg, Path(tmp), quiet=True)
        total = time.perf_counter() - start
        if code != 0:
            raise RuntimeError(f"tune-gains exited with {code}")
        gains = json.loads((Path(tmp) / "gains.json").read_text())
    training, wall = gains["training"], gains["wall_time_s"]
    steps_s = wall["fit"] - wall["compile"]
    steps = training["steps_done"]
    report_s = total - wall["fit"] - wall["evaluate"]
    print(f"tune-gains default run ({cfg.scenarios.count} scenarios, {steps} steps, "
          f"{cfg.scenarios.heldout} held-out): {total:.1f} s wall = compile {wall['compile']:.1f}"
          f" s (first step) + steps {steps_s:.1f} s ({steps_s / max(steps - 1, 1) * 1e3:.0f} ms "
          f"per step) + held-out evaluation {wall['evaluate']:.1f} s + report/plots "
          f"{report_s:.1f} s")
    return {"total_s": total, "compile_s": wall["compile"], "steps_s": steps_s,
            "steps_done": steps, "evaluate_s": wall["evaluate"], "report_s": report_s,
            "fit_s": wall["fit"], "training": training}


def training_batch(nominal, count: int):
    """The tuner's own training batch of ``count`` scenarios (seed 0)."""
    return training_scenarios(ScenarioConfig(count=count), 0,
                              static_normal_load(nominal.vehicle.m, nominal.num_wheels))


def build_parser():
    parser = common.parser(__doc__, "smaller batches, fewer repeats")
    parser.add_argument("--with-cli", action="store_true",
                        help="also time the default tune-gains run (about a minute)")
    parser.add_argument("--baseline-scenarios", type=int, default=None,
                        help="scenarios the baseline is timed on (default 4 quick, 8 full)")
    parser.add_argument("--chunk", type=int, default=1024,
                        help="largest batch per call; bigger S runs in chunks (memory)")
    parser.add_argument("--sizes", type=int, nargs="+", help="scenario batch sizes to time")
    parser.add_argument("--grids", nargs="+", choices=("coarse", "quick", "default"),
                        help="scoring grids (default: coarse (430 samples) and quick (860); "
                             "--quick: coarse); the first is the headline")
    parser.add_argument("--grid-sizes", type=int, nargs="+",
                        help="batch sizes on the grids after the first (default: those <= 1024)")
    parser.add_argument("--scenario-chunk", type=int, default=None,
                        help="on CPU, score the objective's scenarios in chunks of at most this "
                             "many (default: the library's, 64; D15); the breakdown's batch is "
                             "also timed in one vmapped batch against it")
    parser.add_argument("--breakdown-size", type=int, default=None,
                        help="S of the time breakdown (default: the largest size <= 1024, "
                             "--quick: <= 64; 0: none)")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.scenario_chunk is not None:
        if args.scenario_chunk < 1:
            parser.error(f"--scenario-chunk must be >= 1, got {args.scenario_chunk}")
        from tuning.objectives import base as objective_base

        objective_base.SCENARIO_CHUNK = args.scenario_chunk
    sizes = tuple(args.sizes) if args.sizes else ((16, 64, 256) if args.quick
                                                  else (64, 1024, 8192))
    repeats = 3 if args.quick else 5
    n_base = args.baseline_scenarios or (4 if args.quick else 8)

    grids = tuple(args.grids) if args.grids else (("coarse",) if args.quick
                                                  else ("coarse", "quick"))
    load_start = os.getloadavg()  # the machine may be shared: record how busy it was
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} "
          f"({len(jax.devices())} device(s)), float64; default plant (D8, assumed)")
    peak = common.matmul_peak()
    print(f"float64 matmul peak, measured now: {peak['gflops']:.1f} GFLOP/s ({peak['size']} x "
          f"{peak['size']} jitted product, {peak['seconds'] * 1e3:.1f} ms)")
    print(f"flops of a gradient: {FLOP_METHOD}")
    nominal = jglocal.default_plant()
    spec = WeightSpec()  # paper sharing, diagonal Q: 14 log-weights
    cfg = ObjectiveConfig(grid=grids[0])  # default objective; scoring grid (default coarse)
    params0 = init_params(jglocal.paper_weights("fig5"), spec)
    theta, _ = ravel_pytree(params0)
    steps = sum(n for _, n in grid_of(cfg))
    print(f"objective: default ObjectiveConfig ({cfg.grid} grid, {steps} time steps), "
          f"{theta.size} log-weights from the Fig. 5 weights, paper sharing")

    base = bench_baseline(nominal, training_batch(nominal, n_base), n_base, np.asarray(theta),
                          spec, cfg)
    ours, counted = bench_jglocal(nominal, lambda S: training_batch(nominal, S), sizes, params0,
                                  spec, cfg, repeats, base["scenario_gradients_per_s"],
                                  args.chunk, peak)
    at = {row["scenarios"]: row["ratio_vs_baseline"] for row in ours}
    if 1024 in at:
        print(f"ratio at S = 1024: {at[1024]:.0f} x baseline (target >= 100 x, aim 1000 x)")
    result = {"device": str(jax.devices()[0]), "quick": args.quick, "cpu_count": os.cpu_count(),
              "load_average_start": load_start,
              "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
              "matmul_peak": peak, "flop_method": FLOP_METHOD, "grid": cfg.grid,
              "time_steps": steps, "baseline": base, "jglocal": ours, "flops": counted}
    cap = 64 if args.quick else 1024
    s_break = args.breakdown_size if args.breakdown_size is not None else max(
        [S for S in sizes if S <= cap] or [min(sizes)])
    if s_break:
        batch = training_batch(nominal, s_break)
        result["breakdown"] = breakdown(nominal, batch, params0, spec, cfg, repeats)
        result["training_bounds"] = bench_training_bounds(nominal, batch, params0, cfg, repeats)
        result["chunks"] = bench_chunks(nominal, batch, params0, cfg, repeats)
    result["other_grids"] = {}
    for grid in grids[1:]:
        other = ObjectiveConfig(grid=grid)
        n_steps = sum(n for _, n in grid_of(other))
        other_sizes = tuple(args.grid_sizes) if args.grid_sizes else tuple(
            S for S in sizes if S <= 1024) or (min(sizes),)
        print(f"\nthe {grid} grid ({n_steps} time steps), same scenarios and weights:")
        g_base = bench_baseline(nominal, training_batch(nominal, n_base), n_base,
                                np.asarray(theta), spec, other)
        g_rows, g_counted = bench_jglocal(
            nominal, lambda S: training_batch(nominal, S), other_sizes, params0, spec, other,
            repeats, g_base["scenario_gradients_per_s"], args.chunk, peak, f" [{grid} grid]")
        result["other_grids"][grid] = {"time_steps": n_steps, "baseline": g_base,
                                       "jglocal": g_rows, "flops": g_counted}
    result["load_average_end"] = os.getloadavg()
    if args.with_cli:
        result["tune_gains"] = bench_cli()
    print(f"wrote {common.write_json(args.out / 'bench_tuning.json', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
