"""Tests for the wheel model (eq. 4), its Jacobian linearization (D2, D3), friction tangents
(D12) and the information structure (eq. 7).

The oracle below is typed from D11 with numpy and the standard library only; it
shares no code with ``jglocal.wheel`` or ``jglocal.linearize``.
"""

import math

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import jglocal  # noqa: E402
from jglocal import friction  # noqa: E402
from jglocal.linearize import linearize, network_jacobian  # noqa: E402
from jglocal.params import OperatingPoint, Plant, Tire, Vehicle  # noqa: E402
from jglocal.wheel import network_field  # noqa: E402

N = 4
# jacfwd of the field vs. the typed formulas: both are a few float64 roundings of the same
# expression (cot as cos/sin vs 1/tan), so entries agree to ~1e-15 relative.
ORACLE_RTOL = 1e-11
ORACLE_ATOL = 1e-12


# ------------------------------------------------------------------------------- the oracle
def oracle(m, r, I_w, alpha, tau, S_t, b, omega, omega_dot, phi, phi_dot, Gamma):
    """D11 and D3, typed by hand. Arrays ``tau, S_t, b: [N, 2]``; ``omega,
    omega_dot: [N]``. Returns ``(a [N,4,4], b_in [N,4,1], a_c [N,4,4], f [N,4], A_net, B)``."""
    C1 = r * math.sin(alpha) / I_w
    C2 = 1.0 / (m * r * math.sin(alpha))
    a = np.zeros((N, 4, 4))
    b_in = np.zeros((N, 4, 1))
    a_c = np.zeros((N, 4, 4))
    f = np.zeros((N, 4))
    for k in range(N):
        i = k + 1  # wheel number, 1-based
        s = (-1.0) ** i
        th = alpha + s * phi
        sn, cs = math.sin(th), math.cos(th)
        cot, tn = cs / sn, sn / cs
        w, wd = omega[k], omega_dot[k]
        tx, ty = tau[k]
        Sx, Sy = S_t[k]
        bx, by = b[k]
        a[k] = [
            [-1 / tx, 0, Sx / tx, 0],
            [0, -1 / ty, 0, Sy / ty],
            [-C1 / (w * sn), 0, -(wd / w + cot * phi_dot / s), 0],
            [0, C1 * s / (w * cs), 0, -(wd / w - tn * phi_dot / s)],
        ]
        b_in[k, :, 0] = [0, 0, 1 / (w * I_w), 1 / (w * I_w)]
        a_c[k, 2, 0] = -C2 / (w * sn)
        a_c[k, 3, 1] = C2 * s / (w * cs)
        f[k] = [bx / tx, by / ty, cot * phi_dot / s, -tn * phi_dot / s]
    A_net = np.zeros((4 * N, 4 * N))
    B = np.zeros((4 * N, N))
    for i in range(N):
        A_net[4 * i : 4 * i + 4, 4 * i : 4 * i + 4] += a[i]
        B[4 * i : 4 * i + 4, i] = b_in[i, :, 0]
        for j in range(N):
            A_net[4 * i : 4 * i + 4, 4 * j : 4 * j + 4] += Gamma[i, j] * a_c[i]
    return a, b_in, a_c, f, A_net, B


def make_plant(m, r, I_w, alpha, tau, S_t, b, omega, omega_dot, phi, phi_dot, Gamma, K=None):
    f64 = lambda x: jnp.asarray(x, dtype=jnp.float64)  # noqa: E731
    return Plant(
        vehicle=Vehicle(m=f64(m), r=f64(r), I_w=f64(I_w), alpha=f64(alpha)),
        tire=Tire(tau=f64(tau), S_t=f64(S_t), b=f64(b)),
        op=OperatingPoint(omega=f64(omega), omega_dot=f64(omega_dot), phi=f64(phi),
                          phi_dot=f64(phi_dot)),
        K=f64(jglocal.complete_graph(N) if K is None else K),
        Gamma=f64(Gamma),
    )


# Jitted once and reused: eager op-by-op dispatch of the vmapped jacfwd costs ~10 s of
# compilation on first use, the jitted function ~1 s.
_linearize = jax.jit(linearize)
_network_jacobian = jax.jit(network_jacobian)


def assert_matches_oracle(plant, args, *, eager=False):
    a, b_in, a_c, f, A_net, B = oracle(*args)
    lin = linearize(plant) if eager else _linearize(plant)
    for name, got, want in (
        ("a", lin.a, a), ("b", lin.b, b_in), ("a_c", lin.a_c, a_c), ("f", lin.f, f),
        ("A_net", lin.A_net, A_net), ("B", lin.B, B),
        ("A_c", lin.A_c, A_net - _blkdiag(a)),
    ):
        np.testing.assert_allclose(np.asarray(got), want, rtol=ORACLE_RTOL, atol=ORACLE_ATOL,
                                   err_msg=name)
    assert bool(lin.op_ok)
    A_jac, B_jac = _network_jacobian(plant)
    np.testing.assert_allclose(np.asarray(A_jac), A_net, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)
    np.testing.assert_allclose(np.asarray(B_jac), B, rtol=ORACLE_RTOL, atol=ORACLE_ATOL)


def _blkdiag(blocks):
    out = np.zeros((4 * N, 4 * N))
    for i in range(N):
        out[4 * i : 4 * i + 4, 4 * i : 4 * i + 4] = blocks[i]
    return out


def heading_ok(alpha, phi, margin=0.05):
    """Away from the singular headings: |sin|, |cos| of alpha + s_i phi >= margin for s = +-1."""
    return all(
        abs(math.sin(alpha + s * phi)) >= margin and abs(math.cos(alpha + s * phi)) >= margin
        for s in (-1.0, 1.0)
    )


# Two hand-picked operating points: every scheduling variable non-zero, omega, tau, S_t, b
# different per wheel and axis, a non-trivial (non-symmetric, signed) Gamma. The second one
# also moves alpha off pi/4, so sin(alpha) and sin(alpha + s phi) cannot be confused.
GAMMA_CUSTOM = np.array(
    [[1.0, 0.5, 0.0, 2.0], [0.3, 0.9, -0.4, 0.0], [0.0, 1.2, 1.1, 0.7], [0.6, 0.0, 0.2, 1.3]]
)
POINTS = [
    dict(m=50.0, r=0.05, I_w=0.005, alpha=math.pi / 4,
         tau=[[0.01, 0.02], [0.015, 0.012], [0.03, 0.008], [0.011, 0.025]],
         S_t=[[983.9, 900.0], [1200.0, 750.0], [640.0, 1500.0], [1010.0, 880.0]],
         b=[[52.6, 40.0], [-12.0, 60.0], [30.0, -5.0], [70.0, 10.0]],
         omega=[20.0, -15.0, 7.5, 33.0], omega_dot=[3.0, -2.0, 0.5, 8.0],
         phi=0.3, phi_dot=0.7, Gamma=GAMMA_CUSTOM),
    dict(m=35.0, r=0.07, I_w=0.011, alpha=0.6,
         tau=[[0.02, 0.01], [0.009, 0.03], [0.012, 0.018], [0.05, 0.006]],
         S_t=[[500.0, 1300.0], [-200.0, 800.0], [950.0, 990.0], [400.0, 2200.0]],
         b=[[5.0, -8.0], [90.0, 20.0], [0.0, 33.0], [-40.0, 12.0]],
         omega=[-9.0, 12.0, 40.0, -25.0], omega_dot=[-6.0, 1.0, 2.5, -0.3],
         phi=-1.1, phi_dot=-2.3, Gamma=GAMMA_CUSTOM.T),
]


def _args(pt):
    return tuple(np.asarray(pt[k], dtype=float) if isinstance(pt[k], list) else pt[k]
                 for k in ("m", "r", "I_w", "alpha", "tau", "S_t", "b", "omega", "omega_dot",
                           "phi", "phi_dot", "Gamma"))


@pytest.mark.parametrize("pt", POINTS, ids=["alpha_pi4", "alpha_0.6"])
def test_linearize_matches_analytic_oracle(pt):
    args = _args(pt)
    assert heading_ok(pt["alpha"], pt["phi"])
    assert_matches_oracle(make_plant(*args), args)


def test_linearize_matches_oracle_default_plant():
    """The D8 plant itself (python-float vehicle leaves, all-ones Gamma), linearized eagerly
    as `hlqr.design` does (the op-by-op compilation is shared with the eager design tests)."""
    plant = jglocal.default_plant()
    v, t, op = plant.vehicle, plant.tire, plant.op
    args = (v.m, v.r, v.I_w, v.alpha, np.asarray(t.tau), np.asarray(t.S_t), np.asarray(t.b),
            np.asarray(op.omega), np.asarray(op.omega_dot), float(op.phi), float(op.phi_dot),
            np.asarray(plant.Gamma))
    assert_matches_oracle(plant, args, eager=True)


@st.composite
def operating_points(draw):
    fl = lambda lo, hi: st.floats(lo, hi, allow_nan=False, allow_infinity=False)  # noqa: E731
    arr = lambda lo, hi, shape: np.array(  # noqa: E731
        draw(st.lists(fl(lo, hi), min_size=int(np.prod(shape)), max_size=int(np.prod(shape))))
    ).reshape(shape)
    phi = draw(fl(-math.pi, math.pi).filter(lambda p: heading_ok(math.pi / 4, p)))
    speed = arr(1.0, 100.0, (N,))
    sign = np.where(np.array(draw(st.lists(st.booleans(), min_size=N, max_size=N))), 1.0, -1.0)
    return (
        draw(fl(10.0, 200.0)), draw(fl(0.02, 0.2)), draw(fl(1e-3, 5e-2)), math.pi / 4,
        arr(2e-3, 0.1, (N, 2)), arr(-500.0, 3000.0, (N, 2)), arr(-100.0, 100.0, (N, 2)),
        sign * speed, arr(-50.0, 50.0, (N,)), phi, draw(fl(-5.0, 5.0)),
        arr(-1.0, 2.0, (N, N)),
    )


@settings(max_examples=25, deadline=None, derandomize=True)
@given(operating_points())
def test_linearize_matches_oracle_random(args):
    assert_matches_oracle(make_plant(*args), args)


def test_linearization_is_exact_for_affine_field():
    """Eq. (4) is affine in (x, u) at a fixed operating point: the field equals
    A_net x + B u + f at any state, and vmap over a batch of states equals a Python loop."""
    args = _args(POINTS[0])
    plant = make_plant(*args)
    lin = _linearize(plant)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(6, N, 4)) * np.array([200.0, 200.0, 0.5, 0.5])
    U = rng.normal(size=(6, N, 1)) * 5.0
    batched = jax.jit(jax.vmap(network_field, in_axes=(0, 0, None)))(
        jnp.asarray(X), jnp.asarray(U), plant
    )
    assert batched.shape == (6, N, 4)
    field = jax.jit(network_field)
    for k in range(X.shape[0]):
        single = field(jnp.asarray(X[k]), jnp.asarray(U[k]), plant)
        np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(single), rtol=1e-13,
                                   atol=1e-10)
        affine = (np.asarray(lin.A_net) @ X[k].reshape(-1) + np.asarray(lin.B) @ U[k].reshape(-1)
                  + np.asarray(lin.f).reshape(-1))
        scale = np.max(np.abs(np.asarray(lin.A_net))) * np.max(np.abs(X[k]))
        np.testing.assert_allclose(np.asarray(single).reshape(-1), affine, rtol=0,
                                   atol=1e-13 * scale)


def test_linearize_jits():
    plant = jglocal.default_plant(K=jglocal.ring_graph(), Gamma=GAMMA_CUSTOM)
    eager = linearize(plant)
    jitted = _linearize(plant)
    for name in ("a", "b", "a_c", "f", "A_net", "B"):
        np.testing.assert_allclose(np.asarray(getattr(jitted, name)),
                                   np.asarray(getattr(eager, name)), rtol=1e-13, atol=1e-13,
                                   err_msg=name)


# --------------------------------------------------------------------- structural facts
def controllability_rank(a, b, tol=1e-8):
    """Rank of the Krylov space of (a, b), by Arnoldi with re-orthogonalization.

    The plain Kalman matrix mixes entries of 1e-6 and 1e10 here, so its numerical rank is
    meaningless; Arnoldi stops when the new direction is below ``tol * ||a||``."""
    a, b = np.asarray(a, float), np.asarray(b, float)[:, 0]
    V = [b / np.linalg.norm(b)]
    norm_a = np.linalg.norm(a, 2)
    while len(V) < a.shape[0]:
        w = a @ V[-1]
        for _ in range(2):
            for v in V:
                w = w - (v @ w) * v
        if np.linalg.norm(w) <= tol * norm_a:
            break
        V.append(w / np.linalg.norm(w))
    return len(V)


def test_arnoldi_rank_helper():
    """The helper itself: a diagonal system with a repeated pole and one input is rank 2."""
    a = np.diag([-1.0, -1.0, -3.0, 5.0])
    assert controllability_rank(a, np.ones((4, 1))) == 3
    assert controllability_rank(np.diag([-1.0, -2.0, -3.0, 5.0]), np.ones((4, 1))) == 4
    assert controllability_rank(a, np.array([[1.0], [0.0], [0.0], [0.0]])) == 1


def test_symmetric_plant_structure():
    """D11: at phi = 0 with tau_x = tau_y, S_tx = S_ty the odd wheels are rank 2
    (x and y sub-systems identical, one shared input) yet stable, hence stabilizable; even
    wheels are controllable and open-loop unstable."""
    lin = _linearize(jglocal.symmetric_plant())
    for k in range(N):
        a, b = np.asarray(lin.a[k]), np.asarray(lin.b[k])
        eig = np.linalg.eigvals(a)
        if (k + 1) % 2 == 1:
            assert controllability_rank(a, b) == 2, f"wheel {k + 1}"
            assert np.max(eig.real) < 0, f"wheel {k + 1}: uncontrollable modes must be stable"
        else:
            assert controllability_rank(a, b) == 4, f"wheel {k + 1}"
            assert np.max(eig.real) > 0, f"wheel {k + 1} should be open-loop unstable"


def test_default_plant_structure():
    """tau_x != tau_y (D8): every wheel is controllable; even wheels stay unstable."""
    lin = _linearize(jglocal.default_plant())
    for k in range(N):
        a, b = np.asarray(lin.a[k]), np.asarray(lin.b[k])
        assert controllability_rank(a, b) == 4, f"wheel {k + 1}"
        if (k + 1) % 2 == 0:
            assert np.max(np.linalg.eigvals(a).real) > 0


def test_signs_and_num_wheels():
    np.testing.assert_array_equal(jglocal.params.wheel_signs(4), [-1.0, 1.0, -1.0, 1.0])
    assert jglocal.default_plant().num_wheels == 4


# ------------------------------------------------------------------------------ friction
def _mu_oracle(c, lam):
    c1, c2, c3 = c
    return math.copysign(c1 * (1 - math.exp(-c2 * abs(lam))) - c3 * abs(lam), lam)


def test_default_plant_tire_values():
    """D8, D12: dry concrete at slip 0.05, F_N = m g / 4."""
    c1, c2, c3 = 1.1973, 25.168, 0.5373
    F_N = 50.0 * 9.81 / 4
    slope = c1 * c2 * math.exp(-c2 * 0.05) - c3
    S_t_want = F_N * slope
    b_want = F_N * (_mu_oracle((c1, c2, c3), 0.05) - slope * 0.05)
    tire = jglocal.default_plant().tire
    np.testing.assert_allclose(np.asarray(tire.S_t), S_t_want, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(tire.b), b_want, rtol=1e-12)
    # The rounded values quoted in D8 (to the last printed digit).
    np.testing.assert_allclose(np.asarray(tire.S_t), 983.9, atol=0.05)
    np.testing.assert_allclose(np.asarray(tire.b), 52.6, atol=0.05)
    np.testing.assert_array_equal(np.asarray(tire.tau), [[0.01, 0.02]] * 4)
    symmetric = jglocal.symmetric_plant().tire
    np.testing.assert_array_equal(np.asarray(symmetric.tau), [[0.01, 0.01]] * 4)


@pytest.mark.parametrize("name", list(friction.SURFACES))
@pytest.mark.parametrize("lam0", [0.02, 0.05, 0.15, -0.07])
def test_tangent_touches_curve(name, lam0):
    coeffs = friction.surface(name)
    F_N = 300.0
    S_t, b = friction.tangent(coeffs, lam0, F_N)
    assert np.isfinite(float(S_t)) and np.isfinite(float(b))
    value = F_N * friction.mu(coeffs, lam0)
    slope = F_N * jax.grad(friction.mu, argnums=1)(coeffs, lam0)
    # value and slope of the tangent equal those of the curve at lam0 (float64 roundings)
    np.testing.assert_allclose(float(S_t * lam0 + b), float(value), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(float(S_t), float(slope), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(float(friction.dmu(coeffs, lam0)), float(slope) / F_N, rtol=1e-12)
    np.testing.assert_allclose(float(friction.mu(coeffs, lam0)), _mu_oracle(coeffs, lam0),
                               rtol=1e-12)


@pytest.mark.parametrize("name", list(friction.SURFACES))
def test_mu_is_odd_and_surfaces_finite(name):
    coeffs = friction.surface(name)
    lam = jnp.linspace(-1.0, 1.0, 41)
    np.testing.assert_allclose(np.asarray(friction.mu(coeffs, -lam)),
                               -np.asarray(friction.mu(coeffs, lam)), rtol=0, atol=1e-15)
    assert float(friction.mu(coeffs, 0.0)) == 0.0
    plant = jglocal.default_plant(name)
    assert np.all(np.isfinite(np.asarray(plant.tire.S_t)))
    assert np.all(np.isfinite(np.asarray(plant.tire.b)))


def test_surface_table_and_aliases():
    table = {
        "dry_concrete": (1.1973, 25.168, 0.5373), "dry_asphalt": (1.2801, 23.99, 0.52),
        "wet_asphalt": (0.857, 33.822, 0.347), "dry_cobblestone": (1.3713, 6.4565, 0.6691),
        "wet_cobblestone": (0.4004, 33.708, 0.1204), "snow": (0.1946, 94.129, 0.0646),
        "ice": (0.05, 306.39, 0.0),
    }
    assert set(friction.SURFACES) == set(table)
    for name, c in table.items():
        assert tuple(friction.surface(name)) == c
    assert friction.surface("Dry Concrete") == friction.surface("dry-concrete")


def test_tangent_broadcasts_per_wheel():
    """A scenario: per-wheel surfaces ([N, 1] coefficients), per-wheel slips and loads."""
    names = ["dry_concrete", "ice", "snow", "wet_asphalt"]
    coeffs = friction.Burckhardt(*(jnp.array([[friction.SURFACES[n][k]] for n in names])
                                   for k in range(3)))
    lam0 = jnp.array([[0.05, 0.04], [0.01, 0.02], [0.05, 0.08], [0.1, 0.03]])
    S_t, b = friction.tangent(coeffs, lam0, 120.0)
    assert S_t.shape == b.shape == (N, 2)
    for i, n in enumerate(names):
        for ax in range(2):
            S_ref, b_ref = friction.tangent(friction.surface(n), float(lam0[i, ax]), 120.0)
            np.testing.assert_allclose(float(S_t[i, ax]), float(S_ref), rtol=1e-14)
            np.testing.assert_allclose(float(b[i, ax]), float(b_ref), rtol=1e-14)


# --------------------------------------------------------------------------------- graphs
def _k_oracle(adj):
    adj = np.asarray(adj, float)
    K = adj.copy()
    np.fill_diagonal(K, 0.0)
    for i in range(adj.shape[0]):
        K[i, i] = sum(adj[i, j] for j in range(adj.shape[0]) if j != i)
    return K


def test_information_structure_eq7():
    complete = jglocal.complete_graph(4)
    np.testing.assert_array_equal(np.asarray(complete), np.ones((4, 4)) + 2 * np.eye(4))
    ring = np.asarray(jglocal.ring_graph(4))
    np.testing.assert_array_equal(
        ring, [[2, 1, 0, 1], [1, 2, 1, 0], [0, 1, 2, 1], [1, 0, 1, 2]]
    )
    # Directed, with self-loops (which eq. 7 ignores) and a wheel that listens to nobody.
    adj = np.array([[1, 1, 0, 0], [0, 0, 1, 1], [1, 0, 1, 0], [0, 0, 0, 0]])
    K = np.asarray(jglocal.information_structure(adj))
    np.testing.assert_array_equal(K, _k_oracle(adj))
    np.testing.assert_array_equal(np.diag(K), [1, 2, 1, 0])
    np.testing.assert_array_equal(np.asarray(jglocal.ring_graph(5)), _k_oracle(
        np.roll(np.eye(5), 1, axis=1) + np.roll(np.eye(5), -1, axis=1)))


def test_default_graphs():
    plant = jglocal.default_plant()
    np.testing.assert_array_equal(np.asarray(plant.K), _k_oracle(np.ones((4, 4))))
    np.testing.assert_array_equal(np.asarray(plant.Gamma), np.ones((4, 4)))
    ring = jglocal.default_plant(K=jglocal.ring_graph())
    np.testing.assert_array_equal(np.asarray(ring.K), np.asarray(jglocal.ring_graph()))
