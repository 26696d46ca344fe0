"""Lane look-ups over a scene's lanes: nearest lane, paths along successors, road corridor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from hybrid_planner.geometry import FloatArray, Polyline, check_spacing
from hybrid_planner.types import Lane, Scene, StateIdx, ValidationError, wrap_angle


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
        ``lane_start`` shifts with it).

        Always at least one segment: a window beyond the path's end gives its last segment, one
        before its start its first. ``lane_ids`` is kept whole, including lanes the window cut
        away (``lane_start`` of those lies outside ``[0, length]``); use :meth:`lanes_until`
        with the crop's arc lengths to ask which lanes it reaches.

        Raises:
            ValidationError: ``s_from`` or ``s_to`` not finite, or ``s_from > s_to``.
        """
        if not (np.isfinite(s_from) and np.isfinite(s_to)) or s_from > s_to:
            raise ValidationError(
                f"crop: needs finite s_from <= s_to, got s_from={s_from}, s_to={s_to}"
            )
        s = self.line.s
        i0 = min(max(0, int(np.searchsorted(s, s_from)) - 1), len(s) - 2)
        i1 = min(len(s), int(np.searchsorted(s, s_to)) + 2)
        if i0 == 0 and i1 == len(s):
            return self
        i1 = min(max(i1, i0 + 2), len(s))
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


MAP_END_EXTENSION = 400.0  # [m] straight continuation of a path whose last lane has no successor
# (longer than any horizon drives: 60 m/s for 6 s; with 150 m the ego braked at 45 m/s near a
# map's end, its candidates running past the path's end scored off-road)
EXTEND_MIN_SEGMENT = 1e-3  # [m] the extension's direction is that of the last segment longer
# than this: a repeated last point or sub-mm survey jitter at a lane's end must not set it (SinD's
# lanelets end in segments as short as 3.5 mm, so a longer threshold would move their extensions)
TOUCH_GAP = 1e-6  # [m] a successor starting this close to its predecessor's end starts there
# (its first point is dropped, as Polyline.from_points drops consecutive duplicates)
JOIN_GAP = 1.0  # [m] consecutive lanes whose end and start are farther apart get a smooth join
JOIN_TRIM = 1.2  # [-] at such a join both lanes are cut back by this x the gap ...
JOIN_TRIM_MAX_FRACTION = 0.4  # [-] ... but by at most this fraction of their length
JOIN_SPACING = 0.5  # [m] point spacing of a join's connecting curve
OPPOSITE_HEADING = 0.5 * np.pi  # [rad] a neighbour whose heading differs by more than this
# where the two centrelines come closest runs the other way (the highway-env adapter's threshold)
GAP_SAMPLES = 64  # [-] most points of a lane compared with its neighbour for that check


class LaneGraph:
    """Static look-ups over a tuple of lanes; build once per map and reuse.

    Every consumer of lane changes (:meth:`route_corridor`, the road edges of :meth:`path`,
    the LANE_CHANGE_* corridor in ``hybrid_planner.feedback``, the proposer's neighbour-lane
    paths) reads ``left_neighbor`` / ``right_neighbor`` from :attr:`lanes`, so they must be
    same-direction lanes as :class:`~hybrid_planner.types.Lane` documents: the constructor
    raises :class:`~hybrid_planner.types.ValidationError` for a neighbour that runs the other
    way (see :func:`neighbour_heading_gap`). A neighbour id that is not among the lanes (a map
    cropped around the ego) is allowed and ignored.
    """

    def __init__(self, lanes: tuple[Lane, ...], ds: float = 1.0) -> None:
        """Build the look-ups.

        Args:
            lanes: the map's lanes; ids must be unique.
            ds: [m] point spacing of :meth:`path`'s centreline (finite, > 0).

        Raises:
            ValidationError: a duplicate lane id, a bad ``ds``, a centreline that is not a
                polyline of finite points, or a neighbour that runs the other way.
        """
        seen_ids: set[int] = set()
        for lane in lanes:
            if lane.id in seen_ids:
                raise ValidationError(
                    f"lanes: duplicate lane id {lane.id}; lane ids must be unique"
                )
            seen_ids.add(lane.id)
        check_spacing("LaneGraph: ds", ds)
        self.lanes = {lane.id: lane for lane in lanes}
        self.ds = ds
        pts, owner = [], []
        self._lines: dict[int, Polyline] = {}
        for lane in lanes:
            try:
                line = Polyline.from_points(lane.centerline)
            except ValueError as exc:
                raise ValidationError(f"lane {lane.id}: centerline: {exc}") from None
            self._lines[lane.id] = line
            dense = line.resample(min(ds, max(line.length / 2.0, 0.1)))
            pts.append(dense.xy)
            owner.append(np.full(dense.xy.shape[0], lane.id))
        self._check_neighbour_directions(lanes)
        # smooth joins to successors that start off this lane's end (see path()): an ego driving
        # along one is still on this lane for nearest_lane, not on whatever lane is closest
        self._connectors: dict[int, list[Polyline]] = {}
        for lane in lanes:
            for succ in lane.successors:
                if succ not in self._lines:
                    continue
                gap = float(np.linalg.norm(self._lines[succ].xy[0] - self._lines[lane.id].xy[-1]))
                if gap > JOIN_GAP:
                    conn = Polyline.from_points(self._join(lane.id, succ, gap)[2])
                    self._connectors.setdefault(lane.id, []).append(conn)
                    dense = conn.resample(min(ds, max(conn.length / 2.0, 0.1)))
                    pts.append(dense.xy)
                    owner.append(np.full(dense.xy.shape[0], lane.id))
        self._owner = np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64)
        self._tree = cKDTree(np.concatenate(pts)) if pts else None
        self._path_cache: dict[tuple[int, ...], LanePath] = {}

    def _check_neighbour_directions(self, lanes: tuple[Lane, ...]) -> None:
        """Raise for a left/right neighbour that runs opposite to its lane.

        Refused rather than dropped: the slow pathway reads the neighbours from the Scene
        itself, so a graph that quietly dropped one would plan lane changes the slow pathway
        does not know about (and the other way round); a Scene naming an oncoming lane as a
        neighbour breaks ``Lane``'s contract, which the adapters keep (CommonRoad's
        ``adj_*_same_direction``, highway-env's heading check).
        """
        for lane in lanes:
            for attr in ("left_neighbor", "right_neighbor"):
                nb = getattr(lane, attr)
                if nb is None or nb not in self._lines or nb == lane.id:
                    continue
                gap = neighbour_heading_gap(self._lines[lane.id], self._lines[nb])
                if gap > OPPOSITE_HEADING:
                    raise ValidationError(
                        f"lane {lane.id}: {attr} {nb} runs the opposite way (headings differ by "
                        f"{np.rad2deg(gap):.0f} deg where the centrelines come closest); "
                        f"neighbours must be same-direction lanes: set {attr} to None"
                    )

    def centreline(self, lane_id: int) -> Polyline:
        """The lane's centreline as a polyline."""
        self._check_ids("centreline", (lane_id,))
        return self._lines[lane_id]

    def _check_ids(self, where: str, lane_ids: tuple[int, ...]) -> None:
        """Raise :class:`ValidationError` naming the first of ``lane_ids`` not in the graph."""
        for lid in lane_ids:
            if lid not in self.lanes:
                raise ValidationError(f"{where}: unknown lane id {lid}")

    def ego_lane(self, scene: Scene) -> int | None:
        """The lane the ego is on: :meth:`nearest_lane` at its position and yaw, route first.

        The one answer to "which lane is the ego on" for the proposer, the lane-change
        feedback and its completion (``hybrid_planner.feedback``).
        """
        ego = scene.ego.state
        return self.nearest_lane(ego[:2], float(ego[StateIdx.YAW]), prefer=set(scene.route))

    def nearest_lane(
        self,
        xy: FloatArray,
        yaw: float | None = None,
        max_dist: float = 10.0,
        prefer: frozenset[int] | set[int] = frozenset(),
    ) -> int | None:
        """Id of the lane whose centreline is nearest to ``xy`` and points along ``yaw``.

        A lane's smooth joins to successors that start off its end (:meth:`path`) count as part
        of it. Lanes whose heading differs from ``yaw`` by more than 60 degrees are skipped;
        lanes in ``prefer`` (the route) win ties within 1 m. Returns None when no lane is within
        ``max_dist`` [m].

        Raises:
            ValidationError: ``xy`` is not a finite ``(2,)`` point or ``yaw`` is not finite.
        """
        xy = np.asarray(xy, dtype=np.float64)
        if xy.shape != (2,) or not np.isfinite(xy).all():
            raise ValidationError(f"nearest_lane: xy must be a finite (2,) point, got {xy!r}")
        if yaw is not None and not np.isfinite(yaw):
            raise ValidationError(f"nearest_lane: yaw must be finite or None, got {yaw}")
        if self._tree is None:
            return None
        # every lane with a sample within max_dist + half the sample spacing: all those whose
        # centreline (or join) comes within max_dist, however many samples of other lanes lie
        # nearer (a fixed number of nearest samples missed lanes where many overlap), taken
        # in the order of their nearest sample (which decides ties, as before)
        idx = np.asarray(self._tree.query_ball_point(xy, max_dist + 0.5 * self.ds), dtype=int)
        if idx.size == 0:
            return None
        dist = np.linalg.norm(self._tree.data[idx] - xy, axis=1)
        order = np.lexsort((idx, dist))
        owners = self._owner[idx[order]]
        _, first = np.unique(owners, return_index=True)
        best: tuple[float, int] | None = None
        for lid in owners[np.sort(first)].tolist():
            lane_cost: float | None = None
            for line in (self._lines[lid], *self._connectors.get(lid, ())):
                s, lat = line.project(np.asarray(xy, dtype=np.float64)[None])
                cost = abs(float(lat[0]))
                if cost > max_dist:
                    continue
                if yaw is not None:
                    dyaw = abs(wrap_angle(float(line.heading(s)[0]) - yaw))
                    if dyaw > np.pi / 3:
                        continue
                    cost += 2.0 * dyaw
                # beyond a lane's ends project() clamps to the end point, so |lat| is already
                # the distance from that end point: no separate term for being past an end
                lane_cost = cost if lane_cost is None else min(lane_cost, cost)
            if lane_cost is None:
                continue
            if lid not in prefer:
                lane_cost += 1.0
            if best is None or lane_cost < best[0]:
                best = (lane_cost, lid)
        return None if best is None else best[1]

    def lane_sequence(
        self, start: int, min_length: float, route: tuple[int, ...] = ()
    ) -> tuple[int, ...]:
        """Lanes from ``start`` along successors until ``min_length`` [m] is covered.

        At a fork the successor on ``route`` is taken, else the first listed. A lane is not
        visited twice: on a ring road the sequence stops after one lap, possibly short of
        ``min_length``, and :meth:`path` does not extend it (its last lane has successors).

        Raises:
            ValidationError: ``start`` is not a lane of the graph.
        """
        self._check_ids("lane_sequence", (start,))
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
        """The reference path along ``lane_ids`` (cached), with road edges and speed limits.

        Consecutive lanes whose end and start are more than ``JOIN_GAP`` apart (highway-env's
        roundabout entries and exits start 5-8 m off the ring's lane ends) are joined by a
        smooth curve instead of a straight jump, see :meth:`_joined_points`.
        """
        cached = self._path_cache.get(lane_ids)
        if cached is not None:
            return cached
        if not lane_ids:
            raise ValidationError("path: lane_ids is empty")
        self._check_ids("path", lane_ids)
        gaps = [
            float(np.linalg.norm(self._lines[b].xy[0] - self._lines[a].xy[-1]))
            for a, b in zip(lane_ids[:-1], lane_ids[1:], strict=True)
        ]
        if any(g > JOIN_GAP for g in gaps):
            raw_pts, lim_parts, start_idx = self._joined_points(lane_ids, gaps)
            limits = list(lim_parts)
        else:
            pts, limits, starts_l = [], [], []
            total = 0.0
            for n, lid in enumerate(lane_ids):
                c = self.lanes[lid].centerline
                # a successor starting where its predecessor ends starts there; one up to
                # JOIN_GAP off keeps its first point (a short straight step, not a diagonal
                # across the successor's first segment)
                step = 0.0 if n == 0 else gaps[n - 1]
                if n > 0 and step <= TOUCH_GAP:
                    c, step = c[1:], 0.0
                pts.append(c)
                limits.append(np.full(c.shape[0], self.lanes[lid].speed_limit))
                starts_l.append(total + step)
                total += step + self._lines[lid].length
            raw_pts = np.concatenate(pts)
            start_idx = None
        # where the map ends (a scenario's edge, not a wall) the path continues straight so that
        # candidates and their scoring do not treat the map's end as an obstacle
        extend = self._ends_map(lane_ids[-1])
        direction = _end_direction(raw_pts)
        if extend:
            raw_pts = _extend(raw_pts, direction)
            limits.append(limits[-1][-1:])
        raw = Polyline.from_points(raw_pts)
        line = raw.resample(self.ds)
        # speed limit: that of the first raw vertex at or after each point, i.e. of the lane
        # whose segment the point lies on (a point exactly on a junction vertex: the earlier lane)
        lim_raw = np.concatenate(limits)
        raw_s = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(raw_pts, axis=0), axis=1))))
        j = np.clip(np.searchsorted(raw_s, line.s), 0, len(lim_raw) - 1)
        left, right = self._edges(lane_ids, line, direction if extend else None)
        starts = np.array(starts_l) if start_idx is None else raw_s[start_idx]
        lp = LanePath(lane_ids, line, left, right, lim_raw[j], starts)
        self._path_cache[lane_ids] = lp
        return lp

    def _joined_points(
        self, lane_ids: tuple[int, ...], gaps: list[float]
    ) -> tuple[FloatArray, list[FloatArray], np.ndarray]:
        """Centreline points of ``lane_ids`` with every join wider than ``JOIN_GAP`` smoothed.

        At such a join both lanes are cut back by ``JOIN_TRIM`` x the gap (at most
        ``JOIN_TRIM_MAX_FRACTION`` of each lane's length) and the cut ends are connected by a
        cubic Hermite curve that matches both headings, so the path has no kink (a straight
        jump turns by up to ~50 degrees within a few metres and the curve speed profile would
        brake for it). A lane after such a join begins at the connector's middle.

        Returns:
            Points ``(P, 2)`` [m], speed limits per piece (concatenating to ``(P,)`` [m/s]) and
            ``(len(lane_ids),)`` index of the point where each lane begins.
        """
        n = len(lane_ids)
        cut_start = [0.0] * n
        cut_end = [0.0] * n
        joins: dict[int, FloatArray] = {}
        for i, g in enumerate(gaps):
            if g > JOIN_GAP:
                cut_end[i], cut_start[i + 1], joins[i + 1] = self._join(
                    lane_ids[i], lane_ids[i + 1], g
                )
        pts: list[FloatArray] = []
        limits: list[FloatArray] = []
        start_idx = np.zeros(n, dtype=np.int64)
        count = 0
        for i, lid in enumerate(lane_ids):
            line = self._lines[lid]
            limit = self.lanes[lid].speed_limit
            s0, s1 = cut_start[i], line.length - cut_end[i]
            inner = line.s[(line.s > s0 + 1e-6) & (line.s < s1 - 1e-6)]
            c = line.interpolate(np.concatenate(([s0], inner, [s1])))
            if i in joins:
                conn = joins[i][1:-1]
                pts.append(conn)
                lim = min(limit, self.lanes[lane_ids[i - 1]].speed_limit)
                limits.append(np.full(conn.shape[0], lim))
                start_idx[i] = count + conn.shape[0] // 2
                count += conn.shape[0]
            elif i > 0 and gaps[i - 1] <= TOUCH_GAP:
                c = c[1:]  # starts where the previous lane ended
                start_idx[i] = count - 1
            elif i > 0:
                start_idx[i] = count  # up to JOIN_GAP off: keeps its first point
            pts.append(c)
            limits.append(np.full(c.shape[0], limit))
            count += c.shape[0]
        return np.concatenate(pts), limits, start_idx

    def _join(self, a: int, b: int, gap: float) -> tuple[float, float, FloatArray]:
        """How lane ``a`` joins its successor ``b`` whose start is ``gap`` [m] off ``a``'s end:
        ``a``'s cut at its end [m], ``b``'s cut at its start [m] and the connecting curve's
        points ``(N, 2)`` [m] (both cut points included)."""
        la, lb = self._lines[a], self._lines[b]
        cut_a = min(JOIN_TRIM * gap, JOIN_TRIM_MAX_FRACTION * la.length)
        cut_b = min(JOIN_TRIM * gap, JOIN_TRIM_MAX_FRACTION * lb.length)
        p0 = la.interpolate(np.array(la.length - cut_a))
        p1 = lb.interpolate(np.array(cut_b))
        h0 = float(la.heading(np.array(la.length - cut_a)))
        h1 = float(lb.heading(np.array(cut_b)))
        conn = np.concatenate((p0[None], _hermite(p0, h0, p1, h1), p1[None]))
        return cut_a, cut_b, conn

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

    def _ends_map(self, lane_id: int) -> bool:
        """True when ``lane_id`` has no successor in the graph (the map ends there)."""
        return not any(s in self.lanes for s in self.lanes[lane_id].successors)

    def _edges(
        self, lane_ids: tuple[int, ...], line: Polyline, extend: FloatArray | None
    ) -> tuple[FloatArray, FloatArray]:
        """Lateral offsets of the outermost same-direction boundaries along ``line``; with
        ``extend`` (the unit direction ``(2,)`` of the path's map-end extension) both boundaries
        continue parallel to it."""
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
        try:
            return _offsets(
                line, np.concatenate(left_pts), np.concatenate(right_pts), extend, extend
            )
        except ValueError as exc:
            raise ValueError(f"lanes {list(lane_ids)}: road edges: {exc}") from None

    def lane_offsets(
        self, line: Polyline, left_lanes: tuple[int, ...], right_lanes: tuple[int, ...]
    ) -> tuple[FloatArray, FloatArray]:
        """Offsets ``(P,)`` [m] along ``line`` of the left boundary of ``left_lanes`` (>= 0.5)
        and the right boundary of ``right_lanes`` (<= -0.5): a corridor over chosen lanes.

        Each side is extended on its own where its last lane ends the map, parallel to that
        lane's centreline extension (as :meth:`path` extends it).

        Raises:
            ValidationError: ``left_lanes`` or ``right_lanes`` empty or naming unknown lanes.
        """
        if not left_lanes or not right_lanes:
            raise ValidationError(
                f"lane_offsets: left_lanes and right_lanes must be non-empty, got "
                f"{left_lanes}, {right_lanes}"
            )
        self._check_ids("lane_offsets", (*left_lanes, *right_lanes))
        ext = [
            _end_direction(self.lanes[lanes[-1]].centerline) if self._ends_map(lanes[-1]) else None
            for lanes in (left_lanes, right_lanes)
        ]
        left = np.concatenate([self.lanes[i].left for i in left_lanes])
        right = np.concatenate([self.lanes[i].right for i in right_lanes])
        return _offsets(line, left, right, ext[0], ext[1])


def neighbour_heading_gap(lane: Polyline, neighbour: Polyline) -> float:
    """Heading difference [rad] in [0, pi] of two centrelines where they come closest.

    ``lane`` is sampled about every 1 m (at most ``GAP_SAMPLES`` points, coarser on long
    lanes); at the sample and the ``neighbour`` segment that lie closest together the two
    tangent headings are compared. Above ``OPPOSITE_HEADING`` (pi/2) the neighbour runs the
    other way.
    """
    n = int(min(GAP_SAMPLES, max(2, np.ceil(lane.length) + 1)))
    s = np.linspace(0.0, lane.length, n)
    p = lane.interpolate(s)  # (n, 2)
    # brute-force point-to-segment distances (n, M-1): no KD-tree to build for a one-off check
    a, d = neighbour.xy[:-1], np.diff(neighbour.xy, axis=0)
    r = p[:, None, :] - a[None]
    u = np.clip(np.sum(r * d, axis=2) / np.maximum(np.sum(d * d, axis=1), 1e-12), 0.0, 1.0)
    dist2 = np.sum((r - u[..., None] * d) ** 2, axis=2)
    i, j = np.unravel_index(int(np.argmin(dist2)), dist2.shape)
    h_lane = float(lane.heading(s[i : i + 1])[0])
    h_nb = float(np.arctan2(d[j, 1], d[j, 0]))
    return abs(float(wrap_angle(h_nb - h_lane)))


def _offsets(
    line: Polyline,
    left_b: FloatArray,
    right_b: FloatArray,
    extend_left: FloatArray | None,
    extend_right: FloatArray | None,
) -> tuple[FloatArray, FloatArray]:
    """Distances from ``line``'s points to two boundary polylines, as signed offsets.

    A boundary with an ``extend_*`` direction ``(2,)`` continues straight along it past its
    end: the centreline's extension direction, so that beyond the map's end the boundary runs
    parallel to the extended centreline and the offsets stay those at the map's end (a
    boundary extended along its own last segment would cross or leave the centreline where
    the lane narrows or widens there).

    The distances are taken as magnitudes: where a path point lies outside a boundary (a
    smooth join cutting across the straight step between two lanes' boundaries) the offset is
    that point's distance to the boundary, not negative. Keeping the sign would floor the
    corridor to 0.5 m at highway-env's roundabout joins, so the magnitude is kept on purpose.
    """
    if extend_left is not None:
        left_b = _extend(left_b, extend_left)
    if extend_right is not None:
        right_b = _extend(right_b, extend_right)
    # exact distance to the boundary polylines; a small floor keeps the corridor non-empty
    _, dl = Polyline.from_points(left_b).project(line.xy)
    _, dr = Polyline.from_points(right_b).project(line.xy)
    return np.maximum(np.abs(dl), 0.5), -np.maximum(np.abs(dr), 0.5)


def _hermite(p0: FloatArray, h0: float, p1: FloatArray, h1: float) -> FloatArray:
    """Interior points ``(N, 2)`` [m] of a cubic Hermite curve from ``p0`` at heading ``h0`` to
    ``p1`` at heading ``h1`` [rad] (tangent length = chord length); the ends are excluded."""
    chord = float(np.linalg.norm(p1 - p0))
    m0 = chord * np.array([np.cos(h0), np.sin(h0)])
    m1 = chord * np.array([np.cos(h1), np.sin(h1)])
    n = max(3, int(np.ceil(chord / JOIN_SPACING)) + 1)
    t = np.linspace(0.0, 1.0, n)[1:-1, None]
    t2, t3 = t * t, t * t * t
    return (
        (2 * t3 - 3 * t2 + 1) * p0
        + (t3 - 2 * t2 + t) * m0
        + (-2 * t3 + 3 * t2) * p1
        + (t3 - t2) * m1
    )


def _end_direction(points: FloatArray) -> FloatArray:
    """Unit direction ``(2,)`` of the last segment of ``points (P, 2)`` longer than
    ``EXTEND_MIN_SEGMENT`` (repeated points and sub-mm jitter at the end are skipped); the
    overall chord when there is none."""
    seg_len = np.linalg.norm(np.diff(points, axis=0), axis=1)
    long_enough = np.nonzero(seg_len > EXTEND_MIN_SEGMENT)[0]
    if long_enough.size:
        k = int(long_enough[-1])
        d = points[k + 1] - points[k]
    else:
        d = points[-1] - points[0]
    return d / max(float(np.linalg.norm(d)), 1e-9)


def _extend(points: FloatArray, direction: FloatArray) -> FloatArray:
    """Append one point ``MAP_END_EXTENSION`` [m] on from the last point along the unit
    ``direction (2,)``."""
    return np.concatenate((points, points[-1:] + MAP_END_EXTENSION * direction[None]))
