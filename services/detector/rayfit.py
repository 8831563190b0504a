"""Fitting a posed mesh to a single view's depth along the sensor's rays.

A stereo or time-of-flight sensor measures, per pixel, a range along a known ray: its noise lies
along that ray (for stereo it grows with the range squared), while the ray itself is known to a
pixel. Point-to-plane ICP pairs each noisy point with the model's nearest point instead; at
2-3 mm of noise on a 4 cm part that pairing is biased near every edge and corner (a point pushed
off a face pairs with the next face), and from the truth it turned small parts by 3-5 degrees.

Here each scene point's ray is cast onto the posed mesh (Open3D's ray-casting scene) and the
residual is the measured range less the range where the ray meets the model: the likelihood of a
depth image given the pose. Levenberg-Marquardt minimises its Tukey-robust sum (rays that miss
the model, or meet it beyond the kernel, are neighbours, occluders or background: they weigh
nothing and cost the kernel's cap), first with a wide kernel, then a narrow one. A step is taken
only where it lowers the robust cost, so the fit never leaves a pose it cannot explain better.
The same cost (:func:`ray_cost`) tells a part from its near-symmetric turns: a turn that the
depth explains as well may still leave rays through the part missing it, or meet rays that saw
past it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from telepick.fusion.register import se3_exp

from .threads import own_threads

__all__ = ["MeshRays", "RayFit", "fit_along_rays", "ray_cost"]


class MeshRays:
    """A mesh (model frame) ready for ray casting (built once per template); ``threads`` per
    cast (0: every core; one inside :func:`.threads.sharing_cores`)."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, *, threads: int = 0) -> None:
        import open3d as o3d

        self.threads = threads
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
        self.cast(np.zeros(3), np.array([[0.0, 0.0, 1.0]]))  # builds its tree now, not in a caster's race

    def cast(self, origin: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(range to the first hit, inf where none; the hit face's normal) of each ray."""
        import open3d as o3d

        rays = np.empty((len(directions), 6), dtype=np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = directions
        hits = self._scene.cast_rays(o3d.core.Tensor(rays), nthreads=own_threads(self.threads))
        return hits["t_hit"].numpy().astype(np.float64), hits["primitive_normals"].numpy().astype(np.float64)


@dataclass(frozen=True)
class RayFit:
    """The fitted pose and the robust cost (per ray, in kernel caps) before and after."""

    pose: np.ndarray
    cost_before: float
    cost_after: float
    rays: int  # rays that met the model within the kernel at the fitted pose


class _Rays:
    """The rays from a viewpoint through a view's points, and their measured ranges."""

    def __init__(self, mesh: MeshRays, points: np.ndarray, viewpoint: np.ndarray, sigma_m: float, min_cos: float) -> None:
        if not sigma_m > 0:
            raise ValueError(f"the depth noise must be positive, got {sigma_m}")
        offsets = np.asarray(points, dtype=np.float64).reshape(-1, 3) - viewpoint
        measured = np.linalg.norm(offsets, axis=1)
        self.mesh, self.viewpoint, self.sigma_m, self.min_cos = mesh, viewpoint, sigma_m, min_cos
        self.directions = offsets / np.maximum(measured, 1e-12)[:, None]
        self.measured = measured / sigma_m  # in sigmas

    def evaluate(self, pose: np.ndarray, kernel: float) -> tuple[float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(robust cost, residuals in sigmas (inf: no front face met), ranges, normals, cosines)."""
        rotation, translation = pose[:3, :3], pose[:3, 3]
        ranges, normals = self.mesh.cast(rotation.T @ (self.viewpoint - translation), self.directions @ rotation)
        normals = normals @ rotation.T
        cos = np.einsum("ij,ij->i", normals, self.directions)
        met = np.isfinite(ranges) & (cos < 0)  # a back face met first: the sensor is inside it
        residual = np.full(len(cos), np.inf)
        residual[met] = self.measured[met] - ranges[met] / self.sigma_m
        scaled = np.minimum(np.abs(residual) / kernel, 1.0)
        cost = float(np.sum(1.0 - (1.0 - scaled**2) ** 3))  # Tukey's rho / its cap: misses cost 1
        return cost, residual, ranges, normals, cos

    def linearised(
        self, pose: np.ndarray, kernel: float, evaluated: tuple
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The robust Gauss-Newton system at ``pose`` (normal matrix, gradient, Marquardt
        scaling) over the twist (rotation vector, translation), or None where too few rays meet
        the model within the kernel."""
        _, residual, ranges, normals, cos = evaluated
        use = np.abs(residual) < kernel
        if use.sum() < 20:
            return None
        hits = self.viewpoint + self.directions[use] * ranges[use, None]
        # d(range)/d(twist): a face moved by w x (p - t) + v meets its ray n.(move) / n.u later;
        # a ray meeting it more obliquely than min_cos steps as if it met it at min_cos.
        jacobian = np.hstack([np.cross(hits - pose[:3, 3], normals[use]), normals[use]])
        jacobian /= np.minimum(cos[use], -self.min_cos)[:, None] * self.sigma_m
        weights = (1.0 - (residual[use] / kernel) ** 2) ** 2
        normal_matrix = (jacobian * weights[:, None]).T @ jacobian
        gradient = (jacobian * weights[:, None]).T @ residual[use]
        # Marquardt's scaling, floored: a turn that moves nothing (a boss about its axis) has
        # no curvature, and a step along it would be as long as rounding makes it.
        scale = np.maximum(np.diag(normal_matrix), 1e-3 * np.trace(normal_matrix) / 6 + 1e-12)
        return normal_matrix, gradient, scale


def ray_cost(
    mesh: MeshRays, points: np.ndarray, viewpoint: np.ndarray, sigma_m: float, pose: np.ndarray, *, kernel: float = 2.5
) -> float:
    """The mean robust cost per ray of ``pose`` (0: every range as the model predicts, 1: every
    ray missed it, or met it more than ``kernel`` sigmas off): see :func:`fit_along_rays`."""
    if len(points) == 0:
        return 1.0
    return _Rays(mesh, points, viewpoint, sigma_m, 0.0).evaluate(np.asarray(pose, dtype=np.float64), kernel)[0] / len(points)


def fit_along_rays(
    mesh: MeshRays,
    points: np.ndarray,
    viewpoint: np.ndarray,
    sigma_m: float,
    pose: np.ndarray,
    *,
    kernels: tuple[float, ...] = (5.0, 2.5),
    iterations: int = 20,
    min_cos: float = 0.15,
) -> RayFit:
    """``pose`` (scene_from_model) refined so that the rays from ``viewpoint`` through
    ``points`` meet the mesh at the points' ranges.

    ``sigma_m``: the depth noise along the rays (1 sigma); ``kernels``: the Tukey kernels, in
    sigmas, one stage each; ``min_cos``: a ray meeting a face more obliquely counts as meeting it
    at this cosine in the steps (its range moves by 1 / cos with the pose: a step that trusted
    that would overshoot), though its residual counts as it is (leaving such rays out of the cost
    would make it jump wherever one crosses the cut, and no small step would lower it).
    """
    rays = _Rays(mesh, points, viewpoint, sigma_m, min_cos)
    pose = np.array(pose, dtype=np.float64)
    before = rays.evaluate(pose, kernels[-1])[0]
    for kernel in kernels:
        evaluated = rays.evaluate(pose, kernel)
        damping = 1e-3
        for _ in range(iterations):
            system = rays.linearised(pose, kernel, evaluated)
            if system is None:
                break
            normal_matrix, gradient, scale = system
            for _ in range(5):
                step = np.linalg.solve(normal_matrix + damping * np.diag(scale), gradient)
                trial = pose.copy()  # turned about the part's origin, then moved
                trial[:3, :3] = se3_exp(step)[:3, :3] @ pose[:3, :3]
                trial[:3, 3] = pose[:3, 3] + step[3:]
                trial_evaluated = rays.evaluate(trial, kernel)
                if trial_evaluated[0] < evaluated[0]:
                    gain = evaluated[0] - trial_evaluated[0]
                    pose, evaluated = trial, trial_evaluated
                    damping = max(damping / 3.0, 1e-6)
                    break
                damping *= 8.0
            else:
                break  # no step lowers the cost: converged
            if gain < 1e-4 * len(rays.measured):  # (a ten-thousandth of a cap per ray)
                break
    after, residual = rays.evaluate(pose, kernels[-1])[:2]
    count = max(len(rays.measured), 1)
    return RayFit(pose, before / count, after / count, int(np.count_nonzero(np.abs(residual) < kernels[-1])))
