"""Helpers that shape what XLA's CPU compiler emits, without changing any value.

XLA on CPU fuses an elementwise producer into each of its consumers and recomputes it there;
for a long chain with many consumers that multiplies the work (docs/design.md#D13 "XLA CPU
recomputes fused producers", D14 "The upper layer's command, computed once"). An
optimization barrier does not stop it (it is removed before fusion); the result of a
conditional is a buffer of its own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

__all__ = ["materialize"]


def materialize(tree, unknown: Array):
    """``tree`` (float leaves), computed once into buffers of its own: the result of a
    ``lax.cond`` whose predicate, ``unknown`` is NaN, the compiler cannot decide, and whose
    branches both return ``tree`` (the first multiplied by 1, only so that the branches
    differ). ``unknown`` must be a scalar that is not a compile-time constant; under ``vmap``
    it must not be batched (else the conditional becomes a select, and fuses like any
    elementwise operation: the values are the same, only the saving is lost)."""
    return jax.lax.cond(jnp.isnan(unknown), lambda y: jax.tree.map(lambda a: a * 1.0, y),
                        lambda y: y, tree)
