"""Reading templates from files: meshes (PLY/STL/OBJ/OFF/GLB) or point clouds (PLY/PCD/XYZ).

A mesh is sampled uniformly over its surface (normals from its faces, colours from its vertex
colours when it has them) and kept beside the samples; a cloud is taken as it is (normals
estimated when it has none). The template's frame is the file's frame, so a detection's pose
is ``scene_from_model`` of the file as given.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from telepick.errors import InputError
from telepick.messages import ObjectTemplate

__all__ = ["LoadedModel", "load_model", "outer_surface", "sample_surface", "template_from_file", "write_template"]

MESH_SUFFIXES = {".ply", ".stl", ".obj", ".off", ".glb", ".gltf"}
CLOUD_SUFFIXES = {".ply", ".pcd", ".xyz", ".xyzn", ".xyzrgb", ".pts"}


@dataclass(frozen=True)
class LoadedModel:
    """Points (N, 3) with normals and optional colours, and the mesh when the file had one."""

    points: np.ndarray
    normals: np.ndarray
    colours: np.ndarray | None
    mesh_vertices: np.ndarray | None = None
    mesh_triangles: np.ndarray | None = None

    @property
    def mesh(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(vertices, triangles) when the file had a mesh, else None."""
        if self.mesh_vertices is None or self.mesh_triangles is None:
            return None
        return self.mesh_vertices, self.mesh_triangles


def sample_surface(
    vertices: np.ndarray,
    triangles: np.ndarray,
    *,
    count: int,
    vertex_colours: np.ndarray | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """``count`` area-weighted random points on a mesh with their face normals (and colours)."""
    rng = np.random.default_rng(seed)
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    areas = np.linalg.norm(cross, axis=1)
    if not np.isfinite(areas).all() or areas.sum() <= 0:
        raise InputError("the mesh has no surface area")
    pick = rng.choice(len(areas), size=count, p=areas / areas.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    wa, wb, wc = 1 - s, s * (1 - r2), s * r2
    points = wa[:, None] * a[pick] + wb[:, None] * b[pick] + wc[:, None] * c[pick]
    normals = cross[pick] / np.maximum(areas[pick], 1e-300)[:, None]
    colours = None
    if vertex_colours is not None:
        vc = vertex_colours.astype(np.float64)
        t = triangles[pick]
        mixed = wa[:, None] * vc[t[:, 0]] + wb[:, None] * vc[t[:, 1]] + wc[:, None] * vc[t[:, 2]]
        colours = np.clip(np.rint(mixed), 0, 255).astype(np.uint8)
    return points, normals, colours


def outer_surface(
    vertices: np.ndarray, triangles: np.ndarray, points: np.ndarray, normals: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Which surface samples lie on the mesh's outer surface, and their normals turned out.

    Meshes from the field are often not one clean shell: CAD bodies that overlap, a generated
    union of blobs, a facet wound the wrong way. A face buried inside the solid is never seen,
    yet its samples would count as the template's surface, and the detector tells inside from
    outside by the normals. How many solids a point just off a sample lies in is counted along
    a ray, on each side of its face: the crossings that leave a solid, less those that enter
    one (by the crossed faces' winding). A sample with solid on both sides is inside and
    dropped; one whose normal points into the solid, the other side being free, is turned; a
    sheet with free space on both sides is kept as it is."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)
    step = 1e-5 * max(float(np.linalg.norm(np.ptp(vertices, axis=0))), 1e-9)

    def depth(direction: np.ndarray) -> np.ndarray:
        rays = np.c_[points + step * direction, direction].astype(np.float32)
        hits = scene.list_intersections(o3d.core.Tensor(rays))
        ray = hits["ray_ids"].numpy().astype(np.int64)
        face = hits["primitive_ids"].numpy().astype(np.int64)
        leaves = np.sign(np.einsum("ij,ij->i", face_normals[face], direction[ray]))
        return np.bincount(ray, leaves, minlength=len(points))

    ahead, behind = depth(normals) > 0.5, depth(-normals) > 0.5
    turned = np.where((ahead & ~behind)[:, None], -normals, normals)
    return ~(ahead & behind), turned


def load_model(path: Path | str, *, scale: float = 1.0, sample_count: int = 20000) -> LoadedModel:
    """Read a mesh or a cloud; InputError with the reason when it cannot be used."""
    import open3d as o3d

    path = Path(path)
    if not path.is_file():
        raise InputError(f"cannot read {path}: no such file")
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES | CLOUD_SUFFIXES:
        raise InputError(f"cannot read {path}: unknown format {suffix!r} (mesh: PLY/STL/OBJ, cloud: PLY/PCD/XYZ)")
    if scale <= 0:
        raise InputError(f"scale must be positive, got {scale}")
    if suffix in MESH_SUFFIXES:
        mesh = o3d.io.read_triangle_mesh(str(path))
        if mesh.has_triangles():
            mesh = mesh.remove_duplicated_vertices()
            vertices = np.asarray(mesh.vertices, dtype=np.float64) * scale
            triangles = np.asarray(mesh.triangles, dtype=np.int32)
            colours = None
            if mesh.has_vertex_colors():
                colours = np.clip(np.rint(np.asarray(mesh.vertex_colors) * 255), 0, 255).astype(np.uint8)
            points, normals, sampled_colours = sample_surface(
                vertices, triangles, count=sample_count, vertex_colours=colours
            )
            outside, normals = outer_surface(vertices, triangles, points, normals)
            if outside.any():  # (all inside: a mesh wound at random; kept whole)
                points, normals = points[outside], normals[outside]
                sampled_colours = None if sampled_colours is None else sampled_colours[outside]
            return LoadedModel(points, normals, sampled_colours, vertices.astype(np.float32), triangles)
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(f"cannot read {path}: no triangles in it")
    cloud = o3d.io.read_point_cloud(str(path))
    if not cloud.has_points():
        raise InputError(f"cannot read {path}: no points or triangles in it (unreadable or empty file)")
    points = np.asarray(cloud.points, dtype=np.float64) * scale
    if not np.isfinite(points).all():
        raise InputError(f"{path} holds non-finite coordinates")
    colours = None
    if cloud.has_colors():
        colours = np.clip(np.rint(np.asarray(cloud.colors) * 255), 0, 255).astype(np.uint8)
    if cloud.has_normals():
        normals = np.asarray(cloud.normals, dtype=np.float64)
    else:
        normals = _estimate_normals(points)
    return LoadedModel(points, normals, colours)


def _estimate_normals(points: np.ndarray) -> np.ndarray:
    """Normals of a cloud without them, pointing away from its centroid (a closed object)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    normals = np.asarray(cloud.normals)
    outward = np.einsum("ij,ij->i", normals, points - points.mean(axis=0)) < 0
    normals[outward] *= -1
    return normals


def template_from_file(
    name: str,
    path: Path | str,
    *,
    material: str = "",
    colour: str = "",
    notes: str = "",
    scale: float = 1.0,
    stamp_nanos: int = 0,
) -> ObjectTemplate:
    """An ObjectTemplate from a mesh or cloud file (its points in the file's frame)."""
    model = load_model(path, scale=scale)
    try:
        return ObjectTemplate(
            stamp_nanos=stamp_nanos,
            frame_id=name,
            name=name,
            material=material,
            colour=colour,
            notes=notes,
            points=model.points.astype(np.float32),
            normals=model.normals.astype(np.float32),
            colours=model.colours,
            mesh_vertices=model.mesh_vertices,
            mesh_triangles=model.mesh_triangles,
        )
    except ValueError as error:  # pydantic: a bad name, mismatched arrays
        raise InputError(f"cannot make a template named {name!r}: {_first_error(error)}") from error


def write_template(template: ObjectTemplate, path: Path | str) -> Path:
    """Write a template as PLY: its mesh when it has one, else its cloud with normals/colours."""
    import open3d as o3d

    path = Path(path)
    if path.suffix.lower() not in {".ply", ".stl", ".obj", ".pcd"}:
        raise InputError(f"cannot write {path}: use .ply, .stl, .obj (mesh) or .pcd (cloud)")
    path.parent.mkdir(parents=True, exist_ok=True)
    if template.mesh_vertices is not None and path.suffix.lower() != ".pcd":
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(np.array(template.mesh_vertices, dtype=np.float64)),
            o3d.utility.Vector3iVector(np.array(template.mesh_triangles, dtype=np.int32)),
        )
        mesh.compute_vertex_normals()
        ok = o3d.io.write_triangle_mesh(str(path), mesh)
    else:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array(template.points, dtype=np.float64)))
        if template.normals is not None:
            cloud.normals = o3d.utility.Vector3dVector(np.array(template.normals, dtype=np.float64))
        if template.colours is not None:
            cloud.colors = o3d.utility.Vector3dVector(np.asarray(template.colours) / 255.0)
        ok = o3d.io.write_point_cloud(str(path), cloud)
    if not ok:
        raise InputError(f"could not write {path}")
    return path


def _first_error(error: ValueError) -> str:
    errors = getattr(error, "errors", None)
    if callable(errors):
        found = errors()
        if found:
            return f"{'.'.join(str(p) for p in found[0]['loc'])}: {found[0]['msg']}"
    return str(error)
