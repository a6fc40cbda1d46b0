"""The exported discrete-time lower layer (docs/design.md#D16): the schedule's gains are the
design's, it interpolates and clamps as documented, the sampled-loop check means what it says,
and numpy, C and the JAX controller give the same torques on a nonlinear closed-loop run."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import jglocal
import jglocal_rt
from jglocal import closed_loop, export, linearize, params, trajectory, vehicle
from jglocal.hlqr import design

SPEEDS = (10.0, 20.0, 40.0)


@pytest.fixture(scope="module")
def plant():
    return jglocal.default_plant()


@pytest.fixture(scope="module")
def schedule(plant):
    """The paper's Fig. 5 weights at 50 kHz over 10, 20, 40 rad/s."""
    return export.export_schedule(plant, jglocal.paper_weights("fig5"), control_rate_hz=50e3,
                                  wheel_speeds=SPEEDS, torque_limit=6.0, info={"case": "test"})


def at_speed(plant, w):
    # float64 like the export's own design points (a Python float fill is weakly typed: the
    # design and the linearization would compile once more for it)
    return plant._replace(op=plant.op._replace(omega=jnp.full((4,), w, dtype=float)))


def design_model(plant, w):
    lin = linearize.linearize(at_speed(plant, w))
    return np.asarray(lin.A_net), np.asarray(lin.B)


def test_schedule_gains_are_the_design_at_each_wheel_speed(plant, schedule):
    assert schedule.gains.shape == (3, 4, 16)
    for k, w in enumerate(SPEEDS):
        F = np.asarray(design(at_speed(plant, w), jglocal.paper_weights("fig5")).F)
        np.testing.assert_array_equal(schedule.gains[k], F)
    # the gains do depend strongly on the wheel speed (why there is a schedule at all)
    assert np.max(np.abs(schedule.gains[0] - schedule.gains[2])) > 0.3 * np.max(
        np.abs(schedule.gains[1]))


def test_gain_interpolates_between_wheel_speeds_and_holds_outside(schedule):
    g = schedule.gains
    K, flags = schedule.gain(15.0)
    np.testing.assert_allclose(K, 0.5 * (g[0] + g[1]), rtol=1e-14)
    assert flags == 0
    K, flags = schedule.gain(20.0)
    np.testing.assert_array_equal(K, g[1])
    K, flags = schedule.gain(35.0)
    np.testing.assert_allclose(K, 0.25 * g[1] + 0.75 * g[2], rtol=1e-14)
    K, flags = schedule.gain(2.0)
    np.testing.assert_array_equal(K, g[0])
    assert flags == jglocal_rt.BELOW
    K, flags = schedule.gain(400.0)
    np.testing.assert_array_equal(K, g[2])
    assert flags == jglocal_rt.ABOVE
    with pytest.raises(ValueError, match="sigma"):
        schedule.gain(float("nan"))


def test_interpolated_gain_is_close_to_the_design_between_nodes(plant, schedule):
    """Linear interpolation is an approximation: between 10 and 20 rad/s it is within 15 % of
    the design made there (measured 6 %), and the loop under it is stable."""
    K, _ = schedule.gain(14.0)
    exact = np.asarray(design(at_speed(plant, 14.0), jglocal.paper_weights("fig5")).F)
    assert np.max(np.abs(K - exact)) < 0.15 * np.max(np.abs(exact))
    A, B = design_model(plant, 14.0)
    assert export.spectral_radius(A, B, K, schedule.control_rate_hz) < 1.0


def test_sampled_loop_is_stable_where_the_export_says_and_the_export_refuses_below(plant,
                                                                                   schedule):
    for k, w in enumerate(SPEEDS):
        A, B = design_model(plant, w)
        Phi = export.sampled_loop(A, B, schedule.gains[k], schedule.period_s)
        rho = np.max(np.abs(np.linalg.eigvals(Phi)))
        assert rho == pytest.approx(schedule.spectral_radius[k], rel=1e-12) and rho < 1
        # a trajectory of the sampled loop decays: 0.5 s of steps from a unit error
        x = np.linalg.matrix_power(Phi, int(0.5 * schedule.control_rate_hz)) @ np.ones(16)
        assert np.linalg.norm(x) < 1e-3 * 4
        # just below the lowest stable rate the sampled loop grows
        low = schedule.min_stable_rate_hz[k]
        assert low < schedule.control_rate_hz
        Phi_slow = export.sampled_loop(A, B, schedule.gains[k], 1.0 / (0.97 * low))
        assert np.max(np.abs(np.linalg.eigvals(Phi_slow))) > 1.0
        x = np.ones(16)
        for _ in range(2000):
            x = Phi_slow @ x
        assert 1e3 < np.linalg.norm(x) < np.inf
    with pytest.raises(export.ExportError, match=r"control_rate_hz = 1000\b.*unstable.*"
                       r"wheel speed 10 rad/s.*lowest stable rate"):
        export.export_schedule(plant, jglocal.paper_weights("fig5"), control_rate_hz=1000,
                               wheel_speeds=SPEEDS, torque_limit=6.0)


@pytest.mark.parametrize("kwargs, match", [
    ({"control_rate_hz": 0.0}, "control_rate_hz"),
    ({"control_rate_hz": float("nan")}, "control_rate_hz"),
    ({"wheel_speeds": [20.0, 10.0]}, "strictly increasing"),
    ({"wheel_speeds": [0.0, 10.0]}, "positive"),
    ({"torque_limit": -1.0}, "torque_limit"),
])
def test_bad_export_arguments_name_the_quantity(plant, kwargs, match):
    args = {"control_rate_hz": 50e3, "wheel_speeds": SPEEDS, "torque_limit": 6.0, **kwargs}
    with pytest.raises(ValueError, match=match):
        export.export_schedule(plant, jglocal.paper_weights("fig5"), **args)


def test_json_and_npz_round_trip_exactly(schedule, tmp_path):
    d = json.loads(json.dumps(schedule.to_dict()))
    assert d["state_order"] == ["F_x [N]", "F_y [N]", "lambda_x [-]", "lambda_y [-]"]
    assert "u = T [N m]" in d["conventions"] and d["units"]["wheel_speeds"] == "rad/s"
    back = jglocal_rt.GainSchedule.from_dict(d)
    schedule.save_npz(tmp_path / "c.npz")
    (tmp_path / "gains.json").write_text(json.dumps({"controller": d, "tuned_weights": {}}))
    for other in (back, jglocal_rt.load(tmp_path / "c.npz"), jglocal_rt.load(tmp_path /
                                                                              "gains.json")):
        np.testing.assert_array_equal(other.gains, schedule.gains)
        np.testing.assert_array_equal(other.wheel_speeds, schedule.wheel_speeds)
        assert other.control_rate_hz == schedule.control_rate_hz
        assert other.feedforward_gain == schedule.feedforward_gain
        assert other.info == {"case": "test"}
    (tmp_path / "refused.json").write_text(json.dumps({"controller": {"error": "unstable"}}))
    with pytest.raises(ValueError, match="refused: unstable"):
        jglocal_rt.load(tmp_path / "refused.json")


def test_the_evaluator_needs_no_jax(schedule, tmp_path):
    path = tmp_path / "c.npz"
    schedule.save_npz(path)
    code = (
        "import sys; sys.modules['jax'] = None; sys.modules['jaxlib'] = None\n"
        "import jglocal_rt\n"
        f"s = jglocal_rt.load({str(path)!r})\n"
        "T, flags = s.torque([100.0] * 4, [0.04] * 4, [120.0] * 4, [0.05] * 4, [15.0] * 4)\n"
        "assert 'jglocal' not in sys.modules\n"
        "print(repr(T.tolist()), flags)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True).stdout.split()
    T, flags = schedule.torque([100.0] * 4, [0.04] * 4, [120.0] * 4, [0.05] * 4, [15.0] * 4)
    assert json.loads(" ".join(out[:-1])) == T.tolist() and int(out[-1]) == flags


# ------------------------------------------------------------- closed loop: JAX = numpy = C
@pytest.fixture(scope="module")
def closed_loop_run():
    """The nonlinear closed loop (diagonal maneuver on dry concrete) under the JAX controller
    with the vehicle weights, designed at 20 rad/s, and the same design exported at 2 kHz over
    that one wheel speed (so the exported gain is the JAX controller's everywhere)."""
    body = params.default_vehicle()
    road = vehicle.uniform_road(["dry_concrete"] * 4, body)
    weights = jglocal.vehicle_weights()
    ctrl = closed_loop.make_controller(weights, belief=road)
    # The whole maneuver (the default number of steps: the closed loop that other test files
    # compile, not one more compilation of it), of which the samples of its first 400 steps
    # are checked (a step does not depend on the steps after it).
    run = closed_loop.simulate(vehicle.rest_state(), trajectory.maneuver("diagonal"), body,
                               road, ctrl)
    sched = export.export_schedule(jglocal.default_plant(), weights, control_rate_hz=2000.0,
                                   wheel_speeds=[20.0], torque_limit=float(ctrl.torque_limit))
    assert int(run.status) == 0
    N = 4
    first = slice(0, 401)
    x = np.asarray(run.x)[first]
    samples = np.concatenate([x[:, 6 + N:], np.asarray(run.slip)[first],
                              np.asarray(run.F_ref)[first], np.asarray(run.slip_ref)[first],
                              x[:, 6:6 + N]], axis=1)  # [T, 5N]
    return sched, samples, np.asarray(run.torque)[first]


def test_numpy_evaluator_gives_the_jax_controllers_torques(closed_loop_run):
    sched, samples, torque = closed_loop_run
    assert np.max(np.abs(torque)) > 0.05  # the run does drive the wheels
    T = np.array([sched.torque(*np.split(row, 5))[0] for row in samples])
    np.testing.assert_allclose(T, torque, rtol=1e-10, atol=1e-10)


def test_the_exported_controller_closes_the_nonlinear_loop_like_the_jax_one():
    """The sampled-data loop the export describes, on the nonlinear plant at 10 kHz: every
    period the upper layer's command, then the torque from the numpy evaluator (loop A) or
    from the JAX lower layer (loop B), held while a Rosenbrock step integrates the plant. The
    two loops' torques and paths agree to rounding over 0.25 s. (At 2 kHz, from rest, the
    same loop chatters between the torque limits, and rounding differences then grow: the
    plant's slip responds about 20 times faster at standstill than at the 20 rad/s the gain
    was designed and checked for; docs/design.md#D16.)"""
    import jax

    from jglocal.lower import feedforward, torque_command, wheel_coordinates
    from jglocal.rollout import rosenbrock2_step
    from jglocal.trajectory import reference_at
    from jglocal.upper import upper_layer

    weights = jglocal.vehicle_weights()
    sched = export.export_schedule(jglocal.default_plant(), weights, control_rate_hz=10e3,
                                   wheel_speeds=[20.0], torque_limit=6.0)
    body = params.default_vehicle()
    road = vehicle.uniform_road(["dry_concrete"] * 4, body)
    ctrl = closed_loop.make_controller(weights, belief=road)
    traj = trajectory.maneuver("diagonal")
    h = sched.period_s
    N = 4

    @jax.jit
    def command(x, t):
        cmd = upper_layer(x, reference_at(traj, t), ctrl.tracking, body, ctrl.belief)
        return cmd.F_ref, cmd.slip_ref, vehicle.outputs(x, body, road).slip

    @jax.jit
    def jax_torque(x, F_ref, slip_ref, slip):
        xw = wheel_coordinates(x[6 + N:], slip, 0.0, body.alpha)
        xr = wheel_coordinates(F_ref, slip_ref, 0.0, body.alpha)
        return torque_command(ctrl.gain, xw, xr, feedforward(F_ref, body.r, body.alpha),
                              ctrl.torque_limit)

    @jax.jit
    def plant_step(x, T):
        return rosenbrock2_step(lambda z: vehicle.vehicle_field(z, T, body, road), x, h)

    paths, torques = [], []
    for use_numpy in (True, False):
        # the state is kept as a numpy array between the jitted calls: sliced as a JAX array,
        # every slice would be an eager operation of its own (5,000 of them)
        x = np.asarray(vehicle.rest_state())
        Ts, xs = [], []
        for k in range(int(0.25 / h)):
            F_ref, slip_ref, slip = command(x, k * h)
            if use_numpy:
                T, _ = sched.torque(x[6 + N:], np.asarray(slip), np.asarray(F_ref),
                                    np.asarray(slip_ref), x[6:6 + N])
            else:
                T = np.asarray(jax_torque(x, F_ref, slip_ref, slip))
            x = np.asarray(plant_step(x, T))
            Ts.append(T)
            xs.append(x)
        torques.append(np.array(Ts))
        paths.append(np.array(xs))
    assert np.all(np.isfinite(paths[0])) and np.max(np.abs(torques[0])) > 0.05
    np.testing.assert_allclose(torques[0], torques[1], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(paths[0], paths[1], rtol=1e-9, atol=1e-12)
    assert np.hypot(*paths[0][-1, :2]) > 1e-3  # the vehicle moved


DRIVER = r"""
#include <stdio.h>
#include "controller.h"
int main(void) {
    double v[5 * JGLOCAL_N_WHEELS], T[JGLOCAL_N_WHEELS];
    for (;;) {
        int i, flags;
        for (i = 0; i < 5 * JGLOCAL_N_WHEELS; ++i)
            if (scanf("%lf", &v[i]) != 1) return 0;
        flags = jglocal_torque(v, v + JGLOCAL_N_WHEELS, v + 2 * JGLOCAL_N_WHEELS,
                               v + 3 * JGLOCAL_N_WHEELS, v + 4 * JGLOCAL_N_WHEELS, T);
        for (i = 0; i < JGLOCAL_N_WHEELS; ++i) printf("%.17g ", T[i]);
        printf("%d\n", flags);
    }
}
"""


@pytest.mark.skipif(shutil.which("cc") is None, reason="no C compiler (cc) on this machine")
@pytest.mark.parametrize("which", ["closed loop", "schedule"])
def test_c_header_compiles_and_gives_the_numpy_torques(which, closed_loop_run, schedule,
                                                      tmp_path):
    """The header compiles on its own with ``cc -std=c99 -Wall -c`` (no warning), and its
    reference function reproduces the numpy evaluator: on the closed-loop samples (one wheel
    speed) and on random inputs across the three-speed schedule (interpolation, both clamps,
    saturation)."""
    if which == "closed loop":
        sched, samples, _ = closed_loop_run
    else:
        sched = schedule
        rng = np.random.default_rng(0)
        n = 200
        samples = np.concatenate([rng.uniform(-300, 300, (n, 4)), rng.uniform(-0.2, 0.2, (n, 4)),
                                  rng.uniform(-300, 300, (n, 4)), rng.uniform(-0.2, 0.2, (n, 4)),
                                  rng.uniform(-60, 60, (n, 4))], axis=1)
    export.write_c_header(sched, tmp_path / "controller.h")
    res = subprocess.run(["cc", "-std=c99", "-Wall", "-Wextra", "-pedantic", "-c", "-x", "c",
                          "controller.h", "-o", "controller.o"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    (tmp_path / "driver.c").write_text(DRIVER)
    subprocess.run(["cc", "-std=c99", "-Wall", "-O2", "driver.c", "-o", "driver", "-lm"],
                   cwd=tmp_path, check=True, timeout=120)
    text = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in samples)
    out = subprocess.run([str(tmp_path / "driver")], input=text, capture_output=True, text=True,
                         timeout=60, check=True).stdout.splitlines()
    got = np.array([[float(v) for v in line.split()] for line in out])
    want = [sched.torque(*np.split(row, 5)) for row in samples]
    np.testing.assert_allclose(got[:, :4], np.array([w[0] for w in want]), rtol=1e-12,
                               atol=1e-9)
    np.testing.assert_array_equal(got[:, 4].astype(int), [w[1] for w in want])
    if which == "schedule":  # every branch was exercised
        flags = {w[1] for w in want}
        assert {f & 3 for f in flags} == {0, jglocal_rt.BELOW, jglocal_rt.ABOVE}
        assert any(f & jglocal_rt.SATURATED for f in flags)


def test_evaluator_rejects_bad_inputs(schedule):
    good = [[1.0] * 4] * 5
    for k, name in enumerate(("F", "slip", "F_ref", "slip_ref", "omega")):
        bad = list(good)
        bad[k] = [1.0] * 3
        with pytest.raises(ValueError, match=rf"^{name} must have shape \(4,\)"):
            schedule.torque(*bad)
        bad[k] = [1.0, 1.0, float("nan"), 1.0]
        with pytest.raises(ValueError, match=rf"^{name} contains non-finite"):
            schedule.torque(*bad)
    with pytest.raises(ValueError, match="strictly increasing"):
        jglocal_rt.GainSchedule(**{**schedule.__dict__,
                                   "wheel_speeds": np.array([20.0, 10.0, 40.0])})
    with pytest.raises(ValueError, match="gains must have shape"):
        jglocal_rt.GainSchedule(**{**schedule.__dict__, "gains": schedule.gains[:, :, :8]})
    assert Path(jglocal_rt.__file__).read_text().count("import jax") == 0
