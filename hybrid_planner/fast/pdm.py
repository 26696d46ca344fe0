"""Rule-based fast pathway: PDM-style proposals (tuplan_garage's PDM-Closed, adapted).

N_C lateral options (the current lane's centreline with lateral offsets, the left and right
neighbour lanes) x N_K longitudinal profiles (IDM towards several target speeds, stopping for
leading agents, active stop lines and red lights; above a target speed the improved IDM's
free-road term, :func:`free_road_term`) are forward-simulated on CommonRoad's
kinematic single-track model with a pure-pursuit path tracker, all K candidates at once. Every
proposal is kinematically feasible by construction: steering rate, steering angle, engine and
friction-circle limits are applied at each step, and the vehicle never reverses.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from hybrid_planner.config import FastConfig
from hybrid_planner.fast._ks_fast import FusedKSStep
from hybrid_planner.feedback import LANE_CHANGES, speed_target, stop_distance, wants_stop
from hybrid_planner.geometry import FloatArray, Polyline
from hybrid_planner.lane_graph import LaneGraph, LanePath
from hybrid_planner.prediction import Prediction
from hybrid_planner.traffic_rules import (
    STOP_LINE_BEHIND,
    goal_speed_band,
    goal_speed_need,
    speed_cap,
    stop_line_binds,
    stop_line_on,
)
from hybrid_planner.types import (
    BoolArray,
    BoxIdx,
    Candidates,
    Feedback,
    IntArray,
    MetaAction,
    Scene,
    StateIdx,
)
from solvers.dynamics import VehicleParams, centre_state_to_ks

LAT_ACCEL_MAX = 4.0  # [m/s^2] proposals keep lateral acceleration below this
IN_PATH_HALF_WIDTH = 1.1  # [m] an agent centre this close (+ its half width) blocks a path
PATH_BEHIND = 20.0  # [m] reference paths start this far behind the ego
LOCAL_WINDOW = 12  # [points] the nearest path point is searched this far ahead of the last one
NO_PATH = -1  # Proposal.current_path where the current lane is not among the paths
STOP_FACTORS = (0.0, 1.0)  # target-speed factors under STOP / YIELD / WAIT (propose) ...
STOP_MOVING = 0.1  # [m/s] ... from this speed on (below it only the stop at once, 0)
END_REACTION_S = 0.5  # [s] reaction time of the safe gap at a candidate's end (ends_safe)


@dataclass(frozen=True, slots=True)
class Proposal:
    """Candidates with the reference paths they follow.

    Attributes:
        candidates: K trajectories at the planner's dt.
        paths: the distinct reference paths (current, left, right lane).
        path_index: ``(K,)`` which path each candidate follows.
        offsets: ``(K,)`` [m] lateral offset from the path's centreline.
        target_speed: ``(K,)`` [m/s] IDM target speed.
        ego_path: index of the path the constraints follow (corridor, stop line, fallback):
            the ego's current lane; with a slow-pathway lane change (``LANE_CHANGE_*``
            feedback) the current lane is not proposed and it is the target lane's path.
        current_path: index of the path of the ego's current lane, which decides whether a
            candidate keeps its lane (:attr:`keeps_lane`, for the at-fault collision rule);
            ``NO_PATH`` (-1) where the current lane is not among ``paths`` (a slow-pathway
            lane change: every candidate leaves it); None (the default): ``ego_path``.
    """

    candidates: Candidates
    paths: tuple[LanePath, ...]
    path_index: IntArray
    offsets: FloatArray
    target_speed: FloatArray
    ego_path: int
    current_path: int | None = None

    def __post_init__(self) -> None:
        cp = self.current_path
        if cp is not None and not NO_PATH <= cp < len(self.paths):
            raise ValueError(
                f"Proposal.current_path: {cp} is neither NO_PATH (-1) nor a path index "
                f"(0..{len(self.paths) - 1})"
            )

    @property
    def keeps_lane(self) -> BoolArray:
        """``(K,)`` whether each candidate follows the ego's current lane (any offset)."""
        cp = self.ego_path if self.current_path is None else self.current_path
        return np.asarray(self.path_index == cp)


def with_candidates(proposal: Proposal, extra: Candidates) -> Proposal:
    """``proposal`` with ``extra`` candidates (e.g. the learned generator's) appended.

    Each extra candidate is assigned the proposal's path it stays nearest to (smallest mean
    absolute lateral distance over its states): the path its drivable-area, progress and
    route terms are measured along; its ``offsets`` entry is that mean signed lateral distance
    [m] and its ``target_speed`` its final speed [m/s].

    Raises:
        ValueError: ``extra`` at another dt or horizon than the proposal's candidates.
    """
    base = proposal.candidates
    if extra.k == 0:
        return proposal
    if extra.states.shape[1:] != base.states.shape[1:] or abs(extra.dt - base.dt) > 1e-12:
        raise ValueError(
            f"extra candidates {extra.states.shape[1:]} at {extra.dt} s do not match the "
            f"proposal's {base.states.shape[1:]} at {base.dt} s"
        )
    lat = np.stack([path.line.project(extra.states[:, :, :2])[1] for path in proposal.paths])
    nearest = np.argmin(np.abs(lat).mean(axis=2), axis=0)  # (K_extra,)
    offsets = lat[nearest, np.arange(extra.k)].mean(axis=1)
    cands = Candidates(
        np.concatenate((base.states, extra.states)),
        np.concatenate((base.controls, extra.controls)),
        base.dt,
        base.source + extra.source,
    )
    return replace(
        proposal,
        candidates=cands,
        path_index=np.concatenate((proposal.path_index, nearest.astype(np.int64))),
        offsets=np.concatenate((proposal.offsets, offsets)),
        target_speed=np.concatenate((proposal.target_speed, extra.states[:, -1, 3])),
    )


def end_gap_ok(
    s_front: FloatArray,
    v_end: FloatArray,
    obs_s: FloatArray,
    obs_v: FloatArray,
    min_gap: float,
    reaction_s: float,
    decel: float,
) -> BoolArray:
    """Whether each candidate ends where it can still stop behind what is ahead of it.

    A safe-following distance in the spirit of RSS: at its last state a candidate's front must
    be at least ``min_gap + v reaction_s + max(0, (v^2 - v_o^2) / (2 decel))`` [m] behind every
    obstacle ahead on its path (an obstacle as fast as the ego needs the reaction distance, a
    slower one also the difference of the braking distances at ``decel`` for both).

    Args:
        s_front: ``(K,)`` [m] arc length of each candidate's front at its last state.
        v_end: ``(K,)`` [m/s] its speed there.
        obs_s: ``(K, M)`` [m] arc length of the obstacles' rear ends at that time (+inf: none).
        obs_v: ``(K, M)`` [m/s] their speed along the path.
        min_gap: [m] standstill gap.
        reaction_s: [s] reaction time.
        decel: [m/s^2] braking deceleration of both (> 0).

    Returns:
        ``(K,)`` bool.
    """
    v = np.maximum(np.asarray(v_end, dtype=np.float64), 0.0)[:, None]
    vo = np.maximum(np.asarray(obs_v, dtype=np.float64), 0.0)
    need = min_gap + v * reaction_s + np.maximum(v * v - vo * vo, 0.0) / (2.0 * decel)
    gap = np.asarray(obs_s, dtype=np.float64) - np.asarray(s_front, dtype=np.float64)[:, None]
    return np.all(~np.isfinite(obs_s) | (gap >= need), axis=1)


IDM_DELTA = 4.0  # [-] the IDM's acceleration exponent
IDM_V0_FLOOR = 0.1  # [m/s] the least target / allowed speed the IDM divides by (below: a stop)
ABOVE_TARGET_MIN_SHARE = 1e-3  # [-] floor of a target's share in above_target_decel


def above_target_decel(target: FloatArray, decel: float) -> FloatArray:
    """``(K,)`` [m/s^2] the most a proposal brakes above its target speed when nothing else
    asks for it (:func:`free_road_term`): ``decel / f`` with ``f`` its target speed as a share
    of the highest of the set (floored at ``ABOVE_TARGET_MIN_SHARE``), so the candidate that
    aims at the cruise speed slows at most at ``decel`` (``fast.idm_decel``), one aiming at
    30 % of it at up to ``decel / 0.3``; every acceleration is then clipped to
    ``fast.max_decel``. The set's slower targets stay its harder-braking options: with one
    cap for all (round 17's first version) highway-env's intersection crashed more (25 vs 21
    of 150 seeds; docs/results.md)."""
    t = np.maximum(np.asarray(target, dtype=np.float64), 0.0)
    top = float(t.max()) if t.size else 0.0
    share = np.maximum(t / top, ABOVE_TARGET_MIN_SHARE) if top > 0.0 else np.ones_like(t)
    return decel / share


def free_road_term(
    v: FloatArray,
    v_target: FloatArray,
    v_allow: FloatArray,
    accel: float,
    decel: FloatArray | float,
) -> FloatArray:
    """The free-road part of the proposals' IDM, ``a_free / accel`` [-] (the IDM's acceleration
    is ``accel (free - (s* / s)^2)``).

    The IDM's ``1 - (v / v0)^4`` with ``v0 = min(v_target, v_allow)`` for the allowed speed
    (the lanes' limits and the curves ahead, as a braking profile: the IDM tracks it closely,
    braking hard once above it), but above the *target* speed alone (a cruise speed, a
    slow-pathway ``v_target`` / DECELERATE, a lower target of the candidate set) the free-road
    term of the improved IDM (Treiber & Kesting, Traffic Flow Dynamics, Springer 2013, ch. 11):
    ``-(decel / accel) (1 - (v_target / v)^(4 accel / decel))``, i.e. at most ``decel``
    [m/s^2] of braking however far above the target, where the IDM's term asks for more the
    more the target drops (``accel (1 - 1.5^4) = -6.1 m/s^2`` at 1.5 times the target with
    accel 1.5 m/s^2). Both speeds are floored at ``IDM_V0_FLOOR`` (0.1 m/s; a target of 0 is a stop,
    which the proposer handles apart). The proposer's ``decel`` is :func:`above_target_decel`.

    Args:
        v: ``(...)`` [m/s] speed (>= 0).
        v_target: ``(...)`` [m/s] target speed.
        v_allow: ``(...)`` [m/s] allowed speed.
        accel: [m/s^2] the IDM's maximum acceleration a (> 0).
        decel: ``(...)`` or scalar [m/s^2] the most it brakes above the target (> 0; the
            improved IDM's b).

    Returns:
        ``(...)`` the term, broadcast over the inputs; equal to the IDM's where ``v <= v_target``.
    """
    v = np.asarray(v, dtype=np.float64)
    vt = np.maximum(np.asarray(v_target, dtype=np.float64), IDM_V0_FLOOR)
    va = np.maximum(np.asarray(v_allow, dtype=np.float64), IDM_V0_FLOOR)
    idm = 1.0 - (v / vt) ** IDM_DELTA
    b = np.asarray(decel, dtype=np.float64)
    above = -(b / accel) * (1.0 - (vt / np.maximum(v, IDM_V0_FLOOR)) ** ((IDM_DELTA * accel) / b))
    return np.minimum(np.where(v > vt, above, idm), 1.0 - (v / va) ** IDM_DELTA)


class PDMProposer:
    """Proposes K candidates per cycle; see the module docstring."""

    def __init__(self, config: FastConfig, vehicle: VehicleParams) -> None:
        if config.horizon_s <= 0 or config.dt <= 0:
            raise ValueError("fast.horizon_s and fast.dt must be > 0")
        if not config.target_speed_factors or not config.lateral_offsets:
            raise ValueError("fast.target_speed_factors and fast.lateral_offsets must be non-empty")
        self.config = config
        self.vehicle = vehicle
        self.horizon = config.steps

    def desired_speed(self, scene: Scene, feedback: Feedback | None) -> float:
        """Cruise speed [m/s]: the limit (or the configured speed), or the slow pathway's
        (:func:`hybrid_planner.feedback.speed_target`).

        Where the goal region has a velocity interval the cruise speed is kept inside it (with
        10 % of its width as margin), since arriving outside it does not reach the goal; see
        :func:`hybrid_planner.traffic_rules.speed_cap` for a goal above the signed limit.
        """
        cap = speed_cap(scene)
        v = min(self.config.desired_speed, cap)
        asked = speed_target(feedback, float(scene.ego.state[StateIdx.V]), cap)
        slowing = feedback is not None and (
            wants_stop(feedback) or MetaAction.DECELERATE in feedback.meta_actions
        )
        if asked is not None:
            v = asked
        if scene.goal is not None and scene.goal.velocity is not None and not slowing:
            # a cruise speed (ours or the slow pathway's) stays inside the goal's interval; an
            # explicit STOP / YIELD / WAIT / DECELERATE is obeyed even if it misses the goal
            lo, hi = goal_speed_band(scene) or (0.0, np.inf)
            v = float(np.clip(v, max(lo, 0.0), max(hi, 0.0)))
        return float(max(v, 0.0))

    def stop_cruise_speed(self, scene: Scene) -> float:
        """Cruise speed [m/s] under STOP / YIELD / WAIT: no faster than now (nor than the
        cruise speed without feedback); the stop point then brakes the proposals. >= 0 (a
        standing ego's speed may be -1e-17)."""
        v_ego = max(float(scene.ego.state[StateIdx.V]), 0.0)
        return min(v_ego, self.desired_speed(scene, None))

    def reference_paths(
        self, scene: Scene, lanes: LaneGraph, feedback: Feedback | None
    ) -> tuple[list[LanePath], int, int]:
        """Paths for the current lane and, where they exist, its left and right neighbours.

        Returns:
            The paths, the index of the one the constraints follow (``Proposal.ego_path``) and
            the index of the current lane's (``Proposal.current_path``, ``NO_PATH`` where a
            slow-pathway lane change leaves it out).
        """
        ego = scene.ego.state
        v = float(ego[StateIdx.V])
        length = max(v, self.config.desired_speed) * self.config.horizon_s + 40.0
        lane = lanes.ego_lane(scene)
        if lane is None:
            return [_straight_path(ego, length)], 0, 0
        starts = [lane]
        wanted = set(feedback.meta_actions) & LANE_CHANGES if feedback is not None else set()
        if self.config.use_neighbor_lanes:
            cur = lanes.lanes[lane]
            for side, nb in (
                (MetaAction.LANE_CHANGE_LEFT, cur.left_neighbor),
                (MetaAction.LANE_CHANGE_RIGHT, cur.right_neighbor),
            ):
                if nb is not None and nb in lanes.lanes and (not wanted or side in wanted):
                    starts.append(nb)
        current = 0
        if wanted and len(starts) > 1:
            starts = starts[1:]  # the slow pathway asked to leave the current lane
            current = NO_PATH  # (every candidate changes lanes: the at-fault rule needs it)
        paths = []
        for s in starts:
            behind = _behind(lanes, s, ego)
            full = lanes.path(lanes.lane_sequence(s, length + behind, scene.route))
            # only the part around the ego matters (lanes may be kilometres long)
            paths.append(full.crop(behind - PATH_BEHIND, behind + length))
        return paths, 0, current

    def propose(
        self,
        scene: Scene,
        prediction: Prediction,
        lanes: LaneGraph,
        feedback: Feedback | None = None,
    ) -> Proposal:
        """K candidates ``(K, T+1, 4)`` at ``config.dt`` from the scene's ego state."""
        cfg = self.config
        paths, ego_path, current_path = self.reference_paths(scene, lanes, feedback)
        stop = wants_stop(feedback)
        if stop:
            # STOP / YIELD / WAIT: a stop at the feedback's stop point (a standing obstacle
            # there, the IDM cruising at no more than the current speed: it brakes as hard as
            # that stop needs, not harder) and the stop at once (target 0, braking up to
            # max_decel) for the ranking to take where it must
            v_des = self.stop_cruise_speed(scene)
            # (standing: both would be the same candidate)
            factors: tuple[float, ...] = STOP_FACTORS if v_des >= STOP_MOVING else (0.0,)
        else:
            factors = cfg.target_speed_factors
            v_des = self.desired_speed(scene, feedback)
        pi, off, vt = [], [], []
        for p in range(len(paths)):
            offsets = cfg.lateral_offsets if p == ego_path else (0.0,)
            for o in offsets:
                for f in factors:
                    pi.append(p)
                    off.append(o)
                    vt.append(f * v_des)
        path_index = np.array(pi, dtype=np.int64)
        offsets_arr = np.array(off)
        target = np.array(vt)
        stops = [stop_distance(scene, pp, prediction) if stop else None for pp in paths]
        states, controls = self._simulate(
            scene, prediction, paths, path_index, offsets_arr, target, stops
        )
        src = tuple(
            f"pdm/path{p}/off{o:+.1f}/v{v:.1f}"
            for p, o, v in zip(path_index, offsets_arr, target, strict=True)
        )
        cands = Candidates(states, controls, cfg.dt, src)
        return Proposal(
            cands, tuple(paths), path_index, offsets_arr, target, ego_path, current_path
        )

    def ends_safe(
        self,
        scene: Scene,
        prediction: Prediction,
        proposal: Proposal,
        rows: IntArray,
        feedback: Feedback | None = None,
    ) -> BoolArray:
        """:func:`end_gap_ok` for the candidates ``rows`` of ``proposal`` against the
        obstacles on their paths (the IDM's: predicted agents in the path, active stop lines,
        a slow-pathway stop), with the IDM's standstill gap and comfortable deceleration and a
        reaction time of ``END_REACTION_S``."""
        cfg = self.config
        out = np.ones(rows.shape[0], dtype=bool)
        st = proposal.candidates.states
        stop = wants_stop(feedback)
        for j in np.unique(proposal.path_index[rows]):
            path = proposal.paths[int(j)]
            sel = np.flatnonzero(proposal.path_index[rows] == j)
            stop_at = stop_distance(scene, path, prediction) if stop else None
            obs_s, obs_v = self._obstacles(scene, prediction, path, stop_at)
            s_end, _ = path.line.project(st[rows[sel], -1, :2])
            out[sel] = end_gap_ok(
                s_end + scene.ego.length / 2.0,
                st[rows[sel], -1, StateIdx.V],
                np.broadcast_to(obs_s[-1], (sel.shape[0], obs_s.shape[1])),
                np.broadcast_to(obs_v[-1], (sel.shape[0], obs_v.shape[1])),
                cfg.idm_min_gap,
                END_REACTION_S,
                cfg.idm_decel,
            )
        return out

    # ------------------------------------------------------------------------------------

    def _obstacles(
        self, scene: Scene, prediction: Prediction, path: LanePath, stop_at: float | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """Rear-end arc length ``(T+1, M')`` and speed along ``path`` of blocking obstacles.

        Agents (predicted) within the path's width and active stop lines on its lanes become
        obstacles; entries that do not block are +inf. ``stop_at`` [m]: the arc length the
        ego's centre must not pass (a slow-pathway stop, :func:`stop_distance`): a standing
        obstacle where the IDM stops the front ``stop_margin`` before that point.
        """
        t1 = self.horizon + 1
        line = path.line
        ego = scene.ego
        s_ego, _ = line.project(ego.state[None, :2])
        cols_s: list[FloatArray] = []
        cols_v: list[FloatArray] = []
        if prediction.ids.shape[0]:
            # Only points that can block are projected (projection is point-wise, so this
            # changes no value): a point farther than the lateral limit from the path's bounding
            # box is farther than that from the path. Agents that block at no step are dropped
            # (an all-inf column is never the nearest obstacle).
            boxes = prediction.boxes
            half = boxes[..., BoxIdx.WIDTH] / 2.0
            lat_max = IN_PATH_HALF_WIDTH + half + ego.width / 2.0 - 0.8  # (T+1, M)
            reach = lat_max + 1.0  # margin against rounding
            lo, hi = line.xy.min(axis=0), line.xy.max(axis=0)
            x, y = boxes[..., 0], boxes[..., 1]
            near = (
                prediction.valid
                & (x > lo[0] - reach)
                & (x < hi[0] + reach)
                & (y > lo[1] - reach)
                & (y < hi[1] + reach)
            )
            s_col = np.full(near.shape, np.inf)
            v_col = np.zeros(near.shape)
            if near.any():
                b = boxes[near]  # (N, 5)
                s, lat = line.project(b[:, :2])
                rel_yaw = b[:, BoxIdx.YAW] - line.heading(s)
                along = np.cos(rel_yaw)
                # the agent's extent along the path: a crossing agent blocks by its width
                extent = 0.5 * (
                    np.abs(along) * b[:, BoxIdx.LENGTH]
                    + np.abs(np.sin(rel_yaw)) * b[:, BoxIdx.WIDTH]
                )
                blocks = (
                    (np.abs(lat) < lat_max[near])
                    & (s - extent > s_ego[0] + ego.length / 2.0 - 1.0)
                    & (s > line.s[0] + 0.5)
                    & (s < line.length - 0.5)
                )
                s_col[near] = np.where(blocks, s - extent, np.inf)
                v_col[near] = np.where(blocks, prediction.speed[near] * np.maximum(along, 0.0), 0.0)
            keep = np.isfinite(s_col).any(axis=0)
            if keep.any():
                cols_s.append(s_col[:, keep])
                cols_v.append(v_col[:, keep])
        front = s_ego[0] + ego.length / 2.0
        if stop_at is not None:
            # placed so that the IDM's standstill gap (idm_min_gap) leaves the front stop_margin
            # before the point, and never behind where the simulation stops looking (the ego
            # is held)
            cfg = self.config
            s_obs = stop_at + ego.length / 2.0 + cfg.idm_min_gap - cfg.stop_margin
            s_obs = max(s_obs, front - STOP_LINE_BEHIND + 0.01)
            cols_s.append(np.full((t1, 1), s_obs))
            cols_v.append(np.zeros((t1, 1)))
        for sl in scene.stop_lines:
            s_stop = stop_line_on(path, sl) if sl.active else None
            if s_stop is None:
                continue
            if not stop_line_binds(sl, s_stop, front, float(ego.state[StateIdx.V])):
                continue  # passed, or yellow and too close to stop comfortably: go
            # (never behind the point where the simulation stops looking: a line at or just
            # behind the front still holds the ego)
            s_obs = max(s_stop - self.config.stop_margin, front - STOP_LINE_BEHIND + 0.01)
            cols_s.append(np.full((t1, 1), s_obs))
            cols_v.append(np.zeros((t1, 1)))
        if not cols_s:
            return np.full((t1, 1), np.inf), np.zeros((t1, 1))
        return np.concatenate(cols_s, axis=1), np.concatenate(cols_v, axis=1)

    def _simulate(
        self,
        scene: Scene,
        prediction: Prediction,
        paths: list[LanePath],
        path_index: IntArray,
        offsets: FloatArray,
        target: FloatArray,
        stops: list[float | None] | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        cfg, p = self.config, self.vehicle
        k, t_steps, dt = path_index.shape[0], self.horizon, cfg.dt
        # per-candidate path arrays padded to a common length
        n_pts = max(pp.line.xy.shape[0] for pp in paths)
        pxy = np.empty((len(paths), n_pts, 2))
        ps = np.empty((len(paths), n_pts))
        for j, pp in enumerate(paths):
            n = pp.line.xy.shape[0]
            pxy[j, :n], ps[j, :n] = pp.line.xy, pp.line.s
            if n < n_pts:  # extend straight along the last segment
                d = pp.line.xy[-1] - pp.line.xy[-2]
                d = d / max(np.linalg.norm(d), 1e-9)
                extra = np.arange(1, n_pts - n + 1) * (pp.line.s[-1] - pp.line.s[-2])
                pxy[j, n:] = pp.line.xy[-1] + extra[:, None] * d
                ps[j, n:] = pp.line.s[-1] + extra
        stops = [None] * len(paths) if stops is None else stops  # slow-pathway stop points
        obst = [
            self._obstacles(scene, prediction, pp, st) for pp, st in zip(paths, stops, strict=True)
        ]
        # speed allowed by the curvature ahead, per path point (padded with the last value)
        v_allow = np.empty((len(paths), n_pts))
        need = goal_speed_need(scene)
        for j, pp in enumerate(paths):
            # the lanes' limits ahead too (Scene.speed_limit is the one at the ego), raised to
            # what the goal demands as speed_cap raises the scene's
            limit = pp.speed_limit if need is None else np.maximum(pp.speed_limit, need)
            va = curve_speed_profile(pp.line, cfg.curve_lat_accel, cfg.curve_decel, limit)
            v_allow[j, : va.shape[0]] = va
            v_allow[j, va.shape[0] :] = va[-1]
        m_max = max(o[0].shape[1] for o in obst)
        obs_s = np.full((len(paths), t_steps + 1, m_max), np.inf)
        obs_v = np.zeros((len(paths), t_steps + 1, m_max))
        for j, (os_, ov) in enumerate(obst):
            obs_s[j, :, : os_.shape[1]] = os_
            obs_v[j, :, : ov.shape[1]] = ov
        # per candidate, time-major: (T+1, K, M)
        obs_s_k = np.ascontiguousarray(obs_s[path_index].transpose(1, 0, 2))
        obs_v_k = np.ascontiguousarray(obs_v[path_index].transpose(1, 0, 2))
        seg = np.diff(pxy, axis=1)
        hd = np.arctan2(seg[..., 1], seg[..., 0])
        hd = np.concatenate((hd, hd[:, -1:]), axis=1)[path_index]  # (K, P)
        off = offsets[:, None]
        # offset centrelines (2, K, P)
        path_xy = np.stack(
            (pxy[path_index, :, 0] + off * -np.sin(hd), pxy[path_index, :, 1] + off * np.cos(hd))
        )
        # The loop runs ~100 numpy calls per step on (K,) arrays: its cost is the number of
        # calls, so per-candidate look-up tables are built here, flattened for ``take``, scalar
        # constants are 0-d arrays (cheaper to broadcast than Python floats) and states are
        # component-major. Each value is computed by the same floating-point operations as the
        # straightforward per-step version (tests/hybrid_planner/test_pdm_speed.py).
        # Window search: the path padded with copies of its end points (2 before, LOCAL_WINDOW
        # after) gives the same distances as clipping the window's indices to the path.
        pad = np.concatenate(
            (
                path_xy[:, :, :1].repeat(2, axis=2),
                path_xy,
                path_xy[:, :, -1:].repeat(LOCAL_WINDOW, axis=2),
            ),
            axis=2,
        )
        n_pad = pad.shape[2]
        pad_flat = pad.reshape(2, k * n_pad)
        cs = ps[path_index]
        front_tab = (cs + p.length / 2.0).ravel()  # ego front's arc length at each path point
        # IDM v0 = min(target speed, allowed speed); the two enter the free-road term apart
        # (free_road_term): only above the allowed speed does the IDM brake as hard as it does
        v_allow_k = v_allow[path_index]
        v0_tab = np.minimum(np.maximum(target, 0.0)[:, None], v_allow_k)
        v_target_floor = np.maximum(target, IDM_V0_FLOOR)  # (K,)
        # above its target speed a candidate brakes at most idm_decel / f, f its target as a
        # share of the set's highest (free_road_term): the slower targets stay the set's
        # harder-braking options
        above_cap = above_target_decel(target, cfg.idm_decel)
        above_gain = above_cap / cfg.idm_accel
        above_exp = (IDM_DELTA * cfg.idm_accel) / above_cap
        v_allow_floor = np.maximum(v_allow_k, IDM_V0_FLOOR).ravel()
        v0_stop = (v0_tab < IDM_V0_FLOOR).ravel()

        ego = scene.ego
        x0 = np.broadcast_to(ego.state, (k, 4))
        s = np.ascontiguousarray(centre_state_to_ks(x0, np.full(k, ego.steer), p).T)  # (5, K)
        s_xy, yaw, v, steer = s[:2], s[2], s[3], s[4]  # views: the step updates s in place
        states = np.empty((t_steps + 1, 4, k))
        controls = np.empty((t_steps, 2, k))
        states[0] = x0.T
        # the nearest path point of each candidate
        d2 = (path_xy - x0[:, :2].T[:, :, None]) ** 2
        idx = (d2[0] + d2[1]).argmin(1)
        rows = np.arange(k)
        row_p = rows * n_pts
        row_pad = rows * n_pad
        row_m = rows * m_max
        window = np.arange(2 + LOCAL_WINDOW)
        ds = np.maximum(np.diff(cs, axis=1).mean(axis=1), 1e-3)  # (K,)
        step = FusedKSStep(k, dt, p)

        def c(x: float) -> FloatArray:
            return np.array(x)

        zero, one, two, inf = c(0.0), c(1.0), c(2.0), c(np.inf)
        last, b, wb, c_dt, tenth, half = c(n_pts - 1), c(p.b), c(p.wheelbase), c(dt), c(0.1), c(0.5)
        steer_lo, steer_hi = c(p.steer_min), c(p.steer_max)
        rate_lo, rate_hi = c(0.98 * p.steer_rate_min), c(0.98 * p.steer_rate_max)
        two_wb = c(2.0 * p.wheelbase)
        lat_wb = c(LAT_ACCEL_MAX * p.wheelbase)
        a_fric2 = c((0.95 * p.a_max) ** 2)
        look_min, look_gain = c(cfg.lookahead_min), c(cfg.lookahead_gain)
        s0, headway, a_idm = c(cfg.idm_min_gap), c(cfg.idm_time_headway), c(cfg.idm_accel)
        two_sqrt_ab = c(2.0 * np.sqrt(cfg.idm_accel * cfg.idm_decel))
        dec = c(-cfg.max_decel)
        four, v0_min = c(IDM_DELTA), c(IDM_V0_FLOOR)
        cos_sin = np.empty((2, k))
        np.cos(yaw, cos_sin[0])
        np.sin(yaw, cos_sin[1])
        centre = (s_xy + b * cos_sin)[:, :, None]  # (2, K, 1)
        for i in range(t_steps):
            # nearest path point in a window from 2 behind the previous one
            d2 = (pad_flat.take(np.add.outer(idx + row_pad, window), axis=1) - centre) ** 2
            idx = np.minimum(np.maximum(idx + (d2[0] + d2[1]).argmin(1) - 2, 0), last)
            at = idx + row_p
            # lateral: pure pursuit from the rear axle
            look = np.maximum(look_min, look_gain * v)
            j = np.minimum(idx + np.ceil(look / ds).astype(np.int64), last) + row_pad
            dx, dy = pad_flat.take(j + 2, axis=1) - s_xy
            ld = np.maximum(np.hypot(dx, dy), one)
            delta_des = np.arctan(two_wb * np.sin(np.arctan2(dy, dx) - yaw) / ld)
            v1 = np.maximum(v, one)
            lat_cap = np.arctan(lat_wb / v1**2)
            delta_des = np.minimum(np.maximum(delta_des, -lat_cap), lat_cap)
            delta_des = np.minimum(np.maximum(delta_des, steer_lo), steer_hi)
            rate = np.minimum(np.maximum((delta_des - steer) / c_dt, rate_lo), rate_hi)
            # longitudinal: IDM towards the target speed behind the nearest obstacle
            o_s = obs_s_k[i]  # (K, M)
            front = front_tab.take(at)[:, None]
            gap_all = o_s - front
            np.putmask(gap_all, o_s <= front - half, inf)  # behind the front
            lead = gap_all.argmin(1) + row_m
            gap = gap_all.take(lead)
            v_lead = obs_v_k[i].take(lead)
            s_star = s0 + np.maximum(zero, v * headway + v * (v - v_lead) / two_sqrt_ab)
            # (free_road_term, inlined: the same operations on the loop's arrays)
            free = one - (v / v_target_floor) ** four
            over = v > v_target_floor
            if over.any():
                above = -above_gain * (one - (v_target_floor / np.maximum(v, v0_min)) ** above_exp)
                np.copyto(free, above, where=over)
            np.minimum(free, one - (v / v_allow_floor.take(at)) ** four, out=free)
            np.putmask(free, v0_stop.take(at), -v1)
            # no obstacle ahead: gap = inf and this term is exactly 0
            interaction = (s_star / np.maximum(gap, tenth)) ** two
            acc = np.minimum(np.maximum(a_idm * (free - interaction), dec), a_idm)
            # friction circle and never reverse
            yaw_rate = v * np.tan(steer) / wb
            a_lim = np.sqrt(np.maximum(zero, a_fric2 - (v * yaw_rate) ** two))
            # (a reversing start brakes to 0 within the limit, not at -v / dt beyond it)
            acc = np.minimum(np.maximum(np.maximum(acc, -a_lim), -v / c_dt), a_lim)
            out = controls[i]
            out[0] = acc
            out[1] = steer
            forward = v >= zero  # (a reversing start comes to rest within the limit)
            step(s, acc, rate)
            np.maximum(v, zero, out=v, where=forward)
            np.cos(yaw, cos_sin[0])
            np.sin(yaw, cos_sin[1])
            out = states[i + 1]
            np.add(s_xy, b * cos_sin, out[:2])
            out[2:] = s[2:4]
            centre = out[:2, :, None]
        return states.transpose(2, 0, 1).copy(), controls.transpose(2, 0, 1).copy()


def curve_speed_profile(
    line: Polyline, a_lat: float, decel: float, v_max: FloatArray | None = None
) -> FloatArray:
    """``(P,)`` [m/s] highest speed at each point of ``line`` from which every curve ahead can
    be taken at lateral acceleration ``a_lat`` [m/s^2], and every point ahead at no more than
    its ``v_max`` ``(P,)`` [m/s] (a lane's speed limit, inf where none), braking at most
    ``decel`` [m/s^2].

    Curvature is the heading change per metre, smoothed over 5 m (lane joins have kinks).
    """
    s, xy = line.s, line.xy
    cap = np.full(xy.shape[0], np.inf) if v_max is None else np.asarray(v_max, dtype=np.float64)
    if cap.shape != (xy.shape[0],):
        raise ValueError(f"curve_speed_profile: v_max must be ({xy.shape[0]},), got {cap.shape}")
    if xy.shape[0] < 3:
        v_curve = np.full(xy.shape[0], np.inf)
    else:
        v_curve = _curve_speeds(s, xy, a_lat)
    v_curve = np.minimum(v_curve, cap)
    # v(s_i) = min_{j >= i} sqrt(v_curve_j^2 + 2 decel (s_j - s_i)): a suffix minimum
    key = v_curve**2 + 2.0 * decel * s
    suffix = np.minimum.accumulate(key[::-1])[::-1]
    return np.sqrt(np.maximum(suffix - 2.0 * decel * s, 0.0))


def _curve_speeds(s: FloatArray, xy: FloatArray, a_lat: float) -> FloatArray:
    """``(P,)`` [m/s] speed at each point (of 3 or more) that takes its curvature at ``a_lat``."""
    heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
    ds = np.maximum(np.diff(s), 1e-6)
    kappa = np.abs(np.diff(heading)) / (0.5 * (ds[1:] + ds[:-1]))
    kappa = np.concatenate(([kappa[0]], kappa, [kappa[-1]]))
    width = min(max(1, int(round(5.0 / float(np.mean(ds))))), kappa.shape[0])
    kappa = np.convolve(kappa, np.ones(width) / width, mode="same")
    return np.sqrt(a_lat / np.maximum(kappa, 1e-6))


def _behind(lanes: LaneGraph, lane_id: int, ego: FloatArray) -> float:
    """Arc length [m] of the ego along its starting lane (the path has to cover it too)."""
    s, _ = lanes.centreline(lane_id).project(ego[None, :2])
    return max(0.0, float(s[0]))


def _straight_path(ego: FloatArray, length: float) -> LanePath:
    """A straight path along the ego's heading, for scenes without lanes."""
    yaw = float(ego[StateIdx.YAW])
    s = np.linspace(0.0, length, int(length) + 2)
    xy = ego[:2] + s[:, None] * np.array([np.cos(yaw), np.sin(yaw)])
    line = Polyline.from_points(xy)
    n = line.xy.shape[0]
    return LanePath((), line, np.full(n, 1.75), np.full(n, -1.75), np.full(n, np.inf), np.zeros(0))
