"""The objectdb service: the template store on the bus.

| key | model | direction |
|---|---|---|
| ``objectdb/objects/<name>`` | (none) -> ObjectTemplate | queryable: get |
| ``objectdb/objects/<name>`` | ObjectTemplate -> ObjectTemplate (as stored) | queryable: put (a new version) |
| ``objectdb/list`` | (none) -> ObjectList | queryable |
| ``objectdb/delete/<name>`` | (none) -> ObjectChange | queryable |
| ``objectdb/grasps/<name>`` | GraspsUpdate -> ObjectTemplate (with them) | queryable: grasps for a version |
| ``objectdb/change`` | ObjectChange | out, after every committed put or delete |

A put on the bus replaces an existing template (its version goes up); the command line refuses
duplicates instead. Store calls run in a worker thread so the loop keeps serving.
"""

from __future__ import annotations

import asyncio
import logging
import time

from telepick import keys
from telepick.bus import Bus, Request
from telepick.errors import InputError
from telepick.messages import ObjectTemplate
from telepick.messages.objectdb import GraspsUpdate, ObjectChange, ObjectList

from .config import ObjectDbSettings
from .store import ObjectStore

__all__ = ["Settings", "run"]

Settings = ObjectDbSettings

log = logging.getLogger("telepick.objectdb")


def _name_of(request: Request) -> str:
    name = request.key.rsplit("/", 1)[-1]
    if "*" in name:
        raise InputError(f"name one object, not {name!r} (list them on objectdb/list)")
    return name


async def run(settings: Settings, bus: Bus, *, store: ObjectStore | None = None) -> None:
    """Serve the library until cancelled (``store`` replaces the configured file, for tests)."""
    cell = settings.bus.cell
    store = store or ObjectStore(settings.database_path, busy_timeout_s=settings.busy_timeout_s)
    change_key = keys.objectdb_change(cell)

    async def on_object(request: Request) -> ObjectTemplate:
        name = _name_of(request)
        if request.payload is None:
            return await asyncio.to_thread(store.get, name)
        template = request.decode(ObjectTemplate)
        if template.name != name:
            raise InputError(f"the template is named {template.name!r} but was put on {name!r}")
        stored = await asyncio.to_thread(store.put, template, replace=True)
        log.info("stored %s version %d (%d points)", name, stored.version, len(stored.points))
        bus.publish(change_key, ObjectChange(stamp_nanos=time.time_ns(), name=name, change="put", version=stored.version))
        return stored

    async def on_list(request: Request) -> ObjectList:
        objects = await asyncio.to_thread(store.list)
        return ObjectList(stamp_nanos=time.time_ns(), objects=objects)

    async def on_delete(request: Request) -> ObjectChange:
        name = _name_of(request)
        removed = await asyncio.to_thread(store.delete, name)
        log.info("removed %s (%d versions)", name, removed)
        change = ObjectChange(stamp_nanos=time.time_ns(), name=name, change="delete")
        bus.publish(change_key, change)
        return change

    async def on_grasps(request: Request) -> ObjectTemplate:
        name = _name_of(request)
        update = request.decode(GraspsUpdate)
        if update.name != name:
            raise InputError(f"the grasps are for {update.name!r} but were put on {name!r}")
        stored = await asyncio.to_thread(store.attach_grasps, name, update.version, update.grasps)
        log.info("stored %d grasps with %s version %d", len(update.grasps.width_m), name, update.version)
        return stored

    tokens = [
        bus.serve(keys.objectdb_object(cell, "*"), on_object),
        bus.serve(keys.objectdb_list(cell), on_list),
        bus.serve(keys.objectdb_delete(cell, "*"), on_delete),
        bus.serve(keys.objectdb_grasps(cell, "*"), on_grasps),
    ]
    log.info("object library %s: %d templates", store.path, len(store.list()))
    try:
        await asyncio.Event().wait()
    finally:
        for token in tokens:
            token.undeclare()
        store.close()
