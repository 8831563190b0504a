"""The work cell of the digital twin: static geometry, the robot's mount and seeded objects.

World frame: origin on the floor at the cell's centre, z up, x along the 180 cm side. The cell
(180 x 130 x 120 cm) is closed by floor, ceiling and walls; a table stands in its middle; the
UR5e hangs from the ceiling above the table's centre (base z pointing down). Objects rest on the
table top in one of their stable poses (centre of mass over the support face), chosen by the
seed, with a clearance between their footprints so that the gripper's fingers fit.

Physics is quasi-static: a released object falls straight down onto the highest surface under
its footprint and settles on the stable face nearest to its orientation.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache, cached_property

import numpy as np

from telepick.messages.robot_sim import Body as BodyMessage
from telepick.messages.robot_sim import World as WorldMessage

from .assets import asset_path, object_catalogue, read_mesh

__all__ = [
    "Body",
    "CellLayout",
    "CellWorld",
    "RestPose",
    "box_mesh",
    "build_world",
    "footprints_overlap",
    "rest_poses",
    "rotation_z",
]


@dataclass(frozen=True)
class CellLayout:
    """Dimensions of the cell, in metres."""

    size_m: tuple[float, float, float] = (1.8, 1.3, 1.2)
    table_size_m: tuple[float, float] = (1.2, 0.8)
    table_height_m: float = 0.40
    table_thickness_m: float = 0.04
    leg_size_m: float = 0.05
    wall_thickness_m: float = 0.02
    placement_radius_m: float = 0.42  # objects within this distance of the table centre
    placement_margin_m: float = 0.08  # ... and this far from the table's edges
    clearance_m: float = 0.04  # free space between two objects' footprints


def rotation_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _pose(rotation: np.ndarray | None = None, translation: np.ndarray | tuple | None = None) -> np.ndarray:
    pose = np.eye(4)
    if rotation is not None:
        pose[:3, :3] = rotation
    if translation is not None:
        pose[:3, 3] = translation
    return pose


def box_mesh(size_m: np.ndarray | tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """A box centred on its frame's origin: 8 vertices, 12 outward-facing triangles."""
    half = np.asarray(size_m, dtype=float) / 2
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float)
    triangles = np.array(
        [
            [0, 1, 3], [0, 3, 2],  # -x
            [4, 6, 7], [4, 7, 5],  # +x
            [0, 4, 5], [0, 5, 1],  # -y
            [2, 3, 7], [2, 7, 6],  # +y
            [0, 2, 6], [0, 6, 4],  # -z
            [1, 5, 7], [1, 7, 3],  # +z
        ],
        dtype=np.int32,
    )  # fmt: skip
    return corners * half, triangles


@dataclass(frozen=True)
class RestPose:
    """A stable way for a body to lie: ``rotation`` turns the body so the face points down."""

    rotation: np.ndarray  # support_from_body rotation; the support face's normal becomes -z
    normal_in_body: np.ndarray
    probability: float


def _centre_of_mass(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Centre of mass of a closed, uniformly dense mesh (signed tetrahedra from the origin)."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    volumes = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    total = volumes.sum()
    if abs(total) < 1e-12:
        return vertices.mean(axis=0)
    return ((a + b + c) / 4.0 * volumes[:, None]).sum(axis=0) / total


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation that turns unit vector ``a`` into unit vector ``b``."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-9:  # opposite: turn half a turn about any perpendicular axis
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    skew = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + skew + skew @ skew / (1 + c)


def rest_poses(vertices: np.ndarray, triangles: np.ndarray, *, margin_m: float = 0.002) -> list[RestPose]:
    """The body's stable resting poses on a plane, most likely first.

    Faces of the convex hull are merged by plane; a face is stable when the centre of mass
    projects inside it at least ``margin_m`` from its edges. Its probability is the solid
    angle it subtends from the centre of mass (the quasi-static chance of landing on it).
    """
    from scipy.spatial import ConvexHull

    hull = ConvexHull(vertices)
    com = _centre_of_mass(vertices, triangles)
    # The centre of mass must project into one of a stable face's triangles: test all at once.
    normals, offsets = hull.equations[:, :3], hull.equations[:, 3]
    feet = com - (normals @ com + offsets)[:, None] * normals
    a, b, c = (hull.points[hull.simplices[:, i]] for i in range(3))
    n_abc = np.cross(b - a, c - a)
    inside_all = np.ones(len(a), dtype=bool)
    for p, q in ((a, b), (b, c), (c, a)):
        inside_all &= np.einsum("ij,ij->i", np.cross(q - p, feet - p), n_abc) >= 0
    keys = np.round(hull.equations, 4)
    wanted = {tuple(k) for k in keys[inside_all]}
    planes: dict[tuple, list[int]] = {}
    for index, key in enumerate(map(tuple, keys)):
        if key in wanted:
            planes.setdefault(key, []).append(index)
    poses = []
    for simplex_ids in planes.values():
        normal = hull.equations[simplex_ids[0], :3]
        offset = hull.equations[simplex_ids[0], 3]
        ids = np.unique(hull.simplices[simplex_ids].ravel())
        points = hull.points[ids]
        # 2-D frame on the face plane.
        u = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(normal, u)
        flat = np.c_[points @ u, points @ w]
        distance = -(float(np.dot(normal, com)) + offset)  # com height above the face plane
        foot = np.array([com @ u, com @ w])
        if np.any(foot < flat.min(axis=0) + margin_m) or np.any(foot > flat.max(axis=0) - margin_m):
            continue  # cheap rejection: the foot point is not even inside the face's box
        try:
            face = ConvexHull(flat)
        except Exception:  # degenerate face (a sliver)
            continue
        # face.equations: a.x + b <= 0 inside; distance of the foot point to each edge.
        inside = -(face.equations[:, :2] @ foot + face.equations[:, 2])
        if inside.min() < margin_m or distance <= 0:
            continue
        solid_angle = face.volume / distance**2  # area / d^2 (face.volume is the 2-D area)
        rotation = _rotation_between(normal, np.array([0.0, 0.0, -1.0]))
        poses.append(RestPose(rotation, normal, float(solid_angle)))
    total = sum(p.probability for p in poses) or 1.0
    poses = [RestPose(p.rotation, p.normal_in_body, p.probability / total) for p in poses]
    return sorted(poses, key=lambda p: -p.probability)


@cache
def _rest_poses_of_asset(mesh: str) -> list[RestPose]:
    return rest_poses(*read_mesh(asset_path(mesh)))


def _convex_polygon(points_xy: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull

    hull = ConvexHull(points_xy)
    return points_xy[hull.vertices]


def footprints_overlap(a: np.ndarray, b: np.ndarray, clearance_m: float = 0.0) -> bool:
    """Whether two convex polygons (Kx2, either winding) come closer than ``clearance_m``.

    Separating-axis test: the polygons are apart if, along some edge normal of either, their
    projections leave a gap of at least ``clearance_m``.
    """
    for polygon in (a, b):
        edges = np.roll(polygon, -1, axis=0) - polygon
        normals = np.c_[edges[:, 1], -edges[:, 0]]
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-15
        pa, pb = a @ normals.T, b @ normals.T
        gap = np.maximum(pb.min(axis=0) - pa.max(axis=0), pa.min(axis=0) - pb.max(axis=0))
        if np.any(gap >= clearance_m):
            return False
    return True


@dataclass(eq=False)
class Body:
    """A rigid body of the twin with its mesh in its own frame and its current pose."""

    name: str
    vertices: np.ndarray
    triangles: np.ndarray
    world_from_body: np.ndarray
    colour_rgb: tuple[float, float, float]
    mesh: str = ""  # asset path; "" for a box of ``box_size_m``
    box_size_m: np.ndarray | None = None
    static: bool = False

    @cached_property
    def hull_vertices(self) -> np.ndarray:
        from scipy.spatial import ConvexHull

        return self.vertices[ConvexHull(self.vertices).vertices]

    @cached_property
    def rest_poses(self) -> list[RestPose]:
        if self.mesh:
            return _rest_poses_of_asset(self.mesh)
        return rest_poses(self.vertices, self.triangles)

    @cached_property
    def surface_points(self) -> np.ndarray:
        """A fixed, area-weighted sample of the body's surface (body frame), for contacts."""
        rng = np.random.default_rng(int(hashlib.sha1(self.name.encode()).hexdigest()[:8], 16))
        a, b, c = (self.vertices[self.triangles[:, i]] for i in range(3))
        areas = np.linalg.norm(np.cross(b - a, c - a), axis=1)
        count = 6000
        pick = rng.choice(len(areas), size=count, p=areas / areas.sum())
        r1, r2 = rng.random(count), rng.random(count)
        s = np.sqrt(r1)
        return (1 - s)[:, None] * a[pick] + (s * (1 - r2))[:, None] * b[pick] + (s * r2)[:, None] * c[pick]

    def vertices_in_world(self) -> np.ndarray:
        return self.vertices @ self.world_from_body[:3, :3].T + self.world_from_body[:3, 3]

    def footprint(self, world_from_body: np.ndarray | None = None) -> np.ndarray:
        """Convex outline of the body seen from above (world xy)."""
        pose = self.world_from_body if world_from_body is None else world_from_body
        return _convex_polygon((self.hull_vertices @ pose[:3, :3].T + pose[:3, 3])[:, :2])

    def to_message(self) -> BodyMessage:
        return BodyMessage(
            name=self.name,
            mesh=self.mesh,
            box_size_m=self.box_size_m,
            world_from_body=self.world_from_body.copy(),
            colour_rgb=self.colour_rgb,
            static=self.static,
        )

    @classmethod
    def from_message(cls, message: BodyMessage) -> Body:
        if message.mesh:
            vertices, triangles = read_mesh(asset_path(message.mesh))
        else:
            vertices, triangles = box_mesh(message.box_size_m)
        return cls(
            message.name,
            vertices,
            triangles,
            np.array(message.world_from_body, dtype=float),
            tuple(message.colour_rgb),  # type: ignore[arg-type]
            message.mesh,
            None if message.box_size_m is None else np.array(message.box_size_m),
            message.static,
        )


@dataclass(eq=False)
class CellWorld:
    """All bodies of the cell, where the robot is mounted, and what the gripper holds."""

    bodies: list[Body]
    world_from_base: np.ndarray
    layout: CellLayout = field(default_factory=CellLayout)
    holding: str | None = None
    tcp_from_held: np.ndarray | None = None
    version: int = 0

    def body(self, name: str) -> Body:
        for body in self.bodies:
            if body.name == name:
                return body
        raise KeyError(f"no body {name!r} in the world")

    @property
    def objects(self) -> list[Body]:
        """The movable bodies."""
        return [b for b in self.bodies if not b.static]

    @property
    def static_bodies(self) -> list[Body]:
        return [b for b in self.bodies if b.static]

    def update_held(self, world_from_tcp: np.ndarray) -> None:
        """Move the held body with the gripper."""
        if self.holding is not None and self.tcp_from_held is not None:
            self.body(self.holding).world_from_body = world_from_tcp @ self.tcp_from_held

    def attach(self, name: str, world_from_tcp: np.ndarray, *, world_from_body: np.ndarray | None = None) -> None:
        """The gripper holds ``name`` (optionally after moving it to ``world_from_body``)."""
        body = self.body(name)
        if body.static:
            raise ValueError(f"{name} is static and cannot be grasped")
        if world_from_body is not None:
            body.world_from_body = world_from_body
        self.holding = name
        self.tcp_from_held = np.linalg.inv(world_from_tcp) @ body.world_from_body
        self.version += 1

    def release(self) -> str | None:
        """Let go of the held body; it falls onto the surface below and settles."""
        name, self.holding, self.tcp_from_held = self.holding, None, None
        if name is not None:
            self.settle(self.body(name))
            self.version += 1
        return name

    def settle(self, body: Body) -> None:
        """Drop ``body`` straight down and lay it on its stable face nearest to its attitude."""
        rotation = body.world_from_body[:3, :3]
        down = np.array([0.0, 0.0, -1.0])
        best = max(body.rest_poses, key=lambda p: float(np.dot(rotation @ p.normal_in_body, down)))
        turned = _rotation_between(rotation @ best.normal_in_body, down) @ rotation
        com = body.world_from_body[:3, 3]
        pose = _pose(turned, com)
        hull = body.hull_vertices @ turned.T + com
        lowest = hull[:, 2].min()
        support = self._support_height(body, _convex_polygon(hull[:, :2]), start_z=lowest + 1e-3)
        pose[2, 3] += support - lowest
        body.world_from_body = pose

    def _support_height(self, body: Body, footprint: np.ndarray, *, start_z: float) -> float:
        """Highest surface below ``start_z`` under a footprint (rays cast straight down)."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        for other in self.bodies:
            if other is not body:
                scene.add_triangles(
                    other.vertices_in_world().astype(np.float32), other.triangles.astype(np.uint32)
                )
        centre = footprint.mean(axis=0)
        samples = [footprint, centre[None]]
        for t in (0.33, 0.66, 0.95):
            samples.append(centre + t * (footprint - centre))
        xy = np.concatenate(samples)
        rays = np.zeros((len(xy), 6), dtype=np.float32)
        rays[:, :2], rays[:, 2], rays[:, 5] = xy, start_z, -1.0
        hits = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hits = hits[np.isfinite(hits)]
        return float(start_z - hits.min()) if len(hits) else 0.0

    def to_message(self, stamp_nanos: int) -> WorldMessage:
        return WorldMessage(
            stamp_nanos=stamp_nanos,
            version=self.version,
            bodies=[b.to_message() for b in self.bodies],
            world_from_base=self.world_from_base.copy(),
            holding=self.holding,
            tcp_from_held=None if self.tcp_from_held is None else self.tcp_from_held.copy(),
        )

    @classmethod
    def from_message(cls, message: WorldMessage) -> CellWorld:
        return cls(
            [Body.from_message(b) for b in message.bodies],
            np.array(message.world_from_base, dtype=float),
            holding=message.holding,
            tcp_from_held=None if message.tcp_from_held is None else np.array(message.tcp_from_held),
            version=message.version,
        )


def _static_bodies(layout: CellLayout) -> list[Body]:
    sx, sy, sz = layout.size_m
    w = layout.wall_thickness_m
    tx, ty = layout.table_size_m
    th, tt, leg = layout.table_height_m, layout.table_thickness_m, layout.leg_size_m
    boxes: list[tuple[str, tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]] = [
        ("floor", (sx + 2 * w, sy + 2 * w, w), (0, 0, -w / 2), (0.36, 0.37, 0.40)),
        ("ceiling", (sx + 2 * w, sy + 2 * w, w), (0, 0, sz + w / 2), (0.88, 0.88, 0.88)),
        ("wall_x_min", (w, sy, sz), (-sx / 2 - w / 2, 0, sz / 2), (0.80, 0.82, 0.84)),
        ("wall_x_max", (w, sy, sz), (sx / 2 + w / 2, 0, sz / 2), (0.80, 0.82, 0.84)),
        ("wall_y_min", (sx + 2 * w, w, sz), (0, -sy / 2 - w / 2, sz / 2), (0.74, 0.77, 0.80)),
        ("wall_y_max", (sx + 2 * w, w, sz), (0, sy / 2 + w / 2, sz / 2), (0.74, 0.77, 0.80)),
        ("table_top", (tx, ty, tt), (0, 0, th - tt / 2), (0.72, 0.66, 0.56)),
    ]
    leg_height = th - tt
    for i, (lx, ly) in enumerate([(-1, -1), (-1, 1), (1, -1), (1, 1)]):
        centre = (lx * (tx / 2 - leg), ly * (ty / 2 - leg), leg_height / 2)
        boxes.append((f"table_leg_{i}", (leg, leg, leg_height), centre, (0.30, 0.30, 0.32)))
    bodies = []
    for name, size, centre, colour in boxes:
        vertices, triangles = box_mesh(size)
        bodies.append(
            Body(name, vertices, triangles, _pose(None, centre), colour, "", np.array(size, float), True)
        )
    return bodies


def _object_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    """Similar, muted greys with a slight tint, like the paper's nuclear-waste parts."""
    grey = rng.uniform(0.45, 0.65)
    tint = rng.normal(0.0, 0.04, 3)
    return tuple(float(np.clip(grey + t, 0.0, 1.0)) for t in tint)  # type: ignore[return-value]


def build_world(
    *,
    seed: int = 0,
    object_count: int = 5,
    object_names: list[str] | None = None,
    layout: CellLayout | None = None,
    max_tries: int = 400,
    meshes: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None,
) -> CellWorld:
    """The cell with ``object_count`` objects placed on the table by ``seed``.

    Objects are drawn from the shipped catalogue (without repeats while it lasts), each laid in a
    stable pose drawn by its probability, turned by a random yaw and put where its footprint
    keeps ``clearance_m`` from every other one. Raises ValueError if they do not fit.
    ``meshes`` (name -> vertices, triangles) replaces the catalogue with parts that are not
    shipped (the detection bench's unseen ones); their bodies have no asset path.
    """
    layout = layout or CellLayout()
    rng = np.random.default_rng(seed)
    catalogue = object_catalogue() if meshes is None else dict.fromkeys(meshes, "")
    names = list(object_names or catalogue)
    unknown = [n for n in names if n not in catalogue]
    if unknown:
        raise ValueError(f"unknown object meshes {unknown}; available: {sorted(catalogue)}")
    order: list[str] = []
    while len(order) < object_count:
        order.extend(rng.permutation(names).tolist())
    bodies = _static_bodies(layout)
    world_from_base = _pose(np.diag([1.0, -1.0, -1.0]), (0.0, 0.0, layout.size_m[2]))
    footprints: list[np.ndarray] = []
    tx, ty = layout.table_size_m
    for index, mesh_name in enumerate(order[:object_count]):
        vertices, triangles = read_mesh(asset_path(catalogue[mesh_name])) if meshes is None else meshes[mesh_name]
        body = Body(
            f"{mesh_name}_{index}", vertices, triangles, np.eye(4), _object_colour(rng), catalogue[mesh_name]
        )
        poses = body.rest_poses
        for _ in range(max_tries):
            rest = poses[rng.choice(len(poses), p=[p.probability for p in poses])]
            rotation = rotation_z(rng.uniform(-np.pi, np.pi)) @ rest.rotation
            radius = layout.placement_radius_m * np.sqrt(rng.random())
            angle = rng.uniform(-np.pi, np.pi)
            xy = radius * np.array([np.cos(angle), np.sin(angle)])
            hull = body.hull_vertices @ rotation.T
            position = np.array([xy[0], xy[1], layout.table_height_m - hull[:, 2].min()])
            pose = _pose(rotation, position)
            footprint = body.footprint(pose)
            inner = np.array([tx / 2, ty / 2]) - layout.placement_margin_m
            if np.any(np.abs(footprint) > inner):
                continue
            if any(footprints_overlap(footprint, other, layout.clearance_m) for other in footprints):
                continue
            body.world_from_body = pose
            footprints.append(footprint)
            bodies.append(body)
            break
        else:
            raise ValueError(f"could not place {object_count} objects without overlap (seed {seed})")
    return CellWorld(bodies, world_from_base, layout)
