"""Tire-road friction: Burckhardt curves and their tangent at an operating slip (D12).

The Burckhardt model gives the friction coefficient as a function of slip ratio::

    mu(lambda) = c1 (1 - exp(-c2 lambda)) - c3 lambda            (lambda >= 0)

and, sign-aware, ``mu(-lambda) = -mu(lambda)``. The wheel model of eq. (4) uses the affine
steady-state force ``F_bar = S_t lambda + b`` (eq. 3); its coefficients are the tangent of
``F_N mu(lambda)`` at an operating slip ``lambda_0``::

    S_t = F_N mu'(lambda_0),    b = F_N (mu(lambda_0) - mu'(lambda_0) lambda_0)

so a friction *scenario* changes surfaces, operating slips and normal loads, never hand-typed
stiffnesses. All functions are pure jnp and broadcast over any leading shape.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

__all__ = [
    "Burckhardt",
    "SURFACES",
    "surface",
    "surface_names",
    "mu",
    "dmu",
    "mu_and_slope_rising",
    "tangent",
    "Scenario",
    "scenario",
    "named_scenarios",
    "NAMED_SURFACES",
    "peak_slip",
    "peak_friction",
    "mix",
    "load_transfer",
    "WHEEL_POSITIONS",
]


class Burckhardt(NamedTuple):
    """Burckhardt coefficients ``(c1, c2, c3)``; each field broadcasts (e.g. per wheel)."""

    c1: Array | float
    c2: Array | float
    c3: Array | float


# D12 table. "dry_concrete" is the default surface ("rough concrete" in the paper);
# "ice" stands in for the paper's "oily floor".
SURFACES: dict[str, Burckhardt] = {
    "dry_concrete": Burckhardt(1.1973, 25.168, 0.5373),
    "dry_asphalt": Burckhardt(1.2801, 23.99, 0.52),
    "wet_asphalt": Burckhardt(0.857, 33.822, 0.347),
    "dry_cobblestone": Burckhardt(1.3713, 6.4565, 0.6691),
    "wet_cobblestone": Burckhardt(0.4004, 33.708, 0.1204),
    "snow": Burckhardt(0.1946, 94.129, 0.0646),
    "ice": Burckhardt(0.05, 306.39, 0.0),
}


def surface_names() -> tuple[str, ...]:
    """Names accepted by :func:`surface`."""
    return tuple(SURFACES)


def surface(name: str) -> Burckhardt:
    """Coefficients of a named surface; raises ``ValueError`` naming the unknown surface."""
    key = name.strip().lower().replace(" ", "_").replace("-", "_")
    if key not in SURFACES:
        raise ValueError(
            f"unknown surface {name!r}; known surfaces: {', '.join(SURFACES)}"
        )
    return SURFACES[key]


def mu(coeffs: Burckhardt, lam: Array | float) -> Array:
    """Friction coefficient ``mu(lambda)``, odd in lambda (sign-aware, D12).

    Written with ``where`` rather than ``sign(lambda) * f(|lambda|)``: both are the same
    function, but autodiff of the latter gives slope 0 at lambda = 0 (``sign'`` and ``|.|'``
    vanish there), while the true slope is ``c1 c2 - c3``. A Rosenbrock step of the vehicle
    plant at standstill or pure rolling (slip exactly 0) needs the true Jacobian.
    """
    c1, c2, c3 = (jnp.asarray(c) for c in coeffs)
    lam = jnp.asarray(lam)
    positive = lam >= 0
    a = jnp.where(positive, lam, -lam)
    value = c1 * (1.0 - jnp.exp(-c2 * a)) - c3 * a
    return jnp.where(positive, value, -value)


def dmu(coeffs: Burckhardt, lam: Array | float) -> Array:
    """Slope ``d mu / d lambda`` (even in lambda)."""
    c1, c2, c3 = (jnp.asarray(c) for c in coeffs)
    a = jnp.abs(lam)
    return c1 * c2 * jnp.exp(-c2 * a) - c3


def mu_and_slope_rising(coeffs: Burckhardt, lam: Array) -> tuple[Array, Array]:
    """``(mu(lambda), dmu(lambda))`` for ``lambda >= 0``, sharing one ``exp(-c2 lambda)``:
    the operations of :func:`mu` and :func:`dmu` there, so the same bits (each takes its own
    exponential of a differently formed ``|lambda|``, which XLA does not merge). For Newton
    iterations on the rising branch (:func:`jglocal.upper.slip_reference`, D14)."""
    c1, c2, c3 = (jnp.asarray(c) for c in coeffs)
    e = jnp.exp(-c2 * lam)
    return c1 * (1.0 - e) - c3 * lam, c1 * c2 * e - c3


def tangent(coeffs: Burckhardt, lam0: Array | float, F_N: Array | float) -> tuple[Array, Array]:
    """Tangent ``(S_t, b)`` of ``F_N mu(lambda)`` at ``lambda_0`` (N per unit slip, N).

    ``S_t = F_N mu'(lambda_0)`` and ``b = F_N (mu(lambda_0) - mu'(lambda_0) lambda_0)``, so that
    ``S_t lambda + b`` touches the curve at ``lambda_0`` (eq. 3, D12).
    """
    slope = dmu(coeffs, lam0)
    S_t = F_N * slope
    b = F_N * (mu(coeffs, lam0) - slope * lam0)
    return S_t, b


# ----------------------------------------------------------------------------------------------
# Friction scenarios (D12): a surface, an operating slip and a normal load per wheel.
#
# Wheel layout (used for split friction and load transfer): wheels are numbered around the
# vehicle, 1 front-left, 2 front-right, 3 rear-right, 4 rear-left, so that the diagonal pairs
# (1, 3) and (2, 4) share a roller orientation, matching the (-1)^i pattern of eq. (4).

#: ``[N, 2]`` signs of each wheel's position: (+1 front / -1 rear, +1 left / -1 right).
WHEEL_POSITIONS = ((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0))
LEFT_WHEELS = (0, 3)  # 0-based rows of wheels 1 and 4 (split friction puts them on ice)


class Scenario(NamedTuple):
    """Per-wheel road conditions; every field ``[N]`` (a batch adds leading axes).

    coeffs: Burckhardt curves per wheel; lam0: operating slip; F_N: normal load (N);
    tau_scale: multiplier of the nominal relaxation times (a scenario may change tau too).
    """

    coeffs: Burckhardt
    lam0: Array
    F_N: Array
    tau_scale: Array


def peak_slip(coeffs: Burckhardt) -> Array:
    """Slip of the friction peak, ``argmax mu``: ``ln(c1 c2 / c3) / c2`` for ``c3 > 0``; for a
    monotone curve (``c3 = 0``, ice) the slip where mu reaches 95 % of ``c1``, ``ln 20 / c2``."""
    c1, c2, c3 = (jnp.asarray(c) for c in coeffs)
    safe_c3 = jnp.where(c3 > 0, c3, 1.0)
    return jnp.where(c3 > 0, jnp.log(c1 * c2 / safe_c3) / c2, jnp.log(20.0) / c2)


def peak_friction(coeffs: Burckhardt) -> Array:
    """The friction limit ``mu_peak = mu(peak_slip)`` (1.09 on dry concrete, 0.80 on wet
    asphalt, 0.05 on ice): times the normal load, the largest force a wheel can push."""
    return mu(coeffs, peak_slip(coeffs))


def mix(a: Burckhardt, b: Burckhardt, w) -> Burckhardt:
    """Coefficients interpolated between two surfaces, ``(1 - w) a + w b`` (w in [0, 1])."""
    return Burckhardt(*((1.0 - w) * jnp.asarray(x) + w * jnp.asarray(y)
                        for x, y in zip(a, b, strict=True)))


#: Operating slip as a fraction of the surface's peak slip. 0.05 / peak(dry concrete) = 0.31,
#: so the "dry_concrete" scenario reproduces the default plant (D8: lambda_0 = 0.05).
DEFAULT_SLIP_FRACTION = 0.05 / float(
    np.log(1.1973 * 25.168 / 0.5373) / 25.168
)


def scenario(surfaces, *, F_N, slip_fraction=DEFAULT_SLIP_FRACTION, lam0=None,
             tau_scale=1.0) -> Scenario:
    """A scenario from one surface name per wheel (a single name: all wheels).

    ``lam0`` (absolute operating slip) overrides ``slip_fraction`` (of each surface's peak).
    ``F_N`` broadcasts to ``[N]``.
    """
    names = [surfaces] * 4 if isinstance(surfaces, str) else list(surfaces)
    per_wheel = [surface(name) for name in names]
    coeffs = Burckhardt(*(jnp.asarray([c[k] for c in per_wheel], dtype=float) for k in range(3)))
    N = len(names)
    if lam0 is None:
        lam0 = slip_fraction * peak_slip(coeffs)
    return Scenario(
        coeffs=coeffs,
        lam0=jnp.broadcast_to(jnp.asarray(lam0, dtype=float), (N,)),
        F_N=jnp.broadcast_to(jnp.asarray(F_N, dtype=float), (N,)),
        tau_scale=jnp.broadcast_to(jnp.asarray(tau_scale, dtype=float), (N,)),
    )


#: The surface of each wheel (1..4) in each named scenario.
NAMED_SURFACES: dict[str, tuple[str, ...]] = {
    **{f"uniform_{name}": (name,) * 4 for name in SURFACES},
    "split_left_ice": tuple("ice" if i in LEFT_WHEELS else "dry_concrete" for i in range(4)),
    "split_right_ice": tuple("dry_concrete" if i in LEFT_WHEELS else "ice" for i in range(4)),
    "one_wheel_ice": ("ice", "dry_concrete", "dry_concrete", "dry_concrete"),
}


def named_scenarios(F_N: float) -> dict[str, Scenario]:
    """The named scenarios (:data:`NAMED_SURFACES`): every wheel on each surface
    (``uniform_<surface>``); split friction (left wheels on ice, right on dry concrete, and the
    mirror); one wheel (wheel 1) on ice."""
    return {name: scenario(list(wheels), F_N=F_N) for name, wheels in NAMED_SURFACES.items()}


def load_transfer(F_N_static, ax_frac, ay_frac) -> Array:
    """Normal loads ``[N]`` with longitudinal/lateral transfer: wheel i carries
    ``F_N_static (1 + ax_frac p_x,i + ay_frac p_y,i)`` (p = :data:`WHEEL_POSITIONS` signs), so
    the total load is conserved; fractions of +/-0.2 move 20 % of a wheel's load front/rear or
    left/right."""
    p = jnp.asarray(WHEEL_POSITIONS)
    return F_N_static * (1.0 + ax_frac * p[:, 0] + ay_frac * p[:, 1])
