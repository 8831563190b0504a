"""``telepick bench planning``: pick motions in twin cells, RRTConnect beside an optimal planner.

Each cell is a twin seed with its objects as the cloud obstacle (their surface samples, as a
perfect scan would give); each query goes from the scan's last view to a collision-free
pre-grasp configuration 10 cm above one of the objects (or a random table point), as a pick's
first motion does. Both planners solve the same queries; a motion's time is planning,
simplification and time parameterisation together.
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


def _queries(model: RobotModel, seed: int, count: int) -> tuple[CollisionChecker, np.ndarray, list[np.ndarray]]:
    world = build_world(seed=seed, object_count=4)
    points = np.concatenate([b.surface_points @ b.world_from_body[:3, :3].T + b.world_from_body[:3, 3] for b in world.objects])
    checker = CollisionChecker(model, CellModel(world_from_base=world.world_from_base, boxes=default_boxes(), cloud_points=points))
    start = scan_waypoints(model, world_from_base=world.world_from_base, table_height_m=0.4)[-1]
    ik = IkSolver.for_tcp(model)
    base_from_world = np.linalg.inv(world.world_from_base)
    rng = np.random.default_rng(seed)
    goals: list[np.ndarray] = []
    for _ in range(count * 5):
        if len(goals) >= count:
            break
        target = np.eye(4)
        yaw = rng.uniform(-np.pi, np.pi)
        target[:3, :3] = np.array([[np.cos(yaw), np.sin(yaw), 0], [np.sin(yaw), -np.cos(yaw), 0], [0, 0, -1.0]])
        body = world.objects[rng.integers(len(world.objects))]
        xy = body.world_from_body[:2, 3] if rng.random() < 0.7 else rng.uniform(-0.35, 0.35, 2)
        target[:3, 3] = [xy[0], xy[1], 0.40 + 0.06 + 0.10]
        solutions = [q for q in ik.solve_all(base_from_world @ target, near=start) if checker.is_valid(q)]
        if solutions:
            goals.append(solutions[0])
    return checker, start, goals


def _summary(times: list[float], lengths: list[float], tries: int) -> dict:
    return {
        "queries": tries,
        "success_rate": round(len(times) / tries, 3) if tries else None,
        "p50_ms": round(float(np.percentile(times, 50)) * 1000, 2) if times else None,
        "p90_ms": round(float(np.percentile(times, 90)) * 1000, 2) if times else None,
        "mean_path_length_rad": round(float(np.mean(lengths)), 3) if lengths else None,
    }


def run_bench(*, cells: int = 4, queries: int = 10, optimal: str = "informedrrtstar", optimal_time_s: float = 0.5, as_json: bool = False) -> int:
    model = RobotModel()
    limits = ur5e_limits()
    rows: dict[str, dict[str, list[float]]] = {p: {"t": [], "l": []} for p in ("rrtconnect", optimal)}
    tries = 0
    for seed in range(cells):
        checker, start, goals = _queries(model, seed, queries)
        for goal in goals:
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
    figures = {planner: _summary(r["t"], r["l"], tries) for planner, r in rows.items()}
    if as_json:
        sys.stdout.write(json.dumps(figures, indent=2) + "\n")
    else:
        for planner, f in figures.items():
            sys.stdout.write(
                f"{planner:16s} success {f['success_rate']}  p50 {f['p50_ms']} ms  p90 {f['p90_ms']} ms  "
                f"path {f['mean_path_length_rad']} rad  ({f['queries']} queries)\n"
            )
    return 0
