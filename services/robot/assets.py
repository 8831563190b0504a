"""The data files the twin needs at run time, shipped inside the package (``assets/``).

``assets/robots/`` holds the UR5e + Robotiq 2F-85 URDF with its collision meshes (the visual
meshes are not shipped: the URDF's visuals point at the collision STLs), ``assets/objects/`` a
handful of T-LESS parts normalised to metres. ``assets/NOTICE.md`` says where each file comes
from and under which licence. :func:`rebuild_objects` regenerates the object meshes from the
reference data (``../shared/data``); nothing else here touches that folder.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path

import numpy as np

__all__ = [
    "ASSETS",
    "OBJECT_SOURCES",
    "asset_path",
    "object_catalogue",
    "read_mesh",
    "rebuild_objects",
    "robot_package_dir",
    "robot_urdf",
]

ASSETS = Path(__file__).resolve().parent / "assets"

# Shipped object meshes: asset name -> (file under ../shared/data/object_meshes, metres per unit).
OBJECT_SOURCES: dict[str, tuple[str, float]] = {
    "tless_obj_04": ("tless/obj_04.stl", 0.001),
    "tless_obj_06": ("tless/obj_06.stl", 0.001),
    "tless_obj_09": ("tless/obj_09.stl", 0.001),
    "tless_obj_19": ("tless/obj_19.stl", 0.001),
    "tless_obj_21": ("tless/obj_21.stl", 0.001),
    "tless_obj_23": ("tless/obj_23.stl", 0.001),
    "tless_obj_25": ("tless/obj_25.stl", 0.001),
    "tless_obj_30": ("tless/obj_30.stl", 0.001),
}


def asset_path(relative: str) -> Path:
    """The absolute path of a shipped asset, e.g. ``objects/tless_obj_04.ply``."""
    path = (ASSETS / relative).resolve()
    if ASSETS not in path.parents or not path.is_file():
        raise FileNotFoundError(f"no asset {relative!r} in {ASSETS}")
    return path


def robot_urdf() -> Path:
    """The UR5e with the Robotiq 2F-85 on its flange (collision meshes only)."""
    return ASSETS / "robots" / "ur5e_robotiq_2f85.urdf"


def robot_package_dir() -> Path:
    """The folder that resolves the URDF's ``package://`` mesh paths."""
    return ASSETS / "robots"


def object_catalogue() -> dict[str, str]:
    """Object name -> asset-relative mesh path of every shipped object mesh."""
    return {name: f"objects/{name}.ply" for name in OBJECT_SOURCES}


@cache
def _read_mesh_cached(path: str) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    mesh = o3d.io.read_triangle_mesh(path)
    if not mesh.has_triangles():
        raise ValueError(f"{path} holds no triangles")
    mesh = mesh.remove_duplicated_vertices()
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    triangles = np.asarray(mesh.triangles, dtype=np.int32)
    vertices.setflags(write=False)
    triangles.setflags(write=False)
    return vertices, triangles


def read_mesh(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (Nx3 float64) and triangles (Mx3 int32) of a mesh file, cached, read-only."""
    return _read_mesh_cached(str(Path(path).resolve()))


def rebuild_objects(object_meshes_dir: Path, out_dir: Path | None = None) -> dict[str, dict]:
    """Regenerate ``assets/objects`` from the reference meshes (``../shared/data/object_meshes``).

    Each mesh is welded (shared vertices), scaled to metres and moved so that its bounding-box
    centre is the object frame's origin (axes unchanged), then written as binary PLY. Returns,
    and writes to ``index.json``, each object's source, scale and extent.
    """
    import open3d as o3d

    out_dir = out_dir or ASSETS / "objects"
    out_dir.mkdir(parents=True, exist_ok=True)
    index: dict[str, dict] = {}
    for name, (source, scale) in OBJECT_SOURCES.items():
        mesh = o3d.io.read_triangle_mesh(str(object_meshes_dir / source)).remove_duplicated_vertices()
        vertices = np.asarray(mesh.vertices) * scale
        low, high = vertices.min(axis=0), vertices.max(axis=0)
        centre = (low + high) / 2
        mesh.vertices = o3d.utility.Vector3dVector(vertices - centre)
        mesh.compute_triangle_normals()
        o3d.io.write_triangle_mesh(str(out_dir / f"{name}.ply"), mesh, write_ascii=False)
        index[name] = {
            "source": f"object_meshes/{source}",
            "metres_per_unit": scale,
            "source_offset_m": [round(float(c), 6) for c in centre],
            "extent_m": [round(float(e), 6) for e in high - low],
            "triangles": len(mesh.triangles),
        }
    (out_dir / "index.json").write_text(json.dumps(index, indent=2) + "\n")
    return index
