"""jglocal_rt: run an exported jglocal lower layer with numpy alone (no JAX).

``tune-gains`` (or :func:`jglocal.export.export_schedule`) exports the tuned lower layer as a
discrete-time gain schedule (docs/design.md#D16). This module loads it (``controller.npz`` or
the ``"controller"`` block of ``gains.json``) and evaluates it, exactly as the C header's
reference function does::

    from jglocal_rt import load
    ctrl = load("results/tune-gains/controller.npz")
    T, flags = ctrl.torque(F, slip, F_ref, slip_ref, omega)   # every control period

Conventions (also written next to the numbers in every format):

- wheels 1..N (FL, FR, RR, RL), per wheel the state ``x_i = [F_x, F_y, lambda_x, lambda_y]``
  (N, N, -, -): the wheel's transmitted force ``F_i`` [N] and slip ``lambda_i`` [-] mapped onto
  eq. (4)'s two components, ``[F c, F s, lambda c, lambda s]`` with ``c, s = cos, sin(alpha +
  s_i phi_s)``, ``s_i = (-1)^i`` (``phi_s = 0``: both components are ``1/sqrt 2`` of the scalar);
  the network state is the wheels' states stacked, ``[x_1, ..., x_N]`` (4N entries);
- the torque ``T = clip(T_ff + K(sigma) (x - x*), -T_max, T_max)`` [N m] per wheel, with
  the steady-spin feed-forward ``T_ff,i = r sin(alpha) F*_i`` and ``x*`` the references
  mapped the same way; the sign is the motor's: positive torque drives the wheel forward;
- the gain ``K(sigma)`` [N, 4N] is interpolated linearly, entry by entry, in the schedule
  variable ``sigma = mean_i |omega_i|`` [rad/s] between the exported wheel speeds; below the
  first or above the last it is held at the end gain and ``flags`` says so (:data:`BELOW`,
  :data:`ABOVE`); :data:`SATURATED` when a torque hit its limit;
- the gain is applied once per control period ``1 / control_rate_hz`` and the torque held
  (zero-order hold); the export checked the sampled loop at that rate (``spectral_radius`` per
  wheel speed, < 1: stable; ``min_stable_rate_hz``: the lowest rate at which it still is).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["GainSchedule", "load", "BELOW", "ABOVE", "SATURATED", "STATE_ORDER", "FORMAT"]

#: ``flags`` bits of :meth:`GainSchedule.torque`.
BELOW, ABOVE, SATURATED = 1, 2, 4
#: Names and units of one wheel's four states, in order.
STATE_ORDER = (("F_x", "N"), ("F_y", "N"), ("lambda_x", "-"), ("lambda_y", "-"))
#: Format tag written with every export (bumped when the layout changes).
FORMAT = "jglocal-gain-schedule/1"

CONVENTIONS = (
    "u = T [N m] per wheel = clip(T_ff + K(sigma) (x - x_ref), -T_max, T_max); "
    "T_ff,i = feedforward_gain * F_ref,i (r sin(alpha), steady spin); "
    "x = [x_1, ..., x_N], x_i = [F c, F s, lambda c, lambda s], "
    "c, s = cos, sin(alpha + s_i phi_s), "
    "s_i = wheel_signs[i]; F [N] transmitted force, lambda [-] slip of wheel i; "
    "sigma = mean_i |omega_i| [rad/s]; K linear in sigma between wheel_speeds, held outside "
    "(flags BELOW=1, ABOVE=2; SATURATED=4); applied every 1/control_rate_hz s, zero-order hold"
)


@dataclass(frozen=True)
class GainSchedule:
    """An exported lower layer (numpy arrays; module docstring for the conventions).

    wheel_speeds ``[K]`` rad/s, increasing; gains ``[K, N, 4N]`` (N m per state unit);
    control_rate_hz; spectral_radius ``[K]`` of the sampled design loop at each wheel speed (< 1
    stable); min_stable_rate_hz ``[K]``; feedforward_gain ``r sin(alpha)`` [m]; roller_angle
    alpha [rad]; wheel_signs ``[N]`` (``s_i``); torque_limit [N m]; info: free-form metadata
    (the robot, the plant, the weights' origin)."""

    wheel_speeds: np.ndarray
    gains: np.ndarray
    control_rate_hz: float
    spectral_radius: np.ndarray
    min_stable_rate_hz: np.ndarray
    feedforward_gain: float
    roller_angle: float
    wheel_signs: np.ndarray
    torque_limit: float
    info: dict = field(default_factory=dict)

    def __post_init__(self):
        w = np.asarray(self.wheel_speeds, dtype=float)
        g = np.asarray(self.gains, dtype=float)
        if w.ndim != 1 or w.size < 1 or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError(f"wheel_speeds must be a non-empty list of positive numbers, got {w}")
        if w.size > 1 and not np.all(np.diff(w) > 0):
            raise ValueError(f"wheel_speeds must be strictly increasing, got {w}")
        N = np.asarray(self.wheel_signs).shape[0]
        if g.shape != (w.size, N, 4 * N):
            raise ValueError(f"gains must have shape ({w.size}, {N}, {4 * N}), got {g.shape}")
        if not np.all(np.isfinite(g)):
            raise ValueError("gains contain non-finite values")

    @property
    def num_wheels(self) -> int:
        return int(np.asarray(self.wheel_signs).shape[0])

    @property
    def period_s(self) -> float:
        return 1.0 / float(self.control_rate_hz)

    # ------------------------------------------------------------------ evaluation
    def gain(self, sigma: float) -> tuple[np.ndarray, int]:
        """``(K [N, 4N], flags)`` at schedule variable ``sigma`` [rad/s] (module docstring)."""
        w = np.asarray(self.wheel_speeds, dtype=float)
        g = np.asarray(self.gains, dtype=float)
        sigma = float(sigma)
        if not np.isfinite(sigma):
            raise ValueError(f"schedule variable sigma must be finite, got {sigma}")
        if sigma <= w[0]:
            return g[0].copy(), BELOW if sigma < w[0] else 0
        if sigma >= w[-1]:
            return g[-1].copy(), ABOVE if sigma > w[-1] else 0
        k = int(np.searchsorted(w, sigma, side="right")) - 1
        a = (sigma - w[k]) / (w[k + 1] - w[k])
        return (1.0 - a) * g[k] + a * g[k + 1], 0

    def wheel_state(self, F, slip, phi_s: float = 0.0) -> np.ndarray:
        """``[4N]`` network state from each wheel's force ``F [N]`` and slip ``[N]``."""
        theta = self.roller_angle + np.asarray(self.wheel_signs, dtype=float) * phi_s
        c, s = np.cos(theta), np.sin(theta)
        F, slip = np.asarray(F, dtype=float), np.asarray(slip, dtype=float)
        return np.stack([F * c, F * s, slip * c, slip * s], axis=-1).reshape(-1)

    def torque(self, F, slip, F_ref, slip_ref, omega, phi_s: float = 0.0
               ) -> tuple[np.ndarray, int]:
        """``(T [N] N m, flags)``: the torque command of one control period from the measured
        forces ``F [N]`` (N), slips ``[N]``, the upper layer's references ``F_ref``, ``slip_ref``
        and the wheel speeds ``omega [N]`` (rad/s); ``phi_s``: the heading the gains are
        referred to (0 for an exported schedule)."""
        N = self.num_wheels
        for name, v in (("F", F), ("slip", slip), ("F_ref", F_ref), ("slip_ref", slip_ref),
                        ("omega", omega)):
            if np.shape(v) != (N,):
                raise ValueError(f"{name} must have shape ({N},), got {np.shape(v)}")
            if not np.all(np.isfinite(np.asarray(v, dtype=float))):
                raise ValueError(f"{name} contains non-finite values")
        K, flags = self.gain(float(np.mean(np.abs(np.asarray(omega, dtype=float)))))
        e = self.wheel_state(F, slip, phi_s) - self.wheel_state(F_ref, slip_ref, phi_s)
        T = self.feedforward_gain * np.asarray(F_ref, dtype=float) + K @ e
        lim = float(self.torque_limit)
        if np.any(np.abs(T) > lim):
            flags |= SATURATED
        return np.clip(T, -lim, lim), flags

    # ------------------------------------------------------------------ storage
    def to_dict(self) -> dict:
        """The JSON form (``gains.json``'s ``"controller"``): numbers as lists, and the
        conventions written next to them."""
        return {
            "format": FORMAT,
            "conventions": CONVENTIONS,
            "state_order": [f"{name} [{unit}]" for name, unit in STATE_ORDER],
            "units": {"gains": "N m per state unit (N, N, -, -)", "wheel_speeds": "rad/s",
                      "control_rate_hz": "Hz", "torque_limit": "N m",
                      "feedforward_gain": "m (r sin alpha)", "roller_angle": "rad"},
            "num_wheels": self.num_wheels,
            "control_rate_hz": float(self.control_rate_hz),
            "wheel_speeds": np.asarray(self.wheel_speeds, dtype=float).tolist(),
            "gains": np.asarray(self.gains, dtype=float).tolist(),
            "spectral_radius": np.asarray(self.spectral_radius, dtype=float).tolist(),
            "min_stable_rate_hz": np.asarray(self.min_stable_rate_hz, dtype=float).tolist(),
            "feedforward_gain": float(self.feedforward_gain),
            "roller_angle": float(self.roller_angle),
            "wheel_signs": np.asarray(self.wheel_signs, dtype=int).tolist(),
            "torque_limit": float(self.torque_limit),
            "info": self.info,
        }

    @classmethod
    def from_dict(cls, d: dict) -> GainSchedule:
        if d.get("format") != FORMAT:
            raise ValueError(f"not a {FORMAT} export (format {d.get('format')!r})")
        return cls(wheel_speeds=np.asarray(d["wheel_speeds"], dtype=float),
                   gains=np.asarray(d["gains"], dtype=float),
                   control_rate_hz=float(d["control_rate_hz"]),
                   spectral_radius=np.asarray(d["spectral_radius"], dtype=float),
                   min_stable_rate_hz=np.asarray(d["min_stable_rate_hz"], dtype=float),
                   feedforward_gain=float(d["feedforward_gain"]),
                   roller_angle=float(d["roller_angle"]),
                   wheel_signs=np.asarray(d["wheel_signs"], dtype=int),
                   torque_limit=float(d["torque_limit"]), info=dict(d.get("info", {})))

    def save_npz(self, path) -> None:
        """``controller.npz`` (a path or a binary file): the arrays, the scalars, and ``meta``
        (the JSON form without the arrays: conventions, units, info)."""
        d = self.to_dict()
        arrays = {k: np.asarray(d.pop(k)) for k in ("wheel_speeds", "gains", "spectral_radius",
                                                     "min_stable_rate_hz", "wheel_signs")}
        np.savez(path, **arrays, meta=np.asarray(json.dumps(d)))


def load(path) -> GainSchedule:
    """A :class:`GainSchedule` from ``controller.npz``, ``gains.json`` (its ``"controller"``
    block) or a JSON file holding that block alone."""
    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            d = json.loads(str(z["meta"]))
            for k in ("wheel_speeds", "gains", "spectral_radius", "min_stable_rate_hz",
                      "wheel_signs"):
                d[k] = z[k]
        return GainSchedule.from_dict(d)
    data = json.loads(path.read_text())
    if "controller" in data and "format" not in data:
        data = data["controller"]
        if "error" in data:
            raise ValueError(f"{path}: the export was refused: {data['error']}")
    return GainSchedule.from_dict(data)
