"""Each detection stage on known geometry."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from telepick.detector.descriptors import (
    SHOT_COLOUR_LENGTH,
    SHOT_LENGTH,
    local_reference_frames,
    shot_descriptors,
)
from telepick.detector.grouping import hough_clusters, kabsch, match_descriptors, pose_of_cluster
from telepick.detector.keypoints import harris3d
from telepick.detector.surface import downsample, orient_consistently
from telepick.fusion.normals import neighbours
from telepick.objectdb.files import sample_surface
from telepick.robot.world import box_mesh


def _cube(size: float = 0.06, voxel: float = 0.004, seed: int = 0):  # noqa: ANN202
    vertices, triangles = box_mesh((size, size, size))
    points, normals, _ = sample_surface(vertices, triangles, count=30000, seed=seed)
    cloud = downsample(points, voxel, normals=normals)
    return cloud.points, cloud.normals


def _pose(angles_deg: tuple[float, float, float], translation: tuple[float, float, float]) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", angles_deg, degrees=True).as_matrix()
    pose[:3, 3] = translation
    return pose


def test_harris_responds_most_at_a_cubes_corners() -> None:
    points, normals = _cube()
    keypoints, response = harris3d(points, normals, radius_m=0.012, nms_radius_m=0.02, threshold=0.01, return_response=True)
    corners = np.array([[x, y, z] for x in (-0.03, 0.03) for y in (-0.03, 0.03) for z in (-0.03, 0.03)])
    distance = np.linalg.norm(points[keypoints][:, None] - corners[None], axis=2)
    assert len(keypoints) == 8
    assert np.all(distance.min(axis=1) < 0.008)  # every keypoint at a corner ...
    assert len(set(distance.argmin(axis=1))) == 8  # ... one per corner
    face_centres = np.linalg.norm(points - np.array([0.0, 0.0, 0.03]), axis=1) < 0.01
    assert response[face_centres].max() < 1e-6 < response[keypoints].min()


def test_shot_is_invariant_to_rotation_and_translation() -> None:
    rng = np.random.default_rng(1)
    vertices, triangles = box_mesh((0.08, 0.05, 0.03))
    points, normals, _ = sample_surface(vertices, triangles, count=8000)
    points = points + rng.normal(0, 1e-4, points.shape)
    colours = rng.integers(0, 255, (len(points), 3), dtype=np.uint8)
    lab = np.asarray(colours, dtype=np.float64)  # any per-point values: the same on both sides
    keypoints = points[rng.choice(len(points), 40, replace=False)]
    pose = _pose((30, -50, 110), (0.3, -0.2, 0.5))
    moved, turned = points @ pose[:3, :3].T + pose[:3, 3], normals @ pose[:3, :3].T
    a, frames_a = shot_descriptors(points, normals, keypoints, radius_m=0.03, lab=lab)
    b, frames_b = shot_descriptors(moved, turned, keypoints @ pose[:3, :3].T + pose[:3, 3], radius_m=0.03, lab=lab)
    assert a.shape == (40, SHOT_COLOUR_LENGTH)
    assert np.allclose(a, b, atol=1e-4)
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0, atol=1e-5)
    # The frames turn with the object: L_b = L_a R^T.
    assert np.allclose(frames_b, frames_a @ pose[:3, :3].T, atol=1e-6)
    shape, _ = shot_descriptors(points, normals, keypoints, radius_m=0.03)
    assert shape.shape == (40, SHOT_LENGTH)


def test_local_frames_are_orthonormal_and_right_handed() -> None:
    points, _ = _cube()
    frames = local_reference_frames(points, points[::37], radius_m=0.03)
    assert np.allclose(np.einsum("kij,klj->kil", frames, frames), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(frames), 1.0)


def test_hough_voting_recovers_a_known_translation() -> None:
    rng = np.random.default_rng(2)
    points, _ = _cube()
    keypoints = points[rng.choice(len(points), 60, replace=False)]
    frames = local_reference_frames(points, keypoints, radius_m=0.03)
    centre = points.mean(axis=0)
    offsets = np.einsum("kij,kj->ki", frames, centre - keypoints)
    shift = np.array([0.4, -0.1, 0.25])
    # Scene: the same keypoints shifted (their frames unchanged), plus 40 wrong matches.
    scene_points = np.r_[keypoints + shift, rng.uniform(-0.5, 0.5, (40, 3))]
    scene_frames = np.r_[frames, Rotation.random(40, random_state=3).as_matrix()]
    all_offsets = np.r_[offsets, offsets[rng.integers(0, 60, 40)]]
    clusters = hough_clusters(scene_points, scene_frames, all_offsets, bin_m=0.01, min_votes=5)
    assert clusters and clusters[0].votes >= 60
    assert np.linalg.norm(clusters[0].reference - (centre + shift)) < 1e-6
    assert set(range(60)) <= set(clusters[0].members.tolist())


def test_pose_of_a_cluster_and_kabsch() -> None:
    rng = np.random.default_rng(4)
    points, _ = _cube()
    keypoints = points[rng.choice(len(points), 30, replace=False)]
    frames = local_reference_frames(points, keypoints, radius_m=0.03)
    pose = _pose((10, 20, 30), (0.1, 0.2, 0.3))
    scene = keypoints @ pose[:3, :3].T + pose[:3, 3]
    scene[:5] += 0.05  # five wrong correspondences
    found, inliers = pose_of_cluster(scene, frames @ pose[:3, :3].T, keypoints, frames, inlier_m=0.003)
    assert np.allclose(found, pose, atol=1e-6)
    assert not inliers[:5].any() and inliers[5:].all()
    batch = kabsch(np.stack([keypoints] * 2), np.stack([keypoints @ pose[:3, :3].T + pose[:3, 3]] * 2))
    assert np.allclose(batch, pose, atol=1e-9)


def test_matching_keeps_close_descriptors_only() -> None:
    rng = np.random.default_rng(5)
    template = rng.normal(size=(50, 352)).astype(np.float32)
    template /= np.linalg.norm(template, axis=1, keepdims=True)
    noisy = template[:10] + rng.normal(0, 0.01, (10, 352)).astype(np.float32)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    far = rng.normal(size=(10, 352)).astype(np.float32)
    far /= np.linalg.norm(far, axis=1, keepdims=True)
    scene_index, template_index, squared = match_descriptors(np.r_[noisy, far], template, max_squared_distance=0.45)
    assert scene_index.tolist() == list(range(10)) and template_index.tolist() == list(range(10))
    assert np.all(squared < 0.45)


def test_normal_orientation_is_made_consistent() -> None:
    points, normals = _cube()
    rng = np.random.default_rng(6)
    flipped = normals * np.where(rng.random(len(normals)) < 0.5, -1.0, 1.0)[:, None]
    index = neighbours(cKDTree(points), points, k=12, radius_m=0.012)
    oriented = orient_consistently(flipped, index)
    agree = np.einsum("ij,ij->i", oriented, normals)
    assert np.all(agree > 0.99) or np.all(agree < -0.99)  # one global sign for the whole surface


def test_symmetries_find_a_half_turn_off_the_principal_axes() -> None:
    """tless_obj_23 is symmetric under a half turn about its own y axis (a few small features
    tilt its principal axes off it); tless_obj_09 has no symmetry."""
    from telepick.detector.bench import symmetries
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    catalogue = object_catalogue()
    syms = symmetries(*read_mesh(asset_path(catalogue["tless_obj_23"])))
    half_turn_y = np.diag([-1.0, 1.0, -1.0])
    assert np.allclose(syms[0], np.eye(4))
    assert any(np.trace(s[:3, :3].T @ half_turn_y) > 2.99 for s in syms[1:])
    assert len(symmetries(*read_mesh(asset_path(catalogue["tless_obj_09"])))) == 1


def test_symmetries_land_on_an_octagons_eighth_turns_and_discretise_a_cylinder_finely() -> None:
    """The 10 degree grid passes an octagon's 40 and 50 degree turns, within tolerance of its
    45 degree one: each is registered onto the surface, so the set is the octagon's 16 (its
    eighth turns, and each after a flip) and a pose right to the degree is not scored 5 off. A
    cylinder's turns come in BOP's 1.1 degree steps."""
    from telepick.detector.bench import symmetries
    from telepick.detector.scenes import _prism

    def prism(sides: int) -> tuple[np.ndarray, np.ndarray]:
        angles = np.arange(sides) * 2 * np.pi / sides
        return _prism(0.03 * np.stack([np.cos(angles), np.sin(angles)], axis=1), np.zeros(2), 0.02)

    def upright_angles(syms: np.ndarray) -> np.ndarray:
        """The turns about the prism's axis, in degrees, sorted."""
        upright = syms[syms[:, 2, 2] > 0.999]
        return np.sort(np.degrees(np.arctan2(upright[:, 1, 0], upright[:, 0, 0])) % 360)

    octagon = symmetries(*prism(8))
    assert len(octagon) == 16
    angles = upright_angles(octagon)
    assert np.allclose(angles, np.arange(0, 360, 45), atol=0.6), angles
    cylinder = symmetries(*prism(120))
    angles = upright_angles(cylinder)
    assert len(cylinder) == 2 * len(angles) and np.diff(np.r_[angles, angles[0] + 360]).max() < 1.2


def _table(rng: np.random.Generator, height: float = 0.0, step: float = 0.003) -> np.ndarray:
    """A 0.5 m square table top at ``height``, with 1 mm of depth noise."""
    g = np.arange(-0.25, 0.25, step)
    xx, yy = np.meshgrid(g, g)
    return np.c_[xx.ravel(), yy.ravel(), height + rng.normal(0, 0.001, xx.size)]


def test_support_layers_go_and_parts_tops_in_line_stay(box_surface) -> None:
    """A second layer of the table (a fused scan's drift, 10 mm up) is removed with it; the top
    faces of six 13 mm high parts, in one plane by chance, are parts and stay."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(4)
    detector = Detector(DetectionConfig(visibility=False, cluster_hypotheses=False))

    def on_table(height: float, layer: bool) -> tuple[np.ndarray, np.ndarray]:
        faces, _ = box_surface(np.array([0.06, 0.06, height]), 0.003)
        parts = np.vstack([faces + [x, y, height / 2] for x in (-0.15, 0.0, 0.15) for y in (-0.1, 0.1)])
        support = [_table(rng)]
        if layer:
            drift = _table(rng, 0.01)
            support.append(drift[drift[:, 0] > -0.1])  # most of the table, not all
        return detector.prepare_scene(np.vstack([*support, parts])).points, parts

    kept, parts = on_table(0.03, layer=True)
    away = cKDTree(parts).query(kept)[0] > 0.01
    assert np.count_nonzero(away) < 50, kept[away]  # both table layers gone
    kept, parts = on_table(0.013, layer=False)
    tops = parts[parts[:, 2] > 0.012]
    assert np.mean(cKDTree(kept).query(tops)[0] < 0.004) > 0.9  # the top faces are all there


def test_a_flat_part_in_the_tables_noisy_band_stays(box_surface) -> None:
    """A far sensor's table has a noise tail above its band, a second layer (sparse, all over it)
    that goes; a 10 mm high part lying in that layer's band fills its cells and stays, while a
    tall part's foot there (its body above it) goes with the layer."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(5)
    detector = Detector(DetectionConfig(visibility=False, cluster_hypotheses=False))
    table = _table(rng)
    tail = table[rng.random(len(table)) < 0.03].copy()
    tail[:, 2] = rng.uniform(0.0055, 0.009, len(tail))
    flat_faces, _ = box_surface(np.array([0.05, 0.05, 0.01]), 0.003)
    flat = flat_faces + [-0.1, 0.0, 0.005]
    tall_faces, _ = box_surface(np.array([0.05, 0.05, 0.04]), 0.003)
    tall = tall_faces + [0.1, 0.0, 0.02]
    kept = detector.prepare_scene(np.vstack([table, tail, flat, tall])).points
    near = cKDTree(kept)
    top = flat[flat[:, 2] > 0.009]
    assert np.mean(near.query(top)[0] < 0.004) > 0.9  # the flat part is all there
    away = cKDTree(np.vstack([flat, tall])).query(kept)[0] > 0.01
    assert np.count_nonzero(away) < 20, kept[away]  # the noise tail is gone
    foot = tall[(tall[:, 2] > 0.004) & (tall[:, 2] < 0.009)]
    assert np.mean(near.query(foot)[0] < 0.002) < 0.2  # the tall part's foot went with it


def _plate_beside_a_box(
    box_surface, rng: np.random.Generator, *, thickness: float, table_noise: float, plate_noise: float = 0.0  # noqa: ANN001
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A table (``table_noise`` of depth noise) with an 8 x 5 cm plate lying flat on it and a
    4 cm box beside it, as seen from above (the table under the plate and the plate's underside
    hidden): ``(scene, plate, box)``."""
    table = _table(rng)
    table[:, 2] *= table_noise / 0.001
    plate_faces, plate_normals = box_surface(np.array([0.08, 0.05, thickness]), 0.002)
    plate = plate_faces[plate_normals[:, 2] > -0.5] + [0.05, 0.02, thickness / 2]
    if plate_noise > 0:
        plate += rng.normal(0, plate_noise, plate.shape)
    hidden = (np.abs(table[:, 0] - 0.05) < 0.04) & (np.abs(table[:, 1] - 0.02) < 0.025)
    box_faces, _ = box_surface(np.array([0.05, 0.05, 0.04]), 0.003)
    box = box_faces + [-0.1, 0.0, 0.02]
    return np.vstack([table[~hidden], plate, box]), plate, box


def test_the_supports_band_is_as_thick_as_its_noise(box_surface) -> None:
    """Under 0.3 mm of noise a 3 mm plate lying flat beside a box stays, and the table goes (5
    robust sigmas of its points below it: about 1.1 mm); the 5 mm band of a noisy sensor took
    the plate with it (the band alone: without thin_parts). Heights of 2 mm noise fill the band, and parts above it change nothing."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector, _support_band

    rng = np.random.default_rng(6)
    scene, plate, tall = _plate_beside_a_box(box_surface, rng, thickness=0.003, table_noise=0.0003)
    top = plate[plate[:, 2] > 0.0025]
    for sigmas, stays in ((5.0, True), (0.0, False)):
        config = DetectionConfig(visibility=False, cluster_hypotheses=False, support_band_sigmas=sigmas, thin_parts=False)
        kept = Detector(config).prepare_scene(scene).points
        assert (np.mean(cKDTree(kept).query(top)[0] < 0.003) > 0.9) == stays, sigmas
        assert np.count_nonzero(cKDTree(np.vstack([plate, tall])).query(kept)[0] > 0.005) < 20  # the table went
    config = DetectionConfig()
    quiet = np.r_[rng.normal(0, 0.0003, 20000), rng.uniform(0.002, 0.05, 5000)]
    assert _support_band(quiet, config) == pytest.approx(0.0015, rel=0.1)
    assert _support_band(rng.normal(0, 0.0001, 20000), config) == config.min_support_band_m
    assert _support_band(rng.normal(0, 0.002, 20000), config) == config.plane_distance_m
    assert _support_band(np.full(50, -0.001), config) == config.plane_distance_m  # too few to measure


def test_a_plate_thinner_than_the_supports_band_stays_where_it_lies_flat(box_surface) -> None:
    """Under 1 mm of noise the support's band is about 4 mm: a 3.5 mm plate lying flat lies in
    it, yet its cells' points lie clearly above the table, and it stays (``thin_parts``); the
    table goes, and so do a tall box's foot and its footprint's rim in the band."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(7)
    scene, plate, tall = _plate_beside_a_box(box_surface, rng, thickness=0.0035, table_noise=0.001, plate_noise=0.001)
    top = plate[plate[:, 2] > 0.003]
    foot = tall[(tall[:, 2] > 0.001) & (tall[:, 2] < 0.003)]
    for thin in (True, False):
        kept = Detector(DetectionConfig(visibility=False, cluster_hypotheses=False, thin_parts=thin)).prepare_scene(scene).points
        near = cKDTree(kept)
        assert (np.mean(near.query(top)[0] < 0.003) > 0.9) == thin, thin
        assert np.count_nonzero(cKDTree(np.vstack([plate, tall])).query(kept)[0] > 0.005) < 20  # the table went
        assert np.mean(near.query(foot)[0] < 0.002) < 0.2  # the box's foot went with it


def test_with_no_table_a_parts_large_face_is_no_support(box_surface) -> None:
    """Parts floating (surface samples, no table): the largest plane is a 16 x 14 cm plate's
    face, over a fifth of the points. With parts beside the plate's outline, or on both sides of
    it, it is no support, and nothing is cut away (the old cut dropped a whole side)."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    plate, _ = box_surface(np.array([0.16, 0.14, 0.015]), 0.003)
    cube, _ = box_surface(np.array([0.04, 0.04, 0.04]), 0.003)
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    any_plane = checked.model_copy(update={"support_min_over": 0.0, "support_max_below": 1e9})
    for offsets in ([(0, 0, 0.05), (0.14, 0, 0.0), (-0.13, 0.05, 0.03)], [(0, 0, 0.05), (0, 0, -0.05), (0.03, 0.03, 0.06)]):
        points = np.vstack([plate, *(cube + offset for offset in offsets)])
        scene = Detector(checked).prepare_scene(points)
        assert scene.plane is None
        assert np.all(cKDTree(scene.points).query(points)[0] < 0.005)  # every part kept whole
        cut = Detector(any_plane).prepare_scene(points)
        assert cut.plane is not None and np.mean(cKDTree(cut.points).query(points)[0] < 0.005) < 0.8


def test_parts_resting_on_nothing_have_their_bottoms_in_one_plane_and_it_is_no_support() -> None:
    """Five made-up parts sampled from their meshes as they would rest on a floor, with no
    floor or table in the scene: their bottom faces lie in one plane, a fifth of the points,
    and every part stands over its outline. Those faces cover under half of it, so it is no
    support, and the parts are kept whole (taken for one, it cut a quarter of them away)."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import unseen_parts

    places = ((-0.12, -0.1), (0.1, -0.12), (0.0, 0.12), (-0.13, 0.1), (0.13, 0.08))
    parts = unseen_parts(2)
    points = np.vstack([
        sample_surface(v, t, count=3000, seed=i)[0] + [x, y, -v[:, 2].min()]
        for i, ((v, t), (x, y)) in enumerate(zip((parts[name] for name in sorted(parts)), places, strict=True))
    ])  # fmt: skip
    assert np.mean(np.abs(points[:, 2]) < 1e-9) > 0.15
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    scene = Detector(checked).prepare_scene(points)
    assert scene.plane is None
    assert np.all(cKDTree(scene.points).query(points)[0] < 0.005)  # every part kept whole
    uncovered = Detector(checked.model_copy(update={"support_fill": 0.0})).prepare_scene(points)
    assert uncovered.plane is not None and np.mean(cKDTree(uncovered.points).query(points)[0] < 0.005) < 0.9


def test_a_table_whose_sides_are_seen_is_still_the_support(box_surface) -> None:
    """A 2 cm thick table seen past its rim: the two sides towards the camera hang below the
    top's plane, at the top's outline. They are its edge, not parts under a floating face, so
    the table is cut away with them and the parts on it are all kept; counted up to the very
    edge, the sides alone would make it no support."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(5)
    g = np.arange(-0.25, 0.25, 0.003)
    side, down = (a.ravel() for a in np.meshgrid(g, np.arange(-0.02, 0.0, 0.003)))
    rim = np.full(side.size, g.max())
    sides = np.vstack([np.c_[rim, side, down], np.c_[side, rim, down]])
    sides += rng.normal(0, 0.001, sides.shape)
    cube, _ = box_surface(np.array([0.04, 0.04, 0.04]), 0.003)
    parts = np.vstack([cube + [x, y, 0.02] for x, y in ((-0.1, 0.0), (0.1, 0.05), (0.0, -0.12))])
    points = np.vstack([_table(rng), sides, parts])
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    scene = Detector(checked).prepare_scene(points)
    assert scene.plane is not None and abs(scene.plane[2]) > 0.99
    assert np.all(np.abs(scene.points @ scene.plane[:3] + scene.plane[3]) > checked.plane_distance_m)
    standing = parts[parts[:, 2] > 2 * checked.plane_distance_m]
    assert np.mean(cKDTree(scene.points).query(standing)[0] < 0.005) > 0.95  # the parts all kept
    assert np.all(scene.points[:, 2] > 0.0)  # and nothing of the table (its sides went with it)
    at_the_edge = Detector(checked.model_copy(update={"support_edge_m": 0.0})).prepare_scene(points)
    assert at_the_edge.plane is None


def test_a_table_sampled_all_round_goes_with_its_underside_whichever_plane_is_found(box_surface) -> None:
    """A scene sampled from meshes (not seen by a sensor): a 40 x 40 x 3 cm table slab, every
    face sampled, with three cubes on it, and then a 1 x 1 m floor 30 cm under it too. The
    table's underside holds more points than the cubes above its top, and the floor more than
    the top: the parts stand on the top all the same, so the top is the support, the slab (and
    the floor) go, and the cubes stay whole."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    rng = np.random.default_rng(6)
    slab, _ = box_surface(np.array([0.4, 0.4, 0.03]), 0.003)
    cube, _ = box_surface(np.array([0.04, 0.04, 0.04]), 0.003)
    parts = np.vstack([cube + [x, y, 0.02] for x, y in ((-0.1, 0.0), (0.1, 0.05), (0.0, -0.12))])
    g = np.arange(-0.5, 0.5, 0.004)
    floor = np.c_[np.repeat(g, len(g)), np.tile(g, len(g)), np.full(len(g) ** 2, -0.3)]
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    for support in (slab - [0, 0, 0.015], np.vstack([slab - [0, 0, 0.015], floor])):
        points = np.vstack([support, parts]) + rng.normal(0, 0.0005, (len(support) + len(parts), 3))
        scene = Detector(checked).prepare_scene(points)
        assert scene.plane is not None and scene.plane[2] > 0.99 and abs(scene.plane[3]) < 0.002
        standing = parts[parts[:, 2] > 2 * checked.plane_distance_m]
        assert np.mean(cKDTree(scene.points).query(standing)[0] < 0.005) > 0.95  # the parts all kept
        assert np.all(scene.points[:, 2] > 0.0)  # and nothing of the slab or the floor


def test_a_floor_seen_past_the_tables_edge_is_not_what_stands_on_it(box_world, ray_cast) -> None:
    """A view (from 80 cm) of a 60 x 60 x 2 cm table with three boxes on it, and of the floor 70 cm under it
    past its edges: more of the floor is seen than of the boxes, and it lies outside the table's
    outline. The table is the support, turned up to the boxes, which stay."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    boxes = [((0.6, 0.6, 0.02), (0.0, 0.0, -0.01)), ((1.6, 1.6, 0.02), (0.0, 0.0, -0.71))]
    boxes += [((0.05, 0.04, 0.03), (x, y, 0.015)) for x, y in ((-0.06, 0.0), (0.05, 0.04), (0.02, -0.07))]
    rng = np.random.default_rng(7)
    eye = 0.8 * np.array([np.cos(0.55), 0.0, np.sin(0.55)])
    points, _ = ray_cast(box_world(boxes), eye, fov_deg=55.0, noise=lambda t: rng.normal(0, 0.0005, t.shape))
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    assert np.count_nonzero(points[:, 2] < -0.3) > np.count_nonzero(points[:, 2] > 0.015)  # more floor than boxes
    scene = Detector(checked).prepare_scene(points)
    assert scene.plane is not None and scene.plane[2] > 0.99 and abs(scene.plane[3]) < 0.002
    standing = points[(points[:, 2] > 2 * checked.plane_distance_m)]
    assert np.mean(cKDTree(scene.points).query(standing)[0] < 0.005) > 0.95  # the boxes all kept
    assert np.mean(scene.points[:, 2] > 0.0) > 0.99  # and next to nothing of the table or the floor


def test_a_floor_seen_past_a_small_table_is_passed_over_for_the_table(box_world, ray_cast) -> None:
    """A view (from 70 cm) of a 34 x 34 x 2 cm table with three boxes on it, and of a floor 70
    cm under it: the floor holds most of the points and is found first, but is no support (what
    stands over it lies mostly past its seen outline). The next plane, the table, is: it is the
    support, and the boxes stay, the floor and the table gone."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    boxes = [((0.34, 0.34, 0.02), (0.0, 0.0, -0.01)), ((1.6, 1.6, 0.02), (0.0, 0.0, -0.71))]
    boxes += [((0.05, 0.04, 0.03), (x, y, 0.015)) for x, y in ((-0.06, 0.0), (0.05, 0.04), (0.02, -0.07))]
    rng = np.random.default_rng(7)
    eye = 0.7 * np.array([np.cos(0.7) * np.cos(0.3), np.cos(0.7) * np.sin(0.3), np.sin(0.7)])
    points, _ = ray_cast(box_world(boxes), eye, fov_deg=55.0, noise=lambda t: rng.normal(0, 0.0005, t.shape))
    assert np.count_nonzero(points[:, 2] < -0.3) > 0.5 * len(points)  # mostly floor
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    scene = Detector(checked).prepare_scene(points)
    assert scene.plane is not None and scene.plane[2] > 0.99 and abs(scene.plane[3]) < 0.002
    standing = points[(points[:, 2] > 2 * checked.plane_distance_m)]
    assert np.mean(cKDTree(scene.points).query(standing)[0] < 0.005) > 0.95  # the boxes all kept
    assert np.all(scene.points[:, 2] > 0.0)  # and nothing of the table or the floor
    unretried = Detector(checked.model_copy(update={"support_retries": 0})).prepare_scene(points)
    assert unretried.plane is None  # the floor alone: no support, nothing left out


def test_a_fused_scan_of_a_table_seen_from_all_round_is_still_the_support(box_world, ray_cast) -> None:
    """A 60 x 50 x 2 cm table slab with three boxes on it, seen from four sides and merged: every
    side of the slab is seen, and the noisy top reaches past its edge, so the sides' points lie a
    few mm inside the top's outline. They are still its edge (``support_edge_m``, 8 mm): the
    table is cut away and the boxes kept. At 5 mm they made it no support."""
    import open3d as o3d

    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    boxes = [((0.6, 0.5, 0.02), (0.0, 0.0, -0.01))]
    boxes += [((0.05, 0.04, 0.03), (x, y, 0.015)) for x, y in ((-0.06, 0.0), (0.05, 0.04), (0.02, -0.07))]
    world = box_world(boxes)
    rng = np.random.default_rng(3)
    views = []
    for azimuth in np.radians([20.0, 110.0, 200.0, 290.0]):  # 0.7 m away, 37 deg up; 2 mm along each ray
        eye = 0.7 * np.array([np.cos(0.65) * np.cos(azimuth), np.cos(0.65) * np.sin(azimuth), np.sin(0.65)])
        views.append(ray_cast(world, eye, noise=lambda t: rng.normal(0, 0.002, t.shape))[0])
    merged = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.vstack(views))).voxel_down_sample(0.002)
    points = np.asarray(merged.points)
    checked = DetectionConfig(visibility=False, cluster_hypotheses=False)
    scene = Detector(checked).prepare_scene(points)
    assert scene.plane is not None and abs(scene.plane[2]) > 0.99
    standing = points[points[:, 2] > 2 * checked.plane_distance_m]
    assert np.mean(cKDTree(scene.points).query(standing)[0] < 0.005) > 0.95  # the boxes all kept
    assert np.mean(scene.points[:, 2] > 0.0) > 0.99  # and next to nothing of the table
    assert Detector(checked.model_copy(update={"support_edge_m": 0.005})).prepare_scene(points).plane is None


def test_a_larger_template_laid_on_a_part_loses_to_the_parts_own(box_surface, ray_cast) -> None:
    """A 6 x 4 x 3 cm box beside a drum it touches (one cluster, two objects), one noisy view.
    A box 10 % larger, laid on it, explains more model points (support) than the box's own
    template, but less of what it predicts to be seen, and looser: resolve ranks by both and
    keeps the box's own template, dropping the larger one."""
    import open3d as o3d

    from telepick.detector.detector import Detector

    def mesh(shape: o3d.geometry.TriangleMesh, offset: list[float]) -> o3d.t.geometry.TriangleMesh:
        return o3d.t.geometry.TriangleMesh.from_legacy(shape.translate(offset))

    size = np.array([0.06, 0.04, 0.03])
    world = o3d.t.geometry.RaycastingScene()
    world.add_triangles(mesh(o3d.geometry.TriangleMesh.create_box(0.5, 0.5, 0.02), [-0.25, -0.25, -0.02]))
    world.add_triangles(mesh(o3d.geometry.TriangleMesh.create_box(*size), list(-size / 2 + [0, 0, size[2] / 2])))
    world.add_triangles(mesh(o3d.geometry.TriangleMesh.create_cylinder(0.025, 0.05, 48), [0, 0.0455, 0.025]))
    rng = np.random.default_rng(0)
    points, normals = ray_cast(world, np.array([0.3, -0.2, 0.45]), noise=lambda t: rng.normal(0, 0.0015, t.shape))
    detector = Detector()
    scene = detector.prepare_scene(points, normals=normals)
    found = {}
    for name, scale in (("own", 1.0), ("larger", 1.1)):
        surface, outward = box_surface(size * scale, 0.002)
        template = detector.prepare_template(name, surface, normals=outward)
        pose = np.eye(4)
        pose[2, 3] = size[2] * scale / 2
        found[name] = detector.verify_pose(scene, template, detector._refine(scene, template, pose))
    own, larger = found["own"], found["larger"]
    assert own is not None and larger is not None and own.cluster == larger.cluster == -1
    assert larger.score > own.score and larger.rmse_m > own.rmse_m
    assert [f.name for f in detector.resolve([larger, own])] == ["own"]


def test_an_instance_lying_on_a_better_ones_surface_is_dropped(box_surface) -> None:
    """A 6 x 4 x 3 cm box and a cube beside it, 2 mm of noise. A thin plate posed on the box's
    top face is supported there (verified), but that surface is the better instance's: resolve
    drops it, counting the overlap in voxels of the points (the same with none of the plate's
    support indices shared: two poses on one noisy surface pick different points), and keeps
    the cube."""
    import dataclasses

    from telepick.detector.detector import Detector, Found

    rng = np.random.default_rng(0)
    box, box_normals = box_surface(np.array([0.06, 0.04, 0.03]), 0.002)
    cube, cube_normals = box_surface(np.array([0.03, 0.03, 0.03]), 0.002)
    plate, plate_normals = box_surface(np.array([0.05, 0.035, 0.006]), 0.002)
    points = np.vstack([box, cube + [0.1, 0.0, 0.0]])
    detector = Detector()
    scene = detector.prepare_scene(points + rng.normal(0, 0.002, points.shape), normals=np.vstack([box_normals, cube_normals]))

    def posed(name: str, model: np.ndarray, normals: np.ndarray, at: list[float]) -> Found:
        pose = np.eye(4)
        pose[:3, 3] = at
        found = detector.verify_pose(scene, detector.prepare_template(name, model, normals=normals), pose)
        assert found is not None
        return found

    on_box = posed("box", box, box_normals, [0.0, 0.0, 0.0])
    on_top = posed("plate", plate, plate_normals, [0.002, 0.0, 0.0135])
    beside = posed("cube", cube, cube_normals, [0.1, 0.0, 0.0])
    assert on_top.score < on_box.score
    assert [f.name for f in detector.resolve([on_top, beside, on_box])] == ["box", "cube"]
    elsewhere = dataclasses.replace(on_top, support=on_top.support + len(scene.points))  # no index shared
    assert [f.name for f in detector.resolve([elsewhere, beside, on_box])] == ["box", "cube"]


def test_an_empty_scene_is_refused() -> None:
    import pytest

    from telepick.detector.detector import Detector
    from telepick.errors import InputError

    with pytest.raises(InputError, match="no points"):
        Detector().prepare_scene(np.zeros((0, 3)))


def test_noise_exponent_follows_how_the_support_noise_grows_with_range() -> None:
    from telepick.detector.detector import noise_exponent

    rng = np.random.default_rng(7)
    viewpoint = np.array([0.0, -0.6, 0.6])
    points = np.c_[rng.uniform(-0.4, 0.4, 40000), rng.uniform(-0.3, 0.9, 40000), np.zeros(40000)]
    ranges = np.linalg.norm(points - viewpoint, axis=1)
    quadratic = rng.normal(0.0, 1.0, len(points)) * 0.001 * (ranges / 0.8) ** 2  # a stereo sensor's law
    constant = rng.normal(0.0, 0.001, len(points))
    assert abs(noise_exponent(points, quadratic, viewpoint) - 2.0) < 0.2
    assert noise_exponent(points, constant, viewpoint) < 0.2
    assert noise_exponent(points[:100], quadratic[:100], viewpoint) == 0.0  # too few to tell


def test_a_single_views_depth_noise_is_measured_along_its_rays_on_the_support(box_world, ray_cast) -> None:
    """A table with three boxes on it, 2 mm of noise along the rays: seen from 30 and from 65
    degrees up (the table's normal sees 1.0 and 1.8 mm of it), the noise is 2 mm both times (the
    segment ICP pairs within a multiple of it); the two merged, seen by no one sensor, have none."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector

    boxes = [((0.6, 0.6, 0.02), (0.0, 0.0, -0.01))]
    boxes += [((0.05, 0.04, 0.03), (x, y, 0.015)) for x, y in ((-0.06, 0.0), (0.05, 0.04), (0.02, -0.07))]
    rng = np.random.default_rng(5)
    detector = Detector(DetectionConfig(cluster_hypotheses=False))
    views = []
    for elevation, azimuth in ((30.0, 0.0), (65.0, np.pi)):
        up, across = np.radians(elevation), 0.7 * np.cos(np.radians(elevation))
        eye = np.array([across * np.cos(azimuth), across * np.sin(azimuth), 0.7 * np.sin(up)])
        views.append(ray_cast(box_world(boxes), eye, fov_deg=55.0, noise=lambda t: rng.normal(0, 0.002, t.shape)))
        scene = detector.prepare_scene(views[-1][0], viewpoint=eye)
        assert abs(scene.noise_m - 0.002) < 0.0003, (elevation, scene.noise_m)
    fused = detector.prepare_scene(np.vstack([p for p, _ in views]), normals=np.vstack([n for _, n in views]))
    assert fused.viewpoint is None and fused.noise_m == 0.0


def _seen_on_a_table(detector, mesh, pose: np.ndarray, azimuth: float, seed: int, box_world, ray_cast):  # noqa: ANN001, ANN202
    """A part (an Open3D mesh) posed on a 60 cm table, seen from 70 cm at ``azimuth`` and 46
    degrees up with 0.5 mm of noise along the rays: (eye, prepared scene, prepared template,
    the template's points)."""
    import open3d as o3d

    eye = 0.7 * np.array([np.cos(azimuth) * np.cos(0.8), np.sin(azimuth) * np.cos(0.8), np.sin(0.8)])
    rng = np.random.default_rng(seed)
    seen = o3d.geometry.TriangleMesh(mesh).transform(pose)
    points, _ = ray_cast(box_world([((0.6, 0.6, 0.02), (0.0, 0.0, -0.01))], seen), eye, fov_deg=55.0,
                         noise=lambda t: rng.normal(0, 0.0005, t.shape))  # fmt: skip
    model, outward, _ = sample_surface(np.asarray(mesh.vertices), np.asarray(mesh.triangles), count=20000)
    scene = detector.prepare_scene(points, viewpoint=eye)
    return eye, scene, detector.prepare_template("part", model, normals=outward), model


def test_a_thin_plates_fit_pairs_its_seen_side_with_the_models_side_facing_the_sensor(box_world, ray_cast) -> None:
    """An L-bracket of 8 mm plates on a table, one noisy view. Started 8 mm off towards the
    sensor and turned 8 degrees (where the batched ICP can leave it), a fit that pairs the seen
    faces with the model's nearest points takes the back faces, a plate behind, and settles
    there (8 mm off). Left without the thin walls' back faces that face away from the sensor,
    both refinements (the cluster onto the model, as the cluster generator retries it, and the
    model onto the scene's working points, as the packed generator fits) end within 0.3 and
    2.2 mm of the true pose."""
    import open3d as o3d

    from telepick.detector.detector import Detector

    plates = [o3d.geometry.TriangleMesh.create_box(0.06, 0.04, 0.008), o3d.geometry.TriangleMesh.create_box(0.008, 0.04, 0.045)]
    truth = _pose((0.0, 0.0, 35.0), (0.01, -0.02, 0.0))
    detector = Detector()
    eye, scene, template, model = _seen_on_a_table(
        detector, plates[0] + plates[1].translate([0.0, 0.0, 0.008]), truth, 2.0, 3, box_world, ray_cast
    )
    segment = max(detector._segments(scene), key=lambda s: len(s.members))
    towards = (eye - truth[:3, 3]) / np.linalg.norm(eye - truth[:3, 3])
    start = _pose((0.0, 0.0, 43.0), tuple(truth[:3, 3] + 0.008 * towards))

    def off(pose: np.ndarray) -> float:  # the largest distance of a model point from where it truly is
        return float(np.linalg.norm(model @ (pose[:3, :3] - truth[:3, :3]).T + pose[:3, 3] - truth[:3, 3], axis=1).max())

    assert off(start) > 0.015
    assert off(detector._refine_on_segment(scene, template, start, segment)) > 0.006  # settled on the back faces
    assert off(detector._refine_on_segment(scene, template, start, segment, thin_backs=False)) < 0.001
    assert off(detector._refine_onto_scene(scene, template, start)) < 0.003


def test_a_fit_onto_the_scene_that_flies_off_a_slender_part_keeps_its_start(box_world, ray_cast) -> None:
    """An arrow standing on a table (a 12 mm shaft under a cone), one noisy view. The scene's
    normals on it come from neighbourhoods as wide as the shaft, no planes to slide on: the
    packed generator's fit onto the scene, started on the true pose, carried it off by several
    of its diameters. A fit that moves the part's centre farther than a refinement would
    (``cluster_refine_max_shift``) keeps its start, here the truth."""
    import open3d as o3d

    from telepick.detector.detector import Detector

    arrow = o3d.geometry.TriangleMesh.create_arrow(0.006, 0.012, 0.05, 0.02, resolution=32)
    truth = _pose((0.0, 0.0, 0.0), (0.04, -0.03, 0.0))
    detector = Detector()
    _, scene, template, _ = _seen_on_a_table(detector, arrow, truth, 1.0, 5, box_world, ray_cast)
    fitted = detector._refine_onto_scene(scene, template, truth)
    assert np.linalg.norm(fitted[:3, 3] - truth[:3, 3]) < 0.003
    assert detector.verify_pose(scene, template, fitted) is not None


def test_a_kept_instance_is_refined_again_on_its_cluster_as_its_turns_are(box_world, ray_cast) -> None:
    """The kept pose and its near-symmetric turns are weighed after the same refinement, on
    the instance's cluster alone: a pose kept 2 mm off (as a fit on the box around it can
    leave it) ends on the part, though no turn fits better than it."""
    import dataclasses

    import open3d as o3d

    from telepick.detector.detector import Detector

    block = o3d.geometry.TriangleMesh.create_box(0.06, 0.04, 0.03)
    truth = _pose((0.0, 0.0, 20.0), (0.01, -0.02, 0.0))
    detector = Detector()
    _, scene, template, _ = _seen_on_a_table(detector, block, truth, 0.6, 3, box_world, ray_cast)
    quarter = _pose((0.0, 0.0, 90.0), (0.0, 0.0, 0.0))  # no symmetry of a 6 x 4 cm block
    template = dataclasses.replace(template, alternatives=quarter[None])
    off = truth.copy()
    off[:3, 3] += [0.0015, -0.0013, 0.0]
    kept_off = detector.verify_pose(scene, template, off)
    assert kept_off is not None and kept_off.cluster >= 0
    kept = detector._with_alternatives(scene, template, [kept_off])
    assert len(kept) == 1
    assert np.linalg.norm(kept[0].scene_from_model[:3, 3] - truth[:3, 3]) < 0.0008
