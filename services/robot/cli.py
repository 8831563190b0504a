"""``telepick scan``: drive the default scan path through the bus (robot moves, capture streams).

``telepick emulate-ur``: a UR e-Series controller on the network, for ur-rtde and the ``ur`` driver.
"""

from __future__ import annotations

import argparse
import asyncio
import logging

__all__ = ["add_commands"]

log = logging.getLogger("telepick.robot")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    from telepick.cli_support import add_bus_arguments

    p = subparsers.add_parser("scan", help="run the default scan path on the robot (through the bus)")
    p.add_argument("--speed", type=float, default=0.25, help="share of the joint limits to move at (default 0.25)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the robot's state")
    add_bus_arguments(p)
    p.set_defaults(func=_cmd_scan)

    from .ur_emulator import add_arguments

    e = subparsers.add_parser(
        "emulate-ur",
        help="emulate a UR controller (RTDE 30004, dashboard 29999, scripts 30001-3, gripper 63352)",
        description="A pure-Python UR e-Series controller: ur-rtde connects, reads state and moves it. "
        "Type fault commands on stdin (help lists them) or send them to the control port.",
    )
    add_arguments(e)
    e.set_defaults(func=_cmd_emulate_ur)


def _cmd_emulate_ur(args: argparse.Namespace) -> int:
    from .ur_emulator import config_from_args, run_foreground

    logging.getLogger("telepick.robot.emulator").setLevel(logging.INFO)
    return run_foreground(config_from_args(args))


def _cmd_scan(args: argparse.Namespace) -> int:
    from telepick.bus import open_bus
    from telepick.cli_support import bus_settings_from_args
    from telepick.errors import TelepickError

    try:
        bus = open_bus(bus_settings_from_args(args))
    except TelepickError as error:
        log.error("%s", error)
        return 1
    try:
        return asyncio.run(_scan(bus, speed=args.speed, timeout_s=args.timeout))
    except TelepickError as error:
        log.error("scan failed: %s", error)
        return 1


async def run_scan(bus, *, speed: float = 0.25, timeout_s: float = 10.0, on_progress=None):
    """Query ``robot/execute`` with the scan from the arm's current position; the final reply.

    The scan's waypoints come from the arm's reported position and the ``sim/world`` mount if
    the twin publishes one (else the default cell).
    """
    import numpy as np

    from telepick import keys
    from telepick.errors import InputError
    from telepick.messages import JointState, Trajectory
    from telepick.messages.robot_sim import ExecuteProgress, ExecuteState, World

    from .kinematics import JOINT_NAMES, RobotModel, ur5e_limits
    from .scan import scan_trajectory
    from .world import CellLayout

    cell = bus.cell
    try:
        state = await bus.subscribe(keys.robot_state(cell), JointState).next(timeout_s=timeout_s)
    except TimeoutError as error:
        raise InputError(f"no robot state on {keys.robot_state(cell)} within {timeout_s} s") from error
    layout = CellLayout()
    world_from_base = np.eye(4)
    world_from_base[:3, :3] = np.diag([1.0, -1.0, -1.0])
    world_from_base[2, 3] = layout.size_m[2]
    table_height = layout.table_height_m
    try:
        world = await bus.subscribe(keys.sim_world(cell), World).next(timeout_s=1.0)
        world_from_base = np.asarray(world.world_from_base)
        table = [b for b in world.bodies if b.name == "table_top"]
        if table and table[0].box_size_m is not None:
            table_height = float(np.asarray(table[0].world_from_body)[2, 3] + table[0].box_size_m[2] / 2)
    except TimeoutError:
        pass  # a real cell: use the default mount
    model = RobotModel()
    names = list(state.joint_names)
    start = np.asarray(state.positions_rad)[[names.index(n) for n in JOINT_NAMES]]
    times, positions, velocities = scan_trajectory(
        model, start, world_from_base=world_from_base, table_height_m=table_height, limits=ur5e_limits(), speed_fraction=speed
    )
    trajectory = Trajectory(
        stamp_nanos=state.stamp_nanos,
        joint_names=JOINT_NAMES,
        positions_rad=positions[1:],
        times_from_start_s=times[1:],
        velocities_rad_s=velocities[1:],
    )
    last = None
    async for reply in bus.query(keys.robot_execute(cell), ExecuteProgress, payload=trajectory, timeout_s=times[-1] + 30.0):
        last = reply
        if on_progress is not None:
            on_progress(reply)
    if last is None:
        raise InputError("the robot did not answer the scan")
    if last.state is not ExecuteState.SUCCEEDED:
        raise InputError(f"the scan ended {last.state.value}: {last.message}")
    return last


async def _scan(bus, *, speed: float, timeout_s: float) -> int:
    from tqdm import tqdm

    bar = tqdm(total=100, desc="scan", unit="%", leave=False)

    def on_progress(reply) -> None:
        bar.n = round(100 * reply.fraction)
        bar.refresh()

    try:
        last = await run_scan(bus, speed=speed, timeout_s=timeout_s, on_progress=on_progress)
    finally:
        bar.close()
        await bus.close()
    log.info("scan done in %.1f s", last.time_from_start_s)
    return 0
