"""Physical invariants of the vehicle plant and the closed loop, the integrator step, bad inputs.

* Plant (jglocal.vehicle) integrated here with Rosenbrock steps (rollout.rosenbrock2_step) under
  hand-made torque laws: stiff tires give mecanum inverse kinematics; Newton-Euler holds in the
  field exactly and along a run to the integrator's O(h^2); coasting does not gain energy; the
  plant is mirror-equivariant; on ice a large torque spins the wheels up.
* Closed loop (jglocal.closed_loop.simulate): halving the default step DEFAULT_DT = 2 ms changes
  the path by less than a tenth of the tracking error (dry, ice, split friction; straight and
  square); the loop is mirror-equivariant when its lower-layer gain is, and the eq. (4) HLQR gain
  is not (odd and even wheels get different gains).
* Singular and bad inputs give a ValueError that names the quantity, or a defined behaviour with
  a finite state.

Compilations are the cost here: every plant run below is one jitted scan of STEPS steps (one
compilation), the step-halving test's closed-loop runs share one shape (halving_runs), and the
other closed-loop runs the default straight's.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jglocal import closed_loop as cl
from jglocal import friction, params, trajectory, vehicle
from jglocal.rollout import rosenbrock2_step

N = 4
CHASSIS = params.default_vehicle()
F_N_STATIC = float(CHASSIS.m) * params.GRAVITY / N
#: Mirror in the x axis, (x, y, phi) -> (x, -y, -phi), swaps left and right: wheels 1 <-> 2 and
#: 3 <-> 4 (0-based rows below); e_1 = (sin a, -cos a) mirrors onto e_2 = (sin a, cos a).
MIRROR = np.array([1, 0, 3, 2])
#: Sign of each state component under the mirror (pose, world twist; wheel spins and tire forces
#: are permuted, not negated).
MIRROR_SIGN = np.array([1.0, -1.0, -1.0, 1.0, -1.0, -1.0] + [1.0] * (2 * N))
#: Every plant run is this many Rosenbrock steps (one compilation of _integrate for the whole file).
STEPS = 8000
HOLD = 2e-3  # s: torque samples are held this long (the closed loop's default step)


# ----------------------------------------------------------------------------------------------
# Helpers


@jax.jit
def _integrate(x0, T_open, omega_cmd, kp, ki, chassis, road, h):
    """``X [STEPS + 1, 14]``: Rosenbrock steps of ``h`` of the plant under the wheel torques
    ``T = T_open_k + kp (omega_cmd_k - omega) + ki I_k`` (``T_open, omega_cmd [STEPS, 4]`` held
    over step k; the P part acts continuously inside the field, the integral ``I`` of the speed
    error is updated once per step)."""

    def step(carry, inp):
        x, integral = carry
        T_k, w_k = inp

        def field(x):
            return vehicle.vehicle_field(x, T_k + kp * (w_k - x[6:10]) + ki * integral, chassis,
                                         road)

        x_next = rosenbrock2_step(field, x, h)
        return (x_next, integral + h * (w_k - x_next[6:10])), x_next

    _, X = jax.lax.scan(step, (x0, jnp.zeros(N, x0.dtype)), (T_open, omega_cmd))
    return jnp.concatenate([x0[None], X])


def integrate(x0, road, h, T_open=None, omega_cmd=None, kp=0.0, ki=0.0, chassis=CHASSIS):
    zeros = np.zeros((STEPS, N))
    T_open = zeros if T_open is None else np.asarray(T_open, dtype=float)
    omega_cmd = zeros if omega_cmd is None else np.asarray(omega_cmd, dtype=float)
    return np.asarray(_integrate(jnp.asarray(x0, dtype=float), jnp.asarray(T_open),
                                 jnp.asarray(omega_cmd), jnp.asarray(kp, dtype=float),
                                 jnp.asarray(ki, dtype=float), chassis, road,
                                 jnp.asarray(h, dtype=float)))


_outputs = jax.jit(jax.vmap(vehicle.outputs, in_axes=(0, None, None)))
_fields = jax.jit(jax.vmap(vehicle.vehicle_field, in_axes=(0, 0, None, None)))
_jacobian = jax.jit(jax.jacfwd(vehicle.vehicle_field))
_metrics = jax.jit(cl.run_metrics)  # run eagerly, each reduction would compile on its own
_energy = jax.jit(jax.vmap(vehicle.kinetic_energy, in_axes=(0, None)))
_forward = jax.jit(jax.vmap(vehicle.forward_kinematics, in_axes=(None, 0)))


def held(samples, substeps):
    """Repeat per-sample rows ``[K, 4]`` for ``substeps`` integrator steps each."""
    return np.repeat(np.asarray(samples, dtype=float), substeps, axis=0)


def body_twist(X):
    """``[T, 3]`` body-frame twist ``(v_x, v_y, phi_dot)`` of states ``X [T, 14]``."""
    c, s = np.cos(X[:, 2]), np.sin(X[:, 2])
    return np.stack([c * X[:, 3] + s * X[:, 4], -s * X[:, 3] + c * X[:, 4], X[:, 5]], axis=1)


def geometry(chassis=CHASSIS):
    """Wheel positions ``p [4, 2]`` and force directions ``e [4, 2]`` written out from the
    layout (1 FL, 2 FR, 3 RR, 4 RL; ``e_i = (sin a, (-1)^i cos a)``), independent of
    jglocal.vehicle's own geometry functions."""
    p = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], float) * [chassis.l_x, chassis.l_y]
    s = np.array([-1.0, 1.0, -1.0, 1.0])
    a = float(chassis.alpha)
    e = np.stack([np.full(N, np.sin(a)), s * np.cos(a)], axis=1)
    return p, e


def newton_euler(X, chassis=CHASSIS):
    """``[T, 3]`` world acceleration and yaw acceleration from the tire forces of ``X``:
    ``R(phi) sum_i F_i e_i / m`` and ``sum_i p_i x (F_i e_i) / I_z``."""
    p, e = geometry(chassis)
    F = X[:, 6 + N:]
    body = F @ e
    c, s = np.cos(X[:, 2]), np.sin(X[:, 2])
    world = np.stack([c * body[:, 0] - s * body[:, 1], s * body[:, 0] + c * body[:, 1]], axis=1)
    moment = F @ (p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0])
    return np.concatenate([world / chassis.m, (moment / chassis.I_z)[:, None]], axis=1)


def mirror_state(X):
    X = np.asarray(X, dtype=float)
    out = X * MIRROR_SIGN
    out[..., 6:6 + N] = X[..., 6:6 + N][..., MIRROR]
    out[..., 6 + N:] = X[..., 6 + N:][..., MIRROR]
    return out


def mirror_road(road):
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a)[MIRROR], road)


def mirror_gain(gain):
    """The lower-layer gain ``[N, 4N]`` of the mirrored vehicle: rows and wheel blocks permuted
    (at phi_s = 0 the wheel coordinates are the same for every wheel, so nothing is negated)."""
    G = np.asarray(gain).reshape(N, N, 4)
    return G[MIRROR][:, MIRROR].reshape(N, 4 * N)


def stiff_road():
    """Very stiff tires: slip stiffness F_N c1 c2 = 1.2e6 N per unit slip (330x dry concrete)
    with a friction curve that never saturates in these runs (c3 = 0, linear up to ~1/c2),
    and a relaxation time of 0.1 ms."""
    # float64 arrays like every other road's leaves (a Python float fill is weakly typed, and
    # _integrate would compile once more for it)
    full = partial(jnp.full, (N,), dtype=float)
    return vehicle.Road(coeffs=friction.Burckhardt(full(100.0), full(100.0), full(0.0)),
                        F_N=full(F_N_STATIC), tau=full(1e-4))


def scenario_road(name):
    return vehicle.road_from_scenario(friction.named_scenarios(F_N_STATIC)[name])


ROADS = {"dry": "uniform_dry_concrete", "ice": "uniform_ice", "split": "split_left_ice"}


@pytest.fixture(scope="module")
def weights():
    return params.vehicle_weights()


@pytest.fixture(scope="module")
def controllers(weights):
    """The fixed-design controller believing each road of ROADS (the design itself is on the
    D8 plant and does not depend on the belief: one design serves all)."""
    ctrl = cl.make_controller(weights, scenario_road(ROADS["dry"]))
    return {k: ctrl._replace(belief=scenario_road(v)) for k, v in ROADS.items()}


# ----------------------------------------------------------------------------------------------
# Stiff tires: mecanum inverse kinematics

TWISTS = {  # body-frame (v_x, v_y, phi_dot) in m/s, m/s, rad/s
    "forward": (0.5, 0.0, 0.0),
    "sideways": (0.0, 0.5, 0.0),
    "diagonal": (0.35, 0.35, 0.0),
    "rotate": (0.0, 0.0, 1.0),
    "combined": (0.3, -0.2, 0.5),
}


@pytest.mark.parametrize("twist", list(TWISTS.values()), ids=list(TWISTS))
def test_stiff_tires_follow_mecanum_inverse_kinematics(twist):
    """Wheel-speed PI loops track omega_cmd = inverse_kinematics(twist), ramped in over 0.5 s
    (min-jerk). With very stiff tires the body moves as the wheels dictate: at every time the
    body twist equals forward_kinematics(omega), and it settles on the commanded twist. On dry
    concrete (tau = 10 ms, 330x softer) the same run slips visibly: the check discriminates."""
    h = 2.5e-4  # 2 s; 2.5 tire time constants per step: L-stable, accuracy is the issue
    t = h * np.arange(1, STEPS + 1)
    s = np.clip(t / 0.5, 0.0, 1.0)
    ramp = s ** 3 * (10 - 15 * s + 6 * s ** 2)
    omega_target = np.asarray(vehicle.inverse_kinematics(CHASSIS, jnp.asarray(twist)))
    omega_cmd = ramp[:, None] * omega_target
    kp, ki = 2.0, 10.0  # N m s/rad, N m/rad: ~35 ms speed loops with the vehicle's inertia

    mismatch = {}
    for name, road in (("stiff", stiff_road()), ("dry", vehicle.uniform_road("dry_concrete"))):
        X = integrate(vehicle.rest_state(), road, h, omega_cmd=omega_cmd, kp=kp, ki=ki)
        assert np.all(np.isfinite(X))
        kinematic = np.abs(body_twist(X) - np.asarray(_forward(CHASSIS, jnp.asarray(X[:, 6:10]))))
        mismatch[name] = kinematic.max()
        if name == "stiff":
            # slip ~ |F| / (F_N c1 c2) <= 50 N / 1.2e6 = 4e-5, times speeds <= 0.5 m/s, plus
            # the lag; measured 2.7e-6 (rotate) to 9.4e-6 (forward); dry: 8.3e-4 to 3.5e-3
            assert mismatch[name] < 5e-5, kinematic.max(axis=0)
            # PI loops settle (integral time 0.2 s, 1.5 s after the ramp)
            np.testing.assert_allclose(body_twist(X)[-1], twist, atol=1e-4)
            np.testing.assert_allclose(X[-1, 6:10], omega_target, atol=1e-3)
    assert mismatch["dry"] > 10 * mismatch["stiff"], mismatch


# ----------------------------------------------------------------------------------------------
# Newton-Euler: net force = m a, net moment = I_z phi_ddot


def test_field_is_newton_euler_with_the_wheel_reaction():
    """In the field, at random states: world acceleration = R(phi) sum F_i e_i / m, yaw
    acceleration = sum p_i x F_i e_i / I_z (geometry written out independently), pose rate =
    twist, and each wheel feels the torque minus the tire reaction r sin(alpha) F_i."""
    rng = np.random.default_rng(0)
    road = scenario_road("split_left_ice")
    X = np.concatenate([rng.uniform(-3, 3, (64, 3)), rng.normal(size=(64, 3)),
                        rng.uniform(-30, 30, (64, N)), rng.uniform(-150, 150, (64, N))], axis=1)
    T = rng.uniform(-6, 6, (64, N))
    f = np.asarray(_fields(jnp.asarray(X), jnp.asarray(T), CHASSIS, road))
    np.testing.assert_allclose(f[:, 3:6], newton_euler(X), rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(f[:, 0:3], X[:, 3:6])
    reaction = CHASSIS.r * np.sin(CHASSIS.alpha) * X[:, 6 + N:]
    np.testing.assert_allclose(f[:, 6:6 + N], (T - reaction) / CHASSIS.I_w, rtol=1e-12,
                               atol=1e-9)


def _random_torque_run(road, substeps):
    """Random torques in [-3, 3] N m (seeded), each held for HOLD; Rosenbrock steps of h =
    HOLD / substeps over STEPS steps. Returns (X, h)."""
    rng = np.random.default_rng(2)
    samples = rng.uniform(-3.0, 3.0, (STEPS // substeps, N))
    x0 = vehicle.rolling_state(CHASSIS, (0.0, 0.0, 0.3), (0.4, -0.2, 0.5))
    h = HOLD / substeps
    return integrate(x0, road, h, T_open=held(samples, substeps)), h


@pytest.mark.parametrize("surface", ["dry_concrete", "ice"])
def test_net_force_equals_mass_times_acceleration_along_a_run(surface):
    """Every step of a random-torque run: the finite-difference acceleration of the body
    velocity (V_{k+1} - V_k) / h equals the trapezoid average of the tire forces' world
    resultant / m (and of the yaw moment / I_z) up to the integrator's O(h^2): both the
    trapezoid rule and the Rosenbrock step have O(h^3) local errors. The torque jumps every 2 ms
    excite the
    lightly damped wheel-tire mode (~1e3 rad/s), so the steps are 2 ms / 16 and 2 ms / 32."""
    road = vehicle.uniform_road(surface)
    residual = {}
    for substeps in (16, 32):
        X, h = _random_torque_run(road, substeps)
        X = X[: 250 * substeps + 1]  # the common 0.5 s (the same torque samples)
        A = newton_euler(X)
        fd = (X[1:, 3:6] - X[:-1, 3:6]) / h
        residual[substeps] = np.abs(fd - 0.5 * (A[1:] + A[:-1])).max(axis=0)
        scale = np.abs(A).max(axis=0)
        assert np.all(scale > 0.1)  # a run that actually accelerates (m/s^2, rad/s^2)
    # at h = 62.5 us: below 2 % of the peak acceleration (measured 0.26-1.1 %)
    assert np.all(residual[32] < 0.02 * scale), residual[32] / scale
    # second order: halving h divides it by ~4 (measured 3.4-4.1; > 2.5 allows pre-asymptotics)
    assert np.all(residual[16] / residual[32] > 2.5), residual[16] / residual[32]


def test_yaw_momentum_balance_is_exact():
    """Action = reaction between tire and wheel: L = I_z phi_dot + sum_i (I_w / (r sin a)) m_i
    omega_i (m_i = p_i x e_i) obeys dL/dt = sum_i m_i T_i / (r sin a) exactly (the tire forces
    cancel). It is linear in the state, and Rosenbrock steps preserve linear invariants, so it
    holds step by step to round-off, at the default step and on every road."""
    p, e = geometry()
    m_i = p[:, 0] * e[:, 1] - p[:, 1] * e[:, 0]
    c = CHASSIS.r * np.sin(CHASSIS.alpha)
    for road in (vehicle.uniform_road("dry_concrete"), scenario_road("split_left_ice")):
        X, h = _random_torque_run(road, 1)  # h = 2 ms
        T = np.random.default_rng(2).uniform(-3.0, 3.0, (STEPS, N))
        L = CHASSIS.I_z * X[:, 5] + (CHASSIS.I_w / c) * X[:, 6:10] @ m_i
        np.testing.assert_allclose(np.diff(L), h * T @ m_i / c, rtol=0, atol=1e-11)


# ----------------------------------------------------------------------------------------------
# Coasting

ROLLING = {"forward": (0.5, 0.0, 0.0), "sideways": (0.0, 0.5, 0.0),
           "diagonal": (0.3, 0.3, 0.0), "rotate": (0.0, 0.0, 1.0)}


@pytest.mark.parametrize("twist", list(ROLLING.values()), ids=list(ROLLING))
def test_coasting_without_slip_keeps_velocity_and_energy(twist):
    """Zero torque from rolling_state (no slip, zero force): a pure translation or a pure
    rotation is an equilibrium of the plant: velocity and kinetic energy stay constant to
    round-off for 2 s (no spurious slip, drag or energy from the tire model)."""
    road = vehicle.uniform_road("dry_concrete")
    x0 = vehicle.rolling_state(CHASSIS, (0.1, 0.2, 0.3), twist)
    X = integrate(x0, road, 2.5e-4)
    E = np.asarray(_energy(jnp.asarray(X), CHASSIS))
    np.testing.assert_allclose(X[:, 3:10], np.broadcast_to(X[0, 3:10], X[:, 3:10].shape),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(E, E[0], rtol=1e-12)
    assert np.abs(np.asarray(_outputs(jnp.asarray(X), CHASSIS, road).slip)).max() < 1e-12


def test_coasting_while_turning_and_translating_only_loses_energy():
    """Zero torque from a rolling state that translates and turns: the body-frame velocity
    must rotate to stay rolling, which takes tire force, hence slip; the motion is not an
    equilibrium. Energy never rises above its initial value and ends lower; the tire's lag
    returns at most 1e-6 of it at a time (measured 8e-8; see the next test)."""
    road = vehicle.uniform_road("dry_concrete")
    X = integrate(vehicle.rolling_state(CHASSIS, (0.1, 0.2, 0.3), (0.4, -0.2, 0.5)), road, 2.5e-4)
    E = np.asarray(_energy(jnp.asarray(X), CHASSIS))
    assert E.max() <= E[0] * (1 + 1e-12)
    assert E[-1] < E[0] - 1e-5  # measured 1.6e-4 J lost
    assert np.max(E - np.minimum.accumulate(E)) < 1e-6 * E[0]
    assert np.abs(X[:, 3:5] - X[0, 3:5]).max() > 1e-3  # measured 0.06 m/s


SLIPPING = {
    "spinning_wheels": lambda: vehicle.rest_state().at[6:10].set(20.0),
    "locked_wheels": lambda: vehicle.rest_state().at[3].set(1.0),
    "mixed": lambda: vehicle.rolling_state(CHASSIS, (0.0, 0.0, 0.0), (0.5, 0.2, 0.3)).at[
        6:10].add(jnp.array([5.0, -3.0, 2.0, 0.0])),
}


@pytest.mark.parametrize("surface", ["dry_concrete", "ice"])
@pytest.mark.parametrize("start", list(SLIPPING), ids=list(SLIPPING))
def test_coasting_with_slip_never_gains_energy(start, surface):
    """Zero torque from a slipping start (wheels spinning on a still body, a sliding body on
    locked wheels, a mixture): kinetic energy never exceeds its initial value and ends lower.

    Not monotone, though: the tire force lags the slip (tau dF/dt = F_N mu - F), and while it
    does, F (v_w - v_t) can be negative and the tire hands energy back, like the spring of a
    Maxwell element (stored ~F^2 tau v / (2 F_N mu'), ~0.02 J per wheel at F = F_N, 1 m/s).
    Those returns are bounded here by 3 % of the initial energy (measured up to 1.1 %, spinning
    wheels on dry concrete; they grow as the step shrinks: resolved physics of the model, not an
    integrator artefact, which at the default 2 ms step damps them away).
    """
    road = vehicle.uniform_road(surface)
    X = integrate(SLIPPING[start](), road, 2.5e-4)
    E = np.asarray(_energy(jnp.asarray(X), CHASSIS))
    assert np.all(np.isfinite(X))
    assert E.max() <= E[0] * (1 + 1e-12)
    assert E[-1] < 0.999 * E[0]
    returned = np.max(E - np.minimum.accumulate(E))
    assert returned < 0.03 * E[0], returned / E[0]


# ----------------------------------------------------------------------------------------------
# Ice


def test_large_torque_on_ice_spins_the_wheels_up_while_the_vehicle_barely_moves():
    """3 N m on every wheel from rest for 1 s. On ice (mu <= 0.05, 0.22 N m of grip per wheel)
    the wheels spin up to slip ~1 with the tire force at its ceiling F_N c1, while the body
    crawls at a few percent of the rim speed. On dry concrete the same torque is within grip:
    the vehicle rolls at nearly the rim speed."""
    h = 1.25e-4  # STEPS * h = 1 s
    T = np.full((STEPS, N), 3.0)
    for surface in ("ice", "dry_concrete"):
        road = vehicle.uniform_road(surface)
        X = integrate(vehicle.rest_state(), road, h, T_open=T)
        out = _outputs(jnp.asarray(X[-1:]), CHASSIS, road)
        rim = CHASSIS.r * np.abs(X[-1, 6:10])
        speed = np.hypot(X[-1, 3], X[-1, 4])
        if surface == "ice":
            assert np.all(np.asarray(out.slip[0]) > 0.95)  # measured 0.988
            assert speed < 0.05 * rim.min()  # measured 0.34 m/s against 27.9 m/s
            ceiling = F_N_STATIC * float(friction.SURFACES["ice"].c1)
            np.testing.assert_allclose(X[-1, 6 + N:], ceiling, rtol=1e-3)
        else:
            assert np.all(np.abs(np.asarray(out.slip[0])) < 0.05)  # measured 0.028
            assert speed > 0.9 * rim.min()  # rolling: speed = r omega (measured 0.97)


# ----------------------------------------------------------------------------------------------
# Mirror symmetry


def test_plant_is_mirror_equivariant():
    """Mirroring the world in the x axis maps the plant onto itself with wheels 1 <-> 2 and
    3 <-> 4 swapped: exactly in the field, and along a 2 s run with mirrored torques and the
    mirrored road (the left-ice road mirrors onto friction's split_right_ice)."""
    road = scenario_road("split_left_ice")
    road_m = mirror_road(road)
    right = scenario_road("split_right_ice")
    for a, b in zip(jax.tree_util.tree_leaves(road_m), jax.tree_util.tree_leaves(right),
                    strict=True):
        np.testing.assert_array_equal(a, b)

    rng = np.random.default_rng(3)
    X = np.concatenate([rng.uniform(-3, 3, (32, 3)), rng.normal(size=(32, 3)),
                        rng.uniform(-30, 30, (32, N)), rng.uniform(-150, 150, (32, N))], axis=1)
    T = rng.uniform(-6, 6, (32, N))
    f = np.asarray(_fields(jnp.asarray(X), jnp.asarray(T), CHASSIS, road))
    f_m = np.asarray(_fields(jnp.asarray(mirror_state(X)), jnp.asarray(T[:, MIRROR]), CHASSIS,
                            road_m))
    np.testing.assert_allclose(f_m, mirror_state(f), rtol=1e-12, atol=1e-9)

    # Moderate torques (within dry grip, beyond ice grip) and steps of 0.25 ms: at 2 ms, rough
    # open-loop torques make the Rosenbrock step's map locally expanding and round-off grows
    # to O(1).
    samples = rng.uniform(-1.0, 1.0, (STEPS // 8, N)) + np.array([1.0, 0.5, 0.0, 0.0])
    T_run = held(samples, 8)
    x0 = vehicle.rolling_state(CHASSIS, (0.1, 0.2, 0.3), (0.4, -0.2, 0.5))
    run = integrate(x0, road, 2.5e-4, T_open=T_run)
    run_m = integrate(mirror_state(np.asarray(x0)), road_m, 2.5e-4, T_open=T_run[:, MIRROR])
    assert np.abs(mirror_state(run) - run).max() > 1.0  # the run is not its own mirror image
    np.testing.assert_allclose(run_m, mirror_state(run), rtol=0, atol=1e-8)


def _mirror_pair(ctrl, road, traj, gain):
    """The run of ``traj`` on ``road`` and of the mirrored maneuver on the mirrored road, with
    the same lower-layer ``gain`` (the design does not see the road) and the belief mirrored."""
    ctrl = ctrl._replace(gain=jnp.asarray(gain))
    run = cl.simulate(vehicle.rest_state(), traj, CHASSIS, road, ctrl)
    run_m = cl.simulate(vehicle.rest_state(), trajectory.mirror(traj), CHASSIS,
                        mirror_road(road), ctrl._replace(belief=mirror_road(ctrl.belief)))
    return run, run_m


@pytest.mark.parametrize("maneuver", ["diagonal", "straight"])
def test_closed_loop_is_mirror_equivariant_with_a_mirror_symmetric_gain(controllers, maneuver):
    """Upper layer (tracking, friction-aware allocation, slip references), lower-layer
    coordinates and plant are mirror-equivariant: with the lower-layer gain symmetrized,
    G_sym = (G + P G P^T) / 2, a mirrored maneuver on the mirrored road is the mirror image
    of the original run, to round-off (split friction: left ice becomes right ice)."""
    ctrl = controllers["split"]
    G = np.asarray(ctrl.gain)
    G_sym = 0.5 * (G + mirror_gain(G))
    np.testing.assert_allclose(mirror_gain(G_sym), G_sym, rtol=1e-15)
    run, run_m = _mirror_pair(ctrl, scenario_road("split_left_ice"),
                              trajectory.maneuver(maneuver), G_sym)
    assert int(run.status) == 0 and int(run_m.status) == 0
    np.testing.assert_allclose(np.asarray(run_m.x), mirror_state(run.x), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(run_m.torque), np.asarray(run.torque)[:, MIRROR],
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("road_name", ["dry", "split"])
def test_the_hlqr_gain_breaks_mirror_symmetry(controllers, road_name):
    """The closed loop as designed is *not* mirror-symmetric, and this records by how much:
    eq. (4)'s odd and even wheels differ (a42, c42 flip with s_i; tau_x != tau_y), so the
    HLQR gain differs from its mirror image by ~40 % (force gain -0.009 vs -0.33 N m/N, slip
    gain -110 vs -123 N m). The plant and the upper layer are equivariant (tests above), so
    the asymmetry of a mirrored run is the gain's: visible, but below the tracking error on dry
    concrete (a straight line drifts ~2 mm sideways). docs/vehicle_model.md states it."""
    ctrl = controllers[road_name]
    G = np.asarray(ctrl.gain)
    assert np.linalg.norm(G - mirror_gain(G)) / np.linalg.norm(G) > 0.2
    run, run_m = _mirror_pair(ctrl, scenario_road(ROADS[road_name]),
                              trajectory.maneuver("diagonal"), ctrl.gain)
    diff = np.abs(np.asarray(run_m.x)[:, :3] - np.asarray(mirror_state(run.x))[:, :3]).max()
    assert diff > 1e-6  # a symmetric gain gives 1e-9 (test above): this is the gain's doing
    # Measured on the diagonal: ~3 mm on dry concrete (3x its max path error of 0.9 mm); on
    # split friction the heading differs by 0.2 rad: the gain's asymmetry matters there.
    assert diff < (0.01 if road_name == "dry" else 0.5)


# ----------------------------------------------------------------------------------------------
# The integrator step: halving DEFAULT_DT

_HALVING_CACHE: dict = {}
_HALVING_WAYPOINTS = int(np.shape(trajectory.maneuver("square").t)[0])
_HALVING_STEPS = 2 * cl.num_steps_for(trajectory.maneuver("square"))  # the longest run's


def _first_steps(run, num_steps):
    """The first ``num_steps`` steps of ``run`` (its samples up to that one); ``status`` stays
    the whole run's (0 for the whole run is 0 for its first steps too)."""
    return run._replace(**{k: getattr(run, k)[:num_steps + 1] for k in cl.VehicleRun._fields
                           if k != "status"})


def halving_runs(controllers, road_name, maneuver):
    """Closed-loop runs at DEFAULT_DT and DEFAULT_DT / 2 (twice the steps, same duration).

    Every one of them runs in the same compiled simulation (one per shape (waypoints,
    num_steps) otherwise: four compilations of the closed loop): the straight line is padded
    with hold waypoints to the square's number (trajectory.padded: the same reference), each
    run takes as many steps as the longest one (the square at half the step) and is cut at
    its own number of steps (a step does not depend on the steps after it)."""
    key = (road_name, maneuver)
    if key not in _HALVING_CACHE:
        traj = trajectory.maneuver(maneuver)
        num_steps = cl.num_steps_for(traj)
        traj = trajectory.padded(traj, _HALVING_WAYPOINTS)
        road, ctrl = scenario_road(ROADS[road_name]), controllers[road_name]
        runs = [_first_steps(cl.simulate(vehicle.rest_state(), traj, CHASSIS, road, ctrl, dt=dt,
                                         num_steps=_HALVING_STEPS), n)
                for dt, n in ((cl.DEFAULT_DT, num_steps), (cl.DEFAULT_DT / 2, 2 * num_steps))]
        _HALVING_CACHE[key] = runs
    return _HALVING_CACHE[key]


HALVING_CASES = [(r, m) for m in ("straight", "square") for r in ROADS]


def _common_times(coarse, fine):
    np.testing.assert_allclose(np.asarray(fine.t)[::2], np.asarray(coarse.t), rtol=0,
                               atol=1e-9)
    return np.asarray(coarse.x), np.asarray(fine.x)[::2]


@pytest.mark.parametrize("road_name,maneuver", HALVING_CASES)
def test_halving_the_step_changes_the_path_by_less_than_a_tenth_of_the_tracking_error(
        controllers, road_name, maneuver):
    """At the samples both runs share (every 2 ms), the position differs by less than 10 % of
    the RMS tracking error of the default-step run. Measured (max |dp| / RMS error): dry
    straight 4.7e-5 / 2.2e-3 m, dry square 1.3e-4 / 2.9e-3, ice straight 3.0e-4 / 0.37, ice
    square 1.9e-3 / 0.87, split straight 3.1e-4 / 0.37, split square 1.3e-2 / 0.27 (4.7 %)."""
    coarse, fine = halving_runs(controllers, road_name, maneuver)
    assert int(coarse.status) == 0 and int(fine.status) == 0
    x, x_fine = _common_times(coarse, fine)
    path_change = np.linalg.norm(x[:, :2] - x_fine[:, :2], axis=1).max()
    assert path_change < 0.1 * float(_metrics(coarse).rms_path_error), path_change


@pytest.mark.parametrize("road_name,maneuver", HALVING_CASES)
def test_halving_the_step_changes_the_heading_by_less_than_a_tenth_of_its_error(
        controllers, road_name, maneuver):
    """Heading at the common samples: within 10 % of the run's max heading error + 1 mrad
    (measured: dry square 7.4e-4 rad, ice square 2.1e-3, split straight 1.1e-4)."""
    coarse, fine = halving_runs(controllers, road_name, maneuver)
    x, x_fine = _common_times(coarse, fine)
    heading_change = np.abs(x[:, 2] - x_fine[:, 2]).max()
    limit = 0.1 * float(_metrics(coarse).max_heading_error) + 1e-3
    assert heading_change < limit, heading_change


#: ``metric: (rel, abs)``: how far halving the step may move each summary metric.
HALVING_TOLERANCES = {"rms_path_error": (0.05, 1e-4), "final_error": (0.05, 1e-4),
                      "max_heading_error": (0.05, 1e-3), "peak_slip": (0.15, 1e-4)}


@pytest.mark.parametrize("road_name,maneuver", HALVING_CASES)
def test_halving_the_step_keeps_the_run_metrics(controllers, road_name, maneuver):
    """The summary metrics experiments report move by a few percent at most, the split square
    included: RMS and final path error within 5 % (+ 0.1 mm), max heading error within 5 %
    (+ 1 mrad), peak slip within 15 % (+ 1e-4): a single-sample maximum, set by the corner
    transients on split friction (measured 0.085 vs 0.095 there)."""
    coarse, fine = (_metrics(r) for r in halving_runs(controllers, road_name, maneuver))
    for name, (rel, abs_) in HALVING_TOLERANCES.items():
        a, b = float(getattr(coarse, name)), float(getattr(fine, name))
        assert abs(a - b) <= rel * abs(a) + abs_, (name, a, b)


@pytest.mark.heavy
@pytest.mark.parametrize("road_name,maneuver", HALVING_CASES)
def test_a_frozen_jacobian_is_as_close_to_the_halved_step_as_the_exact_one(
        controllers, road_name, maneuver):
    """``jacobian_every=10`` (D14 "Frozen Jacobian": W factored every 10 steps, reused in
    between) holds the step-halving criteria of the exact-Jacobian step against the same
    half-step run: the path within 10 % of the RMS tracking error at every common sample, and
    RMS and final path error and max heading error within the tolerances of the test above.
    The peak slip, a single-sample maximum set by the corner transients on split friction, is
    the one metric it moves more: it is held to the tolerance above (15 % + 1e-4) or, where
    the exact step nearly uses that up itself, to 1.5 times the exact step's own change + 2e-4
    (the split square: 0.0147 against the exact step's 0.0107, where 15 % allows 0.0122).
    One compiled program serves all six cases (the padded trajectory and step count of
    ``halving_runs``)."""
    coarse, fine = halving_runs(controllers, road_name, maneuver)
    n = int(np.shape(coarse.t)[0]) - 1
    traj = trajectory.padded(trajectory.maneuver(maneuver), _HALVING_WAYPOINTS)
    frozen = _first_steps(cl.simulate(vehicle.rest_state(), traj, CHASSIS,
                                      scenario_road(ROADS[road_name]), controllers[road_name],
                                      num_steps=_HALVING_STEPS, jacobian_every=10), n)
    assert int(frozen.status) == 0
    x, x_fine = _common_times(frozen, fine)
    path_change = np.linalg.norm(x[:, :2] - x_fine[:, :2], axis=1).max()
    assert path_change < 0.1 * float(_metrics(coarse).rms_path_error), path_change
    # and it is another W: not the exact step's path to rounding
    assert np.abs(np.asarray(frozen.x) - np.asarray(coarse.x)).max() > 1e-12
    a_m, b_m, exact_m = _metrics(frozen), _metrics(fine), _metrics(coarse)
    for name, (rel, abs_) in HALVING_TOLERANCES.items():
        if name != "peak_slip":
            a, b = float(getattr(a_m, name)), float(getattr(b_m, name))
            assert abs(a - b) <= rel * abs(a) + abs_, (name, a, b)
    exact_change = abs(float(exact_m.peak_slip) - float(b_m.peak_slip))
    frozen_change = abs(float(a_m.peak_slip) - float(b_m.peak_slip))
    rel, abs_ = HALVING_TOLERANCES["peak_slip"]
    allowed = max(rel * float(a_m.peak_slip) + abs_, 1.5 * exact_change + 2e-4)
    assert frozen_change <= allowed, (frozen_change, exact_change, float(a_m.peak_slip))


@pytest.mark.heavy
def test_a_frozen_jacobian_refreshes_at_every_redesign(controllers):
    """With the scheduled lower layer the factors are refreshed at each redesign (the gains
    change the Jacobian) and every ``jacobian_every`` steps within a block: on the square on
    split friction the run stays within 10 % of the exact-Jacobian run's RMS tracking error."""
    traj = trajectory.maneuver("square")
    road, ctrl = scenario_road(ROADS["split"]), controllers["split"]
    exact, frozen = (cl.simulate(vehicle.rest_state(), traj, CHASSIS, road, ctrl,
                                 scheduled=True, jacobian_every=k) for k in (1, 8))
    assert int(exact.status) == 0 and int(frozen.status) == 0
    change = np.linalg.norm(np.asarray(frozen.x[:, :2] - exact.x[:, :2]), axis=1).max()
    assert 0 < change < 0.1 * float(_metrics(exact).rms_path_error), change


# ----------------------------------------------------------------------------------------------
# Singular and bad inputs


def test_standstill_is_defined(controllers):
    """At rest the slip ratio is 0 (v_eps regularizes 0/0), the field vanishes, its Jacobian
    (which the Rosenbrock step factorizes) is finite, and a spinning wheel on a still body has a
    finite slip below 1. A closed-loop run from rest starts with slip exactly 0 and stays finite."""
    road = vehicle.uniform_road("dry_concrete")
    x_rest = vehicle.rest_state((0.3, -0.2, 0.7))
    slip = np.asarray(_outputs(jnp.stack([x_rest, x_rest.at[6].set(1e-3)]), CHASSIS, road).slip)
    np.testing.assert_array_equal(slip[0], 0.0)
    assert 0 < slip[1, 0] < 1 and np.all(slip[1, 1:] == 0)  # a wheel creeping on a still body
    zero = jnp.zeros((1, N))
    np.testing.assert_array_equal(np.asarray(_fields(x_rest[None], zero, CHASSIS, road)), 0.0)
    assert np.all(np.isfinite(np.asarray(_jacobian(x_rest, zero[0], CHASSIS, road))))

    run = cl.simulate(x_rest, trajectory.maneuver("straight"), CHASSIS, road, controllers["dry"])
    assert int(run.status) == 0
    np.testing.assert_array_equal(np.asarray(run.slip[0]), 0.0)
    for leaf in run:
        assert np.all(np.isfinite(np.asarray(leaf)))


def test_slip_ratio_is_bounded_and_zero_only_when_rolling():
    """lambda = (v_w - v_t) / sqrt(max(v_w^2, v_t^2) + v_eps^2): |lambda| < 1 when the wheel and
    the ground move the same way (or one stands still), < 2 when they move opposite ways (a
    wheel spun backwards on a moving body; the vehicle.py docstring says [-1, 1], which holds
    only in the first case), finite everywhere and 0 exactly when v_w = v_t."""
    rng = np.random.default_rng(4)
    v_w, v_t = rng.uniform(-5, 5, (2, 4096))
    v_w[:8], v_t[:8] = 0.0, 0.0
    lam = np.asarray(vehicle.slip_ratio(jnp.asarray(v_w), jnp.asarray(v_t), CHASSIS.v_eps))
    assert np.all(np.isfinite(lam))
    same_way = v_w * v_t >= 0
    assert np.all(np.abs(lam[same_way]) < 1) and np.all(np.abs(lam) < 2)
    assert np.abs(lam[~same_way]).max() > 1.5  # beyond [-1, 1]: the docstring's range is wrong
    np.testing.assert_array_equal(np.sign(lam), np.sign(v_w - v_t))
    np.testing.assert_array_equal(
        np.asarray(vehicle.slip_ratio(jnp.asarray(v_t), jnp.asarray(v_t), CHASSIS.v_eps)), 0.0)


@pytest.mark.parametrize("surface", ["dry_concrete", "wet_asphalt", "ice"])
def test_slip_reference_solves_the_curve_and_differentiates_implicitly(surface):
    """upper.slip_reference (D14): F_N mu(lambda*) = f on the rising branch, the peak slip above
    the peak, 0 without load; its derivative is the implicit function theorem's
    d lambda* / d f = 1 / (F_N mu'(lambda*)), agrees with central differences and with autodiff
    through every Newton step, although only the last step is differentiated."""
    from jglocal import upper

    coeffs = friction.surface(surface)
    F_N = jnp.asarray([120.0, 80.0, 150.0, 0.0])
    mu_peak = float(friction.mu(coeffs, friction.peak_slip(coeffs)))
    f = jnp.asarray([0.6, -0.3, 0.05, 0.4]) * mu_peak * F_N.at[3].set(100.0)
    lam = upper.slip_reference(f, F_N, coeffs)
    residual = F_N[:3] * friction.mu(coeffs, lam[:3]) - f[:3]
    assert float(jnp.max(jnp.abs(residual))) < 1e-12 * float(jnp.max(F_N))
    assert float(lam[3]) == 0.0  # no load, no slip
    above = upper.slip_reference(jnp.asarray([2.0, -2.0]) * mu_peak * F_N[:2], F_N[:2], coeffs)
    # at the peak mu' = 0 and Newton converges linearly: 12 steps end within 0.1 % of it
    np.testing.assert_allclose(above, [float(friction.peak_slip(coeffs)),
                                       -float(friction.peak_slip(coeffs))], rtol=1e-3)
    assert float(above[0]) <= float(friction.peak_slip(coeffs))  # never past it

    def each(f):
        return upper.slip_reference(f, F_N, coeffs)

    jac = jnp.diagonal(jax.jacrev(each)(f))
    implicit = 1.0 / (F_N[:3] * friction.dmu(coeffs, lam[:3]))
    np.testing.assert_allclose(jac[:3], implicit, rtol=1e-10)
    assert float(jac[3]) == 0.0
    h = 1e-6 * float(jnp.max(jnp.abs(f)))
    fd = jnp.asarray([(each(f.at[i].add(h))[i] - each(f.at[i].add(-h))[i]) / (2 * h)
                      for i in range(3)])
    np.testing.assert_allclose(jac[:3], fd, rtol=1e-6)

    def every_step(f, iterations=12):  # the same Newton, every step differentiated
        lam_peak = friction.peak_slip(coeffs)
        target = jnp.clip(jnp.abs(f) / jnp.maximum(F_N, 1e-9), 0.0,
                          friction.mu(coeffs, lam_peak))
        lam = jnp.clip(target / jnp.maximum(friction.dmu(coeffs, 0.0), 1e-9), 0.0, lam_peak)
        for _ in range(iterations):
            lam = jnp.clip(lam - (friction.mu(coeffs, lam) - target)
                           / jnp.maximum(friction.dmu(coeffs, lam), 1e-6), 0.0, lam_peak)
        return jnp.sign(f) * jnp.where(F_N > 0, lam, 0.0)

    np.testing.assert_array_equal(every_step(f), lam)  # the same value, to the last bit
    np.testing.assert_allclose(jnp.diagonal(jax.jacrev(every_step)(f)), jac, rtol=1e-10,
                               atol=0)


def test_a_wheel_without_normal_load_transmits_no_force(controllers):
    """A lifted wheel (F_N = 0, allowed by check_road) transmits no force at any time and the
    run stays finite; with a controller that knows it, the other three wheels (which still
    span the three body axes) track the straight line (measured RMS error 1.1 mm)."""
    road = vehicle.uniform_road("dry_concrete")
    lifted = road._replace(F_N=road.F_N.at[0].set(0.0))
    assert np.linalg.matrix_rank(np.asarray(vehicle.force_map(CHASSIS))[:, 1:]) == 3
    for belief in (lifted, road):  # informed, and unaware of the lifted wheel
        run = cl.simulate(vehicle.rest_state(), trajectory.maneuver("straight"), CHASSIS, lifted,
                          controllers["dry"]._replace(belief=belief))
        assert int(run.status) == 0
        assert np.all(np.isfinite(np.asarray(run.x)))
        np.testing.assert_array_equal(np.asarray(run.x)[:, 6 + N], 0.0)  # F_1 = 0 throughout
        if belief is lifted:
            assert float(_metrics(run).rms_path_error) < 0.01


def test_torque_limit_zero_means_no_torque(controllers):
    """T_max = 0: every torque is 0. From rest nothing moves (the state is exactly the initial
    one); from a rolling state the vehicle coasts at constant velocity."""
    road = vehicle.uniform_road("dry_concrete")
    ctrl = controllers["dry"]._replace(torque_limit=jnp.asarray(0.0, dtype=float))
    traj = trajectory.maneuver("straight")
    for x0 in (vehicle.rest_state(), vehicle.rolling_state(CHASSIS, (0, 0, 0), (0.5, 0.1, 0.0))):
        run = cl.simulate(x0, traj, CHASSIS, road, ctrl)
        X = np.asarray(run.x)
        np.testing.assert_array_equal(np.asarray(run.torque), 0.0)
        np.testing.assert_allclose(X[:, 3:], np.broadcast_to(X[0, 3:], X[:, 3:].shape), rtol=0,
                                   atol=1e-12)
    np.testing.assert_allclose(X[-1, :2], X[0, :2] + X[0, 3:5] * float(run.t[-1]), atol=1e-9)


def test_unknown_surface_names_it():
    with pytest.raises(ValueError, match="unknown surface 'lava'"):
        vehicle.uniform_road("lava")
    with pytest.raises(ValueError, match="unknown surface 'lava'"):
        vehicle.uniform_road(["ice", "dry_concrete", "lava", "ice"])


def _traj_with(t=None, pose=None):
    traj = trajectory.maneuver("straight")
    return trajectory.Trajectory(t=traj.t if t is None else jnp.asarray(t),
                                 pose=traj.pose if pose is None else jnp.asarray(pose))


def _bad(**changes):
    """A simulate() argument set with some entries replaced (callables of the defaults)."""
    def build(ctrl):
        args = dict(x0=vehicle.rest_state(), traj=trajectory.maneuver("straight"),
                    vehicle=CHASSIS, road=vehicle.uniform_road("dry_concrete"), ctrl=ctrl)
        kwargs = {}
        for key, change in changes.items():
            if key in args:
                args[key] = change(args[key])
            else:
                kwargs[key] = change
        return args, kwargs
    return build


NAN_POSE = np.array([[0, 0, 0], [np.nan, 0, 0], [2, 0, 0]], float)

BAD_SIMULATE = {
    "trajectory_nan_pose": (_bad(traj=lambda t: _traj_with(pose=NAN_POSE)),
                            r"trajectory\.pose contains non-finite values at waypoint 1"),
    "trajectory_nan_time": (_bad(traj=lambda t: _traj_with(t=[0.0, np.nan, 5.0])),
                            r"trajectory\.t contains non-finite values at waypoint 1"),
    "trajectory_nan_last_time": (_bad(traj=lambda t: _traj_with(t=[0.0, 4.0, np.nan])),
                                 r"trajectory\.t contains non-finite values at waypoint 2"),
    "trajectory_time_backwards": (_bad(traj=lambda t: _traj_with(t=[0.0, 4.0, 3.0])),
                                  r"strictly increasing \(waypoints 1 and 2\)"),
    "negative_normal_load": (_bad(road=lambda r: r._replace(F_N=r.F_N.at[2].set(-1.0))),
                             r"road\.F_N \(normal load\) must be >= 0 \(wheel 3\)"),
    "zero_relaxation_time": (_bad(road=lambda r: r._replace(tau=r.tau.at[1].set(0.0))),
                             r"road\.tau \(tire relaxation time\) must be > 0 \(wheel 2\)"),
    "nan_friction": (_bad(road=lambda r: r._replace(coeffs=r.coeffs._replace(
        c1=r.coeffs.c1.at[0].set(np.nan)))), r"road\.coeffs\.c1 must be finite"),
    "road_tau_shape": (_bad(road=lambda r: r._replace(tau=r.tau[:3])),
                       r"road\.tau must have shape \(4,\), got \(3,\)"),
    "belief_negative_load": (_bad(ctrl=lambda c: c._replace(belief=c.belief._replace(
        F_N=-c.belief.F_N))), r"F_N \(normal load\) must be >= 0"),
    "x0_shape": (_bad(x0=lambda x: x[:13]), r"x0 must have shape \(14,\), got \(13,\)"),
    "x0_nan": (_bad(x0=lambda x: x.at[4].set(np.nan)), r"x0 contains non-finite values"),
    "gain_shape": (_bad(ctrl=lambda c: c._replace(gain=c.gain[:, :12])),
                   r"controller\.gain must have shape \(4, 16\), got \(4, 12\)"),
    "gain_nan": (_bad(ctrl=lambda c: c._replace(gain=c.gain.at[0, 0].set(np.nan))),
                 r"controller\.gain contains non-finite values"),
    "negative_torque_limit": (_bad(ctrl=lambda c: c._replace(torque_limit=-1.0)),
                              r"controller\.torque_limit must be finite and >= 0"),
    "vehicle_zero_mass": (_bad(vehicle=lambda c: c._replace(m=0.0)), r"vehicle\.m must be > 0"),
    "zero_dt": (_bad(dt=0.0, num_steps=100), r"dt must be finite and > 0"),
    "nan_dt": (_bad(dt=float("nan"), num_steps=100), r"dt must be finite and > 0"),
    "zero_dt_default_steps": (_bad(dt=0.0), r"dt must be finite and > 0"),
    "nan_dt_default_steps": (_bad(dt=float("nan")), r"dt must be finite and > 0"),
    "zero_steps": (_bad(num_steps=0), r"num_steps must be a positive int"),
    "zero_jacobian_every": (_bad(jacobian_every=0), r"jacobian_every must be a positive int"),
    "float_jacobian_every": (_bad(jacobian_every=2.5), r"jacobian_every must be a positive int"),
    "bool_jacobian_every": (_bad(jacobian_every=True), r"jacobian_every must be a positive int"),
}


@pytest.mark.parametrize("case", list(BAD_SIMULATE))
def test_bad_simulate_input_raises_naming_it(controllers, case):
    build, message = BAD_SIMULATE[case]
    args, kwargs = build(controllers["dry"])
    with pytest.raises(ValueError, match=message):
        cl.simulate(**args, **kwargs)


def test_bad_jacobian_every_is_named_by_the_batch_calls_too(controllers):
    road = vehicle.uniform_road("dry_concrete")
    roads = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), road)
    for call in (cl.simulate_many, cl.compile_many):
        with pytest.raises(ValueError, match=r"jacobian_every must be a positive int"):
            call(vehicle.rest_state(), trajectory.maneuver("straight"), CHASSIS, roads,
                 controllers["dry"], jacobian_every=-3)


@pytest.mark.parametrize("gain", [1e200, 1e300])
def test_a_diverging_step_is_not_taken_and_never_puts_nan_in_the_state(controllers, gain):
    """Absurd lower-layer gains (finite, so validation lets them through) overflow the Rosenbrock
    Jacobian (and the torques) inside jit. A step whose result is non-finite is not taken: the
    state keeps its last finite value, status carries NONFINITE, and no NaN or inf reaches the
    state."""
    ctrl = controllers["dry"]._replace(gain=jnp.asarray(np.full((N, 4 * N), gain)),
                                       torque_limit=jnp.asarray(1e300, dtype=float))
    x0 = vehicle.rest_state()
    run = cl.simulate(x0, trajectory.maneuver("straight"), CHASSIS,
                      vehicle.uniform_road("dry_concrete"), ctrl)
    X = np.asarray(run.x)
    assert int(run.status) & cl.RunStatus.NONFINITE
    assert np.all(np.isfinite(X))
    np.testing.assert_array_equal(X[1], x0)  # the first step failed: not taken
