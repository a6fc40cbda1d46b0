"""Tests for jglocal.metrics (docs/design.md#D9): parity with python-control, closed forms,
invariance, batching, surrogate convergence, gradients and edge cases.

Compilation dominates the run time on CPU (~0.3-1 s per function and shape, ~2.5 s for a
gradient), so most tests call two module-level jitted entry points, reuse a few grid sizes and
batch several responses into one call (time axis first, signals along the trailing axis).
"""

import jax

jax.config.update("jax_enable_x64", True)

import control  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from jglocal.metrics import StepInfo, soft_step_info, step_info  # noqa: E402

FIELDS = StepInfo._fields

# Input checks run before tracing, so the ValueError tests call the plain functions.
exact = jax.jit(step_info, static_argnames=("rise_limits", "interpolate"))
soft = jax.jit(soft_step_info, static_argnames=("rise_limits",))


# ----------------------------------------------------------------------------- closed forms
def first_order(t, tau, xp=np):
    """Unit step response of 1 / (tau s + 1)."""
    return 1.0 - xp.exp(-t / tau)


def second_order(t, zeta, wn=1.0, xp=np):
    """Unit step response of wn^2 / (s^2 + 2 zeta wn s + wn^2); ``xp=jnp`` needs zeta < 1."""
    if xp is jnp or zeta < 1.0:
        root = xp.sqrt(1.0 - zeta**2)
        decay = xp.exp(-zeta * wn * t)
        return 1.0 - decay * (xp.cos(wn * root * t) + zeta / root * xp.sin(wn * root * t))
    if zeta == 1.0:
        return 1.0 - np.exp(-wn * t) * (1.0 + wn * t)
    r = wn * np.sqrt(zeta**2 - 1.0)
    s1, s2 = -zeta * wn + r, -zeta * wn - r
    return 1.0 + (s2 * np.exp(s1 * t) - s1 * np.exp(s2 * t)) / (s1 - s2)


def python_control(t, y, yfinal=None):
    """control.step_info on time-series data as a StepInfo of floats; None if it raises."""
    try:
        with np.errstate(divide="ignore", invalid="ignore"):  # its |y / 0 - 1| on zero steps
            d = control.step_info(y, T=t, yfinal=yfinal)
    except IndexError:  # a rise limit never reached: python-control has no answer
        return None
    return StepInfo(d["RiseTime"], d["Overshoot"], d["SettlingTime"], d["Peak"], d["PeakTime"])


def grid(kind, horizon, n, seed=0):
    """Time grids on [0, horizon]: uniform, stretched (denser early) and random (fixed seed)."""
    if kind == "uniform":
        return np.linspace(0.0, horizon, n)
    if kind == "stretched":
        return horizon * np.linspace(0.0, 1.0, n) ** 1.5
    steps = np.random.default_rng(seed).uniform(0.2, 1.8, n - 1)
    return np.concatenate([[0.0], np.cumsum(steps)]) * horizon / steps.sum()


def column(info, j):
    return StepInfo(*(np.asarray(f)[j] for f in info))


def assert_parity(ours, ref):
    # Sample-based times and the peak are copies of samples (t[0] = 0): exact equality.
    for name in ("rise_time", "settling_time", "peak", "peak_time"):
        np.testing.assert_array_equal(np.asarray(getattr(ours, name)), getattr(ref, name), name)
    # Overshoot is arithmetic on samples in a different order: rtol 1e-12.
    np.testing.assert_allclose(ours.overshoot, ref.overshoot, rtol=1e-12, atol=1e-12)


# ------------------------------------------------------------------- 1. python-control parity
TAUS = (0.1, 0.7, 3.0, 4.5)  # horizon 12: from 120 tau (settled) to 2.7 tau (unsettled)
ZETAS = (0.1, 0.3, 0.5, 0.707, 1.0, 1.5)
WNS = (1.3, 5.0)


def parity_batch(t):
    """[T, 16] responses: first order for TAUS, then second order for ZETAS x WNS."""
    cols = [first_order(t, tau) for tau in TAUS]
    cols += [second_order(t, zeta, wn) for zeta in ZETAS for wn in WNS]
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("kind", ["uniform", "stretched", "random"])
@pytest.mark.parametrize("n", [60, 1001])
@pytest.mark.parametrize("yfinal", [None, 1.0])
def test_parity_first_and_second_order(kind, n, yfinal):
    t = grid(kind, 12.0, n, seed=n)
    y = parity_batch(t)
    y_final = None if yfinal is None else np.full(y.shape[1], yfinal)
    ours = exact(t, y, 0.0, y_final, interpolate=False)
    nan_settling = 0
    for j in range(y.shape[1]):
        ref = python_control(t, y[:, j], yfinal)
        assert_parity(column(ours, j), ref)
        nan_settling += np.isnan(ref.settling_time)
    if yfinal is not None:  # the NaN rule is exercised: some records end outside the band
        assert nan_settling > 0


@pytest.mark.parametrize("num", [[1.0], [-1.0, 1.0], [-10.0, 1.0]])
def test_parity_on_control_step_response(num):
    # [-10, 1]: the undershoot (to ~ -3.4) is larger than the final value, and python-control's
    # Peak = max |y| is that undershoot; the parity mode reports the same.
    t, y = control.step_response(control.tf(num, [1.0, 2.0, 1.0]), np.linspace(0.0, 12.0, 1001))
    ref = python_control(t, y)
    assert_parity(exact(t, y, 0.0, None, interpolate=False), ref)
    if num == [-10.0, 1.0]:
        assert ref.peak > 3.0 and ref.peak_time < 2.0
        # interpolate=True takes the peak in the step's direction instead (D9, StepInfo doc).
        np.testing.assert_allclose(exact(t, y, 0.0, None).peak, y[-1], rtol=1e-15)


@settings(max_examples=60, deadline=None, database=None)
@given(seed=st.integers(0, 2**31 - 1), yfinal=st.sampled_from([None, 0.0, 1.0, -0.5]))
# Records where a sample sits on the band edge up to the last bit: compiled without the
# barriers of step_info, XLA's reciprocal and FMA rewrites put it inside the band (D9).
@example(seed=1363, yfinal=None)
@example(seed=1661, yfinal=0.0)
def test_parity_random_records(seed, yfinal):
    # Random walks with a drift of either sign on random grids, rounded to 0.1 so that samples
    # hit levels and band edges exactly and peaks repeat: the tie and edge rules matter here.
    rng = np.random.default_rng(seed)
    n = 60
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.01, 1.0, n - 1))])
    y = rng.choice([-1.0, 1.0]) * np.linspace(0.0, 1.0, n) + np.cumsum(rng.normal(0, 0.2, n))
    y = np.round(y, 1)
    ref = python_control(t, y, yfinal)
    ours = exact(t, y, 0.0, yfinal, interpolate=False)
    if ref is None:
        assert np.isnan(ours.rise_time)
        return
    if (yfinal or y[-1]) == 0.0:
        # Zero step: python-control returns rise time 0, overshoot 0 and a settling time from
        # |y / 0 - 1| >= eps; the metrics do not exist and we return NaN (step_info doc).
        assert np.isnan(ours.rise_time) and np.isnan(ours.overshoot)
        assert np.isnan(ours.settling_time)
        np.testing.assert_array_equal([ours.peak, ours.peak_time], [ref.peak, ref.peak_time])
        return
    assert_parity(ours, ref)


def test_parity_yfinal_zero_falls_back_to_last_sample():
    # python-control's `if yfinal:` treats yfinal = 0 as "not given": it uses y[-1].
    t = np.linspace(0.0, 12.0, 1001)
    y = 0.8 * second_order(t, 0.4)
    ref = python_control(t, y, yfinal=0.0)
    assert ref.overshoot > 20.0  # relative to y[-1] = 0.8, not to 0
    assert_parity(exact(t, y, 0.0, 0.0, interpolate=False), ref)
    assert_parity(exact(t, y, 0.0, None, interpolate=False), ref)
    # The interpolated mode takes y_final = y0 literally: a zero step has no metrics.
    zero = exact(t, y, 0.0, 0.0)
    assert np.isnan(zero.rise_time) and np.isnan(zero.overshoot) and np.isnan(zero.settling_time)


# ---------------------------------------------------------------- 2. interpolated closed forms
@pytest.mark.parametrize("tau", [0.5, 2.0])
def test_interpolated_first_order_closed_form(tau):
    errors = []
    for n in (1001, 10001):
        t = np.linspace(0.0, 10.0 * tau, n)
        dt = 10.0 / (n - 1)  # in units of tau
        info = exact(t, first_order(t, tau), 0.0, 1.0)
        rise_err = abs(float(info.rise_time) - tau * np.log(9.0))
        settle_err = abs(float(info.settling_time) - tau * np.log(50.0))
        # Linear interpolation of a smooth crossing: O(dt^2) (sample-based would be O(dt)).
        assert rise_err < tau * dt**2 and settle_err < tau * dt**2, (dt, rise_err, settle_err)
        assert float(info.overshoot) == 0.0
        errors.append(max(rise_err, settle_err))
    assert errors[1] < errors[0] / 50.0  # ~ (10x finer)^2


@pytest.mark.parametrize("zeta", [0.2, 0.5])
def test_interpolated_second_order_overshoot(zeta):
    expected = 100.0 * np.exp(-zeta * np.pi / np.sqrt(1.0 - zeta**2))
    peak_time = np.pi / np.sqrt(1.0 - zeta**2)
    errors = []
    for n in (1001, 10001):
        t = np.linspace(0.0, 10.0, n)
        dt = 10.0 / (n - 1)
        info = exact(t, second_order(t, zeta), 0.0, 1.0)
        err = abs(float(info.overshoot) - expected)
        # Sampled smooth maximum: error <= |y''| dt^2 / 8 < dt^2 in y, i.e. 100 dt^2 percent.
        assert err < 100.0 * dt**2, (dt, err)
        assert abs(float(info.peak_time) - peak_time) <= dt / 2 + 1e-12
        np.testing.assert_allclose(info.peak, 1.0 + float(info.overshoot) / 100.0, rtol=1e-14)
        errors.append(err)
    assert errors[1] < errors[0]


def test_interpolated_beats_sample_based_on_a_coarse_grid():
    t = np.linspace(0.0, 10.0, 60)
    y = first_order(t, 1.0)
    info_i = exact(t, y, 0.0, 1.0)
    info_s = exact(t, y, 0.0, 1.0, interpolate=False)
    for name, value in (("rise_time", np.log(9.0)), ("settling_time", np.log(50.0))):
        err_i = abs(float(getattr(info_i, name)) - value)
        err_s = abs(float(getattr(info_s, name)) - value)
        assert err_i < 0.2 * err_s, (name, err_i, err_s)


# ------------------------------------------------------------------ 3. negative steps, y0 != 0
# (a, y0) for y = y0 + a s(t): the normalized s itself, then a in {-3, 2, -0.5}, y0 in {0, 5, -1}.
AFFINE = [(1.0, 0.0), (-3.0, 0.0), (-3.0, 5.0), (2.0, 0.0), (2.0, 5.0), (-0.5, -1.0)]


@pytest.mark.parametrize("final", ["given", "last_sample"])
def test_affine_invariance(final):
    # [T, 3, 2] like the batching test below (one compiled function for both).
    t = grid("random", 12.0, 1001, seed=3)
    s = second_order(t, 0.3)
    a = np.array([p[0] for p in AFFINE]).reshape(3, 2)
    y0 = np.array([p[1] for p in AFFINE]).reshape(3, 2)
    y = y0 + a * s[:, None, None]
    if final == "given":
        infos = [exact(t, y, y0, y0 + a, interpolate=mode) for mode in (True, False)]
        surrogate = soft(t, y, y0, y0 + a, temperature=1e-2)
        for name in FIELDS:
            field = np.asarray(getattr(surrogate, name))
            scale = np.abs(a) if name == "peak" else 1.0
            np.testing.assert_allclose(field, scale * field[0, 0], rtol=1e-9, err_msg=name)
    else:  # y_final = y[-1] = y0 + a s[-1]
        infos = [exact(t, y, y0, None)]
    for info in infos:
        for name in ("rise_time", "settling_time", "peak_time", "overshoot"):
            # Normalization rounds at ~1e-16; no sample of this grid sits that close to a level.
            field = np.asarray(getattr(info, name))
            np.testing.assert_allclose(field, field[0, 0], rtol=1e-10, err_msg=name)
        np.testing.assert_allclose(info.peak, np.abs(a) * info.peak[0, 0], rtol=1e-12)


# ------------------------------------------------------------------------------- 4. batching
def _batch():
    t = grid("stretched", 12.0, 1001)
    zetas = np.array([[0.1, 0.3], [0.6, 1.0], [1.5, 0.45]])
    amps = np.array([[1.0, -2.0], [0.5, 3.0], [-1.0, 1.5]])
    y0 = np.array([[0.0, 1.0], [-2.0, 0.0], [4.0, 0.5]])
    y = np.stack(
        [
            np.stack([y0[i, j] + amps[i, j] * second_order(t, zetas[i, j]) for j in range(2)], -1)
            for i in range(3)
        ],
        axis=1,
    )  # [T, 3, 2]
    return t, y, y0, y0 + amps


@pytest.mark.parametrize(
    "fn",
    [
        lambda *a: exact(*a),
        lambda *a: exact(*a, interpolate=False),
        lambda *a: soft(*a, temperature=3e-3),
    ],
    ids=["interpolated", "parity", "soft"],
)
def test_batched_matches_loop_and_vmap(fn):
    t, y, y0, y_final = _batch()
    batched = fn(t, y, y0, y_final)
    # vmap over the flattened signal axis: one signal [T] per call.
    mapped = jax.vmap(fn, in_axes=(None, 1, 0, 0))(
        t, y.reshape(len(t), 6), y0.reshape(6), y_final.reshape(6)
    )
    loop = [
        [fn(t, y[:, i, j], float(y0[i, j]), float(y_final[i, j])) for j in range(2)]
        for i in range(3)
    ]
    for name in FIELDS:
        expected = np.array([[getattr(loop[i][j], name) for j in range(2)] for i in range(3)])
        assert np.asarray(getattr(batched, name)).shape == (3, 2)
        # Same elementwise arithmetic either way; 1e-12 leaves room for XLA fusion.
        np.testing.assert_allclose(getattr(batched, name), expected, rtol=1e-12, err_msg=name)
        np.testing.assert_allclose(
            np.asarray(getattr(mapped, name)).reshape(3, 2), expected, rtol=1e-12, err_msg=name
        )


def test_vmap_over_time_grids():
    # t traced too (the strictly-increasing check runs only on concrete t).
    ts = np.stack([np.linspace(0.0, 10.0, 1001), grid("random", 10.0, 1001, seed=7)])
    ys = first_order(ts, 1.0)
    mapped = jax.vmap(lambda ti, yi: exact(ti, yi, 0.0, 1.0))(ts, ys)
    for k in range(2):
        expected = exact(ts[k], ys[k], 0.0, 1.0)
        np.testing.assert_allclose(mapped.rise_time[k], expected.rise_time, rtol=1e-14)
        np.testing.assert_allclose(mapped.settling_time[k], expected.settling_time, rtol=1e-14)


# --------------------------------------------------------------- 5. surrogates converge (k->0)
TEMPERATURES = (1e-1, 1e-2, 1e-3, 1e-4)

CONVERGENCE_CASES = {
    # name: (t, y, settling_threshold, {field: tolerance at k = 1e-4})
    "monotone": (
        np.linspace(0.0, 10.0, 2001),
        lambda t: first_order(t, 1.0),
        0.02,
        # The peak time of a monotone approach is ill-conditioned (z stays within k of its max
        # for seconds), so it is checked on the other two cases only.
        {"rise_time": 1e-4, "overshoot": 1e-2, "settling_time": 1e-2, "peak": 1e-4},
    ),
    "overshooting": (
        np.linspace(0.0, 20.0, 2001),
        lambda t: second_order(t, 0.3),
        0.02,
        # peak_time: within one sample (dt = 1e-2) of the sampled argmax.
        dict(rise_time=1e-4, overshoot=1e-2, settling_time=3e-2, peak=1e-4, peak_time=1e-2),
    ),
    "oscillating": (
        # zeta = 0.05: ~25 crests before settling. The band is 2.1 % so that the last crest
        # outside and the first crest inside both clear its edge by > 1e-3. (With 2 % the
        # first crest inside is 4e-4 from the edge: the per-sample survival product over its
        # ~50 samples then needs k well below 1e-4 to resolve it.)
        np.linspace(0.0, 150.0, 15001),
        lambda t: second_order(t, 0.05),
        0.021,
        dict(rise_time=1e-4, overshoot=1e-2, settling_time=1e-2, peak=1e-4, peak_time=1e-2),
    ),
}


@pytest.mark.parametrize("case", list(CONVERGENCE_CASES))
def test_surrogates_converge_to_interpolated(case):
    t, response, threshold, tolerances = CONVERGENCE_CASES[case]
    y = response(t)
    reference = exact(t, y, 0.0, 1.0, settling_threshold=threshold)
    errors = {name: [] for name in tolerances}
    for k in TEMPERATURES:
        info = soft(t, y, 0.0, 1.0, temperature=k, settling_threshold=threshold)
        for name in tolerances:
            errors[name].append(abs(float(getattr(info, name)) - float(getattr(reference, name))))
    for name, tol in tolerances.items():
        err = errors[name]
        assert err[-1] < tol, (name, err)
        assert err[-1] < err[0], (name, err)
        # Errors fall with k (a plateau is allowed once below the tolerance).
        assert all(b <= a or b < tol for a, b in zip(err, err[1:], strict=False)), (name, err)


def test_soft_peak_and_overshoot_formulas():
    # The peak/overshoot construction, written out on a two-sample record.
    t = np.array([0.0, 1.0])
    y = np.array([1.3, 1.0])
    k = 0.05
    info = soft(t, y, 0.0, 1.0, temperature=k)
    w = np.exp(y / k) / np.exp(y / k).sum()
    peak_z = (w * y).sum()
    np.testing.assert_allclose(info.peak, peak_z, rtol=1e-14)
    expected_overshoot = 100 * k * np.log1p(np.exp((peak_z - 1) / k))
    np.testing.assert_allclose(info.overshoot, expected_overshoot, rtol=1e-14)
    np.testing.assert_allclose(info.peak_time, (w * t).sum(), rtol=1e-14)


# ------------------------------------------------------------------------------ 6. gradients
T_GRAD = np.linspace(0.0, 20.0, 2001)


@jax.jit
def grad_records_metrics(p, k):
    """Soft metrics [5 fields, 4 records] of records driven by p = [tau, zeta, wn, slope, c].

    Records: first order (tau); second order (zeta, wn); a ramp that is exactly flat before
    t = 2 and after it reaches 1 (slope), so z_{n+1} == z_n on most intervals; and a constant
    record c (z == 1 everywhere). y_final = y[-1]: gradients flow through the normalization.
    """
    tau, zeta, wn, slope, c = p
    t = T_GRAD
    ramp = jnp.where(t < 2.0, 0.0, jnp.minimum(slope * (t - 2.0), 1.0))
    y = jnp.stack(
        [
            first_order(t, tau, xp=jnp),
            second_order(t, zeta, wn, xp=jnp),
            ramp,
            c * jnp.ones_like(t),
        ],
        axis=-1,
    )
    return jnp.stack(soft(t, y, temperature=k))


grad_records_jacobian = jax.jit(jax.jacrev(grad_records_metrics))


def test_first_reach_rule_matches_autodiff_of_its_own_formula():
    # The soft first-reach sum carries hand-written derivatives (D9); JAX's autodiff of the
    # same formula (_reach_pieces, no custom rule) is the oracle, in all five inputs, in
    # reverse and forward mode, on records with flat stretches (den == 0), ratios beyond the
    # clip, levels crossed and never reached.
    from jglocal.metrics import _reach, _reach_pieces

    rng = np.random.default_rng(7)
    T = 40
    dt = rng.uniform(0.01, 0.2, T - 1)
    c = np.concatenate([dt[:1], dt]) / dt.min()
    w = np.cumsum(rng.normal(0.04, 0.05, (T, 3)), axis=0)
    w[10:15, 1] = w[10, 1]  # flat: den == 0
    w[:, 2] = np.linspace(0.0, 0.2, T)  # never reaches the level
    args = tuple(jnp.asarray(a) for a in (w, c, dt, 0.5, 0.03))
    plain = jax.jit(lambda *a: _reach_pieces(*a)[0])
    # Both compiled: eager op-by-op evaluation rounds r * r + k * k without XLA's fused FMA.
    np.testing.assert_array_equal(jax.jit(_reach)(*args), plain(*args))
    ones = jnp.ones(3)
    for i in range(5):
        ours = jax.jit(jax.grad(lambda *a: ones @ _reach(*a), argnums=i))(*args)
        ref = jax.jit(jax.grad(lambda *a: ones @ plain(*a), argnums=i))(*args)
        np.testing.assert_allclose(ours, ref, rtol=1e-10, atol=1e-12 * np.abs(ref).max())
        assert np.abs(ref).max() > 0  # every input moves the value here
        tangent = [jnp.zeros_like(a) for a in args]
        tangent[i] = jnp.ones_like(args[i])
        fwd = jax.jvp(_reach, args, tuple(tangent))[1]
        fwd_ref = jax.jvp(plain, args, tuple(tangent))[1]
        np.testing.assert_allclose(fwd, fwd_ref, rtol=1e-10, atol=1e-12 * np.abs(fwd_ref).max())


@pytest.mark.parametrize("k", [1e-2, 1e-3])
def test_surrogate_gradients_match_finite_differences(k):
    p = np.array([1.3, 0.3, 1.2, 0.47, 2.0])
    jac = np.asarray(grad_records_jacobian(p, k))  # [5 fields, 4 records, 5 params]
    assert np.all(np.isfinite(jac))
    # Central differences, h = 1e-5: truncation ~1e-10 and roundoff ~1e-16 / 1e-5 (float64).
    h = 1e-5
    fd = np.stack(
        [
            (grad_records_metrics(p + h * e, k) - grad_records_metrics(p - h * e, k)) / (2 * h)
            for e in np.eye(len(p))
        ],
        axis=-1,
    )
    np.testing.assert_allclose(jac, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())
    # Each record depends only on its own parameters.
    owner = np.array([[1, 0, 0, 0, 0], [0, 1, 1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]])
    assert np.all(jac[:, owner == 0] == 0.0)
    # The flat ramp rises through 10 %..90 % in 0.8 / slope: d/d slope = -0.8 / slope^2. The
    # surrogate's derivative is close to it when k spans a few samples' worth of z (here
    # slope dt = 4.7e-3 per sample) or is far below that (k = 1e-4 gives 3e-6 relative); at
    # k ~ slope dt it follows the sampling staircase (k = 1e-3: 23 % off).
    if k == 1e-2:
        np.testing.assert_allclose(jac[0, 2, 3], -0.8 / p[3] ** 2, rtol=1e-2)
    # Constant record: only the peak (= c) moves with c.
    np.testing.assert_allclose(jac[:, 3, 4], [0.0, 0.0, 0.0, 1.0, 0.0], atol=1e-9)


# ----------------------------------------------------------------------------- 7. edge cases
def test_never_reaching_upper_limit_gives_nan_rise():
    t = np.linspace(0.0, 10.0, 60)
    y = 0.5 * first_order(t, 1.0)  # reaches 50 % of y_final = 1 only
    with pytest.raises(IndexError):  # python-control's behaviour, for the record
        control.step_info(y, T=t, yfinal=1.0)
    for interpolate in (True, False):
        info = exact(t, y, 0.0, 1.0, interpolate=interpolate)
        assert np.isnan(info.rise_time)
        assert np.isnan(info.settling_time)  # ends outside the band
        assert float(info.overshoot) == 0.0
    # The surrogate saturates at the end of the record instead of returning NaN.
    surrogate = soft(t, y, 0.0, 1.0, temperature=1e-3)
    assert np.isfinite(surrogate.rise_time)
    np.testing.assert_allclose(surrogate.settling_time, t[-1], rtol=1e-9)


def test_never_leaving_band_settles_at_t0():
    t = np.linspace(1.0, 3.0, 60)  # t[0] != 0: times are measured from t[0]
    y = 1.0 + 0.01 * np.sin(t)
    for interpolate in (True, False):
        info = exact(t, y, 0.0, 1.0, interpolate=interpolate)
        assert float(info.settling_time) == 0.0
        assert float(info.rise_time) == 0.0  # both levels reached at the first sample
        assert abs(float(info.peak_time) - (np.pi / 2 - 1.0)) <= (t[1] - t[0]) / 2


@pytest.mark.parametrize(
    "t, y, match",
    [
        (np.zeros((3, 2)), np.zeros(3), "^t must be 1-D"),
        (np.arange(3.0), np.zeros(4), "^y must be"),
        (np.arange(3.0), np.float64(1.0), "^y must be"),
        (np.arange(1.0), np.zeros(1), "at least 2"),
        (np.array([0.0, 2.0, 1.0]), np.zeros(3), "^t must be strictly increasing"),
    ],
)
def test_shape_errors_name_the_argument(t, y, match):
    with pytest.raises(ValueError, match=match):
        step_info(t, y)
    with pytest.raises(ValueError, match=match):
        soft_step_info(t, y, temperature=1e-2)


def test_bad_y0_y_final_and_temperature():
    t, y = np.arange(5.0), np.zeros((5, 3))
    with pytest.raises(ValueError, match="^y0"):
        step_info(t, y, y0=np.zeros(2))
    with pytest.raises(ValueError, match="^y_final"):
        step_info(t, y, y_final=np.zeros((2, 3)))
    with pytest.raises(ValueError, match="^temperature"):
        soft_step_info(t, y, y_final=1.0, temperature=0.0)
