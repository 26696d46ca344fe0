"""A :class:`~hybrid_planner.types.Scene` as fixed-size arrays in the ego's frame.

The learned fast pathway sees a scene as three sets of tokens, all in the **ego frame** (origin
at the ego's centre, +x along its heading, +y to its left; positions divided by ``POS_SCALE``,
speeds by ``SPEED_SCALE``):

* ``ego`` ``(EGO_DIM,)``: speed, acceleration (0 and a flag when unknown), steering angle, and
  the ego's past centre positions at ``FeatureConfig.history_s`` seconds before now
  (interpolated from ``ego.history`` at the scene's dt, so highD's 0.2 s and SinD's 0.5 s
  recordings give the same inputs), each with a validity flag;
* ``agents`` ``(max_agents, AGENT_DIM)``: the nearest agents within ``radius`` (position,
  heading as cos/sin, velocity vector, length, width, kind one-hot, position one second ago
  with a flag), ``agents_mask`` ``(max_agents,)`` True where a row holds one;
* ``map`` ``(max_map, MAP_DIM)``: lane centreline pieces of ``segment_length`` metres
  (``segment_points`` points each) nearest to the ego within ``radius``, with the lane's
  width, speed limit (and a flag where one is signed), whether the lane is on the scene's
  route and whether an active stop line (red / yellow light, stop sign) lies on it;
  ``map_mask`` ``(max_map,)``.

The ego frame makes the features invariant to where the scene lies and how it is turned
(tested). The same function encodes training samples and the planner's scenes: one way.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hybrid_planner.geometry import Polyline, to_frame
from hybrid_planner.types import AgentKind, Lane, Scene, wrap_angle

FloatArray = NDArray[np.float64]

POS_SCALE = 10.0  # [m] positions are divided by this
SPEED_SCALE = 10.0  # [m/s] speeds (and accelerations [m/s^2]) are divided by this
N_KINDS = len(AgentKind)
AGENT_PAST_S = 1.0  # [s] an agent's past position this long ago is an input
ROW_TOL = 1e-9  # [rows] a past time this close to a recorded row is that row


@dataclass(frozen=True, slots=True)
class FeatureConfig:
    """What the encoder sees (stored in every checkpoint: a model is only fed what it was
    trained on)."""

    radius: float = 60.0  # [m] agents and lane pieces farther than this are left out
    max_agents: int = 24  # nearest agents kept
    max_map: int = 48  # nearest lane pieces kept
    segment_length: float = 20.0  # [m] length of a lane piece
    segment_points: int = 8  # points per lane piece
    history_s: tuple[float, ...] = (1.0, 0.8, 0.6, 0.4, 0.2)  # [s] before now, ego past

    def __post_init__(self) -> None:
        for name in ("radius", "segment_length"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"features.{name}: must be finite and > 0, got {v!r}")
        for name in ("max_agents", "max_map", "segment_points"):
            v = getattr(self, name)
            least = 2 if name == "segment_points" else 1
            if not isinstance(v, int) or isinstance(v, bool) or v < least:
                raise ValueError(f"features.{name}: an int >= {least}, got {v!r}")
        h = tuple(float(x) for x in self.history_s)
        if not h or any(not (math.isfinite(x) and x > 0) for x in h):
            raise ValueError(f"features.history_s: positive finite times, got {self.history_s!r}")
        object.__setattr__(self, "history_s", h)

    @property
    def ego_dim(self) -> int:
        return 4 + 3 * len(self.history_s)

    @property
    def agent_dim(self) -> int:
        return 8 + N_KINDS + 3

    @property
    def map_dim(self) -> int:
        return 2 * self.segment_points + 5

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["history_s"] = list(self.history_s)
        return d

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FeatureConfig:
        d = dict(data)
        if "history_s" in d:
            d["history_s"] = tuple(d["history_s"])
        return cls(**d)


def _past_positions(
    history: FloatArray,
    valid: NDArray[np.bool_],
    dt: float,
    now_xy: FloatArray,
    times_s: tuple[float, ...],
) -> tuple[FloatArray, FloatArray]:
    """Positions ``(len(times_s), 2)`` at ``times_s`` [s] before now from a history
    ``(H, >=2)`` whose last row is one step (``dt``) before now, and their validity: linear
    between recorded rows (now included), invalid where a needed row is missing or the time
    is before the history."""
    h = history.shape[0]
    pts = np.concatenate((history[:, :2], now_xy[None]), axis=0)  # row h = now
    ok = np.concatenate((np.asarray(valid, dtype=bool), [True]))
    out = np.zeros((len(times_s), 2))
    good = np.zeros(len(times_s))
    for j, tau in enumerate(times_s):
        u = h - tau / dt  # fractional row index
        if abs(u - round(u)) < ROW_TOL:  # on a recorded row: only that row is needed
            u = float(round(u))
        if u < 0.0:
            continue
        i0 = int(math.floor(u))
        f = u - i0
        i1 = min(i0 + 1, h) if f > 0.0 else i0
        if not (ok[i0] and ok[i1]):
            continue
        out[j] = pts[i0] + f * (pts[i1] - pts[i0])
        good[j] = 1.0
    return out, good


def _lane_segments(centerline: FloatArray, seg_len: float, n_pts: int) -> FloatArray:
    """A polyline cut into pieces of ``seg_len`` [m] (the last one shorter), each resampled to
    ``n_pts`` points: ``(S, n_pts, 2)``."""
    line = Polyline.from_points(centerline)
    total = line.length
    n_seg = max(1, math.ceil(total / seg_len - 1e-9))
    starts = np.arange(n_seg) * seg_len
    ends = np.minimum(starts + seg_len, total)
    u = np.linspace(0.0, 1.0, n_pts)
    return line.interpolate(starts[:, None] + u[None, :] * (ends - starts)[:, None])


# (id(lane), segment_length, segment_points) -> (lane, pieces (S, P, 2), static (S, 3)); the
# adapters hand the same Lane objects to every scene of a map, so a lane is cut once
_PIECES: dict[tuple[int, float, int], tuple[Lane, FloatArray, FloatArray]] = {}
_PIECES_MAX = 20_000


def _lane_pieces(lane: Lane, cfg: FeatureConfig) -> tuple[FloatArray, FloatArray]:
    """A lane's pieces ``(S, P, 2)`` (scene frame) and their static features ``(S, 3)``
    (width / POS_SCALE, speed limit / SPEED_SCALE or 0, whether one is signed), cached per
    Lane object (frozen: its arrays are read-only)."""
    key = (id(lane), cfg.segment_length, cfg.segment_points)
    hit = _PIECES.get(key)
    if hit is not None and hit[0] is lane:
        return hit[1], hit[2]
    pts = _lane_segments(lane.centerline, cfg.segment_length, cfg.segment_points)
    width = float(np.median(np.linalg.norm(lane.left - lane.right, axis=1)))
    limit = lane.speed_limit
    row = [
        width / POS_SCALE,
        limit / SPEED_SCALE if math.isfinite(limit) else 0.0,
        1.0 if math.isfinite(limit) else 0.0,
    ]
    static = np.tile(np.array(row), (pts.shape[0], 1))
    if len(_PIECES) >= _PIECES_MAX:
        _PIECES.clear()
    _PIECES[key] = (lane, pts, static)
    return pts, static


def encode_scene(scene: Scene, cfg: FeatureConfig) -> dict[str, NDArray[Any]]:
    """The scene's tokens (module docstring) as float32 arrays: ``ego (E,)``,
    ``agents (max_agents, A)``, ``agents_mask (max_agents,)``, ``map (max_map, M)``,
    ``map_mask (max_map,)``."""
    ego = scene.ego
    o = ego.state[:2]
    yaw = float(ego.state[2])
    ego_feat = np.zeros(cfg.ego_dim)
    ego_feat[0] = ego.state[3] / SPEED_SCALE
    ego_feat[1] = (ego.accel if ego.accel is not None else 0.0) / SPEED_SCALE
    ego_feat[2] = 1.0 if ego.accel is not None else 0.0
    ego_feat[3] = ego.steer
    past, good = _past_positions(ego.history, ego.history_valid, scene.dt, o, cfg.history_s)
    n_h = len(cfg.history_s)
    ego_feat[4 : 4 + 2 * n_h] = (to_frame(past, o, yaw) * good[:, None]).ravel() / POS_SCALE
    ego_feat[4 + 2 * n_h :] = good

    agents = np.zeros((cfg.max_agents, cfg.agent_dim))
    a_mask = np.zeros(cfg.max_agents, dtype=bool)
    ag = scene.agents
    if ag.n:
        xy = to_frame(ag.boxes[:, :2], o, yaw)
        dist = np.linalg.norm(xy, axis=1)
        order = np.argsort(dist, kind="stable")
        order = order[dist[order] <= cfg.radius][: cfg.max_agents]
        n = order.shape[0]
        rel_yaw = wrap_angle(ag.boxes[order, 2] - yaw)
        v = ag.velocity[order]
        agents[:n, 0:2] = xy[order] / POS_SCALE
        agents[:n, 2] = np.cos(rel_yaw)
        agents[:n, 3] = np.sin(rel_yaw)
        agents[:n, 4] = v * np.cos(rel_yaw) / SPEED_SCALE
        agents[:n, 5] = v * np.sin(rel_yaw) / SPEED_SCALE
        agents[:n, 6] = ag.boxes[order, 3] / POS_SCALE
        agents[:n, 7] = ag.boxes[order, 4] / POS_SCALE
        kinds = np.clip(ag.kinds[order], 0, N_KINDS - 1)
        agents[np.arange(n), 8 + kinds] = 1.0
        # the agent's position AGENT_PAST_S ago (its history's last row is now)
        for r, i in enumerate(order):
            hist, ok = ag.history[i], ag.history_valid[i]
            if hist.shape[0] < 2:
                continue
            p, g = _past_positions(hist[:-1], ok[:-1], scene.dt, hist[-1, :2], (AGENT_PAST_S,))
            if g[0] and ok[-1]:
                agents[r, 8 + N_KINDS : 10 + N_KINDS] = to_frame(p[0], o, yaw) / POS_SCALE
                agents[r, 10 + N_KINDS] = 1.0
        a_mask[:n] = True

    map_feat = np.zeros((cfg.max_map, cfg.map_dim))
    m_mask = np.zeros(cfg.max_map, dtype=bool)
    if scene.lanes:
        pieces = [_lane_pieces(lane, cfg) for lane in scene.lanes]
        pts = np.concatenate([p[0] for p in pieces])  # (S, P, 2) every lane's pieces
        static = np.concatenate([p[1] for p in pieces])  # (S, 3) width, limit, has limit
        route = set(scene.route)
        stops = {sl.lane_id for sl in scene.stop_lines if sl.active}
        flags = np.array(
            [(lane.id in route, lane.id in stops) for lane in scene.lanes], dtype=np.float64
        )
        flags = np.repeat(flags, [p[0].shape[0] for p in pieces], axis=0)  # (S, 2)
        local = to_frame(pts, o, yaw)
        d = np.sqrt(np.min(np.sum(local * local, axis=-1), axis=1))
        order = np.argsort(d, kind="stable")
        order = order[d[order] <= cfg.radius][: cfg.max_map]
        n = order.shape[0]
        map_feat[:n, : 2 * cfg.segment_points] = (
            local[order].reshape(n, 2 * cfg.segment_points) / POS_SCALE
        )
        map_feat[:n, 2 * cfg.segment_points : 2 * cfg.segment_points + 3] = static[order]
        map_feat[:n, 2 * cfg.segment_points + 3 :] = flags[order]
        m_mask[:n] = True
    return {
        "ego": ego_feat.astype(np.float32),
        "agents": agents.astype(np.float32),
        "agents_mask": a_mask,
        "map": map_feat.astype(np.float32),
        "map_mask": m_mask,
    }


def empty_scene(cfg: FeatureConfig) -> dict[str, NDArray[Any]]:
    """The arrays of :func:`encode_scene` for a batch of one scene with nothing in it (no
    history, agents or lanes), e.g. for a model's warm-up call."""
    return {
        "ego": np.zeros((1, cfg.ego_dim), dtype=np.float32),
        "agents": np.zeros((1, cfg.max_agents, cfg.agent_dim), dtype=np.float32),
        "agents_mask": np.zeros((1, cfg.max_agents), dtype=bool),
        "map": np.zeros((1, cfg.max_map, cfg.map_dim), dtype=np.float32),
        "map_mask": np.zeros((1, cfg.max_map), dtype=bool),
    }


def mirror_signs(cfg: FeatureConfig) -> dict[str, FloatArray]:
    """Per-feature factors (+1 / -1) that mirror an encoded scene about the ego's x axis
    (left and right swapped: every lateral position, heading sine, lateral velocity and the
    steering angle change sign), for ``ego``, ``agents``, ``map`` and ``target`` (``(2,)``):
    the training's augmentation (:mod:`learning.train`)."""
    n_h = len(cfg.history_s)
    ego = np.ones(cfg.ego_dim)
    ego[3] = -1.0  # steering angle
    ego[5 : 4 + 2 * n_h : 2] = -1.0  # past y
    agents = np.ones(cfg.agent_dim)
    agents[[1, 3, 5, 9 + N_KINDS]] = -1.0  # y, sin(yaw), v_y, past y
    map_ = np.ones(cfg.map_dim)
    map_[1 : 2 * cfg.segment_points : 2] = -1.0  # points' y
    return {"ego": ego, "agents": agents, "map": map_, "target": np.array([1.0, -1.0])}


def future_targets(
    truth: FloatArray, dt_file: float, horizon: int, dt: float
) -> tuple[FloatArray, FloatArray]:
    """Recorded future centre positions in the ego frame at the planner's steps.

    Args:
        truth: ``(F+1, >=3)`` recorded centre states at ``dt_file`` [s], row 0 = now.
        dt_file: [s] the recording's step.
        horizon: T, the planner's number of steps.
        dt: [s] the planner's step.

    Returns:
        ``(T, 2)`` [m] positions at ``dt, 2 dt, .., T dt`` (linear between recorded steps),
        and ``(T,)`` their times [s].

    Raises:
        ValueError: the recording is shorter than ``T dt``.
    """
    from hybrid_planner.runners.openloop import at_times

    truth = np.asarray(truth, dtype=np.float64)
    t_end = (truth.shape[0] - 1) * dt_file
    times = np.arange(1, horizon + 1, dtype=np.float64) * dt
    if times[-1] > t_end + 1e-9:
        raise ValueError(
            f"the recording covers {t_end:.2f} s, the planner's horizon is {times[-1]:.2f} s"
        )
    xy = at_times(truth, dt_file, np.minimum(times, t_end))[:, :2]
    return to_frame(xy, truth[0, :2], float(truth[0, 2])), times
