"""The Section V experiment: regulation of all wheels to the paper's references (D7).

(The module is named for what it simulates; ``experiments/section5.py`` is the script that
reproduces the paper's Figs. 4 and 5 with it.)

The paper drives every wheel from ``x = 0`` to ``x* = [-200, 200, 1, 0]`` (odd wheels) and
``[200, 200, 1, 0]`` (even wheels). With one torque per wheel no equilibrium of eq. (4) holds
all four references in general, so D7 reads the experiment as regulation in error coordinates::

    e = x - x*,   de/dt = A_cl e,   e(0) = -x*,   x(t) = x* + e(t)

simulated by exact discretization (:mod:`jglocal.rollout`). The responses have sub-millisecond
modes (closed-loop poles ~1e4 rad/s) and slow lightly damped ones (~-40 +/- 170j rad/s, the
tire modes), so the default grid is fine at first and coarse later: :data:`DEFAULT_GRID`.

Metrics are those the paper reports: rise time and overshoot of ``F_x`` and ``F_y`` for the
odd (wheel 1) and even (wheel 2) wheels (wheels 3 and 4 equal 1 and 2 by symmetry on the
default plant).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import friction, metrics
from jglocal.hlqr import HlqrDesign, design_traced
from jglocal.params import Plant, Weights, static_normal_load, wheel_signs
from jglocal.rollout import rollout_segments

__all__ = [
    "DEFAULT_GRID",
    "QUICK_GRID",
    "COARSE_GRID",
    "PAPER_METRICS",
    "Response",
    "PAPER_FORCE",
    "PAPER_TARGET_FRACTION",
    "friction_limit",
    "targets",
    "time_grid",
    "simulate_regulation",
    "response",
    "force_signals",
    "step_metrics",
    "surrogate_metrics",
    "loss",
]

#: ``((dt, steps), ...)`` segments: 10 us steps for the first 20 ms, then 0.2 ms to 200 ms.
DEFAULT_GRID: tuple[tuple[float, int], ...] = ((1e-5, 2000), (2e-4, 900))
#: A coarser grid for quick runs and tests (same horizon).
QUICK_GRID: tuple[tuple[float, int], ...] = ((2e-5, 500), (5e-4, 360))
#: The tuner's scoring grid: half the samples of QUICK_GRID (40 us steps for the first 10 ms,
#: then 1 ms). The surrogates cost ~3/4 of a tuning gradient, so this halves it; evaluation
#: always uses exact metrics on DEFAULT_GRID.
COARSE_GRID: tuple[tuple[float, int], ...] = ((4e-5, 250), (1e-3, 180))

#: Paper-reported (rise time [ms], overshoot [%]) by figure, wheel class and signal (D7).
PAPER_METRICS: dict[tuple[str, str, str], tuple[float, float]] = {
    ("fig4", "odd", "Fx"): (2.2108, 1.993),
    ("fig4", "odd", "Fy"): (2.7212, 7.314),
    ("fig4", "even", "Fx"): (2.4656, 0.197),
    ("fig4", "even", "Fy"): (1.1227, 22.494),
    ("fig5", "odd", "Fx"): (1.1396, 89.56),
    ("fig5", "odd", "Fy"): (0.5063, 57.97),
    ("fig5", "even", "Fx"): (1.5514, 4.565),
    ("fig5", "even", "Fy"): (8.8114, 149.674),
}

#: Wheels whose responses are reported: wheel 1 (odd) and wheel 2 (even), as 0-based rows.
REPORTED_WHEELS = {"odd": 0, "even": 1}
SIGNALS = {"Fx": 0, "Fy": 1}


class Response(NamedTuple):
    """A closed-loop response. t: ``[T]`` s; x: ``[T, N, 4]`` wheel states; u: ``[T, N]``
    torques (N m); x_star: ``[N, 4]`` references."""

    t: Array
    x: Array
    u: Array
    x_star: Array


#: The paper's force reference (N) on both axes (D7).
PAPER_FORCE = 200.0


def friction_limit(plant: Plant, surface: str = "dry_concrete") -> float:
    """The largest force a wheel of ``plant`` can push on ``surface``: its static load
    ``m g / N`` times the surface's peak friction coefficient (N)."""
    F_N = static_normal_load(plant.vehicle.m, plant.num_wheels)
    return F_N * float(friction.peak_friction(friction.surface(surface)))


#: The paper's 200 N as a fraction of the default plant's friction limit on dry concrete
#: (122.6 N x 1.090 = 133.7 N): 1.496. The references lie past what the tires can give (the
#: experiment is a linear regulation, D7); scaling them by this fraction gives any robot the
#: same relative demand (docs/design.md#D7).
def _peak_mu_dry_concrete() -> float:  # numpy, at import: no JAX computation (and no float32)
    c1, c2, c3 = friction.surface("dry_concrete")
    lam = np.log(c1 * c2 / c3) / c2
    return float(c1 * (1.0 - np.exp(-c2 * lam)) - c3 * lam)


PAPER_TARGET_FRACTION = PAPER_FORCE / (static_normal_load(50.0) * _peak_mu_dry_concrete())


def targets(num_wheels: int = 4, force: float = PAPER_FORCE, slip: float = 1.0) -> Array:
    """``x*: [N, 4]``: ``[-force, force, slip, 0]`` for odd and ``[force, force, slip, 0]`` for
    even wheels (the paper's ``force = 200`` N, ``slip = 1``, D7)."""
    s = wheel_signs(num_wheels)
    return jnp.asarray(np.stack([force * s, np.full_like(s, force), np.full_like(s, slip),
                                 np.zeros_like(s)], axis=1))


def time_grid(segments=DEFAULT_GRID) -> np.ndarray:
    """Sample times ``[1 + sum(steps)]`` (s) of a segmented grid, starting at 0."""
    dts = np.concatenate([np.full(steps, dt) for dt, steps in segments])
    return np.concatenate([[0.0], np.cumsum(dts)])


def simulate_regulation(d: HlqrDesign, x_star: Array, segments=DEFAULT_GRID) -> Response:
    """Error-coordinate regulation (D7) of the design's closed loop on a segmented grid."""
    N = x_star.shape[0]
    E = rollout_segments(d.A_cl, -x_star.reshape(-1), segments)  # [T, 4N]
    x = E.reshape(-1, N, 4) + x_star
    u = E @ d.F.T  # u = F e (torque about the operating point)
    return Response(t=jnp.asarray(time_grid(segments)), x=x, u=u, x_star=x_star)


def response(plant: Plant, weights: Weights, segments=DEFAULT_GRID) -> tuple[HlqrDesign, Response]:
    """Design (Sec. IV) and simulate (Sec. V) in one pure, jittable call (no input checks:
    validate with :func:`jglocal.hlqr.design` first when the inputs come from a user)."""
    d = design_traced(plant, weights)
    return d, simulate_regulation(d, targets(plant.num_wheels), segments)


def _reported(r: Response) -> tuple[Array, Array]:
    """``y: [T, 2, 2]`` (wheel class odd/even, signal Fx/Fy) and its references ``[2, 2]``."""
    rows = jnp.asarray(list(REPORTED_WHEELS.values()))
    cols = jnp.asarray(list(SIGNALS.values()))
    y = r.x[:, rows][:, :, cols]
    return y, r.x_star[rows][:, cols]


def force_signals(r: Response) -> tuple[Array, Array]:
    """Forces of every wheel, ``y: [T, N, 2]`` (F_x, F_y), and their references ``[N, 2]``."""
    return r.x[:, :, :2], r.x_star[:, :2]


def step_metrics(r: Response) -> metrics.StepInfo:
    """Exact step metrics of the reported signals; each field ``[2, 2]`` (odd/even, Fx/Fy)."""
    y, y_final = _reported(r)
    return metrics.step_info(r.t, y, 0.0, y_final)


def surrogate_metrics(r: Response, temperature: float = 0.02) -> metrics.StepInfo:
    """Smooth surrogates of :func:`step_metrics` (D9), for gradients."""
    y, y_final = _reported(r)
    return metrics.soft_step_info(r.t, y, 0.0, y_final, temperature=temperature)


def loss(
    plant: Plant,
    weights: Weights,
    segments=QUICK_GRID,
    temperature: float = 0.02,
    rise_scale: float = 1e-3,
    overshoot_scale: float = 10.0,
) -> Array:
    """A Section V loss: mean of ``rise_time / 1 ms + overshoot / 10 %`` over the four reported
    signals, on surrogates. Differentiable in ``weights`` through CARE, gains and rollout."""
    _, r = response(plant, weights, segments)
    m = surrogate_metrics(r, temperature)
    return jnp.mean(m.rise_time / rise_scale + m.overshoot / overshoot_scale)
