"""Test configuration: float64 everywhere (the library never flips JAX config on import)."""

import jax

jax.config.update("jax_enable_x64", True)
