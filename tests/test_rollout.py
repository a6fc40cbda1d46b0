"""Rollouts: exact discretization, RK4 on the eq. (4) network, batching."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl

import jglocal
from jglocal import regulation as reg
from jglocal.rollout import (
    discretize,
    rollout_linear,
    rollout_rk4,
    rollout_segments,
    segment_maps,
    simulate_network,
)


def test_exact_discretization_matches_matrix_exponential():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6)) - 3 * np.eye(6)
    x0 = rng.normal(size=6)
    dt, steps = 0.01, 50
    X = rollout_linear(discretize(jnp.asarray(A), dt), jnp.asarray(x0), steps)
    assert X.shape == (steps + 1, 6)
    for k in (0, 1, 17, 50):
        expected = sl.expm(A * k * dt) @ x0
        np.testing.assert_allclose(X[k], expected, rtol=1e-10, atol=1e-12)


def _fig5_closed_loop():
    plant = jglocal.default_plant()
    return np.asarray(jglocal.design(plant, jglocal.paper_weights("fig5")).A_cl)


@pytest.mark.parametrize("grid", ["COARSE_GRID", "QUICK_GRID", "DEFAULT_GRID"])
def test_segment_maps_are_the_exponential_of_each_step(grid):
    # Every grid of jglocal.regulation has a second step that is an integer multiple of the
    # first (25, 25, 20): its map is a matrix power of the first (D13). It must agree with a
    # fresh exponential of that step, on the stiff Fig. 5 closed loop (poles ~1e4-1e5 rad/s).
    A = _fig5_closed_loop()
    segments = getattr(reg, grid)
    maps = jax.jit(lambda a: segment_maps(a, segments))(jnp.asarray(A))
    for Phi, (dt, _) in zip(maps, segments, strict=True):
        expected = sl.expm(A * dt)
        err = np.linalg.norm(np.asarray(Phi) - expected) / np.linalg.norm(expected)
        assert err < 1e-11, (grid, dt, err)


def test_segment_maps_take_a_power_only_for_integer_step_ratios():
    # 2.5x and 1x: a non-integer ratio gets its own exponential, an equal step reuses the map;
    # 3x: a power. Each agrees with scipy; the jaxpr shows which were exponentials.
    A = _fig5_closed_loop() * 1e-2
    segments = ((1e-4, 2), (2.5e-4, 2), (1e-4, 1), (3e-4, 1))
    maps = segment_maps(jnp.asarray(A), segments)
    for Phi, (dt, _) in zip(maps, segments, strict=True):
        np.testing.assert_allclose(np.asarray(Phi), sl.expm(A * dt), rtol=1e-11, atol=1e-13)
    assert maps[2] is maps[0]
    jaxpr = str(jax.make_jaxpr(lambda a: segment_maps(a, segments))(jnp.asarray(A)))
    assert jaxpr.count("name=expm") == 2  # 1e-4 and 2.5e-4; 3e-4 is (1e-4)^3


def test_rollout_segments_gradient_matches_finite_differences():
    # Through the matrix power: d/dA of a weighted sum of the coarse grid's samples.
    rng = np.random.default_rng(1)
    A0 = _fig5_closed_loop()
    x0 = jnp.asarray(rng.normal(size=A0.shape[0]))
    W = jnp.asarray(rng.normal(size=(1 + sum(n for _, n in reg.COARSE_GRID), A0.shape[0])))
    V = rng.normal(size=A0.shape) * A0  # a direction of A, entry by entry to scale

    def f(s):
        return jnp.sum(W * rollout_segments(jnp.asarray(A0) + s * V, x0, reg.COARSE_GRID))

    g = jax.grad(lambda a: jnp.sum(W * rollout_segments(a, x0, reg.COARSE_GRID)))(
        jnp.asarray(A0))
    h = 1e-7  # the stiff loop: truncation error 7e-6 at 1e-6, 7e-8 here
    fd = (f(h) - f(-h)) / (2 * h)
    np.testing.assert_allclose(float(jnp.sum(g * V)), float(fd), rtol=1e-6)


def test_rk4_is_fourth_order():
    A = jnp.array([[0.0, 1.0], [-4.0, -0.4]])
    x0 = jnp.array([1.0, 0.0])
    exact = sl.expm(np.asarray(A) * 2.0) @ np.asarray(x0)
    errors = []
    for steps in (50, 100, 200):
        t = jnp.linspace(0.0, 2.0, steps + 1)
        X = rollout_rk4(lambda _t, x: A @ x, x0, t)
        errors.append(np.linalg.norm(np.asarray(X[-1]) - exact))
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    np.testing.assert_allclose(ratios, 16.0, rtol=0.1)  # halving dt divides the error by 2^4


def _affine_exact(A, c, x0, t):
    """Exact solution of dx/dt = A x + c via the augmented matrix exponential."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = A, c
    z0 = np.append(x0, 1.0)
    return np.stack([(sl.expm(M * tk) @ z0)[:n] for tk in t])


def test_nonlinear_network_rollout_equals_exact_affine_solution_at_fixed_operating_point():
    # At a constant operating point eq. (4) is affine: x' = A_net x + B u + f, and with
    # u = F (x - x*) the closed loop is x' = A_cl x + (f - B F x*), solvable exactly.
    plant = jglocal.default_plant()
    d = jglocal.design(plant, jglocal.paper_weights("fig5"))
    x_star = reg.targets()
    dt = 2.0e-5  # below RK4's stability limit for the fastest pole (~1.8e4 rad/s at fig5)
    t = jnp.arange(0, 401) * dt
    X, U = jax.jit(simulate_network)(plant, d.F, x_star, t)
    lin = jglocal.linearize.linearize(plant)
    c = np.asarray(lin.f).reshape(-1) - np.asarray(d.B @ d.F @ x_star.reshape(-1))
    expected = _affine_exact(np.asarray(d.A_cl), c, np.zeros(16), np.asarray(t[::100]))
    got = np.asarray(X[::100]).reshape(len(expected), -1)
    scale = np.max(np.abs(expected), axis=0) + 1e-12
    assert np.max(np.abs(got - expected) / scale) < 1e-6
    np.testing.assert_allclose(U, (X - x_star).reshape(len(t), -1) @ np.asarray(d.F).T)


def test_time_varying_schedule_converges_with_step():
    # omega_i(t) and phi(t) move during the run: halving the RK4 step changes the result by
    # less than 1e-6 relative (the integrator, not the step, sets the answer).
    plant = jglocal.default_plant()
    d = jglocal.design(plant, jglocal.paper_weights("fig5"))
    x_star = reg.targets()

    def schedule(time):
        return plant.op._replace(
            omega=plant.op.omega * (1.0 + 5.0 * time),
            phi=0.2 * jnp.sin(100.0 * time),
            phi_dot=20.0 * jnp.cos(100.0 * time),
        )

    run = jax.jit(lambda t: simulate_network(plant, d.F, x_star, t, schedule=schedule)[0][-1])
    coarse = run(jnp.linspace(0.0, 8e-3, 401))
    fine = run(jnp.linspace(0.0, 8e-3, 801))
    assert np.all(np.isfinite(fine))
    rel = np.max(np.abs(coarse - fine)) / np.max(np.abs(fine))
    assert rel < 1e-6
    # ...and the schedule matters: the result differs from the constant operating point.
    const = jax.jit(lambda t: simulate_network(plant, d.F, x_star, t)[0][-1])(
        jnp.linspace(0.0, 8e-3, 801)
    )
    assert np.max(np.abs(const - fine)) / np.max(np.abs(fine)) > 1e-3


@pytest.mark.parametrize("batch_axis_surfaces", [("dry_concrete", "wet_asphalt", "snow")])
def test_batch_over_scenarios_equals_python_loop(batch_axis_surfaces):
    weights = jglocal.paper_weights("fig4")
    plants = [jglocal.default_plant(name) for name in batch_axis_surfaces]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *plants)
    batched = jax.jit(
        jax.vmap(lambda p: reg.response(p, weights, reg.QUICK_GRID)[1].x)
    )(stacked)
    # The loop reference: reg.response jitted as it is (weights as an argument), the same
    # compiled function test_section5_objective's reference uses.
    single = jax.jit(reg.response, static_argnums=2)
    for k, plant in enumerate(plants):
        np.testing.assert_allclose(batched[k], single(plant, weights, reg.QUICK_GRID)[1].x,
                                   rtol=1e-9, atol=1e-9)
    # Different surfaces really give different responses (the batch is not degenerate).
    assert np.max(np.abs(batched[0] - batched[2])) > 1.0


def _stiff_fields(theta):
    """A small stiff nonlinear field closed over ``theta`` and a second one for ``W``'s
    Jacobian (as the vehicle loop's torque-unlimited field is)."""
    def field(x):
        return jnp.array([x[1],
                          -theta[0] * jnp.sin(x[0]) - theta[1] * x[1] ** 3 - 1e3 * x[1],
                          theta[2] * x[0] * x[2] - 50.0 * x[2]])

    def for_jacobian(x):
        return 1.1 * field(x) + theta[0] * x ** 2

    return field, for_jacobian


@pytest.mark.parametrize("separate_jacobian", [False, True])
def test_rosenbrock_step_hand_written_gradient_matches_autodiff(separate_jacobian):
    """The step's hand-written reverse rule (the rank-2 cotangent of J, D14) against JAX's
    autodiff of the same step with ``J`` passed as a matrix, in the state, the step and the
    parameters the fields close over, over 20 scanned steps; and a central difference."""
    from jglocal.rollout import rosenbrock2_step

    def roll(theta, x0, dt, structured):
        field, for_jacobian = _stiff_fields(theta)
        g = for_jacobian if separate_jacobian else field

        def step(x, _):
            if structured:
                return rosenbrock2_step(field, x, dt,
                                        jacobian_of=for_jacobian if separate_jacobian else None
                                        ), None
            return rosenbrock2_step(field, x, dt, J=jax.jacfwd(g)(x)), None

        x, _ = jax.lax.scan(step, x0, None, length=20)
        return jnp.sum(x * jnp.array([1.0, 2.0, -1.0]))

    args = (jnp.array([2.0, 0.7, 3.0]), jnp.array([0.3, -0.2, 0.5]), jnp.asarray(0.01))
    v_ref, g_ref = jax.value_and_grad(roll, argnums=(0, 1, 2))(*args, False)
    v, g = jax.jit(jax.value_and_grad(roll, argnums=(0, 1, 2)), static_argnums=3)(*args, True)
    assert float(v) == pytest.approx(float(v_ref), rel=1e-14)
    for a, b in zip(g, g_ref, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-11, atol=1e-16)
    # central difference in theta_2, whose derivative reaches the loss through J as well
    h = 1e-5
    e = jnp.array([0.0, 0.0, 1.0])
    fd = (roll(args[0] + h * e, *args[1:], True) - roll(args[0] - h * e, *args[1:], True)) / (2 * h)
    assert float(g[0][2]) == pytest.approx(float(fd), rel=1e-6)


def test_rosenbrock_step_gradient_through_integer_and_batched_closures():
    """The hand-written rule takes every closed-over value as an argument: a field that uses
    the scan's integer step index, and one that closes over a value batched by an outer
    ``vmap``, differentiate as autodiff of the same step does (``jax.closure_convert`` would
    leave both closed over, and ``grad`` would fail under ``lax.scan``)."""
    from jglocal.rollout import rosenbrock2_step

    def roll(theta, scale, structured):
        def step(x, k):
            def field(z):
                return jnp.array([z[1], -theta * jnp.sin(z[0]) * scale - 300.0 * z[1]
                                  + (k % 3).astype(z.dtype)])
            if structured:
                return rosenbrock2_step(field, x, 0.01), None
            return rosenbrock2_step(field, x, 0.01, J=jax.jacfwd(field)(x)), None

        x, _ = jax.lax.scan(step, jnp.array([0.3, -0.2]), jnp.arange(12))
        return jnp.sum(x)

    scales = jnp.array([0.5, 1.0, 2.0])  # concrete, batched by the vmap below
    for structured in (True, False):
        grads = jax.jit(jax.vmap(jax.grad(roll), in_axes=(None, 0, None)),
                        static_argnums=2)(jnp.asarray(2.0), scales, structured)
        if structured:
            got = np.asarray(grads)
        else:
            want = np.asarray(grads)
    np.testing.assert_allclose(got, want, rtol=1e-11)
    assert np.all(np.abs(want) > 0)


def test_rosenbrock_step_takes_j_or_jacobian_of_not_both():
    from jglocal.rollout import rosenbrock2_step

    with pytest.raises(ValueError, match="J or jacobian_of"):
        rosenbrock2_step(lambda z: -z, jnp.ones(2), 0.1, J=-jnp.eye(2), jacobian_of=lambda z: -z)


def _kinematic_fields(theta):
    """A stiff field on ``x = [p (2), v (2), w]`` with ``dp/dt = v`` (the promise of
    ``kinematic=2``) whose other rows depend on ``p``, and a second one for ``W``'s Jacobian
    that keeps the promise too."""
    def field(x):
        p, v, w = x[:2], x[2:4], x[4]
        a = -theta[0] * jnp.sin(p) - 400.0 * v + theta[1] * w * p[::-1]
        return jnp.concatenate([v, a, (theta[2] * p[0] * v[1] - 60.0 * w)[None]])

    def for_jacobian(x):
        f = field(x)
        return f.at[2:].add(theta[0] * x[2:] ** 2)

    return field, for_jacobian


@pytest.mark.parametrize("dt", [1e-3, 5e-2])
def test_kinematic_rosenbrock_step_is_the_plain_step(dt):
    """``kinematic=m`` solves ``W`` by the Schur complement of its identity block (D14 "The
    pose block"): the same step as the full LU, to rounding, given ``J`` or through the
    structured path, on a stiff field where the step moves the state by O(1)."""
    from jglocal.rollout import rosenbrock2_step

    field, for_jacobian = _kinematic_fields(jnp.array([3.0, 0.5, 2.0]))
    x = jnp.array([0.4, -0.3, 0.8, -1.1, 0.6])

    @jax.jit  # one program, not op-by-op dispatch of four steps
    def steps(x):
        J = jax.jacfwd(for_jacobian)(x)
        return (rosenbrock2_step(field, x, dt, J=J),
                (rosenbrock2_step(field, x, dt, J=J, kinematic=2),
                 rosenbrock2_step(field, x, dt, jacobian_of=for_jacobian, kinematic=2)),
                rosenbrock2_step(field, x, dt, J=J, kinematic=1))

    plain, kinematic, wrong = steps(x)
    assert float(jnp.max(jnp.abs(plain - x))) > 1e-3
    for got in kinematic:
        np.testing.assert_allclose(np.asarray(got), np.asarray(plain), rtol=1e-13, atol=1e-14)
    # kinematic=1 keeps a weaker promise (dp0/dt = x[1]) that this field does not: the step is
    # then a different, wrong one, so the check above is not vacuous
    assert float(jnp.max(jnp.abs(wrong - plain))) > 1e-6


def test_kinematic_rosenbrock_gradient_matches_autodiff_of_the_plain_step():
    """The hand-written reverse rule with the pose block eliminated (its transposed solves go
    through the Schur complement too) against JAX's autodiff of the full-LU step, in the
    state, the step and the parameters, over 20 scanned steps."""
    from jglocal.rollout import rosenbrock2_step

    def roll(theta, x0, dt, structured):
        field, for_jacobian = _kinematic_fields(theta)

        def step(x, _):
            if structured:
                return rosenbrock2_step(field, x, dt, jacobian_of=for_jacobian,
                                        kinematic=2), None
            return rosenbrock2_step(field, x, dt, J=jax.jacfwd(for_jacobian)(x)), None

        x, _ = jax.lax.scan(step, x0, None, length=20)
        return jnp.sum(x * jnp.array([1.0, -2.0, 0.5, 3.0, -1.0]))

    args = (jnp.array([3.0, 0.5, 2.0]), jnp.array([0.4, -0.3, 0.8, -1.1, 0.6]),
            jnp.asarray(0.01))
    v_ref, g_ref = jax.value_and_grad(roll, argnums=(0, 1, 2))(*args, False)
    v, g = jax.jit(jax.value_and_grad(roll, argnums=(0, 1, 2)), static_argnums=3)(*args, True)
    assert float(v) == pytest.approx(float(v_ref), rel=1e-13)
    for a, b in zip(g, g_ref, strict=True):
        assert np.all(np.abs(np.asarray(b)) > 0)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)


def test_vehicle_field_keeps_the_kinematic_promise():
    """The closed loops step the plant with ``kinematic=vehicle.KINEMATIC``, which is the
    promise that the state's first rows are ``d pose/dt = twist``: the field's Jacobian rows
    are exactly ``[0, I, 0]`` at a moving, slipping state on a road with a patch."""
    from jglocal import friction, vehicle

    chassis = vehicle.default_vehicle()
    road = vehicle.uniform_road("dry_concrete", chassis)
    ice = friction.SURFACES["ice"]
    road = road._replace(patch=vehicle.Patch(x_start=0.0, x_end=1.0, coeffs=friction.Burckhardt(
        *(jnp.full(4, c) for c in ice))))
    x = vehicle.rolling_state(chassis, (0.2, 0.1, 0.4), (0.6, -0.3, 0.5))
    x = x + 0.05 * jnp.sin(jnp.arange(x.shape[0], dtype=float))
    J = np.asarray(jax.jit(jax.jacfwd(lambda z: vehicle.vehicle_field(
        z, jnp.array([1.0, -2.0, 3.0, 0.5]), chassis, road)))(x))
    m = vehicle.KINEMATIC
    want = np.zeros((m, x.shape[0]))
    want[:, m:2 * m] = np.eye(m)
    np.testing.assert_array_equal(J[:m], want)
    assert np.max(np.abs(J[m:, :m])) > 0  # the other rows do depend on the pose


def test_kinematic_step_with_half_the_state_kinematic():
    """``2 m = n`` (no state besides the positions and their rates): ``S`` is ``m x m`` and its
    first ``m`` columns are all of it; the step is still the full-LU one."""
    from jglocal.rollout import rosenbrock2_step

    def field(x):
        p, v = x[:2], x[2:]
        return jnp.concatenate([v, -3.0 * jnp.sin(p) - 400.0 * v + 0.5 * p[::-1] ** 2])

    x = jnp.array([0.4, -0.3, 0.8, -1.1])
    plain, kinematic = jax.jit(lambda z: (rosenbrock2_step(field, z, 0.02),
                                          rosenbrock2_step(field, z, 0.02, kinematic=2)))(x)
    assert float(jnp.max(jnp.abs(plain - x))) > 1e-3
    np.testing.assert_allclose(np.asarray(kinematic), np.asarray(plain), rtol=1e-13, atol=1e-14)


def test_kinematic_reverse_rule_is_the_gradient_of_its_own_step_when_the_promise_is_broken():
    """The solves never read ``J``'s first ``m`` rows, so the step is the W-method's with
    those rows ``[0, I, 0]``; the reverse rule differentiates that step even where
    ``jacobian_of``'s own first rows are something else (here they also depend on ``theta``
    and on the state): equal to JAX's autodiff of the same step with ``J`` passed."""
    from jglocal.rollout import rosenbrock2_step

    def roll(theta, x0, dt, structured):
        field, _ = _kinematic_fields(theta)

        def for_jacobian(x):  # the promise broken in rows 0, 1
            return field(x).at[:2].add(theta[0] * x[:2] ** 2 + theta[1] * x[4])

        def step(x, _):
            if structured:
                return rosenbrock2_step(field, x, dt, jacobian_of=for_jacobian,
                                        kinematic=2), None
            return rosenbrock2_step(field, x, dt, J=jax.jacfwd(for_jacobian)(x),
                                    kinematic=2), None

        x, _ = jax.lax.scan(step, x0, None, length=10)
        return jnp.sum(x * jnp.array([1.0, -2.0, 0.5, 3.0, -1.0]))

    args = (jnp.array([3.0, 0.5, 2.0]), jnp.array([0.4, -0.3, 0.8, -1.1, 0.6]),
            jnp.asarray(0.01))
    grad = jax.jit(jax.grad(roll, argnums=(0, 1, 2)), static_argnums=3)
    for a, b in zip(grad(*args, True), grad(*args, False), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("kinematic", [-1, 3, 1.0, True, "1"])
def test_rosenbrock_step_rejects_a_bad_kinematic_count(kinematic):
    from jglocal.rollout import rosenbrock2_step

    with pytest.raises(ValueError, match="kinematic"):
        rosenbrock2_step(lambda z: -z, jnp.ones(5), 0.1, kinematic=kinematic)


def test_rosenbrock_step_takes_a_numpy_integer_kinematic_count():
    from jglocal.rollout import rosenbrock2_step

    def field(z):
        return jnp.concatenate([z[2:], -z[:2] - 5 * z[2:]])

    x = jnp.array([0.3, -0.2, 0.5, 0.1])
    # one program for both steps (the count is checked when it traces), not op-by-op dispatch
    got, want = jax.jit(lambda z: (rosenbrock2_step(field, z, 0.1, kinematic=np.int64(2)),
                                   rosenbrock2_step(field, z, 0.1)))(x)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-14)


def test_factored_step_with_fresh_factors_is_the_step_and_with_stale_ones_second_order():
    """``rosenbrock2_factored_step`` on the factors of the state's own Jacobian is
    ``rosenbrock2_step`` (the same arithmetic); on factors frozen at the start of a run (a
    W-method, D14 "Frozen Jacobian") it still converges at second order: halving the step
    divides the end-point error by about 4 on a stiff nonlinear field with the pose block."""
    from jglocal.rollout import rosenbrock2_factored_step, rosenbrock2_factors, rosenbrock2_step

    field, for_jacobian = _kinematic_fields(jnp.array([3.0, 0.5, 2.0]))
    x0 = jnp.array([0.4, -0.3, 0.8, -1.1, 0.6])

    @partial(jax.jit, static_argnums=2)  # the step count traced: one program per flag
    def run(dt, steps, frozen):
        W = rosenbrock2_factors(jax.jacfwd(for_jacobian)(x0), dt, kinematic=2)

        def step(_, x):
            if frozen:
                return rosenbrock2_factored_step(field, x, dt, W, kinematic=2)
            return rosenbrock2_step(field, x, dt, jacobian_of=for_jacobian, kinematic=2)

        return jax.lax.fori_loop(0, steps, step, x0)

    # one step from x0: the frozen factors are the fresh ones
    np.testing.assert_allclose(np.asarray(run(0.05, 1, True)), np.asarray(run(0.05, 1, False)),
                               rtol=1e-14, atol=1e-15)
    # over T = 0.05 (dt * 400 <= 0.4: the asymptotic regime; over 0.5 s the stiff modes reduce
    # the observed order of the exact-Jacobian step as much: 1.25-1.7 there, and 1.1-1.7 frozen)
    T = 0.05
    exact = run(T / 20000, 20000, False)
    for frozen in (True, False):
        errors = [float(jnp.max(jnp.abs(run(T / n, n, frozen) - exact))) for n in (100, 200, 400)]
        orders = np.log2(np.asarray(errors[:-1]) / np.asarray(errors[1:]))
        assert errors[0] > 1e-6 and np.all((orders > 1.85) & (orders < 2.15)), (errors, orders)
    # the frozen factors are a different W: after many steps, not the exact-Jacobian path
    assert float(jnp.max(jnp.abs(run(0.01, 50, True) - run(0.01, 50, False)))) > 1e-8
