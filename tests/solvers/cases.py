"""Shared builders for the solver tests: feasible synthetic references from a fixed seed."""

from __future__ import annotations

from importlib.util import find_spec

import numpy as np

from solvers.dynamics import VehicleParams, centre_state_to_ks, ks_rollout, ks_to_centre_state
from solvers.geometry import wrap_angle

QP_BACKENDS = ["osqp"] + [
    f"qpsolvers:{name}"
    for name, module in (
        ("proxqp", "proxsuite"),
        ("piqp", "piqp"),
        ("clarabel", "clarabel"),
        ("daqp", "daqp"),
    )
    if find_spec(module) is not None
]

Reference = tuple[np.ndarray, float, np.ndarray, np.ndarray]


def feasible_reference(
    seed: int, k: int = 4, t: int = 30, dt: float = 0.1, v0: float = 12.0, steer0: float = 0.0
) -> Reference:
    """K smooth, kinematically feasible references from one initial state.

    Accelerations are a smooth random walk in [-3, 2] m/s^2, steering rates a smooth random walk
    within 0.3 rad/s, the steering angle capped so the lateral acceleration stays below
    5 m/s^2; the states are the KS rollout of those inputs, so the reference is consistent.

    Returns:
        x0 (4,), steer0, ref_states (K, T+1, 4), ref_controls (K, T, 2).
    """
    p = VehicleParams()
    rng = np.random.default_rng(seed)
    x0 = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), rng.uniform(-np.pi, np.pi), v0])
    ks = np.tile(centre_state_to_ks(x0, np.asarray(steer0), p), (k, 1))
    acc = np.clip(np.cumsum(rng.normal(0.0, 0.25, (k, t)), axis=1), -3.0, 2.0)
    rate = np.clip(np.cumsum(rng.normal(0.0, 0.03, (k, t)), axis=1), -0.3, 0.3)
    u = np.stack((acc, rate), axis=-1)
    out = np.empty((k, t + 1, 5))
    out[:, 0] = ks
    from solvers.dynamics import ks_step

    for i in range(t):
        v = np.maximum(out[:, i, 3], 0.5)
        cap = np.arctan(5.0 * p.wheelbase / v**2)
        # steer back when the lateral acceleration cap would be exceeded, keep v > 0.5 m/s
        d_next = out[:, i, 4] + u[:, i, 1] * dt
        u[:, i, 1] = np.clip(d_next, -cap, cap) - out[:, i, 4]
        u[:, i, 1] = np.clip(u[:, i, 1] / dt, -0.3, 0.3)
        u[:, i, 0] = np.maximum(u[:, i, 0], (0.5 - out[:, i, 3]) / dt)
        if i == t - 1:
            u[:, i, 1] = 0.0
        out[:, i + 1] = ks_step(out[:, i], u[:, i], dt, p)
    states = ks_to_centre_state(ks_rollout(ks, u, dt, p), p)
    states[..., 2] = wrap_angle(states[..., 2])
    controls = np.stack((u[..., 0], out[:, :-1, 4]), axis=-1)
    return x0, steer0, states, controls
