"""LaneGraph / Polyline: bad input is refused by name; map-end extension, corridor beyond the
map's end, small gaps between lanes, offset_points at corners."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from hybrid_planner.geometry import Polyline, offset_points
from hybrid_planner.lane_graph import MAP_END_EXTENSION, LaneGraph
from hybrid_planner.types import Lane, ValidationError
from tests.scenes import LANE_WIDTH, lane_along, straight_lanes

HALF = LANE_WIDTH / 2


def _straight(x0: float, x1: float, y: float, lid: int, n: int = 21, **kw: object) -> Lane:
    x = np.linspace(x0, x1, n)
    return replace(lane_along(np.stack((x, np.full_like(x, y)), 1), lid), **kw)  # type: ignore[arg-type]


def _at(xy: np.ndarray, x: float) -> int:
    return int(np.argmin(np.abs(xy[:, 0] - x)))


# --------------------------------------------------------------------------------------------
# A. duplicate lane ids


def test_duplicate_lane_id_is_refused_by_name() -> None:
    lanes = straight_lanes(2)
    far = replace(lanes[0], centerline=lanes[0].centerline + [0, 100], left_neighbor=None)
    far = replace(far, left=far.centerline + [0, HALF], right=far.centerline - [0, HALF])
    with pytest.raises(ValidationError, match="duplicate lane id 0"):
        LaneGraph((lanes[0], lanes[1], far))


# --------------------------------------------------------------------------------------------
# B. bad input


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [0, 2, 4])
def test_polyline_refuses_non_finite_points(bad: float, where: int) -> None:
    pts = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 5.0], [3.0, 0.0], [4.0, 0.0]])
    pts[where, 1] = bad
    with pytest.raises(ValidationError, match=f"finite, point {where}"):
        Polyline.from_points(pts)


@pytest.mark.parametrize("ds", [0.0, -1.0, np.nan, np.inf])
def test_bad_spacing_is_refused(ds: float) -> None:
    with pytest.raises(ValidationError, match="ds: must be finite and > 0"):
        Polyline.from_points(np.array([[0.0, 0.0], [10.0, 0.0]])).resample(ds)
    with pytest.raises(ValidationError, match="LaneGraph: ds"):
        LaneGraph(straight_lanes(1), ds=ds)


def test_unknown_and_empty_lane_ids_are_refused_by_name() -> None:
    g = LaneGraph(straight_lanes(2))
    line = g.path((0,)).line
    with pytest.raises(ValidationError, match="path: lane_ids is empty"):
        g.path(())
    with pytest.raises(ValidationError, match="path: unknown lane id 7"):
        g.path((0, 7))
    with pytest.raises(ValidationError, match="lane_sequence: unknown lane id 7"):
        g.lane_sequence(7, 10.0)
    with pytest.raises(ValidationError, match="non-empty"):
        g.lane_offsets(line, (), (0,))
    with pytest.raises(ValidationError, match="non-empty"):
        g.lane_offsets(line, (0,), ())
    with pytest.raises(ValidationError, match="lane_offsets: unknown lane id 9"):
        g.lane_offsets(line, (1,), (9,))


@pytest.mark.parametrize(
    "xy, yaw",
    [
        (np.array([0.0, 0.0, 0.0]), 0.0),
        (np.array([[0.0, 0.0], [0.0, 3.5]]), 0.0),
        (np.array([np.nan, 0.0]), 0.0),
        (np.array([0.0, 0.0]), float("nan")),
    ],
)
def test_nearest_lane_refuses_bad_queries(xy: np.ndarray, yaw: float) -> None:
    g = LaneGraph(straight_lanes(2))
    with pytest.raises(ValidationError, match="nearest_lane"):
        g.nearest_lane(xy, yaw)
    assert g.nearest_lane(np.array([0.0, 0.2]), 0.0) == 0  # good queries unchanged


@pytest.mark.parametrize("s_from, s_to", [(150.0, 20.0), (np.nan, 50.0), (0.0, np.inf)])
def test_crop_refuses_inverted_or_non_finite_windows(s_from: float, s_to: float) -> None:
    p = LaneGraph(straight_lanes(1)).path((0,))
    with pytest.raises(ValidationError, match="crop: needs finite s_from <= s_to"):
        p.crop(s_from, s_to)
    c = p.crop(10.0, 10.0)  # an empty window still gives a segment
    assert c.line.xy.shape[0] >= 2


# --------------------------------------------------------------------------------------------
# C. repeated last point / sub-mm jitter at a lane's end


def test_extension_ignores_a_repeated_last_point() -> None:
    c = np.stack((np.linspace(0, 50, 11), np.zeros(11)), 1)
    p = LaneGraph((lane_along(np.concatenate((c, c[-1:])), 1),)).path((1,))
    assert p.line.length == pytest.approx(50.0 + MAP_END_EXTENSION)
    assert np.allclose(p.line.xy[-1], [50.0 + MAP_END_EXTENSION, 0.0])


def test_extension_ignores_sub_mm_jitter_at_the_end() -> None:
    c = np.stack((np.linspace(0, 50, 11), np.zeros(11)), 1)
    c = np.concatenate((c, c[-1:] + [1e-4, 1e-4]))  # survey noise, 45 degrees off
    p = LaneGraph((lane_along(c, 3),)).path((3,))
    assert np.allclose(p.line.xy[-1], [50.0 + MAP_END_EXTENSION, 0.0], atol=1e-3)


def test_boundary_with_a_repeated_end_point_is_extended() -> None:
    x = np.linspace(0, 50, 11)
    c = np.stack((x, np.zeros_like(x)), 1)
    left = np.concatenate((c[:-1] + [0, HALF], c[-2:-1] + [0, HALF]))  # last two points equal
    p = LaneGraph((Lane(id=2, centerline=c, left=left, right=c - [0, HALF]),)).path((2,))
    for xq in (40.0, 60.0, 150.0, 400.0):
        i = _at(p.line.xy, xq)
        assert p.left[i] == pytest.approx(HALF, abs=0.06), xq
        assert p.right[i] == pytest.approx(-HALF, abs=1e-9), xq


# --------------------------------------------------------------------------------------------
# D. corridor beyond the map's end


def test_corridor_beyond_the_map_end_keeps_the_end_width() -> None:
    """A lane narrowing on its last segment: beyond the end the corridor keeps the width at the
    end instead of pinching (straight boundary extensions crossing the centreline's)."""
    x = np.linspace(0, 100, 11)
    half = np.where(x < 95, HALF, 1.5)
    c = np.stack((x, np.zeros_like(x)), 1)
    lane = Lane(id=0, centerline=c, left=np.stack((x, half), 1), right=np.stack((x, -half), 1))
    p = LaneGraph((lane,)).path((0,))
    beyond = p.line.xy[:, 0] >= 100.0
    assert beyond.sum() > 300
    assert np.allclose(p.left[beyond], 1.5) and np.allclose(p.right[beyond], -1.5)
    assert p.left[_at(p.line.xy, 50.0)] == pytest.approx(HALF)


# --------------------------------------------------------------------------------------------
# E. lane_offsets extends each side on its own


def test_lane_offsets_extends_the_side_that_ends_the_map() -> None:
    l0 = _straight(0, 150, 0.0, 0, left_neighbor=1)  # ego lane, ends at the map's edge
    l1 = _straight(0, 100, LANE_WIDTH, 1, right_neighbor=0, successors=(2,))
    l2 = _straight(100, 1000, LANE_WIDTH, 2, predecessors=(1,), successors=(3,))
    l3 = _straight(1000, 1100, LANE_WIDTH, 3, predecessors=(2,))
    g = LaneGraph((l0, l1, l2, l3))
    line = g.path((0,)).line  # extended 400 m past x = 150
    tgt, cur = g.lane_sequence(1, line.length), g.lane_sequence(0, line.length)
    assert g.lane_sequence(1, line.length)[-1] == 2  # the left side's last lane goes on
    left, right = g.lane_offsets(line, tgt, cur)
    assert np.allclose(left, LANE_WIDTH + HALF)
    assert np.allclose(right, -HALF)


# --------------------------------------------------------------------------------------------
# F. gaps under JOIN_GAP keep the successor's first point


def test_small_gap_keeps_the_successors_first_point() -> None:
    def lane(lid: int, pts: list[list[float]], **kw: object) -> Lane:
        c = np.asarray(pts, float)
        return Lane(id=lid, centerline=c, left=c + [0, HALF], right=c - [0, HALF], **kw)  # type: ignore[arg-type]

    a = lane(0, [[0, 0], [50, 0], [100, 0]], successors=(1,))
    b = lane(1, [[100.0, 0.9], [300.0, 0.9]], predecessors=(0,))  # starts 0.9 m to the left
    p = LaneGraph((a, b)).path((0, 1))
    for xq in (101.0, 150.0, 250.0):
        assert p.line.xy[_at(p.line.xy, xq), 1] == pytest.approx(0.9, abs=1e-6), xq
    # lane 1 begins at its first point, 0.9 m along the short step
    assert p.lane_start.tolist() == pytest.approx([0.0, 100.9])
    i = int(np.searchsorted(p.line.s, p.lane_start[1] + 1.0))
    assert p.speed_limit[i] == b.speed_limit


def test_touching_lanes_still_share_their_junction_point() -> None:
    a = _straight(0, 50, 0.0, 0, successors=(1,))
    b = _straight(50, 100, 0.0, 1, predecessors=(0,))
    p = LaneGraph((a, b)).path((0, 1))
    assert p.lane_start.tolist() == pytest.approx([0.0, 50.0])
    assert np.allclose(np.diff(p.line.s), 1.0)


# --------------------------------------------------------------------------------------------
# J. offset_points at a corner


def test_offset_points_keeps_the_offset_at_a_corner() -> None:
    line = Polyline.from_points(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]))
    off = offset_points(line, 1.0)
    assert np.allclose(off, [[0.0, 1.0], [9.0, 1.0], [9.0, 10.0]])
    shifted = Polyline.from_points(off)
    _, lat = line.project(shifted.interpolate(np.array([4.5, 14.5])))
    assert np.allclose(lat, 1.0)


# --------------------------------------------------------------------------------------------
# K. Polyline.project: the nearest point, also where the line comes back close to itself


def _project_three_segments(line: Polyline, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """REFERENCE, a copy of ``Polyline.project`` before it searched the whole line: only the
    three segments around the nearest 1 m sample (not the nearest point where the line comes
    back close to itself)."""
    pts = np.asarray(pts, dtype=np.float64)
    flat = pts.reshape(-1, 2)
    tree, seg_of, segments = line._segment_index()
    _, nearest = tree.query(flat)
    n_seg = line.xy.shape[0] - 1
    cand = seg_of[nearest][:, None] + np.array([-1, 0, 1])
    cand = np.minimum(np.maximum(cand, 0), n_seg - 1)
    ax, ay, dx, dy, len2 = (row.take(cand) for row in segments[:5])
    px, py = flat[:, 0, None], flat[:, 1, None]
    rx, ry = px - ax, py - ay
    u = np.minimum(np.maximum((rx * dx + ry * dy) / len2, 0.0), 1.0)
    dist2 = (px - (ax + u * dx)) ** 2 + (py - (ay + u * dy)) ** 2
    pick = dist2.argmin(1) + 3 * np.arange(flat.shape[0])
    seg = cand.take(pick)
    s = line.s[seg] + u.take(pick) * segments[5].take(seg)
    cross = dx.take(pick) * ry.take(pick) - dy.take(pick) * rx.take(pick)
    lat = np.where(cross < 0.0, -1.0, 1.0) * np.sqrt(dist2.take(pick))
    return s.reshape(pts.shape[:-1]), lat.reshape(pts.shape[:-1])


def _project_every_segment(
    line: Polyline, pts: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Brute force over all segments: distance, arc length and signed lateral offset of the
    nearest point, and whether one segment alone is nearest (by more than 1e-6 m)."""
    a, d = line.xy[:-1], np.diff(line.xy, axis=0)
    len2 = np.maximum(np.sum(d * d, axis=1), 1e-12)
    r = pts[:, None, :] - a[None]  # (N, S, 2)
    u = np.clip(np.sum(r * d, axis=2) / len2, 0.0, 1.0)
    dist = np.linalg.norm(r - u[..., None] * d, axis=2)
    j = np.argmin(dist, axis=1)
    rows = np.arange(pts.shape[0])
    best = dist[rows, j]
    s = line.s[j] + u[rows, j] * np.sqrt(len2[j])
    cross = d[j, 0] * r[rows, j, 1] - d[j, 1] * r[rows, j, 0]
    lat = np.where(cross < 0.0, -1.0, 1.0) * best
    unique = np.sort(dist, axis=1)[:, 1] > best + 1e-6 if dist.shape[1] > 1 else best >= 0.0
    return best, s, lat, unique


def test_project_takes_the_nearer_leg_of_a_hairpin() -> None:
    # out along y = 0 (samples at whole metres), back along y = 3 (vertices at half metres):
    # at (5.5, 1.48) the nearest sample is (5.5, 3) on the way back, 1.52 m away, but the
    # outbound leg is nearer, 1.48 m
    back = np.column_stack((np.r_[10.0, np.arange(9.5, 0.0, -1.0)], np.full(11, 3.0)))
    line = Polyline.from_points(np.concatenate(([[0.0, 0.0], [10.0, 0.0]], back)))
    pts = np.array([[5.5, 1.48], [2.5, 1.49], [5.5, 1.53]])
    s, lat = line.project(pts)
    assert np.allclose(s, [5.5, 2.5, 17.5]) and np.allclose(lat, [1.48, 1.49, 1.47])
    s_old, lat_old = _project_three_segments(line, pts)  # the return leg: 1.52 m, s = 17.5
    assert np.allclose(s_old[:2], [17.5, 20.5]) and np.allclose(lat_old[:2], [1.52, 1.51])


def _self_approaching(rng: np.random.Generator, kind: int) -> np.ndarray:
    n = int(rng.integers(2, 60))
    if kind == 0:  # points anywhere in a box: zigzags crossing themselves
        return rng.uniform(-10.0, 10.0, (n, 2))
    if kind == 1:  # random walk with steps from 0.1 m to several metres
        return np.cumsum(rng.normal(0.0, rng.uniform(0.1, 3.0), (n, 2)), axis=0)
    if kind == 2:  # spiral: the turns come back within a few metres of each other
        t = np.linspace(0.0, rng.uniform(4.0, 15.0), n + 3)
        return np.column_stack((np.cos(t), np.sin(t))) * (1.0 + t)[:, None]
    # hairpin / U-turn: two legs 0.3 to 4 m apart, sampled at unrelated spacings
    gap, length = rng.uniform(0.3, 4.0), rng.uniform(5.0, 40.0)
    out = np.linspace(0.0, length, int(rng.integers(2, 30)))
    back = np.linspace(length, rng.uniform(-3.0, 3.0), int(rng.integers(2, 30)))
    bend = rng.uniform(0.0, gap, int(rng.integers(0, 4)))
    return np.concatenate(
        (
            np.column_stack((out, np.zeros_like(out))),
            np.column_stack((length + gap / 2.0 * np.sin(np.pi * bend / gap), bend)),
            np.column_stack((back, np.full_like(back, gap))),
        )
    )


@pytest.mark.parametrize("n_pts", [5, 64, 300])  # both of the KD-tree query's modes
def test_project_is_the_nearest_point_on_self_approaching_lines(n_pts: int) -> None:
    rng = np.random.default_rng(n_pts)
    old_missed = 0
    for trial in range(300):
        xy = _self_approaching(rng, trial % 4)
        if np.all(np.linalg.norm(np.diff(xy, axis=0), axis=1) <= 1e-6):
            continue
        line = Polyline.from_points(xy)
        lo, hi = line.xy.min(axis=0) - 3.0, line.xy.max(axis=0) + 3.0
        pts = rng.uniform(lo, hi, (n_pts, 2))
        pts[: n_pts // 5] = rng.normal(line.xy[0], 15.0, (n_pts // 5, 2))  # far ones too
        pts[n_pts // 5 : n_pts // 3] = np.round(pts[n_pts // 5 : n_pts // 3])  # lattice: ties
        s, lat = line.project(pts)
        best, s_ref, lat_ref, unique = _project_every_segment(line, pts)
        np.testing.assert_allclose(np.abs(lat), best, rtol=0.0, atol=1e-9)
        # the point at s is the nearest point
        on_line = np.linalg.norm(line.interpolate(s) - pts, axis=1)
        np.testing.assert_allclose(on_line, best, rtol=0.0, atol=1e-9)
        # one segment nearest: the same arc length and side
        np.testing.assert_allclose(s[unique], s_ref[unique], rtol=0.0, atol=1e-9)
        side = unique & (best > 1e-9)
        assert np.array_equal(np.sign(lat[side]), np.sign(lat_ref[side]))
        old_missed += int(np.sum(np.abs(_project_three_segments(line, pts)[1]) > best + 1e-6))
    assert old_missed > 0  # the cases are ones the three-segment search gets wrong


def _smooth_lane(rng: np.random.Generator) -> np.ndarray:
    """A lane centreline: heading within +-0.8 rad (never comes back), radius >= ~35 m,
    vertices every 0.5 to 2 m (jittered by up to 30 % on every other lane), far from 0."""
    ds, n = rng.uniform(0.5, 2.0), int(rng.integers(20, 400))
    step = ds * (1.0 + rng.uniform(-0.3, 0.3, n) * rng.integers(0, 2))
    s = np.cumsum(step)
    heading = rng.uniform(0.0, 0.8) * np.sin(s / rng.uniform(30.0, 200.0) + rng.uniform(0, 6))
    heading += rng.uniform(-np.pi, np.pi)
    xy = np.cumsum(step[:, None] * np.column_stack((np.cos(heading), np.sin(heading))), axis=0)
    return xy + rng.uniform(-1e4, 1e4, 2)


@pytest.mark.parametrize("n_pts", [7, 64, 500])
def test_project_is_bitwise_the_three_segment_search_on_smooth_lanes(n_pts: int) -> None:
    rng = np.random.default_rng(100 + n_pts)
    for _ in range(200):
        line = Polyline.from_points(_smooth_lane(rng))
        s_q = rng.uniform(-10.0, line.length + 10.0, n_pts)
        normal = line.heading(s_q) + np.pi / 2.0
        off = rng.uniform(-10.0, 10.0, n_pts)
        pts = line.interpolate(s_q) + off[:, None] * np.column_stack(
            (np.cos(normal), np.sin(normal))
        )
        j = rng.integers(0, line.xy.shape[0] - 1, n_pts // 4)
        pts[: j.size] = line.xy[j]  # on vertices
        pts[j.size : 2 * j.size] = (line.xy[j] + line.xy[j + 1]) / 2.0  # mid-segment
        pts[-j.size :] = np.round(pts[-j.size :] * 2.0) / 2.0  # ties between samples
        s, lat = line.project(pts)
        s_old, lat_old = _project_three_segments(line, pts)
        assert np.array_equal(s, s_old) and np.array_equal(lat, lat_old)
