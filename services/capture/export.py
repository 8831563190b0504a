"""``telepick twin export``: a scan in the twin, written as a TUM-layout RGB-D folder.

Runs the robot's ``sim`` driver and the capture ``sim`` camera in-process on simulated time (the
same modules the services run), drives the default scan and renders ``frames`` views spread
evenly over it. Writes::

    DIR/rgb/<t>.png  DIR/depth/<t>.png  rgb.txt  depth.txt  intrinsics.json
    groundtruth.txt  (true world_from_camera)   prior.txt  (robot FK + nominal hand-eye)
    world.json       {"objects": [{"name", "mesh", "world_from_object"}], "static": [...]}
    meshes/*.ply     (paths in world.json are relative to DIR)
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from telepick.datasets import write_dataset_index, write_trajectory
from telepick.messages import Trajectory
from telepick.robot.assets import asset_path
from telepick.robot.config import RobotSettings
from telepick.robot.kinematics import JOINT_NAMES
from telepick.robot.scan import scan_trajectory
from telepick.robot.service import create_driver
from telepick.robot.sim import SimDriver
from telepick.robot.world import CellWorld

from .config import SimCameraSettings
from .source import SimCamera

__all__ = ["ExportResult", "export_twin", "write_world_json"]

EPOCH_NANOS = 1_700_000_000 * 10**9  # a fixed start time, so that exports are reproducible


@dataclass(frozen=True)
class ExportResult:
    directory: Path
    frames: int
    duration_s: float
    robot_pixels: int


def write_world_json(world: CellWorld, directory: Path) -> Path:
    """``world.json`` and ``meshes/*.ply``: every body with its mesh (in metres) and pose."""
    import open3d as o3d

    meshes = directory / "meshes"
    meshes.mkdir(parents=True, exist_ok=True)
    entries: dict[str, list[dict]] = {"objects": [], "static": []}
    for body in world.bodies:
        if body.mesh:
            name = Path(body.mesh).name
            if not (meshes / name).exists():
                shutil.copyfile(asset_path(body.mesh), meshes / name)
        else:
            name = f"{body.name}.ply"
            mesh = o3d.geometry.TriangleMesh(
                o3d.utility.Vector3dVector(body.vertices), o3d.utility.Vector3iVector(body.triangles)
            )
            o3d.io.write_triangle_mesh(str(meshes / name), mesh, write_ascii=True)
        entry = {
            "name": body.name,
            "mesh": f"meshes/{name}",
            "world_from_object": body.world_from_body.tolist(),
            "colour_rgb": list(body.colour_rgb),
        }
        entries["static" if body.static else "objects"].append(entry)
    path = directory / "world.json"
    path.write_text(json.dumps(entries, indent=1) + "\n")
    return path


def export_twin(
    directory: Path,
    *,
    seed: int = 0,
    frames: int = 120,
    objects: int = 5,
    robot: RobotSettings | None = None,
    camera: SimCameraSettings | None = None,
    on_frame: Callable[[int], None] | None = None,
) -> ExportResult:
    """Scan the twin and write ``frames`` views of it under ``directory`` (see the module doc)."""
    import open3d as o3d

    if frames < 1:
        raise ValueError("export at least one frame")
    robot = robot or RobotSettings()
    robot = robot.model_copy(
        update={"sim": robot.sim.model_copy(update={"world": robot.sim.world.model_copy(update={"seed": seed, "object_count": objects})})}
    )
    camera = camera or SimCameraSettings()
    driver = create_driver(robot, epoch_nanos=EPOCH_NANOS)
    assert isinstance(driver, SimDriver)
    sim_camera = SimCamera(camera, model=driver.model)
    # The scan, executed by the driver as the service would.
    times, positions, velocities = scan_trajectory(
        driver.model,
        driver.q,
        world_from_base=driver.world.world_from_base,
        table_height_m=driver.world.layout.table_height_m,
        tool0_from_camera=sim_camera.tool0_from_camera_nominal,
        limits=driver.limits,
    )
    motion = driver.start(
        Trajectory(
            stamp_nanos=driver.stamp_nanos(),
            joint_names=JOINT_NAMES,
            positions_rad=positions[1:],
            times_from_start_s=times[1:],
            velocities_rad_s=velocities[1:],
        )
    )
    directory = Path(directory)
    (directory / "rgb").mkdir(parents=True, exist_ok=True)
    (directory / "depth").mkdir(parents=True, exist_ok=True)
    write_world_json(driver.world, directory)
    sample_times = np.linspace(0.0, times[-1], frames)
    stamps: list[float] = []
    truths, priors = [], []
    robot_pixels = 0
    for index, at in enumerate(sample_times):
        driver.advance(max(at - driver.time_s, 0.0))
        state = driver.state()
        frame, true = sim_camera.frame(
            driver.world, np.asarray(state.positions_rad), gripper_width_m=state.gripper_width_m, stamp_nanos=state.stamp_nanos
        )
        robot_pixels += sim_camera.renderer.last_robot_pixels
        stamp = state.stamp_nanos / 1e9
        o3d.io.write_image(str(directory / "rgb" / f"{stamp:.6f}.png"), o3d.geometry.Image(np.ascontiguousarray(frame.colour)))
        o3d.io.write_image(str(directory / "depth" / f"{stamp:.6f}.png"), o3d.geometry.Image(np.ascontiguousarray(frame.depth)))
        stamps.append(stamp)
        truths.append(true)
        priors.append(np.asarray(frame.world_from_camera))
        if on_frame is not None:
            on_frame(index)
    driver.advance(max(times[-1] - driver.time_s, 0.0) + 0.01)
    if motion.outcome.value != "succeeded":
        raise RuntimeError(f"the scan did not complete: {motion.outcome} {motion.message}")
    names = [f"{stamp:.6f}.png" for stamp in stamps]
    write_dataset_index(
        directory, stamps, [f"rgb/{n}" for n in names], [f"depth/{n}" for n in names], sim_camera.intrinsics, camera.depth_scale
    )
    write_trajectory(directory / "groundtruth.txt", stamps, truths, comment="true world_from_camera: timestamp tx ty tz qx qy qz qw")
    write_trajectory(directory / "prior.txt", stamps, priors, comment="robot FK prior world_from_camera: timestamp tx ty tz qx qy qz qw")
    return ExportResult(directory, frames, float(times[-1]), robot_pixels)
