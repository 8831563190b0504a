"""Every message on the bus, one pydantic model per payload schema."""

from .base import Message, NDArray, Pose, Struct, array_field, array_from_wire, array_to_wire
from .perception import Detection, Detections, FrameStats, ObjectTemplate
from .robot import JointState, RobotMode, SafetyStatus, Trajectory
from .sensors import CameraIntrinsics, Mesh, PointCloud, RGBDFrame
from .system import Health, LogEvent, ServiceState

__all__ = [
    "CameraIntrinsics",
    "Detection",
    "Detections",
    "FrameStats",
    "Health",
    "JointState",
    "LogEvent",
    "Mesh",
    "Message",
    "NDArray",
    "ObjectTemplate",
    "PointCloud",
    "Pose",
    "RGBDFrame",
    "RobotMode",
    "SafetyStatus",
    "ServiceState",
    "Struct",
    "Trajectory",
    "array_field",
    "array_from_wire",
    "array_to_wire",
]
