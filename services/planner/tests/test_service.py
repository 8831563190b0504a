"""The planner service on an InMemoryBus, against a fake robot: progress, execution, refusals."""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus, Request
from telepick.messages import Detections, JointState, ObjectTemplate, PointCloud, Trajectory
from telepick.messages.objectdb import ObjectChange
from telepick.messages.planner import PickRequest, PlaceRequest, PlanProgress
from telepick.messages.robot_sim import (
    ExecuteProgress,
    ExecuteState,
    GripperCommand,
    GripperState,
    StopCommand,
)
from telepick.objectdb import service as objectdb_service
from telepick.objectdb.config import ObjectDbSettings
from telepick.objectdb.files import sample_surface
from telepick.objectdb.store import ObjectStore
from telepick.planner import service as planner_service
from telepick.planner.config import PlannerSettings
from telepick.planner.demo import _truth_detections
from telepick.planner.sequence import place_centre
from telepick.robot.kinematics import JOINT_NAMES, RobotModel
from telepick.robot.scan import scan_waypoints
from telepick.robot.world import build_world

SEED = 5


class FakeRobot:
    """robot/state, robot/execute, robot/gripper and sim/world as the sim robot answers them."""

    def __init__(self, bus: InMemoryBus, world, q: np.ndarray) -> None:
        self.bus, self.world, self.q = bus, world, np.asarray(q, dtype=float)
        self.model = RobotModel()
        self.trajectories: list[Trajectory] = []
        self.gripper: list[GripperCommand] = []
        self.stops: list[StopCommand] = []
        self.holding: str | None = None
        self.target = world.objects[-1].name

    async def _execute(self, request: Request) -> AsyncIterator[ExecuteProgress]:
        trajectory = request.decode(Trajectory)
        self.trajectories.append(trajectory)
        positions = np.asarray(trajectory.positions_rad)
        assert np.abs(positions[0] - self.q).max() < 0.01, "a trajectory must start where the arm is"
        duration = float(trajectory.times_from_start_s[-1])
        yield ExecuteProgress(stamp_nanos=time.time_ns(), state=ExecuteState.RUNNING, fraction=0.0, time_from_start_s=0.0, duration_s=duration)
        self.q = positions[-1].copy()
        yield ExecuteProgress(stamp_nanos=time.time_ns(), state=ExecuteState.SUCCEEDED, fraction=1.0, time_from_start_s=duration, duration_s=duration)

    async def _gripper(self, request: Request) -> GripperState:
        command = request.decode(GripperCommand)
        self.gripper.append(command)
        if command.width_m < 0.01:
            self.holding = self.target
        elif self.holding is not None and len(self.gripper) > 2:
            self.holding = None
        return GripperState(stamp_nanos=time.time_ns(), width_m=command.width_m, holding=self.holding)

    async def _publish(self) -> None:
        stops = self.bus.subscribe(keys.robot_stop(self.bus.cell), StopCommand)
        while True:
            self.bus.publish(keys.robot_state(self.bus.cell), JointState(
                stamp_nanos=time.time_ns(), joint_names=list(JOINT_NAMES), positions_rad=self.q,
                velocities_rad_s=np.zeros(6), base_from_tcp=self.model.base_from_tcp(self.q),
            ))  # fmt: skip
            self.bus.publish(keys.sim_world(self.bus.cell), self.world.to_message(time.time_ns()))
            with _suppress_timeout():
                self.stops.append(await stops.next(timeout_s=0.02))

    def start(self) -> list:
        cell = self.bus.cell
        return [
            self.bus.serve(keys.robot_execute(cell), self._execute),
            self.bus.serve(keys.robot_gripper(cell), self._gripper),
            asyncio.create_task(self._publish()),
        ]


class _suppress_timeout:
    def __enter__(self) -> None:
        return None

    def __exit__(self, kind, value, trace) -> bool:  # noqa: ANN001
        return kind is TimeoutError


def _template(body) -> ObjectTemplate:
    points, normals, _ = sample_surface(body.vertices, body.triangles, count=5000)
    name = body.mesh.rsplit("/", 1)[-1].removesuffix(".ply")
    return ObjectTemplate(
        stamp_nanos=0, name=name, points=points.astype(np.float32), normals=normals.astype(np.float32),
        mesh_vertices=np.asarray(body.vertices, dtype=np.float32), mesh_triangles=np.asarray(body.triangles, dtype=np.int32),
    )  # fmt: skip


async def _collect(bus: InMemoryBus, key: str, payload, timeout_s: float = 60.0) -> list[PlanProgress]:  # noqa: ANN001
    return [reply async for reply in bus.query(key, PlanProgress, payload=payload, timeout_s=timeout_s)]


async def _scenario(database: Path) -> dict:
    bus = InMemoryBus()
    cell = bus.cell
    model = RobotModel()
    world = build_world(seed=SEED, object_count=3)
    q0 = scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=0.4)[-1]
    robot = FakeRobot(bus, world, q0)
    message = world.to_message(0)
    bodies = [b for b in message.bodies if not b.static]
    detections = _truth_detections(bodies, time.time_ns())
    # One more "detection": an instance far outside the arm's reach.
    far = detections.detections[-1].model_copy(update={"instance_id": "far#1"})
    pose = np.asarray(far.world_from_object).copy()
    pose[:3, 3] = [2.5, 0.0, 0.45]
    far = far.model_copy(update={"world_from_object": pose})
    detections = detections.model_copy(update={"detections": [*detections.detections, far]})
    templates = {t.name: t for t in (_template(b) for b in world.objects)}
    points = np.concatenate([b.surface_points @ b.world_from_body[:3, :3].T + b.world_from_body[:3, 3] for b in world.objects])

    async def on_detections(request: Request) -> Detections:
        return detections

    async def on_cloud(request: Request) -> PointCloud:
        return PointCloud(stamp_nanos=0, frame_id="world", points=points.astype(np.float32))

    store = ObjectStore(database)
    for template in templates.values():
        store.put(template)
    handles = [
        bus.serve(keys.detector_detections(cell), on_detections),
        bus.serve(keys.fusion_cloud(cell), on_cloud),
        asyncio.create_task(objectdb_service.run(ObjectDbSettings(database_path=database), bus, store=store)),
        *robot.start(),
    ]
    planner = asyncio.create_task(planner_service.run(PlannerSettings(), bus))
    await asyncio.sleep(0.05)
    # objectdb announces the templates: the planner computes their grasps before any pick.
    for template in templates.values():
        bus.publish(keys.objectdb_change(cell), ObjectChange(stamp_nanos=0, name=template.name, change="put", version=1))
    target = world.objects[-1]
    target_id = next(d.instance_id for d in detections.detections if np.allclose(d.world_from_object, target.world_from_body))
    picked = templates[_template(target).name]
    out: dict = {"robot": robot, "store": store, "picked_template": picked.name,
                 "picked_centre": place_centre(picked.points, picked.mesh_vertices)}  # fmt: skip
    try:
        out["far"] = await _collect(bus, keys.planner_pick(cell), PickRequest(stamp_nanos=0, instance_id="far#1"))
        out["executed_before_pick"] = len(robot.trajectories)
        out["pick"] = await _collect(bus, keys.planner_pick(cell), PickRequest(stamp_nanos=0, instance_id=target_id))
        out["executed_after_pick"] = len(robot.trajectories)
        out["place_far"] = await _collect(bus, keys.planner_place(cell), PlaceRequest(stamp_nanos=0, target_in_world=np.array([1.5, 0.0, 0.4])))
        out["executed_after_place_far"] = len(robot.trajectories)
        out["place"] = await _collect(bus, keys.planner_place(cell), PlaceRequest(stamp_nanos=0, target_in_world=np.array([-0.25, 0.2, 0.4])))
    finally:
        planner.cancel()
        for handle in handles:
            if isinstance(handle, asyncio.Task):
                handle.cancel()
            else:
                handle.undeclare()
        await asyncio.gather(planner, *[h for h in handles if isinstance(h, asyncio.Task)], return_exceptions=True)
    return out


@pytest.fixture(scope="module")
def scenario(tmp_path_factory: pytest.TempPathFactory) -> dict:
    return asyncio.run(_scenario(tmp_path_factory.mktemp("objectdb") / "objects.sqlite"))


def test_an_unreachable_instance_is_refused_with_the_reason_and_nothing_moves(scenario: dict) -> None:
    replies = scenario["far"]
    assert replies[0].state == "planning"
    assert replies[-1].state == "failed"
    assert "out of reach" in replies[-1].message
    assert scenario["executed_before_pick"] == 0
    assert scenario["robot"].stops, "a failed request stops the arm"


def test_a_pick_reports_every_step_and_executes_them_on_the_robot(scenario: dict) -> None:
    replies = scenario["pick"]
    assert replies[0].state == "planning" and replies[-1].state == "succeeded", replies[-1].message
    done = [r.step for r in replies if r.state == "step_done"]
    assert done == ["pre-grasp", "pre-shape", "approach", "close", "lift"]
    running = [r.step for r in replies if r.state == "running"]
    assert running == done
    assert scenario["executed_after_pick"] == 3  # pre-grasp, approach, lift through robot/execute
    assert [round(g.width_m, 3) for g in scenario["robot"].gripper[:2]][1] == 0.0  # pre-shape, then close
    assert replies[-1].robot_time_s > 0 and replies[-1].compute_time_s > 0


def test_a_place_out_of_reach_is_refused_and_a_free_one_is_done(scenario: dict) -> None:
    refused = scenario["place_far"][-1]
    assert refused.state == "failed" and "cannot place" in refused.message and "(1.500" in refused.message
    assert scenario["executed_after_place_far"] == scenario["executed_after_pick"]
    replies = scenario["place"]
    assert replies[-1].state == "succeeded", replies[-1].message
    assert [r.step for r in replies if r.state == "step_done"] == ["transport", "place", "open", "retreat"]
    resting = np.asarray(replies[-1].world_from_object)
    centre = resting[:3, :3] @ scenario["picked_centre"] + resting[:3, 3]  # the point set on the target
    assert np.linalg.norm(centre[:2] - [-0.25, 0.2]) < 1e-6


def test_grasps_are_stored_with_the_template_and_read_back(scenario: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """The planner stored the picked template's grasps in objectdb (same version); a planner
    that finds them there uses them instead of computing them again."""
    store: ObjectStore = scenario["store"]
    stored = store.get(scenario["picked_template"])
    assert stored.version == 1 and stored.grasps is not None and len(stored.grasps.width_m) > 0
    assert np.all((stored.grasps.width_m >= 0) & (stored.grasps.width_m <= 0.085))

    def no_computing(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise AssertionError("grasps stored with the template were computed again")

    monkeypatch.setattr(planner_service, "antipodal_grasps", no_computing)
    node = planner_service.PlannerNode(PlannerSettings(), InMemoryBus())
    grasps, hull, _ = asyncio.run(node.prepare(stored))
    assert len(grasps) == len(stored.grasps.width_m) and len(hull) > 0
    assert np.allclose(grasps[0].object_from_tcp, stored.grasps.object_from_tcp[0])
    assert grasps[-1].width_m == stored.grasps.width_m[-1] and grasps[-1].quality == stored.grasps.quality[-1]
