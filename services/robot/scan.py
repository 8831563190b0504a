"""The default scan path: the wrist camera orbits the table, looking at it, in joint waypoints.

The hanging UR5e sits above the table's centre, so an orbit is natural: camera positions on
rings around the vertical axis through the base, each looking at a point on the table top (one
ring looks across the centre at the far side, one looks outwards at the edges). The camera
poses become joint waypoints by IK, each seeded with the previous solution so that the path
stays on one arm branch and is continuous; :func:`scan_trajectory` times it within the limits.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .kinematics import JointLimits, RobotModel, ur5e_limits
from .trajectory import time_parameterise

__all__ = [
    "DEFAULT_TOOL0_FROM_CAMERA",
    "HOME_POSITIONS_RAD",
    "ScanRing",
    "default_rings",
    "look_at",
    "scan_camera_poses",
    "scan_trajectory",
    "scan_waypoints",
    "tool0_from_camera",
]

# Arm pose at start: the first view of the default scan (elbow up, camera looking down).
HOME_POSITIONS_RAD = (-0.5719, 1.3996, -2.8793, -0.2110, 1.6477, 0.5673)


def tool0_from_camera(
    translation_m: tuple[float, float, float] = (0.0, -0.075, 0.045),
    rotation_rpy_deg: tuple[float, float, float] = (15.0, 0.0, 0.0),
) -> np.ndarray:
    """Hand-eye transform: the camera's optical frame (x right, y down, z forward) in ``tool0``.

    Default: a ZED-mini-sized camera beside the gripper, 75 mm off the tool axis, looking along
    the approach direction tilted 15 deg away from the gripper so the fingers stay out of view.
    """
    r, p, y = np.deg2rad(rotation_rpy_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, :3] = rz @ ry @ rx
    pose[:3, 3] = translation_m
    return pose


DEFAULT_TOOL0_FROM_CAMERA = tool0_from_camera()


def look_at(eye: np.ndarray, target: np.ndarray, up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_camera`` of an optical frame at ``eye`` looking at ``target`` (image up = up)."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, :3] = np.c_[x, np.cross(z, x), z]
    pose[:3, 3] = eye
    return pose


@dataclass(frozen=True)
class ScanRing:
    """Camera positions on a circle around the base axis, looking at a circle on the table."""

    radius_m: float
    height_above_table_m: float
    target_radius_m: float  # negative: the look-at point lies across the centre
    views: int
    start_deg: float = 0.0
    sweep_deg: float = 330.0


def default_rings() -> list[ScanRing]:
    """Two rings looking outwards (the arm hangs from the centre, behind the camera).

    The first looks down almost vertically, so its views reach across the table's centre; the
    second looks obliquely at the table's edges and the sides of the objects.
    """
    return [
        ScanRing(radius_m=0.30, height_above_table_m=0.50, target_radius_m=0.36, views=12, sweep_deg=-330.0),
        ScanRing(radius_m=0.36, height_above_table_m=0.42, target_radius_m=0.75, views=12, start_deg=-345.0, sweep_deg=330.0),
    ]


def scan_camera_poses(
    *, world_from_base: np.ndarray, table_height_m: float, rings: list[ScanRing] | None = None
) -> list[np.ndarray]:
    """``world_from_camera`` of every view of the scan, ring after ring."""
    centre = world_from_base[:2, 3]
    poses = []
    for ring in rings or default_rings():
        for angle in np.deg2rad(ring.start_deg + np.linspace(0.0, ring.sweep_deg, ring.views)):
            direction = np.array([np.cos(angle), np.sin(angle)])
            eye = np.r_[centre + ring.radius_m * direction, table_height_m + ring.height_above_table_m]
            target = np.r_[centre + ring.target_radius_m * direction, table_height_m]
            poses.append(look_at(eye, target))
    return poses


def scan_waypoints(
    model: RobotModel,
    *,
    world_from_base: np.ndarray,
    table_height_m: float,
    tool0_from_camera: np.ndarray = DEFAULT_TOOL0_FROM_CAMERA,
    rings: list[ScanRing] | None = None,
    seed: np.ndarray | None = None,
    limits: JointLimits | None = None,
) -> np.ndarray:
    """Joint waypoints (Kx6) that put the camera at each scan pose; unreachable views are skipped."""
    limits = limits or ur5e_limits()
    base_from_world = np.linalg.inv(world_from_base)
    q = np.array(HOME_POSITIONS_RAD if seed is None else seed, dtype=float)
    waypoints: list[np.ndarray] = []
    for ring in rings or default_rings():
        poses = scan_camera_poses(world_from_base=world_from_base, table_height_m=table_height_m, rings=[ring])
        for index, world_from_camera in enumerate(poses):
            target = base_from_world @ world_from_camera
            solution = None
            if index > 0:
                solution = model.inverse_kinematics(target, tool0_from_target=tool0_from_camera, seed=q, limits=limits)
            if solution is None or np.abs(solution - q).max() > 1.0:
                # The first view picks the arm's branch; later ones stay near the last view.
                solution = _best_branch(
                    model, target, tool0_from_camera, world_from_base, q, limits, first=index == 0 and not waypoints
                )
            if solution is None:
                continue  # unreachable on this branch: leave the view out
            waypoints.append(solution)
            q = solution
    if len(waypoints) < 2:
        raise ValueError("the scan path is not reachable from this mount")
    return np.array(waypoints)


def _unwrap(q: np.ndarray, near: np.ndarray, limits: JointLimits) -> np.ndarray:
    """The same pose with each joint turned by whole turns to lie nearest ``near`` (in limits)."""
    q = q.copy()
    for j in range(len(q)):
        turned = q[j] + 2 * np.pi * np.round((near[j] - q[j]) / (2 * np.pi))
        if limits.lower_rad[j] <= turned <= limits.upper_rad[j]:
            q[j] = turned
    return q


def _best_branch(
    model: RobotModel,
    target: np.ndarray,
    tool0_from_camera: np.ndarray,
    world_from_base: np.ndarray,
    previous: np.ndarray,
    limits: JointLimits,
    *,
    first: bool,
) -> np.ndarray | None:
    """IK from a grid of seeds: the first view takes the branch that keeps the elbow highest
    (away from the table, out of the camera's view); later ones the branch nearest the last."""
    best, best_score = None, np.inf
    for lift, elbow, wrist_1, wrist_2 in itertools.product(
        (-0.5, -1.0, -1.5, -2.0, -2.5), (-2.2, -1.2, 1.2, 2.2), (-1.5, 0.0, 1.5), (-1.57, 1.57)
    ):
        seed = np.array([previous[0], lift, elbow, wrist_1, wrist_2, previous[5]])
        solution = model.inverse_kinematics(target, tool0_from_target=tool0_from_camera, seed=seed, limits=limits)
        if solution is None:
            continue
        solution = _unwrap(solution, previous, limits)
        if first:
            heights = (world_from_base[:3, :3] @ model.joint_origins(solution).T)[2]
            score = -heights[2]  # the elbow joint's height, negated
        else:
            score = float(np.abs(solution - previous).max())
        if score < best_score:
            best, best_score = solution, score
    return best


def scan_trajectory(
    model: RobotModel,
    start_rad: np.ndarray,
    *,
    world_from_base: np.ndarray,
    table_height_m: float,
    tool0_from_camera: np.ndarray = DEFAULT_TOOL0_FROM_CAMERA,
    rings: list[ScanRing] | None = None,
    limits: JointLimits | None = None,
    speed_fraction: float = 0.25,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Times, positions and velocities from ``start_rad`` through the scan, within the limits."""
    limits = limits or ur5e_limits()
    waypoints = scan_waypoints(
        model,
        world_from_base=world_from_base,
        table_height_m=table_height_m,
        tool0_from_camera=tool0_from_camera,
        rings=rings,
        seed=np.asarray(start_rad),
        limits=limits,
    )
    positions = np.vstack([np.asarray(start_rad, dtype=float), waypoints])
    times, velocities = time_parameterise(positions, limits, speed_fraction=speed_fraction, min_segment_s=0.6)
    return times, positions, velocities
