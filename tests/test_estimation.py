"""Sensors and the tire-force / slip / body-velocity estimators (docs/design.md#D19).

Truths: the nonlinear plant's own states along a closed-loop run (forces, slips, body
velocity), and, for the filter's statistics, records drawn from the filter's own model, where
a Kalman filter's reported variance must match its actual error (normalized errors of mean 1).
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jglocal
from jglocal import closed_loop, params, trajectory, vehicle
from jglocal import estimation as est
from jglocal import sensors as sn

DT = closed_loop.DEFAULT_DT
SETTLE = int(0.2 / DT)  # steps the filters get to converge from their initial spread

measure = jax.jit(sn.measure, static_argnums=5)  # sensors traced: one program per period set
run_filters = jax.jit(est.estimate, static_argnums=3)
# jitted: run eagerly, every operation would compile on its own
rotations = jax.jit(jax.vmap(vehicle.rotation))
body_accelerations = jax.jit(jax.vmap(sn.body_acceleration, in_axes=(0, None)))


@pytest.fixture(scope="module")
def run():
    """The diagonal maneuver on dry concrete, the controller knowing the road (5 s)."""
    body = params.default_vehicle()
    road = vehicle.uniform_road("dry_concrete", body)
    ctrl = closed_loop.make_controller(jglocal.vehicle_weights(), belief=road)
    out = closed_loop.simulate(vehicle.rest_state(), trajectory.maneuver("diagonal"), body,
                               road, ctrl)
    assert int(out.status) == 0
    return body, out


def true_body_velocity(x):
    R = np.asarray(rotations(x[:, 2]))
    return np.einsum("tji,tj->ti", R, np.asarray(x[:, 3:5]))


def quiet(sensors, factor=1e-2):
    """The same sensors with noise scaled by ``factor``: what a filter fed noiseless data
    should assume (a small positive variance, not zero)."""
    return sn.Sensors(*(sn.SensorSpec(s.noise * factor, s.bias, s.period) for s in sensors))


# ------------------------------------------------------------------------------- sensors
def test_measure_holds_samples_at_each_sensors_period_and_adds_its_noise_and_bias(run):
    body, r = run
    S = sn.default_sensors()._replace(torque=sn.SensorSpec(0.0, 0.3, 4e-3))
    m = measure(jax.random.PRNGKey(1), r.x, r.torque, body, S, DT)
    # torque: noiseless with bias 0.3, sampled every 2 steps and held
    T = np.asarray(r.torque)
    np.testing.assert_allclose(np.asarray(m.torque)[::2], T[::2] + 0.3, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(m.torque)[1::2], np.asarray(m.torque)[0:-1:2])
    assert np.asarray(m.fresh_torque)[:6].tolist() == [True, False] * 3
    # body velocity every 5 steps; its noise has the stated spread
    assert np.asarray(m.fresh_body_velocity).sum() == math.ceil(r.x.shape[0] / 5)
    noise = np.asarray(m.velocity)[::5] - true_body_velocity(np.asarray(r.x))[::5]
    assert abs(noise.std() / S.body_velocity.noise - 1) < 0.1 and abs(noise.mean()) < 3e-3
    # another key, another realization; the same key, the same one
    m2 = measure(jax.random.PRNGKey(2), r.x, r.torque, body, S, DT)
    m1 = measure(jax.random.PRNGKey(1), r.x, r.torque, body, S, DT)
    assert not np.allclose(m2.omega, m.omega)
    np.testing.assert_array_equal(np.asarray(m1.omega), np.asarray(m.omega))


def test_imu_reads_the_body_frame_acceleration(run):
    """The IMU model (tire forces / m in the body frame) is the derivative of the body-frame
    velocity plus the rotating frame's term, dv/dt = a - phi_dot J v."""
    body, r = run
    x = np.asarray(r.x)
    v = true_body_velocity(x)
    a = np.asarray(body_accelerations(r.x, body))
    psi = x[:, 5]
    Jv = np.stack([-v[:, 1], v[:, 0]], axis=1)
    dv = (v[2:] - v[:-2]) / (2 * DT)
    pred = a[1:-1] - psi[1:-1, None] * Jv[1:-1]
    assert np.max(np.abs(dv - pred)) < 0.02 * np.max(np.abs(a)) + 1e-3


@pytest.mark.parametrize("field, spec, message", [
    ("encoder", sn.SensorSpec(-0.1, 0.0, 2e-3), "encoder.noise must be finite and >= 0"),
    ("torque", sn.SensorSpec(float("nan"), 0.0, 2e-3), "torque.noise"),
    ("imu_accel", sn.SensorSpec(0.1, float("inf"), 2e-3), "imu_accel.bias must be finite"),
    ("body_velocity", sn.SensorSpec(0.1, 0.0, 3e-3), "body_velocity.period = 0.003 s is not "
                                                     "a whole number of simulation steps"),
    ("imu_yaw_rate", sn.SensorSpec(0.1, 0.0, 0.0), "imu_yaw_rate.period must be finite and > 0"),
    ("encoder", sn.SensorSpec(0.1, 0.0, 1e-3), "encoder.period = 0.001 s is not a whole"),
])
def test_bad_sensor_configurations_are_named(field, spec, message):
    bad = sn.default_sensors()._replace(**{field: spec})
    with pytest.raises(ValueError, match=message.replace(".", r"\.")):
        sn.check_sensors(bad, DT)
    sn.check_sensors(sn.default_sensors(), DT)  # the defaults are fine


def test_noise_levels_are_traced_one_program_per_period_set(run):
    """The sensors' noise and bias levels are pytree leaves and their periods static data
    (D19 "Traced noise"): a new noise level reuses the compiled program, a new period compiles
    its own, and a vmap over noise levels gives each level's own record."""
    body, r = run
    S = sn.default_sensors()
    key = jax.random.PRNGKey(7)
    base = measure(key, r.x, r.torque, body, S, DT)
    compiled = measure._cache_size()
    louder = S._replace(encoder=S.encoder._replace(noise=3 * S.encoder.noise, bias=0.5))
    m = measure(key, r.x, r.torque, body, louder, DT)
    assert measure._cache_size() == compiled  # same periods: same program
    # the same draw, scaled, and the bias added (one key: one realization)
    truth = np.asarray(r.x)[:, 6:10]
    np.testing.assert_allclose(np.asarray(m.omega) - truth - 0.5,
                               3 * (np.asarray(base.omega) - truth), atol=1e-12)
    measure(key, r.x, r.torque, body, S._replace(encoder=S.encoder._replace(period=4e-3)), DT)
    assert measure._cache_size() == compiled + 1  # a period is structure: its own program
    # vmapped over three encoder noise levels in one call
    levels = jnp.asarray([0.0, 0.01, 0.05])
    swept = jax.jit(jax.vmap(lambda level: sn.measure(
        key, r.x, r.torque, body, S._replace(encoder=S.encoder._replace(noise=level)),
        DT).omega))(levels)
    spread = np.asarray(swept - truth).std(axis=(1, 2))
    assert spread[0] == 0
    np.testing.assert_allclose(spread[1:] / np.asarray(levels[1:]), 1, rtol=0.05)
    np.testing.assert_allclose(np.asarray(swept[1]), np.asarray(base.omega), atol=1e-12)


def test_traced_sensor_levels_are_checked_where_they_can_be():
    """Under a trace the levels cannot be read, but their shapes and the periods can."""
    S = sn.default_sensors()

    def traced_check(noise, spec_field="encoder", period=2e-3):
        spec = sn.SensorSpec(noise, 0.0, period)
        sn.check_sensors(S._replace(**{spec_field: spec}), DT)
        return noise

    jax.jit(traced_check)(-1.0)  # a traced level is not read: nothing to raise
    with pytest.raises(ValueError, match=r"encoder\.noise must be a scalar"):
        jax.jit(traced_check)(jnp.ones(4))
    with pytest.raises(ValueError, match=r"encoder\.period = 0\.003 s is not a whole"):
        jax.jit(lambda n: traced_check(n, period=3e-3))(0.1)
    with pytest.raises(TypeError, match=r"encoder\.period must be a Python number"):
        sn.check_sensors(S._replace(encoder=sn.SensorSpec(0.1, 0.0, "2 ms")), DT)
    with pytest.raises(TypeError, match=r"SensorSpec\.period must be a Python number"):
        jax.jit(lambda s: s.noise)(sn.SensorSpec(0.1, 0.0, "2 ms"))  # flattening names it too
    # the period is static data of the tree, the levels its leaves
    leaves, tree = jax.tree_util.tree_flatten(S)
    assert len(leaves) == 2 * len(S) and 2e-3 not in leaves
    assert jax.tree_util.tree_unflatten(tree, leaves) == S


def test_bad_estimator_configuration_is_named():
    with pytest.raises(ValueError, match=r"EstimatorConfig\.force_rate must be finite and > 0"):
        est.check_config(est.EstimatorConfig(force_rate=-1.0))
    with pytest.raises(ValueError, match=r"EstimatorConfig\.force_std0"):
        est.check_config(est.EstimatorConfig(force_std0=float("nan")))
    with pytest.raises(ValueError, match=r"EstimatorConfig\.force_rate must be a scalar"):
        est.check_config(est.EstimatorConfig(force_rate=np.ones(4)))
    est.check_config(est.EstimatorConfig())


# ------------------------------------------------------------------------------ filters
def eq1_residual_as_force(body, r):
    """What 2 ms samples cannot say about the force: the residual of eq. (1) between samples,
    ``I_w d omega / dt - mean T + r sin(alpha) mean F`` over each step, as a force. The lower
    layer is continuous feedback much faster than a step, so torque and force move within a
    step in ways the samples do not show."""
    x, T = np.asarray(r.x), np.asarray(r.torque)
    rs = body.r * math.sin(body.alpha)
    res = (body.I_w * np.diff(x[:, 6:10], axis=0) / DT - 0.5 * (T[1:] + T[:-1])
           + rs * 0.5 * (x[1:, 10:] + x[:-1, 10:]))
    return np.abs(res) / rs


def test_noiseless_sensors_give_the_true_force_slip_and_velocity(run):
    """Noise off, rich excitation (the diagonal maneuver's start, cruise and stop): after
    0.2 s the force error is no larger than what the samples cannot say (the record's eq. (1)
    residual between samples) and below 7 % of the largest force; the spin is exact, the body
    velocity within 2 mm/s (the Euler prediction between 10 ms velocity samples), the slip
    within 0.02."""
    body, r = run
    S = sn.default_sensors()
    m = measure(jax.random.PRNGKey(0), r.x, r.torque, body, sn.noiseless(S), DT)
    e = run_filters(m, body, quiet(S), DT, est.EstimatorConfig(force_rate=1e7))
    F = np.asarray(r.x)[:, 10:]
    err = np.max(np.abs(np.asarray(e.F) - F)[SETTLE:])
    assert err <= 1.1 * np.max(eq1_residual_as_force(body, r)[SETTLE:])
    assert err < 0.07 * np.max(np.abs(F))
    np.testing.assert_allclose(np.asarray(e.omega)[SETTLE:], np.asarray(r.x)[SETTLE:, 6:10],
                               atol=1e-3)
    v_err = np.asarray(e.velocity) - true_body_velocity(np.asarray(r.x))
    assert np.max(np.abs(v_err[SETTLE:])) < 2e-3
    assert np.max(np.abs(np.asarray(e.slip) - np.asarray(r.slip))[SETTLE:]) < 0.02


def test_noiseless_record_consistent_with_eq1_gives_the_force_to_within_a_step():
    """Where eq. (1) holds between samples (torque and force linear over each step, a smooth
    force of +/-50 N at 2 Hz), noise off, the force estimate follows the truth to within two
    steps' change of the force: the latency of a filter that sees a force only through the
    spin it has already changed."""
    body = params.default_vehicle()
    rs = body.r * math.sin(body.alpha)
    t = np.arange(801) * DT
    T = 2.0 * np.sin(2 * np.pi * 1.5 * t)[:, None] * np.ones(4)
    F = (50 * np.sin(2 * np.pi * 2 * t + np.arange(4)[:, None]).T + 20)
    omega = np.concatenate([[np.zeros(4)], np.cumsum(
        DT / body.I_w * (0.5 * (T[1:] + T[:-1]) - rs * 0.5 * (F[1:] + F[:-1])), axis=0)])
    ones = np.ones(t.size, bool)
    m = sn.Measurements(omega=jnp.asarray(omega), torque=jnp.asarray(T),
                        accel=jnp.zeros((t.size, 2)), yaw_rate=jnp.zeros(t.size),
                        velocity=jnp.zeros((t.size, 2)),
                        **{f"fresh_{f}": jnp.asarray(ones) for f in sn.Sensors._fields})
    e = run_filters(m, body, quiet(sn.default_sensors(), 1e-3), DT,
                    est.EstimatorConfig(force_rate=1e7))
    err = np.abs(np.asarray(e.F) - F)[SETTLE:]
    step_change = np.max(np.abs(np.diff(F, axis=0)))
    assert np.max(err) < 2 * step_change, (np.max(err), step_change)


def test_uncalibrated_torque_bias_reads_as_a_force_offset(run):
    """eq. (1) cannot tell a torque bias b from a force: an uncalibrated bias shifts the force
    estimate by b / (r sin alpha); the same bias in the filter's sensor model removes it."""
    body, r = run
    S = sn.default_sensors()
    biased = sn.noiseless(S)._replace(torque=sn.SensorSpec(0.0, 0.2, S.torque.period))
    m = measure(jax.random.PRNGKey(0), r.x, r.torque, body, biased, DT)
    cfg = est.EstimatorConfig(force_rate=1e7)
    F = np.asarray(r.x)[:, 10:]
    off = np.asarray(run_filters(m, body, quiet(S), DT, cfg).F) - F
    expected = 0.2 / (body.r * math.sin(body.alpha))
    np.testing.assert_allclose(np.median(off[SETTLE:], axis=0), expected, rtol=0.05)
    calibrated = quiet(S)._replace(torque=sn.SensorSpec(S.torque.noise * 1e-2, 0.2,
                                                        S.torque.period))
    off_cal = np.asarray(run_filters(m, body, calibrated, DT, cfg).F) - F
    assert np.max(np.abs(np.median(off_cal[SETTLE:], axis=0))) < 0.02 * expected


def model_records(key, sensors, q, steps, n=4):
    """Measurements drawn from the wheel filter's own model: a random-walk force of intensity
    ``q`` and eq. (1) driven by a smooth torque (linear over each step), integrated exactly
    over each step, measured with ``sensors``' noise (no bias). Returns the measurements and
    the true forces."""
    body = params.default_vehicle()
    c = body.r * math.sin(body.alpha) / body.I_w
    kT, kE, kw = jax.random.split(key, 3)
    t = jnp.arange(steps + 1) * DT
    T = 2.0 * jnp.sin(2 * jnp.pi * 1.5 * t)[:, None] * jnp.ones(n)
    # exact discretization of (omega, F) with white noise on dF/dt: joint Gaussian increments
    Qd = q * jnp.array([[c * c * DT**3 / 3, -c * DT**2 / 2], [-c * DT**2 / 2, DT]])
    L = jnp.linalg.cholesky(Qd)
    w = jax.random.normal(kw, (steps, n, 2)) @ L.T

    def step(s, inp):
        Tk, wk = inp
        om, F = s[:, 0], s[:, 1]
        s_next = jnp.stack([om + DT * (Tk / body.I_w) - c * DT * F, F], axis=-1) + wk
        return s_next, s_next

    s0 = jnp.zeros((n, 2))
    _, traj = jax.lax.scan(step, s0, (0.5 * (T[:-1] + T[1:]), w))  # torque linear in a step
    traj = jnp.concatenate([s0[None], traj])
    omega, F = traj[..., 0], traj[..., 1]
    m = sn.Measurements(
        omega=omega + sensors.encoder.noise * jax.random.normal(kE, omega.shape),
        torque=T + sensors.torque.noise * jax.random.normal(kT, T.shape),
        accel=jnp.zeros((steps + 1, 2)), yaw_rate=jnp.zeros(steps + 1),
        velocity=jnp.zeros((steps + 1, 2)),
        **{f"fresh_{f}": jnp.ones(steps + 1, bool) for f in sn.Sensors._fields})
    return m, F


def test_reported_force_uncertainty_matches_the_actual_error():
    """On records from its own model, the filter's normalized force error (error^2 /
    variance) averages 1 over 64 seeds x 4 wheels x 1.8 s: the uncertainty it reports is the
    one it has (a filter that over- or understated its variance by 25 % would fail)."""
    S = sn.default_sensors()
    q = 2e5
    body = params.default_vehicle()
    cfg = est.EstimatorConfig(force_rate=q)

    def nees(key):
        m, F = model_records(key, S, q, 1000)
        e = est.estimate(m, body, S, DT, cfg)
        return jnp.mean(((e.F - F) ** 2 / e.F_std**2)[100:])

    keys = jax.random.split(jax.random.PRNGKey(7), 64)
    values = np.asarray(jax.jit(jax.vmap(nees))(keys))
    assert 0.85 < values.mean() < 1.15, values.mean()
    # vmapped over keys equals one call
    assert float(jax.jit(nees)(keys[3])) == pytest.approx(values[3], rel=1e-10)


def test_noisy_estimates_stay_within_their_reported_uncertainty(run):
    """On the nonlinear plant with the default (noisy) sensors, the force and velocity errors
    stay within their reported 3-sigma bands at almost every step after 0.2 s (the random walk
    is a conservative model of the tires: the plant's forces move less than it allows)."""
    body, r = run
    S = sn.default_sensors()
    F = np.asarray(r.x)[:, 10:]
    v = true_body_velocity(np.asarray(r.x))
    keys = jax.random.split(jax.random.PRNGKey(11), 8)
    for key in keys:
        e = run_filters(measure(key, r.x, r.torque, body, S, DT), body, S, DT,
                        est.EstimatorConfig())
        zF = np.abs(np.asarray(e.F) - F)[SETTLE:] / np.asarray(e.F_std)[SETTLE:]
        assert np.mean(zF < 3) > 0.99
        zv = np.abs(np.asarray(e.velocity) - v)[SETTLE:] / np.sqrt(
            np.diagonal(np.asarray(e.velocity_cov), axis1=1, axis2=2))[SETTLE:]
        assert np.mean(zv < 3) > 0.97


def test_force_rate_gradient_matches_central_differences(run):
    """The estimator is differentiable in its own rate, so a tuner can tune it: d(mean squared
    force error)/d(log force_rate) against central differences."""
    body, r = run
    S = sn.default_sensors()
    m = measure(jax.random.PRNGKey(3), r.x, r.torque, body, S, DT)
    F = jnp.asarray(r.x)[:, 10:]

    @jax.jit
    def loss(log_q):
        e = est.estimate(m, body, S, DT, est.EstimatorConfig(force_rate=jnp.exp(log_q)))
        return jnp.mean((e.F - F)[SETTLE:] ** 2)

    x0 = jnp.log(2e5)
    g = float(jax.grad(loss)(x0))
    h = 1e-4
    fd = (float(loss(x0 + h)) - float(loss(x0 - h))) / (2 * h)
    assert math.isfinite(g) and g == pytest.approx(fd, rel=1e-5)
