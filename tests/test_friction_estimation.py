"""Surface changes in the plant, the friction bank and the estimated-belief loop (D20)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from jglocal import closed_loop as cl
from jglocal import estimated_loop as el
from jglocal import friction, lower, params
from jglocal import friction_estimation as fe
from jglocal import sensors as sn
from jglocal import trajectory as tr
from jglocal import vehicle as vh

N = 4
DT = 2e-3


def full(surface_name):
    return friction.Burckhardt(*(jnp.full(N, c) for c in friction.surface(surface_name)))


@pytest.fixture(scope="module")
def veh():
    return params.default_vehicle()


@pytest.fixture(scope="module")
def concrete(veh):
    return vh.uniform_road("dry_concrete", veh)


def ice_patch(x_start=0.3, x_end=0.8):
    return vh.Patch(coeffs=full("ice"), x_start=jnp.asarray(x_start), x_end=jnp.asarray(x_end))


# ----------------------------------------------------------------------------------------------
# The plant's surface change

# jitted: run eagerly, every operation of these would compile on its own (about 3 s)
_road_mu = jax.jit(vh.road_mu)
_outputs = jax.jit(vh.outputs)
_metrics = jax.jit(cl.run_metrics)


def test_patch_changes_the_curve_under_the_wheels_that_stand_on_it(veh, concrete):
    road = concrete._replace(patch=ice_patch(0.2, 1.0))
    lam = jnp.full(N, 0.05)
    # X = 0.45 m puts the front wheels (l_x = 0.25) at 0.70 m (on), the rear at 0.20 m (edge)
    x_on = vh.rest_state(pose=(0.6, 0.0, 0.0))      # front 0.85 (on), rear 0.35 (on)
    x_half = vh.rest_state(pose=(0.9, 0.0, 0.0))    # front 1.15 (off), rear 0.65 (on)
    x_off = vh.rest_state(pose=(2.0, 0.0, 0.0))
    mu_ice = float(friction.mu(friction.surface("ice"), 0.05))
    mu_dry = float(friction.mu(friction.surface("dry_concrete"), 0.05))
    np.testing.assert_allclose(_road_mu(road, x_on, veh, lam), mu_ice, rtol=1e-9)
    np.testing.assert_allclose(_road_mu(road, x_off, veh, lam), mu_dry, rtol=1e-9)
    half = np.asarray(_road_mu(road, x_half, veh, lam))
    front, rear = [0, 1], [2, 3]
    np.testing.assert_allclose(half[front], mu_dry, rtol=1e-9)
    np.testing.assert_allclose(half[rear], mu_ice, rtol=1e-9)
    # the controller that knows the road sees the same split
    local = vh.local_road(road, x_half, veh)
    assert local.patch is None
    np.testing.assert_allclose(np.asarray(friction.peak_friction(local.coeffs))[rear],
                               float(friction.peak_friction(friction.surface("ice"))))
    # and the plant's steady-state force follows it
    x = x_half.at[6 + N:].set(0.0)
    out = _outputs(x.at[6:6 + N].set(10.0), veh, road)
    assert np.all(np.abs(np.asarray(out.F_ss)[rear]) <= 0.0501 * np.asarray(road.F_N)[rear])
    assert np.all(np.abs(np.asarray(out.F_ss)[front]) > 0.5 * np.asarray(road.F_N)[front])


def test_known_belief_on_an_ice_patch_beats_the_unaware_one(veh, concrete):
    road = concrete._replace(patch=ice_patch())
    # Concrete everywhere, written as concrete with its patch out of reach (at 1e9 m a patch
    # weighs exactly 0: how vh.Patch says a batch leaves a road without one), so that the three
    # runs share one compiled simulation (a road without a patch is another pytree: another
    # compilation each).
    everywhere = concrete._replace(patch=ice_patch(1e9, 1e9 + 1.0))
    assert np.all(np.asarray(vh.patch_weights(everywhere, vh.rest_state(), veh)) == 0.0)
    ctrl = cl.make_controller(params.vehicle_weights(), road)
    traj = tr.straight()
    x0 = vh.rest_state()

    def metrics(plant_road, belief):
        return _metrics(cl.simulate(x0, traj, veh, plant_road, ctrl._replace(belief=belief)))

    known = metrics(road, road)
    nominal = metrics(road, everywhere)
    plain = metrics(everywhere, everywhere)
    # the patch costs the unaware controller accuracy; knowing it gives it back
    assert float(nominal.max_path_error) > 1.3 * float(plain.max_path_error)
    assert float(known.max_path_error) < 1.05 * float(plain.max_path_error)
    assert float(known.peak_slip) > float(plain.peak_slip)


@pytest.mark.parametrize("patch, match", [
    (vh.Patch(full("ice"), jnp.asarray(1.0), jnp.asarray(0.5)), "x_start = 1.0 must be <="),
    (vh.Patch(full("ice"), jnp.asarray(0.0), jnp.asarray(np.inf)), "must be finite"),
    (vh.Patch(friction.Burckhardt(jnp.ones(3), jnp.ones(3), jnp.ones(3)), jnp.asarray(0.0),
              jnp.asarray(1.0)), r"patch.coeffs.c1 must have shape \(4,\)"),
    (vh.Patch(full("ice")._replace(c2=-jnp.ones(N)), jnp.asarray(0.0), jnp.asarray(1.0)),
     "patch.coeffs.c2 must be > 0"),
])
def test_bad_patches_are_named(concrete, patch, match):
    with pytest.raises(ValueError, match=match):
        vh.check_road(concrete._replace(patch=patch))


# ----------------------------------------------------------------------------------------------
# The bank


SURFACES = fe.bank_surfaces()
NAMES = friction.surface_names()
PEAKS = np.asarray(friction.peak_friction(SURFACES))
# jitted: run eagerly, every operation would compile on its own (about 1.5 s)
_peak_bounds = jax.jit(fe.peak_bounds)
_belief_peak = jax.jit(lambda s, cfg, surfaces: friction.peak_friction(
    fe.belief_coeffs(s, cfg, surfaces)))


@jax.jit  # one compilation per number of steps, shared by the tests (eager: one per call)
def feed(state, cfg, slips, mus, F_N=100.0, slip_std=1e-4, F_std=0.1):
    """Feed the bank one [N] sample per step; returns the final state and the MAP per step."""
    def step(s, sample):
        lam, mu = sample
        s = fe.bank_update(s, cfg, SURFACES, DT, lam, jnp.full(N, slip_std), mu * F_N,
                           jnp.full(N, F_std), jnp.full(N, F_N))
        return s, jnp.argmax(s.log_p, axis=-1)
    return jax.lax.scan(step, state, (slips, mus))


def sweep(surface_name, steps=1000):
    """Rich excitation: the slip sweeps from 0 to twice the surface's peak slip, back, and up
    again (it ends excited: an unexcited end would hand the posterior back to the prior)."""
    c = friction.surface(surface_name)
    peak = float(friction.peak_slip(c))
    lam = 2 * peak * np.abs(np.sin(np.linspace(0, 1.5 * np.pi, steps)))
    lam = np.stack([lam, lam, -lam, 0.5 * lam], axis=-1)  # both signs, another amplitude
    return jnp.asarray(lam), friction.mu(c, jnp.asarray(lam))


@pytest.mark.parametrize("surface_name", NAMES)
def test_noise_off_rich_excitation_finds_the_surface_and_its_peak(surface_name):
    cfg = fe.BankConfig()
    lam, mu = sweep(surface_name)
    state, _ = feed(fe.bank_init(cfg, SURFACES, N), cfg, lam, mu)
    k = NAMES.index(surface_name)
    prob = np.exp(np.asarray(state.log_p))
    assert np.all(prob[:, k] > 0.98), prob[:, k]  # the switch prior keeps ~h K out
    bounds = _peak_bounds(state, cfg, SURFACES)
    for b in (bounds.low, bounds.high, bounds.limit):
        np.testing.assert_allclose(b, PEAKS[k], rtol=1e-12)
    # the mean keeps the switch prior's few percent on the other surfaces
    np.testing.assert_allclose(bounds.mean, PEAKS[k], atol=0.02)
    # the controller's curve peaks at the limit
    np.testing.assert_allclose(_belief_peak(state, cfg, SURFACES), bounds.limit, rtol=1e-9)


def test_unexcited_wheels_stay_at_the_prior_and_the_bound_stays_low():
    cfg = fe.BankConfig()
    zeros = jnp.zeros((2500, N))  # 5 s of straight cruise: no force, no slip
    state, _ = feed(fe.bank_init(cfg, SURFACES, N), cfg, zeros, zeros)
    np.testing.assert_allclose(np.exp(np.asarray(state.log_p)), 1.0 / len(NAMES), atol=1e-12)
    bounds = _peak_bounds(state, cfg, SURFACES)
    np.testing.assert_allclose(bounds.low, PEAKS.min(), rtol=1e-12)   # the lowest surface
    assert np.all(np.asarray(bounds.std) > 0.3)    # and it says that it does not know
    # nothing demonstrated: the controller may ask for the probe step, no more
    np.testing.assert_allclose(bounds.limit, cfg.probe_step, rtol=1e-12)


def test_a_change_of_surface_is_detected_and_forgotten_evidence_fades():
    cfg = fe.BankConfig()
    lam_dry, mu_dry = sweep("dry_concrete", 1000)
    lam_ice, mu_ice = sweep("ice", 1000)
    state, map_dry = feed(fe.bank_init(cfg, SURFACES, N), cfg, lam_dry, mu_dry)
    assert np.all(np.asarray(map_dry[-1]) == NAMES.index("dry_concrete"))
    state, map_ice = feed(state, cfg, lam_ice, mu_ice)
    on_ice = np.asarray(map_ice) == NAMES.index("ice")
    assert np.all(on_ice[-1])
    first = np.argmax(np.all(on_ice, axis=-1))
    detection_time = first * DT
    assert detection_time < 0.25, detection_time  # measured: D20 reports it
    # the limit follows down, although the wheel demonstrated dry concrete's grip a moment
    # ago: the controller asks for no more than ice gives
    np.testing.assert_allclose(_peak_bounds(state, cfg, SURFACES).limit, PEAKS[-1],
                               rtol=1e-12)


def test_bank_accepts_a_prior_and_names_bad_knobs():
    prior = np.zeros(len(NAMES))
    prior[NAMES.index("dry_concrete")] = 1.0
    cfg = fe.BankConfig(prior=prior)
    state = fe.bank_init(cfg, SURFACES, N)
    np.testing.assert_allclose(_peak_bounds(state, cfg, SURFACES).low,
                               PEAKS[NAMES.index("dry_concrete")])
    for bad, match in ((fe.BankConfig(memory=0.0), "BankConfig.memory must be finite and > 0"),
                       (fe.BankConfig(model_std=np.nan), "BankConfig.model_std"),
                       (fe.BankConfig(quantile=0.5), r"quantile must be a scalar in \(0, 0.5\)"),
                       (fe.BankConfig(probe=-0.1), "probe must be finite and >= 0"),
                       (fe.BankConfig(prior=np.ones(3)), r"prior must have shape \(7,\)"),
                       (fe.BankConfig(prior=-np.ones(7)), "prior must be finite, >= 0")):
        with pytest.raises(ValueError, match=match):
            fe.check_bank(bad, SURFACES)
    with pytest.raises(ValueError, match="unknown surface 'tarmac'"):
        fe.bank_surfaces(["dry_concrete", "tarmac"])


# ----------------------------------------------------------------------------------------------
# The loop


def test_observer_gains_solve_the_filter_riccati_equation(veh):
    q, std, period = 2e4, 0.05, DT
    g = el.observer_gains(veh, q, std, period)
    c = float(veh.r * np.sin(veh.alpha) / veh.I_w)
    A = np.array([[0.0, -c], [0.0, 0.0]])
    C = np.array([[1.0, 0.0]])
    R = np.array([[std ** 2 * period]])
    P = scipy.linalg.solve_continuous_are(A.T, C.T, np.diag([0.0, q]), R)
    L = P @ C.T / R[0, 0]
    np.testing.assert_allclose([float(g.L_omega), float(g.L_F)], L[:, 0], rtol=1e-9)
    np.testing.assert_allclose([float(g.omega_std) ** 2, float(g.F_std) ** 2], np.diag(P),
                               rtol=1e-9)


@pytest.fixture(scope="module")
def loop_setup(veh, concrete):
    ctrl = cl.make_controller(params.vehicle_weights(), concrete)
    return dict(x0=vh.rest_state(), traj=tr.straight(), ctrl=ctrl)


def test_noiseless_loop_estimates_match_the_plant(veh, concrete, loop_setup):
    est = el.Estimation.default()._replace(sensors=sn.noiseless(sn.default_sensors()))
    run, trace = el.simulate_estimated(loop_setup["x0"], loop_setup["traj"], veh, concrete,
                                       loop_setup["ctrl"], key=jax.random.key(0), est=est,
                                       num_steps=600)
    assert int(run.status) == 0
    F = np.asarray(run.x[:, 6 + N:])
    # force: within the observer's lag of the force's own change per step
    err = np.abs(np.asarray(trace.F_hat) - F)
    assert err.max() < 0.05 * np.abs(F).max() + 0.05, err.max()
    np.testing.assert_allclose(trace.slip_hat, run.slip, atol=3e-4)  # the observer lags a step
    # dead reckoning (a trapezoid per step against the plant's Rosenbrock steps) stays within
    # 0.1 % of the distance travelled (measured 0.07 %: 0.23 mm in 0.32 m)
    travelled = np.linalg.norm(np.asarray(run.x[:, :2]), axis=-1)
    drift = np.linalg.norm(np.asarray(trace.pose_hat[:, :2] - run.x[:, :2]), axis=-1)
    assert travelled[-1] > 0.3 and drift.max() < 1e-3 * travelled[-1], drift.max()
    np.testing.assert_allclose(trace.pose_hat[:, 2], run.x[:, 2], atol=1e-9)
    # the default sensors' noise levels run on the same compiled loop (levels are traced, the
    # periods are the same: D19 "Traced noise"), and their noise shows in the estimates
    compiled = el._simulate._cache_size()
    noisy, noisy_trace = el.simulate_estimated(
        loop_setup["x0"], loop_setup["traj"], veh, concrete, loop_setup["ctrl"],
        key=jax.random.key(0), num_steps=600)
    assert el._simulate._cache_size() == compiled
    assert int(noisy.status) == 0
    noisy_err = np.abs(np.asarray(noisy_trace.F_hat) - np.asarray(noisy.x[:, 6 + N:]))
    assert noisy_err.max() > 2 * err.max()


def test_noisy_loop_is_reproducible_per_key_and_stays_finite(veh, concrete, loop_setup):
    args = (loop_setup["x0"], loop_setup["traj"], veh, concrete._replace(patch=ice_patch()),
            loop_setup["ctrl"])
    # raw keys (jax.random.PRNGKey: the noise of the typed key of the same data), as README's
    # example of this loop uses: the compiled loop is shared with it and with the diverging
    # step's test below (a typed key is another argument type: another compilation)
    a, ta = el.simulate_estimated(*args, key=jax.random.PRNGKey(1))
    b, tb = el.simulate_estimated(*args, key=jax.random.PRNGKey(1))
    c, _ = el.simulate_estimated(*args, key=jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a.x, b.x)
    assert not np.array_equal(np.asarray(a.x), np.asarray(c.x))
    assert int(a.status) == 0 and np.all(np.isfinite(np.asarray(a.x)))
    # the controller never uses more friction than the bank allows it to believe in
    f_max = 0.9 * np.asarray(ta.peak_limit) * np.asarray(loop_setup["ctrl"].belief.F_N)
    assert np.all(np.abs(np.asarray(a.F_ref)) <= f_max * (1 + 1e-9) + 1e-12)
    # on the ice patch the bank learns the ice where a wheel pushes hard enough to show it, and
    # no wheel's limit only rises there (a wheel that barely pushes learns little, and needs
    # little: its limit was low already)
    road = args[3]
    on = np.asarray(jax.jit(jax.vmap(vh.patch_weights, in_axes=(None, 0, None)))(
        road, a.x, veh)) > 0.5  # jitted: eagerly each operation would compile on its own
    prob_ice = np.asarray(ta.prob)[..., NAMES.index("ice")]
    limit = np.asarray(ta.peak_limit)
    gained = []
    for i in range(N):
        steps = np.nonzero(on[:, i])[0]
        assert steps.size > 50, i  # every wheel crosses the patch
        gained.append(prob_ice[steps, i].max() - prob_ice[steps[0], i])
        assert limit[steps, i].min() < limit[steps[0], i], i
    print("P(ice) gained on the patch, per wheel:", np.round(gained, 3))
    assert max(gained) > 0.5, gained


@pytest.mark.heavy
def test_estimated_metrics_equal_single_runs(veh, concrete, loop_setup):
    roads = jax.tree_util.tree_map(lambda *a: jnp.stack(a), concrete,
                                   vh.uniform_road("wet_asphalt", veh), concrete)
    keys = jax.random.split(jax.random.key(3), 3)
    metrics, status = el.estimated_metrics(loop_setup["x0"], loop_setup["traj"], veh, roads,
                                           loop_setup["ctrl"], keys, num_steps=300,
                                           chunk_size=2)
    one, _ = el.simulate_estimated(loop_setup["x0"], loop_setup["traj"], veh,
                                   vh.uniform_road("wet_asphalt", veh), loop_setup["ctrl"],
                                   key=keys[1], num_steps=300)
    np.testing.assert_allclose(metrics.max_path_error[1],
                               cl.run_metrics(one).max_path_error, rtol=1e-10)
    assert metrics.max_path_error.shape == (3,) and np.all(status == 0)
    # and the scheduled lower layer
    metrics, status = el.estimated_metrics(loop_setup["x0"], loop_setup["traj"], veh, roads,
                                           loop_setup["ctrl"], keys, num_steps=300,
                                           chunk_size=2, scheduled=True, schedule_every=40)
    one, _ = el.simulate_estimated(loop_setup["x0"], loop_setup["traj"], veh,
                                   vh.uniform_road("wet_asphalt", veh), loop_setup["ctrl"],
                                   key=keys[1], num_steps=300, scheduled=True,
                                   schedule_every=40)
    np.testing.assert_allclose(metrics.max_path_error[1],
                               cl.run_metrics(one).max_path_error, rtol=1e-10)
    assert np.all(status == 0)


def test_bad_loop_configurations_are_named(veh, concrete, loop_setup):
    args = (loop_setup["x0"], loop_setup["traj"], veh, concrete, loop_setup["ctrl"])
    s = sn.default_sensors()
    bad = [
        (el.Estimation.default()._replace(sensors=s._replace(imu_accel=sn.SensorSpec(
            0.05, 0.0, 4e-3))), "imu_accel.period = 0.004 s"),
        (el.Estimation.default()._replace(sensors=s._replace(encoder=sn.SensorSpec(
            -1.0, 0.0, 2e-3))), "encoder.noise must be finite and >= 0"),
        (el.Estimation.default()._replace(sensors=s._replace(body_velocity=sn.SensorSpec(
            0.02, 0.0, 3e-3))), "body_velocity.period = 0.003 s is not a whole number"),
        (el.Estimation.default()._replace(bank=fe.BankConfig(memory=-1.0)),
         "BankConfig.memory"),
    ]
    for est, match in bad:
        with pytest.raises(ValueError, match=match):
            el.simulate_estimated(*args, key=jax.random.key(0), est=est, num_steps=10)


@pytest.mark.heavy
def test_scheduled_lower_layer_redesigns_at_the_estimated_state(veh, concrete, loop_setup):
    """The scheduled lower layer of the estimated belief redesigns every ``schedule_every``
    steps at the schedule point of what the controller estimates (the observer's wheel speeds,
    the dead-reckoned heading, the gyro's yaw rate over the last step), not of the plant's
    state, and runs exactly the gains of that design at that design heading."""
    traj, ctrl = loop_setup["traj"], loop_setup["ctrl"]
    x0 = vh.rest_state(pose=(0.0, 0.0, 0.2))  # a heading error: the design heading matters
    road = concrete._replace(patch=ice_patch())
    limits = cl.DEFAULT_LIMITS  # the known belief's floor of 5 rad/s: the speeds are followed
    every, steps = 50, 390  # rounded up to 400 steps: 8 blocks, and the final sample's
    run, trace = el.simulate_estimated(x0, traj, veh, road, ctrl, key=jax.random.key(4),
                                       num_steps=steps, scheduled=True, schedule_every=every,
                                       limits=limits)
    assert int(run.status) == 0 and run.t.shape == (401,)
    op = jax.tree_util.tree_map(np.asarray, trace.design_point)
    starts = np.arange(0, 400, every)
    om_hat, pose_hat = np.asarray(trace.omega_hat), np.asarray(trace.pose_hat)
    np.testing.assert_allclose(op.omega[starts],
                               np.maximum(np.abs(om_hat[starts]), limits.omega_min), rtol=1e-13)
    np.testing.assert_allclose(op.phi[starts],
                               np.clip(pose_hat[starts, 2], -limits.phi_max, limits.phi_max),
                               atol=1e-15)
    # the yaw rate: what the gyro reported over the step before (dead reckoning integrated it)
    yaw = np.diff(pose_hat[:, 2]) / DT
    np.testing.assert_allclose(op.phi_dot[starts[1:]],
                               np.clip(yaw[starts[1:] - 1], -limits.phi_dot_max,
                                       limits.phi_dot_max), rtol=1e-9, atol=1e-12)
    assert op.phi_dot[0] == 0.0  # at rest: the initial state's
    # held between redesigns, and the final sample keeps the last block's
    for a in starts:
        assert np.all(op.omega[a:a + every] == op.omega[a]) and np.all(op.phi[a:a + every] ==
                                                                        op.phi[a])
    assert np.all(op.omega[-1] == op.omega[-2])
    # the estimate, not the truth: the true wheel speeds differ from the design's by the
    # observer's error (about 0.01 rad/s once the wheels turn)
    true = np.maximum(np.abs(np.asarray(run.x)[starts, 6:6 + N]), limits.omega_min)
    assert np.abs(true - op.omega[starts]).max() > 1e-4
    # the torque at each redesign is that design's gain at that design heading, on what the
    # controller estimated (slip trusted as far as it is known)
    rs = veh.r * np.sin(veh.alpha)
    checked = 0
    for k in starts:
        point = jax.tree_util.tree_map(lambda a, k=k: a[k], trace.design_point)
        gain, status = lower.design_gain(ctrl.design_plant._replace(op=point), ctrl.weights)
        assert int(status) == 0
        trust = el.SLIP_TRUST ** 2 / (el.SLIP_TRUST ** 2 + trace.slip_std[k] ** 2)
        slip = run.slip_ref[k] + (trace.slip_hat[k] - run.slip_ref[k]) * trust

        def torque(phi_s, gain=gain, slip=slip, k=k):
            xw = lower.wheel_coordinates(trace.F_hat[k], slip, phi_s, veh.alpha)
            ref = lower.wheel_coordinates(run.F_ref[k], run.slip_ref[k], phi_s, veh.alpha)
            return np.asarray(lower.torque_command(gain, xw, ref,
                                                   run.F_ref[k] * rs, ctrl.torque_limit))

        got = np.asarray(run.torque[k])
        np.testing.assert_allclose(got, torque(point.phi), rtol=1e-9, atol=1e-12)
        if abs(float(point.phi)) > 1e-3 and np.all(np.abs(got) < float(ctrl.torque_limit)):
            assert np.abs(got - torque(0.0)).max() > 1e-6  # the design heading is not 0
            checked += 1
    assert checked >= 2
    # the fixed layer keeps the design plant's point
    fixed_run, fixed = el.simulate_estimated(x0, traj, veh, road, ctrl, key=jax.random.key(4),
                                             num_steps=steps)
    np.testing.assert_array_equal(np.asarray(fixed.design_point.omega),
                                  np.broadcast_to(ctrl.design_plant.op.omega, (steps + 1, N)))
    assert np.abs(np.asarray(fixed_run.torque) - np.asarray(run.torque[:steps + 1])).max() > 1e-3


@pytest.mark.heavy
def test_one_block_schedule_is_the_fixed_loop_with_that_design(veh, concrete, loop_setup):
    """A schedule of one block is one design at the first estimated point (at rest, heading
    0), and must run exactly the fixed loop with that design's gain. Under the estimated
    belief's default floor (20 rad/s) that point is the fixed design's own."""
    x0, traj, ctrl = loop_setup["x0"], loop_setup["traj"], loop_setup["ctrl"]
    road = concrete._replace(patch=ice_patch())
    steps = 300
    default_run, default = el.simulate_estimated(x0, traj, veh, road, ctrl,
                                                 key=jax.random.key(4), num_steps=steps,
                                                 scheduled=True, schedule_every=steps)
    assert el.ESTIMATED_LIMITS.omega_min == 20.0
    np.testing.assert_array_equal(np.asarray(default.design_point.omega), 20.0)
    fixed_run, _ = el.simulate_estimated(x0, traj, veh, road, ctrl, key=jax.random.key(4),
                                         num_steps=steps)
    np.testing.assert_allclose(np.asarray(default_run.x), np.asarray(fixed_run.x), rtol=0,
                               atol=1e-9)
    one_run, one = el.simulate_estimated(x0, traj, veh, road, ctrl, key=jax.random.key(4),
                                         num_steps=steps, scheduled=True, schedule_every=steps,
                                         limits=cl.DEFAULT_LIMITS)
    op0 = jax.tree_util.tree_map(lambda a: a[0], one.design_point)
    gain0, status0 = lower.design_gain(ctrl.design_plant._replace(op=op0), ctrl.weights)
    assert int(status0) == 0 and float(op0.phi) == 0.0
    assert np.abs(np.asarray(gain0) - np.asarray(ctrl.gain)).max() > 1e-3  # a new design
    same, _ = el.simulate_estimated(x0, traj, veh, road, ctrl._replace(gain=gain0),
                                    key=jax.random.key(4), num_steps=steps)
    np.testing.assert_allclose(np.asarray(one_run.x), np.asarray(same.x), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(one_run.torque), np.asarray(same.torque), rtol=0,
                               atol=1e-12)


@pytest.mark.heavy
def test_a_failed_redesign_keeps_the_gains_and_is_flagged(veh, concrete, loop_setup,
                                                          monkeypatch):
    """A redesign that fails (here: every design once the estimated wheel speeds pass 8 rad/s,
    by a stand-in for the design) keeps the gains, design point and heading in force and sets
    DESIGN_FAILED; a failure of the final sample's record-only block does not count."""
    x0, traj, ctrl = loop_setup["x0"], loop_setup["traj"], loop_setup["ctrl"]
    real = lower.design_gain

    def failing(plant, weights):
        gain, status = real(plant, weights)
        return gain, jnp.where(jnp.max(plant.op.omega) > 8.0, 1, status)

    # the compiled loops must be traced with the stand-in, and must not keep it afterwards
    el._simulate.clear_cache()
    monkeypatch.setattr(el, "design_gain", failing)
    try:
        _check_failed_redesign(veh, concrete, x0, traj, ctrl)
    finally:
        el._simulate.clear_cache()


def _check_failed_redesign(veh, concrete, x0, traj, ctrl):
    every, steps = 40, 600
    run, trace = el.simulate_estimated(x0, traj, veh, concrete, ctrl, key=jax.random.key(5),
                                       num_steps=steps, scheduled=True, schedule_every=every,
                                       limits=cl.DEFAULT_LIMITS)
    assert int(run.status) == int(cl.RunStatus.DESIGN_FAILED)
    op = np.asarray(trace.design_point.omega)
    om_hat = np.abs(np.asarray(trace.omega_hat))
    starts = np.arange(0, steps, every)
    failed = np.array([np.maximum(om_hat[k], 5.0).max() > 8.0 for k in starts])
    assert failed.any() and not failed[0]
    first = starts[failed][0]
    assert failed[starts >= first].all()  # the speeds stay above the stand-in's threshold
    last_ok = starts[~failed & (starts < first)].max()
    assert np.all(op[last_ok:] == op[last_ok])  # held from the last good design on
    # a run that ends where that first failure happens: only its record-only block fails
    short, short_trace = el.simulate_estimated(x0, traj, veh, concrete, ctrl,
                                               key=jax.random.key(5), num_steps=int(first),
                                               scheduled=True, schedule_every=every,
                                               limits=cl.DEFAULT_LIMITS)
    np.testing.assert_allclose(np.asarray(short.x), np.asarray(run.x)[:first + 1], rtol=0,
                               atol=1e-12)
    assert int(short.status) == 0
    assert np.all(np.asarray(short_trace.design_point.omega)[-1] == op[first - 1])


def test_keys_travel_to_a_mesh_as_their_raw_data():
    """Typed keys go to the devices as their raw data and come back as the same keys; raw
    uint32 keys (``jax.random.PRNGKey``) travel as they are."""
    typed = jax.random.split(jax.random.key(3), 4)
    data, impl = el._key_data(typed)
    assert data.dtype == np.uint32 and data.shape == (4, 2) and impl is not None
    back = jax.random.wrap_key_data(data, impl=impl)
    np.testing.assert_array_equal(jax.random.normal(back[2], (3,)),
                                  jax.random.normal(typed[2], (3,)))
    raw = jax.random.split(jax.random.PRNGKey(3), 4)
    data, impl = el._key_data(raw)
    assert impl is None
    np.testing.assert_array_equal(data, np.asarray(raw))


def test_bad_schedule_is_named(veh, concrete, loop_setup):
    args = (loop_setup["x0"], loop_setup["traj"], veh, concrete, loop_setup["ctrl"])
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match="schedule_every must be a positive int"):
            el.simulate_estimated(*args, key=jax.random.key(0), num_steps=10, scheduled=True,
                                  schedule_every=bad)


# ----------------------------------------------------------------------------------------------
# experiments/estimation.py


@pytest.fixture(scope="module")
def estimation_run(tmp_path_factory):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path_factory.mktemp("estimation")
    proc = subprocess.run([sys.executable, str(root / "experiments" / "estimation.py"),
                           "--out", str(out), "--quick", "--seed", "2"],
                          capture_output=True, text=True, timeout=600, cwd=root,
                          env=dict(os.environ, MPLBACKEND="Agg"), check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc, json.loads((out / "estimation.json").read_text())


@pytest.mark.heavy
def test_estimation_experiment_writes_its_files(estimation_run):
    out, proc, result = estimation_run
    for name in ("estimation_ice_patch.png", "estimation_split_friction.png"):
        assert (out / name).stat().st_size > 50_000, name  # 13 panels of curves
    rows = (out / "estimation.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 2 * 3 * 2  # header, 2 cases x 3 beliefs x 2 lower layers
    assert rows[0].startswith("case,belief,lower_layer,")
    assert result["config"]["quick"] is True and result["config"]["seed"] == 2
    assert "convergence of the bank's peak" in proc.stdout


@pytest.mark.heavy
def test_estimation_experiment_numbers_hang_together(estimation_run):
    _, _, result = estimation_run
    b = result["config"]["patch_x_m"][1]
    for case, record in result["cases"].items():
        for belief in ("known", "estimated", "nominal"):
            for m in (record[belief], record["scheduled"][belief]):
                # the estimated loop may refuse a step (DIVERGED, D20); nothing else may fail
                allowed = (0, int(cl.RunStatus.DIVERGED)) if belief == "estimated" else (0,)
                assert m["status"] in allowed, (case, belief, m["status"])
                assert 0 <= m["rms_path_error"] <= m["max_path_error"] < 5.0, (case, belief)
            # the two lower layers are different controllers
            assert record[belief]["rms_torque"] != record["scheduled"][belief]["rms_torque"]
        for c in record["convergence"]:
            assert c["t_start"] < c["t_end"] and c["true_peak"] > 0
            if c["mean_converged_after_s"] is not None:
                assert 0 <= c["mean_converged_after_s"] <= c["t_end"] - c["t_start"] + 1e-12
                assert 0 < c["mean_stays_within"] <= 1
        e = record["estimation_errors"]
        assert e["force_rms_N"] > 0 and e["slip_rms"] > 0 and e["pose_drift_m"] >= 0
    # knowing the road is worth something on the ice patch
    patch = result["cases"]["ice_patch"]
    assert patch["known"]["max_path_error"] < patch["nominal"]["max_path_error"]
    # every wheel whose contact point crosses the patch has an ice stretch, and a wheel that
    # starts past it (the quick run's patch is at a quarter of the distance) has none
    ice = {c["wheel"] for c in patch["convergence"] if c["true_peak"] < 0.1}
    assert ice == {3, 4} if b < params.default_vehicle().l_x else ice == {1, 2, 3, 4}
    # split friction: wheels 1 and 4 on ice all the way, 2 and 3 on dry concrete
    split = result["cases"]["split_friction"]["convergence"]
    assert sorted((c["wheel"], c["true_peak"] < 0.1) for c in split) == [
        (1, True), (2, False), (3, False), (4, True)]


@pytest.mark.heavy
def test_loop_gradient_in_the_estimators_rates_matches_central_differences(veh, concrete,
                                                                            loop_setup):
    """The estimated belief is differentiable in the observer's force rate and the bank's
    memory (what a tuner of the estimator would follow), through the noisy loop of one key."""
    est0 = el.Estimation.default()

    def loss(log_rate, log_memory):
        est = est0._replace(observer=est0.observer._replace(force_rate=jnp.exp(log_rate)),
                            bank=est0.bank._replace(memory=jnp.exp(log_memory)))
        run, _ = el.simulate_estimated_core(loop_setup["x0"], loop_setup["traj"], veh,
                                            concrete, loop_setup["ctrl"], est,
                                            jax.random.key(0), DT, 250)
        return cl.run_metrics(run).rms_path_error

    at = (np.log(el.LOOP_FORCE_RATE), 0.0)
    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))(*at)
    f, h = jax.jit(loss), 1e-4
    fd = ((f(at[0] + h, at[1]) - f(at[0] - h, at[1])) / (2 * h),
          (f(at[0], at[1] + h) - f(at[0], at[1] - h)) / (2 * h))
    assert abs(float(grad[0])) > 0 and abs(float(grad[1])) > 0
    np.testing.assert_allclose([float(g) for g in grad], [float(d) for d in fd], rtol=1e-5)


def test_a_diverging_step_is_flagged_not_taken(veh, loop_setup):
    """Scenario 6817 of the 10,000-scenario Monte Carlo (seed 0, a quarter with ice patches):
    near the end of the diagonal, at low speed, a Rosenbrock step of the estimated loop once
    produced finite garbage (wheel spins of 1e6 rad/s, the vehicle 1 km away). Such a step is
    now refused and the run flagged DIVERGED; the recorded path stays physical."""
    ice = friction.surface("ice")
    road = vh.Road(
        coeffs=friction.Burckhardt(
            jnp.asarray([0.7920787009147512, 1.2801, 1.0924350960039526, 0.1946]),
            jnp.asarray([55.74947044494188, 23.99, 27.834767203002627, 94.129]),
            jnp.asarray([0.31908464587040725, 0.52, 0.4786582391112318, 0.0646])),
        F_N=jnp.asarray([134.1634691113948, 140.64142012144373, 111.08653088860518,
                         104.60857987855628]),
        tau=jnp.asarray([0.009868505667157001, 0.008305660433620276, 0.009402883369573359,
                         0.00947943841886702]),
        patch=vh.Patch(friction.Burckhardt(*(jnp.full(N, c) for c in ice)),
                       jnp.asarray(1.0962876562407482), jnp.asarray(1.391079429277153)))
    # the scenario's key, raw (its typed key's noise; one compilation with the noisy test's)
    key = jnp.asarray([3823753750, 163224733], dtype=jnp.uint32)
    run, _ = el.simulate_estimated(loop_setup["x0"], tr.diagonal(), veh, road,
                                   loop_setup["ctrl"], key=key)
    assert int(run.status) & cl.RunStatus.DIVERGED
    assert cl.RunStatus.describe(run.status) == "DIVERGED"
    spin = np.abs(np.asarray(run.x[:, 6:6 + N]))
    assert spin.max() < 100.0 and float(_metrics(run).max_path_error) < 1.0
