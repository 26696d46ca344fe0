"""KS model: closed-form rollout and Jacobians against the reference RK4 implementation."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers.constraints import ConstraintSet
from solvers.dynamics import (
    LIMIT_TOL,
    V_FLOOR_TOL,
    FloatArray,
    KSIdx,
    KSInputIdx,
    VehicleParams,
    clip_accel_rate,
    clip_inputs,
    ks_linearise,
    ks_rollout,
    ks_rollout_fast,
    ks_rollout_linearised,
    ks_step,
    ks_step_linearised,
    ks_to_centre_state,
)

P = VehicleParams()

# Verbatim copies of ks_rollout_fast / ks_linearise as they were before they were rewritten with
# stacked RK4 stages (commit f47d9d8): the rewrite must reproduce them to rounding.


def _ks_rollout_fast_reference(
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


def _ks_linearise_reference(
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


def random_case(
    seed: int,
    k: int = 5,
    t: int = 20,
    pos_sd: float = 10.0,
    speeds: tuple[float, float] = (0.0, 35.0),
    steer: float = 1.0,
    accel: float = 12.0,
    rate: float = 0.6,
) -> tuple[np.ndarray, np.ndarray]:
    """Random KS states ``(k, 5)`` and inputs ``(k, t, 2)``: positions N(0, pos_sd), any yaw,
    speeds uniform in ``speeds``, steering within +-steer, accel within +-accel, steering rates
    within +-rate (the defaults go beyond every bound, so inputs get clipped)."""
    rng = np.random.default_rng(seed)
    ks0 = np.column_stack(
        (
            rng.normal(0, pos_sd, k),
            rng.normal(0, pos_sd, k),
            rng.uniform(-np.pi, np.pi, k),
            rng.uniform(*speeds, k),
            rng.uniform(-steer, steer, k),
        )
    )
    u = np.stack((rng.uniform(-accel, accel, (k, t)), rng.uniform(-rate, rate, (k, t))), axis=-1)
    return ks0, u


@settings(max_examples=20, deadline=None)
def _clip_inputs_numpy(ks: FloatArray, u: FloatArray, p: VehicleParams) -> FloatArray:
    """CommonRoad's input constraints (with LIMIT_TOL) as numpy array operations: the
    formulation clip_inputs had before its rules were compiled (round 22), kept as the
    reference."""
    steer, v = ks[..., KSIdx.STEER], ks[..., KSIdx.V]
    rate = np.clip(u[..., KSInputIdx.STEER_RATE], p.steer_rate_min, p.steer_rate_max)
    at_limit = ((steer <= p.steer_min + LIMIT_TOL) & (rate <= 0.0)) | (
        (steer >= p.steer_max - LIMIT_TOL) & (rate >= 0.0)
    )
    rate = np.where(at_limit, 0.0, rate)
    pos_limit = np.where(v > p.v_switch, p.a_max * p.v_switch / np.maximum(v, 1e-9), p.a_max)
    acc = u[..., KSInputIdx.ACCEL]
    acc = np.where((v <= p.v_min + LIMIT_TOL) & (acc <= 0.0), 0.0, acc)
    acc = np.where((v >= p.v_max - LIMIT_TOL) & (acc >= 0.0), 0.0, acc)
    return np.stack((np.clip(acc, -p.a_max, pos_limit), rate), axis=-1)


def _edge_inputs(rng: np.random.Generator, n: int) -> tuple[FloatArray, FloatArray]:
    """KS states ``(n, 5)`` and inputs ``(n, 2)`` at and around every limit of the clipping
    rules, with NaN, infinities and signed zeros."""
    p = P
    tol = 0.5 * LIMIT_TOL
    pick = lambda vals, m: rng.choice(np.array(vals, dtype=np.float64), size=m)  # noqa: E731
    v = pick([p.v_switch, p.v_max, p.v_max - tol, p.v_max - 3 * LIMIT_TOL, p.v_min,
              p.v_min + tol, 0.0, -0.0, 1e-12, np.nan, np.inf, 25.0, 3.0, -5.0], n)  # fmt: skip
    d = pick([p.steer_max, p.steer_min, p.steer_max - tol, p.steer_min + tol,
              p.steer_max - 3 * LIMIT_TOL, 0.0, -0.0, np.nan, 1.2, -0.3], n)  # fmt: skip
    a = pick([0.0, -0.0, np.nan, p.a_max, -p.a_max, 20.0, -20.0, 3.0, np.inf], n)
    r = pick([0.0, -0.0, np.nan, p.steer_rate_max, p.steer_rate_min, 0.9, -0.9, 0.1], n)
    ks = np.zeros((n, 5))
    ks[:, KSIdx.V], ks[:, KSIdx.STEER] = v, d
    return ks, np.stack((a, r), axis=-1)


@pytest.mark.parametrize("seed", range(4))
def test_clip_inputs_is_the_numpy_formulation_bit_for_bit(seed: int) -> None:
    # the compiled rule (_clip_rule, used by every rollout, linearisation and the proposer)
    # gives numpy's bits, NaN and the sign of zeros included, at and around every limit
    rng = np.random.default_rng(seed)
    ks, u = _edge_inputs(rng, 400)
    with np.errstate(invalid="ignore"):
        expected = _clip_inputs_numpy(ks, u, P)
    got = clip_inputs(ks, u, P)
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(np.signbit(got), np.signbit(expected))
    acc, rate = clip_accel_rate(ks[:, KSIdx.V], ks[:, KSIdx.STEER], u[:, 0], u[:, 1], P)
    np.testing.assert_array_equal(np.stack((acc, rate), axis=-1), got)
    # batch shapes broadcast as numpy's would: one input for every state, (2, 200) states
    one = clip_inputs(ks, u[0], P)
    np.testing.assert_array_equal(one, _clip_inputs_numpy(ks, np.broadcast_to(u[0], u.shape), P))
    np.testing.assert_array_equal(clip_inputs(ks.reshape(2, 200, 5), u.reshape(2, 200, 2), P),
                                  got.reshape(2, 200, 2))  # fmt: skip


def test_clip_accel_rate_keeps_the_shape_rejects_mismatches_and_leaves_its_inputs() -> None:
    v = np.full((2, 3), 30.0)
    acc = np.full((2, 3), 9.0)
    acc_c, rate_c = clip_accel_rate(v, np.zeros((2, 3)), acc, np.full((2, 3), 0.9), P)
    assert acc_c.shape == rate_c.shape == (2, 3)
    assert np.all(acc_c < 9.0) and np.all(acc == 9.0)  # (the engine limit at 30 m/s)
    np.testing.assert_array_equal(rate_c, P.steer_rate_max)
    empty = clip_accel_rate(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), P)
    assert empty[0].shape == (0,)
    with pytest.raises(ValueError, match="same shape"):
        clip_accel_rate(v, np.zeros(6), acc, np.zeros((2, 3)), P)


@given(seed=st.integers(0, 2**31 - 1), dt=st.sampled_from([0.05, 0.1, 0.2]))
def test_fast_rollout_matches_sequential(seed: int, dt: float) -> None:
    # inputs beyond every limit exercise the clipping fixed point
    ks0, u = random_case(seed)
    ref = ks_rollout(ks0, u, dt, P)
    fast, uc = ks_rollout_fast(ks0, u, dt, P)
    np.testing.assert_allclose(fast, ref, atol=1e-9)
    # the applied inputs reproduce the rollout
    np.testing.assert_allclose(ks_rollout(ks0, uc, dt, P), ref, atol=1e-9)


def test_v_floor_prevents_reversing() -> None:
    ks0 = np.array([[0.0, 0.0, 0.0, 1.0, 0.0]])
    u = np.tile([-5.0, 0.0], (1, 10, 1))
    s, uc = ks_rollout_fast(ks0, u, 0.1, P, v_floor=0.0)
    assert s[0, :, 3].min() >= 0.0
    assert s[0, -1, 3] == 0.0
    np.testing.assert_allclose(ks_rollout(ks0, uc, 0.1, P), s, atol=1e-12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_jacobians_match_finite_differences(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ks = np.column_stack(
        (
            rng.normal(size=(8, 2)),
            rng.uniform(-3, 3, 8),
            rng.uniform(0.5, 30, 8),
            rng.uniform(-0.9, 0.9, 8),
        )
    )
    # inside the clip limits (the Jacobians treat clipping as the identity)
    u = np.column_stack((rng.uniform(-5, 2.5, 8), rng.uniform(-0.35, 0.35, 8)))
    nxt, a, b = ks_linearise(ks, u, 0.1, P)
    nxt2, a2, b2 = ks_step_linearised(ks, u, 0.1, P)
    np.testing.assert_allclose(nxt, ks_step(ks, u, 0.1, P), atol=1e-12)
    np.testing.assert_allclose(a, a2, atol=1e-12)
    np.testing.assert_allclose(b, b2, atol=1e-12)
    eps = 1e-6
    a_fd = np.stack(
        [
            (ks_step(ks + eps * e, u, 0.1, P) - ks_step(ks - eps * e, u, 0.1, P)) / (2 * eps)
            for e in np.eye(5)
        ],
        axis=-1,
    )
    b_fd = np.stack(
        [
            (ks_step(ks, u + eps * e, 0.1, P) - ks_step(ks, u - eps * e, 0.1, P)) / (2 * eps)
            for e in np.eye(2)
        ],
        axis=-1,
    )
    np.testing.assert_allclose(a, a_fd, atol=1e-7)
    np.testing.assert_allclose(b, b_fd, atol=1e-7)


def test_steer_box_keeps_the_angle_inside() -> None:
    ks0 = np.array([[0.0, 0.0, 0.0, 5.0, P.steer_max - 0.01]])
    u = np.tile([0.0, 0.4], (1, 5, 1))
    plain, _ = ks_rollout_fast(ks0, u, 0.1, P)
    boxed, uc = ks_rollout_fast(ks0, u, 0.1, P, steer_box=True)
    assert plain[0, :, 4].max() > P.steer_max  # CommonRoad's clip lets it overshoot once
    assert boxed[0, :, 4].max() <= P.steer_max + 1e-15
    np.testing.assert_allclose(ks_rollout(ks0, uc, 0.1, P), boxed, atol=1e-12)


def test_v_floor_holds_after_the_speed_reached_it() -> None:
    # brake to exactly 0 m/s, then keep asking for tiny decelerations: the cumulative sums
    # leave v a rounding error below 0 after the stop, which must still count as at the floor
    p = VehicleParams()
    v0 = 0.2375
    acc = np.concatenate((np.full(5, -v0 / 0.5), -np.abs(np.sin(np.arange(25))) * 0.01))
    u = np.stack((acc, np.zeros(30)), axis=-1)[None]
    ks0 = np.array([[0.0, 0.0, 0.3, v0, 0.0]])
    s, _ = ks_rollout_fast(ks0, u, 0.1, p, v_floor=0.0)
    assert s[0, :, KSIdx.V].min() >= -1e-12
    assert abs(s[0, 5, KSIdx.V]) < 1e-12


def edge_case(
    seed: int, k: int, t: int, dt: float = 0.1
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial states ``(k, 5)``, inputs ``(k, t, 2)`` and states ``(k, t, 5)`` that hit every
    clip: steering at / beyond its limits, rates and accelerations beyond their bounds, speeds
    around v_switch, v_min and v_max, and braking from low speeds exactly to a standstill."""
    rng = np.random.default_rng(seed)

    def pick(n: int, *choices: np.ndarray) -> np.ndarray:
        return np.stack(choices)[rng.integers(0, len(choices), n), np.arange(n)]

    def speeds(n: int) -> np.ndarray:
        return pick(
            n,
            rng.uniform(0.0, 35.0, n),
            np.full(n, P.v_switch),
            P.v_switch + rng.uniform(-0.3, 0.3, n),
            rng.uniform(0.0, 0.5, n),
            np.full(n, P.v_max),
            np.full(n, P.v_min),
            rng.uniform(P.v_min, P.v_max, n),
        )

    def angles(n: int) -> np.ndarray:
        return pick(
            n,
            rng.uniform(-0.1, 0.1, n),
            rng.uniform(-1.2, 1.2, n),
            np.full(n, P.steer_max),
            np.full(n, P.steer_min),
            P.steer_max - rng.uniform(0.0, 0.05, n),
        )

    def inputs(n: int) -> np.ndarray:
        acc = pick(n, rng.uniform(-3, 3, n), rng.uniform(-15, 15, n), np.zeros(n))
        rate = pick(
            n,
            rng.uniform(-0.3, 0.3, n),
            rng.uniform(-0.8, 0.8, n),
            np.full(n, P.steer_rate_max),
            np.full(n, P.steer_rate_min),
            np.zeros(n),
        )
        return np.stack((acc, rate), axis=-1)

    def states(n: int) -> np.ndarray:
        return np.column_stack(
            (
                rng.normal(0, 100, n),
                rng.normal(0, 100, n),
                rng.uniform(-np.pi, np.pi, n),
                speeds(n),
                angles(n),
            )
        )

    ks0 = states(k)
    u = inputs(k * t).reshape(k, t, 2)
    # some rows brake from their initial speed to exactly 0 within a few steps, then keep
    # braking lightly (the v_floor fixed point)
    stop = rng.random(k) < 0.3
    n_stop = rng.integers(1, t + 1, k)
    for i in np.flatnonzero(stop):
        v0 = rng.uniform(0.0, 2.0)
        ks0[i, KSIdx.V] = v0
        u[i, : n_stop[i], KSInputIdx.ACCEL] = -v0 / (n_stop[i] * dt)
        u[i, n_stop[i] :, KSInputIdx.ACCEL] = -np.abs(rng.normal(0, 0.05, t - n_stop[i]))
    return ks0, u, states(k * t).reshape(k, t, 5)


def assert_same(new: np.ndarray, ref: np.ndarray, atol: float | np.ndarray = 1e-12) -> None:
    assert new.shape == ref.shape
    assert new.dtype == ref.dtype
    assert np.all(np.abs(new - ref) <= atol), f"max |new - ref| = {np.abs(new - ref).max():.3g}"


def assert_same_rollout(
    got: tuple[np.ndarray, np.ndarray], ref: tuple[np.ndarray, np.ndarray], substeps: int
) -> None:
    """The clipped inputs come from the same operations on bit-identical pre-step states: exactly
    equal. The states agree to rounding: the positions are cumulative sums of N = T substeps
    terms with partial sums up to S = max(100 m, the largest state magnitude of the trajectory),
    exact to about N ulp(S) / 2 ~ 1.1e-16 N S in either implementation (the edge cases reach
    S ~ 800 m); 2e-15 N S is allowed (observed <= 6e-16 N S). A clipping decision taken
    differently would show as 1e-3 or more. Realistic inputs are held to 1e-12 absolute below.
    """
    assert got[1].shape == ref[1].shape
    np.testing.assert_array_equal(got[1], ref[1])
    n_sub = ref[1].shape[1] * substeps
    scale = np.maximum(100.0, np.abs(ref[0]).max(axis=(1, 2), keepdims=True))
    assert_same(got[0], ref[0], atol=2e-15 * n_sub * scale)


@pytest.mark.parametrize(("k", "t"), [(1, 1), (1, 30), (3, 1), (18, 30), (60, 50), (7, 2)])
@pytest.mark.parametrize("v_floor", [None, 0.0, 2.0])
@pytest.mark.parametrize("steer_box", [False, True])
def test_fast_rollout_matches_reference(
    k: int, t: int, v_floor: float | None, steer_box: bool
) -> None:
    for seed in range(4):
        for dt, substeps in ((0.1, 4), (0.2, 4), (0.05, 1), (0.1, 3)):
            ks0, u, _ = edge_case(1000 * k + 10 * t + seed, k, t, dt)
            got = ks_rollout_fast(ks0, u, dt, P, substeps, v_floor=v_floor, steer_box=steer_box)
            ref = _ks_rollout_fast_reference(
                ks0, u, dt, P, substeps, v_floor=v_floor, steer_box=steer_box
            )
            assert_same_rollout(got, ref, substeps)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 8),
    t=st.integers(1, 12),
    dt=st.sampled_from([0.05, 0.1, 0.2]),
    v_floor=st.sampled_from([None, 0.0, 1.0]),
    steer_box=st.booleans(),
)
def test_fast_rollout_matches_reference_random(
    seed: int, k: int, t: int, dt: float, v_floor: float | None, steer_box: bool
) -> None:
    ks0, u, _ = edge_case(seed, k, t, dt)
    got = ks_rollout_fast(ks0, u, dt, P, v_floor=v_floor, steer_box=steer_box)
    ref = _ks_rollout_fast_reference(ks0, u, dt, P, v_floor=v_floor, steer_box=steer_box)
    assert_same_rollout(got, ref, 4)


def realistic_case(seed: int, k: int, t: int) -> tuple[np.ndarray, np.ndarray]:
    """The smoother's inputs: states ~100 m, speeds 5-20 m/s, steering within +-0.1 rad, accel
    within +-3 m/s^2 and steering rates within +-0.3 rad/s."""
    return random_case(seed, k, t, pos_sd=50.0, speeds=(5.0, 20.0), steer=0.1, accel=3.0, rate=0.3)


@pytest.mark.parametrize(("k", "t"), [(18, 30), (60, 50)])
def test_fast_rollout_and_linearise_match_reference_realistic(k: int, t: int) -> None:
    # absolute 1e-12 on states of ~100 m
    for seed in range(5):
        ks0, u = realistic_case(seed, k, t)
        for dt in (0.1, 0.2):
            got = ks_rollout_fast(ks0, u, dt, P, v_floor=0.0, steer_box=True)
            ref = _ks_rollout_fast_reference(ks0, u, dt, P, v_floor=0.0, steer_box=True)
            assert_same(got[0], ref[0])
            np.testing.assert_array_equal(got[1], ref[1])
            lin = ks_linearise(ref[0][:, :-1], ref[1], dt, P)
            lin_ref = _ks_linearise_reference(ref[0][:, :-1], ref[1], dt, P)
            for g, r in zip(lin, lin_ref, strict=True):
                assert_same(g, r)


@pytest.mark.parametrize(("k", "t"), [(3, 0), (0, 4), (0, 0)])
def test_fast_rollout_matches_reference_empty(k: int, t: int) -> None:
    ks0, _, _ = edge_case(5, max(k, 1), 1)
    args = (ks0[:k], np.zeros((k, t, 2)), 0.1, P)
    assert_same_rollout(
        ks_rollout_fast(*args, v_floor=0.0, steer_box=True),
        _ks_rollout_fast_reference(*args, v_floor=0.0, steer_box=True),
        4,
    )


def test_fast_rollout_does_not_modify_its_inputs() -> None:
    ks0, u, _ = edge_case(3, 4, 6)
    ks0_c, u_c = ks0.copy(), u.copy()
    _, uc = ks_rollout_fast(ks0, u, 0.1, P, v_floor=0.0, steer_box=True)
    assert not np.shares_memory(uc, u)
    np.testing.assert_array_equal(ks0, ks0_c)
    np.testing.assert_array_equal(u, u_c)


@pytest.mark.parametrize(("k", "t"), [(1, 1), (1, 30), (18, 30), (60, 50), (5, 1)])
@pytest.mark.parametrize("substeps", [1, 2, 4])
def test_linearise_matches_reference(k: int, t: int, substeps: int) -> None:
    for seed in range(4):
        for dt in (0.05, 0.1, 0.2):
            _, u, ks = edge_case(7000 + 100 * k + t + seed, k, t, dt)
            got = ks_linearise(ks, u, dt, P, substeps)
            ref = _ks_linearise_reference(ks, u, dt, P, substeps)
            for g, r in zip(got, ref, strict=True):
                assert_same(g, r)


def test_linearise_matches_reference_other_shapes() -> None:
    # one state, empty, 1-D and 3-D leading axes, what the smoother passes (s_bar[idx, :-1]),
    # non-contiguous views and Fortran order
    _, u_bar, ks = edge_case(12, 6, 9)
    for args in (
        (ks[2, 3], u_bar[2, 3]),
        (ks[:0, 3], u_bar[:0, 3]),
        (ks[:, :0], u_bar[:, :0]),
        (ks.reshape(-1, 5), u_bar.reshape(-1, 2)),
        (ks.reshape(2, 3, 9, 5), u_bar.reshape(2, 3, 9, 2)),
        (ks[[0, 2, 5], :-1], u_bar[[0, 2, 5], :-1]),
        (ks[::2, 1:], u_bar[::2, 1:]),
        (np.asfortranarray(ks), np.asfortranarray(u_bar)),
    ):
        got = ks_linearise(*args, 0.1, P)
        ref = _ks_linearise_reference(*args, 0.1, P)
        for g, r in zip(got, ref, strict=True):
            assert_same(g, r)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 6),
    t=st.integers(1, 10),
    dt=st.sampled_from([0.05, 0.1, 0.2]),
    substeps=st.integers(1, 5),
)
def test_linearise_matches_reference_random(
    seed: int, k: int, t: int, dt: float, substeps: int
) -> None:
    _, u, ks = edge_case(seed, k, t, dt)
    got = ks_linearise(ks, u, dt, P, substeps)
    ref = _ks_linearise_reference(ks, u, dt, P, substeps)
    for g, r in zip(got, ref, strict=True):
        assert_same(g, r)


# ks_rollout_linearised: ks_rollout_fast followed by ks_linearise about that rollout, in one pass


def two_calls(
    ks0: np.ndarray,
    u: np.ndarray,
    dt: float,
    substeps: int = 4,
    v_floor: float | None = None,
    steer_box: bool = False,
    p: VehicleParams = P,
) -> tuple[np.ndarray, ...]:
    states, uc = ks_rollout_fast(ks0, u, dt, p, substeps, v_floor=v_floor, steer_box=steer_box)
    return (states, uc, *ks_linearise(states[:, :-1], uc, dt, p, substeps))


def assert_fused_matches(
    ks0: np.ndarray,
    u: np.ndarray,
    dt: float,
    substeps: int = 4,
    v_floor: float | None = None,
    steer_box: bool = False,
    p: VehicleParams = P,
) -> tuple[np.ndarray, ...]:
    """Every step goes through the same compiled operations on the same bits in the fused call
    and in the two calls (_ks_steps, chained or not): all five outputs bit-identical; and the
    fused ``next`` is the rollout's next state in x, y and yaw, bit for bit."""
    got = ks_rollout_linearised(ks0, u, dt, p, substeps, v_floor=v_floor, steer_box=steer_box)
    ref = two_calls(ks0, u, dt, substeps, v_floor, steer_box, p)
    assert len(got) == 5
    for g, r in zip(got, ref, strict=True):
        assert g.shape == r.shape
        assert g.dtype == r.dtype
        assert g.flags.c_contiguous
        np.testing.assert_array_equal(g, r)
    np.testing.assert_array_equal(got[2][..., :3], got[0][:, 1:, :3])
    return got


@pytest.mark.parametrize(("k", "t"), [(1, 1), (1, 30), (3, 1), (18, 30), (60, 50), (7, 2)])
@pytest.mark.parametrize("v_floor", [None, 0.0, 2.0])
@pytest.mark.parametrize("steer_box", [False, True])
def test_rollout_linearised_matches_the_two_calls(
    k: int, t: int, v_floor: float | None, steer_box: bool
) -> None:
    # steering at / beyond its limits, rates and accelerations beyond their bounds, speeds
    # around v_switch, v_min and v_max, braking to exactly v_floor = 0 and staying there
    for seed in range(3):
        for dt, substeps in ((0.1, 4), (0.2, 4), (0.05, 1), (0.1, 2), (0.1, 3), (0.2, 5)):
            ks0, u, _ = edge_case(3000 + 1000 * k + 10 * t + seed, k, t, dt)
            assert_fused_matches(ks0, u, dt, substeps, v_floor, steer_box)


@pytest.mark.parametrize(("k", "t"), [(18, 30), (60, 50)])
def test_rollout_linearised_matches_the_two_calls_realistic(k: int, t: int) -> None:
    for seed in range(4):
        ks0, u = realistic_case(100 + seed, k, t)
        for dt in (0.1, 0.2):
            assert_fused_matches(ks0, u, dt, v_floor=0.0, steer_box=True)


def test_rollouts_and_linearisations_do_not_depend_on_the_batch() -> None:
    # each rollout and each step is computed on its own (compiled, one column at a time): a
    # candidate rolled out alone, or in another batch, gets the same bits
    ks0, u = realistic_case(7, 12, 30)
    ks0[3], u[3] = edge_case(8, 1, 30)[0][0], edge_case(8, 1, 30)[1][0]
    full = ks_rollout_linearised(ks0, u, 0.1, P, v_floor=0.0, steer_box=True)
    fast = ks_rollout_fast(ks0, u, 0.1, P, v_floor=0.0, steer_box=True)
    lin = ks_linearise(full[0][:, :-1], full[1], 0.1, P)
    for sub in ([5], [3, 0, 11], [11, 10, 9, 8, 7, 6]):
        part = ks_rollout_linearised(ks0[sub], u[sub], 0.1, P, v_floor=0.0, steer_box=True)
        for g, r in zip(part, full, strict=True):
            np.testing.assert_array_equal(g, r[sub])
        for g, r in zip(ks_rollout_fast(ks0[sub], u[sub], 0.1, P, v_floor=0.0, steer_box=True),
                        fast, strict=True):  # fmt: skip
            np.testing.assert_array_equal(g, r[sub])
        steps = ks_linearise(full[0][sub, 4], full[1][sub, 4], 0.1, P)  # one step of each
        for g, r in zip(steps, lin, strict=True):
            np.testing.assert_array_equal(g, r[sub, 4])


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    k=st.integers(1, 8),
    t=st.integers(1, 12),
    dt=st.sampled_from([0.05, 0.1, 0.2]),
    substeps=st.integers(1, 5),
    v_floor=st.sampled_from([None, 0.0, 1.0]),
    steer_box=st.booleans(),
)
def test_rollout_linearised_matches_the_two_calls_random(
    seed: int, k: int, t: int, dt: float, substeps: int, v_floor: float | None, steer_box: bool
) -> None:
    ks0, u, _ = edge_case(seed, k, t, dt)
    assert_fused_matches(ks0, u, dt, substeps, v_floor, steer_box)


def test_rollout_linearised_clipped_inputs_are_a_fixed_point_of_clip_inputs() -> None:
    # what lets the linearisation use the rollout's inputs: clip_inputs at the rollout's
    # step-start states gives them back, also where v_floor, steer_box and the angle, rate,
    # speed and power limits were active
    for seed in range(40):
        ks0, u, _ = edge_case(seed, 6, 15)
        for v_floor in (None, 0.0, 2.0):
            for steer_box in (False, True):
                s, uc = ks_rollout_fast(ks0, u, 0.1, P, v_floor=v_floor, steer_box=steer_box)
                np.testing.assert_array_equal(clip_inputs(s[:, :-1], uc, P), uc)


def test_rollout_linearised_where_clip_inputs_changes_the_rollouts_inputs() -> None:
    # a floor above v_max: at v within V_FLOOR_TOL below it the floor raises accel to a small
    # positive value which clip_inputs zeroes (v >= v_max); with a tiny dt the floor correction
    # exceeds the power limit. ks_linearise re-clips: the fused function must do the same.
    p = VehicleParams()
    u = np.zeros((2, 3, 2))
    u[:, :, KSInputIdx.ACCEL] = -1.0
    for v_floor, dt in ((p.v_max + 1.0, 0.1), (20.0, 1e-12)):
        ks0 = np.array([[1.0, 2.0, 0.3, v_floor - 0.5 * V_FLOOR_TOL, 0.01]] * 2)
        s, uc = ks_rollout_fast(ks0, u, dt, p, v_floor=v_floor, steer_box=True)
        assert not np.array_equal(clip_inputs(s[:, :-1], uc, p), uc)
        got = ks_rollout_linearised(ks0, u, dt, p, v_floor=v_floor, steer_box=True)
        for g, r in zip(got, two_calls(ks0, u, dt, 4, v_floor, True, p), strict=True):
            np.testing.assert_array_equal(g, r)


def test_rollout_linearised_large_yaws_and_positions() -> None:
    # yaws of ~100 rad and positions of ~1e4 m: next stays bit-identical (an ulp of 1e4 m is
    # 1.8e-12), A and B within 1e-13
    ks0, u, _ = edge_case(77, 10, 30, 0.2)
    ks0[:, KSIdx.YAW] += 100.0
    ks0[:, KSIdx.X : KSIdx.Y + 1] += 1e4
    got = assert_fused_matches(ks0, u, 0.2, v_floor=0.0, steer_box=True)
    np.testing.assert_array_equal(got[2], two_calls(ks0, u, 0.2, 4, 0.0, True)[2])


def test_rollout_linearised_non_finite_and_empty() -> None:
    ks0, u, _ = edge_case(9, 4, 6)
    cases = []
    for i, col in ((0, KSIdx.X), (1, KSIdx.YAW), (2, KSIdx.V), (3, KSIdx.STEER)):
        bad = ks0.copy()
        bad[i, col] = np.nan
        cases.append((bad, u))
    bad_u = u.copy()
    bad_u[1, 2, KSInputIdx.ACCEL] = np.nan
    bad_u[2, 3, KSInputIdx.STEER_RATE] = np.inf
    cases += [(ks0, bad_u), (ks0[:0], u[:0]), (ks0, u[:, :0])]
    for a, b in cases:
        got = ks_rollout_linearised(a, b, 0.1, P, v_floor=0.0, steer_box=True)
        for g, r in zip(got, two_calls(a, b, 0.1, 4, 0.0, True), strict=True):
            assert g.shape == r.shape
            np.testing.assert_allclose(g, r, rtol=0.0, atol=1e-13)


def test_rollout_linearised_other_layouts_and_inputs_unchanged() -> None:
    ks0, u, _ = edge_case(21, 5, 8)
    ks0_c, u_c = ks0.copy(), u.copy()
    assert_fused_matches(
        np.asfortranarray(ks0), u.transpose(1, 0, 2).copy().transpose(1, 0, 2), 0.1
    )
    assert_fused_matches(ks0[::2], u[::2, ::-1], 0.1, v_floor=0.0, steer_box=True)
    got = ks_rollout_linearised(ks0, u, 0.1, P, v_floor=0.0, steer_box=True)
    np.testing.assert_array_equal(ks0, ks0_c)
    np.testing.assert_array_equal(u, u_c)
    assert not any(np.shares_memory(g, x) for g in got for x in (ks0, u))


# ------------------------------------------------------------------ bounded rollout


def _feasible_starts(rng: np.random.Generator, k: int, v_lo: float) -> FloatArray:
    """KS states ``(k, 5)`` at v_lo to v_max with a steering angle inside the friction circle."""
    ks0 = np.zeros((k, 5))
    ks0[:, KSIdx.V] = rng.uniform(v_lo, P.v_max, k)
    lim = np.arctan(P.a_max * P.wheelbase / np.maximum(np.abs(ks0[:, KSIdx.V]), 1e-3) ** 2)
    ks0[:, KSIdx.STEER] = rng.uniform(-1.0, 1.0, k) * np.minimum(lim, P.steer_max)
    return ks0


@pytest.mark.parametrize("dt", [0.1, 0.2, 0.5])
@pytest.mark.parametrize("reverse", [False, True])
def test_bounded_rollout_meets_every_vehicle_bound(dt: float, reverse: bool) -> None:
    # random inputs beyond every limit from feasible starts: the plain rollout leaves the
    # friction circle (and may pass v_max, or v_min in reverse, within a step); the bounded one
    # meets every bound at every step and is the KS rollout of the inputs it reports
    rng = np.random.default_rng(3)
    k, t = 600, 30
    ks0 = _feasible_starts(rng, k, P.v_min if reverse else 0.0)
    u = np.stack((rng.uniform(-14.0, 14.0, (k, t)), rng.uniform(-0.5, 0.5, (k, t))), axis=-1)
    bounds = ConstraintSet.from_vehicle(P, allow_reverse=reverse)
    v_floor = None if reverse else 0.0

    def violation(bounded: bool) -> tuple[float, FloatArray, FloatArray]:
        s, uc = ks_rollout_fast(ks0, u, dt, P, v_floor=v_floor, steer_box=True, bounded=bounded)
        ctrl = np.stack((uc[..., 0], s[:, :-1, KSIdx.STEER]), axis=-1)
        return float(bounds.max_violation(ks_to_centre_state(s, P), ctrl, dt).max()), s, uc

    assert violation(False)[0] > 1.0
    worst, s, uc = violation(True)
    assert worst < 1e-9
    np.testing.assert_allclose(s, ks_rollout(ks0, uc, dt, P), atol=1e-9)


def test_bounded_rollout_changes_nothing_inside_the_bounds() -> None:
    # gentle inputs that keep every bound: the bounded rollout is the plain one (to rounding:
    # its step-start speeds are sums step by step, not cumulative sums)
    rng = np.random.default_rng(4)
    k, t, dt = 200, 30, 0.1
    ks0 = np.zeros((k, 5))
    ks0[:, KSIdx.V] = rng.uniform(5.0, 25.0, k)
    u = np.stack((rng.uniform(-2.0, 2.0, (k, t)), rng.uniform(-0.02, 0.02, (k, t))), axis=-1)
    plain = ks_rollout_fast(ks0, u, dt, P, v_floor=0.0, steer_box=True)
    bounded = ks_rollout_fast(ks0, u, dt, P, v_floor=0.0, steer_box=True, bounded=True)
    np.testing.assert_allclose(bounded[1], plain[1], rtol=0.0, atol=1e-12)
    np.testing.assert_allclose(bounded[0], plain[0], rtol=0.0, atol=1e-9)
    # empty shapes as the plain rollout
    for k_e, t_e in ((0, 5), (3, 0)):
        empty = ks_rollout_fast(np.zeros((k_e, 5)), np.zeros((k_e, t_e, 2)), dt, P, bounded=True)
        assert empty[0].shape == (k_e, t_e + 1, 5) and empty[1].shape == (k_e, t_e, 2)
