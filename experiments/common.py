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

__all__ = ["parser", "write_json", "write_csv", "pyplot", "save_figure", "median_time"]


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
    import jax

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - start)
    times.sort()
    return float(times[len(times) // 2])
