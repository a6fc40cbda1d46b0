"""The one interface every tuning objective implements, and what all of them share.

A tuning objective is an :class:`Objective`: a NamedTuple of pure functions (in the way an
optax ``GradientTransformation`` is a pair of them) built once from a :class:`Problem`:

==============  ==========================================================================
``terms``       ``(params, scenario) -> terms``: design, simulate and score one scenario
                (vmap it over a batch); a NamedTuple with at least ``loss``
``loss``        ``(params, scenarios, bounds) -> (loss, (aux, values))``: the aggregated
                training loss over a batch (leading axis) with the requirements' penalty
                (``bounds [R]``, None: off), scalar summaries (a NamedTuple: the history
                columns) and the requirements' values ``[R]``
``progress``    ``row -> str``: the objective's part of the progress line, from a history row
``curves``      ``(column, label, scale)`` of the history drawn in ``loss.png``
``evaluate``    ``(result, say) -> Evaluation``: exact metrics on the held-out scenarios for
                the weight sets the objective compares (never surrogates)
``exact``       ``params -> (held-out values, nominal values)``: the exact requirement
                metrics of one more weight set (a candidate the verdict considers)
``report``      ``(out, result, evaluation) -> files``: ``gains.json``, tables and figures
==============  ==========================================================================

:func:`build_problem` makes what every objective needs, once: the nominal design plant, the
parametrization, the starting parameters and the training and held-out scenario batches. The
registry that maps ``objective_kind`` to an objective is :mod:`tuning.objectives`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jglocal import friction, regulation
from jglocal.friction import Scenario
from jglocal.params import Plant, Weights, design_plant, static_normal_load
from tuning.config import TunerConfig, initial_weights
from tuning.parametrize import TunableParams, WeightSpec, init_params
from tuning.requirements import no_regret_template
from tuning.scenarios import heldout_scenarios, shard_scenarios, training_scenarios

__all__ = ["Problem", "Objective", "Evaluation", "build_problem", "aggregate", "aggregate_of",
           "with_nominal_first", "split_nominal", "requirement_penalty", "evaluate_sets",
           "requirement_pair"]


class Problem(NamedTuple):
    """What a run derives from its config before any objective is involved (built once by
    :func:`build_problem` and passed on): the config, the nominal design plant, the weight
    parametrization, the starting parameters, the training scenarios (sharded over the
    visible devices), the held-out scenarios (another seed), the scenario that is the nominal
    plant itself (``with_scenario(nominal, nominal_scenario) == nominal``), the Sec. V
    references ``x* [N, 4]`` scaled to the robot (``[targets]``, D7), and the requirements
    (``[[requirements]]``; when none are given, the no-regret template of
    :func:`tuning.requirements.no_regret_template`, ``no_regret = True``)."""

    config: TunerConfig
    nominal: Plant
    spec: WeightSpec
    initial_params: TunableParams
    training: Scenario
    heldout: Scenario
    nominal_scenario: Scenario
    targets: Array
    requirements: tuple
    no_regret: bool


class Evaluation(NamedTuple):
    """Exact held-out evaluation: the weight sets compared (``{name: Weights}``, ``"tuned"``
    and ``"initial"`` among them), the per-scenario metrics of each (``results``), summary
    rows (``heldout_summary.json``), the text table, objective-specific records for
    ``gains.json`` (``extra``), the wall time (s), and for each weight set the exact
    requirement values ``(held-out {metric: [S, ...]}, nominal {metric: ...})``
    (``requirement_values``, what the verdict reads)."""

    weights: dict[str, Weights]
    results: dict[str, Any]
    rows: list[dict]
    table: str
    extra: dict
    seconds: float
    requirement_values: dict


class Objective(NamedTuple):
    """A tuning objective (module docstring). ``name`` is its ``objective_kind``;
    ``initial`` the starting weights of ``weights.init = "auto"``."""

    name: str
    problem: Problem
    terms: Callable[[TunableParams, Scenario], Any]
    loss: Callable[[TunableParams, Scenario], tuple[Array, Any]]
    aux_fields: tuple[str, ...]
    progress: Callable[[dict], str]
    curves: tuple[tuple[str, str, float], ...]
    evaluate: Callable[..., Evaluation]
    exact: Callable[[TunableParams], tuple[dict, dict]]
    report: Callable[..., tuple[str, ...]]
    #: XLA options for the tuner's compiled step (None: XLA's defaults).
    compiler_options: dict | None = None


def build_problem(cfg: TunerConfig, nominal: Plant | None = None, *,
                  default_init: str = "fig5") -> Problem:
    """The :class:`Problem` of ``cfg``: the design plant of ``[robot]`` on ``road.surface`` at
    ``road.slip`` (:func:`jglocal.params.design_plant`; the defaults give the D8 plant) unless
    ``nominal`` is given, and scenarios on ``road.surfaces``; ``default_init`` resolves
    ``weights.init = "auto"``."""
    if nominal is None:
        nominal = design_plant(cfg.robot.robot(), cfg.road.surface, cfg.road.slip)
    spec = WeightSpec(sharing=cfg.weights.sharing, q_form=cfg.weights.q_form,
                      num_wheels=nominal.num_wheels)
    F_N = static_normal_load(nominal.vehicle.m, nominal.num_wheels)
    road = cfg.road
    force = cfg.targets.force_N if cfg.targets.force_N > 0 else \
        cfg.targets.fraction * regulation.friction_limit(nominal, road.surface)
    reqs = cfg.requirements
    return Problem(
        config=cfg, nominal=nominal, spec=spec,
        initial_params=init_params(initial_weights(cfg, default_init), spec),
        training=shard_scenarios(training_scenarios(cfg.scenarios, cfg.seed, F_N, road.surfaces,
                                                    road.named)),
        heldout=heldout_scenarios(cfg.scenarios, cfg.seed, F_N, road.surfaces),
        nominal_scenario=friction.scenario(road.surface, F_N=F_N, lam0=road.slip),
        targets=regulation.targets(nominal.num_wheels, force, cfg.targets.slip),
        requirements=reqs if reqs else (no_regret_template(cfg.objective_kind)
                                        if cfg.no_regret else ()),
        no_regret=not reqs and cfg.no_regret,
    )


def with_nominal_first(problem: Problem, scenarios, xp=jnp):
    """``scenarios`` with ``problem.nominal_scenario`` prepended (leading axis), so one vmapped
    call scores the nominal plant too (``xp``: jax.numpy when traced, numpy when eager)."""
    return jax.tree_util.tree_map(lambda a, b: xp.concatenate([xp.asarray(a)[None],
                                                               xp.asarray(b)]),
                                  problem.nominal_scenario, scenarios)


#: On CPU, :func:`map_scenarios` scores a batch in chunks of at most this many scenarios.
#: The Section V objective's value-and-gradient at S = 1,024 keeps ``[S, 431, 4, 2]`` arrays
#: of every surrogate's time series (28 MB each, 1.3 GiB of XLA temporaries): far beyond the
#: caches, so its elementwise kernels ran at 5-20 ns per element. In chunks of 64: 1.24-1.38x
#: faster, 0.74 GiB (chunks of 32 and 128 a little slower; docs/design.md#D15 "Scenarios in
#: chunks").
SCENARIO_CHUNK = 64


def map_scenarios(fn: Callable, batch, chunk: int | None = None):
    """``jax.vmap(fn)(batch)`` (leading axis), on CPU computed in the fewest chunks of at most
    ``chunk`` (default :data:`SCENARIO_CHUNK`) scenarios, all of one size: a ``lax.map`` over
    chunks, each vmapped, the batch padded with copies of its first scenario, whose results
    are dropped. Each scenario's result is what ``vmap`` gives, up to rounding. Chunk ``j``
    holds the scenarios ``j, j + n, j + 2n, ...`` (``n`` chunks): a batch sharded in
    contiguous blocks over devices then puts a part of every chunk on each device. Elsewhere
    (GPU, which wants wide batches), and for batches of at most ``chunk``, it is ``vmap``."""
    chunk = SCENARIO_CHUNK if chunk is None else int(chunk)
    b = int(jax.tree_util.tree_leaves(batch)[0].shape[0])
    if b <= chunk or jax.default_backend() != "cpu":
        return jax.vmap(fn)(batch)
    n = -(-b // chunk)
    size = -(-b // n)
    pad = n * size - b

    def split(x):  # [b, ...] -> [n, size, ...], chunk j = members j, j + n, ...
        if pad:
            x = jnp.concatenate([x, jnp.repeat(x[:1], pad, axis=0)])
        return jnp.swapaxes(x.reshape((size, n) + x.shape[1:]), 0, 1)

    out = jax.lax.map(jax.vmap(fn), jax.tree_util.tree_map(split, batch))
    return jax.tree_util.tree_map(
        lambda y: jnp.swapaxes(y, 0, 1).reshape((n * size,) + y.shape[2:])[:b], out)


#: A scenario whose gradient has a norm above this, or is not finite, contributes no gradient
#: (D15). The norm is over log-sensitivities, ``x * dL/dx`` for every entry ``x`` it is given
#: (weights, gains; the estimator's rates are logs already), so it does not depend on the
#: weights' units or on how far tuning has moved them. Ordinary scenarios of the vehicle
#: objective stay below 1; a chaotic one (a wheel spinning on ice for half a second under the
#: estimated belief) reached 7e80.
GRADIENT_LIMIT = 1e6


@jax.custom_vjp
def gradient_guard(x, logs=None):
    """Identity on the pytree ``x``; on the way back, a cotangent whose log-sensitivity norm
    (``x * ct`` over ``x``, plus ``ct`` of the pytree ``logs``, already logarithms) exceeds
    :data:`GRADIENT_LIMIT` or is not finite is replaced by zeros. Applied per scenario (under
    ``vmap`` with the inputs batched), it drops the scenarios whose finite-horizon gradient
    carries no information, without touching the others or any loss value."""
    return x, logs


def _guard_fwd(x, logs):
    return (x, logs), x


def _guard_bwd(x, ct):
    ct_x, ct_logs = ct
    terms = [jnp.sum(jnp.square(a * c)) for a, c in zip(jax.tree_util.tree_leaves(x),
                                                        jax.tree_util.tree_leaves(ct_x),
                                                        strict=True)]
    terms += [jnp.sum(jnp.square(c)) for c in jax.tree_util.tree_leaves(ct_logs)]
    sq = sum(terms) if terms else jnp.zeros(())
    keep = jnp.isfinite(sq) & (sq <= GRADIENT_LIMIT ** 2)
    zero = partial(jax.tree_util.tree_map, lambda leaf: jnp.where(keep, leaf, 0.0))
    return zero(ct_x), zero(ct_logs)


gradient_guard.defvjp(_guard_fwd, _guard_bwd)


def per_scenario(tree, count: int):
    """``tree`` broadcast to a leading axis of ``count`` (so that ``vmap`` hands each scenario
    its own copy, and :func:`gradient_guard` sees each scenario's cotangent)."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (count, *jnp.shape(a))), tree)


def split_nominal(tree):
    """``(rest, nominal)`` of a batched result whose first entry is the nominal scenario."""
    return (jax.tree_util.tree_map(lambda a: a[1:], tree),
            jax.tree_util.tree_map(lambda a: a[0], tree))


def requirement_penalty(problem: Problem, batch_values: dict, nominal_values: dict, bounds):
    """``(hard, soft, values)``: :func:`tuning.requirements.penalty` of the problem's
    requirements on per-scenario and nominal values; ``bounds`` None or empty: every goal off
    (the no-regret bounds are not measured yet)."""
    from tuning import requirements as req

    values = req.values_of(problem.requirements, batch_values, nominal_values, jnp)
    if bounds is None or jnp.shape(bounds)[0] == 0:
        bounds = jnp.full((len(problem.requirements),), jnp.inf)
    hard, soft = req.penalty(problem.requirements, values, bounds,
                             problem.config.objective.penalty_weight)
    return hard, soft, values


def evaluate_sets(weights: dict, one) -> dict:
    """``{name: one(w)}`` for the named weight sets (any pytrees), computing ``one`` once per
    distinct set (the default start *is* the paper's Fig. 5 weights, and a fallback may be the
    start); sets of different structure are distinct."""
    import numpy as np

    done, out = [], {}
    for name, w in weights.items():
        leaves, structure = jax.tree_util.tree_flatten(w)
        leaves = [np.asarray(x) for x in leaves]
        for other, other_structure, value in done:
            if structure == other_structure and all(
                    a.shape == b.shape and np.array_equal(a, b)
                    for a, b in zip(leaves, other, strict=True)):
                out[name] = value
                break
        else:
            out[name] = one(w)
            done.append((leaves, structure, out[name]))
    return out


def requirement_pair(exact_values, held, nominal) -> tuple[dict, dict]:
    """``(held-out {metric: [S, ...]}, nominal {metric: value})`` of the exact results ``held``
    and ``nominal`` (a batch of one) by the objective's ``exact_values`` function."""
    return exact_values(held), {k: v[0] for k, v in exact_values(nominal).items()}


def aggregate(losses: Array, how: str, *, alpha: float = 0.8, temperature: float = 0.5) -> Array:
    """Aggregate per-scenario ``losses: [S]`` (docs/design.md#D15): ``"mean"``, ``"worst"``
    (soft max ``tau log mean exp(L / tau)``, exact as the temperature goes to 0) or ``"cvar"``
    (mean of the ``ceil((1 - alpha) S)`` largest)."""
    S = losses.shape[0]
    if how == "mean":
        return jnp.mean(losses)
    if how == "worst":
        return temperature * (jax.nn.logsumexp(losses / temperature) - math.log(S))
    if how == "cvar":
        # The tolerance keeps exact multiples exact: (1 - 0.7) * 10 = 3.0000000000000004.
        k = max(1, math.ceil((1.0 - alpha) * S - 1e-9))
        return jnp.mean(jnp.sort(losses)[S - k:])
    raise ValueError(f"unknown aggregate {how!r}; expected 'mean', 'worst' or 'cvar'")


def aggregate_of(cfg: TunerConfig, losses: Array) -> Array:
    """:func:`aggregate` as ``cfg.objective`` configures it."""
    o = cfg.objective
    return aggregate(losses, o.aggregate, alpha=o.cvar_alpha, temperature=o.worst_temperature)
