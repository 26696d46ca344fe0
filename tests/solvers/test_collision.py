"""Box collision and signed distance: analytic cases and numpy vs python-fcl agreement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers.collision import (
    box_corners,
    box_signed_distance,
    boxes_collide,
    signed_distance,
    state_boxes,
)

BACKENDS = ["numpy", "fcl"]


def one(box: list[float]) -> np.ndarray:
    return np.asarray(box, dtype=np.float64)


def pair(ego: list[float], agent: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return one(ego)[None, None], one(agent)[None, None], np.ones((1, 1), dtype=bool)


def test_box_corners_counter_clockwise() -> None:
    c = box_corners(one([1.0, 2.0, np.pi / 2, 4.0, 2.0]))
    np.testing.assert_allclose(c, [[0.0, 4.0], [0.0, 0.0], [2.0, 0.0], [2.0, 4.0]], atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_axis_aligned_gap_and_overlap(backend: str) -> None:
    # gap of 1 m along x
    e, a, v = pair([0, 0, 0, 4, 2], [5, 0, 0, 4, 2])
    assert not boxes_collide(e, a, v, backend=backend)[0, 0, 0]
    assert signed_distance(e, a, v, backend=backend)[0, 0, 0] == pytest.approx(1.0, abs=1e-6)
    # corner-to-corner gap: sqrt(1^2 + 1^2)
    e, a, v = pair([0, 0, 0, 4, 2], [5, 3, 0, 4, 2])
    assert signed_distance(e, a, v, backend=backend)[0, 0, 0] == pytest.approx(np.sqrt(2), abs=1e-6)
    # overlap of 0.5 m along x: penetration depth 0.5
    e, a, v = pair([0, 0, 0, 4, 2], [3.5, 0.2, 0, 4, 2])
    assert boxes_collide(e, a, v, backend=backend)[0, 0, 0]
    assert signed_distance(e, a, v, backend=backend)[0, 0, 0] == pytest.approx(-0.5, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_rotated_separated_boxes(backend: str) -> None:
    # a 45-degree box whose corner points at the other box's face, 0.3 m away
    half_diag = np.sqrt(2.0)
    e, a, v = pair([0, 0, 0, 4, 2], [2.0 + 0.3 + half_diag, 0, np.pi / 4, 2, 2])
    assert not boxes_collide(e, a, v, backend=backend)[0, 0, 0]
    assert signed_distance(e, a, v, backend=backend)[0, 0, 0] == pytest.approx(0.3, abs=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_invalid_agents_are_ignored(backend: str) -> None:
    e = np.zeros((2, 3, 5))
    e[..., 3:] = (4.0, 2.0)
    a = np.zeros((3, 2, 5))
    a[..., 3:] = (4.0, 2.0)
    valid = np.array([[True, False], [False, False], [True, True]])
    hit = boxes_collide(e, a, valid, backend=backend)
    assert hit.shape == (2, 3, 2)
    np.testing.assert_array_equal(hit, np.broadcast_to(valid, hit.shape))
    d = signed_distance(e, a, valid, backend=backend)
    assert np.all(np.isinf(d[:, ~valid]))
    assert np.all(d[:, valid] < 0.0)


def random_boxes(rng: np.random.Generator, shape: tuple[int, ...], spread: float) -> np.ndarray:
    return np.concatenate(
        (
            rng.uniform(-spread, spread, (*shape, 2)),
            rng.uniform(-np.pi, np.pi, (*shape, 1)),
            rng.uniform(1.0, 6.0, (*shape, 1)),
            rng.uniform(0.5, 2.5, (*shape, 1)),
        ),
        axis=-1,
    )


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_numpy_and_fcl_agree(seed: int) -> None:
    rng = np.random.default_rng(seed)
    ego = random_boxes(rng, (3, 4), 8.0)
    agents = random_boxes(rng, (4, 6), 8.0)
    valid = rng.random((4, 6)) < 0.8
    c_np = boxes_collide(ego, agents, valid)
    c_fcl = boxes_collide(ego, agents, valid, backend="fcl")
    d_np = signed_distance(ego, agents, valid)
    d_fcl = signed_distance(ego, agents, valid, backend="fcl")
    # exact touching is measure-zero; away from it the two back ends agree exactly
    clear = np.abs(d_np) > 1e-6
    np.testing.assert_array_equal(c_np[clear], c_fcl[clear])
    np.testing.assert_array_equal(c_np, (d_np < 0.0) & valid[None])
    fin = np.isfinite(d_np)
    np.testing.assert_array_equal(fin, np.isfinite(d_fcl))
    np.testing.assert_allclose(d_np[fin], d_fcl[fin], atol=1e-5)


def test_shape_errors() -> None:
    with pytest.raises(ValueError, match="ego"):
        boxes_collide(np.zeros((3, 5)), np.zeros((3, 1, 5)), np.ones((3, 1), bool))
    with pytest.raises(ValueError, match="valid"):
        boxes_collide(np.zeros((1, 3, 5)), np.zeros((3, 1, 5)), np.ones((3, 2), bool))
    with pytest.raises(ValueError, match="backend"):
        boxes_collide(np.zeros((1, 3, 5)), np.zeros((3, 1, 5)), np.ones((3, 1), bool), "gjk")


# --------------------------------------------------------------------------------------------
# the numpy back end against a straightforward reference (the pre-optimisation code: per-pair
# trigonometry, world-frame corners from box_corners)


def reference_overlap(ego: np.ndarray, agents: np.ndarray) -> np.ndarray:
    """Minimum SAT overlap ``(K, T, M)`` [m] of ``ego (K, T, 5)`` and ``agents (T, M, 5)``."""
    e = ego[:, :, None, :]
    a = agents[None]
    dx = a[..., 0] - e[..., 0]
    dy = a[..., 1] - e[..., 1]
    ce, se = np.cos(e[..., 2]), np.sin(e[..., 2])
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    hle, hwe = 0.5 * e[..., 3], 0.5 * e[..., 4]
    hla, hwa = 0.5 * a[..., 3], 0.5 * a[..., 4]
    cr = np.abs(ce * ca + se * sa)
    sr = np.abs(se * ca - ce * sa)
    o1 = hle + hla * cr + hwa * sr - np.abs(ce * dx + se * dy)
    o2 = hwe + hla * sr + hwa * cr - np.abs(-se * dx + ce * dy)
    o3 = hla + hle * cr + hwe * sr - np.abs(ca * dx + sa * dy)
    o4 = hwa + hle * sr + hwe * cr - np.abs(-sa * dx + ca * dy)
    return np.minimum(np.minimum(o1, o2), np.minimum(o3, o4))


def _reference_point_box(pts: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    c, s = np.cos(boxes[..., 2, None]), np.sin(boxes[..., 2, None])
    dx = pts[..., 0] - boxes[..., 0, None]
    dy = pts[..., 1] - boxes[..., 1, None]
    ex = np.maximum(np.abs(c * dx + s * dy) - 0.5 * boxes[..., 3, None], 0.0)
    ey = np.maximum(np.abs(-s * dx + c * dy) - 0.5 * boxes[..., 4, None], 0.0)
    return np.hypot(ex, ey)


def reference_signed_distance(ego: np.ndarray, agents: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """:func:`signed_distance` the straightforward way, ``(K, T, M)`` [m]."""
    e = np.broadcast_to(ego[:, :, None, :], (*ego.shape[:2], agents.shape[1], 5))
    a = np.broadcast_to(agents[None], e.shape)
    sep = np.minimum(
        _reference_point_box(box_corners(e), a).min(axis=-1),
        _reference_point_box(box_corners(a), e).min(axis=-1),
    )
    overlap = reference_overlap(ego, agents)
    return np.where(valid[None], np.where(overlap > 0.0, -overlap, sep), np.inf)


def reference_cases() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, ego (K, T, 5), agents (T, M, 5), valid (T, M)): separated, overlapping, equal,
    axis-aligned and rotated boxes, invalid agents, no agents."""
    cases = []
    for seed in range(8):
        rng = np.random.default_rng(seed)
        spread = (1.5, 4.0, 10.0, 30.0)[seed % 4]  # from mostly overlapping to mostly apart
        ego = random_boxes(rng, (5, 6), spread)
        agents = random_boxes(rng, (6, 9), spread)
        valid = rng.random((6, 9)) < 0.8
        cases.append((f"random_{seed}", ego, agents, valid))
    rng = np.random.default_rng(100)
    ego = random_boxes(rng, (3, 4), 5.0)
    agents = np.concatenate([ego[0][:, None], random_boxes(rng, (4, 3), 5.0)], axis=1)
    agents[:, 1, :2] = ego[1, :, :2] + 0.1  # near-equal centres, other headings and sizes
    cases.append(("equal_and_near_equal", ego, agents, np.ones((4, 4), dtype=bool)))
    aligned_e = random_boxes(rng, (2, 5), 6.0)
    aligned_a = random_boxes(rng, (5, 7), 6.0)
    aligned_e[..., 2] = np.round(aligned_e[..., 2] / (np.pi / 2)) * (np.pi / 2)
    aligned_a[..., 2] = 0.0
    cases.append(("axis_aligned", aligned_e, aligned_a, rng.random((5, 7)) < 0.7))
    cases.append(("no_agents", ego, np.zeros((4, 0, 5)), np.zeros((4, 0), dtype=bool)))
    cases.append(("all_invalid", ego, agents, np.zeros((4, 4), dtype=bool)))
    return cases


@pytest.mark.parametrize("name, ego, agents, valid", reference_cases())
def test_numpy_back_end_matches_the_reference(
    name: str, ego: np.ndarray, agents: np.ndarray, valid: np.ndarray
) -> None:
    want = reference_signed_distance(ego, agents, valid)
    got = signed_distance(ego, agents, valid)
    assert got.shape == want.shape
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    fin = np.isfinite(want)
    np.testing.assert_allclose(got[fin], want[fin], rtol=0.0, atol=1e-12)
    # the overlap is computed with the same operations: the collision flags are identical
    want_hit = (reference_overlap(ego, agents) > 0.0) & valid[None]
    np.testing.assert_array_equal(boxes_collide(ego, agents, valid), want_hit)
    if name.startswith("random") and name.endswith(("_0", "_4")):
        assert np.any(want_hit) and np.any(want[fin] > 0.0)  # both branches are exercised


@pytest.mark.parametrize("name, ego, agents, valid", reference_cases())
def test_box_signed_distance_of_picked_pairs_and_broadcast_parts(
    name: str, ego: np.ndarray, agents: np.ndarray, valid: np.ndarray
) -> None:
    full = signed_distance(ego, agents, np.ones(agents.shape[:2], dtype=bool))
    ki, ti, mi = np.nonzero(np.ones(full.shape, dtype=bool))
    e, a = ego[ki, ti], agents[ti, mi]  # (N, 5)
    np.testing.assert_array_equal(box_signed_distance(parts(e), parts(a)), full[ki, ti, mi])
    if ki.size == 0:
        return
    # one heading and size per pair (U, 1) with several centres (U, S): the same as per pair
    shift = np.random.default_rng(1).normal(0.0, 0.5, (ki.size, 3, 2))
    moved = np.repeat(a[:, None], 3, axis=1)  # (U, S, 5)
    moved[..., :2] += shift
    e1, a1 = e[:, None], a[:, None]  # (U, 1, 5)
    got = box_signed_distance(parts(e1), (moved[..., 0], moved[..., 1], *parts(a1)[2:]))
    assert got.shape == (ki.size, 3)
    for s in range(3):
        want = box_signed_distance(parts(e), parts(moved[:, s]))
        np.testing.assert_allclose(got[:, s], want, rtol=0.0, atol=1e-12)


def parts(boxes: np.ndarray) -> tuple[np.ndarray, ...]:
    return tuple(boxes[..., i] for i in range(5))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), spread=st.sampled_from([2.0, 8.0, 40.0]))
def test_broad_phase_prunes_only_pairs_that_cannot_overlap(seed: int, spread: float) -> None:
    # boxes_collide tests only the pairs whose circumscribed circles overlap; the answer must be
    # that of the separating-axis test on every pair, near and far
    rng = np.random.default_rng(seed)
    ego = random_boxes(rng, (3, 5), spread)
    agents = random_boxes(rng, (5, 7), spread)
    valid = rng.random((5, 7)) < 0.8
    want = (reference_overlap(ego, agents) > 0.0) & valid[None]
    np.testing.assert_array_equal(boxes_collide(ego, agents, valid), want)


def test_broad_phase_circles_just_touching() -> None:
    # two 4 x 2 boxes end to end at the distance of their circumscribed circles: no overlap,
    # and a hair closer along the diagonal they still do not overlap (corners apart)
    r = 0.5 * np.hypot(4.0, 2.0)
    ego = one([0.0, 0.0, 0.0, 4.0, 2.0])[None, None]
    for d in (2.0 * r, 2.0 * r - 1e-9):
        agent = one([d, 0.0, 0.0, 4.0, 2.0])[None, None]
        assert not boxes_collide(ego, agent, np.ones((1, 1), dtype=bool))[0, 0, 0]
    agent = one([3.999, 0.0, 0.0, 4.0, 2.0])[None, None]
    assert boxes_collide(ego, agent, np.ones((1, 1), dtype=bool))[0, 0, 0]


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_point_agent_inside_the_ego_collides(backend: str) -> None:
    # a zero-size agent box (a point) inside the ego: signed distance -1 (to the long sides),
    # so a collision; the broad phase's strict circle test had dropped it (r = 0, round 28)
    ego = one([0.0, 0.0, 0.0, 4.0, 2.0])[None, None]
    point = one([0.5, 0.0, 0.0, 0.0, 0.0])[None, None]
    valid = np.ones((1, 1), dtype=bool)
    assert boxes_collide(ego, point, valid, backend=backend)[0, 0, 0]
    assert signed_distance(ego, point, valid, backend=backend)[0, 0, 0] == pytest.approx(-1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_touching_boxes_have_distance_zero(backend: str) -> None:
    # fcl's signed distance (libccd EPA) threw an uncaught C++ std::logic_error on this pair,
    # which aborted the process (round 28, found by a random probe): two boxes of the same
    # heading end to end, touching to rounding; and a 1.3 m box whose side touches another's
    # (1e-8: fcl's box-box test reports contacts from a depth of ~5e-9 on)
    ego = one([1.6993930875147907, 6.101397663382079, -3.08266152459903, 8.427160241221682,
               0.7796158348815807])[None, None]  # fmt: skip
    agent = one([-4.610990350656838, 5.729088548479863, -3.08266152459903, 4.215553583553449,
                 0.5])[None, None]  # fmt: skip
    valid = np.ones((1, 1), dtype=bool)
    assert abs(signed_distance(ego, agent, valid, backend=backend)[0, 0, 0]) < 1e-8
    ego = one([0.0, 0.0, 0.0, 1.9, 1.3])[None, None]
    side = one([0.4, -(0.65 + 0.2), 0.0, 3.8, 0.4])[None, None]
    assert abs(signed_distance(ego, side, valid, backend=backend)[0, 0, 0]) < 1e-8
    assert not boxes_collide(ego, side, valid)[0, 0, 0]  # (touching: no overlap)
    side[..., 1] += 1e-3  # 1 mm into the ego
    assert signed_distance(ego, side, valid, backend=backend)[0, 0, 0] == pytest.approx(-1e-3)


def test_candidate_with_nan_states_hides_no_other_collision() -> None:
    # the per-step broad phase spans all candidates; one with NaN states must not shrink it
    ego = np.array([[[0.0, 0.0, 0.0, 4.0, 2.0]], [[np.nan, np.nan, 0.0, 4.0, 2.0]]])
    agent = one([3.0, 0.5, 0.3, 4.0, 2.0])[None, None]
    hit = boxes_collide(ego, agent, np.ones((1, 1), dtype=bool))
    np.testing.assert_array_equal(hit[:, 0, 0], [True, False])


def test_state_boxes() -> None:
    states = np.array([[[1.0, 2.0, 0.5, 9.0], [3.0, -1.0, -2.0, 0.0]]])  # (1, 2, 4)
    boxes = state_boxes(states, 4.5, 1.8, margin=0.25)
    assert boxes.shape == (1, 2, 5)
    np.testing.assert_array_equal(boxes[..., :3], states[..., :3])
    np.testing.assert_array_equal(boxes[..., 3], 5.0)
    np.testing.assert_array_equal(boxes[..., 4], 2.3)
    # clear of a parked car 5.5 m ahead (centre to centre); with a 1 m margin it overlaps it
    car = np.array([[[6.5, 2.0, 0.0, 4.5, 1.8]]] * 2)  # (T+1=2, M=1, 5), 5.5 m ahead
    valid = np.ones((2, 1), dtype=bool)
    assert not boxes_collide(state_boxes(states, 4.5, 1.8), car, valid)[0, 0, 0]
    assert boxes_collide(state_boxes(states, 4.5, 1.8, margin=1.0), car, valid)[0, 0, 0]
    with pytest.raises(ValueError, match="states"):
        state_boxes(np.zeros((3, 2)), 4.5, 1.8)


@pytest.mark.parametrize("backend", ["numpy", "fcl"])
@pytest.mark.parametrize(("k", "t", "m"), [(0, 5, 3), (2, 0, 3), (2, 5, 0), (0, 0, 0)])
def test_empty_inputs(backend: str, k: int, t: int, m: int) -> None:
    # no candidate (a fast pathway that proposed nothing), no step or no agent: empty answers
    ego = np.zeros((k, t, 5)) + [0.0, 0.0, 0.0, 4.0, 2.0]
    agents = np.zeros((t, m, 5)) + [1.0, 0.0, 0.0, 4.0, 2.0]
    valid = np.ones((t, m), dtype=bool)
    hit = boxes_collide(ego, agents, valid, backend=backend)
    dist = signed_distance(ego, agents, valid, backend=backend)
    assert hit.shape == dist.shape == (k, t, m)
    assert hit.dtype == bool


@pytest.mark.parametrize("backend", ["numpy", "fcl"])
def test_non_finite_ego_box_collides_with_nothing(backend: str) -> None:
    # (python-fcl crashed the process on a NaN box: the fcl back end must not hand it one)
    ego = np.array([[[np.nan, 0.0, 0.0, 4.0, 2.0]], [[1.0, 0.0, 0.0, 4.0, 2.0]]])  # (2, 1, 5)
    agents = np.array([[[2.0, 0.0, 0.0, 4.0, 2.0]]])
    valid = np.ones((1, 1), dtype=bool)
    hit = boxes_collide(ego, agents, valid, backend=backend)
    dist = signed_distance(ego, agents, valid, backend=backend)
    assert hit[:, 0, 0].tolist() == [False, True]
    assert np.isnan(dist[0, 0, 0])
    assert dist[1, 0, 0] == pytest.approx(-2.0)  # 3 m overlap along x, 2 m across


@pytest.mark.parametrize("backend", ["numpy", "fcl"])
def test_bad_boxes_raise(backend: str) -> None:
    ego = np.array([[[0.0, 0.0, 0.0, 4.0, 2.0]]])
    agents = np.array([[[5.0, 0.0, 0.0, 4.0, 2.0]]])
    valid = np.ones((1, 1), dtype=bool)
    for fn in (boxes_collide, signed_distance):
        with pytest.raises(ValueError, match="finite where valid"):
            fn(ego, np.full_like(agents, np.nan), valid, backend=backend)
        with pytest.raises(ValueError, match="length and width"):
            fn(ego, agents * [1, 1, 1, -1, 1], valid, backend=backend)
        with pytest.raises(ValueError, match="length and width"):
            fn(ego * [1, 1, 1, 1, -1], agents, valid, backend=backend)
    # an invalid agent may hold anything
    hidden = np.full_like(agents, np.nan)
    assert not boxes_collide(ego, hidden, ~valid, backend=backend).any()
    assert np.all(signed_distance(ego, hidden, ~valid, backend=backend) == np.inf)
