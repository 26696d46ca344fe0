"""Box collision and signed distance: analytic cases and numpy vs python-fcl agreement."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers.collision import box_corners, boxes_collide, signed_distance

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
