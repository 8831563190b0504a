"""Pick and place as a sequence of planned steps (no bus here: the service executes them).

Pick: **pre-grasp** (a free-space OMPL motion to a pose ``approach_distance_m`` behind the grasp)
-> **approach** (a straight TCP line onto the grasp) -> **close** -> **lift** (straight up).
Place: **transport** (OMPL, object attached) -> **place** (straight down onto the surface below
the target point) -> **open** -> **retreat** (straight back along the approach).

Every step is planned before the arm moves: a pick is only started if its approach and lift are
free too, a place only if its descent and retreat are.

A pick ranks before it builds: one vectorised closed-form IK call gives every arm posture at
every grasp's pre-grasp and grasp pose; a (grasp, posture) counts when both are within the limits
on one branch, and all are ordered by the grasp's score (antipodal quality, approach from above)
less the joint change from the arm to the pre-grasp. In that order each gets the cheap checks
first (one collision check at the grasp, two at the pre-grasp), then its approach and lift lines,
then the free-space motion; the first that passes everything is the plan. Each refusal has a
reason (no IK, fingers in collision at the grasp, approach blocked, ...); when all fail, the most
common reasons are what the error says.

Straight TCP lines are IK'd every ``line_step_m`` (the closed form, the solution nearest the
previous one), refused if a joint jumps, and checked in ``contact`` collision mode (small margin,
the object being handled not an obstacle); the free-space motions in ``free`` mode.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from telepick.robot.kinematics import GRIPPER_MAX_WIDTH_M, JointLimits, RobotModel

from .collision import CellModel, CollisionChecker, ConvexObstacle, OrientedBox
from .grasps import Grasp, rank_for_pick
from .ik import IkSolver
from .plan import PlanningError, plan_motion
from .timing import TimedPath, time_path

__all__ = ["HeldObject", "PickPlan", "PlacePlan", "SequenceError", "SequenceSettings", "Sequencer", "Step", "place_centre"]


class SequenceError(Exception):
    """A pick or place cannot be planned; ``reason`` says why, for the operator."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class SequenceSettings:
    """Distances, speeds and budgets of the pick and place sequence."""

    approach_distance_m: float = 0.10
    lift_distance_m: float = 0.10
    retreat_distance_m: float = 0.10
    place_drop_m: float = 0.003  # the object is let go this far above the surface
    line_step_m: float = 0.005
    max_joint_step_rad: float = 0.15  # per line step: more is a branch flip
    grasp_candidates: int = 2000  # (grasp, arm posture) candidates collision-checked at most
    line_candidates: int = 200  # of those, approach and lift lines built at most
    transit_candidates: int = 6  # of those, free-space motions planned at most
    max_branch_jump_rad: float = 1.0  # pre-grasp and grasp on one posture: no joint differs more
    preshape_clearance_m: float = 0.02  # the fingers open this much wider than the grasp to come in
    # Fused clouds smear an object's top edges outwards: cloud points no higher than its top
    # and within this much of its footprint are taken as the object's own (not obstacles).
    halo_m: float = 0.025
    closeness_weight: float = 2.0  # rank: grasp score - weight * max joint change to the pre-grasp
    planner: str = "rrtconnect"
    plan_time_s: float = 1.0
    simplify_time_s: float = 0.02
    resolution_rad: float = 0.02
    velocity_fraction: float = 0.6
    acceleration_rad_s2: float = 8.0
    line_velocity_fraction: float = 0.25
    line_acceleration_rad_s2: float = 4.0
    margin_m: float = 0.01
    contact_margin_m: float = 0.003
    octree_resolution_m: float = 0.01
    place_yaws_deg: tuple[float, ...] = (0.0, 90.0, -90.0, 180.0, 45.0, -45.0, 135.0, -135.0)


@dataclass(frozen=True)
class Step:
    """One thing the robot does: a motion (``path``) or a gripper command (``gripper_width_m``)."""

    name: str
    path: TimedPath | None = None
    gripper_width_m: float | None = None
    compute_time_s: float = 0.0

    @property
    def duration_s(self) -> float:
        return 0.0 if self.path is None else self.path.duration_s


def place_centre(points: np.ndarray, vertices: np.ndarray | None = None) -> np.ndarray:
    """The point of a part that a place sets on its target, in the part's frame: the centre of
    its bounding box (of ``vertices``, else of its surface ``points``), moved onto the axes of
    the part's near-symmetric turns (for each turn in order: halfway to its image).

    Why: a part that is symmetric but for a small feature may be detected turned about that
    near-symmetry (the two poses explain a scan almost equally well). Such a turn about an axis
    off the box's centre moves that centre (by 8 mm for T-LESS part 25), but not the points on
    its axis, so a place of a point on the axis lands within a few millimetres of the target
    whichever of the twins was detected. A part without near-symmetries (or with true ones
    about its centre) keeps its box's centre.
    """
    from scipy.spatial import cKDTree

    from telepick.detector.config import DetectionConfig
    from telepick.detector.detector import near_symmetries

    points = np.asarray(points, dtype=float)
    shape = points if vertices is None else np.asarray(vertices, dtype=float)
    centre = (shape.min(axis=0) + shape.max(axis=0)) / 2
    config = DetectionConfig()  # the turns the detector itself tries as alternatives
    turns = near_symmetries(points, cKDTree(points), config.alternative_factor, config.max_alternatives)
    for turn in turns:  # halfway to its image: onto the half turn's axis (near it for others)
        centre = (centre + turn[:3, :3] @ centre + turn[:3, 3]) / 2
    return centre


@dataclass(frozen=True)
class HeldObject:
    """What the planner believes it holds: its shape and where it sits in the gripper.

    ``centre_in_object`` is the point a place sets on its target (:func:`place_centre`); None:
    the centre of the shape's bounding box.
    """

    instance_id: str
    vertices_in_object: np.ndarray
    tcp_from_object: np.ndarray
    world_from_object_at_pick: np.ndarray
    width_m: float
    centre_in_object: np.ndarray | None = None

    @property
    def centre(self) -> np.ndarray:
        if self.centre_in_object is not None:
            return np.asarray(self.centre_in_object, dtype=float)
        return (self.vertices_in_object.min(axis=0) + self.vertices_in_object.max(axis=0)) / 2


@dataclass(frozen=True)
class PickPlan:
    steps: list[Step]
    world_from_tcp: np.ndarray
    held: HeldObject
    compute_time_s: float


@dataclass(frozen=True)
class PlacePlan:
    steps: list[Step]
    world_from_object: np.ndarray  # where the object will be let go
    compute_time_s: float


@dataclass(frozen=True)
class _Ranked:
    """A grasp in one arm posture, before its lines are built."""

    score: float
    grasp: Grasp
    world_from_tcp: np.ndarray
    pre: np.ndarray  # world_from_tcp of the pre-grasp
    q_pre: np.ndarray
    q_grasp: np.ndarray


@dataclass
class _Candidate:
    score: float
    world_from_tcp: np.ndarray
    grasp: Grasp
    q_grasp: np.ndarray
    approach: np.ndarray  # joint path pre-grasp -> grasp
    lift: np.ndarray  # grasp -> lifted
    open_width_m: float  # the fingers' opening during the approach


def _translated(pose: np.ndarray, offset_in_world: np.ndarray) -> np.ndarray:
    out = pose.copy()
    out[:3, 3] += offset_in_world
    return out


def _rotation_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Sequencer:
    """Plans picks and places on a :class:`CellModel` for the UR5e + 2F-85."""

    model: RobotModel
    cell: CellModel
    limits: JointLimits
    settings: SequenceSettings = field(default_factory=SequenceSettings)

    def __post_init__(self) -> None:
        self.ik = IkSolver.for_tcp(self.model, self.limits)
        s = self.settings
        self.checker = CollisionChecker(
            self.model, self.cell, margin_m=s.margin_m, contact_margin_m=s.contact_margin_m,
            octree_resolution_m=s.octree_resolution_m,
        )  # fmt: skip
        self.base_from_world = np.linalg.inv(self.cell.world_from_base)

    def refresh(self) -> None:
        """Rebuild the collision model after the cell model changed."""
        self.base_from_world = np.linalg.inv(self.cell.world_from_base)
        self.checker.rebuild()

    # -- helpers ---------------------------------------------------------------------------
    def _ik_all(self, world_from_tcp: np.ndarray, near: np.ndarray) -> list[np.ndarray]:
        return self.ik.solve_all(self.base_from_world @ world_from_tcp, near=near)

    def line(self, q_start: np.ndarray, world_from_start: np.ndarray, world_from_end: np.ndarray) -> np.ndarray | None:
        """Joint path of a straight TCP line (position interpolated, orientation of the start).

        Every ``line_step_m`` the closed-form solution nearest the previous one (one vectorised
        IK call for the whole line); None if a pose is out of reach or a joint would jump.
        """
        distance = float(np.linalg.norm(world_from_end[:3, 3] - world_from_start[:3, 3]))
        steps = max(int(np.ceil(distance / self.settings.line_step_m)), 1)
        fractions = np.arange(1, steps + 1) / steps
        poses = np.repeat(world_from_start[None], steps, axis=0)
        poses[:, :3, 3] = world_from_start[:3, 3] + fractions[:, None] * (world_from_end[:3, 3] - world_from_start[:3, 3])
        return self.ik.solve_line(q_start, self.base_from_world @ poses, max_step_rad=self.settings.max_joint_step_rad)

    def _line_valid(self, path: np.ndarray) -> bool:
        return self.checker.path_valid(path, resolution_rad=self.settings.resolution_rad) is None

    def _transit(self, start: np.ndarray, goal: np.ndarray) -> np.ndarray:
        s = self.settings
        result = plan_motion(
            self.checker, start, goal, limits=self.limits, planner=s.planner, time_budget_s=s.plan_time_s,
            simplify_budget_s=s.simplify_time_s, resolution_rad=s.resolution_rad,
        )  # fmt: skip
        return result.path

    def _time(self, path: np.ndarray, *, line: bool) -> TimedPath:
        s = self.settings
        if line:
            return time_path(path, self.limits, velocity_fraction=s.line_velocity_fraction, acceleration_rad_s2=s.line_acceleration_rad_s2)
        return time_path(path, self.limits, velocity_fraction=s.velocity_fraction, acceleration_rad_s2=s.acceleration_rad_s2)

    # -- pick ------------------------------------------------------------------------------
    def plan_pick(
        self,
        q_now: np.ndarray,
        *,
        instance_id: str,
        world_from_object: np.ndarray,
        grasps: list[Grasp],
        vertices_in_object: np.ndarray,
        centre_in_object: np.ndarray | None = None,
    ) -> PickPlan:
        """Plan pre-grasp, approach, close and lift for an object at ``world_from_object``
        (``centre_in_object``: what a place will set on its target, see :class:`HeldObject`)."""
        started = time.perf_counter()
        s = self.settings
        q_now = np.asarray(q_now, dtype=float)
        checker = self.checker
        checker.detach()
        checker.set_gripper_width(GRIPPER_MAX_WIDTH_M)
        checker.set_mode("free")
        if not checker.is_valid(q_now):
            pairs = ", ".join(f"{a} / {b}" for a, b in checker.collisions(q_now)[:3])
            raise SequenceError(f"the arm's current configuration is in collision with the cell model ({pairs})")
        # The object's own cloud points are not an obstacle (the fingers go around it); its hull
        # is, except while approaching and lifting.
        region = _object_region(vertices_in_object, world_from_object)
        halo = _object_halo(vertices_in_object, world_from_object, s.halo_m)
        saved_ignored, saved_obstacles = list(self.cell.ignored), list(self.cell.obstacles)
        self.cell.ignored.extend([region, halo])
        self.cell.obstacles = [o for o in self.cell.obstacles if o.name != instance_id]
        self.cell.obstacles.append(ConvexObstacle("target", np.asarray(vertices_in_object), world_from_object))
        checker.rebuild()
        planned = False
        try:
            ranked = rank_for_pick(grasps, world_from_object)
            if not ranked:
                raise SequenceError(f"{instance_id}: no grasp of its template approaches from above in this pose")
            reasons: Counter[str] = Counter()
            candidates = self._rank_candidates(q_now, ranked, reasons)
            lines = transits = 0
            errors: list[str] = []
            for candidate in candidates[: s.grasp_candidates]:
                if lines >= s.line_candidates or transits >= s.transit_candidates:
                    break
                feasible = self._check_candidate(candidate, vertices_in_object, world_from_object, reasons)
                if feasible == "lines":
                    lines += 1
                if not isinstance(feasible, _Candidate):
                    continue
                lines += 1
                transits += 1
                checker.detach()
                checker.set_gripper_width(GRIPPER_MAX_WIDTH_M)  # the fingers are open until pre-shaped
                checker.set_mode("free")
                plan_start = time.perf_counter()
                try:
                    transit = self._transit(q_now, feasible.approach[0])
                except PlanningError as error:
                    errors.append(error.reason)
                    reasons["no collision-free motion to the pre-grasp"] += 1
                    continue
                transit_time = time.perf_counter() - plan_start
                tcp_from_object = np.linalg.inv(feasible.world_from_tcp) @ world_from_object
                held = HeldObject(
                    instance_id, np.asarray(vertices_in_object), tcp_from_object, world_from_object,
                    feasible.grasp.width_m, centre_in_object,
                )  # fmt: skip
                steps = [
                    Step("pre-grasp", self._time(transit, line=False), compute_time_s=transit_time),
                    Step("pre-shape", gripper_width_m=feasible.open_width_m),
                    Step("approach", self._time(feasible.approach, line=True)),
                    Step("close", gripper_width_m=0.0),
                    Step("lift", self._time(feasible.lift, line=True)),
                ]
                planned = True
                return PickPlan(steps, feasible.world_from_tcp, held, time.perf_counter() - started)
            why = "; ".join(f"{reason} ({count})" for reason, count in reasons.most_common(3)) or "no candidate"
            if errors:
                why += f"; last motion planning error: {errors[-1]}"
            raise SequenceError(f"{instance_id}: none of {len(ranked)} grasps is feasible: {why}")
        finally:
            # After a pick the object's old place stays empty; after a failure all is as before.
            self.cell.ignored = saved_ignored + ([region, halo] if planned else [])
            self.cell.obstacles = [o for o in saved_obstacles if not (planned and o.name == instance_id)]
            checker.rebuild()
            checker.detach()
            checker.set_mode("free")

    def _rank_candidates(
        self, q_now: np.ndarray, ranked: list[tuple[float, Grasp, np.ndarray]], reasons: Counter[str]
    ) -> list[_Ranked]:
        """Every (grasp, arm posture) with IK at its pre-grasp and grasp, best first.

        One vectorised IK call for all pre-grasp poses and one for all grasp poses; a posture
        counts when both are within the limits and on the same branch (no joint jumps between
        them). Rank: the grasp's score (antipodal quality, approach from above) less
        ``closeness_weight`` times the largest joint change from the arm to the pre-grasp.
        """
        s = self.settings
        world_from_tcp = np.array([item[2] for item in ranked])
        pre = world_from_tcp.copy()
        pre[:, :3, 3] -= world_from_tcp[:, :3, 2] * s.approach_distance_m
        q_pre, ok_pre = self.ik.solve_batch(self.base_from_world @ pre, near=q_now)
        q_grasp, ok_grasp = self.ik.solve_batch(self.base_from_world @ world_from_tcp, near=q_pre)
        same_branch = np.abs(q_grasp - q_pre).max(axis=2) <= s.max_branch_jump_rad
        ok = ok_pre & ok_grasp & same_branch
        unreachable = ~ok_pre.any(axis=1)
        reasons["pre-grasp out of reach"] += int(unreachable.sum())
        reasons["grasp out of reach"] += int((~unreachable & ~(ok_pre & ok_grasp).any(axis=1)).sum())
        scores = np.array([item[0] for item in ranked])
        distance = np.abs(q_pre - q_now).max(axis=2)
        cost = np.where(ok, -scores[:, None] + s.closeness_weight * distance, np.inf)
        order = np.argsort(cost, axis=None, kind="stable")
        out = []
        for flat in order[: int(np.isfinite(cost).sum())]:
            m, k = divmod(int(flat), 8)
            score, grasp, pose = ranked[m]
            out.append(_Ranked(score, grasp, pose, pre[m], q_pre[m, k], q_grasp[m, k]))
        return out

    def _check_candidate(
        self, c: _Ranked, vertices_in_object: np.ndarray, world_from_object: np.ndarray, reasons: Counter[str]
    ) -> _Candidate | str:
        """The candidate with its approach and lift lines, all collision-free; else a stage name.

        Cheap checks first (the grasp and pre-grasp configurations, one collision check each),
        then the lines: ``"cheap"`` means it failed before any line was built, ``"lines"`` after.
        """
        s = self.settings
        checker = self.checker
        stage = "cheap"
        for open_width in sorted({min(c.grasp.width_m + s.preshape_clearance_m, GRIPPER_MAX_WIDTH_M), GRIPPER_MAX_WIDTH_M}):
            checker.detach()
            checker.set_gripper_width(open_width)
            checker.set_mode("contact")
            if not checker.is_valid(c.q_grasp):
                reasons["fingers in collision at the grasp"] += 1
                continue
            checker.set_mode("free")
            if not checker.is_valid(c.q_pre):
                reasons["pre-grasp in collision"] += 1
                continue
            checker.set_gripper_width(GRIPPER_MAX_WIDTH_M)  # arriving there with the fingers open
            if not checker.is_valid(c.q_pre):
                reasons["pre-grasp in collision (fingers fully open)"] += 1
                continue
            stage = "lines"
            checker.set_gripper_width(open_width)
            checker.set_mode("contact")
            approach = self.line(c.q_pre, c.pre, c.world_from_tcp)
            if approach is None:
                reasons["approach line not reachable"] += 1
                continue
            if not self._line_valid(approach):
                reasons["approach in collision"] += 1
                continue
            q_grasp = approach[-1]
            lifted = _translated(c.world_from_tcp, np.array([0.0, 0.0, s.lift_distance_m]))
            lift = self.line(q_grasp, c.world_from_tcp, lifted)
            if lift is None:
                reasons["lift not reachable"] += 1
                continue
            tcp_from_object = np.linalg.inv(c.world_from_tcp) @ world_from_object
            checker.set_gripper_width(c.grasp.width_m)
            checker.attach(vertices_in_object, tcp_from_object)
            checker.set_mode("contact")
            lift_ok = self._line_valid(lift)
            checker.set_mode("free")
            lift_end_ok = checker.is_valid(lift[-1])
            checker.detach()
            checker.set_gripper_width(open_width)
            if not lift_ok or not lift_end_ok:
                reasons["lift in collision"] += 1
                continue
            return _Candidate(c.score, c.world_from_tcp, c.grasp, q_grasp, approach, lift, open_width)
        return stage

    # -- place -----------------------------------------------------------------------------
    def plan_place(self, q_now: np.ndarray, held: HeldObject, target_in_world: np.ndarray) -> PlacePlan:
        """Plan transport, descent, open and retreat to set ``held`` down centred on ``target_in_world``."""
        started = time.perf_counter()
        s = self.settings
        q_now = np.asarray(q_now, dtype=float)
        target = np.asarray(target_in_world, dtype=float)
        checker = self.checker
        vertices = held.vertices_in_object
        rotation = held.world_from_object_at_pick[:3, :3]
        # The object's centre goes over the target, not its model's origin, which a mesh may put
        # anywhere.
        centre = held.centre
        footprint_radius = float(np.linalg.norm(((vertices - centre) @ rotation.T)[:, :2], axis=1).max())
        surface = self.cell.surface_height(target[:2], footprint_radius + 0.005)
        if surface > self.cell.table_height_m + 0.015:
            raise SequenceError(
                f"the place at ({target[0]:.3f}, {target[1]:.3f}) is occupied: something stands "
                f"{(surface - self.cell.table_height_m) * 1000:.0f} mm high within the object's footprint"
            )
        reasons: Counter[str] = Counter()
        for yaw in s.place_yaws_deg:
            turned = _rotation_z(np.deg2rad(yaw)) @ rotation
            lowest = float((vertices @ turned.T)[:, 2].min())
            world_from_object = np.eye(4)
            world_from_object[:3, :3] = turned
            offset = turned @ centre
            world_from_object[:3, 3] = [target[0] - offset[0], target[1] - offset[1], surface - lowest + s.place_drop_m]
            world_from_tcp = world_from_object @ np.linalg.inv(held.tcp_from_object)
            above = _translated(world_from_tcp, np.array([0.0, 0.0, s.lift_distance_m]))
            checker.set_gripper_width(held.width_m)
            checker.attach(vertices, held.tcp_from_object)
            checker.set_mode("free")
            solutions = [q for q in self._ik_all(above, q_now) if checker.is_valid(q)]
            if not solutions:
                reasons["above the place: no collision-free IK"] += 1
                checker.detach()
                continue
            q_above = solutions[0]
            descent = self.line(q_above, above, world_from_tcp)
            checker.set_mode("contact")
            if descent is None or not self._line_valid(descent):
                reasons["descent blocked or out of reach"] += 1
                checker.detach()
                continue
            checker.detach()
            checker.set_gripper_width(GRIPPER_MAX_WIDTH_M)
            back = world_from_tcp.copy()
            back[:3, 3] -= world_from_tcp[:3, 2] * s.retreat_distance_m
            retreat = self.line(descent[-1], world_from_tcp, back)
            checker.set_mode("contact")
            if retreat is None or not self._line_valid(retreat):
                reasons["retreat blocked or out of reach"] += 1
                continue
            checker.set_gripper_width(held.width_m)
            checker.attach(vertices, held.tcp_from_object)
            checker.set_mode("free")
            plan_start = time.perf_counter()
            try:
                transit = self._transit(q_now, q_above)
            except PlanningError as error:
                reasons[f"transport: {error.reason}"] += 1
                checker.detach()
                continue
            transit_time = time.perf_counter() - plan_start
            checker.detach()
            steps = [
                Step("transport", self._time(transit, line=False), compute_time_s=transit_time),
                Step("place", self._time(descent, line=True)),
                Step("open", gripper_width_m=GRIPPER_MAX_WIDTH_M),
                Step("retreat", self._time(retreat, line=True)),
            ]
            return PlacePlan(steps, world_from_object, time.perf_counter() - started)
        checker.detach()
        why = "; ".join(f"{reason} ({count})" for reason, count in reasons.most_common(3))
        raise SequenceError(f"cannot place {held.instance_id} at ({target[0]:.3f}, {target[1]:.3f}, {target[2]:.3f}): {why}")

    def object_placed(self, held: HeldObject, world_from_object: np.ndarray) -> None:
        """Remember a placed object: its hull stands at the new place (the old one is empty)."""
        self.cell.obstacles = [o for o in self.cell.obstacles if o.name != held.instance_id]
        self.cell.obstacles.append(ConvexObstacle(held.instance_id, held.vertices_in_object, world_from_object))
        self.checker.rebuild()


def _object_region(vertices_in_object: np.ndarray, world_from_object: np.ndarray, margin_m: float = 0.012) -> OrientedBox:
    """The object's bounding box (plus a margin) as a region of the world."""
    vertices = np.asarray(vertices_in_object, dtype=float)
    low, high = vertices.min(axis=0), vertices.max(axis=0)
    pose = np.asarray(world_from_object, dtype=float).copy()
    pose[:3, 3] = pose[:3, :3] @ ((low + high) / 2) + pose[:3, 3]
    return OrientedBox(pose, (high - low) / 2 + margin_m)


def _object_halo(vertices_in_object: np.ndarray, world_from_object: np.ndarray, halo_m: float) -> OrientedBox:
    """The world-aligned box around the object's hull, ``halo_m`` wider, up to just above its top.

    Fusion smears depth edges, so the top of an object comes with a rim of points beyond its
    real outline; as obstacles they would keep the fingers from ever reaching a low, flat
    object. Points above the object's top stay obstacles, as do the hulls the planner knows.
    """
    world = np.asarray(vertices_in_object, dtype=float) @ world_from_object[:3, :3].T + world_from_object[:3, 3]
    low, high = world.min(axis=0), world.max(axis=0)
    low = low - np.array([halo_m, halo_m, 0.012])
    high = high + np.array([halo_m, halo_m, 0.003])
    pose = np.eye(4)
    pose[:3, 3] = (low + high) / 2
    return OrientedBox(pose, (high - low) / 2)
