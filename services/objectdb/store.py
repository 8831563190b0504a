"""The object library's store: templates in an embedded SQLite database.

One row per stored version of a template, ``(name, version)`` the key; the newest version is the
template. The payload is the template's msgpack encoding (the same bytes as on the bus), beside
plain columns for what listings need. The database runs in WAL mode with ``synchronous=FULL``
and every write is one ``BEGIN IMMEDIATE`` transaction, so a process killed mid-write loses
only its uncommitted transaction and never leaves a torn row; concurrent writers (threads or
processes) queue on SQLite's write lock (``busy_timeout``) instead of failing.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from telepick.codec import decode, encode
from telepick.errors import InputError
from telepick.messages import ObjectTemplate, TemplateGrasps
from telepick.messages.objectdb import ObjectInfo

__all__ = ["DuplicateNameError", "ObjectNotFoundError", "ObjectStore", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS templates (
    name TEXT NOT NULL,
    version INTEGER NOT NULL,
    material TEXT NOT NULL,
    colour TEXT NOT NULL,
    notes TEXT NOT NULL,
    point_count INTEGER NOT NULL,
    has_mesh INTEGER NOT NULL,
    created_nanos INTEGER NOT NULL,
    updated_nanos INTEGER NOT NULL,
    payload BLOB NOT NULL,
    PRIMARY KEY (name, version)
);
"""


class DuplicateNameError(InputError):
    """A template of that name is already stored (and replacing was not asked for)."""


class ObjectNotFoundError(InputError):
    """No template of that name (or version) is stored."""


class ObjectStore:
    """Versioned templates in one SQLite file; safe to share between threads and processes.

    Each thread gets its own connection (SQLite connections must not cross threads); every
    process opening the same file sees every committed write.
    """

    def __init__(self, path: Path | str, *, busy_timeout_s: float = 30.0) -> None:
        self.path = Path(path).expanduser()
        self.busy_timeout_s = busy_timeout_s
        self._local = threading.local()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self._write() as db:
            for statement in filter(str.strip, _SCHEMA.split(";")):
                db.execute(statement)
            db.execute(
                "INSERT OR IGNORE INTO meta (key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),)
            )

    # Public interface -----------------------------------------------------------------------
    def put(self, template: ObjectTemplate, *, replace: bool = False) -> ObjectTemplate:
        """Store ``template`` as its name's next version and return it as stored.

        A new name starts at version 1; an existing one is refused with DuplicateNameError
        unless ``replace``, in which case the version goes up and ``created_nanos`` is kept.
        """
        now = time.time_ns()
        with self._write() as db:
            row = db.execute(
                "SELECT MAX(version), MIN(created_nanos) FROM templates WHERE name = ?", (template.name,)
            ).fetchone()
            latest, created = row if row is not None else (None, None)
            if latest is not None and not replace:
                raise DuplicateNameError(
                    f"an object named {template.name!r} already exists (version {latest}); "
                    "remove it first or choose another name"
                )
            version = 1 if latest is None else int(latest) + 1
            stored = template.model_copy(
                update={
                    "grasps": None,  # a new version's geometry needs its own
                    "version": version,
                    "created_nanos": now if created is None else int(created),
                    "updated_nanos": now,
                }
            )
            db.execute(
                "INSERT INTO templates VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    stored.name,
                    version,
                    stored.material,
                    stored.colour,
                    stored.notes,
                    len(stored.points),
                    int(stored.mesh_vertices is not None),
                    stored.created_nanos,
                    stored.updated_nanos,
                    encode(stored),
                ),
            )
        return stored

    def get(self, name: str, version: int | None = None) -> ObjectTemplate:
        """The newest (or the given) version of ``name``; ObjectNotFoundError if there is none."""
        if version is None:
            sql, args = "SELECT payload FROM templates WHERE name = ? ORDER BY version DESC LIMIT 1", (name,)
        else:
            sql, args = "SELECT payload FROM templates WHERE name = ? AND version = ?", (name, version)
        row = self._read().execute(sql, args).fetchone()
        if row is None:
            which = "" if version is None else f" version {version}"
            raise ObjectNotFoundError(f"no object named {name!r}{which} in {self.path}")
        return decode(bytes(row[0]), ObjectTemplate)

    def attach_grasps(self, name: str, version: int, grasps: TemplateGrasps) -> ObjectTemplate:
        """Store ``grasps`` with version ``version`` of ``name`` (the version stays).

        ObjectNotFoundError if that version is not stored; InputError if it is no longer the
        newest (grasps of an outdated geometry are of no use).
        """
        with self._write() as db:
            row = db.execute("SELECT MAX(version) FROM templates WHERE name = ?", (name,)).fetchone()
            latest = None if row is None or row[0] is None else int(row[0])
            if latest is None:
                raise ObjectNotFoundError(f"no object named {name!r} in {self.path}")
            if latest != version:
                raise InputError(f"{name!r} is at version {latest} now, not {version}: its grasps are outdated")
            payload = db.execute("SELECT payload FROM templates WHERE name = ? AND version = ?", (name, version)).fetchone()
            stored = decode(bytes(payload[0]), ObjectTemplate).model_copy(update={"grasps": grasps})
            db.execute(
                "UPDATE templates SET payload = ? WHERE name = ? AND version = ?", (encode(stored), name, version)
            )
        return stored

    def list(self) -> list[ObjectInfo]:
        """The newest version of every template, by name."""
        rows = self._read().execute(
            """SELECT t.name, t.material, t.colour, t.notes, t.version, t.created_nanos,
                      t.updated_nanos, t.point_count, t.has_mesh
               FROM templates t
               JOIN (SELECT name, MAX(version) AS v FROM templates GROUP BY name) latest
                 ON t.name = latest.name AND t.version = latest.v
               ORDER BY t.name"""
        ).fetchall()
        return [
            ObjectInfo(
                name=r[0], material=r[1], colour=r[2], notes=r[3], version=r[4],
                created_nanos=r[5], updated_nanos=r[6], point_count=r[7], has_mesh=bool(r[8]),
            )
            for r in rows
        ]  # fmt: skip

    def names(self) -> list[str]:
        return [info.name for info in self.list()]

    def versions(self, name: str) -> list[int]:
        """Every stored version of ``name``, oldest first."""
        rows = self._read().execute("SELECT version FROM templates WHERE name = ? ORDER BY version", (name,))
        return [int(r[0]) for r in rows]

    def delete(self, name: str) -> int:
        """Remove every version of ``name``; returns how many. ObjectNotFoundError if none."""
        with self._write() as db:
            removed = db.execute("DELETE FROM templates WHERE name = ?", (name,)).rowcount
        if removed == 0:
            raise ObjectNotFoundError(f"no object named {name!r} in {self.path}")
        return int(removed)

    def check(self) -> str:
        """SQLite's integrity check: ``"ok"`` for a sound file."""
        return str(self._read().execute("PRAGMA integrity_check").fetchone()[0])

    def close(self) -> None:
        """Close this thread's connection (others close when their threads end)."""
        connection = getattr(self._local, "connection", None)
        if connection is not None:
            connection.close()
            self._local.connection = None

    # Private interface ----------------------------------------------------------------------
    def _connection(self) -> sqlite3.Connection:
        connection = getattr(self._local, "connection", None)
        if connection is None:
            # isolation_level=None: we issue BEGIN/COMMIT ourselves.
            connection = sqlite3.connect(self.path, timeout=self.busy_timeout_s, isolation_level=None)
            connection.execute(f"PRAGMA busy_timeout = {int(self.busy_timeout_s * 1000)}")
            connection.execute("PRAGMA journal_mode = WAL")
            connection.execute("PRAGMA synchronous = FULL")
            self._local.connection = connection
        return connection

    def _read(self) -> sqlite3.Connection:
        return self._connection()

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction: all of it is committed, or none of it."""
        db = self._connection()
        db.execute("BEGIN IMMEDIATE")
        try:
            yield db
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")
