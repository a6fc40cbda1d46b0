"""Tuning objectives and the registry that picks one by ``objective_kind``.

Each objective module (:mod:`tuning.objectives.section5`, :mod:`tuning.objectives.vehicle`)
defines ``NAME``, ``INITIAL`` (its ``weights.init = "auto"`` starting weights) and
``build(problem) -> Objective`` (the interface: :mod:`tuning.objectives.base`). This module is
the only place that maps a config's ``objective_kind`` to one of them.
"""

from __future__ import annotations

from tuning.objectives import section5, vehicle
from tuning.objectives.base import (
    Evaluation,
    Objective,
    Problem,
    aggregate,
    aggregate_of,
    build_problem,
)

__all__ = ["REGISTRY", "names", "build", "initial_weights", "Objective", "Problem",
           "Evaluation", "build_problem", "aggregate", "aggregate_of"]

#: ``objective_kind -> module`` (each module has NAME, INITIAL, build).
REGISTRY = {m.NAME: m for m in (section5, vehicle)}


def names() -> tuple[str, ...]:
    """The known ``objective_kind`` values."""
    return tuple(REGISTRY)


def _kind(cfg):
    try:
        return REGISTRY[cfg.objective_kind]
    except KeyError:
        raise ValueError(f"unknown objective_kind {cfg.objective_kind!r}; known: "
                         f"{list(REGISTRY)}") from None


def initial_weights(cfg):
    """The starting weights of ``cfg`` (``weights.init = "auto"``: the objective's own)."""
    from tuning import config

    return config.initial_weights(cfg, _kind(cfg).INITIAL)


def build(cfg, nominal=None) -> Objective:
    """The objective ``cfg.objective_kind`` on the :class:`Problem` of ``cfg`` (built once
    here: nominal plant, parametrization, start, training and held-out scenarios)."""
    kind = _kind(cfg)
    return kind.build(build_problem(cfg, nominal, default_init=kind.INITIAL))
