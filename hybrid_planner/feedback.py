"""Slow-pathway feedback -> constraints of the smoothing stage and conditioning of the proposals.

Each mapping is a small pure function (docs/slow_pathway.md, "The cycle"):

- STOP / YIELD / WAIT -> :func:`stop_constraint`: the centre must stay behind the nearest stop
  line on the ego's path, else behind the nearest agent in the path, else within a comfortable
  stopping distance; the proposals' target speed becomes 0.
- LANE_CHANGE_LEFT / _RIGHT -> :func:`lane_change_corridor`: the corridor spans the current and
  the target lane only (no drifting to the other side), and the proposer keeps only candidates
  on the target lane (``PDMProposer.reference_paths``). One lane change per answer: once the
  ego is on the target lane the request is done (:class:`LaneChangeProgress`), otherwise the
  "neighbour of the current lane" would move on with the ego to the next lane over.
- DECELERATE / ACCELERATE and ``v_target`` -> :func:`speed_target`: the cruise speed the
  proposals' IDM profiles aim for (the efficiency term's V_target).
- planning-state flags -> :func:`safety_margins`: with pedestrians or cyclists flagged the
  keep-out clearance grows and lateral acceleration is capped lower.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from hybrid_planner.lane_graph import LaneGraph, LanePath
from hybrid_planner.prediction import Prediction
from hybrid_planner.traffic_rules import stop_line_on
from hybrid_planner.types import BoxIdx, Feedback, MetaAction, PlanningState, Scene, StateIdx
from solvers.constraints import ConstraintSet, Corridor, KeepOut, LateralAccelBound, StopLine
from solvers.dynamics import VehicleParams

if TYPE_CHECKING:
    from hybrid_planner.fast.pdm import Proposal

STOPPING = frozenset({MetaAction.STOP, MetaAction.YIELD, MetaAction.WAIT})
LANE_CHANGES = frozenset({MetaAction.LANE_CHANGE_LEFT, MetaAction.LANE_CHANGE_RIGHT})
LANE_CHANGE_REACH = 500.0  # [m] lanes along the road ahead that count as the start / target lane
COMFORT_DECEL = 3.0  # [m/s^2] deceleration of a stop with nothing to stop at
STOP_GAP = 2.0  # [m] gap kept to an agent the ego stops behind
DECELERATE_FACTOR = 0.6  # [-] DECELERATE without v_target: aim for this share of the speed
ACCELERATE_STEP = 5.0  # [m/s] ACCELERATE without v_target: aim this much faster
VULNERABLE_MARGIN = 1.0  # [m] keep-out clearance with pedestrians or cyclists flagged
VULNERABLE_LAT_ACCEL = 2.0  # [m/s^2] lateral acceleration cap with them flagged


def wants_stop(feedback: Feedback | None) -> bool:
    """The plan says STOP, YIELD or WAIT."""
    return feedback is not None and bool(STOPPING & set(feedback.meta_actions))


def speed_target(feedback: Feedback | None, v_now: float, speed_limit: float) -> float | None:
    """Cruise speed [m/s] the feedback asks for, or None when it says nothing about speed.

    ``v_target`` wins; else STOP/YIELD/WAIT -> 0, DECELERATE -> 60 % of the current speed,
    ACCELERATE -> 5 m/s faster. Never above the speed limit.
    """
    if feedback is None:
        return None
    acts = set(feedback.meta_actions)
    if acts & STOPPING:
        v = 0.0
    elif feedback.v_target is not None:
        v = feedback.v_target
    elif MetaAction.DECELERATE in acts:
        v = DECELERATE_FACTOR * v_now
    elif MetaAction.ACCELERATE in acts:
        v = v_now + ACCELERATE_STEP
    else:
        return None
    return float(min(max(v, 0.0), speed_limit))


def stop_distance(scene: Scene, path: LanePath, pred: Prediction) -> float:
    """Arc length [m] along ``path`` the ego *centre* must not pass to stop as asked.

    The nearest stop line ahead of the ego's front (active or not: the slow pathway asked to
    stop), else the rear of the nearest agent in the path minus a gap, else the comfortable
    stopping distance ``v^2 / (2 * 3 m/s^2)`` (at least 2 m ahead).
    """
    line = path.line
    ego = scene.ego
    s_ego = float(line.project(ego.state[None, :2])[0][0])
    half = ego.length / 2.0
    front = s_ego + half
    for_stop = []
    for sl in scene.stop_lines:
        s = stop_line_on(path, sl)
        if s is not None and s > front:
            for_stop.append(s - half)
    if for_stop:
        return min(for_stop)
    if pred.ids.shape[0]:
        s_ag, lat = line.project(pred.boxes[0, :, :2])
        rear = s_ag - pred.boxes[0, :, BoxIdx.LENGTH] / 2.0
        in_path = (np.abs(lat) < 2.0) & (rear > front) & pred.valid[0]
        if np.any(in_path):
            return float(np.min(rear[in_path])) - STOP_GAP - half
    v = float(ego.state[StateIdx.V])
    return s_ego + max(v * v / (2.0 * COMFORT_DECEL), 2.0)


def stop_constraint(
    scene: Scene, proposal: Proposal, pred: Prediction, feedback: Feedback | None
) -> StopLine | None:
    """The stop constraint of STOP / YIELD / WAIT along the ego's path, or None."""
    if not wants_stop(feedback):
        return None
    path = proposal.paths[proposal.ego_path]
    return StopLine(path.line.xy, stop_distance(scene, path, pred))


def lane_change_corridor(
    scene: Scene, proposal: Proposal, lanes: LaneGraph, feedback: Feedback | None
) -> Corridor | None:
    """Corridor over the current and the target lane of LANE_CHANGE_*, or None.

    The target is the current lane's neighbour on that side in ``lanes``, a same-direction lane
    (:class:`LaneGraph` refuses lanes whose neighbour runs the other way).

    None too when the target lane does not exist (the consistency check discards such answers
    before they get here; this keeps the mapping total).
    """
    if feedback is None:
        return None
    acts = set(feedback.meta_actions)
    left = MetaAction.LANE_CHANGE_LEFT in acts
    right = MetaAction.LANE_CHANGE_RIGHT in acts
    if left == right:
        return None
    current = lanes.ego_lane(scene)
    if current is None:
        return None
    target = lanes.lanes[current].left_neighbor if left else lanes.lanes[current].right_neighbor
    if target is None or target not in lanes.lanes:
        return None
    path = proposal.paths[proposal.ego_path]
    reach = path.line.length
    tgt_seq = lanes.lane_sequence(target, reach, scene.route)
    cur_seq = lanes.lane_sequence(current, reach, scene.route)
    lo_lanes, hi_lanes = (cur_seq, tgt_seq) if left else (tgt_seq, cur_seq)
    left_off, right_off = lanes.lane_offsets(path.line, hi_lanes, lo_lanes)
    return Corridor(path.line.xy, left_off, right_off)


@dataclass
class LaneChangeProgress:
    """Where a LANE_CHANGE_* answer found the ego, and whether the change is done.

    Attributes:
        feedback: the answer (by identity: a new answer starts a new lane change).
        origin: the lane the ego was on when the answer was first applied, and its successors
            (``LANE_CHANGE_REACH`` along the road, on the route at forks).
        target: the neighbour(s) on the asked side(s), and their successors.
        done: the ego has been on a target lane (sticky).
    """

    feedback: Feedback
    origin: frozenset[int]
    target: frozenset[int]
    done: bool = False

    @classmethod
    def start(cls, scene: Scene, lanes: LaneGraph, feedback: Feedback) -> LaneChangeProgress:
        """The progress of ``feedback``'s lane change, begun in ``scene``."""
        lane = lanes.ego_lane(scene)
        origin: set[int] = set()
        target: set[int] = set()
        if lane is not None:
            origin.update(lanes.lane_sequence(lane, LANE_CHANGE_REACH, scene.route))
            acts = set(feedback.meta_actions)
            cur = lanes.lanes[lane]
            for act, nb in (
                (MetaAction.LANE_CHANGE_LEFT, cur.left_neighbor),
                (MetaAction.LANE_CHANGE_RIGHT, cur.right_neighbor),
            ):
                if act in acts and nb is not None and nb in lanes.lanes:
                    target.update(lanes.lane_sequence(nb, LANE_CHANGE_REACH, scene.route))
        return cls(feedback, frozenset(origin), frozenset(target))

    def update(self, scene: Scene, lanes: LaneGraph) -> bool:
        """Whether the lane change is done, looking at the ego's lane in ``scene``.

        Done once the ego's lane (:meth:`LaneGraph.ego_lane`) is a target lane, or is off the
        start lanes with one of them as its neighbour on the side it came from (the target
        road's lanelets beyond ``LANE_CHANGE_REACH`` or not on its chain of successors).
        """
        if self.done or not self.target:
            return self.done
        lane = lanes.ego_lane(scene)
        if lane is None or lane in self.origin:
            return False
        if lane in self.target:
            self.done = True
        else:
            cur = lanes.lanes[lane]
            acts = set(self.feedback.meta_actions)
            back = (
                cur.right_neighbor if MetaAction.LANE_CHANGE_LEFT in acts else None,
                cur.left_neighbor if MetaAction.LANE_CHANGE_RIGHT in acts else None,
            )
            self.done = any(nb is not None and nb in self.origin for nb in back)
        return self.done


def without_lane_change(feedback: Feedback) -> Feedback:
    """``feedback`` with its LANE_CHANGE_* meta-actions removed (the rest still applies)."""
    kept = tuple(a for a in feedback.meta_actions if a not in LANE_CHANGES)
    return dataclasses.replace(feedback, meta_actions=kept)


def safety_margins(state: PlanningState) -> tuple[float | None, float | None]:
    """(keep-out margin [m], lateral acceleration cap [m/s^2]) for flagged vulnerable users."""
    if state.pedestrian_ahead or state.cyclist_nearby:
        return VULNERABLE_MARGIN, VULNERABLE_LAT_ACCEL
    return None, None


def feedback_constraints(
    cs: ConstraintSet,
    scene: Scene,
    proposal: Proposal,
    pred: Prediction,
    lanes: LaneGraph,
    feedback: Feedback | None,
    vehicle: VehicleParams,
) -> ConstraintSet:
    """``cs`` with the active feedback's constraints added (unchanged without feedback)."""
    if feedback is None:
        return cs
    stop = stop_constraint(scene, proposal, pred, feedback)
    if stop is not None:
        if cs.stop_line is not None and cs.stop_line.active:
            stop = StopLine(stop.ref_xy, min(stop.s_stop, cs.stop_line.s_stop))
        cs = cs.with_(stop_line=stop)
    corridor = lane_change_corridor(scene, proposal, lanes, feedback)
    if corridor is not None:
        cs = cs.with_(corridor=corridor)
    margin, a_lat = safety_margins(feedback.planning_state)
    if margin is not None and cs.keep_out is not None:
        ko = cs.keep_out
        cs = cs.with_(
            keep_out=KeepOut(
                ko.agent_boxes, ko.valid, max(margin, ko.margin), ko.ego_length, ko.ego_width
            )
        )
    if a_lat is not None:
        cs = cs.with_(lateral_accel=LateralAccelBound(a_lat, vehicle.wheelbase))
    return cs
