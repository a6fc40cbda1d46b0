"""Reference trajectories ``x_d(t), y_d(t), phi_d(t)`` for the upper layer, as plain data.

A :class:`Trajectory` is a list of waypoints ``pose [K, 3]`` reached at times ``t [K]``
(strictly increasing); between waypoints the reference follows a minimum-jerk (quintic) blend,
so position, velocity and acceleration are continuous and start and end at rest. Being data,
a trajectory is vmappable, mirrorable and checkable; :func:`reference_at` is pure jnp.

The named maneuvers of ``experiments/maneuvers.py`` are built here: straight, diagonal (the
mecanum party trick: translate at 45 degrees without turning), rotate in place, and a square
with a 90 degree heading change at every corner.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jax import Array

from jglocal.params import is_concrete

__all__ = [
    "Trajectory",
    "Reference",
    "reference_at",
    "check_trajectory",
    "mirror",
    "time_scaled",
    "with_hold",
    "padded",
    "duration",
    "straight",
    "diagonal",
    "rotate_in_place",
    "square",
    "MANEUVERS",
    "maneuver",
]


class Trajectory(NamedTuple):
    """Waypoints ``pose [K, 3] = (x, y, phi)`` (m, m, rad) reached at times ``t [K]`` (s)."""

    t: Array
    pose: Array


class Reference(NamedTuple):
    """The reference at one time: ``pose, vel, acc``, each ``[3]`` (world frame)."""

    pose: Array
    vel: Array
    acc: Array


def _min_jerk(s: Array) -> tuple[Array, Array, Array]:
    """``10 s^3 - 15 s^4 + 6 s^5`` and its first two derivatives in ``s``."""
    return (s ** 3 * (10 - 15 * s + 6 * s ** 2), 30 * s ** 2 * (1 - s) ** 2,
            60 * s * (1 - s) * (1 - 2 * s))


def reference_at(traj: Trajectory, t: Array) -> Reference:
    """Reference pose, velocity and acceleration at time ``t`` (scalar). Before ``t[0]`` the
    first waypoint holds, after ``t[-1]`` the last."""
    times = jnp.asarray(traj.t)
    poses = jnp.asarray(traj.pose)
    k = jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)
    t0, t1 = times[k], times[k + 1]
    duration = t1 - t0
    s = jnp.clip((t - t0) / duration, 0.0, 1.0)
    h, dh, ddh = _min_jerk(s)
    delta = poses[k + 1] - poses[k]
    return Reference(pose=poses[k] + h * delta, vel=dh * delta / duration,
                     acc=ddh * delta / duration ** 2)


def check_trajectory(traj: Trajectory) -> None:
    """Shapes, finiteness and increasing times; ``ValueError`` names the waypoint."""
    t = np.asarray(traj.t, dtype=float) if is_concrete(traj) else None
    if np.ndim(traj.t) != 1 or np.shape(traj.t)[0] < 2:
        raise ValueError(f"trajectory.t must be 1-D with >= 2 waypoints, got {np.shape(traj.t)}")
    K = np.shape(traj.t)[0]
    if tuple(np.shape(traj.pose)) != (K, 3):
        raise ValueError(f"trajectory.pose must have shape ({K}, 3), got {np.shape(traj.pose)}")
    if t is None:
        return
    pose = np.asarray(traj.pose, dtype=float)
    for name, arr in (("trajectory.t", t), ("trajectory.pose", pose)):
        if not np.all(np.isfinite(arr)):
            k = int(np.argwhere(~np.isfinite(arr))[0, 0])
            raise ValueError(f"{name} contains non-finite values at waypoint {k}")
    if not np.all(np.diff(t) > 0):
        k = int(np.argwhere(~(np.diff(t) > 0))[0, 0])
        raise ValueError(f"trajectory.t must be strictly increasing (waypoints {k} and {k + 1})")


def mirror(traj: Trajectory) -> Trajectory:
    """Mirror image in the x axis: ``(x, y, phi) -> (x, -y, -phi)``."""
    return traj._replace(pose=jnp.asarray(traj.pose) * jnp.asarray([1.0, -1.0, -1.0]))


def time_scaled(traj: Trajectory, factor: float) -> Trajectory:
    """The same maneuver ``factor`` times as long: waypoint times scaled by ``s = factor`` and
    every coordinate (headings too) by ``s**2``. Velocities scale by ``s`` and accelerations not
    at all, so the friction the reference asks for is unchanged (a short stand-in for a long
    run). ``factor = 1`` returns ``traj`` as it is."""
    s = float(factor)
    if not (np.isfinite(s) and s > 0):
        raise ValueError(f"time scale factor must be finite and > 0, got {factor}")
    if s == 1.0:
        return traj
    return Trajectory(t=jnp.asarray(traj.t) * s, pose=jnp.asarray(traj.pose) * s * s)


def with_hold(traj: Trajectory, seconds: float, waypoints: int = 1) -> Trajectory:
    """``traj`` with ``waypoints`` hold waypoints (the last pose) appended, evenly spaced over
    ``seconds`` after the last one: the same reference (a trajectory holds its last pose
    anyway), now defined ``seconds`` longer and with more waypoints."""
    if not (np.isfinite(seconds) and seconds > 0):
        raise ValueError(f"hold seconds must be finite and > 0, got {seconds}")
    if not (isinstance(waypoints, int) and waypoints >= 1):
        raise ValueError(f"waypoints must be a positive int, got {waypoints!r}")
    t = jnp.asarray(traj.t)
    pose = jnp.asarray(traj.pose)
    extra = t[-1] + float(seconds) * jnp.arange(1, waypoints + 1, dtype=t.dtype) / waypoints
    return Trajectory(t=jnp.concatenate([t, extra]),
                      pose=jnp.concatenate([pose, jnp.repeat(pose[-1:], waypoints, axis=0)]))


def padded(traj: Trajectory, num_waypoints: int, spacing: float = 1.0) -> Trajectory:
    """The same reference with exactly ``num_waypoints`` waypoints: hold waypoints ``spacing``
    seconds apart appended after the last one (:func:`with_hold`), so that trajectories of
    different lengths share one shape (one compiled simulation)."""
    K = int(np.shape(traj.t)[0])
    if num_waypoints < K:
        raise ValueError(f"cannot pad a trajectory of {K} waypoints to {num_waypoints}")
    if num_waypoints == K:
        return traj
    extra = num_waypoints - K
    return with_hold(traj, spacing * extra, waypoints=extra)


def _traj(times, poses) -> Trajectory:
    return Trajectory(t=jnp.asarray(times, dtype=float), pose=jnp.asarray(poses, dtype=float))


def straight(distance: float = 2.0, duration: float = 4.0, hold: float = 1.0) -> Trajectory:
    """Forward ``distance`` m along x in ``duration`` s, then hold."""
    return _traj([0.0, duration, duration + hold], [[0, 0, 0], [distance, 0, 0],
                                                     [distance, 0, 0]])


def diagonal(distance: float = 2.0, duration: float = 4.0, hold: float = 1.0) -> Trajectory:
    """``distance`` m at 45 degrees to the heading, heading fixed (only mecanum wheels can)."""
    d = distance / np.sqrt(2.0)
    return _traj([0.0, duration, duration + hold], [[0, 0, 0], [d, d, 0], [d, d, 0]])


def rotate_in_place(angle: float = np.pi / 2, duration: float = 3.0,
                    hold: float = 1.0) -> Trajectory:
    """Turn by ``angle`` rad about the centre, no translation."""
    return _traj([0.0, duration, duration + hold], [[0, 0, 0], [0, 0, angle], [0, 0, angle]])


def square(side: float = 1.0, leg_time: float = 2.0, turn_time: float = 1.0,
           hold: float = 1.0) -> Trajectory:
    """A ``side`` m square counter-clockwise; at each corner the vehicle stops and turns 90
    degrees so that it always drives forward along the next side."""
    times, poses = [0.0], [[0.0, 0.0, 0.0]]
    corners = [(side, 0.0), (side, side), (0.0, side), (0.0, 0.0)]
    t, phi = 0.0, 0.0
    for k, (x, y) in enumerate(corners):
        t += leg_time
        times.append(t)
        poses.append([x, y, phi])
        if k < len(corners) - 1:
            t += turn_time
            phi += np.pi / 2
            times.append(t)
            poses.append([x, y, phi])
    times.append(t + hold)
    poses.append(poses[-1])
    return _traj(times, poses)


MANEUVERS = {
    "straight": straight,
    "diagonal": diagonal,
    "rotate": rotate_in_place,
    "square": square,
}


def maneuver(name: str) -> Trajectory:
    """A named maneuver with its default parameters (``straight``, ``diagonal``, ``rotate``,
    ``square``); ``ValueError`` names an unknown one."""
    if name not in MANEUVERS:
        raise ValueError(f"unknown maneuver {name!r}; known: {', '.join(MANEUVERS)}")
    return MANEUVERS[name]()


def duration(traj: Trajectory) -> float:
    """Time of the last waypoint (s)."""
    return float(np.asarray(traj.t)[-1])
