"""The cluster hypothesis generator, and full detection on a fused twin scan."""

from __future__ import annotations

import numpy as np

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
    them as well as the right part, but only by reaching 8 mm into the table, where the plane
    cut left no points that could refute it; refused for that, the cluster goes to obj_19."""
    from telepick.detector.bench import mssd, symmetries
    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import Detector
    from telepick.detector.scenes import make_scene
    from telepick.objectdb.files import load_model
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    scene = make_scene(seed=0, objects=4, kind="view", elevation_deg=25.0, clutter=True)
    small = next(o for o in scene.objects if o.name == "tless_obj_19")
    catalogue = object_catalogue()

    def detect(config: DetectionConfig) -> list:
        detector = Detector(config)
        templates = []
        for name in sorted({o.name for o in scene.objects}):
            model = load_model(asset_path(catalogue[name]))
            templates.append(detector.prepare_template(name, model.points, normals=model.normals))
        prepared = detector.prepare_scene(scene.points, colours=scene.colours, normals=scene.normals)
        return detector.detect(prepared, templates)

    def near(found: list, name: str) -> list:
        return [f for f in found if f.name == name and np.linalg.norm(f.scene_from_model[:3, 3] - small.world_from_object[:3, 3]) < 0.02]

    unchecked = detect(DetectionConfig(max_sink_m=1.0))
    assert near(unchecked, "tless_obj_21") and not near(unchecked, "tless_obj_19")
    found = detect(DetectionConfig())
    assert not near(found, "tless_obj_21")
    [mine] = near(found, "tless_obj_19")
    vertices, triangles = read_mesh(asset_path(catalogue["tless_obj_19"]))
    limit = 0.1 * float(np.linalg.norm(vertices.max(axis=0) - vertices.min(axis=0)))
    assert mssd(vertices, mine.scene_from_model, small.world_from_object, symmetries(vertices, triangles)) < limit
