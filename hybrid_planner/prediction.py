"""Prediction of other agents' boxes over the planning horizon.

Three methods, chosen by ``PredictionConfig.method``:

- ``kalman``: a filterpy Kalman filter per agent (constant-velocity model on position and
  velocity, plus a constant-turn-rate filter on heading) is kept across cycles and updated with
  each observation; the future follows CTRV when the estimated yaw rate is significant, CV
  otherwise. A track starts afresh from the observation when time went backwards (a new
  scenario reusing ids without :meth:`Predictor.reset`) or when the observed position is
  implausible for it (squared Mahalanobis distance of the position innovation above
  :data:`TRACK_GATE`: an id re-associated to another object); a second, different
  observation at the same time is filtered in without a prediction step. Position
  covariances are propagated analytically and returned for the reward's uncertainty.
- ``lane_cv``: constant speed along the agent's nearest lane (and its successors), keeping the
  agent's lateral offset.
- ``recorded``: the recorded future of the log (``Agents.future``). This is **privileged**
  information a real planner does not have; it exists to compare with planners that use it,
  and the metrics name it as such.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter
from numpy.typing import NDArray

from hybrid_planner.config import PredictionConfig
from hybrid_planner.geometry import FloatArray
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.types import (
    AgentKind,
    BoolArray,
    BoxIdx,
    IntArray,
    Scene,
    StateIdx,
    wrap_angle,
)

METHODS = ("kalman", "lane_cv", "recorded")
#: squared Mahalanobis distance of a position innovation beyond which a Kalman track is
#: restarted from the observation (chi-square with 2 dof: 13.8 at 99.9 %; 100 is ~10 sigma)
TRACK_GATE = 100.0


@dataclass(frozen=True, slots=True)
class Prediction:
    """Predicted agents over ``T+1`` planner steps (step 0 = now).

    Attributes:
        ids: ``(M,)`` agent ids (the scene's order).
        kinds: ``(M,)`` AgentKind values.
        boxes: ``(T+1, M, 5)`` x, y, yaw, length, width.
        speed: ``(T+1, M)`` [m/s].
        valid: ``(T+1, M)`` whether the agent exists at that step.
        cov: ``(T+1, M, 2, 2)`` [m^2] position covariance (zeros for ``recorded``).
        method: the method that produced it.
    """

    ids: IntArray
    kinds: IntArray
    boxes: FloatArray
    speed: FloatArray
    valid: BoolArray
    cov: FloatArray
    method: str


class _Track:
    """Filters of one agent: CV on [x, y, vx, vy] and CTRV-heading on [yaw, yaw_rate]."""

    __slots__ = ("kf", "yaw_kf", "t", "z")

    def __init__(self, z: FloatArray, t: float, cfg: PredictionConfig) -> None:
        self.kf = KalmanFilter(dim_x=4, dim_z=4)
        self.kf.x = np.array([z[0], z[1], z[3] * np.cos(z[2]), z[3] * np.sin(z[2])])
        self.kf.H = np.eye(4)
        r_pos = cfg.measurement_noise_pos**2
        self.kf.R = np.diag([r_pos, r_pos, 4.0 * r_pos, 4.0 * r_pos])
        self.kf.P = np.diag([r_pos, r_pos, 1.0, 1.0])
        self.yaw_kf = KalmanFilter(dim_x=2, dim_z=1)
        self.yaw_kf.x = np.array([z[2], 0.0])
        self.yaw_kf.H = np.array([[1.0, 0.0]])
        self.yaw_kf.R = np.array([[0.02**2]])
        self.yaw_kf.P = np.diag([0.02**2, 0.3**2])
        self.t = t
        self.z = np.array(z, dtype=np.float64)

    def plausible(self, z: FloatArray, t: float, cfg: PredictionConfig) -> bool:
        """Whether observation ``z`` at ``t`` can continue this track: time did not go back
        and the position innovation is within :data:`TRACK_GATE` (squared Mahalanobis)."""
        dt = t - self.t
        if dt < 0.0:
            return False
        x, p = self.kf.x, self.kf.P
        f = _cv_f(dt)
        pred = (f @ x)[:2]
        s = (f @ p @ f.T + _cv_q(dt, cfg.process_noise_accel**2))[:2, :2] + self.kf.R[:2, :2]
        d = np.asarray(z[:2], dtype=np.float64) - pred
        return bool(d @ np.linalg.solve(s, d) <= TRACK_GATE)

    def step(self, z: FloatArray, t: float, cfg: PredictionConfig) -> None:
        dt = t - self.t
        if dt < 0.0 or (dt == 0.0 and np.array_equal(z, self.z)):
            return  # (the same observation again)
        self.z = np.array(z, dtype=np.float64)
        if dt > 0.0:
            self.kf.F = _cv_f(dt)
            self.kf.Q = _cv_q(dt, cfg.process_noise_accel**2)
            self.kf.predict()
        self.kf.update(np.array([z[0], z[1], z[3] * np.cos(z[2]), z[3] * np.sin(z[2])]))
        if dt > 0.0:
            self.yaw_kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            q = cfg.process_noise_yaw_rate**2
            self.yaw_kf.Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
            self.yaw_kf.predict()
        # measure the heading unwrapped around the prediction
        yaw_meas = self.yaw_kf.x[0] + wrap_angle(z[2] - self.yaw_kf.x[0])
        self.yaw_kf.update(np.array([yaw_meas]))
        self.t = t


def _cv_f(dt: float) -> FloatArray:
    """Transition matrix of a 2-D constant-velocity model on [x, y, vx, vy] over ``dt``."""
    return np.array([[1, 0, dt, 0], [0, 1, 0, dt], [0, 0, 1, 0], [0, 0, 0, 1.0]])


def _cv_q(dt: float, q: float) -> FloatArray:
    """Process noise of a 2-D constant-velocity model, white acceleration with variance q."""
    a, b, c = dt**3 / 3.0, dt**2 / 2.0, dt
    return q * np.array([[a, 0, b, 0], [0, a, 0, b], [b, 0, c, 0], [0, b, 0, c]])


class Predictor:
    """Predicts the scene's agents; keeps per-agent filters between cycles (``kalman``)."""

    def __init__(self, config: PredictionConfig) -> None:
        if config.method not in METHODS:
            raise ValueError(f"prediction.method: {config.method!r} not in {METHODS}")
        self.config = config
        self._tracks: dict[int, _Track] = {}

    def reset(self) -> None:
        """Forget all tracks (new scenario)."""
        self._tracks.clear()

    def predict(self, scene: Scene, horizon: int, dt: float, lanes: LaneGraph) -> Prediction:
        """Predict every agent of ``scene`` for ``horizon`` steps of ``dt`` [s]."""
        if self.config.method == "recorded":
            return self._recorded(scene, horizon, dt)
        if self.config.method == "lane_cv":
            return self._lane_cv(scene, horizon, dt, lanes)
        return self._kalman(scene, horizon, dt)

    # -- kalman ---------------------------------------------------------------------------

    def _kalman(self, scene: Scene, horizon: int, dt: float) -> Prediction:
        ag = scene.agents
        m = ag.n
        cfg = self.config
        seen: set[int] = set()
        state = np.zeros((m, 4))  # x, y, vx, vy
        yaw = np.zeros(m)
        yaw_rate = np.zeros(m)
        p_state = np.zeros((m, 4, 4))
        h = ag.history.shape[1]
        for i in range(m):
            aid = int(ag.ids[i])
            seen.add(aid)
            z_now = np.array(
                [
                    ag.boxes[i, BoxIdx.X],
                    ag.boxes[i, BoxIdx.Y],
                    ag.boxes[i, BoxIdx.YAW],
                    ag.velocity[i],
                ]
            )
            if ag.kinds[i] == AgentKind.STATIC:
                state[i] = [z_now[0], z_now[1], 0.0, 0.0]
                yaw[i] = z_now[2]
                continue
            track = self._tracks.get(aid)
            if track is not None and not track.plausible(z_now, scene.t, cfg):
                track = None  # time went back, or the id now names another object: restart
            if track is None:
                # initialise from the oldest observed history entry, then filter forward
                valid = np.flatnonzero(ag.history_valid[i])
                times = scene.t - (h - 1 - valid) * scene.dt
                first = valid[0] if valid.size else None
                if first is None:
                    track = _Track(z_now, scene.t, cfg)
                else:
                    track = _Track(ag.history[i, first], float(times[0]), cfg)
                    for j, tj in zip(valid[1:], times[1:], strict=True):
                        track.step(ag.history[i, j], float(tj), cfg)
                self._tracks[aid] = track
            track.step(z_now, scene.t, cfg)
            state[i] = track.kf.x
            p_state[i] = track.kf.P
            yaw[i] = wrap_angle(float(track.yaw_kf.x[0]))
            yaw_rate[i] = float(track.yaw_kf.x[1])
        for aid in list(self._tracks):
            if aid not in seen:
                del self._tracks[aid]

        t = np.arange(horizon + 1) * dt  # (T+1,)
        speed = np.hypot(state[:, 2], state[:, 3])
        heading = np.where(speed > 0.5, np.arctan2(state[:, 3], state[:, 2]), yaw)
        use_ctrv = np.abs(yaw_rate) > cfg.ctrv_min_yaw_rate
        w = np.where(use_ctrv, yaw_rate, 0.0)
        psi = heading[None, :] + w[None, :] * t[:, None]  # (T+1, M)
        safe_w = np.where(use_ctrv, w, 1.0)
        dx_ctrv = speed / safe_w * (np.sin(psi) - np.sin(heading))
        dy_ctrv = speed / safe_w * (np.cos(heading) - np.cos(psi))
        dx_cv = speed * np.cos(heading) * t[:, None]
        dy_cv = speed * np.sin(heading) * t[:, None]
        x = state[:, 0] + np.where(use_ctrv, dx_ctrv, dx_cv)
        y = state[:, 1] + np.where(use_ctrv, dy_ctrv, dy_cv)
        box_yaw = np.where(speed > 0.5, wrap_angle(psi), yaw[None, :])
        boxes = np.empty((horizon + 1, m, 5))
        boxes[..., 0], boxes[..., 1], boxes[..., 2] = x, y, box_yaw
        boxes[..., 3:] = ag.boxes[None, :, 3:]
        # position covariance of the CV model: P(t) = F(t) P F(t)^T + Q(t)
        q = cfg.process_noise_accel**2
        cov = np.zeros((horizon + 1, m, 2, 2))
        for ax in range(2):
            pxx = p_state[:, ax, ax]
            pxv = p_state[:, ax, ax + 2]
            pvv = p_state[:, ax + 2, ax + 2]
            cov[..., ax, ax] = (
                pxx[None] + 2 * t[:, None] * pxv[None] + t[:, None] ** 2 * pvv[None]
            ) + q * t[:, None] ** 3 / 3.0
        cov[..., 0, 1] = cov[..., 1, 0] = (
            p_state[None, :, 0, 1]
            + t[:, None] * (p_state[None, :, 0, 3] + p_state[None, :, 2, 1])
            + t[:, None] ** 2 * p_state[None, :, 2, 3]
        )
        return Prediction(
            ag.ids,
            ag.kinds,
            boxes,
            np.broadcast_to(speed, (horizon + 1, m)).copy(),
            np.ones((horizon + 1, m), dtype=bool),
            cov,
            "kalman",
        )

    # -- lane_cv --------------------------------------------------------------------------

    def _lane_cv(self, scene: Scene, horizon: int, dt: float, lanes: LaneGraph) -> Prediction:
        ag = scene.agents
        m = ag.n
        t = np.arange(horizon + 1) * dt
        boxes = np.repeat(ag.boxes[None], horizon + 1, axis=0)
        speed = np.repeat(ag.velocity[None], horizon + 1, axis=0)
        for i in range(m):
            v = float(ag.velocity[i])
            if ag.kinds[i] == AgentKind.STATIC or abs(v) < 0.1:
                continue
            xy = ag.boxes[i, :2]
            yaw0 = float(ag.boxes[i, BoxIdx.YAW])
            lid = None
            if ag.kinds[i] != AgentKind.PEDESTRIAN:
                lid = lanes.nearest_lane(xy, yaw0, max_dist=3.0)
            if lid is None:
                boxes[:, i, 0] += v * np.cos(yaw0) * t
                boxes[:, i, 1] += v * np.sin(yaw0) * t
                continue
            seq = lanes.lane_sequence(lid, v * t[-1] + 20.0)
            path = lanes.path(seq).line
            s0, lat0 = path.project(xy[None])
            if s0[0] <= 0.0:  # before the lane's start (agents entering the map): along the
                # first segment's extension, not clamped to the start point
                tg = path.xy[1] - path.xy[0]
                tg = tg / np.linalg.norm(tg)
                d = xy - path.xy[0]
                s0 = np.array([d @ tg])
                lat0 = np.array([tg[0] * d[1] - tg[1] * d[0]])
            s = s0[0] + v * t
            heading = path.heading(s)
            centre = path.interpolate(s)
            boxes[:, i, 0] = centre[:, 0] - lat0[0] * np.sin(heading)
            boxes[:, i, 1] = centre[:, 1] + lat0[0] * np.cos(heading)
            boxes[:, i, 2] = heading
        return Prediction(
            ag.ids,
            ag.kinds,
            boxes,
            speed,
            np.ones((horizon + 1, m), dtype=bool),
            _constant_cov(horizon, m, t, self.config),
            "lane_cv",
        )

    # -- recorded (privileged) ------------------------------------------------------------

    def _recorded(self, scene: Scene, horizon: int, dt: float) -> Prediction:
        ag = scene.agents
        if ag.future is None or ag.future_valid is None:
            raise ValueError(
                "prediction.method='recorded' needs the scene's recorded future "
                "(Agents.future); this adapter did not provide it"
            )
        m = ag.n
        now = np.concatenate(
            (ag.boxes[:, None, :3], ag.velocity[:, None, None]), axis=2
        )  # (M, 1, 4)
        seq = np.concatenate((now, ag.future), axis=1)  # (M, F+1, 4)
        seq_valid = np.concatenate((np.ones((m, 1), dtype=bool), ag.future_valid), axis=1)
        f = seq.shape[1]
        tq = np.arange(horizon + 1) * dt / scene.dt  # in scene steps
        j0 = np.clip(np.floor(tq).astype(int), 0, f - 1)
        j1 = np.clip(j0 + 1, 0, f - 1)
        frac = np.clip(tq - j0, 0.0, 1.0)
        a, b = seq[:, j0], seq[:, j1]  # (M, T+1, 4)
        fr = frac[None, :, None]
        interp = a + (b - a) * fr
        dyaw = wrap_angle(b[..., StateIdx.YAW] - a[..., StateIdx.YAW])
        interp[..., StateIdx.YAW] = wrap_angle(a[..., StateIdx.YAW] + dyaw * frac[None])
        valid = seq_valid[:, j0] & (seq_valid[:, j1] | (frac[None] == 0.0)) & (tq[None] < f)
        boxes = np.empty((horizon + 1, m, 5))
        boxes[..., :3] = np.transpose(interp[..., :3], (1, 0, 2))
        boxes[..., 3:] = ag.boxes[None, :, 3:]
        return Prediction(
            ag.ids,
            ag.kinds,
            boxes,
            interp[..., StateIdx.V].T.copy(),
            valid.T.copy(),
            np.zeros((horizon + 1, m, 2, 2)),
            "recorded",
        )


def _constant_cov(horizon: int, m: int, t: NDArray[Any], cfg: PredictionConfig) -> FloatArray:
    """Isotropic covariance growing like the CV model's white-acceleration term."""
    var = cfg.measurement_noise_pos**2 + cfg.process_noise_accel**2 * t**3 / 3.0
    cov = np.zeros((horizon + 1, m, 2, 2))
    cov[..., 0, 0] = var[:, None]
    cov[..., 1, 1] = var[:, None]
    return cov
