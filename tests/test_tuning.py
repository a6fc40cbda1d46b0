"""Tests of the tuner (``tuning/``): the weight parametrization, the scenario distributions, the
objective's aggregations and gradients, the jitted training step (compiles once, loss falls,
non-finite steps skipped), an inverse problem, and sharding over several devices.

Compilation dominates the cost (seconds per new function or shape), so the compiled step, the
per-scenario terms and the objective's value-and-gradient are module fixtures, shared by the
tests that need them. Sizes are tiny (4 training scenarios, the quick Sec. V grid).
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from fractions import Fraction

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

import jglocal
from jglocal import friction, runtime
from jglocal import regulation as reg
from jglocal.params import GRAVITY, static_normal_load, with_scenario
from tuning import objectives, train
from tuning.config import (
    DEFAULT_SURFACES,
    ObjectiveConfig,
    OptimizerConfig,
    ScenarioConfig,
    TunerConfig,
)
from tuning.objectives import aggregate
from tuning.objectives.section5 import scenario_terms, section5_loss
from tuning.parametrize import TunableParams, WeightSpec, init_params, param_names, to_weights
from tuning.scenarios import (
    heldout_scenarios,
    named_batch,
    sample_scenarios,
    training_scenarios,
)

AGGREGATES = ("mean", "worst", "cvar")
#: The small problem most tests share: default objective and optimizer, 4 scenarios, 20 steps.
SMALL = TunerConfig(steps=20, scenarios=ScenarioConfig(count=4, heldout=8),
                    objective=ObjectiveConfig(grid="quick"))


def leaves(tree) -> list[np.ndarray]:
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def assert_trees_equal(a, b) -> None:
    for x, y in zip(leaves(a), leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def nominal():
    return jglocal.default_plant()


def static_load(plant) -> float:
    return static_normal_load(plant.vehicle.m, plant.num_wheels)


@pytest.fixture(scope="module")
def section5_objective():
    """The section5 :class:`tuning.objectives.Objective` of :data:`SMALL`."""
    return objectives.build(SMALL)


@pytest.fixture(scope="module")
def problem(section5_objective):
    """``(nominal, spec, params0, scenarios, optimizer)`` of :data:`SMALL`."""
    p = section5_objective.problem
    return (p.nominal, p.spec, p.initial_params, p.training,
            train.make_optimizer(SMALL.optimizer, SMALL.steps))


@pytest.fixture(scope="module")
def counted_step(problem, section5_objective):
    """The jitted step of :data:`SMALL` and a list that grows by one per trace of the
    objective's loss (the wrapper runs only while JAX traces, so its count is the number of
    compilations)."""
    optimizer = problem[-1]
    traces = []

    def counting_loss(params, scenarios, bounds=None):
        traces.append(1)
        return section5_objective.loss(params, scenarios, bounds)

    yield train.make_step(section5_objective._replace(loss=counting_loss), optimizer), traces


def test_make_step_compiles_with_the_objectives_options(problem, section5_objective):
    """``train.make_step`` compiles the step with ``Objective.compiler_options`` (the vehicle
    objective's: no YNNPACK fusions on CPU, docs/design.md#D14-no-ynn). A loss with a batched
    product, which XLA CPU gives to YNNPACK by default, shows whether the options arrived."""
    from jglocal import closed_loop

    optimizer, scenarios = problem[-1], problem[3]
    a = jnp.asarray(np.random.default_rng(0).standard_normal((16, 14, 14)))

    def loss(params, scen, bounds=None):
        w = jnp.exp(params.log_r[0])
        value = jnp.sum(jnp.tanh(jnp.einsum("bij,bjk->bik", w * a, a)))
        return value, (jnp.zeros(()), jnp.zeros((1,)))

    state = train.init_state(problem[2], optimizer, np.full(1, np.inf))

    def fusions(options):
        step = train.make_step(section5_objective._replace(loss=loss, compiler_options=options),
                               optimizer)
        return step.lower(state, scenarios).compile().as_text().count("__ynn_fusion")

    if jax.default_backend() == "cpu":
        if closed_loop.COMPILER_OPTIONS:
            assert fusions(None) > 0
        else:  # jaxlib < 0.9: no YNNPACK fusions, so no option to turn them off
            assert fusions(None) == 0
        assert fusions(closed_loop.COMPILER_OPTIONS) == 0
    assert section5_objective.compiler_options is None  # Section V keeps XLA's defaults


# ------------------------------------------------------------------------------ parametrization
SPECS = [WeightSpec(sharing, q_form) for sharing in ("paper", "per_wheel")
         for q_form in ("diag", "cholesky")]


def random_params(spec: WeightSpec, seed: int, scale: float = 1.5) -> TunableParams:
    rng = np.random.default_rng(seed)
    G = spec.num_groups
    q_shape = (G, 4) if spec.q_form == "diag" else (G, 4, 4)
    return TunableParams(q=jnp.asarray(scale * rng.normal(size=q_shape)),
                         log_R=jnp.asarray(scale * rng.normal(size=G)),
                         log_r=jnp.asarray(scale * rng.normal(size=4)))


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.sharing}-{s.q_form}")
def test_random_parameters_give_valid_weights(spec, seed):
    w = to_weights(random_params(spec, seed), spec)
    Q, R = np.asarray(w.Q), np.asarray(w.R)
    assert Q.shape == (4, 4, 4) and R.shape == (4, 1, 1)
    for i in range(4):
        # L L^T is symmetric up to rounding of the products (relative to its size).
        np.testing.assert_allclose(Q[i], Q[i].T, rtol=0, atol=1e-14 * np.abs(Q[i]).max())
        np.linalg.cholesky(Q[i])  # raises unless numerically positive definite
        assert np.linalg.eigvalsh(Q[i]).min() > 0, f"Q of wheel {i + 1} not PD"
    assert np.all(R > 0) and np.all(np.isfinite(R))
    for name in ("r_g1", "r_g2", "r_pg1", "r_pg2"):
        assert float(getattr(w, name)) > 0, name
    # Names describe exactly the flattened parameters.
    flat, _ = ravel_pytree(random_params(spec, seed))
    assert len(param_names(spec)) == flat.size


@pytest.mark.parametrize("spec", SPECS, ids=lambda s: f"{s.sharing}-{s.q_form}")
@pytest.mark.parametrize("name", ["fig4", "fig5"])
def test_paper_weights_round_trip(spec, name):
    paper = jglocal.paper_weights(name)
    w = to_weights(init_params(paper, spec), spec)
    # exp(log(x)) is x to within an ulp or two (e.g. exp(log(10)) = 10.000000000000002); the
    # Cholesky form squares exp(log(sqrt(q))): a few ulp. Off-diagonal zeros stay exact.
    np.testing.assert_allclose(np.asarray(w.Q), np.asarray(paper.Q), rtol=1e-15, atol=0)
    off = ~np.eye(4, dtype=bool)
    assert np.all(np.asarray(w.Q)[:, off] == 0.0)
    np.testing.assert_allclose(np.asarray(w.R), np.asarray(paper.R), rtol=1e-15, atol=0)
    for k in ("r_g1", "r_g2", "r_pg1", "r_pg2"):
        np.testing.assert_allclose(float(getattr(w, k)), float(getattr(paper, k)), rtol=1e-15)


@pytest.mark.parametrize("q_form", ["diag", "cholesky"])
def test_paper_sharing_ties_odd_and_even_wheels(q_form):
    spec = WeightSpec("paper", q_form)
    w = to_weights(random_params(spec, seed=3), spec)
    Q, R = np.asarray(w.Q), np.asarray(w.R)
    np.testing.assert_array_equal(Q[0], Q[2])  # wheels 1 and 3
    np.testing.assert_array_equal(Q[1], Q[3])  # wheels 2 and 4
    np.testing.assert_array_equal(R[0], R[2])
    np.testing.assert_array_equal(R[1], R[3])
    assert not np.allclose(Q[0], Q[1])
    per_wheel = WeightSpec("per_wheel", q_form)
    Qp = np.asarray(to_weights(random_params(per_wheel, seed=3), per_wheel).Q)
    assert not np.allclose(Qp[0], Qp[2]) and not np.allclose(Qp[1], Qp[3])


# ------------------------------------------------------------------------------------ scenarios
def test_sample_scenarios_deterministic_in_the_key(nominal):
    cfg = ScenarioConfig()
    F_N = static_load(nominal)
    a = sample_scenarios(jax.random.PRNGKey(7), 16, cfg, F_N)
    b = sample_scenarios(jax.random.PRNGKey(7), 16, cfg, F_N)
    c = sample_scenarios(jax.random.PRNGKey(8), 16, cfg, F_N)
    assert_trees_equal(a, b)
    for x, y in zip(leaves(a), leaves(c), strict=True):
        assert x.shape == y.shape == (16, 4)
        assert not np.any(np.all(x == y, axis=1)), "another key must give other scenarios"


@pytest.mark.parametrize("seed", [0, 1])
def test_sampled_scenarios_respect_the_configured_ranges(nominal, seed):
    cfg = ScenarioConfig(load_transfer=0.3, slip_fraction=(0.3, 0.6), tau_scale=(0.7, 1.4))
    F_N_static = static_load(nominal)
    # Jitted (count, cfg and load static; one compilation for both seeds): the same draws as
    # the eager call, without compiling each of its ~30 operations for this batch size.
    sample = jax.jit(sample_scenarios, static_argnums=(1, 2, 3))
    s = sample(jax.random.PRNGKey(seed), 64, cfg, F_N_static)
    # Load transfer moves load between wheels and conserves the total, m g.
    total = np.asarray(s.F_N).sum(axis=1)
    np.testing.assert_allclose(total, float(nominal.vehicle.m) * GRAVITY, rtol=1e-13)
    F_N = np.asarray(s.F_N)
    assert np.all(F_N >= F_N_static * (1 - 2 * cfg.load_transfer) - 1e-9)
    assert np.all(F_N <= F_N_static * (1 + 2 * cfg.load_transfer) + 1e-9)
    # Operating slips lie in the configured fraction of each wheel's (mixed) peak slip.
    frac = np.asarray(s.lam0) / np.asarray(friction.peak_slip(s.coeffs))
    lo, hi = cfg.slip_fraction
    assert frac.min() >= lo - 1e-12 and frac.max() <= hi + 1e-12
    assert frac.max() - frac.min() > 0.5 * (hi - lo), "slips should spread over the range"
    tau = np.asarray(s.tau_scale)
    assert tau.min() >= cfg.tau_scale[0] - 1e-12 and tau.max() <= cfg.tau_scale[1] + 1e-12
    # Coefficients are mixtures of the configured surfaces: within their range.
    table = np.array([tuple(friction.surface(n)) for n in DEFAULT_SURFACES])
    for k, c in enumerate(s.coeffs):
        c = np.asarray(c)
        assert c.min() >= table[:, k].min() - 1e-12 and c.max() <= table[:, k].max() + 1e-12


def test_training_scenarios_start_with_the_named_ones(nominal):
    F_N = static_load(nominal)
    cfg = ScenarioConfig(count=16, named_fraction=0.75)  # 12 named: more than there are (cycled)
    names, named = named_batch(cfg, F_N)
    assert "uniform_dry_cobblestone" not in names  # not among the default surfaces
    assert {"uniform_ice", "split_left_ice", "split_right_ice", "one_wheel_ice"} <= set(names)
    batch = training_scenarios(cfg, seed=5, F_N_static=F_N)
    n_named = round(cfg.named_fraction * cfg.count)
    idx = np.arange(n_named) % len(names)
    for x, y in zip(leaves(batch), leaves(named), strict=True):
        np.testing.assert_array_equal(x[:n_named], y[idx])
    # The rest are the Monte Carlo draws of the seed.
    mc = sample_scenarios(jax.random.PRNGKey(5), cfg.count, cfg, F_N)
    for x, y in zip(leaves(batch), leaves(mc), strict=True):
        np.testing.assert_array_equal(x[n_named:], y[n_named:])
    # named_fraction = 0: nothing replaced.
    plain = training_scenarios(ScenarioConfig(count=16, named_fraction=0.0), 5, F_N)
    assert_trees_equal(plain, mc)


def test_heldout_scenarios_use_another_seed(nominal):
    F_N = static_load(nominal)
    cfg = ScenarioConfig(count=16, heldout=16)
    train_batch = training_scenarios(cfg, seed=3, F_N_static=F_N)
    held = heldout_scenarios(cfg, seed=3, F_N_static=F_N)
    expected = sample_scenarios(jax.random.PRNGKey(3 + cfg.heldout_seed_offset), 16, cfg, F_N)
    assert_trees_equal(held, expected)
    # No held-out scenario equals any training one (all fields compared per scenario).
    flat_train = np.concatenate([x.reshape(16, -1) for x in leaves(train_batch)], axis=1)
    flat_held = np.concatenate([x.reshape(16, -1) for x in leaves(held)], axis=1)
    same = np.all(flat_held[:, None, :] == flat_train[None, :, :], axis=2)
    assert not same.any()


def test_uniform_dry_concrete_reproduces_the_default_plant(nominal):
    named = friction.named_scenarios(static_load(nominal))["uniform_dry_concrete"]
    plant = with_scenario(nominal, named)
    for field, a, b in zip(nominal.tire._fields, nominal.tire, plant.tire, strict=True):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a), err_msg=field)


# ------------------------------------------------------------------------------- aggregations
LOSSES = np.array([3.0, 0.5, 7.0, 1.5, 2.0, 6.5, 0.1, 4.0, 5.0, 2.5])


def test_mean_aggregate():
    np.testing.assert_allclose(float(aggregate(jnp.asarray(LOSSES), "mean")), LOSSES.mean(),
                               rtol=1e-15)


def test_worst_aggregate_is_a_soft_max():
    x = jnp.asarray(LOSSES)
    S = LOSSES.size
    values = []
    for T in (10.0, 1.0, 0.1, 1e-3):
        v = float(aggregate(x, "worst", temperature=T))
        # T (logsumexp(L/T) - log S) lies between the mean and the max, within T log S of it.
        assert LOSSES.mean() - 1e-12 <= v <= LOSSES.max() + 1e-12
        assert LOSSES.max() - v <= T * math.log(S) + 1e-12
        values.append(v)
    assert np.all(np.diff(values) > 0), "the soft max must grow towards the max as T -> 0"
    np.testing.assert_allclose(values[-1], LOSSES.max(), atol=1e-3 * math.log(S))
    # Large temperature: the mean (first-order expansion of log-mean-exp).
    np.testing.assert_allclose(float(aggregate(x, "worst", temperature=1e6)), LOSSES.mean(),
                               rtol=1e-5)


@pytest.mark.parametrize("alpha", ["0.5", "0.7", "0.75", "0.8", "0.9", "0.95"])
@pytest.mark.parametrize("S", [4, 10, 20])
def test_cvar_is_the_mean_of_the_worst_fraction(alpha, S):
    losses = np.random.default_rng(S).permutation(np.linspace(0.0, 9.0, S) ** 1.5)
    # ceil((1 - alpha) S) in exact arithmetic: (1 - 0.7) * 10 is 3, not 3.0000000000000004.
    k = max(1, math.ceil((1 - Fraction(alpha)) * S))
    expected = np.sort(losses)[-k:].mean()
    got = float(aggregate(jnp.asarray(losses), "cvar", alpha=float(alpha)))
    np.testing.assert_allclose(got, expected, rtol=1e-14,
                               err_msg=f"cvar at alpha={alpha}, S={S} must average {k} values")


def test_aggregate_rejects_unknown_modes():
    with pytest.raises(ValueError, match="median"):
        aggregate(jnp.asarray(LOSSES), "median")


# ------------------------------------------------------------------------------- the objective
@pytest.fixture(scope="module")
def one_scenario_terms():
    """``scenario_terms`` jitted for one scenario (the Python-loop reference for vmap)."""
    return jax.jit(scenario_terms, static_argnums=(3, 4))


@pytest.fixture(scope="module")
def objective_value_and_grad(section5_objective):
    """``{aggregate: (loss, aux, grad)}`` of the full objective at the initial parameters."""
    base = section5_objective.problem
    params0, scenarios = base.initial_params, base.training
    problems = {how: base._replace(config=SMALL.replace(
        objective=ObjectiveConfig(grid="quick", aggregate=how, **SMOOTH))) for how in AGGREGATES}

    # One compilation for the three aggregates (the same per-scenario graph, three reductions):
    # a third of the compile time of three separate functions.
    @jax.jit
    def all_aggregates(p, s):
        return {how: jax.value_and_grad(lambda q, pr=pr: section5_loss(q, s, pr),
                                        has_aux=True)(p) for how, pr in problems.items()}

    # Scored in chunks of 2 (3 chunks, one padded: map_scenarios, docs/design.md#D15 "Scenarios
    # in chunks"), so the checks of the objective against a Python loop and finite differences
    # hold the chunked path, which large batches take on CPU.
    from tuning.objectives import base as objective_base

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(objective_base, "SCENARIO_CHUNK", 2)
        results = all_aggregates(params0, scenarios)  # traced here
    out = {}
    for how, ((loss, (aux, _)), grad) in results.items():
        out[how] = (float(loss), aux, grad)
    return out


def test_map_scenarios_is_vmap_in_chunks(monkeypatch):
    """``map_scenarios`` (docs/design.md#D15 "Scenarios in chunks"): on CPU a batch larger
    than the chunk runs as a ``lax.map`` over equal, padded chunks; values and gradients are
    ``vmap``'s, whatever the chunking (7 members in chunks of at most 3: 3 chunks of 3, 2
    padded; of 1; one batch), pytrees in and out."""
    from tuning.objectives.base import map_scenarios

    rng = np.random.default_rng(3)
    batch = {"a": jnp.asarray(rng.standard_normal((7, 3))), "b": jnp.asarray(rng.random(7))}
    w = jnp.asarray(rng.standard_normal(3))

    def fn(p, sc):
        y = jnp.tanh(sc["a"] * p) * jnp.exp(sc["b"])
        return {"y": y, "s": jnp.sum(y ** 2)}

    def loss(p, chunk):
        out = map_scenarios(lambda sc: fn(p, sc), batch, chunk)
        return jnp.sum(out["y"] * jnp.arange(1.0, 8.0)[:, None]) + jnp.sum(out["s"] ** 2)

    expect = jax.vmap(lambda sc: fn(w, sc))(batch)
    g_expect = jax.grad(lambda p: loss(p, 100))(w)
    mapped = jax.make_jaxpr(lambda p: loss(p, 3))(w)
    assert ("scan[" in str(mapped)) == (jax.default_backend() == "cpu")
    assert "scan[" not in str(jax.make_jaxpr(lambda p: loss(p, 7))(w))
    for chunk in (3, 1, 7):
        got = map_scenarios(lambda sc: fn(w, sc), batch, chunk)
        for k in ("y", "s"):
            np.testing.assert_allclose(got[k], expect[k], rtol=1e-14, atol=0)
        np.testing.assert_allclose(jax.grad(lambda p, c=chunk: loss(p, c))(w), g_expect,
                                   rtol=1e-13)
    # the default chunk is the module's, read at call time
    from tuning.objectives import base

    monkeypatch.setattr(base, "SCENARIO_CHUNK", 2)
    assert "scan[" in str(jax.make_jaxpr(lambda p: loss(p, None))(w)) or \
        jax.default_backend() != "cpu"


@pytest.mark.heavy
def test_section5_loss_in_chunks_equals_one_batch(problem, section5_objective, monkeypatch):
    """The Section V loss scores its scenarios with ``map_scenarios``: in chunks of 2 (the 4
    training scenarios and the nominal plant: 3 chunks, one padded) its value, summaries and
    gradient are those of one vmapped batch. Heavy: two compilations of the value and
    gradient, 27 s (the default tier's batches are below the chunk, so they run ``vmap``;
    ``test_map_scenarios_is_vmap_in_chunks`` checks the chunking itself)."""
    from tuning.objectives import base

    params0, scenarios = problem[2], problem[3]

    def value_and_grad():
        fresh = jax.jit(jax.value_and_grad(
            lambda p, s: section5_objective.loss(p, s), has_aux=True))
        return jax.device_get(fresh(params0, scenarios))

    (loss1, (aux1, values1)), grad1 = value_and_grad()
    monkeypatch.setattr(base, "SCENARIO_CHUNK", 2)
    (loss2, (aux2, values2)), grad2 = value_and_grad()
    np.testing.assert_allclose(loss2, loss1, rtol=1e-12)
    for a, b in zip(jax.tree_util.tree_leaves((aux2, values2)),
                    jax.tree_util.tree_leaves((aux1, values1)), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-300)
    g1, g2 = ravel_pytree(grad1)[0], ravel_pytree(grad2)[0]
    assert np.max(np.abs(g1)) > 0
    np.testing.assert_allclose(g2, g1, rtol=0, atol=1e-10 * float(np.max(np.abs(g1))))


#: scenario_terms ignores the aggregation settings: one config, hence one compilation.
# The finite-difference checks use one temperature for every surrogate. The default settling
# surrogate runs much colder (1e-3, below the 2 % band: warmer, it saturates and carries no
# gradient), which gives the objective kinks at the time-grid scale that 5-point stencils of
# width 1e-2 (and 2e-3) straddle: 4.6e-4 (1.2e-3) relative disagreement measured. The gradient
# code path is the same; only the function's smoothness differs.
SMOOTH = {"settling_temperature": 0.05}
TERMS_CFG = ObjectiveConfig(grid="quick", **SMOOTH)


def loop_terms(terms_fn, params, scenarios, nominal, spec) -> list:
    """``scenario_terms`` of each scenario of the batch, one call each (a Python loop)."""
    return [terms_fn(params, jax.tree_util.tree_map(lambda x, i=i: x[i], scenarios), nominal,
                     spec, TERMS_CFG) for i in range(scenarios.lam0.shape[0])]


def loop_losses(terms_fn, params, scenarios, nominal, spec) -> np.ndarray:
    return np.array([float(t.loss) for t in loop_terms(terms_fn, params, scenarios, nominal,
                                                       spec)])


@pytest.mark.heavy
@pytest.mark.parametrize("how", AGGREGATES)
def test_objective_under_vmap_equals_a_python_loop(problem, one_scenario_terms,
                                                   objective_value_and_grad, how):
    nominal, spec, params0, scenarios, _ = problem
    cfg = TERMS_CFG
    per = loop_terms(one_scenario_terms, params0, scenarios, nominal, spec)
    losses = np.array([float(t.loss) for t in per])
    assert np.all(np.isfinite(losses)) and all(int(t.status) == 0 for t in per)
    loss, aux, _ = objective_value_and_grad[how]
    expected = float(aggregate(jnp.asarray(losses), how, alpha=cfg.cvar_alpha,
                               temperature=cfg.worst_temperature))
    np.testing.assert_allclose(loss, expected, rtol=1e-12)
    # The summaries are means/maxima of the same per-scenario terms.
    np.testing.assert_allclose(float(aux.rise_ms), 1e3 * np.mean([t.rise for t in per]),
                               rtol=1e-12)
    np.testing.assert_allclose(float(aux.worst_overshoot_pct),
                               np.max([t.overshoot for t in per]), rtol=1e-12)
    np.testing.assert_allclose(float(aux.margin), -np.max([float(t.abscissa) for t in per]),
                               rtol=1e-12)
    assert int(aux.failed) == 0


STENCIL = (-2, -1, 1, 2)
FD_STEP = 1e-2  # on log-weights (unconstrained parameters)


@pytest.fixture(scope="module")
def stencil_losses(problem, one_scenario_terms):
    """Per-scenario losses ``[len(STENCIL), P, S]`` at ``params0 + c h e_j`` (Python loop)."""
    nominal, spec, params0, scenarios, _ = problem
    flat0, unravel = ravel_pytree(params0)
    out = np.empty((len(STENCIL), flat0.size, scenarios.lam0.shape[0]))
    for a, c in enumerate(STENCIL):
        for j in range(flat0.size):
            p = unravel(flat0.at[j].add(c * FD_STEP))
            out[a, j] = loop_losses(one_scenario_terms, p, scenarios, nominal, spec)
    return out


@pytest.mark.heavy
@pytest.mark.parametrize("how", AGGREGATES)
def test_objective_gradient_matches_finite_differences(problem, objective_value_and_grad,
                                                       stencil_losses, one_scenario_terms, how):
    nominal, spec, params0, scenarios, _ = problem
    cfg = ObjectiveConfig(grid="quick", aggregate=how, **SMOOTH)
    _, _, grad = objective_value_and_grad[how]
    g, _ = ravel_pytree(grad)
    g = np.asarray(g)

    def agg(losses):
        return float(aggregate(jnp.asarray(losses), how, alpha=cfg.cvar_alpha,
                               temperature=cfg.worst_temperature))

    if how == "cvar":
        # CVaR sorts: it is smooth only while the set of the worst k scenarios stays the same.
        # At this test point it does throughout the stencil (checked, not assumed): the worst
        # scenario's loss leads the next by ~6 while a stencil moves losses by ~0.05.
        S = scenarios.lam0.shape[0]
        k = max(1, math.ceil((1 - Fraction(str(cfg.cvar_alpha))) * S))
        base = loop_losses(one_scenario_terms, params0, scenarios, nominal, spec)
        worst = set(np.argsort(base)[-k:])
        for losses in stencil_losses.reshape(-1, S):
            assert set(np.argsort(losses)[-k:]) == worst
    # The objective's value is aggregate(per-scenario losses): checked against this very loop
    # in test_objective_under_vmap_equals_a_python_loop; the gradient is jax's, of `objective`.
    V = np.apply_along_axis(agg, 2, stencil_losses)  # [4, P]
    fd = (V[0] - 8 * V[1] + 8 * V[2] - V[3]) / (12 * FD_STEP)  # 5-point central difference
    assert np.all(np.isfinite(g))
    scale = np.max(np.abs(g))
    assert scale > 0
    # Truncation (h^4) and solver noise here are ~3e-6 of the scale; 1e-4 leaves room.
    err = np.abs(g - fd) / scale
    names = param_names(spec)
    assert err.max() < 1e-4, f"worst: {names[int(err.argmax())]} ({err.max():.2e})"


# ---------------------------------------------------------------------------- the training step
@pytest.mark.heavy
def test_step_compiles_once(problem, counted_step):
    _, _, params0, scenarios, optimizer = problem
    step, traces = counted_step
    state = train.init_state(params0, optimizer)
    for k in range(3):
        state, metrics = step(state, scenarios)
        assert bool(metrics.finite)
        assert len(traces) == 1, f"the objective was traced again at step {k + 1}"
    assert int(state.step) == 3 and int(state.skipped) == 0
    if hasattr(step, "_cache_size"):
        assert step._cache_size() == 1


@pytest.mark.heavy
def test_loss_falls_on_the_default_problem(problem, counted_step):
    _, _, params0, scenarios, optimizer = problem
    step, traces = counted_step
    state = train.init_state(params0, optimizer)
    losses = []
    for _ in range(SMALL.steps):
        state, metrics = step(state, scenarios)
        assert bool(metrics.finite)
        losses.append(float(metrics.loss))
    # Each step's loss is that of the parameters before it. The problem is deterministic, so
    # "not noise" means a clear margin: 20 steps give ~4 % (the warm-up keeps early steps short).
    assert min(losses[1:]) < 0.98 * losses[0], losses
    assert len(traces) == 1


@pytest.mark.heavy
def test_non_finite_steps_are_skipped_and_counted(problem, counted_step):
    _, _, params0, scenarios, optimizer = problem
    step, traces = counted_step
    # A wheel with no load has no traction (S_t = 0): its local CARE has no stabilizing
    # solution, the design reports LOCAL_CARE_FAILED and the loss is NaN. (A slip past the
    # friction peak, S_t < 0, is not enough: the local LQR still stabilizes the wheel.)
    bad = scenarios._replace(F_N=scenarios.F_N.at[1, 0].set(0.0))
    state0 = train.init_state(params0, optimizer)
    state1, metrics = step(state0, bad)
    assert not bool(metrics.finite) and np.isnan(float(metrics.loss))
    assert int(metrics.aux.failed) == 1
    assert_trees_equal(state1.params, state0.params)
    assert int(state1.skipped) == 1 and int(state1.step) == 1
    # The skipped step left the optimizer's moments alone: a good step afterwards is exactly
    # the first good step from the start.
    after_skip, _ = step(state1, scenarios)
    direct, _ = step(state0, scenarios)
    assert_trees_equal(after_skip.params, direct.params)
    assert not np.allclose(leaves(after_skip.params)[0], leaves(state0.params)[0])
    assert int(after_skip.skipped) == 1
    assert len(traces) == 1  # same shapes: no recompilation


# ----------------------------------------------------------------------------- inverse problem
def test_inverse_problem_recovers_the_responses(nominal):
    """Target responses from known weights w* (Fig. 5, perturbed); start 0.5 away in log space;
    Adam on the response mismatch must shrink it by far more than 10x. The weights themselves
    need not be identifiable (several weights can give nearly the same responses), so only the
    responses are asserted."""
    spec = WeightSpec("paper", "diag")
    rng = np.random.default_rng(0)

    def perturb(p, size):
        return jax.tree_util.tree_map(
            lambda x: x + size * rng.choice([-1.0, 1.0], size=x.shape), p)

    p_star = perturb(init_params(jglocal.paper_weights("fig5"), spec), 0.3)
    steps = 60
    optimizer = train.make_optimizer(
        OptimizerConfig(learning_rate=0.05, schedule="constant", clip_norm=1e3), steps)

    def mismatch(p, target, scale):
        x = reg.response(nominal, to_weights(p, spec), reg.QUICK_GRID)[1].x  # [T, N, 4]
        return jnp.mean(((x - target) / scale) ** 2), x

    @jax.jit  # one compilation serves the target, the descent and the final value
    def update(p, opt_state, target, scale):
        (value, x), grad = jax.value_and_grad(mismatch, has_aux=True)(p, target, scale)
        updates, opt_state = optimizer.update(grad, opt_state, p)
        return optax.apply_updates(p, updates), opt_state, value, x

    p = perturb(p_star, 0.5)
    opt_state = optimizer.init(p)
    x_shape = (reg.time_grid(reg.QUICK_GRID).size, 4, 4)
    *_, target = update(p_star, opt_state, jnp.zeros(x_shape), jnp.ones((4, 4)))
    scale = jnp.max(jnp.abs(target), axis=0)  # per wheel and state: forces ~200 N, slips ~1
    history = []
    for _ in range(steps + 1):  # the last value is that of the final parameters
        p, opt_state, value, _ = update(p, opt_state, target, scale)
        history.append(float(value))
    assert np.all(np.isfinite(history))
    assert history[-1] < history[0] / 100, (history[0], history[-1])  # ~500x after 60 steps


# ----------------------------------------------------------------------------------- sharding
SHARDED_RUN = textwrap.dedent("""
    import json, os
    from jglocal import runtime
    runtime.configure()
    import jax
    import numpy as np
    import jglocal
    from tuning import train
    from tuning.config import ScenarioConfig, TunerConfig
    from tuning.scenarios import shard_scenarios, training_scenarios

    cfg = TunerConfig(steps=3, scenarios=ScenarioConfig(count=8, heldout=8))
    scen = shard_scenarios(training_scenarios(cfg.scenarios, cfg.seed, 50.0 * 9.81 / 4))
    steps = []  # the jitted steps fit makes: how many programs each compiled
    make_step = train.make_step
    train.make_step = lambda *a: steps.append(make_step(*a)) or steps[-1]
    result = train.fit(cfg, progress=False)
    print(json.dumps({
        "devices": len(jax.devices()),
        "scenario_devices": len(scen.lam0.sharding.device_set),
        "step_programs": [s._cache_size() for s in steps],
        "result_devices": sorted({len(x.sharding.device_set) for x in jax.tree_util.tree_leaves(
            (result.params, result.best_params, [p for _, p in result.candidates]))}),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "params": [np.asarray(x).ravel().tolist() for x in jax.tree_util.tree_leaves(
            result.params)],
        "losses": [row["loss"] for row in result.history],
        "steps_done": result.steps_done,
    }))
""")


SHARDED_TEST = "test_sharded_fit_equals_single_device_fit"


def start_sharded_run(devices: int, log_dir) -> subprocess.Popen:
    """``SHARDED_RUN`` in a fresh process seeing ``devices`` CPU devices (XLA reads its flags
    at start-up; ``runtime.configure`` there appends the scheduler workaround to them)."""
    flags = " ".join(f for f in os.environ.get("XLA_FLAGS", "").split()
                     if not f.startswith("--xla_force_host_platform_device_count"))
    if devices > 1:
        flags += f" --xla_force_host_platform_device_count={devices}"
    env = {**os.environ, "XLA_FLAGS": flags.strip(), "JAX_PLATFORMS": "cpu"}
    with open(log_dir / f"devices{devices}.out", "w") as stdout, \
            open(log_dir / f"devices{devices}.err", "w") as stderr:
        return subprocess.Popen([sys.executable, "-c", SHARDED_RUN], env=env, text=True,
                                stdout=stdout, stderr=stderr)


@pytest.fixture(scope="module", autouse=True)
def sharded_runs(request, tmp_path_factory):
    """The 4-device and 1-device runs, started when this module starts (if the sharding test
    is selected): each is mostly one single-threaded compilation, so they run alongside the
    other tests instead of after them. Yields ``{devices: (process, log_dir)}``."""
    if not any(item.name == SHARDED_TEST for item in request.session.items):
        yield {}
        return
    log_dir = tmp_path_factory.mktemp("sharded")
    procs = {n: start_sharded_run(n, log_dir) for n in (4, 1)}
    yield {n: (proc, log_dir) for n, proc in procs.items()}
    for proc in procs.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def collect(proc: subprocess.Popen, log_dir, devices: int) -> dict:
    try:
        proc.wait(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stdout = (log_dir / f"devices{devices}.out").read_text()
    stderr = (log_dir / f"devices{devices}.err").read_text()
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(stdout.strip().splitlines()[-1])


@pytest.mark.heavy
def test_sharded_fit_equals_single_device_fit(sharded_runs):
    out = {n: collect(proc, log_dir, n) for n, (proc, log_dir) in sharded_runs.items()}
    for n in (1, 4):
        assert runtime.CPU_SCHEDULER_FLAG in out[n]["xla_flags"]
        assert out[n]["devices"] == n and out[n]["scenario_devices"] == n
        assert out[n]["steps_done"] == 3
        # the probe and the three steps are one program (the state starts where the step puts
        # it), and what fit returns lives on one device: the evaluation after it runs once,
        # not on every device of the mesh (docs/design.md#D18-one-program)
        assert out[n]["step_programs"] == [1]
        assert out[n]["result_devices"] == [1]
    # The same run, up to the summation order of the sharded reductions (seen: ~1e-13).
    np.testing.assert_allclose(out[4]["losses"], out[1]["losses"], rtol=1e-9)
    for a, b in zip(out[4]["params"], out[1]["params"], strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-9)
    start = leaves(init_params(jglocal.paper_weights("fig5"), WeightSpec()))
    assert not np.allclose(np.asarray(out[1]["params"][0]), start[0].ravel())  # it moved
