"""The point cloud every fusion stage passes on, and the grey-scale intensity of its colours."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

__all__ = ["Cloud", "intensity", "transform_points"]

# ITU-R BT.601 luma weights: the grey scale the paper's colour term uses.
_LUMA = np.array([0.299, 0.587, 0.114])


def intensity(colours: np.ndarray) -> np.ndarray:
    """Grey scale ``0.299 R + 0.587 G + 0.114 B`` of (N, 3) colours, in [0, 1] for uint8 input.

    Float input is taken as already in [0, 1].
    """
    colours = np.asarray(colours)
    scale = 1.0 / 255.0 if colours.dtype == np.uint8 else 1.0
    return (colours.astype(np.float64) @ _LUMA) * scale


def transform_points(b_from_a: np.ndarray, points_in_a: np.ndarray) -> np.ndarray:
    """Points (N, 3) in frame a expressed in frame b."""
    return points_in_a @ b_from_a[:3, :3].T + b_from_a[:3, 3]


@dataclass(frozen=True, slots=True)
class Cloud:
    """Points (float64, metres) with optional uint8 colours and unit normals, in one frame.

    ``viewpoint`` is where the points were seen from (the camera centre) in the same frame; normals
    are oriented towards it, which Poisson meshing needs.
    """

    points: np.ndarray
    colours: np.ndarray | None = None
    normals: np.ndarray | None = None
    viewpoint: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.points)

    def select(self, index: np.ndarray) -> Cloud:
        """The points at ``index`` (a boolean mask or integer indices)."""
        index = np.asarray(index)
        if index.dtype == bool:
            index = np.flatnonzero(index)  # rows by take: several times faster than a row mask
        take = lambda a: None if a is None else a.take(index, axis=0)  # noqa: E731
        return Cloud(take(self.points), take(self.colours), take(self.normals), self.viewpoint)

    def transformed(self, b_from_a: np.ndarray) -> Cloud:
        """The same cloud expressed in frame b."""
        normals = None if self.normals is None else self.normals @ b_from_a[:3, :3].T
        viewpoint = None if self.viewpoint is None else transform_points(b_from_a, self.viewpoint[None])[0]
        return replace(
            self, points=transform_points(b_from_a, self.points), normals=normals, viewpoint=viewpoint
        )

    def intensity(self) -> np.ndarray:
        """Grey scale per point (0.5 everywhere when the cloud has no colour)."""
        if self.colours is None:
            return np.full(len(self.points), 0.5)
        return intensity(self.colours)
