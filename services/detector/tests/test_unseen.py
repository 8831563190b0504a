"""Parts that nothing ships (scenes.unseen_parts), and ``telepick detect``'s code path on them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from telepick.cli import main
from telepick.detector.bench import (
    mssd,
    read_parts,
    score,
    symmetric_errors,
    symmetries,
    unseen_scene,
    write_parts,
)
from telepick.detector.config import part_diameter
from telepick.detector.scenes import TwinScene, unseen_parts
from telepick.errors import InputError
from telepick.robot.assets import object_catalogue


def test_unseen_parts_are_closed_outward_new_and_seeded() -> None:
    parts = unseen_parts(11, count=12)
    assert len(parts) == 12 and not set(parts) & set(object_catalogue())
    for name, (vertices, triangles) in parts.items():
        # Closed: every directed edge once, and its reverse once (consistent winding).
        edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
        directed = {tuple(e) for e in edges.tolist()}
        assert len(directed) == len(edges), name
        assert all((b, a) in directed for a, b in directed), name
        # Wound outwards: the signed volume is positive, about the prism's.
        a, b, c = (vertices[triangles[:, i]] for i in range(3))
        volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
        assert volume > 0, name
        extent = np.ptp(vertices, axis=0)
        assert 0.02 < extent[:2].max() < 0.12 and 0.009 < extent[2] < 0.061, (name, extent)
        assert np.allclose((vertices.min(axis=0) + vertices.max(axis=0)) / 2, 0.0)
    again = unseen_parts(11, count=12)
    assert all(np.array_equal(parts[n][0], again[n][0]) for n in parts)
    assert not set(unseen_parts(12)) & set(parts)


def test_detect_finds_made_up_parts_in_a_view_from_files(tmp_path: Path) -> None:
    """The issue's check in small: a single view of three parts the detector has never seen, as
    a PLY of bare points, five PLY meshes as templates; each part found once, where it lies."""
    scene, parts, files, answer = unseen_scene("view", 0, tmp_path)
    assert sorted(Path(f).name for f in files.values()) == sorted(f"{n}.ply" for n in parts)
    # The parts lie on the twin's table as placed (the world builder took them for the catalogue).
    assert len(scene.objects) == 3 and {o.name for o in scene.objects} <= set(parts)
    for o in scene.objects:
        vertices = parts[o.name][0] @ o.world_from_object[:3, :3].T + o.world_from_object[:3, 3]
        assert abs(vertices[:, 2].min() - 0.4) < 1e-3, o.name
    found, syms, result = _scored(scene, parts, answer)
    assert result["correct"] == result["truth"] == result["detections"] == 3, answer
    for name, pose in found:
        truth = next(o.world_from_object for o in scene.objects if o.name == name)
        translation, _ = symmetric_errors(pose, truth, parts[name][0], syms[name])
        assert translation < 0.003, (name, translation)


def test_detect_fits_made_up_parts_along_the_rays_of_the_files_pixel_grid(tmp_path: Path) -> None:
    """View 3 as a PLY of bare points: its sensor, searched from them, is made exact on the
    depth image's pixel grid (viewpoint.lattice_viewpoint), so the parts are fitted along its
    rays. Both brackets were lost before, one turned half round (MSSD 0.84 of its diameter),
    one just off (0.104); now all six parts are found, no more. The 55 mm bracket's fit ends
    with the wider kernel (ray_fit_final_kernel): 5.9 degrees off with Tukey's at 2.5 sigmas,
    3.5 now."""
    from telepick.detector.detector import Detector

    scene, parts, _, answer = unseen_scene("view", 3, tmp_path)
    prepared = Detector().prepare_scene(scene.points, colours=scene.colours)
    assert not prepared.viewpoint_searched
    assert np.linalg.norm(prepared.viewpoint - scene.cameras[0][:3, 3]) < 1e-3
    found, syms, result = _scored(scene, parts, answer)
    assert result["correct"] == result["truth"] == result["detections"] == 6, answer
    name = "unseen_7003_4_bracket"
    (truth,) = [o.world_from_object for o in scene.objects if o.name == name]
    (pose,) = [p for n, p in found if n == name]
    rotation = symmetric_errors(pose, truth, parts[name][0], syms[name])[1]
    assert rotation < 4.5, rotation


def test_the_benchs_parts_are_read_in_the_units_detect_infers_and_refused_when_unrenderable(
    tmp_path: Path, shared_data: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--parts``: T-LESS meshes (millimetres) come out in metres, named by their stems, their
    frames kept; ``--parts-scale`` overrides the units; a cloud, a missing file and two files of
    one stem are refused before any scene is made."""
    import open3d as o3d

    from telepick.objectdb.files import load_model

    files = _tless_pair(shared_data)
    pool = read_parts(files)
    assert sorted(pool) == ["obj_07", "obj_10"]
    for file in files:
        vertices, triangles = pool[file.stem]
        source = load_model(file, sample_count=1).mesh
        assert np.allclose(vertices, source[0] * 0.001, atol=1e-9) and np.array_equal(triangles, source[1])
        assert 0.05 < part_diameter(vertices) < 0.15
    doubled = read_parts(files, scale=0.002)
    assert np.allclose(doubled["obj_07"][0], 2 * pool["obj_07"][0])

    cloud = tmp_path / "cloud.ply"
    o3d.io.write_point_cloud(str(cloud), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pool["obj_07"][0])))
    twin = tmp_path / "obj_07.stl"
    twin.write_bytes(files[0].read_bytes())
    for bad, reason in (
        ([cloud], "no triangles"),
        ([tmp_path / "missing.stl"], "no such file"),
        ([files[0], twin], "two parts are named 'obj_07'"),
        ([files[0]], "the twin.s table takes parts of 0.01-0.3 m"),  # at a scale given wrongly
    ):
        with pytest.raises(InputError, match=reason):
            read_parts(bad, scale=1e-6 if "table" in reason else None)
    # The bench reads them before any scene: a bad one fails at once, with the reason.
    assert main(["bench", "detection", "--scenes", "2", "--no-baseline", "--parts", str(files[0]), str(cloud)]) == 2
    assert "no triangles" in capsys.readouterr().err


def _share_done(args: tuple) -> float:
    """A scale-out share that does no detecting (see the test below)."""
    return 1.0


def test_the_bench_draws_its_scenes_from_the_given_parts_after_its_scale_out(
    shared_data: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--instances 2 --unseen 1 --parts ...``: the unseen scenes are drawn from the parts read
    first, and the JSON names them beside the scale-out (the scale-out's worker processes once
    took the parts' name, and the bench failed after it). What the test asks is that wiring: its
    shares detect nothing and the unseen scenes are not made (both have their own tests)."""
    from telepick.detector import bench

    given: dict[str, object] = {}

    def unseen(scenes: int, baseline: bool, pool: object = None) -> dict:
        given.update(scenes=scenes, pool=pool)
        return {"methods": {}, "occlusion": {}}

    monkeypatch.setattr(bench, "SCALE_OUT_REPEATS", 1)
    monkeypatch.setattr(bench, "_detect_share", _share_done)
    monkeypatch.setattr(bench, "_unseen", unseen)
    files = _tless_pair(shared_data)
    assert bench.run_bench(as_json=True, scenes=0, instances=2, baseline=False, unseen=1, parts=files) == 0
    out = json.loads(capsys.readouterr().out)
    assert given["scenes"] == 1 and sorted(given["pool"]) == ["obj_07", "obj_10"]  # type: ignore[arg-type]
    assert out["unseen"]["parts"] == ["obj_07", "obj_10"]
    assert out["scale_out"]["templates"] == 10 and len(out["scale_out"]["shares"]) == 2


def test_scenes_of_given_meshes_hold_only_them_and_find_every_instance(tmp_path: Path, shared_data: Path) -> None:
    """``--parts`` with two T-LESS parts nothing was tuned on: a single view of two of each is
    drawn from them alone, and ``telepick detect``'s path finds all four where they lie."""
    pool = read_parts(_tless_pair(shared_data))
    scene, parts, files, answer = unseen_scene("view", 1, tmp_path, pool=pool)
    assert sorted(parts) == sorted(files) == sorted(pool)
    assert all(np.array_equal(parts[n][0], pool[n][0]) for n in parts)
    assert sorted(o.name for o in scene.objects) == ["obj_07", "obj_07", "obj_10", "obj_10"]
    _, _, result = _scored(scene, parts, answer)
    assert result["correct"] == result["truth"] == result["detections"] == 4, answer


def test_a_fused_scans_parts_are_fitted_to_what_was_seen_from_above(tmp_path: Path, shared_data: Path) -> None:
    """A fused scan of five T-LESS parts 07 and 10 (never tuned on), as bare points: each kept
    pose is refined once more leaving out the faces turned down to the table, which no sensor
    saw and onto which the noise under the parts' tops paired (``fused_top_faces``). Every part
    is found within 2 mm (before: 2.1-2.9 mm high for three of them, 2.14 mm on average)."""
    pool = read_parts(_tless_pair(shared_data))
    scene, parts, _, answer = unseen_scene("fused", 2, tmp_path, pool=pool)
    _, _, result = _scored(scene, parts, answer)
    assert result["correct"] == result["truth"] == result["detections"] == 5, answer
    translations = np.array([e[0] for e in result["errors"]])
    assert translations.max() < 0.002 and translations.mean() < 0.0015, translations


def test_a_part_beside_others_in_a_fused_scan_is_refitted_on_its_crop(tmp_path: Path) -> None:
    """Made-up fused scan 12, bare points: its 48 x 44 x 17 mm block lies beside the others, in
    no cluster of its own, and its point-to-plane fits on its few side faces left it 10 degrees
    off about the vertical (0.15 of its diameter); the crop's LM-ICP explains the scene better
    and is kept (``crop_refit``): all three blocks found, that one within 2 degrees."""
    scene, parts, _, answer = unseen_scene("fused", 12, tmp_path)
    found, syms, result = _scored(scene, parts, answer)
    assert result["correct"] == result["truth"] == result["detections"] == 3, answer
    [block] = [o for o in scene.objects if np.ptp(parts[o.name][0], axis=0).min() < 0.02]
    [pose] = [p for n, p in found if n == block.name]
    translation, rotation = symmetric_errors(pose, block.world_from_object, parts[block.name][0], syms[block.name])
    assert translation < 0.002 and rotation < 2.0, (translation, rotation)


def test_a_part_beside_others_is_found_where_another_generator_turned_it_wrongly(tmp_path: Path) -> None:
    """Made-up cluttered view 7: a 95 x 97 mm tee lies upside down among four other parts, in
    one cluster with them. Hough's pose of it is 122 degrees off and 30 mm away, and it kept
    every start of the packed generator (on the grid of the cluster's cells) from the tee;
    starts near a known pose but turned from it are tried now, and the tee is found within 2 mm
    and 2 degrees."""
    scene, parts, _, answer = unseen_scene("cluttered", 7, tmp_path)
    found, syms, _ = _scored(scene, parts, answer)
    [tee] = [o for o in scene.objects if np.ptp(parts[o.name][0], axis=0)[:2].min() > 0.09]
    poses = [p for n, p in found if n == tee.name]
    assert len(poses) == 1, answer
    translation, rotation = symmetric_errors(poses[0], tee.world_from_object, parts[tee.name][0], syms[tee.name])
    assert translation < 0.002 and rotation < 2.0, (translation, rotation)


def test_detect_finds_a_flat_part_lying_in_the_supports_noisy_band(tmp_path: Path) -> None:
    """View 4's cross is 11 mm high: the table's noise tail above its band is fitted as a second
    layer 7 mm up whose band holds the cross too; the cross fills its cells there, stays, and is
    found where it lies."""
    scene, parts, _, answer = unseen_scene("view", 4, tmp_path)
    flat = [o for o in scene.objects if np.ptp(parts[o.name][0][:, 2]) < 0.012]
    assert len(flat) == 1, [(o.name, np.ptp(parts[o.name][0], axis=0)) for o in scene.objects]
    name, truth = flat[0].name, flat[0].world_from_object
    syms = symmetries(*parts[name])
    poses = [np.asarray(d["pose"]) for d in answer["detections"] if d["name"] == name]
    assert len(poses) == 1, answer
    translation, rotation = symmetric_errors(poses[0], truth, parts[name][0], syms)
    assert translation < 0.003 and rotation < 5.0, (translation, rotation)


def test_detect_finds_made_up_parts_in_a_scene_sampled_from_meshes(tmp_path: Path) -> None:
    """A scene made the way a check with its own meshes may make it: the surfaces of a table
    slab (every face, its underside too) and of three made-up parts on it, sampled at random,
    no sensor, no normals. Each part is found once, within 3 mm of where it was put."""
    parts = unseen_parts(31)
    places = ((-0.12, -0.05), (0.1, -0.08), (0.0, 0.12))
    _found_where_put(parts, *_sampled_scene(parts, places, tmp_path, seed=2))


def test_detect_finds_small_made_up_parts_at_the_requests_finer_voxel(tmp_path: Path) -> None:
    """Four made-up parts scaled to 5 cm across, sampled as above: the request works at 3 mm
    (DetectionConfig.for_parts), and finds each where it was put (at 4 mm the cam was found turned wrongly)."""
    parts = {name: (v * (0.05 / part_diameter(v)), t) for name, (v, t) in unseen_parts(33).items()}
    places = ((-0.1, -0.05), (0.08, -0.08), (0.0, 0.1), (0.1, 0.06))
    _found_where_put(parts, *_sampled_scene(parts, places, tmp_path, seed=33))


def test_detect_finds_a_thin_plate_lying_flat_in_a_sampled_scene(tmp_path: Path, shared_data: Path) -> None:
    """The data's plate with holes, 10 cm across and 3.5 mm thick, lying flat on the sampled
    table slab beside a made-up part (0.3 mm of noise): the support's band follows its noise
    (1.7 mm here), and the plate, which the fixed 5 mm band took with the table, is found
    where it lies."""
    parts = _plate_and_part(shared_data)
    _found_where_put(parts, *_sampled_scene(parts, ((-0.08, 0.02), (0.1, -0.06)), tmp_path, seed=4))


def test_detect_finds_a_thin_plate_lying_flat_in_its_supports_band(
    tmp_path: Path, shared_data: Path, box_world, ray_cast  # noqa: ANN001
) -> None:
    """The plate and the part in a ray-cast view whose depth noise grows with range (1.2 mm at
    0.7 m): the support's band is 5 mm and holds the plate, whose cells' points yet lie clearly
    above the table (``thin_parts``); each is found where it lies."""
    import open3d as o3d

    from telepick.detector.offline import detect_files

    parts = _plate_and_part(shared_data)
    rng = np.random.default_rng(8)
    truth = _lying_at(parts, ((-0.06, 0.03), (0.08, -0.05)), rng)
    meshes = [
        o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(parts[name][0]), o3d.utility.Vector3iVector(parts[name][1]))
        .transform(pose) for name, pose in truth.items()
    ]  # fmt: skip
    world = box_world([((0.6, 0.6, 0.02), (0.0, 0.0, -0.01))], *meshes)
    points, _ = ray_cast(world, np.array([0.3, -0.35, 0.55]), noise=lambda t: rng.normal(0, 0.0005 + 0.0015 * t**2))
    scene_file = tmp_path / "view.ply"
    kept = (np.abs(points[:, :2]) < 0.28).all(axis=1)
    o3d.io.write_point_cloud(str(scene_file), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[kept])))
    _found_where_put(parts, detect_files(scene_file, sorted(write_parts(parts, tmp_path).items())), truth)


def _plate_and_part(shared_data: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The data's plate with holes at 10 cm across (3.5 mm thick, lying flat), and a made-up part."""
    from telepick.robot.assets import read_mesh

    vertices, triangles = read_mesh(shared_data / "object_meshes" / "trimesh_models" / "plate_holes.STL")
    vertices = vertices - (vertices.min(axis=0) + vertices.max(axis=0)) / 2
    parts = {"a_plate": (vertices * (0.1 / part_diameter(vertices)), np.array(triangles))}
    assert np.ptp(parts["a_plate"][0][:, 2]) < 0.004
    return parts | dict(list(unseen_parts(35).items())[:1])


def _sampled_scene(
    parts: dict[str, tuple[np.ndarray, np.ndarray]], places: tuple, folder: Path, *, seed: int
) -> tuple[dict, dict[str, np.ndarray]]:
    """The table slab and the first parts (by name) at ``places``, randomly turned, their
    surfaces sampled with 0.3 mm noise into a PLY of bare points; ``detect_files``' JSON on it
    and the parts' poses."""
    import open3d as o3d

    from telepick.detector.offline import detect_files
    from telepick.objectdb.files import sample_surface
    from telepick.robot.world import box_mesh

    files = write_parts(parts, folder)
    rng = np.random.default_rng(seed)
    table_vertices, table_triangles = box_mesh((0.5, 0.5, 0.03))
    truth = _lying_at(parts, places, rng)
    meshes = [(table_vertices - [0, 0, 0.015], table_triangles)]
    meshes += [(parts[name][0] @ pose[:3, :3].T + pose[:3, 3], parts[name][1]) for name, pose in truth.items()]
    points = np.vstack([sample_surface(v, t, count=int(4e5 * _area(v, t)), seed=i)[0] for i, (v, t) in enumerate(meshes)])
    points += rng.normal(0, 0.0003, points.shape)
    scene_file = folder / "sampled.ply"
    o3d.io.write_point_cloud(str(scene_file), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    return detect_files(scene_file, sorted(files.items())), truth


def _lying_at(parts: dict[str, tuple[np.ndarray, np.ndarray]], places: tuple, rng: np.random.Generator) -> dict:
    """The first parts (by name) resting on the table (z = 0) at ``places``, each turned about z
    at random: name -> pose."""
    truth = {}
    for name, (x, y) in zip(sorted(parts)[: len(places)], places, strict=True):
        pose = np.eye(4)
        pose[:3, :3] = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
        pose[:3, 3] = [x, y, -parts[name][0][:, 2].min()]
        truth[name] = pose
    return truth


def _found_where_put(parts: dict, answer: dict, truth: dict[str, np.ndarray]) -> None:
    """Each part found once, within 3 mm and turned right (MSSD under 0.1 x its diameter)."""
    found = {d["name"]: np.asarray(d["pose"]) for d in answer["detections"]}
    assert len(found) == len(answer["detections"]) == len(truth) and set(found) == set(truth), answer
    for name, pose in found.items():
        vertices = parts[name][0]
        syms = symmetries(*parts[name])
        translation, _ = symmetric_errors(pose, truth[name], vertices, syms)
        assert translation < 0.003, (name, translation)
        assert mssd(vertices, pose, truth[name], syms) < 0.1 * part_diameter(vertices), name


def _area(vertices: np.ndarray, triangles: np.ndarray) -> float:
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    return float(np.linalg.norm(np.cross(b - a, c - a), axis=1).sum() / 2)


def test_detect_finds_a_tumbled_step_in_a_ray_cast_view(tmp_path: Path, box_world, ray_cast) -> None:  # noqa: ANN001
    """A step (two boxes: an L-shaped section) lying tumbled on a table, seen from one pinhole
    camera 70 cm away (640 x 480 rays, 0.5 mm noise along them), as bare points. Its principal
    axes are turned from its edges, so its box in them is 1.2 x its diameter; its cluster (1.34 x
    the diameter) was taken for several parts, and no generator started near it."""
    import open3d as o3d

    from telepick.detector.offline import detect_files
    from telepick.robot.world import box_mesh

    (low, low_faces), (riser, riser_faces) = box_mesh((0.05, 0.05, 0.012)), box_mesh((0.025, 0.05, 0.028))
    step = (np.vstack([low + [0.025, 0.025, 0.006], riser + [0.0125, 0.025, 0.026]]), np.vstack([low_faces, riser_faces + 8]))
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [142.4, -25.2, 69.6], degrees=True).as_matrix()
    pose[:3, 3] = [-0.023, -0.053, -(step[0] @ pose[:3, :3].T)[:, 2].min()]
    posed = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(step[0] @ pose[:3, :3].T + pose[:3, 3]), o3d.utility.Vector3iVector(step[1])
    )
    world = box_world([((0.6, 0.6, 0.02), (0.0, 0.0, -0.01))], posed)
    rng = np.random.default_rng(0)
    points, _ = ray_cast(world, np.array([-0.355, 0.402, 0.45]), fov_deg=55.0, noise=lambda t: rng.normal(0, 0.0005, t.shape))
    o3d.io.write_point_cloud(str(tmp_path / "view.ply"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)))
    answer = detect_files(tmp_path / "view.ply", sorted(write_parts({"step": step}, tmp_path).items()))
    _found_where_put({"step": step}, answer, {"step": pose})


def _tless_pair(shared_data: Path) -> list[Path]:
    """T-LESS parts 07 and 10 of the data (millimetres), which nothing was tuned on."""
    tless = shared_data / "object_meshes" / "tless"
    return [tless / "obj_07.stl", tless / "obj_10.stl"]


def _scored(scene: TwinScene, parts: dict, answer: dict) -> tuple[list, dict, dict]:
    """``detect_files``' answer on a scene of ``parts`` as (name, pose) pairs, the parts'
    symmetries, and the bench's score of it."""
    found = [(d["name"], np.asarray(d["pose"])) for d in answer["detections"]]
    syms = {name: symmetries(v, t) for name, (v, t) in parts.items()}
    return found, syms, score(scene, found, {n: v for n, (v, _) in parts.items()}, syms)
