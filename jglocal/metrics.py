"""Step-response metrics and their smooth surrogates (docs/design.md#D9).

D9. Every metric is computed on the normalized response::

    z(t) = (y(t) - y0) / (y_final - y0)          (dimensionless; 0 at rest, 1 when settled)

so negative steps and ``y0 != 0`` (MATLAB's ``yinit``) need no special case. With
``rise_limits = (l_lo, l_hi)`` and ``settling_threshold = eps``:

- rise time ``t_r = t(z first reaches l_hi) - t(z first reaches l_lo)``;
- overshoot ``OS = 100 max(0, max_t z - 1)`` percent;
- settling time ``t_s``: the first time after which ``|z - 1| < eps`` for the rest of the record,
  measured from ``t[0]``;
- peak: the largest excursion from ``y0``, in ``y`` units, and its time from ``t[0]``.

:func:`step_info` gives the exact metrics, either interpolated between samples (default) or
sample-based exactly as python-control 0.10.2 ``control.step_info`` (``interpolate=False``,
the "parity" option of D9). :func:`soft_step_info` gives differentiable surrogates with a
temperature ``k`` (in units of ``z``) that converge to the interpolated metrics as ``k -> 0``.

Shapes: ``t: [T]`` strictly increasing (any spacing), ``y: [T, ...]`` with time first; the
trailing axes are independent signals and every field of the result has shape ``y.shape[1:]``.
``y0`` and ``y_final`` broadcast to ``y.shape[1:]``; ``y_final=None`` means ``y[-1]``.
Metrics that do not exist for a record (a level never reached, a record that ends outside the
band, a zero step ``y_final == y0``) are NaN: that is the status inside jit.

Reference: python-control ``control/timeresp.py::step_info``; MATLAB ``stepinfo``.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array
from jax.custom_derivatives import SymbolicZero

__all__ = ["StepInfo", "step_info", "soft_step_info"]


class StepInfo(NamedTuple):
    """Step-response metrics (D9); each field has shape ``y.shape[1:]``.

    Attributes:
      rise_time: seconds from the first reach of ``rise_limits[0]`` to that of ``rise_limits[1]``.
      overshoot: percent of ``|y_final - y0|``, >= 0.
      settling_time: seconds from ``t[0]`` to entering the band for good.
      peak: largest excursion from ``y0``, in ``y`` units (>= 0 for a response that moves the
        right way). With ``interpolate=True`` and in the surrogates it is taken in the step's
        direction, ``max sign(y_final - y0) (y - y0)``; with ``interpolate=False`` it is
        python-control's ``max |y - y0|`` (``Peak = max |y|`` there, where ``y0 = 0``), which
        differs only when an undershoot is larger than the peak.
      peak_time: seconds from ``t[0]`` to the (first) sample of the peak.
    """

    rise_time: Array
    overshoot: Array
    settling_time: Array
    peak: Array
    peak_time: Array


def _prepare(t, y, y0, y_final):
    """Validate shapes (before tracing); return float arrays ``t, y, y0, y_final``."""
    t_shape, y_shape = np.shape(t), np.shape(y)
    if len(t_shape) != 1:
        raise ValueError(f"t must be 1-D [T], got shape {t_shape}")
    if len(y_shape) < 1 or y_shape[0] != t_shape[0]:
        raise ValueError(f"y must be [T, ...] with T = len(t) = {t_shape[0]}, got shape {y_shape}")
    if t_shape[0] < 2:
        raise ValueError(f"t and y need at least 2 samples, got T = {t_shape[0]}")
    for name, value in (("y0", y0), ("y_final", y_final)):
        try:
            fits = value is None or np.broadcast_shapes(np.shape(value), y_shape[1:]) == y_shape[1:]
        except ValueError:
            fits = False
        if not fits:
            raise ValueError(
                f"{name} of shape {np.shape(value)} does not broadcast to y.shape[1:] = "
                f"{y_shape[1:]}"
            )
    t, y = jnp.asarray(t), jnp.asarray(y)
    if not isinstance(t, jax.core.Tracer) and not np.all(np.diff(np.asarray(t)) > 0):
        raise ValueError("t must be strictly increasing")
    dtype = jnp.result_type(t.dtype, y.dtype, float)  # ints -> default float
    t, y = t.astype(dtype), y.astype(dtype)
    y0 = jnp.broadcast_to(jnp.asarray(y0, dtype), y_shape[1:])
    if y_final is None:
        y_final = y[-1]
    return t, y, y0, jnp.broadcast_to(jnp.asarray(y_final, dtype), y_shape[1:])


def _bcast(a, like):
    """Reshape ``a: [T]`` to broadcast against ``like: [T, ...]``."""
    return a.reshape(a.shape + (1,) * (like.ndim - 1))


def _at(x, idx):
    """``x[idx[...], ...]`` for ``x: [T, ...]`` and an index per signal ``idx: [...]``."""
    return jnp.take_along_axis(x, idx[None], axis=0)[0]


def _safe_frac(num, den):
    """``clip(num / den, 0, 1)`` with 0 where ``den == 0`` (finite gradients: double where)."""
    ok = den != 0
    return jnp.where(ok, jnp.clip(num / jnp.where(ok, den, 1.0), 0.0, 1.0), 0.0)


def _first_index(cond):
    """First index along axis 0 where ``cond: [T, ...]`` holds, and whether it ever does."""
    return jnp.argmax(cond, axis=0), jnp.any(cond, axis=0)


def step_info(
    t,
    y,
    y0=0.0,
    y_final=None,
    *,
    rise_limits=(0.1, 0.9),
    settling_threshold=0.02,
    interpolate=True,
) -> StepInfo:
    """Exact step-response metrics of D9; see the module docstring for the definitions.

    Args:
      t: ``[T]`` sample times in seconds, strictly increasing, ``T >= 2``.
      y: ``[T, ...]`` response; trailing axes are independent signals.
      y0: initial value, broadcastable to ``y.shape[1:]``.
      y_final: final value, broadcastable to ``y.shape[1:]``; ``None`` means ``y[-1]``.
      rise_limits: fractions of the step bounding the rise.
      settling_threshold: half-width of the settling band, as a fraction of the step.
      interpolate: if True, a level is reached at the linear interpolation between the two
        samples that bracket its first crossing, and the band is left for the last time at the
        linear interpolation of ``|z - 1|`` between the last sample outside and the next one.
        If False, python-control's sample-based rules (with ``y0`` subtracted first):

        - level ``l`` reached at the first sample with ``sign(d) (y - y0 - l d) >= 0``, where
          ``d = y_final - y0`` (``>=``: touching counts); never reached: NaN (python-control
          raises ``IndexError``);
        - a sample is outside the band when ``|(y - y0) / d - 1| >= eps`` (touching is outside);
          settling time is the time of the sample after the last one outside, ``0`` if none is,
          NaN if the last sample is outside;
        - overshoot ``100 (max sign(d) (y - y0) - |d|) / |d|`` if positive, else 0;
        - peak ``max |y - y0|`` and peak time at its first sample;
        - ``y_final == y0`` falls back to ``y_final = y[-1]``, as python-control's
          ``if yfinal:`` does for ``yfinal = 0``.

        python-control reports absolute sample times; here settling and peak times are measured
        from ``t[0]`` (the same when ``t[0] = 0``). A zero step (also after the fallback) gives
        NaN rise, overshoot and settling (python-control returns rise time 0 and overshoot 0).

    Returns:
      :class:`StepInfo`, fields of shape ``y.shape[1:]``.
    """
    t, y, y0, y_final = _prepare(t, y, y0, y_final)
    if not interpolate:
        y_final = jnp.where(y_final == y0, y[-1], y_final)
    dy, delta = y - y0, y_final - y0
    sign = jnp.sign(delta)
    valid = jnp.isfinite(delta) & (delta != 0)
    nan = jnp.full(dy.shape[1:], jnp.nan, dy.dtype)
    den = jnp.broadcast_to(jnp.where(valid, delta, 1.0), dy.shape)
    # The sample rules compare against levels and band edges that samples can sit on exactly,
    # so parity needs numpy's rounding (D9). Compiled, XLA rewrites ``x / broadcast(d)`` as
    # ``x * (1 / d)`` and fuses ``dy - l d`` into one FMA, each a last-bit change that moves a
    # sample across the edge; the barriers keep both roundings as numpy's.
    barrier = (lambda x: x) if interpolate else jax.lax.optimization_barrier
    z = dy / barrier(den)
    t0 = t[0]

    def reach_time(level):
        n, found = _first_index(sign * (dy - barrier(level * delta)) >= 0)
        if not interpolate:
            return jnp.where(found, t[n], jnp.nan)
        prev = jnp.maximum(n - 1, 0)
        z_prev = _at(z, prev)
        frac = _safe_frac(level - z_prev, _at(z, n) - z_prev)
        return jnp.where(found, jnp.where(n == 0, t0, t[prev] + frac * (t[n] - t[prev])), jnp.nan)

    rise = reach_time(rise_limits[1]) - reach_time(rise_limits[0])

    err = jnp.abs(z - 1.0)
    back, ever_out = _first_index((err >= settling_threshold)[::-1])
    last_out = dy.shape[0] - 1 - back
    nxt = jnp.minimum(last_out + 1, dy.shape[0] - 1)  # first sample of the final stay inside
    cur = nxt - 1  # == last_out whenever the record ends inside the band
    if interpolate:
        e_out, e_in = _at(err, cur), _at(err, nxt)
        frac = _safe_frac(e_out - settling_threshold, e_out - e_in)
        exit_time = t[cur] + frac * (t[nxt] - t[cur])
    else:
        exit_time = t[nxt]
    ends_out = last_out == dy.shape[0] - 1
    settling = jnp.where(ever_out, jnp.where(ends_out, jnp.nan, exit_time), t0) - t0

    overshoot = 100.0 * jnp.maximum(jnp.max(z, axis=0) - 1.0, 0.0)
    excursion = jnp.where(valid & interpolate, sign * dy, jnp.abs(dy))
    k_peak = jnp.argmax(excursion, axis=0)
    peak, peak_time = _at(excursion, k_peak), t[k_peak] - t0
    return StepInfo(
        rise_time=jnp.where(valid, rise, nan),
        overshoot=jnp.where(valid, overshoot, nan),
        settling_time=jnp.where(valid, settling, nan),
        peak=peak,
        peak_time=peak_time,
    )


def _soft_first_reach(t, w, level, k):
    """Soft time (seconds, absolute) at which ``w: [T, ...]`` first reaches ``level``.

    With the survival ``S_n = prod_{m <= n} sigmoid((level - w_m) / k) ** c_m`` (the soft "not
    yet reached by sample n") and the in-interval fraction ``f_n ~ clip((level - w_n) /
    (w_{n+1} - w_n), 0, 1)``::

        t_hat = t_0 + sum_n (t_{n+1} - t_n) (S_{n+1} + (S_n - S_{n+1}) f_n).

    As ``k -> 0``, ``S_n -> 1[n < N]`` for the first sample ``N`` with ``w_N >= level`` and
    ``t_hat`` becomes the linear interpolation between samples ``N-1`` and ``N`` (``t_0`` if
    ``N = 0``). A level never reached gives ``t_hat -> t[-1]``.

    Two choices keep the surrogate smooth and independent of how the record is sampled:
    the exponents ``c_m = dt_m / min(dt)`` make the hazard a rate per unit *time* (a stretch of
    record drains the survival by its duration, not by its number of samples: grids that are
    fine early and coarse late give the same surrogate), and ``f_n`` is a smooth clip of width
    ``k`` (a plain clip puts a kink in the surrogate each time a sample passes the level).
    """
    dt = jnp.diff(t)
    c = jnp.concatenate([dt[:1], dt]) / jnp.min(dt)
    level, k = (jnp.asarray(v, w.dtype) for v in (level, k))
    return t[0] + _reach(w, c, dt, level, k)


def _reach_pieces(w, c, dt, level, k):
    """The sum of :func:`_soft_first_reach` (without ``t_0``) and the intermediates its
    derivatives reuse. The survival's ``log_sigmoid(x)`` is ``min(x, 0) - log1p(exp(-|x|))``
    (``jax.nn``'s formula), so that the sigmoids of the derivatives come from the same
    ``exp(-|x|)``.

    ``f = (1 + sqrt(r^2 + k^2) - sqrt((r - 1)^2 + k^2)) / 2`` is a C-infinity, increasing
    ``clip(r, 0, 1)`` of width ``k`` (``f(0) ~ k / 2``, tails ``O(k^2 / r^2)``), algebraic so
    that it costs two square roots where a softplus pair cost two exponentials and two
    logarithms (D9); ``r`` is bounded to ``|r| <= 1e3`` first, which keeps the cancellation
    between the two roots below ``1e3 eps`` (2e-13 in float64, 6e-5 in float32)."""
    x = (level - w) / k
    ex = jnp.exp(-jnp.abs(x))
    log_sig = jnp.minimum(x, 0.0) - jnp.log1p(ex)  # log_sigmoid(x)
    S = jnp.exp(jnp.cumsum(_bcast(c, w) * log_sig, axis=0))
    den = w[1:] - w[:-1]
    ok = den != 0
    den_safe = jnp.where(ok, den, 1.0)
    ratio = jnp.where(ok, (level - w[:-1]) / den_safe, 0.0)
    r = jnp.clip(ratio, -1e3, 1e3)
    qa, qb = jnp.sqrt(r * r + k * k), jnp.sqrt((r - 1.0) * (r - 1.0) + k * k)
    frac = 0.5 * (1.0 + qa - qb)
    dtb = _bcast(dt, frac)
    value = jnp.sum(dtb * (S[1:] + (S[:-1] - S[1:]) * frac), axis=0)
    return value, (x, ex, log_sig, S, ok, den_safe, ratio, r, qa, qb, frac, dtb)


@jax.custom_jvp
def _reach(w, c, dt, level, k):
    return _reach_pieces(w, c, dt, level, k)[0]


@partial(_reach.defjvp, symbolic_zeros=True)
def _reach_jvp(primals, tangents):
    """Hand-written derivatives of the soft first-reach sum (D9): reverse mode through the
    plain code stored and re-differentiated every exp, log1p and the cumulative sum; here
    the gradient is formed once, in one pass over the forward's own intermediates, and the
    tangent is a sum of products with it (its transpose, the backward pass, is a product).
    ``value = sum_n dt_n ((1 - f_n) S_{n+1} + f_n S_n)`` with ``S = exp(cumsum(c log_sig))``."""
    w, c, dt, level, k = primals
    value, (x, ex, log_sig, S, ok, den_safe, ratio, r, qa, qb, frac,
            dtb) = _reach_pieces(w, c, dt, level, k)
    zeros = jnp.zeros_like(value[None])
    # d value / d S_j, then through S = exp(L) and the cumulative sum L = cumsum(c log_sig)
    g_S = (jnp.concatenate([zeros, dtb * (1.0 - frac)], axis=0)
           + jnp.concatenate([dtb * frac, zeros], axis=0))
    R = jax.lax.cumsum(g_S * S, axis=0, reverse=True)  # d value / d L summed forward
    cb = _bcast(c, w)
    g_x = cb * R * jnp.where(x >= 0, ex, 1.0) / (1.0 + ex)  # times sigmoid(-x)
    # d value / d f_n, then through f = (1 + qa - qb) / 2, qa = |(r, k)|, qb = |(r - 1, k)|
    g_f = dtb * (S[:-1] - S[1:])
    inside = ok & (jnp.abs(ratio) <= 1e3)  # jnp.clip and the den == 0 guard pass nothing
    g_r = jnp.where(inside, 0.5 * g_f * (r / qa - (r - 1.0) / qb), 0.0)
    w_dot, c_dot, dt_dot, level_dot, k_dot = tangents
    out = jnp.zeros_like(value)
    if not isinstance(w_dot, SymbolicZero):
        # r_n = (level - w_n) / (w_{n+1} - w_n): dr/dw_n = (r - 1)/den, dr/dw_{n+1} = -r/den
        g_w = (-g_x / k
               + jnp.concatenate([g_r * (ratio - 1.0) / den_safe, zeros], axis=0)
               - jnp.concatenate([zeros, g_r * ratio / den_safe], axis=0))
        out = out + jnp.sum(g_w * w_dot, axis=0)
    if not isinstance(c_dot, SymbolicZero):
        out = out + jnp.sum(_bcast(c_dot, w) * log_sig * R, axis=0)
    if not isinstance(dt_dot, SymbolicZero):
        out = out + jnp.sum(_bcast(dt_dot, frac) * (S[1:] + (S[:-1] - S[1:]) * frac), axis=0)
    if not isinstance(level_dot, SymbolicZero):
        g_level = jnp.sum(g_x, axis=0) / k + jnp.sum(g_r / den_safe, axis=0)
        out = out + g_level * level_dot
    if not isinstance(k_dot, SymbolicZero):
        g_k = (-jnp.sum(g_x * x, axis=0) / k
               + jnp.sum(g_f * (0.5 * k) * (1.0 / qa - 1.0 / qb), axis=0))
        out = out + g_k * k_dot
    return value, out


def soft_step_info(
    t,
    y,
    y0=0.0,
    y_final=None,
    *,
    temperature,
    rise_limits=(0.1, 0.9),
    settling_threshold=0.02,
    settling_temperature=None,
) -> StepInfo:
    """Smooth surrogates of the interpolated :func:`step_info` metrics (D9).

    ``settling_temperature`` (default: ``temperature``) is the temperature of the settling
    surrogate alone. It must be well below ``settling_threshold``: inside the band each sample
    still drains the soft "stayed inside" survival by about ``exp(-threshold / k)`` (times
    its weight ``dt / min dt``), so at ``k`` comparable to the band the surrogate sits at the
    end of the record and carries no gradient. ``threshold / 20`` is a safe choice.

    ``temperature = k > 0`` is in units of the normalized response ``z``; every field converges
    to ``step_info(..., interpolate=True)`` as ``k -> 0`` and is differentiable in ``y``,
    ``y0``, ``y_final`` and ``t`` (finite gradients, also where ``z`` is constant):

    - rise time: difference of two soft first-reach times (see :func:`_soft_first_reach`) of
      ``z`` at ``rise_limits``;
    - settling time: the same construction run backwards from ``t[-1]`` on the band error
      ``e = sqrt((z - 1)^2 + (1e-3 k)^2)`` (a smooth ``|z - 1|``), whose survival
      ``sigmoid((eps - e) / k)`` is the soft "still inside the band":
      ``t_s = t[-1] - t[0] - soft_first_reach(t[-1] - t[::-1], e[::-1], eps)``;
    - peak: with weights ``w = softmax(z / k)`` over time, ``z_pk = sum_n w_n z_n``; peak
      ``= |y_final - y0| z_pk`` (step direction) and peak time ``= sum_n w_n t_n - t[0]``;
    - overshoot ``= 100 k softplus((z_pk - 1) / k)``, a smooth ``100 max(0, z_pk - 1)``.

    Where the exact metric is NaN (a level never reached, a record ending outside the band) the
    surrogate saturates at the end of the record instead. A zero step gives NaN in every field.
    Shapes and arguments as :func:`step_info`.
    """
    if not isinstance(temperature, jax.core.Tracer) and not np.all(np.asarray(temperature) > 0):
        raise ValueError(f"temperature must be > 0, got {temperature}")
    t, y, y0, y_final = _prepare(t, y, y0, y_final)
    k = temperature
    dy, delta = y - y0, y_final - y0
    valid = jnp.isfinite(delta) & (delta != 0)
    z = dy / jnp.where(valid, delta, 1.0)
    t0 = t[0]

    lo, hi = rise_limits
    rise = _soft_first_reach(t, z, hi, k) - _soft_first_reach(t, z, lo, k)

    k_s = k if settling_temperature is None else settling_temperature
    err = jnp.sqrt((z - 1.0) ** 2 + (1e-3 * k_s) ** 2)
    final_stay = _soft_first_reach(t[-1] - t[::-1], err[::-1], settling_threshold, k_s)
    settling = (t[-1] - t0) - final_stay  # final_stay: soft length of the last stay inside

    w = jax.nn.softmax(z / k, axis=0)
    peak_z = jnp.sum(w * z, axis=0)
    peak_time = jnp.sum(w * _bcast(t, z), axis=0) - t0
    overshoot = 100.0 * k * jax.nn.softplus((peak_z - 1.0) / k)

    def masked(x):
        return jnp.where(valid, x, jnp.nan)

    return StepInfo(
        rise_time=masked(rise),
        overshoot=masked(overshoot),
        settling_time=masked(settling),
        peak=masked(jnp.abs(delta) * peak_z),
        peak_time=masked(peak_time),
    )
