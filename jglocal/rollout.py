"""Closed-loop rollouts: ``lax.scan`` over time, time axis first.

* Linear time-invariant closed loops (the linearized network in error coordinates, D7) are
  simulated by exact discretization, ``e_{k+1} = expm(A_cl dt) e_k``: exact at any step, so the
  step only sets the sampling of the response, not its accuracy (poles reach 1e4-1e5 rad/s at
  the paper's weights, D8).
* Stiff nonlinear fields (the vehicle plant under high-gain wheel control, :mod:`jglocal.vehicle`)
  use :func:`rosenbrock2_step`, a linearly implicit, L-stable second-order method.
* Nonlinear or time-varying fields (eq. 4 with scheduling variables that move) use a
  fixed-step classical Runge-Kutta 4 integrator. RK4 is stable for ``|lambda| dt < 2.78`` on
  real poles: choose ``dt`` below ``2.5 / |fastest pole|``; :func:`rk4_stable_step` says so.

Batch with ``jax.vmap`` over scenarios; jit at the caller's boundary.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
from jax import Array

from jglocal import _lu
from jglocal.params import OperatingPoint, Plant
from jglocal.wheel import network_field

__all__ = [
    "discretize",
    "segment_maps",
    "rollout_linear",
    "rollout_segments",
    "rk4_step",
    "rollout_rk4",
    "rk4_stable_step",
    "simulate_network",
    "rosenbrock2_step",
    "rosenbrock2_factors",
    "rosenbrock2_factored_step",
]


def discretize(A: Array, dt: float | Array) -> Array:
    """Exact zero-input discretization ``Phi = expm(A dt)`` (Pade with scaling and squaring)."""
    return jsl.expm(A * dt)


def rollout_linear(Phi: Array, x0: Array, num_steps: int) -> Array:
    """``x_{k+1} = Phi x_k``; returns ``X: [num_steps + 1, n]`` (``X[0] = x0``)."""

    def step(x, _):
        x_next = Phi @ x
        return x_next, x_next

    _, X = jax.lax.scan(step, x0, None, length=num_steps)
    return jnp.concatenate([x0[None], X], axis=0)


#: Largest step ratio that :func:`segment_maps` takes as a matrix power (D13).
MAX_POWER = 64


def _integer_ratio(dt: float, dt_prev: float) -> int | None:
    """``dt / dt_prev`` when both are static and it is an integer in ``[1, MAX_POWER]`` (to
    1e-9), else None."""
    if not all(isinstance(v, int | float) for v in (dt, dt_prev)):
        return None  # traced or array steps: no static ratio
    ratio = float(dt) / float(dt_prev)
    m = round(ratio)
    return m if 1 <= m <= MAX_POWER and abs(ratio - m) <= 1e-9 * ratio else None


def segment_maps(A: Array, segments) -> list[Array]:
    """The one-step maps ``expm(A dt)`` of a segmented grid ``((dt, steps), ...)`` (static
    steps). A segment whose step is an integer multiple ``m <= MAX_POWER`` of an earlier
    one's reuses that map: ``expm(A m dt) = expm(A dt)^m``, a matrix power by repeated
    squaring (at most ``2 log2 m`` products) instead of a second scaling-and-squaring
    exponential, which under ``vmap`` evaluates all of its Pade degrees and 16 masked squarings
    (D13). Exact in exact arithmetic; in float64 as accurate as a fresh ``expm``
    (tests/test_rollout.py)."""
    maps: list[Array] = []
    for k, (dt, _) in enumerate(segments):
        for dt_prev, Phi_prev in zip((d for d, _ in segments[:k]), maps, strict=True):
            m = _integer_ratio(dt, dt_prev)
            if m is not None:
                maps.append(Phi_prev if m == 1 else jnp.linalg.matrix_power(Phi_prev, m))
                break
        else:
            maps.append(discretize(A, dt))
    return maps


def rollout_segments(A: Array, x0: Array, segments) -> Array:
    """``x' = A x`` exactly discretized on a segmented grid ``((dt, steps), ...)``: each
    segment's ``expm(A dt)`` (:func:`segment_maps`) iterated ``steps`` times from where the
    last one ended. Returns ``X: [1 + sum(steps), n]`` (``X[0] = x0``), the samples of
    ``regulation.time_grid``."""
    pieces, x = [x0[None]], x0
    for Phi, (_, steps) in zip(segment_maps(A, segments), segments, strict=True):
        X = rollout_linear(Phi, x, steps)
        pieces.append(X[1:])
        x = X[-1]
    return jnp.concatenate(pieces, axis=0)


def rk4_step(field: Callable[[Array, Array], Array], t: Array, x: Array, dt: Array) -> Array:
    """One classical Runge-Kutta step of ``dx/dt = field(t, x)`` (any pytree-free array ``x``)."""
    k1 = field(t, x)
    k2 = field(t + 0.5 * dt, x + 0.5 * dt * k1)
    k3 = field(t + 0.5 * dt, x + 0.5 * dt * k2)
    k4 = field(t + dt, x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rollout_rk4(field: Callable[[Array, Array], Array], x0: Array, t: Array) -> Array:
    """Integrate ``dx/dt = field(t, x)`` on the grid ``t: [T]`` by RK4.

    Returns ``X: [T, *x0.shape]`` with ``X[0] = x0``. The grid may be non-uniform.
    """

    def step(x, t_pair):
        t0, t1 = t_pair
        x_next = rk4_step(field, t0, x, t1 - t0)
        return x_next, x_next

    _, X = jax.lax.scan(step, x0, (t[:-1], t[1:]))
    return jnp.concatenate([x0[None], X], axis=0)


def rk4_stable_step(A: Array, safety: float = 0.9) -> Array:
    """Largest RK4 step that keeps ``dt lambda`` inside RK4's stability region for the
    linear(ized) field ``A``, conservatively ``safety * 2.5 / max |eig(A)|`` (uses a
    non-symmetric eigendecomposition: call it outside hot paths)."""
    return safety * 2.5 / jnp.max(jnp.abs(jnp.linalg.eigvals(A)))


def simulate_network(
    plant: Plant,
    F: Array,
    x_ref: Array,
    t: Array,
    *,
    x0: Array | None = None,
    u_ff: Array | None = None,
    schedule: Callable[[Array], OperatingPoint] | None = None,
) -> tuple[Array, Array]:
    """Closed loop of the eq. (4) network (not its linearization), ``u = u_ff + F (x - x_ref)``.

    Args:
      plant: parameters; ``plant.op`` is the operating point unless ``schedule`` is given.
      F: ``[N, 4N]`` state-feedback gain (e.g. ``design.F``).
      x_ref: ``[N, 4]`` reference state; t: ``[T]`` time grid (s).
      x0: ``[N, 4]`` initial state (default zeros); u_ff: ``[N]`` feedforward torque (default 0).
      schedule: ``t -> OperatingPoint``: time-varying scheduling variables (omega_i(t), phi(t),
        ...), so the coefficients of eq. (4) move during the run.

    Returns:
      ``(X: [T, N, 4], U: [T, N])``. Integrated by RK4 (see :func:`rk4_stable_step`).
    """
    N = x_ref.shape[0]
    x0 = jnp.zeros_like(x_ref) if x0 is None else x0
    u_ff = jnp.zeros((N,), x_ref.dtype) if u_ff is None else u_ff

    def control(x):
        return u_ff + F @ (x - x_ref).reshape(-1)

    def field(time, x):
        p = plant if schedule is None else plant._replace(op=schedule(time))
        return network_field(x, control(x)[:, None], p)

    X = rollout_rk4(field, x0, t)
    U = jax.vmap(control)(X)
    return X, U


#: The two-stage Rosenbrock method's ``gamma = 1 + 1/sqrt(2)``: L-stable, second order.
ROSENBROCK_GAMMA = 1.0 + 1.0 / math.sqrt(2.0)  # a Python float: exact in float64


def rosenbrock2_step(field: Callable[[Array], Array], x: Array, dt: Array,
                     J: Array | None = None, *,
                     jacobian_of: Callable[[Array], Array] | None = None,
                     kinematic: int = 0) -> Array:
    """One step of the two-stage Rosenbrock method (known as ROS2 in the numerical literature;
    nothing to do with the Robot Operating System) for ``dx/dt = field(x)``.

    ``W = I - gamma dt J``, ``k1 = W^{-1} field(x)``, ``k2 = W^{-1} (field(x + dt k1) - 2 k1)``,
    ``x+ = x + dt (3 k1 + k2) / 2`` with ``gamma = 1 + 1/sqrt(2)`` (Verwer, Spee, Blom and
    Hundsdorfer, SIAM J. Sci. Comput. 20, 1999). It is L-stable, so modes far faster than
    ``1/dt`` (tire-slip loops under high-gain control) are damped rather than amplified, and it
    is second order for any ``J`` (a W-method: expanding the two stages, the ``J`` terms cancel
    to ``O(dt^3)`` in ``x+``). ``J`` is the Jacobian ``jacfwd(jacobian_of)(x)`` of
    ``jacobian_of`` (default ``field``), or the matrix ``J`` when given (not both).
    One LU factorization and two solves per step, no Newton iteration:
    cost is fixed, so it scans and vmaps. Time-varying inputs are held over the step by the
    caller (zero-order hold). ``dt`` is taken in ``x``'s dtype.

    Differentiable in ``x``, ``dt`` and everything ``field`` and ``jacobian_of`` close over.
    Without ``J``, reverse mode uses a hand-written rule (D14) with the same result as
    autodiff: the cotangent of ``J`` is the rank-2 matrix ``gamma dt (u1 k1^T + u2 k2^T)``, so
    the second derivatives of ``jacobian_of`` are needed along ``k1`` and ``k2`` only (two
    Jacobian-vector products, not one per state), and the transposed solves reuse the
    forward's LU factors. That path is reverse mode only (a ``custom_vjp``); for forward mode
    (``jvp``, ``jacfwd``) through the step, pass ``J`` as a matrix.

    ``kinematic = m > 0`` is the caller's promise that the first ``m`` rows of ``J`` (given,
    or the Jacobian of ``jacobian_of``) are ``[0, I, 0]``: the first ``m`` rates are the next
    ``m`` states, ``dx[:m]/dt = x[m:2m]`` (positions whose rates are states: the vehicle's pose
    and world twist). ``W`` is then solved by eliminating those ``m`` unknowns, which enter
    ``W`` only through an identity block (D14 "The pose block"): one LU of the
    ``(n - m) x (n - m)`` Schur complement instead of the ``n x n`` matrix, the same step to
    rounding. The promise is not checked: ``J``'s first ``m`` rows are never read, so the step
    and its reverse rule are those of the W-method whose ``J`` has ``[0, I, 0]`` there (still
    second order, as for any ``J``).
    """
    dt = jnp.asarray(dt, x.dtype)
    n = x.shape[0]
    kinematic = _kinematic_count(kinematic, n)
    if J is not None:
        if jacobian_of is not None:
            raise ValueError("rosenbrock2_step: give J or jacobian_of, not both")
        return _ros2(field, x, dt, J, kinematic)[0]
    f_conv, f_consts = _hoisted(field, x)
    g_conv, g_consts = (f_conv, f_consts) if jacobian_of is None else _hoisted(jacobian_of, x)
    # One argument per distinct closed-over value: the two fields share most of theirs (the
    # command, the gains), and the custom rule saves its arguments for the backward pass.
    consts, index = [], {}
    for c in f_consts + g_consts:
        if id(c) not in index:
            index[id(c)] = len(consts)
            consts.append(c)
    f_idx = tuple(index[id(c)] for c in f_consts)
    g_idx = tuple(index[id(c)] for c in g_consts)
    return _ros2_structured(f_conv, g_conv, f_idx, g_idx, kinematic, x, dt, *consts)


def rosenbrock2_factors(J: Array, dt: Array, *, kinematic: int = 0):
    """The factors of ``W = I - gamma dt J`` that :func:`rosenbrock2_step` would form from
    ``J`` (with ``kinematic`` as there), for :func:`rosenbrock2_factored_step` to reuse over
    several steps: a W-method is second order for any ``W`` (D14 "Frozen Jacobian")."""
    dt = jnp.asarray(dt, J.dtype)
    return _factor(J, dt, _kinematic_count(kinematic, J.shape[0]))


def rosenbrock2_factored_step(field: Callable[[Array], Array], x: Array, dt: Array, factors,
                              *, kinematic: int = 0) -> Array:
    """One step of :func:`rosenbrock2_step` with ``W`` given by its factors
    (:func:`rosenbrock2_factors`, the same ``dt`` and ``kinematic``), e.g. those of an earlier
    step's Jacobian: two solves, no Jacobian and no factorization. Still second order and
    consistent for any ``W``; the step's stability on stiff modes is that of the ``J`` the
    factors came from, so refresh them before the stiff dynamics move far (D14). Plain JAX:
    differentiable by autodiff in both modes."""
    dt = jnp.asarray(dt, x.dtype)
    return _stages(field, x, dt, factors, _kinematic_count(kinematic, x.shape[0]))[0]


def _kinematic_count(kinematic, n: int) -> int:
    """``kinematic`` as a Python int (a static argument), or a ``ValueError`` naming it."""
    try:
        m = None if isinstance(kinematic, bool) else operator.index(kinematic)
    except TypeError:
        m = None
    if m is None or not 0 <= 2 * m <= n:
        raise ValueError(f"rosenbrock2_step: kinematic must be an integer with "
                         f"0 <= 2 kinematic <= n = {n}, got {kinematic!r}")
    return m


def _hoisted(fn: Callable[[Array], Array], x: Array):
    """``fn`` as ``fn_c(x, *consts)`` with every value it closes over (tracers of any dtype,
    keys and constants alike) an explicit argument: a ``custom_vjp`` may close over none.
    (``jax.closure_convert`` hoists only float values that may carry a tangent; an integer
    tracer, or a value batched by an outer ``vmap``, would stay closed over and fail under
    ``lax.scan``.)"""
    closed = jax.make_jaxpr(fn)(x)

    def fn_c(z, *consts):
        return jax.core.eval_jaxpr(closed.jaxpr, consts, z)[0]

    return fn_c, list(closed.consts)


def _factor(J: Array, dt: Array, m: int):
    """The factors of ``W = I - gamma dt J``. With ``m`` kinematic states (``J[:m]`` is
    ``[0, I, 0]``: the first ``m`` rates are states ``m .. 2m-1``), ``W`` is
    ``[[I, -h E], [-h J_rp, I - h J_rr]]`` with ``h = gamma dt``, ``E = [I_m, 0]`` and ``J``'s
    other rows split at column ``m``; eliminating the first block leaves the Schur complement
    ``S = I - h J_rr - h^2 J_rp E`` (``J_rp`` added into ``S``'s first ``m`` columns)."""
    h = ROSENBROCK_GAMMA * dt
    n = J.shape[0]
    if m == 0:
        return _lu.lu_factor(jnp.eye(n, dtype=J.dtype) - h * J), None
    J_rp, J_rr = J[m:, :m], J[m:, m:]
    S = jnp.eye(n - m, dtype=J.dtype) - h * J_rr
    S = S.at[:, :m].add(-(h * h) * J_rp)
    return _lu.lu_factor(S), J_rp


def _solve(factors, b: Array, dt: Array, m: int, trans: int = 0) -> Array:
    """``W^{-1} b`` (``trans=0``) or ``W^{-T} b`` (``trans=1``) from :func:`_factor`."""
    lu, J_rp = factors
    if m == 0:
        return _lu.lu_solve(lu, b, trans=trans)
    h = ROSENBROCK_GAMMA * dt
    b_p, b_r = b[:m], b[m:]
    if trans == 0:  # k_r = S^{-1} (b_r + h J_rp b_p), k_p = b_p + h k_r[:m]
        k_r = _lu.lu_solve(lu, b_r + h * (J_rp @ b_p))
        return jnp.concatenate([b_p + h * k_r[:m], k_r])
    # u_r = S^{-T} (b_r + h E^T b_p), u_p = b_p + h J_rp^T u_r
    u_r = _lu.lu_solve(lu, b_r.at[:m].add(h * b_p), trans=1)
    return jnp.concatenate([b_p + h * (J_rp.T @ u_r), u_r])


def _stages(field, x, dt, factors, m):
    """The two stages on ``W``'s factors: ``(x+, k1, k2)``."""
    k1 = _solve(factors, field(x), dt, m)
    k2 = _solve(factors, field(x + dt * k1) - 2.0 * k1, dt, m)
    return x + dt * (1.5 * k1 + 0.5 * k2), k1, k2


def _ros2(field, x, dt, J, m=0):
    """The step with a given ``J``; also returns what the structured backward reuses."""
    factors = _factor(J, dt, m)
    out, k1, k2 = _stages(field, x, dt, factors, m)
    return out, (factors, k1, k2)


def _pick(consts, idx):
    return tuple(consts[i] for i in idx)


@partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2, 3, 4))
def _ros2_structured(f, g, f_idx, g_idx, m, x, dt, *consts):
    return _ros2_structured_fwd(f, g, f_idx, g_idx, m, x, dt, *consts)[0]  # residuals unused


def _ros2_structured_fwd(f, g, f_idx, g_idx, m, x, dt, *consts):
    fc, gc = _pick(consts, f_idx), _pick(consts, g_idx)
    J = jax.jacfwd(lambda z: g(z, *gc))(x)
    out, (factors, k1, k2) = _ros2(lambda z: f(z, *fc), x, dt, J, m)
    # J itself is not kept: the backward pass needs it only as J k1 and J k2 (for dt), of the
    # J the solves used: with m kinematic states, J's first m rows taken as [0, I, 0].
    return out, (x, dt, consts, factors, k1, k2, _used_jk(J, k1, m), _used_jk(J, k2, m))


def _used_jk(J, k, m):
    """``J k`` for the ``J`` that :func:`_factor` uses: its first ``m`` rows ``[0, I, 0]``."""
    if m == 0:
        return J @ k
    return jnp.concatenate([k[m:2 * m], J[m:] @ k])


def _ros2_structured_bwd(f, g, f_idx, g_idx, m, res, c):
    x, dt, consts, factors, k1, k2, Jk1, Jk2 = res
    fc, gc = _pick(consts, f_idx), _pick(consts, g_idx)
    gamma = ROSENBROCK_GAMMA
    # x+ = x + dt (1.5 k1 + 0.5 k2)
    x_bar = c
    dt_bar = jnp.dot(c, 1.5 * k1 + 0.5 * k2)
    k1_bar = (1.5 * dt) * c
    # k2 = W^{-1} (f(y) - 2 k1), y = x + dt k1; W^T u2 = k2_bar
    u2 = _solve(factors, (0.5 * dt) * c, dt, m, trans=1)
    y = x + dt * k1
    _, pull_y = jax.vjp(f, y, *fc)
    y_bar, *fc_bar = pull_y(u2)
    x_bar = x_bar + y_bar
    k1_bar = k1_bar + dt * y_bar - 2.0 * u2
    dt_bar = dt_bar + jnp.dot(y_bar, k1)
    # k1 = W^{-1} f(x)
    u1 = _solve(factors, k1_bar, dt, m, trans=1)
    _, pull_x = jax.vjp(f, x, *fc)
    x_bar_f, *fc_bar_x = pull_x(u1)
    x_bar = x_bar + x_bar_f
    # W = I - gamma dt J, and W_bar = -(u1 k1^T + u2 k2^T) from the two solves, so
    # J_bar = gamma dt (u1 k1^T + u2 k2^T): the VJP of J is the gradient of
    # gamma dt (u1 . J k1 + u2 . J k2), two Jacobian-vector products differentiated once.
    dt_bar = dt_bar + gamma * (jnp.dot(u1, Jk1) + jnp.dot(u2, Jk2))

    # Both directions in one vmapped JVP: one trace of g and half as many (twice as wide)
    # operations as two JVPs, which on small batches is what XLA's CPU time goes by (D14).
    directions, weights = jnp.stack([k1, k2]), jnp.stack([u1, u2])
    if m:  # the solves never read J's first m rows: nothing flows back through them
        weights = weights.at[:, :m].set(0.0)

    def curvature(z, *gcs):
        jk = jax.vmap(lambda k: jax.jvp(lambda w: g(w, *gcs), (z,), (k,))[1])(directions)
        return (gamma * dt) * jnp.sum(weights * jk)

    _, pull_j = jax.vjp(curvature, x, *gc)
    x_bar_j, *gc_bar = pull_j(jnp.ones((), x.dtype))
    x_bar = x_bar + x_bar_j
    # cotangents of the distinct closed-over values, summed over their uses
    consts_bar = [None] * len(consts)
    for idx, bars in ((f_idx, fc_bar), (f_idx, fc_bar_x), (g_idx, gc_bar)):
        for i, b in zip(idx, bars, strict=True):
            consts_bar[i] = b if consts_bar[i] is None else _add_cotangent(consts_bar[i], b)
    return (x_bar, dt_bar, *consts_bar)


def _add_cotangent(a, b):
    """Sum of two cotangents of one argument (float0, the cotangent type of an integer or
    key argument, has nothing to add)."""
    if getattr(a, "dtype", None) == jax.dtypes.float0:
        return a
    return a + b


_ros2_structured.defvjp(_ros2_structured_fwd, _ros2_structured_bwd)
