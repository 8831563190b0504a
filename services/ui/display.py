"""Geometry for the browser: decimation and the binary frames the page reads.

A browser draws a few hundred thousand points or triangles fluidly (even on a software
renderer), not millions, and every byte crosses the network to the operator. So the model cloud
is strided down to ``max_points`` (the fusion model's order is frame after frame, so a stride
samples every part of the cell evenly) and the mesh is simplified by vertex clustering on a grid
chosen to land under ``max_triangles``. Both are plain numpy, with no Open3D in the console.

A binary frame is ``u32 header length | JSON header | padding to 4 | arrays``; the header lists
each array's name, dtype, shape and byte offset, so the page wraps them in typed arrays without
copying.
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "DisplayCloud",
    "DisplayMesh",
    "decimate_cloud",
    "decimate_mesh",
    "pack_frame",
    "unpack_frame",
]

_JS_TYPES = {"<f4": "float32", "|u1": "uint8", "<u4": "uint32", "<f8": "float64"}


@dataclass(frozen=True)
class DisplayCloud:
    """A cloud as shown: points (float32 Nx3), colours (uint8 Nx3) and how many the model had."""

    points: np.ndarray
    colours: np.ndarray
    total: int


@dataclass(frozen=True)
class DisplayMesh:
    """A mesh as shown: vertices, triangles (uint32), vertex colours, and the model's count."""

    vertices: np.ndarray
    triangles: np.ndarray
    colours: np.ndarray
    total_triangles: int


def _grey(n: int) -> np.ndarray:
    return np.full((n, 3), 170, dtype=np.uint8)


def decimate_cloud(
    points: np.ndarray, colours: np.ndarray | None, max_points: int, *, shuffle: bool = False
) -> DisplayCloud:
    """At most ``max_points`` of the cloud, every k-th one; grey where it has no colours.

    With ``shuffle`` the kept points come in a fixed pseudo-random order, so that any prefix is
    an even sample of the whole cell: the page draws a prefix while the operator moves the view
    (a point budget that holds the frame rate) and everything once the view rests.
    """
    if max_points < 1:
        raise ValueError("max_points must be at least 1")
    points = np.asarray(points)
    n = len(points)
    stride = max(1, -(-n // max_points))  # ceil
    shown = np.ascontiguousarray(points[::stride], dtype=np.float32)
    if colours is None:
        shown_colours = _grey(len(shown))
    else:
        shown_colours = np.ascontiguousarray(np.asarray(colours)[::stride], dtype=np.uint8)
    finite = np.isfinite(shown).all(axis=1)
    if not finite.all():
        shown, shown_colours = shown[finite], shown_colours[finite]
    if shuffle and len(shown) > 1:
        order = np.random.default_rng(len(shown)).permutation(len(shown))
        shown, shown_colours = shown[order], shown_colours[order]
    return DisplayCloud(shown, shown_colours, n)


def decimate_mesh(
    vertices: np.ndarray,
    triangles: np.ndarray,
    colours: np.ndarray | None,
    max_triangles: int,
) -> DisplayMesh:
    """The mesh with at most ``max_triangles`` triangles (vertex clustering on a grid).

    Vertices in one grid cell merge into their mean (colours too); triangles that collapse or
    repeat go. The cell size starts at the one that would keep about ``max_triangles`` on a
    surface and grows until the count fits.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    triangles = np.asarray(triangles, dtype=np.int64)
    total = len(triangles)
    colours = _grey(len(vertices)) if colours is None else np.asarray(colours, dtype=np.uint8)
    if total <= max_triangles or len(vertices) == 0:
        return DisplayMesh(
            vertices.astype(np.float32), triangles.astype(np.uint32), np.ascontiguousarray(colours), total
        )
    lower = vertices.min(axis=0)
    extent = float(np.max(vertices.max(axis=0) - lower)) or 1.0
    # A surface of area A meshed with cells of size h holds about 2 A / h^2 triangles.
    area = float(
        0.5 * np.linalg.norm(
            np.cross(vertices[triangles[:, 1]] - vertices[triangles[:, 0]], vertices[triangles[:, 2]] - vertices[triangles[:, 0]]),
            axis=1,
        ).sum()
    )
    cell = max(np.sqrt(2.0 * area / max_triangles), extent * 1e-4)
    while True:
        cells = np.floor((vertices - lower) / cell).astype(np.int64)
        keys, inverse = np.unique(cells, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        merged_tri = inverse[triangles]
        a, b, c = merged_tri.T
        merged_tri = merged_tri[(a != b) & (b != c) & (a != c)]
        _, first = np.unique(np.sort(merged_tri, axis=1), axis=0, return_index=True)
        tri = merged_tri[np.sort(first)]
        if len(tri) <= max_triangles:
            break
        cell *= 1.3
    count = np.bincount(inverse, minlength=len(keys)).astype(np.float64)[:, None]
    merged = np.zeros((len(keys), 3))
    np.add.at(merged, inverse, vertices)
    merged /= count
    merged_colours = np.zeros((len(keys), 3))
    np.add.at(merged_colours, inverse, colours.astype(np.float64))
    merged_colours = np.clip(np.rint(merged_colours / count), 0, 255).astype(np.uint8)
    return DisplayMesh(merged.astype(np.float32), tri.astype(np.uint32), merged_colours, total)


def pack_frame(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> bytes:
    """One binary WebSocket frame: the JSON header (with an array table) and the arrays' bytes."""
    table = []
    blobs = []
    offset = 0
    for name, array in arrays.items():
        array = np.ascontiguousarray(array)
        dtype = array.dtype.newbyteorder("<") if array.dtype.byteorder == ">" else array.dtype
        if dtype.str not in _JS_TYPES:
            raise ValueError(f"array {name!r}: dtype {dtype} has no typed array in the browser")
        data = array.astype(dtype, copy=False).tobytes()
        table.append({"name": name, "type": _JS_TYPES[dtype.str], "shape": list(array.shape), "offset": offset})
        blobs.append(data + b"\0" * (-len(data) % 8))
        offset += len(blobs[-1])
    text = json.dumps({**header, "arrays": table}, separators=(",", ":")).encode()
    start = 4 + len(text)
    padding = b" " * (-start % 8)  # arrays start 8-aligned (float64 views need it)
    return struct.pack("<I", len(text) + len(padding)) + text + padding + b"".join(blobs)


def unpack_frame(frame: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The inverse of :func:`pack_frame` (what the page does, for tests)."""
    (length,) = struct.unpack_from("<I", frame)
    header = json.loads(frame[4 : 4 + length])
    base = 4 + length
    numpy_types = {v: k for k, v in _JS_TYPES.items()}
    arrays = {}
    for entry in header.pop("arrays"):
        dtype = np.dtype(numpy_types[entry["type"]])
        count = int(np.prod(entry["shape"], dtype=np.int64))
        start = base + entry["offset"]
        arrays[entry["name"]] = np.frombuffer(frame, dtype, count, start).reshape(entry["shape"])
    return header, arrays
