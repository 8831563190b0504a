"""The objectdb service on the in-memory bus, and the command line's refusals."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest

from telepick import keys
from telepick.bus import InMemoryBus
from telepick.cli import main as telepick
from telepick.errors import QueryError
from telepick.messages import ObjectTemplate
from telepick.messages.objectdb import ObjectChange, ObjectList
from telepick.objectdb.config import ObjectDbSettings
from telepick.objectdb.service import run
from telepick.objectdb.store import ObjectStore


def _template(name: str) -> ObjectTemplate:
    points = np.random.default_rng(0).normal(size=(30, 3)).astype(np.float32)
    return ObjectTemplate(stamp_nanos=1, name=name, points=points, material="steel")


async def _first(sub):  # noqa: ANN001, ANN202
    async for item in sub:
        return item
    return None


def test_get_put_list_delete_and_change_events(tmp_path: Path) -> None:
    async def scenario() -> None:
        bus = InMemoryBus()
        settings = ObjectDbSettings(database_path=tmp_path / "lib.sqlite")
        task = asyncio.create_task(run(settings, bus))
        await asyncio.sleep(0.05)
        changes = bus.subscribe(keys.objectdb_change("c1"), ObjectChange)
        stored = await _first(bus.query(keys.objectdb_object("c1", "plug"), ObjectTemplate, payload=_template("plug")))
        assert stored.version == 1
        again = await _first(bus.query(keys.objectdb_object("c1", "plug"), ObjectTemplate, payload=_template("plug")))
        assert again.version == 2
        got = await _first(bus.query(keys.objectdb_object("c1", "plug"), ObjectTemplate))
        assert got.material == "steel" and got.version == 2
        listing = await _first(bus.query(keys.objectdb_list("c1"), ObjectList))
        assert [o.name for o in listing.objects] == ["plug"]
        with pytest.raises(QueryError, match="named 'plug' but was put on 'other'"):
            await _first(bus.query(keys.objectdb_object("c1", "other"), ObjectTemplate, payload=_template("plug")))
        deleted = await _first(bus.query(keys.objectdb_delete("c1", "plug"), ObjectChange))
        assert deleted.change == "delete"
        with pytest.raises(QueryError, match="no object named 'plug'"):
            await _first(bus.query(keys.objectdb_object("c1", "plug"), ObjectTemplate))
        seen = [(await changes.next(1.0)).change for _ in range(3)]
        assert seen == ["put", "put", "delete"]
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(scenario())


def test_cli_add_list_show_export_remove_and_refusals(tmp_path: Path, shared_data: Path, capsys) -> None:  # noqa: ANN001
    db = str(tmp_path / "lib.sqlite")
    mesh = str(shared_data / "object_meshes" / "tless" / "obj_04.stl")
    assert telepick(["objects", "add", "plug", "--model", mesh, "--scale", "0.001", "--material", "pa6", "--db", db]) == 0
    assert telepick(["objects", "add", "plug", "--model", mesh, "--db", db]) == 2
    assert "already exists" in capsys.readouterr().err
    assert telepick(["objects", "add", "x", "--model", str(tmp_path / "missing.ply"), "--db", db]) == 2
    assert "no such file" in capsys.readouterr().err
    (tmp_path / "junk.ply").write_text("not a ply\n")
    assert telepick(["objects", "add", "x", "--model", str(tmp_path / "junk.ply"), "--db", db]) == 2
    assert "cannot read" in capsys.readouterr().err
    assert telepick(["objects", "list", "--db", db]) == 0
    assert "plug" in capsys.readouterr().out
    assert telepick(["objects", "show", "plug", "--db", db]) == 0
    assert '"material": "pa6"' in capsys.readouterr().out
    assert telepick(["objects", "export", "plug", str(tmp_path / "plug.ply"), "--db", db]) == 0
    assert (tmp_path / "plug.ply").stat().st_size > 0
    assert telepick(["objects", "remove", "plug", "--db", db]) == 0
    assert telepick(["objects", "remove", "plug", "--db", db]) == 2
    assert ObjectStore(db).names() == []
