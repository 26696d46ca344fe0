"""Fallback when every candidate is infeasible: maximum braking along the current lane.

The trajectory is simulated with the KS model (:func:`solvers.dynamics.ks_step`), so it is
kinematically feasible by construction:

* steering follows the lane centreline by pure pursuit on the rear axle (look-ahead
  ``max(4 m, 0.8 s * v)``), rate-limited to the vehicle's steering-rate bounds and held over the
  last step (the trajectory convention), never beyond the steering-angle bounds;
* the steering angle is capped so the lateral acceleration stays within half the friction
  circle (braking has priority; the lane is followed as well as that allows);
* the deceleration is the largest the friction circle leaves after the lateral acceleration
  ``v^2 tan(delta) / l_wb`` (with a 2 % margin), and on the step that reaches standstill it is
  exactly ``-v / dt``, so the speed ends at 0 and never becomes negative;
* once stopped, acceleration and steering rate are 0.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from solvers.dynamics import (
    KSIdx,
    VehicleParams,
    centre_state_to_ks,
    ks_step,
    ks_to_centre_state,
    rear_to_centre,
)
from solvers.geometry import check_polyline, project_to_polyline, wrap_angle

FloatArray = NDArray[np.float64]

_FRICTION_MARGIN = 0.98  # [-] share of the friction circle used
_LAT_SHARE = 0.5  # [-] largest share of a_max given to lateral acceleration while braking
_V_STOP = 1e-9  # [m/s] at or below this the vehicle counts as stopped


def _pure_pursuit(ks: FloatArray, ref_xy: FloatArray, p: VehicleParams) -> float:
    """Steering angle [rad] that steers the rear axle onto ``ref_xy`` (pure pursuit)."""
    v = float(ks[KSIdx.V])
    yaw = float(ks[KSIdx.YAW])
    centre = rear_to_centre(ks[None, :2], np.array([yaw]), p.b)[0]
    proj = project_to_polyline(ref_xy, centre[None])
    lookahead = max(4.0, 0.8 * abs(v))
    s_target = float(proj.s[0]) + lookahead
    seg = np.linalg.norm(np.diff(ref_xy, axis=0), axis=1)
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    if s_target >= cum[-1]:  # extrapolate the last segment
        tang = (ref_xy[-1] - ref_xy[-2]) / seg[-1]
        target = ref_xy[-1] + (s_target - cum[-1]) * tang
    else:
        target = np.array(
            [np.interp(s_target, cum, ref_xy[:, 0]), np.interp(s_target, cum, ref_xy[:, 1])]
        )
    rel = target - ks[:2]
    alpha = wrap_angle(np.arctan2(rel[1], rel[0]) - yaw)
    dist = max(float(np.hypot(rel[0], rel[1])), 1e-6)
    return float(np.arctan2(2.0 * p.wheelbase * np.sin(alpha), dist))


def max_brake_trajectory(
    x0: FloatArray,
    steer0: float,
    ref_xy: FloatArray,
    dt: float,
    T: int,  # noqa: N803 - the name the planner uses
    params: VehicleParams,
) -> tuple[FloatArray, FloatArray]:
    """Maximum braking to standstill along a lane, kinematically feasible.

    Args:
        x0: ``(4,)`` centre state x, y [m], yaw [rad], v [m/s].
        steer0: [rad] current steering angle.
        ref_xy: ``(P, 2)`` [m] centreline of the current lane (direction of travel).
        dt: [s] step.
        T: number of steps (an integer >= 1).
        params: vehicle parameters (limits of the feasibility checker).

    Returns:
        ``states (T+1, 4)`` centre states (yaw wrapped) starting exactly at ``x0`` and
        ``controls (T, 2)`` accel [m/s^2], steering angle [rad] at each state.

    Raises:
        ValueError: on bad shapes or arguments.
    """
    x0a = np.asarray(x0, dtype=np.float64)
    if x0a.shape != (4,) or not np.all(np.isfinite(x0a)):
        raise ValueError(f"x0 must be a finite (4,) state, got {x0a}")
    if not np.isfinite(steer0):
        raise ValueError("steer0 must be finite")
    ref = check_polyline(ref_xy, "ref_xy")
    if isinstance(dt, bool) or not isinstance(dt, int | float | np.integer | np.floating):
        raise ValueError(f"dt must be a finite scalar > 0, got {dt!r}")
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be a finite scalar > 0, got {dt}")
    if isinstance(T, bool) or not isinstance(T, int | np.integer) or T < 1:
        raise ValueError(f"T must be an integer >= 1, got {T!r}")
    horizon = int(T)
    p = params
    steer_init = float(np.clip(steer0, p.steer_min, p.steer_max))
    ks = centre_state_to_ks(x0a, np.asarray(steer_init), p)
    ks_all = np.empty((horizon + 1, 5))
    ks_all[0] = ks
    accel = np.zeros(horizon)
    for i in range(horizon):
        v = float(ks[KSIdx.V])
        delta = float(ks[KSIdx.STEER])
        rate = 0.0
        if i < horizon - 1 and abs(v) > _V_STOP:
            want = float(np.clip(_pure_pursuit(ks, ref, p), p.steer_min, p.steer_max))
            # braking has priority: the steering may use at most _LAT_SHARE of the friction circle
            tan_cap = _LAT_SHARE * p.a_max * p.wheelbase / (v * v)
            want = float(np.clip(want, -np.arctan(tan_cap), np.arctan(tan_cap)))
            rate = float(np.clip((want - delta) / dt, p.steer_rate_min, p.steer_rate_max))
        delta_end = delta + rate * dt
        tan_max = max(abs(np.tan(delta)), abs(np.tan(delta_end)))
        a_lat = v * v * tan_max / p.wheelbase
        a_budget = _FRICTION_MARGIN * np.sqrt(max(p.a_max**2 - a_lat**2, 0.0))
        if v > _V_STOP:
            a = -min(a_budget, v / dt)
        elif v < -_V_STOP:  # started reversing: brake back to 0
            a = min(a_budget, -v / dt)
        else:
            a = 0.0
        accel[i] = a
        ks = ks_step(ks, np.array([a, rate]), dt, p)
        crossed = (v >= 0.0 and ks[KSIdx.V] < 0.0) or (v <= 0.0 and ks[KSIdx.V] > 0.0)
        if crossed or abs(ks[KSIdx.V]) <= _V_STOP:  # (<=: a speed of exactly _V_STOP gets no
            # braking above, so it must snap here, else it is kept for the whole horizon)
            ks[KSIdx.V] = 0.0  # exact standstill (rounding only)
        ks_all[i + 1] = ks
    states = ks_to_centre_state(ks_all, p)
    states[:, 2] = wrap_angle(states[:, 2])
    controls = np.stack((accel, ks_all[:-1, KSIdx.STEER]), axis=-1)
    return states, controls
