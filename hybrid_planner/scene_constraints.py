"""Constraints of one cycle from the scene (stage 3 of the cycle), as ``solvers`` types.

The vehicle's own bounds, the road corridor along the ego's reference path, the speed limit,
the nearest active stop line on that path and keep-out distances from predicted agents. Active
slow-pathway feedback adds its constraints on top through ``hybrid_planner.feedback``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from hybrid_planner.lane_graph import LanePath
from hybrid_planner.prediction import Prediction
from hybrid_planner.traffic_rules import speed_cap, stop_line_binds, stop_line_on
from hybrid_planner.types import BoxIdx, Scene, StateIdx
from solvers.constraints import ConstraintSet, Corridor, KeepOut, SpeedLimit, StopLine
from solvers.dynamics import VehicleParams

if TYPE_CHECKING:
    from hybrid_planner.fast.pdm import Proposal

KEEP_OUT_MARGIN = 0.3  # [m] box-to-box clearance the smoother keeps from predicted agents
SPEED_LIMIT_TOLERANCE = 0.5  # [m/s] the smoother's speed limit sits this far above the sign


def stop_line_gap(scene: Scene, path: LanePath) -> float | None:
    """Distance [m] from the ego's front to the nearest stop line on ``path`` that binds it
    (:func:`~hybrid_planner.traffic_rules.stop_line_binds`: 0 for one at or just behind the
    front), or None when there is none."""
    line = path.line
    front = float(line.project(scene.ego.state[None, :2])[0][0]) + scene.ego.length / 2.0
    v = float(scene.ego.state[StateIdx.V])
    gaps = []
    for sl in scene.stop_lines:
        s_stop = stop_line_on(path, sl) if sl.active else None
        if s_stop is not None and stop_line_binds(sl, s_stop, front, v):
            gaps.append(max(s_stop - front, 0.0))
    return min(gaps) if gaps else None


def scene_constraints(
    scene: Scene, proposal: Proposal, pred: Prediction, vehicle: VehicleParams
) -> ConstraintSet:
    """Constraints for smoothing the proposal's candidates in ``scene``.

    Keep-out applies to agents ahead of or beside the ego now (whose front is ahead of the
    ego's centre along its heading or its path: a follower closing in from behind is not the
    ego's to avoid in a non-reactive replay, and pushing away from it would speed the ego up);
    the stop line is the nearest active one ahead of the ego's front on its path.
    """
    path = proposal.paths[proposal.ego_path]
    line = path.line
    cs = ConstraintSet.from_vehicle(vehicle).with_(
        corridor=Corridor(line.xy, path.left, path.right)
    )
    limit = speed_cap(scene)
    if np.isfinite(limit):
        v0 = float(scene.ego.state[StateIdx.V])
        cs = cs.with_(speed_limit=SpeedLimit(max(limit + SPEED_LIMIT_TOLERANCE, v0)))
    ego = scene.ego.state
    s_ego = float(line.project(ego[None, :2])[0][0])  # the ego centre's arc length on the path
    gap = stop_line_gap(scene, path)
    if gap is not None:  # (the constraint is on the centre's arc length)
        cs = cs.with_(stop_line=StopLine(line.xy, s_ego + gap))
    if pred.ids.shape[0]:
        # ahead: the agent's front (half its length, as if aligned) ahead of the ego's centre,
        # so that a car beside the ego counts too (its centre may be behind the ego's); a
        # follower's front is behind the ego's rear. Ahead along the ego's heading (crossing
        # traffic whose projection onto the path falls behind the ego) or along its path
        # (after a hairpin or a turn the agents ahead on the path lie beside or behind the
        # ego's heading; an agent before the path's start projects onto the start, s = 0, and
        # is not ahead on it: a follower behind a path cropped just behind the ego)
        half = pred.boxes[0, :, BoxIdx.LENGTH] / 2.0
        rel = pred.boxes[0, :, :2] - ego[None, :2]
        along = rel[:, 0] * np.cos(ego[StateIdx.YAW]) + rel[:, 1] * np.sin(ego[StateIdx.YAW])
        s_agent = line.project(pred.boxes[0, :, :2])[0]
        ahead = (along + half > 0.0) | ((s_agent > 0.0) & (s_agent + half > s_ego))
        valid = pred.valid & ahead[None, :]
        cs = cs.with_(
            keep_out=KeepOut(pred.boxes, valid, KEEP_OUT_MARGIN, scene.ego.length, scene.ego.width)
        )
    return cs
