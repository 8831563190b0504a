"""``telepick detect`` (offline detection on files) and ``telepick bench detection``.

Module-level imports stay light; the pipeline loads inside the commands.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_benchmarks", "add_commands"]


def _template_argument(value: str) -> tuple[str, Path]:
    name, sep, file = value.partition("=")
    if not sep or not name or not file:
        raise argparse.ArgumentTypeError(f"expected NAME=FILE, got {value!r}")
    return name, Path(file)


def _cmd_detect(args: argparse.Namespace) -> int:
    import numpy as np

    from telepick.config import load_settings

    from .config import DetectorSettings
    from .offline import detect_files
    from .template_cache import TemplateCache

    config = load_settings(DetectorSettings, args.config).detection
    if args.threshold is not None:
        config = config.model_copy(update={"max_squared_distance": args.threshold})
    viewpoint = None if args.viewpoint is None else np.asarray(args.viewpoint, dtype=float)
    cache = None if args.no_cache else TemplateCache(args.cache_dir)
    result = detect_files(args.scene, args.template, config=config, scale=args.scale, viewpoint=viewpoint, cache=cache)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
        sys.stderr.write(f"{len(result['detections'])} detections in {result['time_s']:.2f} s -> {args.out}\n")
    else:
        sys.stdout.write(text + "\n")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(
        as_json=args.json, scenes=args.scenes, instances=args.instances, baseline=not args.no_baseline,
        unseen=args.unseen or (args.scenes if args.parts else 0), parts=args.parts or (), parts_scale=args.parts_scale,
    )


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """``telepick detect SCENE --template NAME=FILE ... [--out FILE]``."""
    p = subparsers.add_parser("detect", help="find templates in a scene file (offline, the service's code)")
    p.add_argument("scene", type=Path, metavar="SCENE.ply", help="point cloud (or mesh) of the scene")
    p.add_argument("--template", type=_template_argument, action="append", required=True, metavar="NAME=FILE",
                   help="a template: mesh (PLY/STL/OBJ) or point cloud; repeatable")
    p.add_argument("--out", type=Path, metavar="FILE", help="write the JSON here (default: stdout)")
    p.add_argument("--scale", type=float, help="metres per file unit, for scene and templates (0.001: mm; default: millimetres when a template is over 5 units across, else metres)")
    p.add_argument("--viewpoint", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="where the scene was seen from (orients normals when the file has none; a single view's poses are then fitted along its rays)")
    p.add_argument("--threshold", type=float, help="squared descriptor distance for a correspondence (default 0.45)")
    p.add_argument("--config", type=Path, metavar="FILE", help="detector settings (YAML/JSON)")
    p.add_argument("--cache-dir", type=Path, metavar="DIR",
                   help="where prepared templates are kept between runs (default: $TELEPICK_CACHE/templates, else ~/.cache/telepick/templates)")
    p.add_argument("--no-cache", action="store_true", help="prepare every template anew, keep nothing")
    p.set_defaults(func=_cmd_detect)


def add_benchmarks(subparsers: argparse._SubParsersAction) -> None:
    """``telepick bench detection``."""
    p = subparsers.add_parser("detection", help="ours vs Open3D FPFH+RANSAC+ICP on twin scenes; Table 1 keypoints")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--scenes", type=int, default=4, help="scenes per kind (single view, fused scan, cluttered view)")
    p.add_argument("--instances", type=int, default=1, help="detector processes sharing the templates")
    p.add_argument("--no-baseline", action="store_true", help="skip the Open3D baseline")
    p.add_argument("--unseen", type=int, default=0, metavar="N",
                   help="also N single views, fused scans and cluttered views of made-up parts, detected from PLY files as telepick detect does")
    p.add_argument("--parts", type=Path, nargs="+", metavar="FILE",
                   help="meshes (PLY/STL/OBJ) the --unseen scenes are made of instead (five per scene, drawn by its seed; "
                   "N defaults to --scenes), each named by its file's stem")
    p.add_argument("--parts-scale", type=float, metavar="M",
                   help="metres per unit of the --parts files (default: millimetres when a part is over 5 units across, else metres)")
    p.set_defaults(func=_cmd_bench)
