"""The library tools the vehicle experiments are built from: trajectory time scaling and
padding, torque statistics, the step-size convergence check, and a belief per scenario in
``simulate_many`` (with its ahead-of-time compile). Each is checked against the hand-written
loop it replaced or a closed form.

Cost: three compilations of the closed loop (a single run, the same at half the step, and the
vmapped batch), shared by the tests through module fixtures."""

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np
import pytest

from jglocal import closed_loop as cl
from jglocal import params, runtime
from jglocal import trajectory as tr
from jglocal import vehicle as vh

DT = cl.DEFAULT_DT
SURFACES = ("dry_concrete", "ice", ("dry_concrete", "ice", "ice", "dry_concrete"))


# ---------------------------------------------------------------------------------- trajectory
#: jitted: one compilation per trajectory shape (run eagerly, every operation would compile on
#: its own and be dispatched at each call)
_reference_at = jax.jit(tr.reference_at)


def test_time_scaled_keeps_the_accelerations():
    traj = tr.maneuver("square")
    s = 0.3
    scaled = tr.time_scaled(traj, s)
    np.testing.assert_allclose(scaled.t, np.asarray(traj.t) * s, rtol=1e-15)
    np.testing.assert_allclose(scaled.pose, np.asarray(traj.pose) * s * s, rtol=1e-15)
    assert tr.duration(scaled) == pytest.approx(s * tr.duration(traj))
    for t in np.linspace(0.0, tr.duration(traj), 37):
        a, b = _reference_at(traj, t), _reference_at(scaled, s * t)
        np.testing.assert_allclose(b.pose, s * s * np.asarray(a.pose), atol=1e-12)
        np.testing.assert_allclose(b.vel, s * np.asarray(a.vel), atol=1e-12)
        np.testing.assert_allclose(b.acc, a.acc, atol=1e-9)  # the friction demand is kept
    assert tr.time_scaled(traj, 1.0) is traj
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="time scale"):
            tr.time_scaled(traj, bad)


def _pad_by_hand(traj, K):
    """The padding experiments/maneuvers.py used to write: hold waypoints 1 s apart."""
    t, pose = np.asarray(traj.t, float), np.asarray(traj.pose, float)
    extra = K - t.shape[0]
    return (np.concatenate([t, t[-1] + np.arange(1, extra + 1, dtype=float)]),
            np.concatenate([pose, np.repeat(pose[-1:], extra, axis=0)]))


def test_padded_and_with_hold_keep_the_reference():
    traj = tr.diagonal(distance=1.0, duration=2.0, hold=0.5)
    K = int(np.shape(traj.t)[0])
    padded = tr.padded(traj, K + 5)
    t_hand, pose_hand = _pad_by_hand(traj, K + 5)
    np.testing.assert_array_equal(padded.t, t_hand)
    np.testing.assert_array_equal(padded.pose, pose_hand)
    tr.check_trajectory(padded)
    assert tr.padded(traj, K) is traj
    with pytest.raises(ValueError, match="cannot pad"):
        tr.padded(traj, K - 1)
    held = tr.with_hold(traj, 1.5, waypoints=3)
    np.testing.assert_allclose(held.t[K:], tr.duration(traj) + np.array([0.5, 1.0, 1.5]))
    assert tr.duration(held) == pytest.approx(tr.duration(traj) + 1.5)
    for t in np.linspace(-0.5, tr.duration(padded) + 1.0, 53):  # before, during and after
        ref = _reference_at(traj, t)
        for other in (padded, held):
            got = _reference_at(other, t)
            for a, b in zip(got, ref, strict=True):
                np.testing.assert_allclose(a, b, atol=1e-15)
    for bad in ({"seconds": 0.0}, {"seconds": 1.0, "waypoints": 0}):
        with pytest.raises(ValueError):
            tr.with_hold(traj, **bad)


# ---------------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def setup():
    chassis = params.default_vehicle()
    roads = [vh.uniform_road(s, chassis) for s in SURFACES]
    nominal = vh.uniform_road("dry_concrete", chassis)
    beliefs = [vh.uniform_road(s, chassis) for s in ("wet_asphalt", "dry_concrete", "snow")]
    ctrl = cl.make_controller(params.vehicle_weights(), nominal)
    traj = tr.time_scaled(tr.maneuver("diagonal"), 0.2)  # 1 s, 500 steps; 0.07 g as in full
    return chassis, roads, beliefs, ctrl, traj


def _stack(roads):
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *roads)


@pytest.fixture(scope="module")
def hand_runs(setup):
    """The loop experiments/monte_carlo.py rebuilt: one simulate per (road, belief)."""
    chassis, roads, beliefs, ctrl, traj = setup
    return [jax.device_get(cl.simulate(vh.rest_state(), traj, chassis, road,
                                       ctrl._replace(belief=belief), dt=DT))
            for road, belief in zip(roads, beliefs, strict=True)]


def _signature(tree):
    return [(np.shape(x), jnp.result_type(x), bool(getattr(x, "weak_type", True)))
            for x in jax.tree_util.tree_leaves(tree)]


def test_make_controller_has_no_weakly_typed_leaves(setup, monkeypatch):
    """Python floats and arrays made from them (``jnp.full(shape, 10.0)``) are weakly typed:
    where another controller has a strong leaf they retrace the simulation and the design.
    The paper's Fig. 4 weights (Python-float r_g) and the tuner's kind (arrays) reach the
    compiled design with one signature and give controllers of one signature."""
    from jglocal import hlqr

    ctrl = setup[3]
    leaves = jax.tree_util.tree_leaves(ctrl)
    assert leaves and all(hasattr(leaf, "dtype") for leaf in leaves)
    assert not any(sig[2] for sig in _signature(ctrl))
    assert float(ctrl.weights.r_g1) == pytest.approx(0.01)
    seen, compiled = [], hlqr._design_jit
    monkeypatch.setattr(hlqr, "_design_jit", lambda *a: (seen.append(_signature(a)),
                                                          compiled(*a))[1])
    paper = params.paper_weights("fig4")
    assert isinstance(paper.r_g1, float)  # as users write them
    tuned = paper._replace(**{k: jnp.asarray(0.02, dtype=float) for k in ("r_g1", "r_g2", "r_pg1",
                                                                          "r_pg2")})
    controllers = [cl.make_controller(w, ctrl.belief) for w in (paper, tuned)]
    assert len(seen) == 2 and seen[0] == seen[1]
    assert _signature(controllers[0]) == _signature(controllers[1]) == _signature(ctrl)


def _has_ynn(compiled) -> bool:
    return "__ynn_fusion" in compiled.as_text()


def test_vehicle_programs_compile_without_ynnpack_fusions(setup):
    """closed_loop's simulations are compiled with ``COMPILER_OPTIONS`` (no YNNPACK fusions on
    CPU, docs/design.md#D14-no-ynn); the same function compiled with XLA's defaults has them,
    so the check can tell. The one-road simulation at ``hand_runs``' length: a scan's length
    does not change what it compiles, and that fixture then loads this program from the
    compile cache."""
    chassis, roads, _, ctrl, traj = setup
    args = (vh.rest_state(), traj, chassis, roads[0], ctrl, jnp.asarray(DT), 1,
            cl.num_steps_for(traj, DT), False, cl.DEFAULT_LIMITS)
    plain = jax.jit(cl.simulate_core, static_argnums=(6, 7, 8, 9))
    if runtime.jaxlib_release() < (0, 9):
        # Older XLA has no YNNPACK fusions to turn off, and would reject the option.
        assert cl.COMPILER_OPTIONS == {}
        assert not _has_ynn(plain.lower(*args).compile())
        return
    assert cl.COMPILER_OPTIONS == {"xla_cpu_experimental_ynn_fusion_type": ""}
    if jax.default_backend() != "cpu":
        pytest.skip("YNNPACK fusions are XLA CPU's")
    assert not _has_ynn(cl._simulate.lower(*args).compile())
    assert _has_ynn(plain.lower(*args).compile())


def test_the_batched_step_computes_the_command_once(setup, monkeypatch):
    """The upper layer's command is materialized once per step (docs/design.md#D14
    "The upper layer's command, computed once"): a conditional on the step time, which the
    scenarios' ``vmap`` does not batch, so it stays a conditional (batched, it would turn
    into a select and be fused again). Traced, not compiled: ``_many_batch`` as
    ``simulate_many`` runs it on 2 roads, once as it is and once with the helper made the
    identity (then no conditional is left: the count is the helper's)."""
    import functools

    from jglocal import _xla

    chassis, roads, _, ctrl, traj = setup
    args = (jnp.asarray(vh.rest_state()), traj, chassis, _stack(roads[:2]), None, ctrl,
            jnp.asarray(DT), 1, cl.num_steps_for(traj, DT), False, cl.DEFAULT_LIMITS, 1)

    def conds():
        fresh = functools.partial(cl._many_batch)  # its own trace, not the cached one
        return str(jax.make_jaxpr(fresh, static_argnums=range(7, 12))(*args)).count("cond[")

    assert conds() == 2  # each time step's sample and the final one
    monkeypatch.setattr(_xla, "materialize", lambda tree, unknown: tree)
    assert conds() == 0


def test_jaxlib_release_reads_the_numeric_part_of_a_version():
    """What ``COMPILER_OPTIONS`` is gated on (docs/design.md#D14-no-ynn)."""
    assert runtime.jaxlib_release("0.10.2") == (0, 10, 2)
    assert runtime.jaxlib_release("0.10.2.dev20260101") == (0, 10, 2)
    assert runtime.jaxlib_release("0.9.0rc1") == (0, 9, 0)
    assert runtime.jaxlib_release("0.8.3") < (0, 9) <= runtime.jaxlib_release("0.9.0")
    assert runtime.jaxlib_release() == runtime.jaxlib_release(jaxlib.__version__)


def test_strong_floats_keeps_the_trees_precision():
    tree = {"a": 0.5, "b": jnp.full((2,), 3.0), "c": jnp.ones(2, jnp.float32), "n": 3}
    out = params.strong_floats(tree)
    assert [jnp.result_type(out[k]) for k in "abc"] == [jnp.float32] * 3  # promotes like + does
    assert not any(out[k].weak_type for k in "abc") and out["n"] == 3
    strong = {"x": jnp.ones(2)}
    assert params.strong_floats(strong) is strong  # nothing weak: the tree itself
    wide = params.strong_floats((0.5, jnp.full((2,), 3.0)))
    assert [(x.dtype, x.weak_type) for x in wide] == [(jnp.float64, False)] * 2
    np.testing.assert_array_equal(wide[1], [3.0, 3.0])


def test_simulate_many_gives_each_scenario_its_belief(setup, hand_runs):
    chassis, roads, beliefs, ctrl, traj = setup
    compiled = []

    def listener(event, seconds, **kw):
        if event == "/jax/core/compile/backend_compile_duration" and "_many" in str(
                kw.get("fun_name", "")):
            compiled.append(seconds)

    jax.monitoring.register_event_duration_secs_listener(listener)
    # jax 0.7 (the oldest supported, docs/design.md#D22) has the unregistering function under
    # a private name only.
    unregister = getattr(jax.monitoring, "unregister_event_duration_listener", None) or \
        jax._src.monitoring._unregister_event_duration_listener_by_callback
    try:
        batch, belief_batch = _stack(roads), _stack(beliefs)
        kwargs = {"dt": DT, "chunk_size": 2}  # 3 scenarios: the last chunk is padded
        seconds = cl.compile_many(vh.rest_state(), traj, chassis, batch, ctrl,
                                  beliefs=belief_batch, **kwargs)
        assert seconds > 0 and len(compiled) == 1  # compile_many compiled ...
        metrics, status = cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl,
                                           beliefs=belief_batch, **kwargs)
        # ... and simulate_many reused it, also with other beliefs of the same shapes
        same, _ = cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl,
                                   belief_is_road=True, **kwargs)
        assert len(compiled) == 1
    finally:
        unregister(listener)
    for b, run in enumerate(hand_runs):
        expect = cl.run_metrics(run)
        for name in cl.RunMetrics._fields:
            np.testing.assert_allclose(getattr(metrics, name)[b], getattr(expect, name),
                                       rtol=1e-9, atol=1e-15, err_msg=name)
        assert status[b] == int(run.status) == 0
    # belief_is_road is beliefs=roads: on ice a dry belief asks for more than the road gives
    assert same.peak_slip[1] != pytest.approx(metrics.peak_slip[1], rel=1e-6)
    assert same.peak_slip[1] < metrics.peak_slip[1]


def test_simulate_many_rejects_bad_beliefs(setup):
    chassis, roads, beliefs, ctrl, traj = setup
    batch = _stack(roads)
    with pytest.raises(ValueError, match="not both"):
        cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl, beliefs=batch,
                         belief_is_road=True)
    with pytest.raises(ValueError, match="batch size"):
        cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl,
                         beliefs=_stack(beliefs[:2]))
    bad = _stack(beliefs)._replace(F_N=np.full((3, 4), np.nan))
    with pytest.raises(ValueError, match="beliefs"):
        cl.simulate_many(vh.rest_state(), traj, chassis, batch, ctrl, beliefs=bad)


def _torque_stats_by_hand(run, torque_limit):
    """The numpy loop experiments/maneuvers.py used to compute."""
    T = np.asarray(run.torque)
    duration = float(run.t[-1] - run.t[0])
    band = 0.05 * torque_limit
    signs = np.where(T > band, 1, np.where(T < -band, -1, 0))
    reversals = [np.count_nonzero(np.diff(col[col != 0])) for col in signs.T]
    return {"peak_torque": float(np.max(np.abs(T))),
            "rms_torque": float(np.sqrt(np.mean(T ** 2))),
            "saturation_fraction": float(np.mean(np.abs(T) >= 0.999 * torque_limit)),
            "torque_reversals_per_s": float(np.mean(reversals) / duration)}


def _fake_run(torque, dt=0.01):
    n = torque.shape[0]
    return cl.VehicleRun(t=np.arange(n) * dt, x=None, ref=None, torque=torque, slip=None,
                         F_ref=None, slip_ref=None, status=0)


def test_torque_stats_match_the_hand_written_loop(hand_runs):
    rng = np.random.default_rng(0)
    cases = [_fake_run(rng.uniform(-7.0, 7.0, (200, 4)).clip(-6.0, 6.0)),
             _fake_run(rng.normal(0.0, 0.2, (50, 4))),  # mostly inside the +/-5 % band
             *hand_runs]
    for run in cases:
        got = cl.torque_stats(run, 6.0)._asdict()
        for k, v in _torque_stats_by_hand(run, 6.0).items():
            assert float(got[k]) == pytest.approx(v, rel=1e-12, abs=1e-15), k
    m = cl.run_metrics(hand_runs[0])
    s = cl.torque_stats(hand_runs[0])
    assert float(s.peak_torque) == float(m.peak_torque)
    assert float(s.rms_torque) == float(m.rms_torque)


def test_torque_stats_closed_form_and_vmap():
    # wheel 1: bang-bang at the limit, sign every 5 samples; wheel 2: zero; wheel 3 crosses
    # zero through the band (+3, +0.1, -3: one reversal); wheel 4 flickers inside the band
    k = np.arange(100)
    T = np.zeros((100, 4))
    T[:, 0] = np.where((k // 5) % 2 == 0, 6.0, -6.0)
    T[:, 2] = np.where(k < 40, 3.0, np.where(k < 60, 0.1, -3.0))
    T[:, 3] = 0.2 * np.where(k % 2 == 0, 1.0, -1.0)
    run = _fake_run(T, dt=0.01)  # 0.99 s
    s = cl.torque_stats(run, 6.0)
    assert float(s.saturation_fraction) == pytest.approx(0.25)
    assert float(s.torque_reversals_per_s) == pytest.approx((19 + 0 + 1 + 0) / 4 / 0.99)
    assert float(s.peak_torque) == 6.0
    batch = _fake_run(np.stack([T, -T, 0.5 * T, 0.02 * T]))._replace(
        t=np.stack([run.t] * 4), status=np.zeros(4, int))
    vm = jax.vmap(lambda r: cl.torque_stats(r, 6.0))(batch)
    # at half size wheel 1 leaves the limit but still reverses; at 2 % all is inside the band
    np.testing.assert_allclose(vm.torque_reversals_per_s, [20 / 4 / 0.99] * 3 + [0.0])
    np.testing.assert_allclose(vm.saturation_fraction, [0.25, 0.25, 0.0, 0.0])
    np.testing.assert_allclose(vm.peak_torque, [6.0, 6.0, 3.0, 0.12])
    # a [N] limit: wheel 4 (0.2 N m against 0.1) is always at it, and reverses every sample
    per_wheel = cl.torque_stats(run, jnp.asarray([6.0, 6.0, 6.0, 0.1]))
    assert float(per_wheel.saturation_fraction) == pytest.approx((100 + 100) / 400)
    assert float(per_wheel.torque_reversals_per_s) == pytest.approx((19 + 1 + 99) / 4 / 0.99)


def test_step_convergence_matches_the_hand_written_check(setup, hand_runs):
    chassis, roads, beliefs, ctrl, traj = setup
    ctrls = {"a": ctrl._replace(belief=beliefs[0]), "b": ctrl._replace(belief=beliefs[1])}
    road = roads[0]
    dts = [DT, DT / 2]
    rows, finest = cl.step_convergence(vh.rest_state(), traj, chassis, road,
                                       {"a": ctrls["a"]}, dts)
    rows_b, _ = cl.step_convergence(
        vh.rest_state(), traj, chassis, road, ctrls, dts,
        measure=lambda run: {"final_X": float(run.x[-1, 0]),
                             "max_abs_yaw": float(np.max(np.abs(run.x[:, 2])))},
        keys=("final_X",), rtol=0.0, atol=0.0)
    assert [(r["controller"], r["dt"]) for r in rows] == [("a", DT), ("a", DT / 2)]
    # the coarse row is the run the hand loop made at DT; the fine one a run at DT / 2
    coarse = cl.run_metrics(hand_runs[0])
    fine_run = cl.simulate(vh.rest_state(), traj, chassis, road, ctrls["a"], dt=DT / 2)
    np.testing.assert_array_equal(finest["a"].x, fine_run.x)
    for row, m in zip(rows, (coarse, cl.run_metrics(fine_run)), strict=True):
        for name in cl.RunMetrics._fields:
            assert row[name] == pytest.approx(float(getattr(m, name)), rel=1e-12), name
    a, b = rows[0]["rms_path_error"], rows[1]["rms_path_error"]
    assert all(r["converged"] is (abs(a - b) <= 0.1 * b + 1e-4) for r in rows)
    assert rows[0]["converged"]  # the vehicle weights are resolved at 2 ms (D13)
    # zero tolerance: two different steps never agree to the last bit
    assert [r["controller"] for r in rows_b] == ["a", "a", "b", "b"]
    assert set(rows_b[0]) == {"controller", "dt", "final_X", "max_abs_yaw", "converged"}
    assert not any(r["converged"] for r in rows_b)
    with pytest.raises(ValueError, match="decreasing"):
        cl.step_convergence(vh.rest_state(), traj, chassis, road, ctrls, [DT / 2, DT])
    with pytest.raises(KeyError, match="nope"):
        cl.step_convergence(vh.rest_state(), traj, chassis, road, {"a": ctrls["a"]}, dts,
                            keys=("nope",))
