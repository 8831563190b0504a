"""Time parameterisation of a joint polyline within the UR5e's velocity and acceleration limits.

The executed motion must stay on the polyline the collision checker validated, so the path is
followed exactly: it is cut where it turns (a corner sharper than ``corner_deg``, e.g. between
the segments of a simplified OMPL path), and each piece is run with a trapezoidal profile of
its path parameter, rest to rest. The parameter is "time at full speed" (each segment's length
is its slowest joint's move divided by that joint's velocity limit), so parameter speed 1 puts
at least one joint at its limit and none above; the parameter's acceleration is bounded so that
no joint exceeds its acceleration limit. The profile is sampled at ``rate_hz`` (positions on the
polyline, velocities by central differences), which the robot interpolates with cubic Hermite
splines; the result is checked with the robot's own limit check and slowed down until it passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from telepick.robot.kinematics import JointLimits
from telepick.robot.trajectory import JointSpline, TrajectoryRejected, check_limits

__all__ = ["TimedPath", "time_path"]


@dataclass(frozen=True)
class TimedPath:
    """Waypoints with times (from 0) and velocities; starts and ends at rest."""

    times_s: np.ndarray
    positions_rad: np.ndarray
    velocities_rad_s: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])


def _pieces(path: np.ndarray, scale: np.ndarray, corner_cos: float) -> list[np.ndarray]:
    """Split a polyline where it turns more than the corner angle (in limit-scaled joint space)."""
    steps = np.diff(path, axis=0) / scale
    norms = np.linalg.norm(steps, axis=1)
    keep = norms > 1e-12
    path = np.vstack([path[0], path[1:][keep]])
    steps = steps[keep]
    if len(steps) == 0:
        return [path[:1]]
    directions = steps / np.linalg.norm(steps, axis=1, keepdims=True)
    pieces, begin = [], 0
    for i in range(1, len(directions)):
        if float(directions[i - 1] @ directions[i]) < corner_cos:
            pieces.append(path[begin : i + 1])
            begin = i
    pieces.append(path[begin:])
    return pieces


def _trapezoid(length: float, speed: float, accel: float, times: np.ndarray) -> np.ndarray:
    """Parameter at ``times`` of a rest-to-rest trapezoid (triangle if short) over ``length``."""
    t_acc = speed / accel
    if accel * t_acc**2 > length:  # never reaches full speed
        t_acc = np.sqrt(length / accel)
        speed = accel * t_acc
        total = 2 * t_acc
    else:
        total = 2 * t_acc + (length - accel * t_acc**2) / speed
    t = np.clip(times, 0.0, total)
    s = np.where(
        t < t_acc,
        0.5 * accel * t**2,
        np.where(
            t < total - t_acc,
            0.5 * accel * t_acc**2 + speed * (t - t_acc),
            length - 0.5 * accel * (total - t) ** 2,
        ),
    )
    return s


def _duration(length: float, speed: float, accel: float) -> float:
    t_acc = speed / accel
    if accel * t_acc**2 > length:
        return 2 * float(np.sqrt(length / accel))
    return 2 * t_acc + (length - accel * t_acc**2) / speed


def time_path(
    path: np.ndarray,
    limits: JointLimits,
    *,
    velocity_fraction: float = 0.6,
    acceleration_rad_s2: float = 8.0,
    rate_hz: float = 100.0,
    corner_deg: float = 8.0,
) -> TimedPath:
    """Times and velocities that follow ``path`` (K x 6) within the limits, rest to rest."""
    path = np.asarray(path, dtype=float)
    velocity = velocity_fraction * np.asarray(limits.velocity_rad_s, dtype=float)
    accel = np.minimum(acceleration_rad_s2, np.asarray(limits.acceleration_rad_s2, dtype=float))
    corner_cos = float(np.cos(np.deg2rad(corner_deg)))
    slow = 1.0
    for _ in range(6):
        timed = _time_pieces(path, velocity / slow, accel / slow**2, rate_hz, corner_cos)
        try:
            check_limits(
                JointSpline.through(timed.times_s, timed.positions_rad, timed.velocities_rad_s),
                limits,
                [f"joint {j}" for j in range(path.shape[1])],
            )
            return timed
        except TrajectoryRejected:
            slow *= 1.25
    raise TrajectoryRejected("no timing within the joint limits was found for this path")


def _time_pieces(path: np.ndarray, velocity: np.ndarray, accel: np.ndarray, rate_hz: float, corner_cos: float) -> TimedPath:
    # Parameter acceleration bound: |q''_j| <= v_j * |s''| <= a_j.
    accel_s = float(np.min(accel / velocity))
    times = [np.zeros(1)]
    positions = [path[:1]]
    velocities = [np.zeros((1, path.shape[1]))]
    offset = 0.0
    for piece in _pieces(path, velocity, corner_cos):
        if len(piece) < 2:
            continue
        lengths = np.abs(np.diff(piece, axis=0) / velocity).max(axis=1)  # time at full speed
        cumulative = np.r_[0.0, np.cumsum(lengths)]
        total = _duration(float(cumulative[-1]), 1.0, accel_s)
        count = max(int(np.ceil(total * rate_hz)), 2)
        t = np.linspace(0.0, total, count + 1)
        s = _trapezoid(float(cumulative[-1]), 1.0, accel_s, t)
        q = np.column_stack([np.interp(s, cumulative, piece[:, j]) for j in range(piece.shape[1])])
        qd = np.zeros_like(q)
        qd[1:-1] = (q[2:] - q[:-2]) / (t[2:] - t[:-2])[:, None]
        times.append(offset + t[1:])
        positions.append(q[1:])
        velocities.append(qd[1:])
        offset += total
    return TimedPath(np.concatenate(times), np.vstack(positions), np.vstack(velocities))
