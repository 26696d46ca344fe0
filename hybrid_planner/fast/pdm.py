"""Rule-based fast pathway: PDM-style proposals (tuplan_garage's PDM-Closed, adapted).

N_C lateral options (the current lane's centreline with lateral offsets, the left and right
neighbour lanes) x N_K longitudinal profiles (IDM towards several target speeds, stopping for
leading agents, active stop lines and red lights) are forward-simulated on CommonRoad's
kinematic single-track model with a pure-pursuit path tracker, all K candidates at once. Every
proposal is kinematically feasible by construction: steering rate, steering angle, engine and
friction-circle limits are applied at each step, and the vehicle never reverses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybrid_planner.config import FastConfig
from hybrid_planner.feedback import speed_target, wants_stop
from hybrid_planner.geometry import FloatArray, Polyline
from hybrid_planner.lane_graph import LaneGraph, LanePath
from hybrid_planner.prediction import Prediction
from hybrid_planner.traffic_rules import GOAL_SPEED_MARGIN, speed_cap
from hybrid_planner.types import (
    BoxIdx,
    Candidates,
    Feedback,
    IntArray,
    MetaAction,
    Scene,
    StateIdx,
)
from solvers.dynamics import (
    KSIdx,
    VehicleParams,
    centre_state_to_ks,
    ks_step,
    ks_to_centre_state,
)

LAT_ACCEL_MAX = 4.0  # [m/s^2] proposals keep lateral acceleration below this
IN_PATH_HALF_WIDTH = 1.1  # [m] an agent centre this close (+ its half width) blocks a path
PATH_BEHIND = 20.0  # [m] reference paths start this far behind the ego


@dataclass(frozen=True, slots=True)
class Proposal:
    """Candidates with the reference paths they follow.

    Attributes:
        candidates: K trajectories at the planner's dt.
        paths: the distinct reference paths (current, left, right lane).
        path_index: ``(K,)`` which path each candidate follows.
        offsets: ``(K,)`` [m] lateral offset from the path's centreline.
        target_speed: ``(K,)`` [m/s] IDM target speed.
        ego_path: index of the path of the ego's current lane.
    """

    candidates: Candidates
    paths: tuple[LanePath, ...]
    path_index: IntArray
    offsets: FloatArray
    target_speed: FloatArray
    ego_path: int


class PDMProposer:
    """Proposes K candidates per cycle; see the module docstring."""

    def __init__(self, config: FastConfig, vehicle: VehicleParams) -> None:
        if config.horizon_s <= 0 or config.dt <= 0:
            raise ValueError("fast.horizon_s and fast.dt must be > 0")
        if not config.target_speed_factors or not config.lateral_offsets:
            raise ValueError("fast.target_speed_factors and fast.lateral_offsets must be non-empty")
        self.config = config
        self.vehicle = vehicle
        self.horizon = int(round(config.horizon_s / config.dt))

    def desired_speed(self, scene: Scene, feedback: Feedback | None) -> float:
        """Cruise speed [m/s]: the limit (or the configured speed), or the slow pathway's
        (:func:`hybrid_planner.feedback.speed_target`).

        Where the goal region has a velocity interval the cruise speed is kept inside it (with
        10 % of its width as margin), since arriving outside it does not reach the goal; see
        :func:`hybrid_planner.traffic_rules.speed_cap` for a goal above the signed limit.
        """
        cap = speed_cap(scene)
        v = min(self.config.desired_speed, cap)
        if scene.goal is not None and scene.goal.velocity is not None:
            lo, hi = scene.goal.velocity
            margin = GOAL_SPEED_MARGIN * (hi - lo)
            v = float(np.clip(v, max(lo + margin, 0.0), max(hi - margin, 0.0)))
        asked = speed_target(feedback, float(scene.ego.state[StateIdx.V]), cap)
        if asked is not None:
            v = asked
        return float(max(v, 0.0))

    def reference_paths(
        self, scene: Scene, lanes: LaneGraph, feedback: Feedback | None
    ) -> tuple[list[LanePath], int]:
        """Paths for the current lane and, where they exist, its left and right neighbours."""
        ego = scene.ego.state
        v = float(ego[StateIdx.V])
        length = max(v, self.config.desired_speed) * self.config.horizon_s + 40.0
        lane = lanes.nearest_lane(ego[:2], float(ego[StateIdx.YAW]), prefer=set(scene.route))
        if lane is None:
            return [_straight_path(ego, length)], 0
        starts = [lane]
        allowed = {MetaAction.LANE_CHANGE_LEFT, MetaAction.LANE_CHANGE_RIGHT}
        wanted = set(feedback.meta_actions) & allowed if feedback is not None else set()
        if self.config.use_neighbor_lanes:
            cur = lanes.lanes[lane]
            for side, nb in (
                (MetaAction.LANE_CHANGE_LEFT, cur.left_neighbor),
                (MetaAction.LANE_CHANGE_RIGHT, cur.right_neighbor),
            ):
                if nb is not None and nb in lanes.lanes and (not wanted or side in wanted):
                    starts.append(nb)
        if wanted and len(starts) > 1:
            starts = starts[1:]  # the slow pathway asked to leave the current lane
        paths = []
        for s in starts:
            behind = _behind(lanes, s, ego)
            full = lanes.path(lanes.lane_sequence(s, length + behind, scene.route))
            # only the part around the ego matters (lanes may be kilometres long)
            paths.append(full.crop(behind - PATH_BEHIND, behind + length))
        return paths, 0

    def propose(
        self,
        scene: Scene,
        prediction: Prediction,
        lanes: LaneGraph,
        feedback: Feedback | None = None,
    ) -> Proposal:
        """K candidates ``(K, T+1, 4)`` at ``config.dt`` from the scene's ego state."""
        cfg = self.config
        paths, ego_path = self.reference_paths(scene, lanes, feedback)
        v_des = self.desired_speed(scene, feedback)
        factors = (0.0,) if wants_stop(feedback) else cfg.target_speed_factors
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
        states, controls = self._simulate(scene, prediction, paths, path_index, offsets_arr, target)
        src = tuple(
            f"pdm/path{p}/off{o:+.1f}/v{v:.1f}"
            for p, o, v in zip(path_index, offsets_arr, target, strict=True)
        )
        cands = Candidates(states, controls, cfg.dt, src)
        return Proposal(cands, tuple(paths), path_index, offsets_arr, target, ego_path)

    # ------------------------------------------------------------------------------------

    def _obstacles(
        self, scene: Scene, prediction: Prediction, path: LanePath
    ) -> tuple[FloatArray, FloatArray]:
        """Rear-end arc length ``(T+1, M')`` and speed along ``path`` of blocking obstacles.

        Agents (predicted) within the path's width and active stop lines on its lanes become
        obstacles; entries that do not block are +inf.
        """
        t1 = self.horizon + 1
        line = path.line
        ego = scene.ego
        s_ego, _ = line.project(ego.state[None, :2])
        cols_s: list[FloatArray] = []
        cols_v: list[FloatArray] = []
        if prediction.ids.shape[0]:
            boxes = prediction.boxes
            s, lat = line.project(boxes[..., :2])  # (T+1, M)
            half = boxes[..., BoxIdx.WIDTH] / 2.0
            rel_yaw = boxes[..., BoxIdx.YAW] - line.heading(s)
            along = np.cos(rel_yaw)
            # the agent's extent along the path: a crossing agent blocks by its width
            extent = 0.5 * (
                np.abs(along) * boxes[..., BoxIdx.LENGTH]
                + np.abs(np.sin(rel_yaw)) * boxes[..., BoxIdx.WIDTH]
            )
            blocks = (
                prediction.valid
                & (np.abs(lat) < IN_PATH_HALF_WIDTH + half + ego.width / 2.0 - 0.8)
                & (s - extent > s_ego[0] + ego.length / 2.0 - 1.0)
                & (s > line.s[0] + 0.5)
                & (s < line.length - 0.5)
            )
            cols_s.append(np.where(blocks, s - extent, np.inf))
            cols_v.append(np.where(blocks, prediction.speed * np.maximum(along, 0.0), 0.0))
        for sl in scene.stop_lines:
            if not sl.active or sl.lane_id not in path.lane_ids:
                continue
            s_stop, _ = line.project(sl.points.mean(axis=0)[None])
            front = s_ego[0] + ego.length / 2.0
            if s_stop[0] < front - 0.5:
                continue  # already past it
            v = float(ego.state[StateIdx.V])
            gap = s_stop[0] - front
            needed = v * v / (2.0 * max(gap, 0.1))
            if sl.light is not None and sl.light.value == "yellow" and needed > 4.0:
                continue  # yellow and too close to stop comfortably: go
            cols_s.append(np.full((t1, 1), s_stop[0] - self.config.stop_margin))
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
        obst = [self._obstacles(scene, prediction, pp) for pp in paths]
        # speed allowed by the curvature ahead, per path point (padded with the last value)
        v_allow = np.empty((len(paths), n_pts))
        for j, pp in enumerate(paths):
            va = curve_speed_profile(pp.line, cfg.curve_lat_accel, cfg.curve_decel)
            v_allow[j, : va.shape[0]] = va
            v_allow[j, va.shape[0] :] = va[-1]
        c_allow = v_allow[path_index]  # (K, P)
        m_max = max(o[0].shape[1] for o in obst)
        obs_s = np.full((len(paths), t_steps + 1, m_max), np.inf)
        obs_v = np.zeros((len(paths), t_steps + 1, m_max))
        for j, (os_, ov) in enumerate(obst):
            obs_s[j, :, : os_.shape[1]] = os_
            obs_v[j, :, : ov.shape[1]] = ov
        cxy = pxy[path_index]  # (K, P, 2)
        cs = ps[path_index]
        seg = np.diff(cxy, axis=1)
        hd = np.arctan2(seg[..., 1], seg[..., 0])
        hd = np.concatenate((hd, hd[:, -1:]), axis=1)  # (K, P)
        normal = np.stack((-np.sin(hd), np.cos(hd)), axis=-1)
        cxy = cxy + offsets[:, None, None] * normal  # offset centrelines

        ego = scene.ego
        x0 = np.broadcast_to(ego.state, (k, 4))
        ks = centre_state_to_ks(x0, np.full(k, ego.steer), p)
        states = np.empty((k, t_steps + 1, 4))
        controls = np.empty((k, t_steps, 2))
        states[:, 0] = x0
        idx = _nearest_index(cxy, x0[:, :2])
        rows = np.arange(k)
        ds = np.maximum(np.diff(cs, axis=1).mean(axis=1), 1e-3)  # (K,)
        v_target = np.maximum(target, 0.0)
        sqrt_ab = np.sqrt(cfg.idm_accel * cfg.idm_decel)
        for i in range(t_steps):
            centre = ks_to_centre_state(ks, p)
            idx = _local_index(cxy, centre[:, :2], idx)
            s_now = cs[rows, idx]
            v = ks[:, KSIdx.V]
            # lateral: pure pursuit from the rear axle
            look = np.maximum(cfg.lookahead_min, cfg.lookahead_gain * v)
            j = np.minimum(idx + np.ceil(look / ds).astype(int), n_pts - 1)
            tgt = cxy[rows, j]
            dx = tgt[:, 0] - ks[:, KSIdx.X]
            dy = tgt[:, 1] - ks[:, KSIdx.Y]
            alpha = np.arctan2(dy, dx) - ks[:, KSIdx.YAW]
            ld = np.maximum(np.hypot(dx, dy), 1.0)
            delta_des = np.arctan(2.0 * p.wheelbase * np.sin(alpha) / ld)
            lat_cap = np.arctan(LAT_ACCEL_MAX * p.wheelbase / np.maximum(v, 1.0) ** 2)
            delta_des = np.clip(delta_des, -lat_cap, lat_cap)
            delta_des = np.clip(delta_des, p.steer_min, p.steer_max)
            rate = np.clip(
                (delta_des - ks[:, KSIdx.STEER]) / dt,
                0.98 * p.steer_rate_min,
                0.98 * p.steer_rate_max,
            )
            # longitudinal: IDM towards the target speed behind the nearest obstacle
            o_s = obs_s[path_index, i]  # (K, M)
            o_v = obs_v[path_index, i]
            front = s_now + p.length / 2.0
            ahead = o_s > front[:, None] - 0.5
            gap_all = np.where(ahead, o_s - front[:, None], np.inf)
            lead = np.argmin(gap_all, axis=1)
            gap = gap_all[rows, lead]
            v_lead = o_v[rows, lead]
            s_star = cfg.idm_min_gap + np.maximum(
                0.0, v * cfg.idm_time_headway + v * (v - v_lead) / (2.0 * sqrt_ab)
            )
            v0 = np.minimum(v_target, c_allow[rows, idx])
            free = 1.0 - (v / np.maximum(v0, 0.1)) ** 4
            free = np.where(v0 < 0.1, -np.maximum(v, 1.0), free)
            interaction = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.1)) ** 2, 0.0)
            acc = cfg.idm_accel * (free - interaction)
            acc = np.clip(acc, -cfg.max_decel, cfg.idm_accel)
            # friction circle and never reverse
            yaw_rate = v * np.tan(ks[:, KSIdx.STEER]) / p.wheelbase
            a_lim = np.sqrt(np.maximum(0.0, (0.95 * p.a_max) ** 2 - (v * yaw_rate) ** 2))
            acc = np.clip(acc, -a_lim, a_lim)
            acc = np.maximum(acc, -v / dt)
            u = np.stack((acc, rate), axis=-1)
            controls[:, i, 0] = acc
            controls[:, i, 1] = ks[:, KSIdx.STEER]
            ks = ks_step(ks, u, dt, p, substeps=1)
            ks[:, KSIdx.V] = np.maximum(ks[:, KSIdx.V], 0.0)
            states[:, i + 1] = ks_to_centre_state(ks, p)
        return states, controls


def curve_speed_profile(line: Polyline, a_lat: float, decel: float) -> FloatArray:
    """``(P,)`` [m/s] highest speed at each point of ``line`` from which every curve ahead can
    be taken at lateral acceleration ``a_lat`` [m/s^2], braking at most ``decel`` [m/s^2].

    Curvature is the heading change per metre, smoothed over 5 m (lane joins have kinks).
    """
    s, xy = line.s, line.xy
    if xy.shape[0] < 3:
        return np.full(xy.shape[0], np.inf)
    heading = np.unwrap(np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0])))
    ds = np.maximum(np.diff(s), 1e-6)
    kappa = np.abs(np.diff(heading)) / (0.5 * (ds[1:] + ds[:-1]))
    kappa = np.concatenate(([kappa[0]], kappa, [kappa[-1]]))
    width = max(1, int(round(5.0 / float(np.mean(ds)))))
    kappa = np.convolve(kappa, np.ones(width) / width, mode="same")
    v_curve = np.sqrt(a_lat / np.maximum(kappa, 1e-6))
    # v(s_i) = min_{j >= i} sqrt(v_curve_j^2 + 2 decel (s_j - s_i)): a suffix minimum
    key = v_curve**2 + 2.0 * decel * s
    suffix = np.minimum.accumulate(key[::-1])[::-1]
    return np.sqrt(np.maximum(suffix - 2.0 * decel * s, 0.0))


def _nearest_index(path_xy: FloatArray, xy: FloatArray) -> IntArray:
    """Index ``(K,)`` of the nearest path point of each candidate."""
    d = np.sum((path_xy - xy[:, None, :]) ** 2, axis=-1)
    return np.argmin(d, axis=1).astype(np.int64)


def _local_index(path_xy: FloatArray, xy: FloatArray, prev: IntArray, window: int = 12) -> IntArray:
    """Nearest path index searched in a window ahead of the previous one."""
    k, n = path_xy.shape[0], path_xy.shape[1]
    cand = np.clip(prev[:, None] + np.arange(-2, window)[None, :], 0, n - 1)
    pts = path_xy[np.arange(k)[:, None], cand]
    d = np.sum((pts - xy[:, None, :]) ** 2, axis=-1)
    return cand[np.arange(k), np.argmin(d, axis=1)]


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
