"""Tire-road friction: Burckhardt curves and their tangent at an operating slip (SPEC section 7).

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
from jax import Array

__all__ = [
    "Burckhardt",
    "SURFACES",
    "surface",
    "surface_names",
    "mu",
    "dmu",
    "tangent",
]


class Burckhardt(NamedTuple):
    """Burckhardt coefficients ``(c1, c2, c3)``; each field broadcasts (e.g. per wheel)."""

    c1: Array | float
    c2: Array | float
    c3: Array | float


# SPEC section 7 table. "dry_concrete" is the default surface ("rough concrete" in the paper);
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
    """Friction coefficient ``mu(lambda)``, odd in lambda (sign-aware, SPEC section 7)."""
    c1, c2, c3 = (jnp.asarray(c) for c in coeffs)
    a = jnp.abs(lam)
    return jnp.sign(lam) * (c1 * (1.0 - jnp.exp(-c2 * a)) - c3 * a)


def dmu(coeffs: Burckhardt, lam: Array | float) -> Array:
    """Slope ``d mu / d lambda`` (even in lambda)."""
    c1, c2, c3 = (jnp.asarray(c) for c in coeffs)
    a = jnp.abs(lam)
    return c1 * c2 * jnp.exp(-c2 * a) - c3


def tangent(coeffs: Burckhardt, lam0: Array | float, F_N: Array | float) -> tuple[Array, Array]:
    """Tangent ``(S_t, b)`` of ``F_N mu(lambda)`` at ``lambda_0`` (N per unit slip, N).

    ``S_t = F_N mu'(lambda_0)`` and ``b = F_N (mu(lambda_0) - mu'(lambda_0) lambda_0)``, so that
    ``S_t lambda + b`` touches the curve at ``lambda_0`` (eq. 3, SPEC section 7).
    """
    slope = dmu(coeffs, lam0)
    S_t = F_N * slope
    b = F_N * (mu(coeffs, lam0) - slope * lam0)
    return S_t, b
