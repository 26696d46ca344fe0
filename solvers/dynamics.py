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

from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

V_FLOOR_TOL = 1e-9  # [m/s] a speed this far below ``v_floor`` is taken as at the floor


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
        for name in ("length", "width", "a", "b", "a_max", "v_switch"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)}")
        if not (self.steer_min < 0.0 < self.steer_max):
            raise ValueError("VehicleParams: need steer_min < 0 < steer_max")
        if not (self.steer_rate_min < 0.0 < self.steer_rate_max):
            raise ValueError("VehicleParams: need steer_rate_min < 0 < steer_rate_max")
        if not self.v_min < self.v_max:
            raise ValueError("VehicleParams: need v_min < v_max")

    @property
    def wheelbase(self) -> float:
        """l_wb = a + b [m]."""
        return self.a + self.b


def centre_to_rear(xy: FloatArray, yaw: FloatArray, b: float) -> FloatArray:
    """Rear-axle position ``(..., 2)`` [m] of a centre position ``(..., 2)`` at heading ``yaw``."""
    return np.stack((xy[..., 0] - b * np.cos(yaw), xy[..., 1] - b * np.sin(yaw)), axis=-1)


def rear_to_centre(xy: FloatArray, yaw: FloatArray, b: float) -> FloatArray:
    """Centre position ``(..., 2)`` [m] of a rear-axle position ``(..., 2)`` at heading ``yaw``."""
    return np.stack((xy[..., 0] + b * np.cos(yaw), xy[..., 1] + b * np.sin(yaw)), axis=-1)


def clip_inputs(ks: FloatArray, u: FloatArray, p: VehicleParams) -> FloatArray:
    """Apply CommonRoad's steering and acceleration constraints to inputs ``u (..., 2)``.

    Mirrors ``vehiclemodels.utils.steering_constraints`` / ``acceleration_constraints``.
    """
    steer = ks[..., KSIdx.STEER]
    v = ks[..., KSIdx.V]
    rate = np.clip(u[..., KSInputIdx.STEER_RATE], p.steer_rate_min, p.steer_rate_max)
    at_limit = ((steer <= p.steer_min) & (rate <= 0.0)) | ((steer >= p.steer_max) & (rate >= 0.0))
    rate = np.where(at_limit, 0.0, rate)
    with np.errstate(divide="ignore"):
        pos_limit = np.where(v > p.v_switch, p.a_max * p.v_switch / np.maximum(v, 1e-9), p.a_max)
    acc = u[..., KSInputIdx.ACCEL]
    acc = np.where((v <= p.v_min) & (acc <= 0.0), 0.0, acc)
    acc = np.where((v >= p.v_max) & (acc >= 0.0), 0.0, acc)
    acc = np.clip(acc, -p.a_max, pos_limit)
    return np.stack((acc, rate), axis=-1)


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
    k, t = u.shape[0], u.shape[1]
    out = np.empty((k, t + 1, 5))
    out[:, 0] = ks0
    for i in range(t):
        out[:, i + 1] = ks_step(out[:, i], u[:, i], dt, p)
    return out


def centre_state_to_ks(
    state: FloatArray, steer: FloatArray | float, p: VehicleParams
) -> FloatArray:
    """Centre states ``(..., 4)`` [x, y, yaw, v] and steering ``(...)`` -> KS ``(..., 5)``."""
    yaw = state[..., 2]
    rear = centre_to_rear(state[..., :2], yaw, p.b)
    return np.concatenate((rear, state[..., 2:4], np.asarray(steer)[..., None]), axis=-1)


def ks_to_centre_state(ks: FloatArray, p: VehicleParams) -> FloatArray:
    """KS states ``(..., 5)`` -> centre states ``(..., 4)`` [x, y, yaw, v]."""
    yaw = ks[..., KSIdx.YAW]
    centre = rear_to_centre(ks[..., :2], yaw, p.b)
    return np.concatenate((centre, ks[..., 2:4]), axis=-1)


def steer_rates(steer: FloatArray, dt: float) -> FloatArray:
    """Steering rates ``(..., T)`` [rad/s] of a trajectory's steering angles ``(..., T)``.

    ``Trajectory.controls[i, STEER]`` is the steering angle at ``states[i]``; the steering moves
    linearly to the next angle over the step, and is held over the last step.
    """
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


def ks_rollout_fast(
    ks0: FloatArray,
    u: FloatArray,
    dt: float,
    p: VehicleParams,
    substeps: int = 4,
    v_floor: float | None = None,
    steer_box: bool = False,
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

    Returns:
        ``states (K, T+1, 5)`` and ``u_clipped (K, T, 2)``, the inputs the rollout applied.
    """
    k_n, t_n = u.shape[0], u.shape[1]
    h = dt / substeps
    l_wb = p.wheelbase
    uc = np.array(u, dtype=np.float64, copy=True)
    v0 = ks0[:, KSIdx.V, None]
    d0 = ks0[:, KSIdx.STEER, None]
    for _ in range(t_n + 1):
        v_st = np.concatenate((v0, v0 + dt * np.cumsum(uc[..., 0], axis=1)), axis=1)
        d_st = np.concatenate((d0, d0 + dt * np.cumsum(uc[..., 1], axis=1)), axis=1)
        ks_pre = np.stack((v_st[:, :-1], d_st[:, :-1]), axis=-1)
        full = np.zeros((k_n, t_n, 5))
        full[..., KSIdx.V] = ks_pre[..., 0]
        full[..., KSIdx.STEER] = ks_pre[..., 1]
        new = clip_inputs(full, u, p)
        if steer_box:
            d_pre = ks_pre[..., 1]
            inside = (d_pre >= p.steer_min) & (d_pre <= p.steer_max)
            r_hi = np.where(inside, (p.steer_max - d_pre) / dt, np.inf)
            r_lo = np.where(inside, (p.steer_min - d_pre) / dt, -np.inf)
            new[..., 1] = np.clip(new[..., 1], r_lo, r_hi)
        if v_floor is not None:
            v_pre = ks_pre[..., 0]
            # a step that ended exactly at the floor can leave v_pre a rounding error below it
            # (cumulative sums): it still counts as at the floor, else the car reverses
            floor_acc = np.where(v_pre >= v_floor - V_FLOOR_TOL, (v_floor - v_pre) / dt, -np.inf)
            new[..., 0] = np.maximum(new[..., 0], floor_acc)
        if np.array_equal(new, uc):
            break
        uc = new
    a = np.repeat(uc[..., 0], substeps, axis=1)  # (K, N)
    r = np.repeat(uc[..., 1], substeps, axis=1)
    v_s = np.concatenate((v0, v0 + h * np.cumsum(a, axis=1)[:, :-1]), axis=1)
    d_s = np.concatenate((d0, d0 + h * np.cumsum(r, axis=1)[:, :-1]), axis=1)
    v_m, d_m = v_s + 0.5 * h * a, d_s + 0.5 * h * r
    v_e, d_e = v_s + h * a, d_s + h * r
    g1 = v_s * np.tan(d_s) / l_wb
    g2 = v_m * np.tan(d_m) / l_wb
    g4 = v_e * np.tan(d_e) / l_wb
    dpsi = (h / 6.0) * (g1 + 4.0 * g2 + g4)
    psi0 = ks0[:, KSIdx.YAW, None]
    psi_s = np.concatenate((psi0, psi0 + np.cumsum(dpsi, axis=1)[:, :-1]), axis=1)
    p2 = psi_s + 0.5 * h * g1
    p3 = psi_s + 0.5 * h * g2
    p4 = psi_s + h * g2
    dx = (h / 6.0) * (
        v_s * np.cos(psi_s) + 2.0 * v_m * np.cos(p2) + 2.0 * v_m * np.cos(p3) + v_e * np.cos(p4)
    )
    dy = (h / 6.0) * (
        v_s * np.sin(psi_s) + 2.0 * v_m * np.sin(p2) + 2.0 * v_m * np.sin(p3) + v_e * np.sin(p4)
    )
    out = np.empty((k_n, t_n + 1, 5))
    out[:, 0] = ks0
    step = slice(substeps - 1, None, substeps)
    out[:, 1:, KSIdx.X] = ks0[:, None, KSIdx.X] + np.cumsum(dx, axis=1)[:, step]
    out[:, 1:, KSIdx.Y] = ks0[:, None, KSIdx.Y] + np.cumsum(dy, axis=1)[:, step]
    out[:, 1:, KSIdx.YAW] = psi0 + np.cumsum(dpsi, axis=1)[:, step]
    out[:, 1:, KSIdx.V] = v0 + dt * np.cumsum(uc[..., 0], axis=1)
    out[:, 1:, KSIdx.STEER] = d0 + dt * np.cumsum(uc[..., 1], axis=1)
    return out, uc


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
    uc = clip_inputs(ks, u, p)
    h = dt / substeps
    l_wb = p.wheelbase
    # (..., 1) operands against the sub-step axis (n,); partials w.r.t. q = (v, delta, a, r)
    # are kept as separate arrays (cheaper than a trailing gradient axis)
    v = ks[..., KSIdx.V, None]
    d = ks[..., KSIdx.STEER, None]
    a = uc[..., KSInputIdx.ACCEL, None]
    r = uc[..., KSInputIdx.STEER_RATE, None]
    tau = h * np.arange(substeps, dtype=np.float64)

    def g_and_grad(t: Any) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        vt = v + t * a
        dlt = d + t * r
        gv = np.tan(dlt) / l_wb
        gd = vt / (l_wb * np.cos(dlt) ** 2)
        return vt * gv, gv, gd, t * gv, t * gd

    g1, *dg1 = g_and_grad(tau)
    g2, *dg2 = g_and_grad(tau + 0.5 * h)
    g4, *dg4 = g_and_grad(tau + h)
    k6 = h / 6.0
    dpsi = k6 * (g1 + 4.0 * g2 + g4)
    psi_j = ks[..., KSIdx.YAW, None] + np.cumsum(dpsi, axis=-1) - dpsi
    ddpsi = [k6 * (x1 + 4.0 * x2 + x4) for x1, x2, x4 in zip(dg1, dg2, dg4, strict=True)]
    dpsi_j = [np.cumsum(x, axis=-1) - x for x in ddpsi]  # d psi_j / d q (d/d psi = 1)
    half = 0.5 * h
    stages = (
        (psi_j, dpsi_j, tau, 1.0),
        (
            psi_j + half * g1,
            [x + half * y for x, y in zip(dpsi_j, dg1, strict=True)],
            tau + half,
            2.0,
        ),
        (
            psi_j + half * g2,
            [x + half * y for x, y in zip(dpsi_j, dg2, strict=True)],
            tau + half,
            2.0,
        ),
        (psi_j + h * g2, [x + h * y for x, y in zip(dpsi_j, dg2, strict=True)], tau + h, 1.0),
    )
    zero = np.zeros_like(dpsi)
    dx: FloatArray = zero
    dy: FloatArray = zero
    gx: list[FloatArray] = [zero] * 5  # d x_next / d (psi, v, delta, a, r)
    gy: list[FloatArray] = [zero] * 5
    for ps, dps, ts, w in stages:
        vs = v + ts * a
        c, s_ = np.cos(ps), np.sin(ps)
        vc, vsn = w * vs * c, w * vs * s_
        dx = dx + vc
        dy = dy + vsn
        # X = v_s cos(psi_s): dX/dq = cos * dv_s/dq - v_s sin * dpsi_s/dq, dv_s/dq = (1, 0, t, 0)
        gx[0] = gx[0] - vsn
        gy[0] = gy[0] + vc
        wc, ws = w * c, w * s_
        gx[1] = gx[1] + wc - vsn * dps[0]
        gy[1] = gy[1] + ws + vc * dps[0]
        gx[2] = gx[2] - vsn * dps[1]
        gy[2] = gy[2] + vc * dps[1]
        gx[3] = gx[3] + wc * ts - vsn * dps[2]
        gy[3] = gy[3] + ws * ts + vc * dps[2]
        gx[4] = gx[4] - vsn * dps[3]
        gy[4] = gy[4] + vc * dps[3]
    lead = ks.shape[:-1]
    nxt = np.empty((*lead, 5))
    nxt[..., KSIdx.X] = ks[..., KSIdx.X] + k6 * np.sum(dx, axis=-1)
    nxt[..., KSIdx.Y] = ks[..., KSIdx.Y] + k6 * np.sum(dy, axis=-1)
    nxt[..., KSIdx.YAW] = ks[..., KSIdx.YAW] + dpsi.sum(axis=-1)
    nxt[..., KSIdx.V] = ks[..., KSIdx.V] + dt * uc[..., KSInputIdx.ACCEL]
    nxt[..., KSIdx.STEER] = ks[..., KSIdx.STEER] + dt * uc[..., KSInputIdx.STEER_RATE]
    a_mat = np.zeros((*lead, 5, 5))
    b_mat = np.zeros((*lead, 5, 2))
    a_mat[..., 0, 0] = 1.0
    a_mat[..., 1, 1] = 1.0
    a_mat[..., 2, 2] = 1.0
    a_mat[..., 3, 3] = 1.0
    a_mat[..., 4, 4] = 1.0
    for j, col in ((0, 2), (1, 3), (2, 4)):
        a_mat[..., 0, col] = k6 * np.sum(gx[j], axis=-1)
        a_mat[..., 1, col] = k6 * np.sum(gy[j], axis=-1)
    a_mat[..., 2, 3] = ddpsi[0].sum(axis=-1)
    a_mat[..., 2, 4] = ddpsi[1].sum(axis=-1)
    for j, col in ((3, 0), (4, 1)):
        b_mat[..., 0, col] = k6 * np.sum(gx[j], axis=-1)
        b_mat[..., 1, col] = k6 * np.sum(gy[j], axis=-1)
    b_mat[..., 2, 0] = ddpsi[2].sum(axis=-1)
    b_mat[..., 2, 1] = ddpsi[3].sum(axis=-1)
    b_mat[..., 3, 0] = dt
    b_mat[..., 4, 1] = dt
    return nxt, a_mat, b_mat
