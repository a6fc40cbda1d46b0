"""Process set-up for entry points (scripts, the CLI, tests, notebooks); never run on import.

:func:`configure` turns on float64 (the design needs it: D13) and, on CPU, a
workaround for an XLA CPU scheduler deadlock: with jax 0.10.2 a vmapped batch of designs and
rollouts (LU solves inside ``expm`` and the Riccati iterations, then ``lax.scan``) can hang
forever under the concurrency-optimized scheduler (seen here on 256 scenarios, reproducibly;
D13 reports the same for vmap(grad) through QR). The flag
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` avoids it at no measurable cost.
XLA reads its flags when the first backend starts, so call :func:`configure` before the first
JAX computation.

With several CPU devices in one process (``--xla_force_host_platform_device_count=N`` in
``XLA_FLAGS`` or ``jax_num_cpu_devices = N``, as the multi-process test and a user splitting
the CPU per core do), :func:`configure` also widens the XLA CPU client's intra-op thread pool
to the usable cores plus N threads (the environment variable ``PJRT_NPROC``, unless it is set
already): jaxlib 0.10.2's batched LAPACK kernels (LU, Cholesky, eigenvalue and Hessenberg
decompositions) split a large batch into tasks on that pool and wait for them from a pool
thread, so N devices running such kernels at once on a pool of N threads wait for each other
forever (docs/design.md#D18: a Monte Carlo of 512 scenarios over 2 devices of a 2-core
machine hung every time; with a pool of 4 it ran in 16.5 s).
"""

from __future__ import annotations

import os

import jax

__all__ = ["configure", "plain_warnings", "CPU_SCHEDULER_FLAG", "CPU_POOL_ENV",
           "cpu_devices_requested"]

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
#: The XLA CPU client's intra-op thread pool size, read when the CPU backend starts.
CPU_POOL_ENV = "PJRT_NPROC"
_FORCE_DEVICES = "--xla_force_host_platform_device_count="


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_devices_requested(xla_flags: str | None = None) -> int:
    """The number of CPU devices the CPU backend will create in this process: the larger of
    ``--xla_force_host_platform_device_count`` in ``xla_flags`` (default: ``XLA_FLAGS``) and
    ``jax_num_cpu_devices`` (1 when neither asks for more)."""
    flags = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    count = 1
    for flag in flags.split():
        if flag.startswith(_FORCE_DEVICES):
            try:
                count = int(flag[len(_FORCE_DEVICES):])
            except ValueError:
                pass  # XLA reports a malformed flag itself
    return max(count, int(getattr(jax.config, "jax_num_cpu_devices", -1)), 1)


def configure(*, x64: bool = True, cpu_scheduler_workaround: bool = True) -> None:
    """Enable float64 and (optionally) the XLA CPU workarounds for this process: the scheduler
    flag, and with several CPU devices a pool wide enough for them (module docstring)."""
    if cpu_scheduler_workaround:
        flags = os.environ.get("XLA_FLAGS", "")
        if CPU_SCHEDULER_FLAG.split("=")[0] not in flags:
            os.environ["XLA_FLAGS"] = f"{flags} {CPU_SCHEDULER_FLAG}".strip()
        devices = cpu_devices_requested()
        if devices > 1 and not os.environ.get(CPU_POOL_ENV):
            os.environ[CPU_POOL_ENV] = str(_usable_cores() + devices)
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
