"""CommonRoad adapter: scenario files -> :class:`~hybrid_planner.types.Scene`, solutions back.

The only module (with its ``_commonroad_*`` helpers) that touches CommonRoad types.

* :func:`load_scenario` reads a scenario file, rejects content the adapter or commonroad_dc
  cannot use (:func:`validate_scenario`) and warns when its ``timeStepSize`` disagrees with the
  recorded motion (:func:`check_time_step`).
* :class:`CommonRoadWorld` turns scenario + planning problem + time step into a ``Scene`` with
  only what is observable at that step. Static parts (lanes, route, goal, stop-line positions)
  and all obstacle states are converted once, into dense arrays, so a scene is a few slices.
  Static obstacles are in every scene; dynamic ones while they have a recorded state (from a
  trajectory prediction, or the centres of a set-based prediction's occupancies).
* :func:`plan_route` searches the lanelet graph (successors plus same-direction lane changes).
* :func:`write_solution`, :func:`check_solution` and :func:`collision_and_offroad` write and
  check CommonRoad solution files with commonroad_dc (in ``_commonroad_solution``).

Scene time is ``t = time_step * dt`` with ``dt`` read from the file.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from commonroad.common.file_reader import CommonRoadFileReader
from commonroad.common.util import Interval
from commonroad.geometry.shape import Circle, Polygon, Rectangle, Shape, ShapeGroup
from commonroad.planning.planning_problem import PlanningProblem, PlanningProblemSet
from commonroad.prediction.prediction import SetBasedPrediction, TrajectoryPrediction
from commonroad.scenario.obstacle import DynamicObstacle, Obstacle, ObstacleType
from commonroad.scenario.scenario import Scenario
from numpy.typing import ArrayLike

from hybrid_planner.adapters._commonroad_errors import ScenarioFileError, one_line
from hybrid_planner.adapters._commonroad_map import (
    StopLineTemplate,
    convert_goal,
    convert_lanes,
    lane_polygon,
    light_state,
    plan_route,
    planning_problem_route,
    stop_line_templates,
)
from hybrid_planner.adapters._commonroad_solution import (
    CollisionResult,
    ScenarioCollisionChecker,
    check_solution,
    collision_and_offroad,
    make_solution,
    vehicle_params,
    write_solution,
)
from hybrid_planner.types import (
    AgentKind,
    Agents,
    BoolArray,
    EgoState,
    FloatArray,
    GoalRegion,
    Lane,
    Scene,
    StopLine,
    wrap_angle,
)
from solvers.dynamics import VehicleParams

__all__ = [
    "CollisionResult",
    "CommonRoadWorld",
    "ScenarioCollisionChecker",
    "ScenarioFileError",
    "check_solution",
    "check_time_step",
    "collision_and_offroad",
    "load_scenario",
    "make_solution",
    "plan_route",
    "validate_scenario",
    "vehicle_params",
    "write_solution",
]

#: Relative disagreement between file dt and recorded displacement/velocity that warns.
DT_TOLERANCE = 0.2
#: Obstacles slower than this [m/s] are not used to infer the time step (noise dominates).
_DT_MIN_SPEED = 1.0

_KIND_MAP = {
    ObstacleType.CAR: AgentKind.CAR,
    ObstacleType.TAXI: AgentKind.CAR,
    ObstacleType.PRIORITY_VEHICLE: AgentKind.CAR,
    ObstacleType.TRUCK: AgentKind.TRUCK,
    ObstacleType.BUS: AgentKind.BUS,
    ObstacleType.MOTORCYCLE: AgentKind.MOTORCYCLE,
    ObstacleType.BICYCLE: AgentKind.BICYCLE,
    ObstacleType.PEDESTRIAN: AgentKind.PEDESTRIAN,
    ObstacleType.PARKED_VEHICLE: AgentKind.STATIC,
    ObstacleType.CONSTRUCTION_ZONE: AgentKind.STATIC,
    ObstacleType.ROAD_BOUNDARY: AgentKind.STATIC,
    ObstacleType.BUILDING: AgentKind.STATIC,
    ObstacleType.PILLAR: AgentKind.STATIC,
    ObstacleType.MEDIAN_STRIP: AgentKind.STATIC,
}


# --------------------------------------------------------------------------------------------
# loading


def load_scenario(path: str | os.PathLike[str]) -> tuple[Scenario, PlanningProblemSet]:
    """Read a CommonRoad scenario file.

    Emits each :func:`check_time_step` finding with ``warnings.warn`` (``UserWarning``).
    Content the adapter or commonroad_dc cannot use is rejected (:func:`validate_scenario`).

    Args:
        path: ``*.xml`` CommonRoad scenario.

    Returns:
        ``(scenario, planning_problem_set)``.

    Raises:
        ScenarioFileError: the file is missing, not a file, unreadable, not a valid
            CommonRoad scenario or has unusable content (one-line message naming the file and,
            for content, the lanelet, planning problem or obstacle).
    """
    p = Path(path)
    if not p.exists():
        raise ScenarioFileError(f"scenario file not found: {p}")
    if not p.is_file():
        raise ScenarioFileError(f"scenario path is not a file: {p}")
    try:
        with open(p, "rb") as fh:
            fh.read(1)
    except OSError as exc:
        raise ScenarioFileError(f"cannot read scenario file {p}: {one_line(exc)}") from None
    try:
        scenario, pps = CommonRoadFileReader(str(p)).open()
    except Exception as exc:  # the reader raises anything from ParseError to AttributeError
        raise ScenarioFileError(f"malformed CommonRoad scenario {p}: {one_line(exc)}") from None
    try:
        validate_scenario(scenario, pps)
    except ScenarioFileError as exc:
        raise ScenarioFileError(f"malformed CommonRoad scenario {p}: {exc}") from None
    for msg in check_time_step(scenario):
        warnings.warn(f"{p.name}: {msg}", UserWarning, stacklevel=2)
    return scenario, pps


def _finite(value: object, n: int) -> bool:
    """``value`` is ``n`` finite numbers (a scalar for n = 1)."""
    try:
        arr = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        return False
    return arr.shape[0] == n and bool(np.all(np.isfinite(arr)))


def _distinct_points(points: object) -> int:
    """Number of points ``(P, 2)`` left after dropping consecutive duplicates (1e-6 m)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if pts.shape[0] == 0:
        return 0
    return 1 + int(np.count_nonzero(np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6))


def validate_scenario(
    scenario: Scenario, planning_problem_set: PlanningProblemSet | None = None
) -> None:
    """Reject scenario content that the adapter or commonroad_dc cannot use, naming the part.

    Checks: ``timeStepSize`` finite and > 0; at least one lanelet; every lanelet's bounds finite
    with at least 2 distinct points each (commonroad_dc triangulates them); every planning
    problem's initial position, orientation and velocity present and finite; every recorded
    obstacle state's position finite, and its orientation and velocity where given.
    (:class:`ScenarioCollisionChecker` additionally needs an orientation on every dynamic
    obstacle state, which :class:`CommonRoadWorld` can do without.)

    Args:
        scenario: a loaded scenario.
        planning_problem_set: its planning problems (None: not checked).

    Raises:
        ScenarioFileError: one line naming the lanelet, planning problem or obstacle.
    """
    dt = scenario.dt
    if dt is None or not _finite(dt, 1) or not float(dt) > 0.0:
        raise ScenarioFileError(f"timeStepSize must be finite and > 0, got {dt}")
    lanelets = scenario.lanelet_network.lanelets
    if not lanelets:
        raise ScenarioFileError("the lanelet network has no lanelets")
    for ll in lanelets:
        for side, pts in (("left", ll.left_vertices), ("right", ll.right_vertices)):
            arr = np.asarray(pts, dtype=np.float64)
            if not np.all(np.isfinite(arr)):
                raise ScenarioFileError(f"lanelet {ll.lanelet_id}: non-finite {side} bound")
            if _distinct_points(arr) < 2:
                raise ScenarioFileError(
                    f"lanelet {ll.lanelet_id}: zero length ({side} bound has fewer than 2 "
                    "distinct points)"
                )
    for obs in scenario.obstacles:
        states = [obs.initial_state]
        pred = getattr(obs, "prediction", None)  # static obstacles have none
        if isinstance(pred, TrajectoryPrediction):
            states += list(pred.trajectory.state_list)
        for name, required in (("position", True), ("orientation", False), ("velocity", False)):
            values = [getattr(st, name, None) for st in states]
            given = [(st, x) for st, x in zip(states, values, strict=True) if x is not None]
            n = 2 if name == "position" else 1
            try:  # one vectorised test per obstacle; the loop below only names the bad state
                arr = np.array([x for _, x in given], dtype=np.float64).reshape(len(given), n)
                ok = len(given) == len(states) or not required
                ok = ok and bool(np.all(np.isfinite(arr)))
            except (TypeError, ValueError):
                ok = False
            if ok:
                continue
            for st, x in zip(states, values, strict=True):
                if (x is None and required) or (x is not None and not _finite(x, n)):
                    raise ScenarioFileError(
                        f"obstacle {obs.obstacle_id}: {name} at time step {st.time_step} "
                        f"missing or not finite ({x})"
                    )
    if planning_problem_set is None:
        return
    for pid, pp in planning_problem_set.planning_problem_dict.items():
        st = pp.initial_state
        for name, n in (("position", 2), ("orientation", 1), ("velocity", 1)):
            value = getattr(st, name, None)
            if not _finite(value, n):
                raise ScenarioFileError(
                    f"planning problem {pid}: initial {name} missing or not finite ({value})"
                )


def check_time_step(scenario: Scenario, tolerance: float = DT_TOLERANCE) -> list[str]:
    """Compare the file's dt with the recorded motion of its dynamic obstacles.

    For each obstacle moving faster than 1 m/s, the step implied by its recording is the median
    over consecutive states of displacement / mean recorded speed; the median over obstacles is
    compared with ``scenario.dt``.

    Args:
        scenario: a loaded scenario.
        tolerance: relative disagreement that produces a warning (0.2 = 20 %).

    Returns:
        Warning messages, empty when the file's dt is consistent (or nothing moves).
    """
    implied: list[float] = []
    for obs in scenario.dynamic_obstacles:
        pred = obs.prediction
        if not isinstance(pred, TrajectoryPrediction):
            continue
        states = [obs.initial_state, *pred.trajectory.state_list]
        if len(states) < 3 or any(getattr(s, "velocity", None) is None for s in states):
            continue
        ts = np.array([s.time_step for s in states], dtype=np.float64)
        xy = np.array([s.position for s in states], dtype=np.float64)
        v = np.array([s.velocity for s in states], dtype=np.float64)
        steps = np.diff(ts)
        vm = 0.5 * (np.abs(v[1:]) + np.abs(v[:-1]))
        ok = (vm > _DT_MIN_SPEED) & (steps > 0)
        if ok.sum() < 2:
            continue
        disp = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        implied.append(float(np.median(disp[ok] / (vm[ok] * steps[ok]))))
    if not implied:
        return []
    dt_rec = float(np.median(implied))
    dt = float(scenario.dt)
    if abs(dt_rec - dt) > tolerance * dt:
        return [
            f"timeStepSize={dt:g} s disagrees with the recorded motion: displacement / velocity "
            f"gives {dt_rec:.3f} s per step (median over {len(implied)} moving obstacles); "
            "the file's dt is probably wrong"
        ]
    return []


# --------------------------------------------------------------------------------------------
# obstacles as dense arrays


def _shape_size(shape: Shape) -> tuple[float, float]:
    """(length, width) [m] of an obstacle's shape (its bounding box for polygons, groups)."""
    if isinstance(shape, Rectangle):
        return float(shape.length), float(shape.width)
    if isinstance(shape, Circle):
        return 2.0 * float(shape.radius), 2.0 * float(shape.radius)
    if isinstance(shape, Polygon | ShapeGroup):
        shapes = shape.shapes if isinstance(shape, ShapeGroup) else [shape]
        pts = np.concatenate([_shape_points(s) for s in shapes], axis=0)
        ext = pts.max(axis=0) - pts.min(axis=0)
        return max(float(ext[0]), 0.1), max(float(ext[1]), 0.1)
    return 1.0, 1.0


def _shape_points(shape: Shape) -> FloatArray:
    if isinstance(shape, Rectangle | Polygon):
        return np.asarray(shape.vertices, dtype=np.float64)
    if isinstance(shape, Circle):
        c = np.asarray(shape.center, dtype=np.float64)
        return np.array([c - shape.radius, c + shape.radius])
    return np.zeros((1, 2))


def _static_centre(shape: Shape) -> tuple[float, float, float]:
    """(x, y, yaw) of a static obstacle's shape placed at the origin state."""
    if isinstance(shape, Rectangle):
        return float(shape.center[0]), float(shape.center[1]), float(shape.orientation)
    if isinstance(shape, Circle):
        return float(shape.center[0]), float(shape.center[1]), 0.0
    pts = (
        np.concatenate([_shape_points(s) for s in shape.shapes])
        if isinstance(shape, ShapeGroup)
        else _shape_points(shape)
    )
    c = 0.5 * (pts.max(axis=0) + pts.min(axis=0))
    return float(c[0]), float(c[1]), 0.0


def _occupancy_centre(shape: Shape) -> tuple[float, float, float | None] | None:
    """(x, y, yaw or None) of a set-based prediction's occupancy shape; None if it has none.

    Rectangle: its centre and orientation; circle: its centre; polygon: its centroid; shape
    group: the centre of its bounding box. Only a rectangle gives a heading.
    """
    if isinstance(shape, Rectangle):
        return float(shape.center[0]), float(shape.center[1]), float(shape.orientation)
    if isinstance(shape, Circle):
        return float(shape.center[0]), float(shape.center[1]), None
    if isinstance(shape, Polygon):
        c = np.asarray(shape.center, dtype=np.float64).reshape(-1)
        return (float(c[0]), float(c[1]), None) if c.shape[0] == 2 else None
    if isinstance(shape, ShapeGroup) and shape.shapes:
        pts = np.concatenate([_shape_points(s) for s in shape.shapes])
        c = 0.5 * (pts.max(axis=0) + pts.min(axis=0))
        return float(c[0]), float(c[1]), None
    return None


def _occupancy_steps(time_step: int | Interval) -> range:
    """The integer time steps an occupancy covers (an exact step, or every step of a range)."""
    if isinstance(time_step, Interval):
        return range(int(math.ceil(time_step.start)), int(math.floor(time_step.end)) + 1)
    return range(int(time_step), int(time_step) + 1)


def _dynamic_states(
    obs: DynamicObstacle, dt: float
) -> tuple[np.ndarray, FloatArray, FloatArray, FloatArray]:
    """Recorded states of a dynamic obstacle, sorted by time step.

    From its initial state plus its trajectory prediction's states or, for a set-based
    prediction, the centres of its occupancies (:func:`_occupancy_centre`; the obstacle's own
    shape gives the box size). A heading or speed the recording lacks comes from finite
    differences of the positions; while the obstacle stands still it keeps its last heading.

    Returns:
        ``ts (n,)`` time steps, ``xy (n, 2)`` [m], ``yaw (n,)`` [rad], ``v (n,)`` [m/s].

    Raises:
        ScenarioFileError: an occupancy shape without a centre, or a non-finite centre.
    """

    def row(st: Any) -> tuple[float, float, float | None, float | None]:
        x, y = np.asarray(st.position, dtype=np.float64).reshape(2)
        yaw = _optional_float(getattr(st, "orientation", None))
        return float(x), float(y), yaw, _optional_float(getattr(st, "velocity", None))

    rows = {int(obs.initial_state.time_step): row(obs.initial_state)}
    pred = obs.prediction
    if isinstance(pred, TrajectoryPrediction):
        for st in pred.trajectory.state_list:
            rows[int(st.time_step)] = row(st)
    elif isinstance(pred, SetBasedPrediction):
        for occ in pred.occupancy_set:
            centre = _occupancy_centre(occ.shape)
            if centre is None or not all(math.isfinite(c) for c in centre if c is not None):
                raise ScenarioFileError(
                    f"obstacle {obs.obstacle_id}: set-based prediction occupancy at time step "
                    f"{occ.time_step} has no usable centre ({type(occ.shape).__name__})"
                )
            for k in _occupancy_steps(occ.time_step):
                rows.setdefault(k, (centre[0], centre[1], centre[2], None))  # initial state wins
    ts = np.array(sorted(rows), dtype=np.int64)
    vals = [rows[int(k)] for k in ts]
    xy = np.array([(r[0], r[1]) for r in vals], dtype=np.float64).reshape(-1, 2)
    yaw = np.array([np.nan if r[2] is None else r[2] for r in vals], dtype=np.float64)
    v = np.array([np.nan if r[3] is None else r[3] for r in vals], dtype=np.float64)
    if np.isnan(yaw).any() or np.isnan(v).any():
        d = np.diff(xy, axis=0)
        seg = np.linalg.norm(d, axis=1)
        fd_yaw = np.full(len(ts), np.nan)
        fd_v = np.zeros(len(ts))
        if len(d):
            heading = np.arctan2(d[:, 1], d[:, 0])
            fd_yaw[1:] = np.where(seg > 1e-3, heading, np.nan)
            fd_yaw[0] = fd_yaw[1]
            fd_v[1:] = seg / (np.maximum(np.diff(ts), 1) * dt)
            fd_v[0] = fd_v[1]
        yaw = np.where(np.isnan(yaw), fd_yaw, yaw)
        v = np.where(np.isnan(v), fd_v, v)
        if np.isnan(yaw).any():  # standing still: hold the heading it had (or gets) when moving
            known = np.flatnonzero(~np.isnan(yaw))
            if known.size == 0:
                yaw[:] = 0.0
            else:
                idx = np.maximum.accumulate(np.where(~np.isnan(yaw), np.arange(len(yaw)), -1))
                yaw = np.where(idx >= 0, yaw[np.maximum(idx, 0)], yaw[known[0]])
    return ts, xy, wrap_angle(yaw), v


def agent_kind(obstacle: Any) -> AgentKind:
    """The :class:`AgentKind` of a CommonRoad obstacle (a static obstacle is STATIC whatever
    its type; types without a kind here are UNKNOWN)."""
    if not isinstance(obstacle, DynamicObstacle):
        return AgentKind.STATIC
    return _KIND_MAP.get(obstacle.obstacle_type, AgentKind.UNKNOWN)


class _ObstacleTable:
    """All obstacles' recorded states ``(M, T, 4)`` [x, y, yaw, v] with ``valid (M, T)``.

    Steps are scenario time steps 0..T-1, T = ``last_step + 1`` where ``last_step`` is the
    last step with a recorded dynamic-obstacle state (at least ``min_last_step``). Static
    obstacles (``static (M,)``) are valid at every step, also outside 0..T-1: :meth:`rows_at`
    and :meth:`window` include them whatever the step.
    """

    def __init__(self, scenario: Scenario, min_last_step: int = 0) -> None:
        obstacles: list[Obstacle] = [*scenario.dynamic_obstacles, *scenario.static_obstacles]
        m = len(obstacles)
        dt = float(scenario.dt)
        self.ids = np.array([o.obstacle_id for o in obstacles], dtype=np.int64)
        self.static = np.array([not isinstance(o, DynamicObstacle) for o in obstacles], bool)
        self.kinds = np.array([agent_kind(o) for o in obstacles], dtype=np.int64)
        self.size = np.array([_shape_size(o.obstacle_shape) for o in obstacles]).reshape(m, 2)
        self.static_states = np.zeros((m, 4))
        recorded: dict[int, tuple[np.ndarray, FloatArray, FloatArray, FloatArray]] = {}
        last = int(min_last_step)
        for i, o in enumerate(obstacles):
            if isinstance(o, DynamicObstacle):
                recorded[i] = _dynamic_states(o, dt)
                last = max(last, int(recorded[i][0].max()))
                continue
            st = o.initial_state
            x0, y0, yaw0 = _static_centre(o.obstacle_shape)
            px, py = np.asarray(getattr(st, "position", (0.0, 0.0)), dtype=np.float64)
            yaw = float(getattr(st, "orientation", 0.0) or 0.0)
            cy, sy = math.cos(yaw), math.sin(yaw)
            self.static_states[i] = (
                px + cy * x0 - sy * y0,
                py + sy * x0 + cy * y0,
                float(wrap_angle(yaw + yaw0)),
                0.0,
            )
        self.last_step = last
        self.n_steps = n_steps = last + 1
        self.states = np.zeros((m, n_steps, 4))
        self.valid = np.zeros((m, n_steps), dtype=bool)
        self.states[self.static] = self.static_states[self.static, None, :]
        self.valid[self.static] = True
        for i, (ts, xy, yaw_a, v_a) in recorded.items():
            keep = (ts >= 0) & (ts < n_steps)
            k = ts[keep]
            self.states[i, k, 0:2] = xy[keep]
            self.states[i, k, 2] = yaw_a[keep]
            self.states[i, k, 3] = v_a[keep]
            self.valid[i, k] = True

    def rows_at(self, step: int) -> np.ndarray:
        """Indices of the obstacles present at ``step``: static ones always, dynamic ones while
        they have a recorded state."""
        if 0 <= step < self.n_steps:
            return np.flatnonzero(self.valid[:, step])
        return np.flatnonzero(self.static)

    def window(self, rows: np.ndarray, start: int, stop: int) -> tuple[FloatArray, BoolArray]:
        """States ``(n, stop-start, 4)`` and valid mask for steps ``start..stop-1`` (any range;
        static obstacles are valid at every step of it)."""
        n, length = rows.shape[0], stop - start
        out = np.zeros((n, length, 4))
        ok = np.zeros((n, length), dtype=bool)
        lo, hi = max(start, 0), min(stop, self.n_steps)
        if hi > lo:
            out[:, lo - start : hi - start] = self.states[rows, lo:hi]
            ok[:, lo - start : hi - start] = self.valid[rows, lo:hi]
        st = self.static[rows]
        if st.any():
            out[st] = self.static_states[rows[st], None, :]
            ok[st] = True
        return out, ok


# --------------------------------------------------------------------------------------------
# the world


class CommonRoadWorld:
    """Scenario + planning problem -> a :class:`Scene` at any time step.

    Args:
        scenario: loaded scenario.
        planning_problem_set: its planning problems.
        planning_problem_id: which one; None = the first (by id).
        history_len: H, number of agent history rows (the last row is the current step).
        lane_radius: [m] lanes farther than this from the ego are left out of a scene (route
            lanes are always in).
        include_recorded_future: default for :meth:`scene`: fill ``Agents.future`` with the
            *recorded* future (privileged; only the ``recorded`` prediction may use it).
        future_len: F, number of future steps (steps ``k+1 .. k+F``) when the future is included.

    Raises:
        ScenarioFileError: the set has no planning problem, or not the requested one, or the
            content is unusable (:func:`validate_scenario`).
    """

    def __init__(
        self,
        scenario: Scenario,
        planning_problem_set: PlanningProblemSet,
        planning_problem_id: int | None = None,
        *,
        history_len: int = 10,
        lane_radius: float = 150.0,
        include_recorded_future: bool = False,
        future_len: int = 30,
    ) -> None:
        pps = planning_problem_set.planning_problem_dict
        if not pps:
            raise ScenarioFileError(f"scenario {scenario.scenario_id} has no planning problem")
        if planning_problem_id is None:
            planning_problem_id = min(pps)
        if planning_problem_id not in pps:
            raise ScenarioFileError(
                f"scenario {scenario.scenario_id} has no planning problem {planning_problem_id} "
                f"(has {sorted(pps)})"
            )
        if history_len < 1 or future_len < 1:
            raise ValueError("CommonRoadWorld: history_len and future_len must be >= 1")
        try:
            validate_scenario(scenario, planning_problem_set)
        except ScenarioFileError as exc:
            raise ScenarioFileError(f"scenario {scenario.scenario_id}: {exc}") from None
        self.scenario = scenario
        self.planning_problem_set = planning_problem_set
        self.planning_problem_id = int(planning_problem_id)
        self.planning_problem: PlanningProblem = pps[planning_problem_id]
        self.dt = float(scenario.dt)
        self.history_len = int(history_len)
        self.lane_radius = float(lane_radius)
        self.include_recorded_future = bool(include_recorded_future)
        self.future_len = int(future_len)
        self.initial_time_step = int(self.planning_problem.initial_state.time_step)

        network = scenario.lanelet_network
        self._network = network
        self.lanes: dict[int, Lane] = convert_lanes(network)
        self.route, goal_ids = planning_problem_route(network, self.planning_problem, self.lanes)
        self.goal: GoalRegion = convert_goal(
            self.planning_problem.goal, network, self.lanes, self.dt
        )
        self.goal_lane_ids = goal_ids
        self._stop_lines: list[StopLineTemplate] = stop_line_templates(network, self.lanes)

        # the table covers every step with a recorded dynamic-obstacle state (and the initial
        # step); static obstacles are in every scene, also after the last recorded step
        self._obs = _ObstacleTable(scenario, self.initial_time_step)
        #: last step with a recorded dynamic-obstacle state (or the initial step if later)
        self.final_time_step = self._obs.last_step

        # lane lookup: every boundary/centre vertex with its lane's index, for radius queries
        self._lane_ids = np.array(list(self.lanes), dtype=np.int64)
        verts, owner = [], []
        for k, lane in enumerate(self.lanes.values()):
            pts = np.concatenate((lane.centerline, lane.left, lane.right))
            verts.append(pts)
            owner.append(np.full(pts.shape[0], k))
        self._lane_verts = np.concatenate(verts) if verts else np.zeros((0, 2))
        self._lane_owner = np.concatenate(owner) if owner else np.zeros(0, dtype=np.int64)
        # half the longest segment: a lane is within r of a point if a vertex is within r + pad
        seg = [
            np.linalg.norm(np.diff(np.concatenate((ln.left, ln.right)), axis=0), axis=1).max()
            for ln in self.lanes.values()
        ]
        self._lane_pad = 0.5 * float(max(seg)) if seg else 0.0
        self._lane_polys = np.array([lane_polygon(ln) for ln in self.lanes.values()], dtype=object)
        self._route_set = set(self.route)

    # ---------------------------------------------------------------- ego

    def initial_ego(self, params: VehicleParams | None = None) -> EgoState:
        """Ego state at the planning problem's initial state (empty history).

        Args:
            params: vehicle geometry; default :func:`vehicle_params` ("BMW_320i").
        """
        p = params if params is not None else vehicle_params()
        st = self.planning_problem.initial_state
        x, y = (float(c) for c in st.position)
        return EgoState(
            state=np.array([x, y, float(wrap_angle(st.orientation)), float(st.velocity)]),
            length=p.length,
            width=p.width,
            accel=_optional_float(getattr(st, "acceleration", None)),
        )

    def time_of(self, time_step: int) -> float:
        """Scene time [s] of a scenario time step."""
        return time_step * self.dt

    # ---------------------------------------------------------------- lanes

    def lanes_near(self, xy: ArrayLike, radius: float | None = None) -> tuple[int, ...]:
        """Ids of lanes with a vertex within ``radius`` [m] (+ half a segment) of ``xy``."""
        r = self.lane_radius if radius is None else float(radius)
        d2 = np.sum((self._lane_verts - np.asarray(xy, dtype=np.float64)) ** 2, axis=1)
        near = np.unique(self._lane_owner[d2 <= (r + self._lane_pad) ** 2])
        return tuple(int(i) for i in self._lane_ids[near])

    def lanes_at(self, xy: ArrayLike) -> tuple[int, ...]:
        """Ids of the lanes whose polygon contains the point ``xy`` [m]."""
        p = np.asarray(xy, dtype=np.float64)
        inside = shapely.contains_xy(self._lane_polys, float(p[0]), float(p[1]))
        return tuple(int(i) for i in self._lane_ids[np.asarray(inside, dtype=bool)])

    def _route_from(self, ego_lanes: tuple[int, ...]) -> tuple[int, ...]:
        """The route from the first route lanelet the ego is on (the whole route if none)."""
        for i, lid in enumerate(self.route):
            if lid in ego_lanes:
                return self.route[i:]
        return self.route

    # ---------------------------------------------------------------- scene

    def agents_at(
        self,
        time_step: int,
        *,
        include_recorded_future: bool | None = None,
        future_len: int | None = None,
    ) -> Agents:
        """Agents present at ``time_step``, with H steps of history.

        Static obstacles are present at every step (with valid history and future at every
        step); dynamic ones at the steps with a recorded state. ``history[:, -1]`` is the
        current step; rows before an agent's first recorded step are invalid (zeros). The
        recorded future (steps ``k+1 .. k+F``) is added only when asked.
        """
        k = int(time_step)
        obs = self._obs
        rows = obs.rows_at(k)
        hist, hist_ok = obs.window(rows, k - self.history_len + 1, k + 1)
        now = hist[:, -1]
        boxes = np.concatenate((now[:, :3], obs.size[rows]), axis=1)
        fut = fut_ok = None
        want = (
            self.include_recorded_future
            if include_recorded_future is None
            else include_recorded_future
        )
        if want:
            f = self.future_len if future_len is None else int(future_len)
            fut, fut_ok = obs.window(rows, k + 1, k + 1 + f)
        return Agents(
            ids=obs.ids[rows],
            kinds=obs.kinds[rows],
            boxes=boxes,
            velocity=now[:, 3],
            history=hist,
            history_valid=hist_ok,
            future=fut,
            future_valid=fut_ok,
        )

    def stop_lines_at(
        self, time_step: int, lane_ids: set[int] | None = None
    ) -> tuple[StopLine, ...]:
        """Stop lines (on ``lane_ids``, or all) with their lights' states at ``time_step``."""
        out = []
        for tpl in self._stop_lines:
            if lane_ids is not None and tpl.lane_id not in lane_ids:
                continue
            light = light_state(self._network, tpl.light_ids, time_step) if tpl.light_ids else None
            out.append(
                StopLine(
                    lane_id=tpl.lane_id,
                    points=tpl.points,
                    light=light,
                    light_id=tpl.light_ids[0] if tpl.light_ids else None,
                )
            )
        return tuple(out)

    def scene(
        self,
        time_step: int,
        ego: EgoState,
        *,
        include_recorded_future: bool | None = None,
        future_len: int | None = None,
        route: Sequence[int] | None = None,
    ) -> Scene:
        """The scene observable at ``time_step`` with the caller's ego.

        Args:
            time_step: scenario time step k (scene time ``k * dt``).
            ego: the simulated ego (state and history come from the caller).
            include_recorded_future: override the world's default (privileged input).
            future_len: override F.
            route: lanelet ids to use as the route, in order, instead of the planning
                problem's (e.g. another road user's route, for open-loop evaluation); used
                as given.

        Returns:
            Scene with the agents present at k, lanes within ``lane_radius`` of the ego plus
            the route, the route from the ego's current route lanelet on, stop lines on those
            lanes with light states at k, the goal and the speed limit at the ego.

        Raises:
            ValueError: a ``route`` lanelet that is not in the map.
        """
        xy = ego.state[:2]
        if route is None:
            route_set = self._route_set
        else:
            route_set = {int(i) for i in route}
            unknown = sorted(route_set - set(self.lanes))
            if unknown:
                raise ValueError(f"route: lanelets {unknown} are not in the map")
        near = set(self.lanes_near(xy)) | route_set
        lanes = tuple(self.lanes[i] for i in self._lane_ids if int(i) in near)
        ego_lanes = self.lanes_at(xy)
        route_ids = self._route_from(ego_lanes) if route is None else tuple(int(i) for i in route)
        # at intersections lanelets overlap: the limit of the lane being driven (on the route)
        on_route = [i for i in ego_lanes if i in route_set]
        limits = [self.lanes[i].speed_limit for i in (on_route or ego_lanes)]
        return Scene(
            t=self.time_of(time_step),
            dt=self.dt,
            ego=ego,
            agents=self.agents_at(
                time_step, include_recorded_future=include_recorded_future, future_len=future_len
            ),
            lanes=lanes,
            route=route_ids,
            stop_lines=self.stop_lines_at(time_step, near),
            goal=self.goal,
            speed_limit=min(limits) if limits else float("inf"),
        )


def _optional_float(value: object) -> float | None:
    """``float(value)``, or None for a missing value (e.g. a state without acceleration)."""
    return None if value is None else float(value)  # type: ignore[arg-type]
