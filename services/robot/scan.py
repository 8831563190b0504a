"""The default scan path: the wrist camera orbits the table, looking at it, in joint waypoints.

The hanging UR5e sits above the table's centre, its shoulder only 16 cm under the ceiling, so the
views are chosen for what the arm can reach without touching the ceiling, the walls or itself
and without coming into the camera's view: camera positions on rings around the vertical axis
through the base, each looking at a point on the table top. The first ring looks almost straight
down from 33 cm above the table, close to the base axis, so its views overlap over the table's
centre; the second looks obliquely outwards at the edges and the sides of the objects. (A ring
higher up, with the camera looking down, is out of reach: the elbow would rise through the
ceiling, or hang in front of the camera.)

The camera poses become joint waypoints by IK on one arm branch (the one of
:data:`HOME_POSITIONS_RAD`): each view is reached by following the camera from the previous one
in small steps, so that the path stays on that branch and is continuous, and each joint's path
is then turned by whole turns to fit the limits and start nearest the arm. An ``is_valid``
callable (e.g. the planner's collision checker) may veto waypoints and the motion between them;
another branch is then tried. :func:`scan_trajectory` times the path within the limits.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator, Sequence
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

# Arm pose at start: the first view of the default scan (camera 33 cm above the table looking
# down, elbow out to the side about 25 cm under the ceiling, wrist outside the view).
HOME_POSITIONS_RAD = (-2.1109, -0.2636, -2.8022, -1.5420, -1.7431, -1.0217)

Validity = Callable[[np.ndarray], bool]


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
    """Two rings (see the module doc), swept in opposite senses so that the base turns back.

    The first looks down, 4 deg off vertical (outwards), from 20 cm off the base axis: each view
    spans the centre and reaches 43 cm out. The second looks at the table's edges from 36 cm out,
    42 cm above the table; it starts where the first ends.
    """
    return [
        ScanRing(radius_m=0.20, height_above_table_m=0.33, target_radius_m=0.22, views=12, sweep_deg=-330.0),
        ScanRing(radius_m=0.36, height_above_table_m=0.42, target_radius_m=0.75, views=12, start_deg=-345.0, sweep_deg=330.0),
    ]


def _ring_views(centre: np.ndarray, table_height_m: float, ring: ScanRing) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(eye, target)`` of each view of a ring, in the world frame."""
    views = []
    for angle in np.deg2rad(ring.start_deg + np.linspace(0.0, ring.sweep_deg, ring.views)):
        direction = np.array([np.cos(angle), np.sin(angle)])
        eye = np.r_[centre + ring.radius_m * direction, table_height_m + ring.height_above_table_m]
        target = np.r_[centre + ring.target_radius_m * direction, table_height_m]
        views.append((eye, target))
    return views


def scan_camera_poses(
    *, world_from_base: np.ndarray, table_height_m: float, rings: list[ScanRing] | None = None
) -> list[np.ndarray]:
    """``world_from_camera`` of every view of the scan, ring after ring."""
    centre = world_from_base[:2, 3]
    return [
        look_at(eye, target)
        for ring in rings or default_rings()
        for eye, target in _ring_views(centre, table_height_m, ring)
    ]


def scan_waypoints(
    model: RobotModel,
    *,
    world_from_base: np.ndarray,
    table_height_m: float,
    tool0_from_camera: np.ndarray = DEFAULT_TOOL0_FROM_CAMERA,
    rings: list[ScanRing] | None = None,
    seed: np.ndarray | None = None,
    limits: JointLimits | None = None,
    is_valid: Validity | None = None,
) -> np.ndarray:
    """Joint waypoints (Kx6) that put the camera at each scan pose; unreachable views are skipped.

    ``seed`` (default :data:`HOME_POSITIONS_RAD`) is where the arm starts: the joints are turned
    by whole turns to start nearest it. ``is_valid``, if given, must accept every waypoint and
    the straight joint motion between consecutive ones (checked every 0.02 rad).
    """
    limits = limits or ur5e_limits()
    base_from_world = np.linalg.inv(world_from_base)
    start = np.array(HOME_POSITIONS_RAD if seed is None else seed, dtype=float)
    centre = world_from_base[:2, 3]
    views = [view for ring in rings or default_rings() for view in _ring_views(centre, table_height_m, ring)]
    targets = [base_from_world @ look_at(eye, target) for eye, target in views]
    for first in _first_view_candidates(model, targets[0], tool0_from_camera, limits):
        if is_valid is not None and not is_valid(_fit_turns(first[None], start, limits)[0]):
            continue
        path = _follow(model, views, base_from_world, tool0_from_camera, first, limits)
        if len(path) < 2:
            continue
        path = _fit_turns(path, start, limits)
        if path is None:
            continue
        if is_valid is None or _path_valid(path, is_valid):
            return path
    raise ValueError("the scan path is not reachable from this mount")


def _first_view_candidates(
    model: RobotModel, target: np.ndarray, tool0_from_camera: np.ndarray, limits: JointLimits
) -> Iterator[np.ndarray]:
    """IK solutions of the first view: the branch of :data:`HOME_POSITIONS_RAD` first.

    The others (from a grid of seeds over the shoulder/elbow/wrist branches, computed only if
    asked for) follow, nearest that branch first; they serve other mounts and ``is_valid``.
    """
    reference = np.array(HOME_POSITIONS_RAD)
    found: list[np.ndarray] = []

    def solve(seed: np.ndarray) -> np.ndarray | None:
        solution = model.inverse_kinematics(target, tool0_from_target=tool0_from_camera, seed=seed, limits=_no_limits())
        if solution is None:
            return None
        solution = _wrap_near(solution, reference, limits)
        if solution is None or any(np.abs(solution - q).max() < 1e-3 for q in found):
            return None
        found.append(solution)
        return solution

    first = solve(reference)
    if first is not None:
        yield first
    others = [
        q
        for pan, lift, elbow, wrist_1, wrist_2 in itertools.product(
            (0.0, np.pi), (-2.5, -1.5, -0.5, 0.5, 1.5, 2.5), (-2.2, -1.2, 1.2, 2.2), (-1.5, 0.0, 1.5), (-1.57, 1.57)
        )
        if (q := solve(np.array([reference[0] + pan, lift, elbow, wrist_1, wrist_2, reference[5]]))) is not None
    ]
    yield from sorted(others, key=lambda q: float(np.abs(q - reference).max()))


def _follow(
    model: RobotModel,
    views: Sequence[tuple[np.ndarray, np.ndarray]],
    base_from_world: np.ndarray,
    tool0_from_camera: np.ndarray,
    first: np.ndarray,
    limits: JointLimits,
    *,
    step_m: float = 0.03,
    step_deg: float = 4.0,
    max_joint_step_rad: float = 0.35,
) -> np.ndarray:
    """Waypoints from ``first``: the camera moves from view to view in small steps (eye and
    look-at point interpolated), IK seeded with the last step each time, so that the arm stays
    on its branch; a view whose steps jump (a singularity, another branch) is left out."""
    path = [first]
    q = first
    for (eye0, target0), (eye1, target1) in zip(views[:-1], views[1:], strict=True):
        axis0, axis1 = target0 - eye0, target1 - eye1
        angle = np.degrees(np.arccos(np.clip(axis0 @ axis1 / np.linalg.norm(axis0) / np.linalg.norm(axis1), -1, 1)))
        steps = int(max(np.ceil(np.linalg.norm(eye1 - eye0) / step_m), np.ceil(angle / step_deg), 1))
        current = q
        for s in range(1, steps + 1):
            f = s / steps
            pose = base_from_world @ look_at(eye0 + f * (eye1 - eye0), target0 + f * (target1 - target0))
            solution = model.inverse_kinematics(pose, tool0_from_target=tool0_from_camera, seed=current, limits=_no_limits())
            if solution is None or np.abs(solution - current).max() > max_joint_step_rad:
                current = None
                break
            current = solution
        if current is None or not limits.lower_rad[2] <= current[2] <= limits.upper_rad[2]:
            continue  # this view is off the branch: leave it out, go on from the last one
        path.append(current)
        q = current
    return np.array(path)


def _no_limits() -> JointLimits:
    """Limits wide enough that IK never refuses (turns are fitted to the real ones afterwards)."""
    wide = np.full(6, 1e9)
    return JointLimits(-wide, wide, wide, wide)


def _wrap_near(q: np.ndarray, near: np.ndarray, limits: JointLimits) -> np.ndarray | None:
    """Each joint turned by whole turns to lie within the limits nearest ``near`` (None: a
    joint has no turn within them)."""
    q = np.array(q, dtype=float)
    for j in range(len(q)):
        turns = np.arange(np.ceil((limits.lower_rad[j] - q[j]) / (2 * np.pi) - 1e-9),
                          np.floor((limits.upper_rad[j] - q[j]) / (2 * np.pi) + 1e-9) + 1)  # fmt: skip
        if not len(turns):
            return None
        q[j] += 2 * np.pi * turns[np.argmin(np.abs(q[j] + 2 * np.pi * turns - near[j]))]
    return q


def _fit_turns(path: np.ndarray, start: np.ndarray, limits: JointLimits) -> np.ndarray | None:
    """The path with each joint turned by whole turns so that it stays within the limits and its
    first waypoint lies nearest ``start``; None if some joint's range does not fit."""
    path = np.array(path, dtype=float)
    for j in range(path.shape[1]):
        low, high = path[:, j].min(), path[:, j].max()
        # Whole turns k with lower <= low + 2 pi k and high + 2 pi k <= upper.
        k_min = np.ceil((limits.lower_rad[j] - low) / (2 * np.pi) - 1e-9)
        k_max = np.floor((limits.upper_rad[j] - high) / (2 * np.pi) + 1e-9)
        if k_min > k_max:
            return None
        k = np.clip(np.round((start[j] - path[0, j]) / (2 * np.pi)), k_min, k_max)
        path[:, j] += 2 * np.pi * k
    return path


def _path_valid(path: np.ndarray, is_valid: Validity, resolution_rad: float = 0.02) -> bool:
    """Every waypoint and the straight joint motion between consecutive ones pass ``is_valid``."""
    if not is_valid(path[0]):
        return False
    for a, b in zip(path[:-1], path[1:], strict=True):
        steps = max(int(np.ceil(np.abs(b - a).max() / resolution_rad)), 1)
        if not all(is_valid(a + (b - a) * (s / steps)) for s in range(1, steps + 1)):
            return False
    return True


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
    is_valid: Validity | None = None,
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
        is_valid=is_valid,
    )
    positions = np.vstack([np.asarray(start_rad, dtype=float), waypoints])
    times, velocities = time_parameterise(positions, limits, speed_fraction=speed_fraction, min_segment_s=0.6)
    return times, positions, velocities
