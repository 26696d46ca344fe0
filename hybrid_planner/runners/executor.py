"""Executes a plan on the KS vehicle model for one world step (the simulated ego of a replay).

A world step (0.2 s highD/exiD, 0.5 s SinD) is longer than the planner's step (0.1 s). The ego
holds one input pair (acceleration, steering rate) per world step: the acceleration that reaches
the plan's speed at the end of the step, and the steering rate that reaches the plan's heading
there (:func:`plan_inputs`), clipped to the vehicle's limits. A world step is exactly one KS step
with constant inputs, which is what commonroad_dc's feasibility checker reconstructs, so the
executed trajectory is feasible by construction.

Why the heading (since 2026-12-25; before, the steering rate reached the plan's steering angle at
the step's end): one input pair cannot follow a plan whose steering changes within the step (a
proposal that steers into a lateral offset within the first 0.2 s), and matching the end angle
then leaves the executed step off the planned path. On the 21 CommonRoad dev scenarios the
executed steps ended up to 0.29 m across the plan (SinD, 0.5 s steps; mean 0.04 m) with the
angle rule and up to 0.07 m (mean 0.016 m) with the heading rule, whose heading error is 0
(docs/results.md, "Rerun after round 19's executor").
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import brentq

from hybrid_planner.geometry import FloatArray
from hybrid_planner.types import CtrlIdx, StateIdx, Trajectory, wrap_angle
from solvers.dynamics import KSIdx, VehicleParams, clip_inputs, ks_step, ks_to_centre_state

FRICTION_MARGIN = 0.9  # [-] executed inputs stay within this share of the friction circle
HEADING_MIN_SPEED = 0.5  # [m/s] below this speed at the start or the end of a step, the heading
# barely answers the steering: the steering rate then reaches the plan's steering angle instead
EXEC_SUBSTEPS = 8  # RK4 sub-steps of an executed world step
HEADING_TOL = 1e-9  # [rad/s] Brent's method stops when the steering rate is known to this
_GAUSS = np.polynomial.legendre.leggauss(8)  # nodes and weights on [-1, 1]


def _plan_at(plan: Trajectory, t_s: float) -> tuple[FloatArray, FloatArray]:
    """The plan's step times ``(T+1,)`` [s] and its centre state ``(4,)`` x, y, yaw (unwrapped
    from its first state's), v interpolated at ``t_s`` [s]."""
    t: FloatArray = np.arange(plan.horizon + 1, dtype=np.float64) * float(plan.dt)
    st = plan.states
    yaw = np.unwrap(st[:, StateIdx.YAW])
    at = np.array(
        [
            np.interp(t_s, t, st[:, StateIdx.X]),
            np.interp(t_s, t, st[:, StateIdx.Y]),
            np.interp(t_s, t, yaw),
            np.interp(t_s, t, st[:, StateIdx.V]),
        ]
    )
    return t, at


def plan_inputs(ks: FloatArray, plan: Trajectory, dt_world: float, p: VehicleParams) -> FloatArray:
    """Inputs ``(2,)`` [accel, steering rate] that follow ``plan`` over one world step.

    The acceleration reaches the plan's speed at ``dt_world`` (never reversing, within
    ``FRICTION_MARGIN`` of the friction circle at the step's start); the steering rate is the
    one whose constant value over the step ends the step with the plan's heading at
    ``dt_world`` (the yaw at the step's end grows monotonically with the rate, so it is found
    by Brent's method, :func:`_heading_rate`, between the rate limits, narrowed so that the
    angle stays within the steering limits; where the plan's heading is out of reach, the limit
    nearest to it). Below ``HEADING_MIN_SPEED`` at the step's start or end the rate reaches the
    plan's steering angle at ``dt_world`` instead. The result is clipped as CommonRoad clips
    inputs.

    Args:
        ks: ``(5,)`` current KS state (rear axle, see ``solvers.dynamics``).
        plan: the chosen trajectory, starting at the current state.
        dt_world: [s] the world's step.
        p: vehicle parameters.

    Raises:
        ValueError: ``dt_world`` not finite and > 0, or longer than the plan.
    """
    if not (math.isfinite(dt_world) and dt_world > 0.0):
        raise ValueError(f"plan_inputs: dt_world must be finite and > 0, got {dt_world}")
    if plan.horizon * plan.dt < dt_world - 1e-9:
        raise ValueError(
            f"plan_inputs: the plan covers {plan.horizon * plan.dt:.3g} s, less than the world "
            f"step of {dt_world:.3g} s"
        )
    t, at = _plan_at(plan, dt_world)
    v_next = float(at[StateIdx.V])
    v = float(ks[KSIdx.V])
    accel = (v_next - v) / dt_world
    accel = max(accel, -v / dt_world)  # never reverse
    # friction circle with the yaw rate at the start of the step (the checker's test), with a
    # margin: commonroad_dc reconstructs the input by SLSQP from zero input and fails to find
    # inputs within ~5 % of the circle (seen: braking at 10.97 of 11.5 m/s^2 while steering)
    steer0 = float(ks[KSIdx.STEER])
    yaw_rate = v * np.tan(steer0) / p.wheelbase
    a_lim = float(np.sqrt(max(0.0, (FRICTION_MARGIN * p.a_max) ** 2 - (v * yaw_rate) ** 2)))
    accel = float(np.clip(accel, -a_lim, a_lim))
    r_lo, r_hi = 0.999 * p.steer_rate_min, 0.999 * p.steer_rate_max
    if min(v, v + accel * dt_world) >= HEADING_MIN_SPEED:
        # (an angle that starts beyond a limit may not go further, but need not come back)
        r_lo = max(r_lo, min((p.steer_min - steer0) / dt_world, 0.0))
        r_hi = min(r_hi, max((p.steer_max - steer0) / dt_world, 0.0))
        rate = _heading_rate(ks, accel, float(at[StateIdx.YAW]), dt_world, p, r_lo, r_hi)
    else:
        steer = np.append(plan.controls[:, CtrlIdx.STEER], plan.controls[-1, CtrlIdx.STEER])
        steer_next = float(np.interp(dt_world, t, steer))
        rate = float(np.clip((steer_next - steer0) / dt_world, r_lo, r_hi))
    return clip_inputs(ks, np.array([accel, rate]), p)


def _heading_rate(
    ks: FloatArray,
    accel: float,
    yaw_plan: float,
    dt_world: float,
    p: VehicleParams,
    r_lo: float,
    r_hi: float,
) -> float:
    """The steering rate in ``[r_lo, r_hi]`` whose step ends with heading ``yaw_plan`` [rad].

    With the inputs held, the KS yaw rate is ``(v0 + a t) tan(delta0 + r t) / l_wb`` (the rate
    range keeps the angle within its limits), so the heading gained over the step is a 1-D
    integral, taken by Gauss-Legendre quadrature (``_GAUSS`` nodes: ~1e-12 rad here, the
    executed RK4 step agrees to ~1e-9 rad) and increasing in ``r``; Brent's method finds the
    rate (~0.1 ms, against ~1 ms for one executed RK4 step).
    """
    u0 = clip_inputs(ks, np.array([accel, 0.0]), p)  # (the acceleration as CommonRoad clips it)
    want = float(wrap_angle(yaw_plan - float(ks[KSIdx.YAW])))
    nodes, weights = _GAUSS
    tq = 0.5 * dt_world * (nodes + 1.0)
    speed_w = 0.5 * dt_world * weights * np.maximum(ks[KSIdx.V] + u0[0] * tq, 0.0) / p.wheelbase
    steer0 = float(ks[KSIdx.STEER])

    def miss(rate: float) -> float:
        return float(speed_w @ np.tan(steer0 + rate * tq)) - want

    lo, hi = miss(r_lo), miss(r_hi)
    if lo >= 0.0:
        return r_lo
    if hi <= 0.0:
        return r_hi
    return float(brentq(miss, r_lo, r_hi, xtol=HEADING_TOL))


def execute(ks: FloatArray, plan: Trajectory, dt_world: float, p: VehicleParams) -> FloatArray:
    """Next KS state ``(5,)`` after one world step following ``plan``."""
    u = plan_inputs(ks, plan, dt_world, p)
    nxt = ks_step(ks, u, dt_world, p, substeps=EXEC_SUBSTEPS)
    if nxt[KSIdx.V] < 0.0:  # numerical guard at standstill
        nxt[KSIdx.V] = 0.0
    return nxt


def execution_error(
    ks_next: FloatArray, plan: Trajectory, dt_world: float, p: VehicleParams
) -> tuple[float, float]:
    """How far one executed world step ended from where ``plan`` is at ``dt_world``.

    The executor holds one input pair per world step (:func:`plan_inputs`) that ends the step
    with the plan's heading, so a plan that steers faster than a linear ramp of the steering
    angle over the step (a quick lateral dodge within SinD's 0.5 s steps) ends a little beside
    its path; the next cycle plans from there. Returns ``(lateral [m], yaw [rad])``: the signed
    offset of the executed centre to the left of the plan's centre, in the plan's heading at
    ``dt_world``, and the executed yaw minus the plan's, wrapped to (-pi, pi].

    Args:
        ks_next: ``(5,)`` KS state after the step.
        plan: the trajectory the step followed (starting at the step's start).
        dt_world: [s] the world's step (at most the plan's horizon, as for plan_inputs).
        p: vehicle parameters.
    """
    _, at = _plan_at(plan, dt_world)
    px, py, pyaw = (float(x) for x in at[:3])
    cen = ks_to_centre_state(np.asarray(ks_next, dtype=np.float64), p)
    lateral = -math.sin(pyaw) * (cen[0] - px) + math.cos(pyaw) * (cen[1] - py)
    return float(lateral), float(wrap_angle(cen[2] - pyaw))
