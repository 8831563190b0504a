"""Shared geometry of the detector's tests."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest


def _box_surface(size: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points and outward normals on a box's faces (centred on the origin), ``step`` apart."""
    points, normals = [], []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        gu = np.arange(-size[u] / 2, size[u] / 2 + 1e-9, step)
        gv = np.arange(-size[v] / 2, size[v] / 2 + 1e-9, step)
        uu, vv = np.meshgrid(gu, gv, indexing="ij")
        for sign in (-1.0, 1.0):
            p = np.zeros((uu.size, 3))
            p[:, u], p[:, v], p[:, axis] = uu.ravel(), vv.ravel(), sign * size[axis] / 2
            n = np.zeros_like(p)
            n[:, axis] = sign
            points.append(p)
            normals.append(n)
    return np.vstack(points), np.vstack(normals)


@pytest.fixture
def box_surface() -> Callable[[np.ndarray, float], tuple[np.ndarray, np.ndarray]]:
    """``box_surface(size, step)``: points and outward normals on a centred box's faces."""
    return _box_surface


def _mssd_of_found(found: list, truth: np.ndarray, vertices: np.ndarray, triangles: np.ndarray,
                   name: str | None = None) -> list[float]:
    """The MSSD (bench's, over the part's symmetries) of each found instance (of ``name`` only,
    when given) against the part's true pose."""
    from telepick.detector.bench import mssd, symmetries

    turns = symmetries(vertices, triangles)
    return [mssd(vertices, f.scene_from_model, truth, turns) for f in found if name is None or f.name == name]


@pytest.fixture
def mssd_of_found() -> Callable[..., list[float]]:
    """``mssd_of_found(found, truth, vertices, triangles, name=None)``: each instance's MSSD
    against the true pose."""
    return _mssd_of_found


def _ray_cast(
    world: object,
    eye: np.ndarray,
    *,
    fov_deg: float = 58.0,
    center: tuple[float, float, float] = (0.0, 0.0, 0.0),
    size: tuple[int, int] = (640, 480),
    noise: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """What a pinhole sensor at ``eye``, looking at ``center``, sees of an Open3D
    ``RaycastingScene``: the hit points (each range plus ``noise(ranges)`` when given, a depth
    sensor's error along its ray) and the hit faces' normals turned towards the sensor."""
    import open3d as o3d

    eye = np.asarray(eye, dtype=float)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        fov_deg=fov_deg, center=list(center), eye=eye.tolist(), up=[0, 0, 1], width_px=size[0], height_px=size[1]
    )
    hit = world.cast_rays(rays)  # type: ignore[attr-defined]
    t = hit["t_hit"].numpy().reshape(-1)
    ok = np.isfinite(t)
    r = rays.numpy().reshape(-1, 6)[ok]
    t = t[ok] if noise is None else t[ok] + noise(t[ok])
    points = r[:, :3] + r[:, 3:] * t[:, None]
    normals = hit["primitive_normals"].numpy().reshape(-1, 3)[ok]
    normals *= np.where(np.einsum("ij,ij->i", eye - points, normals) < 0, -1.0, 1.0)[:, None]
    return points, normals


@pytest.fixture
def ray_cast() -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    """``ray_cast(world, eye, fov_deg=, center=, size=, noise=)``: a pinhole sensor's view of an
    Open3D ray-casting scene (points, normals towards the sensor)."""
    return _ray_cast


def _box_world(boxes: list[tuple[tuple[float, ...], tuple[float, ...]]], *meshes: object) -> object:
    """An Open3D ray-casting scene of solid boxes (``(size, centre)`` each) and other legacy meshes."""
    import open3d as o3d

    world = o3d.t.geometry.RaycastingScene()
    solids = [o3d.geometry.TriangleMesh.create_box(*size).translate(np.subtract(centre, np.divide(size, 2)))
              for size, centre in boxes]  # fmt: skip
    for shape in [*solids, *meshes]:
        world.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(shape))
    return world


@pytest.fixture
def box_world() -> Callable[..., object]:
    """``box_world([(size, centre), ...], *meshes)``: a ray-casting scene of boxes (and meshes)."""
    return _box_world


@pytest.fixture
def part_scene(tmp_path: Path) -> tuple[Path, np.ndarray]:
    """One T-LESS part (sampled anew, with noise) at a known pose, written as PLY: ``(file,
    scene_from_model)``."""
    import open3d as o3d
    from scipy.spatial.transform import Rotation

    from telepick.objectdb.files import sample_surface
    from telepick.robot.assets import asset_path, object_catalogue, read_mesh

    vertices, triangles = read_mesh(asset_path(object_catalogue()["tless_obj_06"]))
    points, _, _ = sample_surface(vertices, triangles, count=30000, seed=100)
    pose = np.eye(4)
    # A pose the pipeline is known to recover (on isolated parts it finds about half of random
    # poses today: the frames at Harris corners are the weak stage), so this guards regressions.
    pose[:3, :3] = Rotation.random(random_state=50).as_matrix()
    pose[:3, 3] = [0.1, 0.0, 0.5]
    cloud = points @ pose[:3, :3].T + pose[:3, 3]
    cloud += np.random.default_rng(0).normal(0, 3e-4, cloud.shape)
    path = tmp_path / "scene.ply"
    o3d.io.write_point_cloud(str(path), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(cloud)))
    return path, pose


@pytest.fixture(autouse=True)
def _template_cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``telepick detect`` keeps prepared templates in the test's own folder, not the user's."""
    monkeypatch.setenv("TELEPICK_CACHE", str(tmp_path / "cache"))
