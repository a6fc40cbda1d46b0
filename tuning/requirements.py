"""What the user requires, in the spirit of ``systune``'s hard and soft goals, and the verdict.

A requirement (a ``[[requirements]]`` table) bounds one metric::

    metric  the quantity (REQUIREMENT_METRICS of the objective; e.g. overshoot_pct)
    wheel   "odd" | "even" | "all" (default "all"), for per-wheel metrics
    signal  "Fx" | "Fy" | "both" (default "both"), for per-signal metrics
    max / min   the bound (exactly one of them)
    kind    "hard" (must hold; default) | "soft" (pulls the tuner, never refused)
    over    the statistic over scenarios: "nominal" (the design plant alone), "median",
            "p90" or "worst" (default "median")

Within a scenario the selected wheels and signals are pooled by their worst entry (a
requirement on all wheels holds for every wheel); across scenarios ``over`` decides. Every value
is normalized so that ``g <= 1`` means met::

    max:  g = 1 + (value - bound) / s        min:  g = 1 + (bound - value) / s,
    s = |bound| (1 when the bound is 0)

**How the tuner treats them (docs/design.md#D15).** Hard requirements enter the training loss
as an exact penalty, ``penalty_weight * sum_h smooth_hinge(g_h - 1)`` (a hinge rounded over
0.02: zero, with zero gradient, inside the feasible set, and linear outside, so for a weight
above the constraints' Lagrange multipliers its minimizers are the constrained ones); soft
requirements add ``sum_s g_s``. Training uses the surrogates on the training scenarios; the
verdict uses exact metrics on the held-out scenarios.

**No regret.** With no requirement given, the hard goals are "no worse than the initial
weights" on every rise, overshoot and settling metric of each wheel class and signal (the
vehicle objective: RMS path error and maximum heading error), on the nominal plant and on the
held-out median, and the peak torque within the robot's limit (or the initial peak torque where
the initial weights already exceed it, so that they satisfy every default goal). A start value
below the metric's resolution (:data:`NO_REGRET_FLOOR`, e.g. 1e-3 mrad) is bounded by that
resolution instead. :func:`select` then returns the best candidate that meets every hard
requirement on the held-out evaluation: the initial weights at worst.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Requirement", "parse_requirements", "STATISTICS", "METRICS", "normalized",
           "statistic", "value_of", "values_of", "worst_of", "penalty", "no_regret_template",
           "no_regret_bounds", "NO_REGRET_FLOOR", "with_bounds", "Verdict", "verdict",
           "summary_line", "format_verdict"]

STATISTICS = ("nominal", "median", "p90", "worst")
WHEELS = ("odd", "even", "all")
SIGNALS = ("Fx", "Fy", "both")
KINDS = ("hard", "soft")


@dataclass(frozen=True)
class Requirement:
    """One bound on one metric (module docstring). ``sense`` is ``"max"`` (``value <= bound``)
    or ``"min"`` (``value >= bound``)."""

    metric: str
    bound: float
    sense: str = "max"
    wheel: str = "all"
    signal: str = "both"
    kind: str = "hard"
    over: str = "median"

    @property
    def label(self) -> str:
        """``overshoot_pct <= 10 (odd Fx, p90, hard)``."""
        op = "<=" if self.sense == "max" else ">="
        where = [w for w in (self.wheel if self.wheel != "all" else "",
                             self.signal if self.signal != "both" else "") if w]
        return (f"{self.metric} {op} {self.bound:g} ("
                + ", ".join([*where, self.over, self.kind]) + ")")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d[self.sense] = d.pop("bound")
        d.pop("sense")
        return d


def parse_requirements(tables, metrics: dict[str, str]) -> tuple[Requirement, ...]:
    """Requirements from ``[[requirements]]`` tables (a list of dicts); ``metrics`` maps each
    metric the objective knows to its kind: ``"per_signal"`` (per wheel and signal) or
    ``"scalar"`` (one value per scenario). Raises ``ValueError`` naming the table and key."""
    out = []
    for k, table in enumerate(tables):
        where = f"requirements[{k}]"
        if not isinstance(table, dict):
            raise ValueError(f"{where} must be a table")
        allowed = {"metric", "wheel", "signal", "max", "min", "kind", "over"}
        for key in table:
            if key not in allowed:
                raise ValueError(f"{where}.{key} is not a requirement key; known: "
                                 f"{sorted(allowed)}")
        metric = table.get("metric")
        if not isinstance(metric, str) or metric not in metrics:
            raise ValueError(f"{where}.metric must be one of {sorted(metrics)}, got {metric!r}")
        bounds = [s for s in ("max", "min") if s in table]
        if len(bounds) != 1:
            raise ValueError(f"{where} needs exactly one of max or min, got {bounds or 'none'}")
        sense = bounds[0]
        bound = table[sense]
        if isinstance(bound, bool) or not isinstance(bound, int | float) or \
                not math.isfinite(bound):
            raise ValueError(f"{where}.{sense} must be a finite number, got {bound!r}")
        req = {"wheel": "all", "signal": "both", "kind": "hard", "over": "median"}
        for key, choices in (("wheel", WHEELS), ("signal", SIGNALS), ("kind", KINDS),
                             ("over", STATISTICS)):
            value = table.get(key, req[key])
            if value not in choices:
                raise ValueError(f"{where}.{key} must be one of {list(choices)}, got {value!r}")
            req[key] = value
        if metrics[metric] == "scalar" and (req["wheel"], req["signal"]) != ("all", "both"):
            raise ValueError(f"{where}: {metric} is one value per scenario; wheel and signal "
                             "do not apply")
        out.append(Requirement(metric=metric, bound=float(bound), sense=sense, **req))
    return tuple(out)


def normalized(value, req: Requirement):
    """``g`` of ``value`` (<= 1: met); works on numpy and jax arrays alike."""
    scale = abs(req.bound) if req.bound != 0 else 1.0
    if req.sense == "max":
        return 1.0 + (value - req.bound) / scale
    return 1.0 + (req.bound - value) / scale


def statistic(values, over: str, sense: str = "max", xp=np):
    """``over`` of per-scenario values ``[S]``, read in the requirement's direction: ``p90`` is
    the value 90 % of scenarios do better than (the 90th percentile for a ``max`` bound, the
    10th for a ``min`` one) and ``worst`` the largest or the smallest. (``"nominal"`` is not a
    statistic of a batch: the caller evaluates the nominal plant.) ``xp``: numpy or jax.numpy."""
    if over == "median":
        return xp.median(values)
    if over == "p90":
        return xp.quantile(values, 0.9 if sense == "max" else 0.1)
    if over == "worst":
        return xp.max(values) if sense == "max" else xp.min(values)
    raise ValueError(f"{over!r} is not a statistic over scenarios")


def worst_of(req: Requirement, values, xp=np):
    """Pool the entries of a requirement's wheel class and signal within each scenario by the
    worst one (the largest for ``max``, the smallest for ``min``): ``[S, N, 2] -> [S]`` (or
    ``[N, 2] -> []``); scalar metrics pass through."""
    # A value that is not a number (a level never reached, a record that ends outside the band)
    # is the worst possible one, not a hole: it counts against the bound, and one such scenario
    # cannot turn a median into NaN.
    values = xp.where(xp.isnan(values), xp.inf if req.sense == "max" else -xp.inf, values)
    if values.ndim == 0 or values.shape[-2:] != (4, 2):
        return values
    from jglocal.params import WHEEL_CLASSES

    rows = [0, 1, 2, 3] if req.wheel == "all" else list(WHEEL_CLASSES[req.wheel])
    cols = [0, 1] if req.signal == "both" else [0 if req.signal == "Fx" else 1]
    sel = values[..., rows, :][..., cols]
    sel = sel.reshape(sel.shape[:-2] + (-1,))
    return xp.max(sel, axis=-1) if req.sense == "max" else xp.min(sel, axis=-1)


def value_of(req: Requirement, batch: dict, nominal: dict, xp=np):
    """The requirement's value: ``over`` of the pooled per-scenario ``batch[metric]``, or the
    pooled ``nominal[metric]`` for ``over = "nominal"``."""
    if req.over == "nominal":
        return worst_of(req, nominal[req.metric], xp)
    return statistic(worst_of(req, batch[req.metric], xp), req.over, req.sense, xp)


def smooth_hinge(x, width: float = 0.02):
    """A once-differentiable hinge: 0 for ``x <= 0`` (a met goal costs nothing and pulls
    nowhere), ``x^2 / (2 width)`` up to ``width``, then ``x - width / 2`` (the exact penalty's
    constant slope)."""
    import jax.numpy as jnp

    x = jnp.asarray(x)
    return jnp.where(x <= 0, 0.0, jnp.where(x < width, x * x / (2 * width), x - width / 2))


def penalty(reqs, values, bounds, weight: float):
    """The training-loss terms of ``reqs`` (traced): ``(hard, soft)`` with
    ``hard = weight * sum smooth_hinge(g_h - 1)`` over hard requirements and ``soft = sum g_s``
    over soft ones; ``values [R]`` are the requirements' values (surrogates on the training
    scenarios, :func:`values_of`) and ``bounds [R]`` their bounds (data, not constants: the
    no-regret bounds are measured at the start; an infinite bound switches a goal off)."""
    import jax.numpy as jnp

    if not reqs:
        zero = jnp.zeros(())
        return zero, zero
    sense = jnp.asarray([1.0 if r.sense == "max" else -1.0 for r in reqs])
    bounded = jnp.isfinite(bounds)
    b = jnp.where(bounded, bounds, 1.0)  # finite stand-in: no NaN in the gradient either
    scale = jnp.where(b == 0, 1.0, jnp.abs(b))
    g = 1.0 + sense * (values - b) / scale
    g = jnp.where(bounded, g, 0.0)  # a goal not (yet) bounded costs nothing
    hard_mask = jnp.asarray([r.kind == "hard" for r in reqs])
    hard = weight * jnp.sum(jnp.where(hard_mask, smooth_hinge(g - 1.0), 0.0))
    soft = jnp.sum(jnp.where(hard_mask, 0.0, g))
    return hard, soft


#: Metrics each objective can bound: ``"per_signal"`` (per wheel and F_x/F_y) or ``"scalar"``.
METRICS = {
    "section5": {"rise_time_ms": "per_signal", "overshoot_pct": "per_signal",
                 "settling_time_ms": "per_signal", "peak_torque_Nm": "scalar",
                 "damping": "scalar", "decay_rate": "scalar"},
    "vehicle": {"path_error_mm": "scalar", "max_path_error_mm": "scalar",
                "heading_error_mrad": "scalar", "peak_torque_Nm": "scalar"},
}


def no_regret_template(kind: str) -> tuple[Requirement, ...]:
    """The default hard goals of objective ``kind`` (module docstring), bounds still unknown
    (NaN): they are the initial weights' own values, measured by :func:`no_regret_bounds`."""
    nan = float("nan")
    if kind == "vehicle":
        reqs = [Requirement(m, nan, "max", over=over)
                for over in ("nominal", "median")
                for m in ("path_error_mm", "heading_error_mrad")]
    else:
        reqs = [Requirement(metric, nan, "max", wheel, signal, "hard", over)
                for over in ("nominal", "median")
                for metric in ("rise_time_ms", "overshoot_pct", "settling_time_ms")
                for wheel in ("odd", "even") for signal in ("Fx", "Fy")]
    reqs.append(Requirement("peak_torque_Nm", nan, "max", over="worst"))
    return tuple(reqs)


#: The smallest bound a no-regret goal gets, in the metric's unit (1 um, 1 urad, 1 us,
#: 0.001 %): a start whose value is below it (the symmetric diagonal maneuver's heading error
#: on the nominal road is rounding, 4e-13 mrad; a design without overshoot has 0 %) is held
#: to "no more than this", not to its own rounding noise, which no optimizer could promise.
NO_REGRET_FLOOR = {"rise_time_ms": 1e-3, "overshoot_pct": 1e-3, "settling_time_ms": 1e-3,
                   "path_error_mm": 1e-3, "max_path_error_mm": 1e-3, "heading_error_mrad": 1e-3}


def no_regret_bounds(template, initial_values, torque_limit: float,
                     margin: float = 0.0) -> np.ndarray:
    """Bounds of the no-regret ``template``: the initial weights' values (``[R]``, surrogates
    in training, exact in the verdict), no lower than :data:`NO_REGRET_FLOOR`, except the peak
    torque: the robot's limit, or the initial peak where that is higher (so the initial
    weights meet every default goal)."""
    bounds = np.array(initial_values, dtype=float)
    for k, req in enumerate(template):
        if req.metric == "peak_torque_Nm":
            bounds[k] = max(float(torque_limit), bounds[k])
        else:  # tighter by ``margin`` (training keeps a safety margin for the exact verdict)
            bounds[k] -= (1.0 if req.sense == "max" else -1.0) * margin * abs(bounds[k])
            if req.sense == "max" and np.isfinite(bounds[k]):
                bounds[k] = max(bounds[k], NO_REGRET_FLOOR.get(req.metric, 0.0))
    return bounds


def with_bounds(reqs, bounds) -> tuple[Requirement, ...]:
    """``reqs`` with their bounds replaced by ``bounds`` (``[R]``)."""
    return tuple(dataclasses.replace(r, bound=float(b)) for r, b in zip(reqs, bounds, strict=True))


def values_of(reqs, batch: dict, nominal: dict, xp=np):
    """``[R]`` value of each requirement (:func:`value_of`)."""
    return xp.stack([xp.asarray(value_of(r, batch, nominal, xp), dtype=float) for r in reqs]) \
        if reqs else xp.zeros((0,))


@dataclass(frozen=True)
class Verdict:
    """Rows (one per requirement: its keys, ``initial``, ``tuned``, ``met``, ``fraction``: the
    share of held-out scenarios on which the tuned weights meet it), and whether every hard
    requirement is met."""

    rows: list
    all_hard_met: bool


def _met(req: Requirement, value) -> bool:
    return bool(np.isfinite(value) and normalized(value, req) <= 1.0 + 1e-12)


def verdict(reqs, batches: dict, nominals: dict) -> Verdict:
    """Exact verdict of each requirement for the ``"initial"`` and ``"tuned"`` weight sets:
    ``batches[name][metric]`` per held-out scenario, ``nominals[name][metric]`` on the nominal
    plant."""
    rows = []
    for req in reqs:
        initial = float(value_of(req, batches["initial"], nominals["initial"]))
        tuned = float(value_of(req, batches["tuned"], nominals["tuned"]))
        if req.over == "nominal":
            fraction = float(_met(req, tuned))
        else:
            per = worst_of(req, np.asarray(batches["tuned"][req.metric]))
            fraction = float(np.mean([_met(req, v) for v in per]))
        rows.append({**req.to_dict(), "label": req.label, "initial": initial, "tuned": tuned,
                     "met": _met(req, tuned), "fraction": fraction})
    hard = [r for r in rows if r["kind"] == "hard"]
    return Verdict(rows=rows, all_hard_met=all(r["met"] for r in hard))


def summary_line(v: Verdict) -> str:
    """``3 of 4 hard requirements met on the held-out evaluation; not met: overshoot_pct <= 10
    (odd, median, hard): tuned 43``."""
    hard = [r for r in v.rows if r["kind"] == "hard"]
    soft = [r for r in v.rows if r["kind"] == "soft"]
    met = [r for r in hard if r["met"]]
    line = f"{len(met)} of {len(hard)} hard requirements met on the held-out evaluation"
    if soft:
        line += f"; {sum(r['met'] for r in soft)} of {len(soft)} soft met"
    failed = [r for r in hard if not r["met"]]
    if failed:
        line += "; not met: " + "; ".join(f"{r['label']}: tuned {r['tuned']:.4g}"
                                          for r in failed[:3])
        if len(failed) > 3:
            line += f" (and {len(failed) - 3} more)"
    return line


def format_verdict(v: Verdict) -> str:
    """A text table: requirement, initial, tuned, met, and the share of held-out scenarios on
    which the scenario's own value meets the bound (about half for a median bound met just)."""
    width = max([len(r["label"]) for r in v.rows] + [11])
    head = f"{'requirement':<{width}} {'initial':>11} {'tuned':>11}  met  share"
    lines = [head, "-" * len(head)]
    for r in v.rows:
        lines.append(f"{r['label']:<{width}} {r['initial']:11.4g} {r['tuned']:11.4g}  "
                     f"{'yes' if r['met'] else 'NO ':3}  {100 * r['fraction']:4.0f}%")
    return "\n".join(lines)


# --------------------------------------------------------------------- the verdict of a run
class Judgement:
    """What :func:`judge` decided: the verdict, the evaluation of the weights it returns (the
    tuned ones, or a fallback), the requirements with their exact bounds, and a note saying
    what happened when the tuned weights were not kept (else ``None``)."""

    def __init__(self, verdict: Verdict, evaluation, requirements, note, result):
        self.verdict, self.evaluation, self.requirements = verdict, evaluation, requirements
        self.note, self.result = note, result


def exact_requirements(problem, evaluation) -> tuple[Requirement, ...]:
    """The requirements as the verdict judges them: the user's, or the no-regret template with
    the initial weights' exact held-out values as bounds (goals whose initial value is not
    finite, e.g. a level never reached, are dropped: nothing to be no worse than)."""
    reqs = problem.requirements
    if not problem.no_regret:
        return tuple(reqs)
    batch, nominal = evaluation.requirement_values["initial"]
    bounds = no_regret_bounds(reqs, values_of(reqs, batch, nominal),
                              problem.config.robot.torque_limit)
    keep = [k for k, b in enumerate(bounds) if np.isfinite(b)]
    return with_bounds([reqs[k] for k in keep], bounds[keep])


def _verdict_of(reqs, evaluation, tuned_values=None) -> Verdict:
    values = dict(evaluation.requirement_values)
    if tuned_values is not None:
        values["tuned"] = tuned_values
    return verdict(reqs, {k: v[0] for k, v in values.items()},
                   {k: v[1] for k, v in values.items()})


def _hard_met(v: Verdict) -> int:
    return sum(r["met"] for r in v.rows if r["kind"] == "hard")


def judge(objective, result, evaluation, say=print) -> Judgement:
    """The verdict of a run on the held-out evaluation, and the weights it returns.

    Tuned weights that meet every hard requirement are returned. Otherwise the other candidates
    (``FitResult.candidates``: the other starts' best, then the parameters every
    ``checkpoint_every`` steps, each by training loss; then the initial weights) are judged the
    same way, and the run says which it returns:

    - under the no-regret default, the first that meets every guard (the initial weights at
      worst: they always do), so the run can only improve or stay;
    - with user requirements, the first that meets more hard requirements than the tuned
      weights and as many as any candidate (a tuner that broke a requirement the start met
      does not hand that back); if none meets more, the tuned weights, and the verdict says
      what is not met.

    Selecting on the held-out scenarios makes the verdict of a fallback optimistic by that
    choice (docs/design.md#D15)."""
    problem = objective.problem
    reqs = exact_requirements(problem, evaluation)
    v = _verdict_of(reqs, evaluation)
    if v.all_hard_met:
        return Judgement(v, evaluation, reqs, None, result)
    broken = [r["label"] for r in v.rows if r["kind"] == "hard" and not r["met"]]
    # One rule serves both cases: the first candidate meeting the most hard requirements (more
    # than the tuned weights). Under no regret the initial weights meet every guard, so that
    # is the first candidate that meets them all.
    others = [(f"candidate {k + 2} by training loss ({loss:.4g})", params,
               lambda p=params: objective.exact(p))
              for k, (loss, params) in enumerate(c for c in result.candidates
                                                 if c[1] is not result.best_params)]
    others.append(("the initial weights", result.initial_params,
                   lambda: evaluation.requirement_values["initial"]))
    chosen, what, best_met = None, None, _hard_met(v)
    for label, params, values in others:
        cand = _verdict_of(reqs, evaluation, values())
        if _hard_met(cand) > best_met:
            chosen, what, best_met = params, label, _hard_met(cand)
            if cand.all_hard_met:
                break
    if chosen is None:  # user requirements, and no candidate meets more of them
        return Judgement(v, evaluation, reqs, None, result)
    n_hard = sum(r["kind"] == "hard" for r in v.rows)
    if problem.no_regret:
        note = (f"the tuned weights break {len(broken)} guarded metric(s) on the held-out "
                f"evaluation ({'; '.join(broken[:3])}{' ...' if len(broken) > 3 else ''}); "
                f"returning {what}, which break none")
    else:
        note = (f"the tuned weights meet {_hard_met(v)} of {n_hard} hard requirements on the "
                f"held-out evaluation; returning {what}, which meet {best_met}")
    say(f"tune-gains: {note}")
    result = result._replace(best_params=chosen)
    evaluation = objective.evaluate(result, say)
    return Judgement(_verdict_of(reqs, evaluation), evaluation, reqs, note, result)


def write_verdict(out, judgement: Judgement) -> tuple[str, ...]:
    """``requirements.json`` (one row per requirement: its keys, ``initial``, ``tuned``,
    ``met``, ``fraction``; the summary line and what was returned) and ``requirements.png``."""
    import json
    from pathlib import Path

    from tuning.io import atomic_write_text

    v = judgement.verdict
    data = {"summary": summary_line(v), "all_hard_met": v.all_hard_met,
            "no_regret_default": bool(judgement.result.config.no_regret
                                      and not judgement.result.config.requirements),
            "note": judgement.note, "rows": v.rows}
    atomic_write_text(Path(out) / "requirements.json", json.dumps(data, indent=2,
                                                                  allow_nan=True))
    plot_verdict(judgement, Path(out) / "requirements.png")
    return ("requirements.json", "requirements.png")


def plot_verdict(judgement: Judgement, path) -> None:
    """Each requirement's normalized value (``g <= 1``: met) over the held-out scenarios for the
    initial and the returned weights (box: quartiles, whiskers: 5-95 %) and, as a diamond, the
    value the verdict judges (the nominal plant's, or the statistic over scenarios: a worst case
    lies beyond the whiskers), the bound at 1; values clipped to [-5, 5]."""
    from tuning.report import pyplot, write_figure

    plt = pyplot()
    reqs = judgement.requirements
    values = judgement.evaluation.requirement_values
    fig, ax = plt.subplots(figsize=(10, 1.2 + 0.32 * max(len(reqs), 1)),
                           constrained_layout=True)
    for k, r in enumerate(reqs):
        for j, (name, color) in enumerate((("initial", "C0"), ("tuned", "C1"))):
            batch, nominal = values[name]
            y = len(reqs) - 1 - k + (0.18 if j == 0 else -0.18)
            if r.over == "nominal":
                g = [float(normalized(worst_of(r, np.asarray(nominal[r.metric])), r))]
                ax.plot(g, [y], "D", color=color, ms=5)
            else:
                g = normalized(worst_of(r, np.asarray(batch[r.metric], dtype=float)), r)
                g = np.clip(g[np.isfinite(g)], -5.0, 5.0)
                if g.size:
                    bp = ax.boxplot([g], positions=[y], orientation="horizontal", widths=0.28,
                                    whis=(5, 95), showfliers=False, patch_artist=True)
                    for part in bp["boxes"]:
                        part.set_facecolor(color)
                        part.set_alpha(0.6)
                # the value the verdict judges (the statistic over scenarios), as a diamond
                judged = float(normalized(value_of(r, batch, nominal), r))
                ax.plot([np.clip(judged, -5.0, 5.0)], [y], "D", color=color, ms=5,
                        markeredgecolor="k")
            ax.plot([], [], "s", color=color, label=name if k == 0 else None)
    ax.axvline(1.0, color="k", lw=1, ls="--", label="bound (g = 1)")
    ax.set_yticks(range(len(reqs)))
    ax.set_yticklabels([r.label for r in reversed(reqs)], fontsize=7)
    ax.set_xlabel("normalized value g (<= 1: met; 1 + (value - bound) / |bound| for a max)")
    ax.set_title(summary_line(judgement.verdict), fontsize=8)
    ax.plot([], [], "D", color="w", markeredgecolor="k", ms=5,
            label="judged value (nominal, or the statistic)")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3, axis="x")
    write_figure(fig, path)
