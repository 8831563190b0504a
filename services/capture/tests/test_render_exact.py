"""The twin renderer (analytic boxes + Embree in screen rectangles) sees what a plain Open3D cast
of every body's triangles sees: same depth, normal and body per pixel, so the same frames."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from telepick.capture.config import SimCameraSettings
from telepick.capture.render import (
    _ARM_RGB,
    _GRIPPER_RGB,
    RenderResult,
    TwinRenderer,
    _box_of,
    _row_spans,
    hand_eye,
    shade,
    stereo_depth,
)
from telepick.robot.scan import HOME_POSITIONS_RAD, look_at, scan_waypoints
from telepick.robot.world import CellWorld, box_mesh, build_world, rotation_z


def _camera() -> SimCameraSettings:
    return SimCameraSettings().scaled(320, 240)


def plain_render(
    renderer: TwinRenderer, world: CellWorld, pose: np.ndarray, arm_q: np.ndarray | None = None, gripper_angle_rad: float = 0.0
) -> RenderResult:
    """What the renderer did before it drew boxes itself: one Open3D scene of every body's
    triangles (static bodies first, in world order, then every link and the held body), every
    pixel's ray cast into it."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    static = [b for b in world.bodies if b.name != world.holding]
    meshes = [(b.vertices_in_world(), b.triangles) for b in static]
    colours = [b.colour_rgb for b in static] + [(0.0, 0.0, 0.0)]
    if arm_q is not None:
        links, poses = renderer.model.link_geometries, renderer.model.link_poses(arm_q, gripper_angle_rad)
        for link, link_pose in zip(links, poses, strict=True):
            world_from_link = world.world_from_base @ link_pose
            meshes.append((link.vertices @ world_from_link[:3, :3].T + world_from_link[:3, 3], link.triangles))
            colours.append(_GRIPPER_RGB if "robotiq" in link.name else _ARM_RGB)
    if world.holding is not None:
        held = world.body(world.holding)
        meshes.append((held.vertices_in_world(), held.triangles))
        colours.append(held.colour_rgb)
    for vertices, triangles in meshes:
        scene.add_triangles(vertices.astype(np.float32), triangles.astype(np.uint32))
    cam = renderer.camera
    h, w = cam.height, cam.width
    rotation, origin = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
    directions = np.empty((h, w, 3), np.float32)
    renderer.grid.directions_into(directions, rotation)
    rays = np.concatenate([np.broadcast_to(origin, (h * w, 3)), directions.reshape(-1, 3)], axis=1)
    hit = {k: v.numpy() for k, v in scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays))).items()}
    # Ids: static bodies keep theirs; the black "nothing" row sits between them and the rest.
    ids = hit["geometry_ids"].astype(np.int64)
    n_static = len(static)
    body = np.where(ids == 0xFFFFFFFF, n_static, np.where(ids < n_static, ids, ids + 1))
    palette = np.array(colours, dtype=np.float32)
    n_dot_d = np.einsum("ij,ij->i", hit["primitive_normals"], rays[:, 3:])
    return RenderResult(
        depth_m=hit["t_hit"].reshape(h, w),
        normals=hit["primitive_normals"].reshape(h, w, 3),
        body=body.astype(np.uint32).reshape(h, w),
        palette=palette,
        origin=origin,
        rotation=rotation,
        n_dot_d=n_dot_d.reshape(h, w),
        cos_incidence=(np.abs(n_dot_d) * renderer.grid.inverse_norm).reshape(h, w),
        robot_pixels=0,
        grid=renderer.grid,
    )


def assert_same_view(result: RenderResult, reference: RenderResult, n_static: int) -> np.ndarray:
    """Same geometry per pixel as the plain cast; returns the static body index per pixel
    (-1: a link or the held body, n_static: nothing)."""
    depth, ref_depth = result.depth_m, reference.depth_m
    np.testing.assert_array_equal(np.isfinite(depth), np.isfinite(ref_depth))
    both = np.isfinite(depth)
    assert np.abs(depth[both] - ref_depth[both]).max() < 1e-4
    # Same body: static ones by index, the dynamic parts by colour (their ids depend on culling).
    dynamic, ref_dynamic = result.body > n_static, reference.body > n_static
    same = np.where(
        dynamic | ref_dynamic,
        dynamic & ref_dynamic & np.all(result.albedo == reference.albedo, axis=-1),
        result.body == reference.body,
    )
    assert same.mean() > 0.999
    # Normals as the triangles have them (not turned to the camera), and so n . d.
    assert np.abs(result.normals - reference.normals)[same].max() < 1e-5
    assert np.abs(result.n_dot_d - reference.n_dot_d)[same].max() < 1e-5
    assert np.abs(result.cos_incidence - reference.cos_incidence)[same].max() < 1e-5
    return np.where(dynamic, -1, result.body.astype(np.int64))


def seen_names(world: CellWorld, labels: np.ndarray) -> set[str]:
    static = [b for b in world.bodies if b.name != world.holding]
    counts = np.bincount(labels[labels >= 0].ravel(), minlength=len(static) + 1)
    return {static[i].name.rstrip("_0123456789") for i in np.flatnonzero(counts[: len(static)] > 20)}


def test_only_axis_aligned_boxes_are_drawn_analytically(model, world) -> None:
    renderer = TwinRenderer(_camera(), model=model)
    renderer.render(look_at(np.array([0.5, 0.4, 0.9]), np.zeros(3)), world)
    boxes = {world.bodies[box.body].name for box in renderer._boxes}
    assert boxes == {b.name for b in world.bodies if b.static}  # floor, ceiling, walls, table
    vertices, triangles = box_mesh((0.2, 0.1, 0.3))
    box = _box_of(0, vertices + 1.0, triangles)
    assert box is not None
    np.testing.assert_allclose(box.lo, [0.9, 0.95, 0.85])
    assert np.all(box.signs == np.array([[-1, 1]] * 3))  # outward
    assert np.all(_box_of(0, vertices, triangles[:, ::-1]).signs == np.array([[1, -1]] * 3))  # inward
    assert _box_of(0, vertices @ rotation_z(0.3).T, triangles) is None  # turned: not axis-aligned
    overlapping = triangles.copy()
    overlapping[1] = [0, 1, 2]  # the -x face's halves overlap (and leave a quarter open)
    assert _box_of(0, vertices, overlapping) is None
    assert _box_of(0, vertices, triangles[:11]) is None
    thing = world.objects[0]
    assert _box_of(0, thing.vertices_in_world(), thing.triangles) is None
    # A box wound inwards keeps its (inward) normals, as Open3D reports them.
    bodies = [replace(b, triangles=b.triangles[:, ::-1]) if b.name == "table_top" else b for b in world.bodies]
    inward = CellWorld(bodies, world.world_from_base, version=world.version + 1)
    pose = look_at(np.array([0.7, -0.5, 0.9]), np.array([0.0, 0.0, 0.4]))
    labels = assert_same_view(renderer.render(pose, inward), plain_render(renderer, inward, pose), len(world.bodies))
    assert "table_top" in seen_names(inward, labels)


def test_views_of_the_cell_match_a_plain_open3d_cast(model, world) -> None:
    renderer = TwinRenderer(_camera(), model=model)
    _, mount = hand_eye(renderer.camera.hand_eye)
    waypoints = scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=world.layout.table_height_m)
    views: list[tuple[np.ndarray, np.ndarray | None]] = [
        (world.world_from_base @ model.base_from_tool0(q) @ mount, q) for q in waypoints[[0, 7, 14]]
    ]
    views += [
        (look_at(np.array([-0.55, 0.05, 0.47]), np.array([0.4, 0.0, 0.40])), None),  # along the table top
        (look_at(np.array([-0.8, -0.55, 0.25]), np.array([0.4, 0.3, 0.1])), None),  # under it: the legs
        (look_at(np.array([0.85, 0.6, 1.15]), np.array([-0.9, -0.65, 0.0])), None),  # corner: walls, ceiling
        (look_at(np.array([0.2, 0.1, 0.38]), np.array([0.6, 0.3, 0.3])), None),  # inside the table top
        (look_at(np.array([2.5, 0.4, 0.8]), np.array([0.0, 0.0, 0.5])), None),  # outside the cell
    ]
    n_static = len(world.bodies)
    seen: set[str] = set()
    for pose, q in views:
        labels = assert_same_view(renderer.render(pose, world, arm_q=q), plain_render(renderer, world, pose, q), n_static)
        seen |= seen_names(world, labels)
    assert {"floor", "ceiling", "wall_x_min", "wall_x_max", "wall_y_min", "wall_y_max", "table_top", "table_leg"} <= seen
    assert any(name.startswith("tless") for name in seen)


def test_the_arm_and_a_held_object_match_a_plain_open3d_cast(model) -> None:
    world = build_world(seed=5, object_count=3)
    renderer = TwinRenderer(_camera(), model=model)
    q = np.array(HOME_POSITIONS_RAD)
    world_from_tcp = world.world_from_base @ model.base_from_tcp(q)
    held = world.objects[0]
    world.attach(held.name, world_from_tcp, world_from_body=world_from_tcp @ np.eye(4))
    tool0 = world.world_from_base @ model.base_from_tool0(q)
    base = world.world_from_base[:3, 3]
    n_static = len(world.bodies) - 1
    views = [look_at(tool0[:3, 3] + np.array(eye), tool0[:3, 3]) for eye in ([0.5, 0.3, -0.1], [-0.3, 0.45, -0.25], [0.1, -0.35, -0.3])]
    # Beside the upper arm, looking down it: links reach behind the camera.
    views.append(look_at((base + tool0[:3, 3]) / 2 + np.array([0.08, 0.0, 0.0]), tool0[:3, 3]))
    held_pixels = 0
    for pose in views:
        result = renderer.render(pose, world, arm_q=q, gripper_angle_rad=0.2)
        labels = assert_same_view(result, plain_render(renderer, world, pose, q, 0.2), n_static)
        assert np.count_nonzero(labels == -1) > 100  # the arm, the gripper or what it holds
        assert result.robot_pixels > 100
        held_pixels += np.count_nonzero(np.all(result.albedo == np.float32(held.colour_rgb), axis=-1))
    assert held_pixels > 100


def test_frames_equal_those_of_the_plain_cast_up_to_rounding(model, world) -> None:
    """Shading and the stereo model on both geometries, with the same random numbers."""
    renderer = TwinRenderer(_camera(), model=model)
    cam = renderer.camera
    _, mount = hand_eye(cam.hand_eye)
    waypoints = scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=world.layout.table_height_m)
    for q in waypoints[[2, 11]]:
        pose = world.world_from_base @ model.base_from_tool0(q) @ mount
        result, reference = renderer.render(pose, world, arm_q=q), plain_render(renderer, world, pose, q)
        # (The first call of each makes the shared noise bank, drawing from its generator.)
        shade(reference, cam.lighting, np.random.default_rng(0))
        stereo_depth(reference, cam, np.random.default_rng(0))
        colour = shade(result, cam.lighting, np.random.default_rng(7)).astype(int)
        ref_colour = shade(reference, cam.lighting, np.random.default_rng(7)).astype(int)
        assert np.abs(colour - ref_colour).max() <= 1
        assert np.mean(np.all(colour == ref_colour, axis=-1)) > 0.999
        depth = stereo_depth(result, cam, np.random.default_rng(8))
        ref_depth = stereo_depth(reference, cam, np.random.default_rng(8))
        assert np.mean(depth == ref_depth) > 0.999


def test_row_spans_are_the_pixel_centres_inside_a_convex_polygon() -> None:
    rng = np.random.default_rng(0)
    width, height = 40, 30
    v_grid, u_grid = np.mgrid[0:height, 0:width]
    for _ in range(200):
        # A random convex polygon (hull of random points, either winding), partly off-screen.
        from scipy.spatial import ConvexHull

        points = rng.uniform([-15, -10], [55, 40], size=(rng.integers(3, 8), 2))
        try:
            hull = points[ConvexHull(points).vertices]
        except Exception:
            continue
        if rng.random() < 0.5:
            hull = hull[::-1]
        expected = np.ones((height, width), dtype=bool)
        area2 = np.sum(hull[:, 0] * np.roll(hull[:, 1], -1) - np.roll(hull[:, 0], -1) * hull[:, 1])
        for (ua, va), (ub, vb) in zip(hull, np.roll(hull, -1, axis=0), strict=True):
            expected &= np.sign(area2) * ((ub - ua) * (v_grid - va) - (vb - va) * (u_grid - ua)) >= 0
        spans = _row_spans(hull[:, 0], hull[:, 1], width, height)
        got = np.zeros_like(expected)
        if spans is not None:
            first, lo, hi = spans
            assert lo[0] <= hi[0] and lo[-1] <= hi[-1]
            for row, (a, b) in enumerate(zip(lo, hi, strict=True)):
                got[first + row, a : b + 1] = True
        np.testing.assert_array_equal(got, expected)
