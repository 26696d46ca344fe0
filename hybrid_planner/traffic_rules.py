"""Traffic-rule helpers shared by the proposer, the constraints and the scoring."""

from __future__ import annotations

from hybrid_planner.types import Scene, StopLine, TrafficLightState

GOAL_SPEED_MARGIN = 0.1  # [-] share of the goal's velocity interval kept as margin
STOP_LINE_BEHIND = 0.5  # [m] an active line up to this far behind the ego's front still binds
# (an ego standing with its nose just over the line stays); farther behind it is passed
YELLOW_GO_DECEL = 4.0  # [m/s^2] on yellow, a line that needs more than this to stop does not
# bind: the ego goes (stopping would be an emergency brake, possibly still over the line)


def stop_line_binds(line: StopLine, s_stop: float, front: float, v: float) -> bool:
    """Whether the active stop line ``line`` at arc length ``s_stop`` [m] binds an ego whose
    front is at arc length ``front`` [m] on the same path, at speed ``v`` [m/s]: the one rule
    of the proposer, the smoother's constraints, the scoring and the reward's target speed.

    It binds while active and not more than :data:`STOP_LINE_BEHIND` behind the front, except
    on yellow when stopping before it would need more than :data:`YELLOW_GO_DECEL`.
    """
    if not line.active or s_stop < front - STOP_LINE_BEHIND:
        return False
    if line.light == TrafficLightState.YELLOW:
        gap = s_stop - front
        if v * v / (2.0 * max(gap, 0.1)) > YELLOW_GO_DECEL:
            return False
    return True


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
