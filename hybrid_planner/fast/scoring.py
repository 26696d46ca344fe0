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
from hybrid_planner.types import (
    BoolArray,
    Candidates,
    CandidateStatus,
    CtrlIdx,
    IntArray,
    Scene,
    StateIdx,
)
from solvers.collision import boxes_collide
from solvers.dynamics import VehicleParams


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
    GOAL = 8  # [m] closest approach of the candidate to the goal region (0 = enters it)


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


def ego_boxes(states: FloatArray, length: float, width: float, margin: float = 0.0) -> FloatArray:
    """Oriented boxes ``(..., 5)`` of ego states ``(..., 4)``, inflated by ``margin`` [m]."""
    shape = states.shape[:-1]
    return np.concatenate(
        (
            states[..., :3],
            np.full(shape + (1,), length + 2 * margin),
            np.full(shape + (1,), width + 2 * margin),
        ),
        axis=-1,
    )


def at_fault_collisions(
    states: FloatArray, ego_len: float, ego_w: float, pred: Prediction, margin: float
) -> BoolArray:
    """``(K, T+1)`` collisions the ego causes: agents hitting the ego's rear half are ignored.

    In log replay recorded traffic does not react, so a follower driving into a braking ego is
    not the ego's fault (nuPlan's at-fault rule, simplified).
    """
    if pred.ids.shape[0] == 0:
        return np.zeros(states.shape[:2], dtype=bool)
    boxes = ego_boxes(states, ego_len, ego_w, margin)
    hit = boxes_collide(boxes, pred.boxes, pred.valid)  # (K, T+1, M)
    # agent centre in the ego frame: behind the ego's centre -> rear-end by the agent
    rel = pred.boxes[None, :, :, :2] - states[:, :, None, :2]
    yaw = states[:, :, None, StateIdx.YAW]
    ahead = rel[..., 0] * np.cos(yaw) + rel[..., 1] * np.sin(yaw)
    return np.any(hit & (ahead > 0.0), axis=2)


def goal_distance(states: FloatArray, polygons: tuple[FloatArray, ...]) -> FloatArray:
    """``(K,)`` [m] closest approach of each candidate's centre to any goal polygon."""
    pts = shapely.points(states[..., 0].ravel(), states[..., 1].ravel())
    d = np.min([shapely.distance(shapely.Polygon(p), pts) for p in polygons], axis=0)
    return np.asarray(d, dtype=np.float64).reshape(states.shape[:2]).min(axis=1)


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
    # collision
    coll = at_fault_collisions(st, ego.length, ego.width, pred, cfg.safety_margin)
    first = np.where(coll.any(axis=1), np.argmax(coll, axis=1), -1)
    terms[:, ScoreTerm.COLLISION] = np.where(first >= 0, 1.0 - 0.5 * first / t1, 0.0)
    # drivable area and progress along each candidate's path
    offroad = np.zeros(k)
    progress = np.zeros(k)
    stop_cost = np.zeros(k)
    corridor = lanes.route_corridor(scene.route) if scene.route else frozenset()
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
            if sl.active and sl.lane_id in path.lane_ids:
                s_stop, _ = path.line.project(sl.points.mean(axis=0)[None])
                front = s + ego.length / 2.0
                crossed = (front[:, 0] < s_stop[0]) & (front[:, -1] > s_stop[0] + 0.1)
                stop_cost[sel] += crossed
        if corridor and path.lane_ids:
            # off-route: a lane the candidate reaches within its horizon is not on the route
            # or beside it
            for row, reach in zip(sel, s[:, -1] + ego.length, strict=True):
                if not set(path.lanes_until(float(reach))) <= corridor:
                    terms[row, ScoreTerm.ROUTE] = 1.0
    if scene.goal is not None and scene.goal.polygons:
        terms[:, ScoreTerm.GOAL] = goal_distance(st, scene.goal.polygons)
    terms[:, ScoreTerm.OFFROAD] = offroad
    terms[:, ScoreTerm.PROGRESS] = progress
    terms[:, ScoreTerm.STOP_LINE] = stop_cost
    terms[:, ScoreTerm.SPEED] = np.mean(np.maximum(st[:, :, StateIdx.V] - scene.speed_limit, 0), 1)
    acc = candidates.controls[:, :, CtrlIdx.ACCEL]
    jerk = np.diff(acc, axis=1) / candidates.dt if acc.shape[1] > 1 else np.zeros((k, 1))
    a_lat = st[:, :-1, StateIdx.V] ** 2 * np.tan(candidates.controls[:, :, CtrlIdx.STEER])
    a_lat = a_lat / vehicle.wheelbase
    terms[:, ScoreTerm.COMFORT] = np.mean(jerk**2, axis=1) + np.mean(a_lat**2, axis=1)
    total = (
        cfg.w_progress * progress
        - cfg.w_collision * terms[:, ScoreTerm.COLLISION]
        - cfg.w_offroad * offroad
        - cfg.w_stop_line * stop_cost
        - cfg.w_speed_limit * terms[:, ScoreTerm.SPEED]
        - cfg.w_comfort * terms[:, ScoreTerm.COMFORT]
        - cfg.w_route * terms[:, ScoreTerm.ROUTE]
        - cfg.w_lane_offset * terms[:, ScoreTerm.LANE_OFFSET]
        - cfg.w_goal * terms[:, ScoreTerm.GOAL]
    )
    status = np.full(k, CandidateStatus.OK, dtype=np.int64)
    status[offroad > 0.3] = CandidateStatus.OFFROAD
    status[first >= 0] = CandidateStatus.COLLISION
    return Scores(total, terms, status, first.astype(np.int64))
