"""LaneGraph: paths across lane joins, nearest lane on a join, touching lanes unchanged."""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_planner.fast.pdm import curve_speed_profile
from hybrid_planner.lane_graph import JOIN_GAP, MAP_END_EXTENSION, LaneGraph
from hybrid_planner.types import Lane


def _lane(lid: int, xy: np.ndarray, succ: tuple[int, ...] = (), pred: tuple[int, ...] = ()) -> Lane:
    d = np.gradient(xy, axis=0)
    n = np.stack((-d[:, 1], d[:, 0]), axis=1) / np.linalg.norm(d, axis=1)[:, None]
    return Lane(lid, xy, xy + 2.0 * n, xy - 2.0 * n, 15.0, succ, pred)


def _straight(x0: float, x1: float, y: float, n: int = 21) -> np.ndarray:
    return np.stack((np.linspace(x0, x1, n), np.full(n, y)), axis=1)


def _gap_graph() -> LaneGraph:
    """Lane 0 along y = 0 up to x = 30; lane 1 starts 6 m on, 3 m to the left, heading +x
    turned by 30 degrees (like a roundabout exit starting off the ring lane's end)."""
    a = _straight(0.0, 30.0, 0.0)
    h = np.deg2rad(30.0)
    s = np.linspace(0.0, 30.0, 16)[:, None]
    b = np.array([35.0, 3.0]) + s * np.array([np.cos(h), np.sin(h)])
    return LaneGraph((_lane(0, a, succ=(1,)), _lane(1, b, pred=(0,))))


def _heading_rate(xy: np.ndarray) -> np.ndarray:
    d = np.diff(xy, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return np.abs(np.diff(h)) / np.linalg.norm(d[1:], axis=1)


def test_gap_is_joined_smoothly() -> None:
    g = _gap_graph()
    p = g.path((0, 1))
    steps = np.linalg.norm(np.diff(p.line.xy, axis=0), axis=1)
    assert steps.max() < 1.5 * g.ds  # no straight jump
    # a straight jump across the gap turns by ~50 then ~30 degrees within a metre each;
    # the join keeps the heading change per metre well below that
    assert _heading_rate(p.line.xy).max() < 0.15
    assert p.lane_start[0] == 0.0 and 25.0 < p.lane_start[1] < p.line.length - 25.0
    assert p.lanes_until(1.0) == (0,) and p.lanes_until(p.line.length) == (0, 1)
    # the curve speed profile no longer brakes hard for the join
    v = curve_speed_profile(p.line, 4.0, 2.0)
    assert v.min() > 7.0
    # it still starts on lane 0 and ends on lane 1 (ends untouched)
    assert np.allclose(p.line.xy[0], [0.0, 0.0])
    far = g.centreline(1).xy[-1]
    assert np.linalg.norm(p.line.xy - far, axis=1).min() < 1.0


def test_nearest_lane_on_the_join_is_the_lane_before_it() -> None:
    g = _gap_graph()
    p = g.path((0, 1))
    s_mid = 0.5 * (30.0 - 7.2 + p.lane_start[1])  # inside the connecting curve
    xy = p.line.interpolate(np.array(s_mid))
    yaw = float(p.line.heading(np.array(s_mid)))
    assert g.nearest_lane(xy, yaw) == 0
    # on the lanes themselves nothing changes
    assert g.nearest_lane(np.array([10.0, 0.3]), 0.0) == 0
    end = g.centreline(1).xy[-3]
    assert g.nearest_lane(end, float(np.deg2rad(30.0))) == 1


def test_touching_lanes_are_concatenated_as_before() -> None:
    a = _straight(0.0, 20.0, 0.0)
    b = _straight(20.0 + 0.5 * JOIN_GAP, 40.0, 0.0)  # within the join tolerance
    g = LaneGraph((_lane(0, a, succ=(1,)), _lane(1, b, pred=(0,))))
    p = g.path((0, 1))
    # lane 1 starts where it starts, 0.5 m on (its first point was dropped and lane_start
    # ignored the gap before the gap rule of TOUCH_GAP); + the map-end extension
    assert p.lane_start == pytest.approx([0.0, 20.5])
    assert np.allclose(p.line.xy[:, 1], 0.0)
    assert p.line.length == pytest.approx(40.0 + MAP_END_EXTENSION, abs=1e-6)


def test_crop_beyond_the_end_keeps_the_last_segment() -> None:
    g = LaneGraph(
        (_lane(0, _straight(0.0, 30.0, 0.0), succ=(1,)), _lane(1, _straight(30.0, 60.0, 0.0)))
    )
    path = g.path((0, 1))
    end = path.line.length
    for s_from, s_to in ((end + 5.0, end + 50.0), (end, end + 1.0), (1e4, 2e4)):
        crop = path.crop(s_from, s_to)
        assert crop.line.xy.shape[0] >= 2
        np.testing.assert_allclose(crop.line.xy[-1], path.line.xy[-1])
    assert path.crop(-50.0, -10.0).line.xy.shape[0] >= 2


def test_zero_length_lane_is_named() -> None:
    dot = np.array([[5.0, 0.0], [5.0, 1e-9]])  # distinct for Lane, not for a polyline
    bad = Lane(7, dot, dot + [0.0, 2.0], dot - [0.0, 2.0], 15.0, (), ())
    with pytest.raises(ValueError, match="lane 7: centerline: .*2 distinct points"):
        LaneGraph((_lane(0, _straight(0.0, 30.0, 0.0)), bad))


def test_nearest_lane_finds_a_lane_behind_many_overlapping_ones() -> None:
    """Only the 32 nearest centreline samples were looked at: where many lanes overlap (an
    intersection), a lane 4 m away whose heading fits was missed behind six lanes 1 m away
    running across the ego's heading, and the answer was None."""
    from tests.scenes import lane_along

    xs = np.linspace(-30.0, 30.0, 61)
    crossing = []
    for i in range(6):  # six lanes across (heading +y), all within 1 m of the query point
        x = -0.5 + 0.2 * i
        crossing.append(lane_along(np.stack((np.full(61, x), xs), axis=1), lane_id=i))
    along = lane_along(np.stack((xs, np.full(61, 4.0)), axis=1), lane_id=9)  # heading +x
    graph = LaneGraph((*crossing, along))
    assert graph.nearest_lane(np.zeros(2), yaw=0.0) == 9
    assert graph.nearest_lane(np.zeros(2), yaw=np.pi / 2) in range(6)
    assert graph.nearest_lane(np.array([0.0, 20.0]), yaw=0.0) is None  # 16 m: beyond max_dist
