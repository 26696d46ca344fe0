"""First reward of the rule-based fast pathway: collision, drivable area, progress, comfort.

A PDM-style score: ``progress - collision - offroad - stop_line - speed - comfort`` per candidate,
higher is better. It ranks candidates until the full reward (``hybrid_planner.reward``) is used.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import shapely

from hybrid_planner.config import ScoringConfig
from hybrid_planner.fast.pdm import Proposal
from hybrid_planner.geometry import FloatArray
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.prediction import Prediction
from hybrid_planner.traffic_rules import speed_cap, stop_line_binds, stop_line_on
from hybrid_planner.types import (
    BoolArray,
    Candidates,
    CandidateStatus,
    CtrlIdx,
    GoalRegion,
    IntArray,
    Scene,
    StateIdx,
    wrap_angle,
)
from solvers.collision import boxes_collide, state_boxes
from solvers.dynamics import VehicleParams, lateral_accel

REAR_END_LATERAL = 1.0  # [m] an agent behind and this close to the ego's axis rear-ends it


class ScoreTerm(IntEnum):
    """Columns of the first reward's ``score_terms``."""

    PROGRESS = 0  # [m] along the candidate's reference path (a reward)
    COLLISION = 1  # [-] predicted collision, earlier is worse
    OFFROAD = 2  # [m] largest excursion beyond the road edges
    STOP_LINE = 3  # [-] crossing an active stop line
    SPEED = 4  # [m/s] mean excess over the speed limit
    COMFORT = 5  # [m^2/s^6 + m^2/s^4] mean squared jerk + lateral acceleration
    ROUTE = 6  # [-] the candidate's lanes leave the route
    LANE_OFFSET = 7  # [m] mean distance from the reference path's centreline
    GOAL = 8  # [m] closest approach to the goal region incl. its speed and heading (0 = in)
    ROUTE_LANE = 9  # [-] the candidate ends on a lane that leaves the route further on


@dataclass(frozen=True, slots=True)
class Scores:
    """Scores of K candidates.

    Attributes:
        total: ``(K,)`` higher is better.
        terms: ``(K, len(ScoreTerm))`` raw terms in :class:`ScoreTerm` order.
        status: ``(K,)`` CandidateStatus (OK, COLLISION or OFFROAD).
        collision_step: ``(K,)`` first colliding step, -1 for none.
    """

    total: FloatArray
    terms: FloatArray
    status: IntArray
    collision_step: IntArray


def at_fault_collisions(
    states: FloatArray,
    ego_len: float,
    ego_w: float,
    pred: Prediction,
    margin: float,
    keeps_lane: BoolArray | None = None,
) -> BoolArray:
    """``(K, T+1)`` collisions the ego causes: agents hitting the ego's rear half are ignored.

    In log replay recorded traffic does not react, so a follower driving into a braking ego is
    not the ego's fault (nuPlan's at-fault rule, simplified): collisions with agents whose
    centre is behind the ego's and within ``REAR_END_LATERAL`` of its axis are ignored, for
    candidates that keep their lane (``keeps_lane (K,)``, default all): a lane change that
    cuts in front of a faster follower is the ego's fault.
    """
    if pred.ids.shape[0] == 0:
        return np.zeros(states.shape[:2], dtype=bool)
    boxes = state_boxes(states, ego_len, ego_w, margin)
    hit = boxes_collide(boxes, pred.boxes, pred.valid)  # (K, T+1, M)
    # agent centre in the ego frame: directly behind (same lane) -> rear-ended by the agent;
    # an agent beside the ego, even slightly behind, is the ego's to avoid (lane changes)
    rel = pred.boxes[None, :, :, :2] - states[:, :, None, :2]
    yaw = states[:, :, None, StateIdx.YAW]
    ahead = rel[..., 0] * np.cos(yaw) + rel[..., 1] * np.sin(yaw)
    lateral = -rel[..., 0] * np.sin(yaw) + rel[..., 1] * np.cos(yaw)
    rear_ended = (ahead < 0.0) & (np.abs(lateral) < REAR_END_LATERAL)
    if keeps_lane is not None:
        rear_ended &= keeps_lane[:, None, None]
    return np.any(hit & ~rear_ended, axis=2)


def mission_cost(terms: FloatArray, cfg: ScoringConfig) -> FloatArray:
    """``(K,)`` weighted mission terms: at-fault collision, off-road, active stop line, route,
    route lane and goal. Added to any ranking: they decide whether the task is done at all."""
    return (
        cfg.w_collision * terms[:, ScoreTerm.COLLISION]
        + cfg.w_offroad * terms[:, ScoreTerm.OFFROAD]
        + cfg.w_stop_line * terms[:, ScoreTerm.STOP_LINE]
        + cfg.w_route * terms[:, ScoreTerm.ROUTE]
        + cfg.w_route_lane * terms[:, ScoreTerm.ROUTE_LANE]
        + cfg.w_goal * terms[:, ScoreTerm.GOAL]
    )


def route_end_lanes(scene: Scene) -> frozenset[int]:
    """Lanes where the route ends: the goal's lanes, else the route's last lane."""
    if scene.goal is not None and scene.goal.lane_ids:
        return frozenset(scene.goal.lane_ids)
    return frozenset(scene.route[-1:])


def off_route(
    lane_ids: tuple[int, ...], corridor: frozenset[int], route_end: frozenset[int]
) -> bool:
    """True when a lane of ``lane_ids`` before the route's end lies outside ``corridor``."""
    for lid in lane_ids:
        if lid in route_end:
            return False
        if lid not in corridor:
            return True
    return False


def goal_distance(states: FloatArray, goal: GoalRegion) -> FloatArray:
    """``(K,)`` closest approach of each candidate to the goal region, in [m]-equivalents.

    Per state: distance of the centre to the nearest goal polygon, plus 2 m per m/s outside
    the goal's velocity interval and 10 m per rad outside its heading interval (a state must
    match all three to reach a CommonRoad goal); the minimum over the horizon.
    """
    cost = np.zeros(states.shape[:2])
    if goal.polygons:
        pts = shapely.points(states[..., 0].ravel(), states[..., 1].ravel())
        d = np.min([shapely.distance(shapely.Polygon(p), pts) for p in goal.polygons], axis=0)
        cost += np.asarray(d, dtype=np.float64).reshape(states.shape[:2])
    if goal.velocity is not None:
        v = states[..., StateIdx.V]
        lo, hi = goal.velocity
        cost += 2.0 * (np.maximum(lo - v, 0.0) + np.maximum(v - hi, 0.0))
    if goal.yaw is not None:
        lo, hi = goal.yaw
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        off = np.abs(wrap_angle(states[..., StateIdx.YAW] - mid))
        cost += 10.0 * np.maximum(off - half, 0.0)
    return cost.min(axis=1)


def score_candidates(
    scene: Scene,
    proposal: Proposal,
    candidates: Candidates,
    pred: Prediction,
    cfg: ScoringConfig,
    vehicle: VehicleParams,
    lanes: LaneGraph,
) -> Scores:
    """Score ``candidates`` (the proposal's, possibly smoothed) against the prediction."""
    st = candidates.states
    k, t1 = st.shape[0], st.shape[1]
    terms = np.zeros((k, len(ScoreTerm)))
    ego = scene.ego
    v_ego = float(ego.state[StateIdx.V])
    # collision
    # (not ``ego_path``: under lane-change feedback that is the target lane, and a candidate
    # changing into it in front of a faster follower is the ego's fault)
    keeps_lane = proposal.keeps_lane
    coll = at_fault_collisions(st, ego.length, ego.width, pred, cfg.safety_margin, keeps_lane)
    first = np.where(coll.any(axis=1), np.argmax(coll, axis=1), -1)
    terms[:, ScoreTerm.COLLISION] = np.where(first >= 0, 1.0 - 0.5 * first / t1, 0.0)
    # drivable area and progress along each candidate's path
    offroad = np.zeros(k)
    progress = np.zeros(k)
    stop_cost = np.zeros(k)
    corridor = lanes.route_corridor(scene.route) if scene.route else frozenset()
    route_end = route_end_lanes(scene)
    goal_on_lanes = scene.goal is not None and bool(scene.goal.lane_ids)
    for j, path in enumerate(proposal.paths):
        sel = np.flatnonzero(proposal.path_index == j)
        if sel.size == 0:
            continue
        s, lat = path.line.project(st[sel, :, :2])  # (k_j, T+1)
        idx = np.clip(np.searchsorted(path.line.s, s), 0, len(path.line.s) - 1)
        half = ego.width / 2.0
        excess = np.maximum(lat + half - path.left[idx], 0.0) + np.maximum(
            path.right[idx] - (lat - half), 0.0
        )
        offroad[sel] = excess.max(axis=1)
        progress[sel] = s[:, -1] - s[:, 0]
        terms[sel, ScoreTerm.LANE_OFFSET] = np.mean(np.abs(lat), axis=1)
        for sl in scene.stop_lines:
            s_line = stop_line_on(path, sl) if sl.active else None
            if s_line is not None:
                front = s + ego.length / 2.0
                if not stop_line_binds(sl, s_line, float(front[0, 0]), v_ego):
                    continue  # passed, or yellow and too close to stop: going is allowed
                # crossing: moving on past it (a front already up to 0.5 m over it counts
                # from where it is)
                start = np.maximum(front[:, 0], s_line)
                crossed = front[:, -1] > start + 0.1
                stop_cost[sel] += crossed
        if corridor and path.lane_ids:
            # off-route: a lane the candidate reaches within its horizon is not on the route
            # or beside it; lanes past the route's last lane (the goal's) do not count
            for row, reach, end in zip(sel, s[:, -1] + ego.length, s[:, -1], strict=True):
                if off_route(path.lanes_until(float(reach)), corridor, route_end):
                    terms[row, ScoreTerm.ROUTE] = 1.0
                passed = path.lanes_until(float(end))
                if not set(passed) & route_end and lanes.leaves_corridor(
                    passed[-1], corridor, route_end, dead_end_leaves=goal_on_lanes
                ):
                    terms[row, ScoreTerm.ROUTE_LANE] = 1.0
    if scene.goal is not None and (scene.goal.polygons or scene.goal.velocity is not None):
        terms[:, ScoreTerm.GOAL] = goal_distance(st, scene.goal)
    terms[:, ScoreTerm.OFFROAD] = offroad
    terms[:, ScoreTerm.PROGRESS] = progress
    terms[:, ScoreTerm.STOP_LINE] = stop_cost
    excess = np.maximum(st[:, :, StateIdx.V] - speed_cap(scene), 0.0)
    terms[:, ScoreTerm.SPEED] = np.mean(excess, axis=1)
    acc = candidates.controls[:, :, CtrlIdx.ACCEL]
    jerk = np.diff(acc, axis=1) / candidates.dt if acc.shape[1] > 1 else np.zeros((k, 1))
    steer = candidates.controls[:, :, CtrlIdx.STEER]
    a_lat = lateral_accel(st[:, :-1, StateIdx.V], steer, vehicle.wheelbase)
    terms[:, ScoreTerm.COMFORT] = np.mean(jerk**2, axis=1) + np.mean(a_lat**2, axis=1)
    total = (
        cfg.w_progress * progress
        - mission_cost(terms, cfg)
        - cfg.w_speed_limit * terms[:, ScoreTerm.SPEED]
        - cfg.w_comfort * terms[:, ScoreTerm.COMFORT]
        - cfg.w_lane_offset * terms[:, ScoreTerm.LANE_OFFSET]
    )
    status = np.full(k, CandidateStatus.OK, dtype=np.int64)
    status[offroad > 0.3] = CandidateStatus.OFFROAD
    status[first >= 0] = CandidateStatus.COLLISION
    return Scores(total, terms, status, first.astype(np.int64))
