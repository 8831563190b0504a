"""The capture service on InMemoryBus: the sim source follows the robot; other sources."""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.capture import service
from telepick.capture.config import (
    CaptureSettings,
    DatasetSettings,
    RealSenseSettings,
    SimCameraSettings,
)
from telepick.capture.export import export_twin
from telepick.capture.render import hand_eye
from telepick.capture.source import DatasetSource, RealSenseSource
from telepick.errors import ConfigError, InputError
from telepick.messages import JointState, RGBDFrame
from telepick.robot import service as robot_service
from telepick.robot.config import RobotSettings
from telepick.robot.kinematics import RobotModel


def test_sim_frames_follow_the_robot_and_carry_the_fk_prior() -> None:
    async def main() -> None:
        bus = InMemoryBus()
        capture = CaptureSettings(fps=20, sim=SimCameraSettings().scaled(80, 60))
        robot = RobotSettings(sim={"world": {"seed": 2, "object_count": 2}})
        frames = bus.subscribe(keys.capture_rgbd("c1", "wrist"), RGBDFrame)
        states = bus.subscribe(keys.robot_state("c1"), JointState)
        tasks = [asyncio.create_task(robot_service.run(robot, bus)), asyncio.create_task(service.run(capture, bus))]
        try:
            received = [await frames.next(timeout_s=20) for _ in range(3)]
            state = await states.next(timeout_s=5)
            # Bad payloads on the inputs are dropped; frames keep coming.
            bus.publish_raw(keys.robot_state("c1"), b"not msgpack")
            bus.publish_raw(keys.sim_world("c1"), b"\x80")
            received.append(await frames.next(timeout_s=20))
            assert all(not t.done() for t in tasks)
        finally:
            for task in tasks:
                task.cancel()
            for task in tasks:
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        assert [f.sequence for f in received] == sorted(f.sequence for f in received)
        frame = received[-1]
        assert frame.depth.shape == (60, 80) and (frame.depth > 0).mean() > 0.5
        model = RobotModel()
        nominal, _ = hand_eye(capture.sim.hand_eye)
        world_from_base = np.diag([1.0, -1.0, -1.0, 1.0])
        world_from_base[2, 3] = 1.2
        expected = world_from_base @ model.base_from_tool0(np.asarray(state.positions_rad)) @ nominal
        np.testing.assert_allclose(np.asarray(frame.world_from_camera), expected, atol=1e-6)

    asyncio.run(main())


def test_dataset_source_plays_a_folder(tmp_path) -> None:
    export_twin(tmp_path, seed=1, frames=3, objects=1, camera=SimCameraSettings().scaled(64, 48))
    source = DatasetSource(DatasetSettings(path=tmp_path, fps=200.0), camera="replay")

    async def collect() -> list[RGBDFrame]:
        return [frame async for frame in source.frames()]

    frames = asyncio.run(collect())
    assert [f.sequence for f in frames] == [0, 1, 2]
    assert frames[0].frame_id == "replay" and frames[0].world_from_camera is not None


def test_dataset_source_needs_a_path() -> None:
    with pytest.raises(ConfigError, match="dataset.path"):
        DatasetSource(DatasetSettings())


def test_realsense_without_a_device_says_so() -> None:
    with pytest.raises(InputError, match="no RealSense camera found"):
        RealSenseSource(RealSenseSettings())
