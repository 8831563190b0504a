"""The cluster hypothesis generator, and full detection on a fused twin scan."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from telepick.detector.clusters import axis_rotations
from telepick.objectdb.segment import euclidean_clusters


def test_axis_rotations_are_the_24_proper_ones() -> None:
    r = axis_rotations()
    assert r.shape == (24, 3, 3)
    assert np.allclose(np.linalg.det(r), 1.0)
    assert len({tuple(m.ravel()) for m in r}) == 24


def test_euclidean_clusters_separate_blobs_and_drop_noise() -> None:
    rng = np.random.default_rng(0)
    blobs = [rng.normal(centre, 0.01, (200, 3)) for centre in ([0, 0, 0], [0.2, 0, 0], [0, 0.3, 0])]
    noise = np.array([[1.0, 1.0, 1.0]])
    labels = euclidean_clusters(np.vstack(blobs + [noise]), distance_m=0.02, min_points=10)
    assert labels[-1] == -1
    assert len(set(labels[:-1])) == 3
    assert all(len(set(labels[i * 200 : (i + 1) * 200])) == 1 for i in range(3))


def test_nearest_grid_finds_nearly_the_nearest_model_point() -> None:
    """The grid's neighbour is within two cell diagonals of the k-d tree's, the bound is kept,
    and a point beyond the grid has none (as cKDTree reports it: inf, len(points))."""
    from scipy.spatial import cKDTree

    from telepick.detector.clusters import NearestGrid

    rng = np.random.default_rng(1)
    model = rng.uniform(-0.04, 0.04, (2000, 3))
    grid = NearestGrid(model, 0.002, 0.03)
    queries = np.r_[model[:1000] + rng.normal(0, 0.01, (1000, 3)), [[1.0, 1.0, 1.0]]]
    exact, _ = cKDTree(model).query(queries, distance_upper_bound=0.02)
    approx, index = grid.query(queries, distance_upper_bound=0.02)
    both = np.isfinite(exact) & np.isfinite(approx)
    assert both.mean() > 0.95
    assert np.all(approx[both] >= exact[both] - 1e-12)
    assert np.all(approx[both] - exact[both] < 2 * np.sqrt(3) * 0.002)
    assert np.allclose(approx[both], np.linalg.norm(queries[both] - model[index[both]], axis=1))
    assert np.all(approx[np.isfinite(approx)] <= 0.02)
    assert approx[-1] == np.inf and index[-1] == len(model)


def test_near_symmetries_of_a_box_are_its_half_turns() -> None:
    from scipy.spatial import cKDTree

    from telepick.detector.detector import near_symmetries

    # A 8 x 5 x 3 cm box's surface: half turns about its axes map it onto itself, quarter turns do not.
    rng = np.random.default_rng(0)
    size = np.array([0.08, 0.05, 0.03])
    points = rng.uniform(-0.5, 0.5, (6000, 3)) * size
    axis = rng.integers(0, 3, len(points))
    points[np.arange(len(points)), axis] = np.sign(rng.uniform(-1, 1, len(points))) * size[axis] / 2
    turns = near_symmetries(points, cKDTree(points), 0.05, 6)
    angles = np.degrees(np.arccos(np.clip((np.trace(turns[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1)))
    assert len(turns) == 3
    assert np.allclose(angles, 180.0, atol=1.0)
    assert np.allclose(turns[:, :3, 3], 0.0, atol=2e-3)  # about the centre


def test_round_turns_are_every_step_about_a_near_round_axis(box_surface: Callable) -> None:
    """A 4 cm cylinder with a 3 mm key on its rim fits itself turned by any angle about its
    axis but for the key: the turns every 30 degrees about that axis, through the centroid,
    less the quarter turns (near_symmetries' own). A box has no round axis."""
    from scipy.spatial import cKDTree

    from telepick.detector.detector import round_turns

    rng = np.random.default_rng(0)
    angle, height = rng.uniform(0, 2 * np.pi, 8000), rng.uniform(-0.02, 0.02, 8000)
    side = np.c_[0.02 * np.cos(angle), 0.02 * np.sin(angle), height]
    radius, turn = 0.02 * np.sqrt(rng.uniform(0, 1, 4000)), rng.uniform(0, 2 * np.pi, 4000)
    caps = np.c_[radius * np.cos(turn), radius * np.sin(turn), np.where(rng.uniform(size=4000) < 0.5, -0.02, 0.02)]
    key = rng.uniform([0.02, -0.0015, -0.0015], [0.023, 0.0015, 0.0015], (300, 3))
    points = np.r_[side, caps, key] + [0.1, 0.0, 0.0]  # off the origin: turns through the centroid
    turns = round_turns(points, cKDTree(points), 0.05, 30.0)
    assert len(turns) == 8
    axes = [Rotation.from_matrix(t[:3, :3]).as_rotvec() for t in turns]
    assert all(abs(a[2]) > np.cos(np.radians(2)) * np.linalg.norm(a) for a in axes)  # about z (its principal axis)
    degrees = sorted(round(np.degrees(np.linalg.norm(a) * np.sign(a[2])) % 360) for a in axes)
    assert degrees == [30, 60, 120, 150, 210, 240, 300, 330]
    centre = points.mean(axis=0)
    assert np.allclose(np.einsum("sij,j->si", turns[:, :3, :3], centre) + turns[:, :3, 3], centre)
    assert len(round_turns(points, cKDTree(points), 0.05, 0.0)) == 0
    box, _ = box_surface(np.array([0.08, 0.05, 0.03]), 0.002)
    assert len(round_turns(box, cKDTree(box), 0.05, 30.0)) == 0


def test_round_turns_with_normals_are_about_the_line_the_part_turns_about_onto_itself() -> None:
    """A larger key on a cylinder's rim pulls its centroid a millimetre off its axis: turns
    through the centroid swing the cylinder by that much. Given the normals, the turns are about
    the line its points turn about onto themselves: the cylinder's own axis."""
    from scipy.spatial import cKDTree

    from telepick.detector.detector import _turn_line, round_turns

    rng = np.random.default_rng(0)
    angle, height = rng.uniform(0, 2 * np.pi, 8000), rng.uniform(-0.02, 0.02, 8000)
    radius, turn = 0.02 * np.sqrt(rng.uniform(0, 1, 4000)), rng.uniform(0, 2 * np.pi, 4000)
    top = rng.uniform(size=4000) < 0.5
    points = np.r_[
        np.c_[0.02 * np.cos(angle), 0.02 * np.sin(angle), height],  # the side
        np.c_[radius * np.cos(turn), radius * np.sin(turn), np.where(top, 0.02, -0.02)],  # the caps
        rng.uniform([0.02, -0.003, 0.008], [0.026, 0.003, 0.02], (600, 3)),  # the key
    ] + [0.1, 0.0, 0.0]  # fmt: skip
    normals = np.r_[
        np.c_[np.cos(angle), np.sin(angle), np.zeros(8000)],
        np.c_[np.zeros((4000, 2)), np.where(top, 1.0, -1.0)],
        np.tile([1.0, 0.0, 0.0], (600, 1)),  # (its outer face's)
    ]  # fmt: skip

    def off_axis_m(turns: np.ndarray) -> float:
        """How far the first turn's line passes from the cylinder's axis (x = 0.1, y = 0)."""
        axis, point = _turn_line(turns[0])
        assert abs(axis[2]) > np.cos(np.radians(0.5))
        point = point - [0.1, 0.0, 0.0]
        return float(np.linalg.norm(point - (point @ axis) * axis))

    through_centroid = round_turns(points, cKDTree(points), 0.05, 30.0)
    settled = round_turns(points, cKDTree(points), 0.05, 30.0, normals=normals)
    assert len(settled) == len(through_centroid) == 8
    assert off_axis_m(through_centroid) > 8e-4
    assert off_axis_m(settled) < 1e-4


def test_the_pose_that_fits_the_cluster_best_stays_however_the_view_ranks_it(box_surface: Callable) -> None:
    """The view evidence ranks poses that fit about as well; the best fit by share is kept on
    as well (``share_kept``), second: a noisy view can rank a flip above it."""
    from scipy.spatial import cKDTree

    from telepick.detector.clusters import batched_icp

    model, _ = box_surface(np.array([0.06, 0.05, 0.03]), 0.002)
    truth, shifted_x, shifted_y = np.eye(4), np.eye(4), np.eye(4)
    shifted_x[0, 3], shifted_y[1, 3] = 0.006, 0.006  # their faces across the shift pair with nothing
    hypotheses = np.stack([truth, shifted_x, shifted_y])

    def prefer_shifted(poses: np.ndarray) -> np.ndarray:  # a view that ranks the true pose last
        return np.linalg.norm(poses[:, :3, 3], axis=1)

    def kept(share_kept: int) -> np.ndarray:
        poses, share = batched_icp(
            hypotheses, model, cKDTree(model), model, thresholds=[0.005], keep=[2],
            view=prefer_shifted, view_gap=0.5, share_kept=share_kept,
        )  # fmt: skip
        assert len(poses) == 2
        return np.linalg.norm(poses[:, :3, 3], axis=1)

    assert np.all(kept(0) > 0.004)  # the view alone: both shifted poses
    offsets = kept(1)
    assert offsets[0] > 0.004 and offsets[1] < 1e-6  # the view's best first, the best fit second


def test_starts_tied_at_a_wide_threshold_all_go_on_not_only_the_first(box_surface: Callable) -> None:
    """At the wide early thresholds a half-turned pose pairs every cluster point, as the true
    one does; a cut through that tie must not keep only the starts that come first."""
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    from telepick.detector.clusters import batched_icp
    from telepick.transforms import rotation_angle_deg

    body, _ = box_surface(np.array([0.06, 0.04, 0.025]), 0.002)
    bump, _ = box_surface(np.array([0.01, 0.01, 0.01]), 0.002)
    model = np.vstack([body, bump + [0.022, 0.0, 0.0175]])  # a cube on top at one end: no half turn
    rng = np.random.default_rng(0)

    def pose(yaw_deg: float, shift: np.ndarray) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3], out[:3, 3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix(), shift
        return out

    turned = [pose(180.0 + rng.uniform(-2, 2), rng.uniform(-0.001, 0.001, 3)) for _ in range(20)]
    starts = np.stack([*turned, pose(4.0, np.array([0.002, 0.0, 0.0]))])  # the near start comes last
    poses, share = batched_icp(
        starts, model, cKDTree(model), model, thresholds=[0.02, 0.006, 0.004], keep=[15, 4, 1]
    )
    # The near start's fit (the half turns end over 170 degrees off, and pair fewer points).
    assert share[0] > 0.99
    assert rotation_angle_deg(poses[0][:3, :3]) < 4.0
    assert np.linalg.norm(poses[0][:3, 3]) < 2e-3


def test_of_starts_that_pair_every_point_the_closest_goes_on(box_surface: Callable) -> None:
    """A small part pairs every cluster point within the wide early thresholds from most
    starts: where more tie than twice the count kept, the cut goes to the starts whose pairs
    lie closest, not to the first."""
    from scipy.spatial import cKDTree

    from telepick.detector.clusters import batched_icp

    model, _ = box_surface(np.array([0.03, 0.02, 0.015]), 0.001)
    farther, farthest, nearer = np.eye(4), np.eye(4), np.eye(4)
    farther[:3, 3], farthest[:3, 3], nearer[:3, 3] = [0.004, 0.003, 0.0], [-0.004, 0.004, 0.0], [0.001, 0.0, 0.0]
    starts = np.stack([farther, farthest, nearer])
    poses, share = batched_icp(starts, model, cKDTree(model), model, thresholds=[0.02], keep=[1])
    assert share[0] == 1.0
    assert np.linalg.norm(poses[0][:3, 3]) < 0.001  # the nearer start's fit, first


def test_twin_fused_scan_every_part_found_where_it_lies() -> None:
    """Full detection on a fused twin scan (the demo's setting) against the twin's truth."""
    from scipy.spatial import cKDTree

    from telepick.detector.detector import Detector
    from telepick.detector.scenes import make_scene
    from telepick.objectdb.files import load_model
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    scene = make_scene(seed=1, objects=3, kind="fused", elevation_deg=50.0)
    detector = Detector()
    catalogue = object_catalogue()
    names = sorted({o.name for o in scene.objects})
    templates = []
    for name in names:
        model = load_model(asset_path(catalogue[name]))
        templates.append(detector.prepare_template(name, model.points, normals=model.normals))
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    found = detector.detect(prepared, templates)
    assert len(found) == len(scene.objects)  # no false positives
    for obj in scene.objects:
        vertices = read_mesh(asset_path(catalogue[obj.name]))[0]
        diameter = float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
        truth = vertices @ obj.world_from_object[:3, :3].T + obj.world_from_object[:3, 3]
        mine = [f for f in found if f.name == obj.name]
        assert mine, f"{obj.name} not found"
        # ADD-S: the detected surface lies on the true one (a symmetric twin would be fine to pick).
        errors = [
            float(cKDTree(truth).query(vertices @ f.scene_from_model[:3, :3].T + f.scene_from_model[:3, 3])[0].mean())
            for f in mine
        ]
        assert min(errors) < 0.02 * diameter, (obj.name, errors)


def test_a_flipped_part_in_a_packed_view_is_turned_back_on_its_own_cluster() -> None:
    """A part found half-turned in a cluttered view (tless_obj_06, 32 % hidden, a neighbour
    touching it) ends at its true pose: its turned twin is refined on its own cluster, where
    the box around it would also hold the neighbour that pulls the turned pose off."""
    from telepick.detector.bench import mssd, symmetries
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import make_scene
    from telepick.objectdb.files import load_model
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    scene = make_scene(seed=1, objects=5, kind="view", elevation_deg=30.0, clutter=True)
    part = next(o for o in scene.objects if o.name == "tless_obj_06")
    assert 0.2 < part.occlusion < 0.5
    path = asset_path(object_catalogue()["tless_obj_06"])
    model = load_model(path)
    detector = Detector()
    template = detector.prepare_template("tless_obj_06", model.points, normals=model.normals)
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    vertices, triangles = read_mesh(path)
    half_turn = np.diag([-1.0, -1.0, 1.0, 1.0])  # about the model's z, one of its near-symmetries
    assert any(np.allclose(turn[:3, :3], half_turn[:3, :3], atol=0.05) for turn in template.alternatives)
    flipped = detector.verify_pose(prepared, template, part.world_from_object @ half_turn)
    assert flipped is not None and flipped.cluster >= 0
    limit = 0.1 * float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    syms = symmetries(vertices, triangles)
    assert mssd(vertices, flipped.scene_from_model, part.world_from_object, syms) > limit  # a wrong pose
    kept = detector._with_alternatives(prepared, template, [flipped])
    assert len(kept) == 1
    assert mssd(vertices, kept[0].scene_from_model, part.world_from_object, syms) < 0.5 * limit


def test_a_larger_part_sunk_into_the_table_does_not_take_a_smaller_ones_cluster() -> None:
    """In the twin's cluttered view 0, tless_obj_21 posed on tless_obj_19's points explains
    them, but only by reaching 8 mm into the table, where the plane cut left no points that
    could refute it: without the check (``max_sink_m``) it is one of obj_21's instances; with
    it that pose is refused, and the cluster goes to obj_19."""
    from telepick.detector.bench import mssd, symmetries
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import make_scene
    from telepick.objectdb.files import load_model
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    scene = make_scene(seed=0, objects=4, kind="view", elevation_deg=25.0, clutter=True)
    small = next(o for o in scene.objects if o.name == "tless_obj_19")
    catalogue = object_catalogue()
    detector = Detector()
    templates = {}
    for name in sorted({o.name for o in scene.objects}):
        model = load_model(asset_path(catalogue[name]))
        templates[name] = detector.prepare_template(name, model.points, normals=model.normals)
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)

    def near(found: list, name: str) -> list:
        return [f for f in found if f.name == name and np.linalg.norm(f.scene_from_model[:3, 3] - small.world_from_object[:3, 3]) < 0.02]

    unchecked = Detector(DetectionConfig(max_sink_m=1.0)).detect_template(prepared, templates["tless_obj_21"])
    [sunk] = near(unchecked, "tless_obj_21")
    assert detector.verify_pose(prepared, templates["tless_obj_21"], sunk.scene_from_model) is None
    found = detector.detect(prepared, list(templates.values()))
    assert not near(found, "tless_obj_21")
    [mine] = near(found, "tless_obj_19")
    vertices, triangles = read_mesh(asset_path(catalogue["tless_obj_19"]))
    limit = 0.1 * float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    assert mssd(vertices, mine.scene_from_model, small.world_from_object, symmetries(vertices, triangles)) < limit


def test_segments_join_close_clusters_and_split_nearly_touching_parts() -> None:
    """Clusters 2 cm apart are also tried as one (a view cuts a concave part in two), clusters
    farther apart are not; a cluster of two blobs 9 mm apart (joined at the 12 mm cluster
    radius) is also tried as each blob, credited to its cluster or to none."""
    from telepick.detector.clusters import segments

    rng = np.random.default_rng(2)

    def blob(centre: list[float], n: int = 300) -> np.ndarray:
        return np.asarray(centre) + rng.uniform(-0.01, 0.01, (n, 3))

    # A and B 2 cm apart, C far from both, D and E (one cluster) 9 mm apart.
    points = np.vstack([blob([0, 0, 0]), blob([0.04, 0, 0]), blob([0.3, 0, 0]), blob([0, 0.3, 0]), blob([0.029, 0.3, 0])])
    labels = euclidean_clusters(points, distance_m=0.012, min_points=40)
    a, b, c, d = labels[0], labels[300], labels[600], labels[900]
    assert len({a, b, c, d}) == 4 and labels[1200] == d
    found = segments(points, labels, merge_gap_m=0.03, split_radius_m=0.006, min_points=40)
    by_labels = {s.labels: s for s in found}
    assert [s.key for s in found[:4]] == [0, 1, 2, 3]  # the clusters first, by label
    union = by_labels[frozenset({a, b})]
    assert np.array_equal(np.sort(union.members), np.flatnonzero((labels == a) | (labels == b)))
    assert not any(c in s.labels and len(s.labels) > 1 for s in found)
    pieces = [s for s in found if s.labels == frozenset({d, -1})]
    assert sorted(len(s.members) for s in pieces) == [300, 300]
    assert {tuple(np.unique(s.members // 300)) for s in pieces} == {(3,), (4,)}
    assert union.extent < 0.075  # 6 cm by 2 cm by 2 cm: its box diagonal
    alone = segments(points, labels, merge_gap_m=0.0, split_radius_m=0.0, min_points=40)
    assert [s.labels for s in alone] == [frozenset({label}) for label in range(4)]


def test_a_channel_its_own_shadow_cuts_in_two_is_found_whole(ray_cast: Callable) -> None:
    """A U channel on a table seen across its walls: the near wall shades the floor, so the
    view holds it as two clusters (near wall; floor strip and far wall) 18 mm apart, neither
    the whole part. Their union is tried as one object, and the part is found where it lies."""
    o3d = pytest.importorskip("open3d")
    from scipy.spatial import cKDTree

    from telepick.detector.detector import Detector
    from telepick.detector.surface import downsample

    def channel() -> list:  # walls 18 x 50 x 30 mm either side of a 18 mm wide, 12 mm floor
        parts = []
        for x0, width, height in [(-0.027, 0.018, 0.03), (-0.009, 0.018, 0.012), (0.009, 0.018, 0.03)]:
            box = o3d.geometry.TriangleMesh.create_box(width, 0.05, height)
            parts.append(box.translate([x0, -0.025, 0.0]))
        return parts

    # The template: the part's outer surface as sensors all around see it (no inner faces).
    alone = o3d.t.geometry.RaycastingScene()
    for part in channel():
        alone.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(part))
    directions = [d for d in itertools.product((-1, 0, 1), repeat=3) if any(d)]
    views = [
        ray_cast(alone, 0.3 * np.asarray(d) / np.linalg.norm(d), fov_deg=50, center=(0, 0, 0.02), size=(160, 120))
        for d in directions
    ]
    model = downsample(np.vstack([p for p, _ in views]), 0.002, normals=np.vstack([n for _, n in views]))
    # The scene: the channel turned 30 degrees about the vertical, on a table, one view.
    yaw = np.radians(30.0)
    truth = np.eye(4)
    truth[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    truth[:3, 3] = [0.02, -0.01, 0.0]
    world = o3d.t.geometry.RaycastingScene()
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.01).translate([-0.3, -0.3, -0.01])
    world.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    for part in channel():
        world.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(part.transform(truth)))
    across = truth[:3, 0]  # the walls' normal
    eye = 0.6 * np.cos(np.radians(50)) * across + [0.02, -0.01, 0.6 * np.sin(np.radians(50))]
    points, normals = ray_cast(world, eye, fov_deg=50, center=(0, 0, 0.02), size=(480, 360))
    points = points + np.random.default_rng(3).normal(0, 0.0008, points.shape)
    detector = Detector()
    scene = detector.prepare_scene(points, normals=normals)
    template = detector.prepare_template("channel", model.points, normals=model.normals)
    local = (scene.points - truth[:3, 3]) @ truth[:3, :3]
    on_part = cKDTree(template.points).query(local)[0] < 0.004
    held = np.bincount(scene.labels[on_part & (scene.labels >= 0)])
    assert np.count_nonzero(held > 40) == 2  # the view cut it in two
    found = detector.detect(scene, [template])
    assert found
    moved = model.points @ found[0].scene_from_model[:3, :3].T + found[0].scene_from_model[:3, 3]
    true = model.points @ truth[:3, :3].T + truth[:3, 3]
    assert cKDTree(true).query(moved)[0].mean() < 0.002  # ADI: the channel is symmetric


def test_a_tilted_thin_plate_does_not_slide_off_in_its_refinement(shared_data: Path, ray_cast: Callable) -> None:
    """A 44 x 66 x 2.7 mm plate with holes, leaning on the table, one noisy view. The point-to-
    plane refinement on its cluster slid it 4 cm along its face (nothing was found: measured
    with ``cluster_refine_max_shift`` 10); a refinement that carries the part's centre that
    far is replaced by the crop's LM-ICP, and the plate is found where it lies."""
    o3d = pytest.importorskip("open3d")
    from scipy.spatial import cKDTree

    from telepick.detector.detector import Detector
    from telepick.objectdb.files import sample_surface
    from telepick.robot.assets import read_mesh

    vertices, triangles = read_mesh(shared_data / "object_meshes" / "trimesh_models" / "plate_holes.STL")
    vertices = (vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2) * 0.000216  # inches -> 44 mm
    pose = np.eye(4)
    rotation = [[-0.8994, -0.1438, 0.4128], [-0.4162, -0.0067, -0.9092], [0.1335, -0.9896, -0.0539]]
    u, _, w = np.linalg.svd(rotation)
    pose[:3, :3] = u @ w
    pose[:3, 3] = [-0.0511, -0.0851, -(vertices @ pose[:3, :3].T)[:, 2].min()]
    world = o3d.t.geometry.RaycastingScene()
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.01).translate([-0.3, -0.3, -0.01])
    world.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    placed = (vertices @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    world.add_triangles(o3d.core.Tensor(placed), o3d.core.Tensor(triangles.astype(np.uint32)))
    eye = np.array([0.4115, -0.2511, 0.5745])
    rng = np.random.default_rng(2)
    # A depth sensor's noise along each ray, growing with range.
    points, normals = ray_cast(world, eye, noise=lambda t: rng.normal(0, 0.001 + 0.0015 * t**2))
    keep = (np.abs(points[:, :2]) < 0.28).all(axis=1) & (points[:, 2] > -0.005)
    detector = Detector()
    scene = detector.prepare_scene(points[keep], normals=normals[keep])
    model_points, model_normals, _ = sample_surface(vertices, triangles, count=20000, seed=1)
    template = detector.prepare_template("plate", model_points, normals=model_normals)
    found = detector.detect(scene, [template])
    assert found
    true = cKDTree(template.points @ pose[:3, :3].T + pose[:3, 3])
    moved = template.points @ found[0].scene_from_model[:3, :3].T + found[0].scene_from_model[:3, 3]
    assert true.query(moved)[0].mean() < 0.003  # ADI under 3 mm (of a 79 mm part)


def test_parts_that_touch_are_found_by_the_packed_generator(ray_cast: Callable) -> None:
    """A block, a drum and a cone on a table, 0.5 mm apart: one cluster, too large for any of
    them. With the Hough generator off (to see the third generator on its own), the cluster
    generator finds at most one of them; the packed one, each where it lies."""
    o3d = pytest.importorskip("open3d")
    from scipy.spatial import cKDTree

    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector
    from telepick.objectdb.files import sample_surface

    gap = 0.0005
    shapes = {
        "block": o3d.geometry.TriangleMesh.create_box(0.06, 0.04, 0.025).translate([-0.03, -0.02, 0.0]),
        "drum": o3d.geometry.TriangleMesh.create_cylinder(0.02, 0.05, 48, 4).translate([0, 0, 0.025]),
        "cone": o3d.geometry.TriangleMesh.create_cone(0.025, 0.045, 48, 4),
    }
    places = {"drum": [0.0, 0.0], "block": [0.0, 0.04 + gap], "cone": [0.055 + gap, 0.04 + gap]}
    world = o3d.t.geometry.RaycastingScene()
    table = o3d.geometry.TriangleMesh.create_box(0.6, 0.6, 0.01).translate([-0.3, -0.3, -0.01])
    world.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    for name, mesh in shapes.items():
        world.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh(mesh).translate([*places[name], 0.0])))
    rng = np.random.default_rng(1)
    points, normals = ray_cast(
        world, np.array([0.1, -0.05, 0.5]), center=(0.01, 0.02, 0.02), noise=lambda r: rng.normal(0, 0.001, r.shape)
    )
    surfaces = {name: sample_surface(np.asarray(m.vertices), np.asarray(m.triangles), count=20000, seed=0) for name, m in shapes.items()}

    def found_where_they_lie(packed: bool) -> set[str]:
        detector = Detector(DetectionConfig(hough_hypotheses=False, packed_hypotheses=packed))
        scene = detector.prepare_scene(points, normals=normals)
        assert len(np.unique(scene.labels[scene.labels >= 0])) == 1  # the three touch: one cluster
        templates = [detector.prepare_template(name, p, normals=n) for name, (p, n, _) in surfaces.items()]
        right = set()
        for instance in detector.detect(scene, templates):
            model = surfaces[instance.name][0][::10]
            pose = instance.scene_from_model
            true = model + [*places[instance.name], 0.0]
            if cKDTree(true).query(model @ pose[:3, :3].T + pose[:3, 3])[0].mean() < 0.0015:  # ADI: all symmetric
                right.add(instance.name)
        return right

    assert len(found_where_they_lie(packed=False)) <= 1
    assert found_where_they_lie(packed=True) == set(shapes)


def test_obj_30_keeps_its_turn_in_a_fused_scan(mssd_of_found: Callable) -> None:
    """tless_obj_30 in fused scan 3 of the bench (nearly a body of revolution: the bench scores
    its quarter turns as symmetries). Fitted onto the template at the 4 mm working voxel, its
    cluster fit settled 45 degrees off (MSSD 0.25 d); onto the template at the refinement voxel,
    as fine as the points that pair with it, it is found."""
    from telepick.detector.bench import _templates, bench_scene
    from telepick.detector.config import DetectionConfig, part_diameter
    from telepick.detector.detector import Detector
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    scene = bench_scene("fused", 3)
    [part] = [o for o in scene.objects if o.name == "tless_obj_30"]
    shipped = _templates(sorted({o.name for o in scene.objects}))
    detector = Detector(DetectionConfig().for_parts(part_diameter(p) for p, _ in shipped.values()))
    templates = [detector.prepare_template(name, p, normals=q) for name, (p, q) in shipped.items()]
    prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
    vertices, triangles = read_mesh(asset_path(object_catalogue()[part.name]))
    errors = mssd_of_found(detector.detect(prepared, templates), part.world_from_object, vertices, triangles, part.name)
    assert errors and min(errors) < 0.1 * part_diameter(vertices), errors


def test_within_round_solid_is_what_a_part_sweeps_about_its_axis() -> None:
    """A stepped cylinder (2 cm radius up to 2 cm high, 1 cm above that) sampled on one side
    only still sweeps the whole stepped solid about its axis: a point opposite the samples is
    inside where the radius there holds it, outside beyond that radius or the ends by more than
    the margin."""
    from telepick.detector.detector import within_round_solid

    rng = np.random.default_rng(0)
    turn, height = rng.uniform(0, 0.5, 4000), rng.uniform(0, 0.04, 4000)  # one side: 0-30 degrees
    radius = np.where(height < 0.02, 0.02, 0.01)
    model = np.c_[radius * np.cos(turn), radius * np.sin(turn), height] + [0.1, 0.0, 0.0]
    axis, centre = np.array([0.0, 0.0, 1.0]), np.array([0.1, 0.0, 0.0])
    opposite = np.array([
        [-0.015, 0.0, 0.01],  # inside the wide step
        [-0.015, 0.0, 0.03],  # beside the narrow step by 5 mm
        [-0.011, 0.0, 0.03],  # beside it within the margin
        [-0.0215, 0.0, 0.01],  # beyond the wide step, within the margin
        [-0.024, 0.0, 0.01],  # beyond it
        [0.0, 0.0, 0.0415],  # above the top, within the margin
        [0.0, 0.0, 0.046],  # above it
        [0.0, 0.0, -0.004],  # below the bottom
    ]) + centre  # fmt: skip
    inside = within_round_solid(model, axis, centre, opposite, 0.002, 0.001)
    assert inside.tolist() == [True, False, True, True, False, True, False, False]
