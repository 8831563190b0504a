"""Settings of the robot service (every default lives here; env: ``TELEPICK_ROBOT_*``)."""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from telepick.config import ServiceSettings

from .kinematics import TCP_OFFSET_M
from .scan import HOME_POSITIONS_RAD

__all__ = ["LimitSettings", "RobotSettings", "SimSettings", "SupervisionSettings", "URSettings", "WorldSettings"]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LimitSettings(_Section):
    """Joint limits the driver enforces (position and velocity are the UR5e's own)."""

    acceleration_rad_s2: float = Field(
        default=40.0, gt=0, le=40.0, description="Per-joint acceleration limit (UR accepts up to 40)"
    )
    velocity_fraction: float = Field(
        default=1.0, gt=0, le=1.0, description="Share of the UR5e's pi rad/s allowed (reduced mode)"
    )


class WorldSettings(_Section):
    """The twin's cell and the objects placed on its table."""

    seed: int = Field(default=0, ge=0, description="Seed of the object placement")
    object_count: int = Field(default=5, ge=0, le=12)
    object_names: list[str] | None = Field(default=None, description="Meshes to draw from (default: all)")
    table_height_m: float = Field(default=0.40, gt=0.1, lt=0.8)


class SimSettings(_Section):
    """The ``sim`` driver."""

    control_rate_hz: float = Field(default=500.0, ge=125.0, le=2000.0)
    initial_positions_rad: list[float] = Field(default_factory=lambda: list(HOME_POSITIONS_RAD), min_length=6, max_length=6)
    start_tolerance_rad: float = Field(default=0.01, gt=0, description="How far a t=0 waypoint may be from the arm")
    world: WorldSettings = Field(default_factory=WorldSettings)


class URSettings(_Section):
    """The ``ur`` driver: where the controller is, how to stream, how to recover."""

    host: str = Field(default="127.0.0.1", description="The controller (or URSim, or telepick emulate-ur)")
    dashboard_port: int = Field(default=29999, gt=0, lt=65536)
    gripper_port: int = Field(default=63352, gt=0, lt=65536, description="Robotiq URCap socket")
    servo_rate_hz: float = Field(default=500.0, ge=50.0, le=500.0, description="servoJ setpoints per second")
    servo_lookahead_s: float = Field(default=0.1, ge=0.03, le=0.2, description="servoJ lookahead_time")
    servo_gain: float = Field(default=300.0, ge=100.0, le=2000.0, description="servoJ gain")
    stop_deceleration_rad_s2: float = Field(default=10.0, gt=0, le=40.0)
    start_tolerance_rad: float = Field(default=0.01, gt=0)
    settle_tolerance_rad: float = Field(default=1e-3, gt=0, description="Final error that counts as arrived")
    stale_after_s: float = Field(default=0.2, gt=0, description="No new controller timestamp this long = stale")
    stall_grace_s: float = Field(default=1.0, ge=0, description="How long stalled data may resume before a reconnect")
    protective_stop_wait_s: float = Field(default=5.0, ge=0, description="Wait before unlocking (the controller refuses earlier)")
    connect_timeout_s: float = Field(default=15.0, gt=0, description="A worker call that takes longer kills the worker")
    step_timeout_s: float = Field(default=10.0, gt=0, description="Longest wait of one recovery step")
    command_timeout_s: float = Field(default=2.0, gt=0, description="Dashboard and gripper socket replies")
    retry_s: float = Field(default=1.0, ge=0, description="Pause before a failed recovery is retried")
    rtde_watchdog_hz: float = Field(default=0.0, ge=0, description="ur-rtde setWatchdog frequency; 0 = off (see URSIM.md)")
    remote_control_check: bool = Field(default=True, description="Refuse a controller in local mode (PolyScope >= 5.6)")
    auto_recover: bool = True


class SupervisionSettings(_Section):
    """Checks on every command, whatever the driver (see :mod:`telepick.robot.supervision`)."""

    position_lower_rad: list[float] | None = Field(default=None, min_length=6, max_length=6, description="Soft joint limits (default: the UR5e's)")
    position_upper_rad: list[float] | None = Field(default=None, min_length=6, max_length=6)
    speed_scaling_cap: float = Field(default=1.0, gt=0, le=1.0, description="Share of the velocity limits a trajectory may use")
    workspace_min_m: tuple[float, float, float] | None = Field(default=None, description="TCP box in base_link (None: no box)")
    workspace_max_m: tuple[float, float, float] | None = None
    check_rate_hz: float = Field(default=100.0, gt=0, le=1000.0, description="Samples per second for the box check")
    heartbeat: Literal["off", "auto", "required"] = Field(
        default="auto", description="auto: armed by the first heartbeat; required: no motion without one"
    )
    heartbeat_timeout_s: float = Field(default=0.5, gt=0, description="Heartbeat silence that stops the arm")


class RobotSettings(ServiceSettings):
    """The robot service: driver choice, rates, limits, and the sim driver's twin."""

    service_name: ClassVar[str] = "robot"

    driver: Literal["sim", "ur"] = "sim"
    state_rate_hz: float = Field(default=250.0, ge=125.0, le=500.0, description="JointState publish rate")
    world_rate_hz: float = Field(default=10.0, gt=0, le=100.0, description="sim/world publish rate")
    progress_rate_hz: float = Field(default=10.0, gt=0, le=100.0, description="robot/execute progress replies")
    tcp_offset_m: float = Field(default=TCP_OFFSET_M, ge=0, le=0.3, description="tool0 -> grasp point along z")
    limits: LimitSettings = Field(default_factory=LimitSettings)
    sim: SimSettings = Field(default_factory=SimSettings)
    ur: URSettings = Field(default_factory=URSettings)
    supervision: SupervisionSettings = Field(default_factory=SupervisionSettings)
