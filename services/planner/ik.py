"""Inverse kinematics of the UR5e: every closed-form branch, refined, within the joint limits.

The UR5e's wrist is not spherical but its three parallel middle axes give a closed form
(Hawkins, "Analytic inverse kinematics for the Universal Robots UR-5/UR-10 arms", 2013): up to
eight solutions (shoulder left/right x wrist up/down x elbow up/down). Each is polished with a
few damped least-squares steps on the Pinocchio model (:meth:`RobotModel.inverse_kinematics`,
the same model the robot and the collision checker use), every joint is turned by whole turns
to lie nearest the current configuration where the limits allow, and the solutions come back
sorted by their distance to it. Where the closed form fails (numerically at a singularity) the
numeric solver runs from several seeds instead, so "multi-seed IK" is the fallback, not the rule.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from telepick.robot.kinematics import DH_A, DH_ALPHA, DH_D, JointLimits, RobotModel, ur5e_limits

__all__ = ["IkSolver", "analytic_solutions", "analytic_solutions_batch", "nearest_turn", "nearest_turn_batch"]

# base_link = the DH base turned half a turn about z (see telepick.robot.kinematics).
_BASE_LINK_FROM_DH_BASE = np.diag([-1.0, -1.0, 1.0, 1.0])

# Seeds of the numeric fallback: the eight branches' typical angles.
_FALLBACK_SEEDS = [
    np.array([0.0, lift, elbow, wrist, w2, 0.0])
    for lift, elbow, wrist, w2 in itertools.product((-1.2, -2.2), (1.6, -1.6), (-1.5,), (1.57, -1.57))
]


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])


def analytic_solutions(dh_base_from_flange: np.ndarray, *, q6_default: float = 0.0) -> list[np.ndarray]:
    """Every closed-form solution (angles in (-pi, pi]) for a flange pose in the DH base frame.

    ``q6_default`` is used for the last joint where the wrist is singular (q5 = 0), where any
    q6 works. The result is not checked against limits or refined; see :class:`IkSolver`.
    """
    t = np.asarray(dh_base_from_flange, dtype=float)
    d1, d4, d5, d6 = DH_D[0], DH_D[3], DH_D[4], DH_D[5]
    a2, a3 = DH_A[1], DH_A[2]
    p05 = t @ np.array([0.0, 0.0, -d6, 1.0])
    radius = float(np.hypot(p05[0], p05[1]))
    if radius < abs(d4):
        return []  # the wrist centre lies inside the shoulder's cylinder: unreachable
    psi = np.arctan2(p05[1], p05[0])
    phi = np.arccos(np.clip(d4 / radius, -1.0, 1.0))
    t60 = np.linalg.inv(t)
    solutions = []
    for q1 in (psi + phi + np.pi / 2, psi - phi + np.pi / 2):
        s1, c1 = np.sin(q1), np.cos(q1)
        cos5 = (t[0, 3] * s1 - t[1, 3] * c1 - d4) / d6
        if abs(cos5) > 1.0 + 1e-9:
            continue
        acos5 = np.arccos(np.clip(cos5, -1.0, 1.0))
        for q5 in (acos5, -acos5):
            s5 = np.sin(q5)
            if abs(s5) < 1e-8:
                q6 = q6_default
            else:
                q6 = np.arctan2((-t60[1, 0] * s1 + t60[1, 1] * c1) / s5, (t60[0, 0] * s1 - t60[0, 1] * c1) / s5)
            t01 = _dh(q1, d1, 0.0, DH_ALPHA[0])
            t45 = _dh(q5, d5, 0.0, DH_ALPHA[4])
            t56 = _dh(q6, d6, 0.0, DH_ALPHA[5])
            t14 = np.linalg.inv(t01) @ t @ np.linalg.inv(t45 @ t56)
            p13 = (t14 @ np.array([0.0, -d4, 0.0, 1.0]))[:3]
            length = float(np.linalg.norm(p13))
            cos3 = (length**2 - a2**2 - a3**2) / (2 * a2 * a3)
            if abs(cos3) > 1.0 + 1e-9:
                continue
            acos3 = np.arccos(np.clip(cos3, -1.0, 1.0))
            for q3 in (acos3, -acos3):
                q2 = -np.arctan2(p13[1], -p13[0]) + np.arcsin(np.clip(a3 * np.sin(q3) / length, -1.0, 1.0))
                t12 = _dh(q2, 0.0, a2, DH_ALPHA[1])
                t23 = _dh(q3, 0.0, a3, DH_ALPHA[2])
                t34 = np.linalg.inv(t12 @ t23) @ t14
                q4 = np.arctan2(t34[1, 0], t34[0, 0])
                q = np.array([q1, q2, q3, q4, q5, q6])
                solutions.append(np.arctan2(np.sin(q), np.cos(q)))
    return solutions


def nearest_turn(q: np.ndarray, near: np.ndarray, limits: JointLimits) -> np.ndarray | None:
    """``q`` with each joint turned by whole turns to lie nearest ``near``, or None if out of limits."""
    q = np.array(q, dtype=float)
    for j in range(len(q)):
        best = None
        for turns in np.round((near[j] - q[j]) / (2 * np.pi)) + np.array([0, -1, 1]):
            value = q[j] + 2 * np.pi * turns
            if limits.lower_rad[j] - 1e-9 <= value <= limits.upper_rad[j] + 1e-9:
                if best is None or abs(value - near[j]) < abs(best - near[j]):
                    best = value
        if best is None:
            return None
        q[j] = float(np.clip(best, limits.lower_rad[j], limits.upper_rad[j]))
    return q


def _dh_batch(theta: np.ndarray, d: float, a: float, alpha: float) -> np.ndarray:
    """:func:`_dh` for an array of angles: shape ``theta.shape + (4, 4)``."""
    ct, st = np.cos(theta), np.sin(theta)
    ca, sa = np.cos(alpha), np.sin(alpha)
    out = np.zeros((*np.shape(theta), 4, 4))
    out[..., 0, 0], out[..., 0, 1], out[..., 0, 2], out[..., 0, 3] = ct, -st * ca, st * sa, a * ct
    out[..., 1, 0], out[..., 1, 1], out[..., 1, 2], out[..., 1, 3] = st, ct * ca, -ct * sa, a * st
    out[..., 2, 1], out[..., 2, 2], out[..., 2, 3] = sa, ca, d
    out[..., 3, 3] = 1.0
    return out


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (``...x4x4``) without a general matrix inverse."""
    out = np.zeros_like(t)
    rotation_t = np.swapaxes(t[..., :3, :3], -1, -2)
    out[..., :3, :3] = rotation_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rotation_t, t[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def dh_forward_batch(q: np.ndarray) -> np.ndarray:
    """DH flange poses (``...x4x4``, DH base frame) of joint vectors ``...x6``."""
    q = np.asarray(q, dtype=float)
    pose = _dh_batch(q[..., 0], DH_D[0], DH_A[0], DH_ALPHA[0])
    for j in range(1, 6):
        pose = pose @ _dh_batch(q[..., j], DH_D[j], DH_A[j], DH_ALPHA[j])
    return pose


def analytic_solutions_batch(dh_base_from_flange: np.ndarray, *, q6_default: float | np.ndarray = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """:func:`analytic_solutions` for ``N`` poses at once: ``(N x 8 x 6 angles, N x 8 valid)``.

    Branch ``k = 4 * shoulder + 2 * wrist + elbow`` in the order :func:`analytic_solutions` lists
    them (it drops the invalid ones, this marks them), so a branch index means the same arm
    posture for every pose: what straight TCP lines need to stay on one branch.
    """
    t = np.asarray(dh_base_from_flange, dtype=float).reshape(-1, 4, 4)
    n = len(t)
    d1, d4, d5, d6 = DH_D[0], DH_D[3], DH_D[4], DH_D[5]
    a2, a3 = DH_A[1], DH_A[2]
    p05 = t[:, :3, 3] - d6 * t[:, :3, 2]
    radius = np.hypot(p05[:, 0], p05[:, 1])
    reach = radius >= abs(d4)
    psi = np.arctan2(p05[:, 1], p05[:, 0])
    phi = np.arccos(np.clip(d4 / np.maximum(radius, 1e-12), -1.0, 1.0))
    q1 = np.stack([psi + phi + np.pi / 2, psi - phi + np.pi / 2], axis=1)  # N x 2
    s1, c1 = np.sin(q1), np.cos(q1)
    cos5 = (t[:, 0, 3, None] * s1 - t[:, 1, 3, None] * c1 - d4) / d6
    ok5 = np.abs(cos5) <= 1.0 + 1e-9
    acos5 = np.arccos(np.clip(cos5, -1.0, 1.0))
    q5 = np.stack([acos5, -acos5], axis=2)  # N x 2 x 2
    s5 = np.sin(q5)
    # inv(t)[1,0] = t[0,1], inv(t)[1,1] = t[1,1], inv(t)[0,0] = t[0,0], inv(t)[0,1] = t[1,0]
    s1b, c1b = s1[:, :, None], c1[:, :, None]
    safe = np.where(np.abs(s5) < 1e-8, 1.0, s5)
    y = (-t[:, 0, 1, None, None] * s1b + t[:, 1, 1, None, None] * c1b) / safe
    x = (t[:, 0, 0, None, None] * s1b - t[:, 1, 0, None, None] * c1b) / safe
    default = np.broadcast_to(np.asarray(q6_default, dtype=float).reshape(-1, 1, 1), q5.shape)
    q6 = np.where(np.abs(s5) < 1e-8, default, np.arctan2(y, x))
    q1b = np.broadcast_to(q1[:, :, None], q5.shape)
    t01 = _dh_batch(q1b, d1, 0.0, DH_ALPHA[0])
    t45 = _dh_batch(q5, d5, 0.0, DH_ALPHA[4])
    t56 = _dh_batch(q6, d6, 0.0, DH_ALPHA[5])
    t14 = _rigid_inverse(t01) @ t[:, None, None] @ _rigid_inverse(t45 @ t56)  # N x 2 x 2 x 4 x 4
    p13 = t14[..., :3, :3] @ np.array([0.0, -d4, 0.0]) + t14[..., :3, 3]
    length = np.linalg.norm(p13, axis=-1)
    cos3 = (length**2 - a2**2 - a3**2) / (2 * a2 * a3)
    ok3 = np.abs(cos3) <= 1.0 + 1e-9
    acos3 = np.arccos(np.clip(cos3, -1.0, 1.0))
    q3 = np.stack([acos3, -acos3], axis=3)  # N x 2 x 2 x 2
    lengthb = length[..., None]
    q2 = -np.arctan2(p13[..., 1, None], -p13[..., 0, None]) + np.arcsin(
        np.clip(a3 * np.sin(q3) / np.maximum(lengthb, 1e-12), -1.0, 1.0)
    )
    t12 = _dh_batch(q2, 0.0, a2, DH_ALPHA[1])
    t23 = _dh_batch(q3, 0.0, a3, DH_ALPHA[2])
    t34 = _rigid_inverse(t12 @ t23) @ t14[:, :, :, None]
    q4 = np.arctan2(t34[..., 1, 0], t34[..., 0, 0])
    shape = q3.shape
    q = np.stack(
        [np.broadcast_to(q1[:, :, None, None], shape), q2, q3, q4,
         np.broadcast_to(q5[..., None], shape), np.broadcast_to(q6[..., None], shape)],
        axis=-1,
    )  # fmt: skip
    q = np.arctan2(np.sin(q), np.cos(q)).reshape(n, 8, 6)
    valid = (reach[:, None, None, None] & ok5[:, :, None, None] & ok3[..., None]) & np.ones(shape, dtype=bool)
    return q, valid.reshape(n, 8)


def nearest_turn_batch(q: np.ndarray, near: np.ndarray, limits: JointLimits) -> tuple[np.ndarray, np.ndarray]:
    """:func:`nearest_turn` for arrays (``near`` broadcasts to ``q``): ``(turned q, within limits)``."""
    q = np.asarray(q, dtype=float)
    near = np.broadcast_to(np.asarray(near, dtype=float), q.shape)
    base = np.round((near - q) / (2 * np.pi))
    options = q[..., None] + 2 * np.pi * (base[..., None] + np.array([0.0, -1.0, 1.0]))  # ... x 6 x 3
    lower, upper = limits.lower_rad[:, None] - 1e-9, limits.upper_rad[:, None] + 1e-9
    inside = (options >= lower) & (options <= upper)
    distance = np.where(inside, np.abs(options - near[..., None]), np.inf)
    pick = np.argmin(distance, axis=-1)
    turned = np.take_along_axis(options, pick[..., None], axis=-1)[..., 0]
    turned = np.clip(turned, limits.lower_rad, limits.upper_rad)
    ok = np.isfinite(np.take_along_axis(distance, pick[..., None], axis=-1)[..., 0]).all(axis=-1)
    return turned, ok


@dataclass
class IkSolver:
    """IK for a target frame given in the robot's base (``base_link``) frame.

    ``tool0_from_target`` says which frame is put at the target (the TCP by default).
    """

    model: RobotModel
    limits: JointLimits
    tool0_from_target: np.ndarray

    @classmethod
    def for_tcp(cls, model: RobotModel, limits: JointLimits | None = None) -> IkSolver:
        return cls(model, limits or ur5e_limits(), model.tool0_from_tcp.copy())

    def solve_all(self, base_from_target: np.ndarray, *, near: np.ndarray, tolerance_m: float = 1e-5) -> list[np.ndarray]:
        """Every solution within the limits, nearest (max joint change) to ``near`` first."""
        near = np.asarray(near, dtype=float)
        base_from_tool0 = np.asarray(base_from_target, dtype=float) @ np.linalg.inv(self.tool0_from_target)
        dh_target = np.linalg.inv(_BASE_LINK_FROM_DH_BASE) @ base_from_tool0
        candidates = analytic_solutions(dh_target, q6_default=float(near[5]))
        if not candidates:
            candidates = []
            for seed in [near, *_FALLBACK_SEEDS]:
                q = self.model.inverse_kinematics(
                    base_from_target, tool0_from_target=self.tool0_from_target, seed=seed, limits=None, iterations=100
                )
                if q is not None:
                    candidates.append(q)
        out: list[np.ndarray] = []
        for q in candidates:
            q = self._polish(q, base_from_target, tolerance_m)
            if q is None:
                continue
            q = nearest_turn(q, near, self.limits)
            if q is None:
                continue
            if not any(np.abs(q - other).max() < 1e-4 for other in out):
                out.append(q)
        out.sort(key=lambda q: float(np.abs(q - near).max()))
        return out

    def solve_batch(
        self, base_from_targets: np.ndarray, *, near: np.ndarray, tolerance_m: float = 1e-6
    ) -> tuple[np.ndarray, np.ndarray]:
        """Every branch for ``N`` target poses at once: ``(N x 8 x 6, N x 8 valid)``.

        The closed form, vectorised: each joint turned nearest ``near`` (``6`` or ``N x 6`` or
        ``N x 8 x 6``) within the limits, and checked by forward kinematics (a branch that misses
        the pose, e.g. at a singularity, is marked invalid rather than polished). Branch ``k``
        is the same arm posture for every pose (see :func:`analytic_solutions_batch`).
        """
        targets = np.asarray(base_from_targets, dtype=float).reshape(-1, 4, 4)
        near = np.asarray(near, dtype=float)
        base_from_tool0 = targets @ np.linalg.inv(self.tool0_from_target)
        dh_targets = np.linalg.inv(_BASE_LINK_FROM_DH_BASE) @ base_from_tool0
        q6_default = near[..., 5] if near.ndim == 2 else (near[..., 0, 5] if near.ndim == 3 else float(near[5]))
        q, valid = analytic_solutions_batch(dh_targets, q6_default=q6_default)
        reached = dh_forward_batch(q)
        error = np.linalg.norm(reached[..., :3, 3] - dh_targets[:, None, :3, 3], axis=-1)
        rotation_error = np.linalg.norm(reached[..., :3, :3] - dh_targets[:, None, :3, :3], axis=(-1, -2))
        valid &= (error < tolerance_m) & (rotation_error < 1e-4)
        if near.ndim == 2:
            near = near[:, None, :]
        q, inside = nearest_turn_batch(q, near, self.limits)
        return q, valid & inside

    def solve_line(
        self, q_start: np.ndarray, base_from_poses: np.ndarray, *, max_step_rad: float
    ) -> np.ndarray | None:
        """Joint path through ``K`` poses from ``q_start``: each the solution nearest the previous.

        None when a pose has no solution within ``max_step_rad`` (every joint) of the previous
        one: out of reach, or a branch flip that a straight line must not make.
        """
        q_start = np.asarray(q_start, dtype=float)
        solutions, valid = self.solve_batch(base_from_poses, near=q_start)
        path = [q_start]
        for candidates, ok in zip(solutions, valid, strict=True):
            if not ok.any():
                return None
            steps = np.abs(candidates[ok] - path[-1]).max(axis=1)
            best = int(np.argmin(steps))
            if steps[best] > max_step_rad:
                return None
            path.append(candidates[ok][best])
        return np.array(path)

    def solve(self, base_from_target: np.ndarray, *, near: np.ndarray) -> np.ndarray | None:
        """The solution nearest ``near`` (None: unreachable within the limits)."""
        solutions = self.solve_all(base_from_target, near=near)
        return solutions[0] if solutions else None

    def solve_near(self, base_from_target: np.ndarray, *, seed: np.ndarray) -> np.ndarray | None:
        """The solution on ``seed``'s branch (damped least squares from it): for smooth paths."""
        q = self.model.inverse_kinematics(
            base_from_target, tool0_from_target=self.tool0_from_target, seed=np.asarray(seed, dtype=float),
            limits=self.limits, iterations=60,
        )  # fmt: skip
        return q

    def _polish(self, q: np.ndarray, base_from_target: np.ndarray, tolerance_m: float) -> np.ndarray | None:
        """Check the closed form against the model's FK; a few numeric steps if it is off."""
        pose = self.model.base_from_tool0(q) @ self.tool0_from_target
        error = np.linalg.norm(pose[:3, 3] - base_from_target[:3, 3])
        rotation_error = np.linalg.norm(pose[:3, :3] - base_from_target[:3, :3])
        if error < tolerance_m and rotation_error < 1e-4:
            return q
        refined = self.model.inverse_kinematics(
            base_from_target, tool0_from_target=self.tool0_from_target, seed=q, limits=None, iterations=30
        )
        return refined
