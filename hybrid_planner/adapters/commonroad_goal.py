"""Goal checks of a CommonRoad planning problem for the closed-loop runner."""

from __future__ import annotations

import numpy as np
from commonroad.planning.planning_problem import PlanningProblem
from commonroad.scenario.state import KSState

from hybrid_planner.geometry import FloatArray


def goal_reached(problem: PlanningProblem, time_step: int, ks_centre: FloatArray) -> bool:
    """True when the state ``(5,)`` [x, y, yaw, v, steer] (centre) at ``time_step`` is in goal.

    Uses the planning problem's own ``GoalRegion.is_reached`` (position, orientation, velocity
    and time intervals), the test commonroad_dc's ``goal_reached`` check applies.
    """
    state = KSState(
        time_step=int(time_step),
        position=np.asarray(ks_centre[:2], dtype=np.float64),
        orientation=float(ks_centre[2]),
        velocity=float(ks_centre[3]),
        steering_angle=float(ks_centre[4]),
    )
    return bool(problem.goal.is_reached(state))


def goal_time_window(problem: PlanningProblem) -> tuple[int, int] | None:
    """(first, last) time step of the goal's time interval, None if it has none."""
    lo, hi = None, None
    for gs in problem.goal.state_list:
        ts = getattr(gs, "time_step", None)
        if ts is None:
            return None
        a, b = int(ts.start), int(ts.end)
        lo = a if lo is None else min(lo, a)
        hi = b if hi is None else max(hi, b)
    return None if lo is None or hi is None else (lo, hi)
