"""The multi-scenario tuning objective, in the spirit of MATLAB's ``systune``.

For each friction scenario s the design is recomputed (the plant's tires change, so the local
CAREs and gains do: SPEC D6) and the Section V regulation (D7) is simulated; on the force
responses ``F_x, F_y`` of every wheel::

    soft_s = w_r mean(t_rise)/s_r + w_o mean(OS)/s_o + w_s mean(t_settle)/s_s + w_T peak|T|/s_T
    hard_s = w_p [ mean softplus((OS - cap)/s_o) + softplus((alpha(A_cl) + margin)/2)
                   + softplus(-min eig(R_total) / 1e-3) ]

with surrogates of D9 for the metrics, ``alpha`` the spectral abscissa (rad/s). Scenario losses
``L_s = soft_s + hard_s`` are aggregated by the mean, a soft worst case
``tau log mean exp(L_s / tau)`` or the CVaR at level alpha (mean of the worst ``1 - alpha``
fraction). A scenario whose design fails (status != 0) makes the loss NaN: the optimizer then
skips the step and counts it (``optax.apply_if_finite``) rather than apply a wrong update.

Everything is pure and jittable; one ``value_and_grad`` covers the whole scenario batch.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jglocal import metrics
from jglocal import section5 as s5
from jglocal.friction import Scenario
from jglocal.hlqr import design_from_linear
from jglocal.linearize import linearize
from jglocal.params import Plant, with_scenario
from tuning.config import ObjectiveConfig
from tuning.parametrize import TunableParams, WeightSpec, to_weights

__all__ = ["ScenarioTerms", "scenario_terms", "aggregate", "objective", "grid_of"]


class ScenarioTerms(NamedTuple):
    """Per-scenario quantities (surrogates unless noted). rise, overshoot, settling: ``[N, 2]``
    (wheel, F_x/F_y) in s, %, s; peak_torque: N m; abscissa: rad/s (exact); min_eig_R: exact;
    status: design status (0 = OK); soft, hard, loss: scalars."""

    rise: Array
    overshoot: Array
    settling: Array
    peak_torque: Array
    abscissa: Array
    min_eig_R: Array
    status: Array
    soft: Array
    hard: Array
    loss: Array


def grid_of(cfg: ObjectiveConfig):
    return {"coarse": s5.COARSE_GRID, "quick": s5.QUICK_GRID, "default": s5.DEFAULT_GRID}[cfg.grid]


def scenario_terms(
    params: TunableParams,
    scenario: Scenario,
    nominal: Plant,
    spec: WeightSpec,
    cfg: ObjectiveConfig,
) -> ScenarioTerms:
    """Design, simulate and score one scenario (vmap this over a batch of scenarios)."""
    plant = with_scenario(nominal, scenario)
    weights = to_weights(params, spec)
    d = design_from_linear(linearize(plant), weights, plant.K, plant.Gamma)
    r = s5.simulate(d, s5.targets(plant.num_wheels), grid_of(cfg))
    y, y_final = s5.force_signals(r)
    m = metrics.soft_step_info(r.t, y, 0.0, y_final, temperature=cfg.temperature,
                               settling_temperature=cfg.settling_temperature)
    tau_T = 0.01 * cfg.torque_scale  # soft max over time and wheels of |T|
    peak_torque = tau_T * jax.nn.logsumexp(jnp.abs(r.u) / tau_T)
    soft = (
        cfg.rise_weight * jnp.mean(m.rise_time) / (cfg.rise_scale_ms * 1e-3)
        + cfg.overshoot_weight * jnp.mean(m.overshoot) / cfg.overshoot_scale_pct
        + cfg.settling_weight * jnp.mean(m.settling_time) / (cfg.settling_scale_ms * 1e-3)
        + cfg.torque_weight * peak_torque / cfg.torque_scale
    )
    diag = d.diagnostics
    hard = cfg.penalty_weight * (
        jnp.mean(jax.nn.softplus((m.overshoot - cfg.overshoot_cap_pct) / cfg.overshoot_scale_pct))
        + jax.nn.softplus((diag.spectral_abscissa + cfg.margin) / 2.0)
        + jax.nn.softplus(-diag.min_eig_R_total / 1e-3)
    )
    loss = jnp.where(diag.status == 0, soft + hard, jnp.nan)
    return ScenarioTerms(
        rise=m.rise_time, overshoot=m.overshoot, settling=m.settling_time,
        peak_torque=peak_torque, abscissa=diag.spectral_abscissa,
        min_eig_R=diag.min_eig_R_total, status=diag.status, soft=soft, hard=hard, loss=loss,
    )


def aggregate(losses: Array, how: str, *, alpha: float = 0.8, temperature: float = 0.5) -> Array:
    """Aggregate ``losses: [S]``: ``"mean"``, ``"worst"`` (soft max, exact as temperature -> 0)
    or ``"cvar"`` (mean of the ``ceil((1 - alpha) S)`` largest)."""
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


class ObjectiveAux(NamedTuple):
    """Scalar summaries returned next to the loss (means over scenarios unless noted)."""

    rise_ms: Array
    overshoot_pct: Array
    worst_overshoot_pct: Array
    settling_ms: Array
    peak_torque: Array
    margin: Array  # -max spectral abscissa over scenarios (rad/s): the reported margin
    hard: Array
    failed: Array  # number of scenarios whose design failed


def objective(
    params: TunableParams,
    scenarios: Scenario,
    nominal: Plant,
    spec: WeightSpec,
    cfg: ObjectiveConfig,
) -> tuple[Array, ObjectiveAux]:
    """Aggregated loss over a batch of scenarios (leading axis) and its summaries."""
    terms = jax.vmap(scenario_terms, in_axes=(None, 0, None, None, None))(
        params, scenarios, nominal, spec, cfg
    )
    loss = aggregate(terms.loss, cfg.aggregate, alpha=cfg.cvar_alpha,
                     temperature=cfg.worst_temperature)
    aux = ObjectiveAux(
        rise_ms=1e3 * jnp.mean(terms.rise),
        overshoot_pct=jnp.mean(terms.overshoot),
        worst_overshoot_pct=jnp.max(terms.overshoot),
        settling_ms=1e3 * jnp.mean(terms.settling),
        peak_torque=jnp.mean(terms.peak_torque),
        margin=-jnp.max(terms.abscissa),
        hard=jnp.mean(terms.hard),
        failed=jnp.sum(terms.status != 0),
    )
    return loss, aux
