"""Joint-space motion planning with OMPL: RRTConnect by default, any of a few planners on request.

OMPL 2.0's nanobind bindings: the validity checker is a plain Python callable taking a state
(``state[i]`` reads joint ``i``), states come from ``space.allocState()``. The motion validator
is OMPL's discrete one; its resolution is set so that consecutive checks along an edge are at
most ``resolution_rad`` apart in every joint.

A plan is: validate start and goal (a colliding one is refused, naming the bodies in contact),
solve within ``time_budget_s``, refuse an approximate solution, simplify within ``simplify_budget_s``
(:func:`simplify_path`: greedy vertex reduction, then random shortcuts while time is left), and check the simplified polyline again at the
resolution. The joint bounds are the UR5e's limits intersected with a window around start and
goal, which keeps the search where a motion between them can sensibly go.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from telepick.robot.kinematics import JointLimits

from .collision import CollisionChecker

__all__ = ["PLANNERS", "PlanResult", "PlanningError", "plan_motion", "simplify_path"]

log = logging.getLogger("telepick.planner")

PLANNERS = ("rrtconnect", "rrt", "rrtstar", "informedrrtstar", "bitstar", "aorrtc")
# Asymptotically optimal planners use their whole time budget; the others stop at the first path.
OPTIMAL = {"rrtstar", "informedrrtstar", "bitstar", "aorrtc"}


class PlanningError(Exception):
    """No collision-free motion: ``reason`` says why (start/goal in collision, timeout, ...)."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class PlanResult:
    """A collision-free joint polyline and what it cost to find."""

    path: np.ndarray  # K x 6, start first, goal last
    solve_time_s: float
    simplify_time_s: float
    raw_waypoints: int
    planner: str

    @property
    def length_rad(self) -> float:
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())


_quiet = False


def _silence_ompl() -> None:
    global _quiet
    if _quiet:
        return
    import ompl.util as ou

    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    _quiet = True


def _make_planner(name: str, si: object) -> object:
    import ompl.geometric as og

    factories: dict[str, Callable[[object], object]] = {
        "rrtconnect": og.RRTConnect,
        "rrt": og.RRT,
        "rrtstar": og.RRTstar,
        "informedrrtstar": og.InformedRRTstar,
        "bitstar": og.BITstar,
        "aorrtc": og.AORRTC,
    }
    if name not in factories:
        raise PlanningError(f"unknown planner {name!r}; choose one of {', '.join(PLANNERS)}")
    return factories[name](si)


def plan_motion(
    checker: CollisionChecker,
    start: np.ndarray,
    goal: np.ndarray,
    *,
    limits: JointLimits,
    planner: str = "rrtconnect",
    time_budget_s: float = 1.0,
    simplify_budget_s: float = 0.05,
    resolution_rad: float = 0.02,
    window_rad: float = np.pi,
) -> PlanResult:
    """A collision-free joint path from ``start`` to ``goal``; PlanningError says why there is none."""
    import ompl.base as ob
    import ompl.geometric as og

    _silence_ompl()
    start = np.asarray(start, dtype=float)
    goal = np.asarray(goal, dtype=float)
    for what, q in (("start", start), ("goal", goal)):
        if np.any(q < limits.lower_rad - 1e-9) or np.any(q > limits.upper_rad + 1e-9):
            raise PlanningError(f"the {what} configuration is outside the joint limits")
        if not checker.is_valid(q):
            pairs = ", ".join(f"{a} / {b}" for a, b in checker.collisions(q)[:3])
            raise PlanningError(f"the {what} configuration is in collision ({pairs})")
    started = time.perf_counter()
    if checker.path_valid(np.array([start, goal]), resolution_rad=resolution_rad) is None:
        # The straight line is free: no search needed.
        return PlanResult(np.array([start, goal]), time.perf_counter() - started, 0.0, 2, "direct")
    low = np.maximum(limits.lower_rad, np.minimum(start, goal) - window_rad)
    high = np.minimum(limits.upper_rad, np.maximum(start, goal) + window_rad)
    space = ob.RealVectorStateSpace(6)
    bounds = ob.RealVectorBounds(6)
    for j in range(6):
        bounds.setLow(j, float(low[j]))
        bounds.setHigh(j, float(high[j]))
    space.setBounds(bounds)
    setup = og.SimpleSetup(space)

    def valid(state: object) -> bool:
        return checker.is_valid([state[0], state[1], state[2], state[3], state[4], state[5]])  # type: ignore[index]

    setup.setStateValidityChecker(valid)
    si = setup.getSpaceInformation()
    # OMPL's resolution is a fraction of the space's extent (its diagonal).
    si.setStateValidityCheckingResolution(resolution_rad / space.getMaximumExtent())
    a, b = space.allocState(), space.allocState()
    for j in range(6):
        a[j], b[j] = float(start[j]), float(goal[j])
    setup.setStartAndGoalStates(a, b)
    if planner in OPTIMAL:
        setup.setOptimizationObjective(ob.PathLengthOptimizationObjective(si))
    setup.setPlanner(_make_planner(planner, si))
    status = setup.solve(time_budget_s)
    solve_time = time.perf_counter() - started
    if not setup.haveExactSolutionPath():
        what = "only an approximate solution" if setup.haveSolutionPath() else "no solution"
        raise PlanningError(f"{planner} found {what} within {time_budget_s:.2f} s ({status})")
    path = setup.getSolutionPath()
    raw = path.getStateCount()
    states = np.array([[path.getState(i)[j] for j in range(6)] for i in range(path.getStateCount())])
    states[0], states[-1] = start, goal
    simplify_start = time.perf_counter()
    states = simplify_path(checker, states, resolution_rad=resolution_rad, budget_s=simplify_budget_s)
    simplify_time = time.perf_counter() - simplify_start
    bad = checker.path_valid(states, resolution_rad=resolution_rad)
    if bad is not None:  # never hand out a path that collides (e.g. a shortcut checked coarser)
        raise PlanningError(f"the simplified path collides on segment {bad}")
    return PlanResult(states, solve_time, simplify_time, raw, planner)


def simplify_path(
    checker: CollisionChecker,
    states: np.ndarray,
    *,
    resolution_rad: float = 0.02,
    budget_s: float = 0.05,
    seed: int = 0,
) -> np.ndarray:
    """A shorter polyline with the same ends whose every segment is collision-free.

    First each vertex is joined to the farthest later vertex it sees in a straight line; then,
    while the budget lasts, random pairs of points on the path are joined where the line between
    them is free (shortcuts), keeping a change only if it shortens the path.
    """
    deadline = time.perf_counter() + budget_s
    states = np.asarray(states, dtype=float)

    def free(a: np.ndarray, b: np.ndarray) -> bool:
        return checker.path_valid(np.array([a, b]), resolution_rad=resolution_rad) is None

    out = [states[0]]
    i = 0
    while i < len(states) - 1:
        for j in range(len(states) - 1, i, -1):
            if j == i + 1 or free(states[i], states[j]):
                out.append(states[j])
                i = j
                break
    path = np.array(out)
    rng = np.random.default_rng(seed)
    empty = 0
    while time.perf_counter() < deadline and len(path) > 2 and empty < 30:
        lengths = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cumulative = np.r_[0.0, np.cumsum(lengths)]
        s1, s2 = np.sort(rng.uniform(0.0, cumulative[-1], 2))
        i1 = int(np.clip(np.searchsorted(cumulative, s1, side="right") - 1, 0, len(lengths) - 1))
        i2 = int(np.clip(np.searchsorted(cumulative, s2, side="right") - 1, 0, len(lengths) - 1))
        if i1 == i2:
            empty += 1
            continue
        a = path[i1] + (path[i1 + 1] - path[i1]) * (s1 - cumulative[i1]) / max(lengths[i1], 1e-12)
        b = path[i2] + (path[i2 + 1] - path[i2]) * (s2 - cumulative[i2]) / max(lengths[i2], 1e-12)
        old = s2 - s1  # the path length between the two points
        if np.linalg.norm(b - a) < old - 1e-6 and free(a, b):
            path = np.vstack([path[: i1 + 1], a, b, path[i2 + 1 :]])
            empty = 0
        else:
            empty += 1
    # Drop points that lie on a straight line between their neighbours.
    keep = [0]
    for k in range(1, len(path) - 1):
        if np.linalg.norm(path[k] - path[keep[-1]]) > 1e-6 and np.linalg.norm(path[k + 1] - path[k]) > 1e-6:
            keep.append(k)
    keep.append(len(path) - 1)
    return path[keep]
