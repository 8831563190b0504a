"""Antipodal grasps of the Robotiq 2F-85 on a template, computed once per template.

A grasp is a TCP pose in the object's frame (``object_from_tcp``: x the closing axis, z the
approach direction, origin between the finger pads) with the opening it closes to. Candidates:

1. sample surface points with outward normals; the closing axis of a point is its inward normal;
2. keep the axis if the surface's extremes along it, within the pads' footprint, are 5-85 mm
   apart less a clearance (the stroke) and both contact patches' normals lie inside the friction
   cone (``atan(mu)``) about the axis: the antipodal test;
3. put the pads' centre halfway between the extremes (the 2F-85's fingers are coupled: it centres
   the object) and turn the approach direction around the axis in steps; also retract the TCP
   along the approach by a few millimetres (grasps nearer an object's top clear the table);
4. drop poses where the palm or the fingers' outer sides would sweep through the object, and
   near-duplicates; rank by friction margin and stroke margin.

At pick time :func:`rank_for_pick` moves them by the detected pose and orders them by antipodal
quality, approach from above and closeness to the arm's configuration (done by the sequencer,
which also filters by collision and reachability).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from telepick.messages import TemplateGrasps

__all__ = ["Grasp", "GraspConfig", "GripperGeometry", "antipodal_grasps", "rank_for_pick"]


@dataclass(frozen=True)
class GripperGeometry:
    """The 2F-85 as the grasp model sees it, in the TCP frame (metres)."""

    max_width_m: float = 0.085
    min_width_m: float = 0.005
    pad_half_height_m: float = 0.018  # along z: the pads are 36 mm tall
    pad_half_depth_m: float = 0.011  # along y: 22 mm wide
    finger_thickness_m: float = 0.022  # outer side of a finger beyond its pad
    palm_offset_m: float = 0.044  # the palm's face lies this far behind the TCP (-z)
    palm_half_size_m: tuple[float, float] = (0.045, 0.036)  # x, y


@dataclass(frozen=True)
class GraspConfig:
    """How many candidates and what counts as antipodal."""

    friction_coefficient: float = 0.4
    samples: int = 400
    approach_steps: int = 12
    retract_steps_m: tuple[float, ...] = (0.0, 0.006, 0.012, 0.017)
    clearance_m: float = 0.012  # opening beyond the object's width when the fingers come in
    max_grasps: int = 1000
    seed: int = 0


@dataclass(frozen=True)
class Grasp:
    """One grasp in the object's frame."""

    object_from_tcp: np.ndarray
    width_m: float
    quality: float  # 0..1: friction-cone margin of the worse contact


def _frame(axis: np.ndarray, approach: np.ndarray, centre: np.ndarray) -> np.ndarray:
    pose = np.eye(4)
    y = np.cross(approach, axis)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = axis, y / np.linalg.norm(y), approach, centre
    return pose


def _perpendicular(axis: np.ndarray) -> np.ndarray:
    helper = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(axis, helper)
    return u / np.linalg.norm(u)


def antipodal_grasps(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    gripper: GripperGeometry | None = None,
    config: GraspConfig | None = None,
) -> list[Grasp]:
    """Grasp candidates on a surface sample (object frame, outward normals), best first."""
    from scipy.spatial import cKDTree

    gripper = gripper or GripperGeometry()
    config = config or GraspConfig()
    points = np.asarray(points, dtype=float)
    normals = np.asarray(normals, dtype=float)
    normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    if len(points) < 10:
        return []
    points, normals = _thin(points, normals, 0.0025)
    rng = np.random.default_rng(config.seed)
    cone_cos = np.cos(np.arctan(config.friction_coefficient))
    max_width = gripper.max_width_m - config.clearance_m
    tree = cKDTree(points)
    # Object points around the pads' line: within the pad footprint's radius of the axis.
    footprint = float(np.hypot(gripper.pad_half_height_m, gripper.pad_half_depth_m))
    seeds = rng.choice(len(points), size=min(config.samples, len(points)), replace=False)
    axes: list[tuple[np.ndarray, np.ndarray, float]] = []
    for index in seeds:
        axis = -normals[index]
        origin = points[index]
        # Points near the line through the contact along the axis.
        reach = tree.query_ball_point(origin + axis * gripper.max_width_m / 2, gripper.max_width_m / 2 + footprint)
        if not reach:
            continue
        near = points[reach]
        offset = near - origin
        along = offset @ axis
        across = np.linalg.norm(offset - along[:, None] * axis, axis=1)
        line = across <= 0.003
        if along[line].min() < -0.002:
            continue  # another surface lies beyond this contact: not an extreme
        far = int(np.flatnonzero(line)[np.argmax(along[line])])
        width = float(along[far])
        if not gripper.min_width_m <= width <= max_width:
            continue
        if float(normals[reach[far]] @ axis) < cone_cos:
            continue
        centre = origin + axis * width / 2
        axes.append((axis, centre, width))
    grasps: list[Grasp] = []
    for axis, centre, _ in _distinct_axes(axes):
        u = _perpendicular(axis)
        v = np.cross(axis, u)
        for angle in np.linspace(0.0, 2 * np.pi, config.approach_steps, endpoint=False):
            approach = np.cos(angle) * u + np.sin(angle) * v
            for retract in config.retract_steps_m:
                grasp = _evaluate(points, normals, tree, axis, approach, centre - retract * approach, gripper, config, cone_cos)
                if grasp is not None:
                    grasps.append(grasp)
    grasps.sort(key=lambda g: -g.quality)
    return _deduplicate(grasps, config.max_grasps)


def _evaluate(
    points: np.ndarray,
    normals: np.ndarray,
    tree: object,
    axis: np.ndarray,
    approach: np.ndarray,
    centre: np.ndarray,
    gripper: GripperGeometry,
    config: GraspConfig,
    cone_cos: float,
) -> Grasp | None:
    """The grasp at this frame as the pads would close on it, or None if it fails a test."""
    pose = _frame(axis, approach, centre)
    local = (points - centre) @ pose[:3, :3]
    normals_local = normals @ pose[:3, :3]
    x, y, z = local[:, 0], local[:, 1], local[:, 2]
    pads = (np.abs(y) <= gripper.pad_half_depth_m) & (np.abs(z) <= gripper.pad_half_height_m)
    if pads.sum() < 5:
        return None
    low, high = float(x[pads].min()), float(x[pads].max())
    width = high - low
    if not gripper.min_width_m <= width <= gripper.max_width_m - config.clearance_m:
        return None
    shift = (high + low) / 2
    x = x - shift
    half = width / 2
    # Contact patches: pad points within 2 mm of each extreme; their normals must face the pads.
    right = pads & (x >= half - 0.002)
    left = pads & (x <= -half + 0.002)
    n_right = normals_local[right].mean(axis=0)
    n_left = normals_local[left].mean(axis=0)
    n_right /= max(np.linalg.norm(n_right), 1e-12)
    n_left /= max(np.linalg.norm(n_left), 1e-12)
    cos_right, cos_left = float(n_right[0]), float(-n_left[0])
    if min(cos_right, cos_left) < cone_cos:
        return None
    # The opening fingers (outer sides) and the palm must not cut the object.
    open_half = min(half + config.clearance_m / 2, gripper.max_width_m / 2)
    finger_band = (np.abs(y) <= gripper.pad_half_depth_m + 0.002) & (z <= gripper.pad_half_height_m) & (
        z >= -gripper.palm_offset_m
    )
    in_finger = finger_band & (np.abs(x) > half + 0.002) & (np.abs(x) <= open_half + gripper.finger_thickness_m)
    if in_finger.any():
        return None
    palm = (
        (np.abs(x) <= gripper.palm_half_size_m[0])
        & (np.abs(y) <= gripper.palm_half_size_m[1])
        & (z <= -gripper.palm_offset_m + 0.004)
        & (z >= -gripper.palm_offset_m - 0.09)
    )
    if palm.any():
        return None
    pose[:3, 3] = centre + shift * axis
    angle_margin = 1.0 - np.arccos(np.clip(min(cos_right, cos_left), -1, 1)) / np.arccos(cone_cos)
    stroke_margin = 1.0 - width / (gripper.max_width_m - config.clearance_m)
    quality = float(np.clip(0.8 * angle_margin + 0.2 * stroke_margin, 0.0, 1.0))
    return Grasp(pose, width, quality)


def _thin(points: np.ndarray, normals: np.ndarray, voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One point (and its normal) per ``voxel_m`` cube: the grasp tests need no more."""
    keys = np.floor(points / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return points[first], normals[first]


def _distinct_axes(axes: list[tuple[np.ndarray, np.ndarray, float]]) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """Closing lines that differ from every kept one by 4 mm or ~10 deg (either direction)."""
    kept: list[tuple[np.ndarray, np.ndarray, float]] = []
    centres = np.zeros((0, 3))
    directions = np.zeros((0, 3))
    for axis, centre, width in axes:
        if len(kept):
            close = np.linalg.norm(centres - centre, axis=1) < 0.004
            parallel = np.abs(directions @ axis) > 0.985
            if np.any(close & parallel):
                continue
        kept.append((axis, centre, width))
        centres = np.vstack([centres, centre])
        directions = np.vstack([directions, axis])
    return kept


def _deduplicate(grasps: list[Grasp], limit: int) -> list[Grasp]:
    """Drop grasps within 4 mm and ~10 deg of a better one; keep at most ``limit``."""
    kept: list[Grasp] = []
    positions = np.zeros((0, 3))
    x_axes = np.zeros((0, 3))
    z_axes = np.zeros((0, 3))
    for grasp in grasps:
        pose = grasp.object_from_tcp
        if len(kept):
            close = np.linalg.norm(positions - pose[:3, 3], axis=1) < 0.004
            same = (np.abs(x_axes @ pose[:3, 0]) > 0.985) & (z_axes @ pose[:3, 2] > 0.985)
            if np.any(close & same):
                continue
        kept.append(grasp)
        positions = np.vstack([positions, pose[:3, 3]])
        x_axes = np.vstack([x_axes, pose[:3, 0]])
        z_axes = np.vstack([z_axes, pose[:3, 2]])
        if len(kept) >= limit:
            break
    return kept


def rank_for_pick(
    grasps: list[Grasp],
    world_from_object: np.ndarray,
    *,
    min_downward: float = 0.5,
    top_weight: float = 1.0,
) -> list[tuple[float, Grasp, np.ndarray]]:
    """Grasps moved by the detected pose, those approaching from above first.

    Returns ``(score, grasp, world_from_tcp)``; approaches whose downward component is below
    ``min_downward`` (cos of the angle to straight down) are dropped: a side approach at table
    level puts a finger into the table. A grasp and its twin turned half a turn about the
    approach (the fingers swapped) are both kept; the sequencer takes the nearer one.
    """
    out = []
    for grasp in grasps:
        world_from_tcp = world_from_object @ grasp.object_from_tcp
        downward = float(-world_from_tcp[2, 2])
        if downward < min_downward:
            continue
        out.append((grasp.quality + top_weight * downward, grasp, world_from_tcp))
        flipped = world_from_tcp.copy()
        flipped[:3, 0] *= -1
        flipped[:3, 1] *= -1
        out.append((grasp.quality + top_weight * downward, grasp, flipped))
    out.sort(key=lambda item: -item[0])
    return out


def grasps_to_message(grasps: list[Grasp]) -> TemplateGrasps:
    """Grasps as they are stored with a template."""
    return TemplateGrasps(
        object_from_tcp=np.array([g.object_from_tcp for g in grasps], dtype=np.float64).reshape(-1, 4, 4),
        width_m=np.array([g.width_m for g in grasps], dtype=np.float64),
        quality=np.array([g.quality for g in grasps], dtype=np.float64),
    )


def grasps_from_message(stored: TemplateGrasps) -> list[Grasp]:
    """The grasps stored with a template."""
    return [
        Grasp(np.asarray(pose, dtype=np.float64), float(width), float(quality))
        for pose, width, quality in zip(stored.object_from_tcp, stored.width_m, stored.quality, strict=True)
    ]
