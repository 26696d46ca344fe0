"""The rule-based back end on synthetic scenes."""

from __future__ import annotations

import pytest
from slow_scenes import make_scene

from hybrid_planner.slow.backends import available_backends, make_backend
from hybrid_planner.slow.backends.rule_based import RuleBasedBackend
from hybrid_planner.slow.consistency import check_consistency
from hybrid_planner.slow.parsing import parse_answer
from hybrid_planner.slow.schema import SlowAnswer
from hybrid_planner.types import AgentKind, MetaAction, Scene, TrafficLightState

K = AgentKind
M = MetaAction


def answer(scene: Scene) -> SlowAnswer:
    raw = RuleBasedBackend().ask(None, scene)
    ans = parse_answer(raw)
    check_consistency(ans, scene)  # its own answers are always consistent
    assert "rule-based" in ans.scene.lower() and "not a vlm" in ans.justification.lower()
    assert ans.backend == "rule_based"
    return ans


def on(ans: SlowAnswer) -> set[str]:
    return {n for n in ans.planning_state.names() if getattr(ans.planning_state, n)}


def test_registry_default_is_rule_based() -> None:
    assert {"rule_based", "openai", "transformers"} <= set(available_backends())
    assert isinstance(make_backend(), RuleBasedBackend)
    with pytest.raises(KeyError, match="rule_based"):
        make_backend("nope")


def test_empty_road_keeps_lane() -> None:
    ans = answer(make_scene(ego_v=30.0))
    assert ans.plan == (M.KEEP_LANE,)
    assert on(ans) == set() and ans.key_objects == ()
    assert ans.v_target == pytest.approx(30.0)


def test_empty_road_below_the_limit_accelerates_towards_it() -> None:
    ans = answer(make_scene(ego_v=5.0, speed_limit=13.9))
    assert ans.plan == (M.ACCELERATE, M.KEEP_LANE) and ans.v_target == pytest.approx(13.9)
    assert "speed limit 13.9 m/s" in ans.traffic_signs


def test_red_light_stops_and_cites_the_light() -> None:
    ans = answer(make_scene(ego_v=10.0, light=TrafficLightState.RED, stop_x=30.0))
    assert ans.plan == (M.STOP,) and ans.v_target == 0.0
    assert {"red_light", "stop_line_ahead"} <= on(ans)
    assert "traffic light 7" in ans.justification
    assert any("traffic light 7 red" in s for s in ans.traffic_signs)


def test_green_light_does_not_stop() -> None:
    ans = answer(make_scene(ego_v=10.0, light=TrafficLightState.GREEN))
    assert M.STOP not in ans.plan and "red_light" not in on(ans)


def test_yellow_light_too_close_to_stop_is_cleared() -> None:
    ans = answer(make_scene(ego_v=15.0, light=TrafficLightState.YELLOW, stop_x=10.0))
    assert M.STOP not in ans.plan
    ans = answer(make_scene(ego_v=15.0, light=TrafficLightState.YELLOW, stop_x=60.0))
    assert ans.plan == (M.STOP,)


def test_stop_sign_stops_then_lets_go_once_stopped() -> None:
    assert answer(make_scene(ego_v=8.0, light=None, stop_x=20.0)).plan == (M.STOP,)
    ans = answer(make_scene(ego_v=0.0, light=None, stop_x=4.0))
    assert M.STOP not in ans.plan and "stop_line_ahead" in on(ans)


def test_red_light_behind_the_ego_is_ignored() -> None:
    ans = answer(make_scene(ego_v=10.0, light=TrafficLightState.RED, stop_x=-10.0))
    assert M.STOP not in ans.plan and "red_light" not in on(ans)


def test_slow_lead_decelerates_and_cites_its_id() -> None:
    ans = answer(make_scene(ego_v=15.0, specs=[(12, K.CAR, 25.0, 0.2, 0.0, 2.0)]))
    assert ans.plan[0] == M.DECELERATE
    assert "lead_vehicle_slow" in on(ans)
    assert [o.id for o in ans.key_objects] == [12] and "12" in ans.justification
    assert ans.v_target == pytest.approx(2.0)


def test_slow_lead_with_free_left_lane_is_overtaken() -> None:
    ans = answer(make_scene(ego_v=15.0, n_lanes=2, specs=[(12, K.CAR, 25.0, 0.0, 0.0, 2.0)]))
    assert ans.plan == (M.LANE_CHANGE_LEFT,)
    busy = make_scene(
        ego_v=15.0,
        n_lanes=2,
        specs=[(12, K.CAR, 25.0, 0.0, 0.0, 2.0), (13, K.CAR, 5.0, 3.5, 0, 15)],
    )
    assert answer(busy).plan[0] == M.DECELERATE


def test_fast_lead_is_not_cited() -> None:
    ans = answer(make_scene(ego_v=20.0, specs=[(12, K.CAR, 40.0, 0.0, 0.0, 21.0)]))
    assert "lead_vehicle_slow" not in on(ans) and ans.key_objects == ()


def test_pedestrian_in_the_lane_yields() -> None:
    ans = answer(make_scene(ego_v=10.0, specs=[(3, K.PEDESTRIAN, 20.0, 0.5, 1.57, 1.0)]))
    assert "pedestrian_ahead" in on(ans) and ans.plan == (M.YIELD,) and ans.v_target == 0.0
    assert ans.key_objects[0].id == 3 and "3" in ans.justification


def test_pedestrian_about_to_cross_is_flagged() -> None:
    ans = answer(make_scene(ego_v=10.0, specs=[(3, K.PEDESTRIAN, 20.0, 4.5, -1.57, 1.4)]))
    assert "pedestrian_ahead" in on(ans) and "cross" in ans.key_objects[0].behaviour


def test_pedestrian_far_aside_is_ignored() -> None:
    ans = answer(make_scene(ego_v=10.0, specs=[(3, K.PEDESTRIAN, 20.0, 15.0, 0.0, 0.0)]))
    assert "pedestrian_ahead" not in on(ans)


def test_cyclist_nearby() -> None:
    ans = answer(make_scene(ego_v=10.0, specs=[(4, K.BICYCLE, 15.0, 0.5, 0.0, 4.0)]))
    assert "cyclist_nearby" in on(ans) and ans.plan[0] == M.DECELERATE
    assert ans.v_target == pytest.approx(5.0)


def test_blocked_lane_changes_lane_or_stops() -> None:
    ans = answer(make_scene(ego_v=10.0, n_lanes=2, specs=[(5, K.STATIC, 30.0, 0.0, 0.0, 0.0)]))
    assert "lane_blocked" in on(ans) and ans.plan == (M.LANE_CHANGE_LEFT,)
    ans = answer(make_scene(ego_v=10.0, n_lanes=1, specs=[(5, K.STATIC, 30.0, 0.0, 0.0, 0.0)]))
    assert "lane_blocked" in on(ans) and ans.plan == (M.STOP,) and ans.v_target == 0.0
    ans = answer(
        make_scene(ego_v=10.0, n_lanes=2, ego_lane=1, specs=[(5, K.CAR, 30.0, 3.5, 0.0, 0.0)])
    )
    assert ans.plan == (M.LANE_CHANGE_RIGHT,)


def test_queue_at_a_red_light_is_not_a_blocked_lane() -> None:
    scene = make_scene(
        ego_v=10.0, light=TrafficLightState.RED, stop_x=30.0, specs=[(6, K.CAR, 25.0, 0.0, 0, 0)]
    )
    ans = answer(scene)
    assert "lane_blocked" not in on(ans) and ans.plan == (M.STOP,)


def test_merging_traffic_from_the_left() -> None:
    ans = answer(make_scene(ego_v=20.0, n_lanes=2, specs=[(8, K.CAR, 10.0, 3.5, -0.2, 20.0)]))
    assert "merging_traffic" in on(ans) and ans.plan[0] == M.DECELERATE
    assert ans.key_objects[0].id == 8
    parallel = make_scene(ego_v=20.0, n_lanes=2, specs=[(8, K.CAR, 10.0, 3.5, 0.0, 20.0)])
    assert "merging_traffic" not in on(answer(parallel))


def test_oncoming_traffic() -> None:
    ans = answer(make_scene(ego_v=10.0, specs=[(9, K.CAR, 40.0, -3.5, 3.14159, 10.0)]))
    assert "oncoming_traffic" in on(ans) and ans.key_objects[0].id == 9
    ans = answer(make_scene(ego_v=10.0, specs=[(9, K.CAR, 40.0, 0.0, 3.14159, 10.0)]))
    assert ans.plan[0] == M.DECELERATE


def test_speed_limit_exceeded() -> None:
    ans = answer(make_scene(ego_v=20.0, speed_limit=13.9))
    assert "speed_limit_exceeded" in on(ans)
    assert ans.plan[0] == M.DECELERATE and ans.v_target == pytest.approx(13.9)


def test_lowest_target_speed_wins_and_answers_are_deterministic() -> None:
    scene = make_scene(
        ego_v=20.0,
        speed_limit=13.9,
        specs=[(12, K.CAR, 30.0, 0.0, 0.0, 3.0), (3, K.PEDESTRIAN, 80.0, 4.0, 0.0, 0.0)],
    )
    a, b = RuleBasedBackend().ask(None, scene), RuleBasedBackend().ask(None, scene)
    assert a == b
    ans = answer(scene)
    assert ans.v_target == pytest.approx(3.0)
    assert {"speed_limit_exceeded", "lead_vehicle_slow"} <= on(ans)


@pytest.mark.parametrize("x", [4.4, 3.5, 2.0])
def test_a_car_overlapping_the_ego_ahead_blocks_the_lane(x: float) -> None:
    """A stopped car whose box overlaps the ego's (centre 3.5 m ahead: 1 m into it) was not
    'ahead' (gap > -0.5 m) and the reasoner answered ACCELERATE on a clear road."""
    ans = answer(make_scene(ego_v=10.0, n_lanes=1, specs=[(5, K.CAR, x, 0.0, 0.0, 0.0)]))
    assert "lane_blocked" in on(ans) and ans.plan == (M.STOP,)
    assert [o.id for o in ans.key_objects] == [5]
