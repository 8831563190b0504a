"""RGB-D rendering of the twin with Open3D's CPU ray casting, and the stereo depth model.

:class:`TwinRenderer` keeps two ray-casting scenes: the static one (cell, table, resting
objects; rebuilt only when the world's version changes) and a dynamic one (arm, gripper and a
held object; rebuilt per frame, and only cast when it is in view). One ray per pixel gives the
ideal z-depth, the surface normal and the body hit; :func:`shade` makes the colour (Lambertian
under the cell's lights) and :func:`stereo_depth` the measured depth of a ZED-mini-like stereo
camera:

- disparity ``d = f B / z`` gets Gaussian noise, so the depth error grows with ``z^2``
  (``sigma_z = z^2 sigma_d / (f B)``),
- surfaces seen at grazing incidence lose their depth (a ramp between two angles),
- depth edges (a relative jump to a neighbour) have none, nor pixels the right camera cannot see
  (the left-right ordering test along each row),
- depth outside ``[min_depth_m, max_depth_m]`` is invalid (0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from telepick.messages import CameraIntrinsics
from telepick.robot.kinematics import RobotModel
from telepick.robot.world import CellWorld

from .config import DepthNoiseSettings, HandEyeSettings, LightingSettings, SimCameraSettings

__all__ = [
    "RenderResult",
    "TwinRenderer",
    "depth_sigma_m",
    "hand_eye",
    "intrinsics_of",
    "shade",
    "stereo_depth",
]

_INVALID = np.uint32(0xFFFFFFFF)
_ARM_RGB = (0.72, 0.75, 0.78)
_GRIPPER_RGB = (0.12, 0.12, 0.13)


def intrinsics_of(camera: SimCameraSettings) -> CameraIntrinsics:
    return CameraIntrinsics(
        width=camera.width, height=camera.height, fx=camera.fx, fy=camera.fy, cx=camera.cx, cy=camera.cy
    )


def _rpy(rpy_deg: tuple[float, float, float]) -> np.ndarray:
    r, p, y = np.deg2rad(rpy_deg)
    rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


def hand_eye(settings: HandEyeSettings) -> tuple[np.ndarray, np.ndarray]:
    """``(nominal, true)`` ``tool0_from_camera``: the calibration, and the mount as it really is.

    The error has the configured size, in directions drawn from ``error_seed``.
    """
    nominal = np.eye(4)
    nominal[:3, :3] = _rpy(settings.rotation_rpy_deg)
    nominal[:3, 3] = settings.translation_m
    rng = np.random.default_rng(settings.error_seed)
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift /= np.linalg.norm(shift)
    angle = np.deg2rad(settings.error_rotation_deg)
    skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    error = np.eye(4)
    error[:3, :3] = np.eye(3) + np.sin(angle) * skew + (1 - np.cos(angle)) * skew @ skew
    error[:3, 3] = shift * settings.error_translation_m
    return nominal, nominal @ error


def depth_sigma_m(depth_m: np.ndarray, *, fx: float, noise: DepthNoiseSettings) -> np.ndarray:
    """The model's depth standard deviation at each depth: ``z^2 sigma_d / (f B)``."""
    return np.asarray(depth_m) ** 2 * noise.disparity_sigma_px / (fx * noise.baseline_m)


@dataclass(frozen=True)
class RenderResult:
    """Ideal geometry of one view (before the sensor model)."""

    depth_m: np.ndarray  # HxW z-depth, inf where no surface
    normals: np.ndarray  # HxWx3 world-frame unit normals as the meshes have them
    albedo: np.ndarray  # HxWx3 linear 0..1
    origin: np.ndarray  # 3, the camera centre in the world
    directions: np.ndarray  # (H*W)x3 world-frame ray directions with unit camera z
    cos_incidence: np.ndarray  # HxW |cos| of the angle between ray and normal
    facing: np.ndarray  # H*W, +1/-1: the sign that turns each normal towards the camera
    robot_pixels: int  # pixels showing the arm or gripper

    @property
    def points(self) -> np.ndarray:
        """HxWx3 world-frame hit points (the camera centre where nothing was hit)."""
        t = np.where(np.isfinite(self.depth_m), self.depth_m, 0.0).reshape(-1, 1)
        return (self.origin + self.directions * t).reshape(self.depth_m.shape + (3,))


class TwinRenderer:
    """Ray-casts the twin from a camera pose; keeps the static scene between frames."""

    def __init__(self, camera: SimCameraSettings, *, model: RobotModel | None = None) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.camera = camera
        self.model = model if model is not None or not camera.render_robot else RobotModel()
        h, w = camera.height, camera.width
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        # Directions with z = 1 in the camera frame, so that t_hit is the z-depth.
        directions = np.stack(
            [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones_like(u)], axis=-1
        ).reshape(-1, 3)
        self._directions = directions.astype(np.float32)
        self._inverse_norm = (1.0 / np.linalg.norm(directions, axis=1)).astype(np.float32)
        self._rays = np.empty((h * w, 6), dtype=np.float32)
        self._static_version: int | None = None
        self._static_names: tuple[str, ...] = ()
        self._static = None
        self._static_albedo = np.zeros((0, 3))
        self.last_robot_pixels = 0

    # -- scenes ----------------------------------------------------------------------------
    def _build(self, meshes: list[tuple[np.ndarray, np.ndarray]]):
        scene = self._o3d.t.geometry.RaycastingScene()
        for vertices, triangles in meshes:
            scene.add_triangles(
                np.ascontiguousarray(vertices, dtype=np.float32), np.ascontiguousarray(triangles, dtype=np.uint32)
            )
        return scene

    def _ensure_static(self, world: CellWorld) -> None:
        names = tuple(b.name for b in world.bodies if b.name != world.holding)
        if self._static is not None and self._static_version == world.version and self._static_names == names:
            return
        bodies = [b for b in world.bodies if b.name != world.holding]
        self._static = self._build([(b.vertices_in_world(), b.triangles) for b in bodies])
        self._static_albedo = np.array([b.colour_rgb for b in bodies], dtype=np.float32)
        self._static_version, self._static_names = world.version, names

    def _dynamic_meshes(
        self, world: CellWorld, arm_q: np.ndarray | None, gripper_angle_rad: float
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[tuple[float, float, float]]]:
        meshes, colours = [], []
        if self.camera.render_robot and arm_q is not None and self.model is not None:
            poses = self.model.link_poses(arm_q, gripper_angle_rad)
            for link, pose in zip(self.model.link_geometries, poses, strict=True):
                world_from_link = world.world_from_base @ pose
                meshes.append((link.vertices @ world_from_link[:3, :3].T + world_from_link[:3, 3], link.triangles))
                colours.append(_GRIPPER_RGB if "robotiq" in link.name else _ARM_RGB)
        if world.holding is not None:
            body = world.body(world.holding)
            meshes.append((body.vertices_in_world(), body.triangles))
            colours.append(body.colour_rgb)
        return meshes, colours

    def _in_view(self, vertices: np.ndarray, world_from_camera: np.ndarray) -> bool:
        c = (vertices - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
        front = c[:, 2] > 1e-3
        if not front.any():
            return False
        c = c[front]
        u = self.camera.fx * c[:, 0] / c[:, 2] + self.camera.cx
        v = self.camera.fy * c[:, 1] / c[:, 2] + self.camera.cy
        margin = 0.02 * self.camera.width
        return bool(np.any((u > -margin) & (u < self.camera.width + margin) & (v > -margin) & (v < self.camera.height + margin)))

    # -- rendering -------------------------------------------------------------------------
    def render(
        self,
        world_from_camera: np.ndarray,
        world: CellWorld,
        *,
        arm_q: np.ndarray | None = None,
        gripper_angle_rad: float = 0.0,
    ) -> RenderResult:
        """Cast one ray per pixel from ``world_from_camera`` (optical frame) into the twin."""
        o3d = self._o3d
        h, w = self.camera.height, self.camera.width
        self._ensure_static(world)
        # einsum: much faster than matmul (BLAS) for N x 3 by 3 x 3 on a busy machine.
        directions = np.einsum("ij,kj->ik", self._directions, world_from_camera[:3, :3].astype(np.float32))
        rays = self._rays
        rays[:, :3] = world_from_camera[:3, 3]
        rays[:, 3:] = directions
        tensor = o3d.core.Tensor.from_numpy(rays)
        hit = self._static.cast_rays(tensor)
        t = hit["t_hit"].numpy()
        ids = hit["geometry_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        # Albedo by body; the extra last row (black) is for rays that hit nothing.
        palette = np.vstack([self._static_albedo, np.zeros((1, 3), np.float32)])
        body = np.minimum(ids, len(palette) - 1)
        robot_pixels = 0
        meshes, colours = self._dynamic_meshes(world, arm_q, gripper_angle_rad)
        if meshes and any(self._in_view(v, world_from_camera) for v, _ in meshes):
            dynamic = self._build(meshes).cast_rays(tensor)
            t2, ids2 = dynamic["t_hit"].numpy(), dynamic["geometry_ids"].numpy()
            closer = (ids2 != _INVALID) & (t2 < t)
            if closer.any():
                offset = len(palette)
                palette = np.vstack([palette, np.asarray(colours, dtype=np.float32)])
                t = np.where(closer, t2, t)
                normals = np.where(closer[:, None], dynamic["primitive_normals"].numpy(), normals)
                body = np.where(closer, ids2.astype(np.int64) + offset, body)
                held = len(colours) - 1 if world.holding is not None else -1
                robot_pixels = int(np.count_nonzero(closer & (ids2 != held)))
        albedo = palette[body]
        self.last_robot_pixels = robot_pixels
        # cos of the incidence; the normals' sign is fixed in shading (they face the camera).
        cos = np.einsum("ij,ij->i", normals, directions) * self._inverse_norm
        return RenderResult(
            depth_m=t.reshape(h, w),
            normals=normals.reshape(h, w, 3),
            albedo=albedo.reshape(h, w, 3),
            origin=world_from_camera[:3, 3].astype(np.float32),
            directions=directions,
            cos_incidence=np.abs(cos).reshape(h, w),
            facing=np.where(cos > 0, np.float32(-1.0), np.float32(1.0)),
            robot_pixels=robot_pixels,
        )


_GAMMA_LUT = np.round(255.0 * np.linspace(0.0, 1.0, 4096) ** (1 / 2.2)).astype(np.float32)


class _NoiseBank:
    """Pre-drawn random numbers; each frame reads a window at a random offset (cheap)."""

    def __init__(self, size: int, rng: np.random.Generator) -> None:
        self.normal = rng.standard_normal(2 * size, dtype=np.float32)
        self.uniform = rng.random(2 * size, dtype=np.float32)
        self.size = size

    def window(self, kind: str, size: int, rng: np.random.Generator) -> np.ndarray:
        bank = self.normal if kind == "normal" else self.uniform
        if size > self.size:
            return rng.standard_normal(size, dtype=np.float32) if kind == "normal" else rng.random(size, dtype=np.float32)
        start = int(rng.integers(0, len(bank) - size))
        return bank[start : start + size]


_BANKS: dict[int, _NoiseBank] = {}


def _noise(kind: str, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    size = int(np.prod(shape))
    bank = _BANKS.get(size)
    if bank is None:
        bank = _BANKS[size] = _NoiseBank(size, np.random.default_rng(int(rng.integers(2**32))))
    return bank.window(kind, size, rng).reshape(shape)


def shade(result: RenderResult, lighting: LightingSettings, rng: np.random.Generator) -> np.ndarray:
    """8-bit RGB: Lambertian albedo under ambient + point lights, gamma-encoded, sensor noise."""
    h, w = result.depth_m.shape
    normals = result.normals.reshape(-1, 3)
    t = np.where(np.isfinite(result.depth_m), result.depth_m, np.float32(0.0)).reshape(-1)
    # Hit point p = o + t d. For a light at L: n.(L - p) = n.(L - o) - t n.d and
    # |L - p|^2 = |L - o|^2 - 2 t (L - o).d + t^2 |d|^2, so no N x 3 temporaries per light.
    n_dot_d = np.einsum("ij,ij->i", normals, result.directions)
    d_dot_d = np.einsum("ij,ij->i", result.directions, result.directions)
    irradiance = np.full(h * w, lighting.ambient, dtype=np.float32)
    for light in lighting.lights_m:
        offset = np.asarray(light, dtype=np.float32) - result.origin
        n_dot_l = (np.einsum("ij,j->i", normals, offset) - t * n_dot_d) * result.facing
        squared = np.float32(offset @ offset) - 2 * t * np.einsum("ij,j->i", result.directions, offset) + t * t * d_dot_d
        irradiance += np.float32(lighting.light_intensity) * np.maximum(n_dot_l, 0.0) / (np.sqrt(squared) + np.float32(1e-6))
    linear = result.albedo.reshape(-1, 3) * irradiance[:, None]
    image = _GAMMA_LUT[np.clip(linear * 4095.0, 0, 4095).astype(np.int32)]  # sRGB-like gamma
    if lighting.colour_noise_sigma > 0:
        image += _noise("normal", image.shape, rng) * np.float32(lighting.colour_noise_sigma)
    return np.clip(image + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3)


def stereo_depth(
    result: RenderResult, camera: SimCameraSettings, rng: np.random.Generator
) -> np.ndarray:
    """Measured depth (uint16, ``camera.depth_scale`` units per metre, 0 = none)."""
    noise = camera.noise
    z = result.depth_m
    valid = np.isfinite(z) & (z > 1e-6)
    focal_baseline = np.float32(camera.fx * noise.baseline_m)
    disparity = np.where(valid, focal_baseline / np.where(valid, z, np.float32(1.0)), np.float32(0.0))
    # Edges: a relative depth jump to a 4-neighbour (stereo matching fails across them).
    if noise.edge_jump > 0:
        zz = np.where(valid, z, np.inf)
        jump = np.zeros_like(valid)
        for axis in (0, 1):
            a, b = np.moveaxis(zz, axis, 0)[1:], np.moveaxis(zz, axis, 0)[:-1]
            with np.errstate(invalid="ignore"):
                step = np.abs(a - b) > noise.edge_jump * np.minimum(a, b)
            j = np.moveaxis(jump, axis, 0)
            j[1:] |= step
            j[:-1] |= step
        valid &= ~jump
    # Stereo occlusion: the right camera (at +x) sees pixel u at u - d; a pixel to its right
    # that lands further left in the right image hides it.
    if noise.stereo_occlusion:
        columns = np.arange(z.shape[1], dtype=np.float32)[None, :]
        right_u = np.where(disparity > 0, columns - disparity, np.inf)
        hidden_by = np.minimum.accumulate(right_u[:, ::-1], axis=1)[:, ::-1]
        hidden_by = np.concatenate([hidden_by[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
        valid &= ~(hidden_by < right_u - 0.5)
    # Grazing incidence: a ramp of hole probability between the two angles.
    start, full = np.cos(np.deg2rad(noise.grazing_start_deg)), np.cos(np.deg2rad(noise.grazing_full_deg))
    if start > full:
        drop = np.clip((start - result.cos_incidence) / (start - full), 0.0, 1.0)
        valid &= _noise("uniform", z.shape, rng) >= drop
    noisy = disparity + _noise("normal", z.shape, rng) * np.float32(noise.disparity_sigma_px)
    valid &= noisy > 0
    depth = np.where(valid, focal_baseline / np.where(valid, noisy, 1.0), 0.0)
    valid &= (depth >= noise.min_depth_m) & (depth <= noise.max_depth_m)
    scaled = np.rint(depth * camera.depth_scale)
    valid &= scaled < 65535
    return np.where(valid, scaled, 0).astype(np.uint16)
