"""Everything a tuning run reads and writes on disk, in one place.

* atomic writes (:func:`atomic_write_text`, :func:`atomic_write_bytes`): a temporary file in
  the same directory, fsync, then ``os.replace``, so a reader (or a run that crashes half-way)
  sees the old file or the new one, whole, never a torn one;
* the checkpoint ``checkpoint.npz`` (:func:`save_checkpoint`, :func:`load_checkpoint`,
  :func:`read_checkpoint_config`): the optimizer state's leaves, the best parameters and a JSON
  metadata record (best loss, plateau counter, history, the config as TOML, versions);
* ``history.csv`` (:func:`write_history`) and the version record (:func:`versions`) that every
  output carries.
"""

from __future__ import annotations

import io
import json
import os
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["CHECKPOINT", "atomic_write_bytes", "atomic_write_text", "save_checkpoint",
           "load_checkpoint", "read_checkpoint_config", "write_history", "versions"]

CHECKPOINT = "checkpoint.npz"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a reader sees the old or the new file, whole)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates 0600 files; give outputs the usual umask-based permissions.
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    atomic_write_bytes(Path(path), text.encode())


def save_checkpoint(directory: Path, state, best_params, meta: dict) -> Path:
    """Atomically write ``directory/checkpoint.npz``: the leaves of ``state`` (a
    :class:`tuning.train.TrainState`), of ``best_params`` and the JSON record ``meta``."""
    arrays = {f"state_{k}": np.asarray(x) for k, x in
              enumerate(jax.tree_util.tree_leaves(state))}
    arrays.update({f"best_{k}": np.asarray(x) for k, x in
                   enumerate(jax.tree_util.tree_leaves(best_params))})
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    path = Path(directory) / CHECKPOINT
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(directory: Path, like_state, like_params):
    """Restore ``(state, best_params, meta)`` saved by :func:`save_checkpoint`; ``like_*`` give
    the tree structures and dtypes."""
    path = Path(directory) / CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint to resume from: {path}")
    with np.load(path) as data:
        meta = json.loads(bytes(data["meta"]).decode())
        s_leaves, s_def = jax.tree_util.tree_flatten(like_state)
        b_leaves, b_def = jax.tree_util.tree_flatten(like_params)
        state = jax.tree_util.tree_unflatten(
            s_def, [jnp.asarray(data[f"state_{k}"], dtype=jnp.asarray(x).dtype)
                    for k, x in enumerate(s_leaves)])
        best = jax.tree_util.tree_unflatten(
            b_def, [jnp.asarray(data[f"best_{k}"]) for k in range(len(b_leaves))])
    return state, best, meta


def read_checkpoint_config(directory: Path):
    """The :class:`tuning.config.TunerConfig` a checkpoint was written with (resume uses it)."""
    import tomllib

    from tuning.config import config_from_dict

    path = Path(directory) / CHECKPOINT
    if not path.exists() and (Path(directory) / "start0" / CHECKPOINT).exists():
        path = Path(directory) / "start0" / CHECKPOINT  # a multi-start run
    with np.load(path) as data:
        meta = json.loads(bytes(data["meta"]).decode())
    return config_from_dict(tomllib.loads(meta["config_toml"]))


def write_history(path: Path, history: list[dict], fields: tuple[str, ...] = ()) -> None:
    """``history.csv`` (one row per step; columns: the rows' keys, or ``fields`` when there
    are no rows yet), written atomically."""
    fields = list(history[0]) if history else list(fields)
    lines = [",".join(fields)]
    for row in history:
        lines.append(",".join(str(row[f]) for f in fields))
    atomic_write_text(path, "\n".join(lines) + "\n")


def versions() -> dict:
    """Versions of the packages a result depends on (recorded in every output)."""
    import matplotlib
    import optax

    import jglocal

    return {"jglocal": jglocal.__version__, "jax": jax.__version__, "numpy": np.__version__,
            "optax": optax.__version__, "matplotlib": matplotlib.__version__,
            "python": sys.version.split()[0]}
