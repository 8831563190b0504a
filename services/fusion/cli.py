"""``telepick fuse``, ``telepick bench registration`` and ``telepick bench fusion`` (imports stay
light until a command runs)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["add_benchmarks", "add_commands"]

METHODS = ("telepick", "o3d-colored", "o3d-point-to-plane", "o3d-point-to-point")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    """``telepick fuse DATASET ...``."""
    p = subparsers.add_parser(
        "fuse",
        help="fuse a TUM-layout RGB-D folder offline (the service's pipeline)",
        description="Register every frame to the model built so far (frame-to-model) and merge it. "
        "The frame's prior (prior.txt) is the initial guess unless --no-prior; without one, the "
        "last pose times the last motion is.",
    )
    p.add_argument("dataset", type=Path, metavar="DATASET")
    p.add_argument("--method", choices=METHODS, default="telepick", help="registration (default: telepick)")
    p.add_argument("--no-prior", action="store_true", help="ignore prior.txt")
    p.add_argument("--trajectory", type=Path, metavar="OUT.txt", help="world_from_camera per frame, TUM format")
    p.add_argument("--cloud", type=Path, metavar="OUT.ply", help="the model cloud")
    p.add_argument("--mesh", type=Path, metavar="OUT.ply", help="the Screened Poisson mesh")
    p.add_argument("--max-frames", type=int, metavar="N", help="fuse at most N frames")
    p.add_argument("--stride", type=int, default=1, metavar="K", help="every K-th frame (default 1)")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    p.set_defaults(func=_cmd_fuse)


def add_benchmarks(subparsers: argparse._SubParsersAction) -> None:
    """``telepick bench registration DATASET...``."""
    p = subparsers.add_parser(
        "registration",
        help="Table 2: ours vs Open3D point-to-point, point-to-plane, coloured ICP (RPE, time)",
    )
    p.add_argument("datasets", type=Path, nargs="+", metavar="DATASET")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--max-pairs", type=int, metavar="N", help="only the first N consecutive pairs")
    p.add_argument("--stride", type=int, default=1, metavar="K", help="pair frames K apart (default 1)")
    p.set_defaults(func=_cmd_bench)
    p = subparsers.add_parser(
        "fusion",
        help="the streaming service's sustained frames/s on a TUM-layout folder (InMemoryBus)",
        description="Frames are preloaded and encoded, then published to the fusion service as fast "
        "as it takes them (--window frames in flight); frames/s = frames / wall time.",
    )
    p.add_argument("datasets", type=Path, nargs="+", metavar="DATASET")
    p.add_argument("--max-frames", type=int, metavar="N", help="stream at most N frames")
    p.add_argument("--stride", type=int, default=1, metavar="K", help="every K-th frame (default 1)")
    p.add_argument("--window", type=int, default=2, metavar="W", help="frames in flight, 1..3 (default 2)")
    p.add_argument("--no-prior", action="store_true", help="strip the frames' prior")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_bench_stream)


def _cmd_fuse(args: argparse.Namespace) -> int:
    from telepick.cli_support import progress
    from telepick.datasets import write_trajectory
    from telepick.errors import InputError

    from .config import FusionSettings
    from .pipeline import FusePipeline, write_cloud, write_mesh

    if args.stride < 1 or (args.max_frames is not None and args.max_frames < 1):
        raise InputError("--stride and --max-frames must be at least 1")
    pipeline = FusePipeline(
        args.dataset,
        FusionSettings(),
        method=args.method,
        use_prior=not args.no_prior,
        max_frames=args.max_frames,
        stride=args.stride,
    )
    result = pipeline.run(progress)
    if args.trajectory:
        write_trajectory(
            args.trajectory, result.timestamps, result.poses,
            comment=f"world_from_camera, telepick fuse --method {args.method}",
        )
    if args.cloud:
        write_cloud(args.cloud, pipeline.fusion)
    if args.mesh:
        write_mesh(args.mesh, pipeline.fusion)
    summary = result.summary()
    if args.json:
        sys.stdout.write(json.dumps(summary, indent=1) + "\n")
    else:
        _print_summary(summary)
    return 0 if summary["frames_ok"] else 1


def _print_summary(summary: dict) -> None:
    out = sys.stdout
    out.write(f"{summary['dataset']}: {summary['frames_ok']}/{summary['frames']} frames fused with "
              f"{summary['method']} (registered to the {summary['registered_to']}, "
              f"prior {'used' if summary['used_prior'] else 'not used'})\n")
    out.write(f"model points {summary['model_points']}, {summary['frames_per_s']:.2f} frames/s, "
              f"mean {summary['mean_frame_ms']:.0f} ms/frame, peak RSS {summary['peak_rss_mb']:.0f} MB\n")
    rpe = summary["rpe"]
    if rpe:
        out.write(f"RPE over {rpe['pairs']} pairs: translation RMSE {rpe['translation_rmse_m']:.5f} m "
                  f"(STD {rpe['translation_std_m']:.5f}), rotation RMSE {rpe['rotation_rmse_deg']:.4f} deg "
                  f"(STD {rpe['rotation_std_deg']:.4f})\n")
    for sequence, reason in summary["rejected"].items():
        out.write(f"frame {sequence} rejected: {reason}\n")


def _cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(args.datasets, as_json=args.json, max_pairs=args.max_pairs, stride=args.stride)


def _cmd_bench_stream(args: argparse.Namespace) -> int:
    from telepick.errors import InputError

    from .streambench import bench_stream

    if args.stride < 1 or (args.max_frames is not None and args.max_frames < 1) or not 1 <= args.window <= 3:
        raise InputError("--stride and --max-frames must be at least 1, --window 1..3")
    results = [
        bench_stream(path, max_frames=args.max_frames, stride=args.stride, window=args.window, use_prior=not args.no_prior)
        for path in args.datasets
    ]
    if args.json:
        sys.stdout.write(json.dumps({"benchmark": "fusion", "sequences": [r.as_dict() for r in results]}, indent=1) + "\n")
        return 0
    for r in results:
        sys.stdout.write(
            f"{r.dataset}: {r.frames_ok}/{r.frames} frames, {r.frames_per_s:.2f} frames/s "
            f"(mean {r.mean_frame_ms:.0f} ms, p90 {r.p90_frame_ms:.0f} ms in fusion), model {r.model_points} points, "
            f"peak RSS {r.rss_peak_mb:.0f} MB ({r.rss_before_mb:.0f} MB with the frames loaded)\n"
        )
        if r.rpe:
            sys.stdout.write(
                f"  RPE over {r.rpe['pairs']} pairs: translation RMSE {r.rpe['translation_rmse_m']:.5f} m, "
                f"rotation RMSE {r.rpe['rotation_rmse_deg']:.4f} deg\n"
            )
        sys.stdout.write("  paths: " + ", ".join(f"{k} {v}" for k, v in sorted(r.paths.items())) + "\n")
    return 0
