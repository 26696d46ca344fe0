"""Input checks and edge cases of the reward and the switch (probe findings): what is rejected
with a clear error, and what is accepted and computed as documented."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

from hybrid_planner.reward import (
    CUTOFF_NEGLECTED_COLLISION,
    TERM_COMPONENT,
    DistributionStats,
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
    top_k,
    weighted_costs,
)
from hybrid_planner.switching import SwitchConfig, SwitchMemory, decide, trigger
from hybrid_planner.types import ValidationError
from solvers.collision import signed_distance, state_boxes
from tests.hybrid_planner.test_reward import (
    CFG,
    DT,
    EGO_L,
    EGO_W,
    T,
    const_speed,
    highway_scene,
    make_inputs,
    reference_reward_terms,
)

GOOD = DistributionStats(
    best=-1.0, margin_top2=1.0, spread=1.0, entropy=0.1, share_infeasible=0.0, share_colliding=0.0
)
LOW = dataclasses.replace(GOOD, best=-100.0)


def _ref_inputs(ref_xy: np.ndarray, ref_yaw: np.ndarray, half_road: float = 5.25) -> RewardInputs:
    p = ref_xy.shape[0]
    return RewardInputs(
        ego_length=EGO_L,
        ego_width=EGO_W,
        agent_boxes=np.zeros((T + 1, 0, 5)),
        agent_valid=np.zeros((T + 1, 0), dtype=bool),
        ref_xy=ref_xy,
        ref_yaw=ref_yaw,
        left_offset=np.full(p, half_road),
        right_offset=np.full(p, -half_road),
        speed_limit=np.full(T + 1, 30.0),
        v_target=10.0,
        dt=DT,
    )


# --------------------------------------------------------------------------------------------
# component costs: W applied, alpha not


def test_component_costs_keep_a_component_whose_alpha_is_zero() -> None:
    cfg = RewardConfig(alpha_comfort=0.0, alpha_economic=0.0, c_v=0.3)
    terms = np.zeros((1, len(RewardTerm)))
    terms[0, RewardTerm.LON_ACCEL] = 1.0
    terms[0, RewardTerm.ENERGY_SPEED] = 2.0
    comp = component_costs(terms, cfg)[0]
    assert comp[RewardComponent.COMFORT] == cfg.w_lon * 1.0
    assert comp[RewardComponent.ECONOMY] == pytest.approx(cfg.k_v * 2.0 + cfg.c_v, rel=1e-15)
    # the reward itself does not see them
    assert combine(terms, cfg)[0] == 0.0


def test_component_costs_with_nonzero_alphas_are_the_weighted_costs_over_alpha() -> None:
    rng = np.random.default_rng(0)
    terms = rng.uniform(0.0, 5.0, (50, len(RewardTerm)))
    cfg = RewardConfig(
        alpha_safety=2.0, alpha_comfort=0.7, alpha_efficiency=1.3, alpha_economic=3.1, c_a=0.2
    )
    alpha = np.array([2.0, 0.7, 1.3, 3.1])
    wc = weighted_costs(terms, cfg)
    want = np.zeros((50, 4))
    for term in RewardTerm:
        c = int(TERM_COMPONENT[term])
        want[:, c] += wc[:, term] / alpha[c]
    np.testing.assert_allclose(component_costs(terms, cfg), want, rtol=1e-15, atol=0.0)
    # the alphas recombine them into the reward
    np.testing.assert_allclose(
        -component_costs(terms, cfg) @ alpha, combine(terms, cfg), rtol=1e-14, atol=0.0
    )


def test_term_arrays_need_one_column_per_term() -> None:
    for fn in (combine, component_costs, weighted_costs):
        with pytest.raises(ValueError, match=rf"{fn.__name__}: terms must be \(\.\.\., 12\)"):
            fn(np.zeros((2, 3)), CFG)
    with pytest.raises(ValueError, match="terms must be"):
        combine(np.float64(1.0), CFG)  # type: ignore[arg-type]


_TERM_FNS = (combine, component_costs, weighted_costs)


@pytest.mark.parametrize("fn", _TERM_FNS, ids=lambda f: f.__name__)
@pytest.mark.parametrize(
    ("value", "what"),
    [(np.nan, "NaN"), (-0.5, r"negative \(-0\.5\)"), (-np.inf, r"negative \(-inf\)")],
)
def test_nan_or_negative_terms_are_rejected_naming_the_term_and_index(
    fn: Any, value: float, what: str
) -> None:
    """Raw terms are costs >= 0; a NaN or negative one was summed into F silently (a NaN F,
    or a negative cost raising a candidate's reward above 0)."""
    terms = np.ones((5, len(RewardTerm)))
    terms[3, RewardTerm.SPEED_ERROR] = value
    terms[4, RewardTerm.COLLISION] = value  # the first one (row-major) is named
    msg = rf"{fn.__name__}: raw term SPEED_ERROR of candidate 3 is {what} \(terms\[3, 8\]\)"
    with pytest.raises(ValueError, match=msg):
        fn(terms, CFG)
    # one candidate (no leading axis) and a batch of batches name their index likewise
    with pytest.raises(ValueError, match=rf"raw term SPEED_ERROR is {what} \(terms\[8\]\)"):
        fn(terms[3], CFG)
    with pytest.raises(ValueError, match=r"SPEED_ERROR of candidate \(1, 0\).*terms\[1, 0, 8\]"):
        fn(terms[1:].reshape(2, 2, -1), CFG)


@pytest.mark.parametrize("cfg", [CFG, RewardConfig(w_coll=0.0), RewardConfig(alpha_safety=0.0)])
def test_an_infinite_term_is_an_infinite_cost_whatever_its_weight(cfg: RewardConfig) -> None:
    """+inf is allowed (an infeasible candidate): F = -inf, which top_k and distribution_stats
    take as a rejected candidate; a zero weight made it 0 * inf = NaN."""
    terms = np.ones((3, len(RewardTerm)))
    terms[1, RewardTerm.COLLISION] = np.inf
    f = combine(terms, cfg)
    assert f[1] == -np.inf and np.isfinite(f[[0, 2]]).all()
    assert top_k(f, 3)[-1] == 1
    wc = weighted_costs(terms, cfg)
    assert wc[1, RewardTerm.COLLISION] == np.inf and np.isfinite(np.delete(wc, 1, axis=0)).all()
    comp = component_costs(terms, cfg)
    assert comp[1, RewardComponent.SAFETY] == np.inf
    assert np.isfinite(comp[[0, 2]]).all() and np.isfinite(np.delete(comp[1], 0)).all()


def test_the_terms_of_reward_terms_pass_the_check() -> None:
    """What the planner passes to combine: reward_terms' own output, finite and >= 0."""
    for seed in range(3):
        states, inputs = highway_scene(seed)
        terms = reward_terms(states, inputs, CFG)
        assert (terms >= 0.0).all() and np.isfinite(terms).all()
        assert np.isfinite(combine(terms, CFG)).all()


# --------------------------------------------------------------------------------------------
# distance cutoff against sigma_coll


def test_cutoff_too_short_for_sigma_coll_is_rejected_naming_both_fields() -> None:
    with pytest.raises(ValueError, match="distance_cutoff.*sigma_coll"):
        RewardConfig(sigma_coll=2.0)
    with pytest.raises(ValueError, match="distance_cutoff.*sigma_coll"):
        RewardConfig(sigma_coll=0.3, margin_vulnerable=1.0, distance_cutoff=3.5)
    # the defaults, a wider vulnerable margin and a longer cutoff for a larger sigma pass
    RewardConfig()
    RewardConfig(margin_vulnerable=2.0)
    RewardConfig(sigma_coll=2.0, distance_cutoff=20.0)


@pytest.mark.parametrize("vulnerable", [False, True])
@pytest.mark.parametrize("sigma_coll", [0.3, 0.4, 0.434])
def test_collision_term_neglected_beyond_the_cutoff_is_tiny(
    vulnerable: bool, sigma_coll: float
) -> None:
    """A small agent just beyond the cutoff, corner to corner with the standing ego (box
    distance = circle gap): its collision term is dropped, and what the documented
    ``exp(-d_eff / sigma_coll)`` would have been is below CUTOFF_NEGLECTED_COLLISION, for the
    defaults and up to the largest sigma_coll the default cutoff accepts (0.434 m)."""
    cfg = RewardConfig(sigma_coll=sigma_coll)
    st = np.zeros((1, T + 1, 4))
    size = 0.5
    r_pair = 0.5 * math.hypot(EGO_L, EGO_W) + 0.5 * math.hypot(size, size)
    ang = math.atan2(EGO_W, EGO_L)  # towards the ego's front-left corner
    dist = r_pair + cfg.distance_cutoff + 1e-3
    box = [dist * math.cos(ang), dist * math.sin(ang), ang + math.pi - 1.25 * math.pi, size, size]
    boxes = np.tile(box, (T + 1, 1))[:, None, :]
    inputs = make_inputs(boxes, vulnerable=np.array([vulnerable]), half_road=50.0, v_target=0.0)
    terms = reward_terms(st, inputs, cfg)
    assert terms[0, RewardTerm.COLLISION] == 0.0
    d = signed_distance(state_boxes(st[:, 1:], EGO_L, EGO_W), boxes[1:], inputs.agent_valid[1:])
    assert float(d.min()) == pytest.approx(cfg.distance_cutoff, abs=2e-3)
    d_eff = float(d.min()) - cfg.margin_vulnerable * vulnerable
    assert 0.0 < math.exp(-d_eff / cfg.sigma_coll) < CUTOFF_NEGLECTED_COLLISION


# --------------------------------------------------------------------------------------------
# projection on coarse references


def _coarse_corner() -> tuple[np.ndarray, np.ndarray]:
    return np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 100.0]]), np.array([0.0, 0.5, 0.5]) * np.pi


def test_projection_takes_the_closer_segment_at_a_sharp_vertex() -> None:
    # 1 m left of the first 100 m leg, nearest vertex the corner: the leg it is on, not the
    # second leg 40 m away
    t = np.arange(T + 1) * DT
    st = np.stack([55.0 + 10.0 * t, np.ones_like(t), np.zeros_like(t), np.full_like(t, 10.0)], -1)
    terms = reward_terms(st[None], _ref_inputs(*_coarse_corner()), CFG)[0]
    assert terms[RewardTerm.EDGE_CLEARANCE] == 0.0
    assert terms[RewardTerm.PROGRESS] == pytest.approx(0.0, abs=1e-12)
    assert terms[RewardTerm.LAT_ACCEL] == 0.0  # a constant 1 m offset, no jump


def test_projection_inside_a_fine_right_angle_kink_is_continuous() -> None:
    """1 m spacing with one 90 degree kink at (30, 0); a slow path 0.3 m inside the corner
    along the first leg. Once the kink is the nearest vertex the points were put on the
    second leg (0.3-0.5 m away): the offset jumped, and so did its second derivative."""
    leg = np.arange(0.0, 30.0)
    xy = np.concatenate([np.stack([leg, 0 * leg], -1), np.stack([0 * leg + 30.0, leg], -1)])
    yaw = np.where(np.arange(xy.shape[0]) < 31, 0.0, 0.5 * np.pi)
    inputs = _ref_inputs(xy, yaw)
    assert inputs.any_sharp and np.flatnonzero(inputs.sharp_vertex).tolist() == [30]
    x = 29.3 + 0.013 * np.arange(T + 1)  # up to 29.69: always closer to the first leg
    st = np.stack([x, np.full_like(x, 0.3), np.zeros_like(x), np.full_like(x, 0.13)], -1)
    terms = reward_terms(st[None], inputs, CFG)[0]
    assert terms[RewardTerm.LAT_ACCEL] == 0.0
    assert terms[RewardTerm.HEADING] == 0.0


def test_projection_on_a_finely_resampled_curve_is_unchanged() -> None:
    """On a lane resampled at 1 m (20 m radius) the segment is chosen as it always was (the
    reference implementation of tests/hybrid_planner/test_reward.py), also in the thin wedges
    on the inside of the bend where the other segment is a few mm closer."""
    radius = 20.0
    phi = np.arange(0.0, 2.5, 1.0 / radius)
    ref_xy = radius * np.stack([np.sin(phi), 1.0 - np.cos(phi)], -1)
    inputs = _ref_inputs(ref_xy, phi.copy())
    assert not inputs.any_sharp
    rng = np.random.default_rng(1)
    k = 40
    ang = rng.uniform(0.2, 1.6, (k, 1)) + np.linspace(0.0, 0.3, T + 1)
    off = rng.uniform(-2.0, 2.0, (k, 1))
    states = np.stack(
        [
            (radius - off) * np.sin(ang),
            radius - (radius - off) * np.cos(ang),
            ang,
            np.full_like(ang, 10.0),
        ],
        -1,
    )
    got = reward_terms(states, inputs, CFG)
    np.testing.assert_allclose(got, reference_reward_terms(states, inputs, CFG), rtol=1e-9)
    # some points lie in the wedges where the closer segment differs (else this proves nothing)
    assert sum(_closer_differs(xy, inputs) for xy in states[:, 1:, :2].reshape(-1, 2)) > 0


def _closer_differs(xy: np.ndarray, inputs: RewardInputs) -> bool:
    """Whether the closest of the two segments at the nearest vertex differs from the first
    choice (ahead of the vertex: the segment after it) by more than rounding."""
    r = inputs.ref_xy
    v = int(np.argmin(np.sum((r - xy) ** 2, axis=1)))
    if v == 0 or v == r.shape[0] - 1:
        return False

    def dist(i: int) -> float:
        a, b = r[i], r[i + 1]
        u = float(np.clip(np.dot(xy - a, b - a) / np.dot(b - a, b - a), 0.0, 1.0))
        return float(np.hypot(*(xy - a - u * (b - a))))

    first = v if np.dot(xy - r[v], r[v + 1] - r[v]) >= 0.0 else v - 1
    other = v - 1 if first == v else v
    return dist(other) < dist(first) - 1e-9


# --------------------------------------------------------------------------------------------
# road edges and invalid agents


def test_road_edges_with_the_wrong_infinity_are_rejected() -> None:
    ref_xy, ref_yaw = _coarse_corner()
    p = ref_xy.shape[0]
    base = _ref_inputs(ref_xy, ref_yaw)
    with pytest.raises(ValidationError, match=r"left_offset: -inf.*\+inf"):
        dataclasses.replace(base, left_offset=np.full(p, -np.inf), right_offset=np.full(p, -np.inf))
    with pytest.raises(ValidationError, match=r"right_offset: \+inf.*-inf"):
        dataclasses.replace(base, left_offset=np.full(p, np.inf), right_offset=np.full(p, np.inf))
    # "no edge" on both sides: +inf left, -inf right, no edge cost whatever the weights
    none = dataclasses.replace(
        base, left_offset=np.full(p, np.inf), right_offset=np.full(p, -np.inf)
    )
    st = const_speed(10.0, y=30.0)[None]
    terms = reward_terms(st, none, CFG)
    assert terms[0, RewardTerm.EDGE_CLEARANCE] == 0.0
    assert np.isfinite(combine(terms, RewardConfig(w_dist=0.0))).all()


@pytest.mark.parametrize("placeholder", [np.nan, 0.0, np.inf])
def test_invalid_agent_steps_may_hold_any_placeholder_box(placeholder: float) -> None:
    states, inputs = highway_scene(0)
    valid = np.array(inputs.agent_valid)
    valid[5:, 3] = False
    valid[:, 7] = False
    clean = dataclasses.replace(inputs, agent_valid=valid)
    boxes = np.array(inputs.agent_boxes)
    boxes[~valid] = placeholder
    odd = dataclasses.replace(inputs, agent_boxes=boxes, agent_valid=valid)
    assert np.all(np.isfinite(odd.agent_boxes)) and np.all(odd.agent_boxes[..., 3:] > 0.0)
    np.testing.assert_array_equal(odd.agent_boxes[valid], inputs.agent_boxes[valid])
    np.testing.assert_array_equal(reward_terms(states, odd, CFG), reward_terms(states, clean, CFG))
    cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))
    for method in ("sampled", "analytic"):
        cfg = dataclasses.replace(CFG, uncertainty_method=method)
        got = reward_uncertainty(states, odd, cov, cfg, np.random.default_rng(3))
        want = reward_uncertainty(states, clean, cov, cfg, np.random.default_rng(3))
        np.testing.assert_array_equal(got, want)


def test_valid_agent_steps_still_need_finite_sized_boxes() -> None:
    _, inputs = highway_scene(0)
    boxes = np.array(inputs.agent_boxes)
    boxes[4, 2, 0] = np.nan
    with pytest.raises(
        ValidationError, match=r"agent_boxes: non-finite value at index \(4, 2, 0\)"
    ):
        dataclasses.replace(inputs, agent_boxes=boxes)
    boxes = np.array(inputs.agent_boxes)
    boxes[4, 2, 4] = 0.0
    with pytest.raises(ValidationError, match="agent_boxes: length and width must be > 0"):
        dataclasses.replace(inputs, agent_boxes=boxes)
    # nothing to replace: the boxes as given
    np.testing.assert_array_equal(dataclasses.replace(inputs).agent_boxes, inputs.agent_boxes)


# --------------------------------------------------------------------------------------------
# pure helpers


def test_laplace_scale_rejects_empty_non_finite_and_scalar_samples() -> None:
    with pytest.raises(ValueError, match="no samples"):
        laplace_scale([])
    with pytest.raises(ValueError, match="no samples"):
        laplace_scale(np.zeros((3, 0)))
    for bad in ([1.0, np.inf], [-np.inf, 0.0, 1.0], [0.0, np.nan]):
        with pytest.raises(ValueError, match="non-finite"):
            laplace_scale(bad)
    with pytest.raises(ValueError, match="scalar"):
        laplace_scale(5.0)
    assert laplace_scale([1.0, 2.0, 3.0, 10.0]) == 2.5


def test_laplace_scale_rejects_an_axis_out_of_range_up_front() -> None:
    """An out-of-range axis raised numpy's IndexError / AxisError from inside the median."""
    x = np.arange(12.0).reshape(3, 4)
    for axis in (2, -3, 7):
        with pytest.raises(ValueError, match=rf"laplace_scale: axis {axis} out of range.*\(3, 4\)"):
            laplace_scale(x, axis=axis)
    with pytest.raises(ValueError, match="laplace_scale: axis 1 out of range"):
        laplace_scale([1.0, 2.0], axis=1)
    for bad in (1.0, True, "0", None):
        with pytest.raises(TypeError, match="laplace_scale: axis must be an int"):
            laplace_scale(x, axis=bad)  # type: ignore[arg-type]
    # in range, negative and numpy integers too: the same as before
    np.testing.assert_array_equal(laplace_scale(x, axis=-2), laplace_scale(x, axis=0))
    np.testing.assert_array_equal(laplace_scale(x, axis=np.int64(1)), laplace_scale(x))
    assert laplace_scale(x, axis=0).shape == (4,)


def test_laplace_nll_rejects_a_negative_scale_and_a_bad_floor() -> None:
    with pytest.raises(ValueError, match="negative scale b"):
        laplace_nll(1.0, -1.0)
    with pytest.raises(ValueError, match="negative scale b"):
        laplace_nll(np.ones(3), np.array([1.0, -np.inf, 1.0]))
    for eps in (0.0, -1e-6, math.nan, math.inf):
        with pytest.raises(ValueError, match="eps must be finite and > 0"):
            laplace_nll(1.0, 0.5, eps=eps)
    assert np.isfinite(laplace_nll(1.0, 0.0))  # b = 0 is floored at eps
    assert np.isnan(laplace_nll(1.0, np.nan))  # NaN propagates, as a loss should


def test_top_k_needs_an_integer_k() -> None:
    s = np.array([1.0, 2.0])
    for k in (2.0, True, "2"):
        with pytest.raises(TypeError, match="k must be an int >= 0"):
            top_k(s, k)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="k must be an int >= 0"):
        top_k(s, -1)
    assert list(top_k(s, np.int64(1))) == [1]  # type: ignore[arg-type]


def test_plus_infinite_scores_are_rejected() -> None:
    s = np.array([np.inf, 1.0])
    with pytest.raises(ValueError, match=r"top_k: \+inf score"):
        top_k(s, 2)
    with pytest.raises(ValueError, match=r"distribution_stats: \+inf score"):
        distribution_stats(s, np.ones(2, bool), np.zeros(2, bool), 0.5)
    # -inf is a rejected candidate, as before
    d = distribution_stats(np.array([-np.inf, 1.0]), np.ones(2, bool), np.zeros(2, bool), 0.5)
    assert d.best == 1.0 and list(top_k(np.array([-np.inf, 1.0]), 2)) == [1, 0]


def test_reward_terms_without_candidates_says_k_must_be_positive() -> None:
    with pytest.raises(ValidationError, match="K >= 1"):
        reward_terms(np.zeros((0, T + 1, 4)), make_inputs(), CFG)


def test_sampled_uncertainty_needs_a_generator() -> None:
    states, inputs = highway_scene(0)
    cov = np.zeros((T + 1, inputs.n_agents, 2, 2))
    with pytest.raises(TypeError, match="sampled method needs rng"):
        reward_uncertainty(states, inputs, cov, CFG, None)  # type: ignore[arg-type]
    analytic = dataclasses.replace(CFG, uncertainty_method="analytic")
    assert np.all(reward_uncertainty(states, inputs, cov, analytic, None) == 0.0)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------------
# the switch


def test_decide_rejects_time_going_back_also_before_any_request() -> None:
    cfg = SwitchConfig()
    _, mem = decide(LOW, 0.0, SwitchMemory(), 5.0, False, cfg)
    assert mem.last_request_t == -math.inf and mem.last_t == 5.0
    with pytest.raises(ValueError, match="backwards"):
        decide(LOW, 0.0, mem, 1.0, False, cfg)
    _, same = decide(LOW, 0.0, mem, 5.0, False, cfg)  # the same time again is fine
    assert same.trigger_streak == 2
    assert SwitchMemory().last_t == -math.inf  # the planner's reset memory


@pytest.mark.parametrize("b", [-5.0, -1e-12, -math.inf])
def test_negative_uncertainty_is_an_error(b: float) -> None:
    with pytest.raises(ValueError, match="uncertainty_best"):
        trigger(GOOD, b, SwitchConfig())
    with pytest.raises(ValueError, match="uncertainty_best"):
        decide(GOOD, b, SwitchMemory(), 0.0, False, SwitchConfig())


def test_nan_or_infinite_uncertainty_still_counts_as_high() -> None:
    assert trigger(GOOD, math.nan, SwitchConfig()) == "high_uncertainty"
    assert trigger(GOOD, math.inf, SwitchConfig()) == "high_uncertainty"
    assert trigger(GOOD, 0.0, SwitchConfig()) is None


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("best", math.nan),
        ("best", math.inf),
        ("margin_top2", math.nan),
        ("margin_top2", -1.0),
        ("spread", math.nan),
        ("spread", -0.5),
        ("entropy", math.nan),
        ("entropy", 1.5),
        ("entropy", -0.1),
        ("share_infeasible", math.nan),
        ("share_infeasible", 2.0),
        ("share_colliding", math.nan),
        ("share_colliding", -0.1),
    ],
)
def test_distribution_stats_reject_meaningless_values(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=f"DistributionStats.{field}"):
        dataclasses.replace(GOOD, **{field: value})


def test_distribution_stats_of_ordinary_and_degenerate_scores_are_valid() -> None:
    yes, no = np.ones(4, bool), np.zeros(4, bool)
    for s, feas in (
        (np.array([-1.0, -2.0, -3.0, -4.0]), yes),
        (np.full(4, -np.inf), yes),
        (np.array([-1.0, -2.0, -3.0, -4.0]), no),
        (np.array([1e308, -1e308, 0.0, 0.0]), yes),
    ):
        with np.errstate(over="ignore"):
            d = distribution_stats(s, feas, no, 0.5)
        assert dataclasses.replace(d) == d


def test_switch_config_accepts_numpy_integers_not_bools() -> None:
    ints: dict[str, Any] = {"n_enter": np.int64(3), "n_exit": np.int32(2)}
    cfg = SwitchConfig(**ints, max_calls_per_window=np.int64(0))  # type: ignore[arg-type]
    assert (cfg.n_enter, cfg.n_exit, cfg.max_calls_per_window) == (3, 2, 0)
    assert type(cfg.n_enter) is int
    for name in ("n_enter", "n_exit"):
        bads: tuple[Any, ...] = (True, 0, 2.0, np.int64(0))
        for bad in bads:
            with pytest.raises(ValueError, match=rf"SwitchConfig.{name}: must be an int >= 1"):
                SwitchConfig(**{name: bad})
    for bad in (False, -1, 1.0):
        with pytest.raises(ValueError, match=r"max_calls_per_window: must be an int >= 0"):
            SwitchConfig(max_calls_per_window=bad)  # type: ignore[arg-type]
