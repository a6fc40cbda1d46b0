"""Core benchmark: batched CARE throughput and the cost of a gradient (issue: Performance).

Prints, each as a ratio against a baseline measured in the same run (machines are noisy):

1. batched CARE solves per second for 4x4 wheel systems (batch 1, 1024, 16384) against a
   Python loop over ``scipy.linalg.solve_continuous_are``;
2. value-and-gradient of the Section V loss (14 log-weights) against the forward pass alone;
   finite differences would cost 2 x 14 = 28 forward passes (central) for the same gradient.

Usage::

    python experiments/bench_core.py [--quick] [--json FILE]

Times are medians of repeated runs after a warm-up (compile time reported separately).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# The scipy baseline runs single-threaded OpenBLAS: once JAX has started, multithreaded
# OpenBLAS on 2 cores slowed small scipy solves ~100x here, which would flatter the ratios.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from jglocal import runtime  # noqa: E402

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.linearize import linearize  # noqa: E402
from jglocal.params import Weights  # noqa: E402
from jglocal.riccati import solve_care  # noqa: E402


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def wheel_batch(batch: int, seed: int = 0):
    """``batch`` wheel systems: the default plant's 4 wheels on random surfaces/slips, with
    log-uniform Q in [1e1, 1e7] and R in [1, 100] (the range the paper and a tuner visit)."""
    rng = np.random.default_rng(seed)
    names = list(jglocal.friction.SURFACES)
    base = jglocal.default_plant()
    plants = {name: linearize(jglocal.default_plant(name)) for name in names}
    del base
    picks = rng.integers(0, len(names), size=batch)
    wheels = rng.integers(0, 4, size=batch)
    A = np.stack([np.asarray(plants[names[p]].a[w]) for p, w in zip(picks, wheels, strict=True)])
    B = np.stack([np.asarray(plants[names[p]].b[w]) for p, w in zip(picks, wheels, strict=True)])
    q = 10.0 ** rng.uniform(1, 7, size=(batch, 4))
    Q = np.einsum("bi,ij->bij", q, np.eye(4))
    R = (10.0 ** rng.uniform(0, 2, size=batch)).reshape(batch, 1, 1)
    return A, B, Q, R


def bench_care(batches, scipy_samples: int, repeats: int):
    import scipy.linalg as sl  # test oracle and baseline only

    A, B, Q, R = wheel_batch(max(batches))
    n = min(scipy_samples, A.shape[0])
    start = time.perf_counter()
    for k in range(n):
        sl.solve_continuous_are(A[k], B[k], Q[k], R[k])
    scipy_rate = n / (time.perf_counter() - start)
    print(f"scipy.linalg.solve_continuous_are loop: {scipy_rate:10.0f} solves/s "
          f"({1e6 / scipy_rate:.0f} us per solve, {n} solves)")

    solve = jax.jit(jax.vmap(lambda a, b, q, r: solve_care(a, b, q, r, check=False)))
    rows = []
    for batch in batches:
        args = tuple(jnp.asarray(M[:batch]) for M in (A, B, Q, R))
        start = time.perf_counter()
        sol = jax.block_until_ready(solve(*args))
        compile_s = time.perf_counter() - start
        t = median_time(lambda args=args: solve(*args), repeats)
        rate = batch / t
        ok = float(np.mean(np.asarray(sol.status) == 0))
        rows.append({"batch": batch, "solves_per_s": rate, "ratio_vs_scipy": rate / scipy_rate,
                     "compile_s": compile_s, "fraction_ok": ok,
                     "max_rel_residual": float(np.max(np.asarray(sol.residual)))})
        print(f"jglocal solve_care vmap batch {batch:6d}: {rate:10.0f} solves/s = "
              f"{rate / scipy_rate:7.1f} x scipy  (compile {compile_s:.1f} s, ok {ok:.0%}, "
              f"max rel residual {rows[-1]['max_rel_residual']:.1e})")
    return {"scipy_solves_per_s": scipy_rate, "jglocal": rows}


def log_weights(name: str):
    w = jglocal.paper_weights(name)
    return jnp.asarray(np.concatenate([
        np.log(np.diag(w.Q[0])), np.log(np.diag(w.Q[1])), np.log([w.R[0, 0, 0], w.R[1, 0, 0]]),
        np.log([w.r_g1, w.r_g2, w.r_pg1, w.r_pg2]),
    ]))


def weights_from_log(theta) -> Weights:
    """14 log-weights in the paper's sharing pattern (odd/even wheels share Q and R)."""
    Q = jnp.stack([jnp.diag(jnp.exp(theta[:4])), jnp.diag(jnp.exp(theta[4:8]))] * 2)
    R = jnp.stack([jnp.exp(theta[8]), jnp.exp(theta[9])] * 2).reshape(4, 1, 1)
    r = jnp.exp(theta[10:])
    return Weights(Q=Q, R=R, r_g1=r[0], r_g2=r[1], r_pg1=r[2], r_pg2=r[3])


def bench_gradient(segments, repeats: int):
    plant = jglocal.default_plant()
    theta = log_weights("fig4")

    def loss(th):
        return reg.loss(plant, weights_from_log(th), segments)

    forward = jax.jit(loss)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    jax.block_until_ready(forward(theta))
    jax.block_until_ready(value_and_grad(theta))
    t_f = median_time(lambda: forward(theta), repeats)
    t_g = median_time(lambda: value_and_grad(theta), repeats)
    steps = sum(n for _, n in segments)
    print(f"Section V loss ({steps} time steps, 14 log-weights): forward {t_f * 1e3:.2f} ms, "
          f"value-and-grad {t_g * 1e3:.2f} ms = {t_g / t_f:.2f} x forward "
          f"(target <= 3 x; central finite differences: {2 * theta.size} x)")
    return {"forward_ms": t_f * 1e3, "value_and_grad_ms": t_g * 1e3, "ratio": t_g / t_f,
            "finite_difference_ratio": 2 * int(theta.size), "time_steps": steps}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="smaller batches, fewer repeats")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    args = parser.parse_args(argv)
    batches = (1, 64, 256) if args.quick else (1, 1024, 16384)
    repeats = 3 if args.quick else 7
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} "
          f"({len(jax.devices())} device(s)), float64")
    result = {
        "device": str(jax.devices()[0]),
        "care": bench_care(batches, scipy_samples=100 if args.quick else 1000, repeats=repeats),
        "gradient": bench_gradient(reg.QUICK_GRID if args.quick else reg.DEFAULT_GRID, repeats),
    }
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
