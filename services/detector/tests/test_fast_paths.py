"""The faster forms of the detector's steps against the plain ones they replace."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from telepick.detector.arrays import unique_ints, unique_sorted
from telepick.detector.clusters import hull_points, initial_poses
from telepick.detector.config import DetectionConfig
from telepick.detector.descriptors import SHOT_LENGTH, rgb_to_lab, shape_part, shot_descriptors
from telepick.detector.detector import Detector, grid_subsample
from telepick.detector.grouping import grid_peaks, normal_poses, normal_votes
from telepick.detector.surface import downsample
from telepick.objectdb.files import sample_surface
from telepick.robot.world import box_mesh


def _box(size: tuple[float, float, float] = (0.08, 0.05, 0.03), voxel: float = 0.004):  # noqa: ANN202
    vertices, triangles = box_mesh(size)
    points, normals, _ = sample_surface(vertices, triangles, count=20000, seed=3)
    cloud = downsample(points, voxel, normals=normals)
    return cloud.points, cloud.normals


def test_unique_helpers_agree_with_numpy() -> None:
    rng = np.random.default_rng(0)
    for values in (rng.integers(-50, 50, 1000), rng.integers(0, 10**12, 5000), np.zeros(0, np.int64), np.array([7])):
        assert np.array_equal(unique_ints(values), np.unique(values))
        ordered = np.sort(values)
        got = unique_sorted(ordered, return_index=True, return_counts=True)
        want = np.unique(ordered, return_index=True, return_counts=True)
        for a, b in zip(got, want, strict=True):
            assert np.array_equal(a, b)


def test_grid_subsample_keeps_the_first_point_of_each_cell() -> None:
    points = np.random.default_rng(1).uniform(-0.2, 0.3, (5000, 3))
    cells = np.floor(points / 0.02).astype(np.int64)
    _, first = np.unique(cells, axis=0, return_index=True)
    assert np.array_equal(grid_subsample(points, 0.02), np.sort(first))


def test_votes_and_poses_apart_equal_the_votes_of_the_poses() -> None:
    rng = np.random.default_rng(2)
    n, steps = 40, 12
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    t_normals = rng.normal(size=(n, 3))
    t_normals /= np.linalg.norm(t_normals, axis=1, keepdims=True)
    t_normals[0] = -normals[0]  # opposite normals: the half-turn branch
    s_points, t_points = rng.uniform(-0.1, 0.1, (n, 3)), rng.uniform(-0.05, 0.05, (n, 3))
    reference = np.array([0.01, -0.02, 0.005])
    poses = normal_poses(s_points, normals, t_points, t_normals, np.arange(n * steps), steps=steps)
    votes = normal_votes(s_points, normals, t_points, t_normals, reference, steps=steps)
    # Each vote is where its pose puts the reference point, and its pose maps the template
    # point onto the scene point with the normals aligned.
    assert np.allclose(poses[:, :3, :3] @ reference + poses[:, :3, 3], votes, atol=1e-12)
    which = np.array([0, 5, 13, 200, n * steps - 1])
    some = normal_poses(s_points, normals, t_points, t_normals, which, steps=steps)
    assert np.array_equal(some, poses[which])
    i = which // steps
    assert np.allclose(np.einsum("nij,nj->ni", some[:, :3, :3], t_points[i]) + some[:, :3, 3], s_points[i])
    assert np.allclose(np.einsum("nij,nj->ni", some[:, :3, :3], t_normals[i]), normals[i])


def _grid_peaks_plain(votes, owners, *, bin_m, min_votes, max_peaks):  # noqa: ANN001, ANN202
    """The search by membership tests over every vote (what grid_peaks does by slices)."""
    cells = np.floor(votes / bin_m).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 3
    flat = ((cells[:, 0] + 1) * dims[1] + cells[:, 1] + 1) * dims[2] + cells[:, 2] + 1
    span = int(owners.max()) + 1
    pair_code = np.unique(flat * span + owners)
    pair_cell = pair_code // span
    keys, counts = np.unique(pair_cell, return_counts=True)
    offsets = np.array([(a * dims[1] + b) * dims[2] + c for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)])
    neighbour = keys[:, None] + offsets[None]
    at = np.minimum(np.searchsorted(keys, neighbour), len(keys) - 1)
    present = keys[at] == neighbour
    block = np.where(present, counts[at], 0).sum(axis=1)
    spent = np.zeros(len(keys), dtype=bool)
    vote_key, pair_key = np.searchsorted(keys, flat), np.searchsorted(keys, pair_cell)
    peaks = []
    for peak in np.argsort(-block, kind="stable"):
        if len(peaks) >= max_peaks or block[peak] < min_votes:
            break
        if spent[peak]:
            continue
        cells_here = at[peak][present[peak]]
        live = cells_here[~spent[cells_here]]
        if np.unique(pair_code[np.isin(pair_key, live)] % span).size < min_votes:
            continue
        spent[cells_here] = True
        peaks.append(np.flatnonzero(np.isin(vote_key, live)))
    return peaks


def test_grid_peaks_equal_the_plain_search() -> None:
    rng = np.random.default_rng(4)
    centres = rng.uniform(-0.3, 0.3, (5, 3))
    votes = np.concatenate([c + rng.normal(0, 0.004, (300, 3)) for c in centres] + [rng.uniform(-0.4, 0.4, (3000, 3))])
    owners = rng.integers(0, 700, len(votes))
    got = grid_peaks(votes, owners, bin_m=0.01, min_votes=5, max_peaks=8)
    want = _grid_peaks_plain(votes, owners, bin_m=0.01, min_votes=5, max_peaks=8)
    assert len(got) == len(want) >= 5
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a, b)


def test_resting_poses_from_the_hull_equal_those_from_every_point() -> None:
    points, _ = _box()
    hull = hull_points(points)
    assert len(hull) < len(points) // 4
    rests = Rotation.random(6, random_state=5).as_matrix()
    cluster = points[::3] + [0.1, 0.0, 0.7]
    plane = np.array([0.0, 0.0, 1.0, -0.7])
    plain = initial_poses(cluster, points, rests, plane=plane, yaws=8)
    fast = initial_poses(cluster, points, rests, plane=plane, yaws=8, hull=hull)
    assert np.allclose(plain, fast, atol=1e-12)
    flat = np.c_[np.random.default_rng(6).uniform(size=(50, 2)), np.zeros(50)]
    assert len(hull_points(flat)) == 50  # no hull: every point


def test_shape_only_scene_descriptors_equal_the_shape_part_of_colour_ones() -> None:
    points, normals = _box()
    colours = np.random.default_rng(7).integers(0, 255, (len(points), 3)).astype(np.uint8)
    keypoints = points[::5]
    common = dict(radius_m=0.02, tree=cKDTree(points), keypoint_normals=normals[::5], min_normal_cos=0.0)
    colour, _ = shot_descriptors(points, normals, keypoints, lab=rgb_to_lab(colours), **common)
    shape, _ = shot_descriptors(points, normals, keypoints, **common)
    small, _ = shot_descriptors(points, normals, keypoints, chunk=1000, **common)  # many chunks
    assert shape.shape[1] == SHOT_LENGTH
    assert np.allclose(shape_part(colour), shape, atol=1e-6)
    assert np.allclose(small, shape, atol=1e-6)
    # Split into runs on threads: each keypoint's descriptor and frame as in one run.
    every = dict(common, keypoint_normals=normals, lab=rgb_to_lab(colours), chunk=1000)
    split, split_frames = shot_descriptors(points, normals, points, threads=3, **every)
    whole, whole_frames = shot_descriptors(points, normals, points, **every)
    assert len(points) >= 3 * 256 and np.array_equal(split_frames, whole_frames)
    assert split.shape == whole.shape and np.allclose(split, whole, atol=1e-6)
    # The detector compares colourless templates with the scene's SHOT alone, made without colour.
    detector = Detector(DetectionConfig(remove_plane=False, cluster_hypotheses=False, visibility=False))
    scene = detector.prepare_scene(points, colours=colours)
    alone = detector.scene_descriptors(scene, 0.02, 0.02, colour=False)
    assert alone.shape[1] == SHOT_LENGTH and not any(isinstance(k, tuple) and len(k) == 2 for k in scene.cache)
    both = detector.scene_descriptors(scene, 0.02, 0.02)
    assert np.allclose(shape_part(both), alone, atol=1e-6)


def test_a_large_template_is_described_on_a_grid_and_still_found() -> None:
    """A part up to 17 cm across has a descriptor at every working point; a 37 cm one has them
    on a grid as fine relative to its 7 cm support (every point near one), the scene's grid
    keypoints are thinned the same way for that support (the rest match nothing), and the
    part is still found where it lies."""
    detector = Detector()
    box_points, box_normals = _box((0.08, 0.05, 0.03))
    small = detector.prepare_template("small", box_points, normals=box_normals)
    assert len(small.keypoints) == len(small.points)
    points, normals = _box((0.3, 0.2, 0.1))
    large = detector.prepare_template("large", points, normals=normals)
    spacing = detector.config.template_spacing_factor * large.radius_m
    assert large.radius_m == 0.07 and len(large.keypoints) < 0.5 * len(large.points)
    assert cKDTree(large.keypoints).query(large.points)[0].max() < np.sqrt(3) * spacing
    # The box lying on a table, turned and moved; its bottom face unseen.
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    pose[:3, 3] = [0.05, -0.02, 0.05]
    seen = points[:, 2] > -0.049
    rng = np.random.default_rng(4)
    table = np.c_[rng.uniform(-0.4, 0.4, (30000, 2)), np.zeros(30000)]
    table = table[np.abs((table[:, :2] - pose[:2, 3]) @ pose[:2, :2]).max(axis=1) > 0.16]
    scene_points = np.r_[points[seen] @ pose[:3, :3].T + pose[:3, 3], table]
    scene_normals = np.r_[normals[seen] @ pose[:3, :3].T, np.tile([0.0, 0.0, 1.0], (len(table), 1))]
    scene = detector.prepare_scene(scene_points, normals=scene_normals)
    descriptors = detector.scene_descriptors(scene, large.radius_m, large.frame_radius_m)
    described = np.linalg.norm(descriptors, axis=1) > 0
    assert scene.harris > 0 and described[: scene.harris].all()
    assert 0 < described[scene.harris :].mean() < 0.7
    found = [f for f in detector.detect(scene, [large]) if f.name == "large"]
    assert found
    moved = large.points @ found[0].scene_from_model[:3, :3].T + found[0].scene_from_model[:3, 3]
    true = large.points @ pose[:3, :3].T + pose[:3, 3]
    assert cKDTree(true).query(moved)[0].mean() < 0.003  # ADI: the box is symmetric


def test_a_large_support_sampled_on_a_grid_gives_nearly_the_same_descriptors() -> None:
    """A 7 cm support sampled on a 9 mm grid (13% of its radius) instead of the 4 mm working
    voxel: the descriptors, as matching compares them (independent of the frame's x axis, which
    a box's faces leave undecided), stay as close to those over every point as those over a
    random 70% of the points do (a few frames flip either way at the box's edges)."""
    from telepick.detector.descriptors import azimuth_invariant

    points, normals = _box((0.3, 0.2, 0.1))
    keypoints = np.random.default_rng(5).choice(len(points), 200, replace=False)
    every = Detector(DetectionConfig(support_spacing_factor=0.0))

    def described(detector: Detector, kept: np.ndarray) -> np.ndarray:
        at = np.searchsorted(kept, keypoints)
        made = detector._shot(points[kept], normals[kept], None, cKDTree(points[kept]), at, 0.07, 0.07)[0]
        return azimuth_invariant(made)

    def close(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", a, b) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1) > 0.9

    full = described(every, np.arange(len(points)))
    sampled = described(Detector(), np.arange(len(points)))
    mostly = np.union1d(np.flatnonzero(np.random.default_rng(9).random(len(points)) < 0.7), keypoints)
    assert not np.allclose(sampled, full)
    assert close(sampled, full).mean() >= close(described(every, mostly), full).mean() - 0.05
    assert np.median(np.einsum("ij,ij->i", sampled, full)) > 0.98
