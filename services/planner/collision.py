"""Collision checking with coal (through Pinocchio): the arm and gripper against themselves and the cell.

What the planner knows of the cell (:class:`CellModel`, world frame):

- static boxes: floor, ceiling, walls, the table top and its legs (from the twin's ``sim/world``
  or the default :class:`~telepick.robot.world.CellLayout`);
- the fused cloud, cropped to the space above the table, as a coal ``OcTree`` of
  ``octree_resolution_m`` voxels (points on the table's surface are the table box's business);
- convex obstacles the planner adds itself (an object it has just placed, before the next scan);
- regions whose cloud points are ignored (the object being grasped, the place it was taken from).

The robot's links are the convex hulls of the URDF's collision meshes (GJK on hulls is an order
of magnitude faster than mesh BVHs, and the hulls are slightly conservative). A held object is
its template's convex hull attached to the flange. Self-collision pairs are the links two or more
joints apart, less the pairs that touch in nearly every configuration (mesh overlap at joints).

:meth:`CollisionChecker.is_valid` is one Pinocchio call (FK, placements, every pair in C++), which
is what an OMPL validity checker calls thousands of times; :meth:`CollisionChecker.collisions`
names the pairs in contact, for error messages.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cache

import numpy as np

from telepick.robot.kinematics import RobotModel
from telepick.robot.world import CellLayout

__all__ = ["CellModel", "CollisionChecker", "OrientedBox", "StaticBox", "convex_geometry", "default_boxes"]


@dataclass(frozen=True)
class StaticBox:
    """A box of the cell: name, full size (m) and pose."""

    name: str
    size_m: np.ndarray
    world_from_box: np.ndarray


@dataclass(frozen=True)
class OrientedBox:
    """A region of space: ``half_size_m`` around the origin of ``world_from_box``."""

    world_from_box: np.ndarray
    half_size_m: np.ndarray

    def contains(self, points_in_world: np.ndarray) -> np.ndarray:
        local = (points_in_world - self.world_from_box[:3, 3]) @ self.world_from_box[:3, :3]
        return np.all(np.abs(local) <= self.half_size_m, axis=1)


@dataclass(frozen=True)
class ConvexObstacle:
    """A convex body the planner put into its model (e.g. an object it placed)."""

    name: str
    vertices_in_body: np.ndarray
    world_from_body: np.ndarray


def default_boxes(layout: CellLayout | None = None) -> list[StaticBox]:
    """The static boxes of the twin's cell (floor, ceiling, walls, table), as its world builds them."""
    from telepick.robot.world import build_world

    world = build_world(seed=0, object_count=0, layout=layout)
    return [StaticBox(b.name, np.asarray(b.box_size_m, dtype=float), b.world_from_body.copy()) for b in world.static_bodies]


@dataclass
class CellModel:
    """The planner's model of the cell, in the world frame (see the module doc)."""

    world_from_base: np.ndarray
    boxes: list[StaticBox]
    cloud_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    obstacles: list[ConvexObstacle] = field(default_factory=list)
    ignored: list[OrientedBox] = field(default_factory=list)
    crop_height_m: float = 0.35  # cloud points kept up to this far above the table top
    surface_band_m: float = 0.008  # points this close above the table top are the table

    @property
    def table(self) -> StaticBox | None:
        for box in self.boxes:
            if box.name == "table_top":
                return box
        return None

    @property
    def table_height_m(self) -> float:
        table = self.table
        return 0.0 if table is None else float(table.world_from_box[2, 3] + table.size_m[2] / 2)

    def obstacle_points(self) -> np.ndarray:
        """The cloud points that are obstacles: above the table surface, inside the crop, not ignored."""
        points = np.asarray(self.cloud_points, dtype=float).reshape(-1, 3)
        if not len(points):
            return points
        table = self.table
        keep = np.isfinite(points).all(axis=1)
        if table is not None:
            top = self.table_height_m
            half = table.size_m[:2] / 2 + 0.05
            centre = table.world_from_box[:2, 3]
            keep &= np.all(np.abs(points[:, :2] - centre) <= half, axis=1)
            keep &= (points[:, 2] > top + self.surface_band_m) & (points[:, 2] < top + self.crop_height_m)
        for region in self.ignored:
            keep &= ~region.contains(points)
        return points[keep]

    def surface_height(self, xy: np.ndarray, radius_m: float) -> float:
        """Height of the highest surface under a disc at ``xy``: the table or cloud points on it."""
        points = self.obstacle_points()
        height = self.table_height_m
        if len(points):
            near = np.linalg.norm(points[:, :2] - np.asarray(xy)[None], axis=1) <= radius_m
            if near.any():
                height = max(height, float(points[near, 2].max()))
        for obstacle in self.obstacles:
            world = obstacle.vertices_in_body @ obstacle.world_from_body[:3, :3].T + obstacle.world_from_body[:3, 3]
            if np.min(np.linalg.norm(world[:, :2] - np.asarray(xy)[None], axis=1)) <= radius_m:
                height = max(height, float(world[:, 2].max()))
        return height


_CONVEX_CACHE: dict[tuple[tuple[int, ...], bytes], object] = {}


def convex_geometry(vertices: np.ndarray) -> object:
    """A ``coal.Convex`` of the convex hull of ``vertices`` (cached: obstacles come back on rebuilds)."""
    vertices = np.ascontiguousarray(vertices, dtype=float)
    key = (vertices.shape, vertices.tobytes())
    shape = _CONVEX_CACHE.get(key)
    if shape is None:
        if len(_CONVEX_CACHE) >= 64:
            _CONVEX_CACHE.pop(next(iter(_CONVEX_CACHE)))
        shape = _CONVEX_CACHE[key] = _convex_geometry(vertices)
    return shape


def _convex_geometry(vertices: np.ndarray) -> object:
    import coal
    from scipy.spatial import ConvexHull

    hull = ConvexHull(vertices)
    points = vertices[hull.vertices]
    hull = ConvexHull(points)
    bvh = coal.BVHModelOBBRSS()
    bvh.beginModel(len(hull.simplices), len(points))
    bvh.addVertices(points)
    bvh.addTriangles(hull.simplices.astype(np.int64))
    bvh.endModel()
    bvh.buildConvexRepresentation(False)
    return bvh.convex


@cache
def _robot_hulls() -> tuple[list[str], list[int], list[np.ndarray], list[np.ndarray]]:
    """Names, parent joints, placements and hull vertices of the robot's collision bodies."""
    from scipy.spatial import ConvexHull

    model = RobotModel()
    names, joints, placements, hulls = [], [], [], []
    for obj, link in zip(model.geometry.geometryObjects, model.link_geometries, strict=True):
        names.append(obj.name)
        joints.append(int(obj.parentJoint))
        placements.append(obj.placement.homogeneous.copy())
        hulls.append(link.vertices[ConvexHull(link.vertices).vertices])
    return names, joints, placements, hulls


def _chain_level(joint: int) -> int:
    """Position along the kinematic chain: arm joints 0-6, every gripper part 7."""
    return joint if joint <= 6 else 7


class CollisionChecker:
    """Is a configuration free? Arm + gripper (+ held object) vs themselves and a :class:`CellModel`.

    The gripper opening is fixed per checker state (:meth:`set_gripper_width`); a motion is
    planned with the fingers as they are during it. ``margin_m`` is the clearance kept from the
    cell; ``self_margin_m`` between the robot's own links.
    """

    def __init__(
        self,
        model: RobotModel,
        cell: CellModel,
        *,
        margin_m: float = 0.01,
        contact_margin_m: float = 0.003,
        self_margin_m: float = 0.002,
        octree_resolution_m: float = 0.01,
        gripper_width_m: float = 0.085,
    ) -> None:
        import pinocchio as pin

        self._pin = pin
        self.model = model
        self.cell = cell
        self.margin_m = margin_m
        self.contact_margin_m = contact_margin_m
        self.mode = "free"
        self.self_margin_m = self_margin_m
        self.octree_resolution_m = octree_resolution_m
        self.gripper_width_m = gripper_width_m
        self._held: tuple[np.ndarray, np.ndarray] | None = None  # hull in object, tcp_from_object
        self._holding = False
        self._held_id: int | None = None
        self._robot_geometries = [convex_geometry(h) for h in _robot_hulls()[3]]
        self._arm_index = [model.model.joints[model.model.getJointId(n)].idx_q for n in _arm_joint_names()]
        self.checks = 0
        self.rebuild()

    # -- state -----------------------------------------------------------------------------
    def set_gripper_width(self, width_m: float) -> None:
        """The fingers' opening during the next checks."""
        self.gripper_width_m = float(width_m)
        self._q_template = self.model.full_q(np.zeros(6), self.model.gripper_angle(self.gripper_width_m))

    def attach(self, vertices_in_object: np.ndarray, tcp_from_object: np.ndarray) -> None:
        """Hold an object (its hull) at ``tcp_from_object`` from now on.

        The same shape attached again (another grasp of it) only moves it: no rebuild.
        """
        vertices = np.asarray(vertices_in_object, dtype=float)
        tcp_from_object = np.asarray(tcp_from_object, dtype=float)
        same = self._held is not None and self._held[0].shape == vertices.shape and np.array_equal(self._held[0], vertices)
        self._held = (vertices, tcp_from_object)
        self._holding = True
        if same and self._held_id is not None:
            self.geometry.geometryObjects[self._held_id].placement = self._pin.SE3(self._held_placement(tcp_from_object))
            self.set_mode(self.mode)
        else:
            self.rebuild()

    def detach(self) -> None:
        """Hold nothing (the held shape stays in the model, its pairs off)."""
        if self._holding:
            self._holding = False
            self.set_mode(self.mode)

    @property
    def holding(self) -> bool:
        return self._holding

    def _held_placement(self, tcp_from_object: np.ndarray) -> np.ndarray:
        tool0 = self.model.model.getFrameId("tool0")
        joint6_from_tool0 = self.model.model.frames[tool0].placement.homogeneous
        return joint6_from_tool0 @ self.model.tool0_from_tcp @ tcp_from_object

    def rebuild(self) -> None:
        """Rebuild the geometry model after the cell model or the held object changed."""
        import coal

        pin = self._pin
        names, joints, placements, _ = _robot_hulls()
        geometry = pin.GeometryModel()
        robot_ids = []
        for name, joint, placement, shape in zip(names, joints, placements, self._robot_geometries, strict=True):
            frame = self.model.geometry.geometryObjects[len(robot_ids)].parentFrame
            robot_ids.append(geometry.addGeometryObject(pin.GeometryObject(name, joint, frame, pin.SE3(placement), shape)))
        held_id = None
        if self._held is not None:
            vertices, tcp_from_object = self._held
            tool0 = self.model.model.getFrameId("tool0")
            placement = self._held_placement(tcp_from_object)
            held_id = geometry.addGeometryObject(
                pin.GeometryObject("held_object", 6, tool0, pin.SE3(placement), convex_geometry(vertices))
            )
        base_from_world = np.linalg.inv(self.cell.world_from_base)
        env_ids = []
        for box in self.cell.boxes:
            placement = base_from_world @ box.world_from_box
            shape = coal.Box(*np.asarray(box.size_m, dtype=float))
            env_ids.append(geometry.addGeometryObject(pin.GeometryObject(box.name, 0, 0, pin.SE3(placement), shape)))
        points = self.cell.obstacle_points()
        if len(points):
            octree = coal.makeOctree(np.ascontiguousarray(points, dtype=float), self.octree_resolution_m)
            env_ids.append(geometry.addGeometryObject(pin.GeometryObject("cell_cloud", 0, 0, pin.SE3(base_from_world), octree)))
        for obstacle in self.cell.obstacles:
            placement = base_from_world @ obstacle.world_from_body
            shape = convex_geometry(obstacle.vertices_in_body)
            env_ids.append(geometry.addGeometryObject(pin.GeometryObject(obstacle.name, 0, 0, pin.SE3(placement), shape)))
        pairs: list[tuple[int, int, float]] = []
        for a, b in _self_pairs():
            pairs.append((robot_ids[a], robot_ids[b], self.self_margin_m))
        gripper_ids = {robot_ids[i] for i, j in enumerate(joints) if _chain_level(j) >= 6}
        movers = robot_ids + ([held_id] if held_id is not None else [])
        for mover in movers:
            for env in env_ids:
                name = geometry.geometryObjects[env].name
                if name == "ceiling" and mover in robot_ids[:2]:
                    continue  # the base is bolted to the ceiling
                pairs.append((mover, env, self.margin_m))
        if held_id is not None:
            for index, robot_id in enumerate(robot_ids):
                if robot_id not in gripper_ids and _chain_level(joints[index]) <= 4:
                    pairs.append((held_id, robot_id, self.self_margin_m))
        for a, b, _ in pairs:
            geometry.addCollisionPair(pin.CollisionPair(a, b))
        self.geometry = geometry
        self._pair_names = [(geometry.geometryObjects[a].name, geometry.geometryObjects[b].name) for a, b, _ in pairs]
        self._held_id = held_id
        self._involves_held = [held_id is not None and held_id in (a, b) for a, b, _ in pairs]
        env_set = set(env_ids)
        self._pair_kinds = [
            ("held_env" if a == held_id else "env") if b in env_set else "self" for a, b, _ in pairs
        ]
        self._base_margins = [margin for _, _, margin in pairs]
        self._states: dict[tuple[str, bool], tuple[object, object]] = {}
        self.set_gripper_width(self.gripper_width_m)
        self.set_mode(self.mode)

    def set_mode(self, mode: str) -> None:
        """``free``: every pair with its margins (transit); ``contact``: near the object being handled.

        In contact mode the cell margin shrinks to ``contact_margin_m``, the held object is not
        checked against the cell (it rests on the table as the lift starts and the descent ends)
        and obstacles named ``target`` (the object about to be grasped) are ignored.

        Cheap to call often: each (mode, holding) state has its own ``GeometryData`` and broad
        phase on the one geometry model, set up on first use after a rebuild; switching picks one.
        """
        if mode not in ("free", "contact"):
            raise ValueError(f"unknown collision mode {mode!r}")
        self.mode = mode
        key = (mode, self._holding)
        state = self._states.get(key)
        if state is None:
            state = self._states[key] = self._make_state(mode, self._holding)
        self.geometry_data, self._broad_phase = state

    def _make_state(self, mode: str, holding: bool) -> tuple[object, object]:
        """GeometryData with the pairs' activity and margins of one (mode, holding) state."""
        pin = self._pin
        data = pin.GeometryData(self.geometry)
        for index, (kind, (_, other)) in enumerate(zip(self._pair_kinds, self._pair_names, strict=True)):
            request = data.collisionRequests[index]
            request.security_margin = self._base_margins[index]
            active = True
            if kind == "env":
                request.security_margin = self.margin_m if mode == "free" else self.contact_margin_m
                active = not (mode == "contact" and other == "target")
            elif kind == "held_env":
                request.security_margin = self.margin_m
                active = mode == "free"
            if self._involves_held[index] and not holding:
                active = False
            if not active:
                data.deactivateCollisionPair(index)
        # AABB tree broad phase: only pairs whose (margin-inflated) boxes overlap reach GJK.
        broad_phase = pin.BroadPhaseManager_DynamicAABBTreeCollisionManager(self.model.model, self.geometry, data)
        return data, broad_phase

    # -- queries ---------------------------------------------------------------------------
    def _full_q(self, arm_q: Sequence[float]) -> np.ndarray:
        q = self._q_template.copy()
        q[self._arm_index] = arm_q
        return q

    def is_valid(self, arm_q: Sequence[float]) -> bool:
        """True if the configuration keeps its margins from the cell and from itself."""
        self.checks += 1
        pin = self._pin
        return not pin.computeCollisions(self.model.model, self.model.data, self._broad_phase, self._full_q(arm_q), True)

    def collisions(self, arm_q: Sequence[float]) -> list[tuple[str, str]]:
        """Every pair of bodies closer than its margin, by name."""
        pin = self._pin
        pin.computeCollisions(self.model.model, self.model.data, self.geometry, self.geometry_data, self._full_q(arm_q), False)
        active = self.geometry_data.activeCollisionPairs
        return [
            self._pair_names[i] for i, r in enumerate(self.geometry_data.collisionResults) if active[i] and r.isCollision()
        ]

    def path_valid(self, path: np.ndarray, *, resolution_rad: float = 0.02) -> int | None:
        """Index of the first invalid segment of a joint polyline (checked every ``resolution_rad``), or None."""
        path = np.asarray(path, dtype=float)
        if not self.is_valid(path[0]):
            return 0
        for index in range(len(path) - 1):
            a, b = path[index], path[index + 1]
            steps = max(int(np.ceil(np.abs(b - a).max() / resolution_rad)), 1)
            for s in range(1, steps + 1):
                if not self.is_valid(a + (b - a) * (s / steps)):
                    return index
        return None


def _arm_joint_names() -> list[str]:
    from telepick.robot.kinematics import JOINT_NAMES

    return list(JOINT_NAMES)


@cache
def _self_pairs() -> list[tuple[int, int]]:
    """Robot body pairs two or more joints apart that are not in contact in most configurations."""
    import pinocchio as pin

    names, joints, placements, hulls = _robot_hulls()
    model = RobotModel()
    geometry = pin.GeometryModel()
    for index, (name, joint, placement, hull) in enumerate(zip(names, joints, placements, hulls, strict=True)):
        frame = model.geometry.geometryObjects[index].parentFrame
        geometry.addGeometryObject(pin.GeometryObject(name, joint, frame, pin.SE3(placement), convex_geometry(hull)))
    candidates = [
        (a, b)
        for a in range(len(names))
        for b in range(a + 1, len(names))
        if abs(_chain_level(joints[a]) - _chain_level(joints[b])) >= 2
    ]
    for a, b in candidates:
        geometry.addCollisionPair(pin.CollisionPair(a, b))
    data = pin.GeometryData(geometry)
    rng = np.random.default_rng(0)
    hits = np.zeros(len(candidates))
    samples = 200
    for _ in range(samples):
        q = model.full_q(rng.uniform(-np.pi, np.pi, 6), rng.uniform(0, 0.8))
        pin.computeCollisions(model.model, model.data, geometry, data, q, False)
        hits += [r.isCollision() for r in data.collisionResults]
    return [pair for pair, count in zip(candidates, hits, strict=True) if count < 0.6 * samples]
