"""Lane look-ups over a scene's lanes: nearest lane, paths along successors, road corridor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from hybrid_planner.geometry import FloatArray, Polyline
from hybrid_planner.types import Lane, wrap_angle


@dataclass(frozen=True, slots=True)
class LanePath:
    """A reference path along consecutive lanes.

    Attributes:
        lane_ids: lanes it runs through, in order.
        line: the concatenated centreline, resampled to uniform spacing.
        left: ``(P,)`` [m] lateral offset of the road's left edge (>= 0) at each point.
        right: ``(P,)`` [m] lateral offset of the road's right edge (<= 0) at each point.
        speed_limit: ``(P,)`` [m/s] limit at each point (inf where none).
        lane_start: ``(len(lane_ids),)`` [m] arc length at which each lane begins.
    """

    lane_ids: tuple[int, ...]
    line: Polyline
    left: FloatArray
    right: FloatArray
    speed_limit: FloatArray
    lane_start: FloatArray

    def crop(self, s_from: float, s_to: float) -> LanePath:
        """The part between arc lengths ``s_from`` and ``s_to`` [m] (arc length restarts at 0;
        ``lane_start`` shifts with it)."""
        s = self.line.s
        i0 = max(0, int(np.searchsorted(s, s_from)) - 1)
        i1 = min(len(s), int(np.searchsorted(s, s_to)) + 2)
        if i0 == 0 and i1 == len(s):
            return self
        i1 = max(i1, i0 + 2)
        line = Polyline.from_points(self.line.xy[i0:i1])
        return LanePath(
            self.lane_ids,
            line,
            self.left[i0:i1],
            self.right[i0:i1],
            self.speed_limit[i0:i1],
            self.lane_start - s[i0],
        )

    def lanes_until(self, s: float) -> tuple[int, ...]:
        """The lanes the path runs through up to arc length ``s`` [m]."""
        n = int(np.searchsorted(self.lane_start, s, side="right"))
        return self.lane_ids[: max(n, 1)]


MAP_END_EXTENSION = 150.0  # [m] straight continuation of a path whose last lane has no successor


class LaneGraph:
    """Static look-ups over a tuple of lanes; build once per map and reuse."""

    def __init__(self, lanes: tuple[Lane, ...], ds: float = 1.0) -> None:
        self.lanes = {lane.id: lane for lane in lanes}
        self.ds = ds
        pts, owner = [], []
        self._lines: dict[int, Polyline] = {}
        for lane in lanes:
            line = Polyline.from_points(lane.centerline)
            self._lines[lane.id] = line
            dense = line.resample(min(ds, max(line.length / 2.0, 0.1)))
            pts.append(dense.xy)
            owner.append(np.full(dense.xy.shape[0], lane.id))
        self._owner = np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64)
        self._tree = cKDTree(np.concatenate(pts)) if pts else None
        self._path_cache: dict[tuple[int, ...], LanePath] = {}

    def centreline(self, lane_id: int) -> Polyline:
        """The lane's centreline as a polyline."""
        return self._lines[lane_id]

    def nearest_lane(
        self,
        xy: FloatArray,
        yaw: float | None = None,
        max_dist: float = 10.0,
        prefer: frozenset[int] | set[int] = frozenset(),
    ) -> int | None:
        """Id of the lane whose centreline is nearest to ``xy`` and points along ``yaw``.

        Lanes whose heading differs from ``yaw`` by more than 60 degrees are skipped; lanes in
        ``prefer`` (the route) win ties within 1 m. Returns None when no lane is within
        ``max_dist`` [m].
        """
        if self._tree is None:
            return None
        k = min(32, len(self._owner))
        dist, idx = self._tree.query(np.asarray(xy, dtype=np.float64), k=k)
        dist, idx = np.atleast_1d(dist), np.atleast_1d(idx)
        best: tuple[float, int] | None = None
        seen: set[int] = set()
        for d, i in zip(dist, idx, strict=True):
            if not np.isfinite(d) or d > max_dist:
                break
            lid = int(self._owner[i])
            if lid in seen:
                continue
            seen.add(lid)
            line = self._lines[lid]
            s, lat = line.project(np.asarray(xy, dtype=np.float64)[None])
            cost = abs(float(lat[0]))
            if yaw is not None:
                dyaw = abs(wrap_angle(float(line.heading(s)[0]) - yaw))
                if dyaw > np.pi / 3:
                    continue
                cost += 2.0 * dyaw
            # being beyond a lane's ends counts as distance too
            cost += max(0.0, -float(s[0])) + max(0.0, float(s[0]) - line.length)
            if lid not in prefer:
                cost += 1.0
            if best is None or cost < best[0]:
                best = (cost, lid)
        return None if best is None else best[1]

    def lane_sequence(
        self, start: int, min_length: float, route: tuple[int, ...] = ()
    ) -> tuple[int, ...]:
        """Lanes from ``start`` along successors until ``min_length`` [m] is covered.

        At a fork the successor on ``route`` is taken, else the first listed.
        """
        seq = [start]
        total = self._lines[start].length
        on_route = set(route)
        while total < min_length:
            succ = [s for s in self.lanes[seq[-1]].successors if s in self.lanes and s not in seq]
            if not succ:
                break
            nxt = next((s for s in succ if s in on_route), succ[0])
            seq.append(nxt)
            total += self._lines[nxt].length
        return tuple(seq)

    def path(self, lane_ids: tuple[int, ...]) -> LanePath:
        """The reference path along ``lane_ids`` (cached), with road edges and speed limits."""
        cached = self._path_cache.get(lane_ids)
        if cached is not None:
            return cached
        pts, limits, starts = [], [], []
        total = 0.0
        for n, lid in enumerate(lane_ids):
            c = self.lanes[lid].centerline
            c = c if n == 0 else c[1:]
            pts.append(c)
            limits.append(np.full(c.shape[0], self.lanes[lid].speed_limit))
            starts.append(total)
            total += self._lines[lid].length
        raw_pts = np.concatenate(pts)
        # where the map ends (a scenario's edge, not a wall) the path continues straight so that
        # candidates and their scoring do not treat the map's end as an obstacle
        extend = not any(s in self.lanes for s in self.lanes[lane_ids[-1]].successors)
        if extend:
            raw_pts = _extend(raw_pts)
            limits.append(limits[-1][-1:])
        raw = Polyline.from_points(raw_pts)
        line = raw.resample(self.ds)
        # speed limit: nearest raw vertex
        lim_raw = np.concatenate(limits)
        raw_s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(raw_pts, axis=0), axis=1))))
        j = np.clip(np.searchsorted(raw_s, line.s), 0, len(lim_raw) - 1)
        left, right = self._edges(lane_ids, line, extend)
        lp = LanePath(lane_ids, line, left, right, lim_raw[j], np.array(starts))
        self._path_cache[lane_ids] = lp
        return lp

    def route_corridor(self, route: tuple[int, ...]) -> frozenset[int]:
        """Route lanes and every same-direction lane beside them (reachable by lane changes)."""
        out: set[int] = set()
        for lid in route:
            if lid not in self.lanes:
                continue
            out.add(lid)
            for attr in ("left_neighbor", "right_neighbor"):
                cur = self.lanes[lid]
                for _ in range(8):
                    nb = getattr(cur, attr)
                    if nb is None or nb not in self.lanes or nb in out and nb != lid:
                        break
                    out.add(nb)
                    cur = self.lanes[nb]
        return frozenset(out)

    def leaves_corridor(
        self,
        lane_id: int,
        corridor: frozenset[int],
        route_end: frozenset[int],
        dead_end_leaves: bool = False,
    ) -> bool:
        """True when following ``lane_id``'s successors leaves ``corridor`` before reaching
        ``route_end`` (a lane change towards the route is still needed from it).

        With ``dead_end_leaves`` a lane sequence that ends (map edge) before reaching
        ``route_end`` counts as leaving too: the goal lies on specific lanes.
        """
        cur: int | None = lane_id
        for _ in range(32):
            if cur is None:
                return dead_end_leaves
            if cur in route_end:
                return False
            if cur not in corridor:
                return True
            succ = [s for s in self.lanes[cur].successors if s in self.lanes]
            cur = next((s for s in succ if s in corridor), succ[0] if succ else None)
        return False

    def _edges(
        self, lane_ids: tuple[int, ...], line: Polyline, extend: bool
    ) -> tuple[FloatArray, FloatArray]:
        """Lateral offsets of the outermost same-direction boundaries along ``line``."""
        left_pts, right_pts = [], []
        for lid in lane_ids:
            lane = self.lanes[lid]
            lft, rgt = lane, lane
            guard = 0
            while lft.left_neighbor is not None and lft.left_neighbor in self.lanes and guard < 8:
                lft = self.lanes[lft.left_neighbor]
                guard += 1
            guard = 0
            while rgt.right_neighbor is not None and rgt.right_neighbor in self.lanes and guard < 8:
                rgt = self.lanes[rgt.right_neighbor]
                guard += 1
            left_pts.append(lft.left)
            right_pts.append(rgt.right)
        return _offsets(line, np.concatenate(left_pts), np.concatenate(right_pts), extend)

    def lane_offsets(
        self, line: Polyline, left_lanes: tuple[int, ...], right_lanes: tuple[int, ...]
    ) -> tuple[FloatArray, FloatArray]:
        """Offsets ``(P,)`` [m] along ``line`` of the left boundary of ``left_lanes`` (>= 0.5)
        and the right boundary of ``right_lanes`` (<= -0.5): a corridor over chosen lanes."""
        extend = not any(s in self.lanes for s in self.lanes[left_lanes[-1]].successors)
        left = np.concatenate([self.lanes[i].left for i in left_lanes])
        right = np.concatenate([self.lanes[i].right for i in right_lanes])
        return _offsets(line, left, right, extend)


def _offsets(
    line: Polyline, left_b: FloatArray, right_b: FloatArray, extend: bool
) -> tuple[FloatArray, FloatArray]:
    """Distances from ``line``'s points to two boundary polylines, as signed offsets."""
    if extend:
        left_b, right_b = _extend(left_b), _extend(right_b)
    # exact distance to the boundary polylines; a small floor keeps the corridor non-empty
    _, dl = Polyline.from_points(left_b).project(line.xy)
    _, dr = Polyline.from_points(right_b).project(line.xy)
    return np.maximum(np.abs(dl), 0.5), -np.maximum(np.abs(dr), 0.5)


def _extend(points: FloatArray) -> FloatArray:
    """Append one point ``MAP_END_EXTENSION`` [m] straight on along the last segment."""
    d = points[-1] - points[-2]
    d = d / max(float(np.linalg.norm(d)), 1e-9)
    return np.concatenate((points, points[-1:] + MAP_END_EXTENSION * d[None]))
