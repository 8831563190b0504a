"""Frame sources: the one interface (:class:`FrameSource`) and the ``sim``, ``dataset`` and
``realsense`` implementations.

- ``sim`` renders the twin (:class:`SimCamera`) from the latest ``robot/state`` and
  ``sim/world`` on the bus, at the camera's rate; each frame carries the robot-FK prior
  ``world_from_camera`` computed with the nominal hand-eye calibration, while the image is
  rendered from the true camera pose (nominal composed with the calibration error).
- ``dataset`` plays a TUM-layout folder (``telepick.datasets``) at its recorded rate or a fps.
- ``realsense`` reads an Intel RealSense through Open3D.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from typing import Protocol

import numpy as np

from telepick import keys
from telepick.bus import Bus
from telepick.errors import ConfigError, InputError
from telepick.messages import CameraIntrinsics, JointState, RGBDFrame
from telepick.messages.robot_sim import World
from telepick.robot.kinematics import RobotModel
from telepick.robot.world import CellWorld

from .config import CaptureSettings, DatasetSettings, RealSenseSettings, SimCameraSettings
from .render import TwinRenderer, hand_eye, intrinsics_of, shade, stereo_depth

__all__ = ["DatasetSource", "FrameSource", "RealSenseSource", "SimCamera", "SimSource", "create_source"]

log = logging.getLogger("telepick.capture")


class FrameSource(Protocol):
    """Anything that yields RGB-D frames until it is exhausted or cancelled."""

    def frames(self) -> AsyncIterator[RGBDFrame]: ...

    def close(self) -> None: ...


class SimCamera:
    """The twin's eye-in-hand camera: renders a frame for an arm configuration and a world."""

    def __init__(self, camera: SimCameraSettings, *, model: RobotModel | None = None, frame_id: str = "wrist") -> None:
        self.camera = camera
        self.model = model or RobotModel()
        self.renderer = TwinRenderer(camera, model=self.model)
        self.tool0_from_camera_nominal, self.tool0_from_camera_true = hand_eye(camera.hand_eye)
        self.intrinsics: CameraIntrinsics = intrinsics_of(camera)
        self.frame_id = frame_id
        self.sequence = 0
        self._rng = np.random.default_rng(camera.seed)
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sim-camera-shade")

    def poses(self, world: CellWorld, arm_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(true, prior)`` ``world_from_camera`` for an arm configuration."""
        world_from_tool0 = world.world_from_base @ self.model.base_from_tool0(arm_q)
        return world_from_tool0 @ self.tool0_from_camera_true, world_from_tool0 @ self.tool0_from_camera_nominal

    def frame(
        self, world: CellWorld, arm_q: np.ndarray, *, gripper_width_m: float = 0.085, stamp_nanos: int
    ) -> tuple[RGBDFrame, np.ndarray]:
        """A rendered frame (with the FK prior) and the true ``world_from_camera``."""
        arm_q = np.asarray(arm_q, dtype=float)
        if world.holding is not None:
            world.update_held(world.world_from_base @ self.model.base_from_tcp(arm_q))
        true, prior = self.poses(world, arm_q)
        result = self.renderer.render(
            true, world, arm_q=arm_q, gripper_angle_rad=self.model.gripper_angle(gripper_width_m)
        )
        # Colour and depth at once on two threads (numpy releases the GIL), each with its own
        # random stream so that the frames do not depend on which finishes first.
        shade_rng, depth_rng = self._rng.spawn(2)
        colour = self._worker.submit(shade, result, self.camera.lighting, shade_rng)
        depth = stereo_depth(result, self.camera, depth_rng)
        frame = RGBDFrame(
            stamp_nanos=stamp_nanos,
            frame_id=self.frame_id,
            sequence=self.sequence,
            colour=colour.result(),
            depth=depth,
            depth_scale=self.camera.depth_scale,
            intrinsics=self.intrinsics,
            world_from_camera=prior,
        )
        self.sequence += 1
        return frame, true


class SimSource:
    """Frames of the twin from the robot's state and the sim world on the bus."""

    def __init__(self, settings: CaptureSettings, bus: Bus) -> None:
        self.settings = settings
        self.bus = bus
        self.camera = SimCamera(settings.sim, frame_id=settings.camera)
        self._state: JointState | None = None
        self._world: CellWorld | None = None
        self._world_version: int | None = None
        self._tasks: list[asyncio.Task] = []

    async def _follow_state(self) -> None:
        async for state in self.bus.subscribe(keys.robot_state(self.settings.bus.cell), JointState):
            self._state = state

    async def _follow_world(self) -> None:
        async for message in self.bus.subscribe(keys.sim_world(self.settings.bus.cell), World):
            try:
                if self._world is None or message.version != self._world_version:
                    self._world = CellWorld.from_message(message)
                    self._world_version = message.version
                else:  # same bodies at rest; only what the gripper holds may have moved
                    self._world.holding = message.holding
                    self._world.tcp_from_held = None if message.tcp_from_held is None else np.array(message.tcp_from_held)
            except Exception as error:  # e.g. a mesh this install does not ship
                log.warning("ignored a sim/world message: %s", error)

    async def frames(self) -> AsyncIterator[RGBDFrame]:
        self._tasks = [asyncio.create_task(self._follow_state()), asyncio.create_task(self._follow_world())]
        period = 1.0 / self.settings.fps
        next_tick = time.monotonic()
        last_stamp = -1
        while True:
            next_tick += period
            await asyncio.sleep(max(next_tick - time.monotonic(), 0.0))
            state, world = self._state, self._world
            if state is None or world is None:
                continue
            if state.stamp_nanos == last_stamp:
                continue  # the arm has not reported since the last frame
            last_stamp = state.stamp_nanos
            try:
                frame, _ = await asyncio.to_thread(
                    self.camera.frame,
                    world,
                    np.asarray(state.positions_rad),
                    gripper_width_m=state.gripper_width_m,
                    stamp_nanos=state.stamp_nanos,
                )
            except Exception:
                log.exception("rendering a frame failed")
                continue
            if time.monotonic() > next_tick + period:
                next_tick = time.monotonic()  # rendering is slower than the rate: do not burst
            yield frame

    def close(self) -> None:
        for task in self._tasks:
            task.cancel()


class DatasetSource:
    """Plays a TUM-layout folder at its recorded rate (or ``fps``), optionally looping."""

    def __init__(self, settings: DatasetSettings, *, camera: str = "wrist") -> None:
        if settings.path is None:
            raise ConfigError("the dataset source needs dataset.path (a TUM-layout folder)")
        try:
            from telepick import datasets
        except ImportError as error:  # pragma: no cover - until telepick.datasets lands
            raise ConfigError("the dataset source needs telepick.datasets") from error
        self._datasets = datasets
        self.settings = settings
        self.camera = camera
        self.dataset = datasets.read_dataset(settings.path)
        if not self.dataset.frames:
            raise InputError(f"{settings.path} holds no frames")

    async def frames(self) -> AsyncIterator[RGBDFrame]:
        frames = self.dataset.frames
        sequence = 0
        while True:
            start_wall, start_stamp = time.monotonic(), frames[0].timestamp
            for index, ref in enumerate(frames):
                offset = index / self.settings.fps if self.settings.fps else ref.timestamp - start_stamp
                await asyncio.sleep(max(start_wall + offset - time.monotonic(), 0.0))
                try:
                    frame = await asyncio.to_thread(self._datasets.load_frame, self.dataset, index)
                except Exception as error:
                    log.warning("skipped frame %d of %s: %s", index, self.settings.path, error)
                    continue
                yield frame.model_copy(update={"sequence": sequence, "frame_id": self.camera})
                sequence += 1
            if not self.settings.loop:
                return

    def close(self) -> None:
        pass


class RealSenseSource:
    """An Intel RealSense via Open3D (``open3d.t.io.RealSenseSensor``), depth aligned to colour."""

    def __init__(self, settings: RealSenseSettings, *, camera: str = "wrist") -> None:
        import open3d as o3d

        self._o3d = o3d
        self.camera = camera
        sensor_class = getattr(o3d.t.io, "RealSenseSensor", None)
        if sensor_class is None:
            raise InputError("this Open3D build has no RealSense support (open3d.t.io.RealSenseSensor)")
        devices = list(sensor_class.enumerate_devices())
        if not devices:
            raise InputError("no RealSense camera found: connect one or use capture.source=sim/dataset")
        config = o3d.t.io.RealSenseSensorConfig()
        if settings.config_json is not None:  # pragma: no cover - needs a device
            config = o3d.t.io.RealSenseSensorConfig(json.loads(settings.config_json.read_text()))
        self.sensor = sensor_class()
        index = 0
        if settings.serial:
            serials = [str(getattr(d, "serial", "")) for d in devices]
            if settings.serial not in serials:
                raise InputError(f"no RealSense with serial {settings.serial}; found {serials}")
            index = serials.index(settings.serial)
        self.sensor.init_sensor(config, index)
        self.sensor.start_capture()
        metadata = self.sensor.get_metadata()
        k = metadata.intrinsics.intrinsic_matrix
        self.intrinsics = CameraIntrinsics(
            width=metadata.width, height=metadata.height, fx=k[0][0], fy=k[1][1], cx=k[0][2], cy=k[1][2]
        )
        self.depth_scale = float(metadata.depth_scale)

    async def frames(self) -> AsyncIterator[RGBDFrame]:  # pragma: no cover - needs a device
        sequence = 0
        while True:
            image = await asyncio.to_thread(self.sensor.capture_frame, True, True)
            yield RGBDFrame(
                stamp_nanos=time.time_ns(),
                frame_id=self.camera,
                sequence=sequence,
                colour=np.asarray(image.color.cpu()).astype(np.uint8)[..., :3],
                depth=np.asarray(image.depth.cpu()).astype(np.uint16).reshape(self.intrinsics.height, -1),
                depth_scale=self.depth_scale,
                intrinsics=self.intrinsics,
            )
            sequence += 1

    def close(self) -> None:
        sensor = getattr(self, "sensor", None)
        if sensor is not None:
            sensor.stop_capture()


def create_source(settings: CaptureSettings, bus: Bus) -> FrameSource:
    """The source ``settings.source`` names."""
    if settings.source == "sim":
        return SimSource(settings, bus)
    if settings.source == "dataset":
        return DatasetSource(settings.dataset, camera=settings.camera)
    if settings.source == "realsense":
        return RealSenseSource(settings.realsense, camera=settings.camera)
    raise ConfigError(f"unknown capture source {settings.source!r}")
