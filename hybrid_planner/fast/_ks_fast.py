"""A fused :func:`solvers.dynamics.ks_step` (one RK4 sub-step) for the proposer's rollouts.

The proposer integrates K ~ 20 states one step at a time in a Python loop, so its cost is the
number of numpy calls per step, not their size. :class:`FusedKSStep` does the arithmetic of
``ks_step(ks, u, dt, p, substeps=1)`` (CommonRoad's input constraints, then classical RK4) on
states stored component-major ``(5, K)`` with the four RK4 stages evaluated together: in the KS
model v and delta grow linearly over a step and yaw' depends on neither position nor yaw, so
every stage's (v, delta) follows from the inputs and every stage's yaw from the yaw rate of the
stage before it. Each value is computed by the same floating-point operations in the same order
as in ``ks_step`` (stage 3's yaw rate *is* stage 2's), so the results are identical, not merely
close; tests/hybrid_planner/test_pdm_speed.py checks it.
"""

from __future__ import annotations

import numpy as np

from hybrid_planner.geometry import FloatArray
from solvers.dynamics import VehicleParams, clip_accel_rate


class FusedKSStep:
    """``ks_step(..., substeps=1)`` in place on ``(5, K)`` states (rows as ``KSIdx``).

    Args:
        k: number of states K.
        dt: [s] step.
        p: vehicle parameters.
    """

    def __init__(self, k: int, dt: float, p: VehicleParams) -> None:
        self.p = p
        h = dt
        # RK4 stage i evaluates at x + c_i k_{i-1}; stage 1 at x itself (c = 0 adds exactly 0)
        self._c_stage = np.array([[0.0], [0.5 * h], [0.5 * h], [h]])
        self._h6 = h / 6.0
        self._wb = p.wheelbase
        self._kk = np.empty((5, 4, k))  # derivatives: component x stage x K
        self._yaws = np.empty((4, k))

    def __call__(self, s: FloatArray, acc: FloatArray, rate: FloatArray) -> None:
        """Advance ``s (5, K)`` in place by one step under ``acc (K,)`` [m/s^2] and
        ``rate (K,)`` [rad/s] (clipped here as ``ks_step`` does)."""
        a, r = clip_accel_rate(s[3], s[4], acc, rate, self.p)  # (CommonRoad's input rules)
        kk, yaws, c = self._kk, self._yaws, self._c_stage
        vs = c * a + s[3]  # (4, K) v of the stages
        # yaw rates of the stages, v tan(delta) / l_wb (stage 3's equals stage 2's)
        g = kk[2]
        np.tan(c * r + s[4], g)
        g *= vs
        g /= self._wb
        yaws[0] = s[2]
        np.multiply(c[1:], g[:3], yaws[1:])
        yaws[1:] += s[2]
        kx, ky = kk[0], kk[1]
        np.cos(yaws, kx)
        kx *= vs
        np.sin(yaws, ky)
        ky *= vs
        kk[3] = a
        kk[4] = r
        # x + h / 6 (k1 + 2 k2 + 2 k3 + k4), summed in that order
        total = kk[:, 0] + 2.0 * kk[:, 1]
        total += 2.0 * kk[:, 2]
        total += kk[:, 3]
        total *= self._h6
        s += total
