"""``telepick twin export`` and ``telepick bench twin``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

__all__ = ["add_benchmarks", "add_commands"]

log = logging.getLogger("telepick.capture")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("twin", help="the digital twin, offline")
    twin = p.add_subparsers(dest="twin_command", required=True, metavar="COMMAND")
    e = twin.add_parser("export", help="scan the twin and write a TUM-layout RGB-D folder with ground truth")
    e.add_argument("directory", type=Path, metavar="DIR")
    e.add_argument("--seed", type=int, default=0, help="object placement seed (default 0)")
    e.add_argument("--frames", type=int, default=120, help="frames spread over the scan (default 120)")
    e.add_argument("--objects", type=int, default=5, help="objects on the table (default 5)")
    e.set_defaults(func=_cmd_export)


def _cmd_export(args: argparse.Namespace) -> int:
    from telepick.cli_support import progress

    from .export import export_twin

    if args.frames < 1 or args.objects < 0:
        log.error("--frames must be >= 1 and --objects >= 0")
        return 2
    bar = iter(progress(range(args.frames), total=args.frames, desc="twin export", unit="frame"))
    try:
        result = export_twin(
            args.directory, seed=args.seed, frames=args.frames, objects=args.objects, on_frame=lambda _: next(bar, None)
        )
    except ValueError as error:
        log.error("%s", error)
        return 1
    log.info("wrote %d frames of a %.1f s scan to %s", result.frames, result.duration_s, result.directory)
    return 0


def add_benchmarks(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("twin", help="rendered frames per second and the robot's state rate")
    p.add_argument("--frames", type=int, default=60, help="frames to render (default 60)")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--seconds", type=float, default=3.0, help="how long to run the state loop (default 3)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_cmd_bench)


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(frames=args.frames, width=args.width, height=args.height, seconds=args.seconds, as_json=args.json)
