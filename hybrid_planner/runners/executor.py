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
from hybrid_planner.types import CtrlIdx, StateIdx, Trajectory
from solvers.dynamics import KSIdx, VehicleParams, clip_inputs, ks_step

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
