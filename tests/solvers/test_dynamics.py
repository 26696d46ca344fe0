"""KS model: closed-form rollout and Jacobians against the reference RK4 implementation."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers.dynamics import (
    KSIdx,
    VehicleParams,
    ks_linearise,
    ks_rollout,
    ks_rollout_fast,
    ks_step,
    ks_step_linearised,
)

P = VehicleParams()


def random_case(seed: int, k: int = 5, t: int = 20) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ks0 = np.column_stack(
        (
            rng.normal(0, 10, k),
            rng.normal(0, 10, k),
            rng.uniform(-np.pi, np.pi, k),
            rng.uniform(0.0, 35.0, k),
            rng.uniform(-1.0, 1.0, k),
        )
    )
    u = np.stack((rng.uniform(-12, 12, (k, t)), rng.uniform(-0.6, 0.6, (k, t))), axis=-1)
    return ks0, u


@settings(max_examples=20, deadline=None)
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
