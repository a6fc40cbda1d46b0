"""Which road is under each wheel: a bank of known surfaces with a likelihood (docs/design.md#D20).

Per wheel, the estimator keeps a posterior over ``K`` known friction curves (default: every
surface of :data:`jglocal.friction.SURFACES`, dry concrete to ice) and updates it, once per
step, from the estimated slip and the estimated force over the normal load
(:mod:`jglocal.estimation`, or the observer of :mod:`jglocal.estimated_loop`)::

    mu_obs = F_hat / F_N,     r_k = mu_obs - mu_k(lambda_hat)
    sigma_k^2 = (F_std / F_N)^2 + (mu_k'(lambda_hat) lambda_std)^2 + model_std^2
    p_k <- (1 - h) p_k + h prior_k,        h = dt / memory
    log p_k <- log p_k + g (dt / correlation_time) (-r_k^2 / (2 sigma_k^2)),
    g = slip_gate^2 / (slip_gate^2 + lambda_std^2)

then normalizes. Four knobs, all differentiable:

* ``memory`` [s]: the mean time the bank expects a wheel to stay on one surface. Each step
  the surface may switch (to a draw from the prior) with probability ``dt / memory``, so a
  change of surface (an ice patch) is followed within a few correlation times whatever was
  seen before, and a wheel that has not been excited for a while goes back to the prior;
* ``slip_gate``: a sample whose slip is uncertain (at low speed the slip's denominator is
  small, so the ground speed's error is a large slip error) is weighed down by ``g``;
* ``correlation_time`` [s]: consecutive estimates are filtered, hence correlated; samples
  closer than this count as one (without it, 500 samples a second would make the posterior
  certain of anything after a few milliseconds);
* ``model_std``: the curve error (in mu) the bank tolerates: a real road is not exactly one of
  its curves.

The score is the residual's alone, without the Gaussian's ``-log sigma_k``: with that term,
the slip's uncertainty (``mu_k' lambda_std``) would make a steep curve (dry concrete) look less
likely than a flat one (ice) when nothing is pushing, and an unexcited wheel would drift to
ice.

What the controller is told (:func:`belief_coeffs`): the friction peak it may use is a lower
confidence bound, ``max(mean - confidence * std, lowest peak in the bank)`` of the posterior's
peak friction, and its curve has the posterior mean's shape scaled to that peak. At standstill
or on a straight cruise the force is near zero, every curve predicts it equally well, the
posterior stays near the prior and the peak bound stays low: the controller stays
conservative until the wheels have pushed hard enough to tell the surfaces apart. It never
claims a peak it has not seen evidence for (tests/test_friction_estimation.py).

Everything is pure jnp: jittable, vmappable over wheels and scenarios, differentiable in the
estimates and the knobs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import friction
from jglocal.params import is_concrete

__all__ = ["BankConfig", "BankState", "bank_surfaces", "check_bank", "bank_init", "bank_update",
           "peak_bounds", "belief_coeffs"]


class BankConfig(NamedTuple):
    """The estimator's knobs (module docstring); ``prior`` ``[K]`` or ``None`` (uniform)."""

    memory: float | Array = 1.0
    correlation_time: float | Array = 0.02
    model_std: float | Array = 0.02
    quantile: float | Array = 0.05
    slip_gate: float | Array = 5e-3
    probe: float | Array = 0.5
    probe_step: float | Array = 0.05
    prior: Array | None = None


class BankState(NamedTuple):
    """``log_p [N, K]``: normalized log posterior of each wheel over the bank's surfaces;
    ``demonstrated [N]``: the friction each wheel has been seen to transmit
    (``|F_hat| / F_N``, its running maximum fading like the evidence)."""

    log_p: Array
    demonstrated: Array


def bank_surfaces(names=None) -> friction.Burckhardt:
    """The bank's curves ``[K]`` (default: every surface of :data:`friction.SURFACES`, in
    that order); unknown names raise ``ValueError`` naming them."""
    names = friction.surface_names() if names is None else tuple(names)
    if not names:
        raise ValueError("the bank needs at least one surface")
    curves = [friction.surface(n) for n in names]
    return friction.Burckhardt(*(jnp.asarray([c[k] for c in curves], dtype=float)
                                 for k in range(3)))


def check_bank(config: BankConfig, surfaces: friction.Burckhardt) -> None:
    """Raise ``ValueError`` naming the field unless ``memory``, ``correlation_time``,
    ``model_std`` and ``slip_gate`` are finite and > 0, ``probe`` and ``probe_step`` finite and
    >= 0, ``quantile`` in (0, 0.5), and the prior (if any) ``[K]``, finite, >= 0 and not all
    zero."""
    K = int(np.shape(surfaces.c1)[0])
    if is_concrete(config.quantile):
        q = np.asarray(config.quantile, dtype=float)
        if q.ndim != 0 or not (0.0 < float(q) < 0.5):
            raise ValueError(f"BankConfig.quantile must be a scalar in (0, 0.5), got {q}")
    for name in ("memory", "correlation_time", "model_std", "slip_gate", "probe",
                 "probe_step"):
        value = getattr(config, name)
        if not is_concrete(value):
            continue
        v = np.asarray(value, dtype=float)
        if v.ndim != 0:
            raise ValueError(f"BankConfig.{name} must be a scalar, got shape {v.shape}")
        nonneg = name in ("probe", "probe_step")
        ok = v >= 0 if nonneg else v > 0
        if not (math.isfinite(float(v)) and ok):
            bound = ">= 0" if nonneg else "> 0"
            raise ValueError(f"BankConfig.{name} must be finite and {bound}, got {float(v)}")
    if config.prior is not None and is_concrete(config.prior):
        p = np.asarray(config.prior, dtype=float)
        if p.shape != (K,):
            raise ValueError(f"BankConfig.prior must have shape ({K},) (one weight per bank "
                             f"surface), got {p.shape}")
        if not (np.all(np.isfinite(p)) and np.all(p >= 0) and p.sum() > 0):
            raise ValueError(f"BankConfig.prior must be finite, >= 0 and not all zero, got {p}")


def _log_prior(config: BankConfig, K: int, dtype) -> Array:
    if config.prior is None:
        return jnp.full((K,), -math.log(K), dtype)
    p = jnp.asarray(config.prior, dtype)
    return jnp.log(jnp.maximum(p / jnp.sum(p), 1e-300))


def bank_init(config: BankConfig, surfaces: friction.Burckhardt, num_wheels: int = 4,
              dtype=float) -> BankState:
    """Every wheel at the prior."""
    K = surfaces.c1.shape[0]
    return BankState(jnp.broadcast_to(_log_prior(config, K, dtype), (num_wheels, K)),
                     jnp.zeros((num_wheels,), dtype))


def bank_update(state: BankState, config: BankConfig, surfaces: friction.Burckhardt, dt,
                slip: Array, slip_std: Array, F: Array, F_std: Array, F_N: Array) -> BankState:
    """One step of ``dt`` with the estimates ``[N]`` of slip, force and their standard
    deviations, and the normal loads ``F_N [N]`` (module docstring)."""
    log_prior = _log_prior(config, surfaces.c1.shape[0], state.log_p.dtype)
    F_N = jnp.maximum(F_N, 1e-9)[:, None]
    curves = friction.Burckhardt(*(c[None, :] for c in surfaces))
    lam = slip[:, None]
    mu_k = friction.mu(curves, lam)                                   # [N, K]
    var = ((F_std[:, None] / F_N) ** 2 + (friction.dmu(curves, lam) * slip_std[:, None]) ** 2
           + config.model_std ** 2)
    r = F[:, None] / F_N - mu_k
    log_lik = -0.5 * r * r / var
    # a sample whose slip is barely known says little about the curve: weigh it down
    gate = config.slip_gate ** 2 / (config.slip_gate ** 2 + slip_std ** 2)
    log_lik = log_lik * gate[:, None]
    # the surface may have changed since the last step (a Markov switch to the prior)
    h = jnp.minimum(dt / config.memory, 1.0)
    log_p = jnp.logaddexp(jnp.log1p(-h) + state.log_p, jnp.log(h) + log_prior)
    log_p = log_p + (dt / config.correlation_time) * log_lik
    log_p = log_p - jax.scipy.special.logsumexp(log_p, axis=-1, keepdims=True)
    # what the wheel has been seen to transmit (noise in F_hat counts: subtracting F_std made
    # the limit lag the demand on dry roads, 42 mm against 7.5 mm on the straight run, D20)
    demonstrated = jnp.maximum((1.0 - h) * state.demonstrated, jnp.abs(F) / F_N[:, 0])
    return BankState(log_p, demonstrated)


class PeakBounds(NamedTuple):
    """Per wheel ``[N]``: the posterior mean and standard deviation of the peak friction, its
    lower and upper confidence bounds, and ``limit``, the peak the controller may use."""

    mean: Array
    std: Array
    low: Array
    high: Array
    limit: Array


def _quantile(p: Array, values: Array, q) -> Array:
    """The ``q``-quantile of the discrete distribution ``p [..., K]`` over ``values [K]``: the
    smallest value whose cumulative probability reaches ``q`` (piecewise constant in ``p``:
    its gradient with respect to the posterior is zero almost everywhere)."""
    order = jnp.argsort(values)
    v, w = values[order], p[..., order]
    index = jnp.sum(jnp.cumsum(w, axis=-1) < q, axis=-1)
    return v[jnp.minimum(index, v.shape[0] - 1)]


def peak_bounds(state: BankState, config: BankConfig,
                surfaces: friction.Burckhardt) -> PeakBounds:
    """The posterior's peak friction per wheel and the controller's limit (module
    docstring)::

        low, high = the quantile and 1 - quantile of the posterior's peak friction
        limit = clip((1 + probe) * demonstrated + probe_step, low, high)
    """
    p = jnp.exp(state.log_p)
    peaks = friction.peak_friction(surfaces)                         # [K]
    mean = p @ peaks
    std = jnp.sqrt(jnp.maximum(p @ peaks ** 2 - mean ** 2, 0.0))
    low = _quantile(p, peaks, config.quantile)
    high = _quantile(p, peaks, 1.0 - config.quantile)
    probe = (1.0 + config.probe) * state.demonstrated + config.probe_step
    return PeakBounds(mean=mean, std=std, low=low, high=high,
                      limit=jnp.clip(probe, low, high))


def belief_coeffs(state: BankState, config: BankConfig,
                  surfaces: friction.Burckhardt) -> friction.Burckhardt:
    """``[N]`` Burckhardt curves the controller is told: the posterior mean of the bank's
    coefficients, ``c1`` and ``c3`` scaled so that the curve's peak is the limit of
    :func:`peak_bounds` (the peak slip is unchanged by that scaling)."""
    p = jnp.exp(state.log_p)
    mean = friction.Burckhardt(*(p @ c for c in surfaces))
    scale = peak_bounds(state, config, surfaces).limit / friction.peak_friction(mean)
    return friction.Burckhardt(mean.c1 * scale, mean.c2, mean.c3 * scale)
