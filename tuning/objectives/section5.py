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
from jglocal.hlqr import design_traced
from jglocal.params import WHEEL_CLASSES, Plant, Weights, with_scenario
from tuning import report
from tuning.config import ObjectiveConfig
from tuning.objectives.base import Evaluation, Objective, Problem, aggregate_of
from tuning.parametrize import TunableParams, WeightSpec, to_weights

__all__ = ["NAME", "INITIAL", "build", "ScenarioTerms", "Section5Aux", "scenario_terms",
           "section5_loss", "grid_of", "ScenarioMetrics", "evaluate_weights", "summary_table",
           "format_table", "nominal_metrics", "METRICS"]

NAME = "section5"
INITIAL = "fig5"  # the paper's Fig. 5 weights (D7)

METRICS = ("rise_time_ms", "overshoot_pct", "settling_time_ms")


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


class Section5Aux(NamedTuple):
    """Scalar summaries returned next to the loss (means over scenarios unless noted)."""

    rise_ms: Array
    overshoot_pct: Array
    worst_overshoot_pct: Array
    settling_ms: Array
    peak_torque: Array
    margin: Array  # -max spectral abscissa over scenarios (rad/s): the reported margin
    hard: Array
    failed: Array  # number of scenarios whose design failed


def grid_of(cfg: ObjectiveConfig):
    """The time grid of :mod:`jglocal.regulation` that ``cfg.grid`` names."""
    grids = {"coarse": reg.COARSE_GRID, "quick": reg.QUICK_GRID, "default": reg.DEFAULT_GRID}
    return grids[cfg.grid]


def scenario_terms(params: TunableParams, scenario: Scenario, nominal: Plant, spec: WeightSpec,
                   cfg: ObjectiveConfig) -> ScenarioTerms:
    """Design, simulate and score one scenario (vmap this over a batch of scenarios)."""
    plant = with_scenario(nominal, scenario)
    d = design_traced(plant, to_weights(params, spec))
    r = reg.simulate_regulation(d, reg.targets(plant.num_wheels), grid_of(cfg))
    y, y_final = reg.force_signals(r)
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


def section5_loss(params: TunableParams, scenarios: Scenario, problem: Problem
                  ) -> tuple[Array, Section5Aux]:
    """Aggregated loss over a batch of scenarios (leading axis) and its summaries."""
    cfg = problem.config
    terms = jax.vmap(scenario_terms, in_axes=(None, 0, None, None, None))(
        params, scenarios, problem.nominal, problem.spec, cfg.objective)
    aux = Section5Aux(
        rise_ms=1e3 * jnp.mean(terms.rise),
        overshoot_pct=jnp.mean(terms.overshoot),
        worst_overshoot_pct=jnp.max(terms.overshoot),
        settling_ms=1e3 * jnp.mean(terms.settling),
        peak_torque=jnp.mean(terms.peak_torque),
        margin=-jnp.max(terms.abscissa),
        hard=jnp.mean(terms.hard),
        failed=jnp.sum(terms.status != 0),
    )
    return aggregate_of(cfg, terms.loss), aux


# ------------------------------------------------------------------ held-out exact evaluation
class ScenarioMetrics(NamedTuple):
    """Exact metrics per scenario, ``[S, N, 2]`` (wheel, F_x/F_y): rise and settling in ms,
    overshoot in %; abscissa ``[S]`` (rad/s); status ``[S]`` (design status, 0 = OK)."""

    rise_time_ms: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_ms: np.ndarray
    abscissa: np.ndarray
    status: np.ndarray


def _exact_one(weights: Weights, scenario: Scenario, nominal: Plant, segments):
    plant = with_scenario(nominal, scenario)
    d = design_traced(plant, weights)
    r = reg.simulate_regulation(d, reg.targets(plant.num_wheels), segments)
    y, y_final = reg.force_signals(r)
    m = metrics.step_info(r.t, y, 0.0, y_final)
    return (1e3 * m.rise_time, m.overshoot, 1e3 * m.settling_time,
            d.diagnostics.spectral_abscissa, d.diagnostics.status)


_exact_batch = jax.jit(jax.vmap(_exact_one, in_axes=(None, 0, None, None)), static_argnums=3)


def evaluate_weights(weights: Weights, scenarios: Scenario, nominal: Plant,
                     segments=reg.DEFAULT_GRID, chunk: int = 256) -> ScenarioMetrics:
    """Exact metrics of ``weights`` on every scenario of the batch (in chunks of ``chunk``)."""
    count = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    # Arrays, not Python floats, so the paper's and the tuned weights share one compilation.
    weights = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float), weights)
    parts = []
    for start in range(0, count, chunk):
        part = jax.tree_util.tree_map(lambda x, s=start: x[s:s + chunk], scenarios)
        parts.append([np.asarray(a) for a in _exact_batch(weights, part, nominal, segments)])
    cols = [np.concatenate([p[k] for p in parts]) for k in range(5)]
    return ScenarioMetrics(*cols)


def summary_table(results: dict[str, ScenarioMetrics]) -> list[dict]:
    """Records ``{weights, wheel, signal, metric, median, worst, not_reached, scenarios}``,
    pooling the wheels of each class (odd: 1, 3; even: 2, 4)."""
    rows = []
    for name, res in results.items():
        ok = res.status == 0
        for wheel, idx in WHEEL_CLASSES.items():
            for signal, col in reg.SIGNALS.items():
                for metric in METRICS:
                    values = getattr(res, metric)[ok][:, list(idx), col].ravel()
                    finite = values[np.isfinite(values)]
                    rows.append({
                        "weights": name, "wheel": wheel, "signal": signal, "metric": metric,
                        "median": float(np.median(finite)) if finite.size else float("nan"),
                        "worst": float(np.max(finite)) if finite.size else float("nan"),
                        "not_reached": int(values.size - finite.size),
                        "scenarios": int(ok.sum()), "failed_designs": int((~ok).sum()),
                    })
    return rows


def format_table(rows: list[dict]) -> str:
    """A plain-text table: one line per (wheel, signal, metric), one column pair per weight set."""
    names = list(dict.fromkeys(r["weights"] for r in rows))
    keyed = {(r["weights"], r["wheel"], r["signal"], r["metric"]): r for r in rows}
    head = f"{'wheel':5} {'sig':3} {'metric':17}" + "".join(
        f" {n + ' median':>16} {n + ' worst':>15}" for n in names)
    lines = [head, "-" * len(head)]
    for wheel in WHEEL_CLASSES:
        for signal in reg.SIGNALS:
            for metric in METRICS:
                line = f"{wheel:5} {signal:3} {metric:17}"
                for n in names:
                    r = keyed[(n, wheel, signal, metric)]
                    flag = "*" if r["not_reached"] else " "
                    line += f" {r['median']:16.3f} {r['worst']:14.3f}{flag}"
                lines.append(line)
    lines.append("* some responses never reached the level within the horizon (counted in JSON)")
    return "\n".join(lines)


_nominal_response = jax.jit(reg.response, static_argnums=2)


def nominal_metrics(weights: Weights, nominal: Plant) -> dict:
    """Exact Sec. V metrics on the nominal plant (wheels 1 and 2), as JSON-ready records."""
    _, r = _nominal_response(nominal, weights, reg.DEFAULT_GRID)
    m = jax.jit(reg.step_metrics)(r)
    out = {}
    for wheel, wi in reg.REPORTED_WHEELS.items():
        for signal, si in reg.SIGNALS.items():
            out[f"{wheel}_{signal}"] = {
                "rise_time_ms": float(m.rise_time[wi, si]) * 1e3,
                "overshoot_pct": float(m.overshoot[wi, si]),
                "settling_time_ms": float(m.settling_time[wi, si]) * 1e3,
            }
    return out


def _evaluate(problem: Problem, result, say=print) -> Evaluation:
    t0 = time.perf_counter()
    weights = {"fig4": jglocal.paper_weights("fig4"), "fig5": jglocal.paper_weights("fig5"),
               "tuned": to_weights(result.best_params, problem.spec)}
    results = {name: evaluate_weights(w, problem.heldout, problem.nominal)
               for name, w in weights.items()}
    rows = summary_table(results)
    cfg = problem.config
    say(f"tune-gains: held-out evaluation ({cfg.scenarios.heldout} scenarios, seed "
        f"{cfg.seed + cfg.scenarios.heldout_seed_offset}, exact metrics) in "
        f"{time.perf_counter() - t0:.1f} s")
    weights["initial"] = to_weights(result.initial_params, problem.spec)
    nominal = {name: nominal_metrics(weights[name], problem.nominal)
               for name in ("fig4", "fig5", "tuned")}
    return Evaluation(weights=weights, results=results, rows=rows, table=format_table(rows),
                      extra={"nominal_metrics": nominal}, seconds=time.perf_counter() - t0)


# ------------------------------------------------------------------------------------ figures
def plot_responses(plant, weights: dict[str, Weights], path: Path, zoom_ms: float = 60) -> None:
    """Sec. V force responses (odd and even wheel, F_x and F_y) for each weight set."""
    plt = report.pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True, sharex=True)
    styles = ["-", "--", ":", "-."]
    for k, (name, w) in enumerate(weights.items()):
        _, r = _nominal_response(plant, w, reg.DEFAULT_GRID)
        t = np.asarray(r.t) * 1e3
        x = np.asarray(r.x)
        for row, (wheel, wi) in enumerate(reg.REPORTED_WHEELS.items()):
            for col, (signal, si) in enumerate(reg.SIGNALS.items()):
                ax = axes[row, col]
                ax.plot(t, x[:, wi, si], styles[k % 4], label=name)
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
    fig.suptitle(f"Sec. V responses on the nominal plant ({report.PLANT_LABEL})", fontsize=10)
    report.write_figure(fig, path)


def plot_distributions(results: dict[str, ScenarioMetrics], path: Path) -> None:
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
        ax.set_yscale("log" if metric != "overshoot_pct" else "linear")
        ax.grid(alpha=0.3)
    fig.suptitle("Held-out friction scenarios (all wheels, F_x and F_y): exact metrics; "
                 f"{report.PLANT_LABEL}", fontsize=10)
    report.write_figure(fig, path)


def _report(problem: Problem, objective: Objective, out: Path, result,
            evaluation: Evaluation) -> tuple[str, ...]:
    report.write_gains(out / "gains.json", objective, result, evaluation,
                       {"plant": f"{report.PLANT_LABEL}: the paper gives no values"})
    report.write_tables(out, evaluation)
    report.plot_loss(objective, result.history, out / "loss.png")
    plot_responses(problem.nominal, {k: evaluation.weights[k] for k in ("fig4", "fig5", "tuned")},
                   out / "responses.png")
    plot_distributions(evaluation.results, out / "heldout_distributions.png")
    return ("gains.json", "history.csv", "heldout_table.txt", "loss.png", "responses.png",
            "heldout_distributions.png")


def _progress(row: dict) -> str:
    return (f"rise {row['rise_ms']:.2f} ms OS {row['overshoot_pct']:.1f}% (worst "
            f"{row['worst_overshoot_pct']:.0f}%) margin {row['margin']:.1f}/s")


def build(problem: Problem) -> Objective:
    """The Section V objective on ``problem``."""
    cfg = problem.config.objective

    def terms(params, scenario):
        return scenario_terms(params, scenario, problem.nominal, problem.spec, cfg)

    def loss(params, scenarios):
        return section5_loss(params, scenarios, problem)

    obj = Objective(
        name=NAME, problem=problem, terms=terms, loss=loss, aux_fields=Section5Aux._fields,
        progress=_progress,
        curves=(("rise_ms", "mean soft rise time (ms)", 1.0),
                ("overshoot_pct", "mean soft overshoot (10 %)", 0.1),
                ("margin", "stability margin (10 rad/s)", 0.1)),
        evaluate=lambda result, say=print: _evaluate(problem, result, say),
        report=lambda out, result, ev: _report(problem, obj, Path(out), result, ev),
    )
    return obj
