"""Data types of one planning cycle (the contracts between the stages).

Every type is a frozen, slotted dataclass that validates in ``__post_init__``: shapes, dtypes and
finiteness are checked, arrays are copied to ``float64`` and made read-only, and a failure raises
:class:`ValidationError` naming the field. Positions are the vehicle's geometric centre, yaw is
counter-clockwise from +x in rad, speeds in m/s, times in s; all arrays are in the scene's frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum, StrEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


class ValidationError(ValueError):
    """A type was constructed from bad data; the message names the field."""


class StateIdx(IntEnum):
    """Last axis of a state array ``(..., 4)``."""

    X = 0  # [m]
    Y = 1  # [m]
    YAW = 2  # [rad]
    V = 3  # [m/s]


class CtrlIdx(IntEnum):
    """Last axis of a control array ``(..., 2)``."""

    ACCEL = 0  # [m/s^2]
    STEER = 1  # [rad] steering angle


class BoxIdx(IntEnum):
    """Last axis of an oriented box array ``(..., 5)``."""

    X = 0  # [m] centre
    Y = 1  # [m] centre
    YAW = 2  # [rad]
    LENGTH = 3  # [m]
    WIDTH = 4  # [m]


class AgentKind(IntEnum):
    """What an agent is; CommonRoad's and highway-env's classes map onto these in the adapters."""

    UNKNOWN = 0
    CAR = 1
    TRUCK = 2
    BUS = 3
    MOTORCYCLE = 4
    BICYCLE = 5
    PEDESTRIAN = 6
    STATIC = 7

    @property
    def vulnerable(self) -> bool:
        """Pedestrians, cyclists and motorcyclists get wider safety margins."""
        return self in VULNERABLE_KINDS


VULNERABLE_KINDS = (AgentKind.PEDESTRIAN, AgentKind.BICYCLE, AgentKind.MOTORCYCLE)
"""The kinds :attr:`AgentKind.vulnerable` names (for ``np.isin`` over arrays of kinds)."""


class TrafficLightState(StrEnum):
    """State of the light that governs a stop line at the scene's time."""

    RED = "red"
    RED_YELLOW = "red_yellow"
    YELLOW = "yellow"
    GREEN = "green"
    INACTIVE = "inactive"

    @property
    def must_stop(self) -> bool:
        """Red, red-yellow and yellow mean: stop at the line if you can."""
        return self in (
            TrafficLightState.RED,
            TrafficLightState.RED_YELLOW,
            TrafficLightState.YELLOW,
        )


class MetaAction(StrEnum):
    """Closed vocabulary of the slow pathway's high-level plan."""

    KEEP_LANE = "KEEP_LANE"
    ACCELERATE = "ACCELERATE"
    DECELERATE = "DECELERATE"
    STOP = "STOP"
    YIELD = "YIELD"
    LANE_CHANGE_LEFT = "LANE_CHANGE_LEFT"
    LANE_CHANGE_RIGHT = "LANE_CHANGE_RIGHT"
    TURN_LEFT = "TURN_LEFT"
    TURN_RIGHT = "TURN_RIGHT"
    GO_STRAIGHT = "GO_STRAIGHT"
    WAIT = "WAIT"


class Pathway(StrEnum):
    """Which pathway produced the plan of a cycle."""

    FAST = "fast"
    FAST_WITH_FEEDBACK = "fast_with_feedback"
    FALLBACK = "fallback"


# --------------------------------------------------------------------------------------------
# validation helpers


def _array(
    name: str,
    value: Any,
    shape: tuple[int | None, ...],
    *,
    dtype: type = np.float64,
    finite: bool = True,
) -> NDArray[Any]:
    """Copy ``value`` to a read-only array of ``dtype`` and check its shape (None = any size)."""
    try:
        arr: NDArray[Any] = np.array(value, dtype=dtype, copy=True)
    except (TypeError, ValueError) as exc:
        raise ValidationError(f"{name}: cannot convert to {np.dtype(dtype).name} array ({exc})")
    if arr.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        want_s = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValidationError(f"{name}: expected shape {want_s}, got {arr.shape}")
    if finite and arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ValidationError(f"{name}: non-finite value at index {tuple(int(i) for i in bad)}")
    arr.setflags(write=False)
    return arr


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise ValidationError(f"{name}: must be finite and > 0, got {value!r}")
    return v


def _of_type(name: str, value: Any, cls: type) -> None:
    if not isinstance(value, cls):
        raise ValidationError(f"{name}: expected a {cls.__name__}, got {type(value).__name__}")


def _set(obj: Any, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


def wrap_angle(angle: Any) -> Any:
    """Wrap angles [rad] to (-pi, pi]."""
    wrapped = np.pi - np.mod(np.pi - np.asarray(angle, dtype=np.float64), 2.0 * np.pi)
    return wrapped if np.ndim(wrapped) else float(wrapped)


# --------------------------------------------------------------------------------------------
# scene


@dataclass(frozen=True, slots=True)
class EgoState:
    """The ego vehicle now and in the past.

    Attributes:
        state: ``(4,)`` x [m], y [m], yaw [rad], v [m/s] of the geometric centre.
        length: [m] bounding-box length.
        width: [m] bounding-box width.
        accel: [m/s^2] current longitudinal acceleration, None if unknown (the planner's jerk
            continuity then starts from the plan alone: a guessed 0 would pull every first step
            towards coasting and weaken braking from cycle to cycle).
        steer: [rad] current steering angle (0 if unknown).
        history: ``(H, 4)`` past states, oldest first, the last row is one step before now.
        history_valid: ``(H,)`` which history rows were observed.
    """

    state: FloatArray
    length: float
    width: float
    accel: float | None = None
    steer: float = 0.0
    history: FloatArray = field(default_factory=lambda: np.zeros((0, 4)))
    history_valid: BoolArray = field(default_factory=lambda: np.zeros((0,), dtype=bool))

    def __post_init__(self) -> None:
        _set(self, "state", _array("ego.state", self.state, (4,)))
        _set(self, "length", _positive("ego.length", self.length))
        _set(self, "width", _positive("ego.width", self.width))
        for name in ("accel", "steer"):
            if name == "accel" and self.accel is None:
                continue
            v = float(getattr(self, name))
            if not np.isfinite(v):
                raise ValidationError(f"ego.{name}: non-finite value {v}")
            _set(self, name, v)
        hist = _array("ego.history", self.history, (None, 4))
        _set(self, "history", hist)
        _set(
            self,
            "history_valid",
            _array("ego.history_valid", self.history_valid, (hist.shape[0],), dtype=np.bool_),
        )


@dataclass(frozen=True, slots=True)
class Agents:
    """Other traffic participants at the scene's time, as a struct of arrays.

    Attributes:
        ids: ``(N,)`` integer ids, unique, stable across cycles.
        kinds: ``(N,)`` :class:`AgentKind` values.
        boxes: ``(N, 5)`` x [m], y [m], yaw [rad], length [m], width [m] now.
        velocity: ``(N,)`` [m/s] speed along the heading now.
        history: ``(N, H, 4)`` past x, y, yaw, v, oldest first; the last row is now.
        history_valid: ``(N, H)`` which history entries were observed (no NaN padding).
        future: ``(N, F, 4)`` or None. The *recorded* future, a privileged input that only the
            ``recorded`` prediction may use; rows beyond a recording's end are invalid.
        future_valid: ``(N, F)`` which future entries exist.
    """

    ids: IntArray
    kinds: IntArray
    boxes: FloatArray
    velocity: FloatArray
    history: FloatArray
    history_valid: BoolArray
    future: FloatArray | None = None
    future_valid: BoolArray | None = None

    def __post_init__(self) -> None:
        ids = _array("agents.ids", self.ids, (None,), dtype=np.int64)
        n = ids.shape[0]
        if len(np.unique(ids)) != n:
            raise ValidationError("agents.ids: ids must be unique")
        _set(self, "ids", ids)
        kinds = _array("agents.kinds", self.kinds, (n,), dtype=np.int64)
        if n and (kinds.min() < 0 or kinds.max() > max(AgentKind)):
            raise ValidationError("agents.kinds: values must be AgentKind members")
        _set(self, "kinds", kinds)
        boxes = _array("agents.boxes", self.boxes, (n, 5))
        if n and np.any(boxes[:, BoxIdx.LENGTH : BoxIdx.WIDTH + 1] <= 0.0):
            raise ValidationError("agents.boxes: length and width must be > 0")
        _set(self, "boxes", boxes)
        _set(self, "velocity", _array("agents.velocity", self.velocity, (n,)))
        hist = _array("agents.history", self.history, (n, None, 4))
        _set(self, "history", hist)
        _set(
            self,
            "history_valid",
            _array("agents.history_valid", self.history_valid, (n, hist.shape[1]), dtype=np.bool_),
        )
        if (self.future is None) != (self.future_valid is None):
            raise ValidationError("agents.future: future and future_valid go together")
        if self.future is not None:
            fut = _array("agents.future", self.future, (n, None, 4))
            _set(self, "future", fut)
            _set(
                self,
                "future_valid",
                _array("agents.future_valid", self.future_valid, (n, fut.shape[1]), dtype=np.bool_),
            )

    @property
    def n(self) -> int:
        """Number of agents N."""
        return int(self.ids.shape[0])

    @staticmethod
    def empty(history_len: int = 1) -> Agents:
        """No agents."""
        return Agents(
            ids=np.zeros(0, dtype=np.int64),
            kinds=np.zeros(0, dtype=np.int64),
            boxes=np.zeros((0, 5)),
            velocity=np.zeros(0),
            history=np.zeros((0, history_len, 4)),
            history_valid=np.zeros((0, history_len), dtype=bool),
        )


@dataclass(frozen=True, slots=True)
class Lane:
    """One lane (CommonRoad lanelet, highway-env lane) as polylines in driving direction.

    Attributes:
        id: unique lane id.
        centerline: ``(P, 2)`` [m] points, P >= 2, in driving direction.
        left: ``(P, 2)`` [m] left boundary (same P as the centreline).
        right: ``(P, 2)`` [m] right boundary.
        speed_limit: [m/s], ``inf`` where none is signed.
        successors: ids of lanes this one continues into.
        predecessors: ids of lanes leading into this one.
        left_neighbor: id of the adjacent lane on the left in the same direction, or None.
        right_neighbor: id of the adjacent lane on the right in the same direction, or None.
    """

    id: int
    centerline: FloatArray
    left: FloatArray
    right: FloatArray
    speed_limit: float = float("inf")
    successors: tuple[int, ...] = ()
    predecessors: tuple[int, ...] = ()
    left_neighbor: int | None = None
    right_neighbor: int | None = None

    def __post_init__(self) -> None:
        c = _array(f"lane[{self.id}].centerline", self.centerline, (None, 2))
        if c.shape[0] < 2 or not np.any(c != c[0]):
            raise ValidationError(f"lane[{self.id}].centerline: needs at least 2 distinct points")
        _set(self, "centerline", c)
        _set(self, "left", _array(f"lane[{self.id}].left", self.left, (c.shape[0], 2)))
        _set(self, "right", _array(f"lane[{self.id}].right", self.right, (c.shape[0], 2)))
        sl = float(self.speed_limit)
        if np.isnan(sl) or sl <= 0.0:
            raise ValidationError(f"lane[{self.id}].speed_limit: must be > 0 or inf, got {sl}")
        _set(self, "speed_limit", sl)
        _set(self, "successors", tuple(int(s) for s in self.successors))
        _set(self, "predecessors", tuple(int(s) for s in self.predecessors))


@dataclass(frozen=True, slots=True)
class StopLine:
    """A line the ego must not cross while ``active``.

    Attributes:
        lane_id: the lane it belongs to.
        points: ``(2, 2)`` [m] the line's end points.
        light: state of the governing traffic light, or None for an unsignalled line (stop sign).
        light_id: id of that traffic light, or None.
    """

    lane_id: int
    points: FloatArray
    light: TrafficLightState | None = None
    light_id: int | None = None

    def __post_init__(self) -> None:
        _set(self, "points", _array(f"stop_line[{self.lane_id}].points", self.points, (2, 2)))
        if self.light is not None and not isinstance(self.light, TrafficLightState):
            raise ValidationError(f"stop_line[{self.lane_id}].light: not a TrafficLightState")

    @property
    def active(self) -> bool:
        """True when the ego has to stop at it now."""
        return self.light is None or self.light.must_stop


@dataclass(frozen=True, slots=True)
class GoalRegion:
    """Where and when the ego should arrive; every interval is closed, None = unconstrained.

    Attributes:
        polygons: tuple of ``(P, 2)`` [m] polygons; reaching any one counts. Empty = anywhere.
        time: (t_min, t_max) [s] in scene time.
        velocity: (v_min, v_max) [m/s].
        yaw: (yaw_min, yaw_max) [rad].
        lane_ids: lanes that lie in the goal region (for routing), may be empty.
    """

    polygons: tuple[FloatArray, ...] = ()
    time: tuple[float, float] | None = None
    velocity: tuple[float, float] | None = None
    yaw: tuple[float, float] | None = None
    lane_ids: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        polys = []
        for i, p in enumerate(self.polygons):
            arr = _array(f"goal.polygons[{i}]", p, (None, 2))
            if arr.shape[0] < 3:
                raise ValidationError(f"goal.polygons[{i}]: needs at least 3 vertices")
            polys.append(arr)
        _set(self, "polygons", tuple(polys))
        for name in ("time", "velocity", "yaw"):
            iv = getattr(self, name)
            if iv is None:
                continue
            lo, hi = float(iv[0]), float(iv[1])
            if np.isnan(lo) or np.isnan(hi) or lo > hi:
                raise ValidationError(f"goal.{name}: bad interval ({lo}, {hi})")
            _set(self, name, (lo, hi))
        _set(self, "lane_ids", tuple(int(i) for i in self.lane_ids))


@dataclass(frozen=True, slots=True)
class Scene:
    """Everything the planner may observe at time ``t``.

    Attributes:
        t: [s] scene time.
        dt: [s] the world's step (CommonRoad file's dt, highway-env policy period).
        ego: the ego vehicle.
        agents: other traffic participants.
        lanes: the lane graph near the ego.
        route: lane ids from the ego's lane towards the goal, in order (may be empty).
        stop_lines: stop lines with their traffic-light state at ``t``.
        goal: goal region, or None (drive on along the route).
        speed_limit: [m/s] limit at the ego's position, ``inf`` where none.
    """

    t: float
    dt: float
    ego: EgoState
    agents: Agents
    lanes: tuple[Lane, ...] = ()
    route: tuple[int, ...] = ()
    stop_lines: tuple[StopLine, ...] = ()
    goal: GoalRegion | None = None
    speed_limit: float = float("inf")

    def __post_init__(self) -> None:
        t = float(self.t)
        if not np.isfinite(t):
            raise ValidationError(f"scene.t: non-finite value {t}")
        _set(self, "t", t)
        _set(self, "dt", _positive("scene.dt", self.dt))
        _of_type("scene.ego", self.ego, EgoState)
        _of_type("scene.agents", self.agents, Agents)
        _set(self, "lanes", tuple(self.lanes))
        for i, lane in enumerate(self.lanes):
            _of_type(f"scene.lanes[{i}]", lane, Lane)
        ids = [lane.id for lane in self.lanes]
        if len(set(ids)) != len(ids):
            raise ValidationError("scene.lanes: lane ids must be unique")
        known = set(ids)
        _set(self, "route", tuple(int(r) for r in self.route))
        missing = [r for r in self.route if r not in known]
        if missing:
            raise ValidationError(f"scene.route: lane ids {missing} are not in scene.lanes")
        _set(self, "stop_lines", tuple(self.stop_lines))
        for i, line in enumerate(self.stop_lines):
            _of_type(f"scene.stop_lines[{i}]", line, StopLine)
        if self.goal is not None:
            _of_type("scene.goal", self.goal, GoalRegion)
        sl = float(self.speed_limit)
        if np.isnan(sl) or sl <= 0.0:
            raise ValidationError(f"scene.speed_limit: must be > 0 or inf, got {sl}")
        _set(self, "speed_limit", sl)

    def lane(self, lane_id: int) -> Lane:
        """The lane with this id; KeyError if the scene has none."""
        for lane in self.lanes:
            if lane.id == lane_id:
                return lane
        raise KeyError(f"scene has no lane {lane_id}")


# --------------------------------------------------------------------------------------------
# trajectories and results


@dataclass(frozen=True, slots=True)
class Trajectory:
    """One trajectory: ``states (T+1, 4)`` [x, y, yaw, v], ``controls (T, 2)`` [accel, steer].

    ``states[0]`` is the state at the scene's time; over the step from ``states[i]`` to
    ``states[i+1]`` (``dt`` seconds) the acceleration ``controls[i, 0]`` is held and the
    steering angle moves linearly from ``controls[i, 1]`` (the angle at ``states[i]``) to the
    next step's angle (held over the last step; ``solvers.dynamics.steer_rates``).
    """

    states: FloatArray
    controls: FloatArray
    dt: float

    def __post_init__(self) -> None:
        s = _array("trajectory.states", self.states, (None, 4))
        if s.shape[0] < 2:
            raise ValidationError("trajectory.states: needs at least 2 states (T >= 1)")
        _set(self, "states", s)
        _set(self, "controls", _array("trajectory.controls", self.controls, (s.shape[0] - 1, 2)))
        _set(self, "dt", _positive("trajectory.dt", self.dt))

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return int(self.controls.shape[0])


@dataclass(frozen=True, slots=True)
class Candidates:
    """K trajectories: ``states (K, T+1, 4)``, ``controls (K, T, 2)``, ``source (K,)`` labels."""

    states: FloatArray
    controls: FloatArray
    dt: float
    source: tuple[str, ...]

    def __post_init__(self) -> None:
        s = _array("candidates.states", self.states, (None, None, 4))
        if s.shape[0] < 1 or s.shape[1] < 2:
            raise ValidationError(f"candidates.states: need K >= 1 and T >= 1, got shape {s.shape}")
        _set(self, "states", s)
        _set(
            self,
            "controls",
            _array("candidates.controls", self.controls, (s.shape[0], s.shape[1] - 1, 2)),
        )
        _set(self, "dt", _positive("candidates.dt", self.dt))
        src = tuple(str(x) for x in self.source)
        if len(src) != s.shape[0]:
            raise ValidationError(
                f"candidates.source: expected {s.shape[0]} labels, got {len(src)}"
            )
        _set(self, "source", src)

    @property
    def k(self) -> int:
        """Number of candidates K."""
        return int(self.states.shape[0])

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return int(self.controls.shape[1])

    def __getitem__(self, i: int) -> Trajectory:
        return Trajectory(self.states[i], self.controls[i], self.dt)


_PLANNING_FLAGS = (
    "pedestrian_ahead",
    "cyclist_nearby",
    "red_light",
    "stop_line_ahead",
    "lead_vehicle_slow",
    "lane_blocked",
    "merging_traffic",
    "oncoming_traffic",
    "speed_limit_exceeded",
    "goal_near",
)


@dataclass(frozen=True, slots=True)
class PlanningState:
    """The slow pathway's binary planning-state vector, named flags in a fixed order."""

    pedestrian_ahead: bool = False
    cyclist_nearby: bool = False
    red_light: bool = False
    stop_line_ahead: bool = False
    lead_vehicle_slow: bool = False
    lane_blocked: bool = False
    merging_traffic: bool = False
    oncoming_traffic: bool = False
    speed_limit_exceeded: bool = False
    goal_near: bool = False

    def __post_init__(self) -> None:
        for name in _PLANNING_FLAGS:
            if not isinstance(getattr(self, name), bool | np.bool_):
                raise ValidationError(f"planning_state.{name}: must be a bool")
            _set(self, name, bool(getattr(self, name)))

    @staticmethod
    def names() -> tuple[str, ...]:
        """Flag names in vector order."""
        return _PLANNING_FLAGS

    def to_array(self) -> NDArray[np.float64]:
        """``(d_P,)`` 0/1 vector in :meth:`names` order."""
        return np.array([float(getattr(self, n)) for n in _PLANNING_FLAGS])

    @classmethod
    def from_array(cls, vec: Any) -> PlanningState:
        """Inverse of :meth:`to_array` (entries > 0.5 are True)."""
        arr = np.asarray(vec, dtype=np.float64).reshape(-1)
        if arr.shape[0] != len(_PLANNING_FLAGS):
            raise ValidationError(
                f"planning_state: expected {len(_PLANNING_FLAGS)} entries, got {arr.shape[0]}"
            )
        return cls(**{n: bool(v > 0.5) for n, v in zip(_PLANNING_FLAGS, arr, strict=True)})


@dataclass(frozen=True, slots=True)
class Feedback:
    """A validated slow-pathway answer, active from the next cycle until ``expires_at`` [s]."""

    meta_actions: tuple[MetaAction, ...]
    planning_state: PlanningState
    v_target: float | None
    expires_at: float
    justification: str = ""
    source: str = ""

    def __post_init__(self) -> None:
        acts = []
        for a in self.meta_actions:
            try:
                acts.append(MetaAction(a))
            except ValueError:
                raise ValidationError(f"feedback.meta_actions: unknown meta-action {a!r}")
        _set(self, "meta_actions", tuple(acts))
        _of_type("feedback.planning_state", self.planning_state, PlanningState)
        if self.v_target is not None:
            v = float(self.v_target)
            if not np.isfinite(v) or v < 0.0:
                raise ValidationError(f"feedback.v_target: must be finite and >= 0, got {v}")
            _set(self, "v_target", v)
        if np.isnan(float(self.expires_at)):
            raise ValidationError("feedback.expires_at: NaN")

    def active(self, t: float) -> bool:
        """True while ``t`` [s] is before expiry."""
        return t < self.expires_at


class CandidateStatus(IntEnum):
    """Per-candidate outcome of smoothing and checking (``PlanResult.status``)."""

    OK = 0
    INACCURATE = 1
    INFEASIBLE = 2
    MAX_ITER = 3
    NON_FINITE = 4
    COLLISION = 5
    OFFROAD = 6
    NOT_SMOOTHED = 7
    BOUND_VIOLATION = 8  # the solver's trajectory breaks a vehicle bound (never chosen)
    CLIPPED = 9  # the smoother's last resort: its QPs' inputs clipped to the vehicle bounds
    # (SmoothResult.clipped; within every vehicle bound, not the QP's solution; usable)


@dataclass(frozen=True, slots=True)
class PlanResult:
    """Output of one planning cycle.

    Attributes:
        trajectory: the chosen trajectory, starting at the scene's ego state.
        candidates: all K candidates as scored (smoothed where a smoother ran).
        scores: ``(K,)`` reward per candidate, higher is better (``-inf`` for rejected).
        score_terms: ``(K, n_terms)`` named cost terms, columns named by ``term_names``.
        term_names: names of the ``score_terms`` columns.
        uncertainty: ``(K,)`` Laplace scale b of each candidate's reward.
        status: ``(K,)`` :class:`CandidateStatus` values.
        chosen: index of the chosen candidate, or -1 when the fallback was used.
        pathway: which pathway produced the plan.
        switch_reason: why the slow pathway was (or was not) asked, e.g. ``low_reward``.
        ask_slow: whether this cycle requested the slow pathway.
        timings_s: wall time per stage [s].
    """

    trajectory: Trajectory
    candidates: Candidates
    scores: FloatArray
    score_terms: FloatArray
    term_names: tuple[str, ...]
    uncertainty: FloatArray
    status: IntArray
    chosen: int
    pathway: Pathway
    switch_reason: str
    ask_slow: bool
    timings_s: dict[str, float]

    def __post_init__(self) -> None:
        k = self.candidates.k
        _set(self, "scores", _array("plan.scores", self.scores, (k,), finite=False))
        if np.any(np.isnan(self.scores)):
            raise ValidationError("plan.scores: NaN score")
        _set(
            self,
            "score_terms",
            _array("plan.score_terms", self.score_terms, (k, len(self.term_names))),
        )
        _set(self, "uncertainty", _array("plan.uncertainty", self.uncertainty, (k,)))
        _set(self, "status", _array("plan.status", self.status, (k,), dtype=np.int64))
        if not -1 <= int(self.chosen) < k:
            raise ValidationError(f"plan.chosen: {self.chosen} out of range for K={k}")
