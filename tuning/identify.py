"""Which plant did the paper use? Fitting plant parameters to the Section V table (D17).

The paper prints the rise times and overshoots of Figs. 4 and 5 (16 numbers,
:data:`jglocal.regulation.PAPER_METRICS`) and the weights that produced them, but none of its
plant's parameters. This module asks the inverse question through the whole differentiable
pipeline: eq. (4) at a parametrized operating point -> local CAREs -> the hierarchical gain ->
the D7 regulation -> step metrics, for both figures' weights at once.

Pieces, each pure and jittable (the caller vmaps over starts and readings):

* :data:`PARAMS` and :func:`to_physical` / :func:`to_theta`: the twelve parameters the paper
  leaves open, each kept inside a stated physical range by a logistic map of an unconstrained
  ``theta`` (log-scaled for the positive ones);
* :data:`READINGS` and :func:`reading`: the ambiguous readings of the paper that docs/design.md
  decides (D1, D3, D4, D5, D9) as data, so that one compiled function serves all of them;
* :func:`table`: the 16 numbers (exact metrics, or their surrogates at a temperature);
* :func:`residuals` and :func:`loss`: log-ratio residuals against the paper's table;
* :func:`fit_gradient` (optax Adam through the surrogates, annealed towards the exact metrics),
  :func:`fit_evolution` (a gradient-free (1 + lambda) evolution strategy on the exact metrics,
  the cross-check), and :func:`identifiability` (Gauss-Newton Hessian in log parameters).

``experiments/identify_plant.py`` runs it on the paper's table; ``tests/test_identify.py``
recovers a known plant from its own table.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import Array

from jglocal import metrics
from jglocal import regulation as reg
from jglocal.linearize import linearize
from jglocal.params import (
    OperatingPoint,
    Plant,
    Tire,
    Weights,
    complete_graph,
    default_plant,
    paper_weights,
    ring_graph,
)
from jglocal.riccati import CareStatus, solve_care
from jglocal.rollout import rollout_segments

__all__ = [
    "Param",
    "PARAMS",
    "PARAM_NAMES",
    "READINGS",
    "Reading",
    "reading",
    "stack_readings",
    "to_physical",
    "to_theta",
    "local_coordinates",
    "plant_of",
    "closed_loop",
    "simulate",
    "Table",
    "table",
    "paper_table",
    "residuals",
    "loss",
    "exact_loss",
    "default_theta",
    "sample_starts",
    "feasible_starts",
    "exact_losses",
    "GradientFit",
    "PolishFit",
    "polish",
    "exact_residuals",
    "fit_gradient",
    "EvolutionFit",
    "fit_evolution",
    "Identifiability",
    "identifiability",
    "invariant_direction",
    "FIGURES",
    "WHEELS",
    "SIGNALS",
    "OVERSHOOT_OFFSET",
    "MAX_POLE",
]

FIGURES = ("fig4", "fig5")
WHEELS = ("odd", "even")
SIGNALS = ("Fx", "Fy")
NUM_WHEELS = 4


class Param(NamedTuple):
    """One fitted plant parameter: its range ``[lo, hi]`` (kept by the logistic map), whether
    it is mapped on a log scale, its unit, and what it is."""

    name: str
    lo: float
    hi: float
    log: bool
    unit: str
    about: str


#: The parameters the paper leaves open (D17), in the order of ``theta``. The ranges are wide
#: physical bounds for a wheeled robot, not a prior: the fit may end anywhere inside them.
PARAMS: tuple[Param, ...] = (
    Param("m", 5.0, 500.0, True, "kg", "vehicle mass"),
    Param("r", 0.02, 0.3, True, "m", "wheel radius"),
    Param("I_w", 1e-4, 0.5, True, "kg m^2", "wheel spin inertia"),
    Param("omega", 2.0, 200.0, True, "rad/s", "operating wheel speed omega_i"),
    Param("tau_x", 1e-4, 0.2, True, "s", "tire relaxation time, x axis"),
    Param("tau_y", 1e-4, 0.2, True, "s", "tire relaxation time, y axis"),
    Param("S_tx", 10.0, 1e5, True, "N", "tire driving stiffness S_t, x axis"),
    Param("S_ty", 10.0, 1e5, True, "N", "tire driving stiffness S_t, y axis"),
    Param("b_x", -2000.0, 2000.0, False, "N", "tire force offset b, x axis"),
    Param("b_y", -2000.0, 2000.0, False, "N", "tire force offset b, y axis"),
    Param("omega_dot", -100.0, 100.0, False, "rad/s^2", "operating wheel acceleration"),
    Param("phi_dot", -2.0, 2.0, False, "rad/s", "operating yaw rate"),
)
PARAM_NAMES = tuple(p.name for p in PARAMS)
_LO = np.array([math.log(p.lo) if p.log else p.lo for p in PARAMS])
_HI = np.array([math.log(p.hi) if p.log else p.hi for p in PARAMS])
_LOG = np.array([p.log for p in PARAMS])

#: Overshoot residuals compare ``overshoot + 1`` percentage point (D17): a log ratio that treats
#: 0.2 % against 1 % as a real difference without letting 0.01 % against 0.2 % dominate.
OVERSHOOT_OFFSET = 1.0


def to_physical(theta: Array) -> Array:
    """``theta: [..., 12]`` (unconstrained) -> physical parameters ``[..., 12]`` in SI units:
    ``lo + (hi - lo) sigmoid(theta)``, on ``log`` scale for the positive parameters."""
    z = jnp.asarray(_LO) + jnp.asarray(_HI - _LO) * jax.nn.sigmoid(theta)
    return _from_local(z)


def to_theta(physical) -> np.ndarray:
    """The inverse of :func:`to_physical` (numpy). ``ValueError`` naming the parameter when a
    value lies outside its range."""
    p = np.asarray(physical, dtype=float)
    if p.shape[-1:] != (len(PARAMS),):
        raise ValueError(f"physical parameters must have a last axis of {len(PARAMS)} "
                         f"({', '.join(PARAM_NAMES)}), got shape {p.shape}")
    for k, spec in enumerate(PARAMS):
        v = p[..., k]
        if not np.all((v > spec.lo) & (v < spec.hi)):
            raise ValueError(f"{spec.name} = {v} lies outside its range ({spec.lo}, {spec.hi}) "
                             f"{spec.unit}")
    z = np.where(_LOG, np.log(np.where(_LOG, p, 1.0)), p)
    u = (z - _LO) / (_HI - _LO)
    return np.log(u) - np.log1p(-u)


def local_coordinates(physical: Array) -> Array:
    """The coordinates identifiability is reported in: ``log p`` for the positive parameters
    (a step of 0.1 is 10 %), ``p`` itself for the signed ones."""
    return jnp.where(jnp.asarray(_LOG), jnp.log(jnp.where(jnp.asarray(_LOG), physical, 1.0)),
                     physical)


def _from_local(z: Array) -> Array:
    log = jnp.asarray(_LOG)
    # exp only where the coordinate is a log: exp(1500) of a signed one is inf, and its zero
    # weight in the where would still make a NaN gradient.
    return jnp.where(log, jnp.exp(jnp.where(log, z, 0.0)), z)


class Reading(NamedTuple):
    """One reading of the paper's ambiguous points, as arrays (vmappable):

    K: ``[N, N]`` information structure (D3; eq. 7 of the paper's Fig. 2 graph);
    Gamma: ``[N, N]`` physical interconnection (D1: ``Gamma_ii = 1`` when the coupling sum
    includes the wheel itself);
    G1, G2: ``[N, N]``, ``R_g = r_g1 G1 + r_g2 G2`` (D5: ``K`` and ``diag K``; eq. 13 as
    printed: ``1 1^T`` and ``I``);
    r_l_power: ``R_l,i = R_i ** r_l_power`` in eq. (17) (D4: -1);
    rise_lo, rise_hi: the rise-time levels (D9: 0.1, 0.9);
    feedforward: 1 when the Sec. V run holds ``x*`` by a feed-forward (D7's regulation in error
    coordinates), 0 when it does not: ``u = F (x - x*)`` drives eq. (4) with its ``f`` from
    ``x = 0``, and each signal is measured against the value it settles at (MATLAB's
    ``stepinfo`` default), not against ``x*``.
    """

    K: Array
    Gamma: Array
    G1: Array
    G2: Array
    r_l_power: Array
    rise_lo: Array
    rise_hi: Array
    feedforward: Array


#: name -> (what changes against docs/design.md, the label that decides it). ``design`` is the
#: project's own reading; every other entry switches exactly one decision.
READINGS: dict[str, tuple[str, str]] = {
    "design": ("docs/design.md as it stands: D1, D3, D4, D5, D9", "-"),
    "no_self_coupling": ("the coupling sum of eq. (4) excludes j = i (Gamma_ii = 0)", "D1"),
    "ring_graph": ("Fig. 2's information graph is the ring 1-2-3-4-1, not complete", "D3"),
    "eq13_rg": ("R_g as printed in eq. (13): r_g1 1 1^T + r_g2 I", "D5"),
    "r_l_literal": ("eq. (17)'s R_l,i is R_i itself, not its inverse", "D4"),
    "rise_0_100": ("rise time from 0 to 100 % of the step, not 10 to 90 %", "D9"),
    "no_feedforward": ("no feed-forward holds x*: u = F (x - x*) on eq. (4) with f, each "
                       "signal measured against where it settles", "D7"),
}


def reading(name: str) -> Reading:
    """The :class:`Reading` called ``name`` (one of :data:`READINGS`), for the paper's four
    wheels."""
    if name not in READINGS:
        raise ValueError(f"unknown reading {name!r}; expected one of {sorted(READINGS)}")
    N = NUM_WHEELS
    K = complete_graph(N) if name != "ring_graph" else ring_graph(N)
    Gamma = jnp.ones((N, N))
    if name == "no_self_coupling":
        Gamma = Gamma - jnp.eye(N)
    if name == "eq13_rg":
        G1, G2 = jnp.ones((N, N)), jnp.eye(N)
    else:
        G1, G2 = K, jnp.diag(jnp.diag(K))
    r_l_power = 1.0 if name == "r_l_literal" else -1.0
    lo, hi = (0.0, 1.0) if name == "rise_0_100" else (0.1, 0.9)
    return Reading(K=jnp.asarray(K, float), Gamma=Gamma, G1=jnp.asarray(G1, float),
                   G2=jnp.asarray(G2, float), r_l_power=jnp.asarray(r_l_power),
                   rise_lo=jnp.asarray(lo), rise_hi=jnp.asarray(hi),
                   feedforward=jnp.asarray(0.0 if name == "no_feedforward" else 1.0))


def stack_readings(names) -> Reading:
    """The readings ``names`` stacked on a leading axis (for ``vmap``)."""
    return jax.tree_util.tree_map(lambda *x: jnp.stack(x), *(reading(n) for n in names))


def plant_of(physical: Array, rd: Reading) -> Plant:
    """The eq. (4) design plant at the Sec. V operating point (phi = 0, equal wheels) with the
    parameters ``physical: [12]`` (order :data:`PARAMS`) and the reading's ``K`` and ``Gamma``.
    No validation: the logistic map keeps every value in its range."""
    m, r, I_w, omega, tau_x, tau_y, S_tx, S_ty, b_x, b_y, omega_dot, phi_dot = (
        physical[k] for k in range(len(PARAMS)))
    N = rd.K.shape[0]
    ones = jnp.ones((N, 1))
    nominal = default_plant()
    vehicle = nominal.vehicle._replace(m=m, r=r, I_w=I_w)
    tire = Tire(tau=ones * jnp.stack([tau_x, tau_y]), S_t=ones * jnp.stack([S_tx, S_ty]),
                b=ones * jnp.stack([b_x, b_y]))
    op = OperatingPoint(omega=jnp.full((N,), omega), omega_dot=jnp.full((N,), omega_dot),
                        phi=jnp.asarray(0.0), phi_dot=phi_dot)
    return Plant(vehicle=vehicle, tire=tire, op=op, K=rd.K, Gamma=rd.Gamma)


def closed_loop(plant: Plant, weights: Weights, rd: Reading) -> tuple[Array, Array, Array, Array]:
    """The Sec. V closed loop under reading ``rd``: ``(A_cl [4N, 4N], F [N, 4N], r [4N], ok)``
    with ``e' = A_cl e + r`` for ``e = x - x*``: ``r = 0`` under D7's feed-forward, else
    ``A_net x* + f`` (no torque holds the references). A closed loop with a pole faster than
    :data:`MAX_POLE` is not ``ok`` either.

    The local CAREs (eq. 12) are those of :mod:`jglocal.hlqr`; the gain is D5's collected form
    ``F = -R_total B^T P_l`` with ``R_total = diag(R_i ** r_l_power) + r_g1 G1 + r_g2 G2
    + r_pg1 Gamma + r_pg2 diag(Gamma)``, which for the ``design`` reading is exactly
    :func:`jglocal.hlqr.design_traced`'s eq. (9) gain (a test checks it). ``ok``: the operating
    point is regular, every local CARE succeeded and the closed loop is Hurwitz."""
    lin = linearize(plant)
    sols = jax.vmap(lambda a, b, Q, R: solve_care(a, b, Q, R, check=False))(
        lin.a, lin.b, weights.Q, weights.R)
    N = plant.K.shape[0]
    R_l = jnp.exp(rd.r_l_power * jnp.log(weights.R[:, 0, 0]))
    R_total = (jnp.diag(R_l) + weights.r_g1 * rd.G1 + weights.r_g2 * rd.G2
               + weights.r_pg1 * plant.Gamma + weights.r_pg2 * jnp.diag(jnp.diag(plant.Gamma)))
    bTP = jnp.einsum("iab,iac->ibc", lin.b, sols.P)[:, 0, :]  # [N, 4]: b_i^T P_i
    BtP = (jnp.eye(N)[:, :, None] * bTP[:, None, :]).reshape(N, -1)  # B^T P_l, [N, 4N]
    F = -R_total @ BtP
    A_cl = lin.A_net + lin.B @ F
    poles = jnp.linalg.eigvals(jax.lax.stop_gradient(A_cl))
    ok = (lin.op_ok & jnp.all(sols.status == CareStatus.OK) & (jnp.max(jnp.real(poles)) < 0)
          & (jnp.max(jnp.abs(poles)) < MAX_POLE))
    x_star = reg.targets(N).reshape(-1)
    r = (1.0 - rd.feedforward) * (lin.A_net @ x_star + lin.f.reshape(-1))
    return A_cl, F, r, ok


def simulate(A_cl: Array, r: Array, segments=reg.QUICK_GRID) -> tuple[Array, Array]:
    """The Sec. V run ``e' = A_cl e + r``, ``e(0) = -x*``, exactly discretized (the affine term
    rides along as a constant state). Returns ``x: [T, N, 4]`` and the value it settles at,
    ``x* - A_cl^{-1} r: [N, 4]`` (``x*`` when ``r = 0``, D7)."""
    x_star = reg.targets(NUM_WHEELS)
    n = A_cl.shape[0]
    A_aug = jnp.zeros((n + 1, n + 1)).at[:n, :n].set(A_cl).at[:n, n].set(r)
    e0 = jnp.concatenate([-x_star.reshape(-1), jnp.ones(1)])
    E = rollout_segments(A_aug, e0, segments)[:, :n]
    settled = x_star - jnp.linalg.solve(A_cl, r).reshape(x_star.shape)
    return E.reshape(-1, *x_star.shape) + x_star, settled


#: rad/s. A closed loop with a faster pole counts as failed (D17): a thousand times faster than
#: the paper's fastest rise (0.5 ms), and beyond it the exact discretization of the stiff,
#: far-from-normal closed loop overflows at the grids' step sizes.
MAX_POLE = 1e6


class Table(NamedTuple):
    """The Section V table: ``rise_ms`` and ``overshoot_pct``, each ``[2, 2, 2]`` (figure
    fig4/fig5, wheel odd/even, signal F_x/F_y), and ``ok: [2]`` per figure (:func:`closed_loop`)."""

    rise_ms: Array
    overshoot_pct: Array
    ok: Array


def table(theta: Array, rd: Reading, segments=reg.QUICK_GRID, temperature=None) -> Table:
    """The 16 numbers of the paper's table for the plant ``to_physical(theta)`` under ``rd``:
    exact interpolated metrics (D9) when ``temperature`` is None, else their surrogates."""
    plant = plant_of(to_physical(theta), rd)
    rows = jnp.asarray(list(reg.REPORTED_WHEELS.values()))
    cols = jnp.asarray(list(reg.SIGNALS.values()))
    rise, over, oks = [], [], []
    for name in FIGURES:
        A_cl, _, r, ok = closed_loop(plant, paper_weights(name), rd)
        x, settled = simulate(A_cl, r, segments)
        y, y_final = x[:, rows][:, :, cols], settled[rows][:, cols]
        t = jnp.asarray(reg.time_grid(segments))
        limits = (rd.rise_lo, rd.rise_hi)
        if temperature is None:
            m = metrics.step_info(t, y, 0.0, y_final, rise_limits=limits)
        else:
            m = metrics.soft_step_info(t, y, 0.0, y_final, temperature=temperature,
                                       rise_limits=limits)
        rise.append(1e3 * m.rise_time)
        over.append(m.overshoot)
        oks.append(ok)
    return Table(rise_ms=jnp.stack(rise), overshoot_pct=jnp.stack(over), ok=jnp.stack(oks))


def paper_table() -> Table:
    """The paper's table (:data:`jglocal.regulation.PAPER_METRICS`) as a :class:`Table`."""
    rise = np.array([[[reg.PAPER_METRICS[(f, w, s)][0] for s in SIGNALS] for w in WHEELS]
                     for f in FIGURES])
    over = np.array([[[reg.PAPER_METRICS[(f, w, s)][1] for s in SIGNALS] for w in WHEELS]
                     for f in FIGURES])
    return Table(rise_ms=jnp.asarray(rise), overshoot_pct=jnp.asarray(over),
                 ok=jnp.ones(2, bool))


def residuals(model: Table, target: Table) -> Array:
    """``[16]``: the 8 rise-time log ratios ``log(rise / rise*)``, then the 8 overshoot ones
    ``log((os + 1) / (os* + 1))`` (D17), in the order figure, wheel, signal."""
    r_rise = jnp.log(model.rise_ms / target.rise_ms).reshape(-1)
    r_os = jnp.log((model.overshoot_pct + OVERSHOOT_OFFSET)
                   / (target.overshoot_pct + OVERSHOOT_OFFSET)).reshape(-1)
    return jnp.concatenate([r_rise, r_os])


def loss(theta: Array, rd: Reading, target: Table, temperature, segments=reg.QUICK_GRID) -> Array:
    """Mean squared residual on the surrogates at ``temperature``; ``inf`` where a figure's
    closed loop fails (:func:`closed_loop`), so that optimizers reject the step."""
    model = table(theta, rd, segments, temperature)
    value = jnp.mean(residuals(model, target) ** 2)
    return jnp.where(jnp.all(model.ok) & jnp.isfinite(value), value, jnp.inf)


def exact_loss(theta: Array, rd: Reading, target: Table, segments=reg.QUICK_GRID) -> Array:
    """Mean squared residual on the exact metrics (``inf`` where a closed loop fails or a level
    is never reached)."""
    model = table(theta, rd, segments)
    value = jnp.mean(residuals(model, target) ** 2)
    return jnp.where(jnp.all(model.ok) & jnp.isfinite(value), value, jnp.inf)


def default_theta() -> np.ndarray:
    """``theta`` of the default plant (D8): m = 50 kg, r = 0.05 m, I_w = 0.005 kg m^2,
    omega = 20 rad/s, tau = (0.01, 0.02) s, S_t = 983.9 N, b = 52.6 N, no acceleration or yaw
    rate."""
    p = default_plant()
    S_t, b = np.asarray(p.tire.S_t[0]), np.asarray(p.tire.b[0])
    return to_theta([50.0, 0.05, 0.005, 20.0, 0.01, 0.02, S_t[0], S_t[1], b[0], b[1], 0.0, 0.0])


def sample_starts(key: Array, num: int, *, include_default: bool = True,
                  margin: float = 0.05) -> np.ndarray:
    """``[num, 12]`` starts: the default plant first (when ``include_default``), then points
    uniform in the logistic coordinate on ``[margin, 1 - margin]`` of every range (log-uniform
    for the positive parameters)."""
    u = np.asarray(jax.random.uniform(key, (num, len(PARAMS)), minval=margin,
                                      maxval=1.0 - margin))
    theta = np.log(u) - np.log1p(-u)
    if include_default and num > 0:
        theta[0] = default_theta()
    return theta


# Compiled once per shape and grid, shared by every call (experiments and tests call the fits
# several times): the grid is static, everything else is an argument.
_losses_one_reading = jax.jit(jax.vmap(lambda th, rd, target, segments: exact_loss(
    th, rd, target, segments), in_axes=(0, None, None, None)), static_argnums=3)
_losses = jax.jit(jax.vmap(lambda th, rd, target, segments: exact_loss(
    th, rd, target, segments), in_axes=(0, 0, None, None)), static_argnums=3)


def exact_losses(theta, rd: Reading, target: Table, segments=reg.QUICK_GRID) -> np.ndarray:
    """``[B]`` :func:`exact_loss` of a batch ``theta: [B, 12]`` with one reading each."""
    return np.asarray(_losses(jnp.asarray(theta), rd, target, segments))


def feasible_starts(key: Array, num: int, rd: Reading, target: Table, *,
                    include_default: bool = True, segments=reg.QUICK_GRID, free=None,
                    max_rounds: int = 20) -> tuple[np.ndarray, int]:
    """``([num, 12], drawn)``: the first ``num`` of :func:`sample_starts`' points (the default
    plant first, when it is feasible) whose exact loss under ``rd`` is finite (both closed
    loops stable, every level reached), and how many points were drawn to find them.
    Parameters not ``free`` (``[12]`` bool) take the default plant's value. ``RuntimeError``
    when ``max_rounds`` rounds of ``4 num`` draws do not find enough."""
    held = np.zeros(len(PARAMS), bool) if free is None else ~np.asarray(free, bool)
    kept, drawn = [], 0
    for round_ in range(max_rounds):
        key, sub = jax.random.split(key)
        cand = sample_starts(sub, 4 * num, include_default=include_default and round_ == 0)
        cand[:, held] = default_theta()[held]
        ok = np.isfinite(np.asarray(_losses_one_reading(jnp.asarray(cand), rd, target,
                                                        segments)))
        for k in range(len(cand)):
            drawn += 1
            if ok[k]:
                kept.append(cand[k])
            if len(kept) == num:
                return np.stack(kept), drawn
    raise RuntimeError(f"found {len(kept)} of {num} feasible starts in {drawn} draws")


# ----------------------------------------------------------------------------------------------
# Fits. Both take a batch of starts ``theta0: [B, 12]`` with one reading each (``rd`` stacked on
# the same leading axis) and run them side by side (vmap).


class GradientFit(NamedTuple):
    """Result of :func:`fit_gradient`, per start: ``theta [B, 12]``, the point of lowest *exact*
    loss met on the way, that loss ``loss [B]`` (on the fitting grid), ``rejected [B]`` steps
    (non-finite loss: the step was undone and the learning rate halved), and
    ``history [steps, B]`` of the surrogate loss and ``exact_history [steps, B]`` of the exact
    one."""

    theta: np.ndarray
    loss: np.ndarray
    rejected: np.ndarray
    history: np.ndarray
    exact_history: np.ndarray
    interrupted: bool = False


def temperature_schedule(steps: int, start: float, end: float) -> np.ndarray:
    """Geometric annealing of the surrogate temperature from ``start`` to ``end`` (D17)."""
    return np.geomspace(start, end, max(steps, 1))


def _loss_and_exact(theta, rd, target, temperature, segments):
    """The surrogate loss (differentiated) and, from the same rollout, the exact one."""
    plant_table = table(theta, rd, segments, temperature)
    value = jnp.mean(residuals(plant_table, target) ** 2)
    ok = jnp.all(plant_table.ok)
    value = jnp.where(ok & jnp.isfinite(value), value, jnp.inf)
    exact = jax.lax.stop_gradient(exact_loss(theta, rd, target, segments))
    return value, exact


_ADAM = optax.scale_by_adam()


@partial(jax.jit, static_argnums=5)
def _adam_step(carry, temp, rd, target, free, segments):
    """One Adam step of every start (:func:`fit_gradient`)."""
    theta, good, opt_state, lr, best_theta, best = carry

    def one(theta_i, rd_i):
        return jax.value_and_grad(_loss_and_exact, has_aux=True)(theta_i, rd_i, target, temp,
                                                                 segments)

    (value, exact), grad = jax.vmap(one)(theta, rd)
    finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(grad), axis=-1)
    improved = jnp.isfinite(exact) & (exact < best)
    best = jnp.where(improved, exact, best)
    best_theta = jnp.where(improved[:, None], theta, best_theta)
    grad = jnp.where(finite[:, None] & free, grad, 0.0)
    updates, new_state = _ADAM.update(grad, opt_state)
    B = theta.shape[0]
    # a rejected start keeps its moments (Adam's count is shared and only ever grows)
    new_state = jax.tree_util.tree_map(
        lambda new, old: jnp.where(finite.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)
        if new.ndim >= 1 and new.shape[:1] == (B,) else new, new_state, opt_state)
    base = jnp.where(finite[:, None], theta, good)
    lr = jnp.where(finite, lr, 0.5 * lr)
    new_theta = base - lr[:, None] * jnp.where(finite[:, None], updates, 0.0)
    return (new_theta, base, new_state, lr, best_theta, best), (value, exact, ~finite)


def fit_gradient(theta0, rd: Reading, target: Table, *, steps: int = 300,
                 learning_rate: float = 0.05, temperature: tuple[float, float] = (0.05, 0.002),
                 segments=reg.QUICK_GRID, free=None,
                 progress: Callable[[int, np.ndarray], None] | None = None) -> GradientFit:
    """Adam on :func:`loss`, every start at once, with the surrogate temperature annealed
    geometrically over the steps so that the loss converges to the exact metrics' (D17). The
    result is, per start, the point of lowest exact loss visited.

    A step whose loss is not finite (a closed loop that fails) is undone for that start and its
    learning rate halved. ``free`` (``[12]`` or ``[B, 12]`` bool, default all) holds the other
    parameters at their start. ``progress(step, best_exact_losses)`` is called every 10 steps.
    Ctrl-C ends the fit early and returns what it has (``interrupted`` in the result)."""
    theta0 = jnp.asarray(theta0)
    B = theta0.shape[0]
    free = jnp.broadcast_to(jnp.ones(len(PARAMS), bool) if free is None else jnp.asarray(free),
                            theta0.shape)
    temps = temperature_schedule(steps, *temperature)
    carry = (theta0, theta0, _ADAM.init(theta0), jnp.full((B,), float(learning_rate)), theta0,
             jnp.full((B,), jnp.inf))
    history, exact_history, rejected = [], [], np.zeros(B, int)
    interrupted = False
    try:
        for k in range(steps):
            carry, (value, exact, bad) = _adam_step(carry, temps[k], rd, target, free, segments)
            history.append(np.asarray(value))
            exact_history.append(np.asarray(exact))
            rejected += np.asarray(bad)
            if progress is not None and (k % 10 == 0 or k == steps - 1):
                progress(k, np.asarray(carry[5]))
    except KeyboardInterrupt:
        interrupted = True
    best_theta, best = np.array(carry[4]), np.array(carry[5])
    done = len(history)
    return GradientFit(theta=best_theta, loss=best, rejected=rejected,
                       history=np.asarray(history).reshape(done, B),
                       exact_history=np.asarray(exact_history).reshape(done, B),
                       interrupted=interrupted)


#: Starts per compiled call of :func:`polish` and :func:`fit_evolution`.
POLISH_CHUNK = 8


def _chunks(B: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Index chunks of ``POLISH_CHUNK`` over ``B`` starts, and the same padded to full length
    by repeating the last index (so one compilation serves every chunk)."""
    chunks = [np.arange(i, min(i + POLISH_CHUNK, B)) for i in range(0, B, POLISH_CHUNK)]
    return chunks, [np.concatenate([c, np.full(POLISH_CHUNK - len(c), c[-1])]) for c in chunks]


def _lm_one(theta, mu, rd_i, free_i, target, segments):
    """One Levenberg-Marquardt step of one start (:func:`polish`)."""

    def res(th):
        return exact_residuals(th, rd_i, target, segments)

    def value(r):
        v = jnp.mean(r ** 2)
        return jnp.where(jnp.isfinite(v), v, jnp.inf)

    r = res(theta)
    J = jax.jacrev(res)(theta) * free_i[None, :]
    ok = jnp.all(jnp.isfinite(J)) & jnp.all(jnp.isfinite(r))
    J, r0 = jnp.where(ok, J, 0.0), jnp.where(ok, r, 0.0)
    H = J.T @ J
    d = jnp.diag(H)
    A = H + mu * jnp.diag(d + 1e-9 * jnp.max(d) + 1e-300)
    delta = -jnp.linalg.solve(A, J.T @ r0) * free_i
    trial = theta + jnp.where(ok, delta, 0.0)
    old, new = value(r), value(res(trial))
    accept = ok & (new < old)
    return (jnp.where(accept, trial, theta), jnp.where(accept, mu / 3, mu * 4),
            jnp.where(accept, new, old))


@partial(jax.jit, static_argnums=5)
def _lm_step(theta, mu, rd, free, target, segments):
    return jax.vmap(lambda th, m, r, f: _lm_one(th, m, r, f, target, segments))(
        theta, mu, rd, free)


class PolishFit(NamedTuple):
    """Result of :func:`polish`, per start: ``theta [B, 12]``, its exact loss ``loss [B]``, the
    final damping ``damping [B]`` and ``history [iterations, B]`` of the exact loss."""

    theta: np.ndarray
    loss: np.ndarray
    damping: np.ndarray
    history: np.ndarray
    interrupted: bool = False


def exact_residuals(theta: Array, rd: Reading, target: Table, segments=reg.QUICK_GRID) -> Array:
    """``[16]`` :func:`residuals` of the exact metrics; NaN where a level is never reached, and
    all NaN where a figure's closed loop fails (an unstable loop's record still has finite
    metrics, which a least-squares step would otherwise happily improve)."""
    model = table(theta, rd, segments)
    return jnp.where(jnp.all(model.ok), residuals(model, target), jnp.nan)


def polish(theta0, rd: Reading, target: Table, *, iterations: int = 30, damping: float = 1e-2,
           segments=reg.QUICK_GRID, free=None,
           progress: Callable[[int, np.ndarray], None] | None = None) -> PolishFit:
    """Levenberg-Marquardt on the *exact* residuals, every start at once (D17): the second
    stage of the gradient fit. Adam through annealed surrogates finds the basin; on a least
    squares problem this ill-conditioned it then crawls, while Gauss-Newton steps on the 16
    residuals' Jacobian (reverse mode through the same pipeline: the interpolated metrics are
    differentiable almost everywhere) converge in tens of iterations.

    Step: ``(J^T J + mu (diag(J^T J) + 1e-9 max diag)) delta = -J^T r``; accepted when the exact
    loss falls (``mu / 3``), else undone (``mu * 4``). Parameters not ``free`` stay put."""
    theta0 = jnp.asarray(theta0)
    B, P = theta0.shape
    free = jnp.broadcast_to(jnp.ones(P, bool) if free is None else jnp.asarray(free),
                            theta0.shape)

    theta, mu = np.array(theta0), np.full((B,), float(damping))
    free = np.asarray(free)
    history, interrupted = [], False
    current = np.array(exact_losses(theta0, rd, target, segments))
    # Chunks of POLISH_CHUNK starts: a vmapped Jacobian is a batch of 16 x chunk reverse passes,
    # and XLA's CPU runtime deadlocks on such batches in the thousands (D13; seen here at 128
    # starts). Padding repeats the last start, so one compilation serves every chunk.
    chunks, padded = _chunks(B)
    try:
        for k in range(iterations):
            for c, idx in zip(chunks, padded, strict=True):
                rd_c = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], rd)
                th, m, v = _lm_step(jnp.asarray(theta[idx]), jnp.asarray(mu[idx]), rd_c,
                                    jnp.asarray(free[idx]), target, segments)
                n = len(c)
                theta[c], mu[c], current[c] = (np.asarray(th)[:n], np.asarray(m)[:n],
                                               np.asarray(v)[:n])
            history.append(current.copy())
            if progress is not None and (k % 5 == 0 or k == iterations - 1):
                progress(k, current)
    except KeyboardInterrupt:
        interrupted = True
    return PolishFit(theta=np.asarray(theta), loss=current, damping=np.asarray(mu),
                     history=np.asarray(history).reshape(len(history), B),
                     interrupted=interrupted)


def _es_one(key, parent, value, sigma, rd_i, free_i, target, offspring, segments):
    """One generation of one start (:func:`fit_evolution`)."""
    children = parent + sigma * jax.random.normal(key, (offspring, parent.shape[0])) * free_i
    values = jax.vmap(lambda th: exact_loss(th, rd_i, target, segments))(children)
    values = jnp.where(jnp.isfinite(values), values, jnp.inf)
    best = jnp.argmin(values)
    better = values[best] < value
    return (jnp.where(better, children[best], parent), jnp.where(better, values[best], value),
            jnp.where(better, sigma * 1.5, sigma * 1.5 ** -0.25))


@partial(jax.jit, static_argnums=(7, 8))
def _es_generation(key, parent, value, sigma, rd, free, target, offspring, segments):
    keys = jax.random.split(key, parent.shape[0])
    return jax.vmap(lambda k, p, v, s, r, f: _es_one(k, p, v, s, r, f, target, offspring,
                                                     segments))(keys, parent, value, sigma, rd,
                                                                free)


class EvolutionFit(NamedTuple):
    """Result of :func:`fit_evolution`, per start: ``theta [B, 12]``, its exact loss
    ``loss [B]``, the final step size ``sigma [B]`` and ``history [generations, B]``."""

    theta: np.ndarray
    loss: np.ndarray
    sigma: np.ndarray
    history: np.ndarray
    interrupted: bool = False


def fit_evolution(key: Array, theta0, rd: Reading, target: Table, *, generations: int = 150,
                  offspring: int = 8, sigma0: float = 0.5, segments=reg.QUICK_GRID, free=None,
                  progress: Callable[[int, np.ndarray], None] | None = None) -> EvolutionFit:
    """The gradient-free cross-check (D17): a (1 + lambda) evolution strategy on the *exact*
    loss, from the same starts. Each generation draws ``offspring`` Gaussian steps of size
    ``sigma`` around the parent in ``theta``; the best replaces the parent when it is better,
    and ``sigma`` grows by 1.5 on success and shrinks by 1.5^(-1/4) on failure (a success rate
    near 1/5 keeps it steady). ``free`` as in :func:`fit_gradient`; Ctrl-C ends it early."""
    theta0 = jnp.asarray(theta0)
    B, P = theta0.shape
    free = jnp.broadcast_to(jnp.ones(P, bool) if free is None else jnp.asarray(free),
                            theta0.shape)
    start_value = exact_losses(theta0, rd, target, segments)
    parent = np.array(theta0)
    value = np.where(np.isfinite(start_value), start_value, np.inf)
    sigma = np.full((B,), float(sigma0))
    free = np.asarray(free)
    chunks, padded = _chunks(B)  # a batch of starts x offspring designs: see polish
    history, interrupted = [], False
    try:
        for g in range(generations):
            key, sub = jax.random.split(key)
            for j, (c, idx) in enumerate(zip(chunks, padded, strict=True)):
                rd_c = jax.tree_util.tree_map(lambda x, idx=idx: x[idx], rd)
                out = _es_generation(jax.random.fold_in(sub, j), jnp.asarray(parent[idx]),
                                     jnp.asarray(value[idx]), jnp.asarray(sigma[idx]), rd_c,
                                     jnp.asarray(free[idx]), target, offspring, segments)
                n = len(c)
                parent[c], value[c], sigma[c] = (np.asarray(o)[:n] for o in out)
            history.append(value.copy())
            if progress is not None and (g % 10 == 0 or g == generations - 1):
                progress(g, history[-1])
    except KeyboardInterrupt:
        interrupted = True
    return EvolutionFit(theta=np.asarray(parent), loss=np.asarray(value),
                        sigma=np.asarray(sigma),
                        history=np.asarray(history).reshape(len(history), B),
                        interrupted=interrupted)


# ----------------------------------------------------------------------------------------------
# Identifiability


class Identifiability(NamedTuple):
    """What the table determines near a fit (D17), in local coordinates (``log p`` for positive
    parameters, ``p`` for signed ones):

    jacobian: ``[16, 12]`` d residual / d coordinate (exact metrics; held columns 0);
    eigenvalues: ``[12]`` of ``J^T J`` over the free coordinates (ascending, NaN-padded to 12)
    and eigenvectors ``[12, 12]`` (columns; zero rows for held coordinates);
    alone: ``[12]`` how far one coordinate can move, the others held, before the RMS residual
    rises by ``tolerance`` in quadrature; free: the same with the others free to compensate
    (``inf`` along a direction the table does not see); at_edge: ``[12]`` bool, the parameter
    sits at an end of its range and the loss would go on falling beyond it; held: ``[12]``
    bool, not fitted in this case; seen: ``[12]`` bool per eigenvector (column of
    ``eigenvectors``), False for the directions the table does not see.
    """

    jacobian: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    alone: np.ndarray
    free: np.ndarray
    tolerance: float
    at_edge: np.ndarray
    held: np.ndarray = None
    seen: np.ndarray = None


def identifiability(theta, rd: Reading, target: Table, *, segments=reg.DEFAULT_GRID,
                    free=None, tolerance: float = 0.05, rcond: float = 1e-10) -> Identifiability:
    """Gauss-Newton identifiability at ``theta``: ``J`` of the exact residuals in local
    coordinates by reverse mode (the interpolated metrics are differentiable almost
    everywhere). With ``n = 16`` residuals, moving coordinate k by ``c`` raises the mean square
    residual by ``c^2 (J^T J)_kk / n`` alone, and by ``c^2 / (n [(J^T J)^+]_kk)`` at best with
    the other *free* coordinates compensating (``free``: ``[12]`` bool, default all; a held
    one gets NaN intervals and ``held``); both are reported as the ``c`` that makes that rise
    ``tolerance^2``. Directions with eigenvalue below ``rcond`` times the largest are unseen.

    First order, at the fit: where the residuals are large (the paper's table, D17) the
    neglected second-order term is not small, and the intervals describe the local shape of the
    loss there, not a confidence.

    ``J`` is taken in ``theta`` and divided by ``dz/dtheta`` (so a parameter at an end of its
    range, where that vanishes, does not make NaN). ``at_edge`` marks a parameter at an end of
    its range that the table sees (no weight on an unseen direction) and whose loss gradient
    points out of the range: the fit would go on beyond it. (A parameter that only drifted
    there along an unseen direction is "not determined", not at an edge.) A Jacobian that is
    not finite (a level never reached at the fit) gives NaN intervals."""
    theta = jnp.asarray(theta)
    P = len(PARAMS)
    held = np.zeros(P, bool) if free is None else ~np.asarray(free, bool)
    J_theta = np.asarray(_jacobian(theta, rd, target, segments))
    r = np.asarray(exact_residuals(theta, rd, target, segments))
    sig = np.asarray(jax.nn.sigmoid(theta))
    dz = (_HI - _LO) * sig * (1.0 - sig)
    J = J_theta / np.where(dz > 0, dz, np.inf)
    J[:, held] = 0.0
    n = J.shape[0]
    nan = np.full(P, np.nan)
    if not (np.all(np.isfinite(J)) and np.all(np.isfinite(r))):
        return Identifiability(jacobian=J, eigenvalues=nan, eigenvectors=np.full((P, P), np.nan),
                               alone=nan, free=nan, tolerance=tolerance,
                               at_edge=np.zeros(P, bool), held=held)
    # the analysis runs on the free coordinates only; held ones are scattered back as NaN
    f = ~held
    Jf = J[:, f]
    H = Jf.T @ Jf
    wf, Vf = np.linalg.eigh(H)
    diag = np.diag(H)
    seen_f = wf > rcond * max(wf.max(), np.finfo(float).tiny)
    # [(J^T J)^+]_kk over the seen directions; a coordinate with weight on an unseen direction
    # can move freely along it.
    unseen_weight = np.sum(Vf[:, ~seen_f] ** 2, axis=1)
    pinv_diag = np.sum(Vf[:, seen_f] ** 2 / wf[seen_f], axis=1)
    alone, free_move = nan.copy(), nan.copy()
    alone[f] = np.where(diag > 0, tolerance * np.sqrt(n / np.where(diag > 0, diag, 1.0)),
                        np.inf)
    free_move[f] = np.where(unseen_weight > 1e-6, np.inf, tolerance * np.sqrt(n * pinv_diag))
    k = int(f.sum())
    w = np.concatenate([wf, np.full(P - k, np.nan)])
    V = np.zeros((P, P))
    V[np.ix_(f, np.arange(k))] = Vf
    seen = np.concatenate([seen_f, np.ones(P - k, bool)])  # the padding columns are not directions
    grad_z = J.T @ r  # d(mean square)/dz up to the factor 2/n
    pushing = ((sig < 1e-6) & (grad_z > 0)) | ((sig > 1.0 - 1e-6) & (grad_z < 0))
    at_edge = pushing & np.isfinite(free_move) & ~held
    return Identifiability(jacobian=J, eigenvalues=w, eigenvectors=V, alone=alone,
                           free=free_move, tolerance=tolerance, at_edge=at_edge, held=held,
                           seen=seen)


@partial(jax.jit, static_argnums=3)
def _jacobian(theta, rd, target, segments):
    return jax.jacrev(exact_residuals)(theta, rd, target, segments)


def to_theta_jnp(z: Array) -> Array:
    """``theta`` of local coordinates ``z`` (traceable; the inverse of
    ``local_coordinates(to_physical(theta))``)."""
    u = (z - jnp.asarray(_LO)) / jnp.asarray(_HI - _LO)
    return jnp.log(u) - jnp.log1p(-u)


def invariant_direction() -> np.ndarray:
    """``[12]`` in local coordinates: the direction the Section V responses cannot see (D17).

    Eq. (4) and the D7 regulation depend on ``m``, ``r``, ``I_w``, ``omega`` and ``omega_dot``
    only through ``r / (I_w omega)``, ``1 / (I_w omega)``, ``1 / (m r omega)`` and
    ``omega_dot / omega``: scaling ``omega`` and ``omega_dot`` by ``c`` and ``I_w`` and ``m`` by
    ``1 / c`` leaves every one of them, hence the table, unchanged. (``b_x`` and ``b_y`` do not
    enter at all: they sit in ``f_i``, which the regulation drops.)"""
    d = np.zeros(len(PARAMS))
    for name, sign in (("omega", 1.0), ("I_w", -1.0), ("m", -1.0)):
        d[PARAM_NAMES.index(name)] = sign
    # omega_dot is a signed (linear) coordinate: its share of the scaling is omega_dot itself,
    # so the direction is only exact at omega_dot = 0 in these coordinates.
    return d / np.linalg.norm(d)


# ----------------------------------------------------------------------------------------------
# The whole identification: cases x starts, both fits, the best per case, its identifiability.

#: The rates ``omega_dot`` and ``phi_dot`` (the issue's "if they help"): the case
#: ``design_rates_fixed`` holds them at 0, the Sec. V point, to show what they buy.
RATES = ("omega_dot", "phi_dot")


class Case(NamedTuple):
    """One fitted model: a label, the reading it uses and which parameters are free."""

    label: str
    reading: str
    free: tuple[bool, ...]


def default_cases(readings=None) -> list[Case]:
    """Every reading of :data:`READINGS` with all parameters free, plus ``design_rates_fixed``
    (the design reading with ``omega_dot = phi_dot = 0`` held, the Sec. V point)."""
    names = list(READINGS) if readings is None else list(readings)
    for name in names:
        if name not in READINGS:
            raise ValueError(f"unknown reading {name!r}; expected one of {sorted(READINGS)}")
    all_free = tuple(True for _ in PARAMS)
    cases = [Case(name, name, all_free) for name in names]
    if "design" in names:
        cases.append(Case("design_rates_fixed", "design",
                          tuple(p.name not in RATES for p in PARAMS)))
    return cases


def describe_case(case: Case) -> str:
    """What the case changes against docs/design.md, in words."""
    held = [p.name for p, f in zip(PARAMS, case.free, strict=True) if not f]
    text = READINGS[case.reading][0]
    if held:
        text = ("the design reading" if case.reading == "design" else text) + \
            f", with {' and '.join(held)} held at the default plant's value"
    return text


def _row_records(model: Table, target: Table) -> list[dict]:
    r = np.asarray(residuals(model, target))
    rows, k = [], 0
    for fi, fig in enumerate(FIGURES):
        for wi, wheel in enumerate(WHEELS):
            for si, sig in enumerate(SIGNALS):
                rise, os_ = (float(model.rise_ms[fi, wi, si]),
                             float(model.overshoot_pct[fi, wi, si]))
                p_rise, p_os = (float(target.rise_ms[fi, wi, si]),
                                float(target.overshoot_pct[fi, wi, si]))
                rows.append({"figure": fig, "wheel": wheel, "signal": sig,
                             "rise_ms": rise, "paper_rise_ms": p_rise,
                             "rise_rel_err": rise / p_rise - 1.0,
                             "overshoot_pct": os_, "paper_overshoot_pct": p_os,
                             "overshoot_diff_pp": os_ - p_os,
                             "residual_rise": float(r[k]), "residual_overshoot": float(r[8 + k])})
                k += 1
    return rows


def _params_dict(theta) -> dict:
    p = np.asarray(to_physical(jnp.asarray(theta)))
    return {name: float(v) for name, v in zip(PARAM_NAMES, p, strict=True)}


def _verdict(free: float, spec: Param, at_edge: bool = False, held: bool = False) -> str:
    """Words for an identifiability interval (local coordinates, D17)."""
    if held:
        return "held (not fitted in this case)"
    if at_edge:
        return "at an end of its range (the loss would go on falling beyond it)"
    if np.isnan(free):
        return "unknown (the Jacobian is not finite at the fit)"
    if not np.isfinite(free):
        return "not determined (a direction the table does not see)"
    if spec.log:
        factor = math.exp(free)
        if factor < 1.1:
            return f"determined to within {100 * (factor - 1):.1f} %"
        if factor < 3.0:
            return f"loosely determined (a factor {factor:.2f})"
        return f"not determined (a factor {factor:.3g} moves the table by the tolerance)"
    span = spec.hi - spec.lo
    if free < 0.05 * span:
        return f"determined to within +-{free:.3g} {spec.unit}"
    if free < 0.5 * span:
        return f"loosely determined (+-{free:.3g} {spec.unit})"
    return f"not determined (+-{free:.3g} {spec.unit}, most of its range)"


def identify(cases: list[Case], *, starts: int = 16, steps: int = 300, polish_iterations: int = 30,
             generations: int = 150, offspring: int = 8, seed: int = 0,
             learning_rate: float = 0.05,
             temperature: tuple[float, float] = (0.05, 0.002), fit_grid=reg.QUICK_GRID,
             eval_grid=reg.DEFAULT_GRID, target: Table | None = None,
             progress: Callable[[str], None] | None = None) -> dict:
    """Fit every case from the same seeded starts by gradient (:func:`fit_gradient`, then
    :func:`polish`) and by the gradient-free cross-check (:func:`fit_evolution`); score every
    end point with exact metrics on ``eval_grid``; report the best per case with its table,
    residuals and identifiability.

    Returns a JSON-ready dict: ``config``, ``paper`` (the target rows) and ``cases`` (label ->
    reading, what it changes, every start with both fits' end points and losses, ``best``). The
    target defaults to the paper's table (:func:`paper_table`), and nothing but it and the
    paper's weights enters the fit."""
    import time

    progress = partial(print, flush=True) if progress is None else progress
    for name, value in (("starts", starts), ("steps", steps),
                        ("polish_iterations", polish_iterations), ("generations", generations),
                        ("offspring", offspring)):
        if int(value) < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if not cases:
        raise ValueError("cases is empty: nothing to fit")
    target = paper_table() if target is None else target
    t0 = time.perf_counter()
    key = jax.random.PRNGKey(seed)
    start_sets, drawn = [], []
    for case in cases:  # the same key per case: the same candidate sequence, kept if feasible
        th, n = feasible_starts(key, starts, reading(case.reading), target, segments=fit_grid,
                                free=case.free)
        start_sets.append(th)
        drawn.append(n)
    theta0 = np.concatenate(start_sets)
    rd = stack_readings([c.reading for c in cases for _ in range(starts)])
    free = np.repeat(np.array([c.free for c in cases]), starts, axis=0)
    progress(f"{len(cases)} cases x {starts} starts ({time.perf_counter() - t0:.0f} s): "
             f"gradient fit, {steps} steps")

    def report(kind, total):
        def cb(k, values):
            finite = values[np.isfinite(values)]
            best = f"{finite.min():.4f}" if finite.size else "-"
            progress(f"  {kind} {k + 1}/{total}: best exact loss {best} "
                     f"({time.perf_counter() - t0:.0f} s)")
        return cb

    grad = fit_gradient(theta0, rd, target, steps=steps, learning_rate=learning_rate,
                        temperature=temperature, segments=fit_grid, free=free,
                        progress=report("gradient step", steps))
    progress(f"Levenberg-Marquardt polish on the exact metrics, {polish_iterations} iterations")
    pol = polish(grad.theta, rd, target, iterations=polish_iterations, segments=fit_grid,
                 free=free, progress=report("polish iteration", polish_iterations))
    progress(f"evolution strategy cross-check, {generations} generations")
    evo = fit_evolution(jax.random.PRNGKey(seed + 1), theta0, rd, target,
                        generations=generations, offspring=offspring, segments=fit_grid,
                        free=free, progress=report("generation", generations))

    start_eval = exact_losses(theta0, rd, target, eval_grid)
    default_eval = exact_losses(np.repeat(default_theta()[None], len(cases), axis=0),
                                stack_readings([c.reading for c in cases]), target, eval_grid)
    progress(f"Levenberg-Marquardt polish of the evolution strategy's end points "
             f"({time.perf_counter() - t0:.0f} s)")
    evo_pol = polish(evo.theta, rd, target, iterations=polish_iterations, segments=fit_grid,
                     free=free, progress=report("polish iteration", polish_iterations))
    grad_eval = exact_losses(pol.theta, rd, target, eval_grid)
    evo_eval = exact_losses(evo.theta, rd, target, eval_grid)
    evo_pol_eval = exact_losses(evo_pol.theta, rd, target, eval_grid)
    progress(f"scored on the evaluation grid ({time.perf_counter() - t0:.0f} s); "
             "identifiability of the best per case")

    out_cases = {}
    for c, case in enumerate(cases):
        sl = slice(c * starts, (c + 1) * starts)
        rows = []
        for k in range(starts):
            i = c * starts + k
            rows.append({
                "start": _params_dict(theta0[i]),
                "start_loss": float(start_eval[i]),
                "gradient": {"params": _params_dict(pol.theta[i]),
                             "loss": float(grad_eval[i]),
                             "loss_fit_grid": float(pol.loss[i]),
                             "adam_loss_fit_grid": float(grad.loss[i]),
                             "adam_params": _params_dict(grad.theta[i]),
                             "rejected_steps": int(grad.rejected[i])},
                "evolution": {"params": _params_dict(evo.theta[i]),
                              "loss_fit_grid": float(evo.loss[i]), "loss": float(evo_eval[i]),
                              "final_sigma": float(evo.sigma[i]),
                              "polished_params": _params_dict(evo_pol.theta[i]),
                              "polished_loss": float(evo_pol_eval[i])},
            })
        g, e, ep = grad_eval[sl], evo_eval[sl], evo_pol_eval[sl]
        g_best = int(np.argmin(np.where(np.isfinite(g), g, np.inf)))
        e_best = int(np.argmin(np.where(np.isfinite(e), e, np.inf)))
        ep_best = int(np.argmin(np.where(np.isfinite(ep), ep, np.inf)))
        if not (np.isfinite(g[g_best]) or np.isfinite(ep[ep_best])):
            out_cases[case.label] = {"reading": case.reading, "starts": rows, "best": None}
            continue
        # the reported fit is a local minimum: the gradient fit's, or the evolution strategy's
        # end point after the same polish (the raw cross-check stays in every start's record)
        method = "gradient" if g[g_best] <= ep[ep_best] else "evolution + polish"
        k = g_best if method == "gradient" else ep_best
        theta = (pol.theta if method == "gradient" else evo_pol.theta)[c * starts + k]
        rd_c = reading(case.reading)
        model = table(jnp.asarray(theta), rd_c, eval_grid)
        records = _row_records(model, target)
        res = np.array([[r["residual_rise"], r["residual_overshoot"]] for r in records])
        ident = identifiability(theta, rd_c, target, segments=eval_grid, free=case.free)
        unseen = (~ident.seen if ident.seen is not None else np.zeros(len(PARAMS), bool))
        out_cases[case.label] = {
            "reading": case.reading,
            "changes": describe_case(case),
            "decided_by": READINGS[case.reading][1],
            "free": [p.name for p, f in zip(PARAMS, case.free, strict=True) if f],
            "starts_drawn": drawn[c],
            "default_plant_loss": float(default_eval[c]),
            "starts": rows,
            "best": {
                "method": method, "start": k, "loss": float(min(g[g_best], ep[ep_best])),
                "rms_residual": float(np.sqrt(np.mean(res ** 2))),
                "gradient_best_loss": float(g[g_best]), "evolution_best_loss": float(e[e_best]),
                "evolution_polished_best_loss": float(ep[ep_best]),
                "params": _params_dict(theta),
                "theta": [float(v) for v in theta],
                "rows": records,
                "identifiability": {
                    "tolerance_rms": ident.tolerance,
                    "coordinates": {p.name: ("log" if p.log else "linear") for p in PARAMS},
                    "params": {p.name: {"alone": float(ident.alone[j]),
                                        "free": float(ident.free[j]),
                                        "at_edge": bool(ident.at_edge[j]),
                                        "held": bool(ident.held[j]),
                                        "verdict": _verdict(ident.free[j], p,
                                                            bool(ident.at_edge[j]),
                                                            bool(ident.held[j]))}
                               for j, p in enumerate(PARAMS)},
                    "eigenvalues": [float(v) for v in ident.eigenvalues
                                    if np.isfinite(v)],
                    "unseen_directions": [
                        {p.name: float(ident.eigenvectors[j, col]) for j, p in enumerate(PARAMS)
                         if abs(ident.eigenvectors[j, col]) > 0.05}
                        for col in np.flatnonzero(unseen)],
                },
            },
        }
    return {
        "config": {"starts": starts, "steps": steps, "polish_iterations": polish_iterations,
                   "generations": generations,
                   "offspring": offspring, "seed": seed, "learning_rate": learning_rate,
                   "temperature": list(temperature), "fit_grid": [list(s) for s in fit_grid],
                   "eval_grid": [list(s) for s in eval_grid],
                   "overshoot_offset_pp": OVERSHOOT_OFFSET,
                   "ranges": {p.name: [p.lo, p.hi, p.unit] for p in PARAMS},
                   "interrupted": bool(grad.interrupted or pol.interrupted or evo.interrupted
                                       or evo_pol.interrupted),
                   "max_pole_rad_s": MAX_POLE, "evolution_sigma0": 0.5,
                   "polish_damping": 1e-2, "unseen_rcond": 1e-10, "start_margin": 0.05,
                   "polish_chunk": POLISH_CHUNK,
                   "seconds": time.perf_counter() - t0},
        "paper": _row_records(target, target),
        "cases": out_cases,
    }
