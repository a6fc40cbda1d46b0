"""The plant (:mod:`jglocal.vehicle`) against the design model, eq. (4), as
docs/vehicle_model.md derives them: wheel numbering, the reading of eqs. (1)-(2), energy and
load transfer, and the plant's Jacobian at the Sec. V operating point entry by entry.

Each comparison asserts what the document says: agreement where it says they agree (with the
tolerance its derivation gives), and the derived factor or sign where it says they differ, so
the document and the code cannot drift apart. The closed forms (``g_w``, ``g_t``, ``G``, ...)
are the document's, typed here with numpy from the chassis constants; the numerical Jacobian is
``jax.jacfwd`` of :func:`jglocal.vehicle.vehicle_field` after the change of variables
``omega_i -> lambda_i`` (section 3 of the document).
"""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jglocal import friction, lower, params, vehicle
from jglocal.linearize import linearize
from jglocal.params import GRAVITY, default_plant, wheel_signs
from jglocal.wheel import network_field

N = 4
S = wheel_signs(N)  # s_i = (-1)^i = [-1, 1, -1, 1]
LAM0 = 0.05  # operating slip of the Sec. V point (D8)
OMEGA0 = 20.0  # rad/s (D8)
# Jacobian identities: jacfwd is exact differentiation, the change of variables costs one 4x4
# block inverse of a diagonal-dominant matrix, so entries agree to a few float64 roundings.
IDENTITY_RTOL = 1e-9
IDENTITY_ATOL = 1e-9

# z = (pose [3], twist [3], lambda [4], F [4]): the plant in slip coordinates.
POSE, TWIST, LAM, FORCE = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 14)


# ------------------------------------------------------------------------- the plant in z
def _slip_coordinates(x, chassis, road):
    """``x -> z``: the wheel spins replaced by the slip ratios."""
    return jnp.concatenate([x[:6], vehicle.outputs(x, chassis, road).slip, x[10:]])


@jax.jit
def plant_jacobian(x, T, chassis, road):
    """``(A [14, 14], B [14, 4])`` of the plant in ``z``: with ``dz/dt = (dz/dx) f(x)``,
    ``d(dz/dt)/dz = [d/dx ((dz/dx) f(x))] (dz/dx)^{-1}`` and ``d(dz/dt)/dT = (dz/dx) df/dT``."""
    to_z = partial(_slip_coordinates, chassis=chassis, road=road)

    def z_dot(x, T):
        return jax.jvp(to_z, (x,), (vehicle.vehicle_field(x, T, chassis, road),))[1]

    J = jax.jacfwd(to_z)(x)
    return jax.jacfwd(z_dot, 0)(x, T) @ jnp.linalg.inv(J), jax.jacfwd(z_dot, 1)(x, T)


# jitted: run eagerly, every operation of these would compile on its own
_field = jax.jit(vehicle.vehicle_field)
_outputs = jax.jit(vehicle.outputs)
_energy_rate = jax.jit(lambda x, f, chassis: jax.jvp(
    lambda y: vehicle.kinetic_energy(y, chassis), (x,), (f,))[1])  # dE/dt along f


# ------------------------------------------------------------------ the document's closed forms
class Model:
    """Chassis constants and the closed forms of docs/vehicle_model.md, numpy only."""

    def __init__(self, chassis):
        self.ch = chassis
        self.a = float(chassis.alpha)
        self.sa, self.ca = np.sin(self.a), np.cos(self.a)
        self.C1 = chassis.r * self.sa / chassis.I_w  # eq. (4)'s C1
        self.C2 = 1.0 / (chassis.m * chassis.r * self.sa)  # eq. (4)'s C2
        lx, ly = chassis.l_x, chassis.l_y
        self.p = np.array([[lx, ly], [lx, -ly], [-lx, -ly], [-lx, ly]])  # FL, FR, RR, RL
        self.e = np.stack([np.full(N, self.sa), S * self.ca], axis=1)  # e_i = (sin a, s_i cos a)
        self.k = self.p[:, 0] * self.e[:, 1] - self.p[:, 1] * self.e[:, 0]  # p_i x e_i
        # G = M^T diag(1/m, 1/m, 1/I_z) M: the body's inverse mass matrix seen by the wheels.
        self.G = self.e @ self.e.T / chassis.m + np.outer(self.k, self.k) / chassis.I_z

    def speeds(self, omega, lam):
        """``(v_w, d, v_t)`` on the driving branch (``|v_w| > |v_t|``) at slip ``lam``."""
        v_w = self.ch.r * omega * self.sa
        d = np.sqrt(v_w ** 2 + self.ch.v_eps ** 2)
        return v_w, d, v_w - lam * d

    def slip_gradients(self, v_w, d, lam):
        """``g_w = dlambda/dv_w`` and ``g_t = dlambda/dv_t``."""
        return (1.0 - lam * v_w / d) / d, -1.0 / d


def straight_state(model, omega, lam, F):
    """Rolling straight ahead (phi = phi_dot = 0), every wheel at ``omega`` with slip ``lam``
    and tire force ``F``; returns the state and the body speed ``v_x``."""
    _, _, v_t = model.speeds(omega, lam)
    v_x = v_t / model.sa  # v_t,i = e_i . (v_x, 0) = v_x sin(alpha) on every wheel
    x = jnp.concatenate([jnp.zeros(3), jnp.array([v_x, 0.0, 0.0]), jnp.full(N, omega),
                         jnp.full(N, F)])
    return x, v_x


@pytest.fixture(scope="module")
def setup():
    chassis = params.default_vehicle()
    road = vehicle.uniform_road("dry_concrete", chassis)
    model = Model(chassis)
    coeffs = friction.surface("dry_concrete")
    F_N = chassis.m * GRAVITY / N
    F0 = F_N * float(friction.mu(coeffs, LAM0))  # tire lag at rest, F = F_N mu(lambda_0)
    T0 = chassis.r * model.sa * F0  # eq. (1) at steady spin: omega_dot = 0 (D8)
    x_op, v_x = straight_state(model, OMEGA0, LAM0, F0)
    A, B = (np.asarray(m) for m in plant_jacobian(x_op, jnp.full(N, T0), chassis, road))
    x_coast, _ = straight_state(model, OMEGA0, LAM0, 0.0)
    A_c, B_c = (np.asarray(m) for m in plant_jacobian(x_coast, jnp.zeros(N), chassis, road))
    return dict(chassis=chassis, road=road, model=model, coeffs=coeffs, F_N=F_N, F0=F0, T0=T0,
                x_op=x_op, v_x=v_x, A=A, B=B, A_coast=A_c, B_coast=B_c,
                eq4=linearize(default_plant()))


def closed_forms(model, omega, lam, v_dot_t):
    """The document's plant entries at a straight-rolling point with ``omega_dot = 0``:
    torque input ``p_T``, local tire reaction ``p_F``, body coupling ``q [N, N]`` and slip
    drift ``p_lam`` (``v_dot_t`` is the contact points' ground acceleration along e_i)."""
    v_w, d, _ = model.speeds(omega, lam)
    g_w, g_t = model.slip_gradients(v_w, d, lam)
    p_T = g_w * model.C1
    p_F = -g_w * model.C1 * model.ch.r * model.sa
    q = g_t * model.G
    p_lam = (v_w / d ** 3) * v_dot_t / g_w
    return dict(v_w=v_w, d=d, g_w=g_w, g_t=g_t, p_T=p_T, p_F=p_F, q=q, p_lam=p_lam)


# ----------------------------------------------------------------------- 1. geometry, numbering
def test_numbering_matches_roller_orientation(setup):
    ch, model = setup["chassis"], setup["model"]
    P = np.asarray(vehicle.wheel_positions(ch))
    np.testing.assert_array_equal(np.sign(P), [[1, 1], [1, -1], [-1, -1], [-1, 1]])  # FL FR RR RL
    e = np.asarray(vehicle.force_directions(ch))
    np.testing.assert_allclose(e, model.e, rtol=0, atol=1e-15)
    # The diagonal pairs (1, 3) and (2, 4) share a roller orientation: s_i = (-1)^i is the
    # roller handedness, and neighbours have the other one.
    np.testing.assert_array_equal(e[0], e[2])
    np.testing.assert_array_equal(e[1], e[3])
    assert np.all(np.sign(e[:, 1]) == S)
    # The roller-axis lines miss the centre (|p_i x e_i| > 0): the yaw-capable configuration.
    assert np.all(np.abs(model.k) > 0.1 * (ch.l_x + ch.l_y))
    # Textbook inverse kinematics of the standard ("X", seen from above) mecanum layout,
    # FL: vx - vy - (lx+ly) wz; FR: vx + vy + (lx+ly) wz; RR: vx - vy + (lx+ly) wz;
    # RL: vx + vy - (lx+ly) wz, all over r (Taheri, Qiao, Ghaeminezhad 2015).
    L = ch.l_x + ch.l_y
    rng = np.random.default_rng(0)
    for vx, vy, wz in rng.normal(size=(5, 3)):
        textbook = np.array([vx - vy - L * wz, vx + vy + L * wz, vx - vy + L * wz,
                             vx + vy - L * wz]) / ch.r
        got = np.asarray(vehicle.inverse_kinematics(ch, jnp.array([vx, vy, wz])))
        np.testing.assert_allclose(got, textbook, rtol=1e-12, atol=1e-12)  # roundings only


def test_default_chassis_is_the_documented_platform(setup):
    ch = setup["chassis"]
    assert (ch.m, ch.r, ch.I_w, ch.l_x, ch.l_y, ch.v_eps) == (50.0, 0.05, 0.005, 0.25, 0.2, 0.05)
    assert ch.alpha == pytest.approx(np.pi / 4, abs=1e-15)
    assert ch.I_z == pytest.approx(ch.m * (0.5 ** 2 + 0.4 ** 2) / 12, rel=1e-15)  # uniform plate


# ------------------------------------------------------------ 2. derivation: eq. (1), energy, loads
def test_eq1_reading_gives_textbook_traction(setup):
    """Steady spin (omega_dot = 0) needs T_i = r sin(alpha) F_i, and straight-ahead torques
    then push the body with sum_i T_i / r, the textbook mecanum result (eq. (2) read literally,
    F = F_T sin(alpha), would give half of it at 45 degrees)."""
    ch, road, model = setup["chassis"], setup["road"], setup["model"]
    T = jnp.array([1.0, 2.0, 1.5, 0.5])
    F = T / (ch.r * model.sa)
    x = jnp.concatenate([jnp.zeros(3), jnp.array([0.5, 0.0, 0.0]), jnp.full(N, 10.0), F])
    dx = np.asarray(_field(x, T, ch, road))
    np.testing.assert_allclose(dx[6:10], 0.0, atol=1e-12)  # omega_dot = 0
    assert ch.m * dx[3] == pytest.approx(float(jnp.sum(T)) / ch.r, rel=1e-12)


def test_energy_balance(setup):
    """dE/dt = sum T omega - sum F (v_w - v_t); the loss is >= 0 when F = F_N mu(lambda)."""
    ch, road = setup["chassis"], setup["road"]
    rng = np.random.default_rng(1)
    for _ in range(3):
        x = jnp.asarray(np.concatenate([rng.normal(size=3), rng.normal(size=3),
                                        10 * rng.normal(size=N), 50 * rng.normal(size=N)]))
        T = jnp.asarray(rng.normal(size=N))
        f = _field(x, T, ch, road)
        dE = _energy_rate(x, f, ch)
        out = _outputs(x, ch, road)
        power = jnp.sum(T * x[6:10]) - jnp.sum(x[10:] * (out.v_w - out.v_t))
        assert float(dE) == pytest.approx(float(power), rel=1e-10, abs=1e-9)  # roundings
        # steady-state tire forces: F_ss (v_w - v_t) >= 0 (friction opposes sliding)
        assert np.all(np.asarray(out.F_ss * (out.v_w - out.v_t)) >= 0.0)
    # ... on every surface: mu is concave on [0, 2] (|lambda| <= 2), so mu(2) > 0 suffices
    for name in friction.surface_names():
        assert float(friction.mu(friction.surface(name), 2.0)) > 0, name


def test_load_transfer_balances_pitch_and_roll(setup):
    """h_cg > 0: loads sum to the weight, and the rear-front (left-right) difference times the
    half wheelbase (track) equals m a h (the pitch/roll moment of the tire forces)."""
    ch = params.default_vehicle(h_cg=0.15)
    road = vehicle.uniform_road("dry_concrete", ch)
    F = jnp.array([40.0, 10.0, -20.0, 30.0])
    a_body = np.asarray(vehicle.force_map(ch))[:2] @ np.asarray(F) / ch.m
    load = np.asarray(vehicle.normal_loads(ch, road, F))
    assert load.sum() == pytest.approx(ch.m * GRAVITY, rel=1e-12)
    front, rear, left, right = load[[0, 1]].sum(), load[[2, 3]].sum(), load[[0, 3]].sum(), \
        load[[1, 2]].sum()
    assert (rear - front) * ch.l_x == pytest.approx(ch.m * a_body[0] * ch.h_cg, rel=1e-12)
    assert (right - left) * ch.l_y == pytest.approx(ch.m * a_body[1] * ch.h_cg, rel=1e-12)


@pytest.mark.parametrize("static", [(122.625,) * 4, (100.0, 100.0, 145.25, 145.25)],
                         ids=["equal", "unequal"])
def test_load_transfer_conserves_the_total_for_any_static_loads(static):
    """The transfer is additive: with unequal static loads (a rear-heavy robot) under a
    5.66 m/s^2 acceleration the loads still sum to the static total (a multiplicative transfer
    gave 521.8 N for a 490.5 N weight), and the pitch and roll moments balance m a h."""
    ch = params.default_vehicle(h_cg=0.15)
    road = vehicle.uniform_road("dry_concrete", ch)._replace(F_N=jnp.asarray(static))
    M = np.asarray(vehicle.force_map(ch))
    # Tire forces whose resultant gives a = (4, 4) m/s^2 (|a| = 5.66) in the body frame.
    target = np.array([4.0, 4.0]) * ch.m
    F = jnp.asarray(np.linalg.lstsq(M[:2], target, rcond=None)[0])
    a_body = M[:2] @ np.asarray(F) / ch.m
    np.testing.assert_allclose(a_body, [4.0, 4.0], rtol=1e-12)
    load = np.asarray(vehicle.normal_loads(ch, road, F))
    assert np.all(load > 0)
    assert load.sum() == pytest.approx(sum(static), rel=1e-12)
    delta = load - np.asarray(static)
    P = np.asarray(friction.WHEEL_POSITIONS)
    assert -(delta * P[:, 0]).sum() * ch.l_x == pytest.approx(ch.m * a_body[0] * ch.h_cg)
    assert -(delta * P[:, 1]).sum() * ch.l_y == pytest.approx(ch.m * a_body[1] * ch.h_cg)


def test_a_lifting_wheel_passes_its_load_to_the_others():
    """Under a hard forward-left acceleration the rear-right wheel would pull the ground: it
    lifts (load 0), and the other three carry the whole static total."""
    ch = params.default_vehicle(h_cg=0.4)
    road = vehicle.uniform_road("dry_concrete", ch)
    M = np.asarray(vehicle.force_map(ch))
    F = jnp.asarray(np.linalg.lstsq(M[:2], np.array([-12.0, -12.0]) * ch.m, rcond=None)[0])
    unclipped = np.asarray(road.F_N) - ch.m * ch.h_cg * (
        (M[:2] @ np.asarray(F) / ch.m) @ (np.asarray(friction.WHEEL_POSITIONS)
                                          / (4 * np.array([ch.l_x, ch.l_y]))).T)
    assert unclipped.min() < 0  # the case is real
    load = np.asarray(vehicle.normal_loads(ch, road, F))
    assert load[np.argmin(unclipped)] == 0.0 and np.all(np.delete(load, np.argmin(unclipped)) > 0)
    assert load.sum() == pytest.approx(float(np.sum(road.F_N)), rel=1e-12)


# ---------------------------------------------- 3. the Jacobian at the Sec. V operating point
def test_operating_point(setup):
    """All wheels at 20 rad/s with slip 0.05, tire lag and wheel spin at rest; the body speed is
    r omega (1 - lambda_0 sqrt(1 + (v_eps / v_w)^2))."""
    ch, road, model = setup["chassis"], setup["road"], setup["model"]
    out = _outputs(setup["x_op"], ch, road)
    np.testing.assert_allclose(np.asarray(out.slip), LAM0, rtol=1e-13)
    dx = np.asarray(_field(setup["x_op"], jnp.full(N, setup["T0"]), ch, road))
    np.testing.assert_allclose(dx[6:], 0.0, atol=1e-9)  # omega_dot = 0, F_dot = 0
    v_w = ch.r * OMEGA0 * model.sa
    expected = ch.r * OMEGA0 * (1 - LAM0 * np.sqrt(1 + (ch.v_eps / v_w) ** 2))
    assert setup["v_x"] == pytest.approx(expected, rel=1e-13)
    # the body accelerates at mu(lambda_0) g sin(alpha) (four equal tire forces)
    mu0 = float(friction.mu(setup["coeffs"], LAM0))
    assert dx[3] == pytest.approx(mu0 * GRAVITY * model.sa, rel=1e-12)


@pytest.mark.parametrize("point", ["op", "coast"])
def test_jacobian_matches_derivation(setup, point):
    """jacfwd of the plant in slip coordinates equals the document's closed forms."""
    model = setup["model"]
    A, B = (setup["A"], setup["B"]) if point == "op" else (setup["A_coast"], setup["B_coast"])
    F = setup["F0"] if point == "op" else 0.0
    v_dot_t = model.G @ np.full(N, F)  # e_i . a_body + k_i phi_ddot (phi_dot = 0)
    cf = closed_forms(model, OMEGA0, LAM0, v_dot_t)
    tau, S_t = float(setup["road"].tau[0]), setup["F_N"] * float(friction.dmu(setup["coeffs"],
                                                                            LAM0))
    I = np.eye(N)
    close = partial(np.testing.assert_allclose, rtol=IDENTITY_RTOL, atol=IDENTITY_ATOL)
    close(A[FORCE, FORCE], -I / tau)  # tire lag, eq. (3)
    close(A[FORCE, LAM], S_t / tau * I)  # the tangent F_N mu'(lambda_0), D12
    close(A[FORCE, :6], 0.0)  # h_cg = 0: F_dot sees only (lambda, F)
    close(B[LAM], cf["p_T"] * I)  # torque input
    close(B[FORCE], 0.0)
    close(A[LAM, FORCE], cf["p_F"] * I + cf["q"])  # local reaction + body coupling
    close(A[LAM, LAM], np.diag(cf["p_lam"]))  # slip drift of the accelerating body
    close(A[LAM, 3:5], (cf["p_lam"] / cf["d"])[:, None] * model.e)  # same drift, body speed
    close(A[LAM, 2], -cf["p_lam"] / cf["d"] * S * model.ca * setup["v_x"])  # ... and heading
    close(A[LAM, 0:2], 0.0)
    centripetal = S * model.ca * setup["v_x"] / cf["d"]
    close(A[LAM, 5], centripetal + cf["p_lam"] * model.k / cf["d"])  # phi_dot column


def lifted_plant(setup):
    """``(A_hat [16, 16], B_hat [16, 4])``: the plant's (F, lambda) Jacobian written in the
    controller's coordinates with eq. (4)'s sparsity (the document's table)."""
    A, B, model = setup["A"], setup["B"], setup["model"]
    theta = model.a + S * 0.0  # phi_s = 0 (the fixed design)
    c, s = np.cos(theta), np.sin(theta)
    A_hat, B_hat = np.zeros((4 * N, 4 * N)), np.zeros((4 * N, N))
    for i in range(N):
        r = 4 * i
        A_hat[r, r] = A_hat[r + 1, r + 1] = A[10 + i, 10 + i]
        A_hat[r, r + 2] = A_hat[r + 1, r + 3] = A[10 + i, 6 + i]
        A_hat[r + 2, r + 2] = A_hat[r + 3, r + 3] = A[6 + i, 6 + i]
        for j in range(N):
            A_hat[r + 2, 4 * j] = c[i] / c[j] * A[6 + i, 10 + j]
            A_hat[r + 3, 4 * j + 1] = s[i] / s[j] * A[6 + i, 10 + j]
        B_hat[r + 2, i] = c[i] * B[6 + i, i]
        B_hat[r + 3, i] = s[i] * B[6 + i, i]
    return A_hat, B_hat


def test_plant_in_controller_coordinates(setup):
    """lower.wheel_coordinates lifts (F_i, lambda_i) to x_i; on that image the plant's wheel
    dynamics are exactly eq. (4)'s pattern with the lifted entries: W A = A_hat W, W B = B_hat."""
    model, A, B = setup["model"], setup["A"], setup["B"]

    def lift(z):
        return lower.wheel_coordinates(z[FORCE], z[LAM], jnp.asarray(0.0), model.a).reshape(-1)

    # [16, 14], linear in (F, lambda); jitted: see _field
    W = np.asarray(jax.jit(jax.jacfwd(lift))(jnp.zeros(6 + 2 * N)))
    wheels = np.r_[LAM, FORCE]
    A_hat, B_hat = lifted_plant(setup)
    close = partial(np.testing.assert_allclose, rtol=1e-12, atol=1e-12)
    close(W[:, wheels] @ A[np.ix_(wheels, wheels)], A_hat @ W[:, wheels])
    close(W[:, wheels] @ B[wheels], B_hat)


def y_right_directions(chassis, phi):
    """``(u_x [N], u_y [N])``: world components of each wheel's unit force direction in the frame
    with x forward (at heading 0) and y to the right, at eq. (4)'s heading ``phi``. With z down
    that heading is positive clockwise seen from above, i.e. the plant's heading is ``-phi``."""
    u = np.asarray(vehicle.rotation(-phi)) @ np.asarray(vehicle.force_directions(chassis)).T
    return u[0], -u[1]


@pytest.mark.parametrize("phi", [0.0, 0.3, -0.5])
def test_eq4_slip_rows_in_y_right_reading(setup, phi):
    """Read eq. (4) with F_x,i = F_i sin(theta_i), F_y,i = -s_i F_i cos(theta_i) (the world
    components, y to the right, theta_i = alpha + s_i phi) and lambda_x,i = lambda_y,i = lambda_i:
    its a31 F_x and a42 F_y are -C1 F / omega on every wheel at every heading, and the plant's
    local reaction and torque column are v_w g_w = (1 - lambda_0)(1 + O((v_eps/v_w)^2)) times
    eq. (4)'s a31 F_x / F, a42 F_y / F and B. The reading does not reach the tire-lag rows
    (they would need S_t sin(theta_i) and -s_i S_t cos(theta_i)); the loop products
    (1,3)(3,1) and (2,4)(4,2), the same in every reading that rescales components, keep eq.
    (4)'s 1/(sin theta v_w g_w) and the even wheels' opposite sign."""
    ch, road, model = setup["chassis"], setup["road"], setup["model"]
    theta = model.a + S * phi
    ux, uy = y_right_directions(ch, phi)
    np.testing.assert_allclose(ux, np.sin(theta), rtol=0, atol=1e-15)  # roundings only
    np.testing.assert_allclose(uy, -S * np.cos(theta), rtol=0, atol=1e-15)
    # the plant at heading -phi with the same body velocity
    x = np.asarray(setup["x_op"]).copy()
    x[2] = -phi
    x[3:5] = np.asarray(vehicle.rotation(-phi)) @ x[3:5]
    A, B = (np.asarray(m) for m in plant_jacobian(jnp.asarray(x), jnp.full(N, setup["T0"]),
                                                  ch, road))
    cf = closed_forms(model, OMEGA0, LAM0, 0.0)
    p_F = np.diag(A[LAM, FORCE] - cf["q"])  # local reaction: total minus body coupling
    p_T = np.diag(B[LAM])
    plant = default_plant()
    eq4 = linearize(plant._replace(op=plant.op._replace(phi=jnp.asarray(phi))))
    a, b = np.asarray(eq4.a), np.asarray(eq4.b)[:, :, 0]
    # eq. (4)'s trig factors are the inverse of the decomposition: heading-free products
    np.testing.assert_allclose(a[:, 2, 0] * ux, -model.C1 / OMEGA0, rtol=1e-12)
    np.testing.assert_allclose(a[:, 3, 1] * uy, -model.C1 / OMEGA0, rtol=1e-12)
    # plant = v_w g_w x eq. (4), exactly (measured 4e-16; jacfwd and the 4x4 inverse: 1e-9)
    k = cf["v_w"] * cf["g_w"]
    close = partial(np.testing.assert_allclose, rtol=IDENTITY_RTOL, atol=0)
    close(p_F, k * a[:, 2, 0] * ux)
    close(p_F, k * a[:, 3, 1] * uy)
    close(p_T, k * b[:, 2])
    close(p_T, k * b[:, 3])
    # ... and (1 - lambda_0) x eq. (4) to the regularization: measured 2.37e-3, bound
    # (v_eps/v_w)^2 / 2 = 2.5e-3
    tol = (ch.v_eps / cf["v_w"]) ** 2 / 2
    for eq4_entry in (a[:, 2, 0] * ux, a[:, 3, 1] * uy):
        np.testing.assert_allclose(p_F, (1 - LAM0) * eq4_entry, rtol=tol, atol=0)
    np.testing.assert_allclose(p_T, (1 - LAM0) * b[:, 2], rtol=tol, atol=0)
    assert np.all(np.abs(p_F / ((1 - LAM0) * a[:, 2, 0] * ux) - 1) > 0.5 * tol)  # not exact
    # Tire-lag rows: in the reading dF_x/dlambda = sin(theta) S_t / tau, dF_y/dlambda =
    # -s_i cos(theta) S_t / tau; eq. (4) (D8) has S_t / tau_x and S_t / tau_y on every wheel.
    S_t_tau = np.diag(A[FORCE, LAM])
    tau_x, tau_y = np.asarray(plant.tire.tau[0])
    np.testing.assert_allclose(a[:, 0, 2], S_t_tau, rtol=1e-10)
    np.testing.assert_allclose(a[:, 1, 3], S_t_tau * tau_x / tau_y, rtol=1e-10)
    # reading-independent loop products, over the plant's (S_t / tau) p_F
    loop_x = a[:, 0, 2] * a[:, 2, 0] / (S_t_tau * p_F)
    loop_y = a[:, 1, 3] * a[:, 3, 1] * tau_y / tau_x / (S_t_tau * p_F)
    np.testing.assert_allclose(loop_x, 1 / (ux * k), rtol=1e-9)
    np.testing.assert_allclose(loop_y, 1 / (uy * k), rtol=1e-9)
    assert np.all(np.sign(loop_y) == -S)  # even wheels: a positive force-slip loop in eq. (4)
    if phi == 0.0:
        np.testing.assert_allclose(np.abs(loop_x), 1.4922, atol=5e-5)


def test_tire_lag_rows_agree_with_eq4(setup):
    """Rows 1-2: -1/tau and S_t/tau with the same tangent (D8); the plant has one tau per wheel,
    so eq. (4)'s y rows (tau_y = 0.02 s, D8) are slower by tau / tau_y."""
    A, a = setup["A"], np.asarray(setup["eq4"].a)
    tau_x, tau_y = np.asarray(default_plant().tire.tau[0])
    for i in range(N):
        assert a[i, 0, 0] == pytest.approx(A[10 + i, 10 + i], rel=1e-12)  # -1/tau_x
        assert a[i, 0, 2] == pytest.approx(A[10 + i, 6 + i], rel=1e-10)  # S_t/tau_x, same S_t
        assert a[i, 1, 1] / A[10 + i, 10 + i] == pytest.approx(tau_x / tau_y, rel=1e-12)
        assert a[i, 1, 3] / A[10 + i, 6 + i] == pytest.approx(tau_x / tau_y, rel=1e-10)
        assert a[i, 0, 1] == a[i, 0, 3] == a[i, 1, 0] == a[i, 1, 2] == 0.0
    # intercepts: eq. (4)'s f_1 = b / tau_x with D8's tangent; the plant's affine part in the
    # controller's coordinates is cos(theta) (F_N mu(lambda_0) - S_t lambda_0) / tau
    F_N, coeffs, tau = setup["F_N"], setup["coeffs"], float(setup["road"].tau[0])
    b = F_N * (float(friction.mu(coeffs, LAM0)) - float(friction.dmu(coeffs, LAM0)) * LAM0)
    np.testing.assert_allclose(np.asarray(default_plant().tire.b), b, rtol=1e-12)
    f = np.asarray(setup["eq4"].f)
    plant_intercept = np.cos(setup["model"].a) * b / tau
    np.testing.assert_allclose(f[:, 0] / plant_intercept, 1 / np.cos(setup["model"].a),
                               rtol=1e-12)


def test_torque_input(setup):
    """Scalar slip: dlambda_dot/dT = v_w g_w / (I_w omega) = (1 - lambda_0)(1 + O((v_eps/v_w)^2))
    times eq. (4)'s 1/(I_w omega), so eq. (4) has 1/(v_w g_w) = 1.0551 times the plant's torque
    authority (5.5 %). In the controller's coordinates the column carries cos(theta_i) and
    sin(theta_i) as well: that map, not eq. (4), turns 1.0551 into 1.4922 (= sqrt(2) 1.0551)."""
    model, B, b = setup["model"], setup["B"], np.asarray(setup["eq4"].b)[:, :, 0]
    cf = closed_forms(model, OMEGA0, LAM0, 0.0)
    ratio = np.diag(B[LAM]) / b[:, 2]
    np.testing.assert_allclose(ratio, cf["v_w"] * cf["g_w"], rtol=1e-10)
    # agree to O(lambda_0): the bound is lambda_0 plus the regularization's (v_eps/v_w)^2
    assert np.all(np.abs(ratio - 1) <= LAM0 + (model.ch.v_eps / cf["v_w"]) ** 2)
    theta = model.a + S * 0.0  # phi_s = 0 (the fixed design)
    # in x_i = [F c, F s, lam c, lam s] (test_plant_in_controller_coordinates): c and s times
    _, B_hat = lifted_plant(setup)
    np.testing.assert_allclose(B_hat[2::4].sum(1) / b[:, 2], np.cos(theta) * ratio, rtol=1e-12)
    np.testing.assert_allclose(B_hat[3::4].sum(1) / b[:, 3], np.sin(theta) * ratio, rtol=1e-12)
    # Torque authority of eq. (4) over the plant's. Unscaled slip: 1/(v_w g_w) = 1.05512
    # (measured), 1/(1 - lambda_0) = 1.05263 up to the regularization's (v_eps/v_w)^2 / 2.
    excess = b[:, 2] / np.diag(B[LAM])
    np.testing.assert_allclose(excess, 1 / (1 - LAM0), rtol=(model.ch.v_eps / cf["v_w"]) ** 2 / 2)
    assert np.all((excess > 1.05) & (excess < 1.06))  # about 5.5 %, not 49 %
    # In the controller's coordinates (slip scaled by cos theta = 1/sqrt(2)): 1.4922, the
    # unscaled excess times 1/cos(theta) exactly.
    lifted_excess = b[:, 2] / B_hat[2::4].sum(1)
    np.testing.assert_allclose(lifted_excess / excess, 1 / np.cos(theta), rtol=1e-12)
    np.testing.assert_allclose(lifted_excess, 1.4922, atol=5e-5)  # the former "49 %"


def test_tire_reaction_trig_factors_and_even_sign(setup):
    """Local reaction through the wheel spin: the plant's -(1 - lambda_0) C1 / omega on every
    wheel; eq. (4)'s a31 = -C1 / (omega sin theta) and a42 = s_i C1 / (omega cos theta):
    measured ratios equal 1 / (sin theta v_w g_w) and -s_i / (cos theta v_w g_w), so against the
    plant's scalar force F (and in the controller's coordinates, which scale F and lambda alike)
    the even wheels' a42 has the opposite sign. In the y-right reading the trig factors and this
    sign belong to the force components instead (test_eq4_slip_rows_in_y_right_reading)."""
    model, a = setup["model"], np.asarray(setup["eq4"].a)
    cf = closed_forms(model, OMEGA0, LAM0, 0.0)
    theta = model.a + S * 0.0
    p_F = np.diag(setup["A"][LAM, FORCE] - cf["q"])  # local part: total minus body coupling
    # v_eps = 0 value; the regularization moves it by O((v_eps/v_w)^2)
    np.testing.assert_allclose(p_F, -(1 - LAM0) * model.C1 / OMEGA0,
                               rtol=(model.ch.v_eps / cf["v_w"]) ** 2)
    np.testing.assert_allclose(a[:, 2, 0] / p_F, 1 / (np.sin(theta) * cf["v_w"] * cf["g_w"]),
                               rtol=1e-10)
    np.testing.assert_allclose(a[:, 3, 1] / p_F, -S / (np.cos(theta) * cf["v_w"] * cf["g_w"]),
                               rtol=1e-10)
    assert np.all(p_F < 0)  # physics: the reaction always opposes the slip
    assert np.all(np.sign(a[:, 3, 1]) == S)  # eq. (4): positive on wheels 2, 4, unlike p_F
    # same 1/omega scale with C1: |a31 sin theta / p_F| = 1 to O(lambda_0)
    assert np.all(np.abs(np.abs(a[:, 2, 0] * np.sin(theta) / p_F) - 1) <= 1.2 * LAM0)


def test_body_coupling(setup):
    """The plant couples wheel i to wheel j through -(e_i . e_j / m + k_i k_j / I_z) / d:
    the translational part has eq. (4)'s C2 / omega scale (to O((v_eps/v_w)^2)) but vanishes
    between opposite roller handedness; eq. (4) (Gamma all-ones, D1) couples every pair
    alike with -C2 / (omega sin theta)."""
    model, a_c = setup["model"], np.asarray(setup["eq4"].a_c)
    cf = closed_forms(model, OMEGA0, LAM0, 0.0)
    ch = model.ch
    ee = model.e @ model.e.T
    np.testing.assert_allclose(ee, (np.outer(S, S) + 1) / 2, atol=1e-15)  # 1 same, 0 opposite
    coupling = setup["A"][LAM, FORCE] - cf["p_F"] * np.eye(N)
    translational = -ee / (ch.m * cf["d"])
    yaw = -np.outer(model.k, model.k) / (ch.I_z * cf["d"])
    np.testing.assert_allclose(coupling, translational + yaw, rtol=1e-9, atol=1e-12)
    scale = model.C2 / OMEGA0
    assert 1 / (ch.m * cf["d"]) / scale == pytest.approx(cf["v_w"] / cf["d"], rel=1e-12)
    assert abs(cf["v_w"] / cf["d"] - 1) <= (ch.v_eps / cf["v_w"]) ** 2
    Gamma = np.asarray(default_plant().Gamma)
    eq4_31 = Gamma * a_c[:, 2, 0][:, None]  # block (i, j), entry (3, 1)
    np.testing.assert_allclose(eq4_31, -scale / np.sin(model.a), rtol=1e-12)  # uniform
    assert np.any(coupling > 0) and np.any(coupling < 0)  # the plant's changes sign with j
    # totals with j = i: the (3,1) entries share sign; (4,2) only on the odd wheels
    total_plant = np.diag(setup["A"][LAM, FORCE])
    assert np.all(total_plant < 0)
    a = np.asarray(setup["eq4"].a)
    assert np.all(a[:, 2, 0] + a_c[:, 2, 0] < 0)
    assert np.all(np.sign(a[:, 3, 1] + a_c[:, 3, 1]) == S)
    # y-right reading (F_x,j = F_j sin theta_j, F_y,j = -s_j F_j cos theta_j, phi = 0): row 3
    # couples every pair with -C2/omega per newton, row 4 with -s_i s_j C2/omega. Only their mean
    # is the plant's translational part (e_i . e_j = (1 + s_i s_j)/2): each row alone couples
    # opposite-handed wheels (+/- C2/omega) where the plant has 0, and neither has a yaw term.
    ux, uy = y_right_directions(ch, 0.0)
    row3 = Gamma * a_c[:, 2, 0][:, None] * ux[None, :]
    row4 = Gamma * a_c[:, 3, 1][:, None] * uy[None, :]
    np.testing.assert_allclose(row3, -scale, rtol=1e-12)
    np.testing.assert_allclose(row4, -np.outer(S, S) * scale, rtol=1e-12)
    np.testing.assert_allclose((row3 + row4) / 2 * cf["v_w"] / cf["d"], translational,
                               rtol=1e-12, atol=1e-15)
    opposite = np.outer(S, S) < 0
    assert np.all(np.abs(row3[opposite]) > 0.5 * scale)
    assert np.all(np.abs(translational[opposite]) < 1e-15)  # e_i . e_j = 0, up to roundings
    # the yaw term outweighs the translational one on this chassis: m k^2 / I_z ~ 2.96
    assert ch.m * model.k[0] ** 2 / ch.I_z == pytest.approx(2.963, abs=1e-3)


def test_slip_drift_and_phi_dot_terms(setup):
    """a33: eq. (4) has -omega_dot/omega = 0 at D8; the plant has the drift v_dot_t / v_t of an
    accelerating body (0 when coasting), small next to 1/tau. phi_dot: eq. (4)'s f_3 coefficient
    s_i cot(theta) is the plant's centripetal s_i cot(alpha) v_t / d to O(lambda_0); f_4's
    -s_i tan(theta) has the opposite sign."""
    model, a = setup["model"], np.asarray(setup["eq4"].a)
    tau = float(setup["road"].tau[0])
    np.testing.assert_allclose(a[:, 2, 2], 0.0, atol=0)
    np.testing.assert_allclose(np.diag(setup["A_coast"][LAM, LAM]), 0.0, atol=1e-10)
    p_lam = np.diag(setup["A"][LAM, LAM])
    v_w, _, v_t = model.speeds(OMEGA0, LAM0)
    v_dot_t = model.G @ np.full(N, setup["F0"])
    # v_eps = 0 value v_dot_t / v_t; the regularization moves it by O((v_eps/v_w)^2)
    np.testing.assert_allclose(p_lam, v_dot_t / v_t, rtol=2 * (model.ch.v_eps / v_w) ** 2)
    assert np.all(p_lam > 0) and np.all(p_lam < 0.1 / tau)
    # phi_dot sensitivity of eq. (4) at x = 0 (f_i), by jacfwd of the printed field
    plant = default_plant()

    def f_of(phi_dot):
        op = plant.op._replace(phi_dot=phi_dot)
        return network_field(jnp.zeros((N, 4)), jnp.zeros((N, 1)), plant._replace(op=op))

    df = np.asarray(jax.jit(jax.jacfwd(f_of))(jnp.asarray(0.0)))  # [N, 4], jitted: see _field
    np.testing.assert_allclose(df[:, 2], S / np.tan(model.a), rtol=1e-12)  # cot(theta) / s_i
    plant_phi = setup["A_coast"][LAM, 5]
    cf = closed_forms(model, OMEGA0, LAM0, 0.0)
    np.testing.assert_allclose(plant_phi / df[:, 2], v_t / cf["d"], rtol=1e-9)
    assert np.all(np.abs(plant_phi / df[:, 2] - 1) <= LAM0 + (model.ch.v_eps / cf["v_w"]) ** 2)
    assert np.all(np.sign(df[:, 3]) == -np.sign(plant_phi))  # y row: opposite sign
    # The y-right reading has phi clockwise (phi = -phi_plant), so d/dphi_dot_plant = -df: there
    # the y row agrees (cot^2(alpha) v_t / d, 1 at 45 deg, to O(lambda_0)) and the x row has the
    # opposite sign. The two rows' terms have opposite signs, so one disagrees in either reading.
    np.testing.assert_allclose(plant_phi / -df[:, 3], v_t / cf["d"] / np.tan(model.a) ** 2,
                               rtol=1e-9)
    assert np.all(np.sign(-df[:, 2]) == -np.sign(plant_phi))
    assert np.all(np.sign(df[:, 2]) == -np.sign(df[:, 3]))


def test_yawing_slip_drift_matches_a33_phi_dot_part(setup):
    """Coasting while yawing slowly, the plant's slip drift is -s_i cot(alpha) phi_dot (to
    O(phi_dot |k_i| / v_t) and O((v_eps/v_w)^2)): eq. (4)'s a33 = -cot(theta) phi_dot / s_i at
    phi = 0, omega_dot = 0; eq. (4)'s a44 has the opposite sign."""
    ch, road, model = setup["chassis"], setup["road"], setup["model"]
    phi_dot, v_x, lam = 0.02, setup["v_x"], LAM0
    v_t = model.sa * v_x + phi_dot * model.k
    eps = ch.v_eps
    v_w = (v_t + lam * np.sqrt(v_t ** 2 + (1 - lam ** 2) * eps ** 2)) / (1 - lam ** 2)
    omega = v_w / (ch.r * model.sa)
    x = jnp.concatenate([jnp.zeros(3), jnp.array([v_x, 0.0, phi_dot]), jnp.asarray(omega),
                         jnp.zeros(N)])
    np.testing.assert_allclose(np.asarray(_outputs(x, ch, road).slip), lam, rtol=1e-12)
    A, _ = plant_jacobian(x, jnp.zeros(N), ch, road)
    p_lam = np.diag(np.asarray(A)[LAM, LAM])
    eq4_a33 = -S / np.tan(model.a) * phi_dot  # -cot(alpha + s_i 0) phi_dot / s_i
    eq4_a44 = +S * np.tan(model.a) * phi_dot
    bound = 2 * phi_dot * np.abs(model.k) / v_t + (eps / v_w) ** 2
    assert np.all(np.abs(p_lam / eq4_a33 - 1) <= bound)
    assert np.all(np.sign(eq4_a44) == -np.sign(p_lam))
    # y-right reading (phi_dot = -phi_dot_plant): a44 agrees (tan = cot at 45 deg), a33 does not
    assert np.all(np.abs(p_lam / -eq4_a44 - 1) <= bound)
    assert np.all(np.sign(-eq4_a33) == -np.sign(p_lam))


def test_wheel_stability_plant_vs_eq4(setup):
    """Every plant wheel's (F, lambda) linearization is stable (alone and coupled through the
    body); eq. (4)'s even wheels are open-loop unstable, its odd wheels stable (D11)."""
    A, a = setup["A"], np.asarray(setup["eq4"].a)
    for i in range(N):
        block = np.array([[A[10 + i, 10 + i], A[10 + i, 6 + i]],
                          [A[6 + i, 10 + i], A[6 + i, 6 + i]]])
        assert np.max(np.linalg.eigvals(block).real) < 0
    wheels = np.r_[LAM, FORCE]
    assert np.max(np.linalg.eigvals(A[np.ix_(wheels, wheels)]).real) < 0
    abscissa = np.array([np.max(np.linalg.eigvals(a[i]).real) for i in range(N)])
    assert np.all(abscissa[S > 0] > 0) and np.all(abscissa[S < 0] < 0)


def test_plant_wheel_block_is_heading_invariant(setup):
    """The plant is rotation invariant: at heading phi (same body velocity) its (lambda, F)
    Jacobian is unchanged, while eq. (4)'s a31 scales by sin(alpha) / sin(alpha + s_i phi): the
    inverse of the change of the force's world component F sin(theta_i) in the y-right reading,
    where a31 F_x keeps the plant's value (test_eq4_slip_rows_in_y_right_reading)."""
    ch, road, model = setup["chassis"], setup["road"], setup["model"]
    phi = 0.3
    x = np.asarray(setup["x_op"]).copy()
    x[2] = phi
    x[3:5] = np.asarray(vehicle.rotation(phi)) @ x[3:5]  # the same body-frame velocity
    A_phi, B_phi = (np.asarray(m) for m in plant_jacobian(jnp.asarray(x), jnp.full(N, setup["T0"]),
                                                          ch, road))
    wheels = np.r_[LAM, FORCE]
    np.testing.assert_allclose(A_phi[np.ix_(wheels, wheels)], setup["A"][np.ix_(wheels, wheels)],
                               rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(B_phi, setup["B"], rtol=1e-10, atol=1e-10)
    plant = default_plant()
    a_phi = np.asarray(linearize(plant._replace(op=plant.op._replace(phi=jnp.asarray(phi)))).a)
    a_0 = np.asarray(setup["eq4"].a)
    np.testing.assert_allclose(a_phi[:, 2, 0] / a_0[:, 2, 0],
                               np.sin(model.a) / np.sin(model.a + S * phi), rtol=1e-12)


def test_torque_authority_sign_is_even_in_omega(setup):
    """Why the scheduled design uses |omega| (lower.schedule_point): the plant's dlambda_dot/dT
    is the same driving backwards, while eq. (4)'s B = 1/(omega I_w) flips sign."""
    ch, road, model = setup["chassis"], setup["road"], setup["model"]
    x_rev, _ = straight_state(model, -OMEGA0, -LAM0, -setup["F0"])
    _, B_rev = plant_jacobian(x_rev, jnp.full(N, -setup["T0"]), ch, road)
    np.testing.assert_allclose(np.diag(np.asarray(B_rev)[LAM]), np.diag(setup["B"][LAM]),
                               rtol=1e-12)
    b_rev = np.asarray(linearize(default_plant(omega=-OMEGA0)).b)[:, 2, 0]
    assert np.all(b_rev < 0) and np.all(np.diag(setup["B"][LAM]) > 0)


@pytest.mark.slow
@pytest.mark.parametrize("weights_name", ["vehicle", "fig4"])
def test_fixed_design_stabilizes_plant_linearization(setup, weights_name):
    """Section 4 of the document: the fixed design (eq. 4 at the Sec. V point) applied through
    lower.wheel_coordinates to the plant's (lambda, F) Jacobian gives a stable wheel loop, for
    the vehicle weights and for the Sec. V weights (there with poles near 1e4 rad/s)."""
    from jglocal.hlqr import design
    from jglocal.params import paper_weights, vehicle_weights

    weights = vehicle_weights() if weights_name == "vehicle" else paper_weights("fig4")
    K = np.asarray(design(default_plant(), weights).F)  # [N, 4N], T = T_ff + K (x - x*)
    model, A, B = setup["model"], setup["A"], setup["B"]

    def lift(z):
        return lower.wheel_coordinates(z[FORCE], z[LAM], jnp.asarray(0.0), model.a).reshape(-1)

    W = np.asarray(jax.jacfwd(lift)(jnp.zeros(6 + 2 * N)))
    wheels = np.r_[LAM, FORCE]
    A_cl = A[np.ix_(wheels, wheels)] + B[wheels] @ K @ W[:, wheels]
    assert np.max(np.linalg.eigvals(A_cl).real) < 0
