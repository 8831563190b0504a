"""Prepared templates kept on disk between runs of ``telepick detect``.

A template's preparation (keypoints, frames, descriptors, its refinement cloud: see
``Detector.prepare_template``) is most of an offline run's time when the scene is small, and
the same templates come back scene after scene. The service prepares each once and keeps it in
memory; the offline command keeps it here, so that its second scene costs what the service's
does.

An entry is named by a digest of everything its arrays follow from: the template's points,
normals and colours, the detection settings, the source of the code that prepares it (this
package and fusion's) and the numerical libraries' versions, so a changed setting, file or
release prepares it anew rather than reading a stale one. Entries are ``.npz`` files of plain
arrays (read without pickle); one that cannot be read is prepared again and rewritten.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import io
import logging
import os
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from telepick.fusion.cloud import Cloud

from .config import DetectionConfig
from .detector import Detector, PreparedTemplate

__all__ = ["TemplateCache", "default_cache_dir"]

log = logging.getLogger("telepick.detector")

_NOT_STORED = {"name", "tree", "cache"}  # the name is the caller's; the tree is rebuilt


def default_cache_dir() -> Path:
    """``$TELEPICK_CACHE/templates``, else ``$XDG_CACHE_HOME/telepick/templates``
    (``~/.cache/telepick/templates``)."""
    value = os.environ.get("TELEPICK_CACHE", "").strip()
    if value:
        return Path(value).expanduser() / "templates"
    cache = os.environ.get("XDG_CACHE_HOME", "").strip() or str(Path.home() / ".cache")
    return Path(cache) / "telepick" / "templates"


@functools.cache
def _code_digest() -> bytes:
    """The source of the modules a preparation runs (this package's and fusion's), and the
    versions of the libraries that do its arithmetic."""
    import scipy

    import telepick.fusion

    digest = hashlib.sha256(f"numpy {np.__version__} scipy {scipy.__version__}".encode())
    for package in (Path(__file__).parent, Path(telepick.fusion.__file__).parent):
        for source in sorted(package.glob("*.py")):
            digest.update(source.name.encode())
            digest.update(source.read_bytes())
    return digest.digest()


class TemplateCache:
    """Prepared templates in ``directory``, one ``.npz`` per template, settings and code."""

    def __init__(self, directory: Path | str | None = None) -> None:
        self.directory = Path(directory) if directory is not None else default_cache_dir()

    def key(
        self,
        config: DetectionConfig,
        points: np.ndarray,
        normals: np.ndarray | None = None,
        colours: np.ndarray | None = None,
        mesh: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> str:
        """The entry's name: a digest of the inputs, the settings and the code."""
        digest = hashlib.sha256(_code_digest())
        digest.update(config.model_dump_json().encode())
        for part in (points, normals, colours, *(mesh or (None, None))):
            if part is None:
                digest.update(b"none")
                continue
            array = np.ascontiguousarray(part)
            digest.update(f"{array.dtype.str}{array.shape}".encode())
            digest.update(array.tobytes())
        return digest.hexdigest()[:40]

    def prepare(
        self,
        detector: Detector,
        name: str,
        points: np.ndarray,
        *,
        normals: np.ndarray | None = None,
        colours: np.ndarray | None = None,
        mesh: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> PreparedTemplate:
        """``detector.prepare_template(name, points, ...)``, read from the cache when it holds
        it, else prepared and stored (a cache that cannot be read or written is logged and
        passed by: the preparation is only slower)."""
        path = self.directory / f"{self.key(detector.config, points, normals, colours, mesh)}.npz"
        try:
            return _read(path, name)
        except (FileNotFoundError, NotADirectoryError):
            pass  # not prepared yet
        except Exception as error:  # a truncated or foreign file: prepared again below
            log.warning("template cache entry %s unreadable (%s): preparing %s again", path, error, name)
        prepared = detector.prepare_template(name, points, normals=normals, colours=colours, mesh=mesh)
        try:
            _write(path, prepared)
        except OSError as error:
            log.warning("cannot write the template cache at %s (%s): %s is not kept", self.directory, error, name)
        return prepared


def _write(path: Path, prepared: PreparedTemplate) -> None:
    arrays: dict[str, np.ndarray] = {}
    for f in dataclasses.fields(PreparedTemplate):
        value = getattr(prepared, f.name)
        if f.name in _NOT_STORED or value is None:
            continue
        if isinstance(value, Cloud):
            for part in ("points", "colours", "normals"):
                if getattr(value, part) is not None:
                    arrays[f"{f.name}.{part}"] = getattr(value, part)
        else:
            arrays[f.name] = np.asarray(value)
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    path.parent.mkdir(parents=True, exist_ok=True)
    # Written aside and renamed: a reader (another run) never sees half a file.
    partial = path.with_name(f".{path.name}.{os.getpid()}")
    partial.write_bytes(buffer.getvalue())
    os.replace(partial, path)


def _read(path: Path, name: str) -> PreparedTemplate:
    # Read whole first: np.load leaves its file open when the archive in it is broken.
    with np.load(io.BytesIO(path.read_bytes()), allow_pickle=False) as stored:
        arrays = {key: stored[key] for key in stored.files}
    values: dict[str, object] = {"name": name}
    for f in dataclasses.fields(PreparedTemplate):
        if f.name in _NOT_STORED:
            continue
        if f.name == "fine":
            if "fine.points" in arrays:
                values["fine"] = Cloud(arrays["fine.points"], arrays.get("fine.colours"), arrays.get("fine.normals"))
            continue
        if f.name not in arrays:
            if f.default is dataclasses.MISSING and f.name != "colours":
                raise ValueError(f"no {f.name!r} in it")
            values[f.name] = None
            continue
        value = arrays[f.name]
        values[f.name] = float(value) if value.ndim == 0 else value
    return PreparedTemplate(tree=cKDTree(values["points"]), **values)  # type: ignore[arg-type]
