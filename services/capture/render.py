"""RGB-D rendering of the twin by exact ray casting, and the stereo depth model.

:class:`TwinRenderer` gives, for one ray per pixel, the ideal z-depth, the surface normal and the
body hit: what an Open3D ``cast_rays`` of every body's triangles gives, at a fraction of the cost
(Open3D's per-ray overhead, not the geometry, dominated that: the cell's boxes, hit by every
ray, cost twice as much as the objects on the table):

- bodies whose mesh is an axis-aligned box (floor, ceiling, walls, table top and legs; told
  from the mesh itself by :func:`_box_of`) are intersected analytically: each face the camera
  can see is a convex polygon on screen, filled row span by row span with a depth test on
  ``1/z``, which over a plane is a row term plus a column term (no division per pixel). Boxes
  go nearest first and one hidden behind what is drawn is skipped; normal (as the mesh's
  triangles wind it) and body of a pixel are those of its face;
- the other static bodies (the objects) stay in an Open3D (Embree) scene, rebuilt only when the
  world's version changes and cast only for the pixels of their screen rectangles; nearer hits
  replace the boxes';
- the dynamic scene (arm, gripper and a held object) is rebuilt per frame from the parts inside
  the view and cast the same way, only when one is.

:func:`shade` makes the colour (Lambertian under the cell's lights) and :func:`stereo_depth` the
measured depth of a ZED-mini-like stereo camera:

- disparity ``d = f B / z`` gets Gaussian noise, so the depth error grows with ``z^2``
  (``sigma_z = z^2 sigma_d / (f B)``),
- surfaces seen at grazing incidence lose their depth (a ramp between two angles),
- depth edges (a relative jump to a neighbour) have none, nor pixels the right camera cannot see
  (the left-right ordering test along each row),
- depth outside ``[min_depth_m, max_depth_m]`` is invalid (0).

Speed (a frame must take well under 33 ms at 640x480): the rays are a fixed grid in the camera
frame (``z = 1``, so that ``t_hit`` is the z-depth); everything after the casts is a few
whole-image numpy passes in float32 (no Python loop over pixels), with the per-light terms
expanded so that no N x 3 temporaries are needed, pre-drawn noise, and the thresholds of the
random tests folded into the pre-drawn numbers. :class:`~telepick.capture.source.SimCamera`
runs :func:`shade` and :func:`stereo_depth` on two threads (numpy releases the GIL).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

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


_NEAR_M = 1e-6  # the part of a surface nearer the camera plane than this is not drawn


@dataclass(frozen=True)
class _Box:
    """A body whose mesh is an axis-aligned box: drawn analytically, not by Embree.

    ``lo`` and ``hi`` are its corners as Embree would see them (float32-rounded), ``signs[k, s]``
    the sign along axis ``k`` of the mesh's own triangle normal on the face at ``(lo, hi)[s][k]``
    (Open3D reports a triangle's geometric normal, whichever side the ray comes from).
    """

    body: int  # the body's index (its geometry id in a plain Open3D scene of all bodies)
    lo: np.ndarray  # 3 float64
    hi: np.ndarray  # 3 float64
    signs: np.ndarray  # 3x2 float64 of +-1


def _box_of(body: int, vertices: np.ndarray, triangles: np.ndarray) -> _Box | None:
    """The body as a :class:`_Box` if its mesh is one, else None.

    It is one when (in float32, as Embree gets it) every vertex is a corner of the bounding box
    and each of the six faces is two triangles that tile it (split along one diagonal) with the
    same winding; anything else (a rotated box, other triangulations) is left to Embree.
    """
    v = np.asarray(vertices, dtype=np.float32).astype(np.float64)
    tri = np.asarray(triangles)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) < 8 or tri.shape != (12, 3):
        return None
    if tri.min() < 0 or tri.max() >= len(v):
        return None
    lo, hi = v.min(axis=0), v.max(axis=0)
    on_hi = v == hi
    if not np.all(hi > lo) or not np.all(on_hi | (v == lo)):
        return None
    corner = (on_hi * np.array([1, 2, 4])).sum(axis=1)[tri]  # 12x3: which corner (bits: x, y, z)
    if len(np.unique(corner)) != 8:
        return None
    signs = np.zeros((3, 2))
    omitted: dict[tuple[int, int], list[int]] = {}
    for vertex_ids, codes in zip(tri, corner.tolist(), strict=True):
        if len(set(codes)) != 3:
            return None  # a degenerate triangle
        shared = [(k, (codes[0] >> k) & 1) for k in range(3) if len({(c >> k) & 1 for c in codes}) == 1]
        if len(shared) != 1:
            return None  # not on a face (cuts through the box)
        k, s = shared[0]
        a, b, c = v[vertex_ids]
        sign = 1.0 if np.cross(b - a, c - a)[k] > 0 else -1.0
        if signs[k, s] not in (0.0, sign):
            return None  # the face's two halves disagree on their normal
        signs[k, s] = sign
        face_corners = {code for code in range(8) if (code >> k) & 1 == s}
        omitted.setdefault((k, s), []).extend(face_corners - set(codes))
    for missing in omitted.values():
        # Two triangles of one face tile it iff the corners they leave out are opposite.
        if len(missing) != 2 or bin(missing[0] ^ missing[1]).count("1") != 2:
            return None
    if len(omitted) != 6:
        return None
    return _Box(body, lo, hi, signs)


_CORNER_BITS = np.array([[(code >> k) & 1 for k in range(3)] for code in range(8)], dtype=bool)  # corner code -> hi?
# The corners of face (axis k, side s) of a box, in order around it.
_FACE_CORNERS = [
    [
        [(s << k) | (bj << ((k + 1) % 3)) | (bm << ((k + 2) % 3)) for bj, bm in ((0, 0), (1, 0), (1, 1), (0, 1))]
        for s in (0, 1)
    ]
    for k in range(3)
]


def _clip_near(points: np.ndarray) -> np.ndarray:
    """The part of a convex polygon (Kx3, camera frame) with ``z >= _NEAR_M`` (Sutherland-Hodgman)."""
    out = []
    for a, b in zip(points, np.roll(points, -1, axis=0), strict=True):
        if a[2] >= _NEAR_M:
            out.append(a)
        if (a[2] >= _NEAR_M) != (b[2] >= _NEAR_M):
            out.append(a + (_NEAR_M - a[2]) / (b[2] - a[2]) * (b - a))
    return np.array(out).reshape(-1, 3)


def _row_spans(u: np.ndarray, v: np.ndarray, width: int, height: int) -> tuple[int, np.ndarray, np.ndarray] | None:
    """Pixels whose centres lie in a convex polygon (vertices ``(u, v)`` in pixels, any winding).

    Returns ``(first_row, lo, hi)``: row ``first_row + i`` covers columns ``lo[i]..hi[i]``
    (inclusive; the first and last rows are not empty, an empty one has ``lo = width, hi = -1``),
    or None when no pixel does. The polygon is the intersection of its edges' half-planes: along
    a row, each non-horizontal edge's line bounds the columns from the left or from the right
    (horizontal ones only bound the rows). The same test as a ray's against the face's plane
    rectangle, so the spans hold exactly the pixels whose rays hit the face (up to rounding).
    """
    us, vs = u.tolist(), v.tolist()
    n = len(us)
    if n < 3:
        return None
    area2 = sum(us[i] * vs[i - 1] - us[i - 1] * vs[i] for i in range(n))
    if area2 == 0.0 or not math.isfinite(area2):
        return None  # seen edge-on
    first, last = max(math.ceil(min(vs)), 0), min(math.floor(max(vs)), height - 1)
    if first > last:
        return None
    # Edges i-1 -> i; area2 < 0: counter-clockwise (u right, v up), inside on each edge's left,
    # so an edge going up (dv > 0) bounds the columns from the right.
    left, right = [], []
    for i in range(n):
        du, dv = us[i] - us[i - 1], vs[i] - vs[i - 1]
        if dv != 0.0:  # column of the edge's line at row r: u + (r - v) du / dv
            (right if (dv > 0) == (area2 < 0) else left).append((du / dv, us[i] - vs[i] * du / dv))
    if not left or not right:
        return None
    rows = np.arange(first, last + 1, dtype=np.float64)
    lo = np.max([slope * rows + offset for slope, offset in left], axis=0)
    hi = np.min([slope * rows + offset for slope, offset in right], axis=0)
    lo = np.ceil(np.maximum(lo, 0.0))
    hi = np.floor(np.minimum(hi, width - 1.0))
    keep = np.flatnonzero(lo <= hi)
    if len(keep) == 0:
        return None
    # A sliver thinner than a pixel can miss every centre of a row between two it covers.
    lo, hi = lo[keep[0] : keep[-1] + 1], hi[keep[0] : keep[-1] + 1]
    empty = lo > hi
    lo[empty], hi[empty] = width, -1
    return first + int(keep[0]), lo.astype(np.intp), hi.astype(np.intp)


class TwinRenderer:
    """Ray-casts the twin from a camera pose; keeps the static scene between frames.

    Axis-aligned box bodies (the cell and the table) are intersected analytically, face by face
    (:meth:`_draw_boxes`); the other static bodies go to an Open3D (Embree) scene that is cast only
    for the pixels of their screen rectangles, and so does the dynamic scene. Depth, normal and
    body of each pixel are those a plain Open3D cast of every body's triangles gives.
    """

    def __init__(self, camera: SimCameraSettings, *, model: RobotModel | None = None) -> None:
        import open3d as o3d

        self._o3d = o3d
        self.camera = camera
        self.model = model if model is not None or not camera.render_robot else RobotModel()
        self.grid = RayGrid.of(camera)
        h, w = camera.height, camera.width
        # Column numbers in int16 (compares several times faster than intp) where they fit.
        self._columns = np.arange(w, dtype=np.int16 if w < 2**15 else np.int32)
        # Work buffers of the box pass, reused from frame to frame (never handed out).
        self._inverse_depth = np.empty((h, w), dtype=np.float32)  # 1 / z of the nearest box face, 0: none
        self._candidate = np.empty(h * w, dtype=np.float32)
        self._closer = np.empty(h * w, dtype=np.bool_)
        self._inside = np.empty(h * w, dtype=np.bool_)
        self._mask = np.empty((h, w), dtype=np.bool_)
        self._face = np.empty((h, w), dtype=np.uint8)  # nearest box face per pixel (see _ensure_static)
        self._change = np.empty(h * w, dtype=np.uint8)
        self._static_built = False
        self._static_version: int | None = None
        self._static_names: tuple[str, ...] = ()
        self._static_albedo = np.zeros((0, 3), np.float32)
        self._boxes: list[_Box] = []
        self._box_lo = self._box_hi = np.zeros((0, 3))
        self._box_corners = np.zeros((0, 8, 3))
        self._face_normals = np.zeros((1, 3), np.float32)
        self._face_body = np.zeros(1, np.uint32)
        self._meshes = None  # Embree scene of the static bodies that are not boxes (None: none)
        self._mesh_body = np.zeros(0, np.uint32)  # its geometry id -> body index
        self._mesh_hulls: list[np.ndarray] = []  # world-frame points whose hull holds each of them
        self._link_boxes: list[np.ndarray] | None = None
        self.last_robot_pixels = 0

    # -- scenes ----------------------------------------------------------------------------
    def _build(self, meshes: list[tuple[np.ndarray, np.ndarray]]) -> Any:
        scene = self._o3d.t.geometry.RaycastingScene()
        for vertices, triangles in meshes:
            scene.add_triangles(
                np.ascontiguousarray(vertices, dtype=np.float32), np.ascontiguousarray(triangles, dtype=np.uint32)
            )
        return scene

    def _ensure_static(self, world: CellWorld) -> None:
        names = tuple(b.name for b in world.bodies if b.name != world.holding)
        if self._static_built and self._static_version == world.version and self._static_names == names:
            return
        bodies = [b for b in world.bodies if b.name != world.holding]
        # The extra last row (black) is for rays that hit nothing.
        self._static_albedo = np.array([b.colour_rgb for b in bodies] + [(0.0, 0.0, 0.0)], dtype=np.float32)
        miss = len(bodies)
        self._boxes, meshes, mesh_body, hulls = [], [], [], []
        for index, body in enumerate(bodies):
            vertices = body.vertices_in_world()
            box = _box_of(index, vertices, body.triangles)
            if box is not None:
                self._boxes.append(box)
                continue
            meshes.append((vertices, body.triangles))
            mesh_body.append(index)
            try:  # the hull's vertices bound its screen rectangle as well as all of them, faster
                hull = body.hull_vertices @ body.world_from_body[:3, :3].T + body.world_from_body[:3, 3]
            except Exception:  # a flat or degenerate mesh
                hull = vertices
            hulls.append(np.asarray(hull, dtype=np.float64))
        self._meshes = self._build(meshes) if meshes else None
        self._mesh_body = np.array(mesh_body, dtype=np.uint32)
        self._mesh_hulls = hulls
        self._box_lo = np.array([box.lo for box in self._boxes]).reshape(-1, 3)
        self._box_hi = np.array([box.hi for box in self._boxes]).reshape(-1, 3)
        self._box_corners = np.where(_CORNER_BITS[None, :, :], self._box_hi[:, None, :], self._box_lo[:, None, :])
        # Per face 6 b + 2 k + s of box b (axis k, s: 0 low, 1 high side), plus "no face" last:
        # its normal (as the triangles wind it) and body.
        count = 6 * len(self._boxes)
        face_type = np.uint8 if count < 255 else np.uint16
        if self._face.dtype != face_type:
            self._face = np.empty(self._face.shape, dtype=face_type)
            self._change = np.empty(self._change.shape, dtype=face_type)
        self._face_normals = np.zeros((count + 1, 3), np.float32)
        self._face_body = np.full(count + 1, miss, np.uint32)
        for b, box in enumerate(self._boxes):
            for k in range(3):
                for s in range(2):
                    self._face_normals[6 * b + 2 * k + s, k] = box.signs[k, s]
                    self._face_body[6 * b + 2 * k + s] = box.body
        self._static_version, self._static_names, self._static_built = world.version, names, True

    def _dynamic_meshes(
        self, world: CellWorld, arm_q: np.ndarray | None, gripper_angle_rad: float, world_from_camera: np.ndarray
    ) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[tuple[float, float, float]], bool]:
        """Arm, gripper and held body (in the world frame; links wholly outside the view left
        out), their colours, and whether the held body is the last of them. (Whether any pixel
        can see them is up to their screen rectangles.)"""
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

    def _screen_rect(self, points: np.ndarray, world_from_camera: np.ndarray) -> tuple[int, int, int, int] | None:
        """Rows ``[r0, r1)`` and columns ``[c0, c1)`` holding every pixel whose ray can hit the
        convex hull of ``points`` (world frame), or None if no pixel's can.

        Perspective maps a convex set in front of the camera onto the hull of its points'
        images; where part of it lies behind, the camera-frame box around it, cut at the near
        plane, stands in for it. One pixel of margin covers rounding.
        """
        cam = self.camera
        c = (points - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
        front = c[:, 2] > _NEAR_M
        if not front.any():
            return None
        if not front.all():
            lo, hi = c.min(axis=0), c.max(axis=0)
            c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (_NEAR_M, hi[2])])
        u = cam.fx * c[:, 0] / c[:, 2] + cam.cx
        v = cam.fy * c[:, 1] / c[:, 2] + cam.cy
        c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, cam.width)
        r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, cam.height)
        if c0 >= c1 or r0 >= r1:
            return None
        return r0, r1, c0, c1

    # -- the box pass ----------------------------------------------------------------------
    def _draw_boxes(self, world_from_camera: np.ndarray) -> np.ndarray:
        """Depth-test every box face the camera can see into ``_inverse_depth`` / ``_face``.

        A face is seen from outside its box only from its outer side (the back faces lie behind
        the front ones); from inside a box every face is (rays leave through them). Boxes go
        nearest first, and one wholly outside the view or behind what is drawn so far (nowhere
        in its screen rectangle nearer than what is there) is skipped: it could not change a
        pixel. Returns per face (plus "none") ``sign * (plane - o_k)``: ``n . d`` is that times ``1/z``.
        """
        origin, rotation = world_from_camera[:3, 3], world_from_camera[:3, :3]
        self._inverse_depth.fill(0.0)
        self._face.fill(len(self._face_body) - 1)
        n_dot_d_per_inverse_depth = np.zeros(len(self._face_body), np.float32)
        if not self._boxes:
            return n_dot_d_per_inverse_depth
        cam = self.camera
        c = (self._box_corners - origin) @ rotation  # Bx8x3, camera frame
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        # The frustum of the pixel centres' rays (a pixel wider) as four planes through the eye.
        left, right = (-1.0 - cam.cx) / cam.fx, (cam.width - cam.cx) / cam.fx
        top, bottom = (-1.0 - cam.cy) / cam.fy, (cam.height - cam.cy) / cam.fy
        outside = (
            (z < _NEAR_M).all(1) | (x < left * z).all(1) | (x > right * z).all(1) | (y < top * z).all(1) | (y > bottom * z).all(1)
        )
        front = (z >= _NEAR_M).all(1)
        with np.errstate(divide="ignore", invalid="ignore"):  # (unused where not in front)
            u, v = cam.fx * x / z + cam.cx, cam.fy * y / z + cam.cy
        distance = np.linalg.norm(np.clip(origin, self._box_lo, self._box_hi) - origin, axis=1)
        for b in np.argsort(distance, kind="stable").tolist():
            box = self._boxes[b]
            if outside[b]:
                continue
            inside = bool(np.all((box.lo < origin) & (origin < box.hi)))
            if front[b] and self._hidden(u[b], v[b], float(z[b].min())):
                continue
            for k in range(3):
                for s, plane in enumerate((float(box.lo[k]), float(box.hi[k]))):
                    if not (inside or (origin[k] < plane if s == 0 else origin[k] > plane)):
                        continue
                    face = 6 * b + 2 * k + s
                    n_dot_d_per_inverse_depth[face] = box.signs[k, s] * (plane - origin[k])
                    corners = _FACE_CORNERS[k][s]
                    if front[b]:
                        fu, fv = u[b, corners], v[b, corners]
                    else:
                        polygon = c[b, corners]
                        if polygon[:, 2].max() < _NEAR_M:
                            continue
                        if polygon[:, 2].min() < _NEAR_M:
                            polygon = _clip_near(polygon)
                        fu = cam.fx * polygon[:, 0] / polygon[:, 2] + cam.cx
                        fv = cam.fy * polygon[:, 1] / polygon[:, 2] + cam.cy
                    self._draw_face(face, k, plane, fu, fv, origin, rotation)
        return n_dot_d_per_inverse_depth

    def _hidden(self, u: np.ndarray, v: np.ndarray, z_min: float) -> bool:
        """Whether a box in front of the camera (corners at pixels ``u, v``, nearest at depth
        ``z_min``) is off-screen, or behind what is drawn throughout its screen rectangle."""
        cam = self.camera
        c0, c1 = max(math.floor(u.min()) - 1, 0), min(math.ceil(u.max()) + 2, cam.width)
        r0, r1 = max(math.floor(v.min()) - 1, 0), min(math.ceil(v.max()) + 2, cam.height)
        if c0 >= c1 or r0 >= r1:
            return True
        # (The slack keeps float32 rounding of equally near surfaces from mattering.)
        return bool(self._inverse_depth[r0:r1, c0:c1].min() > (1.0 + 1e-5) / z_min)

    def _draw_face(
        self, face: int, k: int, plane: float, u: np.ndarray, v: np.ndarray, origin: np.ndarray, rotation: np.ndarray
    ) -> None:
        """Depth-test one face (on ``x_k = plane``; its polygon at pixels ``u, v``) pixel by pixel.

        Its pixels are row spans of columns; along the ray of pixel ``(x, y, 1)`` the plane lies
        at ``z = (plane - o_k) / (R_k . (x, y, 1))``, so ``1 / z`` is a row term plus a column
        term: two short vectors per face, no division per pixel.
        """
        cam = self.camera
        spans = _row_spans(u, v, cam.width, cam.height)
        if spans is None:
            return
        r0, lo, hi = spans
        r1, c0, c1 = r0 + len(lo), int(lo.min()), int(hi.max()) + 1
        shape = (r1 - r0, c1 - c0)
        size = shape[0] * shape[1]
        scale = 1.0 / (plane - origin[k])
        column_term = self.grid.x[c0:c1] * np.float32(rotation[k, 0] * scale)
        row_term = self.grid.y[r0:r1] * np.float32(rotation[k, 1] * scale) + np.float32(rotation[k, 2] * scale)
        candidate = np.add(column_term[None, :], row_term[:, None], out=self._candidate[:size].reshape(shape))
        # Inside the spans and nearer than what is there so far.
        columns = self._columns[None, c0:c1]
        lo, hi = lo.astype(columns.dtype)[:, None], hi.astype(columns.dtype)[:, None]
        inside = np.greater_equal(columns, lo, out=self._inside[:size].reshape(shape))
        closer = np.less_equal(columns, hi, out=self._closer[:size].reshape(shape))
        closer &= inside
        candidate *= closer  # 0 outside: never nearer (1/z > 0 in front)
        inverse_depth = self._inverse_depth[r0:r1, c0:c1]
        np.greater(candidate, inverse_depth, out=closer)
        np.maximum(inverse_depth, candidate, out=inverse_depth)
        # face = closer ? this face : face, without a masked copy (those branch per pixel).
        faces = self._face[r0:r1, c0:c1]
        change = np.bitwise_xor(faces, self._face.dtype.type(face), out=self._change[:size].reshape(shape))
        change *= closer
        faces ^= change

    # -- the Embree passes -----------------------------------------------------------------
    def _cast_in(
        self, scene: Any, rects: list[tuple[int, int, int, int]], rotation: np.ndarray, origin: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """Cast the rays of the pixels in ``rects`` (gathered, flat indices ``index``) into ``scene``.

        Returns ``(index, rays, hits)``; the rays are those of the whole-image grid, written the
        same way (``(x R_0 + R_2) + y R_1`` in float32).
        """
        w = self.camera.width
        if len(rects) == 1:
            r0, r1, c0, c1 = rects[0]
            index = (np.arange(r0, r1, dtype=np.intp)[:, None] * w + np.arange(c0, c1, dtype=np.intp)[None, :]).ravel()
        else:
            mask = self._mask
            mask.fill(False)
            for r0, r1, c0, c1 in rects:
                mask[r0:r1, c0:c1] = True
            index = np.flatnonzero(mask)
        rows, columns = np.divmod(index, w)
        x, y = self.grid.x[columns], self.grid.y[rows]
        rays = np.empty((len(index), 6), dtype=np.float32)
        rays[:, :3] = origin
        for k in range(3):
            np.add(x * rotation[k, 0] + rotation[k, 2], y * rotation[k, 1], out=rays[:, 3 + k])
        hits = scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        return index, rays, hits

    @staticmethod
    def _merge(
        index: np.ndarray,
        rays: np.ndarray,
        hits: dict[str, Any],
        t: np.ndarray,
        normals: np.ndarray,
        n_dot_d: np.ndarray,
        body: np.ndarray,
        body_of_id: np.ndarray,
    ) -> np.ndarray:
        """Keep the hits of a cast (:meth:`_cast_in`) nearer than what the pixels show so far, in
        the flat per-pixel ``t``, ``normals``, ``n_dot_d`` and ``body`` (``body_of_id`` maps the
        scene's geometry ids); returns which of the cast's rays those were."""
        t_hit = hits["t_hit"].numpy()
        closer = t_hit < t[index]  # inf where the ray missed
        if not closer.any():
            return closer
        pixels = index[closer]
        t[pixels] = t_hit[closer]
        hit_normals = hits["primitive_normals"].numpy()[closer]
        normals[pixels] = hit_normals
        n_dot_d[pixels] = np.einsum("ij,ij->i", hit_normals, rays[closer, 3:])
        body[pixels] = body_of_id[hits["geometry_ids"].numpy()[closer]]
        return closer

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
        n = h * w
        self._ensure_static(world)
        pose = np.asarray(world_from_camera, dtype=np.float64)
        rotation = np.asarray(pose[:3, :3], dtype=np.float32)
        origin = np.asarray(pose[:3, 3], dtype=np.float32)
        # Boxes: nearest face per pixel, then depth, normal, body and n . d by face.
        n_dot_d_per_inverse_depth = self._draw_boxes(pose)
        inverse_depth, face = self._inverse_depth.reshape(-1), self._face.reshape(-1)
        with np.errstate(divide="ignore"):
            t = np.divide(np.float32(1.0), inverse_depth)  # inf where no box
        normals = np.take(
            self._face_normals.view(np.dtype((np.void, 12))).ravel(), face
        ).view(np.float32).reshape(n, 3)
        body = np.take(self._face_body, face)
        n_dot_d = np.take(n_dot_d_per_inverse_depth, face)
        n_dot_d *= inverse_depth
        palette = self._static_albedo
        # The other static bodies: Embree, only where their screen rectangles are. (Casting them
        # on a thread beside the box pass gains nothing on two cores: Embree uses both.)
        if self._meshes is not None:
            rects = [r for r in (self._screen_rect(p, pose) for p in self._mesh_hulls) if r is not None]
            if rects:
                cast = self._cast_in(self._meshes, rects, rotation, origin)
                self._merge(*cast, t, normals, n_dot_d, body, self._mesh_body)
        robot_pixels = 0
        meshes, colours, held = self._dynamic_meshes(world, arm_q, gripper_angle_rad, pose)
        rects = [r for r in (self._screen_rect(v, pose) for v, _ in meshes) if r is not None]
        if rects:
            offset = len(palette)
            body_of_id = np.arange(offset, offset + len(colours), dtype=np.uint32)
            index, rays, hits = self._cast_in(self._build(meshes), rects, rotation, origin)
            closer = self._merge(index, rays, hits, t, normals, n_dot_d, body, body_of_id)
            if closer.any():
                palette = np.vstack([palette, np.asarray(colours, dtype=np.float32)])
                robot = closer if not held else closer & (hits["geometry_ids"].numpy() != len(colours) - 1)
                robot_pixels = int(np.count_nonzero(robot))
        self.last_robot_pixels = robot_pixels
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
_BANK_SEED = 20211
_BANKS_LOCK = threading.Lock()


def _noise(
    kind: str, shape: tuple[int, ...], rng: np.random.Generator, *, scale: float = 1.0, offset: float = 0.0
) -> np.ndarray:
    """Read-only noise of ``shape`` (see :meth:`_NoiseBank.window`)."""
    size = int(np.prod(shape))
    with _BANKS_LOCK:
        bank = _BANKS.get(size)
        if bank is None:
            # A fixed seed, and no draw from the caller's generator: seeded from it, the first
            # frame of a process drew once more than the later ones, so the same seed gave
            # another scene depending on what the process had rendered before.
            bank = _BANKS[size] = _NoiseBank(size, np.random.default_rng(_BANK_SEED))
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
