"""The one interface every robot driver implements (``sim`` here, ``ur`` for the real arm).

The service only talks to a :class:`RobotDriver`: it feeds trajectories, stop and gripper
commands in and publishes what :meth:`RobotDriver.state` says. A driver runs its own control
loop in :meth:`RobotDriver.run` (a task the service starts) and calls ``on_state`` at its state
rate.
"""

from __future__ import annotations

import asyncio
from abc import ABC, abstractmethod
from collections.abc import AsyncIterator, Callable
from typing import Any

from telepick.messages import JointState, Trajectory
from telepick.messages.robot_sim import ExecuteProgress, ExecuteState, GripperCommand, GripperState

__all__ = ["RobotDriver", "StateCallback", "follow_motion"]

StateCallback = Callable[[JointState], None]


class RobotDriver(ABC):
    """Execute joint trajectories, stop, drive the gripper, report state."""

    joint_names: list[str]

    @abstractmethod
    def state(self) -> JointState:
        """The arm's state now (positions, velocities, TCP pose, gripper)."""

    @abstractmethod
    def validate(self, trajectory: Trajectory) -> None:
        """Raise :class:`~telepick.robot.trajectory.TrajectoryRejected` if it cannot be run."""

    @abstractmethod
    def execute(self, trajectory: Trajectory) -> AsyncIterator[ExecuteProgress]:
        """Run a trajectory: yields ``running`` progress, then exactly one final outcome.

        Raises :class:`~telepick.robot.trajectory.TrajectoryRejected` before moving if the
        trajectory is refused.
        """

    @abstractmethod
    def stop(self, reason: str = "") -> None:
        """Halt the arm within one control cycle; a running trajectory ends ``stopped``."""

    @abstractmethod
    async def gripper(self, command: GripperCommand) -> GripperState:
        """Move the fingers; returns once they stop (at the width or on an object)."""

    @abstractmethod
    async def run(self, on_state: StateCallback) -> None:
        """The control loop; runs until cancelled, calling ``on_state`` at the state rate."""


async def follow_motion(
    motion: Any, progress: Callable[[Any, ExecuteState, str], ExecuteProgress], period_s: float
) -> AsyncIterator[ExecuteProgress]:
    """A motion's replies: accepted, then progress every ``period_s`` until done, then its outcome.

    ``motion`` has ``done`` (an asyncio.Event), ``outcome`` and ``message``; ``progress``
    makes one reply of it (each driver knows its own clock and joint positions).
    """
    yield progress(motion, ExecuteState.RUNNING, "accepted")
    while not motion.done.is_set():
        try:
            await asyncio.wait_for(motion.done.wait(), period_s)
        except TimeoutError:
            yield progress(motion, ExecuteState.RUNNING, "")
    yield progress(motion, motion.outcome, motion.message)
