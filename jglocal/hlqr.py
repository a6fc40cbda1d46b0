"""Hierarchical decentralized LQR (Sec. IV; docs/design.md#D4, #D5, #D6).

Step 1 (eq. 12): a local CARE per wheel, ``P_i = care(a_i, b_i, Q_i, R_i)``.

Step 2 (eqs. 13-16 as read by D5/D6), with ``P_l = blkdiag(P_i)``, ``R_l^{-1} = blkdiag(R_i^{-1})``
and ``m_i = 1``::

    R_g  = r_g1 (K (x) I) + r_g2 (diag(K) (x) I)
    R_pg = r_pg1 (Gamma (x) I) + r_pg2 (diag(Gamma) (x) I)
    Q_g  = P_l B R_g B^T P_l
    Q_pg = P_l B R_pg B^T P_l - P_l A_c - A_c^T P_l

Step 3 (eqs. 17-19, D4: ``R_l,i = R_i^{-1}``, ``L_i = b_i``)::

    F_l,i  = -(R_i^{-1} + r_pg2 Gamma_ii + r_g2 K_ii) b_i^T P_i
    F_u,i  = -r_g1 b_i^T P_i
    F_pu,i = -r_pg1 b_i^T P_i

and the controller that runs is eq. (9) (D5)::

    u_i = F_l,i x_i + sum_j K_ij F_u,j x_j + sum_j Gamma_ij F_pu,j x_j
        = -[(R_l^{-1} + R_g + R_pg) B^T P_l x]_i

Inverse optimality (D6): ``P_l`` solves the global CARE of
``(A_net, B, Q_l + Q_g + Q_pg, (R_l^{-1} + R_g + R_pg)^{-1})``; the design reports that
residual, the smallest eigenvalue of the total Q (negative: stabilizing, if the closed loop says
so, but not optimal), the positivity of ``R_l^{-1} + R_g + R_pg`` and the closed-loop spectral
abscissa.

Reference: D. H. Nguyen and S. Hara, "Hierarchical decentralized controller synthesis for
heterogeneous multi-agent dynamical systems by LQR", SICE JCMSI 8(4), 2015.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from jglocal.linearize import LinearNetwork, block_diag, linearize
from jglocal.params import Plant, Weights, check_plant, check_weights, is_concrete, strong_floats
from jglocal.riccati import STATUS_HINT, CareError, CareStatus, solve_care
from jglocal.status import StatusFlags

__all__ = ["Diagnostics", "DesignStatus", "HlqrDesign", "design", "design_traced",
           "design_from_linear", "network_gain"]


class Diagnostics(NamedTuple):
    """D6 diagnostics of a hierarchical design (all scalars).

    global_residual: ``||F_global(P_l)|| / scale`` (relative, ~eps for a valid design);
    min_eig_Q_total: smallest eigenvalue of ``Q_l + Q_g + Q_pg``;
    min_eig_R_total: smallest eigenvalue of the symmetric part of ``R_l^{-1} + R_g + R_pg``
    (must be > 0);
    spectral_abscissa: ``max Re eig(A_cl)`` (< 0: closed loop stable);
    local_residual: largest relative residual of the local CAREs;
    local_status: ``[N]`` :class:`~jglocal.riccati.CareStatus` of each local CARE;
    status: 0 when every check passes, else a bit set of :class:`DesignStatus` flags.
    """

    global_residual: Array
    min_eig_Q_total: Array
    min_eig_R_total: Array
    spectral_abscissa: Array
    local_residual: Array
    local_status: Array
    status: Array


class DesignStatus(StatusFlags):
    """Bit flags of ``Diagnostics.status`` (0 = OK; :meth:`describe` names them)."""

    #: An omega_i = 0 or a heading where sin or cos of alpha + s_i phi vanishes (D11).
    SINGULAR_OPERATING_POINT = 1
    #: A local CARE has no stabilizing solution (its ``local_status`` says why).
    LOCAL_CARE_FAILED = 2
    #: ``R_l^{-1} + R_g + R_pg`` is not positive definite (D6 (c)).
    R_TOTAL_NOT_PD = 4
    #: The closed loop ``A_net + B F`` is not Hurwitz (D6 (d)).
    UNSTABLE = 8


class HlqrDesign(NamedTuple):
    """A hierarchical LQR design (shapes for N wheels, n_i = 4, m_i = 1).

    P_local: ``[N, 4, 4]``; F_l, F_u, F_pu: ``[N, 1, 4]`` (eqs. 17-19);
    F: ``[N, 4N]`` network gain, ``u = F x`` (eq. 9); A_net: ``[4N, 4N]``; B: ``[4N, N]``;
    A_cl: ``A_net + B F``; R_g, R_pg, R_total: ``[N, N]``; Q_l, Q_g, Q_pg: ``[4N, 4N]``;
    diagnostics: :class:`Diagnostics`.
    """

    P_local: Array
    F_l: Array
    F_u: Array
    F_pu: Array
    F: Array
    A_net: Array
    B: Array
    A_cl: Array
    R_g: Array
    R_pg: Array
    R_total: Array
    Q_l: Array
    Q_g: Array
    Q_pg: Array
    diagnostics: Diagnostics


def network_gain(F_l: Array, F_u: Array, F_pu: Array, K: Array, Gamma: Array) -> Array:
    """Assemble eq. (9): block (i, j) of ``F`` is ``delta_ij F_l,i + K_ij F_u,j + Gamma_ij F_pu,j``.

    ``F_*: [N, m, n] -> F: [N m, N n]``.
    """
    N, m, n = F_l.shape
    eye = jnp.eye(N, dtype=F_l.dtype)
    blocks = (
        jnp.einsum("ij,iab->iajb", eye, F_l)
        + jnp.einsum("ij,jab->iajb", K, F_u)
        + jnp.einsum("ij,jab->iajb", Gamma, F_pu)
    )
    return blocks.reshape(N * m, N * n)


def _local_care(a, b, Q, R):
    # Inputs were validated in Python by `design`; inside the vmap the status is the report.
    return solve_care(a, b, Q, R, check=False)


def design_from_linear(lin: LinearNetwork, weights: Weights, K: Array, Gamma: Array) -> HlqrDesign:
    """The hierarchical design on an already linearized network. Pure; jittable; vmappable;
    differentiable in ``weights`` (and in the plant through ``lin``)."""
    N, n, m = lin.b.shape
    sols = jax.vmap(_local_care)(lin.a, lin.b, weights.Q, weights.R)
    P = sols.P
    R_inv = jax.vmap(jnp.linalg.inv)(weights.R)  # [N, m, m]
    bTP = jnp.einsum("iab,iac->ibc", lin.b, P)  # [N, m, n]: b_i^T P_i

    eye_m = jnp.eye(m, dtype=P.dtype)
    K_diag, G_diag = jnp.diag(K), jnp.diag(Gamma)
    local_scale = R_inv + (weights.r_pg2 * G_diag + weights.r_g2 * K_diag)[:, None, None] * eye_m
    F_l = -jnp.einsum("iab,ibc->iac", local_scale, bTP)  # eq. (17)
    F_u = -weights.r_g1 * bTP  # eq. (18)
    F_pu = -weights.r_pg1 * bTP  # eq. (19)
    F = network_gain(F_l, F_u, F_pu, K, Gamma)

    R_g = weights.r_g1 * jnp.kron(K, eye_m) + weights.r_g2 * jnp.kron(jnp.diag(K_diag), eye_m)
    R_pg = weights.r_pg1 * jnp.kron(Gamma, eye_m) + weights.r_pg2 * jnp.kron(
        jnp.diag(G_diag), eye_m
    )
    R_total = block_diag(R_inv) + R_g + R_pg
    P_l = block_diag(P)
    Q_l = block_diag(weights.Q)
    PB = P_l @ lin.B
    Q_g = PB @ R_g @ PB.T  # eq. (15)
    Q_pg = PB @ R_pg @ PB.T - P_l @ lin.A_c - lin.A_c.T @ P_l  # eq. (16), D6
    Q_total = Q_l + Q_g + Q_pg
    A_cl = lin.A_net + lin.B @ F

    # D6 (a): P_l solves the global CARE with R^{-1} = R_total, judged relative to its terms.
    PGP = PB @ R_total @ PB.T
    resid = lin.A_net.T @ P_l + P_l @ lin.A_net - PGP + Q_total
    scale = 2 * jnp.linalg.norm(lin.A_net.T @ P_l) + jnp.linalg.norm(PGP) + jnp.linalg.norm(
        Q_total
    )
    global_residual = jnp.linalg.norm(resid) / scale
    min_eig_Q = jnp.min(jnp.linalg.eigvalsh(0.5 * (Q_total + Q_total.T)))
    min_eig_R = jnp.min(jnp.linalg.eigvalsh(0.5 * (R_total + R_total.T)))
    abscissa = jnp.max(jnp.real(jnp.linalg.eigvals(A_cl)))

    status = (
        jnp.where(lin.op_ok, 0, int(DesignStatus.SINGULAR_OPERATING_POINT))
        + jnp.where(jnp.all(sols.status == CareStatus.OK), 0, int(DesignStatus.LOCAL_CARE_FAILED))
        + jnp.where(min_eig_R > 0, 0, int(DesignStatus.R_TOTAL_NOT_PD))
        # UNSTABLE only for a closed loop that exists (a failed local CARE has none).
        + jnp.where((abscissa < 0) | ~jnp.isfinite(abscissa), 0, int(DesignStatus.UNSTABLE))
    ).astype(jnp.int32)
    diagnostics = Diagnostics(
        global_residual=global_residual,
        min_eig_Q_total=min_eig_Q,
        min_eig_R_total=min_eig_R,
        spectral_abscissa=abscissa,
        local_residual=jnp.max(sols.residual),
        local_status=sols.status,
        status=status,
    )
    return HlqrDesign(
        P_local=P, F_l=F_l, F_u=F_u, F_pu=F_pu, F=F, A_net=lin.A_net, B=lin.B, A_cl=A_cl,
        R_g=R_g, R_pg=R_pg, R_total=R_total, Q_l=Q_l, Q_g=Q_g, Q_pg=Q_pg,
        diagnostics=diagnostics,
    )


def design_traced(plant: Plant, weights: Weights) -> HlqrDesign:
    """The hierarchical design of ``plant`` with ``weights``, traced: linearize (D2), then
    :func:`design_from_linear`. No validation and no exception (read
    ``diagnostics.status``): the entry point to use inside a caller's ``jit``, ``vmap`` or
    ``grad`` (a tuning objective, a scheduled lower layer). Eager callers want
    :func:`design`, which validates first."""
    return design_from_linear(linearize(plant), weights, jnp.asarray(plant.K),
                              jnp.asarray(plant.Gamma))


# The public entry point is a boundary: compiled once per shape and dtype, inlined when called
# inside a caller's jit.
_design_jit = jax.jit(design_traced)


def design(plant: Plant, weights: Weights, *, check: bool = True) -> HlqrDesign:
    """Hierarchical LQR design (Sec. IV) for ``plant`` with ``weights``.

    Validates the plant and weights in Python first (shapes always, values when concrete;
    errors name the quantity). With ``check`` and concrete inputs, a failed local CARE raises
    :class:`~jglocal.riccati.CareError` naming the wheel; inside jit read
    ``design.diagnostics.status``. An unstable closed loop or an indefinite ``R_total`` is
    reported in the diagnostics, not raised: the caller decides.
    """
    check_plant(plant)
    check_weights(weights, plant.num_wheels)
    # Python-float weights (the paper's r_g) and array ones share one compiled design.
    result = _design_jit(*strong_floats((plant, weights)))
    if check and is_concrete(result):
        local = [int(v) for v in result.diagnostics.local_status]
        for i, code in enumerate(local):
            if code != CareStatus.OK:
                raise CareError(
                    f"local CARE of wheel {i + 1} failed ({CareStatus(code).name}): "
                    + STATUS_HINT[CareStatus(code)]
                )
    return result
