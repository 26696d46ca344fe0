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
