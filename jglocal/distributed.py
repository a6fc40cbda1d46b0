"""Several processes or hosts as one JAX program (``jax.distributed``, multi-controller):
joining the cluster, the global scenario mesh, and getting results back to the host
(docs/design.md#D18).

Process set-up like :mod:`jglocal.runtime`: entry points call :func:`join` (after
:func:`jglocal.runtime.configure`, before the first JAX computation); nothing here runs on
import, and no library function depends on whether a cluster was joined.

Where the settings come from (each on its own; the first found wins):

* coordinator: ``--coordinator HOST:PORT``, else ``JAX_COORDINATOR_ADDRESS`` (which JAX also
  reads itself), else the cluster launcher's (SLURM, Open MPI: JAX's own detection);
* process count: ``--num-processes N``, else ``JAX_NUM_PROCESSES`` (read by jglocal, not by
  JAX), else the launcher's;
* process id: ``--process-id K``, else ``JAX_PROCESS_ID`` (read by jglocal), else the
  launcher's.

A cluster is joined when any of the three is given, or when a SLURM job step or an Open MPI
launch has more than one task (``SLURM_STEP_NUM_TASKS``, ``OMPI_COMM_WORLD_SIZE``); a
one-task job, and a plain run, stay single-process (JAX would otherwise restrict a one-task
SLURM GPU job to one GPU). On CPU the collectives are gloo's
(``jax_cpu_collectives_implementation``).

Every process runs the same program on the same inputs (the scenarios are drawn from a seed
on each): :func:`place` turns a host value that every process holds into a global array
sharded over :func:`scenario_mesh` (every device of every process), :func:`to_host` brings a
global array back whole to every process (a collective: every process calls it at the same
point), :func:`shard_batched` and :func:`map_sharded` map a batched function over chunks of a
host batch on the global mesh (each device its own scenarios), and :func:`is_main` says
which process writes the outputs.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Callable, Mapping
from typing import NamedTuple

import jax
import numpy as np

__all__ = ["ClusterSettings", "ClusterError", "resolve", "join", "add_arguments",
           "join_from_args", "is_main", "process_prefix", "scenario_mesh", "place", "replicate",
           "to_host",
           "shard_batched", "compile_sharded", "map_sharded"]

AXIS = "scenarios"
#: Environment variables read by jglocal (JAX reads JAX_COORDINATOR_ADDRESS itself).
ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
       "process_id": "JAX_PROCESS_ID"}
#: Launchers whose task count says "more than one process" (JAX detects the rest).
LAUNCHER_TASKS = ("SLURM_STEP_NUM_TASKS", "OMPI_COMM_WORLD_SIZE")
FLAGS = {"coordinator": "--coordinator", "num_processes": "--num-processes",
         "process_id": "--process-id"}


class ClusterError(ValueError):
    """A cluster setting that cannot work; the message names the setting and where it came
    from."""


class ClusterSettings(NamedTuple):
    """The resolved settings; ``None`` where JAX's cluster detection supplies the value.
    ``sources`` says where each value came from (``"--process-id"``, ``"JAX_PROCESS_ID"``)."""

    coordinator: str | None
    num_processes: int | None
    process_id: int | None
    sources: dict


_HOST_PORT = re.compile(r"^(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[A-Za-z0-9_.\-]+)):"
                        r"(?P<port>[0-9]+)$")


def _check_address(value: str, where: str) -> str:
    m = _HOST_PORT.match(value.strip())
    if m is None:
        raise ClusterError(f"{where} = {value!r} is not HOST:PORT (e.g. 10.0.0.1:1234, "
                           "node01:1234 or [fe80::1]:1234)")
    port = int(m.group("port"))
    if not 1 <= port <= 65535:
        raise ClusterError(f"{where} = {value!r}: port {port} is not in 1..65535")
    return value.strip()


def _int(value, where: str) -> int:
    try:
        number = int(str(value).strip())
    except ValueError:
        raise ClusterError(f"{where} = {value!r} is not an integer") from None
    return number


def resolve(coordinator: str | None = None, num_processes: int | None = None,
            process_id: int | None = None, *,
            environ: Mapping[str, str] | None = None) -> ClusterSettings | None:
    """The cluster settings of the arguments (flags) and ``environ`` (default ``os.environ``),
    validated, or ``None`` when no cluster is asked for (module docstring); raises
    :class:`ClusterError` naming the bad setting. Pure: reads nothing else, joins nothing."""
    env = os.environ if environ is None else environ
    given = {"coordinator": coordinator, "num_processes": num_processes,
             "process_id": process_id}
    values, sources = {}, {}
    for key, value in given.items():
        if value is not None:
            values[key], sources[key] = value, FLAGS[key]
        elif env.get(ENV[key], "").strip():
            values[key], sources[key] = env[ENV[key]], ENV[key]
    launcher = [v for v in LAUNCHER_TASKS if env.get(v, "").strip()]
    tasks = {v: _int(env[v], v) for v in launcher}
    if not values and not any(n > 1 for n in tasks.values()):
        return None
    where = {k: f"{sources[k]}" for k in values}
    if "coordinator" in values:
        values["coordinator"] = _check_address(str(values["coordinator"]), where["coordinator"])
    for key in ("num_processes", "process_id"):
        if key in values:
            values[key] = _int(values[key], where[key])
    n, k = values.get("num_processes"), values.get("process_id")
    if n is not None and n < 1:
        raise ClusterError(f"{where['num_processes']} = {n}: the number of processes must be "
                           ">= 1")
    if k is not None and k < 0:
        raise ClusterError(f"{where['process_id']} = {k}: the process id must be >= 0")
    if n is not None and k is not None and k >= n:
        raise ClusterError(f"{where['process_id']} = {k} is not below {where['num_processes']}"
                           f" = {n}: process ids run from 0 to {n - 1}")
    if not launcher:  # no launcher to fill in what is missing: all three are needed
        missing = [k for k in given if k not in values]
        if missing:
            names = ", ".join(f"{FLAGS[m]} (or {ENV[m]})" for m in missing)
            raise ClusterError(f"joining a cluster needs {names} as well: "
                               f"{', '.join(f'{where[x]}' for x in values)} given, and no SLURM "
                               "or Open MPI launch to take the rest from")
    return ClusterSettings(values.get("coordinator"), n, k, sources)


def join(coordinator: str | None = None, num_processes: int | None = None,
         process_id: int | None = None, *, timeout_s: int = 300,
         environ: Mapping[str, str] | None = None) -> ClusterSettings | None:
    """Join the cluster that the arguments and the environment describe (:func:`resolve`);
    no cluster asked for: nothing happens and ``None`` comes back. Sets gloo CPU collectives
    first. Call it once per process, after :func:`jglocal.runtime.configure` and before the
    first JAX computation; ``timeout_s``: how long to wait for the other processes."""
    settings = resolve(coordinator, num_processes, process_id, environ=environ)
    if settings is None:
        return None
    if jax.distributed.is_initialized():
        return settings  # joined already (an entry point called from another)
    from jax._src import xla_bridge

    if xla_bridge.backends_are_initialized():
        raise ClusterError("a cluster must be joined before the first JAX computation (call "
                           "jglocal.distributed.join right after jglocal.runtime.configure)")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=settings.coordinator,
                               num_processes=settings.num_processes,
                               process_id=settings.process_id,
                               initialization_timeout=int(timeout_s))
    return settings


def add_arguments(parser) -> None:
    """The cluster flags (``--coordinator``, ``--num-processes``, ``--process-id``) on an
    argparse parser, in their own group."""
    g = parser.add_argument_group(
        "cluster (jax.distributed; default: the JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, "
        "JAX_PROCESS_ID environment or a SLURM / Open MPI launch; none: one process)")
    g.add_argument("--coordinator", metavar="HOST:PORT",
                   help="address of process 0's coordinator service")
    g.add_argument("--num-processes", type=int, metavar="N", help="processes in the cluster")
    g.add_argument("--process-id", type=int, metavar="K", help="this process, 0 .. N-1")


def join_from_args(args, **kwargs) -> ClusterSettings | None:
    """:func:`join` with the flags of :func:`add_arguments`."""
    return join(args.coordinator, args.num_processes, args.process_id, **kwargs)


def is_main() -> bool:
    """Whether this process writes the outputs (process 0; always true on one process)."""
    return jax.process_index() == 0


def process_prefix() -> str:
    """``"[process K/N] "`` on a cluster, ``""`` on one process (for per-process messages)."""
    n = jax.process_count()
    return f"[process {jax.process_index()}/{n}] " if n > 1 else ""


def scenario_mesh(devices=None) -> jax.sharding.Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process), axis
    ``"scenarios"``."""
    devices = jax.devices() if devices is None else devices
    return jax.sharding.Mesh(np.asarray(devices), (AXIS,))


def place(tree, mesh: jax.sharding.Mesh):
    """Global arrays of a host pytree that every process holds whole: leading axis sharded over
    ``mesh`` (its size must divide it), each process filling only its own devices' shards.
    Unlike ``jax.device_put``, this never moves data between processes."""
    return _global(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(AXIS)))


def replicate(tree, mesh: jax.sharding.Mesh):
    """Global arrays of a host pytree that every process holds whole, replicated on every
    device of ``mesh``: the placement a jitted step gives the values it returns unsharded (the
    tuner's parameters and optimizer state), so that its first call compiles the same program
    as every later one."""
    return _global(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


def _global(tree, sharding):
    """Each leaf of a host pytree as a global array with ``sharding``, every process filling
    its own devices' parts from its own copy."""
    def one(leaf):
        host = np.asarray(leaf)
        return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])

    return jax.tree_util.tree_map(one, tree)


def to_host(tree):
    """numpy copies of a pytree's arrays on every process: a global array that this process
    does not hold whole is gathered from the others (``process_allgather``: a collective, so
    every process must call this at the same point); anything else is read locally."""
    from jax.experimental import multihost_utils

    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable \
                and not x.is_fully_replicated:
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree_util.tree_map(one, tree)


def shard_batched(fn: Callable, num_batched: int, num_shared: int = 0,
                  mesh: jax.sharding.Mesh | None = None, compiler_options: dict | None = None):
    """``jit(shard_map(fn))`` on ``mesh`` (default :func:`scenario_mesh`): ``fn``'s first
    ``num_batched`` arguments (pytrees, batched along their leading axis) are split over the
    mesh, the ``num_shared`` after them replicated, and its outputs split again. Each device
    runs ``fn`` on its own block of the batch (a vmapped function: only its own scenarios, no
    communication); what :func:`map_sharded` runs. The replication checker is off
    (``check_vma=False``): a ``lax.scan`` that starts from a shared initial state and carries a
    per-scenario one would fail it, and ``fn`` is per-scenario by contract.
    ``compiler_options``: XLA options the program is compiled with."""
    from jax.sharding import PartitionSpec

    mesh = scenario_mesh() if mesh is None else mesh
    split = PartitionSpec(AXIS)
    return jax.jit(jax.shard_map(fn, mesh=mesh,
                                 in_specs=(split,) * num_batched + (PartitionSpec(),) * num_shared,
                                 out_specs=split, check_vma=False),
                   compiler_options=compiler_options)


def _chunk_size(total: int, chunk: int, mesh) -> int:
    size = mesh.devices.size
    return size * math.ceil(min(int(chunk), total) / size)


def _chunks(batch, total: int, step: int):
    """``(n, part)`` for each chunk of the host ``batch`` (a tuple of pytrees, ``None`` kept):
    ``n`` real entries, the part padded to ``step`` with copies of its first entry."""
    for start in range(0, total, step):
        n = min(step, total - start)

        def cut(a, start=start, n=n):
            a = np.asarray(a)[start:start + n]
            return a if n == step else np.concatenate([a, np.repeat(a[:1], step - n, axis=0)])

        yield n, tuple(None if b is None else jax.tree_util.tree_map(cut, b) for b in batch)


def _total(batch) -> int:
    return int(np.shape(jax.tree_util.tree_leaves(batch)[0])[0])


def compile_sharded(mapped, batch: tuple, shared: tuple = (), *, chunk: int,
                    mesh: jax.sharding.Mesh | None = None) -> float:
    """Compile ``mapped`` (:func:`shard_batched`) for the chunks :func:`map_sharded` will run,
    ahead of time; the seconds it took (the later calls reuse the executable)."""
    import time

    mesh = scenario_mesh() if mesh is None else mesh
    total = _total(batch)
    _, part = next(_chunks(batch, total, _chunk_size(total, chunk, mesh)))
    t0 = time.perf_counter()
    mapped.lower(*(None if b is None else place(b, mesh) for b in part), *shared).compile()
    return time.perf_counter() - t0


def map_sharded(mapped, batch: tuple, shared: tuple = (), *, chunk: int,
                mesh: jax.sharding.Mesh | None = None,
                progress: Callable[[int, int], None] | None = None):
    """``mapped`` (:func:`shard_batched` of a function batched over the leading axis of its
    ``batch`` arguments, e.g. a vmap) on a host ``batch`` (a tuple of pytrees that every
    process holds whole; ``None`` entries passed through) with the replicated ``shared``
    arguments after them, in chunks of ``chunk`` rounded up to a multiple of the mesh's
    devices (default :func:`scenario_mesh`: every device of every process). The last chunk is
    padded with copies of its first entry (one compiled shape) and the padding dropped.
    Returns the output tree, numpy, concatenated, on every process (every process must call
    it: the results are gathered). ``progress(done, total)`` after each chunk."""
    mesh = scenario_mesh() if mesh is None else mesh
    total = _total(batch)
    parts, done = [], 0
    for n, part in _chunks(batch, total, _chunk_size(total, chunk, mesh)):
        out = to_host(mapped(*(None if b is None else place(b, mesh) for b in part), *shared))
        parts.append(jax.tree_util.tree_map(lambda a, n=n: a[:n], out))
        done += n
        if progress is not None:
            progress(done, total)
    return jax.tree_util.tree_map(lambda *a: np.concatenate(a), *parts)
