"""Parameters, operating points, information graph and LQR weights, as pytrees (NamedTuples).

Array conventions (N wheels, N = 4 in the paper; wheel i = 1..N is row i-1):

* per-wheel scalars: ``[N]``; per-wheel per-axis quantities: ``[N, 2]`` with the last axis
  ``(x, y)`` in the world frame (D10);
* graphs ``K`` and ``Gamma``: ``[N, N]``;
* weights: ``Q: [N, 4, 4]``, ``R: [N, 1, 1]`` and four scalars ``r_g1, r_g2, r_pg1, r_pg2``.

Units: SI throughout (kg, m, s, N, rad). The default plant is D8; it is an assumption
(the paper gives no plant values), and every result shown with it says so.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal import friction

__all__ = [
    "Vehicle",
    "Tire",
    "OperatingPoint",
    "Plant",
    "Weights",
    "GRAVITY",
    "information_structure",
    "complete_graph",
    "ring_graph",
    "tire_from_friction",
    "with_scenario",
    "default_vehicle",
    "Robot",
    "design_plant",
    "default_plant",
    "symmetric_plant",
    "paper_weights",
    "vehicle_weights",
    "wheel_signs",
    "WHEEL_CLASSES",
    "static_normal_load",
    "is_concrete",
    "strong_floats",
    "check_plant",
    "check_weights",
    "check_robot",
    "plate_yaw_inertia",
]

GRAVITY = 9.81  # m/s^2 (D8)

N_STATES = 4  # x_i = [F_x, F_y, lambda_x, lambda_y]
N_INPUTS = 1  # u_i = T_i


class Vehicle(NamedTuple):
    """The vehicle's body and wheel constants (SI units), used by every layer: the eq. (4)
    design plant reads ``m, r, I_w, alpha``; the nonlinear plant (:mod:`jglocal.vehicle`) and
    the upper layer read them all.

    m: mass [kg]; r: wheel radius [m]; I_w: wheel spin inertia [kg m^2]; alpha: roller angle
    [rad] (pi/4 for mecanum wheels); I_z: yaw inertia [kg m^2]; l_x, l_y: half wheelbase and
    half track [m]; h_cg: height of the centre of mass [m] (0: static normal loads, > 0: load
    transfer); v_eps: the slip ratio's low-speed regularization [m/s]. The defaults of the
    last five are those of :func:`default_vehicle` (docs/design.md#D14).
    """

    m: Array | float
    r: Array | float
    I_w: Array | float
    alpha: Array | float
    I_z: Array | float = 50.0 * (0.5 ** 2 + 0.4 ** 2) / 12.0
    l_x: Array | float = 0.25
    l_y: Array | float = 0.20
    h_cg: Array | float = 0.0
    v_eps: Array | float = 0.05


class Tire(NamedTuple):
    """Per wheel and per axis (``[N, 2]``, last axis x, y): relaxation time ``tau`` [s],
    driving stiffness ``S_t`` [N per unit slip] and intercept ``b`` [N] of eq. (3)."""

    tau: Array
    S_t: Array
    b: Array


class OperatingPoint(NamedTuple):
    """Scheduling variables of eq. (4): wheel speeds ``omega`` [N] (rad/s), wheel accelerations
    ``omega_dot`` [N] (rad/s^2), heading ``phi`` (rad) and yaw rate ``phi_dot`` (rad/s)."""

    omega: Array
    omega_dot: Array
    phi: Array | float
    phi_dot: Array | float


class Plant(NamedTuple):
    """Everything the wheel network (eq. 6) needs: vehicle, tires, operating point, the
    information structure ``K`` (eq. 7) and the physical interconnection ``Gamma`` (D1)."""

    vehicle: Vehicle
    tire: Tire
    op: OperatingPoint
    K: Array
    Gamma: Array

    @property
    def num_wheels(self) -> int:
        return int(np.shape(self.op.omega)[0])


class Weights(NamedTuple):
    """Hierarchical LQR weights (Sec. IV): local ``Q: [N, 4, 4]``, ``R: [N, 1, 1]`` and the
    global scalars of eqs. (13)-(14) and (17)-(19)."""

    Q: Array
    R: Array
    r_g1: Array | float
    r_g2: Array | float
    r_pg1: Array | float
    r_pg2: Array | float


def wheel_signs(num_wheels: int) -> np.ndarray:
    """``s_i = (-1)^i`` for wheels i = 1..N: ``[-1, 1, -1, 1]`` for N = 4 (D10)."""
    return np.array([(-1.0) ** i for i in range(1, num_wheels + 1)])


#: 0-based rows of each wheel class: odd wheels 1 and 3, even wheels 2 and 4 (D10). The
#: classes share roller handedness s_i and, in the paper's Sec. V, their weights.
WHEEL_CLASSES: dict[str, tuple[int, ...]] = {"odd": (0, 2), "even": (1, 3)}


def static_normal_load(m, num_wheels: int = 4) -> float:
    """Static normal load per wheel, ``m g / N`` [N], of a vehicle of mass ``m`` [kg] standing
    on ``num_wheels`` wheels (D8: 122.6 N for the 50 kg default)."""
    return float(m) * GRAVITY / num_wheels


def information_structure(adjacency) -> Array:
    """Information structure ``K`` of eq. (7) from a 0/1 adjacency matrix.

    ``K_ij = A_ij`` off the diagonal and ``K_ii = sum_{j != i} A_ij`` (the degree).
    The adjacency's diagonal is ignored. Directed (non-symmetric) graphs are accepted.
    """
    A = np.asarray(adjacency, dtype=float)
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"adjacency must be a square [N, N] matrix, got shape {A.shape}")
    if not np.all(np.isin(A, (0.0, 1.0))):
        raise ValueError("adjacency entries must be 0 or 1")
    off = A * (1.0 - np.eye(A.shape[0]))
    return jnp.asarray(off + np.diag(off.sum(axis=1)))


def complete_graph(num_wheels: int = 4) -> Array:
    """``K`` for the complete graph (D3 default: every wheel talks to every wheel)."""
    return information_structure(np.ones((num_wheels, num_wheels)))


def ring_graph(num_wheels: int = 4) -> Array:
    """``K`` for the ring 1-2-...-N-1."""
    A = np.zeros((num_wheels, num_wheels))
    for i in range(num_wheels):
        A[i, (i + 1) % num_wheels] = A[(i + 1) % num_wheels, i] = 1.0
    return information_structure(A)


def tire_from_friction(
    coeffs: friction.Burckhardt, lam0, F_N, tau
) -> Tire:
    """Tire parameters from friction curves: ``(S_t, b)`` = tangent of ``F_N mu`` at ``lam0``.

    Every argument broadcasts to ``[N, 2]`` (per wheel, per axis): a scenario sets a surface,
    an operating slip and a normal load per wheel (D12).
    """
    S_t, b = friction.tangent(coeffs, lam0, F_N)
    shape = jnp.broadcast_shapes(jnp.shape(S_t), jnp.shape(tau))
    return Tire(
        tau=jnp.broadcast_to(jnp.asarray(tau, dtype=float), shape),
        S_t=jnp.broadcast_to(S_t, shape),
        b=jnp.broadcast_to(b, shape),
    )


def with_scenario(nominal: Plant, scenario: friction.Scenario) -> Plant:
    """The plant on the road conditions of ``scenario``: per wheel, ``(S_t, b)`` on both axes
    are the tangent of ``F_N mu`` at the scenario's slip and ``tau = nominal tau * tau_scale``.

    Pure and vmappable over a batch of scenarios (the design is then recomputed per scenario).
    ``nominal`` supplies the vehicle, operating point, graphs and nominal relaxation times.
    """
    coeffs = friction.Burckhardt(*(jnp.asarray(c)[:, None] for c in scenario.coeffs))
    tau = nominal.tire.tau * jnp.asarray(scenario.tau_scale)[:, None]
    tire = tire_from_friction(
        coeffs, jnp.asarray(scenario.lam0)[:, None], jnp.asarray(scenario.F_N)[:, None], tau
    )
    return nominal._replace(tire=tire)


def default_vehicle(*, h_cg: float = 0.0) -> Vehicle:
    """The default vehicle: a 50 kg mecanum platform (an assumption, docs/design.md#D8, D14).

    m = 50 kg, r = 0.05 m and I_w = 0.005 kg m^2 (D8), alpha = pi/4; the class of small
    industrial and research mecanum carriers (a KUKA youBot-size base scaled to 50 kg):
    wheelbase 0.5 m and track 0.4 m (l_x = 0.25, l_y = 0.20), I_z of a uniform 0.5 x 0.4 m
    plate, m (0.5^2 + 0.4^2) / 12 = 1.708 kg m^2; v_eps = 0.05 m/s. ``h_cg > 0`` turns on load
    transfer in the nonlinear plant (0.15 m is typical for this class).
    """
    m, l_x, l_y = 50.0, 0.25, 0.20
    return Vehicle(m=m, r=0.05, I_w=0.005, alpha=float(np.pi / 4),
                   I_z=m * ((2 * l_x) ** 2 + (2 * l_y) ** 2) / 12.0, l_x=l_x, l_y=l_y,
                   h_cg=float(h_cg), v_eps=0.05)


class Robot(NamedTuple):
    """A mecanum robot as its owner describes it (SI units; the keys of ``[robot]`` in a
    ``tune-gains`` config). One description serves every layer: :func:`design_plant` makes the
    eq. (4) design plant from it (with a road), :meth:`vehicle` the body of the nonlinear plant,
    and ``torque_limit`` bounds the motors in closed loop. The defaults are the default plant
    (D8) and vehicle (D14): a 50 kg platform, an assumption.

    mass [kg]; yaw_inertia [kg m^2]; wheel_radius [m]; wheel_inertia [kg m^2] (wheel and what
    spins with it, about the axle); half_length, half_width [m] (wheel contact points at
    ``(+-half_length, +-half_width)``); cg_height [m] (0: no load transfer); roller_angle [rad];
    tire_lag ``(tau_x, tau_y)`` [s] (eq. 3's relaxation times in the design model; the nonlinear
    plant has one force per wheel and uses ``tau_x``); wheel_speed [rad/s] (the design
    operating point, omega_i of eq. 4); torque_limit [N m] per wheel.
    """

    mass: float = 50.0
    yaw_inertia: float = 50.0 * (0.5 ** 2 + 0.4 ** 2) / 12.0
    wheel_radius: float = 0.05
    wheel_inertia: float = 0.005
    half_length: float = 0.25
    half_width: float = 0.20
    cg_height: float = 0.0
    roller_angle: float = float(np.pi / 4)
    tire_lag: tuple[float, float] = (0.01, 0.02)
    wheel_speed: float = 20.0
    torque_limit: float = 6.0

    def vehicle(self) -> Vehicle:
        """The body constants in the maths names the models use."""
        return Vehicle(m=float(self.mass), r=float(self.wheel_radius),
                       I_w=float(self.wheel_inertia), alpha=float(self.roller_angle),
                       I_z=float(self.yaw_inertia), l_x=float(self.half_length),
                       l_y=float(self.half_width), h_cg=float(self.cg_height), v_eps=0.05)

    def static_load(self, num_wheels: int = 4) -> float:
        """Static normal load per wheel, ``m g / N`` [N]."""
        return static_normal_load(self.mass, num_wheels)


def plate_yaw_inertia(mass: float, half_length: float, half_width: float) -> float:
    """Yaw inertia of a uniform plate spanning the wheel contact points,
    ``m ((2 l_x)^2 + (2 l_y)^2) / 12`` [kg m^2]: the estimate used when a robot's own is not
    given (1.708 kg m^2 for the default robot)."""
    return float(mass) * ((2 * half_length) ** 2 + (2 * half_width) ** 2) / 12.0


def check_robot(robot: Robot) -> None:
    """``ValueError`` naming the ``[robot]`` key of a value no robot can have."""
    positive = ("mass", "yaw_inertia", "wheel_radius", "wheel_inertia", "half_length",
                "half_width", "wheel_speed")
    for key in positive:
        value = float(getattr(robot, key))
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"robot.{key} must be > 0, got {value}")
    for key in ("cg_height", "torque_limit"):
        value = float(getattr(robot, key))
        if not (np.isfinite(value) and value >= 0):
            raise ValueError(f"robot.{key} must be >= 0, got {value}")
    if not 0 < float(robot.roller_angle) < np.pi / 2:
        raise ValueError(f"robot.roller_angle must be in (0, pi/2) rad, got {robot.roller_angle}")
    lag = tuple(robot.tire_lag)
    if len(lag) != 2 or not all(np.isfinite(t) and t > 0 for t in lag):
        raise ValueError(f"robot.tire_lag must be [tau_x, tau_y] with both > 0 s, got {lag}")


def design_plant(robot: Robot | None = None, surface: str = "dry_concrete", slip: float = 0.05,
                 *, num_wheels: int = 4, K=None, Gamma=None) -> Plant:
    """The eq. (4) design plant of ``robot`` on ``surface`` at the operating slip ``slip``.

    Operating point: omega_i = ``robot.wheel_speed``, omega_dot_i = 0, phi = phi_dot = 0 (the
    Sec. V point). Tires: tau = ``robot.tire_lag`` per axis; ``S_t`` and ``b`` on both axes are
    the tangent of ``F_N mu`` at ``slip`` (D12) with the static load ``F_N = m g / N``. ``K``
    defaults to the complete graph (D3), ``Gamma`` to all-ones (D1). The plant is validated
    (:func:`check_plant`, errors name the plant quantity); :func:`check_robot` names the
    ``[robot]`` key instead, and ``tune-gains`` runs it on its config.
    """
    robot = Robot() if robot is None else robot
    if not (np.isfinite(slip) and 0 <= slip < 1):
        raise ValueError(f"road.slip (the design operating slip) must be in [0, 1), got {slip}")
    vehicle = robot.vehicle()
    F_N = static_normal_load(vehicle.m, num_wheels)
    coeffs = friction.surface(surface)
    tau_arr = np.broadcast_to(np.asarray(robot.tire_lag, dtype=float), (num_wheels, 2))
    tire = tire_from_friction(coeffs, slip, F_N, tau_arr)
    op = OperatingPoint(
        omega=jnp.full((num_wheels,), float(robot.wheel_speed)),
        omega_dot=jnp.zeros((num_wheels,)),
        phi=jnp.asarray(0.0),
        phi_dot=jnp.asarray(0.0),
    )
    K = complete_graph(num_wheels) if K is None else jnp.asarray(K, dtype=float)
    Gamma = jnp.ones((num_wheels, num_wheels)) if Gamma is None else jnp.asarray(Gamma, float)
    plant = Plant(vehicle=vehicle, tire=tire, op=op, K=K, Gamma=Gamma)
    check_plant(plant)
    return plant


def default_plant(
    surface: str = "dry_concrete",
    *,
    lam0: float = 0.05,
    tau=(0.01, 0.02),
    omega: float = 20.0,
    num_wheels: int = 4,
    K=None,
    Gamma=None,
) -> Plant:
    """The default plant (D8, an assumption: the paper gives no values): :func:`design_plant`
    of the default :class:`Robot` with the given tire lags and wheel speed.

    m = 50 kg, r = 0.05 m, I_w = 0.005 kg m^2, alpha = pi/4; omega_i = 20 rad/s,
    omega_dot_i = 0, phi = phi_dot = 0; tau_x = 0.01 s, tau_y = 0.02 s; S_t and b on both axes
    from ``surface`` at slip ``lam0`` with F_N = m g / 4 (dry concrete: S_t = 983.9, b = 52.6).
    ``K`` defaults to the complete graph, ``Gamma`` to all-ones (D1).
    """
    tau = tuple(float(t) for t in np.broadcast_to(np.asarray(tau, dtype=float), (2,)))
    robot = Robot(tire_lag=tau, wheel_speed=float(omega))
    return design_plant(robot, surface, lam0, num_wheels=num_wheels, K=K, Gamma=Gamma)


def symmetric_plant(surface: str = "dry_concrete", **kwargs) -> Plant:
    """The degenerate variant tau_x = tau_y = 0.01 s: at phi = 0 the odd wheels' (a_i, b_i)
    are *not* controllable (rank 2, D11) but stabilizable."""
    return default_plant(surface, tau=(0.01, 0.01), **kwargs)


_PAPER_Q = {"fig4": (1e6, 1e7), "fig5": (10.0, 1e5)}  # (Q_odd, Q_even) scales, D7


def paper_weights(name: str = "fig4", num_wheels: int = 4) -> Weights:
    """The Sec. V weights (D7): Fig. 4 Q_odd = 1e6 I4, Q_even = 1e7 I4; Fig. 5
    Q_odd = 10 I4, Q_even = 1e5 I4; R = 10 and r_g1 = r_g2 = r_pg1 = r_pg2 = 0.01 in both."""
    if name not in _PAPER_Q:
        raise ValueError(f"unknown paper weights {name!r}; expected one of {sorted(_PAPER_Q)}")
    q_odd, q_even = _PAPER_Q[name]
    scales = np.where(wheel_signs(num_wheels) < 0, q_odd, q_even)
    Q = jnp.asarray(scales[:, None, None] * np.eye(N_STATES))
    R = jnp.full((num_wheels, N_INPUTS, N_INPUTS), 10.0, dtype=float)
    return Weights(Q=Q, R=R, r_g1=0.01, r_g2=0.01, r_pg1=0.01, r_pg2=0.01)


def vehicle_weights(q_force: float = 1e-2, q_slip: float = 1e4, R: float = 1.0,
                    r_global: float = 0.01, num_wheels: int = 4) -> Weights:
    """Weights scaled for the closed-loop vehicle (:mod:`jglocal.closed_loop`), an assumption.

    ``Q_i = diag(q_force, q_force, q_slip, q_slip)``, ``R_i = R`` and all four global weights
    ``r_global``. On the D8 design plant they give torque gains of about 0.06 N m per N of force
    error and 90 N m per unit of slip error; the design closed loop's fastest pole is ~1.6e3
    rad/s, so the closed-loop vehicle simulates at 2 ms steps. The Sec. V weights
    (:func:`paper_weights`) give gains near 6e5 N m per unit and poles near 5e4 rad/s: they
    need steps of ~30 us (docs/vehicle_model.md, ``closed_loop.MAX_STEP_RATIO``)."""
    Q = np.diag([q_force, q_force, q_slip, q_slip])
    return Weights(
        Q=jnp.asarray(np.broadcast_to(Q, (num_wheels, N_STATES, N_STATES)).copy()),
        R=jnp.full((num_wheels, N_INPUTS, N_INPUTS), float(R), dtype=float),
        r_g1=r_global, r_g2=r_global, r_pg1=r_global, r_pg2=r_global,
    )


# ----------------------------------------------------------------------------------------------
# Validation (Python, before tracing). Each error names the offending quantity.


def is_concrete(*trees) -> bool:
    """True when no leaf is a JAX tracer, i.e. values can be inspected in Python."""
    leaves = jax.tree_util.tree_leaves(trees)
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def _weak_float(x) -> bool:
    return isinstance(x, float) or (getattr(x, "weak_type", False)
                                    and jnp.issubdtype(jnp.result_type(x), jnp.floating))


def strong_floats(tree):
    """``tree`` with its weakly typed float leaves (Python floats, or arrays made from them
    such as ``jnp.full(shape, 10.0)``) made strongly typed, in the float dtype that the tree's
    float leaves promote to together (a float32 tree stays float32). Trees that differ only in
    which leaves are weak then share one jit trace and one compilation instead of two."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    floats = [x for x in leaves if isinstance(x, float)
              or jnp.issubdtype(jnp.result_type(x), jnp.floating)]
    if not any(_weak_float(x) for x in floats):
        return tree
    dtype = jnp.result_type(*floats)
    return jax.tree_util.tree_unflatten(
        treedef, [jnp.asarray(x, dtype=dtype) if _weak_float(x) else x for x in leaves])


def _shape(name: str, x, expected: tuple[int, ...]) -> None:
    if tuple(np.shape(x)) != expected:
        raise ValueError(f"{name} must have shape {expected}, got {tuple(np.shape(x))}")


#: Below this |sin| or |cos| of (alpha + s_i phi), eq. (4)'s coefficients are treated as
#: infinite (D11, singular points).
SINGULAR_TOL = 1e-6


def singular_heading(vehicle: Vehicle, op: OperatingPoint) -> Array:
    """``[N]`` bool: wheel i is at a singular heading, sin or cos of alpha + s_i phi ~ 0."""
    s = wheel_signs(jnp.shape(op.omega)[0])
    theta = vehicle.alpha + s * op.phi
    return (jnp.abs(jnp.sin(theta)) < SINGULAR_TOL) | (jnp.abs(jnp.cos(theta)) < SINGULAR_TOL)


def check_plant(plant: Plant) -> None:
    """Validate shapes always and values when concrete; raise ``ValueError`` naming the
    quantity (wheel numbers are 1-based as in the paper)."""
    N = int(np.shape(plant.op.omega)[0]) if np.ndim(plant.op.omega) == 1 else -1
    if N < 1:
        raise ValueError(f"op.omega must be a 1-D [N] array, got shape {np.shape(plant.op.omega)}")
    _shape("op.omega_dot", plant.op.omega_dot, (N,))
    _shape("op.phi", plant.op.phi, ())
    _shape("op.phi_dot", plant.op.phi_dot, ())
    for field in ("tau", "S_t", "b"):
        _shape(f"tire.{field}", getattr(plant.tire, field), (N, 2))
    _shape("K", plant.K, (N, N))
    _shape("Gamma", plant.Gamma, (N, N))
    for field in Vehicle._fields:
        _shape(f"vehicle.{field}", getattr(plant.vehicle, field), ())
    if not is_concrete(plant):
        return
    v = plant.vehicle
    for field in ("m", "r", "I_w"):
        if not float(getattr(v, field)) > 0:
            raise ValueError(f"vehicle.{field} must be > 0, got {float(getattr(v, field))}")
    tau = np.asarray(plant.tire.tau)
    if not np.all(tau > 0):
        i, ax = np.argwhere(~(tau > 0))[0]
        raise ValueError(
            f"tire.tau of wheel {i + 1}, axis {'xy'[ax]} must be > 0, got {tau[i, ax]}"
        )
    for group, leaf in zip(Plant._fields, plant, strict=True):
        fields = leaf._fields if hasattr(leaf, "_fields") else (None,)
        values = leaf if hasattr(leaf, "_fields") else (leaf,)
        for field, value in zip(fields, values, strict=True):
            arr = np.asarray(value)
            if not np.all(np.isfinite(arr)):
                name = group if field is None else f"{group}.{field}"
                where = np.argwhere(~np.isfinite(arr))
                at = "" if arr.ndim == 0 else f" at index {tuple(int(k) for k in where[0])}"
                wheel = f" (wheel {int(where[0][0]) + 1})" if group in ("tire", "op") and \
                    arr.ndim >= 1 else ""
                raise ValueError(f"plant.{name} contains non-finite values{at}{wheel}")
    omega = np.asarray(plant.op.omega)
    if np.any(omega == 0):
        i = int(np.argwhere(omega == 0)[0, 0])
        raise ValueError(
            f"op.omega of wheel {i + 1} is 0: eq. (4) divides by omega_i (singular operating point)"
        )
    # numpy, not jnp: inside a caller's jit even constant jnp operations are staged.
    theta = float(v.alpha) + wheel_signs(N) * float(plant.op.phi)
    bad = (np.abs(np.sin(theta)) < SINGULAR_TOL) | (np.abs(np.cos(theta)) < SINGULAR_TOL)
    if np.any(bad):
        i = int(np.argwhere(bad)[0, 0])
        raise ValueError(
            f"op.phi = {float(plant.op.phi)} is a singular heading for wheel {i + 1}: "
            "sin or cos of (alpha + (-1)^i phi) vanishes in eq. (4)"
        )


def _check_symmetric_psd(name: str, M: np.ndarray, *, strict: bool) -> None:
    scale = max(np.max(np.abs(M)), np.finfo(float).tiny)
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} contains non-finite values")
    if np.max(np.abs(M - M.T)) > 1e-10 * scale:
        raise ValueError(f"{name} must be symmetric (max |{name} - {name}^T| = "
                         f"{np.max(np.abs(M - M.T)):.3g})")
    lo = np.min(np.linalg.eigvalsh(0.5 * (M + M.T)))
    if strict and not lo > 0:
        raise ValueError(f"{name} must be positive definite (smallest eigenvalue {lo:.3g})")
    if not strict and lo < -1e-10 * scale:
        raise ValueError(f"{name} must be positive semidefinite (smallest eigenvalue {lo:.3g})")


def check_weights(weights: Weights, num_wheels: int) -> None:
    """Validate weight shapes always, and symmetry/definiteness/positivity when concrete."""
    N = num_wheels
    _shape("weights.Q", weights.Q, (N, N_STATES, N_STATES))
    _shape("weights.R", weights.R, (N, N_INPUTS, N_INPUTS))
    for field in ("r_g1", "r_g2", "r_pg1", "r_pg2"):
        _shape(f"weights.{field}", getattr(weights, field), ())
    if not is_concrete(weights):
        return
    for i in range(N):
        _check_symmetric_psd(f"weights.Q[{i}] (Q_{i + 1})", np.asarray(weights.Q[i]), strict=False)
        _check_symmetric_psd(f"weights.R[{i}] (R_{i + 1})", np.asarray(weights.R[i]), strict=True)
    for field in ("r_g1", "r_g2", "r_pg1", "r_pg2"):
        val = float(getattr(weights, field))
        if not (np.isfinite(val) and val >= 0):
            raise ValueError(f"weights.{field} must be finite and >= 0, got {val}")
