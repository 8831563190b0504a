"""Joint trajectories as the robot executes them: C1 cubic Hermite splines through the waypoints.

A :class:`~telepick.messages.Trajectory` gives waypoints and times, optionally velocities. Where
velocities are missing they are chosen as the controller would blend (monotone: zero where a
joint turns back, the harmonic mean of the neighbouring slopes elsewhere, zero at both ends), so
a joint never overshoots a waypoint. :func:`check_limits` samples the spline at the control rate
and refuses anything beyond the joint limits with a message naming joint, time and value;
:func:`time_parameterise` picks segment durations that stay within them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from telepick.errors import InputError

from .kinematics import JointLimits

__all__ = ["JointSpline", "TrajectoryRejected", "check_limits", "monotone_velocities", "time_parameterise"]


class TrajectoryRejected(InputError):
    """A trajectory the robot will not execute (limits, joint names, start far from the arm)."""


def monotone_velocities(times: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Waypoint velocities that keep each joint monotone between waypoints (Fritsch-Carlson)."""
    k = len(times)
    velocities = np.zeros_like(positions)
    if k < 3:
        return velocities
    slopes = np.diff(positions, axis=0) / np.diff(times)[:, None]
    left, right = slopes[:-1], slopes[1:]
    same_sign = left * right > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        harmonic = np.where(same_sign, 2 * left * right / (left + right), 0.0)
    velocities[1:-1] = np.nan_to_num(harmonic)
    return velocities


@dataclass(frozen=True)
class JointSpline:
    """Piecewise cubic Hermite joint motion; evaluates position, velocity, acceleration."""

    times: np.ndarray  # K
    positions: np.ndarray  # K x N
    velocities: np.ndarray  # K x N

    @classmethod
    def through(cls, times: np.ndarray, positions: np.ndarray, velocities: np.ndarray | None = None) -> JointSpline:
        times = np.asarray(times, dtype=float)
        positions = np.asarray(positions, dtype=float)
        if velocities is None:
            velocities = monotone_velocities(times, positions)
        return cls(times, positions, np.asarray(velocities, dtype=float))

    @property
    def duration_s(self) -> float:
        return float(self.times[-1])

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Positions, velocities and accelerations at time(s) ``t`` (clamped to the ends)."""
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=float)), self.times[0], self.times[-1])
        if len(self.times) == 1:
            zeros = np.zeros((len(t), self.positions.shape[1]))
            return np.repeat(self.positions, len(t), axis=0), zeros, zeros
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        h = (self.times[i + 1] - self.times[i])[:, None]
        s = ((t - self.times[i])[:, None]) / h
        p0, p1 = self.positions[i], self.positions[i + 1]
        m0, m1 = self.velocities[i] * h, self.velocities[i + 1] * h
        s2, s3 = s * s, s * s * s
        pos = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (-2 * s3 + 3 * s2) * p1 + (s3 - s2) * m1
        vel = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (-6 * s2 + 6 * s) * p1 + (3 * s2 - 2 * s) * m1) / h
        acc = ((12 * s - 6) * p0 + (6 * s - 4) * m0 + (-12 * s + 6) * p1 + (6 * s - 2) * m1) / (h * h)
        return pos, vel, acc


def check_limits(
    spline: JointSpline,
    limits: JointLimits,
    joint_names: list[str],
    *,
    rate_hz: float = 500.0,
    tolerance: float = 1e-3,
) -> None:
    """Raise :class:`TrajectoryRejected` if the motion leaves the joint limits anywhere."""
    count = max(int(np.ceil(spline.duration_s * rate_hz)) + 1, 2)
    t = np.linspace(0.0, spline.duration_s, count)
    # Also the instants just after each waypoint, where a Hermite acceleration peaks.
    t = np.union1d(t, np.clip(spline.times + 1e-9, 0, spline.duration_s))
    pos, vel, acc = spline.sample(t)
    checks = [
        ("position", pos, limits.lower_rad, limits.upper_rad, "rad"),
        ("velocity", vel, -limits.velocity_rad_s, limits.velocity_rad_s, "rad/s"),
        ("acceleration", acc, -limits.acceleration_rad_s2, limits.acceleration_rad_s2, "rad/s^2"),
    ]
    for what, values, low, high, unit in checks:
        margin = tolerance * np.maximum(np.abs(low), np.abs(high))
        bad = (values < low - margin) | (values > high + margin)
        if bad.any():
            row, joint = np.argwhere(bad)[0]
            value = values[row, joint]
            limit = high[joint] if value > 0 else low[joint]
            raise TrajectoryRejected(
                f"trajectory exceeds the {what} limit of {joint_names[joint]}: {value:.4g} {unit} "
                f"at t={t[row]:.3f} s (limit {limit:.4g} {unit})"
            )


def time_parameterise(
    positions: np.ndarray,
    limits: JointLimits,
    *,
    speed_fraction: float = 0.5,
    min_segment_s: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """Waypoint times (from 0) and velocities for a path that stays within the limits.

    Each segment first gets the time its largest joint move takes at ``speed_fraction`` of the
    velocity limit (and at least ``min_segment_s``); then every segment whose sampled velocity or
    acceleration still breaks ``speed_fraction`` of a limit is slowed down until none does.
    """
    positions = np.asarray(positions, dtype=float)
    if len(positions) < 2:
        return np.zeros(len(positions)), np.zeros_like(positions)
    v_max = speed_fraction * limits.velocity_rad_s
    a_max = speed_fraction * limits.acceleration_rad_s2
    steps = np.abs(np.diff(positions, axis=0))
    durations = np.maximum((steps / v_max).max(axis=1) * 1.5, min_segment_s)
    # Rest-to-rest cubic: peak acceleration 6 d / T^2.
    durations = np.maximum(durations, np.sqrt(6 * steps / a_max).max(axis=1))
    for _ in range(50):
        times = np.r_[0.0, np.cumsum(durations)]
        spline = JointSpline.through(times, positions)
        t = np.linspace(0, times[-1], max(int(times[-1] * 200), 2 * len(times)))
        t = np.union1d(t, times + 1e-9)
        _, vel, acc = spline.sample(t)
        excess = np.maximum((np.abs(vel) / v_max).max(axis=1), np.sqrt((np.abs(acc) / a_max).max(axis=1)))
        segment = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(durations) - 1)
        worst = np.zeros(len(durations))
        np.maximum.at(worst, segment, excess)
        if worst.max() <= 1.0 + 1e-6:
            return times, spline.velocities
        durations = durations * np.maximum(worst, 1.0) ** 1.0 * np.where(worst > 1.0, 1.02, 1.0)
    times = np.r_[0.0, np.cumsum(durations)]
    return times, JointSpline.through(times, positions).velocities
