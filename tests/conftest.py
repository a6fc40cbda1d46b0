"""Test configuration: float64 everywhere and the XLA CPU scheduler workaround
(``jglocal.runtime``); the library itself never changes JAX config on import."""

from jglocal import runtime

runtime.configure()
