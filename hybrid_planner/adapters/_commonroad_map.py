"""Static map part of the CommonRoad adapter: lanelets -> lanes, speed limits, route, goal.

Everything here depends only on the scenario and the planning problem, never on the time step,
so :class:`hybrid_planner.adapters.commonroad.CommonRoadWorld` computes it once per scenario.
Traffic lights are the exception: their *positions* are static (cached here as stop-line
templates) and only their *states* are read per step.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from commonroad.geometry.shape import Circle, Polygon, Rectangle, Shape, ShapeGroup
from commonroad.planning.goal import GoalRegion as CrGoalRegion
from commonroad.planning.planning_problem import PlanningProblem
from commonroad.scenario.lanelet import Lanelet, LaneletNetwork
from commonroad.scenario.traffic_light import TrafficLightState as CrLightState

from hybrid_planner.types import FloatArray, GoalRegion, Lane, TrafficLightState, wrap_angle

#: Cost [m] added to a route for each lane change (on top of the lanelet lengths travelled).
LANE_CHANGE_COST = 30.0
#: Lanelets whose heading differs from the ego's by more than this [rad] are not start lanelets.
START_HEADING_TOL = math.pi / 3.0
#: Share of a goal polygon's area a lanelet must cover to be a goal lanelet (not just touch it).
GOAL_MIN_OVERLAP = 0.05
#: Tolerance [rad] when matching a lanelet's heading to the goal's orientation interval.
GOAL_HEADING_TOL = 0.35

_LIGHT_MAP = {
    CrLightState.RED: TrafficLightState.RED,
    CrLightState.RED_YELLOW: TrafficLightState.RED_YELLOW,
    CrLightState.YELLOW: TrafficLightState.YELLOW,
    CrLightState.GREEN: TrafficLightState.GREEN,
    CrLightState.INACTIVE: TrafficLightState.INACTIVE,
}
# Most restrictive first: a lanelet governed by several lights obeys the strictest one.
_LIGHT_PRIORITY = (
    TrafficLightState.RED,
    TrafficLightState.RED_YELLOW,
    TrafficLightState.YELLOW,
    TrafficLightState.GREEN,
    TrafficLightState.INACTIVE,
)


# --------------------------------------------------------------------------------------------
# geometry helpers


def _resample(points: FloatArray, n: int) -> FloatArray:
    """Resample a polyline ``(P, 2)`` to ``n`` points equally spaced in normalised arc length."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate(([0.0], np.cumsum(seg)))
    if s[-1] <= 0.0:
        return np.repeat(points[:1], n, axis=0)
    u = np.linspace(0.0, s[-1], n)
    return np.stack((np.interp(u, s, points[:, 0]), np.interp(u, s, points[:, 1])), axis=1)


def lanelet_polylines(lanelet: Lanelet) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centre, left and right polylines of a lanelet with the same number of points.

    CommonRoad lanelets usually have as many left as right vertices; where they do not, both
    bounds are resampled by normalised arc length to the larger count. Points where neither
    the centre nor the bounds move (duplicate vertices in the files) are dropped so that every
    segment has a direction.

    Returns:
        ``(centre, left, right)``, each ``(P, 2)`` [m], P >= 2, in driving direction.
    """
    left = np.asarray(lanelet.left_vertices, dtype=np.float64)
    right = np.asarray(lanelet.right_vertices, dtype=np.float64)
    if left.shape[0] != right.shape[0] or left.shape[0] < 2:
        n = max(left.shape[0], right.shape[0], 2)
        left, right = _resample(left, n), _resample(right, n)
    centre = 0.5 * (left + right)
    step = np.linalg.norm(np.diff(centre, axis=0), axis=1)
    keep = np.concatenate(([True], step > 1e-6))
    if keep.sum() >= 2:
        centre, left, right = centre[keep], left[keep], right[keep]
    return centre, left, right


def shape_polygons(shape: Shape) -> list[FloatArray]:
    """CommonRoad position shape -> polygons ``(P, 2)`` [m] (circles as 32-gons)."""
    if isinstance(shape, ShapeGroup):
        out: list[FloatArray] = []
        for s in shape.shapes:
            out.extend(shape_polygons(s))
        return out
    if isinstance(shape, Rectangle | Polygon):
        verts = np.asarray(shape.vertices, dtype=np.float64)
        if verts.shape[0] > 3 and np.allclose(verts[0], verts[-1]):
            verts = verts[:-1]
        return [verts]
    if isinstance(shape, Circle):
        ang = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
        c = np.asarray(shape.center, dtype=np.float64)
        return [c + shape.radius * np.stack((np.cos(ang), np.sin(ang)), axis=1)]
    raise ValueError(f"unsupported goal shape {type(shape).__name__}")


def _heading_at(centre: FloatArray, xy: FloatArray) -> tuple[float, float]:
    """(distance [m], heading [rad]) of the centreline segment nearest to ``xy``."""
    a, b = centre[:-1], centre[1:]
    d = b - a
    ll = np.maximum(np.einsum("ij,ij->i", d, d), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", xy - a, d) / ll, 0.0, 1.0)
    proj = a + t[:, None] * d
    dist = np.linalg.norm(proj - xy, axis=1)
    i = int(np.argmin(dist))
    return float(dist[i]), float(math.atan2(d[i, 1], d[i, 0]))


def _angle_diff(a: float, b: float) -> float:
    return abs(float(wrap_angle(a - b)))


# --------------------------------------------------------------------------------------------
# speed limits


def _sign_speed_limits(network: LaneletNetwork) -> dict[int, float]:
    """Speed limit [m/s] signed on each lanelet (MAX_SPEED elements of any country).

    CommonRoad stores MAX_SPEED values in m/s whatever the country (format spec 2020a; the
    German highD files carry ``33.33`` for 120 km/h), so no unit conversion happens here. A
    lanelet with no sign of its own inherits the limit of its predecessors (the strictest),
    as a limit holds until it is revoked; lanelets reached by no sign get no entry (= inf).
    """
    own: dict[int, float] = {}
    for ll in network.lanelets:
        limits = []
        for sid in ll.traffic_signs:
            sign = network.find_traffic_sign_by_id(sid)
            if sign is None:
                continue
            for elem in sign.traffic_sign_elements:
                if getattr(elem.traffic_sign_element_id, "name", "") == "MAX_SPEED":
                    try:
                        v = float(elem.additional_values[0])
                    except (IndexError, TypeError, ValueError):
                        continue
                    if v > 0.0 and math.isfinite(v):
                        limits.append(v)
        if limits:
            own[ll.lanelet_id] = min(limits)
    limits_all = dict(own)
    # propagate along successors until nothing changes (bounded by the number of lanelets)
    for _ in range(len(network.lanelets)):
        changed = False
        for ll in network.lanelets:
            if ll.lanelet_id in own:
                continue
            inherited = [limits_all[p] for p in ll.predecessor if p in limits_all]
            if inherited and limits_all.get(ll.lanelet_id) != min(inherited):
                limits_all[ll.lanelet_id] = min(inherited)
                changed = True
        if not changed:
            break
    return limits_all


# --------------------------------------------------------------------------------------------
# lanes


def _same_dir_neighbour(network: LaneletNetwork, adj: int | None, same: bool | None) -> int | None:
    if adj is None or not same or network.find_lanelet_by_id(adj) is None:
        return None
    return int(adj)


def convert_lanes(network: LaneletNetwork) -> dict[int, Lane]:
    """Every lanelet of the network as a :class:`Lane`, keyed by lanelet id."""
    limits = _sign_speed_limits(network)
    ids = {ll.lanelet_id for ll in network.lanelets}
    lanes: dict[int, Lane] = {}
    for ll in network.lanelets:
        centre, left, right = lanelet_polylines(ll)
        lanes[ll.lanelet_id] = Lane(
            id=int(ll.lanelet_id),
            centerline=centre,
            left=left,
            right=right,
            speed_limit=limits.get(ll.lanelet_id, float("inf")),
            successors=tuple(s for s in ll.successor if s in ids),
            predecessors=tuple(p for p in ll.predecessor if p in ids),
            left_neighbor=_same_dir_neighbour(network, ll.adj_left, ll.adj_left_same_direction),
            right_neighbor=_same_dir_neighbour(network, ll.adj_right, ll.adj_right_same_direction),
        )
    return lanes


def lane_polygon(lane: Lane) -> shapely.Polygon:
    """The lane's area as a shapely polygon (left bound forward, right bound backward)."""
    ring = np.concatenate((lane.left, lane.right[::-1]), axis=0)
    poly = shapely.Polygon(ring)
    return poly if poly.is_valid else poly.buffer(0)


@dataclass(frozen=True, slots=True)
class StopLineTemplate:
    """Static part of a stop line; the light's state is filled in per time step.

    Attributes:
        lane_id: lanelet id.
        points: ``(2, 2)`` [m] end points.
        light_ids: ids of the traffic lights that govern it (empty: unsignalled stop line).
    """

    lane_id: int
    points: FloatArray
    light_ids: tuple[int, ...]


def stop_line_templates(network: LaneletNetwork, lanes: dict[int, Lane]) -> list[StopLineTemplate]:
    """Stop lines of the network: explicit ``lanelet.stop_line`` and signalled lanelet ends.

    A lanelet that references traffic lights but has no explicit stop line gets one across its
    end (the last left/right boundary points), where CommonRoad places the light's effect.
    """
    out: list[StopLineTemplate] = []
    for ll in network.lanelets:
        lights = set(ll.traffic_lights)
        sl = ll.stop_line
        if sl is not None:
            if sl.traffic_light_ref:
                lights |= set(sl.traffic_light_ref)
            if sl.start is not None and sl.end is not None:
                pts = np.array([sl.start, sl.end], dtype=np.float64)
            else:
                lane = lanes[ll.lanelet_id]
                pts = np.array([lane.left[-1], lane.right[-1]])
        elif lights:
            lane = lanes[ll.lanelet_id]
            pts = np.array([lane.left[-1], lane.right[-1]])
        else:
            continue
        out.append(StopLineTemplate(int(ll.lanelet_id), pts, tuple(sorted(int(i) for i in lights))))
    return out


def light_state(network: LaneletNetwork, light_ids: Iterable[int], time_step: int) -> Any:
    """Strictest :class:`TrafficLightState` of ``light_ids`` at ``time_step``, or None if none."""
    states = []
    for lid in light_ids:
        light = network.find_traffic_light_by_id(lid)
        if light is None:
            continue
        if not light.active:
            states.append(TrafficLightState.INACTIVE)
            continue
        states.append(
            _LIGHT_MAP.get(light.get_state_at_time_step(time_step), TrafficLightState.INACTIVE)
        )
    if not states:
        return None
    return min(states, key=_LIGHT_PRIORITY.index)


# --------------------------------------------------------------------------------------------
# goal


def _goal_interval(value: Any) -> tuple[float, float] | None:
    if value is None:
        return None
    if hasattr(value, "start") and hasattr(value, "end"):
        return float(value.start), float(value.end)
    v = float(value)
    return v, v


def _union(ivs: list[tuple[float, float] | None]) -> tuple[float, float] | None:
    if not ivs or any(iv is None for iv in ivs):
        return None  # some goal state leaves it unconstrained
    return min(iv[0] for iv in ivs if iv), max(iv[1] for iv in ivs if iv)


def convert_goal(
    goal: CrGoalRegion, network: LaneletNetwork, lanes: dict[int, Lane], dt: float
) -> GoalRegion:
    """CommonRoad goal -> :class:`GoalRegion`.

    The goal's states are alternatives (reaching any one counts); ``GoalRegion`` holds one time,
    velocity and orientation interval, so they become the union (hull) of the states' intervals
    — exact for the usual single-state goals. Position shapes (rectangle, polygon, circle,
    shape group) become polygons; lanelet-based goals (``lanelets_of_goal_position``) become the
    lanelets' polygons. ``lane_ids`` are the goal lanelets of :func:`goal_lanelets`.
    Orientation intervals are kept as given (not wrapped), like CommonRoad's ``AngleInterval``.
    """
    polys: list[FloatArray] = []
    lanelet_goal = goal.lanelets_of_goal_position or {}
    for i, st in enumerate(goal.state_list):
        if i in lanelet_goal:
            for lid in lanelet_goal[i]:
                if lid in lanes:
                    polys.append(np.asarray(lane_polygon(lanes[lid]).exterior.coords)[:-1])
        elif getattr(st, "position", None) is not None:
            polys.extend(shape_polygons(st.position))
    times = [_goal_interval(getattr(st, "time_step", None)) for st in goal.state_list]
    time = _union(times)
    return GoalRegion(
        polygons=tuple(polys),
        time=None if time is None else (time[0] * dt, time[1] * dt),
        velocity=_union([_goal_interval(getattr(st, "velocity", None)) for st in goal.state_list]),
        yaw=_union([_goal_interval(getattr(st, "orientation", None)) for st in goal.state_list]),
        lane_ids=goal_lanelets(network, goal, lanes),
    )


def goal_lanelets(
    network: LaneletNetwork, goal: CrGoalRegion, lanes: dict[int, Lane] | None = None
) -> tuple[int, ...]:
    """Lanelets that lie in the goal: the goal's own lanelet ids, else those its shapes touch.

    A lanelet must cover more than ``GOAL_MIN_OVERLAP`` of a goal polygon's area (neighbours
    that share only an edge with the goal do not count). Where the goal has an orientation
    interval, lanelets whose heading inside the goal does not fit it (within
    ``GOAL_HEADING_TOL``) are dropped too, so the oncoming lane under a goal rectangle at an
    intersection is not a goal lanelet. If the filters leave none, every lanelet the goal
    touches is kept.
    """
    lanes = lanes if lanes is not None else convert_lanes(network)
    out: list[int] = []
    lanelet_goal = goal.lanelets_of_goal_position or {}
    for ids in lanelet_goal.values():
        out.extend(int(i) for i in ids)
    polys = {lid: lane_polygon(lane) for lid, lane in lanes.items()}
    for i, st in enumerate(goal.state_list):
        if i in lanelet_goal or getattr(st, "position", None) is None:
            continue
        orient = _goal_interval(getattr(st, "orientation", None))
        touched: list[int] = []
        overlapping: list[int] = []
        fitting: list[int] = []
        for gp in shape_polygons(st.position):
            g = shapely.Polygon(gp)
            centroid = np.array(g.centroid.coords[0])
            for lid, lp in polys.items():
                if not lp.intersects(g):
                    continue
                touched.append(lid)
                # a lanelet that only touches the goal's edge is not a goal lanelet
                if lp.intersection(g).area <= GOAL_MIN_OVERLAP * max(g.area, 1e-9):
                    continue
                overlapping.append(lid)
                if orient is None:
                    fitting.append(lid)
                    continue
                _, heading = _heading_at(lanes[lid].centerline, centroid)
                mid = 0.5 * (orient[0] + orient[1])
                half = 0.5 * (orient[1] - orient[0]) + GOAL_HEADING_TOL
                if _angle_diff(heading, mid) <= half:
                    fitting.append(lid)
        out.extend(fitting or overlapping or touched)
    return tuple(dict.fromkeys(out))


# --------------------------------------------------------------------------------------------
# route


def start_lanelets(network: LaneletNetwork, xy: FloatArray, yaw: float) -> list[int]:
    """Lanelets the ego at ``xy`` [m] heading ``yaw`` [rad] drives on, best fit first.

    Lanelets containing the position whose heading there is within ``START_HEADING_TOL``;
    else all containing lanelets; else the lanelet with the nearest centreline.
    """
    containing = network.find_lanelet_by_position([np.asarray(xy, dtype=np.float64)])[0]
    scored = []
    for lid in containing:
        ll = network.find_lanelet_by_id(lid)
        centre, _, _ = lanelet_polylines(ll)
        _, heading = _heading_at(centre, np.asarray(xy))
        scored.append((_angle_diff(heading, yaw), int(lid)))
    scored.sort()
    good = [lid for err, lid in scored if err <= START_HEADING_TOL]
    if good:
        return good
    if scored:
        return [lid for _, lid in scored]
    best: list[tuple[float, int]] = []
    for ll in network.lanelets:
        centre, _, _ = lanelet_polylines(ll)
        dist, heading = _heading_at(centre, np.asarray(xy))
        best.append((dist + 5.0 * _angle_diff(heading, yaw), int(ll.lanelet_id)))
    best.sort()
    return [best[0][1]] if best else []


def _length(lane_or_ll: Lanelet) -> float:
    c = np.asarray(lane_or_ll.center_vertices, dtype=np.float64)
    return float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum())


def shortest_route(
    network: LaneletNetwork,
    starts: list[int],
    goals: Iterable[int],
    lane_change_cost: float = LANE_CHANGE_COST,
) -> tuple[int, ...]:
    """Dijkstra over the lanelet graph from any of ``starts`` to any of ``goals``.

    Edges: successor (cost: length [m] of the lanelet being left) and lane change to an
    adjacent same-direction lanelet (cost ``lane_change_cost`` [m]: the stretch is not
    travelled twice, so a change costs only its penalty).

    Returns:
        Lanelet ids from a start to a goal lanelet, or ``()`` when no goal is reachable.
    """
    goal_set = set(int(g) for g in goals)
    if not goal_set or not starts:
        return ()
    lengths = {ll.lanelet_id: _length(ll) for ll in network.lanelets}
    dist: dict[int, float] = {}
    prev: dict[int, int | None] = {}
    heap: list[tuple[float, int]] = []
    for i, s in enumerate(starts):
        # prefer the best-fitting start lanelet when costs tie
        cost = 1e-3 * i
        if s not in dist or cost < dist[s]:
            dist[s] = cost
            prev[s] = None
            heapq.heappush(heap, (cost, s))
    while heap:
        d, lid = heapq.heappop(heap)
        if d > dist.get(lid, math.inf):
            continue
        if lid in goal_set:
            path = [lid]
            p = prev[lid]
            while p is not None:
                path.append(p)
                p = prev[p]
            return tuple(reversed(path))
        ll = network.find_lanelet_by_id(lid)
        edges: list[tuple[int, float]] = [(s, lengths.get(lid, 0.0)) for s in ll.successor]
        if ll.adj_left is not None and ll.adj_left_same_direction:
            edges.append((ll.adj_left, lane_change_cost))
        if ll.adj_right is not None and ll.adj_right_same_direction:
            edges.append((ll.adj_right, lane_change_cost))
        for nxt, w in edges:
            if nxt not in lengths:
                continue
            nd = d + w
            if nd < dist.get(nxt, math.inf):
                dist[nxt] = nd
                prev[nxt] = lid
                heapq.heappush(heap, (nd, nxt))
    return ()


def plan_route(
    lanelet_network: LaneletNetwork,
    initial_state: Any,
    goal: CrGoalRegion,
    lane_change_cost: float = LANE_CHANGE_COST,
) -> tuple[int, ...]:
    """Lanelet route from the initial state to the goal region.

    Args:
        lanelet_network: the scenario's lanelet network.
        initial_state: CommonRoad state with ``position`` (2,) [m] and ``orientation`` [rad]
            (the planning problem's initial state, or any later ego state).
        goal: the planning problem's goal.
        lane_change_cost: [m] extra cost of each lane change.

    Returns:
        Lanelet ids from the lanelet containing the initial position to a goal lanelet, in
        driving order (consecutive ids are successors or same-direction neighbours); ``()``
        when no goal lanelet is reachable or the goal has no position.
    """
    xy = np.asarray(initial_state.position, dtype=np.float64)
    yaw = float(getattr(initial_state, "orientation", 0.0) or 0.0)
    starts = start_lanelets(lanelet_network, xy, yaw)
    return shortest_route(
        lanelet_network, starts, goal_lanelets(lanelet_network, goal), lane_change_cost
    )


def planning_problem_route(
    network: LaneletNetwork, planning_problem: PlanningProblem, lanes: dict[int, Lane]
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """(route, goal lanelet ids) of a planning problem, reusing converted ``lanes``."""
    st = planning_problem.initial_state
    goals = goal_lanelets(network, planning_problem.goal, lanes)
    starts = start_lanelets(network, np.asarray(st.position), float(st.orientation))
    return shortest_route(network, starts, goals), goals
