"""Test and benchmark scenes from the digital twin, with their truth.

A scene is the twin's table with objects placed by a seed (robot ``world.build_world``), seen by
capture's renderer and stereo depth model (``capture.render``) from cameras looking at the
table: a *single view* is one frame back-projected, a *fused scan* several frames merged with
their true poses. Every object's occlusion is ``1 - visible / visible_alone`` (BOP's visibility
fraction), from ideal renders with and without the other objects. Points are in the world
frame, cropped to the table's box; normals point towards the camera that saw them.

*Cluttered* scenes (``clutter=True``) place the objects in a small circle with almost no
clearance (the builder's layout passed in, its defaults untouched), so that from a low camera
they touch and hide each other: 0-60% occlusion, as the detector's issue asks for.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from telepick.capture.config import SimCameraSettings
from telepick.capture.render import TwinRenderer, shade, stereo_depth
from telepick.robot.assets import asset_path, read_mesh
from telepick.robot.world import CellLayout, CellWorld, build_world

from .surface import downsample, surface_normals

__all__ = ["SceneObject", "TwinScene", "look_at", "make_scene", "template_meshes", "unseen_parts"]


@dataclass(frozen=True)
class SceneObject:
    """One object of a scene: its template name, true pose and how much of it is hidden."""

    name: str  # the template's name (the mesh's catalogue name)
    body: str
    world_from_object: np.ndarray
    occlusion: float
    visible_points: int


@dataclass(frozen=True)
class TwinScene:
    """Points (world frame) with colours and normals, and the objects' truth."""

    points: np.ndarray
    colours: np.ndarray
    normals: np.ndarray
    objects: list[SceneObject]
    kind: str  # "view" or "fused"
    seed: int
    cameras: list[np.ndarray]


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``world_from_camera`` of an optical frame (z forward, x right, y down) at ``eye``."""
    forward = np.asarray(target, float) - np.asarray(eye, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:
        right = np.array([1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def template_meshes(world: CellWorld) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Template name -> (vertices, triangles) of every object mesh in the world."""
    out = {}
    for body in world.objects:
        name = body.mesh.rsplit("/", 1)[-1].removesuffix(".ply")
        out[name] = read_mesh(asset_path(body.mesh))
    return out


def _camera(width: int = 640, height: int = 480) -> SimCameraSettings:
    return SimCameraSettings(render_robot=False).scaled(width, height) if width != 640 else SimCameraSettings(render_robot=False)


def _object_mask(albedo: np.ndarray, colour: tuple[float, float, float]) -> np.ndarray:
    return np.all(np.abs(albedo - np.asarray(colour, dtype=np.float32)) < 1e-6, axis=-1)


def make_scene(
    *,
    seed: int = 0,
    objects: int = 5,
    kind: str = "view",
    elevation_deg: float = 50.0,
    distance_m: float = 0.75,
    views: int = 4,
    object_names: list[str] | None = None,
    fused_voxel_m: float = 0.002,
    clutter: bool = False,
    clutter_radius_m: float = 0.11,
    clutter_clearance_m: float = 0.004,
    meshes: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> TwinScene:
    """A scene of the twin (see the module doc); ``elevation_deg`` sets how much is occluded, and
    ``clutter`` packs the objects within ``clutter_radius_m`` of the table's centre, footprints
    ``clutter_clearance_m`` apart (the radius grows until they fit). ``meshes`` puts these parts
    on the table instead of the shipped ones (see :func:`unseen_parts`)."""
    if not clutter:
        world = build_world(seed=seed, object_count=objects, object_names=object_names, meshes=meshes)
    else:
        radius = clutter_radius_m
        while True:
            layout = replace(CellLayout(), placement_radius_m=radius, clearance_m=clutter_clearance_m)
            try:
                world = build_world(
                    seed=seed, object_count=objects, object_names=object_names, layout=layout, meshes=meshes
                )
                break
            except ValueError:
                if radius > CellLayout().placement_radius_m:
                    raise
                radius *= 1.25
    rng = np.random.default_rng(seed + 1000)
    camera = _camera()
    renderer = TwinRenderer(camera)
    table_z = world.layout.table_height_m
    centre = np.array([0.0, 0.0, table_z])
    azimuths = rng.uniform(-np.pi, np.pi) + (np.arange(views if kind == "fused" else 1) * 2 * np.pi / views)
    cameras = []
    for azimuth in azimuths:
        elevation = np.deg2rad(elevation_deg + (rng.uniform(-8, 8) if kind == "fused" else 0.0))
        eye = centre + distance_m * np.array([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation), np.sin(elevation)])
        cameras.append(look_at(eye, centre + rng.normal(0, 0.03, 3) * [1, 1, 0]))
    all_points, all_colours, all_normals = [], [], []
    visible = {b.name: 0 for b in world.objects}
    alone = {b.name: 0 for b in world.objects}
    for world_from_camera in cameras:
        result = renderer.render(world_from_camera, world)
        colour = shade(result, camera.lighting, rng)
        depth = stereo_depth(result, camera, rng).astype(np.float64) / camera.depth_scale
        valid = depth.reshape(-1) > 0
        rays = result.directions.reshape(-1, 3)
        points = world_from_camera[:3, 3] + rays * depth.reshape(-1, 1)
        points, colours = points[valid], colour.reshape(-1, 3)[valid]
        inside = (np.abs(points[:, 0]) < world.layout.table_size_m[0] / 2) & (np.abs(points[:, 1]) < world.layout.table_size_m[1] / 2)
        inside &= (points[:, 2] > table_z - 0.01) & (points[:, 2] < table_z + 0.25)
        cloud = downsample(points[inside], 0.001, colours=colours[inside])  # pixel-level duplicates only
        normals = surface_normals(cloud.points, cKDTree(cloud.points), radius_m=0.008, knn=16, viewpoint=world_from_camera[:3, 3])
        all_points.append(cloud.points)
        all_colours.append(cloud.colours)
        all_normals.append(normals)
        # Visibility with and without the other objects (ideal depth: before the sensor).
        hit = np.isfinite(result.depth_m)
        for body in world.objects:
            visible[body.name] += int(np.count_nonzero(_object_mask(result.albedo, body.colour_rgb) & hit))
            solo = replace(world, bodies=[b for b in world.bodies if b.static or b is body], version=-1 - hash(body.name) % 10**6)
            alone_result = renderer.render(world_from_camera, solo)
            alone[body.name] += int(np.count_nonzero(_object_mask(alone_result.albedo, body.colour_rgb) & np.isfinite(alone_result.depth_m)))
    points = np.concatenate(all_points)
    colours = np.concatenate(all_colours)
    normals = np.concatenate(all_normals)
    if kind == "fused":
        merged = downsample(points, fused_voxel_m, colours=colours, normals=normals)
        points, colours, normals = merged.points, merged.colours, merged.normals
    truth = [
        SceneObject(
            b.mesh.rsplit("/", 1)[-1].removesuffix(".ply") if b.mesh else b.name.rsplit("_", 1)[0],
            b.name,
            b.world_from_body.copy(),
            1.0 - visible[b.name] / alone[b.name] if alone[b.name] else 1.0,
            visible[b.name],
        )
        for b in world.objects
    ]
    return TwinScene(points, colours, normals, truth, kind, seed, cameras)


def unseen_parts(seed: int, count: int = 5) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``count`` parts made up by ``seed``, none of them shipped: name -> (vertices, triangles)
    in metres, closed and wound outwards.

    Each is a prism over an outline that is star-shaped about a point (so a fan from it fills
    the caps): a block, a round or polygonal boss, an L or T bracket, a cross, or a cam with a
    notched rim, 3-11 cm across and 1-6 cm tall, in the range of the twin's parts. They stand in
    for "meshes the detector has never seen" (the issue's check), from nothing but the seed.
    """
    rng = np.random.default_rng(seed)
    out = {}
    for k in range(count):
        kind = ["block", "boss", "bracket", "tee", "cross", "cam"][rng.integers(6)]
        size = rng.uniform(0.03, 0.11)
        height = rng.uniform(0.01, 0.06)
        outline, kernel = _outline(kind, size, rng)
        out[f"unseen_{seed}_{k}_{kind}"] = _prism(outline, kernel, height)
    return out


def _outline(kind: str, size: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A counter-clockwise outline ``(N, 2)`` and a point it is star-shaped about."""
    if kind == "block":
        a, b = size / 2, size * rng.uniform(0.3, 0.9) / 2
        return np.array([[-a, -b], [a, -b], [a, b], [-a, b]]), np.zeros(2)
    if kind == "boss":
        sides = int(rng.choice([5, 6, 8, 40]))
        angles = np.arange(sides) * 2 * np.pi / sides
        return size / 2 * np.stack([np.cos(angles), np.sin(angles)], axis=1), np.zeros(2)
    if kind == "cam":
        lobes = int(rng.integers(7, 13))  # jittered, never half a turn apart: the centre sees the rim
        angles = (np.arange(lobes) + rng.uniform(-0.35, 0.35, lobes)) * 2 * np.pi / lobes
        radii = size / 2 * rng.uniform(0.45, 1.0, len(angles))
        return np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1), np.zeros(2)
    arm = size * rng.uniform(0.2, 0.4)
    if kind == "bracket":  # an L: its corner square sees all of it
        b = size * rng.uniform(0.5, 1.0)
        return np.array([[0, 0], [size, 0], [size, arm], [arm, arm], [arm, b], [0, b]]), np.array([arm / 2, arm / 2])
    if kind == "tee":  # the junction sees the bar and the stem
        h, w = size / 2, arm / 2
        stem = size * rng.uniform(0.5, 1.0)
        return np.array([[-h, 0], [h, 0], [h, arm], [w, arm], [w, arm + stem], [-w, arm + stem], [-w, arm], [-h, arm]]), np.array([0, arm / 2])
    h, w = size / 2, arm / 2  # a cross
    return np.array([
        [w, -w], [h, -w], [h, w], [w, w], [w, h], [-w, h], [-w, w], [-h, w], [-h, -w], [-w, -w], [-w, -h], [w, -h],
    ]), np.zeros(2)  # fmt: skip


def _prism(outline: np.ndarray, kernel: np.ndarray, height: float) -> tuple[np.ndarray, np.ndarray]:
    """The closed prism over ``outline`` (counter-clockwise) from z = 0 to ``height``, centred on
    its bounding box; the caps are fans from ``kernel``."""
    n = len(outline)
    bottom = np.column_stack([outline, np.zeros(n)])
    top = np.column_stack([outline, np.full(n, height)])
    centres = np.array([[*kernel, 0.0], [*kernel, height]])
    vertices = np.concatenate([bottom, top, centres])
    i = np.arange(n)
    j = (i + 1) % n
    cb, ct = 2 * n, 2 * n + 1
    triangles = np.concatenate([
        np.stack([np.full(n, ct), n + i, n + j], axis=1),  # top, facing +z
        np.stack([np.full(n, cb), j, i], axis=1),  # bottom, facing -z
        np.stack([i, j, n + j], axis=1),  # sides, facing out (outline counter-clockwise)
        np.stack([i, n + j, n + i], axis=1),
    ]).astype(np.int32)  # fmt: skip
    vertices -= (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    return vertices, triangles
