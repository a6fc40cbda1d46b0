"""Tests for the hierarchical LQR design (Sec. IV; D4-D6): inverse-optimality residual,
gains against the direct formula and the decomposition (9), local CAREs against scipy,
diagnostics against numpy, the purely local limit, and jit / vmap.

Designs are computed by one jitted ``hlqr.design`` (compiled once: every plant and weight
leaf is cast to a strong float64 array first) plus one eager ``hlqr.design`` call, which is
the checked user path and is compared with the jitted one.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402

import jglocal  # noqa: E402
from jglocal import hlqr  # noqa: E402
from jglocal.hlqr import DesignStatus  # noqa: E402
from jglocal.linearize import linearize  # noqa: E402
from jglocal.params import Weights  # noqa: E402

N, n = 4, 4


def f64(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), tree)


_design = jax.jit(hlqr.design, static_argnames="check")
_linearize = jax.jit(linearize)


def design(plant, weights):
    """``hlqr.design`` under jit (check=False); one compilation for the whole module."""
    return _design(f64(plant), f64(weights), check=False)


def blkdiag(blocks):
    return scipy.linalg.block_diag(*[np.asarray(b) for b in blocks])


def abs_product(*mats):
    """``|M_1| |M_2| ... |M_k|``: the elementwise forward-error scale of ``M_1 M_2 ... M_k``
    (a float64 product is accurate to a few eps times this, whatever the cancellation)."""
    out = np.abs(np.asarray(mats[0]))
    for M in mats[1:]:
        out = out @ np.abs(np.asarray(M))
    return out


def rel(a, b):
    """Relative Frobenius distance of ``a`` from ``b``."""
    a, b = np.asarray(a), np.asarray(b)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


# ------------------------------------------------------------------------- plants/weights
GAMMA_CUSTOM = np.array(
    [[1.0, 0.5, 0.0, 2.0], [0.3, 0.9, -0.4, 0.0], [0.0, 1.2, 1.1, 0.7], [0.6, 0.0, 0.2, 1.3]]
)
ADJ_DIRECTED = np.array([[0, 1, 0, 0], [0, 0, 1, 1], [1, 0, 0, 0], [1, 1, 1, 0]])
GRAPHS = {
    "complete": dict(),
    "ring": dict(K=jglocal.ring_graph(4)),
    "custom": dict(K=jglocal.information_structure(ADJ_DIRECTED), Gamma=GAMMA_CUSTOM),
}
# Distinct global coefficients so that a swapped coefficient changes the gain.
R_DISTINCT = dict(r_g1=0.013, r_g2=0.029, r_pg1=0.047, r_pg2=0.071)


def distinct_weights(name="fig4"):
    return jglocal.paper_weights(name)._replace(**R_DISTINCT)


def random_weights(seed):
    """Random positive weights: SPD Q_i over six decades, R_i > 0, r's in [0, 0.1]."""
    rng = np.random.default_rng(seed)
    Q = []
    for _ in range(N):
        M = rng.normal(size=(n, n))
        Q.append(10.0 ** rng.uniform(0, 6) * (M @ M.T / n + 0.1 * np.eye(n)))
    R = 10.0 ** rng.uniform(-1, 2, size=(N, 1, 1))
    r = rng.uniform(0.0, 0.1, size=4)
    return Weights(Q=np.array(Q), R=R, r_g1=r[0], r_g2=r[1], r_pg1=r[2], r_pg2=r[3])


# ------------------------------------------------------------------------- test oracles
def direct_R(weights, K, Gamma):
    """D5, built by hand (m_i = 1, so ``X (x) I_m = X``): ``(R_g, R_pg, R_total)``."""
    K, Gamma = np.asarray(K, float), np.asarray(Gamma, float)
    w = {k: float(getattr(weights, k)) for k in R_DISTINCT}
    R_g = w["r_g1"] * K + w["r_g2"] * np.diag(np.diag(K))
    R_pg = w["r_pg1"] * Gamma + w["r_pg2"] * np.diag(np.diag(Gamma))
    R_inv = np.diag([1.0 / float(np.asarray(weights.R)[i, 0, 0]) for i in range(N)])
    return R_g, R_pg, R_inv + R_g + R_pg


def residual_from_fields(d):
    """D6 residual recomputed from the design's fields, relative to the scale of its terms."""
    A, B, Rt = np.asarray(d.A_net), np.asarray(d.B), np.asarray(d.R_total)
    P = blkdiag(d.P_local)
    Q = np.asarray(d.Q_l) + np.asarray(d.Q_g) + np.asarray(d.Q_pg)
    PGP = P @ B @ Rt @ B.T @ P
    res = A.T @ P + P @ A - PGP + Q
    scale = 2 * np.linalg.norm(A.T @ P) + np.linalg.norm(PGP) + np.linalg.norm(Q)
    return np.linalg.norm(res) / scale


def check_Q_terms(d, plant, weights):
    """Q_l, Q_g, Q_pg equal eq. (15) and D6's eq. (16), built here from P_l, B and A_c."""
    lin = _linearize(f64(plant))
    R_g, R_pg, _ = direct_R(weights, plant.K, plant.Gamma)
    P = blkdiag(d.P_local)
    B = np.asarray(lin.B)
    A_c = np.asarray(lin.A_net) - blkdiag(lin.a)  # D3: the interconnection part of A_net
    PB = P @ B
    Q_g = PB @ R_g @ PB.T
    Q_pg = PB @ R_pg @ PB.T - P @ A_c - A_c.T @ P
    np.testing.assert_array_equal(np.asarray(d.Q_l), blkdiag(np.asarray(weights.Q)))
    # products of ~1e10-sized entries with cancellation: elementwise forward-error bounds
    scale_g = abs_product(P, B, R_g, B.T, P)
    scale_pg = abs_product(P, B, R_pg, B.T, P) + abs_product(P, A_c) + abs_product(A_c.T, P)
    assert np.all(np.abs(np.asarray(d.Q_g) - Q_g) <= 1e-13 * scale_g)
    assert np.all(np.abs(np.asarray(d.Q_pg) - Q_pg) <= 1e-13 * scale_pg)
    return Q_g, Q_pg


# ---------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def fig_designs():
    plant = jglocal.default_plant()
    return {name: design(plant, jglocal.paper_weights(name)) for name in ("fig4", "fig5")}


@pytest.fixture(scope="module")
def eager_fig4():
    """The checked, eager user path (check=True): compiles op by op, so it is done once."""
    return hlqr.design(jglocal.default_plant(), jglocal.paper_weights("fig4"))


# ------------------------------------------------------------------ D6: the global CARE
@pytest.mark.parametrize("name", ["fig4", "fig5"])
def test_global_residual_paper_weights(fig_designs, name):
    d = fig_designs[name]
    weights = jglocal.paper_weights(name)
    assert float(d.diagnostics.global_residual) < 1e-10
    assert residual_from_fields(d) < 1e-10
    check_Q_terms(d, jglocal.default_plant(), weights)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_global_residual_random_weights(seed):
    weights = random_weights(seed)
    plant = jglocal.default_plant(**GRAPHS["custom"])
    d = design(plant, weights)
    np.testing.assert_array_equal(np.asarray(d.diagnostics.local_status), 0)
    assert float(d.diagnostics.global_residual) < 1e-10
    assert residual_from_fields(d) < 1e-10
    check_Q_terms(d, plant, weights)


def test_residual_detects_wrong_Q_pg(fig_designs):
    """The residual check is not vacuous: dropping the A_c terms of Q_pg breaks it."""
    d = fig_designs["fig4"]
    lin = _linearize(f64(jglocal.default_plant()))
    A_c = np.asarray(lin.A_c)
    P = blkdiag(d.P_local)
    broken = d._replace(Q_pg=np.asarray(d.Q_pg) + P @ A_c + A_c.T @ P)
    assert residual_from_fields(broken) > 1e-6


# ------------------------------------------------------------ D5: gains, eqs. (9), (17)-(19)
@pytest.mark.parametrize("graph", list(GRAPHS))
def test_gain_equals_direct_formula(graph):
    plant = jglocal.default_plant(**GRAPHS[graph])
    weights = distinct_weights()
    d = design(plant, weights)
    R_g, R_pg, R_total = direct_R(weights, plant.K, plant.Gamma)
    np.testing.assert_allclose(np.asarray(d.R_g), R_g, rtol=1e-14, atol=0)
    np.testing.assert_allclose(np.asarray(d.R_pg), R_pg, rtol=1e-14, atol=0)
    np.testing.assert_allclose(np.asarray(d.R_total), R_total, rtol=1e-14, atol=0)
    B, P = np.asarray(d.B), blkdiag(d.P_local)
    F_direct = -R_total @ B.T @ P
    F = np.asarray(d.F)
    assert F.shape == (N, n * N)
    # same products in another order; b_i^T P_i cancels, so bound by |R_total| |B^T| |P|
    assert np.all(np.abs(F - F_direct) <= 1e-13 * abs_product(R_total, B.T, P))


def test_gain_formula_distinguishes_coefficients():
    """Swapping two global coefficients gives a different gain: the test above has teeth."""
    plant = jglocal.default_plant()
    base = design(plant, distinct_weights())
    swapped = design(plant, distinct_weights()._replace(r_g1=R_DISTINCT["r_pg1"],
                                                        r_pg1=R_DISTINCT["r_g1"]))
    assert rel(swapped.F, base.F) > 1e-4


@pytest.mark.parametrize("graph", list(GRAPHS))
def test_decomposition_eq9(graph):
    plant = jglocal.default_plant(**GRAPHS[graph])
    weights = distinct_weights("fig5")
    d = design(plant, weights)
    K, Gamma = np.asarray(plant.K), np.asarray(plant.Gamma)
    b = np.asarray(_linearize(f64(plant)).b)
    P, R = np.asarray(d.P_local), np.asarray(weights.R)
    w = R_DISTINCT
    for i in range(N):  # eqs. (17)-(19) with D4: R_l,i = R_i^{-1}, L_i = b_i
        bTP = b[i].T @ P[i]
        F_l = -(1.0 / R[i, 0, 0] + w["r_pg2"] * Gamma[i, i] + w["r_g2"] * K[i, i]) * bTP
        tol = 1e-13 * abs_product(b[i].T, P[i])
        assert np.all(np.abs(np.asarray(d.F_l[i]) - F_l) <= tol), f"F_l of wheel {i + 1}"
        assert np.all(np.abs(np.asarray(d.F_u[i]) + w["r_g1"] * bTP) <= tol)
        assert np.all(np.abs(np.asarray(d.F_pu[i]) + w["r_pg1"] * bTP) <= tol)
    rng = np.random.default_rng(7)
    x = rng.normal(size=(N, n)) * np.array([100.0, 100.0, 0.1, 0.1])
    F_l, F_u, F_pu = np.asarray(d.F_l), np.asarray(d.F_u), np.asarray(d.F_pu)
    u_loop = np.zeros(N)
    for i in range(N):
        u_i = F_l[i] @ x[i]
        for j in range(N):
            u_i = u_i + K[i, j] * (F_u[j] @ x[j]) + Gamma[i, j] * (F_pu[j] @ x[j])
        u_loop[i] = u_i[0]
    u = np.asarray(d.F) @ x.reshape(-1)
    scale = abs_product(d.F, np.abs(x).reshape(-1, 1))[:, 0]
    assert np.all(np.abs(u - u_loop) <= 1e-13 * scale)


# ----------------------------------------------------- local CAREs and the diagnostics
@pytest.mark.parametrize("plant_name", ["default", "symmetric"])
@pytest.mark.parametrize("name", ["fig4", "fig5"])
def test_local_P_match_scipy(plant_name, name):
    plant = jglocal.default_plant() if plant_name == "default" else jglocal.symmetric_plant()
    weights = jglocal.paper_weights(name)
    d = design(plant, weights)
    lin = _linearize(f64(plant))
    for i in range(N):
        P_ref = scipy.linalg.solve_continuous_are(
            np.asarray(lin.a[i]), np.asarray(lin.b[i]), np.asarray(weights.Q[i]),
            np.asarray(weights.R[i]),
        )
        assert rel(d.P_local[i], P_ref) < 1e-8, f"wheel {i + 1}"
        np.testing.assert_allclose(np.asarray(d.P_local[i]), np.asarray(d.P_local[i]).T,
                                   rtol=0, atol=1e-14 * np.max(np.abs(P_ref)))
    assert float(d.diagnostics.local_residual) < 1e-10
    assert int(d.diagnostics.status) == 0


@pytest.mark.parametrize("name", ["fig4", "fig5"])
def test_diagnostics_match_numpy(fig_designs, name):
    d = fig_designs[name]
    A_net, B, F = np.asarray(d.A_net), np.asarray(d.B), np.asarray(d.F)
    A_cl = np.asarray(d.A_cl)
    assert np.all(np.abs(A_cl - (A_net + B @ F)) <= 1e-13 * (np.abs(A_net) + abs_product(B, F)))
    eig = np.linalg.eigvals(A_net + B @ F)
    np.testing.assert_allclose(float(d.diagnostics.spectral_abscissa), np.max(eig.real),
                               rtol=1e-8)
    assert np.max(eig.real) < 0  # closed loop stable at the paper's weights
    assert float(d.diagnostics.spectral_abscissa) < 0
    Q_total = np.asarray(d.Q_l) + np.asarray(d.Q_g) + np.asarray(d.Q_pg)
    q_min = np.min(np.linalg.eigvalsh(0.5 * (Q_total + Q_total.T)))
    # eigvalsh is backward stable: absolute error ~ eps ||Q_total||
    np.testing.assert_allclose(float(d.diagnostics.min_eig_Q_total), q_min, rtol=0,
                               atol=1e-11 * np.linalg.norm(Q_total, 2))
    R_total = np.asarray(d.R_total)
    r_min = np.min(np.linalg.eigvalsh(0.5 * (R_total + R_total.T)))
    np.testing.assert_allclose(float(d.diagnostics.min_eig_R_total), r_min, rtol=1e-12)
    assert r_min > 0
    assert int(d.diagnostics.status) == 0
    np.testing.assert_array_equal(np.asarray(d.diagnostics.local_status), 0)
    assert DesignStatus.describe(int(d.diagnostics.status)) == "OK"


def test_min_eig_R_uses_symmetric_part():
    """Directed K makes R_total non-symmetric: the diagnostic is its symmetric part's."""
    plant = jglocal.default_plant(**GRAPHS["custom"])
    d = design(plant, distinct_weights())
    R_total = np.asarray(d.R_total)
    assert np.max(np.abs(R_total - R_total.T)) > 1e-3
    r_min = np.min(np.linalg.eigvalsh(0.5 * (R_total + R_total.T)))
    np.testing.assert_allclose(float(d.diagnostics.min_eig_R_total), r_min, rtol=1e-12)


def test_status_flags_unstable_and_R_not_pd():
    """A strongly negative Gamma makes R_total indefinite; the flag shows it (not raised)."""
    Gamma = -np.ones((N, N)) * 30.0 + np.eye(N)
    plant = jglocal.default_plant(Gamma=Gamma)
    d = design(plant, jglocal.paper_weights("fig4"))
    status = int(d.diagnostics.status)
    assert float(d.diagnostics.min_eig_R_total) <= 0
    assert status & DesignStatus.R_TOTAL_NOT_PD
    assert bool(status & DesignStatus.UNSTABLE) == (float(d.diagnostics.spectral_abscissa) >= 0)
    assert not status & DesignStatus.LOCAL_CARE_FAILED


# -------------------------------------------------------------------- purely local limit
@pytest.mark.parametrize("graph", ["complete", "custom"])
def test_zero_global_weights_is_local(graph):
    plant = jglocal.default_plant(**GRAPHS[graph])
    weights = jglocal.paper_weights("fig4")._replace(r_g1=0.0, r_g2=0.0, r_pg1=0.0, r_pg2=0.0)
    d = design(plant, weights)
    lin = _linearize(f64(plant))
    F = np.asarray(d.F)
    P, R, b = np.asarray(d.P_local), np.asarray(weights.R), np.asarray(lin.b)
    for i in range(N):
        for j in range(N):
            block = F[i, n * j : n * (j + 1)]
            if i == j:
                want = -(1.0 / R[i, 0, 0]) * (b[i].T @ P[i])[0]
                tol = 1e-13 * abs_product(b[i].T, P[i])[0] / R[i, 0, 0]
                assert np.all(np.abs(block - want) <= tol), f"wheel {i + 1}"
            else:
                np.testing.assert_array_equal(block, 0.0)
    np.testing.assert_array_equal(np.asarray(d.F_u), 0.0)
    np.testing.assert_array_equal(np.asarray(d.F_pu), 0.0)
    np.testing.assert_array_equal(np.asarray(d.Q_g), 0.0)
    np.testing.assert_allclose(np.asarray(d.R_total), np.diag(1.0 / R[:, 0, 0]), rtol=1e-15)
    assert residual_from_fields(d) < 1e-10


# ------------------------------------------------------------------------- jit and vmap
def test_eager_design_equals_jit(eager_fig4, fig_designs):
    eager, jitted = eager_fig4, fig_designs["fig4"]
    assert int(eager.diagnostics.status) == 0
    for field in ("P_local", "F", "A_cl", "Q_g", "Q_pg", "R_total"):
        # the sign iteration stagnates at ~cond * eps; Newton-Kleinman brings both to ~1e-13
        assert rel(getattr(eager, field), getattr(jitted, field)) < 1e-9, field


def test_design_from_linear_jit_equals_design(fig_designs):
    plant = f64(jglocal.default_plant())
    lin = _linearize(plant)
    d = jax.jit(hlqr.design_from_linear)(lin, f64(jglocal.paper_weights("fig4")), plant.K,
                                         plant.Gamma)
    for field in ("P_local", "F", "A_cl"):
        assert rel(getattr(d, field), getattr(fig_designs["fig4"], field)) < 1e-12, field


def test_vmap_over_weights_equals_loop():
    plant = f64(jglocal.default_plant(**GRAPHS["ring"]))
    batch = [f64(distinct_weights("fig4")), f64(distinct_weights("fig5")), f64(random_weights(3))]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *batch)
    lin = _linearize(plant)
    vmapped = jax.jit(jax.vmap(hlqr.design_from_linear, in_axes=(None, 0, None, None)))(
        lin, stacked, plant.K, plant.Gamma
    )
    assert vmapped.F.shape == (3, N, n * N)
    for k, weights in enumerate(batch):
        single = design(plant, weights)
        for field in ("P_local", "F", "A_cl"):
            # a batched while loop may run extra (converged) iterations for some members
            assert rel(getattr(vmapped, field)[k], getattr(single, field)) < 1e-9, (k, field)
        assert int(vmapped.diagnostics.status[k]) == int(single.diagnostics.status)
        np.testing.assert_allclose(float(vmapped.diagnostics.spectral_abscissa[k]),
                                   float(single.diagnostics.spectral_abscissa), rtol=1e-8)
