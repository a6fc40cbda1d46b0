"""tuning: automatic gain tuning for jglocal's hierarchical LQR (imports jglocal, never the
reverse).

Pipeline: ``config -> objectives.build (problem: nominal plant, parametrization, scenarios;
the objective picked by objective_kind) -> train.fit (optax) -> objective.evaluate (exact,
held-out) -> objective.report``; the ``tune-gains`` CLI (:mod:`tuning.cli`) is those calls in
a row. CONTRIBUTING.md follows one weight through every file.
"""

from tuning.config import ConfigError, TunerConfig, load_config
from tuning.objectives import Evaluation, Objective, Problem, build, build_problem
from tuning.parametrize import TunableParams, WeightSpec, init_params, to_weights
from tuning.train import FitResult, Interrupted, TrainState, fit, make_step, tuned_weights

__all__ = [
    "ConfigError",
    "TunerConfig",
    "load_config",
    "Objective",
    "Problem",
    "Evaluation",
    "build",
    "build_problem",
    "TunableParams",
    "WeightSpec",
    "init_params",
    "to_weights",
    "FitResult",
    "Interrupted",
    "TrainState",
    "fit",
    "make_step",
    "tuned_weights",
]
