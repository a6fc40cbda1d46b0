"""Bad input (D11): every rejected input raises a ``ValueError`` that names
the quantity (and the wheel, 1-based), before any tracing where the values are concrete; inside
jit, where values cannot be inspected, the design reports a status flag instead."""

import re

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jglocal  # noqa: E402
from jglocal import friction, hlqr, params  # noqa: E402
from jglocal.hlqr import DesignStatus  # noqa: E402
from jglocal.linearize import linearize  # noqa: E402
from jglocal.riccati import CareError, CareStatus, solve_care  # noqa: E402

N = 4
_design = jax.jit(hlqr.design, static_argnames="check")
_design_from_linear = jax.jit(hlqr.design_from_linear)
_linearize = jax.jit(linearize)


def f64(tree):
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), tree)


@pytest.fixture
def plant():
    return jglocal.default_plant()


@pytest.fixture
def weights():
    return jglocal.paper_weights("fig4")


@pytest.fixture
def no_compute(monkeypatch):
    """Fail the test if `design` reaches the linearization: errors must come first."""

    def forbidden(*args, **kwargs):
        raise AssertionError("validation must fail before the design computes anything")

    monkeypatch.setattr(hlqr, "linearize", forbidden)


def with_tire(plant, **fields):
    return plant._replace(tire=plant.tire._replace(**{k: jnp.asarray(v) for k, v in
                                                      fields.items()}))


def with_op(plant, **fields):
    return plant._replace(op=plant.op._replace(**{k: jnp.asarray(v) for k, v in fields.items()}))


def set_entry(x, index, value):
    x = np.array(x, dtype=float)
    x[index] = value
    return x


# ---------------------------------------------------------------------------------- shapes
SHAPE_CASES = {
    "Q_433": (lambda p, w: (p, w._replace(Q=np.tile(np.eye(3), (N, 1, 1)))),
              r"weights\.Q must have shape \(4, 4, 4\), got \(4, 3, 3\)"),
    "R_422": (lambda p, w: (p, w._replace(R=np.tile(np.eye(2), (N, 1, 1)))),
              r"weights\.R must have shape \(4, 1, 1\), got \(4, 2, 2\)"),
    "R_flat": (lambda p, w: (p, w._replace(R=np.full((N,), 10.0))), r"weights\.R must have"),
    "r_g2_vector": (lambda p, w: (p, w._replace(r_g2=np.full((N,), 0.01))), r"weights\.r_g2"),
    "tau_4": (lambda p, w: (with_tire(p, tau=np.full((N,), 0.01)), w),
              r"tire\.tau must have shape \(4, 2\), got \(4,\)"),
    "S_t_32": (lambda p, w: (with_tire(p, S_t=np.full((3, 2), 900.0)), w),
               r"tire\.S_t must have shape \(4, 2\)"),
    "b_43": (lambda p, w: (with_tire(p, b=np.full((N, 3), 50.0)), w), r"tire\.b must have shape"),
    "K_33": (lambda p, w: (p._replace(K=jglocal.complete_graph(3)), w),
             r"^K must have shape \(4, 4\), got \(3, 3\)"),
    "Gamma_43": (lambda p, w: (p._replace(Gamma=np.ones((N, 3))), w), r"^Gamma must have shape"),
    "omega_dot_3": (lambda p, w: (with_op(p, omega_dot=np.zeros(3)), w), r"op\.omega_dot"),
    "phi_vector": (lambda p, w: (with_op(p, phi=np.zeros(2)), w), r"op\.phi must have shape"),
    "mass_vector": (lambda p, w: (p._replace(vehicle=p.vehicle._replace(m=np.ones(2))), w),
                    r"vehicle\.m must have shape"),
    "weights_for_4_plant_3": (lambda p, w: (jglocal.default_plant(num_wheels=3), w),
                              r"weights\.Q must have shape \(3, 4, 4\)"),
}


@pytest.mark.parametrize("case", list(SHAPE_CASES))
def test_wrong_shapes_name_the_quantity(plant, weights, no_compute, case):
    make, pattern = SHAPE_CASES[case]
    bad_plant, bad_weights = make(plant, weights)
    with pytest.raises(ValueError, match=pattern):
        hlqr.design(bad_plant, bad_weights)


@pytest.mark.parametrize("case", ["Q_433", "tau_4", "K_33"])
def test_wrong_shapes_raise_under_jit(plant, weights, case):
    """Shapes are static: the same ValueError is raised while tracing, not a status flag."""
    make, pattern = SHAPE_CASES[case]
    bad_plant, bad_weights = make(plant, weights)
    with pytest.raises(ValueError, match=pattern):
        _design(f64(bad_plant), f64(bad_weights), check=False)


# ------------------------------------------------------------------------- weight values
WEIGHT_CASES = {
    "Q3_nonsymmetric": (lambda w: w._replace(Q=set_entry(w.Q, (2, 0, 1), 5.0)),
                        r"weights\.Q\[2\] \(Q_3\) must be symmetric"),
    "Q2_indefinite": (lambda w: w._replace(Q=set_entry(w.Q, (1, 3, 3), -1e3)),
                      r"weights\.Q\[1\] \(Q_2\) must be positive semidefinite"),
    "Q1_nan": (lambda w: w._replace(Q=set_entry(w.Q, (0, 0, 0), np.nan)),
               r"weights\.Q\[0\] \(Q_1\) contains non-finite"),
    "R4_negative": (lambda w: w._replace(R=set_entry(w.R, (3, 0, 0), -1.0)),
                    r"weights\.R\[3\] \(R_4\) must be positive definite"),
    "R1_zero": (lambda w: w._replace(R=set_entry(w.R, (0, 0, 0), 0.0)),
                r"weights\.R\[0\] \(R_1\) must be positive definite"),
    "r_g1_negative": (lambda w: w._replace(r_g1=-0.01), r"weights\.r_g1 must be finite and >= 0"),
    "r_pg2_nan": (lambda w: w._replace(r_pg2=float("nan")), r"weights\.r_pg2 must be finite"),
    "r_pg1_inf": (lambda w: w._replace(r_pg1=float("inf")), r"weights\.r_pg1 must be finite"),
}


@pytest.mark.parametrize("case", list(WEIGHT_CASES))
def test_bad_weight_values_name_the_wheel(plant, weights, no_compute, case):
    make, pattern = WEIGHT_CASES[case]
    with pytest.raises(ValueError, match=pattern):
        hlqr.design(plant, make(weights))


def test_semidefinite_Q_is_accepted():
    """Q_i >= 0 (not > 0) is valid: a zero Q_i on an odd wheel passes validation."""
    weights = jglocal.paper_weights("fig4")
    params.check_weights(weights._replace(Q=set_entry(weights.Q, (0, slice(None), slice(None)),
                                                      0.0)), N)


# -------------------------------------------------------------------------- plant values
PLANT_CASES = {
    "tau_negative": (lambda p: with_tire(p, tau=set_entry(p.tire.tau, (1, 1), -0.01)),
                     r"tire\.tau of wheel 2, axis y must be > 0"),
    "tau_zero": (lambda p: with_tire(p, tau=set_entry(p.tire.tau, (3, 0), 0.0)),
                 r"tire\.tau of wheel 4, axis x must be > 0"),
    "tau_nan": (lambda p: with_tire(p, tau=set_entry(p.tire.tau, (0, 0), np.nan)),
                r"tire\.tau of wheel 1, axis x"),
    "S_t_nan": (lambda p: with_tire(p, S_t=set_entry(p.tire.S_t, (2, 0), np.nan)),
                r"plant\.tire\.S_t contains non-finite values at index \(2, 0\) \(wheel 3\)"),
    "b_inf": (lambda p: with_tire(p, b=set_entry(p.tire.b, (0, 1), np.inf)),
              r"plant\.tire\.b contains non-finite values at index \(0, 1\) \(wheel 1\)"),
    "mass_inf": (lambda p: p._replace(vehicle=p.vehicle._replace(m=np.inf)),
                 r"plant\.vehicle\.m contains non-finite"),
    "mass_zero": (lambda p: p._replace(vehicle=p.vehicle._replace(m=0.0)),
                  r"vehicle\.m must be > 0"),
    "I_w_negative": (lambda p: p._replace(vehicle=p.vehicle._replace(I_w=-0.005)),
                     r"vehicle\.I_w must be > 0"),
    "omega_nan": (lambda p: with_op(p, omega=set_entry(p.op.omega, 2, np.nan)),
                  r"plant\.op\.omega contains non-finite values at index \(2,\) \(wheel 3\)"),
    "Gamma_inf": (lambda p: p._replace(Gamma=set_entry(p.Gamma, (0, 1), np.inf)),
                  r"plant\.Gamma contains non-finite"),
    "omega2_zero": (lambda p: with_op(p, omega=set_entry(p.op.omega, 1, 0.0)),
                    r"op\.omega of wheel 2 is 0"),
    "omega4_zero": (lambda p: with_op(p, omega=set_entry(p.op.omega, 3, 0.0)),
                    r"op\.omega of wheel 4 is 0"),
    "phi_pi4": (lambda p: with_op(p, phi=np.pi / 4),
                r"op\.phi = 0\.785\d* is a singular heading for wheel 1"),
    "phi_minus_pi4": (lambda p: with_op(p, phi=-np.pi / 4),
                      r"op\.phi = -0\.785\d* is a singular heading for wheel 1"),
}


@pytest.mark.parametrize("case", list(PLANT_CASES))
def test_bad_plant_values_name_the_quantity(plant, weights, no_compute, case):
    make, pattern = PLANT_CASES[case]
    with pytest.raises(ValueError, match=pattern):
        hlqr.design(make(plant), weights)


def test_omega_zero_message_names_omega_and_wheel(plant):
    bad = with_op(plant, omega=set_entry(plant.op.omega, 2, 0.0))
    with pytest.raises(ValueError) as info:
        params.check_plant(bad)
    msg = str(info.value)
    assert "omega" in msg and "wheel 3" in msg


def test_default_plant_validates():
    with pytest.raises(ValueError, match=r"op\.omega of wheel 1 is 0"):
        jglocal.default_plant(omega=0.0)
    with pytest.raises(ValueError, match=r"tire\.tau of wheel 1, axis x must be > 0"):
        jglocal.default_plant(tau=(-0.01, 0.02))


def test_near_singular_heading_is_accepted(plant):
    """Only the singular headings themselves are refused (SINGULAR_TOL = 1e-6)."""
    params.check_plant(with_op(plant, phi=np.pi / 4 + 1e-3))
    params.check_plant(with_op(plant, phi=np.pi / 2 + 0.3))


# ------------------------------------------------------------- singular points inside jit
@pytest.mark.parametrize("op_fields", [
    dict(omega=np.array([20.0, 0.0, 20.0, 20.0])),
    dict(phi=np.pi / 4),
    dict(phi=3 * np.pi / 4),
], ids=["omega2_zero", "phi_pi4", "phi_3pi4"])
def test_singular_operating_point_flag_in_jit(plant, weights, op_fields):
    bad = f64(with_op(plant, **op_fields))
    lin = _linearize(bad)
    assert not bool(lin.op_ok)
    assert bool(_linearize(f64(plant)).op_ok)  # the same compiled function, a regular point
    d = _design_from_linear(lin, f64(weights), bad.K, bad.Gamma)
    status = int(d.diagnostics.status)
    assert status & DesignStatus.SINGULAR_OPERATING_POINT
    assert "SINGULAR_OPERATING_POINT" in DesignStatus.describe(status)
    d2 = _design(bad, f64(weights), check=False)  # the whole design under jit
    assert int(d2.diagnostics.status) & DesignStatus.SINGULAR_OPERATING_POINT


# -------------------------------------------------------------------- non-stabilizable
def past_peak_plant():
    """Symmetric tires (tau_x = tau_y, S_tx = S_ty) at phi = 0 make wheel 3's x and y
    sub-systems identical, so one mode is uncontrollable (D11); a negative stiffness
    (operating past the friction peak) makes that mode unstable: not stabilizable."""
    p = jglocal.symmetric_plant()
    return with_tire(p, S_t=set_entry(p.tire.S_t, (2, slice(None)), -300.0))


def test_past_peak_wheel_is_not_stabilizable():
    lin = _linearize(f64(past_peak_plant()))
    assert np.max(np.linalg.eigvals(np.asarray(lin.a[2])).real) > 0


def test_non_stabilizable_wheel_raises_care_error_eagerly(weights):
    with pytest.raises(CareError, match=r"local CARE of wheel 3 failed \(NOT_STABILIZING\)"):
        hlqr.design(past_peak_plant(), weights)
    assert issubclass(CareError, ValueError)


def test_non_stabilizable_wheel_status_in_jit(weights):
    d = _design(f64(past_peak_plant()), f64(weights), check=False)
    local = np.asarray(d.diagnostics.local_status)
    np.testing.assert_array_equal(local == CareStatus.OK, [True, True, False, True])
    assert int(d.diagnostics.status) & DesignStatus.LOCAL_CARE_FAILED
    assert not int(d.diagnostics.status) & DesignStatus.SINGULAR_OPERATING_POINT
    assert np.all(np.isnan(np.asarray(d.P_local[2])))  # a failed design cannot be used silently
    assert np.all(np.isfinite(np.asarray(d.P_local)[[0, 1, 3]]))


@pytest.fixture(scope="module")
def lin_no_input_wheel2():
    """Even wheel 2 is open-loop unstable (D11); removing its input (b_2 = 0)
    leaves no stabilizing solution of its local CARE."""
    plant = f64(jglocal.default_plant())
    lin = _linearize(plant)
    return plant, lin._replace(b=lin.b.at[1].set(0.0))


def test_zero_input_wheel_status_in_jit(lin_no_input_wheel2, weights):
    plant, lin = lin_no_input_wheel2
    d = _design_from_linear(lin, f64(weights), plant.K, plant.Gamma)
    local = np.asarray(d.diagnostics.local_status)
    assert local[1] != CareStatus.OK
    np.testing.assert_array_equal(local[[0, 2, 3]], CareStatus.OK)
    status = int(d.diagnostics.status)
    assert status & DesignStatus.LOCAL_CARE_FAILED
    assert "LOCAL_CARE_FAILED" in DesignStatus.describe(status)


def test_zero_input_wheel_solve_care_eager_raises(lin_no_input_wheel2, weights):
    _, lin = lin_no_input_wheel2
    with pytest.raises(CareError, match="no stabilizing solution"):
        solve_care(lin.a[1], lin.b[1], weights.Q[1], weights.R[1])


# ------------------------------------------------------------------ names and registries
def test_unknown_surface():
    for call in (lambda: friction.surface("glass"), lambda: jglocal.default_plant("glass")):
        with pytest.raises(ValueError) as info:
            call()
        msg = str(info.value)
        assert "'glass'" in msg
        for known in friction.SURFACES:  # the message lists every known surface
            assert known in msg


def test_unknown_paper_weights():
    with pytest.raises(ValueError, match=re.escape("unknown paper weights 'fig6'")) as info:
        jglocal.paper_weights("fig6")
    assert "fig4" in str(info.value) and "fig5" in str(info.value)


@pytest.mark.parametrize("adjacency, pattern", [
    (np.ones((4, 3)), r"adjacency must be a square"),
    (np.ones(4), r"adjacency must be a square"),
    (2 * np.ones((4, 4)), r"adjacency entries must be 0 or 1"),
])
def test_bad_adjacency(adjacency, pattern):
    with pytest.raises(ValueError, match=pattern):
        jglocal.information_structure(adjacency)
