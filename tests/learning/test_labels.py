"""Conditioning labels (``learning.labels``): the meta-actions a recorded future shows
(hindsight), the rule-based reasoner's answer and the conditioning arrays the generator reads."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.runners.openloop import reasoner_feedback
from hybrid_planner.types import Feedback, Lane, MetaAction, PlanningState, Scene
from learning.labels import (
    ACTIONS,
    SPEED_CHANGE,
    STANDSTILL,
    STATE_NAMES,
    TURN_ANGLE,
    encode_conditioning,
    feedback_conditioning,
    hindsight_actions,
)
from tests.scenes import LANE_WIDTH, straight_road_scene

M = MetaAction
N_STEPS = 40  # 4 s of 0.1 s, the planner's horizon
DT = 0.1


def _truth(
    v0: float = 10.0,
    v1: float | None = None,
    yaw1: float = 0.0,
    y0: float = 0.0,
    y1: float | None = None,
    speeds: np.ndarray | None = None,
) -> np.ndarray:
    """``(N_STEPS+1, 4)`` recorded states from x = 0 along +x: the speed linear from ``v0`` to
    ``v1`` (or ``speeds``), the heading linear from 0 to ``yaw1``, the lateral position from
    ``y0`` to ``y1`` along a smooth step (a lane change's shape)."""
    n = N_STEPS + 1
    v = np.linspace(v0, v0 if v1 is None else v1, n) if speeds is None else np.asarray(speeds)
    x = np.concatenate(([0.0], np.cumsum(0.5 * (v[:-1] + v[1:]) * DT)))
    s = np.linspace(0.0, 1.0, n)
    y = y0 + ((y0 if y1 is None else y1) - y0) * (3 * s**2 - 2 * s**3)
    yaw = np.linspace(0.0, yaw1, n)
    return np.stack((x, y, yaw, v), axis=1)


SCENE = straight_road_scene(v=10.0)  # 3 lanes, the ego in lane 0 (the rightmost, y = 0)


# ------------------------------------------------------------------------ speed


def test_constant_speed_straight_on_keeps_the_lane() -> None:
    assert hindsight_actions(SCENE, _truth()) == (M.KEEP_LANE,)


def test_speeding_up_by_two_metres_per_second_accelerates() -> None:
    assert hindsight_actions(SCENE, _truth(10.0, 12.0)) == (M.ACCELERATE, M.KEEP_LANE)


def test_slowing_down_by_two_metres_per_second_decelerates() -> None:
    assert hindsight_actions(SCENE, _truth(10.0, 8.0)) == (M.DECELERATE, M.KEEP_LANE)


def test_slowing_to_a_stop_is_stop_not_decelerate() -> None:
    acts = hindsight_actions(SCENE, _truth(10.0, 0.0))
    assert M.STOP in acts
    assert M.DECELERATE not in acts and M.WAIT not in acts
    assert M.KEEP_LANE in acts


def test_a_stop_and_go_is_stop() -> None:
    """Standing for a moment within the horizon counts (the minimum speed), whatever the end
    speed."""
    v = np.concatenate((np.linspace(8.0, 0.0, 15), np.zeros(6), np.linspace(0.0, 8.0, 20)))
    acts = hindsight_actions(SCENE, _truth(speeds=v))
    assert M.STOP in acts and M.ACCELERATE not in acts


def test_standing_is_wait() -> None:
    scene = straight_road_scene(v=0.0)
    acts = hindsight_actions(scene, _truth(0.0, 0.0))
    assert acts == (M.WAIT, M.KEEP_LANE)
    assert M.STOP not in acts


def test_starting_from_standstill_accelerates() -> None:
    acts = hindsight_actions(straight_road_scene(v=0.0), _truth(0.0, 5.0))
    assert M.ACCELERATE in acts and M.WAIT not in acts and M.STOP not in acts


def test_speed_thresholds_are_strict() -> None:
    # a change of exactly SPEED_CHANGE is not beyond it
    assert hindsight_actions(SCENE, _truth(10.0, 10.0 + SPEED_CHANGE)) == (M.KEEP_LANE,)
    assert hindsight_actions(SCENE, _truth(10.0, 10.0 - SPEED_CHANGE)) == (M.KEEP_LANE,)
    # just beyond it
    assert M.ACCELERATE in hindsight_actions(SCENE, _truth(10.0, 10.0 + SPEED_CHANGE + 1e-6))
    assert M.DECELERATE in hindsight_actions(SCENE, _truth(10.0, 10.0 - SPEED_CHANGE - 1e-6))
    # exactly STANDSTILL is not standing (below it is)
    slow = straight_road_scene(v=STANDSTILL)
    acts = hindsight_actions(slow, _truth(STANDSTILL, STANDSTILL))
    assert M.WAIT not in acts and M.STOP not in acts
    just_below = STANDSTILL - 1e-6
    assert M.WAIT in hindsight_actions(slow, _truth(just_below, just_below))
    assert M.STOP in hindsight_actions(slow, _truth(STANDSTILL, just_below))


# ------------------------------------------------------------------------ turns


def test_a_thirty_degree_left_turn_is_turn_left_not_keep_lane() -> None:
    acts = hindsight_actions(SCENE, _truth(yaw1=math.radians(30.0)))
    assert M.TURN_LEFT in acts
    assert M.KEEP_LANE not in acts and M.TURN_RIGHT not in acts


def test_a_thirty_degree_right_turn_is_turn_right_not_keep_lane() -> None:
    acts = hindsight_actions(SCENE, _truth(yaw1=-math.radians(30.0)))
    assert M.TURN_RIGHT in acts
    assert M.KEEP_LANE not in acts and M.TURN_LEFT not in acts


def test_a_turn_just_beyond_the_threshold_is_a_turn_and_just_below_is_not() -> None:
    assert M.TURN_LEFT in hindsight_actions(SCENE, _truth(yaw1=TURN_ANGLE + 1e-6))
    assert M.TURN_RIGHT in hindsight_actions(SCENE, _truth(yaw1=-TURN_ANGLE - 1e-6))
    assert hindsight_actions(SCENE, _truth(yaw1=TURN_ANGLE - 1e-6)) == (M.KEEP_LANE,)
    assert hindsight_actions(SCENE, _truth(yaw1=-TURN_ANGLE + 1e-6)) == (M.KEEP_LANE,)


@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["left", "right"])
def test_a_heading_change_of_exactly_turn_angle_is_not_a_turn(sign: float) -> None:
    assert hindsight_actions(SCENE, _truth(yaw1=sign * TURN_ANGLE)) == (M.KEEP_LANE,)


def test_a_heading_change_across_pi_is_taken_the_short_way() -> None:
    truth = _truth()
    truth[:, 2] = np.linspace(3.0, 3.0 + 0.2, truth.shape[0])  # crosses +pi: 0.2 rad left
    truth[-1, 2] -= 2 * math.pi  # recorded wrapped
    scene = replace(SCENE, lanes=(), route=())
    assert hindsight_actions(scene, truth) == (M.KEEP_LANE,)


# ------------------------------------------------------------------------ lane changes


def test_ending_in_the_left_neighbour_is_a_lane_change_left() -> None:
    acts = hindsight_actions(SCENE, _truth(y1=LANE_WIDTH))
    assert acts == (M.LANE_CHANGE_LEFT,)


def test_ending_in_the_right_neighbour_is_a_lane_change_right() -> None:
    scene = straight_road_scene(v=10.0, lane=1)
    acts = hindsight_actions(scene, _truth(y0=LANE_WIDTH, y1=0.0))
    assert acts == (M.LANE_CHANGE_RIGHT,)


def test_a_change_over_two_lanes_is_one_lane_change_to_that_side() -> None:
    acts = hindsight_actions(SCENE, _truth(y1=2 * LANE_WIDTH))
    assert acts == (M.LANE_CHANGE_LEFT,)


def test_a_lane_change_with_the_lane_graph_given_is_the_same() -> None:
    graph = LaneGraph(SCENE.lanes)
    truth = _truth(y1=LANE_WIDTH)
    assert hindsight_actions(SCENE, truth, graph) == hindsight_actions(SCENE, truth)


def test_a_lane_change_while_accelerating_has_both() -> None:
    acts = hindsight_actions(SCENE, _truth(10.0, 13.0, y1=LANE_WIDTH))
    assert acts == (M.ACCELERATE, M.LANE_CHANGE_LEFT)


def test_drifting_within_the_lane_is_no_lane_change() -> None:
    assert hindsight_actions(SCENE, _truth(y1=1.0)) == (M.KEEP_LANE,)


def _lane(lane_id: int, x0: float, x1: float, y: float, **kw: object) -> Lane:
    xs = np.linspace(x0, x1, 21)
    c = np.stack((xs, np.full_like(xs, y)), axis=1)
    return Lane(
        lane_id,
        c,
        c + [0.0, LANE_WIDTH / 2],
        c - [0.0, LANE_WIDTH / 2],
        speed_limit=30.0,
        **kw,  # type: ignore[arg-type]
    )


def _two_piece_scene() -> Scene:
    """Two lanes in two pieces (0 -> 10 on the right, 1 -> 11 on the left, split at x = 50):
    the neighbours are set in each piece."""
    lanes = (
        _lane(0, -50.0, 50.0, 0.0, successors=(10,), left_neighbor=1),
        _lane(1, -50.0, 50.0, LANE_WIDTH, successors=(11,), right_neighbor=0),
        _lane(10, 50.0, 150.0, 0.0, predecessors=(0,), left_neighbor=11),
        _lane(11, 50.0, 150.0, LANE_WIDTH, predecessors=(1,), right_neighbor=10),
    )
    return replace(SCENE, lanes=lanes, route=(0, 10))


def test_ending_on_the_left_neighbours_successor_is_a_lane_change_left() -> None:
    scene = _two_piece_scene()
    # 4 s at 20 m/s: ends at x = 80 on lane 11 (lane 1's successor; lane 0 alone covers the
    # distance travelled + 10 m, so lane 10 and its neighbour 11 are not on the ego's sequence)
    truth = _truth(20.0, y1=LANE_WIDTH)
    assert LaneGraph(scene.lanes).nearest_lane(truth[-1, :2], 0.0, max_dist=3.0) == 11
    assert hindsight_actions(scene, truth) == (M.LANE_CHANGE_LEFT,)


def test_following_the_lane_into_its_successor_keeps_the_lane() -> None:
    assert hindsight_actions(_two_piece_scene(), _truth(20.0)) == (M.KEEP_LANE,)


def test_a_scene_without_lanes_gives_no_lane_change() -> None:
    scene = replace(SCENE, lanes=(), route=())
    assert hindsight_actions(scene, _truth(y1=LANE_WIDTH)) == (M.KEEP_LANE,)
    assert hindsight_actions(scene, _truth(y1=-LANE_WIDTH)) == (M.KEEP_LANE,)
    assert hindsight_actions(scene, _truth(10.0, 12.0)) == (M.ACCELERATE, M.KEEP_LANE)


def test_ending_off_every_lane_gives_no_lane_change() -> None:
    # 7 m left of the leftmost lane's centre: no lane within LANE_MATCH_DIST
    acts = hindsight_actions(SCENE, _truth(y1=3 * LANE_WIDTH + 3.5))
    assert M.LANE_CHANGE_LEFT not in acts and M.LANE_CHANGE_RIGHT not in acts


def test_hindsight_accepts_a_list_truth_and_returns_meta_actions() -> None:
    acts = hindsight_actions(SCENE, _truth().tolist())
    assert acts == (M.KEEP_LANE,)
    assert all(isinstance(a, MetaAction) for a in acts)


# ------------------------------------------------------------------------ encoding


def test_encode_conditioning_multi_hot_state_and_flag() -> None:
    state = {"red_light": True, "stop_line_ahead": True, "goal_near": False}
    enc = encode_conditioning((M.STOP, M.KEEP_LANE), state)
    assert set(enc) == {"meta", "state", "cond"}
    assert enc["meta"].shape == (len(ACTIONS),) and enc["meta"].dtype == np.float32
    assert enc["state"].shape == (len(STATE_NAMES),) and enc["state"].dtype == np.float32
    assert enc["cond"].shape == () and enc["cond"].dtype == np.float32
    want = np.zeros(len(ACTIONS), dtype=np.float32)
    want[[ACTIONS.index(M.STOP), ACTIONS.index(M.KEEP_LANE)]] = 1.0
    np.testing.assert_array_equal(enc["meta"], want)
    want_state = np.zeros(len(STATE_NAMES), dtype=np.float32)
    want_state[[STATE_NAMES.index("red_light"), STATE_NAMES.index("stop_line_ahead")]] = 1.0
    np.testing.assert_array_equal(enc["state"], want_state)
    assert float(enc["cond"]) == 1.0


def test_actions_follow_the_meta_action_order() -> None:
    assert ACTIONS == tuple(MetaAction)
    assert STATE_NAMES == PlanningState.names()
    for i, a in enumerate(ACTIONS):
        meta = encode_conditioning((a,), None)["meta"]
        assert np.flatnonzero(meta).tolist() == [i]


def test_encode_conditioning_takes_strings_and_repeats() -> None:
    a = encode_conditioning(["TURN_LEFT", "TURN_LEFT", M.ACCELERATE], {})  # type: ignore[list-item]
    b = encode_conditioning((M.TURN_LEFT, M.ACCELERATE), None)
    for k in ("meta", "state", "cond"):
        np.testing.assert_array_equal(a[k], b[k])
    assert a["meta"].sum() == 2.0


def test_encode_conditioning_of_nothing_is_no_answer() -> None:
    enc = encode_conditioning(None, None)
    assert not enc["meta"].any() and not enc["state"].any()
    assert enc["meta"].shape == (len(ACTIONS),) and enc["state"].shape == (len(STATE_NAMES),)
    assert float(enc["cond"]) == 0.0


def test_an_answer_with_only_one_part_is_an_answer() -> None:
    assert float(encode_conditioning((), None)["cond"]) == 1.0
    only_state = encode_conditioning(None, {"lane_blocked": True})
    assert float(only_state["cond"]) == 1.0 and not only_state["meta"].any()
    assert only_state["state"][STATE_NAMES.index("lane_blocked")] == 1.0


def test_an_unknown_state_name_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="unknown planning-state name 'blue_light'"):
        encode_conditioning((M.KEEP_LANE,), {"blue_light": True})


def test_an_unknown_meta_action_is_a_value_error() -> None:
    with pytest.raises(ValueError):
        encode_conditioning(("FLY",), None)  # type: ignore[arg-type]


def test_feedback_conditioning_is_the_encoding_of_its_parts() -> None:
    ps = PlanningState(pedestrian_ahead=True, lead_vehicle_slow=True)
    fb = Feedback((M.DECELERATE, M.YIELD), ps, 3.0, 5.0, "a pedestrian", "rule_based")
    got = feedback_conditioning(fb)
    want = encode_conditioning(fb.meta_actions, {n: getattr(ps, n) for n in STATE_NAMES})
    for k in ("meta", "state", "cond"):
        np.testing.assert_array_equal(got[k], want[k])
        assert got[k].dtype == np.float32
    np.testing.assert_array_equal(got["state"], ps.to_array().astype(np.float32))
    assert float(got["cond"]) == 1.0


def test_feedback_without_meta_actions_is_still_an_answer() -> None:
    got = feedback_conditioning(Feedback((), PlanningState(), None, 5.0))
    assert float(got["cond"]) == 1.0
    assert not got["meta"].any() and not got["state"].any()


def test_feedback_conditioning_of_none_is_no_answer() -> None:
    got = feedback_conditioning(None)
    want = encode_conditioning(None, None)
    for k in ("meta", "state", "cond"):
        np.testing.assert_array_equal(got[k], want[k])
    assert float(got["cond"]) == 0.0


# ------------------------------------------------------------------------ the reasoner


def test_reasoner_feedback_gives_meta_actions_and_every_planning_flag() -> None:
    fb = reasoner_feedback(straight_road_scene(), 4.0)
    assert fb is not None and fb.meta_actions
    assert all(isinstance(a, MetaAction) for a in fb.meta_actions)
    # and it encodes: every planning flag, the meta-actions multi-hot
    enc = feedback_conditioning(fb)
    assert float(enc["cond"]) == 1.0 and enc["meta"].sum() == len(set(fb.meta_actions))
    assert enc["state"].shape == (len(STATE_NAMES),)


def test_reasoner_feedback_sees_a_red_light() -> None:
    from hybrid_planner.types import TrafficLightState

    scene = straight_road_scene(v=10.0, light=TrafficLightState.RED, stop_x=30.0)
    fb = reasoner_feedback(scene, 4.0)
    assert fb is not None and fb.planning_state.red_light
    assert {M.STOP, M.DECELERATE, M.WAIT} & set(fb.meta_actions)
