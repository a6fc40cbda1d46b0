"""Process set-up for entry points (scripts, the CLI, tests, notebooks); never run on import.

:func:`configure` turns on float64 (the design needs it: D13) and, on CPU, a
workaround for an XLA CPU scheduler deadlock: with jax 0.10.2 a vmapped batch of designs and
rollouts (LU solves inside ``expm`` and the Riccati iterations, then ``lax.scan``) can hang
forever under the concurrency-optimized scheduler (seen here on 256 scenarios, reproducibly;
D13 reports the same for vmap(grad) through QR). The flag
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` avoids it at no measurable cost.
XLA reads its flags when the first backend starts, so call :func:`configure` before the first
JAX computation.
"""

from __future__ import annotations

import os

import jax

__all__ = ["configure", "plain_warnings", "CPU_SCHEDULER_FLAG"]

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"


def configure(*, x64: bool = True, cpu_scheduler_workaround: bool = True) -> None:
    """Enable float64 and (optionally) the XLA CPU scheduler workaround for this process."""
    if cpu_scheduler_workaround:
        flags = os.environ.get("XLA_FLAGS", "")
        if CPU_SCHEDULER_FLAG.split("=")[0] not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {CPU_SCHEDULER_FLAG}".strip()
    if x64:
        jax.config.update("jax_enable_x64", True)


def plain_warnings() -> None:
    """Print warnings as one plain line, ``warning: <message>``, without the category and the
    source path (for command-line tools, where an expected warning, such as a deliberately
    unresolved design flagged STEP_TOO_LONG in a comparison, is information, not a bug)."""
    import warnings

    def one_line(message, category, filename, lineno, line=None):
        return f"warning: {message}\n"

    warnings.formatwarning = one_line
