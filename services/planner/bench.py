"""``telepick bench planning``: pick motions in twin cells, RRTConnect beside an optimal planner.

Each cell is a twin seed with its objects as the cloud obstacle (their surface samples, as a
perfect scan would give). A query is a free-space motion between two tool-down configurations
(the posture nearest the scan's last view, as the sequencer picks them) 3-16 cm above an object
or a free table point: from where a pick or place left the arm to the next pre-grasp, and
harder (low over the parts). Some cannot go straight in joint space (the arm would sweep
through a part) and need the planner; the figures are given over all motions and over those
searched. Both planners solve the same queries; a motion's time is planning, simplification
and time parameterisation together.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from telepick.robot.kinematics import RobotModel, ur5e_limits
from telepick.robot.scan import scan_waypoints
from telepick.robot.world import build_world

from .collision import CellModel, CollisionChecker, default_boxes
from .ik import IkSolver
from .plan import PlanningError, plan_motion
from .timing import time_path

__all__ = ["run_bench"]


def _queries(model: RobotModel, seed: int, count: int) -> tuple[CollisionChecker, list[tuple[np.ndarray, np.ndarray]]]:
    """The cell of one seed and ``count`` (start, goal) pairs of tool-down configurations."""
    world = build_world(seed=seed, object_count=4)
    points = np.concatenate([b.surface_points @ b.world_from_body[:3, :3].T + b.world_from_body[:3, 3] for b in world.objects])
    checker = CollisionChecker(model, CellModel(world_from_base=world.world_from_base, boxes=default_boxes(), cloud_points=points))
    ik = IkSolver.for_tcp(model)
    base_from_world = np.linalg.inv(world.world_from_base)
    home = scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=0.4)[-1]
    rng = np.random.default_rng(seed)
    poses: list[np.ndarray] = []
    for _ in range(count * 20):
        if len(poses) >= 2 * count:
            break
        target = np.eye(4)
        yaw = rng.uniform(-np.pi, np.pi)
        target[:3, :3] = np.array([[np.cos(yaw), np.sin(yaw), 0], [np.sin(yaw), -np.cos(yaw), 0], [0, 0, -1.0]])
        body = world.objects[rng.integers(len(world.objects))]
        xy = body.world_from_body[:2, 3] if rng.random() < 0.6 else rng.uniform(-0.35, 0.35, 2)
        target[:3, 3] = [xy[0], xy[1], 0.40 + rng.uniform(0.03, 0.16)]  # from a grasp's height to above a part
        solutions = [q for q in ik.solve_all(base_from_world @ target, near=home) if checker.is_valid(q)]
        if solutions:
            poses.append(solutions[0])  # the posture nearest the arm's, as the sequencer picks it
    return checker, list(zip(poses[0::2], poses[1::2], strict=False))


def _summary(times: list[float], lengths: list[float], searched: list[bool], tries: int) -> dict:
    def stats(selected: list[float]) -> tuple[float | None, float | None]:
        if not selected:
            return None, None
        return round(float(np.percentile(selected, 50)) * 1000, 2), round(float(np.percentile(selected, 90)) * 1000, 2)

    p50, p90 = stats(times)
    searched_p50, searched_p90 = stats([t for t, s in zip(times, searched, strict=True) if s])
    return {
        "queries": tries,
        "success_rate": round(len(times) / tries, 3) if tries else None,
        "p50_ms": p50,
        "p90_ms": p90,
        "mean_path_length_rad": round(float(np.mean(lengths)), 3) if lengths else None,
        "searched": int(sum(searched)),
        "searched_p50_ms": searched_p50,
        "searched_p90_ms": searched_p90,
        "searched_mean_path_length_rad": (
            round(float(np.mean([x for x, s in zip(lengths, searched, strict=True) if s])), 3) if any(searched) else None
        ),
    }


def run_bench(*, cells: int = 4, queries: int = 10, optimal: str = "informedrrtstar", optimal_time_s: float = 0.5, as_json: bool = False) -> int:
    model = RobotModel()
    limits = ur5e_limits()
    rows: dict[str, dict[str, list]] = {p: {"t": [], "l": [], "s": []} for p in ("rrtconnect", optimal)}
    tries = 0
    for seed in range(cells):
        checker, pairs = _queries(model, seed, queries)
        for start, goal in pairs:
            tries += 1
            for planner in rows:
                began = time.perf_counter()
                try:
                    result = plan_motion(
                        checker, start, goal, limits=limits, planner=planner,
                        time_budget_s=optimal_time_s if planner == optimal else 1.0, simplify_budget_s=0.02,
                    )  # fmt: skip
                    time_path(result.path, limits)
                except PlanningError:
                    continue
                rows[planner]["t"].append(time.perf_counter() - began)
                rows[planner]["l"].append(result.length_rad)
                rows[planner]["s"].append(result.planner != "direct")
    figures = {planner: _summary(r["t"], r["l"], r["s"], tries) for planner, r in rows.items()}
    if as_json:
        sys.stdout.write(json.dumps(figures, indent=2) + "\n")
    else:
        for planner, f in figures.items():
            sys.stdout.write(
                f"{planner:16s} success {f['success_rate']}  p50 {f['p50_ms']} ms  p90 {f['p90_ms']} ms  "
                f"path {f['mean_path_length_rad']} rad  ({f['queries']} queries); searched {f['searched']}: "
                f"p50 {f['searched_p50_ms']} ms  p90 {f['searched_p90_ms']} ms  path {f['searched_mean_path_length_rad']} rad\n"
            )
    return 0
