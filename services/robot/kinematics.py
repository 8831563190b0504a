"""UR5e + Robotiq 2F-85 kinematics with Pinocchio, from the URDF shipped in ``assets/``.

Frames (all 4x4 homogeneous, ``a_from_b`` maps points in ``b`` to ``a``):

- ``base``: the URDF's ``base_link`` (the ROS convention: the DH base rotated 180 deg about z).
- ``tool0``: the flange (equals the DH flange frame).
- ``tcp``: the grasp point between the 2F-85's finger pads, ``tool0`` moved along z by
  :data:`TCP_OFFSET_M` (z = approach direction, x = the direction the fingers close along).

The gripper's six knuckle/finger joints are ``<mimic>`` joints of the driving
``robotiq_85_left_knuckle_joint``, which Pinocchio does not model, so :meth:`RobotModel.full_q`
sets them from the driving angle with the URDF's multipliers. The opening width as a function of
that angle is tabulated from the finger-tip meshes (0 rad = 85 mm open, 0.8 rad = closed).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .assets import read_mesh, robot_package_dir, robot_urdf

__all__ = [
    "DH_A",
    "DH_ALPHA",
    "DH_D",
    "GRIPPER_MAX_WIDTH_M",
    "JOINT_NAMES",
    "JointLimits",
    "LinkGeometry",
    "RobotModel",
    "TCP_OFFSET_M",
    "dh_base_from_flange",
    "ur5e_limits",
]

JOINT_NAMES = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
]

# The UR5e's published DH parameters (standard convention), metres and radians.
DH_A = np.array([0.0, -0.425, -0.3922, 0.0, 0.0, 0.0])
DH_D = np.array([0.1625, 0.0, 0.0, 0.1333, 0.0997, 0.0996])
DH_ALPHA = np.array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0])

# tool0 -> grasp point: 11 mm coupling + 134.4 mm to the middle of the closed finger pads.
TCP_OFFSET_M = 0.1454
GRIPPER_MAX_WIDTH_M = 0.085
GRIPPER_DRIVER_JOINT = "robotiq_85_left_knuckle_joint"
# Mimic joints of the 2F-85 (from the URDF): joint -> multiplier of the driving angle.
_GRIPPER_MIMIC = {
    "robotiq_85_left_knuckle_joint": 1.0,
    "robotiq_85_right_knuckle_joint": -1.0,
    "robotiq_85_left_inner_knuckle_joint": 1.0,
    "robotiq_85_right_inner_knuckle_joint": -1.0,
    "robotiq_85_left_finger_tip_joint": -1.0,
    "robotiq_85_right_finger_tip_joint": 1.0,
}
_GRIPPER_MAX_ANGLE = 0.8


def dh_base_from_flange(q: np.ndarray) -> np.ndarray:
    """Forward kinematics of the textbook DH chain: DH base -> flange (the reference)."""
    pose = np.eye(4)
    for theta, d, a, alpha in zip(np.asarray(q, dtype=float), DH_D, DH_A, DH_ALPHA, strict=True):
        ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
        pose = pose @ np.array(
            [[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]]
        )
    return pose


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits of the arm, in :data:`JOINT_NAMES` order."""

    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray


def ur5e_limits(*, acceleration_rad_s2: float | list[float] = 40.0) -> JointLimits:
    """The UR5e's limits: position and velocity from the URDF (UR's manual), acceleration given.

    UR publishes no joint acceleration limit; 40 rad/s^2 is the controller's accepted maximum
    (ur_rtde's ``UR_JOINT_ACCELERATION_MAX``), the default here.
    """
    lower = np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
    return JointLimits(
        lower_rad=lower,
        upper_rad=-lower,
        velocity_rad_s=np.full(6, np.pi),
        acceleration_rad_s2=np.broadcast_to(np.asarray(acceleration_rad_s2, dtype=float), (6,)).copy(),
    )


@dataclass(frozen=True)
class LinkGeometry:
    """One collision mesh of the robot: its name, file and body frame."""

    name: str
    mesh_path: str
    vertices: np.ndarray  # in the geometry's own frame
    triangles: np.ndarray


class RobotModel:
    """Pinocchio model of the UR5e with a 2F-85; FK, IK, gripper width and link placements."""

    def __init__(self, *, tcp_offset_m: float = TCP_OFFSET_M) -> None:
        import pinocchio as pin

        self._pin = pin
        urdf = str(robot_urdf())
        self.model = pin.buildModelFromUrdf(urdf)
        self.data = self.model.createData()
        self.geometry = pin.buildGeomFromUrdf(
            self.model, urdf, pin.GeometryType.COLLISION, package_dirs=[str(robot_package_dir())]
        )
        self.geometry_data = pin.GeometryData(self.geometry)
        self.tool0_from_tcp = np.eye(4)
        self.tool0_from_tcp[2, 3] = tcp_offset_m
        self._arm_q = [self.model.joints[self.model.getJointId(n)].idx_q for n in JOINT_NAMES]
        self._gripper_q = {
            self.model.joints[self.model.getJointId(n)].idx_q: k for n, k in _GRIPPER_MIMIC.items()
        }
        self._tool0 = self.model.getFrameId("tool0")
        self._arm_v = [self.model.joints[self.model.getJointId(n)].idx_v for n in JOINT_NAMES]

    # -- configuration ---------------------------------------------------------------------
    def full_q(self, arm_q: np.ndarray, gripper_angle_rad: float = 0.0) -> np.ndarray:
        """The model's 12-vector from six arm angles and the 2F-85's driving angle."""
        q = np.zeros(self.model.nq)
        q[self._arm_q] = arm_q
        for index, multiplier in self._gripper_q.items():
            q[index] = multiplier * gripper_angle_rad
        return q

    # -- forward kinematics ----------------------------------------------------------------
    def base_from_tool0(self, arm_q: np.ndarray) -> np.ndarray:
        """Flange pose in ``base_link``."""
        pin = self._pin
        pin.framesForwardKinematics(self.model, self.data, self.full_q(arm_q))
        return self.data.oMf[self._tool0].homogeneous.copy()

    def base_from_tcp(self, arm_q: np.ndarray) -> np.ndarray:
        """Grasp-point pose in ``base_link``."""
        return self.base_from_tool0(arm_q) @ self.tool0_from_tcp

    def joint_origins(self, arm_q: np.ndarray) -> np.ndarray:
        """Positions (6x3, in ``base_link``) of the six arm joints' frames."""
        pin = self._pin
        pin.forwardKinematics(self.model, self.data, self.full_q(arm_q))
        return np.array([self.data.oMi[self.model.getJointId(n)].translation for n in JOINT_NAMES])

    @cached_property
    def link_geometries(self) -> list[LinkGeometry]:
        """Every collision mesh of arm and gripper (read once)."""
        out = []
        for obj in self.geometry.geometryObjects:
            vertices, triangles = read_mesh(obj.meshPath)
            out.append(LinkGeometry(obj.name, obj.meshPath, vertices * np.asarray(obj.meshScale), triangles))
        return out

    def link_poses(self, arm_q: np.ndarray, gripper_angle_rad: float = 0.0) -> list[np.ndarray]:
        """``base_from_geometry`` of each of :attr:`link_geometries`, in the same order."""
        pin = self._pin
        q = self.full_q(arm_q, gripper_angle_rad)
        pin.framesForwardKinematics(self.model, self.data, q)
        pin.updateGeometryPlacements(self.model, self.data, self.geometry, self.geometry_data)
        return [placement.homogeneous.copy() for placement in self.geometry_data.oMg]

    # -- inverse kinematics ----------------------------------------------------------------
    def inverse_kinematics(
        self,
        base_from_target: np.ndarray,
        *,
        tool0_from_target: np.ndarray | None = None,
        seed: np.ndarray,
        limits: JointLimits | None = None,
        iterations: int = 200,
        tolerance: float = 1e-6,
    ) -> np.ndarray | None:
        """Arm angles that put ``tool0 @ tool0_from_target`` at ``base_from_target``, or None.

        Damped least squares on the 6-D pose error (``log6``) from ``seed``; the result keeps
        the seed's branch (elbow, wrist), which is what a smooth path needs.
        """
        pin = self._pin
        limits = limits or ur5e_limits()
        offset = pin.SE3(np.eye(4) if tool0_from_target is None else tool0_from_target)
        goal = pin.SE3(base_from_target)
        q = np.array(seed, dtype=float)
        for _ in range(iterations):
            full = self.full_q(q)
            pin.framesForwardKinematics(self.model, self.data, full)
            current = self.data.oMf[self._tool0] * offset
            error = pin.log6(current.actInv(goal)).vector
            if np.linalg.norm(error) < tolerance:
                return q if np.all((q >= limits.lower_rad) & (q <= limits.upper_rad)) else None
            jacobian = pin.computeFrameJacobian(self.model, self.data, full, self._tool0, pin.LOCAL)
            jacobian = pin.Jlog6(current.actInv(goal)) @ offset.inverse().toActionMatrix() @ jacobian
            jacobian = jacobian[:, self._arm_v]
            damping = 1e-4
            step = jacobian.T @ np.linalg.solve(jacobian @ jacobian.T + damping * np.eye(6), error)
            q = q + np.clip(step, -0.3, 0.3)
        return None

    # -- gripper ---------------------------------------------------------------------------
    @cached_property
    def _width_table(self) -> tuple[np.ndarray, np.ndarray]:
        """Opening width (m) between the finger-tip meshes for driving angles 0..0.8 rad."""
        pin = self._pin
        angles = np.linspace(0.0, _GRIPPER_MAX_ANGLE, 41)
        geometries = {g.name: g for g in self.link_geometries}
        left = geometries["robotiq_85_left_finger_tip_link_0"]
        right = geometries["robotiq_85_right_finger_tip_link_0"]
        names = [g.name for g in self.link_geometries]
        i_left, i_right = names.index(left.name), names.index(right.name)
        base = self.model.getFrameId("robotiq_85_base_link")
        widths = []
        for angle in angles:
            poses = self.link_poses(np.zeros(6), angle)
            base_inv = np.linalg.inv(self.data.oMf[base].homogeneous)
            pl = base_inv @ poses[i_left]
            pr = base_inv @ poses[i_right]
            x_left = (left.vertices @ pl[:3, :3].T + pl[:3, 3])[:, 0].min()
            x_right = (right.vertices @ pr[:3, :3].T + pr[:3, 3])[:, 0].max()
            widths.append(max(x_left - x_right, 0.0))
        pin.framesForwardKinematics(self.model, self.data, self.full_q(np.zeros(6)))
        return angles, np.array(widths)

    def gripper_angle(self, width_m: float) -> float:
        """Driving angle that opens the fingers to ``width_m`` (clamped to 0..85 mm)."""
        angles, widths = self._width_table
        return float(np.interp(np.clip(width_m, widths[-1], widths[0]), widths[::-1], angles[::-1]))

    def gripper_width(self, angle_rad: float) -> float:
        """Opening width at a driving angle."""
        angles, widths = self._width_table
        return float(np.interp(angle_rad, angles, widths))
