"""Polyline projection: the compiled search against testing every segment."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers import geometry
from solvers.geometry import project_to_polyline


def brute_force_s(ref: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Arc length of each point's projection, testing every segment."""
    seg = np.diff(ref, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    tang = seg / seg_len[:, None]
    cum = np.concatenate(([0.0], np.cumsum(seg_len)))
    flat = pts.reshape(-1, 2)
    r = flat[:, None, :] - ref[None, :-1, :]
    t = np.sum(r * tang[None], axis=-1)
    foot = ref[None, :-1] + np.clip(t, 0.0, seg_len)[..., None] * tang[None]
    j = np.argmin(np.sum((flat[:, None] - foot) ** 2, axis=-1), axis=1)
    tj = t[np.arange(flat.shape[0]), j]
    # the first and last segments extend beyond the polyline's ends
    lo = np.where(j == 0, -np.inf, 0.0)
    hi = np.where(j == len(seg_len) - 1, np.inf, seg_len[j])
    return cum[j] + np.clip(tj, lo, hi)


def every_segment(ref: np.ndarray, pts: np.ndarray) -> geometry.Projection:
    """``project_to_polyline`` by testing every segment in numpy: the same arithmetic as the
    compiled search (so the same values, bit for bit), ties to the lower index (np.argmin)."""
    fr = geometry.polyline_frame(ref)
    seg_len, tang = fr.seg_len, fr.tangent
    flat = pts.reshape(-1, 2)
    rx = flat[:, 0, None] - ref[None, :-1, 0]
    ry = flat[:, 1, None] - ref[None, :-1, 1]
    t = rx * tang[:, 0]
    t += ry * tang[:, 1]
    t_cl = np.clip(t, 0.0, seg_len)
    rx -= t_cl * tang[:, 0]
    ry -= t_cl * tang[:, 1]
    j = np.argmin(rx * rx + ry * ry, axis=1)
    tj = t[np.arange(flat.shape[0]), j]
    last = seg_len.shape[0] - 1
    tj = np.clip(tj, np.where(j == 0, -np.inf, 0.0), np.where(j == last, np.inf, seg_len[j]))
    tg = tang[j]
    nm = np.stack((-tg[:, 1], tg[:, 0]), axis=-1)
    foot = ref[j] + tj[:, None] * tg
    d = (flat[:, 0] - foot[:, 0]) * nm[:, 0]
    d += (flat[:, 1] - foot[:, 1]) * nm[:, 1]
    shape = pts.shape[:-1]
    return geometry.Projection(
        s=(fr.cum[j] + tj).reshape(shape),
        d=d.reshape(shape),
        tangent=tg.reshape(*shape, 2),
        normal=nm.reshape(*shape, 2),
        foot=foot.reshape(*shape, 2),
    )


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["walk", "arc", "straight"]),
    n_vertices=st.integers(2, 150),
    spread=st.sampled_from([0.5, 5.0, 60.0]),
)
def test_pruned_projection_equals_testing_every_segment(
    seed: int, kind: str, n_vertices: int, spread: float
) -> None:
    rng = np.random.default_rng(seed)
    if kind == "walk":  # self-crossing, kinked
        ref = np.cumsum(rng.normal(0.0, 3.0, (n_vertices, 2)), axis=0)
    elif kind == "arc":
        th = np.linspace(0.0, rng.uniform(0.5, 7.0), n_vertices)
        ref = rng.uniform(5.0, 80.0) * np.stack((np.cos(th), np.sin(th)), axis=-1)
    else:
        ref = np.stack((np.linspace(0.0, 300.0, n_vertices), rng.normal(0.0, 0.5, n_vertices)), -1)
    keep = np.r_[True, np.linalg.norm(np.diff(ref, axis=0), axis=1) > 1e-6]
    ref = ref[keep]
    if ref.shape[0] < 2:
        return
    pts = ref[rng.integers(ref.shape[0])] + rng.normal(0.0, spread, (4, 9, 2))
    proj = project_to_polyline(ref, pts)
    every = every_segment(ref, pts)
    kept = project_to_polyline(ref, pts, geometry.polyline_frame(ref))  # a caller's frame
    for name in ("s", "d", "tangent", "normal", "foot"):  # the same segment for every point
        np.testing.assert_array_equal(getattr(proj, name), getattr(every, name))
        np.testing.assert_array_equal(getattr(proj, name), getattr(kept, name))
    # and the arc length is that of a straightforward implementation (it is continuous where
    # two segments are equally near, so rounding in the choice does not matter)
    np.testing.assert_allclose(proj.s.ravel(), brute_force_s(ref, pts), atol=1e-6)


@settings(max_examples=80, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    kind=st.sampled_from(["walk", "arc", "lane", "uneven", "hairpin"]),
    n_vertices=st.integers(49, 400),
    spread=st.sampled_from([0.5, 4.0, 30.0, 300.0]),
)
def test_projection_on_long_polylines_equals_testing_every_segment(
    seed: int, kind: str, n_vertices: int, spread: float
) -> None:
    # long polylines that the points span, in no order (the previous point's segment is no
    # guide): the block search must pick the segment that testing every segment picks, ties
    # included
    rng = np.random.default_rng(seed)
    if kind == "walk":  # self-crossing, kinked
        ref = np.cumsum(rng.normal(0.0, 1.5, (n_vertices, 2)), axis=0)
    elif kind == "arc":  # a loop or more: far-apart segments near each other in space
        th = np.linspace(0.0, rng.uniform(3.0, 9.0), n_vertices)
        ref = rng.uniform(10.0, 60.0) * np.stack((np.cos(th), np.sin(th)), axis=-1)
    elif kind == "lane":  # a resampled lane, 1 m apart
        x = np.arange(n_vertices, dtype=np.float64)
        ref = np.stack((x, 0.002 * (x - 0.5 * n_vertices) ** 2), axis=-1)
    elif kind == "uneven":  # a few long segments among short ones
        step = np.where(rng.random(n_vertices) < 0.05, 40.0, 0.5)
        ref = np.stack((np.cumsum(step), rng.normal(0.0, 0.3, n_vertices)), axis=-1)
    else:  # hairpin: two parallel legs 3 m apart, exact ties between them
        half = n_vertices // 2
        x = np.arange(half, dtype=np.float64)
        ref = np.concatenate(
            (np.stack((x, np.zeros(half)), -1), np.stack((x[::-1], np.full(half, 3.0)), -1))
        )
    keep = np.r_[True, np.linalg.norm(np.diff(ref, axis=0), axis=1) > 1e-6]
    ref = ref[keep]
    if ref.shape[0] < 49:
        return
    lo, hi = ref.min(axis=0) - spread, ref.max(axis=0) + spread
    pts = rng.uniform(lo, hi, (30, 40, 2))
    pts[0, :10] = ref[rng.integers(ref.shape[0], size=10)]  # on vertices
    pts[0, 10:20] = 0.5 * (ref[:-1] + ref[1:])[rng.integers(ref.shape[0] - 1, size=10)]
    if kind == "hairpin":
        pts[1, :, 1] = 1.5  # halfway between the legs
    proj = project_to_polyline(ref, pts)
    every = every_segment(ref, pts)
    for name in ("s", "d", "tangent", "normal", "foot"):
        np.testing.assert_array_equal(getattr(proj, name), getattr(every, name), err_msg=name)


def test_long_polyline_far_points_and_nan() -> None:
    ref = np.stack((np.linspace(-100.0, 400.0, 401), np.zeros(401)), axis=-1)
    pts = np.array([[[10.0, 2.0], [-150.0, -1.0], [450.0, 3.0], [200.0, -50.0]]])
    proj = project_to_polyline(ref, pts)
    np.testing.assert_allclose(proj.s, [[110.0, -50.0, 550.0, 300.0]])
    np.testing.assert_allclose(proj.d, [[2.0, -1.0, 3.0, -50.0]])
    with_nan = pts.copy()
    with_nan[0, 1] = np.nan
    with_nan[0, 3, 0] = np.inf
    with np.errstate(invalid="ignore"):  # (numpy's reference on the inf point)
        every = every_segment(ref, with_nan)
    proj = project_to_polyline(ref, with_nan)  # (the others as without them)
    assert np.isnan(proj.s[0, 1])
    np.testing.assert_allclose(proj.s[0, [0, 2]], [110.0, 550.0])
    for name in ("s", "d", "tangent", "normal", "foot"):  # np.argmin's rule on NaN and inf
        np.testing.assert_array_equal(getattr(proj, name), getattr(every, name), err_msg=name)


@pytest.mark.parametrize(
    ("ref", "match"),
    [
        (np.zeros((1, 2)), "shape"),  # one point: no segment
        (np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]), "zero-length"),  # repeated point
        (np.array([[0.0, 0.0], [np.nan, 1.0]]), "finite"),
    ],
)
def test_projection_onto_a_bad_polyline_says_so(ref: np.ndarray, match: str) -> None:
    # (without a frame the polyline is checked; before, one point failed inside argmin and a
    # repeated point gave NaN tangents with a warning)
    with pytest.raises(ValueError, match=match):
        project_to_polyline(ref, np.zeros((3, 2)))
    with pytest.raises(ValueError, match=match):
        geometry.interp_along(ref, np.zeros(ref.shape[0]), np.zeros(3))


def _frame_numpy(ref_xy: np.ndarray) -> tuple[np.ndarray, ...]:
    """polyline_frame's numpy formulation before it was compiled (round 22): the reference."""
    seg = np.diff(ref_xy, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    n_seg = seg_len.shape[0]
    starts = np.arange(0, n_seg, geometry._BLOCK)
    end = ref_xy[np.minimum(starts + geometry._BLOCK, n_seg)]
    return (
        seg_len,
        seg / seg_len[:, None],
        np.concatenate(([0.0], np.cumsum(seg_len))),
        np.minimum.reduceat(ref_xy[:-1], starts, axis=0).clip(max=end),
        np.maximum.reduceat(ref_xy[:-1], starts, axis=0).clip(min=end),
    )


@pytest.mark.parametrize("n", [2, 3, 8, 9, 10, 17, 206, 1001])
def test_polyline_frame_is_the_numpy_formulation_bit_for_bit(n: int) -> None:
    rng = np.random.default_rng(n)
    # a winding road far from the origin (map coordinates), and one with repeated x
    ref = np.cumsum(rng.normal(0.0, 1.0, (n, 2)), axis=0) + (4.3e5, -5.2e6)
    ref2 = ref.copy()
    ref2[:, 0] = np.round(ref2[:, 0])
    ref2[:, 1] = np.arange(n, dtype=float)
    for r in (ref, ref2):
        got = geometry.polyline_frame(r)
        for a, b in zip(
            (got.seg_len, got.tangent, got.cum, got.block_lo, got.block_hi),
            _frame_numpy(r),
            strict=True,
        ):
            np.testing.assert_array_equal(a, b)
    r = ref.copy()
    r.flags.writeable = False  # (read-only input: copied, the same result)
    np.testing.assert_array_equal(geometry.polyline_frame(r).cum, _frame_numpy(ref)[2])
