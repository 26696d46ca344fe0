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
import math
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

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


# The closed-form KS steps (compiled: numba). Within a step v and delta are linear in time and
# yaw' = g = v tan(delta) / l_wb depends on neither the position nor the yaw, so every RK4 stage
# of ks_step is known once the (clipped) inputs are: v and delta on the half-sub-step grid
# t_i = i h/2 (i = 0..2n, the times of all stages), g there, the yaw at every stage from g,
# then x and y from the stage yaws. RK4 stages of sub-step j, [t_j, t_j + h]:
# k1 at (t_j, psi_j), k2 at (t_j + h/2, psi_j + h/2 g(t_j)),
# k3 at (t_j + h/2, psi_j + h/2 g(t_j + h/2)), k4 at (t_j + h, psi_j + h g(t_j + h/2)),
# weights (1, 2, 2, 1) / 6; the yaw itself gets Simpson's rule
# psi_j+1 = psi_j + h/6 (g(t_j) + 4 g(t_j + h/2) + g(t_j + h)).
# cos and sin of the stage yaws come from the tangent of their halves, t = tan(psi / 2):
# 1 + cos = 2 / (1 + t^2), sin = t (1 + cos), equal to np.cos / np.sin to ~3e-16 absolute for
# every angle (t stays finite: no double lies on an odd multiple of pi / 2). The tangents are
# numpy's (`np.tan` between the kernels): in the numpy build measured (2.4, x86-64, AVX-512)
# float64 tan is SIMD-vectorised, about 3 ns per element against 15-25 ns for a scalar libm
# cos, sin or tan in a kernel, and they are most of the arithmetic. Columns are steps
# (M = K T, k-major: column m = k T + t); a rollout ("chained") starts each step where the
# previous one ended, a linearisation every step at its own state.

_RK4_W = (1.0, 2.0, 2.0, 1.0)
_RK4_GRID = (0, 1, 1, 2)  # stage s of sub-step j is evaluated at grid index 2 j + _RK4_GRID[s]


@numba.njit(cache=True)
def _grid_kernel(vd: FloatArray, ar: FloatArray, h: float, n: int) -> tuple[FloatArray, FloatArray]:
    """Speed and steering angle ``(M, 2n+1)`` each on the grid of every step from its start
    ``vd (2, M)`` and its inputs ``ar (2, M)`` (accel, steering rate)."""
    m_n = vd.shape[1]
    vg = np.empty((m_n, 2 * n + 1))
    dg = np.empty((m_n, 2 * n + 1))
    for m in range(m_n):
        for i in range(2 * n + 1):
            t = i * (0.5 * h)
            vg[m, i] = vd[0, m] + t * ar[0, m]
            dg[m, i] = vd[1, m] + t * ar[1, m]
    return vg, dg


@numba.njit(cache=True)
def _yaw_kernel(
    vg: FloatArray,
    tan_d: FloatArray,
    yaw0: FloatArray,
    t_n: int,
    chained: bool,
    h: float,
    n: int,
    l_wb: float,
) -> tuple[FloatArray, FloatArray]:
    """Half the stage yaws ``(M, 4n)`` (stage s of sub-step j at 4 j + s) and the yaw at every
    step's end ``(M,)``, from the grid's speeds ``vg`` and ``tan_d = tan(delta)``; a step starts
    at ``yaw0[m]``, or, ``chained``, at the previous step's end (``yaw0[k]`` for row k's
    first)."""
    m_n = vg.shape[0]
    k6 = h / 6.0
    half = np.empty((m_n, 4 * n))
    end = np.empty(m_n)
    for m in range(m_n):
        if not chained:
            psi = yaw0[m]
        elif m % t_n == 0:
            psi = yaw0[m // t_n]
        else:
            psi = end[m - 1]
        g0 = vg[m, 0] * tan_d[m, 0] / l_wb
        for j in range(n):
            g1 = vg[m, 2 * j + 1] * tan_d[m, 2 * j + 1] / l_wb
            g2 = vg[m, 2 * j + 2] * tan_d[m, 2 * j + 2] / l_wb
            half[m, 4 * j] = 0.5 * psi
            half[m, 4 * j + 1] = 0.5 * (psi + 0.5 * h * g0)
            half[m, 4 * j + 2] = 0.5 * (psi + 0.5 * h * g1)
            half[m, 4 * j + 3] = 0.5 * (psi + h * g1)
            psi = psi + k6 * (g0 + 4.0 * g1 + g2)
            g0 = g2
        end[m] = psi
    return half, end


@numba.njit(cache=True)
def _position_kernel(
    s0: FloatArray,
    vd: FloatArray,
    ar: FloatArray,
    vg: FloatArray,
    tan_d: FloatArray,
    tan_h: FloatArray,
    end: FloatArray,
    t_n: int,
    chained: bool,
    dt: float,
    h: float,
    n: int,
    l_wb: float,
    states: FloatArray,
    nxt: FloatArray,
    a_out: FloatArray,
    b_out: FloatArray,
) -> None:
    """The position at every step's end and, with ``nxt`` of M rows, the step's linearisation.

    ``s0``: the start states ``(M, 5)``, or, ``chained``, the rollouts' initial states
    ``(K, 5)``; ``tan_h``: tan of :func:`_yaw_kernel`'s half stage yaws. Chained, the rollouts
    go to ``states (K, T+1, 5)`` (speed and steering as ``cumsum(inputs) dt + start``). With
    ``nxt (M, 5)``, ``a_out (M, 5, 5)``, ``b_out (M, 5, 2)`` (zero rows: not wanted) the state
    after each step and its derivatives with respect to the step's start state and inputs
    (z = v, delta, accel, rate by the chain rule through the stages: d (w v cos psi_s) / dz =
    w cos psi_s dv_s/dz - w v sin psi_s dpsi_s/dz, with dv_s/dz = (1, 0, t_s, 0)).
    """
    k6 = h / 6.0
    want_lin = nxt.shape[0] > 0
    if chained:
        for k in range(s0.shape[0]):
            for c in range(5):
                states[k, 0, c] = s0[k, c]
    dg = np.empty((3, 4))  # d g / dz at the sub-step's three grid points
    x = y = acc_v = acc_d = 0.0
    for m in range(vd.shape[1]):
        t = m % t_n
        if not chained:
            x, y = s0[m, 0], s0[m, 1]
        elif t == 0:
            k = m // t_n
            x, y = s0[k, 0], s0[k, 1]
        sx = sy = 0.0  # sum over the stages of w v (cos, sin)
        jx0 = jx1 = jx2 = jx3 = 0.0  # d/dz of sx
        jy0 = jy1 = jy2 = jy3 = 0.0
        dp0 = dp1 = dp2 = dp3 = 0.0  # d psi / dz at the sub-step's start
        for j in range(n):
            if want_lin:
                for q in range(3):
                    i = 2 * j + q
                    ti = i * (0.5 * h)
                    g_v = tan_d[m, i] / l_wb
                    g_d = vg[m, i] * (1.0 + tan_d[m, i] * tan_d[m, i]) / l_wb
                    dg[q, 0] = g_v
                    dg[q, 1] = g_d
                    dg[q, 2] = ti * g_v
                    dg[q, 3] = ti * g_d
            for s in range(4):
                i = 2 * j + _RK4_GRID[s]
                th = tan_h[m, 4 * j + s]
                opc = 2.0 / (1.0 + th * th)
                sn = th * opc
                cs = opc - 1.0
                w = _RK4_W[s]
                wv = w * vg[m, i]
                sx += wv * cs
                sy += wv * sn
                if want_lin:
                    d0, d1, d2, d3 = dp0, dp1, dp2, dp3
                    if s > 0:  # psi_s = psi_j + hs g(grid point q)
                        hs = 0.5 * h if s < 3 else h
                        q = 0 if s == 1 else 1
                        d0 += hs * dg[q, 0]
                        d1 += hs * dg[q, 1]
                        d2 += hs * dg[q, 2]
                        d3 += hs * dg[q, 3]
                    ts = i * (0.5 * h)
                    jx0 += w * cs - wv * sn * d0
                    jx1 -= wv * sn * d1
                    jx2 += w * cs * ts - wv * sn * d2
                    jx3 -= wv * sn * d3
                    jy0 += w * sn + wv * cs * d0
                    jy1 += wv * cs * d1
                    jy2 += w * sn * ts + wv * cs * d2
                    jy3 += wv * cs * d3
            if want_lin:
                dp0 += k6 * (dg[0, 0] + 4.0 * dg[1, 0] + dg[2, 0])
                dp1 += k6 * (dg[0, 1] + 4.0 * dg[1, 1] + dg[2, 1])
                dp2 += k6 * (dg[0, 2] + 4.0 * dg[1, 2] + dg[2, 2])
                dp3 += k6 * (dg[0, 3] + 4.0 * dg[1, 3] + dg[2, 3])
        dx = k6 * sx
        dy = k6 * sy
        x += dx
        y += dy
        if chained:
            k = m // t_n
            acc_v = ar[0, m] if t == 0 else acc_v + ar[0, m]
            acc_d = ar[1, m] if t == 0 else acc_d + ar[1, m]
            states[k, t + 1, 0] = x
            states[k, t + 1, 1] = y
            states[k, t + 1, 2] = end[m]
            states[k, t + 1, 3] = acc_v * dt + s0[k, 3]
            states[k, t + 1, 4] = acc_d * dt + s0[k, 4]
        if want_lin:
            nxt[m, 0] = x
            nxt[m, 1] = y
            nxt[m, 2] = end[m]
            nxt[m, 3] = vd[0, m] + dt * ar[0, m]
            nxt[m, 4] = vd[1, m] + dt * ar[1, m]
            a = a_out[m]
            a[:, :] = 0.0
            for c in range(5):
                a[c, c] = 1.0
            a[0, 2], a[0, 3], a[0, 4] = -dy, k6 * jx0, k6 * jx1
            a[1, 2], a[1, 3], a[1, 4] = dx, k6 * jy0, k6 * jy1
            a[2, 3], a[2, 4] = dp0, dp1
            b = b_out[m]
            b[:, :] = 0.0
            b[0, 0], b[0, 1] = k6 * jx2, k6 * jx3
            b[1, 0], b[1, 1] = k6 * jy2, k6 * jy3
            b[2, 0], b[2, 1] = dp2, dp3
            b[3, 0] = dt
            b[4, 1] = dt


def _ks_steps(
    s0: FloatArray,
    vd: FloatArray,
    ar: FloatArray,
    dt: float,
    n: int,
    l_wb: float,
    t_n: int,
    chained: bool,
    want_lin: bool,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """The KS steps of the columns ``vd``/``ar (2, M)`` (start speed and steering; clipped
    accel and steering rate) from ``s0`` (:func:`_position_kernel`), ``n`` RK4 sub-steps:
    ``(states, next, A, B)``, the rollouts ``(K, T+1, 5)`` if ``chained`` (else empty) and the
    linearisation ``(M, 5)``, ``(M, 5, 5)``, ``(M, 5, 2)`` if ``want_lin`` (else empty)."""
    h = dt / n
    m_n = vd.shape[1]
    vg, dg = _grid_kernel(vd, ar, h, n)
    tan_d = np.tan(dg, out=dg)
    yaw0 = np.ascontiguousarray(s0[:, KSIdx.YAW])
    half, end = _yaw_kernel(vg, tan_d, yaw0, max(t_n, 1), chained, h, n, l_wb)
    tan_h = np.tan(half, out=half)
    k_n = s0.shape[0] if chained else 0
    states = np.empty((k_n, t_n + 1, 5))
    m_lin = m_n if want_lin else 0
    nxt = np.empty((m_lin, 5))
    a_out = np.empty((m_lin, 5, 5))
    b_out = np.empty((m_lin, 5, 2))
    _position_kernel(
        s0, vd, ar, vg, tan_d, tan_h, end, max(t_n, 1), chained, dt, h, n, l_wb,
        states, nxt, a_out, b_out,
    )  # fmt: skip
    return states, nxt, a_out, b_out


def _rollout_clip(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    v_floor: float | None,
    steer_box: bool,
    bounded: bool = False,
) -> tuple[FloatArray, FloatArray, bool]:
    """The input clipping of :func:`ks_rollout_fast`: ``(pre, uc, converged)`` with the speed
    and steering at every step start ``pre (2, K, T)``, the clipped inputs ``uc (2, K, T)``
    (accel, steering rate), and whether the fixed point was reached (it always is within T
    passes unless an input or state is NaN); ``bounded``: :func:`_sequential_clip` instead."""
    if bounded:
        return _sequential_clip(ks0, u, dt, p, v_floor, steer_box)
    pre, uc, converged = _clip_kernel(
        kernel_array(ks0),
        kernel_array(u),
        float(dt),
        _clip_limits(p),
        np.nan if v_floor is None else float(v_floor),
        steer_box,
    )
    return pre, uc, bool(converged)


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
) -> tuple[FloatArray, FloatArray, bool]:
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
    return pre, uc, converged


def _sequential_clip(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    v_floor: float | None,
    steer_box: bool,
) -> tuple[FloatArray, FloatArray, bool]:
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
    return pre, uc, True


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
    (clipped) inputs are (compiled: :func:`_ks_steps`). Clipping depends on the state, so it is
    iterated to its fixed point (usually one pass), which is the sequential result. Agrees with
    :func:`ks_rollout` to rounding (~1e-12). Each rollout is computed on its own: a candidate's
    result does not depend on the others in the batch, bit for bit.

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
    pre, uc, _ = _rollout_clip(ks0, u, dt, p, v_floor, steer_box, bounded)
    states = _ks_steps(
        kernel_array(ks0),
        pre.reshape(2, -1),
        uc.reshape(2, -1),
        dt,
        substeps,
        p.wheelbase,
        u.shape[1],
        chained=True,
        want_lin=False,
    )[0]
    return states, np.ascontiguousarray(uc.transpose(1, 2, 0))


def ks_linearise(
    ks: FloatArray, u: FloatArray, dt: float, p: VehicleParams, substeps: int = 4
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Same result as :func:`ks_step_linearised`, in closed form and vectorised over sub-steps.

    Uses the structure exploited by :func:`ks_rollout_fast` (v and delta linear in time within a
    step, yaw' independent of position and yaw): the RK4 stages and their gradients with respect
    to (yaw, v, delta, accel, steering rate) are written out directly (compiled:
    :func:`_ks_steps`), which is many times faster than propagating 5x7 sensitivities through
    every stage. Each step is computed on its own (no dependence on the batch).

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
    s0 = kernel_array(ks.reshape(-1, 5))  # one column per (batched) step
    vd = np.ascontiguousarray(s0[:, KSIdx.V : KSIdx.STEER + 1].T)  # (2, M)
    u0 = np.ascontiguousarray(u.reshape(-1, 2).T)  # (2, M)
    ar = np.empty_like(u0)  # the inputs clipped at the states
    _clip_arrays(vd[0], vd[1], u0[0], u0[1], _clip_limits(p), ar[0], ar[1])
    _, nxt, a_mat, b_mat = _ks_steps(
        s0, vd, ar, dt, substeps, p.wheelbase, 1, chained=False, want_lin=True
    )
    return nxt.reshape(*lead, 5), a_mat.reshape(*lead, 5, 5), b_mat.reshape(*lead, 5, 2)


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

    returns, bit for bit, in less time: the two share the rollout's RK4 stages (speeds and
    steering angles on the sub-step grid, tan of the angles, the stage yaws' half-angle
    tangents), computed once. Every step goes through the same operations on the same bits in
    both (:func:`_ks_steps`, chained or not), so ``next`` is also bit-identical to
    ``states[:, 1:]`` in x, y and yaw (v and delta: ``start + dt input`` in ``next``,
    ``cumsum(inputs) dt + initial`` in ``states``, equal to rounding).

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
        (one step from every step-start state),
        ``A (K, T, 5, 5)`` = d next / d states[:, :-1] and ``B (K, T, 5, 2)`` =
        d next / d u_clipped, as ks_linearise (all C-contiguous).

    Raises:
        ValueError: as :func:`ks_rollout_fast`.
    """
    check_step_args(dt, substeps, v_floor)
    ks0, u = check_rollout_args(ks0, u)
    k_n, t_n = u.shape[0], u.shape[1]
    pre, uc, converged = _rollout_clip(ks0, u, dt, p, v_floor, steer_box)
    # (where the rollout's clipped inputs need not be a fixed point of ks_linearise's clip: the
    # rollout, then ks_linearise itself)
    fused = converged and k_n * t_n > 0 and (v_floor is None or _floor_keeps_clip(v_floor, dt, p))
    states, nxt, a_mat, b_mat = _ks_steps(
        kernel_array(ks0),
        pre.reshape(2, -1),
        uc.reshape(2, -1),
        dt,
        substeps,
        p.wheelbase,
        t_n,
        chained=True,
        want_lin=fused,
    )
    u_clipped = np.ascontiguousarray(uc.transpose(1, 2, 0))
    if not fused:
        return (states, u_clipped, *ks_linearise(states[:, :-1], u_clipped, dt, p, substeps))
    return (
        states,
        u_clipped,
        nxt.reshape(k_n, t_n, 5),
        a_mat.reshape(k_n, t_n, 5, 5),
        b_mat.reshape(k_n, t_n, 5, 2),
    )
