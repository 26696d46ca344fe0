"""Traffic-rule helpers shared by the proposer, the constraints and the scoring."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from hybrid_planner.types import Scene, StopLine, TrafficLightState

if TYPE_CHECKING:
    from hybrid_planner.lane_graph import LanePath

GOAL_SPEED_MARGIN = 0.1  # [-] share of the goal's velocity interval kept as margin ...
GOAL_SPEED_OPEN_MARGIN = 1.0  # [m/s] ... or this, where the interval has no upper end
STOP_LINE_NEAR = 3.0  # [m] a stop line is on a path only if its centre lies this close to it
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


def stop_line_on(path: LanePath, sl: StopLine) -> float | None:
    """Arc length [m] along ``path.line`` of the stop line's centre, or None where the line is
    not on the path: its lane is not among ``path.lane_ids``, or its centre lies more than
    ``STOP_LINE_NEAR`` from the path (a path cropped around the ego keeps the ids of lanes it
    cut, and a line beyond its end would project onto the end: a stop line there that is not).
    """
    if sl.lane_id not in path.lane_ids:
        return None
    s, lat = path.line.project(sl.points.mean(axis=0)[None])
    return float(s[0]) if abs(float(lat[0])) <= STOP_LINE_NEAR else None


def speed_cap(scene: Scene) -> float:
    """Highest speed [m/s] the planner aims for and allows: the signed limit, raised to the
    lower end of the goal's velocity band (:func:`goal_speed_band`) where that lies above it.

    A CommonRoad planning problem whose goal velocity interval lies above the signed limit (the
    recorded driver sped) cannot be solved otherwise; the task wins and the runners report the
    excess over the sign (``speed_over_limit_max``). (An interval reaching just above the limit
    raises it to the band's lower end too: the cruise speed keeps its margin inside the goal's
    interval.)
    """
    need = goal_speed_need(scene)
    return scene.speed_limit if need is None else need


def goal_speed_band(scene: Scene) -> tuple[float, float] | None:
    """The goal's velocity interval [m/s] less its margins (``GOAL_SPEED_MARGIN`` of its width
    at each end; for an interval with an infinite end ``GOAL_SPEED_OPEN_MARGIN`` at the finite
    end), or None where the goal has none."""
    if scene.goal is None or scene.goal.velocity is None:
        return None
    lo, hi = (float(v) for v in scene.goal.velocity)
    if math.isfinite(lo) and math.isfinite(hi):
        margin = GOAL_SPEED_MARGIN * (hi - lo)
        return lo + margin, hi - margin
    # (an open end stays open; the other keeps an absolute margin)
    lo_b = lo + GOAL_SPEED_OPEN_MARGIN if math.isfinite(lo) else lo
    hi_b = hi - GOAL_SPEED_OPEN_MARGIN if math.isfinite(hi) else hi
    return lo_b, hi_b


def goal_speed_need(scene: Scene) -> float | None:
    """The lower end of :func:`goal_speed_band` [m/s] where it lies above ``scene.speed_limit``,
    else None. :func:`speed_cap` raises the signed limit to it, and the proposals the lanes'
    limits ahead."""
    band = goal_speed_band(scene)
    if band is None or band[0] <= scene.speed_limit:
        return None
    return band[0]
