"""tuning: automatic gain tuning for jglocal's hierarchical LQR (imports jglocal, never the
reverse). Pipeline: ``config -> parametrize -> scenarios -> objective -> train (optax) ->
evaluate -> report``; the ``tune-gains`` CLI is :mod:`tuning.cli`.
"""

from tuning.config import ConfigError, TunerConfig, load_config
from tuning.parametrize import TunableParams, WeightSpec, init_params, to_weights
from tuning.train import FitResult, Interrupted, TrainState, fit, make_step

__all__ = [
    "ConfigError",
    "TunerConfig",
    "load_config",
    "TunableParams",
    "WeightSpec",
    "init_params",
    "to_weights",
    "FitResult",
    "Interrupted",
    "TrainState",
    "fit",
    "make_step",
]
