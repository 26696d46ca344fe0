"""Constraint library: dataclasses with a pure ``evaluate`` returning per-step violations.

Every constraint takes centre-referenced trajectories, states ``(K, T+1, 4)`` = x [m], y [m],
yaw [rad], v [m/s] and controls ``(K, T, 2)`` = accel [m/s^2], steering angle [rad] (the angle
at state i, moving linearly to the next over the step, held over the last one), and returns a
violation array ``>= 0`` (0 = satisfied) of shape ``(K, T+1)`` for state constraints or
``(K, T)`` for control constraints, in the constraint's own unit.

The smoother (:mod:`solvers.qp_smoother`) and the refiner (:mod:`solvers.nlp_refiner`) read the
same objects: bounds on states/controls are hard; :class:`SpeedLimit`, :class:`Corridor` and
:class:`KeepOut` are soft (slack-penalised); :class:`StopLine`, :class:`Terminal`,
:class:`LateralAccelBound` and :class:`FrictionCircle` are hard but linearised around the current
iterate.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from solvers.collision import signed_distance, state_boxes
from solvers.dynamics import VehicleParams, lateral_accel, steer_rates
from solvers.geometry import (
    PolylineFrame,
    check_polyline,
    interp_along,
    polyline_frame,
    project_to_polyline,
)

FloatArray = NDArray[np.float64]


def check_trajectories(states: Any, controls: Any) -> tuple[FloatArray, FloatArray]:
    """Validate ``states (K, T+1, 4)`` and ``controls (K, T, 2)``; raise ValueError naming them."""
    s = np.asarray(states, dtype=np.float64)
    c = np.asarray(controls, dtype=np.float64)
    if s.ndim != 3 or s.shape[-1] != 4 or s.shape[1] < 2:
        raise ValueError(f"states must have shape (K, T+1, 4) with T >= 1, got {s.shape}")
    if c.shape != (s.shape[0], s.shape[1] - 1, 2):
        raise ValueError(
            f"controls must have shape {(s.shape[0], s.shape[1] - 1, 2)}, got {c.shape}"
        )
    return s, c


def _pos(x: FloatArray) -> FloatArray:
    return np.maximum(x, 0.0)


def _check_range(lo: float, hi: float, name: str) -> None:
    if not lo <= hi:
        raise ValueError(f"{name}: need lower <= upper, got {lo} > {hi}")


def _real(value: Any, name: str) -> float:
    """``value`` as a float if it is a real scalar (not a bool); ValueError naming it else."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        if not (isinstance(value, np.ndarray) and value.ndim == 0 and value.dtype.kind in "iuf"):
            raise ValueError(f"{name} must be a real scalar, got {value!r}")
    return float(value)


def _finite_positive(value: Any, name: str) -> float:
    """``value`` as a float if it is finite and > 0; ValueError naming it else."""
    f = _real(value, name)
    if not (np.isfinite(f) and f > 0.0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return f


@dataclass(frozen=True, slots=True)
class SpeedBounds:
    """``v_min <= v <= v_max`` [m/s] at every state (hard)."""

    v_min: float = 0.0
    v_max: float = 50.8

    def __post_init__(self) -> None:
        _check_range(self.v_min, self.v_max, "SpeedBounds")

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T+1)`` [m/s]."""
        v = states[..., 3]
        return _pos(self.v_min - v) + _pos(v - self.v_max)


@dataclass(frozen=True, slots=True)
class AccelBounds:
    """``a_min <= a <= a_max`` [m/s^2] (hard), plus CommonRoad's engine-power limit
    ``a <= a_max v_switch / v`` above ``v_switch`` [m/s] when ``v_switch`` is given."""

    a_min: float = -11.5
    a_max: float = 11.5
    v_switch: float | None = None

    def __post_init__(self) -> None:
        _check_range(self.a_min, self.a_max, "AccelBounds")
        if self.v_switch is not None:
            _finite_positive(self.v_switch, "AccelBounds.v_switch")

    def upper(self, v: FloatArray) -> FloatArray:
        """Upper acceleration bound [m/s^2] at speeds ``v`` [m/s]."""
        if self.v_switch is None:
            return np.full_like(v, self.a_max)
        return np.where(
            v > self.v_switch, self.a_max * self.v_switch / np.maximum(v, 1e-9), self.a_max
        )

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T)`` [m/s^2]."""
        a = controls[..., 0]
        return _pos(self.a_min - a) + _pos(a - self.upper(states[:, :-1, 3]))


@dataclass(frozen=True, slots=True)
class SteerBounds:
    """``steer_min <= delta <= steer_max`` [rad] (hard)."""

    steer_min: float = -1.066
    steer_max: float = 1.066

    def __post_init__(self) -> None:
        _check_range(self.steer_min, self.steer_max, "SteerBounds")

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T)`` [rad]."""
        d = controls[..., 1]
        return _pos(self.steer_min - d) + _pos(d - self.steer_max)


@dataclass(frozen=True, slots=True)
class SteerRateBounds:
    """``rate_min <= d delta / dt <= rate_max`` [rad/s] (hard; rates as in ``steer_rates``)."""

    rate_min: float = -0.4
    rate_max: float = 0.4

    def __post_init__(self) -> None:
        _check_range(self.rate_min, self.rate_max, "SteerRateBounds")

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T)`` [rad/s]."""
        r = steer_rates(controls[..., 1], dt)
        return _pos(self.rate_min - r) + _pos(r - self.rate_max)


@dataclass(frozen=True, slots=True)
class JerkBounds:
    """``j_min <= (a[i+1] - a[i]) / dt <= j_max`` [m/s^3] (hard; the last step has no jerk)."""

    j_min: float = -8.0
    j_max: float = 8.0

    def __post_init__(self) -> None:
        _check_range(self.j_min, self.j_max, "JerkBounds")

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T)`` [m/s^3] (last column always 0)."""
        j = np.zeros_like(controls[..., 0], dtype=np.float64)  # (int controls: not truncated)
        j[:, :-1] = np.diff(controls[..., 0], axis=-1) / dt
        return _pos(self.j_min - j) + _pos(j - self.j_max)


@dataclass(frozen=True, slots=True)
class LateralAccelBound:
    """``|v^2 tan(delta) / l_wb| <= a_lat_max`` [m/s^2] (hard, linearised in the smoother)."""

    a_lat_max: float
    wheelbase: float

    def __post_init__(self) -> None:
        if not (self.a_lat_max > 0.0 and self.wheelbase > 0.0):
            raise ValueError("LateralAccelBound: a_lat_max and wheelbase must be > 0")
        _finite_positive(self.wheelbase, "LateralAccelBound.wheelbase")  # (a_lat_max: inf = none)

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T)`` [m/s^2]."""
        ay = lateral_accel(states[:, :-1, 3], controls[..., 1], self.wheelbase)
        return _pos(np.abs(ay) - self.a_lat_max)


@dataclass(frozen=True, slots=True)
class FrictionCircle:
    """CommonRoad's ``a^2 + (v psi')^2 <= a_max^2`` with ``psi' = v tan(delta) / l_wb``.

    The smoother enforces the inscribed diamond ``|a| + |v psi'| <= a_max`` (linearised), which
    implies the circle.
    """

    a_max: float
    wheelbase: float

    def __post_init__(self) -> None:
        if not (self.a_max > 0.0 and self.wheelbase > 0.0):
            raise ValueError("FrictionCircle: a_max and wheelbase must be > 0")
        _finite_positive(self.wheelbase, "FrictionCircle.wheelbase")  # (a_max: inf = none)

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T)`` [m/s^2] of the circle itself."""
        ay = lateral_accel(states[:, :-1, 3], controls[..., 1], self.wheelbase)
        return _pos(np.hypot(controls[..., 0], ay) - self.a_max)


@dataclass(frozen=True, slots=True, eq=False)
class Corridor:
    """Road corridor: the ego centre's signed lateral offset from ``ref_xy`` stays within
    ``[right_offset(s), left_offset(s)]`` (soft). Offsets are per polyline vertex, linear in
    between; left positive, so usually ``right_offset < 0 < left_offset``.

    Attributes:
        ref_xy: ``(P, 2)`` reference polyline [m].
        left_offset: ``(P,)`` [m] upper lateral bound (finite).
        right_offset: ``(P,)`` [m] lower lateral bound (finite).

    The arrays are copies of the caller's (a later change to those does not reach the cached
    frame); equality and hash are by identity (``eq=False``), as for every constraint that
    holds arrays.
    """

    ref_xy: FloatArray
    left_offset: FloatArray
    right_offset: FloatArray
    frame: PolylineFrame = field(init=False, repr=False, compare=False)  # of ref_xy

    def __post_init__(self) -> None:
        ref = check_polyline(np.array(self.ref_xy, dtype=np.float64), "Corridor.ref_xy")
        left = np.array(self.left_offset, dtype=np.float64)
        right = np.array(self.right_offset, dtype=np.float64)
        for name, arr in (("left_offset", left), ("right_offset", right)):
            if arr.shape != (ref.shape[0],):
                raise ValueError(
                    f"Corridor.{name} must have shape ({ref.shape[0]},), got {arr.shape}"
                )
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"Corridor.{name} must be finite (a wide bound, not inf)")
        if np.any(right > left):
            raise ValueError("Corridor: right_offset must be <= left_offset")
        object.__setattr__(self, "ref_xy", ref)
        object.__setattr__(self, "left_offset", left)
        object.__setattr__(self, "right_offset", right)
        object.__setattr__(self, "frame", polyline_frame(ref, validate=False))

    def bounds_at(self, xy: FloatArray) -> tuple[FloatArray, FloatArray, Any]:
        """Lower/upper offset bounds ``(...)`` [m] at the projections of ``xy (..., 2)``."""
        proj = project_to_polyline(self.ref_xy, xy, self.frame)
        lo = interp_along(self.ref_xy, self.right_offset, proj.s, self.frame)
        hi = interp_along(self.ref_xy, self.left_offset, proj.s, self.frame)
        return lo, hi, proj

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T+1)`` [m]."""
        lo, hi, proj = self.bounds_at(states[..., :2])
        return _pos(lo - proj.d) + _pos(proj.d - hi)


@dataclass(frozen=True, slots=True, eq=False)
class SpeedLimit:
    """``v <= v_max`` [m/s], a scalar or one value per state ``(T+1,)`` (inf: no limit there).
    Soft in the smoother (heavily penalised slack), since the ego may start above a new limit.
    An array is copied; equality and hash are by identity (``eq=False``)."""

    v_max: float | FloatArray

    def __post_init__(self) -> None:
        arr = np.array(self.v_max, dtype=np.float64)
        if arr.ndim > 1 or not np.all(arr >= 0.0):
            raise ValueError("SpeedLimit.v_max must be a scalar or (T+1,) array of values >= 0")
        if arr.ndim == 1:
            object.__setattr__(self, "v_max", arr)

    def values(self, n_states: int) -> FloatArray:
        """Limit per state ``(T+1,)`` [m/s]."""
        arr = np.asarray(self.v_max, dtype=np.float64)
        if arr.ndim == 0:
            return np.full(n_states, float(arr))
        if arr.shape != (n_states,):
            raise ValueError(f"SpeedLimit.v_max must have shape ({n_states},), got {arr.shape}")
        return arr

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T+1)`` [m/s]."""
        return _pos(states[..., 3] - self.values(states.shape[1])[None])


def _moved(obj: Any, **changes: Any) -> Any:
    """A copy of the validated constraint ``obj`` with ``changes`` that keep it valid (moved
    positions, and what is derived from them), without running its validation again: the
    smoother translates the scene's constraints on every call."""
    new = object.__new__(type(obj))
    for f in fields(obj):
        object.__setattr__(new, f.name, changes.pop(f.name, getattr(obj, f.name)))
    if changes:
        raise TypeError(f"{type(obj).__name__} has no fields {sorted(changes)}")
    return new


@dataclass(frozen=True, slots=True, eq=False)
class StopLine:
    """The ego centre's arc length along ``ref_xy (P, 2)`` stays ``<= s_stop`` [m] while
    ``active`` (a bool; hard, linearised in the smoother). ``ref_xy`` is copied; equality and
    hash are by identity (``eq=False``)."""

    ref_xy: FloatArray
    s_stop: float
    active: bool = True
    frame: PolylineFrame = field(init=False, repr=False, compare=False)  # of ref_xy

    def __post_init__(self) -> None:
        ref = check_polyline(np.array(self.ref_xy, dtype=np.float64), "StopLine.ref_xy")
        object.__setattr__(self, "ref_xy", ref)
        object.__setattr__(self, "frame", polyline_frame(ref, validate=False))
        if not np.isfinite(_real(self.s_stop, "StopLine.s_stop")):
            raise ValueError("StopLine.s_stop must be finite")
        if not isinstance(self.active, bool | np.bool_):
            raise ValueError(f"StopLine.active must be a bool, got {self.active!r}")
        object.__setattr__(self, "active", bool(self.active))

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T+1)`` [m]."""
        if not self.active:
            return np.zeros(states.shape[:2])
        s = project_to_polyline(self.ref_xy, states[..., :2], self.frame).s
        return _pos(s - self.s_stop)


@dataclass(frozen=True, slots=True, eq=False)
class KeepOut:
    """Keep a distance of at least ``margin`` [m] from every valid predicted agent box (soft).

    Attributes:
        agent_boxes: ``(T+1, M, 5)`` x, y, yaw, length, width per state index.
        valid: ``(T+1, M)`` bool.
        margin: [m] required box-to-box distance (finite, >= 0).
        ego_length, ego_width: [m] ego box (BMW 320i by default; finite, > 0).

    The arrays are copies of the caller's; equality and hash are by identity (``eq=False``).
    """

    agent_boxes: FloatArray
    valid: NDArray[np.bool_]
    margin: float = 0.5
    ego_length: float = 4.508
    ego_width: float = 1.610

    def __post_init__(self) -> None:
        boxes = np.asarray(self.agent_boxes, dtype=np.float64)
        valid = np.array(self.valid, dtype=bool)
        if boxes.ndim != 3 or boxes.shape[-1] != 5:
            raise ValueError(f"KeepOut.agent_boxes must have shape (T+1, M, 5), got {boxes.shape}")
        if valid.shape != boxes.shape[:2]:
            raise ValueError(f"KeepOut.valid must have shape {boxes.shape[:2]}, got {valid.shape}")
        if not np.all(np.isfinite(boxes[valid])):
            raise ValueError("KeepOut.agent_boxes must be finite where valid")
        # (NaN slipped through "< 0", and the solvers then dropped the keep-out silently)
        margin = _real(self.margin, "KeepOut.margin")
        if not (np.isfinite(margin) and margin >= 0.0):
            raise ValueError(f"KeepOut.margin must be finite and >= 0, got {self.margin!r}")
        for name in ("ego_length", "ego_width"):
            _finite_positive(getattr(self, name), f"KeepOut.{name}")
        object.__setattr__(self, "agent_boxes", np.where(valid[..., None], boxes, 0.0))
        object.__setattr__(self, "valid", valid)

    def ego_boxes(self, states: FloatArray) -> FloatArray:
        """Ego boxes ``(K, T+1, 5)`` of centre states ``(K, T+1, 4)``."""
        return state_boxes(states, self.ego_length, self.ego_width)

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T+1)`` [m]: ``max(0, margin - min_m distance)``."""
        if self.agent_boxes.shape[0] != states.shape[1]:
            raise ValueError(
                f"KeepOut.agent_boxes has {self.agent_boxes.shape[0]} steps, "
                f"states have {states.shape[1]}"
            )
        if self.agent_boxes.shape[1] == 0:
            return np.zeros(states.shape[:2])
        d = signed_distance(self.ego_boxes(states), self.agent_boxes, self.valid)
        return _pos(self.margin - d.min(axis=-1))


@dataclass(frozen=True, slots=True)
class Terminal:
    """Terminal constraints at the last state (hard): speed window [m/s] and, optionally, the
    centre within ``xy_tol`` [m] (per axis) of ``xy``."""

    v_min: float = -np.inf
    v_max: float = np.inf
    xy: tuple[float, float] | None = None
    xy_tol: float = 1.0

    def __post_init__(self) -> None:
        _check_range(self.v_min, self.v_max, "Terminal")
        if self.xy is not None:
            xy = np.asarray(self.xy)
            if xy.shape != (2,) or xy.dtype.kind not in "iuf" or not np.all(np.isfinite(xy)):
                raise ValueError(f"Terminal.xy must be None or two finite values, got {self.xy!r}")
            object.__setattr__(self, "xy", (float(xy[0]), float(xy[1])))
            if not self.xy_tol > 0.0:  # (inf: no position window)
                raise ValueError("Terminal.xy_tol must be > 0")

    def evaluate(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Violation ``(K, T+1)``, non-zero only in the last column ([m/s] + [m])."""
        out = np.zeros(states.shape[:2])
        v = states[:, -1, 3]
        viol = _pos(self.v_min - v) + _pos(v - self.v_max)
        if self.xy is not None:
            err = np.abs(states[:, -1, :2] - np.asarray(self.xy)[None])
            viol = viol + _pos(err - self.xy_tol).sum(axis=-1)
        out[:, -1] = viol
        return out


@dataclass(frozen=True, slots=True)
class ConstraintSet:
    """The constraints of one cycle; ``None`` = not imposed. Built with
    :meth:`from_vehicle` and extended with :meth:`with_` (dataclasses.replace).

    Each field holds its own type or None (ValueError naming the field otherwise: a wrong
    object failed deep inside the solvers, or was evaluated as the wrong check); ``extra`` is a
    tuple (a list is taken as one) of objects with an ``evaluate``. Equality and hash are
    field-wise; the constraints that hold arrays (corridor, speed limit, stop line, keep-out)
    compare by identity.
    """

    speed: SpeedBounds | None = None
    accel: AccelBounds | None = None
    steer: SteerBounds | None = None
    steer_rate: SteerRateBounds | None = None
    jerk: JerkBounds | None = None
    lateral_accel: LateralAccelBound | None = None
    friction: FrictionCircle | None = None
    corridor: Corridor | None = None
    speed_limit: SpeedLimit | None = None
    stop_line: StopLine | None = None
    keep_out: KeepOut | None = None
    terminal: Terminal | None = None
    extra: tuple[Any, ...] = field(default=())  # more objects with an ``evaluate`` (check only)

    def __post_init__(self) -> None:
        # (runs on every with_ / translated, i.e. once per solver call: ~2 us)
        for name, kind in _FIELD_TYPES:
            value = getattr(self, name)
            if value is not None and type(value) is not kind and not isinstance(value, kind):
                raise ValueError(
                    f"ConstraintSet.{name} must be a {kind.__name__} or None, "
                    f"got {type(value).__name__}"
                )
        extra = self.extra
        if type(extra) is not tuple:
            if not isinstance(extra, tuple | list):
                raise ValueError(
                    "ConstraintSet.extra must be a tuple of constraints, "
                    f"got {type(extra).__name__}"
                )
            extra = tuple(extra)
            object.__setattr__(self, "extra", extra)
        for i, con in enumerate(extra):
            if not callable(getattr(con, "evaluate", None)):
                raise ValueError(f"ConstraintSet.extra[{i}] has no evaluate method")

    @classmethod
    def from_vehicle(cls, params: VehicleParams, allow_reverse: bool = False) -> ConstraintSet:
        """The vehicle's own bounds as CommonRoad's feasibility checker sees them.

        Speed ``[0 or v_min, v_max]``, acceleration ``[-a_max, a_max]`` with the engine limit,
        steering angle and rate, and the friction circle.
        """
        return cls(
            speed=SpeedBounds(params.v_min if allow_reverse else 0.0, params.v_max),
            accel=AccelBounds(-params.a_max, params.a_max, params.v_switch),
            steer=SteerBounds(params.steer_min, params.steer_max),
            steer_rate=SteerRateBounds(params.steer_rate_min, params.steer_rate_max),
            friction=FrictionCircle(params.a_max, params.wheelbase),
        )

    def with_(self, **changes: Any) -> ConstraintSet:
        """A copy with some fields replaced, e.g. ``cs.with_(stop_line=StopLine(...))``."""
        return replace(self, **changes)

    def translated(self, origin: FloatArray) -> ConstraintSet:
        """The same constraints in the frame whose origin is the map point ``origin (2,)`` [m]:
        positions (corridor and stop-line polylines, agent boxes, terminal point) minus
        ``origin``; arc lengths, offsets, speeds and angles are unchanged. ``extra``
        constraints are kept as they are (their contents are not known here).

        The QP smoother solves in the frame of the ego's start: OSQP's relative tolerance
        scales with the largest value in the problem, so map coordinates of hundreds of metres
        would loosen it (to centimetres at 300 m)."""
        o = np.asarray(origin, dtype=np.float64).reshape(2)
        changes: dict[str, Any] = {}
        if self.corridor is not None:
            ref = self.corridor.ref_xy - o
            changes["corridor"] = _moved(
                self.corridor, ref_xy=ref, frame=polyline_frame(ref, validate=False)
            )
        if self.stop_line is not None:
            ref = self.stop_line.ref_xy - o
            changes["stop_line"] = _moved(
                self.stop_line, ref_xy=ref, frame=polyline_frame(ref, validate=False)
            )
        if self.keep_out is not None:
            # (one contiguous pass; x - 0.0 is x, so yaw and size are unchanged)
            boxes = self.keep_out.agent_boxes - np.array((o[0], o[1], 0.0, 0.0, 0.0))
            changes["keep_out"] = _moved(self.keep_out, agent_boxes=boxes)
        if self.terminal is not None and self.terminal.xy is not None:
            xy = self.terminal.xy
            changes["terminal"] = _moved(
                self.terminal, xy=(float(xy[0] - o[0]), float(xy[1] - o[1]))
            )
        return replace(self, **changes) if changes else self

    def items(self) -> list[tuple[str, Any]]:
        """``(name, constraint)`` of every imposed constraint (``extra`` as ``extra[i]``)."""
        out = [(f.name, getattr(self, f.name)) for f in fields(self) if f.name != "extra"]
        out = [(n, c) for n, c in out if c is not None]
        out += [(f"extra[{i}]", c) for i, c in enumerate(self.extra)]
        return out

    def evaluate(
        self, states: FloatArray, controls: FloatArray, dt: float
    ) -> dict[str, FloatArray]:
        """Violations of every imposed constraint by name (see the classes for shapes)."""
        s, c = check_trajectories(states, controls)
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        return {name: con.evaluate(s, c, dt) for name, con in self.items()}

    def max_violation(self, states: FloatArray, controls: FloatArray, dt: float) -> FloatArray:
        """Largest violation ``(K,)`` over all constraints and steps (mixed units; 0 = all met)."""
        s, _ = check_trajectories(states, controls)
        viol = self.evaluate(states, controls, dt)
        out = np.zeros(s.shape[0])
        for v in viol.values():
            out = np.maximum(out, v.max(axis=1))
        return out

    def hard_excess(
        self, states: FloatArray, controls: FloatArray, dt: float, accel0: float | None = None
    ) -> FloatArray:
        """Largest excess ``(K,)`` of the hard constraints (every field but the soft
        ``corridor``, ``speed_limit`` and ``keep_out``, and ``extra``), in the units of the
        solvers' rows (0 = all met). It leaves out what a trajectory's start fixes: the
        speed at state 0, the steering angle and lateral acceleration at step 0 (the friction
        circle there counts only beyond the start's own lateral part, as
        ``qp_smoother.vehicle_bound_excess`` counts it). Jerk is counted as the change of
        acceleration over a step, ``max(0, |a_i+1 - a_i| beyond j dt)`` [m/s^2]; with
        ``accel0`` (the acceleration before the plan, the solvers' argument of that name) its
        first step ``a_0 - accel0`` is one of them. The solvers hold a SOLVED result to this
        within ``SmootherConfig.repair_tol``."""
        s, c = check_trajectories(states, controls)
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0, got {dt}")
        out = np.zeros(s.shape[0])

        def worst(v: FloatArray) -> None:
            np.maximum(out, v.max(axis=1, initial=0.0), out=out)

        if self.speed is not None:
            worst(self.speed.evaluate(s, c, dt)[:, 1:])
        if self.accel is not None:
            worst(self.accel.evaluate(s, c, dt))
        if self.steer is not None:
            worst(self.steer.evaluate(s, c, dt)[:, 1:])
        if self.steer_rate is not None:
            worst(self.steer_rate.evaluate(s, c, dt))
        if self.jerk is not None:
            worst(self.jerk.evaluate(s, c, dt) * dt)
            if accel0 is not None:
                j0 = (c[:, :1, 0] - accel0) / dt
                worst((_pos(self.jerk.j_min - j0) + _pos(j0 - self.jerk.j_max)) * dt)
        if self.lateral_accel is not None:
            worst(self.lateral_accel.evaluate(s, c, dt)[:, 1:])
        if self.friction is not None:
            fr = self.friction
            worst(fr.evaluate(s, c, dt)[:, 1:])
            ay0 = lateral_accel(s[:, :1, 3], c[:, :1, 1], fr.wheelbase)
            worst(_pos(np.hypot(c[:, :1, 0], ay0) - np.maximum(fr.a_max, np.abs(ay0))))
        for con in (self.stop_line, self.terminal):
            if con is not None:
                worst(con.evaluate(s, c, dt)[:, 1:])
        return out


# (ConstraintSet's fields and their types, for its check)
_FIELD_TYPES: tuple[tuple[str, type], ...] = (
    ("speed", SpeedBounds),
    ("accel", AccelBounds),
    ("steer", SteerBounds),
    ("steer_rate", SteerRateBounds),
    ("jerk", JerkBounds),
    ("lateral_accel", LateralAccelBound),
    ("friction", FrictionCircle),
    ("corridor", Corridor),
    ("speed_limit", SpeedLimit),
    ("stop_line", StopLine),
    ("keep_out", KeepOut),
    ("terminal", Terminal),
)
