"""Evaluation with exact metrics (never surrogates) on held-out friction scenarios.

For each named weight set, every held-out scenario gets its own design and Sec. V response on
the fine default grid; :func:`jglocal.metrics.step_info` gives exact, interpolated rise time,
overshoot and settling time of ``F_x`` and ``F_y`` of each wheel. :func:`summary_table` pools
the wheels of a class (odd: 1, 3; even: 2, 4) over scenarios and reports the median and the
worst case (largest) of each metric, and how many responses never reached the metric's level
within the horizon (NaN, counted, not hidden).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jglocal import metrics
from jglocal import section5 as s5
from jglocal.friction import Scenario
from jglocal.hlqr import design_from_linear
from jglocal.linearize import linearize
from jglocal.params import Plant, Weights, with_scenario

__all__ = ["ScenarioMetrics", "evaluate", "summary_table", "format_table", "nominal_metrics",
           "METRICS"]

METRICS = ("rise_time_ms", "overshoot_pct", "settling_time_ms")


class ScenarioMetrics(NamedTuple):
    """Exact metrics per scenario, ``[S, N, 2]`` (wheel, F_x/F_y): rise and settling in ms,
    overshoot in %; abscissa ``[S]`` (rad/s); status ``[S]`` (design status, 0 = OK)."""

    rise_time_ms: np.ndarray
    overshoot_pct: np.ndarray
    settling_time_ms: np.ndarray
    abscissa: np.ndarray
    status: np.ndarray


def _one(weights: Weights, scenario: Scenario, nominal: Plant, segments):
    plant = with_scenario(nominal, scenario)
    d = design_from_linear(linearize(plant), weights, plant.K, plant.Gamma)
    r = s5.simulate(d, s5.targets(plant.num_wheels), segments)
    y, y_final = s5.force_signals(r)
    m = metrics.step_info(r.t, y, 0.0, y_final)
    return (1e3 * m.rise_time, m.overshoot, 1e3 * m.settling_time,
            d.diagnostics.spectral_abscissa, d.diagnostics.status)


_batched = jax.jit(jax.vmap(_one, in_axes=(None, 0, None, None)), static_argnums=3)


def evaluate(weights: Weights, scenarios: Scenario, nominal: Plant,
             segments=s5.DEFAULT_GRID, chunk: int = 256) -> ScenarioMetrics:
    """Exact metrics of ``weights`` on every scenario of the batch (in chunks of ``chunk``)."""
    count = jax.tree_util.tree_leaves(scenarios)[0].shape[0]
    # Arrays, not Python floats, so the paper's and the tuned weights share one compilation.
    weights = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=float), weights)
    parts = []
    for start in range(0, count, chunk):
        part = jax.tree_util.tree_map(lambda x, s=start: x[s:s + chunk], scenarios)
        parts.append([np.asarray(a) for a in _batched(weights, part, nominal, segments)])
    cols = [np.concatenate([p[k] for p in parts]) for k in range(5)]
    return ScenarioMetrics(*cols)


def summary_table(results: dict[str, ScenarioMetrics]) -> list[dict]:
    """Records ``{weights, wheel, signal, metric, median, worst, not_reached, scenarios}``."""
    rows = []
    for name, res in results.items():
        ok = res.status == 0
        for wheel, idx in (("odd", [0, 2]), ("even", [1, 3])):
            for signal, col in (("Fx", 0), ("Fy", 1)):
                for metric in METRICS:
                    values = getattr(res, metric)[ok][:, idx, col].ravel()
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
    for wheel in ("odd", "even"):
        for signal in ("Fx", "Fy"):
            for metric in METRICS:
                line = f"{wheel:5} {signal:3} {metric:17}"
                for n in names:
                    r = keyed[(n, wheel, signal, metric)]
                    flag = "*" if r["not_reached"] else " "
                    line += f" {r['median']:16.3f} {r['worst']:14.3f}{flag}"
                lines.append(line)
    lines.append("* some responses never reached the level within the horizon (counted in JSON)")
    return "\n".join(lines)


def nominal_metrics(weights: Weights, nominal: Plant) -> dict:
    """Exact Sec. V metrics on the nominal plant (wheels 1 and 2), as JSON-ready records."""
    d = design_from_linear(linearize(nominal), weights, nominal.K, nominal.Gamma)
    r = jax.jit(s5.simulate, static_argnums=2)(d, s5.targets(nominal.num_wheels),
                                                s5.DEFAULT_GRID)
    m = jax.jit(s5.step_metrics)(r)
    out = {}
    for wheel, wi in s5.REPORTED_WHEELS.items():
        for signal, si in s5.SIGNALS.items():
            out[f"{wheel}_{signal}"] = {
                "rise_time_ms": float(m.rise_time[wi, si]) * 1e3,
                "overshoot_pct": float(m.overshoot[wi, si]),
                "settling_time_ms": float(m.settling_time[wi, si]) * 1e3,
            }
    return out

