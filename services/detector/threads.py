"""BLAS and Open3D thread counts during detection (OpenBLAS through its own C entry points).

The pipeline's matrix products are small (a few hundred points x 3, hypotheses x 15,
6 x 6 normal equations) and many: OpenBLAS's threads cost more in hand-offs than they save,
many times over on a loaded machine (measured on the twin's scenes: the consensus step's
products ran ~10x faster on one thread). Scale-out runs one detector per core anyway. So
detection runs with ``DetectionConfig.blas_threads`` threads and restores the count after.
Where no OpenBLAS is loaded (another BLAS, an unusual build) this does nothing. Open3D's count
is held the same way (:func:`open3d_threads`).

A detection's template jobs run on threads of their own, one per core: a call inside one that
could start threads of its own (a ray cast, a large k-d tree query) takes one instead
(:func:`sharing_cores`, :func:`own_threads`), since the other jobs already hold the other cores
(ray-cast views of five of the data's meshes on two cores: 5 % less CPU). The scene's
descriptors, which a job makes for the others that wait on them, keep their threads.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any

__all__ = ["blas_threads", "open3d_threads", "own_threads", "sharing_cores"]

# (set, get) entry points of the OpenBLAS builds numpy and scipy ship (64-bit and 32-bit
# integer interfaces), then a plain OpenBLAS.
_NAMES = [
    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
    ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
    ("openblas_set_num_threads", "openblas_get_num_threads"),
]
_lock = threading.Lock()
_handles: dict[str, tuple[object, object] | None] = {}  # by library path


def _libraries() -> list[tuple[object, object]]:
    """(set, get) of every OpenBLAS loaded in this process now (each opened once)."""
    try:
        with open("/proc/self/maps") as maps:
            paths = {line.rsplit(" ", 1)[-1].strip() for line in maps if "openblas" in line.lower()}
    except OSError:
        return []
    for path in sorted(paths - _handles.keys()):
        _handles[path] = None
        if "openblas" not in path.rsplit("/", 1)[-1].lower():
            continue
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _NAMES:
            setter, getter = getattr(lib, set_name, None), getattr(lib, get_name, None)
            if setter is not None and getter is not None:
                setter.argtypes, setter.restype, getter.restype = [ctypes.c_int], None, ctypes.c_int
                _handles[path] = (setter, getter)
                break
    return [_handles[p] for p in sorted(paths) if _handles.get(p) is not None]


@dataclass
class _Held:
    """A process-wide setting held by nested blocks on any thread: set by the first block in,
    restored by the last one out."""

    depth: int = 0
    restore: list[tuple[Any, int]] = field(default_factory=list)


_blas = _Held()
_open3d = _Held()
_sharing = threading.local()  # .cores: this thread is one of several that share the cores


@contextmanager
def _holding(held: _Held, count: int, controls: Callable[[], list[tuple[Any, Any]]]) -> Iterator[None]:
    """Run the block with every ``(set, get)`` of ``controls()`` at ``count`` (0: as they are)."""
    if count <= 0:
        yield
        return
    with _lock:
        if held.depth == 0:
            held.restore = [(set_, int(get())) for set_, get in controls()]
            for set_, _ in held.restore:
                set_(count)
        held.depth += 1
    try:
        yield
    finally:
        with _lock:
            held.depth -= 1
            if held.depth == 0:
                for set_, n in held.restore:
                    set_(n)


def blas_threads(count: int) -> AbstractContextManager[None]:
    """Run the block with ``count`` BLAS threads (0: leave them as they are). Re-entrant from
    any thread; the outermost block restores the counts it found."""
    return _holding(_blas, count, _libraries)


def open3d_threads(count: int) -> AbstractContextManager[None]:
    """Run the block with Open3D's thread count at ``count`` (0: as it is), as :func:`blas_threads`.

    Its ICP sums its normal equations over its threads in whichever order they finish: poses
    differed in the last bits from run to run, and the detector's own threads use the cores.
    """

    def controls() -> list[tuple[Any, Any]]:
        import open3d as o3d

        return [(o3d.utility.set_max_threads, o3d.utility.get_max_threads)]

    return _holding(_open3d, count, controls)


@contextmanager
def sharing_cores() -> Iterator[None]:
    """Run the block as one of several threads that share the cores (a detection's template
    jobs): :func:`own_threads` is 1 inside it."""
    before = getattr(_sharing, "cores", False)
    _sharing.cores = True
    try:
        yield
    finally:
        _sharing.cores = before


def own_threads(count: int) -> int:
    """The threads a call may start of its own: ``count``, or 1 inside :func:`sharing_cores`."""
    return 1 if getattr(_sharing, "cores", False) else count
