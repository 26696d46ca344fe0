"""Kinematic single-track (KS) model as CommonRoad defines it, batched.

CommonRoad's KS model (vehicle models documentation, ``vehicle_dynamics_ks``) is referenced at
the rear axle with state ``[s_x, s_y, delta, v, psi]`` and inputs ``[v_delta, a_long]``:

    s_x' = v cos(psi),  s_y' = v sin(psi),  delta' = v_delta,  v' = a,  psi' = v tan(delta) / l_wb

Inputs are clipped the way CommonRoad's ``steering_constraints`` and ``acceleration_constraints``
do (steering rate bounds, no steering beyond the angle limits, the engine-power limit
``a <= a_max v_switch / v`` above ``v_switch``), so a trajectory simulated here is reproduced by
commonroad_dc's feasibility checker, which integrates the same equations.

This module uses the *centre* reference at its interface, like the rest of the library: a
rear-axle position is the centre shifted back by ``b`` along the heading (the checker's own
conversion). Internally states are ``(..., 5)`` = x_rear [m], y_rear [m], yaw [rad], v [m/s],
delta [rad] and inputs ``(..., 2)`` = accel [m/s^2], steering rate [rad/s].
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from solvers.geometry import kernel_array, np_max, np_min

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

V_FLOOR_TOL = 1e-9  # [m/s] a speed this far below ``v_floor`` is taken as at the floor
# [rad] / [m/s] a steering angle or speed this close to (or beyond) its limit counts as at it
# (CommonRoad's "no further steering / acceleration at the limit" rules, :func:`clip_inputs`):
# the sequential rollout (RK4 sub-steps) and the closed-form one (cumulative sums) round the
# same angle or speed differently by ~1e-14, and with an exact comparison a value that should
# land exactly on its limit (e.g. 0.766 + 0.3 rad = 1.066 rad) stopped there in one and
# overshot by a whole step in the other
LIMIT_TOL = 1e-9


class KSIdx(IntEnum):
    """Last axis of a KS state ``(..., 5)`` (rear-axle reference)."""

    X = 0  # [m] rear axle
    Y = 1  # [m] rear axle
    YAW = 2  # [rad]
    V = 3  # [m/s]
    STEER = 4  # [rad]


class KSInputIdx(IntEnum):
    """Last axis of a KS input ``(..., 2)``."""

    ACCEL = 0  # [m/s^2]
    STEER_RATE = 1  # [rad/s]


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Geometry and limits of a KS vehicle. Defaults: CommonRoad's BMW 320i (vehicle 2).

    The CommonRoad adapter fills this from ``vehiclemodels.parameters_vehicle{1,2,3}`` so other
    vehicle types get their own values.
    """

    length: float = 4.508  # [m] bounding box
    width: float = 1.610  # [m] bounding box
    a: float = 1.1561957064  # [m] centre of gravity to front axle
    b: float = 1.4227170936  # [m] centre of gravity to rear axle
    steer_min: float = -1.066  # [rad]
    steer_max: float = 1.066  # [rad]
    steer_rate_min: float = -0.4  # [rad/s]
    steer_rate_max: float = 0.4  # [rad/s]
    v_min: float = -13.9  # [m/s]
    v_max: float = 50.8  # [m/s]
    v_switch: float = 7.319  # [m/s] above it the engine-power limit applies
    a_max: float = 11.5  # [m/s^2] also the friction-circle radius

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(
                value, int | float | np.integer | np.floating
            ):
                raise ValueError(f"VehicleParams.{f.name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"VehicleParams.{f.name} must be finite, got {value}")
        for name in ("length", "width", "a", "b", "a_max", "v_switch"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)}")
        # (the KS model's tan(delta) changes sign at +-pi/2; CommonRoad's vehicles: 0.55-1.066)
        if not (-0.5 * math.pi < self.steer_min < 0.0 < self.steer_max < 0.5 * math.pi):
            raise ValueError(
                "VehicleParams: need -pi/2 < steer_min < 0 < steer_max < pi/2, got "
                f"steer_min={self.steer_min}, steer_max={self.steer_max}"
            )
        if not (self.steer_rate_min < 0.0 < self.steer_rate_max):
            raise ValueError("VehicleParams: need steer_rate_min < 0 < steer_rate_max")
        if not self.v_min < self.v_max:
            raise ValueError("VehicleParams: need v_min < v_max")

    @property
    def wheelbase(self) -> float:
        """l_wb = a + b [m]."""
        return self.a + self.b


def lateral_accel(v: FloatArray, steer: FloatArray, wheelbase: float) -> FloatArray:
    """The KS model's lateral acceleration ``v^2 tan(delta) / l_wb`` [m/s^2] at speeds ``v``
    [m/s] and steering angles ``steer`` [rad] (broadcast)."""
    return v**2 * np.tan(steer) / wheelbase


def centre_to_rear(xy: FloatArray, yaw: FloatArray, b: float) -> FloatArray:
    """Rear-axle position ``(..., 2)`` [m] of a centre position ``(..., 2)`` at heading ``yaw``."""
    return np.stack((xy[..., 0] - b * np.cos(yaw), xy[..., 1] - b * np.sin(yaw)), axis=-1)


def rear_to_centre(xy: FloatArray, yaw: FloatArray, b: float) -> FloatArray:
    """Centre position ``(..., 2)`` [m] of a rear-axle position ``(..., 2)`` at heading ``yaw``."""
    return np.stack((xy[..., 0] + b * np.cos(yaw), xy[..., 1] + b * np.sin(yaw)), axis=-1)


def check_step_args(dt: Any, substeps: Any = 4, v_floor: Any = None) -> None:
    """Raise ValueError unless ``dt`` is a finite scalar > 0 [s], ``substeps`` an integer >= 1
    and ``v_floor`` None or a finite scalar [m/s] (the checks of the public KS functions; a
    few hundred ns)."""
    if (
        isinstance(dt, bool)
        or not isinstance(dt, int | float | np.integer | np.floating)
        or not 0.0 < dt < math.inf
    ):
        raise ValueError(f"dt must be a finite scalar > 0 [s], got {dt!r}")
    if isinstance(substeps, bool) or not isinstance(substeps, int | np.integer) or substeps < 1:
        raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
    if v_floor is not None and (
        isinstance(v_floor, bool)
        or not isinstance(v_floor, int | float | np.integer | np.floating)
        or not math.isfinite(v_floor)
    ):
        raise ValueError(f"v_floor must be None or a finite scalar [m/s], got {v_floor!r}")


def check_ks_batch(ks: Any, u: Any) -> tuple[FloatArray, FloatArray]:
    """``(ks, u)`` as float64 arrays (no copy when they are already), checked: KS states
    ``(..., 5)`` and inputs ``(..., 2)`` with the same leading shape; ValueError otherwise."""
    ks_a = np.asarray(ks, dtype=np.float64)
    u_a = np.asarray(u, dtype=np.float64)
    if ks_a.ndim < 1 or ks_a.shape[-1] != 5:
        raise ValueError(f"KS states must have shape (..., 5), got {ks_a.shape}")
    if u_a.shape != (*ks_a.shape[:-1], 2):
        raise ValueError(f"inputs must have shape {(*ks_a.shape[:-1], 2)}, got {u_a.shape}")
    return ks_a, u_a


def check_rollout_args(ks0: Any, u: Any) -> tuple[FloatArray, FloatArray]:
    """``(ks0, u)`` as float64 arrays (no copy when they are already), checked: initial KS
    states ``(K, 5)`` and inputs ``(K, T, 2)``; ValueError otherwise."""
    ks_a = np.asarray(ks0, dtype=np.float64)
    u_a = np.asarray(u, dtype=np.float64)
    if ks_a.ndim != 2 or ks_a.shape[1] != 5:
        raise ValueError(f"ks0 must have shape (K, 5), got {ks_a.shape}")
    if u_a.ndim != 3 or u_a.shape[0] != ks_a.shape[0] or u_a.shape[2] != 2:
        raise ValueError(f"u must have shape ({ks_a.shape[0]}, T, 2), got {u_a.shape}")
    return ks_a, u_a


def clip_inputs(ks: FloatArray, u: FloatArray, p: VehicleParams) -> FloatArray:
    """Apply CommonRoad's steering and acceleration constraints to inputs ``u (..., 2)``.

    Mirrors ``vehiclemodels.utils.steering_constraints`` / ``acceleration_constraints``, with
    one difference: an angle or speed within :data:`LIMIT_TOL` of its limit counts as at it
    (CommonRoad compares exactly), so that the sequential and the closed-form rollout, which
    round it differently, take the same branch. ``ks (..., 5)`` and ``u`` broadcast against
    each other. The rules are :func:`_clip_rule`'s (the one implementation every rollout,
    linearisation and the planner's proposer use).
    """
    ks = np.asarray(ks, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    v, steer, acc, rate = np.broadcast_arrays(
        ks[..., KSIdx.V],
        ks[..., KSIdx.STEER],
        u[..., KSInputIdx.ACCEL],
        u[..., KSInputIdx.STEER_RATE],
    )
    return np.stack(clip_accel_rate(v, steer, acc, rate, p), axis=-1)


def _clip_limits(p: VehicleParams) -> FloatArray:
    """The limits :func:`_clip_rule` reads, ``(8,)``: a_max, v_switch, steering-rate min / max,
    steering-angle min / max, v_min, v_max."""
    return np.array(
        [
            p.a_max,
            p.v_switch,
            p.steer_rate_min,
            p.steer_rate_max,
            p.steer_min,
            p.steer_max,
            p.v_min,
            p.v_max,
        ]
    )  # fmt: skip


def clip_accel_rate(
    v: FloatArray, steer: FloatArray, acc: FloatArray, rate: FloatArray, p: VehicleParams
) -> tuple[FloatArray, FloatArray]:
    """:func:`clip_inputs` on separate speed, steering, accel and rate arrays of one shape (e.g.
    states stored component-major): the clipped accel and rate as new arrays of that shape.

    Raises:
        ValueError: if the four shapes differ.
    """
    arrays = [np.asarray(x, dtype=np.float64) for x in (v, steer, acc, rate)]
    shape = arrays[0].shape
    if any(x.shape != shape for x in arrays[1:]):
        raise ValueError(
            "clip_accel_rate: v, steer, acc and rate must have the same shape, got "
            + ", ".join(str(x.shape) for x in arrays)
        )
    v_a, d_a, a_a, r_a = (kernel_array(x).ravel() for x in arrays)
    acc_c, rate_c = np.empty(shape), np.empty(shape)
    _clip_arrays(v_a, d_a, a_a, r_a, _clip_limits(p), acc_c.reshape(-1), rate_c.reshape(-1))
    return acc_c, rate_c


@numba.njit(cache=True, inline="always")
def _clip_rule(v: float, d: float, acc: float, rate: float, lim: FloatArray) -> tuple[float, float]:
    """CommonRoad's input constraints for one step start (speed ``v``, steering ``d``) and raw
    inputs, with :data:`LIMIT_TOL`; ``lim`` as :func:`_clip_limits`. The steering rate within
    its limits and 0 towards a reached angle limit; the acceleration 0 beyond a reached speed
    limit, then within the braking limit and the engine-power limit ``a_max v_switch / v``
    above v_switch. numpy's NaN and signed-zero rules (:func:`solvers.geometry.np_max`): the
    bits of ``np.clip`` / ``np.where`` on arrays."""
    a_max, v_switch, rate_min, rate_max = lim[0], lim[1], lim[2], lim[3]
    steer_min, steer_max, v_min, v_max = lim[4], lim[5], lim[6], lim[7]
    rate = np_min(np_max(rate, rate_min), rate_max)
    if (d <= steer_min + LIMIT_TOL and rate <= 0.0) or (d >= steer_max - LIMIT_TOL and rate >= 0.0):
        rate = 0.0
    # (the divisor is >= 1e-9: no division by zero)
    pos_limit = a_max * v_switch / np_max(v, 1e-9) if v > v_switch else a_max
    if (v <= v_min + LIMIT_TOL and acc <= 0.0) or (v >= v_max - LIMIT_TOL and acc >= 0.0):
        acc = 0.0
    return np_min(np_max(acc, -a_max), pos_limit), rate


@numba.njit(cache=True, inline="always")
def _steer_box_rule(d: float, rate: float, lim: FloatArray, dt: float) -> float:
    """``steer_box``: the steering ``rate`` limited so that an angle ``d`` inside the angle
    limits stays inside at the end of the step (CommonRoad's clip lets it overshoot once)."""
    steer_min, steer_max = lim[4], lim[5]
    inside = d >= steer_min and d <= steer_max
    r_hi = (steer_max - d) / dt if inside else np.inf
    r_lo = (steer_min - d) / dt if inside else -np.inf
    return np_min(np_max(rate, r_lo), r_hi)


@numba.njit(cache=True, inline="always")
def _floor_rule(v: float, acc: float, v_floor: float, dt: float) -> float:
    """``v_floor``: the acceleration raised so that a speed ``v`` at or above the floor does not
    end the step below it. A step that ended exactly at the floor can leave ``v`` a rounding
    error below it (cumulative sums): it still counts as at the floor, else the car reverses."""
    floor_acc = (v_floor - v) / dt if v >= v_floor - V_FLOOR_TOL else -np.inf
    return np_max(acc, floor_acc)


@numba.njit(cache=True)
def _clip_arrays(
    v: FloatArray,
    d: FloatArray,
    acc: FloatArray,
    rate: FloatArray,
    lim: FloatArray,
    acc_out: FloatArray,
    rate_out: FloatArray,
) -> None:
    """:func:`_clip_rule` over ``(N,)`` arrays (C-contiguous), into ``acc_out`` / ``rate_out``
    (which may be ``acc`` / ``rate`` themselves)."""
    for i in range(v.size):
        acc_out[i], rate_out[i] = _clip_rule(v[i], d[i], acc[i], rate[i], lim)


@numba.njit(cache=True)
def _box_floor_arrays(
    v: FloatArray,
    d: FloatArray,
    acc: FloatArray,
    rate: FloatArray,
    lim: FloatArray,
    dt: float,
    v_floor: float,
    steer_box: bool,
) -> None:
    """In place over ``(N,)`` arrays (C-contiguous): :func:`_floor_rule` on ``acc`` (unless
    ``v_floor`` is NaN) and, with ``steer_box``, :func:`_steer_box_rule` on ``rate``."""
    for i in range(v.size):
        if v_floor == v_floor:
            acc[i] = _floor_rule(v[i], acc[i], v_floor, dt)
        if steer_box:
            rate[i] = _steer_box_rule(d[i], rate[i], lim, dt)


def ks_derivative(ks: FloatArray, u: FloatArray, p: VehicleParams) -> FloatArray:
    """Time derivative ``(..., 5)`` of KS states ``(..., 5)`` under already-clipped inputs."""
    yaw = ks[..., KSIdx.YAW]
    v = ks[..., KSIdx.V]
    return np.stack(
        (
            v * np.cos(yaw),
            v * np.sin(yaw),
            v * np.tan(ks[..., KSIdx.STEER]) / p.wheelbase,
            u[..., KSInputIdx.ACCEL],
            u[..., KSInputIdx.STEER_RATE],
        ),
        axis=-1,
    )


def ks_step(
    ks: FloatArray, u: FloatArray, dt: float, p: VehicleParams, substeps: int = 4
) -> FloatArray:
    """Integrate KS states ``(..., 5)`` over ``dt`` [s] with inputs ``u (..., 2)`` held constant.

    Inputs are clipped once at the start of the step (as the checker's forward simulation does)
    and integrated by classical RK4 with ``substeps`` sub-steps; at dt = 0.2 s the difference to
    scipy's ``odeint`` is below 1e-6 m.
    """
    check_step_args(dt, substeps)
    ks, u = check_ks_batch(ks, u)
    uc = clip_inputs(ks, u, p)
    h = dt / substeps
    x = ks
    for _ in range(substeps):
        k1 = ks_derivative(x, uc, p)
        k2 = ks_derivative(x + 0.5 * h * k1, uc, p)
        k3 = ks_derivative(x + 0.5 * h * k2, uc, p)
        k4 = ks_derivative(x + h * k3, uc, p)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def ks_rollout(ks0: FloatArray, u: FloatArray, dt: float, p: VehicleParams) -> FloatArray:
    """Roll out ``(K, 5)`` initial KS states under inputs ``(K, T, 2)``; returns ``(K, T+1, 5)``."""
    check_step_args(dt)
    ks0, u = check_rollout_args(ks0, u)
    k, t = u.shape[0], u.shape[1]
    out = np.empty((k, t + 1, 5))
    out[:, 0] = ks0
    for i in range(t):
        out[:, i + 1] = ks_step(out[:, i], u[:, i], dt, p)
    return out


def centre_state_to_ks(
    state: FloatArray, steer: FloatArray | float, p: VehicleParams
) -> FloatArray:
    """Centre states ``(..., 4)`` [x, y, yaw, v] and steering ``(...)`` (or a scalar, broadcast
    to the states) -> KS ``(..., 5)``."""
    yaw = state[..., 2]
    rear = centre_to_rear(state[..., :2], yaw, p.b)
    delta = np.broadcast_to(np.asarray(steer, dtype=np.float64), state.shape[:-1])
    return np.concatenate((rear, state[..., 2:4], delta[..., None]), axis=-1)


def ks_to_centre_state(ks: FloatArray, p: VehicleParams) -> FloatArray:
    """KS states ``(..., 5)`` -> centre states ``(..., 4)`` [x, y, yaw, v]."""
    yaw = ks[..., KSIdx.YAW]
    centre = rear_to_centre(ks[..., :2], yaw, p.b)
    return np.concatenate((centre, ks[..., 2:4]), axis=-1)


def steer_rates(steer: FloatArray, dt: float) -> FloatArray:
    """Steering rates ``(..., T)`` [rad/s] of a trajectory's steering angles ``(..., T)``.

    ``Trajectory.controls[i, STEER]`` is the steering angle at ``states[i]``; the steering moves
    linearly to the next angle over the step, and is held over the last step. Always float64
    (integer angles are not truncated).
    """
    steer = np.asarray(steer, dtype=np.float64)
    rates = np.zeros_like(steer)
    rates[..., :-1] = np.diff(steer, axis=-1) / dt
    return rates


def cg_bicycle_step(
    state: FloatArray, accel: FloatArray, steer: FloatArray, dt: float, length: float
) -> FloatArray:
    """highway-env's kinematic bicycle at the centre of gravity, one explicit Euler step.

    ``beta = atan(tan(delta) / 2)``, ``x' = v cos(psi + beta)``, ``y' = v sin(psi + beta)``,
    ``psi' = v sin(beta) / (L / 2)``, ``v' = a`` (highway-env ``Vehicle.step``).

    Args:
        state: ``(..., 4)`` x [m], y [m], yaw [rad], v [m/s] at the centre.
        accel: ``(...)`` [m/s^2].
        steer: ``(...)`` [rad] front-wheel angle.
        dt: [s] step.
        length: [m] vehicle length L (highway-env: 5 m).

    Returns:
        ``(..., 4)`` next state.
    """
    x, y, yaw, v = (state[..., i] for i in range(4))
    beta = np.arctan(0.5 * np.tan(steer))
    return np.stack(
        (
            x + v * np.cos(yaw + beta) * dt,
            y + v * np.sin(yaw + beta) * dt,
            yaw + v * np.sin(beta) / (0.5 * length) * dt,
            v + accel * dt,
        ),
        axis=-1,
    )


def ks_jacobians(ks: FloatArray, u: FloatArray, p: VehicleParams) -> tuple[FloatArray, FloatArray]:
    """Continuous-time Jacobians of :func:`ks_derivative`.

    Args:
        ks: ``(..., 5)`` KS states (rear axle).
        u: ``(..., 2)`` already-clipped inputs (accel [m/s^2], steering rate [rad/s]).
        p: vehicle parameters.

    Returns:
        ``A (..., 5, 5)`` = d f / d ks and ``B (..., 5, 2)`` = d f / d u.
    """
    yaw = ks[..., KSIdx.YAW]
    v = ks[..., KSIdx.V]
    steer = ks[..., KSIdx.STEER]
    lead = ks.shape[:-1]
    a_mat = np.zeros((*lead, 5, 5))
    cy, sy = np.cos(yaw), np.sin(yaw)
    a_mat[..., 0, KSIdx.YAW] = -v * sy
    a_mat[..., 0, KSIdx.V] = cy
    a_mat[..., 1, KSIdx.YAW] = v * cy
    a_mat[..., 1, KSIdx.V] = sy
    a_mat[..., 2, KSIdx.V] = np.tan(steer) / p.wheelbase
    a_mat[..., 2, KSIdx.STEER] = v / (p.wheelbase * np.cos(steer) ** 2)
    b_mat = np.zeros((*lead, 5, 2))
    b_mat[..., 3, KSInputIdx.ACCEL] = 1.0
    b_mat[..., 4, KSInputIdx.STEER_RATE] = 1.0
    return a_mat, b_mat


def ks_step_linearised(
    ks: FloatArray, u: FloatArray, dt: float, p: VehicleParams, substeps: int = 4
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One :func:`ks_step` and its exact analytic Jacobians, batched over any leading axes.

    The sensitivities are propagated through the same RK4 stages as :func:`ks_step` (forward-mode
    chain rule with :func:`ks_jacobians`), so they are the derivatives of the discrete map the
    rollout uses, not of an Euler approximation. Input clipping is treated as the identity
    (the smoother keeps inputs inside the clip bounds).

    Args:
        ks: ``(..., 5)`` KS states.
        u: ``(..., 2)`` inputs (accel [m/s^2], steering rate [rad/s]); clipped as in ks_step.
        dt: step [s].
        p: vehicle parameters.
        substeps: RK4 sub-steps (must match ks_step's default to linearise the rollout).

    Returns:
        ``next (..., 5)`` (equal to ``ks_step(ks, u, dt, p, substeps)``), ``A (..., 5, 5)`` =
        d next / d ks and ``B (..., 5, 2)`` = d next / d u.
    """
    check_step_args(dt, substeps)
    ks, u = check_ks_batch(ks, u)
    uc = clip_inputs(ks, u, p)
    h = dt / substeps
    lead = ks.shape[:-1]
    x = ks
    # S = d x / d [ks, u], shape (..., 5, 7)
    sens = np.zeros((*lead, 5, 7))
    sens[..., :, :5] = np.eye(5)
    du = np.zeros((*lead, 2, 7))
    du[..., 0, 5] = 1.0
    du[..., 1, 6] = 1.0

    def stage(xs: FloatArray, ss: FloatArray) -> tuple[FloatArray, FloatArray]:
        a_c, b_c = ks_jacobians(xs, uc, p)
        return ks_derivative(xs, uc, p), a_c @ ss + b_c @ du

    for _ in range(substeps):
        k1, d1 = stage(x, sens)
        k2, d2 = stage(x + 0.5 * h * k1, sens + 0.5 * h * d1)
        k3, d3 = stage(x + 0.5 * h * k2, sens + 0.5 * h * d2)
        k4, d4 = stage(x + h * k3, sens + h * d3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        sens = sens + (h / 6.0) * (d1 + 2.0 * d2 + 2.0 * d3 + d4)
    return x, sens[..., :, :5], sens[..., :, 5:]


def _one_plus_cos_sin(cs: FloatArray) -> None:
    """In place on ``cs (2, ...)`` holding half-angles ``a`` in ``cs[1]``: ``cs[0] = 1 + cos(2a)``,
    ``cs[1] = sin(2a)``.

    Evaluated through the half-angle tangent ``t = tan(a)``: ``1 + cos = 2 / (1 + t^2)``,
    ``sin = t (1 + cos)``. In the numpy build measured (2.4, x86-64) float64 ``tan`` is
    SIMD-vectorised while ``cos`` and ``sin`` are not (about 3 ns against 15-25 ns per element),
    and they are most of the work of the KS rollout. Equal to ``np.cos`` / ``np.sin`` to ~3e-16
    absolute for every angle (t stays finite: no double lies on an odd multiple of pi / 2). A
    caller that needs ``cos`` subtracts the 1, best after weighting (absolute accuracy:
    ``1 + cos <= 2``).
    """
    np.tan(cs[1], out=cs[1])
    np.multiply(cs[1], cs[1], out=cs[0])
    cs[0] += 1.0
    np.divide(2.0, cs[0], out=cs[0])
    cs[1] *= cs[0]


# RK4 stages of one sub-step [t_j, t_j + h] for x' = v cos(psi), y' = v sin(psi), yaw' = g(t):
# k1 at (t_j, psi_j), k2 at (t_j + h/2, psi_j + h/2 g(t_j)),
# k3 at (t_j + h/2, psi_j + h/2 g(t_j + h/2)), k4 at (t_j + h, psi_j + h g(t_j + h/2)),
# weights (1, 2, 2, 1) / 6; the yaw itself gets Simpson's rule
# psi_{j+1} = psi_j + h/6 (g(t_j) + 4 g(t_j + h/2) + g(t_j + h)).
_RK4_W = np.array([1.0, 2.0, 2.0, 1.0])
_RK4_T = np.array([0, 1, 1, 2])  # k1..k4 are evaluated at t_j + _RK4_T h/2
_DIAG5 = np.arange(5)


@dataclass(frozen=True, slots=True)
class _RK4Grid:
    """Constants of one step of ``n`` RK4 sub-steps of length ``h`` as small matrices.

    Within a step v and delta are linear in time, so everything the RK4 stages need is known on
    the half-sub-step grid ``t_i = i h/2``, i = 0..2n (the times of all stages): with
    ``z (2n+2, M)`` = the yaw rate g at the grid points and, last row, the yaw at the step
    start, the yaw increment over the step is ``simpson @ z[:-1]`` and the yaws of the 4n
    stages (row ``s n + j``: stage s = k1..k4 of sub-step j) are ``yaw_w @ z``. Applying these
    to a whole batch of steps (the columns) replaces loops over sub-steps and stages by one
    matrix product each.
    """

    lin: FloatArray  # (2n+1, 2) rows (1, t_i): a linear function on the grid, lin @ (x0, rate)
    t_grid: FloatArray  # (2n+1,) [s] t_i
    simpson: FloatArray  # (2n+1,) [s] Simpson's rule over the sub-steps, summed
    yaw_w: FloatArray  # (4n, 2n+2) [s | 1] stage yaws from (g on the grid, initial yaw)
    yaw_w_t: FloatArray  # (2n+2, 4n) its transpose (C order)
    half_yaw_w: FloatArray  # (4n, 2n+2) yaw_w / 2 (exact)
    w_sel: FloatArray  # (4n, 2n+1) RK4 weight w_s at the grid index of every stage's time
    w_grid: FloatArray  # (2n+1,) column sums of w_sel: sum_stages w v = w_grid @ v
    w_t: FloatArray  # (2, 4n) rows w_s, w_s t_s


@functools.lru_cache(maxsize=32)
def _rk4_grid(n: int, h: float) -> _RK4Grid:
    """:class:`_RK4Grid` for ``n`` sub-steps of ``h`` [s] (cached; the arrays are read-only)."""
    k6 = h / 6.0
    j = np.arange(n)
    sub = np.zeros((n, 2 * n + 1))  # yaw increment of every sub-step
    sub[j, 2 * j] = k6
    sub[j, 2 * j + 1] = 4.0 * k6
    sub[j, 2 * j + 2] = k6
    stage = np.zeros((4, n, 2 * n + 2))
    stage[:, 1:, :-1] = np.cumsum(sub, axis=0)[:-1]  # yaw at the start of sub-step j
    stage[1, j, 2 * j] += 0.5 * h  # k2: + h/2 g(t_j)
    stage[2, j, 2 * j + 1] += 0.5 * h  # k3: + h/2 g(t_j + h/2)
    stage[3, j, 2 * j + 1] += h  # k4: + h g(t_j + h/2)
    stage[..., -1] = 1.0  # + the yaw at the step start
    yaw_w = stage.reshape(4 * n, 2 * n + 2)
    t_grid = np.arange(2 * n + 1, dtype=np.float64) * (0.5 * h)
    i_stage = (_RK4_T[:, None] + 2 * j).ravel()
    w_stage = np.repeat(_RK4_W, n)
    w_sel = np.zeros((4 * n, 2 * n + 1))
    w_sel[np.arange(4 * n), i_stage] = w_stage
    grid = _RK4Grid(
        lin=np.column_stack((np.ones(2 * n + 1), t_grid)),
        t_grid=t_grid,
        simpson=sub.sum(axis=0),
        yaw_w=yaw_w,
        yaw_w_t=np.ascontiguousarray(yaw_w.T),
        half_yaw_w=0.5 * yaw_w,
        w_sel=w_sel,
        w_grid=w_sel.sum(axis=0),
        w_t=np.stack((w_stage, w_stage * t_grid[i_stage])),
    )
    for arr in (
        grid.lin,
        grid.t_grid,
        grid.simpson,
        grid.yaw_w,
        grid.yaw_w_t,
        grid.half_yaw_w,
        grid.w_sel,
        grid.w_grid,
        grid.w_t,
    ):
        arr.flags.writeable = False
    return grid


class _RolloutStages(NamedTuple):
    """What :func:`_rollout_states` computed on the way, for :func:`ks_rollout_linearised`; one
    column per step (M = K T, step-major within a rollout)."""

    states: FloatArray  # (K, T+1, 5)
    vd: FloatArray  # (2, 2n+1, M) v, delta on the grid of _RK4Grid
    tan_d: FloatArray  # (2n+1, M) tan(delta) there
    cs: FloatArray  # (2, 4n, M) (1 + cos, sin) of the stage yaws
    wv: FloatArray  # (4n, M) RK4 weight times speed of every stage
    # with lin_yaws: ks_linearise's yaw increments (M,), and where (flat indices into
    # (4n, M)) and to what its halved stage yaws differ from the rollout's
    lin_dyaw: FloatArray | None
    lin_flip: IntArray | None
    lin_half: FloatArray | None


def _rollout_clip(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    v_floor: float | None,
    steer_box: bool,
    bounded: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """The input clipping of :func:`ks_rollout_fast`: ``(pre, uc, vd0, converged)`` with the speed
    and steering at every step start ``pre (2, K, T)``, the clipped inputs ``uc (2, K, T)``
    (accel, steering rate), the initial speed and steering ``vd0 (2, K)``, and whether the
    fixed point was reached (it always is within T passes unless an input or state is NaN);
    ``bounded``: :func:`_sequential_clip` instead."""
    if bounded:
        return _sequential_clip(ks0, u, dt, p, v_floor, steer_box)
    pre, uc, vd0, converged = _clip_kernel(
        kernel_array(ks0),
        kernel_array(u),
        float(dt),
        _clip_limits(p),
        np.nan if v_floor is None else float(v_floor),
        steer_box,
    )
    return pre, uc, vd0, bool(converged)


@numba.njit(cache=True, inline="always")
def _pre_step_states(pre: FloatArray, uc: FloatArray, vd0: FloatArray, dt: float) -> None:
    """Speed and steering ``pre (2, K, T)`` at the step starts under the inputs ``uc (2, K, T)``
    from ``vd0 (2, K)``: ``cumsum(uc[..., :-1]) * dt + vd0``, in numpy's order."""
    for c in range(2):
        for k in range(pre.shape[1]):
            pre[c, k, 0] = vd0[c, k]
            acc = 0.0
            for t in range(1, pre.shape[2]):
                acc = uc[c, k, t - 1] if t == 1 else acc + uc[c, k, t - 1]
                pre[c, k, t] = acc * dt + vd0[c, k]


@numba.njit(cache=True)
def _clip_kernel(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    lim: FloatArray,
    v_floor: float,
    steer_box: bool,
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """The clipping fixed point of :func:`_rollout_clip` (compiled: numba): ``lim`` as
    :func:`_clip_limits`, ``v_floor`` NaN for none. Per pass, the speed and steering at every
    step start under the current inputs (cumulative sums, scaled by dt, plus the start: numpy's
    order), then :func:`_clip_rule`, ``steer_box`` (:func:`_steer_box_rule`) and ``v_floor``
    (:func:`_floor_rule`) on the raw inputs there."""
    k_n, t_n = u.shape[0], u.shape[1]
    u_raw = np.empty((2, k_n, t_n))
    for k in range(k_n):
        for t in range(t_n):
            u_raw[0, k, t], u_raw[1, k, t] = u[k, t, 0], u[k, t, 1]
    uc = u_raw.copy()
    new = np.empty_like(uc)
    vd0 = np.empty((2, k_n))
    vd0[0], vd0[1] = ks0[:, 3], ks0[:, 4]  # (KSIdx.V, KSIdx.STEER)
    pre = np.empty((2, k_n, t_n))
    converged = False
    for _ in range(t_n + 1):
        _pre_step_states(pre, uc, vd0, dt)  # under the current inputs
        same = True
        for k in range(k_n):
            for t in range(t_n):
                v, d = pre[0, k, t], pre[1, k, t]
                acc_c, rate = _clip_rule(v, d, u_raw[0, k, t], u_raw[1, k, t], lim)
                if steer_box:
                    rate = _steer_box_rule(d, rate, lim, dt)
                if v_floor == v_floor:
                    acc_c = _floor_rule(v, acc_c, v_floor, dt)
                new[0, k, t], new[1, k, t] = acc_c, rate
                if not (acc_c == uc[0, k, t] and rate == uc[1, k, t]):
                    same = False
        if same:
            converged = True
            break
        uc, new = new, uc
    else:
        _pre_step_states(pre, uc, vd0, dt)  # (pre was from the inputs before the last pass)
    return pre, uc, vd0, converged


def _sequential_clip(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    v_floor: float | None,
    steer_box: bool,
) -> tuple[FloatArray, FloatArray, FloatArray, bool]:
    """:func:`_rollout_clip` with the rules of ``ks_rollout_fast(bounded=True)``, step by step
    (the friction rule couples a step's acceleration and the next step's steering, so the
    all-steps fixed point need not settle):
    at every step start the rules of :func:`_rollout_clip`, and the acceleration is clipped to
    the friction circle's remaining budget ``sqrt(a_max^2 - a_lat^2)``, ``a_lat = v^2 tan(delta)
    / l_wb``; the steering rate keeps the next step's start within ``|a_lat| <= a_max`` at the
    next step's speed, as far as the rate limits (which win) allow, and the acceleration is
    limited so that they allow it."""
    k_n, t_n = u.shape[0], u.shape[1]
    u_raw = np.ascontiguousarray(u.transpose(2, 0, 1), dtype=np.float64)
    uc = np.empty_like(u_raw)
    vd0 = np.ascontiguousarray(ks0[:, KSIdx.V : KSIdx.STEER + 1].T)  # (2, K)
    pre = np.empty((2, k_n, t_n))
    pre[:, :, :1] = vd0[:, :, None]  # (T = 0: nothing)
    tan_max = p.a_max * p.wheelbase  # |v^2 tan(delta)| on the circle with no acceleration
    lim = _clip_limits(p)
    step = np.empty((2, k_n))
    v, d = np.empty(k_n), np.empty(k_n)  # (contiguous copies of the step start)
    for i in range(t_n):
        v[:], d[:] = pre[0, :, i], pre[1, :, i]
        acc, rate = step
        _clip_arrays(v, d, u_raw[0, :, i].copy(), u_raw[1, :, i].copy(), lim, acc, rate)
        budget = np.sqrt(np.maximum(p.a_max**2 - lateral_accel(v, d, p.wheelbase) ** 2, 0.0))
        np.minimum(np.maximum(acc, -budget), budget, out=acc)
        # no faster than the speed at which the angle the rate limits leave reachable by the
        # next step start is still inside the circle
        toward = np.where(d > 0.0, -p.steer_rate_min, p.steer_rate_max) * dt
        # (an angle beyond pi/2, i.e. a start beyond any vehicle's limits, counts as pi/2: tan
        # would turn negative there and the square root NaN)
        tan_next = np.tan(np.minimum(np.maximum(np.abs(d) - toward, 0.0), 0.5 * np.pi))
        with np.errstate(divide="ignore"):
            v_cap = np.sqrt(tan_max / tan_next)  # (inf where the angle can reach 0)
        # (and, unlike CommonRoad's rule, which only stops accelerating at v_max, not past it;
        # the same in reverse, towards -v_cap and v_min)
        np.minimum(acc, np.maximum((np.minimum(v_cap, p.v_max) - v) / dt, 0.0), out=acc)
        np.maximum(acc, np.minimum((np.maximum(-v_cap, p.v_min) - v) / dt, 0.0), out=acc)
        _box_floor_arrays(
            v, d, acc, rate, lim, dt, np.nan if v_floor is None else float(v_floor), steer_box
        )
        if i + 1 < t_n:
            v_next = v + acc * dt
            d_lim = np.arctan(tan_max / np.maximum(v_next**2, 1e-9))
            np.minimum(np.maximum(rate, (-d_lim - d) / dt), (d_lim - d) / dt, out=rate)
            np.minimum(np.maximum(rate, p.steer_rate_min), p.steer_rate_max, out=rate)
            pre[0, :, i + 1] = v_next
            pre[1, :, i + 1] = d + rate * dt
        uc[:, :, i] = step
    return pre, uc, vd0, True


def _rollout_states(
    ks0: FloatArray,
    pre: FloatArray,
    uc: FloatArray,
    vd0: FloatArray,
    dt: float,
    p: VehicleParams,
    substeps: int,
    tan_out: FloatArray | None = None,
    lin_yaws: bool = False,
    cs_out: FloatArray | None = None,
) -> _RolloutStages:
    """The states of :func:`ks_rollout_fast` from the output of :func:`_rollout_clip`, and the
    stage quantities computed for them.

    ``tan_d`` is written to ``tan_out`` if given (otherwise it is overwritten, and the returned
    ``tan_d`` holds the yaw rates). With ``lin_yaws`` (and ``tan_out``), the yaw increments
    and stage yaws :func:`ks_linearise` computes about the result are compared to the
    rollout's: its yaw rates ``v (tan / l_wb)`` can round differently from ``(v tan) / l_wb``.
    ``cs`` is written to ``cs_out`` (C-contiguous ``(2, 4n, M)``) if given.
    """
    k_n, t_n = uc.shape[1], uc.shape[2]
    n = substeps
    h = dt / n
    # With the speed and steering at every step start known, the steps are independent but for
    # their initial yaw: as columns (M = K T) they go through the RK4 stages at once with the
    # matrices of _RK4Grid. The yaw increments only depend on v and delta; cumulated over the
    # steps they give the step-start yaws, and from those the stage yaws and x, y.
    rk = _rk4_grid(n, h)
    m = k_n * t_n
    base = np.empty((2, 2, m))  # (v, delta) x (value at the step start, rate)
    base[:, 0] = pre.reshape(2, m)
    base[:, 1] = uc.reshape(2, m)
    vd = np.matmul(rk.lin, base)  # (2, 2n+1, M) v, delta on the grid
    z = np.empty((2 * n + 2, m))  # yaw rate on the grid; last row: yaw at the step start
    g = z[:-1]
    tan_d = g if tan_out is None else tan_out
    np.tan(vd[1], out=tan_d)
    np.multiply(tan_d, vd[0], out=g)
    g /= p.wheelbase
    yaw0 = ks0[:, KSIdx.YAW]
    yaw_end = np.cumsum(np.matmul(rk.simpson, g).reshape(k_n, t_n), axis=1)  # (K, T)
    yaw_end += yaw0[:, None]
    yaw_start = z[-1].reshape(k_n, t_n)
    yaw_start[:, :1] = yaw0[:, None]
    yaw_start[:, 1:] = yaw_end[:, :-1]
    lin_dyaw = lin_flip = lin_half = None
    half_l = None
    if lin_yaws:
        # (the operations of ks_linearise: g[1] = tan / l_wb, g[0] = v g[1], dyaw = simpson @ g
        # and half_yaw_w @ (g[0], yaw0), on arrays of the same layout)
        zl = np.empty((2 * n + 2, m))
        np.divide(tan_d, p.wheelbase, out=zl[:-1])
        np.multiply(vd[0], zl[:-1], out=zl[:-1])
        zl[-1] = z[-1]
        lin_dyaw = np.matmul(rk.simpson, zl[:-1])
        half_l = np.matmul(rk.half_yaw_w, zl)
        del zl
    # half the stage yaws (halving is exact), where _one_plus_cos_sin expects them: (2, 4n, M)
    cs = np.empty((2, 4 * n, m)) if cs_out is None else cs_out
    np.matmul(rk.half_yaw_w, z, out=cs[1])
    if half_l is not None:
        lin_flip = np.flatnonzero(half_l != cs[1])
        lin_half = half_l.ravel()[lin_flip]
        del half_l
    _one_plus_cos_sin(cs)
    # x and y increments of every step: h/6 sum_stages w v (cos, sin)(yaw_s), (2, M)
    wv = np.matmul(rk.w_sel, vd[0])
    dxy = np.einsum("csm,sm->cm", cs, wv)
    dxy[0] -= np.matmul(rk.w_grid, vd[0])  # (1 + cos) -> cos
    dxy *= h / 6.0

    # the states after every step, assembled channel-first (5, K, T), then (K, T+1, 5)
    out_t = np.empty((5, k_n, t_n))
    np.cumsum(dxy.reshape(2, k_n, t_n), axis=2, out=out_t[0:2])
    out_t[0:2] += ks0.T[KSIdx.X : KSIdx.Y + 1, :, None]
    out_t[KSIdx.YAW] = yaw_end
    np.cumsum(uc, axis=2, out=out_t[KSIdx.V :])
    out_t[KSIdx.V :] *= dt
    out_t[KSIdx.V :] += vd0[:, :, None]
    out = np.empty((k_n, t_n + 1, 5))
    out[:, 0] = ks0
    out[:, 1:] = out_t.transpose(1, 2, 0)
    return _RolloutStages(out, vd, tan_d, cs, wv, lin_dyaw, lin_flip, lin_half)


def ks_rollout_fast(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    substeps: int = 4,
    v_floor: float | None = None,
    steer_box: bool = False,
    bounded: bool = False,
) -> tuple[FloatArray, FloatArray]:
    """:func:`ks_rollout` vectorised over time, and the inputs after clipping.

    In the KS model v and delta have constant derivatives over a step and yaw' does not depend
    on the position or yaw, so every RK4 stage of :func:`ks_step` is known in closed form once the
    (clipped) inputs are: the rollout becomes cumulative sums over the sub-step grid. Clipping
    depends on the state, so it is iterated to its fixed point (usually one pass), which is the
    sequential result. Agrees with :func:`ks_rollout` to rounding (~1e-12).

    Args:
        ks0: ``(K, 5)`` initial KS states.
        u: ``(K, T, 2)`` inputs (accel [m/s^2], steering rate [rad/s]).
        dt: step [s].
        p: vehicle parameters.
        substeps: RK4 sub-steps per step (as ks_step).
        v_floor: optional [m/s] speed the rollout never brakes below (e.g. 0 for "never
            reverse"): where ``v >= v_floor - V_FLOOR_TOL``, accel is raised to at least
            ``(v_floor - v)/dt``.
            Solver tolerances otherwise leave speeds like -1e-4 m/s.
        steer_box: if True, the steering rate is limited so that an angle inside
            ``[steer_min, steer_max]`` stays inside at the end of the step (CommonRoad only
            zeroes the rate once the limit is reached, which lets an angle overshoot by
            up to one step).
        bounded: if True, the inputs are also clipped step by step so that every step start
            meets every vehicle bound (:meth:`ConstraintSet.from_vehicle`) when the first one
            does: CommonRoad's friction circle ``a^2 + (v^2 tan(delta) / l_wb)^2 <= a_max^2``
            (the accel to the budget the lateral part leaves, the steering rate so that the
            next step starts inside the circle, and the accel low enough for the rate limits
            to allow that) and ``v_min <= v <= v_max`` (CommonRoad only stops accelerating at
            them).
            The smoother's last resort for a rollout its QPs left beyond a bound; a python
            loop over the steps, so slower.

    Returns:
        ``states (K, T+1, 5)`` and ``u_clipped (K, T, 2)``, the inputs the rollout applied.

    Raises:
        ValueError: on shapes other than these, a dt that is not a finite scalar > 0, substeps
            not an integer >= 1 or a non-finite v_floor.
    """
    check_step_args(dt, substeps, v_floor)
    ks0, u = check_rollout_args(ks0, u)
    pre, uc, vd0, _ = _rollout_clip(ks0, u, dt, p, v_floor, steer_box, bounded)
    out = _rollout_states(ks0, pre, uc, vd0, dt, p, substeps).states
    return out, np.ascontiguousarray(uc.transpose(1, 2, 0))


def ks_linearise(
    ks: FloatArray, u: FloatArray, dt: float, p: VehicleParams, substeps: int = 4
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Same result as :func:`ks_step_linearised`, in closed form and vectorised over sub-steps.

    Uses the structure exploited by :func:`ks_rollout_fast` (v and delta linear in time within a
    step, yaw' independent of position and yaw): the RK4 stages and their gradients with respect
    to (yaw, v, delta, accel, steering rate) are written out directly, which is several times
    faster than propagating 5x7 sensitivities through every stage.

    Args:
        ks: ``(..., 5)`` KS states at the start of the steps.
        u: ``(..., 2)`` inputs (clipped as in ks_step).
        dt: step [s].
        p: vehicle parameters.
        substeps: RK4 sub-steps (as ks_step).

    Returns:
        ``next (..., 5)``, ``A (..., 5, 5)``, ``B (..., 5, 2)`` as :func:`ks_step_linearised`.
    """
    check_step_args(dt, substeps)
    ks, u = check_ks_batch(ks, u)
    lead = ks.shape[:-1]
    n = substeps
    h = dt / n
    k6 = h / 6.0
    l_wb = p.wheelbase
    rk = _rk4_grid(n, h)
    # one column per (batched) step
    x0 = np.ascontiguousarray(ks.reshape(-1, 5).T)  # (5, M)
    u0 = np.ascontiguousarray(u.reshape(-1, 2).T)  # (2, M)
    m = x0.shape[1]
    base = np.empty((2, 2, m))  # (v, delta) x (value at the step start, clipped rate)
    base[:, 0] = x0[KSIdx.V : KSIdx.STEER + 1]
    _clip_arrays(
        x0[KSIdx.V], x0[KSIdx.STEER], u0[0], u0[1], _clip_limits(p), base[0, 1], base[1, 1]
    )  # (rows of C-contiguous arrays: contiguous)
    ar = base[:, 1]  # (accel, steering rate)

    # v and delta on the grid of _RK4Grid, (2, 2n+1, M); there the yaw rate
    # g = v tan(delta) / l_wb and its gradient w.r.t. q = (v, delta, a, r):
    # gq = (g, dg/dv, dg/ddelta, dg/da, dg/dr), (5, 2n+2, M), the last row being the
    # initial yaw and its gradient w.r.t. q (0), as _RK4Grid.yaw_w expects
    vd = np.matmul(rk.lin, base)
    tan_d = np.tan(vd[1])
    gq = np.empty((5, 2 * n + 2, m))
    g = gq[:, :-1]
    np.divide(tan_d, l_wb, out=g[1])
    np.multiply(vd[0], g[1], out=g[0])
    np.multiply(tan_d, tan_d, out=tan_d)
    tan_d += 1.0
    np.multiply(vd[0], tan_d, out=g[2])
    g[2] /= l_wb  # v / (l_wb cos^2(delta))
    np.multiply(g[1:3], rk.t_grid[:, None], out=g[3:5])  # dv/da = ddelta/dr = t
    gq[0, -1] = x0[KSIdx.YAW]
    gq[1:, -1] = 0.0
    # yaw increment over the step and its gradient w.r.t. q, (5, M)
    dyaw = np.matmul(rk.simpson, g)
    # (cos, sin) of the stage yaws, from their halves, (2, 4n, M)
    cs = np.empty((2, 4 * n, m))
    np.matmul(rk.half_yaw_w, gq[0], out=cs[1])
    _one_plus_cos_sin(cs)
    cs[0] -= 1.0
    vcs = cs * np.matmul(rk.w_sel, vd[0])  # w v (cos, sin) of every stage

    # x_next = x0 + h/6 sum_stages w v cos(yaw_s) (y likewise with sin); by the chain rule
    # d/dz of a stage term is w cos dv_s/dz - w v sin dyaw_s/dz for z = (yaw0, v, delta, a, r),
    # with dv_s/dz = (0, 1, 0, t_s, 0) and dyaw_s/dz = yaw_w @ dgq/dz. The second part is
    # contracted in reverse order, first yaw_w^T with the stage terms, (2, 2n+2, M), then with
    # the gradients on the grid (the last row, the initial yaw, has d/dyaw0 = 1): no
    # (5, 4n, M) array of stage-yaw gradients is formed.
    back = np.matmul(rk.yaw_w_t, vcs)
    e = np.empty((2, 5, m))  # sum_stages w v (cos, sin) dyaw_s/dz
    e[:, 0] = back[:, -1]
    np.einsum("cim,zim->czm", back[:, :-1], g[1:], out=e[:, 1:])
    jac = np.empty((2, 5, m))  # d (x, y)_next / dz
    np.negative(e[1], out=jac[0])
    jac[1] = e[0]
    wt = np.matmul(rk.w_t, cs)  # (2, 2, M): sum_stages w (cos, sin), w t_s (cos, sin)
    jac[:, 1] += wt[:, 0]
    jac[:, 3] += wt[:, 1]
    jac *= k6

    # assembled channel-first ((5, M), (5, 5, M), (5, 2, M)), transposed once at the end;
    # e[:, 0] = sum_stages w v (cos, sin) (the yaw_w column of the initial yaw is all ones)
    nxt = np.empty((5, m))
    np.multiply(k6, e[:, 0], out=nxt[0:2])
    nxt[KSIdx.YAW] = dyaw[0]
    np.multiply(dt, ar, out=nxt[KSIdx.V :])
    nxt += x0
    a_t = np.zeros((5, 5, m))
    a_t[_DIAG5, _DIAG5] = 1.0
    a_t[0:2, KSIdx.YAW :] = jac[:, 0:3]
    a_t[KSIdx.YAW, KSIdx.V :] = dyaw[1:3]
    b_t = np.zeros((5, 2, m))
    b_t[0:2] = jac[:, 3:5]
    b_t[KSIdx.YAW] = dyaw[3:5]
    b_t[KSIdx.V, KSInputIdx.ACCEL] = dt
    b_t[KSIdx.STEER, KSInputIdx.STEER_RATE] = dt
    return (
        np.ascontiguousarray(nxt.T).reshape(*lead, 5),
        np.ascontiguousarray(a_t.transpose(2, 0, 1)).reshape(*lead, 5, 5),
        np.ascontiguousarray(b_t.transpose(2, 0, 1)).reshape(*lead, 5, 2),
    )


@dataclass(frozen=True, slots=True)
class _LinConsts:
    """Constant matrices of :func:`ks_rollout_linearised` for ``n`` sub-steps of a step ``dt``
    [s] and the wheelbase ``l_wb`` [m] (read-only; the grid is that of :class:`_RK4Grid`)."""

    w_t: FloatArray  # (2, 4n) k6 (w_s, w_s t_s), k6 = h / 6
    sign_k6: FloatArray  # (2, 1) (-k6, k6)
    grid_w: FloatArray  # (2, 1, 2, 2n+1) -+k6 (1, t_i) / l_wb for the x and y rows
    simpson_w: FloatArray  # (2, 2n+1) (1, t_i) simpson_i / l_wb: the same for the yaw increment


@functools.lru_cache(maxsize=32)
def _lin_consts(n: int, dt: float, l_wb: float) -> _LinConsts:
    """:class:`_LinConsts` (cached)."""
    h = dt / n
    k6 = h / 6.0
    rk = _rk4_grid(n, h)
    lin_t = rk.lin.T / l_wb  # rows 1 / l_wb, t_i / l_wb
    consts = _LinConsts(
        w_t=k6 * rk.w_t,
        sign_k6=np.array([[-k6], [k6]]),
        grid_w=np.stack((-k6 * lin_t, k6 * lin_t))[:, None],
        simpson_w=lin_t * rk.simpson,
    )
    for arr in (consts.w_t, consts.sign_k6, consts.grid_w, consts.simpson_w):
        arr.flags.writeable = False
    return consts


def _floor_keeps_clip(v_floor: float, dt: float, p: VehicleParams) -> bool:
    """True if the ``v_floor`` rule of :func:`ks_rollout_fast` cannot move an input out of what
    :func:`clip_inputs` leaves unchanged.

    The floor only raises accel, to ``f = (v_floor - v) / dt`` where ``v_floor - V_FLOOR_TOL <=
    v``; clip_inputs would change that only if ``f > 0`` (``v < v_floor``) and either ``f``
    exceeds the engine-power limit at ``v`` (at least ``a_max min(1, v_switch / v_floor)`` for
    ``v < v_floor``) or ``v >= v_max - LIMIT_TOL`` (only possible if ``v_floor > v_max -
    LIMIT_TOL``). Checked with a factor-2 margin on the rounding of ``f``; False (the caller
    then re-clips) for NaN or absurd parameters, e.g. dt ~ 1e-10 s.
    """
    f_max = 2.0 * (V_FLOOR_TOL + 1e-15 * abs(v_floor)) / dt
    pos_min = p.a_max * min(1.0, p.v_switch / v_floor) if v_floor > 0.0 else p.a_max
    return bool(v_floor <= p.v_max - LIMIT_TOL and f_max < 0.5 * pos_min)


def ks_rollout_linearised(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    substeps: int = 4,
    v_floor: float | None = None,
    steer_box: bool = False,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`ks_rollout_fast` and :func:`ks_linearise` about that rollout, in one pass.

    Returns what ::

        states, u_clipped = ks_rollout_fast(ks0, u, dt, p, substeps, v_floor, steer_box)
        nxt, a_mat, b_mat = ks_linearise(states[:, :-1], u_clipped, dt, p, substeps)

    returns, in less time (measured: 1.3x at K T = 540 when neither pays page faults, up to
    1.7x when the two calls do; 1.75-1.85x at K T = 3000, where fewer large temporaries also
    mean fewer page faults): the linearisation reuses the rollout's RK4 stages (speeds and
    steering angles on the sub-step grid, tan of the angles, cos / sin of the stage yaws) and
    only adds the gradients.

    * ``states`` and ``u_clipped`` are bit-identical to ks_rollout_fast's (the same code
      computes them).
    * ``nxt`` is bit-identical to ks_linearise's: its operations are repeated on the same
      bits. ks_linearise's yaw rates ``v (tan / l_wb)`` round differently from the rollout's
      ``(v tan) / l_wb``, and so, now and then (~1 % of them), its stage yaws: there its
      cos / sin are recomputed.
    * ``A`` and ``B`` agree with ks_linearise's to rounding (the gradient sums are taken in
      another order): ~1e-15 relative, <= 1.1e-14 absolute on the edge cases of the tests.

    ks_linearise clips its inputs at the states it is given. At the rollout's own step-start
    states the rollout's clipped inputs are a fixed point of that clip (rate bounds, angle
    limits, steer_box, power limit), except where ``v_floor`` raised an acceleration beyond what
    clip_inputs allows, which needs ``v_floor > v_max`` or a floor correction (at most
    ``~1e-9 / dt``) above the power limit (see :func:`_floor_keeps_clip`); in those cases, for
    NaN inputs (no clipping fixed point) and for empty batches this function calls ks_linearise
    itself, so the result is the same in every case.

    Args:
        ks0: ``(K, 5)`` initial KS states.
        u: ``(K, T, 2)`` inputs (accel [m/s^2], steering rate [rad/s]).
        dt: step [s].
        p: vehicle parameters.
        substeps: RK4 sub-steps per step (as ks_step).
        v_floor: as :func:`ks_rollout_fast`.
        steer_box: as :func:`ks_rollout_fast`.

    Returns:
        ``states (K, T+1, 5)`` and ``u_clipped (K, T, 2)`` as ks_rollout_fast; ``next (K, T, 5)``
        (one step from every step-start state: to rounding, but not bitwise, ``states[:, 1:]``),
        ``A (K, T, 5, 5)`` = d next / d states[:, :-1] and ``B (K, T, 5, 2)`` =
        d next / d u_clipped, as ks_linearise (all C-contiguous).

    Raises:
        ValueError: as :func:`ks_rollout_fast`.
    """
    check_step_args(dt, substeps, v_floor)
    ks0, u = check_rollout_args(ks0, u)
    k_n, t_n = u.shape[0], u.shape[1]
    n = substeps
    h = dt / n
    k6 = h / 6.0
    m = k_n * t_n
    l_wb = p.wheelbase
    pre, uc, vd0, converged = _rollout_clip(ks0, u, dt, p, v_floor, steer_box)
    if not (converged and m > 0 and (v_floor is None or _floor_keeps_clip(v_floor, dt, p))):
        states = _rollout_states(ks0, pre, uc, vd0, dt, p, n).states
        u_clipped = np.ascontiguousarray(uc.transpose(1, 2, 0))
        return (states, u_clipped, *ks_linearise(states[:, :-1], u_clipped, dt, p, substeps))

    # q = (tan(delta), v (1 + tan^2(delta))) on the grid: l_wb times d g / d (v, delta) of the
    # yaw rate g = v tan(delta) / l_wb (the 1 / l_wb is in the weights of _LinConsts)
    q = np.empty((2, 2 * n + 1, m))
    # the rollout's (1 + cos, sin) of the stage yaws, (2, 4n, M), and later the products of
    # the gradients, (2, 2, 2n+1, M), in one buffer
    buf = np.empty((8 * n + 4) * m)
    st = _rollout_states(
        ks0,
        pre,
        uc,
        vd0,
        dt,
        p,
        n,
        tan_out=q[0],
        lin_yaws=True,
        cs_out=buf[: 8 * n * m].reshape(2, 4 * n, m),
    )
    states = st.states
    u_clipped = np.ascontiguousarray(uc.transpose(1, 2, 0))
    rk = _rk4_grid(n, h)
    c = _lin_consts(n, dt, l_wb)
    # (large temporaries are released early and reused: at K T ~ 3000 their page faults cost
    # more than the arithmetic)
    cs, wv, dyaw0, flip, half_l = st.cs, st.wv, st.lin_dyaw, st.lin_flip, st.lin_half
    np.multiply(q[0], q[0], out=q[1])
    q[1] += 1.0
    q[1] *= st.vd[0]
    del st
    assert dyaw0 is not None and flip is not None and half_l is not None
    if flip.size:
        # (1 + cos, sin) of ks_linearise's stage yaws where they differ from the rollout's,
        # by the operations of _one_plus_cos_sin
        tan_h = np.tan(half_l)
        opc = np.multiply(tan_h, tan_h)
        opc += 1.0
        np.divide(2.0, opc, out=opc)
        np.put(cs[0], flip, opc)
        np.put(cs[1], flip, tan_h * opc)

    # d (x, y)_next / dz for z = (yaw0, v, delta, a, r), as ks_linearise: k6 sum_stages of
    # w (cos, sin) dv_s/dz + w v (-sin, cos) dyaw_s/dz, with dv_s/dz = (0, 1, 0, t_s, 0) and
    # dyaw_s/dz = yaw_w @ (dg/dz on the grid, d yaw0/dz), contracted in reverse order
    cs[0] -= 1.0  # (1 + cos, sin) -> (cos, sin)
    wt = np.matmul(c.w_t, cs)  # (2, 2, M): k6 sum_stages w (cos, sin) (1, t_s)
    cs *= wv  # w v (cos, sin) of every stage
    del wv
    back = np.matmul(rk.yaw_w_t, cs)  # (2, 2n+2, M); last row: the yaw0 column
    # jac: rows x, y, yaw of next, columns z in the order (yaw0, v, a, delta, r), i.e.
    # 1 + 2 zq + w for zq = (v, delta) and w = (1, t); the x row is built from the sin terms
    jac = np.empty((3, 5, m))  # (jac[2, 0] = 1 is not stored)
    np.multiply(back[::-1, -1], c.sign_k6, out=jac[0:2, 0])
    # dg/dzq = (q_zq / l_wb) (1, t) on the grid: sum_i back_i q_i with the weights
    # -+k6 (1, t_i) / l_wb for the x and y rows (cs is no longer needed: its buffer takes the
    # products)
    del cs
    prod = buf[: 2 * q.size].reshape(2, *q.shape)
    np.multiply(back[::-1, None, :-1], q, out=prod)
    np.matmul(c.grid_w, prod, out=jac[0:2, 1:].reshape(2, 2, 2, m))
    del prod, buf
    jac[0:2, 1:3] += wt
    np.matmul(c.simpson_w, q, out=jac[2, 1:].reshape(2, 2, m))
    del q

    # assembled channel-first, then transposed (a contiguous copy each: cheaper than strided
    # writes with inner loops of 2 to 5 elements)
    lead = (k_n, t_n)
    nxt_t = np.empty((5, m))  # next - start
    np.multiply(k6, back[:, -1], out=nxt_t[0:2])
    del back
    nxt_t[KSIdx.YAW] = dyaw0
    np.multiply(dt, uc.reshape(2, m), out=nxt_t[KSIdx.V :])
    nxt = np.ascontiguousarray(nxt_t.T).reshape(*lead, 5)
    del nxt_t
    nxt += states[:, :-1]
    a_t = np.zeros((5, 5, m))
    a_t.reshape(25, m)[::6] = 1.0  # the diagonal
    a_t[0:2, KSIdx.YAW] = jac[0:2, 0]
    a_t[0:3, KSIdx.V :] = jac[:, 1::2]
    a_mat = np.ascontiguousarray(a_t.transpose(2, 0, 1)).reshape(*lead, 5, 5)
    del a_t
    b_t = np.zeros((5, 2, m))
    b_t[0:3] = jac[:, 2::2]
    del jac
    b_t.reshape(10, m)[6::3] = dt  # (v, accel) and (delta, steering rate)
    b_mat = np.ascontiguousarray(b_t.transpose(2, 0, 1)).reshape(*lead, 5, 2)
    return states, u_clipped, nxt, a_mat, b_mat
