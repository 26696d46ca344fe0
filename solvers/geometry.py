"""Small vectorised geometry helpers: polyline projection, oriented boxes."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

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


@numba.njit(cache=True, inline="always")
def np_max(a: float, b: float) -> float:
    """``np.maximum`` of two floats in compiled code (NaN wins; of two equal zeros the first),
    for kernels that must give numpy's bits."""
    return a if (a >= b or a != a) else b


@numba.njit(cache=True, inline="always")
def np_min(a: float, b: float) -> float:
    """``np.minimum`` of two floats in compiled code (NaN wins; of two equal zeros the first)."""
    return a if (a <= b or a != a) else b


def kernel_array(x: Any) -> FloatArray:
    """``x`` as the compiled kernels take it: a C-contiguous, writeable float64 array (a view
    where ``x`` is one, else a copy). numba compiles one machine-code version per argument
    type, and a read-only or strided array is another type: passed as it is, it would compile
    a new version (seconds) inside a planning cycle."""
    a = np.ascontiguousarray(x, dtype=np.float64)
    return a if a.flags.writeable else a.copy()


_BLOCK = 8  # [-] consecutive segments per bounding box of the nearest-segment search


@dataclass(frozen=True, slots=True)
class PolylineFrame:
    """Segment data of a polyline ``(P, 2)`` that every projection onto it needs.

    Attributes:
        seg_len: ``(P-1,)`` segment lengths [m].
        tangent: ``(P-1, 2)`` unit segment tangents.
        cum: ``(P,)`` arc length [m] at the vertices (0 at the first).
        block_lo: ``(B, 2)`` lower corners [m] of the bounding boxes of the segments
            ``b _BLOCK .. (b + 1) _BLOCK - 1`` (B = ceil((P-1) / _BLOCK)).
        block_hi: ``(B, 2)`` their upper corners [m].
    """

    seg_len: FloatArray
    tangent: FloatArray
    cum: FloatArray
    block_lo: FloatArray
    block_hi: FloatArray


def polyline_frame(ref_xy: FloatArray, validate: bool = True) -> PolylineFrame:
    """:class:`PolylineFrame` of ``ref_xy (P, 2)`` (computed once by constraints that project
    onto the same polyline many times). ``validate``: check the polyline first
    (:func:`check_polyline`: ValueError for fewer than 2 points, non-finite points or a
    zero-length segment); False for one the caller has checked (or moved rigidly)."""
    if validate:
        ref_xy = check_polyline(ref_xy, "ref_xy")
    return PolylineFrame(*_frame_kernel(kernel_array(ref_xy), _BLOCK))


@numba.njit(cache=True)
def _frame_kernel(
    ref_xy: FloatArray, block: int
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The arrays of :class:`PolylineFrame` (compiled): segment lengths ``sqrt(dx^2 + dy^2)``,
    unit tangents, the cumulated arc length in order, and per block of ``block`` segments the
    bounding box of its vertices (its first ``block`` start points and the end point of its
    last segment). The operations of the numpy formulation it replaced (``np.linalg.norm``'s
    sum of squares, ``cumsum``, ``minimum.reduceat`` + ``clip``), so its bits."""
    n_seg = ref_xy.shape[0] - 1
    seg_len = np.empty(n_seg)
    tangent = np.empty((n_seg, 2))
    cum = np.empty(n_seg + 1)
    cum[0] = 0.0
    for i in range(n_seg):
        dx = ref_xy[i + 1, 0] - ref_xy[i, 0]
        dy = ref_xy[i + 1, 1] - ref_xy[i, 1]
        seg_len[i] = math.sqrt(dx * dx + dy * dy)
        tangent[i, 0] = dx / seg_len[i]
        tangent[i, 1] = dy / seg_len[i]
        cum[i + 1] = seg_len[i] if i == 0 else cum[i] + seg_len[i]
    n_blk = (n_seg + block - 1) // block
    lo = np.empty((n_blk, 2))
    hi = np.empty((n_blk, 2))
    for b in range(n_blk):
        first, last = b * block, min((b + 1) * block, n_seg)  # vertices first .. last
        for c in range(2):
            v_lo = v_hi = ref_xy[first, c]
            for i in range(first + 1, last + 1):
                v_lo = min(v_lo, ref_xy[i, c])
                v_hi = max(v_hi, ref_xy[i, c])
            lo[b, c], hi[b, c] = v_lo, v_hi
    return seg_len, tangent, cum, lo, hi


def project_to_polyline(
    ref_xy: FloatArray, pts: FloatArray, frame: PolylineFrame | None = None
) -> Projection:
    """Project points ``(..., 2)`` [m] onto the polyline ``ref_xy (P, 2)`` [m].

    The nearest segment (clamped distance; ties to the lower index) is chosen; on the first and
    last segment the foot point may lie on the extension, so arc length and offset stay
    continuous beyond the ends. The result is that of testing every segment
    (:func:`_project_kernel`, compiled, tests only the segments whose block's bounding box is
    near enough to matter). ``frame``: the polyline's :func:`polyline_frame`, when the caller
    keeps it.
    """
    if frame is None:
        ref_xy = check_polyline(ref_xy, "ref_xy")
        fr = polyline_frame(ref_xy, validate=False)
    else:
        fr = frame
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 2:
        raise ValueError(f"pts must have shape (..., 2), got {pts.shape}")
    shape = pts.shape[:-1]
    s, d, tg, nm, foot = project_flat(ref_xy, fr, pts.reshape(-1, 2))
    return Projection(
        s=s.reshape(shape),
        d=d.reshape(shape),
        tangent=tg.reshape(*shape, 2),
        normal=nm.reshape(*shape, 2),
        foot=foot.reshape(*shape, 2),
    )


def project_flat(
    ref_xy: FloatArray, frame: PolylineFrame, flat: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`project_to_polyline` of points ``flat (N, 2)`` onto a checked polyline with its
    frame, as flat arrays: arc length ``(N,)``, offset ``(N,)``, tangent, normal and foot point
    ``(N, 2)`` (no checks, no reshaping: for callers that hold both, e.g. the smoother)."""
    return _project_kernel(
        kernel_array(ref_xy),
        frame.seg_len,
        frame.tangent,
        frame.cum,
        frame.block_lo,
        frame.block_hi,
        kernel_array(flat),
    )


_SEARCH_SLACK = 1e-6  # [m] rounding allowance of the search's bound comparison


@numba.njit(cache=True, inline="always")
def _segment_distance(
    ref: FloatArray, seg_len: FloatArray, tang: FloatArray, j: int, px: float, py: float
) -> tuple[float, float]:
    """Along-segment coordinate ``t`` [m] (unclamped) of the point (px, py) on segment ``j``
    and its squared distance [m^2] to the clamped foot point."""
    rx = px - ref[j, 0]
    ry = py - ref[j, 1]
    t = rx * tang[j, 0]
    t += ry * tang[j, 1]
    t_cl = np_min(np_max(t, 0.0), seg_len[j])  # (np.clip)
    rx -= t_cl * tang[j, 0]
    ry -= t_cl * tang[j, 1]
    return t, rx * rx + ry * ry


@numba.njit(cache=True)
def _project_kernel(
    ref: FloatArray,
    seg_len: FloatArray,
    tang: FloatArray,
    cum: FloatArray,
    block_lo: FloatArray,
    block_hi: FloatArray,
    flat: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`project_to_polyline` of points ``flat (N, 2)`` (compiled: numba): arc length,
    offset, tangent, normal and foot point as flat arrays.

    Per point: the segment of the previous point (trajectories come in order) and then the
    block of ``_BLOCK`` segments with the nearest bounding box give a first distance; every
    other block whose box is nearer than the nearest segment so far (plus a rounding
    allowance) is searched. A
    segment of a farther block cannot be nearer nor tie, so the choice is that of testing
    every segment, ties to the lower index. A point that is not finite tests every segment
    with ``np.argmin``'s rule (the first NaN, else the first minimum).
    """
    n_pts = flat.shape[0]
    n_seg = seg_len.shape[0]
    last = n_seg - 1
    s_out = np.empty(n_pts)
    d_out = np.empty(n_pts)
    tg_out = np.empty((n_pts, 2))
    nm_out = np.empty((n_pts, 2))
    foot_out = np.empty((n_pts, 2))
    n_blk = block_lo.shape[0]
    gap2 = np.empty(n_blk)
    guess = 0
    for p in range(n_pts):
        px, py = flat[p, 0], flat[p, 1]
        if math.isfinite(px) and math.isfinite(py):
            best_t, best_d2 = _segment_distance(ref, seg_len, tang, guess, px, py)
            best_j = guess
            # squared distances to the blocks' boxes; the nearest block is searched first
            near_b = 0
            for b in range(n_blk):
                gx = max(max(block_lo[b, 0] - px, px - block_hi[b, 0]), 0.0)
                gy = max(max(block_lo[b, 1] - py, py - block_hi[b, 1]), 0.0)
                gap2[b] = gx * gx + gy * gy
                if gap2[b] < gap2[near_b]:
                    near_b = b
            for i in range(n_blk + 1):
                b = near_b if i == 0 else i - 1
                if (i > 0 and b == near_b) or gap2[b] > (math.sqrt(best_d2) + _SEARCH_SLACK) ** 2:
                    continue  # (squared: the allowance covers the rounding)
                for j in range(b * _BLOCK, min((b + 1) * _BLOCK, n_seg)):
                    t, d2 = _segment_distance(ref, seg_len, tang, j, px, py)
                    if d2 < best_d2 or (d2 == best_d2 and j < best_j):
                        best_t, best_d2, best_j = t, d2, j
        else:  # np.argmin over every segment: the first NaN, else the first minimum
            best_t, best_d2 = _segment_distance(ref, seg_len, tang, 0, px, py)
            best_j = 0
            for j in range(1, n_seg):
                if best_d2 != best_d2:
                    break
                t, d2 = _segment_distance(ref, seg_len, tang, j, px, py)
                if d2 < best_d2 or d2 != d2:
                    best_t, best_d2, best_j = t, d2, j
        guess = best_j
        j = best_j
        # (np.clip; the first and last segments extend beyond the ends)
        lo = -np.inf if j == 0 else 0.0
        hi = np.inf if j == last else seg_len[j]
        tj = np_min(np_max(best_t, lo), hi)
        tx, ty = tang[j, 0], tang[j, 1]
        fx = ref[j, 0] + tj * tx
        fy = ref[j, 1] + tj * ty
        dd = (px - fx) * -ty
        dd += (py - fy) * tx
        s_out[p] = cum[j] + tj
        d_out[p] = dd
        tg_out[p, 0], tg_out[p, 1] = tx, ty
        nm_out[p, 0], nm_out[p, 1] = -ty, tx
        foot_out[p, 0], foot_out[p, 1] = fx, fy
    return s_out, d_out, tg_out, nm_out, foot_out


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
    """:func:`box_closest_point` from component arrays (point minus box centre ``dx, dy``
    [m], the boxes' yaw cosine and sine, half length and width [m], and the box centres ``bx,
    by``, all broadcast together): distance, normal x, y and foot point x, y, each shaped like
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
