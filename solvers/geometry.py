"""Small vectorised geometry helpers: polyline projection, oriented boxes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

FloatArray = NDArray[np.float64]


def wrap_angle(angle: FloatArray) -> FloatArray:
    """Wrap angles [rad] to (-pi, pi]; an angle already there is returned unchanged (bitwise:
    ``pi - mod(pi - a, 2 pi)`` alone moves ~20 % of them by an ulp, so a trajectory's first
    yaw was not exactly its start's)."""
    a = np.asarray(angle)
    out = np.pi - np.mod(np.pi - a, 2.0 * np.pi)
    keep = np.abs(a) < np.pi  # (pi and -pi: the formula gives pi exactly)
    if out.ndim == 0:
        scalar: Any = out.dtype.type  # (as the formula's scalar, np.float64 for a float)
        return scalar(a) if keep else out
    np.copyto(out, a, where=keep)
    return out


@dataclass(frozen=True, slots=True)
class Projection:
    """Projection of points ``(...)`` onto a polyline.

    Attributes:
        s: ``(...)`` arc length [m] of the foot point (extrapolated beyond both ends).
        d: ``(...)`` signed lateral offset [m], positive to the left of the direction of travel.
        tangent: ``(..., 2)`` unit tangent of the segment used.
        normal: ``(..., 2)`` unit left normal of the segment used.
        foot: ``(..., 2)`` foot point [m] (on the extended segment).
    """

    s: FloatArray
    d: FloatArray
    tangent: FloatArray
    normal: FloatArray
    foot: FloatArray


def check_polyline(ref_xy: FloatArray, name: str) -> FloatArray:
    """Validate a ``(P, 2)`` polyline with P >= 2 and no zero-length segments."""
    ref = np.asarray(ref_xy, dtype=np.float64)
    if ref.ndim != 2 or ref.shape[1] != 2 or ref.shape[0] < 2:
        raise ValueError(f"{name} must have shape (P>=2, 2), got {ref.shape}")
    if not np.all(np.isfinite(ref)):
        raise ValueError(f"{name} must be finite")
    if np.any(np.linalg.norm(np.diff(ref, axis=0), axis=1) <= 1e-9):
        raise ValueError(f"{name} has a zero-length segment")
    return ref


@dataclass(frozen=True, slots=True)
class PolylineFrame:
    """Segment data of a polyline ``(P, 2)`` that every projection onto it needs.

    Attributes:
        seg_len: ``(P-1,)`` segment lengths [m].
        tangent: ``(P-1, 2)`` unit segment tangents.
        cum: ``(P,)`` arc length [m] at the vertices (0 at the first).
        mid: ``(P-1, 2)`` segment midpoints [m].
    """

    seg_len: FloatArray
    tangent: FloatArray
    cum: FloatArray
    mid: FloatArray
    _tree: list[Any] = field(default_factory=list, repr=False, compare=False)

    def tree(self) -> Any:
        """KD-tree (``scipy.spatial.cKDTree``) over the segment midpoints, built on first use."""
        if not self._tree:
            self._tree.append(cKDTree(self.mid))
        return self._tree[0]


def polyline_frame(ref_xy: FloatArray, validate: bool = True) -> PolylineFrame:
    """:class:`PolylineFrame` of ``ref_xy (P, 2)`` (computed once by constraints that project
    onto the same polyline many times). ``validate``: check the polyline first
    (:func:`check_polyline`: ValueError for fewer than 2 points, non-finite points or a
    zero-length segment); False for one the caller has checked (or moved rigidly)."""
    if validate:
        ref_xy = check_polyline(ref_xy, "ref_xy")
    seg = np.diff(ref_xy, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    return PolylineFrame(
        seg_len,
        seg / seg_len[:, None],
        np.concatenate(([0.0], np.cumsum(seg_len))),
        ref_xy[:-1] + 0.5 * seg,
    )


def project_to_polyline(
    ref_xy: FloatArray, pts: FloatArray, frame: PolylineFrame | None = None
) -> Projection:
    """Project points ``(..., 2)`` [m] onto the polyline ``ref_xy (P, 2)`` [m].

    The nearest segment (clamped distance; ties to the lower index) is chosen; on the first and
    last segment the foot point may lie on the extension, so arc length and offset stay
    continuous beyond the ends. Only the segments that can be nearest to some point are tested
    (:func:`_segment_window`: an exact prune; on a long polyline that the points span, where
    that prune fails, :func:`_tree_nearest`: a KD-tree search with an exact check). Either way
    the result is that of testing every segment. ``frame``: the polyline's
    :func:`polyline_frame`, when the caller keeps it (it also keeps the KD-tree).
    """
    if frame is None:
        ref_xy = check_polyline(ref_xy, "ref_xy")
        fr = polyline_frame(ref_xy, validate=False)
    else:
        fr = frame
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 2:
        raise ValueError(f"pts must have shape (..., 2), got {pts.shape}")
    seg_len, tang, cum = fr.seg_len, fr.tangent, fr.cum
    flat = pts.reshape(-1, 2)
    n_idx = np.arange(flat.shape[0])
    win, pre = _segment_window(ref_xy, seg_len, tang, flat)
    if pre is None and win.size >= _TREE_MIN_SEGMENTS and np.all(np.isfinite(flat)):
        # a long polyline that the points span: the segments near each point's nearest
        # midpoint (KD-tree), checked exactly (:func:`_tree_nearest`)
        tj, j = _tree_nearest(ref_xy, fr, flat)
    elif pre is None:
        t, d2 = _segment_distances(ref_xy[win], seg_len[win], tang[win], flat)
        j_win = np.argmin(d2, axis=1)
        tj, j = t[n_idx, j_win], win[j_win]
    else:
        # the window's distances that the prune computed already (``near``, with each point's
        # nearest of them) and the rest; the nearest over both, ties to the lower segment
        # index (as one argmin over the sorted window)
        near, t_near, j1, d_best = pre
        tj, j = t_near[n_idx, j1], near[j1]
        rest = np.ones(seg_len.shape[0], dtype=bool)
        rest[near] = False
        extra = win[rest[win]]
        if extra.size:
            t2, d2 = _segment_distances(ref_xy[extra], seg_len[extra], tang[extra], flat)
            j2 = np.argmin(d2, axis=1)
            d2_best, k2 = d2[n_idx, j2], extra[j2]
            other = (d2_best < d_best) | ((d2_best == d_best) & (k2 < j))
            tj = np.where(other, t2[n_idx, j2], tj)
            j = np.where(other, k2, j)
    last = seg_len.shape[0] - 1
    lo = np.where(j == 0, -np.inf, 0.0)
    hi = np.where(j == last, np.inf, seg_len[j])
    tj = np.clip(tj, lo, hi)
    tg = tang[j]
    # (components: reductions over a last axis of length 2 are slow)
    tx, ty = tg[:, 0], tg[:, 1]
    nm = np.empty_like(tg)
    np.negative(ty, out=nm[:, 0])
    nm[:, 1] = tx
    foot = ref_xy[j] + tj[:, None] * tg
    d = (flat[:, 0] - foot[:, 0]) * nm[:, 0]
    d += (flat[:, 1] - foot[:, 1]) * nm[:, 1]
    shape = pts.shape[:-1]
    return Projection(
        s=(cum[j] + tj).reshape(shape),
        d=d.reshape(shape),
        tangent=tg.reshape(*shape, 2),
        normal=nm.reshape(*shape, 2),
        foot=foot.reshape(*shape, 2),
    )


def _segment_distances(
    start: FloatArray, seg_len: FloatArray, tang: FloatArray, flat: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Along-segment coordinate ``t (N, S)`` [m] (unclamped) and squared distance ``(N, S)``
    [m^2] to the clamped foot point of points ``flat (N, 2)`` against segments given by their
    start points ``(S, 2)``, lengths ``(S,)`` and unit tangents ``(S, 2)``, the same for every
    point, or ``(N, S, 2)``, ``(N, S)``, ``(N, S, 2)``: S segments per point."""
    if start.ndim == 2:  # (the same segments for every point)
        start, seg_len, tang = start[None], seg_len[None], tang[None]
    # (N, S) components kept apart: cheaper than (N, S, 2) arrays and einsum
    rx = flat[:, 0, None] - start[..., 0]
    ry = flat[:, 1, None] - start[..., 1]
    t = rx * tang[..., 0]
    t += ry * tang[..., 1]
    t_cl = np.clip(t, 0.0, seg_len)
    rx -= t_cl * tang[..., 0]
    ry -= t_cl * tang[..., 1]
    rx *= rx
    ry *= ry
    rx += ry
    return t, rx


_WINDOW_MIN_SEGMENTS = 24  # below this many segments every one is tested
_WINDOW_SLACK = 1e-6  # [m] rounding allowance of the prune's bound comparison
_TREE_MIN_SEGMENTS = 48  # from this many segments a failed prune uses the KD-tree search
_TREE_KNN = 8  # the segments of this many nearest midpoints are tested first
_TREE_WINDOWS = (2, 8)  # segments tested either side of the one with the nearest midpoint
_TREE_SLACK = 1e-6  # [m] rounding allowance of the KD-tree search's ball
_TREE_SURE = 1e-9  # [m] a window segment within the ball by less than this counts as unsure


def _tree_nearest(
    ref_xy: FloatArray, fr: PolylineFrame, flat: FloatArray
) -> tuple[FloatArray, NDArray[np.int64]]:
    """Nearest segment ``j (N,)`` of finite points ``flat (N, 2)`` and their ``t`` along it,
    as testing every segment gives them (ties to the lower index), in ~O(N log P).

    A segment j can only be as near as the nearest ``d`` among tested ones if ``|p - mid_j| -
    len_j / 2 <= d``, i.e. if its midpoint lies in the ball of radius ``r = d + max len / 2``
    (plus a rounding allowance). First the segments of each point's ``_TREE_KNN`` nearest
    midpoints (KD-tree) are tested: where the farthest of those midpoints lies outside the
    ball, their nearest is the nearest (on the planner's corridors, resampled at 1 m, that
    decides nearly every point in one query). For the other points, the segments W of a
    window of ``2 w + 1`` around the nearest midpoint are tested: where the ball holds no
    midpoint but those of W that are surely inside it (counted by the KD-tree,
    ``query_ball_point(..., return_length=True)``), W's nearest is the nearest. The other
    points try the next, wider window of ``_TREE_WINDOWS``, then every segment.
    """
    seg_len, tang, mid = fr.seg_len, fr.tangent, fr.mid
    n_seg = seg_len.shape[0]
    half_max = 0.5 * float(seg_len.max())
    tree = fr.tree()
    j = np.empty(flat.shape[0], dtype=np.int64)
    tj = np.empty(flat.shape[0])
    # first the segments of each point's _TREE_KNN nearest midpoints (sorted, so that ties go
    # to the lower index): every other segment's midpoint is at least as far as the farthest
    # of them, so where that is farther than d + max len / 2 their nearest is the nearest
    n_nn = min(_TREE_KNN, n_seg)
    d_nn, cand = tree.query(flat, k=n_nn)
    cand = np.sort(cand, axis=1)
    t, d2 = _segment_distances(ref_xy[cand], seg_len[cand], tang[cand], flat)
    k = np.argmin(d2, axis=1)
    n_idx = np.arange(flat.shape[0])
    ok = np.sqrt(d2[n_idx, k]) + half_max + _TREE_SLACK < d_nn[:, -1]
    if n_nn == n_seg:
        ok[:] = True
    j[ok], tj[ok] = cand[ok, k[ok]], t[ok, k[ok]]
    todo = np.flatnonzero(~ok)
    if todo.size == 0:
        return tj, j
    j0 = np.empty(flat.shape[0], dtype=np.int64)  # nearest midpoint (rows ``todo`` only)
    j0[todo] = tree.query(flat[todo])[1]
    for w in _TREE_WINDOWS:
        n_win = min(2 * w + 1, n_seg)
        cand = np.clip(j0[todo] - w, 0, n_seg - n_win)[:, None] + np.arange(n_win)  # sorted
        pts = flat[todo]
        t, d2 = _segment_distances(ref_xy[cand], seg_len[cand], tang[cand], pts)
        k = np.argmin(d2, axis=1)
        n_idx = np.arange(todo.size)
        radius = np.sqrt(d2[n_idx, k]) + half_max + _TREE_SLACK
        to_mid = np.hypot(pts[:, 0, None] - mid[cand, 0], pts[:, 1, None] - mid[cand, 1])
        sure = np.count_nonzero(to_mid <= radius[:, None] - _TREE_SURE, axis=1)
        ok = tree.query_ball_point(pts, radius, return_length=True) == sure
        done = todo[ok]
        j[done], tj[done] = cand[n_idx[ok], k[ok]], t[n_idx[ok], k[ok]]
        todo = todo[~ok]
        if todo.size == 0:
            return tj, j
    t_all, d2_all = _segment_distances(ref_xy[:-1], seg_len, tang, flat[todo])
    j_all = np.argmin(d2_all, axis=1)
    j[todo], tj[todo] = j_all, t_all[np.arange(todo.size), j_all]
    return tj, j


def _segment_window(
    ref_xy: FloatArray, seg_len: FloatArray, tang: FloatArray, flat: FloatArray
) -> tuple[
    NDArray[np.int64],
    tuple[NDArray[np.int64], FloatArray, NDArray[np.int64], FloatArray] | None,
]:
    """Indices (sorted) of the segments that can be the nearest one of some point of ``flat``,
    and the distances the prune computed on the way (None when it computed none): the
    segments ``near``, the points' ``t`` to them as :func:`_segment_distances` gives it, and
    each point's nearest of them (index into ``near``, first on ties) with its squared
    distance.

    Exact prune: with B the bounding box of the points, the distance from any point to segment
    j is at least LB_j, the distance between B and the segment's bounding box; and every point
    is at most UB from the polyline, UB being the largest distance of a point to the segments
    that overlap B (or, when none does, to the one nearest B). A segment with LB_j > UB can
    never be a point's nearest, nor tie with it. Short polylines, points that are not finite,
    or points whose box overlaps most segments test every segment.
    """
    n_seg = seg_len.shape[0]
    every = np.arange(n_seg)
    if n_seg < _WINDOW_MIN_SEGMENTS or flat.shape[0] == 0:
        return every, None
    px, py = flat[:, 0], flat[:, 1]
    q_lo = np.array((px.min(), py.min()))
    q_hi = np.array((px.max(), py.max()))
    if not (np.all(np.isfinite(q_lo)) and np.all(np.isfinite(q_hi))):  # (NaN / inf points)
        return every, None
    s_lo = np.minimum(ref_xy[:-1], ref_xy[1:])
    s_hi = np.maximum(ref_xy[:-1], ref_xy[1:])
    gap = np.maximum(np.maximum(s_lo - q_hi, q_lo - s_hi), 0.0)  # (P-1, 2)
    lower = np.hypot(gap[:, 0], gap[:, 1])
    near = np.flatnonzero(lower == 0.0)
    if 2 * near.size > n_seg:  # the points span most of the polyline: a prune would not pay
        return every, None
    if near.size == 0:
        near = np.array([int(np.argmin(lower))])
    t, d2 = _segment_distances(ref_xy[near], seg_len[near], tang[near], flat)
    j1 = np.argmin(d2, axis=1)
    d_best = d2[np.arange(flat.shape[0]), j1]
    upper = float(np.sqrt(d_best.max()))
    win = np.flatnonzero(lower <= upper + _WINDOW_SLACK)
    return win, (near, t, j1, d_best)


def interp_along(
    ref_xy: FloatArray, values: FloatArray, s: FloatArray, frame: PolylineFrame | None = None
) -> FloatArray:
    """Linear interpolation of per-vertex ``values (P,)`` at arc lengths ``s (...)``
    (``frame``: the polyline's :func:`polyline_frame`, when the caller keeps it)."""
    cum = polyline_frame(ref_xy).cum if frame is None else frame.cum
    return np.interp(s, cum, values)


def _box_frame(
    dx: FloatArray, dy: FloatArray, c: FloatArray, s: FloatArray, hl: FloatArray, hw: FloatArray
) -> tuple[FloatArray, ...]:
    """Point offsets ``dx, dy`` from box centres in the boxes' frames (yaw cos ``c``, sin ``s``,
    half length ``hl``, half width ``hw``): local x, y, the clamped (closest outside) point
    qx, qy, the offset ex, ey from it and its length (0 inside)."""
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    qx = np.minimum(np.maximum(lx, -hl), hl)
    qy = np.minimum(np.maximum(ly, -hw), hw)
    ex, ey = lx - qx, ly - qy
    return lx, ly, qx, qy, ex, ey, np.hypot(ex, ey)


def offset_box_distance(
    dx: FloatArray, dy: FloatArray, c: FloatArray, s: FloatArray, hl: FloatArray, hw: FloatArray
) -> FloatArray:
    """The signed distance of :func:`box_closest_point` (the same arithmetic, so the same
    values) from component arrays: point minus box centre ``dx, dy`` [m], the boxes' yaw
    cosine and sine, half length and half width [m], all broadcast together. For callers
    that rank many pairs and need directions for a few: laid out with the long axis last,
    the components are much faster than ``(..., 2)`` / ``(..., 5)`` arrays with a short
    last broadcast axis."""
    lx, ly, _, _, _, _, out_d = _box_frame(dx, dy, c, s, hl, hw)
    inside = out_d <= 0.0
    if not inside.any():
        return out_d
    return np.where(inside, -np.minimum(hl - np.abs(lx), hw - np.abs(ly)), out_d)


def box_closest_point(
    pts: FloatArray,
    boxes: FloatArray,
    cos_sin: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Signed distance from points to oriented boxes and the outward direction.

    Args:
        pts: ``(..., 2)`` [m].
        boxes: ``(..., 5)`` x, y, yaw, length, width (broadcast against ``pts``).
        cos_sin: optional cos and sin of the boxes' yaw, shaped like ``boxes[..., 2]`` (for
            callers that reuse them across calls or gather many pairs from few boxes).

    Returns:
        ``dist (...)`` [m] (negative inside), ``normal (..., 2)`` unit outward direction (from the
        box towards the point; the nearest face normal when inside) and ``foot (..., 2)`` the
        closest point on the box boundary.
    """
    c, s = (np.cos(boxes[..., 2]), np.sin(boxes[..., 2])) if cos_sin is None else cos_sin
    bx, by = boxes[..., 0], boxes[..., 1]
    dist, nx, ny, fx, fy = closest_from_offsets(
        pts[..., 0] - bx, pts[..., 1] - by, c, s, 0.5 * boxes[..., 3], 0.5 * boxes[..., 4], bx, by
    )
    return dist, np.stack((nx, ny), axis=-1), np.stack((fx, fy), axis=-1)


def closest_from_offsets(
    dx: FloatArray,
    dy: FloatArray,
    c: FloatArray,
    s: FloatArray,
    hl: FloatArray,
    hw: FloatArray,
    bx: FloatArray,
    by: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`box_closest_point` from component arrays (as :func:`offset_box_distance`, plus
    the box centres ``bx, by``): distance, normal x, y and foot point x, y, each shaped like
    the broadcast inputs (the same arithmetic, so the same values)."""
    lx, ly, qx, qy, ex, ey, out_d = _box_frame(dx, dy, c, s, hl, hw)
    inside = out_d <= 0.0
    if not inside.any():  # every point outside its box (the common case): no face search
        nlx, nly = ex / out_d, ey / out_d
        dist = out_d
    else:
        # inside: the nearest face
        fx = hl - np.abs(lx)
        fy = hw - np.abs(ly)
        use_x = fx <= fy
        in_d = -np.minimum(fx, fy)
        sx = np.where(lx >= 0.0, 1.0, -1.0)
        sy = np.where(ly >= 0.0, 1.0, -1.0)
        safe = np.where(inside, 1.0, out_d)
        nlx = np.where(inside, np.where(use_x, sx, 0.0), ex / safe)
        nly = np.where(inside, np.where(use_x, 0.0, sy), ey / safe)
        qx = np.where(inside & use_x, sx * hl, qx)
        qy = np.where(inside & ~use_x, sy * hw, qy)
        dist = np.where(inside, in_d, out_d)
    nx, ny = c * nlx - s * nly, s * nlx + c * nly
    return dist, nx, ny, bx + c * qx - s * qy, by + s * qx + c * qy
