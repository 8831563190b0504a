"""Single views: the cluster generator's start poses centre the side the sensor sees, and the
choice between explanations of one cluster counts the visible model surface the scene supports."""

from __future__ import annotations

import numpy as np

from telepick.detector.clusters import (
    climb_on_occupancy,
    facing_centres,
    initial_poses,
    occupancy,
    occupancy_support,
    rest_rotations,
    resting_poses,
)
from telepick.detector.detector import Detector, Found
from telepick.transforms import rotation_angle_deg


def _centre_errors(poses: np.ndarray, truth_centre: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Model-centre errors of the start poses that lay the box as it truly lies (its extents
    along the world axes as the truth's: a box's symmetric twins count too)."""
    extents = np.abs(poses[:, :3, :3]) @ size
    same = np.all(np.abs(extents - size) < 1e-3, axis=1)
    assert same.any()
    return np.linalg.norm(poses[same, :3, 3] - truth_centre, axis=1)  # the model's centre is its origin


def test_start_poses_centre_the_seen_side_of_a_part_on_its_cluster(box_surface) -> None:
    """A box on the table seen from one side shows its top and one side face: the cluster's
    centroid lies 1 cm nearer the sensor than the box's centre. With the viewpoint the best
    resting start pose has its centre within 2 mm of the truth, without it over 8 mm off."""
    size = np.array([0.06, 0.04, 0.04])
    box, normals = box_surface(size, 0.002)
    centre = np.array([0.1, 0.0, size[2] / 2])
    viewpoint = np.array([0.6, 0.0, 0.4])
    seen = (normals @ np.array([0.8, 0.0, 0.6])) > 0.3  # the top and the +x face
    cluster = box[seen] + centre
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    rests = rest_rotations(box)
    args = dict(plane=plane, yaws=4)
    blind = initial_poses(cluster, box, rests, **args)
    seeing = initial_poses(cluster, box, rests, **args, normals=normals, viewpoint=viewpoint, facing_cell_m=0.008)
    assert len(blind) == len(seeing)
    assert _centre_errors(blind, centre, size).min() > 0.008
    assert _centre_errors(seeing, centre, size).min() < 0.002


def test_facing_centres_leave_out_the_hidden_side() -> None:
    """An L of two plates seen along +z from above: the lower plate's part under the upper one
    faces the sensor but is hidden; the depth buffer leaves it out."""
    step = 0.002
    g = np.arange(0.0, 0.04 + 1e-9, step)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    lower = np.c_[xx.ravel(), yy.ravel(), np.zeros(xx.size)]
    upper = lower[lower[:, 0] <= 0.02] + [0.0, 0.0, 0.02]  # covers the lower plate's x <= 2 cm
    points = np.vstack([lower, upper])
    normals = np.tile([0.0, 0.0, 1.0], (len(points), 1))
    centre = facing_centres(np.eye(3)[None], points, normals, np.array([0.0, 0.0, 1.0]), cell_m=0.004)[0]
    expected = np.vstack([lower[lower[:, 0] > 0.02 + step / 2], upper]).mean(axis=0)
    assert np.linalg.norm(centre - expected) < 0.003
    assert np.linalg.norm(centre - points.mean(axis=0)) > 0.004  # what facing alone gives: 5 mm off


def _found(seen: float, viewed: bool, *, score: float = 100.0, coverage: float = 0.9, explained: float = 0.7) -> Found:
    return Found(
        "part", np.eye(4), score, 0.3, 0.002, 100, 0.0, np.zeros(3), np.ones(3), np.arange(3),
        cluster=0, coverage=coverage, explained=explained, seen=seen, through=0.0, viewed=viewed,
    )  # fmt: skip


def test_choice_in_a_single_view_prefers_the_supported_visible_surface() -> None:
    """Same support and cluster share: in a single view the explanation whose visible surface
    the scene supports more wins; without a view the share is not used."""
    choice = Detector()._choice
    assert choice(_found(0.85, True)) > choice(_found(0.6, True))
    assert choice(_found(0.85, False)) == choice(_found(0.6, False))


def test_choice_refuses_a_template_that_leaves_part_of_the_cluster_unexplained() -> None:
    """The twin's view 2: a smaller part (tless_obj_25) posed on tless_obj_19's cluster has as
    much support and more of its visible surface seen (it is smaller), but leaves an eighth of
    the cluster unexplained; the part that explains all of it wins."""
    smaller = _found(0.75, True, score=320.0, coverage=0.88, explained=0.64)
    right = _found(0.63, True, score=317.0, coverage=0.98, explained=0.70)
    assert Detector()._choice(right) > Detector()._choice(smaller)
    from telepick.detector.config import DetectionConfig

    assert Detector(DetectionConfig(choice_coverage_power=0))._choice(smaller) > Detector()._choice(right)


def test_resting_poses_stand_the_part_on_the_plane_over_each_seed(box_surface) -> None:
    """On a tilted plane: every pose's lowest model point touches it, and its centre lies
    straight over (along the normal) the seed it was made for."""
    box, _ = box_surface(np.array([0.06, 0.04, 0.02]), 0.004)
    up = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    plane = np.r_[up, -0.05]  # 5 cm along the normal from the origin
    seeds = np.array([[0.1, 0.0, 0.3], [-0.05, 0.08, 0.0]])
    rotations, translations = resting_poses(seeds, box.mean(axis=0), box, rest_rotations(box), plane=plane, yaws=6)
    assert translations.shape == (2, len(rotations), 3)
    for s, seed in enumerate(seeds):
        for r, rotation in enumerate(rotations):
            posed = box @ rotation.T + translations[s, r]
            assert abs((posed @ up + plane[3]).min()) < 1e-9
            offset = posed.mean(axis=0) - seed
            assert np.linalg.norm(offset - (offset @ up) * up) < 1e-9


def _packed_boxes(box_surface) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Three boxes side by side on the plane z = 0, 2 mm apart, sampled with 1 mm of noise:
    (scene points, the first box's model points and normals, its centre)."""
    rng = np.random.default_rng(0)
    sizes = [np.array([0.06, 0.04, 0.03]), np.array([0.03, 0.03, 0.05]), np.array([0.05, 0.05, 0.02])]
    centres = [np.array([0.0, 0.0, 0.015]), np.array([0.047, 0.005, 0.025]), np.array([-0.057, -0.005, 0.01])]
    scene = np.vstack([box_surface(size, 0.004)[0] + centre for size, centre in zip(sizes, centres, strict=True)])
    scene = scene[scene[:, 2] > 0.001] + rng.normal(0, 0.001, (np.count_nonzero(scene[:, 2] > 0.001), 3))
    model, normals = box_surface(sizes[0], 0.004)
    return scene, model, normals, centres[0]


def test_occupancy_support_ranks_the_true_pose_of_packed_boxes_first(box_surface) -> None:
    """Three boxes side by side, 2 mm apart: of the resting poses of one of them over a 1 cm
    seed grid, the best by occupancy support lies within a seed step and a yaw step of it."""
    scene, model, normals, centre = _packed_boxes(box_surface)
    plane = np.array([0.0, 0.0, 1.0, 0.0])
    grid = np.arange(-0.08, 0.08 + 1e-9, 0.01)
    seeds = np.c_[np.repeat(grid, len(grid)), np.tile(grid, len(grid)), np.zeros(len(grid) ** 2)] + [0.003, -0.004, 0]
    rotations, translations = resting_poses(seeds, np.zeros(3), model, rest_rotations(model), plane=plane, yaws=12)
    support = occupancy_support(rotations, translations, model, normals, occupancy(scene, 0.003, 0.005), cell_m=0.003)
    s, r = np.unravel_index(np.argmax(support), support.shape)
    assert np.linalg.norm(translations[s, r] - centre) < 0.01
    assert np.allclose(np.abs(rotations[r] @ [1.0, 0.0, 0.0]), [1.0, 0.0, 0.0], atol=0.02)  # long side along x


def test_a_start_off_a_packed_box_climbs_onto_it(box_surface) -> None:
    """The same three boxes: a start 12 deg turned and 7 mm off the first box (where the coarse
    grid leaves its nearest) ends within 2 deg and 1.5 mm of it, and a start on it stays."""
    scene, model, normals, centre = _packed_boxes(box_surface)
    grid = occupancy(scene, 0.003, 0.005)
    turn = np.deg2rad(12.0)
    off = np.array([[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]])
    starts = np.stack([off, np.eye(3)]), np.stack([centre + [0.005, -0.005, 0.0], centre])
    rotations, translations, support = climb_on_occupancy(
        *starts, model, normals, grid, up=np.array([0.0, 0.0, 1.0]), centre=np.zeros(3),
        cell_m=0.003, turn_rad=np.pi / 12, shift_m=0.0075, rounds=6,
    )  # fmt: skip
    for rotation, translation in zip(rotations, translations, strict=True):
        assert np.linalg.norm(translation - centre) < 0.0015
        assert np.degrees(np.arccos(np.clip((np.trace(rotation) - 1) / 2, -1, 1))) < 2.0
    assert support[0] > occupancy_support(off[None], starts[1][None, :1], model, normals, grid, cell_m=0.003)[0, 0]


def test_a_packed_start_half_a_turn_round_is_tried_turned_back(box_surface, box_world, ray_cast, monkeypatch) -> None:
    """An L-shaped part (a riser at one end) touching a drum, one noisy view: the occupancy
    ranks a part turned half round about as high as the true one (it fills much the same
    cells), so the packed generator refines each start turned back too. Given only the
    half-turned start, it finds the part (within 2 mm and 2 deg) with ``packed_turns`` 2, not
    with 1."""
    import open3d as o3d

    from telepick.detector import detector as module
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector
    from telepick.transforms import rotation_angle_deg

    base, riser = np.array([0.08, 0.04, 0.02]), np.array([0.02, 0.04, 0.03])
    riser_at = np.array([0.03, 0.0, 0.025])  # its centre, in the part's frame (base centred at z 0.01)
    drum = o3d.geometry.TriangleMesh.create_cylinder(0.025, 0.05, 48).translate([0.0, 0.047, 0.025])
    world = box_world([((0.5, 0.5, 0.02), (0.0, 0.0, -0.01)), (base, (0.0, 0.0, 0.01)), (riser, riser_at)], drum)
    rng = np.random.default_rng(0)
    points, normals = ray_cast(world, np.array([0.35, -0.25, 0.4]), noise=lambda t: rng.normal(0, 0.001, t.shape))
    # The part's outer surface: each box's samples outside the other.
    a, a_normals = box_surface(base, 0.002)
    a += [0.0, 0.0, 0.01]
    b, b_normals = box_surface(riser, 0.002)
    b += riser_at
    keep_a = np.any(np.abs(a - riser_at) > riser / 2 - 1e-9, axis=1)
    keep_b = np.any(np.abs(b - [0.0, 0.0, 0.01]) > base / 2 - 1e-9, axis=1)
    model = np.vstack([a[keep_a], b[keep_b]])
    model_normals = np.vstack([a_normals[keep_a], b_normals[keep_b]])
    truth = np.eye(4)
    half = np.diag([-1.0, -1.0, 1.0, 1.0])  # half a turn about the vertical through the part's centre
    centre = model.mean(axis=0)
    half[:2, 3] = 2 * centre[:2]
    start = half @ truth

    def found_near_truth(turns: int) -> list:
        detector = Detector(DetectionConfig(packed_turns=turns))
        scene = detector.prepare_scene(points, normals=normals)
        template = detector.prepare_template("L", model, normals=model_normals)
        out = []
        for instance in detector._packed_instances(scene, template, []):
            pose = instance.scene_from_model
            turned = rotation_angle_deg(pose[:3, :3].T @ truth[:3, :3])
            if np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.002 and turned < 2.0:
                out.append(instance)
        return out

    def only_the_turned_start(rotations, translations, *args, **kwargs):  # noqa: ANN001, ANN202
        count = len(rotations)
        return np.repeat(start[None, :3, :3], count, 0), np.repeat(start[None, :3, 3], count, 0), np.ones(count)

    monkeypatch.setattr(module, "climb_on_occupancy", only_the_turned_start)
    assert found_near_truth(2)
    assert not found_near_truth(1)


def test_a_cluster_explained_only_in_part_has_its_pieces_tried(box_surface, box_world, ray_cast, monkeypatch) -> None:
    """A box and a cube 8 mm from it are one cluster at the cluster radius, and small enough for
    the box's template to take it for one object. The box explains only part of it, so the
    cluster's pieces (the box's, the cube's) are tried as well; a cluster the box explains
    whole (the box alone, cut in two halves as its pieces) has them left out."""

    from telepick.detector.clusters import Segment
    from telepick.detector.detector import Detector

    size = np.array([0.08, 0.05, 0.03])

    def scene_of(with_cube: bool):  # noqa: ANN202
        boxes = [((0.5, 0.5, 0.02), (0.0, 0.0, -0.01)), (size, (0.0, 0.0, size[2] / 2))]
        world = box_world(boxes + [((0.03, 0.03, 0.03), (0.063, 0.0, 0.015))] * with_cube)
        rng = np.random.default_rng(0)
        points, normals = ray_cast(world, np.array([0.3, -0.2, 0.45]), noise=lambda t: rng.normal(0, 0.001, t.shape))
        return detector.prepare_scene(points, normals=normals)

    detector = Detector()
    surface, outward = box_surface(size, 0.002)
    template = detector.prepare_template("box", surface, normals=outward)
    largest = detector.config.cluster_extent_factor * template.diameter_m
    tried: dict[bool, list[frozenset[int]]] = {}
    refine = Detector._refine_on_segment
    for with_cube in (True, False):
        scene = scene_of(with_cube)
        [label] = np.unique(scene.labels[scene.labels >= 0])
        whole = np.flatnonzero(scene.labels == label)
        x = scene.points[whole, 0]
        cut = 0.044 if with_cube else 0.0  # between the box and the cube, or through the box
        pieces = [Segment(whole[side], 0.05, frozenset({int(label), -1}), 1 + i) for i, side in enumerate((x < cut, x >= cut))]
        segments = [Segment(whole, 0.9 * largest, frozenset({int(label)}), 0), *pieces]
        calls: list[frozenset[int]] = []
        tried[with_cube] = calls
        monkeypatch.setattr(detector, "_segments", lambda _scene, segments=segments: segments)

        def spy(self, scene, template, pose, segment, calls=calls, **options):  # noqa: ANN001, ANN003, ANN202
            calls.append(segment.labels)
            return refine(self, scene, template, pose, segment, **options)

        monkeypatch.setattr(Detector, "_refine_on_segment", spy)
        found = detector._cluster_instances(scene, template)
        assert found, with_cube
        whole_coverage = max(f.coverage for f in found)
        assert (whole_coverage < detector.config.alternative_min_coverage) == with_cube, whole_coverage
    assert any(-1 in labels for labels in tried[True])  # the pieces tried
    assert tried[False] and not any(-1 in labels for labels in tried[False])  # the whole only


def test_the_sweeps_best_pose_is_refined_even_when_a_start_explains_more_of_the_cluster(
    box_surface, box_world, ray_cast, monkeypatch
) -> None:
    """The cluster generator refines the poses whose batched ICP explains about as much of the
    cluster as the best. A Hough start that settled wrongly can explain more than a sweep pose
    still converging (a large part, 15 degrees off), so the sweep's best is refined as well.
    Here the sweep is one pose laid on its side (it explains part of the cluster) and the start
    is the true pose (all of it): both are refined."""
    from telepick.detector import detector as module

    size = np.array([0.08, 0.05, 0.03])
    rng = np.random.default_rng(0)
    world = box_world([((0.5, 0.5, 0.02), (0.0, 0.0, -0.01)), (size, (0.0, 0.0, size[2] / 2))])
    points, normals = ray_cast(world, np.array([0.3, -0.2, 0.45]), noise=lambda t: rng.normal(0, 0.0005, t.shape))
    detector = Detector()
    scene = detector.prepare_scene(points, normals=normals)
    surface, outward = box_surface(size, 0.002)
    template = detector.prepare_template("box", surface, normals=outward)
    truth = np.eye(4)
    truth[2, 3] = size[2] / 2
    on_side = truth.copy()
    on_side[:3, :3] = [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]  # a quarter turn about x
    monkeypatch.setattr(module, "initial_poses", lambda *args, **kwargs: on_side[None].copy())
    refined: list[np.ndarray] = []
    refine = Detector._refine_on_segment

    def spy(self, scene, template, pose, segment, **options):  # noqa: ANN001, ANN003, ANN202
        refined.append(pose)
        return refine(self, scene, template, pose, segment, **options)

    monkeypatch.setattr(Detector, "_refine_on_segment", spy)
    [label] = np.unique(scene.labels[scene.labels >= 0])
    found = detector._cluster_instances(scene, template, {int(label): [truth]})

    def turned_deg(pose: np.ndarray) -> float:
        return rotation_angle_deg(pose[:3, :3].T @ truth[:3, :3])

    assert any(turned_deg(pose) < 5 for pose in refined)  # the start
    assert any(turned_deg(pose) > 45 for pose in refined)  # and the sweep's best
    assert found and min(turned_deg(f.scene_from_model) for f in found) < 5
