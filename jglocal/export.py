"""Take the lower layer away: a discrete-time gain schedule (docs/design.md#D16).

:func:`export_schedule` designs the hierarchical LQR at each wheel speed of a schedule, checks
the *sampled* loop at the control rate (the design model under the gain with a zero-order hold
on the torque: ``x_{k+1} = (A_d + B_d K) x_k``, ``A_d = exp(A h)``, ``B_d = int_0^h exp(A s) ds
B``) and returns a :class:`jglocal_rt.GainSchedule`, which numpy alone evaluates. The gain is
the continuous design's (emulation: the hierarchical structure of D5 is kept); the check says at
which rates that is safe, and the export refuses a rate at which it is not.

Formats: ``GainSchedule.to_dict()`` (``gains.json``'s ``"controller"``), ``save_npz`` and
:func:`write_c_header` (static const arrays, dimensions as macros, a comment block with units
and conventions, and ``jglocal_torque``, a reference function that evaluates it exactly as
:meth:`jglocal_rt.GainSchedule.torque` does).
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from jax.scipy.linalg import expm

from jglocal.hlqr import design
from jglocal.linearize import linearize
from jglocal.params import Plant, Weights, wheel_signs
from jglocal_rt import CONVENTIONS, STATE_ORDER, GainSchedule

__all__ = ["ExportError", "export_schedule", "check_export", "sampled_loop", "spectral_radius",
           "min_stable_rate", "c_header", "write_c_header", "default_wheel_speeds"]


class ExportError(ValueError):
    """The schedule cannot be exported as asked (the message names the rate or wheel speed)."""


def default_wheel_speeds(design_speed: float) -> tuple[float, ...]:
    """The default schedule: a quarter, half, once and twice the design wheel speed (rad/s).
    The low end matters: below the schedule the gain is held, and the plant's slip responds
    faster the slower the wheel turns (docs/design.md#D16)."""
    return (0.25 * design_speed, 0.5 * design_speed, design_speed, 2.0 * design_speed)


def sampled_loop(A, B, K, period_s: float) -> np.ndarray:
    """``A_d + B_d K`` of ``dx/dt = A x + B u`` under ``u_k = K x_k`` held for ``period_s``."""
    n, m = np.shape(B)
    M = jnp.zeros((n + m, n + m)).at[:n, :n].set(A).at[:n, n:].set(B)
    E = np.asarray(expm(M * period_s))
    return E[:n, :n] + E[:n, n:] @ np.asarray(K)


def spectral_radius(A, B, K, rate_hz: float) -> float:
    """Spectral radius of :func:`sampled_loop` at ``rate_hz`` (< 1: the sampled loop is stable)."""
    return float(np.max(np.abs(np.linalg.eigvals(sampled_loop(A, B, K, 1.0 / rate_hz)))))


def min_stable_rate(A, B, K, hi_hz: float | None = None, rtol: float = 1e-3) -> float:
    """The lowest control rate (Hz) at which the sampled loop is stable, by bisection in log
    rate between a rate where it is not and ``hi_hz`` (default: 100 times the fastest
    continuous pole, in Hz) where it is. Sampled-loop stability need not be monotone in the
    rate: this is the boundary the bisection finds below ``hi_hz``; the export checks its own
    rate exactly."""
    A_cl = np.asarray(A) + np.asarray(B) @ np.asarray(K)
    fastest = float(np.max(np.abs(np.linalg.eigvals(A_cl))))
    hi = 100.0 * fastest / (2 * math.pi) if hi_hz is None else float(hi_hz)
    if spectral_radius(A, B, K, hi) >= 1.0:
        return math.inf
    lo = hi
    while spectral_radius(A, B, K, lo) < 1.0:
        lo /= 4.0
        if lo < 1e-6:
            return 0.0
    while hi / lo > 1.0 + rtol:
        mid = math.sqrt(lo * hi)
        if spectral_radius(A, B, K, mid) < 1.0:
            hi = mid
        else:
            lo = mid
    return hi


def check_export(control_rate_hz, wheel_speeds) -> None:
    """Raise ``ValueError`` naming ``export.control_rate_hz`` or ``export.wheel_speeds`` (the
    ``[export]`` keys of ``tune-gains``, which checks its config with this) unless the rate is a
    positive number and the wheel speeds positive and strictly increasing (rad/s)."""
    rate = float(control_rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"export.control_rate_hz must be a positive number, got "
                         f"{control_rate_hz!r}")
    speeds = np.asarray(wheel_speeds, dtype=float)
    if speeds.ndim != 1 or not np.all(np.isfinite(speeds)) or np.any(speeds <= 0):
        raise ValueError(f"export.wheel_speeds must be positive numbers (rad/s), got "
                         f"{np.atleast_1d(speeds).tolist()}")
    if speeds.size > 1 and not np.all(np.diff(speeds) > 0):
        raise ValueError(f"export.wheel_speeds must be strictly increasing, got {speeds.tolist()}")


def export_schedule(plant: Plant, weights: Weights, *, control_rate_hz: float,
                    wheel_speeds=None, torque_limit: float, info: dict | None = None
                    ) -> GainSchedule:
    """The lower layer of ``weights`` on ``plant`` as a discrete-time gain schedule.

    At each wheel speed ``w`` of ``wheel_speeds`` (rad/s, increasing; default
    :func:`default_wheel_speeds` of the plant's) the design is made at omega_i = w for every
    wheel (the plant's heading and yaw rate), and the sampled loop checked at
    ``control_rate_hz``. Raises :class:`ExportError` naming the rate (and the lowest stable one)
    if the sampled loop is unstable at any wheel speed, and ``ValueError`` for bad inputs; a
    failed design raises :class:`jglocal.riccati.CareError` naming the wheel."""
    N = int(np.shape(plant.op.omega)[0])
    if wheel_speeds is None or len(wheel_speeds) == 0:
        wheel_speeds = default_wheel_speeds(float(np.mean(np.abs(np.asarray(plant.op.omega)))))
    check_export(control_rate_hz, wheel_speeds)
    rate, speeds = float(control_rate_hz), np.asarray(wheel_speeds, dtype=float)
    if not (math.isfinite(float(torque_limit)) and float(torque_limit) >= 0):
        raise ValueError(f"torque_limit must be finite and >= 0, got {torque_limit!r}")
    gains, radii, minimal = [], [], []
    for w in speeds:
        p = plant._replace(op=plant.op._replace(omega=jnp.full((N,), w)))
        K = np.asarray(design(p, weights).F)
        lin = linearize(p)
        A, B = np.asarray(lin.A_net), np.asarray(lin.B)
        rho = spectral_radius(A, B, K, rate)
        if not rho < 1.0:
            low = min_stable_rate(A, B, K)
            raise ExportError(
                f"export.control_rate_hz = {rate:g}: the sampled lower layer is unstable at "
                f"wheel speed {w:g} rad/s (spectral radius {rho:.4g} >= 1); the lowest stable "
                f"rate there is about {low:.4g} Hz (the gain's fastest continuous pole is "
                f"{float(np.max(np.abs(np.linalg.eigvals(A + B @ K)))):.4g} rad/s)")
        gains.append(K)
        radii.append(rho)
        minimal.append(min_stable_rate(A, B, K))
    vehicle = plant.vehicle
    return GainSchedule(
        wheel_speeds=speeds, gains=np.stack(gains), control_rate_hz=rate,
        spectral_radius=np.asarray(radii), min_stable_rate_hz=np.asarray(minimal),
        feedforward_gain=float(vehicle.r) * math.sin(float(vehicle.alpha)),
        roller_angle=float(vehicle.alpha), wheel_signs=np.asarray(wheel_signs(N), dtype=int),
        torque_limit=float(torque_limit), info=dict(info or {}))


# ---------------------------------------------------------------------------- the C header
def _c_double(v) -> str:
    """A C double literal that reproduces ``v`` exactly (17 significant digits, with a point)."""
    text = f"{float(v):.17g}"
    return text if any(c in text for c in ".en") else text + ".0"


def _c_array(values: np.ndarray, indent: str = "    ") -> str:
    """Nested C initializer of ``values`` (doubles written with 17 significant digits, so the
    header reproduces them exactly)."""
    if values.ndim == 1:
        return "{" + ", ".join(_c_double(v) for v in values) + "}"
    inner = f",\n{indent}".join(_c_array(v, indent + "    ") for v in values)
    return "{\n" + indent + inner + "}"


def write_c_header(schedule: GainSchedule, path, *, prefix: str = "jglocal") -> Path:
    """Write :func:`c_header` of the schedule to ``path``."""
    path = Path(path)
    path.write_text(c_header(schedule, prefix=prefix))
    return path


def c_header(schedule: GainSchedule, *, prefix: str = "jglocal") -> str:
    """The schedule as a C99 header (``cc -std=c99 -Wall -c`` compiles it; link with ``-lm``).
    Layout: macros ``<PREFIX>_N_WHEELS``, ``_N_STATES`` (4 N), ``_N_SCHEDULE``,
    ``_CONTROL_RATE_HZ``, ``_TORQUE_LIMIT``, ``_FEEDFORWARD_GAIN``, ``_ROLLER_ANGLE`` and the
    flag bits; arrays ``<prefix>_wheel_speeds[N_SCHEDULE]`` and
    ``<prefix>_gains[N_SCHEDULE][N_WHEELS][N_STATES]`` (spectral radii, lowest stable rates and
    wheel signs in the comment block); and ``int <prefix>_torque(F, slip, F_ref, slip_ref,
    omega, T)`` (returns the flags)."""
    if not prefix.isidentifier():
        raise ValueError(f"prefix must be a C identifier, got {prefix!r}")
    s = schedule
    P, p = prefix.upper(), prefix
    N, K = s.num_wheels, int(np.asarray(s.wheel_speeds).size)
    guard = f"{P}_GAIN_SCHEDULE_H"
    gains = _c_array(np.asarray(s.gains))
    wheel_list = ", ".join(f"{float(v):g}" for v in np.asarray(s.wheel_speeds))
    radii = ", ".join(f"{float(v):.6f}" for v in np.asarray(s.spectral_radius))
    minimal = ", ".join(f"{float(v):.4g}" for v in np.asarray(s.min_stable_rate_hz))
    signs = ", ".join(f"{int(v):+d}" for v in np.asarray(s.wheel_signs))
    conventions = "\n".join(textwrap.wrap("Conventions: " + CONVENTIONS, 92,
                                           initial_indent=" * ", subsequent_indent=" *   "))
    order = ", ".join(f"{name} [{unit}]" for name, unit in STATE_ORDER)
    info = "\n".join(f" *   {k}: {v}" for k, v in sorted(s.info.items())
                     if isinstance(v, str | int | float))
    text = f"""/* Generated by jglocal (docs/design.md#D16): the lower layer's gain schedule.
 * Do not edit; regenerate with `tune-gains --export c`.
 *
 * Control law, every 1/{P}_CONTROL_RATE_HZ s (zero-order hold on the torque):
 *   T_i = clip(T_ff,i + sum_j K[i][j] (x_j - x_ref,j), -{P}_TORQUE_LIMIT, +{P}_TORQUE_LIMIT)  [N m]
 *   T_ff,i = {P}_FEEDFORWARD_GAIN * F_ref,i   (r sin(alpha): steady spin)
 * State, wheel by wheel (wheels 1..N = FL, FR, RR, RL): x_i = {order}
 *   x_i = [F c, F s, lambda c, lambda s],  c, s = cos, sin({P}_ROLLER_ANGLE)
 *   F: the wheel's transmitted tire force [N], lambda: its slip [-]; references likewise.
 * Gain K(sigma) [N m per state unit], sigma = mean_i |omega_i| [rad/s], linear between
 * {p}_wheel_speeds, held at the end gains outside them ({P}_BELOW / {P}_ABOVE flags);
 * {P}_SATURATED when a torque hit its limit. Sign: positive torque drives the wheel forward.
 * Checked at this rate, per wheel speed {wheel_list} rad/s: sampled-loop spectral radius
 *   {radii} (< 1: stable); lowest stable rate {minimal} Hz.
 * Wheel signs s_i = {signs} (eq. 4's roller handedness; the gains are referred to phi = 0).
{conventions}
 * Exported for:
{info}
 */
#ifndef {guard}
#define {guard}

#include <math.h>

#define {P}_N_WHEELS {N}
#define {P}_N_STATES {4 * N}
#define {P}_N_SCHEDULE {K}
#define {P}_CONTROL_RATE_HZ {_c_double(s.control_rate_hz)}
#define {P}_TORQUE_LIMIT {_c_double(s.torque_limit)}
#define {P}_FEEDFORWARD_GAIN {_c_double(s.feedforward_gain)}
#define {P}_ROLLER_ANGLE {_c_double(s.roller_angle)}
#define {P}_BELOW 1
#define {P}_ABOVE 2
#define {P}_SATURATED 4

static const double {p}_wheel_speeds[{P}_N_SCHEDULE] = {_c_array(np.asarray(s.wheel_speeds))};
static const double {p}_gains[{P}_N_SCHEDULE][{P}_N_WHEELS][{P}_N_STATES] = {gains};

/* One control period: torques T[N_WHEELS] [N m] from the measured forces F [N], slips,
 * the references F_ref [N], slip_ref and the wheel speeds omega [rad/s]. Returns the flags. */
static inline int {p}_torque(const double F[{P}_N_WHEELS], const double slip[{P}_N_WHEELS],
                             const double F_ref[{P}_N_WHEELS],
                             const double slip_ref[{P}_N_WHEELS],
                             const double omega[{P}_N_WHEELS], double T[{P}_N_WHEELS])
{{
    double e[{P}_N_STATES];
    double sigma = 0.0, a = 0.0;
    int i, j, k = 0, flags = 0;
    for (i = 0; i < {P}_N_WHEELS; ++i) {{
        double c = cos({P}_ROLLER_ANGLE), s = sin({P}_ROLLER_ANGLE);
        e[4 * i + 0] = (F[i] - F_ref[i]) * c;
        e[4 * i + 1] = (F[i] - F_ref[i]) * s;
        e[4 * i + 2] = (slip[i] - slip_ref[i]) * c;
        e[4 * i + 3] = (slip[i] - slip_ref[i]) * s;
        sigma += fabs(omega[i]);
    }}
    sigma /= {P}_N_WHEELS;
    if (sigma <= {p}_wheel_speeds[0]) {{
        k = 0; a = 0.0;
        if (sigma < {p}_wheel_speeds[0]) flags |= {P}_BELOW;
    }} else if (sigma >= {p}_wheel_speeds[{P}_N_SCHEDULE - 1]) {{
        k = {P}_N_SCHEDULE - 1; a = 0.0;
        if (sigma > {p}_wheel_speeds[{P}_N_SCHEDULE - 1]) flags |= {P}_ABOVE;
    }} else {{
        while (k + 1 < {P}_N_SCHEDULE - 1 && {p}_wheel_speeds[k + 1] <= sigma) ++k;
        a = (sigma - {p}_wheel_speeds[k]) / ({p}_wheel_speeds[k + 1] - {p}_wheel_speeds[k]);
    }}
    for (i = 0; i < {P}_N_WHEELS; ++i) {{
        double u = {P}_FEEDFORWARD_GAIN * F_ref[i];
        for (j = 0; j < {P}_N_STATES; ++j) {{
            double g = {p}_gains[k][i][j];
            if (a != 0.0) g = (1.0 - a) * g + a * {p}_gains[k + 1][i][j];
            u += g * e[j];
        }}
        if (u > {P}_TORQUE_LIMIT) {{ u = {P}_TORQUE_LIMIT; flags |= {P}_SATURATED; }}
        if (u < -{P}_TORQUE_LIMIT) {{ u = -{P}_TORQUE_LIMIT; flags |= {P}_SATURATED; }}
        T[i] = u;
    }}
    return flags;
}}

#endif /* {guard} */
"""
    return text
