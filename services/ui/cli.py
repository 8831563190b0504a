"""The console's command line: ``telepick bench ui`` (the service itself is ``telepick run ui``)."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["add_benchmarks"]


def add_benchmarks(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("ui", help="console: model-update latency and 3D frame rate in headless Chromium")
    p.add_argument("--points", type=int, default=1_000_000, help="points of the model (default 1,000,000)")
    p.add_argument("--updates", type=int, default=5, help="model updates timed (default 5, plus one warm-up)")
    p.add_argument("--seconds", type=float, default=5.0, help="seconds of orbiting per frame-rate run (default 5)")
    p.add_argument("--max-points", type=int, default=None, help="display decimation (default: the ui's setting)")
    p.add_argument("--screenshot", type=Path, default=None, metavar="PNG", help="save the console at the end")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_bench)


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(
        points=args.points, updates=args.updates, fps_seconds=args.seconds, max_points=args.max_points,
        as_json=args.json, screenshot=args.screenshot,
    )
