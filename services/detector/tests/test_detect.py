"""Whole-pipeline detection, offline (``telepick detect``), against known poses."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from telepick.cli import main as telepick
from telepick.robot.assets import asset_path, object_catalogue, read_mesh

PartScene = tuple[Path, np.ndarray]


def test_detect_finds_a_known_pose_and_writes_the_issues_json(tmp_path: Path, part_scene: PartScene) -> None:
    scene, truth = part_scene
    out = tmp_path / "detections.json"
    mesh = asset_path(object_catalogue()["tless_obj_06"])
    assert telepick(["detect", str(scene), "--template", f"part={mesh}", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert set(result) == {"detections", "time_s"}
    [found] = result["detections"]
    assert set(found) == {"name", "pose", "score", "fitness", "rmse"} and found["name"] == "part"
    pose = np.array(found["pose"])
    assert np.linalg.norm(pose[:3, 3] - truth[:3, 3]) < 0.003
    r = pose[:3, :3].T @ truth[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 2.0


def test_detect_refuses_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert telepick(["detect", str(tmp_path / "none.ply"), "--template", f"a={tmp_path / 'x.ply'}"]) == 2
    assert "no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        telepick(["detect", "scene.ply", "--template", "no-equals-sign"])


def test_detect_files_prepares_side_by_side_as_on_one_thread(part_scene: PartScene) -> None:
    """Scene and templates prepared on two threads give the detections one thread gives."""
    from telepick.detector.config import DetectionConfig
    from telepick.detector.offline import detect_files

    scene, _ = part_scene
    catalogue = object_catalogue()
    templates = [(name, asset_path(catalogue[name])) for name in ("tless_obj_06", "tless_obj_25", "tless_obj_04")]
    one = detect_files(scene, templates, config=DetectionConfig(workers=1))
    two = detect_files(scene, templates, config=DetectionConfig(workers=2))
    assert one["detections"] and one["detections"] == two["detections"]


def test_detect_takes_millimetre_files_for_millimetres(tmp_path: Path, part_scene: PartScene) -> None:
    """Scene and mesh in millimetres (as CAD and BOP files are), no --scale: the same pose,
    in the files' units."""
    import open3d as o3d

    from telepick.detector.offline import file_scale

    assert file_scale([np.array([0.06, 0.04, 0.03])]) == 1.0
    assert file_scale([np.array([60.0, 40.0, 30.0])]) == 0.001
    scene, truth = part_scene
    cloud = o3d.io.read_point_cloud(str(scene))
    cloud.scale(1000.0, center=(0.0, 0.0, 0.0))
    o3d.io.write_point_cloud(str(tmp_path / "scene_mm.ply"), cloud)
    vertices, triangles = read_mesh(asset_path(object_catalogue()["tless_obj_06"]))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices * 1000.0), o3d.utility.Vector3iVector(np.array(triangles)))
    o3d.io.write_triangle_mesh(str(tmp_path / "part_mm.ply"), mesh)
    out = tmp_path / "detections.json"
    assert telepick(["detect", str(tmp_path / "scene_mm.ply"), "--template", f"part={tmp_path / 'part_mm.ply'}",
                     "--out", str(out)]) == 0  # fmt: skip
    [found] = json.loads(out.read_text())["detections"]
    pose = np.array(found["pose"])
    assert np.linalg.norm(pose[:3, 3] - 1000.0 * truth[:3, 3]) < 3.0  # mm
    r = pose[:3, :3].T @ truth[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 2.0
    assert found["rmse"] > 0.05  # mm, not m


def test_a_request_of_small_parts_works_at_a_finer_voxel() -> None:
    """The working voxel follows the request's smallest template (about 18 voxels across it), in
    0.5 mm steps between 3 and 4 mm; the twin's parts (7-15 cm) keep 4 mm."""
    from telepick.detector.config import DetectionConfig

    config = DetectionConfig()
    assert config.for_parts([0.074, 0.15]) is config
    assert config.for_parts([0.2, 0.063, 0.1]).voxel_m == 0.0035  # 3.5 mm steps on 63 mm
    assert config.for_parts([0.054]).voxel_m == 0.003
    assert config.for_parts([0.02]).voxel_m == config.min_voxel_m == 0.003
    fine = config.for_parts([0.054])
    assert fine.model_dump(exclude={"voxel_m"}) == config.model_dump(exclude={"voxel_m"})
    assert config.for_parts([]) is config and config.for_parts([float("inf")]) is config
    assert DetectionConfig(part_voxels=0).for_parts([0.02]).voxel_m == 0.004
    assert DetectionConfig(voxel_m=0.002).for_parts([0.02]).voxel_m == 0.002  # never coarser than asked


@pytest.mark.parametrize("seed", [3, 8, 11])
def test_detect_sets_a_part_round_but_for_its_slots_at_its_own_turn(
    tmp_path: Path, shared_data: Path, seed: int
) -> None:
    """T-LESS part 13 (a 4 cm cylinder whose 2 mm slots alone set its turn about its axis),
    a complete scan of it at 0.5 mm of noise, millimetre files: found at its own turn about the
    axis, not one of those the support at the working voxel ranks about as high (the turns of
    ``alternative_round_step_deg``, chosen on the refinement's points; without them these
    seeds' poses came out 145, 65 and 149 degrees off)."""
    from scipy.spatial.transform import Rotation

    from telepick.detector.bench import symmetric_errors, symmetries
    from telepick.detector.offline import detect_files
    from telepick.objectdb.files import sample_surface

    o3d = pytest.importorskip("open3d")
    stl = shared_data / "object_meshes" / "tless" / "obj_13.stl"
    vertices, triangles = read_mesh(stl)  # millimetres
    truth = np.eye(4)
    truth[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    truth[:3, 3] = [20.0, -10.0, 400.0]
    points, _, _ = sample_surface(vertices, triangles, count=6000, seed=seed)
    points = points @ truth[:3, :3].T + truth[:3, 3] + np.random.default_rng(seed).normal(0, 0.5, points.shape)
    scene = tmp_path / "scan.ply"
    o3d.io.write_point_cloud(str(scene), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    [found] = detect_files(scene, [("obj_13", stl)])["detections"]
    pose = np.asarray(found["pose"])
    pose[:3, 3] *= 0.001  # in metres, as the bench's symmetries are
    truth[:3, 3] *= 0.001
    translation_m, rotation_deg = symmetric_errors(pose, truth, vertices * 0.001, symmetries(vertices * 0.001, triangles))
    assert rotation_deg < 3.0 and translation_m < 0.002, (rotation_deg, translation_m)


def _disc_on_a_table(shared_data: Path, seed: int, beside: np.ndarray | None = None) -> tuple:
    """The data's cycloidal disc (7 cm across), its template and a sampled table at 0.5 mm of
    noise with the disc lying flat on it at a random turn (and the points ``beside``, if any):
    ``(vertices, triangles, its truth, what the detector found)``."""
    from scipy.spatial.transform import Rotation

    from telepick.detector.config import DetectionConfig, part_diameter
    from telepick.detector.detector import Detector
    from telepick.objectdb.files import sample_surface

    vertices, triangles = read_mesh(shared_data / "object_meshes" / "trimesh_models" / "cycloidal.ply")
    vertices = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    vertices = vertices * (0.1 / part_diameter(vertices))
    detector = Detector(DetectionConfig().for_parts([part_diameter(vertices)]))
    model, normals, _ = sample_surface(vertices, triangles, count=20000, seed=1)
    template = detector.prepare_template("disc", model, normals=normals, mesh=(vertices, triangles))
    rng = np.random.default_rng(seed)
    truth = np.eye(4)
    truth[:3, :3] = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
    truth[:3, 3] = [0.0, 0.0, -vertices[:, 2].min()]
    disc = sample_surface(vertices @ truth[:3, :3].T + truth[:3, 3], triangles, count=12000, seed=seed + 5)[0]
    grid = np.arange(-0.15, 0.2, 0.002)
    table = np.c_[np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2), np.zeros(grid.size**2)]
    points = np.vstack([disc, table] + ([] if beside is None else [beside]))
    found = detector.detect(detector.prepare_scene(points + rng.normal(0, 0.0005, points.shape)), [template])
    return vertices, triangles, truth, found


@pytest.mark.parametrize("seed", [1, 2])
def test_a_disc_whose_features_nearly_repeat_is_set_at_its_own_turn(shared_data: Path, seed: int) -> None:
    """The data's cycloidal disc (7 cm; turned by any angle about its axis it lies within
    1 mm of itself on average, nearest every 60 degrees) lying flat on a sampled table at
    0.5 mm of noise: found at its own turn about the axis (``round_sweep_step_deg``: the
    closest of every 2 degrees, unrefined, then refined and weighed; with only the 30-degree
    turns both seeds fail)."""
    from telepick.detector.bench import mssd, symmetries
    from telepick.detector.config import part_diameter

    vertices, triangles, truth, found = _disc_on_a_table(shared_data, seed)
    assert len(found) == 1
    turns = symmetries(vertices, triangles)
    assert mssd(vertices, found[0].scene_from_model, truth, turns) < 0.02 * part_diameter(vertices)


@pytest.mark.parametrize("seed", [4, 6])
def test_a_disc_touching_a_box_is_set_at_its_own_turn(shared_data: Path, seed: int) -> None:
    """The disc as above with a 6 cm box 1 mm off its rim: one cluster holds both, so the disc
    has no cluster of its own to weigh its turns on; they are weighed on what lies within the
    solid it sweeps about its axis (``Detector._round_hull``; kept as first fitted, these
    seeds came out 0.05 and 0.43 x its diameter off; over seeds 0-7, 7 within 0.02 x against 2)."""
    from telepick.detector.bench import mssd, symmetries
    from telepick.detector.config import part_diameter
    from telepick.objectdb.files import sample_surface

    o3d = pytest.importorskip("open3d")
    box = o3d.geometry.TriangleMesh.create_box(0.06, 0.06, 0.04).translate([0.036, -0.03, 0.0])  # 1 mm off its rim
    beside = sample_surface(np.asarray(box.vertices), np.asarray(box.triangles), count=8000, seed=seed)[0]
    vertices, triangles, truth, found = _disc_on_a_table(shared_data, seed, beside)
    assert found and all(f.cluster == -1 for f in found)  # the disc's cluster holds the box too
    turns = symmetries(vertices, triangles)
    best = min(mssd(vertices, f.scene_from_model, truth, turns) for f in found)
    assert best < 0.02 * part_diameter(vertices)
