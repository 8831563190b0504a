"""``telepick bench registration``: the paper's Table 2 in form, ours against Open3D's ICPs.

Every method registers the same consecutive frame pairs (frame i+1 onto frame i, identity as the
initial guess, the same back-projected clouds) in one run; the table gives the relative pose
error against ground truth (TUM definition, consecutive frames) and the mean time per
registration, each method's own down-sampling, normals and colour gradients included.
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .baselines import METHODS, Open3DICP, to_open3d
from .cloud import Cloud
from .config import FusionSettings
from .metrics import RelativePoseError, rpe_from_relative
from .preprocess import points_from_rgbd
from .register import get_registration

__all__ = ["MethodRow", "SequenceResult", "bench_sequence", "run_bench"]

OURS = "telepick"


@dataclass
class MethodRow:
    method: str
    rpe: RelativePoseError
    mean_time_s: float
    failures: int
    paths: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {
            "method": self.method,
            **self.rpe.as_dict(),
            "mean_time_s": self.mean_time_s,
            "failures": self.failures,
            "paths": self.paths,
        }


@dataclass
class SequenceResult:
    dataset: str
    pairs: int
    rows: list[MethodRow]

    def row(self, method: str) -> MethodRow:
        return next(r for r in self.rows if r.method == method)

    def ratios(self) -> dict[str, float]:
        """Ours over Open3D coloured ICP (below 1 is better)."""
        ours, ref = self.row(OURS), self.row("o3d-colored")
        return {
            "translation_rmse": ours.rpe.translation_rmse_m / ref.rpe.translation_rmse_m,
            "rotation_rmse": ours.rpe.rotation_rmse_deg / ref.rpe.rotation_rmse_deg,
            "time": ours.mean_time_s / ref.mean_time_s,
        }

    def as_dict(self) -> dict[str, object]:
        return {
            "dataset": self.dataset,
            "pairs": self.pairs,
            "methods": [r.as_dict() for r in self.rows],
            "ours_over_o3d_colored": self.ratios(),
        }


def _frames_with_truth(dataset, max_pairs: int | None, stride: int) -> tuple[list[int], list[np.ndarray]]:
    from telepick.datasets import lookup_pose

    chosen, poses = [], []
    for index in range(0, len(dataset.frames), stride):
        pose = lookup_pose(dataset.groundtruth, dataset.frames[index].timestamp)
        if pose is None:
            continue
        chosen.append(index)
        poses.append(pose)
        if max_pairs is not None and len(chosen) > max_pairs:
            break
    return chosen, poses


def bench_sequence(
    path: Path,
    settings: FusionSettings,
    *,
    methods: Sequence[str] = (OURS, *METHODS),
    max_pairs: int | None = None,
    stride: int = 1,
    progress=lambda it, **_: it,
) -> SequenceResult:
    """Every method on the consecutive ground-truth pairs of one TUM-layout sequence."""
    from telepick.datasets import load_frame, read_dataset
    from telepick.errors import InputError

    dataset = read_dataset(path)
    if not dataset.groundtruth:
        raise InputError(f"{path} has no groundtruth.txt")
    indices, poses = _frames_with_truth(dataset, max_pairs, stride)
    if len(indices) < 2:
        raise InputError(f"{path}: fewer than two frames have ground truth")
    pre = settings.preprocess
    clouds: list[Cloud] = [
        points_from_rgbd(
            load_frame(dataset, i), depth_min_m=pre.depth_min_m, depth_max_m=pre.depth_max_m
        )
        for i in indices
    ]
    truth = [np.linalg.inv(a) @ b for a, b in zip(poses[:-1], poses[1:], strict=True)]
    rows = []
    for method in methods:
        estimates, times, failures, paths = [], [], 0, {}
        if method == OURS:
            icp = get_registration(settings.registration)
            pairs = [(clouds[i + 1], clouds[i]) for i in range(len(clouds) - 1)]
            for source, target in progress(pairs, total=len(pairs), desc=method):
                start = time.perf_counter()
                result = icp.register(source, target)
                times.append(time.perf_counter() - start)
                estimates.append(result.target_from_source)
                paths[result.path] = paths.get(result.path, 0) + 1
        else:
            reference = Open3DICP(method)  # Open3D's own recipe, whatever ours is set to
            converted = [to_open3d(c) for c in clouds]  # conversion is not timed
            pairs = [(converted[i + 1], converted[i]) for i in range(len(converted) - 1)]
            for source, target in progress(pairs, total=len(pairs), desc=method):
                start = time.perf_counter()
                result = reference.register(source, target)
                times.append(time.perf_counter() - start)
                estimates.append(result.target_from_source)
                failures += int(result.failed)
        rows.append(MethodRow(method, rpe_from_relative(truth, estimates), float(np.mean(times)), failures, paths))
    return SequenceResult(str(path), len(truth), rows)


def _print_table(result: SequenceResult) -> None:
    print(f"\n{result.dataset}  ({result.pairs} consecutive pairs)")
    print(
        f"{'method':<20} {'t RMSE m':>10} {'t STD m':>10} {'r RMSE deg':>11} {'r STD deg':>10}"
        f" {'time s':>8} {'fail':>5}"
    )
    for row in result.rows:
        r = row.rpe
        print(
            f"{row.method:<20} {r.translation_rmse_m:>10.5f} {r.translation_std_m:>10.5f}"
            f" {r.rotation_rmse_deg:>11.4f} {r.rotation_std_deg:>10.4f} {row.mean_time_s:>8.3f}"
            f" {row.failures:>5}"
        )
    if any(r.method == OURS for r in result.rows) and any(r.method == "o3d-colored" for r in result.rows):
        ratio = result.ratios()
        print(
            f"ours / o3d-colored: translation {ratio['translation_rmse']:.3f}, rotation"
            f" {ratio['rotation_rmse']:.3f}, time {ratio['time']:.3f}"
        )
    ours = next((r for r in result.rows if r.method == OURS), None)
    if ours is not None:
        print("our paths: " + ", ".join(f"{k} {v}" for k, v in sorted(ours.paths.items())))


def run_bench(
    datasets: Sequence[Path],
    *,
    as_json: bool = False,
    max_pairs: int | None = None,
    stride: int = 1,
    methods: Sequence[str] | None = None,
    settings: FusionSettings | None = None,
) -> int:
    """Run the benchmark on each sequence and print a table per sequence (or one JSON object)."""
    from telepick.cli_support import progress

    settings = settings or FusionSettings()
    chosen = list(methods) if methods else [OURS, *METHODS]
    results = []
    for path in datasets:
        result = bench_sequence(
            path, settings, methods=chosen, max_pairs=max_pairs, stride=stride, progress=progress
        )
        results.append(result)
        if not as_json:
            _print_table(result)
    if as_json:
        print(json.dumps({"benchmark": "registration", "sequences": [r.as_dict() for r in results]}, indent=1))
    return 0
