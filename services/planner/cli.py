"""``telepick demo`` and ``telepick bench planning``."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

__all__ = ["add_benchmarks", "add_commands"]

log = logging.getLogger("telepick.planner")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("demo", help="the whole workflow on the twin: scan, fuse, detect, pick and place")
    p.add_argument("--seed", type=int, default=0, help="object placement seed (default 0)")
    p.add_argument("--objects", type=int, default=3, help="objects on the table (default 3)")
    p.add_argument("--report", type=Path, metavar="OUT.json", help="write the report here")
    p.add_argument(
        "--detections", choices=("detector", "truth"), default="detector",
        help="where object poses come from: the detector (default) or the twin's truth (scores the planner alone)",
    )
    p.add_argument(
        "--in-process", action="store_true",
        help="every service in this process on an in-memory bus (default: a router and a process per service)",
    )
    p.set_defaults(func=_cmd_demo)


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import DemoError, run_demo

    if args.objects < 1:
        log.error("--objects must be >= 1")
        return 2

    def say(line: str) -> None:
        sys.stderr.write(line + "\n")
        sys.stderr.flush()

    try:
        report = run_demo(
            seed=args.seed, objects=args.objects, report_path=args.report, say=say,
            truth=args.detections == "truth", in_process=args.in_process,
        )  # fmt: skip
    except DemoError as error:
        say(f"demo failed: {error}")
        return 3
    totals = report["totals"]
    return 0 if totals["placed"] == totals["objects"] else 1


def add_benchmarks(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("planning", help="pick plans in twin cells: RRTConnect vs an asymptotically optimal planner")
    p.add_argument("--cells", type=int, default=4, help="twin cells (seeds) to plan in (default 4)")
    p.add_argument("--queries", type=int, default=10, help="motions per cell (default 10)")
    p.add_argument("--optimal", default="informedrrtstar", help="the optimal planner (default informedrrtstar)")
    p.add_argument("--optimal-time", type=float, default=0.5, help="its time budget per motion, s (default 0.5)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=_cmd_bench)


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(cells=args.cells, queries=args.queries, optimal=args.optimal, optimal_time_s=args.optimal_time, as_json=args.json)
