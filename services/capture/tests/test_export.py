"""``twin export``: a TUM folder whose frames, integrated with groundtruth.txt, rebuild the cell."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from telepick.capture.config import SimCameraSettings
from telepick.capture.export import export_twin
from telepick.datasets import load_frame, read_dataset, read_trajectory


def read_tum(path: Path) -> dict[float, np.ndarray]:
    stamps, poses = read_trajectory(path)
    return dict(zip(stamps.tolist(), poses, strict=True))


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("twin")
    # A quarter of the resolution with a quarter of the disparity noise: the same metric noise.
    camera = SimCameraSettings().scaled(160, 120)
    camera = camera.model_copy(update={"noise": camera.noise.model_copy(update={"disparity_sigma_px": 0.0375})})
    export_twin(directory, seed=21, frames=24, objects=4, camera=camera)
    return directory


def load_world(directory: Path):
    """The meshes placed as world.json says, as the checker reads them."""
    import open3d as o3d

    world = json.loads((directory / "world.json").read_text())
    scene = o3d.t.geometry.RaycastingScene()
    meshes = {}
    for entry in world["objects"] + world["static"]:
        mesh = o3d.io.read_triangle_mesh(str(directory / entry["mesh"]))
        mesh.transform(np.array(entry["world_from_object"]))
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        meshes[entry["name"]] = mesh
    return world, scene, meshes


def integrate(directory: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every depth pixel back-projected with the true pose; and its depth."""
    import open3d as o3d

    intrinsics = json.loads((directory / "intrinsics.json").read_text())
    truth = read_tum(directory / "groundtruth.txt")
    points, depths = [], []
    for line in (directory / "depth.txt").read_text().splitlines():
        if line.startswith("#"):
            continue
        stamp, name = line.split()
        depth = np.asarray(o3d.io.read_image(str(directory / name))).astype(np.float64) / intrinsics["depth_scale"]
        v, u = np.nonzero(depth > 0)
        z = depth[v, u]
        local = np.c_[(u - intrinsics["cx"]) / intrinsics["fx"] * z, (v - intrinsics["cy"]) / intrinsics["fy"] * z, z]
        pose = truth[float(stamp)]
        points.append(local @ pose[:3, :3].T + pose[:3, 3])
        depths.append(z)
    return np.concatenate(points), np.concatenate(depths)


def test_layout_of_the_folder(exported: Path) -> None:
    import open3d as o3d

    rgb = [line.split() for line in (exported / "rgb.txt").read_text().splitlines() if not line.startswith("#")]
    depth = [line.split() for line in (exported / "depth.txt").read_text().splitlines() if not line.startswith("#")]
    assert len(rgb) == len(depth) == 24
    colour = np.asarray(o3d.io.read_image(str(exported / rgb[0][1])))
    depth_image = np.asarray(o3d.io.read_image(str(exported / depth[0][1])))
    assert colour.shape == (120, 160, 3) and colour.dtype == np.uint8
    assert depth_image.shape == (120, 160) and depth_image.dtype == np.uint16
    intrinsics = json.loads((exported / "intrinsics.json").read_text())
    assert set(intrinsics) == {"width", "height", "fx", "fy", "cx", "cy", "depth_scale"}
    assert len(read_tum(exported / "groundtruth.txt")) == len(read_tum(exported / "prior.txt")) == 24
    world = json.loads((exported / "world.json").read_text())
    assert len(world["objects"]) == 4 and {"table_top", "floor"} <= {s["name"] for s in world["static"]}
    for entry in world["objects"] + world["static"]:
        assert (exported / entry["mesh"]).is_file()
        assert np.array(entry["world_from_object"]).shape == (4, 4)


def test_integrated_frames_reconstruct_the_cell(exported: Path) -> None:
    import open3d as o3d
    from scipy.spatial import cKDTree

    world, scene, meshes = load_world(exported)
    cloud, depth = integrate(exported)
    distance = scene.compute_distance(o3d.core.Tensor(cloud.astype(np.float32))).numpy()
    near = depth < 0.8  # the table and the objects; the walls are farther and noisier
    assert np.median(distance[near]) < 0.0015
    sigma = depth**2 * 0.15 / (350.0 * 0.063)  # the full-resolution noise model
    assert np.mean(distance < 4 * sigma + 0.0005) > 0.99
    # Completeness: the free table top and the objects' upper surfaces are covered.
    tree = cKDTree(cloud)
    table = [s for s in world["static"] if s["name"] == "table_top"][0]
    top = np.array(table["world_from_object"])[2, 3] + 0.02
    gx, gy = np.meshgrid(np.arange(-0.58, 0.58, 0.02), np.arange(-0.38, 0.38, 0.02))
    grid = np.c_[gx.ravel(), gy.ravel(), np.full(gx.size, top)]
    down = np.c_[grid + [0, 0, 0.3], np.tile([0, 0, -1.0], (len(grid), 1))].astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(down))
    landing = grid + [0, 0, 0.3] + np.c_[np.zeros((len(grid), 2)), -hit["t_hit"].numpy()]
    free_table = np.abs(landing[:, 2] - top) < 1e-4
    assert free_table.mean() > 0.8
    near, _ = tree.query(landing[free_table])
    assert np.mean(near < 0.01) >= 0.9  # the coverage bar
    on_objects, _ = tree.query(landing[~free_table])
    assert np.mean(on_objects < 0.015) > 0.8  # 24 frames at 160x120: a coarse sampling


def test_prior_is_near_the_truth(exported: Path) -> None:
    truth, prior = read_tum(exported / "groundtruth.txt"), read_tum(exported / "prior.txt")
    for stamp, pose in truth.items():
        error = np.linalg.inv(prior[stamp]) @ pose
        assert np.linalg.norm(error[:3, 3]) < 0.005
        assert np.degrees(np.arccos(np.clip((np.trace(error[:3, :3]) - 1) / 2, -1, 1))) < 0.5
        assert np.linalg.norm(error[:3, 3]) > 1e-4  # the calibration error is there


def test_the_export_reads_back_as_a_dataset(exported: Path) -> None:
    dataset = read_dataset(exported)
    assert len(dataset.frames) == 24 and dataset.groundtruth and dataset.prior
    frame = load_frame(dataset, 3)
    assert frame.depth.shape == (120, 160) and frame.world_from_camera is not None
