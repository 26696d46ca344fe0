"""highway-env adapter: environment -> :class:`Scene`, planned trajectory -> ``ContinuousAction``.

This is the only module that touches highway-env / gymnasium objects (CONVENTIONS.md). It does
four things:

* :func:`make_env` builds an env with ``ContinuousAction`` (acceleration + steering) and works
  around highway-env 1.12's bugs (``../shared/notes/highway_env.md``): merge-v0 and
  roundabout-v0 raise in ``reset()`` with a continuous action, intersection-v0 overwrites the
  ``IDMVehicle`` class attributes of every env created later in the process, merge-v0 has no
  time limit, and a policy frequency that does not divide the simulation frequency silently
  simulates the wrong time span.
* :func:`lane_map` converts ``road.network`` into :class:`Lane` objects (cached per network),
  :func:`route_lane_ids` builds a route, :func:`scene_from_env` builds the :class:`Scene` of the
  current policy step with a :class:`SceneHistory` that the caller keeps across steps.
* :class:`TrackingController` turns a planned :class:`Trajectory` into (acceleration, steering)
  on highway-env's CG bicycle; :func:`to_action` normalises it to the action space.
* :func:`arrival_status` says whether the ego has arrived, per env, or None where undefined.

Frames. highway-env draws its world with the screen's y axis pointing down and names left and
right as seen on that screen: its LANE_LEFT lane (index - 1) is the one above on the screen, at
smaller y, and its traffic keeps to the right as drawn. Read as an ordinary y-up x/y frame, that
world is mirrored (left would be right, right-hand traffic left-hand). The Scene is therefore
highway-env's world reflected in the x axis: ``(x, y) -> (x, -y)``, ``yaw -> -yaw``, steering
``-delta`` (both ways: :func:`to_action` sends ``-steer``, ``EgoState.steer`` is
``-action["steering"]``). In the Scene, yaw is counter-clockwise from +x as everywhere in the
library, a lane's ``left`` boundary and ``left_neighbor`` are on the left of its driving
direction as highway-env's screen shows it, and traffic keeps right. Only this module converts;
road-network queries (``lane_index``, routes, arrival) stay in highway-env's own coordinates.
"""

from __future__ import annotations

import math
import weakref
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers the env ids)
import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from hybrid_planner.types import (
    AgentKind,
    Agents,
    EgoState,
    FloatArray,
    GoalRegion,
    Lane,
    Scene,
    StateIdx,
    Trajectory,
    wrap_angle,
)

LaneIndex = tuple[str, str, int]

ACCEL_LIMIT = 5.0  # [m/s^2] ContinuousAction's default acceleration range (-5, 5)
STEER_LIMIT = math.pi / 4.0  # [rad] ContinuousAction's default steering range (-pi/4, pi/4)
VEHICLE_LENGTH = 5.0  # [m] highway-env Vehicle.LENGTH, also its bicycle's wheelbase L
MERGE_X_GOAL = 370.0  # [m] merge-v0 terminates (ego has merged) at x > 370
DEFAULT_MAX_DURATION = {"merge-v0": 60.0}  # [s] time caps for envs that have no time limit
ROUNDABOUT_EXIT_LANES = (("nx", "nxs"), ("nxs", "nxr"))

# IDMVehicle class attributes that intersection-v0 overwrites in its _make_vehicles. Snapshot at
# import: this module must be imported before any intersection env is created in the process.
_IDM_ATTRS = ("DISTANCE_WANTED", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "TIME_WANTED")
_IDM_PRISTINE: dict[str, float] = {name: float(getattr(IDMVehicle, name)) for name in _IDM_ATTRS}


def _u(env: gym.Env[Any, Any]) -> Any:
    """The highway-env ``AbstractEnv`` under the wrappers (``Any``: highway-env is untyped)."""
    return env.unwrapped


def _set_idm_attrs(values: dict[str, float]) -> None:
    for name, value in values.items():
        setattr(IDMVehicle, name, value)


def restore_idm_defaults() -> None:
    """Put back the ``IDMVehicle`` class attributes as they were when this module was imported."""
    _set_idm_attrs(_IDM_PRISTINE)


# --------------------------------------------------------------------------------------------
# environment


class HighwayEnvWrapper(gym.Wrapper[Any, Any, Any, Any]):
    """Keeps one env's ``IDMVehicle`` class attributes its own and caps episodes without a limit.

    Before every ``reset`` the pristine IDM parameters are restored (intersection-v0 then sets
    its own, as it always does); after the reset the values in force are recorded and re-applied
    before every ``step``, so envs of different types can be interleaved in one process. An
    episode is truncated once ``env.unwrapped.time >= max_duration`` [s] (None: the env's own
    limit only).
    """

    def __init__(self, env: gym.Env[Any, Any], max_duration: float | None) -> None:
        super().__init__(env)
        self.max_duration = max_duration
        self._idm_values: dict[str, float] = dict(_IDM_PRISTINE)

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        restore_idm_defaults()
        obs, info = self.env.reset(**kwargs)
        self._idm_values = {name: float(getattr(IDMVehicle, name)) for name in _IDM_ATTRS}
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        _set_idm_attrs(self._idm_values)
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.max_duration is not None and _u(self.env).time >= self.max_duration - 1e-9:
            truncated = True
        return obs, float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        super().close()
        restore_idm_defaults()


def _scalar_action_rewards(unwrapped: Any) -> None:
    """merge-v0 / roundabout-v0 evaluate ``action in [0, 2]``, which raises on an ndarray.

    Replace the instance's ``_rewards`` by one that passes ``None`` (a continuous action is never
    a discrete lane change, so ``lane_change_reward`` is correctly False). Instance-level only.
    """
    original = type(unwrapped)._rewards

    def _rewards(action: Any) -> dict[str, float]:
        return original(unwrapped, None)

    unwrapped._rewards = _rewards


def make_env(
    env_id: str,
    seed: int,
    *,
    policy_frequency: int = 10,
    render: bool = False,
    config_overrides: dict[str, Any] | None = None,
    max_duration: float | None = None,
    keep_observation: bool = False,
) -> HighwayEnvWrapper:
    """Create a highway-env env with ``ContinuousAction`` (acceleration and steering).

    The simulation frequency is raised to the smallest multiple of ``policy_frequency`` that is
    at least the env's default (highway-env simulates ``sim_hz // policy_hz`` frames per step, so
    anything else simulates a different span than the 1/policy_hz that ``env.time`` counts).

    Args:
        env_id: e.g. ``highway-fast-v0``, ``merge-v0``, ``roundabout-v0``, ``intersection-v0``.
        seed: seed of the first ``reset`` (which this function performs).
        policy_frequency: [Hz] planning / action frequency.
        render: create it with ``render_mode="rgb_array"`` (set ``SDL_VIDEODRIVER=dummy``
            without a screen).
        config_overrides: extra highway-env config keys, applied last.
        max_duration: [s] truncate episodes at this time; default 60 s for merge-v0 (which has
            no limit), else only the env's ``duration``.
        keep_observation: keep the env's own observation. By default it is replaced by an empty
            ``AttributesObservation``: the scene is read from ``road`` directly, and the default
            Kinematics observation (pandas) costs ~80 % of an ``env.step``.

    Returns:
        The wrapped env, already reset with ``seed``.
    """
    if policy_frequency <= 0:
        raise ValueError(f"policy_frequency must be > 0, got {policy_frequency}")
    restore_idm_defaults()
    # Construct with the env's default (discrete) action: highway-env resets in __init__, which
    # is where merge/roundabout would raise with a continuous one.
    base = gym.make(env_id, render_mode="rgb_array" if render else None)
    unwrapped = _u(base)
    if hasattr(type(unwrapped), "_rewards") and env_id.split("-")[0] in ("merge", "roundabout"):
        _scalar_action_rewards(unwrapped)
    sim_hz = int(unwrapped.config.get("simulation_frequency", 15))
    sim_hz = policy_frequency * max(1, math.ceil(sim_hz / policy_frequency))
    config: dict[str, Any] = {
        "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": True},
        "policy_frequency": policy_frequency,
        "simulation_frequency": sim_hz,
    }
    if not keep_observation:
        config["observation"] = {"type": "AttributesObservation", "attributes": []}
    if config_overrides:
        config.update(config_overrides)
    unwrapped.configure(config)
    if max_duration is None:
        max_duration = DEFAULT_MAX_DURATION.get(env_id)
    env = HighwayEnvWrapper(base, max_duration)
    env.reset(seed=seed)
    return env


def env_dt(env: gym.Env[Any, Any]) -> float:
    """Policy period [s] of an env."""
    return 1.0 / float(_u(env).config["policy_frequency"])


def arrival_status(env: gym.Env[Any, Any]) -> bool | None:
    """Whether the ego has arrived now, by the env's own definition; None where none exists.

    intersection: ``env.has_arrived(ego)`` by the route's own exit (highway-env's test
    accepts any exit: leaving by the wrong one is not an arrival); merge: ``x > 370 m``;
    roundabout: on ``('nx', 'nxs')`` or ``('nxs', 'nxr')``; highway and others: None.
    """
    u = _u(env)
    ego = u.vehicle
    name = type(u).__name__
    if name.startswith("IntersectionEnv"):
        return bool(u.has_arrived(ego)) and ego.lane_index[1] == route_destination(env)
    if name == "MergeEnv":
        return bool(ego.position[0] > MERGE_X_GOAL)
    if name.startswith("RoundaboutEnv"):
        return tuple(ego.lane_index[:2]) in ROUNDABOUT_EXIT_LANES
    return None


# --------------------------------------------------------------------------------------------
# lanes


@dataclass(frozen=True)
class LaneMap:
    """The static lanes of one road network.

    Attributes:
        lanes: every lane of ``road.network.graph`` as a :class:`Lane`, ids ``0..n-1`` in graph
            order.
        ids: highway-env lane index ``(from, to, i)`` -> lane id.
        indices: lane id -> highway-env lane index.
    """

    lanes: tuple[Lane, ...]
    ids: dict[LaneIndex, int]
    indices: dict[int, LaneIndex]

    def lane(self, lane_id: int) -> Lane:
        """The :class:`Lane` with this id."""
        return self.lanes[lane_id]


_LANE_CACHE: weakref.WeakKeyDictionary[Any, LaneMap] = weakref.WeakKeyDictionary()
MAX_LANE_POINTS = 400
LANE_SPACING = 2.0  # [m] sampling step of short lanes
_CONNECT_TOL = 1.0  # [m] end-to-start distance under which two lanes are connected
# [m] otherwise the nearest lane of a next road, if within this distance: highway-env's roundabout
# entries and exits start 5.6 m off the outer ring lane's ends and 7.7 m off the inner one's
# (LaneGraph.path joins such gaps with a smooth curve).
_NEAR_TOL = 8.5


def to_scene_xy(points: Any) -> FloatArray:
    """highway-env positions ``(..., 2)`` [m] -> Scene positions (reflected in the x axis)."""
    out = np.array(points, dtype=np.float64)
    out[..., 1] = 0.0 - out[..., 1]  # (0 - y: no -0.0)
    return out


def _sample_lane(lane: Any) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Centreline, left and right boundary ``(P, 2)`` [m] of a highway-env lane, Scene frame."""
    length = float(lane.length)
    n = int(min(MAX_LANE_POINTS, max(2, math.ceil(length / LANE_SPACING) + 1)))
    s = np.linspace(0.0, length, n)
    centre = np.empty((n, 2))
    left = np.empty((n, 2))
    right = np.empty((n, 2))
    for i, si in enumerate(s):
        half = 0.5 * float(lane.width_at(si))
        centre[i] = lane.position(si, 0.0)
        # highway-env's +lat is to the right of the driving direction as its screen shows it
        left[i] = lane.position(si, -half)
        right[i] = lane.position(si, half)
    return to_scene_xy(centre), to_scene_xy(left), to_scene_xy(right)


def _speed_limit(lane: Any) -> float:
    sl = getattr(lane, "speed_limit", None)
    return float(sl) if sl is not None and float(sl) > 0.0 else float("inf")


def _heading_change(a: FloatArray, b: FloatArray) -> float:
    """|heading change| [rad] from the end of polyline ``a`` to the start of ``b``."""
    da, db = a[-1] - a[-2], b[1] - b[0]
    return abs(math.atan2(da[0] * db[1] - da[1] * db[0], float(da @ db)))


def _build_lane_map(net: Any) -> LaneMap:
    indices: list[LaneIndex] = []
    for _from, tos in net.graph.items():
        for _to, lanes in tos.items():
            for i in range(len(lanes)):
                indices.append((_from, _to, i))
    ids = {idx: k for k, idx in enumerate(indices)}
    samples = {idx: _sample_lane(net.get_lane(idx)) for idx in indices}

    successors: dict[LaneIndex, list[LaneIndex]] = {idx: [] for idx in indices}
    for idx in indices:
        end = samples[idx][0][-1]
        candidates = [
            (idx[1], nxt, j)
            for nxt, lanes in net.graph.get(idx[1], {}).items()
            for j in range(len(lanes))
        ]
        by_road: dict[str, list[LaneIndex]] = {}
        for c in candidates:
            by_road.setdefault(c[1], []).append(c)
        connected: list[LaneIndex] = []
        for road in by_road.values():
            dist = [float(np.linalg.norm(samples[c][0][0] - end)) for c in road]
            touching = [c for c, d in zip(road, dist, strict=True) if d < _CONNECT_TOL]
            if touching:
                connected.extend(touching)
            elif min(dist) < _NEAR_TOL:
                # Roundabout entries and exits start a few metres off the ring's lane ends;
                # not a lane running back the way this one came (an intersection's exit and
                # the same arm's incoming lane lie 4 m apart: a U-turn, no successor)
                near = road[int(np.argmin(dist))]
                if _heading_change(samples[idx][0], samples[near][0]) < 0.5 * math.pi:
                    connected.append(near)
        successors[idx] = connected
    predecessors: dict[LaneIndex, list[LaneIndex]] = {idx: [] for idx in indices}
    for idx, succ in successors.items():
        for s in succ:
            predecessors[s].append(idx)

    out = []
    for idx in indices:
        lane = net.get_lane(idx)
        centre, left, right = samples[idx]
        mid = 0.5 * float(lane.length)
        p0 = lane.position(mid, 0.0)
        h0 = float(lane.heading_at(mid))
        # highway-env's +lat side: the right as its screen shows it, the Scene's right
        normal = np.array([-math.sin(h0), math.cos(h0)])
        left_nb: int | None = None
        right_nb: int | None = None
        for side in net.side_lanes(idx):
            other = net.get_lane(side)
            s_o, _ = other.local_coordinates(p0)
            s_o = float(np.clip(s_o, 0.0, other.length))
            if abs(float(wrap_angle(float(other.heading_at(s_o)) - h0))) > math.pi / 2:
                continue  # opposite direction
            offset = float(np.dot(other.position(s_o, 0.0) - p0, normal))
            if offset > 0.0:
                right_nb = ids[side]
            else:
                left_nb = ids[side]
        out.append(
            Lane(
                id=ids[idx],
                centerline=centre,
                left=left,
                right=right,
                speed_limit=_speed_limit(lane),
                successors=tuple(ids[s] for s in successors[idx]),
                predecessors=tuple(ids[p] for p in predecessors[idx]),
                left_neighbor=left_nb,
                right_neighbor=right_nb,
            )
        )
    return LaneMap(lanes=tuple(out), ids=ids, indices={k: idx for idx, k in ids.items()})


def lane_map(env: gym.Env[Any, Any]) -> LaneMap:
    """The :class:`LaneMap` of the env's current road network, built once per network."""
    net = _u(env).road.network
    cached = _LANE_CACHE.get(net)
    if cached is None:
        cached = _build_lane_map(net)
        _LANE_CACHE[net] = cached
    return cached


def route_destination(env: gym.Env[Any, Any]) -> str | None:
    """The destination node of the ego's route, or None (follow the current road)."""
    u = _u(env)
    name = type(u).__name__
    if name.startswith("IntersectionEnv"):
        return str(u.config.get("destination") or "o1")
    if name.startswith("RoundaboutEnv"):
        return "nxs"
    return None


def _next_index(net: Any, lanes: LaneMap, current: LaneIndex, next_to: str) -> LaneIndex:
    """The lane of road ``(current[1], next_to)`` that ``current`` continues into."""
    succ = [lanes.indices[s] for s in lanes.lane(lanes.ids[current]).successors]
    on_road = [s for s in succ if s[1] == next_to]
    if on_road:
        same = [s for s in on_road if s[2] == current[2]]
        return (same or on_road)[0]
    n = len(net.graph[current[1]][next_to])
    return (current[1], next_to, min(current[2], n - 1))


ROUTE_SWITCH_S = 15.0  # [m] the ego counts as still leaving a fork this far into its lane ...
ROUTE_SWITCH_DIST = 6.0  # [m] ... when the route's road out of that fork is this close


def _route_start(net: Any, current: LaneIndex, dest: str, xy: FloatArray) -> LaneIndex:
    """The lane the route starts from: ``current``, or the route's own road out of the same fork.

    highway-env's ``lane_index`` is the closest lane, which just after a fork can be the wrong
    branch while the ego is still turning into the right one (leaving a roundabout from the
    ring's end towards an exit that starts metres away). A route from that branch would send the
    ego round the ring again; instead, when ``current`` is off the shortest path from its fork,
    the ego is within ``ROUTE_SWITCH_S`` of the branch's start and a lane of the path's road is
    within ``ROUTE_SWITCH_DIST``, the route starts on that lane.
    """
    if current[0] == dest or current[1] == dest:
        return current
    try:
        path = net.shortest_path(current[0], dest)
    except (KeyError, ValueError):
        return current
    if len(path) < 2 or path[1] == current[1]:
        return current
    s, _ = net.get_lane(current).local_coordinates(xy)
    if float(s) > ROUTE_SWITCH_S:
        return current
    road = (current[0], path[1])
    lanes = net.graph.get(road[0], {}).get(road[1], [])
    best: tuple[float, LaneIndex] | None = None
    for i, lane in enumerate(lanes):
        d = float(lane.distance(xy))
        if d < ROUTE_SWITCH_DIST and (best is None or d < best[0]):
            best = (d, (road[0], road[1], i))
    return current if best is None else best[1]


def route_lane_ids(
    env: gym.Env[Any, Any],
    lane_index: LaneIndex | None = None,
    max_lanes: int = 30,
) -> tuple[int, ...]:
    """Lane ids from the ego's lane to the destination, in driving order.

    With a destination (intersection ``config["destination"]``, roundabout ``"nxs"``) the road
    sequence is ``net.shortest_path``; otherwise (highway, merge) the current lane's chain of
    successors is followed (the same lane index where the next road has it) until it ends or
    ``max_lanes`` lanes are listed.

    Args:
        env: the env.
        lane_index: start lane, default the ego's ``lane_index``.
        max_lanes: cap on the route's length.

    Returns:
        Lane ids of :func:`lane_map`; the first is the start lane.
    """
    u = _u(env)
    net = u.road.network
    lanes = lane_map(env)
    current: LaneIndex = tuple(lane_index or u.vehicle.lane_index)
    dest = route_destination(env)
    if dest is not None and lane_index is None:
        current = _route_start(net, current, dest, np.asarray(u.vehicle.position, dtype=float))
    route = [current]
    if dest is not None and current[1] != dest:
        path = net.shortest_path(current[1], dest)
        for nxt in path[1:]:
            current = _next_index(net, lanes, current, nxt)
            route.append(current)
            if len(route) >= max_lanes:
                break
    elif dest is None:
        seen = {current}
        while len(route) < max_lanes:
            succ = [lanes.indices[s] for s in lanes.lane(lanes.ids[current]).successors]
            if not succ:
                break
            same = [s for s in succ if s[2] == current[2]]
            current = (same or succ)[0]
            if current in seen:
                break
            seen.add(current)
            route.append(current)
    return tuple(lanes.ids[idx] for idx in route)


def _lane_polygon(lane: Any, s0: float, s1: float) -> FloatArray:
    """Polygon ``(P, 2)`` [m] of the lane between arc lengths ``s0`` and ``s1``, Scene frame."""
    n = int(max(2, min(50, math.ceil((s1 - s0) / LANE_SPACING) + 1)))
    s = np.linspace(s0, s1, n)
    side_a = [lane.position(si, 0.5 * lane.width_at(si)) for si in s]
    side_b = [lane.position(si, -0.5 * lane.width_at(si)) for si in s]
    return to_scene_xy(side_a + side_b[::-1])


_GOAL_CACHE: weakref.WeakKeyDictionary[Any, tuple[GoalRegion | None]] = weakref.WeakKeyDictionary()


def goal_region(env: gym.Env[Any, Any]) -> GoalRegion | None:
    """The env's goal (cached per road network), see :func:`_goal_region`."""
    net = _u(env).road.network
    cached = _GOAL_CACHE.get(net)
    if cached is None:
        cached = (_goal_region(env),)
        _GOAL_CACHE[net] = cached
    return cached[0]


def _goal_region(env: gym.Env[Any, Any]) -> GoalRegion | None:
    """The env's goal as a :class:`GoalRegion`, or None (highway: just drive on).

    intersection: the destination exit lane from 25 m (``has_arrived``'s exit distance) to its
    end; roundabout: the lanes ``('nx','nxs')`` and ``('nxs','nxr')``; merge: ``x > 370 m`` as a
    large rectangle.
    """
    u = _u(env)
    net = u.road.network
    lanes = lane_map(env)
    name = type(u).__name__
    if name.startswith("IntersectionEnv"):
        dest = route_destination(env)
        polys, ids = [], []
        for idx, k in lanes.ids.items():
            if idx[1] == dest and "il" in idx[0]:
                lane = net.get_lane(idx)
                s0 = min(25.0, 0.5 * float(lane.length))
                polys.append(_lane_polygon(lane, s0, float(lane.length)))
                ids.append(k)
        return GoalRegion(polygons=tuple(polys), lane_ids=tuple(ids)) if polys else None
    if name.startswith("RoundaboutEnv"):
        polys, ids = [], []
        for idx, k in lanes.ids.items():
            if (idx[0], idx[1]) in ROUNDABOUT_EXIT_LANES:
                lane = net.get_lane(idx)
                polys.append(_lane_polygon(lane, 0.0, float(lane.length)))
                ids.append(k)
        return GoalRegion(polygons=tuple(polys), lane_ids=tuple(ids)) if polys else None
    if name == "MergeEnv":
        x0, big = MERGE_X_GOAL, 1.0e4
        rect = np.array([[x0, -big], [x0 + big, -big], [x0 + big, big], [x0, big]])
        goal_ids = [k for idx, k in lanes.ids.items() if idx[0] == "c"]
        return GoalRegion(polygons=(rect,), lane_ids=tuple(goal_ids))
    return None


# --------------------------------------------------------------------------------------------
# scene


def _vehicle_state(v: Any) -> FloatArray:
    """``(4,)`` x [m], y [m], yaw [rad], v [m/s] of a highway-env vehicle or object, Scene frame."""
    return np.array(
        [
            float(v.position[0]),
            0.0 - float(v.position[1]),
            float(wrap_angle(0.0 - float(v.heading))),
            float(getattr(v, "speed", 0.0)),
        ]
    )


@dataclass
class SceneHistory:
    """Observed states of every vehicle over the last ``length`` policy steps.

    Vehicles are told apart by object identity (``id(vehicle)``, with the object kept so that a
    recycled id is never confused with a new vehicle) and get stable small integer ids, the ego
    included. Call :meth:`reset` at the start of every episode.

    Attributes:
        length: H, number of states kept per vehicle (the newest is "now").
    """

    length: int = 10
    _next_id: int = 0
    _ids: dict[int, tuple[Any, int]] = field(default_factory=dict)
    _states: dict[int, deque[FloatArray]] = field(default_factory=dict)
    _last_seen: dict[int, int] = field(default_factory=dict)
    _step: int = 0

    def __post_init__(self) -> None:
        if self.length < 1:
            raise ValueError(f"SceneHistory.length must be >= 1, got {self.length}")

    def reset(self) -> None:
        """Forget everything (new episode)."""
        self._next_id = 0
        self._ids.clear()
        self._states.clear()
        self._last_seen.clear()
        self._step = 0

    def agent_id(self, obj: Any) -> int:
        """Stable small integer id of a vehicle or object."""
        entry = self._ids.get(id(obj))
        if entry is not None and entry[0] is obj:
            return entry[1]
        k = self._next_id
        self._next_id += 1
        self._ids[id(obj)] = (obj, k)
        return k

    def observe(self, objs: list[Any]) -> list[int]:
        """Record the current state of ``objs`` (one policy step); returns their ids."""
        self._step += 1
        out = []
        for obj in objs:
            k = self.agent_id(obj)
            buf = self._states.get(k)
            if buf is None:
                buf = deque(maxlen=self.length)
                self._states[k] = buf
            buf.append(_vehicle_state(obj))
            self._last_seen[k] = self._step
            out.append(k)
        stale = [k for k, s in self._last_seen.items() if self._step - s > self.length]
        if stale:
            gone = set(stale)
            for key in [key for key, (_, k) in self._ids.items() if k in gone]:
                del self._ids[key]
            for k in stale:
                del self._states[k]
                del self._last_seen[k]
        return out

    def window(self, agent_id: int) -> tuple[FloatArray, np.ndarray]:
        """``(H, 4)`` states oldest first (the last row is now) and ``(H,)`` validity."""
        hist = np.zeros((self.length, 4))
        valid = np.zeros(self.length, dtype=bool)
        buf = self._states.get(agent_id)
        if buf:
            n = len(buf)
            hist[self.length - n :] = np.asarray(buf)
            valid[self.length - n :] = True
        return hist, valid


def _agent_kind(obj: Any) -> AgentKind:
    from highway_env.vehicle.kinematics import Vehicle

    return AgentKind.CAR if isinstance(obj, Vehicle) else AgentKind.STATIC


def scene_from_env(env: gym.Env, history: SceneHistory) -> Scene:
    """The :class:`Scene` of the env's current policy step.

    Records the current states in ``history`` first (call it exactly once per policy step).
    Agents are every vehicle of ``road.vehicles`` except the ego (kind CAR) and every collidable
    ``road.objects`` entry (kind STATIC, speed 0). Lanes are the whole (cached) network; the
    route is :func:`route_lane_ids`; the speed limit is the ego lane's.

    Args:
        env: a highway-env env (wrapped or not).
        history: the episode's :class:`SceneHistory`.

    Returns:
        The scene at ``t = env.unwrapped.time`` [s] with ``dt`` = policy period [s].
    """
    u = _u(env)
    road = u.road
    ego = u.vehicle
    others = [v for v in road.vehicles if v is not ego]
    objects = [o for o in road.objects if getattr(o, "collidable", True)]
    all_objs = [ego, *others, *objects]
    ids = history.observe(all_objs)

    ego_hist, ego_valid = history.window(ids[0])
    # EgoState.history ends one step before now.
    ego_hist = np.concatenate((np.zeros((1, 4)), ego_hist[:-1]))
    ego_valid = np.concatenate(([False], ego_valid[:-1]))
    action = getattr(ego, "action", None) or {}
    ego_state = EgoState(
        state=_vehicle_state(ego),
        length=float(ego.LENGTH),
        width=float(ego.WIDTH),
        accel=float(action["acceleration"]) if "acceleration" in action else None,
        steer=0.0 - float(action.get("steering", 0.0)),  # highway-env's steering, mirrored
        history=ego_hist,
        history_valid=ego_valid,
    )

    n = len(all_objs) - 1
    boxes = np.empty((n, 5))
    velocity = np.empty(n)
    kinds = np.empty(n, dtype=np.int64)
    hist = np.empty((n, history.length, 4))
    valid = np.empty((n, history.length), dtype=bool)
    for j, (obj, k) in enumerate(zip(all_objs[1:], ids[1:], strict=True)):
        st = _vehicle_state(obj)
        boxes[j] = (st[0], st[1], st[2], float(obj.LENGTH), float(obj.WIDTH))
        velocity[j] = st[StateIdx.V]
        kinds[j] = _agent_kind(obj)
        hist[j], valid[j] = history.window(k)
    agents = Agents(
        ids=np.asarray(ids[1:], dtype=np.int64),
        kinds=kinds,
        boxes=boxes,
        velocity=velocity,
        history=hist,
        history_valid=valid,
    )

    lanes = lane_map(env)
    ego_lane = u.road.network.get_lane(ego.lane_index)
    return Scene(
        t=float(u.time),
        dt=env_dt(env),
        ego=ego_state,
        agents=agents,
        lanes=lanes.lanes,
        route=route_lane_ids(env),
        goal=goal_region(env),
        speed_limit=_speed_limit(ego_lane),
    )


# --------------------------------------------------------------------------------------------
# control


def to_action(accel: float, steer: float) -> np.ndarray:
    """(acceleration [m/s^2], steering [rad]) -> ``ContinuousAction`` input ``(2,)`` in [-1, 1].

    ``steer`` is in the Scene frame (positive turns towards +y of the Scene, i.e. left); the
    action carries highway-env's ``-steer`` (the Scene is its frame reflected in the x axis,
    module docstring).
    """
    return np.clip(
        np.array([accel / ACCEL_LIMIT, -steer / STEER_LIMIT], dtype=np.float32), -1.0, 1.0
    )


@dataclass
class TrackingController:
    """Tracks a planned :class:`Trajectory` on highway-env's CG kinematic bicycle.

    Longitudinal: the planned acceleration (feed-forward) plus a P term on the speed error
    predicted ``preview_s`` ahead. Lateral: pure pursuit of the planned path from the rear axle
    (``L / 2`` behind the centre in highway-env's model, ``beta = atan(tan(delta) / 2)``,
    yaw rate ``v sin(beta) / (L / 2)``), whose velocity points along the heading and whose path
    curvature is ``tan(delta) / L``; the look-ahead is ``max(lookahead_min, lookahead_time * v)``
    and is shifted inside curves by the centre's off-tracking. Steering is limited to
    ``steer_limit`` and to a lateral acceleration of ``max_lat_accel`` at the current speed;
    acceleration to ``+-accel_limit`` and so that the speed never drops below 0 within one
    ``hold_dt``.

    Attributes:
        hold_dt: [s] how long a command is held (the env's policy period).
        wheelbase: [m] L of the bicycle (highway-env: 5 m, CG at L/2).
        accel_limit: [m/s^2] |acceleration| bound.
        steer_limit: [rad] |steering| bound.
        max_lat_accel: [m/s^2] lateral acceleration the steering limit allows at speed.
        kp_speed: [1/s] gain on the previewed speed error.
        preview_s: [s] speed-error preview.
        lookahead_min: [m] minimum pure-pursuit look-ahead distance.
        lookahead_time: [s] look-ahead distance per speed.
    """

    hold_dt: float = 0.1
    wheelbase: float = VEHICLE_LENGTH
    accel_limit: float = ACCEL_LIMIT
    steer_limit: float = STEER_LIMIT
    max_lat_accel: float = 9.0
    kp_speed: float = 1.5
    preview_s: float = 0.2
    lookahead_min: float = 4.0
    lookahead_time: float = 0.4
    _steer: float = 0.0

    def reset(self) -> None:
        """Forget the last steering command (new episode)."""
        self._steer = 0.0

    def max_steer(self, speed: float) -> float:
        """Steering bound [rad] at ``speed`` [m/s] from ``max_lat_accel`` and ``steer_limit``."""
        v2 = max(speed * speed, 1e-6)
        sin_beta = min(1.0, self.max_lat_accel / v2 * 0.5 * self.wheelbase)
        delta = math.atan(2.0 * math.tan(math.asin(sin_beta))) if sin_beta < 1.0 else math.pi / 2
        return min(self.steer_limit, delta)

    def control(
        self, trajectory: Trajectory, state: FloatArray, t_since_plan: float = 0.0
    ) -> tuple[float, float]:
        """Command for the next ``hold_dt``.

        Args:
            trajectory: the plan; ``states (T+1, 4)`` [x, y, yaw, v], ``controls (T, 2)``
                [accel, steer] at ``dt`` [s], ``states[0]`` at the time it was planned.
            state: ``(4,)`` current ego x [m], y [m], yaw [rad], v [m/s].
            t_since_plan: [s] time elapsed since ``states[0]``.

        Returns:
            (acceleration [m/s^2], steering angle [rad]), within the limits.
        """
        states = np.asarray(trajectory.states)
        times = np.arange(states.shape[0]) * trajectory.dt
        v = float(state[StateIdx.V])

        # longitudinal
        a_ff = float(
            np.interp(
                t_since_plan,
                times[:-1],
                trajectory.controls[:, 0],
                right=float(trajectory.controls[-1, 0]),
            )
        )
        v_ref = float(np.interp(t_since_plan + self.preview_s, times, states[:, StateIdx.V]))
        accel = a_ff + self.kp_speed * (v_ref - (v + a_ff * self.preview_s))
        accel = float(np.clip(accel, -self.accel_limit, self.accel_limit))
        accel = max(accel, -max(v, 0.0) / self.hold_dt)  # never brake into reverse

        # lateral
        steer = self._pure_pursuit(states, state)
        bound = self.max_steer(v)
        steer = float(np.clip(steer, -bound, bound))
        self._steer = steer
        return accel, steer

    def _pure_pursuit(self, states: FloatArray, state: FloatArray) -> float:
        path = states[:, :2]
        seg = np.diff(path, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        if float(seg_len.sum()) < 0.5:
            # Standing plan: no path to pursue; align the wheels with the planned heading.
            return 0.0
        yaw0 = float(state[StateIdx.YAW])
        rear = np.asarray(state[:2], dtype=np.float64) - 0.5 * self.wheelbase * np.array(
            [math.cos(yaw0), math.sin(yaw0)]
        )
        # Project the centre onto the planned (centre) path; the look-ahead point is taken from
        # there, and pursued from the rear axle, whose velocity is along the heading.
        pos = np.asarray(state[:2], dtype=np.float64)
        rel = pos - path[:-1]
        with np.errstate(invalid="ignore", divide="ignore"):
            u = np.clip(np.sum(rel * seg, axis=1) / np.maximum(seg_len**2, 1e-12), 0.0, 1.0)
        proj = path[:-1] + u[:, None] * seg
        i = int(np.argmin(np.linalg.norm(proj - pos, axis=1)))
        cum = np.concatenate(([0.0], np.cumsum(seg_len)))
        s_here = cum[i] + u[i] * seg_len[i]

        v = max(float(state[StateIdx.V]), 0.0)
        ld = max(self.lookahead_min, self.lookahead_time * v)
        s_target = s_here + ld
        if s_target <= cum[-1]:
            j = int(np.searchsorted(cum, s_target, side="right") - 1)
            j = min(j, seg.shape[0] - 1)
            frac = (s_target - cum[j]) / max(seg_len[j], 1e-12)
            target = path[j] + frac * seg[j]
            # Off-tracking: on a curve of curvature kappa the centre runs outside the rear axle's
            # circle by ~kappa lr^2 / 2; aim the rear axle that much inside the path.
            lo, hi = max(j - 2, 0), min(j + 3, seg.shape[0])
            length = float(seg_len[lo:hi].sum())
            if length > 0.5:
                dyaw = float(wrap_angle(float(states[hi, StateIdx.YAW] - states[lo, StateIdx.YAW])))
                kappa = dyaw / length
                tangent = seg[j] / max(seg_len[j], 1e-12)
                normal = np.array([-tangent[1], tangent[0]])
                target = target + 0.5 * kappa * (0.5 * self.wheelbase) ** 2 * normal
        else:  # extend the path straight along its final heading
            yaw_end = float(states[-1, StateIdx.YAW])
            target = path[-1] + (s_target - cum[-1]) * np.array(
                [math.cos(yaw_end), math.sin(yaw_end)]
            )

        d = target - rear
        dist = float(np.hypot(d[0], d[1]))
        if dist < 1e-6:
            return self._steer
        alpha = float(wrap_angle(math.atan2(d[1], d[0]) - yaw0))
        # The rear axle moves along the heading with curvature tan(delta) / L.
        return math.atan(2.0 * self.wheelbase * math.sin(alpha) / dist)
