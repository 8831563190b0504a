"""Every message on the bus, one pydantic model per payload schema."""

from .base import Message, NDArray, Pose, Struct, array_field, array_from_wire, array_to_wire
from .detector import DetectRequest
from .objectdb import GraspsUpdate, ObjectChange, ObjectInfo, ObjectList
from .perception import Detection, Detections, FrameStats, ObjectTemplate, TemplateGrasps
from .planner import PickRequest, PlaceRequest, PlanProgress
from .robot import JointState, RobotMode, SafetyStatus, Trajectory
from .robot_sim import (
    Body,
    ExecuteProgress,
    ExecuteState,
    GripperCommand,
    GripperState,
    StopCommand,
    World,
)
from .sensors import CameraIntrinsics, Mesh, PointCloud, RGBDFrame
from .system import Health, LogEvent, ServiceState

__all__ = [
    "Body",
    "CameraIntrinsics",
    "DetectRequest",
    "Detection",
    "Detections",
    "ExecuteProgress",
    "ExecuteState",
    "FrameStats",
    "GripperCommand",
    "GripperState",
    "Health",
    "JointState",
    "LogEvent",
    "Mesh",
    "Message",
    "NDArray",
    "GraspsUpdate",
    "ObjectChange",
    "ObjectInfo",
    "ObjectList",
    "ObjectTemplate",
    "PickRequest",
    "PlaceRequest",
    "PlanProgress",
    "PointCloud",
    "Pose",
    "RGBDFrame",
    "RobotMode",
    "SafetyStatus",
    "ServiceState",
    "StopCommand",
    "TemplateGrasps",
    "Struct",
    "Trajectory",
    "World",
    "array_field",
    "array_from_wire",
    "array_to_wire",
]
