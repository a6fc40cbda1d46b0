"""Core benchmark: batched CARE throughput and the cost of a gradient.

Prints, each as a ratio against a baseline measured in the same run (machines are noisy):

1. batched CARE solves per second for 4x4 wheel systems (batch 1, 1024, 16384) against a
   Python loop over ``scipy.linalg.solve_continuous_are``;
2. value-and-gradient of the Section V loss (14 log-weights of :mod:`tuning.parametrize`, paper
   sharing) against the forward pass alone; finite differences would cost 2 x 14 = 28 forward
   passes (central) for the same gradient.

Writes the figures to ``--out`` as ``bench_core.json`` too.

Usage::

    python experiments/bench_core.py --out results/bench [--quick]

Times are medians of repeated runs after a warm-up (compile time reported separately).
"""

from __future__ import annotations

import os
import sys
import time

# The scipy baseline runs single-threaded OpenBLAS: once JAX has started, multithreaded
# OpenBLAS on 2 cores slowed small scipy solves ~100x here, which would flatter the ratios.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from jglocal import runtime  # noqa: E402

runtime.configure()  # float64 for the design (D13) and the XLA CPU workaround

import common  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jglocal  # noqa: E402
from jglocal import regulation as reg  # noqa: E402
from jglocal.linearize import linearize  # noqa: E402
from jglocal.riccati import solve_care  # noqa: E402
from tuning.parametrize import WeightSpec, init_params, to_weights  # noqa: E402


def wheel_batch(batch: int, seed: int = 0):
    """``batch`` wheel systems: the default plant's 4 wheels on random surfaces/slips, with
    log-uniform Q in [1e1, 1e7] and R in [1, 100] (the range the paper and a tuner visit)."""
    rng = np.random.default_rng(seed)
    names = list(jglocal.friction.SURFACES)
    plants = {name: linearize(jglocal.default_plant(name)) for name in names}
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
        t = common.median_time(lambda args=args: solve(*args), repeats)
        rate = batch / t
        ok = float(np.mean(np.asarray(sol.status) == 0))
        rows.append({"batch": batch, "solves_per_s": rate, "ratio_vs_scipy": rate / scipy_rate,
                     "compile_s": compile_s, "fraction_ok": ok,
                     "max_rel_residual": float(np.max(np.asarray(sol.residual)))})
        print(f"jglocal solve_care vmap batch {batch:6d}: {rate:10.0f} solves/s = "
              f"{rate / scipy_rate:7.1f} x scipy  (compile {compile_s:.1f} s, ok {ok:.0%}, "
              f"max rel residual {rows[-1]['max_rel_residual']:.1e})")
    return {"scipy_solves_per_s": scipy_rate, "jglocal": rows}


def bench_gradient(segments, repeats: int):
    plant = jglocal.default_plant()
    spec = WeightSpec()  # paper sharing, diagonal Q: 14 log-weights
    theta, unravel = ravel_pytree(init_params(jglocal.paper_weights("fig4"), spec))

    def loss(th):
        return reg.loss(plant, to_weights(unravel(th), spec), segments)

    forward = jax.jit(loss)
    value_and_grad = jax.jit(jax.value_and_grad(loss))
    jax.block_until_ready(forward(theta))
    jax.block_until_ready(value_and_grad(theta))
    t_f = common.median_time(lambda: forward(theta), repeats)
    t_g = common.median_time(lambda: value_and_grad(theta), repeats)
    steps = sum(n for _, n in segments)
    print(f"Section V loss ({steps} time steps, {theta.size} log-weights): forward "
          f"{t_f * 1e3:.2f} ms, value-and-grad {t_g * 1e3:.2f} ms = {t_g / t_f:.2f} x forward "
          f"(target <= 3 x; central finite differences: {2 * theta.size} x)")
    return {"forward_ms": t_f * 1e3, "value_and_grad_ms": t_g * 1e3, "ratio": t_g / t_f,
            "finite_difference_ratio": 2 * int(theta.size), "time_steps": steps}


def main(argv=None) -> int:
    args = common.parser(__doc__, "smaller batches, fewer repeats").parse_args(argv)
    batches = (1, 64, 256) if args.quick else (1, 1024, 16384)
    repeats = 3 if args.quick else 7
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} "
          f"({len(jax.devices())} device(s)), float64")
    result = {
        "device": str(jax.devices()[0]),
        "care": bench_care(batches, scipy_samples=100 if args.quick else 1000, repeats=repeats),
        "gradient": bench_gradient(reg.QUICK_GRID if args.quick else reg.DEFAULT_GRID, repeats),
    }
    print(f"wrote {common.write_json(args.out / 'bench_core.json', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
