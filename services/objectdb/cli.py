"""``telepick objects add|list|show|remove|export``: the object library from the command line.

The commands open the library's SQLite file directly (``--db``, else the objectdb settings'
``database_path``), which is safe beside a running objectdb service: both go through SQLite's
transactions. Heavy imports stay inside the functions.
"""

from __future__ import annotations

import argparse
import json
import sys
from datetime import UTC, datetime
from pathlib import Path

__all__ = ["add_commands"]


def _store(args: argparse.Namespace):  # -> ObjectStore
    from telepick.config import load_settings

    from .config import ObjectDbSettings
    from .store import ObjectStore

    path = args.db
    if path is None:
        path = load_settings(ObjectDbSettings).database_path
    return ObjectStore(path)


def _out(text: str, *, err: bool = False) -> None:
    """One line to stdout (or stderr): the command's output."""
    (sys.stderr if err else sys.stdout).write(text + "\n")


def _when(nanos: int) -> str:
    return datetime.fromtimestamp(nanos / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S UTC")


def _cmd_add(args: argparse.Namespace) -> int:
    import time

    from telepick.errors import InputError

    from .files import load_model, template_from_file
    from .segment import Box, template_from_selection

    store = _store(args)
    if not args.replace and args.name in store.names():
        raise InputError(f"an object named {args.name!r} already exists; remove it first or pass --replace")
    if args.box is not None or args.point is not None:
        model = load_model(args.model, scale=args.scale)
        box = Box.from_min_max(args.box[:3], args.box[3:]) if args.box is not None else None
        template, world_from_object = template_from_selection(
            args.name,
            model.points,
            normals=model.normals,
            colours=model.colours,
            box=box,
            point=None if args.point is None else args.point,
            material=args.material,
            colour=args.colour,
            notes=args.notes,
            stamp_nanos=time.time_ns(),
        )
        where = world_from_object[:3, 3].round(4).tolist()
        _out(f"segmented {len(template.points)} points of {args.model}; object origin at {where}", err=True)
    else:
        template = template_from_file(
            args.name,
            args.model,
            material=args.material,
            colour=args.colour,
            notes=args.notes,
            scale=args.scale,
            stamp_nanos=time.time_ns(),
        )
    stored = store.put(template, replace=args.replace)
    _out(f"{stored.name} version {stored.version}: {len(stored.points)} points"
          f"{', mesh' if stored.mesh_vertices is not None else ''} -> {store.path}")
    return 0


def _cmd_list(args: argparse.Namespace) -> int:
    objects = _store(args).list()
    if args.json:
        _out(json.dumps([o.model_dump(mode="json") for o in objects], indent=1))
        return 0
    if not objects:
        _out("no objects", err=True)
        return 0
    _out(f"{'name':<24} {'version':>7} {'points':>7}  {'material':<12} {'colour':<10} updated")
    for o in objects:
        _out(f"{o.name:<24} {o.version:>7} {o.point_count:>7}  {o.material:<12} {o.colour:<10} {_when(o.updated_nanos)}")
    return 0


def _cmd_show(args: argparse.Namespace) -> int:
    import numpy as np

    store = _store(args)
    template = store.get(args.name, args.version)
    points = np.asarray(template.points, dtype=np.float64)
    extent = points.max(axis=0) - points.min(axis=0)
    info = {
        "name": template.name,
        "version": template.version,
        "versions": store.versions(template.name),
        "material": template.material,
        "colour": template.colour,
        "notes": template.notes,
        "points": len(points),
        "normals": template.normals is not None,
        "colours": template.colours is not None,
        "mesh_triangles": 0 if template.mesh_triangles is None else len(template.mesh_triangles),
        "extent_m": extent.round(6).tolist(),
        "created": _when(template.created_nanos),
        "updated": _when(template.updated_nanos),
    }
    _out(json.dumps(info, indent=1))
    return 0


def _cmd_remove(args: argparse.Namespace) -> int:
    removed = _store(args).delete(args.name)
    _out(f"removed {args.name} ({removed} version{'s' if removed != 1 else ''})")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from .files import write_template

    template = _store(args).get(args.name, args.version)
    path = write_template(template, args.file)
    _out(f"{template.name} version {template.version} -> {path}")
    return 0


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """``telepick objects ...``."""
    parser = subparsers.add_parser("objects", help="the object library: add, list, show, remove, export templates")
    sub = parser.add_subparsers(dest="objects_command", required=True, metavar="COMMAND")

    def common(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
        p.add_argument("--db", type=Path, metavar="FILE", help="the library's SQLite file (default: objectdb settings)")
        return p

    p = common(sub.add_parser("add", help="store a template from a mesh, a cloud, or a selection in a model"))
    p.add_argument("name", metavar="NAME")
    p.add_argument("--model", type=Path, required=True, metavar="FILE", help="mesh (PLY/STL/OBJ) or point cloud (PLY/PCD)")
    p.add_argument("--material", default="")
    p.add_argument("--colour", default="")
    p.add_argument("--notes", default="")
    p.add_argument("--scale", type=float, default=1.0, help="metres per file unit (0.001 for millimetres)")
    select = p.add_mutually_exclusive_group()
    select.add_argument("--box", type=float, nargs=6, metavar=("X0", "Y0", "Z0", "X1", "Y1", "Z1"),
                        help="segment the object inside this axis-aligned box of the model")
    select.add_argument("--point", type=float, nargs=3, metavar=("X", "Y", "Z"),
                        help="segment the object around this clicked point of the model")
    p.add_argument("--replace", action="store_true", help="store as a new version of an existing name")
    p.set_defaults(func=_cmd_add)

    p = common(sub.add_parser("list", help="every template, newest version"))
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_list)

    p = common(sub.add_parser("show", help="one template's properties and size"))
    p.add_argument("name", metavar="NAME")
    p.add_argument("--version", type=int)
    p.set_defaults(func=_cmd_show)

    p = common(sub.add_parser("remove", help="delete a template (every version)"))
    p.add_argument("name", metavar="NAME")
    p.set_defaults(func=_cmd_remove)

    p = common(sub.add_parser("export", help="write a template's mesh (or cloud) to a file"))
    p.add_argument("name", metavar="NAME")
    p.add_argument("file", type=Path, metavar="FILE")
    p.add_argument("--version", type=int)
    p.set_defaults(func=_cmd_export)
