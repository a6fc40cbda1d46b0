"""Core benchmark: batched CARE against its peers, and the cost of a gradient.

Prints, each against baselines measured in the same run (machines are noisy):

1. batched 4x4 wheel CAREs on two workloads: ``tuner`` (the tuner's kind: friction-varied
   wheel matrices, Q = diag(1e5, 1e5, 10, 10), R = 10) and ``wide`` (log-uniform Q in
   [1e1, 1e7], R in [1, 100]). Side by side: a Python loop over scipy's
   ``solve_continuous_are`` and one over python-control's ``care`` (SLICOT when slycot is
   installed), Contrax's vmapped ``care`` (when the ``bench`` extra is installed), and
   jglocal's vmapped ``solve_care``, forward and value-and-gradient, at batch 1,024 and
   16,384. Accuracy: the largest relative error against scipy over the problems where
   scipy's own relative residual is <= 1e-12, and every solver's largest residual;
2. achieved GFLOP/s next to the float64 matmul peak of this machine, measured in the run
   (flops as executed, every loop counted as often as it ran: ``flopcount.count_flops``);
3. batch-1 latency, as a user calls it, against python-control; Q up to 1e7;
4. where jglocal's solve spends its time (the single-input path's root-locus gain and
   Newton-Kleinman steps; the sign-function path it falls back on);
5. value-and-gradient of the Section V loss (14 log-weights of :mod:`tuning.parametrize`, paper
   sharing) against the forward pass alone; finite differences would cost 2 x 14 = 28 forward
   passes (central) for the same gradient.

Writes the figures to ``--out`` as ``bench_core.json`` too.

Usage::

    python experiments/bench_core.py --out results/bench [--quick]

Times are medians of repeated runs after a warm-up (compile time reported separately);
the calls that are compared with each other are interleaved (``common.median_times``).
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
import flopcount  # noqa: E402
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


def tuner_batch(batch: int, seed: int = 0):
    """The tuner's workload (issue 11): the default plant's wheels on random surfaces and
    slips (friction-varied wheel matrices), Q = diag(1e5, 1e5, 10, 10), R = 10."""
    A, B, _, _ = wheel_batch(batch, seed)
    Q = np.broadcast_to(np.diag([1e5, 1e5, 10.0, 10.0]), (batch, 4, 4)).copy()
    R = np.full((batch, 1, 1), 10.0)
    return A, B, Q, R


def np_relative_residual(P, A, B, Q, R) -> float:
    """numpy copy of the relative CARE residual (D13), to judge every solver alike."""
    PGP = P @ B @ np.linalg.solve(R, B.T) @ P
    F = A.T @ P + P @ A - PGP + Q
    return float(np.linalg.norm(F) / (2 * np.linalg.norm(A.T @ P) + np.linalg.norm(PGP)
                                      + np.linalg.norm(Q)))


def _contrax():
    try:
        import contrax  # benchmark-only peer (the `bench` extra), never a run-time dependency
    except ImportError:
        return None
    return contrax


def _loop_rate(solve, A, B, Q, R, count):
    """Solves per second of a Python loop of ``solve`` over the first ``count`` problems,
    and its solutions."""
    out = []
    start = time.perf_counter()
    for k in range(count):
        try:
            out.append(solve(A[k], B[k], Q[k], R[k]))
        except Exception:  # a peer refusing a problem (SLICOT does on the wide workload):
            out.append(np.full(A[k].shape, np.nan))  # counted, as NaN, by _accuracy
    return count / (time.perf_counter() - start), np.stack(out)


def _accuracy(P, A, B, Q, R, reference, trusted):
    """Max relative error against ``reference`` over the ``trusted`` problems, and the max
    relative residual over all of them (NaN solutions count as failures, not as errors)."""
    P = np.asarray(P)
    k = reference.shape[0]
    finite = np.all(np.isfinite(P[:k]), axis=(1, 2))
    err = [np.linalg.norm(P[i] - reference[i]) / np.linalg.norm(reference[i])
           for i in range(k) if trusted[i] and finite[i]]
    res = [np_relative_residual(P[i], A[i], B[i], Q[i], R[i]) for i in range(k) if finite[i]]
    return {"max_rel_error_vs_scipy": float(max(err)) if err else float("nan"),
            "max_rel_residual": float(max(res)) if res else float("nan"),
            "fraction_finite": float(np.mean(finite))}


def bench_care(batches, scipy_samples: int, repeats: int, peak: dict):
    import control  # test oracle and peer only
    import scipy.linalg as sl

    contrax = _contrax()
    import importlib.util
    from importlib.metadata import version

    slycot = importlib.util.find_spec("slycot") is not None
    result = {"contrax": None if contrax is None else version("contrax"),
              "python_control": control.__version__, "slycot": slycot, "workloads": {}}
    print("peers: " + (f"contrax {result['contrax']}" if contrax else
                       "contrax not installed (python3 -m pip install -e '.[bench]')")
          + f"; python-control {control.__version__} "
          + ("on SLICOT (slycot)" if slycot else "without slycot, on scipy's solver"))
    # method="root_locus": the single-input path (D13); the default method="sign" beside it
    jg = jax.jit(jax.vmap(lambda a, b, q, r: solve_care(a, b, q, r, check=False,
                                                        method="root_locus")))
    jg_sign = jax.jit(jax.vmap(lambda a, b, q, r: solve_care(a, b, q, r, check=False)))
    # value and gradient of a scalar of P (a weighted sum, as a tuning loss would use P)
    jg_vg = jax.jit(jax.vmap(jax.value_and_grad(
        lambda a, b, q, r: jnp.sum(jnp.tril(solve_care(a, b, q, r, check=False,
                                                        method="root_locus").P)),
        argnums=(0, 1, 2, 3))))
    cx = None if contrax is None else jax.jit(
        jax.vmap(lambda a, b, q, r: contrax.care(a, b, q, r).S))
    for workload, make in (("tuner", tuner_batch), ("wide", wheel_batch)):
        A, B, Q, R = make(max(batches))
        n = min(scipy_samples, A.shape[0])
        scipy_rate, X = _loop_rate(sl.solve_continuous_are, A, B, Q, R, n)
        trusted = np.array([np_relative_residual(X[i], A[i], B[i], Q[i], R[i]) <= 1e-12
                            for i in range(n)])
        ctrl_rate, Xc = _loop_rate(lambda a, b, q, r: control.care(a, b, q, r)[0], A, B, Q, R, n)
        rows = {"scipy_loop": {"us_per_solve": 1e6 / scipy_rate,
                               **_accuracy(X, A, B, Q, R, X, trusted)},
                "python_control_loop": {"us_per_solve": 1e6 / ctrl_rate,
                                        **_accuracy(Xc, A, B, Q, R, X, trusted)}}
        print(f"\n[{workload} workload] {n} problems for the loops; scipy's own residual is "
              f"<= 1e-12 on {trusted.sum()} of them (errors are measured on those)")
        print(f"  {'solver':34s} {'batch':>6s} {'us/solve':>9s} {'max rel err':>12s} "
              f"{'max resid':>10s} {'vs contrax':>10s}")
        for name, row in rows.items():
            print(f"  {name:34s} {'loop':>6s} {row['us_per_solve']:9.1f} "
                  f"{row['max_rel_error_vs_scipy']:12.1e} {row['max_rel_residual']:10.1e}"
                  + ("" if row["fraction_finite"] == 1 else
                     f"  (no answer on {1 - row['fraction_finite']:.1%})"))
        for batch in batches:
            args = tuple(jnp.asarray(M[:batch]) for M in (A, B, Q, R))
            line = {}
            sol = jax.block_until_ready(jg(*args))
            jax.block_until_ready(jg_vg(*args))
            sol_sign = jax.block_until_ready(jg_sign(*args))
            calls = {"jglocal": lambda args=args: jg(*args),
                     "jglocal_vg": lambda args=args: jg_vg(*args),
                     "jglocal_sign": lambda args=args: jg_sign(*args)}
            if cx is not None:
                S = jax.block_until_ready(cx(*args))
                calls["contrax"] = lambda args=args: cx(*args)
            # interleaved, so that jglocal and its peer see the same moments of the machine
            times = common.median_times(calls, repeats)
            t, t_vg = times["jglocal"], times["jglocal_vg"]
            iters = float(np.mean(np.asarray(sol.iterations)))
            flops = flopcount.count_flops(jg, *args)
            line["jglocal"] = {"us_per_solve": t / batch * 1e6,
                               "value_and_grad_us": t_vg / batch * 1e6,
                               "value_and_grad_over_forward": t_vg / t,
                               "fraction_ok": float(np.mean(np.asarray(sol.status) == 0)),
                               "mean_iterations": iters,
                               **_accuracy(sol.P, A, B, Q, R, X[:min(n, batch)],
                                           trusted[:min(n, batch)]),
                               "flops_by_kind": flops,
                               **common.distance_to_peak(flops["total"], t, peak)}
            line["jglocal_sign"] = {"us_per_solve": times["jglocal_sign"] / batch * 1e6,
                                    "fraction_ok": float(np.mean(
                                        np.asarray(sol_sign.status) == 0)),
                                    **_accuracy(sol_sign.P, A, B, Q, R, X[:min(n, batch)],
                                                trusted[:min(n, batch)])}
            if cx is not None:
                t_cx = times["contrax"]
                line["contrax"] = {"us_per_solve": t_cx / batch * 1e6,
                                   **_accuracy(S, A, B, Q, R, X[:min(n, batch)],
                                               trusted[:min(n, batch)])}
                line["jglocal"]["speedup_vs_contrax"] = t_cx / t
                line["jglocal_sign"]["speedup_vs_contrax"] = t_cx / times["jglocal_sign"]
            rows[f"batch_{batch}"] = line
            j = line["jglocal"]
            vs = f"{j['speedup_vs_contrax']:9.2f}x" if cx is not None else "       n/a"
            print(f"  {'jglocal vmap solve_care root_locus':34s} {batch:6d} "
                  f"{j['us_per_solve']:9.1f} "
                  f"{j['max_rel_error_vs_scipy']:12.1e} {j['max_rel_residual']:10.1e} {vs}")
            print(f"  {'  value and gradient':34s} {batch:6d} {j['value_and_grad_us']:9.1f} "
                  f"{'':12s} {'':10s} ({j['value_and_grad_over_forward']:.2f} x forward)")
            print(f"  {'  ' + format(j['gflops'], '.2f') + ' GFLOP/s':34s} {'':6s} "
                  f"{'':9s} = {j['fraction_of_peak']:.2%} of the matmul peak "
                  f"({flops['total'] / batch / 1e3:.0f} kflop per solve as executed, "
                  f"{j['mean_iterations']:.1f} root-finder iterations, ok {j['fraction_ok']:.0%})")
            g = line["jglocal_sign"]
            vs_g = (f"{g['speedup_vs_contrax']:9.2f}x" if cx is not None else "       n/a")
            print(f"  {'jglocal vmap solve_care (sign)':34s} {batch:6d} {g['us_per_solve']:9.1f} "
                  f"{g['max_rel_error_vs_scipy']:12.1e} {g['max_rel_residual']:10.1e} {vs_g}")
            if cx is not None:
                c = line["contrax"]
                print(f"  {'contrax vmap care':34s} {batch:6d} {c['us_per_solve']:9.1f} "
                      f"{c['max_rel_error_vs_scipy']:12.1e} {c['max_rel_residual']:10.1e}")
        result["workloads"][workload] = rows
    result["latency"] = bench_latency(contrax, control, repeats=max(50, 10 * repeats))
    result["large_q"] = bench_large_q(contrax)
    result["breakdown"] = bench_breakdown(batches[-1] if len(batches) > 1 else batches[0],
                                          repeats)
    return result


def bench_latency(contrax, control, repeats: int):
    """One solve, as a user calls it: jit dispatch and the eager checks included."""
    A, B, Q, R = (M[0] for M in tuner_batch(1))
    calls = {"jglocal solve_care (eager checks)": lambda: solve_care(A, B, Q, R).P,
             "jglocal solve_care (check=False)": lambda: solve_care(A, B, Q, R, check=False).P,
             "jglocal root_locus (check=False)": lambda: solve_care(
                 A, B, Q, R, check=False, method="root_locus").P,
             "python-control care": lambda: control.care(A, B, Q, R)[0]}
    if contrax is not None:
        calls["contrax care (eager)"] = lambda: contrax.care(A, B, Q, R).S
    out, answered = {}, {}
    print("\n[batch-1 latency] one 4x4 wheel CARE, as called from Python")
    for name, call in calls.items():
        try:
            jax.block_until_ready(call())
        except Exception as exc:  # a peer refusing this problem is the result reported
            out[name] = f"refused: {type(exc).__name__}: {str(exc).splitlines()[0][:90]}"
            continue
        answered[name] = call
    out.update({name: t * 1e6 for name, t in common.median_times(answered, repeats).items()})
    out = {name: out[name] for name in calls}  # the order above
    base = out["python-control care"]
    for name, us in out.items():
        if isinstance(us, str):
            print(f"  {name:38s} {us}")
        else:
            print(f"  {name:38s} {us:9.1f} us  ({base / us:.2f} x python-control's speed)")
    return out


def bench_large_q(contrax):
    """Q up to 1e7 on a wheel: every solver's residual, and whether it answers at all."""
    import scipy.linalg as sl

    A, B, _, R = (M[0] for M in tuner_batch(1))
    out = {}
    print("\n[large Q] Q = diag(q, q, 10, 10), R = 10: relative residual (or the error raised)")
    for q in (1e5, 1e6, 1e7):
        Q = np.diag([q, q, 10.0, 10.0])
        row = {}
        for name, solve in (("scipy", lambda Q=Q: sl.solve_continuous_are(A, B, Q, R)),
                            ("jglocal", lambda Q=Q: np.asarray(solve_care(A, B, Q, R).P)),
                            ("contrax", None if contrax is None
                             else lambda Q=Q: np.asarray(contrax.care(A, B, Q, R).S))):
            if solve is None:
                continue
            try:
                row[name] = np_relative_residual(solve(), A, B, Q, R)
            except Exception as exc:  # a peer refusing is the result reported here
                row[name] = f"{type(exc).__name__}: {str(exc).splitlines()[0][:70]}"
        out[f"{q:.0e}"] = row
        print(f"  q = {q:.0e}: " + "; ".join(
            f"{k} {v:.1e}" if isinstance(v, float) else f"{k} {v}" for k, v in row.items()))
    return out


def bench_breakdown(batch: int, repeats: int):
    """Where jglocal's batched solve spends its time (tuner workload). The single-input path
    of ``vmap(solve_care(..., method="root_locus"))`` (D13, "single-input path"): the root-locus
    gain alone (characteristic polynomials, Aberth roots, Ackermann), the path with its first
    Newton-Kleinman step only, and the default (refinement to the rounding floor). Beside it,
    the sign-function path that the solver falls back on (and that multi-input problems
    take): the Hamiltonian's sign iteration alone and that path's whole solve. All in the
    batch-minor layout and CPU chunks that ``vmap(solve_care)`` runs; and ``vmap`` of the
    one-problem code (the batch-major layout plain ``vmap`` would give; D13, "batch-minor")."""
    from jglocal import _batchminor as bm
    from jglocal import _care_siso as siso
    from jglocal import riccati

    args = tuple(jnp.asarray(M) for M in tuner_batch(batch))

    def chunked(fn):  # batch-minor, in the solver's CPU chunks, as the forward pass runs it
        return lambda *a: riccati._in_chunks(fn, [bm.to_minor(x) for x in a])

    def sign_only(A, B, Q, R):
        H = riccati._hamiltonian_bm(A, B, Q, R)[1]
        return riccati._sign_iteration_bm(H, 100, riccati._tol(A.dtype))[0]

    parts = {
        "root-locus gain only": chunked(
            lambda A, B, Q, R: siso.initial_gain(A, B[:, 0], Q, R[0, 0])[0]),
        "single-input, 1 Newton-Kleinman step": chunked(
            lambda *a: riccati._care_siso_bm(*a, 100, 1, 1e-6)),
        "single-input, default (root_locus)": chunked(
            lambda *a: riccati._care_siso_bm(*a, 100, 4, 1e-6)),
        "sign iteration only": chunked(sign_only),
        "sign-function path (method=\"sign\")": chunked(
            lambda *a: riccati._care_sign_bm(*a, 100, 4, 1e-6)),
        "vmap of one-problem code": jax.vmap(
            lambda A, B, Q, R: riccati._care_forward(A, B, Q, R, 100, 4, 1e-6, "root_locus")),
    }
    print(f"\n[where the time goes] jglocal, tuner workload, batch {batch} (interleaved calls)")
    calls = {}
    for name, fn in parts.items():
        f = jax.jit(fn)
        jax.block_until_ready(f(*args))
        calls[name] = lambda f=f: f(*args)
    out = {name: t / batch * 1e6 for name, t in common.median_times(calls, repeats).items()}
    for name, us in out.items():
        print(f"  {name:40s} {us:8.1f} us per solve")
    return out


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
    times = common.median_times({"f": lambda: forward(theta), "g": lambda: value_and_grad(theta)},
                                repeats)
    t_f, t_g = times["f"], times["g"]
    steps = sum(n for _, n in segments)
    print(f"Section V loss ({steps} time steps, {theta.size} log-weights): forward "
          f"{t_f * 1e3:.2f} ms, value-and-grad {t_g * 1e3:.2f} ms = {t_g / t_f:.2f} x forward "
          f"(target <= 3 x; central finite differences: {2 * theta.size} x)")
    return {"forward_ms": t_f * 1e3, "value_and_grad_ms": t_g * 1e3, "ratio": t_g / t_f,
            "finite_difference_ratio": 2 * int(theta.size), "time_steps": steps}


def main(argv=None) -> int:
    args = common.parser(__doc__, "smaller batches, fewer repeats").parse_args(argv)
    batches = (64, 256) if args.quick else (1024, 16384)
    repeats = 3 if args.quick else 7
    peak = common.matmul_peak(512 if args.quick else 1024)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform} "
          f"({len(jax.devices())} device(s)), float64; float64 matmul peak "
          f"{peak['gflops']:.1f} GFLOP/s ({peak['size']}x{peak['size']})")
    result = {
        "device": str(jax.devices()[0]),
        "matmul_peak": peak,
        "care": bench_care(batches, scipy_samples=100 if args.quick else 1000, repeats=repeats,
                           peak=peak),
        "gradient": bench_gradient(reg.QUICK_GRID if args.quick else reg.DEFAULT_GRID, repeats),
    }
    print(f"wrote {common.write_json(args.out / 'bench_core.json', result)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
