"""The Section V objective (``objective_kind = "section5"``, the default), systune-style.

For each friction scenario s the design is recomputed (the plant's tires change, so the local
CAREs and gains do: docs/design.md#D6) and the Section V regulation (D7) is simulated; on the
force responses ``F_x, F_y`` of every wheel::

    soft_s = w_r mean(t_rise)/s_r + w_o mean(OS)/s_o + w_s mean(t_settle)/s_s + w_T peak|T|/s_T
    hard_s = w_p [ mean softplus((OS - cap)/s_o) + softplus((alpha(A_cl) + margin)/2)
                   + softplus(-min eig(R_total) / 1e-3) ]

with the surrogates of D9 for the metrics and ``alpha`` the spectral abscissa (rad/s).
Scenario losses ``L_s = soft_s + hard_s`` are aggregated as ``[objective]`` says (D15). A
scenario whose design fails (status != 0) makes the loss NaN: the optimizer then skips the step
and counts it (``optax.apply_if_finite``) rather than apply a wrong update.

Held-out evaluation uses exact metrics (:func:`jglocal.metrics.step_info`) on the fine grid for
the paper's Fig. 4 and Fig. 5 weights and the tuned ones; the report writes ``gains.json``
(with the exact metrics on the nominal plant), the held-out table and three figures.

The evaluation is usable on its own, for any dict of weight sets: :func:`evaluate_heldout` (exact
metrics on a :class:`Problem`'s held-out batch), :func:`summary_table` with
:func:`format_table` / :func:`markdown_table`, :func:`verdict` (does one weight set beat another,
per wheel class, signal and metric, conservatively) and, on the nominal plant,
:func:`nominal_run` / :func:`nominal_metrics`. Wheel classes are
:data:`jglocal.params.WHEEL_CLASSES`.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

import jglocal
from jglocal import metrics
from jglocal import regulation as reg
from jglocal.friction import Scenario
from jglocal.hlqr import HlqrDesign, design, design_traced
from jglocal.params import WHEEL_CLASSES, Plant, Weights, strong_floats, with_scenario
from tuning import report
from tuning.config import ObjectiveConfig
from tuning.objectives.base import (
    Evaluation,
    Objective,
    Problem,
    aggregate_of,
    evaluate_sets,
    map_scenarios,
    requirement_pair,
    requirement_penalty,
    split_nominal,
    with_nominal_first,
)
from tuning.parametrize import TunableParams, WeightSpec, to_weights

__all__ = ["NAME", "INITIAL", "build", "ScenarioTerms", "Section5Aux", "scenario_terms",
           "section5_loss", "grid_of", "ScenarioMetrics", "evaluate_weights", "summary_table",
           "format_table", "nominal_metrics", "METRICS", "METRIC_LABELS", "VERDICT_CONVENTION",
           "as_arrays", "evaluate_heldout", "class_values", "conservative_values", "verdict",
           "markdown_table", "NominalRun", "nominal_run"]

NAME = "section5"
INITIAL = "fig5"  # the paper's Fig. 5 weights (D7)

METRICS = ("rise_time_ms", "overshoot_pct", "settling_time_ms")
#: Short labels with units of :data:`METRICS` (tables and figures).
METRIC_LABELS = {"rise_time_ms": "rise [ms]", "overshoot_pct": "overshoot [%]",
                 "settling_time_ms": "settling [ms]"}
#: How :func:`verdict` compares two weight sets.
VERDICT_CONVENTION = ("lower is better; never-reached levels and failed designs count as +inf; "
                      "'beats' is strict")


class ScenarioTerms(NamedTuple):
    """Per-scenario quantities (surrogates unless noted). rise, overshoot, settling: ``[N, 2]``
    (wheel, F_x/F_y) in s, %, s; req_rise, req_overshoot, req_settling: the same at the
    requirements' sharper temperature; peak_torque: N m; abscissa: rad/s (exact); damping: smooth
    minimum damping ratio of the closed loop; min_eig_R: exact;
    status: design status (0 = OK); soft, hard, loss: scalars."""

    rise: Array
    overshoot: Array
    settling: Array
    req_rise: Array
    req_overshoot: Array
    req_settling: Array
    peak_torque: Array
    abscissa: Array
    damping: Array
    min_eig_R: Array
    status: Array
    soft: Array
    hard: Array
    loss: Array


class Section5Aux(NamedTuple):
    """Scalar summaries returned next to the loss (means over scenarios unless noted)."""

    rise_ms: Array
    overshoot_pct: Array
    worst_overshoot_pct: Array
    settling_ms: Array
    peak_torque: Array
    margin: Array  # -max spectral abscissa over scenarios (rad/s): the reported margin
    hard: Array
    requirements: Array  # the hard requirements' penalty (0 while every one is met)
    failed: Array  # number of scenarios whose design failed


def grid_of(cfg: ObjectiveConfig):
    """The time grid of :mod:`jglocal.regulation` that ``cfg.grid`` names."""
    grids = {"coarse": reg.COARSE_GRID, "quick": reg.QUICK_GRID, "default": reg.DEFAULT_GRID}
    return grids[cfg.grid]


def scenario_terms(params: TunableParams, scenario: Scenario, nominal: Plant, spec: WeightSpec,
                   cfg: ObjectiveConfig, x_star: Array | None = None) -> ScenarioTerms:
    """Design, simulate and score one scenario (vmap this over a batch of scenarios); ``x_star``
    are the Sec. V references (default: the paper's, :func:`jglocal.regulation.targets`)."""
    plant = with_scenario(nominal, scenario)
    d = design_traced(plant, to_weights(params, spec))
    x_star = reg.targets(plant.num_wheels) if x_star is None else x_star
    r = reg.simulate_regulation(d, x_star, grid_of(cfg))
    y, y_final = reg.force_signals(r)
    m = metrics.soft_step_info(r.t, y, 0.0, y_final, temperature=cfg.temperature,
                               settling_temperature=cfg.settling_temperature)
    # The requirements read sharper surrogates: at the soft goals' temperature an overshoot of
    # a few percent is smoothed to half its size, and a bound on it would not bind.
    m_req = m if cfg.requirement_temperature == cfg.temperature else metrics.soft_step_info(
        r.t, y, 0.0, y_final, temperature=cfg.requirement_temperature,
        settling_temperature=min(cfg.settling_temperature, cfg.requirement_temperature))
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
        req_rise=m_req.rise_time, req_overshoot=m_req.overshoot,
        req_settling=m_req.settling_time, peak_torque=peak_torque, abscissa=diag.spectral_abscissa,
        damping=soft_min_damping(d.A_cl), min_eig_R=diag.min_eig_R_total, status=diag.status,
        soft=soft, hard=hard, loss=loss,
    )


def damping_ratios(A_cl: Array) -> Array:
    """Damping ratio ``-Re(lambda) / |lambda|`` of each closed-loop eigenvalue (1: a real
    stable pole, 0: undamped, < 0: unstable)."""
    lam = jnp.linalg.eigvals(A_cl)
    return -jnp.real(lam) / jnp.maximum(jnp.abs(lam), 1e-300)


def soft_min_damping(A_cl: Array, temperature: float = 0.01) -> Array:
    """Smooth minimum (``-T log sum exp(-zeta / T)``) of the damping ratios: within
    ``T log(4N)`` below the exact minimum, and differentiable where the minimum is not."""
    zeta = damping_ratios(A_cl)
    return -temperature * jax.nn.logsumexp(-zeta / temperature)


def requirement_values(terms: ScenarioTerms) -> dict:
    """Per-scenario values of the requirement metrics (:data:`tuning.requirements.METRICS`)
    from the terms (surrogates in training; the same units as the exact metrics)."""
    return {"rise_time_ms": 1e3 * terms.req_rise, "overshoot_pct": terms.req_overshoot,
            "settling_time_ms": 1e3 * terms.req_settling, "peak_torque_Nm": terms.peak_torque,
            "damping": terms.damping, "decay_rate": -terms.abscissa}


def section5_loss(params: TunableParams, scenarios: Scenario, problem: Problem,
                  bounds: Array | None = None) -> tuple[Array, tuple[Section5Aux, Array]]:
    """Aggregated loss over a batch of scenarios (leading axis), plus the requirements'
    penalty (:func:`tuning.requirements.penalty` with ``bounds [R]``; none: no penalty), its
    summaries and the requirements' values ``[R]`` (surrogates)."""
    cfg = problem.config
    terms, nominal = split_nominal(map_scenarios(  # vmap, on CPU in chunks (D15)
        lambda sc: scenario_terms(params, sc, problem.nominal, problem.spec, cfg.objective,
                                  problem.targets),
        with_nominal_first(problem, scenarios)))
    hard, soft, values = requirement_penalty(problem, requirement_values(terms),
                                             requirement_values(nominal), bounds)
    aux = Section5Aux(
        rise_ms=1e3 * jnp.mean(terms.rise),
        overshoot_pct=jnp.mean(terms.overshoot),
        worst_overshoot_pct=jnp.max(terms.overshoot),
        settling_ms=1e3 * jnp.mean(terms.settling),
        peak_torque=jnp.mean(terms.peak_torque),
        margin=-jnp.max(terms.abscissa),
        hard=jnp.mean(terms.hard),
        requirements=hard,
        failed=jnp.sum(terms.status != 0),
    )
    return aggregate_of(cfg, terms.loss) + hard + soft, (aux, values)


# ------------------------------------------------------------------ held-out exact evaluation
class ScenarioMetrics(NamedTuple):
    """Exact metrics per scenario, ``[S, N, 2]`` (wheel, F_x/F_y): rise and settling in ms,
    overshoot in %; abscissa ``[S]`` (rad/s); status ``[S]`` (design status, 0 = OK); peak
    ``|T|`` over time and wheels ``[S]`` (N m, about the operating point); the smallest damping
    ratio of the closed loop ``[S]``."""

    rise_time_ms: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_ms: np.ndarray
    abscissa: np.ndarray
    status: np.ndarray
    peak_torque_Nm: np.ndarray
    damping: np.ndarray


def exact_requirement_values(res: ScenarioMetrics) -> dict:
    """The requirement metrics (:data:`tuning.requirements.METRICS`) of exact results; a failed
    design counts as the worst possible value (+inf, or -inf for damping and decay rate)."""
    bad = np.asarray(res.status) != 0

    def worst(a, fill):
        a = np.array(a, dtype=float)
        a[bad] = fill
        return a

    return {"rise_time_ms": worst(res.rise_time_ms, np.inf),
            "overshoot_pct": worst(res.overshoot_pct, np.inf),
            "settling_time_ms": worst(res.settling_time_ms, np.inf),
            "peak_torque_Nm": worst(res.peak_torque_Nm, np.inf),
            "damping": worst(res.damping, -np.inf),
            "decay_rate": worst(-np.asarray(res.abscissa), -np.inf)}


def as_arrays(weights: Weights) -> Weights:
    """``weights`` with every leaf a float64 array: the paper's weights hold Python floats and
    tuned ones arrays, so without this each kind compiles its own evaluator."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float), weights)


def _exact_one(weights: Weights, scenario: Scenario, nominal: Plant, segments, x_star):
    plant = with_scenario(nominal, scenario)
    d = design_traced(plant, weights)
    r = reg.simulate_regulation(d, x_star, segments)
    y, y_final = reg.force_signals(r)
    m = metrics.step_info(r.t, y, 0.0, y_final)
    return (1e3 * m.rise_time, m.overshoot, 1e3 * m.settling_time,
            d.diagnostics.spectral_abscissa, d.diagnostics.status, jnp.max(jnp.abs(r.u)),
            jnp.min(damping_ratios(d.A_cl)))


_exact_batch = jax.jit(jax.vmap(_exact_one, in_axes=(None, 0, None, None, None)),
                       static_argnums=3)


def evaluate_weights(weights: Weights, scenarios: Scenario, nominal: Plant,
                     segments=reg.DEFAULT_GRID, chunk: int = 256,
                     x_star: Array | None = None) -> ScenarioMetrics:
    """Exact metrics of ``weights`` on every scenario of the batch (in chunks of ``chunk``; the
    last one padded, so one compilation serves any count); ``x_star`` as in
    :func:`scenario_terms`."""
    count = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    weights = as_arrays(weights)  # the paper's and the tuned weights share one compilation
    x_star = reg.targets(nominal.num_wheels) if x_star is None else jnp.asarray(x_star)
    size = min(chunk, count)
    parts = []
    for start in range(0, count, size):
        part = jax.tree_util.tree_map(lambda x, s=start: np.asarray(x)[s:s + size], scenarios)
        n = jax.tree_util.tree_leaves(part)[0].shape[0]
        if n < size:  # pad with copies of the first scenario (results dropped)
            part = jax.tree_util.tree_map(
                lambda x, n=n: np.concatenate([x, np.repeat(x[:1], size - n, axis=0)]), part)
        out = _exact_batch(weights, part, nominal, segments, x_star)
        parts.append([np.asarray(a)[:n] for a in out])
    cols = [np.concatenate([p[k] for p in parts]) for k in range(len(ScenarioMetrics._fields))]
    return ScenarioMetrics(*cols)


def evaluate_heldout(problem: Problem, weights: dict[str, Weights],
                     segments=reg.DEFAULT_GRID) -> dict[str, ScenarioMetrics]:
    """:func:`evaluate_weights` of each named weight set on ``problem``'s held-out batch (seed
    ``seed + heldout_seed_offset``, D15) and nominal plant: exact metrics, never surrogates."""
    return {name: evaluate_weights(w, problem.heldout, problem.nominal, segments,
                                   x_star=problem.targets)
            for name, w in weights.items()}


def evaluate_with_nominal(problem: Problem, weights: Weights, segments=reg.DEFAULT_GRID
                          ) -> tuple[ScenarioMetrics, ScenarioMetrics]:
    """Exact metrics on the held-out batch and on the nominal plant, in one evaluation (the
    nominal scenario rides first in the batch): ``(held-out, nominal)``, each
    :class:`ScenarioMetrics` (the nominal one with ``S = 1``)."""
    res = evaluate_weights(weights, with_nominal_first(problem, problem.heldout, np),
                           problem.nominal, segments, x_star=problem.targets)
    return (ScenarioMetrics(*(np.asarray(a)[1:] for a in res)),
            ScenarioMetrics(*(np.asarray(a)[:1] for a in res)))


def class_values(res: ScenarioMetrics, metric: str, wheel: str, signal: str) -> np.ndarray:
    """``metric`` of wheel class ``wheel`` (:data:`WHEEL_CLASSES`) and ``signal`` (``"Fx"``,
    ``"Fy"``), pooled over the scenarios whose design succeeded and the class's wheels; NaN
    where a response never reached the metric's level."""
    values = getattr(res, metric)[res.status == 0]
    return values[:, list(WHEEL_CLASSES[wheel]), reg.SIGNALS[signal]].ravel()


def conservative_values(res: ScenarioMetrics, metric: str, wheel: str, signal: str
                        ) -> np.ndarray:
    """Like :func:`class_values` over every scenario, with failed designs and never-reached
    levels as +inf (worse than any finite value): what :func:`verdict` compares."""
    values = np.array(getattr(res, metric)[:, list(WHEEL_CLASSES[wheel]), reg.SIGNALS[signal]],
                      dtype=float)
    values[res.status != 0] = np.inf
    values[~np.isfinite(values)] = np.inf
    return values.ravel()


def summary_table(results: dict[str, ScenarioMetrics]) -> list[dict]:
    """Records ``{weights, wheel, signal, metric, median, worst, not_reached, scenarios}``,
    pooling the wheels of each class (odd: 1, 3; even: 2, 4)."""
    rows = []
    for name, res in results.items():
        ok = res.status == 0
        for wheel in WHEEL_CLASSES:
            for signal in reg.SIGNALS:
                for metric in METRICS:
                    values = class_values(res, metric, wheel, signal)
                    finite = values[np.isfinite(values)]
                    rows.append({
                        "weights": name, "wheel": wheel, "signal": signal, "metric": metric,
                        "median": float(np.median(finite)) if finite.size else float("nan"),
                        "worst": float(np.max(finite)) if finite.size else float("nan"),
                        "not_reached": int(values.size - finite.size),
                        "scenarios": int(ok.sum()), "failed_designs": int((~ok).sum()),
                    })
        torque = np.asarray(res.peak_torque_Nm)[ok]
        rows.append({
            "weights": name, "wheel": "all", "signal": "-", "metric": "peak_torque_Nm",
            "median": float(np.median(torque)) if torque.size else float("nan"),
            "worst": float(np.max(torque)) if torque.size else float("nan"),
            "not_reached": 0, "scenarios": int(ok.sum()), "failed_designs": int((~ok).sum()),
        })
    return rows


def _keyed(rows: list[dict]) -> tuple[list[str], dict]:
    """The weight-set names in row order and the rows keyed by (weights, wheel, signal, metric)."""
    names = list(dict.fromkeys(r["weights"] for r in rows))
    return names, {(r["weights"], r["wheel"], r["signal"], r["metric"]): r for r in rows}


def _cases():
    """(wheel class, signal, metric) in table order."""
    return [(w, s, m) for w in WHEEL_CLASSES for s in reg.SIGNALS for m in METRICS]


def format_table(rows: list[dict]) -> str:
    """A plain-text table: one line per (wheel, signal, metric), one column pair per weight set."""
    names, keyed = _keyed(rows)
    head = f"{'wheel':5} {'sig':3} {'metric':17}" + "".join(
        f" {n + ' median':>16} {n + ' worst':>15}" for n in names)
    lines = [head, "-" * len(head)]
    for wheel, signal, metric in _cases():
        line = f"{wheel:5} {signal:3} {metric:17}"
        for n in names:
            r = keyed[(n, wheel, signal, metric)]
            flag = "*" if r["not_reached"] else " "
            line += f" {r['median']:16.3f} {r['worst']:14.3f}{flag}"
        lines.append(line)
    if all((n, "all", "-", "peak_torque_Nm") in keyed for n in names):
        line = f"{'all':5} {'-':3} {'peak_torque_Nm':17}"
        for n in names:
            r = keyed[(n, "all", "-", "peak_torque_Nm")]
            line += f" {r['median']:16.4g} {r['worst']:14.4g} "
        lines.append(line)
    lines.append("* some responses never reached the level within the horizon (counted in JSON)")
    lines.append("peak_torque_Nm: the largest |T - T*| over time and wheels (N m)")
    return "\n".join(lines)


def markdown_table(rows: list[dict], caption: str = "") -> str:
    """:func:`summary_table` rows as a markdown table (medians, then worst cases, one column per
    weight set), under ``caption``, with a footnote on never-reached levels and failed designs."""
    names, keyed = _keyed(rows)

    def cell(r, field):
        text = f"{r[field]:.3g}"
        return text + (f" ({r['not_reached']} n/r)" if r["not_reached"] and field == "worst"
                       else "")

    head = ["wheel", "signal", "metric"] + [f"{n} median" for n in names] + [
        f"{n} worst" for n in names]
    lines = [caption, ""] if caption else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for wheel, signal, metric in _cases():
        rs = [keyed[(n, wheel, signal, metric)] for n in names]
        cells = [wheel, signal, METRIC_LABELS[metric]]
        cells += [cell(r, "median") for r in rs] + [cell(r, "worst") for r in rs]
        lines.append("| " + " | ".join(cells) + " |")
    failed = {n: next(r for r in rows if r["weights"] == n)["failed_designs"] for n in names}
    lines += ["", "n/r: responses that never reached the level within the 200 ms horizon "
              "(excluded from median and worst here, counted as +inf in the verdict). "
              f"Failed designs per weight set: {failed}."]
    return "\n".join(lines) + "\n"


def verdict(results: dict[str, ScenarioMetrics], challenger: str, baseline: str) -> dict:
    """Does ``challenger`` beat ``baseline`` (strictly lower, :data:`VERDICT_CONVENTION`) on
    the median and on the worst case of :func:`conservative_values`, per (wheel class, signal,
    metric)? Returns the win counts and one row per comparison with the numbers it used."""
    rows = []
    for wheel, signal, metric in _cases():
        a = conservative_values(results[challenger], metric, wheel, signal)
        b = conservative_values(results[baseline], metric, wheel, signal)
        med_a, med_b = float(np.median(a)), float(np.median(b))
        worst_a, worst_b = float(np.max(a)), float(np.max(b))
        rows.append({
            "wheel": wheel, "signal": signal, "metric": metric,
            f"{challenger}_median": med_a, f"{baseline}_median": med_b,
            "beats_on_median": bool(med_a < med_b),
            f"{challenger}_worst": worst_a, f"{baseline}_worst": worst_b,
            "beats_on_worst": bool(worst_a < worst_b),
            f"{challenger}_not_reached_or_failed": int(np.sum(~np.isfinite(a))),
            f"{baseline}_not_reached_or_failed": int(np.sum(~np.isfinite(b))),
        })
    return {
        "challenger": challenger, "baseline": baseline,
        "median_wins": sum(r["beats_on_median"] for r in rows),
        "worst_wins": sum(r["beats_on_worst"] for r in rows),
        "comparisons": len(rows),
        "rows": rows,
    }


# ------------------------------------------------------------------------------ nominal plant
class NominalRun(NamedTuple):
    """Sec. V (D7) on the nominal plant for one weight set: the design, the response (numpy
    arrays), one record per reported wheel and signal (``wheel, signal`` and the exact
    :data:`METRICS`) and the largest |torque| over time and wheels (N m, about the operating
    point; the objective does not penalize it by default, ``torque_weight = 0``)."""

    design: HlqrDesign
    response: reg.Response
    records: list[dict]
    peak_torque_Nm: float

    @property
    def metrics(self) -> dict:
        """The records keyed ``"odd_Fx"``, ``"odd_Fy"``, ``"even_Fx"``, ``"even_Fy"`` (the
        :func:`nominal_metrics` format)."""
        return {f"{r['wheel']}_{r['signal']}": {k: r[k] for k in METRICS} for r in self.records}


_design = jax.jit(design_traced)
_simulate = jax.jit(reg.simulate_regulation, static_argnums=2)
_step_metrics = jax.jit(reg.step_metrics)


def nominal_run(weights: Weights, nominal: Plant, segments=reg.DEFAULT_GRID, *,
                check: bool = True, x_star: Array | None = None) -> NominalRun:
    """Design and simulate the Sec. V regulation of ``nominal`` with ``weights`` and take the
    exact metrics of the reported wheels (:data:`jglocal.regulation.REPORTED_WHEELS`). With
    ``check`` the design is :func:`jglocal.hlqr.design` (validated; bad input raises naming the
    quantity), else the traced design (read ``design.diagnostics.status``)."""
    weights = as_arrays(weights)
    # Strong float leaves, as jglocal.hlqr.design passes them: the traced design is then the
    # program that design compiled (a weak leaf, as a nominal plant built from Python floats
    # has, compiled a second one: 5 s of a small tune-gains run).
    d = design(nominal, weights) if check else _design(*strong_floats((nominal, weights)))
    x_star = reg.targets(nominal.num_wheels) if x_star is None else jnp.asarray(x_star)
    r = _simulate(d, x_star, segments)
    m = _step_metrics(r)
    records = [{"wheel": wheel, "signal": signal,
                "rise_time_ms": float(m.rise_time[wi, si]) * 1e3,
                "overshoot_pct": float(m.overshoot[wi, si]),
                "settling_time_ms": float(m.settling_time[wi, si]) * 1e3}
               for wheel, wi in reg.REPORTED_WHEELS.items() for signal, si in reg.SIGNALS.items()]
    r = reg.Response(*(np.asarray(a) for a in r))
    return NominalRun(design=jax.device_get(d), response=r, records=records,
                      peak_torque_Nm=float(np.max(np.abs(r.u))))


def nominal_metrics(weights: Weights, nominal: Plant, x_star: Array | None = None) -> dict:
    """Exact Sec. V metrics on the nominal plant (wheels 1 and 2), as JSON-ready records."""
    return nominal_run(weights, nominal, check=False, x_star=x_star).metrics


def exact_values(problem: Problem, weights: Weights) -> tuple[dict, dict]:
    """The exact requirement values of ``weights`` (held-out per scenario, nominal)."""
    return requirement_pair(exact_requirement_values, *evaluate_with_nominal(problem, weights))


def _evaluate(problem: Problem, result, say=print) -> Evaluation:
    t0 = time.perf_counter()
    weights = {"initial": to_weights(result.initial_params, problem.spec),
               "fig4": jglocal.paper_weights("fig4"), "fig5": jglocal.paper_weights("fig5"),
               "tuned": to_weights(result.best_params, problem.spec)}
    both = evaluate_sets(weights, lambda w: evaluate_with_nominal(problem, w))
    results = {name: held for name, (held, _) in both.items()}
    values = {name: requirement_pair(exact_requirement_values, *pair)
              for name, pair in both.items()}
    rows = summary_table(results)
    cfg = problem.config
    say(f"tune-gains: held-out evaluation ({cfg.scenarios.heldout} scenarios, seed "
        f"{cfg.seed + cfg.scenarios.heldout_seed_offset}, exact metrics) in "
        f"{time.perf_counter() - t0:.1f} s")
    nominal = {name: nominal_metrics(weights[name], problem.nominal, problem.targets)
               for name in ("fig4", "fig5", "tuned")}
    peak = {name: float(values[name][1]["peak_torque_Nm"]) for name in weights}
    return Evaluation(weights=weights, results=results, rows=rows, table=format_table(rows),
                      extra={"nominal_metrics": nominal, "nominal_peak_torque_Nm": peak},
                      seconds=time.perf_counter() - t0, requirement_values=values)


# ------------------------------------------------------------------------------------ figures
def plot_responses(plant, weights: dict[str, Weights], path: Path, zoom_ms: float = 60, *,
                   x_star: Array | None = None, label: str = report.PLANT_LABEL) -> None:
    """Sec. V force responses (odd and even wheel, F_x and F_y) for each weight set."""
    plt = report.pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True, sharex=True)
    styles = ["-", "--", ":", "-."]
    for k, (name, w) in enumerate(weights.items()):
        r = nominal_run(w, plant, check=False, x_star=x_star).response
        t = r.t * 1e3
        for row, (wheel, wi) in enumerate(reg.REPORTED_WHEELS.items()):
            for col, (signal, si) in enumerate(reg.SIGNALS.items()):
                ax = axes[row, col]
                ax.plot(t, r.x[:, wi, si], styles[k % 4], label=name)
                if k == 0:
                    ax.axhline(float(r.x_star[wi, si]), color="gray", ls=":", lw=1)
                    ax.set_title(f"{signal}, {wheel} wheel")
                    ax.set_ylabel(f"{signal} (N)")
    for ax in axes.flat:
        ax.set_xlim(0, zoom_ms)
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("time (ms)")
    axes[0, 0].legend()
    fig.suptitle(f"Sec. V responses on the nominal plant ({label})", fontsize=10)
    report.write_figure(fig, path)


def plot_distributions(results: dict[str, ScenarioMetrics], path: Path, *,
                       label: str = report.PLANT_LABEL) -> None:
    """Box plots of each exact metric over held-out scenarios, per weight set."""
    plt = report.pyplot()
    fig, axes = plt.subplots(1, len(METRICS), figsize=(14, 4.5), constrained_layout=True)
    names = list(results)
    units = {"rise_time_ms": "rise time (ms)", "overshoot_pct": "overshoot (%)",
             "settling_time_ms": "settling time (ms)"}
    for ax, metric in zip(axes, METRICS, strict=True):
        data = []
        for n in names:
            v = getattr(results[n], metric)[results[n].status == 0].ravel()
            data.append(v[np.isfinite(v)])
        ax.boxplot(data, tick_labels=names, showfliers=True)
        ax.set_title(metric.replace("_", " "))
        ax.set_ylabel(units[metric])
        if metric != "overshoot_pct":
            report.log_y(ax)
        ax.grid(alpha=0.3)
    fig.suptitle("Held-out friction scenarios (all wheels, F_x and F_y): exact metrics; "
                 f"{label}", fontsize=10)
    report.write_figure(fig, path)


def _report(problem: Problem, objective: Objective, out: Path, result,
            evaluation: Evaluation) -> tuple[str, ...]:
    label = report.plant_label(problem)
    report.write_gains(out / "gains.json", objective, result, evaluation)
    report.write_tables(out, evaluation)
    report.plot_loss(objective, result.history, out / "loss.png")
    plot_responses(problem.nominal, {k: evaluation.weights[k] for k in ("fig4", "fig5", "tuned")},
                   out / "responses.png", x_star=problem.targets, label=label)
    plot_distributions(evaluation.results, out / "heldout_distributions.png", label=label)
    return ("gains.json", "history.csv", "heldout_table.txt", "loss.png", "responses.png",
            "heldout_distributions.png")


def _progress(row: dict) -> str:
    return (f"rise {row['rise_ms']:.2f} ms OS {row['overshoot_pct']:.1f}% (worst "
            f"{row['worst_overshoot_pct']:.0f}%) margin {row['margin']:.1f}/s")


def build(problem: Problem) -> Objective:
    """The Section V objective on ``problem``."""
    cfg = problem.config.objective

    def terms(params, scenario):
        return scenario_terms(params, scenario, problem.nominal, problem.spec, cfg,
                              problem.targets)

    def loss(params, scenarios, bounds=None):
        return section5_loss(params, scenarios, problem, bounds)

    obj = Objective(
        name=NAME, problem=problem, terms=terms, loss=loss, aux_fields=Section5Aux._fields,
        progress=_progress,
        curves=(("rise_ms", "mean soft rise time (ms)", 1.0),
                ("overshoot_pct", "mean soft overshoot (10 %)", 0.1),
                ("margin", "stability margin (10 rad/s)", 0.1)),
        evaluate=lambda result, say=print: _evaluate(problem, result, say),
        exact=lambda params: exact_values(problem, to_weights(params, problem.spec)),
        report=lambda out, result, ev: _report(problem, obj, Path(out), result, ev),
    )
    return obj
