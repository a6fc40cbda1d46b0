"""What every experiment script shares: its command line, its JSON and figure writers, and the
timer of the benchmarks. Scripts import it as ``common`` (they run as
``python3 experiments/NAME.py``, so this folder is on ``sys.path``).

Each script stays a page that parses its arguments, calls the library and writes what it shows;
anything a user would want from Python lives in ``jglocal`` or ``tuning``, not here.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

__all__ = ["parser", "write_json", "write_csv", "pyplot", "save_figure", "median_time",
           "matmul_peak", "xla_flops", "distance_to_peak"]


def _plain_warnings() -> None:  # expected warnings as one plain line (jglocal.runtime)
    from jglocal import runtime

    runtime.plain_warnings()


_plain_warnings()


def parser(doc: str, quick_help: str, *, out_required: bool = True,
           default_out: str | None = None) -> argparse.ArgumentParser:
    """An ``ArgumentParser`` described by the first line of ``doc`` with the two options every
    experiment has: ``--out DIR`` (required unless ``default_out``) and ``--quick``."""
    p = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    if default_out is None and out_required:
        p.add_argument("--out", type=Path, required=True, help="output directory")
    else:
        p.add_argument("--out", type=Path, default=Path(default_out) if default_out else None,
                       help=f"output directory (default {default_out})")
    p.add_argument("--quick", action="store_true", help=quick_help)
    return p


def write_json(path: Path, data, **kwargs) -> Path:
    """``data`` as indented JSON at ``path`` (its directory is created)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, **kwargs) + "\n")
    return path


def write_csv(path: Path, rows: list[dict]) -> Path:
    """``rows`` (dicts with the same keys) as CSV at ``path``."""
    import csv

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return path


def pyplot():
    """``matplotlib.pyplot`` on the Agg backend: figures go to files, nothing is shown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path, dpi: int = 110) -> Path:
    """Write ``fig`` as PNG at ``path`` and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return path


def median_time(fn, repeats: int) -> float:
    """Median wall time (s) of ``repeats`` calls of ``fn`` (its result blocked on)."""
    return median_times({"fn": fn}, repeats)["fn"]


def median_times(fns: dict, repeats: int) -> dict:
    """``{name: median wall time (s)}`` of ``repeats`` calls of each ``fn()``, interleaved (one
    call of each in turn, ``repeats`` times): on a shared machine whose speed drifts within a
    run, the ratios of interleaved medians hold where back-to-back blocks of calls moved 1.4x."""
    import jax

    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - start)
    return {name: float(sorted(ts)[len(ts) // 2]) for name, ts in times.items()}


def matmul_peak(size: int = 1024, repeats: int = 5, dtype: str = "float64") -> dict:
    """This machine's matrix-multiply rate in ``dtype`` (default float64), measured now: the
    median time of a jitted ``size x size`` product on JAX's default device, as
    ``2 size^3 / t`` GFLOP/s. It is the practical peak the benchmarks' hot paths are compared
    with (a dense GEMM is the best case for every BLAS); measured in the same run, since these
    machines are noisy."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((size, size)), dtype=dtype)
    b = jnp.asarray(rng.standard_normal((size, size)), dtype=dtype)
    product = jax.jit(jnp.matmul)
    jax.block_until_ready(product(a, b))
    t = median_time(lambda: product(a, b), repeats)
    return {"size": size, "seconds": t, "gflops": 2 * size**3 / t / 1e9}


def xla_flops(fn, *args) -> float:
    """Floating-point operations of one call of ``jax.jit(fn)(*args)`` as XLA's cost analysis
    counts them. XLA counts the body of a ``while``/``scan`` loop ONCE, whatever its trip
    count: call this on a loop-free step and multiply by the trip count yourself."""
    import jax

    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return float(cost.get("flops", float("nan")))


def distance_to_peak(flops: float, seconds: float, peak: dict) -> dict:
    """``flops`` done in ``seconds`` as GFLOP/s and as a fraction of ``peak`` (matmul_peak)."""
    gflops = flops / seconds / 1e9
    return {"flops": flops, "gflops": gflops, "peak_gflops": peak["gflops"],
            "fraction_of_peak": gflops / peak["gflops"]}
