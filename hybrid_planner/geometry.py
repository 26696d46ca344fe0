"""Polylines with arc length: projection, interpolation and resampling (vectorised)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from hybrid_planner.types import ValidationError

FloatArray = NDArray[np.float64]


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
        length."""
        if not self._index:
            seg_len = np.diff(self.s)
            n_sub = np.maximum(1, np.ceil(seg_len / 1.0).astype(np.int64))
            seg = np.repeat(np.arange(len(seg_len)), n_sub)
            starts = np.repeat(np.cumsum(n_sub) - n_sub, n_sub)
            frac = (np.arange(seg.shape[0]) - starts) / n_sub[seg]
            pts = self.xy[seg] + (self.xy[seg + 1] - self.xy[seg]) * frac[:, None]
            pts = np.concatenate((pts, self.xy[-1:]))
            seg = np.concatenate((seg, [len(seg_len) - 1]))
            x, y = self.xy[:-1, 0], self.xy[:-1, 1]
            dx, dy = self.xy[1:, 0] - x, self.xy[1:, 1] - y
            len2 = np.maximum(dx * dx + dy * dy, 1e-12)
            segments = np.stack((x, y, dx, dy, len2, np.sqrt(len2)))
            self._index.extend((cKDTree(pts), seg, segments))
        return self._index[0], self._index[1], self._index[2]

    def project(self, pts: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Arc length and signed lateral offset (left positive) [m] of points ``(..., 2)``.

        The nearest of the segments around the nearest sample point (KD-tree) is used; before
        the start and past the end the projection is clamped to the end points.
        """
        pts = np.asarray(pts, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        tree, seg_of, segments = self._segment_index()
        _, nearest = tree.query(flat)
        n_seg = self.xy.shape[0] - 1
        # (N, 3) candidate segments; x and y kept apart (cheaper than a trailing axis of 2)
        cand = seg_of[nearest][:, None] + np.array([-1, 0, 1])
        cand = np.minimum(np.maximum(cand, 0), n_seg - 1)
        ax, ay, dx, dy, len2 = (row.take(cand) for row in segments[:5])
        px, py = flat[:, 0, None], flat[:, 1, None]
        rx, ry = px - ax, py - ay
        u = np.minimum(np.maximum((rx * dx + ry * dy) / len2, 0.0), 1.0)
        dist2 = (px - (ax + u * dx)) ** 2 + (py - (ay + u * dy)) ** 2
        pick = dist2.argmin(1) + 3 * np.arange(flat.shape[0])
        seg = cand.take(pick)
        s = self.s[seg] + u.take(pick) * segments[5].take(seg)
        cross = dx.take(pick) * ry.take(pick) - dy.take(pick) * rx.take(pick)
        lat = np.where(cross < 0.0, -1.0, 1.0) * np.sqrt(dist2.take(pick))
        return s.reshape(pts.shape[:-1]), lat.reshape(pts.shape[:-1])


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
