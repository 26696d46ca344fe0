"""Traffic-rule helpers shared by the proposer, the constraints and the scoring."""

from __future__ import annotations

from hybrid_planner.types import Scene

GOAL_SPEED_MARGIN = 0.1  # [-] share of the goal's velocity interval kept as margin


def speed_cap(scene: Scene) -> float:
    """Highest speed [m/s] the planner aims for and allows: the signed limit, raised to the
    goal's minimum velocity (plus margin) where the planning problem demands more.

    A CommonRoad planning problem whose goal velocity interval lies above the signed limit (the
    recorded driver sped) cannot be solved otherwise; the task wins and the runners report the
    excess over the sign (``speed_over_limit_max``).
    """
    cap = scene.speed_limit
    if scene.goal is not None and scene.goal.velocity is not None:
        lo, hi = scene.goal.velocity
        need = lo + GOAL_SPEED_MARGIN * (hi - lo)
        if need > cap:
            cap = need
    return cap
