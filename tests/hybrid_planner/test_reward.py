"""Reward terms, their combination, the distribution check and the Laplace uncertainty."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats as sps

from hybrid_planner.reward import (
    TERM_COMPONENT,
    TERM_NAMES,
    RewardComponent,
    RewardConfig,
    RewardInputs,
    RewardTerm,
    combine,
    component_costs,
    distribution_stats,
    laplace_nll,
    laplace_scale,
    reward_terms,
    reward_uncertainty,
    score,
    top_k,
    weighted_costs,
)
from hybrid_planner.types import ValidationError, wrap_angle
from solvers.collision import signed_distance
from tests.solvers.test_collision import reference_signed_distance

T = 30
DT = 0.1
EGO_L, EGO_W = 4.5, 1.8
CFG = RewardConfig()


# --------------------------------------------------------------------------------------------
# builders


def straight_ref(
    x0: float = -20.0, length: float = 300.0, spacing: float = 2.0
) -> tuple[np.ndarray, np.ndarray]:
    n = int(length / spacing) + 1
    x = x0 + spacing * np.arange(n)
    return np.stack([x, np.zeros(n)], axis=-1), np.zeros(n)


def make_inputs(
    agent_boxes: np.ndarray | None = None,
    *,
    valid: np.ndarray | None = None,
    vulnerable: np.ndarray | None = None,
    ref: tuple[np.ndarray, np.ndarray] | None = None,
    half_road: float = 5.25,
    speed_limit: float = 33.0,
    v_target: float = 25.0,
    horizon: int = T,
) -> RewardInputs:
    ref_xy, ref_yaw = straight_ref() if ref is None else ref
    p = ref_xy.shape[0]
    boxes = np.zeros((horizon + 1, 0, 5)) if agent_boxes is None else agent_boxes
    m = boxes.shape[1]
    return RewardInputs(
        ego_length=EGO_L,
        ego_width=EGO_W,
        agent_boxes=boxes,
        agent_valid=np.ones((horizon + 1, m), dtype=bool) if valid is None else valid,
        ref_xy=ref_xy,
        ref_yaw=ref_yaw,
        left_offset=np.full(p, half_road),
        right_offset=np.full(p, -half_road),
        speed_limit=np.full(horizon + 1, speed_limit),
        v_target=v_target,
        dt=DT,
        agent_vulnerable=vulnerable,
    )


def const_speed(v: float, y: float = 0.0, yaw: float = 0.0, horizon: int = T) -> np.ndarray:
    """(T+1, 4) straight line along +x at constant speed."""
    t = np.arange(horizon + 1) * DT
    return np.stack([v * t, np.full_like(t, y), np.full_like(t, yaw), np.full_like(t, v)], -1)


def const_accel(v0: float, a: float, horizon: int = T) -> np.ndarray:
    t = np.arange(horizon + 1) * DT
    v = np.maximum(v0 + a * t, 0.0)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    return np.stack([x, np.zeros_like(t), np.zeros_like(t), v], -1)


def lane_change(v: float, dy: float, horizon: int = T) -> np.ndarray:
    """Quintic lateral move of dy over the horizon at constant speed, yaw from the path."""
    t = np.arange(horizon + 1) * DT
    tau = t / t[-1]
    x = v * t
    y = dy * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    dydt = dy * (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / t[-1]
    return np.stack([x, y, np.arctan2(dydt, v), np.full_like(t, v)], -1)


def box_track(x: np.ndarray, y: np.ndarray, yaw: float = 0.0, length: float = 4.5) -> np.ndarray:
    """(T+1, 5) boxes of one agent along given positions."""
    n = x.shape[0]
    return np.stack([x, y, np.full(n, yaw), np.full(n, length), np.full(n, 1.8)], axis=-1).astype(
        float
    )


def highway_scene(seed: int = 0, m: int = 30) -> tuple[np.ndarray, RewardInputs]:
    """18 candidates (3 lanes x 6 speeds) in dense 3-lane traffic of ``m`` agents."""
    rng = np.random.default_rng(seed)
    t = np.arange(T + 1) * DT
    lanes = np.array([-3.5, 0.0, 3.5])
    per_lane = m // 3
    boxes = np.zeros((T + 1, m, 5))
    for j, lane_y in enumerate(lanes):
        # gaps of ~25-40 m; the ego's own lane leaves room around the ego
        xs = -120.0 + np.cumsum(rng.uniform(25.0, 40.0, per_lane))
        if lane_y == 0.0:
            xs = np.where(np.abs(xs) < 20.0, xs + np.sign(xs + 1e-9) * 20.0, xs)
        v = rng.uniform(22.0, 28.0, per_lane)
        for i in range(per_lane):
            boxes[:, j * per_lane + i] = box_track(xs[i] + v[i] * t, np.full(T + 1, lane_y))
    cands = []
    for dy in (-3.5, 0.0, 3.5):
        for a in (-3.0, -1.5, 0.0, 0.5, 1.0, 1.5):
            s = const_accel(25.0, a)
            s[:, 1:3] = lane_change(25.0, dy)[:, 1:3]
            cands.append(s)
    ref_xy, ref_yaw = straight_ref(x0=-50.0, length=200.0)
    return np.array(cands), make_inputs(boxes, ref=(ref_xy, ref_yaw), v_target=28.0)


# --------------------------------------------------------------------------------------------
# terms on analytic cases


def test_term_names_and_components_cover_every_term() -> None:
    assert TERM_NAMES == tuple(t.name.lower() for t in RewardTerm)
    assert set(TERM_COMPONENT) == set(RewardTerm)
    assert set(TERM_COMPONENT.values()) == set(RewardComponent)


def test_straight_at_target_speed_has_zero_comfort_and_efficiency_cost() -> None:
    inputs = make_inputs(v_target=20.0)
    terms = reward_terms(const_speed(20.0)[None], inputs, CFG)[0]
    for term in RewardTerm:
        comp = TERM_COMPONENT[term]
        if comp in (RewardComponent.COMFORT, RewardComponent.EFFICIENCY):
            assert terms[term] == pytest.approx(0.0, abs=1e-12), term.name
    # and the rest of a free straight road costs nothing but energy
    for term in (RewardTerm.COLLISION, RewardTerm.AGENT_CLEARANCE, RewardTerm.EDGE_CLEARANCE):
        assert terms[term] == 0.0
    assert terms[RewardTerm.HEADING] == pytest.approx(0.0, abs=1e-12)
    assert terms[RewardTerm.OVERSPEED] == 0.0
    assert terms[RewardTerm.ENERGY_SPEED] == pytest.approx(20.0)
    assert terms[RewardTerm.ENERGY_ACCEL] == pytest.approx(0.0, abs=1e-12)


def test_speed_error_progress_and_overspeed_values() -> None:
    inputs = make_inputs(v_target=20.0, speed_limit=15.0)
    terms = reward_terms(np.stack([const_speed(10.0), const_speed(25.0)]), inputs, CFG)
    assert terms[:, RewardTerm.SPEED_ERROR] == pytest.approx([10.0, 5.0])
    # half the wanted distance -> shortfall 0.5; faster than wanted -> no shortfall
    assert terms[:, RewardTerm.PROGRESS] == pytest.approx([0.5, 0.0])
    assert terms[:, RewardTerm.OVERSPEED] == pytest.approx([0.0, 10.0])


def test_heading_deviation_is_sum_of_one_minus_cos() -> None:
    delta = 0.2
    terms = reward_terms(const_speed(10.0, yaw=delta)[None], make_inputs(), CFG)[0]
    assert terms[RewardTerm.HEADING] == pytest.approx(T * (1.0 - math.cos(delta)))


def test_longitudinal_acceleration_against_accel_and_decel_limits() -> None:
    cfg = RewardConfig()
    terms = reward_terms(
        np.stack([const_accel(10.0, cfg.lon_accel_limit), const_accel(20.0, -cfg.lon_decel_limit)]),
        make_inputs(),
        cfg,
    )
    # exactly at each limit: normalised squared acceleration 1 on every step
    assert terms[:, RewardTerm.LON_ACCEL] == pytest.approx([1.0, 1.0])
    assert terms[:, RewardTerm.ENERGY_ACCEL] == pytest.approx(
        [cfg.lon_accel_limit, cfg.lon_decel_limit]
    )


def test_curve_at_constant_offset_is_centrifugal_not_lateral() -> None:
    radius, v = 100.0, 15.0
    phi = np.linspace(-0.3, 2.0, 400)  # reference arc, 0.58 m spacing
    ref_xy = radius * np.stack([np.sin(phi), 1.0 - np.cos(phi)], -1)
    ref = (ref_xy, phi.copy())
    t = np.arange(T + 1) * DT
    ang = v * t / radius
    s = np.stack([radius * np.sin(ang), radius * (1 - np.cos(ang)), ang, np.full_like(t, v)], -1)
    terms = reward_terms(s[None], make_inputs(ref=ref, v_target=v), CFG)[0]
    expect = (v * v / radius / CFG.cent_accel_limit) ** 2
    assert terms[RewardTerm.CENTRIFUGAL] == pytest.approx(expect, rel=1e-3)
    # following the route at a constant offset: (almost) no acceleration across it
    assert terms[RewardTerm.LAT_ACCEL] < 0.02 * expect
    assert terms[RewardTerm.HEADING] < 1e-6
    assert terms[RewardTerm.PROGRESS] == pytest.approx(0.0, abs=1e-3)


def test_lane_change_costs_lateral_comfort() -> None:
    terms = reward_terms(
        np.stack([const_speed(20.0), lane_change(20.0, 3.5)]), make_inputs(v_target=20.0), CFG
    )
    assert terms[0, RewardTerm.LAT_ACCEL] == 0.0
    assert terms[1, RewardTerm.LAT_ACCEL] > 0.01
    assert terms[1, RewardTerm.CENTRIFUGAL] > 0.0


def test_edge_clearance_grows_towards_and_past_the_road_edge() -> None:
    half_road = 3.0
    ys = [0.0, 1.8, 2.5, 4.0]  # ego half width 0.9: clearances 2.1, 0.3, -0.4, -1.9
    states = np.stack([const_speed(10.0, y=y) for y in ys])
    terms = reward_terms(states, make_inputs(half_road=half_road), CFG)
    got = terms[:, RewardTerm.EDGE_CLEARANCE]
    m = CFG.margin_edge
    assert got == pytest.approx([0.0, 0.0, m + 0.4, m + 1.9])
    # no edges (infinite offsets): no cost anywhere
    no_edges = make_inputs(half_road=math.inf)
    assert np.all(reward_terms(states, no_edges, CFG)[:, RewardTerm.EDGE_CLEARANCE] == 0.0)
    # a heading error widens the footprint across the road: 0.5 (L sin e + W cos e)
    e = 0.3
    tilted = const_speed(10.0, y=1.8, yaw=e)[None]
    half = 0.5 * (EGO_L * math.sin(e) + EGO_W * math.cos(e))
    want = max(m - (half_road - 1.8 - half), 0.0)
    got_t = reward_terms(tilted, make_inputs(half_road=half_road), CFG)[0]
    assert got_t[RewardTerm.EDGE_CLEARANCE] == pytest.approx(want)


def test_collision_gives_the_largest_safety_cost() -> None:
    # a stopped car 40 m ahead in the ego lane of a wide road
    t1 = T + 1
    agent = box_track(np.full(t1, 40.0), np.zeros(t1))[:, None, :]
    inputs = make_inputs(agent, v_target=20.0, half_road=10.0)
    states = np.stack(
        [
            const_speed(20.0),  # runs into it
            const_speed(20.0, y=2.8),  # passes with 1.0 m lateral gap
            const_speed(20.0, y=3.5),  # passes with 1.7 m gap
            const_speed(20.0, y=7.0),  # far
            const_accel(20.0, -7.0),  # brakes to a stop 7 m before it
        ]
    )
    terms = reward_terms(states, inputs, CFG)
    safety = component_costs(terms, CFG)[:, RewardComponent.SAFETY]
    assert np.argmax(safety) == 0
    assert safety[0] > 10.0 * max(safety[1:])
    assert terms[0, RewardTerm.COLLISION] > 1.0  # d_coll < 0
    assert np.all(terms[1:, RewardTerm.COLLISION] < 1.0)
    # closer passes cost more
    assert safety[1] > safety[2] > safety[3]
    assert terms[3, RewardTerm.COLLISION] < 1e-4  # exp(-5.2 m / 0.5 m)


def test_vulnerable_agents_get_the_extra_margin() -> None:
    t1 = T + 1
    agent = box_track(np.full(t1, 30.0), np.full(t1, 3.3), length=0.6)[:, None, :]
    states = const_speed(15.0)[None]  # passes with 3.3 - 0.9 - 0.9 = 1.5 m lateral gap
    plain = reward_terms(states, make_inputs(agent), CFG)[0]
    vul = reward_terms(states, make_inputs(agent, vulnerable=np.array([True])), CFG)[0]
    assert plain[RewardTerm.AGENT_CLEARANCE] == 0.0  # 1.5 m > margin 1 m
    assert vul[RewardTerm.AGENT_CLEARANCE] > 0.0  # 1.5 m < 1 m + 1 m
    assert vul[RewardTerm.COLLISION] > plain[RewardTerm.COLLISION]


def test_invalid_agents_are_ignored() -> None:
    t1 = T + 1
    agent = box_track(np.full(t1, 30.0), np.zeros(t1))[:, None, :]
    states = const_speed(20.0)[None]
    terms = reward_terms(states, make_inputs(agent, valid=np.zeros((t1, 1), dtype=bool)), CFG)
    assert terms[0, RewardTerm.COLLISION] == 0.0
    assert terms[0, RewardTerm.AGENT_CLEARANCE] == 0.0


def test_economy_grows_with_speed_and_acceleration_as_configured() -> None:
    inputs = make_inputs()
    speeds = np.stack([const_speed(v) for v in (5.0, 10.0, 20.0, 30.0)])
    accels = np.stack([const_accel(10.0, a) for a in (0.0, 0.5, 1.0, 2.0)])
    for states in (speeds, accels):
        econ = component_costs(reward_terms(states, inputs, CFG), CFG)[:, RewardComponent.ECONOMY]
        assert np.all(np.diff(econ) > 0.0)
    # exact per-step energy model k * x + c
    cfg = dataclasses.replace(CFG, k_v=0.3, c_v=2.0, k_a=0.7, c_a=1.5)
    econ = component_costs(reward_terms(speeds, inputs, cfg), cfg)[:, RewardComponent.ECONOMY]
    assert econ == pytest.approx(0.3 * np.array([5.0, 10.0, 20.0, 30.0]) + 2.0 + 1.5)
    # with k_v = 0 speed no longer costs energy
    flat = dataclasses.replace(CFG, k_v=0.0)
    econ = component_costs(reward_terms(speeds, inputs, flat), flat)[:, RewardComponent.ECONOMY]
    assert np.ptp(econ) == pytest.approx(0.0, abs=1e-12)


def test_combine_is_minus_the_alpha_weighted_components() -> None:
    states, inputs = highway_scene()
    terms = reward_terms(states, inputs, CFG)
    comps = component_costs(terms, CFG)
    alpha = np.array([2.0, 1.0, 1.0, 1.0])  # the paper's
    assert combine(terms, CFG) == pytest.approx(-(comps @ alpha))
    assert combine(terms, CFG) == pytest.approx(-weighted_costs(terms, CFG).sum(axis=1))
    terms2, reward = score(states, inputs, CFG)
    assert np.array_equal(terms2, terms)
    assert np.array_equal(reward, combine(terms, CFG))
    # doubling alpha_safety doubles only the safety share
    cfg4 = dataclasses.replace(CFG, alpha_safety=4.0)
    assert combine(terms, cfg4) - combine(terms, CFG) == pytest.approx(
        -2.0 * comps[:, RewardComponent.SAFETY]
    )


def test_cut_in_scene_ranking_prefers_the_safe_candidate() -> None:
    # A slower car cuts in from the left lane into the ego lane 25 m ahead of the ego.
    t = np.arange(T + 1) * DT
    v_agent = 15.0
    x = 25.0 + v_agent * t
    y = 3.5 * np.clip(1.0 - t / 1.5, 0.0, 1.0)  # reaches the ego lane after 1.5 s
    yaw = np.zeros_like(t)
    agent = np.stack([x, y, yaw, np.full_like(t, 4.5), np.full_like(t, 1.8)], -1)[:, None]
    inputs = make_inputs(agent, v_target=25.0)
    cands = {
        "keep_speed": const_speed(25.0),
        "accelerate": const_accel(25.0, 1.5),
        "mild_brake": const_accel(25.0, -1.0),
        "brake": const_accel(25.0, -3.5),
        "change_left": lane_change(25.0, 3.5),  # into the lane the agent leaves
    }
    states = np.stack(list(cands.values()))
    terms, reward = score(states, inputs, CFG)
    names = list(cands)
    best = names[int(top_k(reward, 1)[0])]
    assert best == "brake", dict(zip(names, np.round(reward, 2), strict=True))
    # the colliding ones are ranked last
    coll = terms[:, RewardTerm.COLLISION] >= 1.0
    assert set(np.array(names)[coll]) >= {"keep_speed", "accelerate"}
    assert np.all(reward[coll][:, None] < reward[~coll][None, :])


@pytest.mark.parametrize("seed", range(6))
def test_agent_terms_match_brute_force_signed_distance(seed: int) -> None:
    # random rotated boxes around random candidates, some vulnerable, some invalid
    states, inputs, _ = _random_scene(seed)
    k = states.shape[0]
    boxes, valid, vul = inputs.agent_boxes, inputs.agent_valid, inputs.agent_vulnerable
    got = reward_terms(states, inputs, CFG)
    ego = np.concatenate(
        [states[:, 1:, :3], np.full((k, T, 1), EGO_L), np.full((k, T, 1), EGO_W)], axis=-1
    )
    d = signed_distance(ego, boxes[1:], valid[1:]) - CFG.margin_vulnerable * vul
    d_t = d.min(axis=-1)
    coll = np.exp(-d_t.min(axis=1) / CFG.sigma_coll)
    clear = np.maximum(CFG.margin_agent - d_t, 0.0).mean(axis=1)
    # only pairs beyond the 5 m cutoff are left out: exp(-5 / 0.5) at most
    assert got[:, RewardTerm.COLLISION] == pytest.approx(coll, rel=1e-9, abs=5e-5)
    assert got[:, RewardTerm.AGENT_CLEARANCE] == pytest.approx(clear, rel=1e-9, abs=1e-12)
    assert np.any(coll > 0.05)  # the scenes do have near pairs


# --------------------------------------------------------------------------------------------
# properties


finite_states = arrays(
    np.float64,
    (3, 11, 4),
    elements=st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False),
)


@settings(max_examples=60, deadline=None)
@given(states=finite_states, seed=st.integers(0, 2**16))
def test_terms_are_finite_and_non_negative(states: np.ndarray, seed: int) -> None:
    rng = np.random.default_rng(seed)
    m = 3
    boxes = np.zeros((11, m, 5))
    boxes[..., :2] = rng.uniform(-40.0, 40.0, (11, m, 2))
    boxes[..., 2] = rng.uniform(-math.pi, math.pi, (11, m))
    boxes[..., 3:] = rng.uniform(0.5, 6.0, (11, m, 2))
    valid = rng.random((11, m)) < 0.8
    inputs = make_inputs(boxes, valid=valid, horizon=10, v_target=float(rng.uniform(0, 30)))
    terms = reward_terms(states, inputs, CFG)
    assert terms.shape == (3, len(RewardTerm))
    assert np.all(np.isfinite(terms))
    assert np.all(terms >= 0.0)
    reward = combine(terms, CFG)
    assert np.all(np.isfinite(reward)) and np.all(reward <= 0.0)
    cov = np.broadcast_to(np.eye(2) * rng.uniform(0.0, 2.0), (11, m, 2, 2))
    b = reward_uncertainty(states, inputs, cov, CFG, np.random.default_rng(seed))
    assert b.shape == (3,) and np.all(np.isfinite(b)) and np.all(b >= 0.0)


# --------------------------------------------------------------------------------------------
# validation


def test_bad_inputs_raise_naming_the_field() -> None:
    with pytest.raises(ValidationError, match="agent_valid"):
        RewardInputs(
            EGO_L, EGO_W, np.zeros((T + 1, 2, 5)) + 1.0, np.ones((T, 2), dtype=bool),
            *straight_ref(), np.full(151, 3.0), np.full(151, -3.0), np.full(T + 1, 30.0),
            20.0, DT,
        )  # fmt: skip
    with pytest.raises(ValidationError, match="right_offset"):
        make_inputs(half_road=-1.0)
    with pytest.raises(ValidationError, match="states"):
        reward_terms(const_speed(10.0, horizon=T - 1)[None], make_inputs(), CFG)
    with pytest.raises(ValueError, match="uncertainty_method"):
        RewardConfig(uncertainty_method="bootstrap")


# --------------------------------------------------------------------------------------------
# top-K and the distribution check


def test_top_k_orders_best_first_and_puts_rejected_last() -> None:
    s = np.array([-3.0, -1.0, -np.inf, -1.0, -2.0])
    assert list(top_k(s, 3)) == [1, 3, 4]
    assert list(top_k(s, 10)) == [1, 3, 4, 0, 2]
    with pytest.raises(ValueError, match="NaN"):
        top_k(np.array([0.0, np.nan]), 1)


def test_distribution_stats_values() -> None:
    s = np.array([-1.0, -3.0, -2.0, -np.inf, -10.0])
    feas = np.array([True, True, True, True, False])
    coll = np.array([False, True, False, False, False])
    d = distribution_stats(s, feas, coll, temperature=1.0)
    assert d.best == -1.0
    assert d.margin_top2 == 1.0
    assert d.spread == 2.0  # over the admissible -1, -2, -3
    assert d.share_infeasible == pytest.approx(0.2)
    assert d.share_colliding == pytest.approx(0.2)
    p = np.exp([0.0, -1.0, -2.0])
    p /= p.sum()
    assert d.entropy == pytest.approx(-np.sum(p * np.log(p)) / math.log(3))


def test_distribution_entropy_flat_vs_peaked_and_degenerate() -> None:
    k = 18
    yes, no = np.ones(k, dtype=bool), np.zeros(k, dtype=bool)
    flat = distribution_stats(np.full(k, -5.0), yes, no, 1.0)
    assert flat.entropy == pytest.approx(1.0) and flat.spread == 0.0 and flat.margin_top2 == 0.0
    peaked = distribution_stats(np.r_[0.0, np.full(k - 1, -100.0)], yes, no, 1.0)
    assert peaked.entropy < 1e-6
    # a higher temperature flattens the same scores
    s = np.linspace(-5.0, 0.0, k)
    assert (
        distribution_stats(s, yes, no, 10.0).entropy > distribution_stats(s, yes, no, 0.5).entropy
    )
    none = distribution_stats(np.full(k, -1.0), no, no, 1.0)
    assert none.best == -math.inf and none.share_infeasible == 1.0
    one = distribution_stats(np.r_[-1.0, np.full(k - 1, -np.inf)], yes, no, 1.0)
    assert one.best == -1.0 and one.margin_top2 == math.inf and one.entropy == 0.0


# --------------------------------------------------------------------------------------------
# uncertainty


def _cut_in_inputs() -> tuple[np.ndarray, RewardInputs]:
    """An agent passing 1.5 m beside the ego lane: distances matter, nothing collides."""
    t = np.arange(T + 1) * DT
    agent = box_track(3.0 + 20.0 * t, np.full(T + 1, 3.2))[:, None]
    states = np.stack([const_speed(20.0), const_speed(20.0, y=-1.0), const_speed(20.0, y=-6.0)])
    return states, make_inputs(agent, v_target=20.0)


@pytest.mark.parametrize("method", ["sampled", "analytic"])
def test_uncertainty_is_zero_without_covariance_and_grows_with_it(method: str) -> None:
    states, inputs = _cut_in_inputs()
    cfg = dataclasses.replace(CFG, uncertainty_method=method, uncertainty_samples=32)
    eye = np.broadcast_to(np.eye(2), (T + 1, 1, 2, 2))
    b0 = reward_uncertainty(states, inputs, 0.0 * eye, cfg, np.random.default_rng(0))
    assert np.all(b0 == 0.0)
    bs = [
        reward_uncertainty(states, inputs, s**2 * eye, cfg, np.random.default_rng(0))
        for s in (0.05, 0.2, 0.5)
    ]
    for small, big in zip(bs, bs[1:], strict=False):
        assert np.all(big[:2] > small[:2])
    # the candidate 7.4 m from the agent stays (nearly) certain
    assert bs[-1][2] < 0.01 * bs[-1][0]


def test_sampled_and_analytic_agree_in_the_linear_regime() -> None:
    states, inputs = _cut_in_inputs()
    cov = np.broadcast_to(0.03**2 * np.eye(2), (T + 1, 1, 2, 2))
    cfg = dataclasses.replace(CFG, uncertainty_samples=400)
    sampled = reward_uncertainty(states, inputs, cov, cfg, np.random.default_rng(0))
    cfg_a = dataclasses.replace(cfg, uncertainty_method="analytic")
    analytic = reward_uncertainty(states, inputs, cov, cfg_a, np.random.default_rng(0))
    assert sampled[:2] == pytest.approx(analytic[:2], rel=0.25)


def test_uncertainty_is_reproducible_with_the_cycle_seed() -> None:
    states, inputs = highway_scene()
    cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))
    a = reward_uncertainty(states, inputs, cov, CFG, np.random.default_rng(7))
    b = reward_uncertainty(states, inputs, cov, CFG, np.random.default_rng(7))
    assert np.array_equal(a, b)


def test_uncertainty_of_a_candidate_does_not_depend_on_the_batch() -> None:
    # so the planner may sample only its top few candidates
    states, inputs = highway_scene()
    cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))
    full = reward_uncertainty(states, inputs, cov, CFG, np.random.default_rng(3))
    pick = np.array([4, 9, 16])
    sub = reward_uncertainty(states[pick], inputs, cov, CFG, np.random.default_rng(3))
    assert np.allclose(sub, full[pick], rtol=1e-12, atol=1e-12)
    assert np.all(full > 0.0)


def test_uncertainty_without_agents_is_zero() -> None:
    inputs = make_inputs()
    b = reward_uncertainty(
        const_speed(10.0)[None], inputs, np.zeros((T + 1, 0, 2, 2)), CFG, np.random.default_rng(0)
    )
    assert np.array_equal(b, [0.0])


def test_laplace_scale_and_nll_match_scipy() -> None:
    rng = np.random.default_rng(0)
    x = sps.laplace.rvs(loc=1.0, scale=2.0, size=501, random_state=rng)
    loc, scale = sps.laplace.fit(x)
    assert laplace_scale(x) == pytest.approx(scale, rel=1e-9)
    r = rng.normal(size=20)
    b = rng.uniform(0.1, 3.0, size=20)
    assert laplace_nll(r, b) == pytest.approx(-sps.laplace.logpdf(r, scale=b))
    # the NLL of a residual is smallest at b = |residual|
    grid = np.linspace(0.05, 3.0, 600)
    assert grid[np.argmin(laplace_nll(0.7, grid))] == pytest.approx(0.7, abs=0.01)
    assert np.isfinite(laplace_nll(1.0, 0.0))


# --------------------------------------------------------------------------------------------
# a straightforward reference: the reward as it was before the per-cycle time was cut (dense
# all-pairs bounding-circle test, per-pair box distances from the reference collision code,
# per-quantity lookups in the projection, einsum sampling); the fast code must give the same


def reference_project(xy: np.ndarray, inputs: RewardInputs) -> dict[str, np.ndarray]:
    shape = xy.shape[:-1]
    r = inputs.ref_local
    q = xy.reshape(-1, 2) - inputs.ref_xy[0]
    v = np.argmin(q @ (-2.0 * r.T) + inputs.ref_sq, axis=1)
    last = inputs.seg_len.shape[0] - 1
    ahead = np.minimum(v, last)
    rel_v = q - r[v]
    seg_a = inputs.seg_vec[ahead]
    fwd = rel_v[:, 0] * seg_a[:, 0] + rel_v[:, 1] * seg_a[:, 1] >= 0.0
    idx = np.where(fwd & (v <= last), ahead, np.maximum(v - 1, 0))
    seg_i, len_i = inputs.seg_vec[idx], inputs.seg_len[idx]
    rel_i = q - r[idx]
    u_i = (rel_i[:, 0] * seg_i[:, 0] + rel_i[:, 1] * seg_i[:, 1]) / (len_i * len_i)
    extrapolate = ((idx == 0) & (u_i < 0.0)) | ((idx == last) & (u_i > 1.0))
    u_i = np.where(extrapolate, u_i, np.clip(u_i, 0.0, 1.0))
    w = np.clip(u_i, 0.0, 1.0)
    y0, y1 = inputs.ref_yaw[idx], inputs.ref_yaw[idx + 1]

    def interp(a: np.ndarray) -> np.ndarray:
        a0, a1 = a[idx], a[idx + 1]
        if np.all(np.isfinite(a)):
            return a0 + w * (a1 - a0)
        both = np.isfinite(a0) & np.isfinite(a1)
        step = np.where(both, a1, 0.0) - np.where(both, a0, 0.0)
        return np.where(both, a0 + w * step, np.where(w < 0.5, a0, a1))

    out = {
        "s": inputs.ref_s[idx] + u_i * len_i,
        "lat": (seg_i[:, 0] * rel_i[:, 1] - seg_i[:, 1] * rel_i[:, 0]) / len_i,
        "ref_yaw": y0 + w * wrap_angle(y1 - y0),
        "left": interp(inputs.left_offset),
        "right": interp(inputs.right_offset),
    }
    return {k: a.reshape(shape) for k, a in out.items()}


def reference_ego_boxes(states: np.ndarray) -> np.ndarray:
    k, t1 = states.shape[:2]
    size = np.broadcast_to([EGO_L, EGO_W], (k, t1 - 1, 2))
    return np.concatenate([states[:, 1:, :3], size], axis=-1)


def reference_agent_distances(
    ego: np.ndarray, agents: np.ndarray, valid: np.ndarray, cutoff: float
) -> np.ndarray:
    """``(K, T, M)``: exact where the bounding circles come within ``cutoff``, else inf."""
    dx = agents[None, :, :, 0] - ego[:, :, None, 0]
    dy = agents[None, :, :, 1] - ego[:, :, None, 1]
    r_ego = 0.5 * float(np.hypot(ego[0, 0, 3], ego[0, 0, 4]))
    r_ag = 0.5 * np.hypot(agents[..., 3], agents[..., 4])
    reach_sq = np.where(valid, (r_ego + r_ag + cutoff) ** 2, -1.0)
    ki, ti, mi = np.nonzero(dx * dx + dy * dy < reach_sq)
    d = np.full(dx.shape, np.inf)
    if ki.size:
        one = np.ones((ki.size, 1), dtype=bool)
        d[ki, ti, mi] = reference_signed_distance(ego[ki, ti][None], agents[ti, mi][:, None], one)[
            0, :, 0
        ]
    return d


def reference_agent_terms(
    d: np.ndarray, inputs: RewardInputs, cfg: RewardConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d_eff = d - cfg.margin_vulnerable * inputs.vulnerable
    d_t = np.min(d_eff, axis=-1, initial=np.inf)
    coll = np.exp(np.minimum(-np.min(d_t, axis=1) / cfg.sigma_coll, 50.0))
    clear = np.mean(np.maximum(cfg.margin_agent - d_t, 0.0), axis=1)
    return coll, clear, d_eff


def reference_reward_terms(
    states: np.ndarray, inputs: RewardInputs, cfg: RewardConfig
) -> np.ndarray:
    k, t1 = states.shape[:2]
    t, dt = t1 - 1, inputs.dt
    out = np.empty((k, len(RewardTerm)))
    yaw, v = states[..., 2], states[..., 3]
    fr = reference_project(states[..., :2], inputs)
    d = reference_agent_distances(
        reference_ego_boxes(states),
        inputs.agent_boxes[1:],
        inputs.agent_valid[1:],
        cfg.distance_cutoff,
    )
    out[:, RewardTerm.COLLISION], out[:, RewardTerm.AGENT_CLEARANCE], _ = reference_agent_terms(
        d, inputs, cfg
    )
    head_err = yaw[:, 1:] - fr["ref_yaw"][:, 1:]
    half_lat = 0.5 * (EGO_L * np.abs(np.sin(head_err)) + EGO_W * np.abs(np.cos(head_err)))
    lat = fr["lat"][:, 1:]
    clear_left = fr["left"][:, 1:] - (lat + half_lat)
    clear_right = (lat - half_lat) - fr["right"][:, 1:]
    out[:, RewardTerm.EDGE_CLEARANCE] = np.mean(
        np.maximum(cfg.margin_edge - clear_left, 0.0)
        + np.maximum(cfg.margin_edge - clear_right, 0.0),
        axis=1,
    )
    out[:, RewardTerm.HEADING] = np.sum(1.0 - np.cos(head_err), axis=1)
    out[:, RewardTerm.OVERSPEED] = np.mean(np.maximum(v[:, 1:] - inputs.speed_limit[1:], 0.0), 1)
    accel = np.diff(v, axis=1) / dt
    lon_lim = np.where(accel >= 0.0, cfg.lon_accel_limit, cfg.lon_decel_limit)
    out[:, RewardTerm.LON_ACCEL] = np.mean((accel / lon_lim) ** 2, axis=1)
    lat_acc = np.diff(fr["lat"], n=2, axis=1) / (dt * dt)
    out[:, RewardTerm.LAT_ACCEL] = np.mean((lat_acc / cfg.lat_accel_limit) ** 2, axis=1)
    v_mid = 0.5 * (np.abs(v[:, 1:]) + np.abs(v[:, :-1]))
    cent = v_mid * wrap_angle(np.diff(yaw, axis=1)) / dt
    out[:, RewardTerm.CENTRIFUGAL] = np.mean((cent / cfg.cent_accel_limit) ** 2, axis=1)
    out[:, RewardTerm.SPEED_ERROR] = np.mean(np.abs(v[:, 1:] - inputs.v_target), axis=1)
    wanted = inputs.v_target * t * dt
    progress = fr["s"][:, -1] - fr["s"][:, 0]
    out[:, RewardTerm.PROGRESS] = np.maximum(1.0 - progress / wanted, 0.0) if wanted > 0 else 0.0
    out[:, RewardTerm.ENERGY_SPEED] = np.mean(np.abs(v[:, 1:]), axis=1)
    out[:, RewardTerm.ENERGY_ACCEL] = np.mean(np.abs(accel), axis=1)
    return out


def reference_component_costs(terms: np.ndarray, cfg: RewardConfig) -> np.ndarray:
    alpha = [cfg.alpha_safety, cfg.alpha_comfort, cfg.alpha_efficiency, cfg.alpha_economic]
    wc = weighted_costs(terms, cfg)
    out = np.zeros((*wc.shape[:-1], len(RewardComponent)))
    for term in RewardTerm:
        a = alpha[TERM_COMPONENT[term]]
        out[..., TERM_COMPONENT[term]] += wc[..., term] / a if a > 0.0 else 0.0
    return out


def reference_uncertainty(
    states: np.ndarray,
    inputs: RewardInputs,
    cov: np.ndarray,
    cfg: RewardConfig,
    rng: np.random.Generator,
) -> np.ndarray:
    k, m, t = states.shape[0], inputs.n_agents, inputs.horizon
    c = np.where(inputs.agent_valid[..., None, None], cov, 0.0)
    a, b, d = c[..., 0, 0], 0.5 * (c[..., 0, 1] + c[..., 1, 0]), c[..., 1, 1]
    if m == 0:
        return np.zeros(k)
    ego = reference_ego_boxes(states)
    w_coll = cfg.w_coll * cfg.alpha_safety
    w_clear = cfg.w_dist * cfg.alpha_safety
    if cfg.uncertainty_method == "analytic":
        dist = reference_agent_distances(
            ego, inputs.agent_boxes[1:], inputs.agent_valid[1:], cfg.distance_cutoff
        )
        _, _, d_eff = reference_agent_terms(dist, inputs, cfg)
        lam = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)
        sig = np.where(inputs.agent_valid, np.sqrt(np.maximum(lam, 0.0)), 0.0)[1:]
        m_t = np.argmin(d_eff, axis=-1)
        d_t = np.take_along_axis(d_eff, m_t[..., None], axis=-1)[..., 0]
        sig_t = sig[np.arange(t)[None, :], m_t]
        t_star = np.argmin(d_t, axis=1)
        d_star, sig_star = d_t[np.arange(k), t_star], sig_t[np.arange(k), t_star]
        finite = np.isfinite(d_star)
        slope = np.where(
            finite,
            w_coll
            * np.exp(np.minimum(-np.where(finite, d_star, 0.0) / cfg.sigma_coll, 50.0))
            / cfg.sigma_coll,
            0.0,
        )
        active = np.isfinite(d_t) & (d_t < cfg.margin_agent)
        sigma_r = slope * sig_star + w_clear / t * np.sum(np.where(active, sig_t, 0.0), axis=1)
        return math.sqrt(2.0 / math.pi) * sigma_r
    # sampled: the symmetric square root, every agent shifted in every sample
    sq = np.sqrt(np.maximum(a * d - b * b, 0.0))
    tr = np.sqrt(np.maximum(a + d + 2.0 * sq, 0.0))
    inv = np.where(tr > 0.0, 1.0 / np.where(tr > 0.0, tr, 1.0), 0.0)
    root = np.empty(c.shape)
    root[..., 0, 0], root[..., 1, 1] = (a + sq) * inv, (d + sq) * inv
    root[..., 0, 1] = root[..., 1, 0] = b * inv
    n_s = cfg.uncertainty_samples
    eps = rng.standard_normal((n_s, m, 2))
    boxes = np.broadcast_to(inputs.agent_boxes[1:, None], (t, n_s, m, 5)).copy()
    boxes[..., :2] += np.einsum("tmij,smj->tsmi", root[1:], eps)
    valid = np.broadcast_to(inputs.agent_valid[1:, None], (t, n_s, m))
    dist = reference_agent_distances(
        ego, boxes.reshape(t, n_s * m, 5), valid.reshape(t, n_s * m), cfg.distance_cutoff
    ).reshape(k, t, n_s, m)
    coll, clear, _ = reference_agent_terms(dist, inputs, cfg)
    return laplace_scale(-(w_coll * coll + w_clear * clear), axis=-1)


def _random_scene(
    seed: int, k: int = 7, m: int = 12, spread: float = 8.0
) -> tuple[np.ndarray, RewardInputs, np.ndarray]:
    """Random rotated boxes around random candidates; some vulnerable, some invalid; random
    non-isotropic covariances (NaN where an agent is invalid, which must be ignored)."""
    rng = np.random.default_rng(seed)
    states = np.zeros((k, T + 1, 4))
    states[..., 0] = np.linspace(0.0, 30.0, T + 1) + rng.uniform(-2.0, 2.0, (k, 1))
    states[..., 1] = rng.uniform(-3.0, 3.0, (k, 1)) + rng.normal(0.0, 0.2, (k, T + 1))
    states[..., 2] = rng.uniform(-0.5, 0.5, (k, T + 1))
    states[..., 3] = 10.0
    boxes = np.zeros((T + 1, m, 5))
    boxes[..., 0] = rng.uniform(-5.0, 40.0, m) + np.linspace(0.0, 10.0, T + 1)[:, None]
    boxes[..., 1] = rng.uniform(-spread, spread, m)
    boxes[..., 2] = rng.uniform(-math.pi, math.pi, m)
    boxes[..., 3] = rng.uniform(0.5, 6.0, m)
    boxes[..., 4] = rng.uniform(0.5, 2.5, m)
    valid = rng.random((T + 1, m)) < 0.9
    vul = rng.random(m) < 0.3
    inputs = make_inputs(boxes, valid=valid, vulnerable=vul, half_road=20.0)
    f = rng.normal(0.0, 0.6, (T + 1, m, 2, 2))
    cov = f @ np.swapaxes(f, -1, -2)
    cov[~valid] = np.nan
    return states, inputs, cov


def _overlap_scene() -> tuple[np.ndarray, RewardInputs, np.ndarray]:
    """Agents driving through the candidates (penetration) and others near them."""
    states, inputs = highway_scene(seed=3)
    boxes = inputs.agent_boxes.copy()
    boxes[:, 0] = np.concatenate([states[2, :, :3], np.tile([4.0, 1.8], (T + 1, 1))], axis=1)
    boxes[:, 1, :2] = states[8, :, :2] + [1.0, 0.5]  # deep overlap with candidate 8
    boxes[:, 2, :2] = states[14, :, :2] + [0.0, 2.0]  # touching-close beside candidate 14
    moved = dataclasses.replace(inputs, agent_boxes=boxes)
    return states, moved, np.broadcast_to(0.3 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))


def _no_edges_scene() -> tuple[np.ndarray, RewardInputs, np.ndarray]:
    """Highway traffic on a reference without a left edge (inf offsets) part of the way."""
    states, inputs = highway_scene(seed=1)
    left = np.array(inputs.left_offset)
    left[20:60] = np.inf
    moved = dataclasses.replace(inputs, left_offset=left)
    return states, moved, np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))


def _near_cutoff_scene() -> tuple[np.ndarray, RewardInputs, np.ndarray]:
    """Agents at the edge of the distance cutoff, each alone near its candidates: one just
    inside it ahead of the candidates at y = 0 and 0.5 (a small but nonzero collision term),
    one 0.5 m beyond it ahead of the candidate at y = 40, which only some samples of its 1 m
    position std bring inside."""
    t = np.arange(T + 1) * DT
    states = np.stack([const_speed(10.0, y=y) for y in (0.0, 0.5, 40.0)])
    r = 0.5 * math.hypot(EGO_L, EGO_W)  # ego and agents have the same size
    reach = 2 * r + CFG.distance_cutoff  # centre distance below which a pair is computed
    inside = box_track(10.0 * t + reach - 0.1, np.zeros(T + 1))
    outside = box_track(10.0 * t + reach + 0.5, np.full(T + 1, 40.0))
    inputs = make_inputs(np.stack([inside, outside], axis=1), half_road=50.0, v_target=10.0)
    return states, inputs, np.broadcast_to(np.eye(2), (T + 1, 2, 2, 2))


def _reference_scenes() -> list[tuple[str, np.ndarray, RewardInputs, np.ndarray]]:
    scenes = []
    for seed in range(3):
        states, inputs = highway_scene(seed)
        cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))
        scenes.append((f"highway_{seed}", states, inputs, cov))
    for seed in range(4):
        scenes.append((f"random_{seed}", *_random_scene(seed, spread=(8.0, 3.0)[seed % 2])))
    scenes.append(("overlapping", *_overlap_scene()))
    scenes.append(("near_cutoff", *_near_cutoff_scene()))
    scenes.append(("no_left_edge", *_no_edges_scene()))
    states, _ = highway_scene(0)
    scenes.append(("no_agents", states, make_inputs(), np.zeros((T + 1, 0, 2, 2))))
    states, inputs, cov = _random_scene(5)
    none_valid = dataclasses.replace(inputs, agent_valid=np.zeros_like(inputs.agent_valid))
    scenes.append(("all_invalid", states, none_valid, np.zeros_like(cov)))
    return scenes


REFERENCE_SCENES = _reference_scenes()


def assert_same(got: np.ndarray, want: np.ndarray) -> None:
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "name, states, inputs, cov", REFERENCE_SCENES, ids=[s[0] for s in REFERENCE_SCENES]
)
def test_reward_matches_the_reference_implementation(
    name: str, states: np.ndarray, inputs: RewardInputs, cov: np.ndarray
) -> None:
    terms = reward_terms(states, inputs, CFG)
    assert_same(terms, reference_reward_terms(states, inputs, CFG))
    assert_same(component_costs(terms, CFG), reference_component_costs(terms, CFG))
    analytic = dataclasses.replace(CFG, uncertainty_method="analytic")
    for cfg in (analytic, CFG):
        k = states.shape[0]
        for pick in (np.arange(k), np.array([i for i in (2, 0, 5) if i < k])):
            got = reward_uncertainty(states[pick], inputs, cov, cfg, np.random.default_rng(4))
            want = reference_uncertainty(states[pick], inputs, cov, cfg, np.random.default_rng(4))
            assert_same(got, want)
    if name in ("highway_0", "highway_2", "overlapping"):
        assert np.any(terms[:, RewardTerm.AGENT_CLEARANCE] > 0.0)  # near pairs do matter
    if name == "overlapping":
        assert np.any(terms[:, RewardTerm.COLLISION] >= 1.0)
    if name == "near_cutoff":  # pairs at the cutoff count, however little
        coll = terms[:, RewardTerm.COLLISION]
        assert np.all((coll[:2] > 1e-9) & (coll[:2] < 1e-6)) and coll[2] == 0.0
        b = reward_uncertainty(states, inputs, cov, CFG, np.random.default_rng(4))
        assert b[2] > 1e-9  # some samples bring the agent beyond the cutoff inside it


def test_reused_distances_follow_the_states_and_the_inputs() -> None:
    # the analytic b reuses the distances of the last reward_terms call; changed candidates
    # (also in place) or other inputs must never get the old ones
    states, inputs = highway_scene(0)
    cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))
    analytic = dataclasses.replace(CFG, uncertainty_method="analytic")
    reward_terms(states, inputs, CFG)
    states[:, :, 1] += 1.7  # in place: same array object, other poses
    want = reference_uncertainty(states, inputs, cov, analytic, np.random.default_rng(0))
    assert_same(reward_uncertainty(states, inputs, cov, analytic, np.random.default_rng(0)), want)
    assert_same(reward_terms(states, inputs, CFG), reference_reward_terms(states, inputs, CFG))
    other = dataclasses.replace(inputs, agent_boxes=inputs.agent_boxes + [0.0, 1.0, 0.0, 0.0, 0.0])
    want = reference_uncertainty(states, other, cov, analytic, np.random.default_rng(0))
    assert_same(reward_uncertainty(states, other, cov, analytic, np.random.default_rng(0)), want)
    wider = dataclasses.replace(analytic, margin_vulnerable=2.0)
    with_vul = dataclasses.replace(other, agent_vulnerable=np.arange(other.n_agents) % 2 == 0)
    reward_terms(states, with_vul, CFG)
    want = reference_uncertainty(states, with_vul, cov, wider, np.random.default_rng(0))
    assert_same(reward_uncertainty(states, with_vul, cov, wider, np.random.default_rng(0)), want)


# --------------------------------------------------------------------------------------------
# timing (measured and printed, not asserted: shared CI machines vary)


def _median_ms(fn: Callable[[], object], n: int) -> tuple[float, float]:
    """Median wall time and median CPU time of this thread [ms] over n calls (after one)."""
    fn()
    wall, cpu = [], []
    for _ in range(n):
        w0, c0 = time.perf_counter(), time.thread_time()
        fn()
        cpu.append(time.thread_time() - c0)
        wall.append(time.perf_counter() - w0)
    return 1e3 * float(np.median(wall)), 1e3 * float(np.median(cpu))


def test_reward_timing_k18_t30_m30(capsys: pytest.CaptureFixture[str]) -> None:
    states, inputs = highway_scene()
    assert states.shape == (18, T + 1, 4) and inputs.n_agents == 30
    cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, 30, 2, 2))
    analytic = dataclasses.replace(CFG, uncertainty_method="analytic")
    top3 = states[top_k(score(states, inputs, CFG)[1], 3)]
    ego = np.concatenate(
        [states[:, 1:, :3], np.full((18, T, 1), EGO_L), np.full((18, T, 1), EGO_W)], axis=-1
    )
    # a new RewardInputs object every call, as every planner cycle has one: the analytic b
    # reuses the distances of reward_terms only for the same object
    pool = [inputs, dataclasses.replace(inputs)]
    count = iter(range(10**9))

    def fresh() -> RewardInputs:
        return pool[next(count) % 2]

    def cycle() -> None:  # what HybridPlanner._rank calls from reward.py
        inp = fresh()
        component_costs(reward_terms(states, inp, CFG), CFG)
        reward_uncertainty(states, inp, cov, analytic, np.random.default_rng(0))
        reward_uncertainty(top3, inp, cov, CFG, np.random.default_rng(1))

    rows = {
        "score (terms + combine), new inputs": _median_ms(lambda: score(states, fresh(), CFG), 100),
        "uncertainty analytic, K=18, after score": _median_ms(
            lambda: reward_uncertainty(states, inputs, cov, analytic, np.random.default_rng(0)), 50
        ),
        "uncertainty analytic, K=18, new inputs": _median_ms(
            lambda: reward_uncertainty(states, fresh(), cov, analytic, np.random.default_rng(0)), 50
        ),
        f"uncertainty sampled S={CFG.uncertainty_samples}, K=18": _median_ms(
            lambda: reward_uncertainty(states, inputs, cov, CFG, np.random.default_rng(0)), 20
        ),
        f"uncertainty sampled S={CFG.uncertainty_samples}, top 3": _median_ms(
            lambda: reward_uncertainty(top3, inputs, cov, CFG, np.random.default_rng(0)), 50
        ),
        "per cycle (terms, components, analytic, top 3)": _median_ms(cycle, 100),
        "(ref) signed_distance on all K*T*M pairs": _median_ms(
            lambda: signed_distance(ego, inputs.agent_boxes[1:], inputs.agent_valid[1:]), 10
        ),
    }
    with capsys.disabled():
        print("\nreward timing, K=18 T=30 M=30 (median wall ms / median CPU ms):")
        for name, (wall, cpu) in rows.items():
            print(f"  {name:48s} {wall:7.2f} / {cpu:7.2f}")
