"""Settings of the object library (every default lives here; env: ``TELEPICK_OBJECTDB_*``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import ClassVar

from pydantic import Field

from telepick.config import ServiceSettings

__all__ = ["ObjectDbSettings", "default_database_path"]


def default_database_path() -> Path:
    """``$XDG_DATA_HOME/telepick/objects.sqlite`` (``~/.local/share`` when unset)."""
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "telepick" / "objects.sqlite"


class ObjectDbSettings(ServiceSettings):
    """The object library: where its SQLite file lives and how long writers wait for the lock."""

    service_name: ClassVar[str] = "objectdb"

    database_path: Path = Field(default_factory=default_database_path, description="The SQLite file")
    busy_timeout_s: float = Field(default=30.0, gt=0, description="How long a writer waits for the lock")
