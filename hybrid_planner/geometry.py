"""Polylines with arc length: projection, interpolation and resampling (vectorised)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from hybrid_planner.types import ValidationError

FloatArray = NDArray[np.float64]

_PROJECT_BOUND = 8.0  # [m] distance bound of project's KD-tree query (farther: a second one)
_PROJECT_UNBOUNDED_N = 64  # no bound for this many query points or fewer
_WINDOW = np.array([-1, 0, 1])  # project's segments around the nearest sample


@dataclass(frozen=True, slots=True)
class Polyline:
    """A 2-D polyline ``xy (P, 2)`` [m] with cumulative arc length ``s (P,)`` [m]."""

    xy: FloatArray
    s: FloatArray
    _index: list[Any] = field(default_factory=list, repr=False, compare=False)

    @staticmethod
    def from_points(xy: FloatArray) -> Polyline:
        """Build from finite points, dropping consecutive duplicates (within 1e-6 m; needs >= 2
        distinct points).

        Raises:
            ValidationError: not ``(P, 2)``, a NaN / inf coordinate, or fewer than 2 distinct
                points.
        """
        pts = np.asarray(xy, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2:
            raise ValidationError(f"polyline: expected (P, 2) points, got {pts.shape}")
        bad = ~np.isfinite(pts).all(axis=1)
        if bad.any():
            raise ValidationError(
                f"polyline: points must be finite, point {int(np.argmax(bad))} is "
                f"{pts[int(np.argmax(bad))].tolist()}"
            )
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        keep = np.concatenate(([True], seg > 1e-6))
        pts = pts[keep]
        if pts.shape[0] < 2:
            raise ValidationError("polyline: needs at least 2 distinct points")
        s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
        return Polyline(pts, s)

    @property
    def length(self) -> float:
        """Total arc length [m]."""
        return float(self.s[-1])

    def resample(self, ds: float) -> Polyline:
        """Uniformly spaced copy with spacing close to ``ds`` [m] (finite, > 0)."""
        check_spacing("resample: ds", ds)
        n = max(2, int(np.ceil(self.length / ds)) + 1)
        return Polyline.from_points(self.interpolate(np.linspace(0.0, self.length, n)))

    def interpolate(self, s: FloatArray) -> FloatArray:
        """Points ``(..., 2)`` at arc lengths ``s (...)``; linear extrapolation past the ends."""
        s = np.asarray(s, dtype=np.float64)
        idx = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        s0 = self.s[idx]
        seg = self.xy[idx + 1] - self.xy[idx]
        seg_len = self.s[idx + 1] - s0
        frac = (s - s0) / seg_len
        return self.xy[idx] + seg * frac[..., None]

    def heading(self, s: FloatArray) -> FloatArray:
        """Tangent heading [rad] at arc lengths ``s``."""
        s = np.asarray(s, dtype=np.float64)
        idx = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        d = self.xy[idx + 1] - self.xy[idx]
        return np.arctan2(d[..., 1], d[..., 0])

    def _segment_index(self) -> tuple[Any, NDArray[np.int64], FloatArray]:
        """KD-tree over points sampled every <= 1 m, the segment each sample lies on, and the
        segments as rows ``(6, P-1)``: start x, start y, dx, dy, squared length (>= 1e-12),
        length.

        Also cached, for :meth:`project` (``self._index[3:6]``): whether each sample is a vertex
        (the first sample of a segment other than the first: it ends a piece of the segment
        before as well), ``2 * segment - vertex`` of each sample plus a padding 0 for the
        KD-tree's "no neighbour" index, and a quarter of the squared length of the longest
        piece between consecutive samples [m^2]."""
        if not self._index:
            seg_len = np.diff(self.s)
            n_sub = np.maximum(1, np.ceil(seg_len / 1.0).astype(np.int64))
            seg = np.repeat(np.arange(len(seg_len)), n_sub)
            starts = np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
            frac = (np.arange(seg.shape[0]) - starts) / n_sub[seg]
            pts = self.xy[seg] + (self.xy[seg + 1] - self.xy[seg]) * frac[:, None]
            pts = np.concatenate((pts, self.xy[-1:]))
            vertex = np.concatenate((np.arange(seg.shape[0]) == starts, [False]))
            vertex[0] = False
            seg = np.concatenate((seg, [len(seg_len) - 1]))
            code = np.concatenate((2 * seg - vertex, [0]))
            quarter_h2 = float(np.max(seg_len / n_sub)) ** 2 / 4.0
            x, y = self.xy[:-1, 0], self.xy[:-1, 1]
            dx, dy = self.xy[1:, 0] - x, self.xy[1:, 1] - y
            len2 = np.maximum(dx * dx + dy * dy, 1e-12)
            segments = np.stack((x, y, dx, dy, len2, np.sqrt(len2)))
            self._index.extend((cKDTree(pts), seg, segments, vertex, code, quarter_h2))
        return self._index[0], self._index[1], self._index[2]

    def project(self, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Arc length and signed lateral offset (left positive) [m] of points ``(..., 2)``.

        Guaranteed: the projection is onto a nearest point of the whole polyline (exactly, up to
        floating-point rounding), also where the polyline comes back close to itself (a hairpin,
        a loop, a U-shaped lane); before the start and past the end it is clamped to the end
        points. The lateral offset is the distance to that point, negative where the query
        point is to the right of the chosen segment.

        Ties between equally near segments: one of the three segments around the nearest KD-tree
        sample wins if it is nearest (the lowest index of them; the nearest sample on a tie of
        samples is the one ``cKDTree.query(k=1)`` returns), so that wherever those three hold a
        nearest point the result is bitwise what a search of just those three gives; otherwise
        the lowest-index nearest segment.

        How: those three segments give a distance ``d``. A segment nearer than ``d`` has a
        sample (an end of one of its pieces, all ``<= h <= 1 m`` long) within
        ``sqrt(d**2 + h**2 / 4)``. The same KD-tree query (3 nearest samples) shows whether any
        sample within that radius lies on another segment; only for such points (and where the
        query cannot tell) all samples within the radius are fetched (``query_ball_point``) and
        the segments they lie on are tested. Near a line that does not come back on itself
        that is next to no point, and the cost is about that of the three-segment search.
        """
        pts = np.asarray(pts, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        tree, seg_of, segments = self._segment_index()
        code, quarter_h2 = self._index[4], self._index[5]
        # a distance bound speeds up the query of points near the line; for few points a second
        # query (for those farther than the bound) costs more than no bound
        bound = _PROJECT_BOUND if flat.shape[0] > _PROJECT_UNBOUNDED_N else np.inf
        dist, near = tree.query(flat, k=3, distance_upper_bound=bound)
        nearest = near[:, 0]
        # samples not returned are farther than this
        seen: float | FloatArray = bound * (1.0 - 1e-9)
        # not one nearest sample, or none within the bound (inf <= inf)
        tie = dist[:, 1] <= dist[:, 0] * (1.0 + 1e-9)
        any_tie = tie.nonzero()[0].size > 0
        if any_tie:
            far = np.flatnonzero(np.isinf(dist[:, 0]))
            if far.size:
                dist[far], near[far] = tree.query(flat[far], k=3)
                seen = np.full(flat.shape[0], seen)
                seen[far] = np.inf
                tie = dist[:, 1] <= dist[:, 0] * (1.0 + 1e-9)
            nearest = near[:, 0].copy()
            nearest[tie] = tree.query(flat[tie])[1]
        n_seg = self.xy.shape[0] - 1
        # (N, 3) candidate segments; x and y kept apart (cheaper than a trailing axis of 2)
        centre = seg_of[nearest]
        cand = centre[:, None] + _WINDOW
        cand = np.minimum(np.maximum(cand, 0), n_seg - 1)
        ax, ay, dx, dy, len2 = segments[:5].take(cand, axis=1)
        px, py = flat[:, 0, None], flat[:, 1, None]
        rx, ry = px - ax, py - ay
        u = np.minimum(np.maximum((rx * dx + ry * dy) / len2, 0.0), 1.0)
        dist2 = (px - (ax + u * dx)) ** 2 + (py - (ay + u * dy)) ** 2
        pick = dist2.argmin(1) + np.arange(0, 3 * flat.shape[0], 3)
        seg = cand.take(pick)
        u_best, d2_best = u.take(pick), dist2.take(pick)
        cross = dx.take(pick) * ry.take(pick) - dy.take(pick) * rx.take(pick)
        # settled: the 3rd nearest sample is outside the radius and the 2nd outside it or on the
        # three segments (|2 * segment - vertex - 2 * centre| <= 2); the 1st is the nearest
        radius = np.sqrt(d2_best + quarter_h2) + 1e-6
        last = dist[:, 2] if bound == np.inf else np.minimum(dist[:, 2], seen)
        redo = (last < radius) | (
            (dist[:, 1] < radius) & (np.abs(code.take(near[:, 1]) - 2 * centre) > 2)
        )
        if any_tie:
            redo |= tie
        rows = redo.nonzero()[0]
        if rows.size:
            seg, u_best, d2_best, cross = self._project_near(
                flat, rows, radius[rows], (seg, u_best, d2_best, cross)
            )
        s = self.s[seg] + u_best * segments[5].take(seg)
        lat = np.where(cross < 0.0, -1.0, 1.0) * np.sqrt(d2_best)
        return s.reshape(pts.shape[:-1]), lat.reshape(pts.shape[:-1])

    def _project_near(
        self,
        flat: FloatArray,
        rows: NDArray[np.intp],
        radius: FloatArray,
        best: tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray],
    ) -> tuple[NDArray[np.int64], FloatArray, FloatArray, FloatArray]:
        """``best`` (segment, fraction along it, squared distance and cross product of each
        point of ``flat``) with the rows ``rows`` replaced where a segment that a sample within
        ``radius`` lies on is strictly nearer: by the nearest such, the lowest index on a tie."""
        tree, seg_of, segments = self._segment_index()
        vertex = self._index[3]
        hits = tree.query_ball_point(flat[rows], radius)
        counts = np.fromiter(map(len, hits), dtype=np.intp, count=rows.shape[0])
        found = np.concatenate([np.zeros(0, dtype=np.intp), *hits]).astype(np.intp)
        if not found.size:  # (the nearest sample is always within the radius)
            return best
        row = np.repeat(rows, counts)
        # each sample's own segment and, for a vertex, the segment before
        row = np.concatenate((row, row[vertex[found]]))
        cand = np.concatenate((seg_of[found], seg_of[found[vertex[found]]] - 1))
        ax, ay, dx, dy, len2 = (r.take(cand) for r in segments[:5])
        px, py = flat[row, 0], flat[row, 1]
        rx, ry = px - ax, py - ay
        u = np.minimum(np.maximum((rx * dx + ry * dy) / len2, 0.0), 1.0)
        dist2 = (px - (ax + u * dx)) ** 2 + (py - (ay + u * dy)) ** 2
        order = np.lexsort((cand, dist2, row))  # by row, then distance, then segment
        first = order[np.concatenate(([True], row[order][1:] != row[order][:-1]))]
        seg, u_best, d2_best, cross = best[0].copy(), best[1].copy(), best[2].copy(), best[3].copy()
        first = first[dist2[first] < d2_best[row[first]]]
        win = row[first]
        seg[win] = cand[first]
        u_best[win] = u[first]
        d2_best[win] = dist2[first]
        cross[win] = dx[first] * ry[first] - dy[first] * rx[first]
        return seg, u_best, d2_best, cross


def check_spacing(name: str, ds: float) -> None:
    """Raise :class:`ValidationError` unless ``ds`` is a finite number > 0."""
    if not np.isfinite(ds) or ds <= 0.0:
        raise ValidationError(f"{name}: must be finite and > 0, got {ds}")


MITRE_LIMIT = 4.0  # [-] most a vertex of offset_points moves, in multiples of |offset|


def offset_points(line: Polyline, offset: float) -> FloatArray:
    """Points ``(P, 2)`` of ``line`` shifted by ``offset`` [m] to the left (negative: right).

    Each inner vertex moves along the bisector of its two segments' normals, scaled by
    1 / cos(half the turn) so that both shifted segments lie ``|offset|`` from their originals
    (a mitre join; the scale is capped at ``MITRE_LIMIT`` at hairpins). The end points move
    along their segment's normal.
    """
    d = np.diff(line.xy, axis=0)
    d = d / np.linalg.norm(d, axis=1)[:, None]
    n = np.stack((-d[:, 1], d[:, 0]), axis=1)  # (P-1, 2) left normal of each segment
    n_in = np.concatenate((n[:1], n))  # (P, 2) normal of the segment into each vertex
    n_out = np.concatenate((n, n[-1:]))  # ... and out of it
    bis = n_in + n_out
    norm = np.linalg.norm(bis, axis=1)
    # a full reversal has no bisector: move along the incoming normal
    bis = np.where(norm[:, None] > 1e-9, bis / np.maximum(norm, 1e-9)[:, None], n_in)
    cos_half = np.sum(bis * n_in, axis=1)
    scale = 1.0 / np.maximum(cos_half, 1.0 / MITRE_LIMIT)
    return line.xy + offset * scale[:, None] * bis


def to_frame(points: FloatArray, origin: FloatArray, yaw: float) -> FloatArray:
    """Points ``(..., 2)`` [m] -> the frame at ``origin (2,)`` turned by ``yaw`` [rad] (e.g. the
    ego frame: origin at its centre, +x along its heading, +y to its left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rel = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)[:2]
    return np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)


def from_frame(points: FloatArray, origin: FloatArray, yaw: float) -> FloatArray:
    """Inverse of :func:`to_frame`."""
    c, s = np.cos(yaw), np.sin(yaw)
    p = np.asarray(points, dtype=np.float64)
    o = np.asarray(origin, dtype=np.float64)
    return np.stack(
        [o[0] + c * p[..., 0] - s * p[..., 1], o[1] + s * p[..., 0] + c * p[..., 1]], -1
    )
