"""Test configuration: float64 everywhere and the XLA CPU scheduler workaround
(``jglocal.runtime``); the library itself never changes JAX config on import.

One XLA compilation cache for the whole session: a temporary directory (removed at exit) that
the test process and every script or CLI a test starts share through the environment, caching
every compilation (``min_compile_time 0``). Tests build many jitted closures of the same
computations, and the experiment scripts recompile what the tests already compiled; loading
the executable instead of compiling it again is the same code, sooner (measured on
``tests/test_tuning_experiments.py`` + ``tests/test_experiments.py``: 103 s -> 89 s). A cache
directory set by the caller (``JAX_COMPILATION_CACHE_DIR``) is used as it is and kept.
"""

import atexit
import os
import shutil
import tempfile

# One OpenBLAS thread (before numpy or JAX load it: jaxlib's CPU LAPACK kernels use scipy's
# OpenBLAS). On 2 cores, with a second test process beside this one, its threads spin against
# each other: a batched 16x4 CARE solve that takes 0.15 s alone took 20-44 s. Tests never time
# anything, so this changes no result, only the wait.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:  # before JAX is imported: it reads them once
    _CACHE = tempfile.mkdtemp(prefix="jglocal-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)

from jglocal import runtime  # noqa: E402

runtime.configure()

import jax  # noqa: E402

# Start the backend now, with its one CPU device: a CLI's main() that a test calls in this
# process (tune-gains splits the CPU per core by default, D18) then keeps this session's device
# count instead of fixing it for every test that runs after it in this worker.
jax.devices()
