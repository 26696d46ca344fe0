"""Small geometric queries on a :class:`~hybrid_planner.types.Scene` used by the slow pathway.

Frames: the *scene* frame is the frame the scene is given in; the *ego* frame has its origin at
the ego's geometric centre, x forward, y left (yaw counter-clockwise from the ego heading). A
*path* frame is arc length ``s`` [m] along a polyline and signed lateral offset ``d`` [m], left
positive.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybrid_planner.geometry import to_frame
from hybrid_planner.types import FloatArray, Lane, Scene, StateIdx, wrap_angle


def to_ego_frame(scene: Scene, points: FloatArray) -> FloatArray:
    """Scene-frame points ``(..., 2)`` [m] -> ego frame ``(..., 2)`` [m]."""
    ego = scene.ego.state
    return to_frame(points, ego[: StateIdx.Y + 1], float(ego[StateIdx.YAW]))


def project(polyline: FloatArray, points: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Project points onto a polyline.

    Args:
        polyline: ``(P, 2)`` [m], P >= 2.
        points: ``(N, 2)`` [m].

    Returns:
        ``s (N,)`` [m] arc length of the closest point (may run past the ends by extrapolating the
        first and last segment), ``d (N,)`` [m] signed lateral offset (left positive) and
        ``heading (N,)`` [rad] of the polyline there.
    """
    pl = np.asarray(polyline, dtype=np.float64)
    # repeated consecutive vertices are dropped: a zero-length segment has no heading (it gave
    # heading 0 and no extrapolation at a lane's start)
    pl = pl[np.concatenate(([True], np.any(np.diff(pl, axis=0) != 0.0, axis=1)))]
    if pl.shape[0] < 2:
        raise ValueError("project: the polyline needs at least 2 distinct points")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    seg = pl[1:] - pl[:-1]  # (S, 2)
    seg_len = np.maximum(np.linalg.norm(seg, axis=1), 1e-9)
    cum = np.concatenate([[0.0], np.cumsum(seg_len)])
    rel = pts[:, None, :] - pl[None, :-1, :]  # (N, S, 2)
    tau = np.einsum("nsk,sk->ns", rel, seg) / seg_len**2
    n_seg = seg.shape[0]
    lo = np.zeros(n_seg)
    hi = np.ones(n_seg)
    lo[0] = -np.inf  # extrapolate before the first and after the last point
    hi[-1] = np.inf
    tau_c = np.clip(tau, lo, hi)
    closest = pl[None, :-1, :] + tau_c[..., None] * seg[None]
    dist = np.linalg.norm(pts[:, None, :] - closest, axis=2)
    best = np.argmin(dist, axis=1)
    idx = np.arange(pts.shape[0])
    t = tau_c[idx, best]
    sv = seg[best]
    rv = rel[idx, best]
    s = cum[best] + t * seg_len[best]
    cross = (sv[:, 0] * rv[:, 1] - sv[:, 1] * rv[:, 0]) / seg_len[best]
    heading = np.arctan2(sv[:, 1], sv[:, 0])
    return s, cross, heading


def lane_half_width(lane: Lane) -> float:
    """Mean half width [m] of a lane from its boundaries."""
    return float(0.5 * np.mean(np.linalg.norm(lane.left - lane.right, axis=1)))


def ego_lane(scene: Scene) -> Lane | None:
    """The lane the ego drives in: closest centreline with a heading within 90 deg.

    Route lanes are preferred when the ego lies inside them. Returns None when no lane is within
    a lane width of the ego or the scene has no lanes.
    """
    if not scene.lanes:
        return None
    pos = scene.ego.state[None, : StateIdx.Y + 1]
    yaw = float(scene.ego.state[StateIdx.YAW])
    best: tuple[float, Lane] | None = None
    for lane in scene.lanes:
        s, d, heading = project(lane.centerline, pos)
        length = float(np.sum(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1)))
        if abs(float(wrap_angle(heading[0] - yaw))) > np.pi / 2:
            continue
        hw = lane_half_width(lane)
        outside_ends = max(0.0, -float(s[0]), float(s[0]) - length)
        cost = abs(float(d[0])) + 2.0 * outside_ends
        if cost > 2.0 * hw:
            continue
        if lane.id in scene.route and abs(float(d[0])) <= hw and outside_ends == 0.0:
            cost -= 100.0  # inside a route lane: that is the one
        if best is None or cost < best[0]:
            best = (cost, lane)
    return None if best is None else best[1]


@dataclass(frozen=True, slots=True)
class Path:
    """The ego's path ahead: its lane followed by successors along the route.

    Attributes:
        lane_ids: lanes the path runs through, the ego's lane first.
        polyline: ``(P, 2)`` [m] concatenated centrelines in the scene frame.
        s_ego: [m] arc length of the ego's projection onto ``polyline``.
        half_width: [m] half width of the ego's lane.
        speed_limit: [m/s] lowest limit of the scene and the ego's lane (inf = none).
    """

    lane_ids: tuple[int, ...]
    polyline: FloatArray
    s_ego: float
    half_width: float
    speed_limit: float


def path_ahead(scene: Scene, length: float = 120.0) -> Path | None:
    """The path from the ego's lane over at least ``length`` [m] ahead (fewer if the map ends).

    Successors are taken in route order where the route names them, else the first successor.
    Returns None when the ego is on no lane.
    """
    lane = ego_lane(scene)
    if lane is None:
        return None
    ids = [lane.id]
    pts = [lane.centerline]
    s_ego = float(project(lane.centerline, scene.ego.state[None, :2])[0][0])
    total = float(np.sum(np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1)))
    known = {ln.id: ln for ln in scene.lanes}
    cur = lane
    while total - s_ego < length:
        nxt = [i for i in cur.successors if i in known and i not in ids]
        if not nxt:
            break
        on_route = [i for i in nxt if i in scene.route]
        cur = known[on_route[0] if on_route else nxt[0]]
        ids.append(cur.id)
        c = cur.centerline
        if np.linalg.norm(c[0] - pts[-1][-1]) < 1e-6:
            c = c[1:]
        if c.shape[0] == 0:
            continue
        total += float(np.linalg.norm(c[0] - pts[-1][-1]))
        total += float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))
        pts.append(c)
    limit = min(scene.speed_limit, lane.speed_limit)
    return Path(
        lane_ids=tuple(ids),
        polyline=np.concatenate(pts, axis=0),
        s_ego=s_ego,
        half_width=lane_half_width(lane),
        speed_limit=float(limit),
    )
