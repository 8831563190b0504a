"""RGB-D rendering of the twin with Open3D's CPU ray casting, and the stereo depth model.

:class:`TwinRenderer` keeps two ray-casting scenes: the static one (cell, table, resting
objects; rebuilt only when the world's version changes) and a dynamic one (arm, gripper and a
held object; rebuilt per frame from the parts inside the view, and only cast when one is). One
ray per pixel gives the ideal z-depth, the surface normal and the body hit; :func:`shade` makes
the colour (Lambertian under the cell's lights) and :func:`stereo_depth` the measured depth of a
ZED-mini-like stereo camera:

- disparity ``d = f B / z`` gets Gaussian noise, so the depth error grows with ``z^2``
  (``sigma_z = z^2 sigma_d / (f B)``),
- surfaces seen at grazing incidence lose their depth (a ramp between two angles),
- depth edges (a relative jump to a neighbour) have none, nor pixels the right camera cannot see
  (the left-right ordering test along each row),
- depth outside ``[min_depth_m, max_depth_m]`` is invalid (0).

Speed (a frame must take well under 33 ms at 640x480): the rays are a fixed grid in the camera
frame (``z = 1``, so that ``t_hit`` is the z-depth) turned into the world by one small matrix
product per frame and cast with Open3D's threaded ``cast_rays``; everything after is a few
whole-image numpy passes in float32 (no Python loop over pixels), with the per-light terms
expanded so that no N x 3 temporaries are needed, pre-drawn noise, and the thresholds of the
random tests folded into the pre-drawn numbers. :class:`~telepick.capture.source.SimCamera`
runs :func:`shade` and :func:`stereo_depth` on two threads (numpy releases the GIL).
"""

from __future__ import annotations

import threading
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
_FAR_M = np.float32(100.0)  # stands in for "no hit" (inf) in the shading arithmetic
_GAMMA = np.float32(1 / 2.2)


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
class RayGrid:
    """One ray per pixel in the camera frame, ``z = 1`` (read-only, shared by every frame)."""

    x: np.ndarray  # W float32, (u - cx) / fx of each column
    y: np.ndarray  # H float32, (v - cy) / fy of each row
    camera: np.ndarray  # (H*W)x3 float32 (x, y, 1)
    norm2: np.ndarray  # H*W |d|^2
    inverse_norm: np.ndarray  # H*W 1/|d|

    @classmethod
    def of(cls, camera: SimCameraSettings) -> RayGrid:
        x = (np.arange(camera.width, dtype=np.float64) - camera.cx) / camera.fx
        y = (np.arange(camera.height, dtype=np.float64) - camera.cy) / camera.fy
        u, v = np.meshgrid(x, y)
        directions = np.stack([u, v, np.ones_like(u)], axis=-1).reshape(-1, 3)
        norm2 = np.einsum("ij,ij->i", directions, directions)
        arrays = [x, y, directions, norm2, 1.0 / np.sqrt(norm2)]
        arrays = [np.ascontiguousarray(a, dtype=np.float32) for a in arrays]
        for array in arrays:
            array.flags.writeable = False
        return cls(*arrays)

    def directions_into(self, rays: np.ndarray, rotation: np.ndarray) -> None:
        """Write ``rotation @ (x, y, 1)`` of every pixel into ``rays`` (HxWx3, any strides).

        Row by column sums of two short vectors: no BLAS (whose threads spin on a busy
        machine) and no N x 3 temporaries.
        """
        for k in range(3):
            np.add((self.x * rotation[k, 0] + rotation[k, 2])[None, :], (self.y * rotation[k, 1])[:, None], out=rays[:, :, k])


@dataclass(frozen=True)
class RenderResult:
    """Ideal geometry of one view (before the sensor model)."""

    depth_m: np.ndarray  # HxW float32 z-depth, inf where no surface
    normals: np.ndarray  # HxWx3 world-frame unit normals as the meshes have them
    body: np.ndarray  # HxW index into ``palette`` (its last static row, black: nothing hit)
    palette: np.ndarray  # Kx3 float32 linear albedo 0..1 of the bodies
    origin: np.ndarray  # 3, the camera centre in the world
    rotation: np.ndarray  # 3x3 world_from_camera rotation
    n_dot_d: np.ndarray  # HxW normal . world ray direction (unit camera z)
    cos_incidence: np.ndarray  # HxW |cos| of the angle between ray and normal
    robot_pixels: int  # pixels showing the arm or gripper
    grid: RayGrid

    @property
    def albedo(self) -> np.ndarray:
        """HxWx3 linear 0..1 albedo of what each pixel sees."""
        return self.palette[self.body]

    @property
    def directions(self) -> np.ndarray:
        """(H*W)x3 world-frame ray directions with unit camera z."""
        h, w = self.depth_m.shape
        directions = np.empty((h, w, 3), dtype=np.float32)
        self.grid.directions_into(directions, self.rotation)
        return directions.reshape(-1, 3)

    @property
    def facing(self) -> np.ndarray:
        """H*W, +1/-1: the sign that turns each normal towards the camera."""
        return np.where(self.n_dot_d.reshape(-1) > 0, np.float32(-1.0), np.float32(1.0))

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
        self.grid = RayGrid.of(camera)
        self._rays = np.empty((camera.height * camera.width, 6), dtype=np.float32)  # [o | R d] per pixel
        self._rays_tensor = o3d.core.Tensor.from_numpy(self._rays)
        self._static_version: int | None = None
        self._static_names: tuple[str, ...] = ()
        self._static = None
        self._static_albedo = np.zeros((0, 3), np.float32)
        self._link_boxes: list[np.ndarray] | None = None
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
        # The extra last row (black) is for rays that hit nothing.
        self._static_albedo = np.array([b.colour_rgb for b in bodies] + [(0.0, 0.0, 0.0)], dtype=np.float32)
        self._static_version, self._static_names = world.version, names

    def _dynamic_meshes(
        self, world: CellWorld, arm_q: np.ndarray | None, gripper_angle_rad: float, world_from_camera: np.ndarray
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[tuple[float, float, float]], bool]:
        """Arm, gripper and held body (in the world frame; links wholly outside the view left
        out), their colours, and whether the held body is the last of them; nothing if no
        vertex of them is in view."""
        meshes, colours = [], []
        if self.camera.render_robot and arm_q is not None and self.model is not None:
            links = self.model.link_geometries
            if self._link_boxes is None:
                corners = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
                self._link_boxes = [
                    link.vertices.min(0) + corners * (link.vertices.max(0) - link.vertices.min(0)) for link in links
                ]
            for link, box, pose in zip(links, self._link_boxes, self.model.link_poses(arm_q, gripper_angle_rad), strict=True):
                world_from_link = world.world_from_base @ pose
                if not self._may_be_in_view(box, world_from_link, world_from_camera):
                    continue  # the whole link lies outside the view: no ray can hit it
                meshes.append((link.vertices @ world_from_link[:3, :3].T + world_from_link[:3, 3], link.triangles))
                colours.append(_GRIPPER_RGB if "robotiq" in link.name else _ARM_RGB)
        held = world.holding is not None
        if held:
            body = world.body(world.holding)
            meshes.append((body.vertices_in_world(), body.triangles))
            colours.append(body.colour_rgb)
        if not any(self._in_view(vertices, world_from_camera) for vertices, _ in meshes):
            return [], [], False  # nothing of it in view: no second cast
        return meshes, colours, held

    def _may_be_in_view(self, box_corners: np.ndarray, world_from_link: np.ndarray, world_from_camera: np.ndarray) -> bool:
        """False if a link's bounding box lies wholly on the outer side of one of the planes of
        the view's frustum (widened by the in-view margin): then none of its vertices is in view."""
        corners = box_corners @ world_from_link[:3, :3].T + world_from_link[:3, 3]
        c = (corners - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
        x, y, z = c[:, 0], c[:, 1], c[:, 2]
        margin = 0.02 * self.camera.width
        cam = self.camera
        left, right = (-margin - cam.cx) / cam.fx, (cam.width + margin - cam.cx) / cam.fx
        top, bottom = (-margin - cam.cy) / cam.fy, (cam.height + margin - cam.cy) / cam.fy
        outside = (
            np.all(z <= 1e-3)
            or np.all(x < left * z)
            or np.all(x > right * z)
            or np.all(y < top * z)
            or np.all(y > bottom * z)
        )
        return not outside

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
        h, w = self.camera.height, self.camera.width
        self._ensure_static(world)
        rotation = np.asarray(world_from_camera[:3, :3], dtype=np.float32)
        origin = np.asarray(world_from_camera[:3, 3], dtype=np.float32)
        # Rays [o | R d] for the camera-frame grid d = (x, y, 1), written column by column.
        for k in range(3):
            self._rays[:, k].fill(origin[k])
        self.grid.directions_into(self._rays[:, 3:].reshape(h, w, 3), rotation)
        hit = self._static.cast_rays(self._rays_tensor)
        t = hit["t_hit"].numpy()
        ids = hit["geometry_ids"].numpy()
        normals = hit["primitive_normals"].numpy()
        palette = self._static_albedo
        body = np.minimum(ids, np.uint32(len(palette) - 1))
        robot_pixels = 0
        meshes, colours, held = self._dynamic_meshes(world, arm_q, gripper_angle_rad, world_from_camera)
        if meshes:
            dynamic = self._build(meshes).cast_rays(self._rays_tensor)
            t2, ids2 = dynamic["t_hit"].numpy(), dynamic["geometry_ids"].numpy()
            closer = t2 < t  # t2 is inf where the ray misses the dynamic parts
            if closer.any():
                offset = len(palette)
                palette = np.vstack([palette, np.asarray(colours, dtype=np.float32)])
                np.copyto(t, t2, where=closer)
                np.copyto(normals, dynamic["primitive_normals"].numpy(), where=closer[:, None])
                np.copyto(body, ids2 + np.uint32(offset), where=closer)
                robot = closer if not held else closer & (ids2 != len(colours) - 1)
                robot_pixels = int(np.count_nonzero(robot))
        self.last_robot_pixels = robot_pixels
        # n . d with d = R d_cam; its sign says which side of the surface the camera sees.
        n_dot_d = np.einsum("ij,ij->i", normals, self._rays[:, 3:])
        cos = np.abs(n_dot_d)
        cos *= self.grid.inverse_norm
        return RenderResult(
            depth_m=t.reshape(h, w),
            normals=normals.reshape(h, w, 3),
            body=body.reshape(h, w),
            palette=palette,
            origin=origin,
            rotation=rotation,
            n_dot_d=n_dot_d.reshape(h, w),
            cos_incidence=cos.reshape(h, w),
            robot_pixels=robot_pixels,
            grid=self.grid,
        )


class _NoiseBank:
    """Pre-drawn random numbers; each frame reads a window at a random offset (cheap)."""

    def __init__(self, size: int, rng: np.random.Generator) -> None:
        self.normal = rng.standard_normal(2 * size, dtype=np.float32)
        self.uniform = rng.random(2 * size, dtype=np.float32)
        self.size = size
        self._derived: dict[tuple, np.ndarray] = {}
        self._lock = threading.Lock()

    def derived(self, kind: str, scale: float, offset: float) -> np.ndarray:
        """``offset + scale * bank``, computed once per (kind, scale, offset)."""
        key = (kind, float(scale), float(offset))
        with self._lock:
            array = self._derived.get(key)
            if array is None:
                base = self.normal if kind == "normal" else self.uniform
                array = self._derived[key] = (np.float32(offset) + np.float32(scale) * base).astype(np.float32)
                if len(self._derived) > 16:  # settings that change all the time: keep a few
                    self._derived.pop(next(iter(self._derived)))
            return array

    def window(
        self, kind: str, size: int, rng: np.random.Generator, *, scale: float = 1.0, offset: float = 0.0
    ) -> np.ndarray:
        """``size`` numbers ``offset + scale * x`` (x standard normal or uniform in [0, 1))."""
        if size > self.size:
            draw = rng.standard_normal(size, dtype=np.float32) if kind == "normal" else rng.random(size, dtype=np.float32)
            return np.float32(offset) + np.float32(scale) * draw
        bank = self.derived(kind, scale, offset) if (scale, offset) != (1.0, 0.0) else (
            self.normal if kind == "normal" else self.uniform
        )
        start = int(rng.integers(0, len(bank) - size))
        return bank[start : start + size]


_BANKS: dict[int, _NoiseBank] = {}
_BANKS_LOCK = threading.Lock()


def _noise(
    kind: str, shape: tuple[int, ...], rng: np.random.Generator, *, scale: float = 1.0, offset: float = 0.0
) -> np.ndarray:
    """Read-only noise of ``shape`` (see :meth:`_NoiseBank.window`)."""
    size = int(np.prod(shape))
    with _BANKS_LOCK:
        bank = _BANKS.get(size)
        if bank is None:
            bank = _BANKS[size] = _NoiseBank(size, np.random.default_rng(int(rng.integers(2**32))))
    return bank.window(kind, size, rng, scale=scale, offset=offset).reshape(shape)


_SCRATCH = threading.local()


def _scratch(name: str, shape: tuple[int, ...], dtype: type = np.float32) -> np.ndarray:
    """A per-thread work buffer, reused from frame to frame (never handed out)."""
    buffers = getattr(_SCRATCH, "buffers", None)
    if buffers is None:
        buffers = _SCRATCH.buffers = {}
    buffer = buffers.get(name)
    if buffer is None or buffer.shape != shape or buffer.dtype != dtype:
        buffer = buffers[name] = np.empty(shape, dtype=dtype)
    return buffer


def shade(result: RenderResult, lighting: LightingSettings, rng: np.random.Generator) -> np.ndarray:
    """8-bit RGB: Lambertian albedo under ambient + point lights, gamma-encoded, sensor noise."""
    h, w = result.depth_m.shape
    n = h * w
    normals = result.normals.reshape(-1, 3)
    t = np.minimum(result.depth_m.reshape(-1), _FAR_M, out=_scratch("t", (n,)))  # no hit: far
    # Hit point p = o + t d. For a light at L: n.(L - p) = n.(L - o) - t n.d and
    # |L - p|^2 = |L - o|^2 - 2 t (L - o).d + t^2 |d|^2, where (L - o).d = (R^T (L - o)).d_cam:
    # whole-image products of N x 3 by 3, no N x 3 temporaries per light.
    t_n_dot_d = np.multiply(t, result.n_dot_d.reshape(-1), out=_scratch("tnd", (n,)))
    t2_d2 = np.multiply(t, result.grid.norm2, out=_scratch("tdd", (n,)))
    t2_d2 *= t
    facing = np.where(result.n_dot_d.reshape(-1) > 0, np.float32(-1.0), np.float32(1.0))
    irradiance = _scratch("irradiance", (n,))
    lit = _scratch("lit", (n,))
    distance = _scratch("distance", (n,))
    grid = result.grid
    if not lighting.lights_m:
        irradiance.fill(0.0)
    for index, light in enumerate(lighting.lights_m):
        offset = np.asarray(light, dtype=np.float32) - result.origin
        a, b, c = (result.rotation.T @ offset).astype(np.float32) * np.float32(-2.0)
        # n.(L - o), column by column (a BLAS product's threads spin on a busy machine).
        np.multiply(normals[:, 0], offset[0], out=lit)
        for k in (1, 2):
            lit += np.multiply(normals[:, k], offset[k], out=distance)
        lit -= t_n_dot_d
        lit *= facing
        np.maximum(lit, np.float32(0.0), out=lit)
        # -2 (L - o).d = -2 (R^T (L - o)).(x, y, 1): a row term plus a column term.
        np.add((grid.x * a + c)[None, :], (grid.y * b)[:, None], out=distance.reshape(h, w))
        distance *= t
        distance += t2_d2
        distance += np.float32(offset @ offset + 1e-12)  # never 0
        np.sqrt(distance, out=distance)
        if index == 0:
            np.divide(lit, distance, out=irradiance)
        else:
            lit /= distance
            irradiance += lit
    irradiance *= np.float32(lighting.light_intensity)
    irradiance += np.float32(lighting.ambient)
    # sRGB-like gamma; (albedo * E)^g = albedo^g * E^g, so only E is raised per pixel.
    np.power(irradiance, _GAMMA, out=irradiance)
    irradiance *= np.float32(255.0)
    albedo = np.ascontiguousarray(result.palette, dtype=np.float32) ** _GAMMA
    image = np.take(albedo.view(np.dtype((np.void, 12))).ravel(), result.body.reshape(-1), out=_scratch("rgb12", (n,), np.dtype((np.void, 12))))
    image = image.view(np.float32).reshape(n, 3)
    image *= irradiance[:, None]
    np.minimum(image, np.float32(255.0), out=image)  # linear light saturates at 1
    # Sensor noise (with the +0.5 that makes the truncation below a rounding), then 8 bits.
    image += _noise("normal", (n, 3), rng, scale=lighting.colour_noise_sigma, offset=0.5)
    np.clip(image, 0.0, 255.0, out=image)
    return image.astype(np.uint8).reshape(h, w, 3)


def stereo_depth(
    result: RenderResult, camera: SimCameraSettings, rng: np.random.Generator
) -> np.ndarray:
    """Measured depth (uint16, ``camera.depth_scale`` units per metre, 0 = none)."""
    noise = camera.noise
    z = result.depth_m
    shape = z.shape
    focal_baseline = np.float32(camera.fx * noise.baseline_m)
    # d = f B / z: 0 where nothing was hit (z = inf).
    with np.errstate(divide="ignore"):
        disparity = np.divide(focal_baseline, z, out=_scratch("disparity", shape))
    valid = np.greater(disparity, 0.0, out=_scratch("valid", shape, np.bool_))
    # Edges: a relative depth jump to a 4-neighbour (stereo matching fails across them). With
    # a, b > 0, |a - b| > k min(a, b) is max(a, b) > (1 + k) min(a, b); no hit counts as inf.
    if noise.edge_jump > 0:
        scaled = np.multiply(z, np.float32(1.0 + noise.edge_jump), out=_scratch("scaled", shape))
        jump = _scratch("jump", shape, np.bool_)
        jump.fill(False)
        for axis in (0, 1):
            a, b = np.moveaxis(z, axis, 0)[1:], np.moveaxis(z, axis, 0)[:-1]
            sa, sb = np.moveaxis(scaled, axis, 0)[1:], np.moveaxis(scaled, axis, 0)[:-1]
            step = np.greater(a, sb, out=_scratch(f"step{axis}", a.shape, np.bool_))
            step |= np.greater(b, sa, out=_scratch(f"step{axis}b", a.shape, np.bool_))
            j = np.moveaxis(jump, axis, 0)
            j[1:] |= step
            j[:-1] |= step
        valid &= ~jump
    # Stereo occlusion: the right camera (at +x) sees pixel u at u - d; a pixel to its right
    # that lands further left in the right image hides it. (A pixel without a hit has d = 0
    # and lands at its own column, right of every pixel it could hide: it hides nothing.)
    if noise.stereo_occlusion:
        columns = np.arange(shape[1], dtype=np.float32)[None, :]
        right_u = np.subtract(columns, disparity, out=_scratch("right_u", shape))
        hidden_by = _scratch("hidden_by", shape)
        np.minimum.accumulate(right_u[:, ::-1], axis=1, out=hidden_by[:, ::-1])
        right_u -= np.float32(0.5)
        seen = np.greater_equal(hidden_by[:, 1:], right_u[:, :-1], out=_scratch("seen", (shape[0], shape[1] - 1), np.bool_))
        valid[:, :-1] &= seen
    # Grazing incidence: a ramp of hole probability between the two angles. With u uniform in
    # [0, 1): u >= clip((c0 - cos) / (c0 - c1), 0, 1) is cos >= c0 - u (c0 - c1), and the right
    # side is pre-drawn.
    start, full = np.cos(np.deg2rad(noise.grazing_start_deg)), np.cos(np.deg2rad(noise.grazing_full_deg))
    if start > full:
        threshold = _noise("uniform", shape, rng, scale=-(start - full), offset=start)
        valid &= np.greater_equal(result.cos_incidence, threshold, out=_scratch("graze", shape, np.bool_))
    noisy = np.add(disparity, _noise("normal", shape, rng, scale=noise.disparity_sigma_px), out=disparity)
    # In range (min <= f B / d' <= max) and representable (< 65535 units) is a band of d'.
    units = np.float32(camera.fx * noise.baseline_m * camera.depth_scale)
    low = max(float(focal_baseline) / noise.max_depth_m, float(units) / 65534.5)
    valid &= np.greater_equal(noisy, np.float32(low), out=_scratch("low", shape, np.bool_))
    if noise.min_depth_m > 0:
        valid &= np.less_equal(noisy, np.float32(float(focal_baseline) / noise.min_depth_m), out=_scratch("high", shape, np.bool_))
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.divide(units, noisy, out=noisy)
    np.rint(depth, out=depth)
    out = np.zeros(shape, dtype=np.uint16)
    np.copyto(out, depth, casting="unsafe", where=valid)
    return out
