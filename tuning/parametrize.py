"""Unconstrained parametrization of the hierarchical LQR weights, valid by construction.

``TunableParams`` holds unconstrained arrays; :func:`to_weights` maps them to
:class:`jglocal.params.Weights` with

* ``Q_g = diag(exp(q_g))`` (``q_form="diag"``) or ``Q_g = L_g L_g^T`` with ``L_g`` lower
  triangular and ``diag(L_g) = exp(.)`` (``q_form="cholesky"``): symmetric positive definite;
* ``R_g = exp(log_R_g) > 0`` and ``(r_g1, r_g2, r_pg1, r_pg2) = exp(log_r) > 0``;

for groups ``g``: ``sharing="paper"`` has two groups (odd wheels 1, 3 and even wheels 2, 4
share Q and R, as in Sec. V) and ``"per_wheel"`` one group per wheel.

What construction does not guarantee (D6) is enforced in the objective: the positivity of
``R_l^{-1} + R_g + R_pg`` (automatic for symmetric K and Gamma, not for directed graphs) and a
closed-loop stability margin, each by a penalty with its margin reported.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal.params import Weights

__all__ = ["TunableParams", "WeightSpec", "init_params", "to_weights", "group_of_wheel",
           "param_names"]

GLOBAL_NAMES = ("r_g1", "r_g2", "r_pg1", "r_pg2")


class WeightSpec(NamedTuple):
    """Static description of the parametrization (hashable: safe as a jit static arg)."""

    sharing: str = "paper"
    q_form: str = "diag"
    num_wheels: int = 4

    @property
    def num_groups(self) -> int:
        return 2 if self.sharing == "paper" else self.num_wheels


class TunableParams(NamedTuple):
    """q: ``[G, 4]`` log-diagonal (diag form) or ``[G, 4, 4]`` raw Cholesky factor (cholesky
    form); log_R: ``[G]``; log_r: ``[4]`` = log of (r_g1, r_g2, r_pg1, r_pg2); est: the logs of
    the estimator's rates that are tuned with the weights (``vehicle.belief = "estimated"``,
    :data:`tuning.objectives.vehicle.ESTIMATOR_NAMES`), or ``None`` (no leaves: nothing else
    sees it)."""

    q: Array
    log_R: Array
    log_r: Array
    est: Array | None = None


def group_of_wheel(spec: WeightSpec) -> np.ndarray:
    """``[N]`` group index of each wheel: odd -> 0, even -> 1 (paper); wheel i -> i (per wheel)."""
    if spec.sharing == "paper":
        return np.array([i % 2 for i in range(spec.num_wheels)])
    return np.arange(spec.num_wheels)


def _q_matrix(q: Array, q_form: str) -> Array:
    if q_form == "diag":
        return jnp.exp(q)[..., :, None] * jnp.eye(q.shape[-1])
    L = jnp.tril(q, -1) + jnp.exp(jnp.diagonal(q, axis1=-2, axis2=-1))[..., :, None] * jnp.eye(
        q.shape[-1]
    )
    return L @ jnp.swapaxes(L, -1, -2)


def to_weights(params: TunableParams, spec: WeightSpec) -> Weights:
    """Map unconstrained parameters to valid weights (pure, differentiable)."""
    groups = jnp.asarray(group_of_wheel(spec))
    Q = _q_matrix(params.q, spec.q_form)[groups]
    R = jnp.exp(params.log_R)[groups].reshape(-1, 1, 1)
    r = jnp.exp(params.log_r)
    return Weights(Q=Q, R=R, r_g1=r[0], r_g2=r[1], r_pg1=r[2], r_pg2=r[3])


def init_params(weights: Weights, spec: WeightSpec) -> TunableParams:
    """Parameters that reproduce ``weights`` (taking each group's first wheel).

    For ``q_form="diag"`` only the diagonal of Q is kept (the paper's weights are diagonal).
    """
    first = [int(np.argmax(group_of_wheel(spec) == g)) for g in range(spec.num_groups)]
    Q = np.asarray(weights.Q)[first]
    if spec.q_form == "diag":
        q = np.log(np.diagonal(Q, axis1=-2, axis2=-1))
    else:
        L = np.linalg.cholesky(Q)
        q = np.tril(L, -1) + np.log(np.diagonal(L, axis1=-2, axis2=-1))[..., None] * np.eye(
            Q.shape[-1]
        )
    log_R = np.log(np.asarray(weights.R)[first, 0, 0])
    log_r = np.log([float(getattr(weights, k)) for k in GLOBAL_NAMES])
    return TunableParams(q=jnp.asarray(q), log_R=jnp.asarray(log_R), log_r=jnp.asarray(log_r))


def param_names(spec: WeightSpec) -> list[str]:
    """Human-readable names of the flattened parameters, in ``ravel`` order of the fields."""
    labels = ["odd", "even"] if spec.sharing == "paper" else [
        f"wheel{i + 1}" for i in range(spec.num_wheels)
    ]
    names = []
    for g in labels:
        if spec.q_form == "diag":
            names += [f"log Q_{g}[{k}]" for k in range(4)]
        else:
            names += [f"L_{g}[{a},{b}]" for a in range(4) for b in range(4)]
    names += [f"log R_{g}" for g in labels]
    names += [f"log {n}" for n in GLOBAL_NAMES]
    return names
