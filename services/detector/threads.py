"""BLAS thread count during detection (OpenBLAS, through its own C entry points).

The pipeline's matrix products are small (a few hundred points x 3, hypotheses x 15,
6 x 6 normal equations) and many: OpenBLAS's threads cost more in hand-offs than they save,
many times over on a loaded machine (measured on the twin's scenes: the consensus step's
products ran ~10x faster on one thread). Scale-out runs one detector per core anyway. So
detection runs with ``DetectionConfig.blas_threads`` threads and restores the count after.
Where no OpenBLAS is loaded (another BLAS, an unusual build) this does nothing.
"""

from __future__ import annotations

import ctypes
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["blas_threads"]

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
_depth = 0
_saved: list[int] = []
_libs: list[tuple[object, object]] = []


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


@contextmanager
def blas_threads(count: int) -> Iterator[None]:
    """Run the block with ``count`` BLAS threads (0: leave them as they are). Re-entrant;
    the outermost block restores the counts it found."""
    global _depth, _saved
    if count <= 0:
        yield
        return
    global _libs
    with _lock:
        if _depth == 0:
            _libs = _libraries()
            _saved = [int(get()) for _, get in _libs]
            for set_, _ in _libs:
                set_(count)
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0:
                for (set_, _), n in zip(_libs, _saved, strict=True):
                    set_(n)
