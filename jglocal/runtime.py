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

``configure(cpu_devices=...)`` splits the CPU into several JAX devices itself, before the
backend starts: ``"auto"`` one per usable core (:func:`auto_cpu_devices`; a count the user
asked for in ``XLA_FLAGS`` or ``jax_num_cpu_devices`` is kept), an integer that many. A
program sharded over them (the tuner's scenario batch) then runs one part per core:
docs/design.md#D18 "One CPU device per core" has the measurements. ``tune-gains`` does it by
default (``--cpu-devices``); library code never does it on import, and without the argument
:func:`configure` leaves the device count alone.

``configure(compile_cache=DIR)`` keeps XLA's compiled programs in ``DIR`` (JAX's persistent
compilation cache), so that a second run of the same computation loads them instead of
compiling again; :func:`default_compile_cache` is where ``tune-gains`` keeps them. A cache
directory the user set for JAX (``JAX_COMPILATION_CACHE_DIR``, ``jax_compilation_cache_dir``)
is used as it is.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path

import jax

__all__ = ["configure", "plain_warnings", "CPU_SCHEDULER_FLAG", "CPU_POOL_ENV",
           "cpu_devices_requested", "auto_cpu_devices", "parse_cpu_devices", "COMPILE_CACHE_ENV",
           "default_compile_cache", "jaxlib_release"]

CPU_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
#: The XLA CPU client's intra-op thread pool size, read when the CPU backend starts.
CPU_POOL_ENV = "PJRT_NPROC"
_FORCE_DEVICES = "--xla_force_host_platform_device_count="


def jaxlib_release(version: str | None = None) -> tuple[int, ...]:
    """The installed jaxlib's release as integers, ``(0, 10, 2)`` for ``"0.10.2"`` (a suffix
    such as ``.dev20260101`` or ``rc1`` ends the tuple). The library reads it where it depends
    on the XLA it runs with (``closed_loop.COMPILER_OPTIONS``); reading it starts no backend."""
    if version is None:
        import jaxlib

        version = jaxlib.__version__
    head = re.match(r"\d+(\.\d+)*", version)
    return tuple(int(p) for p in head.group().split(".")) if head else ()


def _usable_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def cpu_devices_requested(xla_flags: str | None = None) -> int:
    """The number of CPU devices the CPU backend will create in this process:
    ``jax_num_cpu_devices`` when it is set (JAX passes it to the CPU client, which then ignores
    the flag), else ``--xla_force_host_platform_device_count`` in ``xla_flags`` (default:
    ``XLA_FLAGS``), else 1."""
    configured = int(getattr(jax.config, "jax_num_cpu_devices", -1))
    if configured >= 1:
        return configured
    flags = os.environ.get("XLA_FLAGS", "") if xla_flags is None else xla_flags
    count = 1
    for flag in flags.split():
        if flag.startswith(_FORCE_DEVICES):
            try:
                count = int(flag[len(_FORCE_DEVICES):])
            except ValueError:
                pass  # XLA reports a malformed flag itself
    return max(count, 1)


def auto_cpu_devices() -> int:
    """What ``cpu_devices="auto"`` asks for: the count already requested when it is more than
    one (``XLA_FLAGS`` or ``jax_num_cpu_devices``: the user's choice wins), else one device
    per usable core."""
    requested = cpu_devices_requested()
    return requested if requested > 1 else _usable_cores()


def parse_cpu_devices(text: str) -> int | str:
    """``"auto"`` or a positive integer, from a command-line value; ``ValueError`` otherwise."""
    if text == "auto":
        return text
    try:
        count = int(text)
    except ValueError:
        count = 0
    if count < 1:
        raise ValueError(f"cpu devices must be 'auto' or a positive integer, got {text!r}")
    return count


def _set_cpu_devices(cpu_devices: int | str) -> None:
    wanted = auto_cpu_devices() if cpu_devices == "auto" else cpu_devices
    if isinstance(wanted, bool) or not isinstance(wanted, int) or wanted < 1:
        raise ValueError(f"configure: cpu_devices must be 'auto' or a positive integer, got "
                         f"{cpu_devices!r}")
    try:
        jax.config.update("jax_num_cpu_devices", wanted)
    except RuntimeError:  # the backend has started: its device count is fixed
        if cpu_devices == "auto":
            return  # e.g. a CLI's main() called from a running session: keep what it has
        have = len(jax.devices("cpu"))
        if have != wanted:
            raise RuntimeError(
                f"configure: cpu_devices = {wanted} asked for after JAX's CPU backend started "
                f"with {have} device(s); set it before the first JAX computation") from None


#: Where ``tune-gains`` keeps compiled programs: a directory, or ``off``.
COMPILE_CACHE_ENV = "JGLOCAL_COMPILE_CACHE"


def default_compile_cache(choice: str | None = None) -> Path | None:
    """The compile cache directory for ``choice`` (a directory, or ``off``: none); without
    one, ``$JGLOCAL_COMPILE_CACHE`` (the same forms), else ``$XDG_CACHE_HOME/jglocal/xla``,
    else ``~/.cache/jglocal/xla``."""
    chosen = (os.environ.get(COMPILE_CACHE_ENV, "") if choice is None else choice).strip()
    if chosen:
        return None if chosen.lower() == "off" else Path(chosen).expanduser()
    base = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(base) if base else Path.home() / ".cache") / "jglocal" / "xla"


def _use_compile_cache(path) -> None:
    if os.environ.get("JAX_COMPILATION_CACHE_DIR") or jax.config.jax_compilation_cache_dir:
        return  # the user's cache, as it is
    path = Path(path).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        warnings.warn(f"compile cache {path} is not usable ({err}); compiling without it",
                      stacklevel=3)
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)


def configure(*, x64: bool = True, cpu_scheduler_workaround: bool = True,
              cpu_devices: int | str | None = None, compile_cache=None) -> None:
    """Enable float64 and (optionally) the XLA CPU workarounds for this process: the scheduler
    flag, and with several CPU devices a pool wide enough for them (module docstring).
    ``cpu_devices``: ``None`` leaves the CPU device count alone; ``"auto"`` (one per usable
    core unless the user asked for a count) or an integer sets it before the backend starts
    (``"auto"`` after that is a no-op; an integer that differs from the running backend's is a
    ``RuntimeError``). ``compile_cache``: a directory for JAX's persistent compilation cache
    (created if need be; ``None``: no cache unless the user set one for JAX)."""
    if cpu_devices is not None:
        _set_cpu_devices(cpu_devices)
    if compile_cache is not None:
        _use_compile_cache(compile_cache)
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
