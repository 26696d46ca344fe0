"""Executes a plan on the KS vehicle model for one world step (the simulated ego of a replay).

A world step (0.2 s highD/exiD, 0.5 s SinD) is longer than the planner's step (0.1 s). The ego
holds one input pair (acceleration, steering rate) per world step, the one that reaches the
plan's speed and steering angle at the end of the step, clipped to the vehicle's limits. This is
exactly what commonroad_dc's feasibility checker reconstructs, so the executed trajectory is
feasible by construction.
"""

from __future__ import annotations

import math

import numpy as np

from hybrid_planner.geometry import FloatArray
from hybrid_planner.types import CtrlIdx, StateIdx, Trajectory, wrap_angle
from solvers.dynamics import KSIdx, VehicleParams, clip_inputs, ks_step, ks_to_centre_state

FRICTION_MARGIN = 0.9  # [-] executed inputs stay within this share of the friction circle


def plan_inputs(ks: FloatArray, plan: Trajectory, dt_world: float, p: VehicleParams) -> FloatArray:
    """Inputs ``(2,)`` [accel, steering rate] that follow ``plan`` over one world step.

    Args:
        ks: ``(5,)`` current KS state (rear axle, see ``solvers.dynamics``).
        plan: the chosen trajectory, starting at the current state.
        dt_world: [s] the world's step.
        p: vehicle parameters.
    """
    if not (math.isfinite(dt_world) and dt_world > 0.0):
        raise ValueError(f"plan_inputs: dt_world must be finite and > 0, got {dt_world}")
    if plan.horizon * plan.dt < dt_world - 1e-9:
        raise ValueError(
            f"plan_inputs: the plan covers {plan.horizon * plan.dt:.3g} s, less than the world "
            f"step of {dt_world:.3g} s"
        )
    t = np.arange(plan.horizon + 1) * plan.dt
    steer = np.append(plan.controls[:, CtrlIdx.STEER], plan.controls[-1, CtrlIdx.STEER])
    v_next = float(np.interp(dt_world, t, plan.states[:, StateIdx.V]))
    steer_next = float(np.interp(dt_world, t, steer))
    v = float(ks[KSIdx.V])
    accel = (v_next - v) / dt_world
    accel = max(accel, -v / dt_world)  # never reverse
    rate = (steer_next - float(ks[KSIdx.STEER])) / dt_world
    # friction circle with the yaw rate at the start of the step (the checker's test), with a
    # margin: commonroad_dc reconstructs the input by SLSQP from zero input and fails to find
    # inputs within ~5 % of the circle (seen: braking at 10.97 of 11.5 m/s^2 while steering)
    yaw_rate = v * np.tan(float(ks[KSIdx.STEER])) / p.wheelbase
    a_lim = float(np.sqrt(max(0.0, (FRICTION_MARGIN * p.a_max) ** 2 - (v * yaw_rate) ** 2)))
    accel = float(np.clip(accel, -a_lim, a_lim))
    u = np.array([accel, float(np.clip(rate, 0.999 * p.steer_rate_min, 0.999 * p.steer_rate_max))])
    return clip_inputs(ks, u, p)


def execute(ks: FloatArray, plan: Trajectory, dt_world: float, p: VehicleParams) -> FloatArray:
    """Next KS state ``(5,)`` after one world step following ``plan``."""
    u = plan_inputs(ks, plan, dt_world, p)
    nxt = ks_step(ks, u, dt_world, p, substeps=8)
    if nxt[KSIdx.V] < 0.0:  # numerical guard at standstill
        nxt[KSIdx.V] = 0.0
    return nxt


def execution_error(
    ks_next: FloatArray, plan: Trajectory, dt_world: float, p: VehicleParams
) -> tuple[float, float]:
    """How far one executed world step ended from where ``plan`` is at ``dt_world``.

    The executor holds one input pair per world step (:func:`plan_inputs`), so a plan that
    steers faster than a linear ramp of the steering angle over the step (a quick lateral
    dodge within SinD's 0.5 s steps) ends elsewhere than it planned; the next cycle plans from
    there. Returns ``(lateral [m], yaw [rad])``: the signed offset of the executed centre to the
    left of the plan's centre, in the plan's heading at ``dt_world``, and the executed yaw minus
    the plan's, wrapped to (-pi, pi].

    Args:
        ks_next: ``(5,)`` KS state after the step.
        plan: the trajectory the step followed (starting at the step's start).
        dt_world: [s] the world's step (at most the plan's horizon, as for plan_inputs).
        p: vehicle parameters.
    """
    t = np.arange(plan.horizon + 1) * plan.dt
    st = plan.states
    px = float(np.interp(dt_world, t, st[:, StateIdx.X]))
    py = float(np.interp(dt_world, t, st[:, StateIdx.Y]))
    pyaw = float(np.interp(dt_world, t, np.unwrap(st[:, StateIdx.YAW])))
    cen = ks_to_centre_state(np.asarray(ks_next, dtype=np.float64), p)
    lateral = -math.sin(pyaw) * (cen[0] - px) + math.cos(pyaw) * (cen[1] - py)
    return float(lateral), float(wrap_angle(cen[2] - pyaw))
