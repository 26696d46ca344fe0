"""Hallucinated or inconsistent answers are discarded with a counted reason."""

from __future__ import annotations

from typing import Any

import pytest
from slow_scenes import make_scene

from hybrid_planner.slow.consistency import ConsistencyError, DiscardCounter, check_consistency
from hybrid_planner.slow.prompts import Prompt
from hybrid_planner.slow.runner import AsyncSlowRunner
from hybrid_planner.slow.schema import validate_answer
from hybrid_planner.types import AgentKind, Scene, TrafficLightState


def raw(**changes: Any) -> dict[str, Any]:
    obj: dict[str, Any] = {
        "scene": "road",
        "traffic_signs": [],
        "key_objects": [{"id": 12, "kind": "car", "behaviour": "slow ahead"}],
        "planning_state": {"lead_vehicle_slow": True},
        "plan": ["DECELERATE", "KEEP_LANE"],
        "v_target": 3.0,
        "justification": "car 12 is slow",
    }
    obj.update(changes)
    return obj


SCENE = make_scene(ego_v=10.0, specs=[(12, AgentKind.CAR, 25.0, 0.0, 0.0, 3.0)])

HALLUCINATIONS = [
    (raw(key_objects=[{"id": 99, "kind": "car", "behaviour": "ghost"}]), "unknown_object_id"),
    (raw(planning_state={"red_light": True}, plan=["STOP"], v_target=0.0), "phantom_red_light"),
    (raw(planning_state={"stop_line_ahead": True}, plan=["STOP"], v_target=0), "phantom_stop_line"),
    (raw(plan=["LANE_CHANGE_LEFT"]), "missing_lane"),
    (raw(plan=["LANE_CHANGE_RIGHT"]), "missing_lane"),
    (raw(plan=["ACCELERATE", "DECELERATE"]), "contradiction"),
    (raw(planning_state={"pedestrian_ahead": True}, plan=["ACCELERATE"]), "contradiction"),
    (raw(plan=["STOP"], v_target=8.0), "contradiction"),
]


@pytest.mark.parametrize(("obj", "reason"), HALLUCINATIONS)
def test_hallucinations_are_caught(obj: dict[str, Any], reason: str) -> None:
    with pytest.raises(ConsistencyError) as err:
        check_consistency(validate_answer(obj), SCENE)
    assert err.value.reason_code == reason


def test_accelerate_at_a_red_light_contradicts_the_state() -> None:
    scene = make_scene(
        ego_v=10.0, light=TrafficLightState.RED, specs=[(12, AgentKind.CAR, 25, 0, 0, 3)]
    )
    red = {"red_light": True, "stop_line_ahead": True}
    for plan, reason in ((["ACCELERATE"], "contradiction"), (["KEEP_LANE"], "contradiction")):
        with pytest.raises(ConsistencyError) as err:
            check_consistency(validate_answer(raw(planning_state=red, plan=plan)), scene)
        assert err.value.reason_code == reason
    check_consistency(validate_answer(raw(planning_state=red, plan=["STOP"], v_target=0)), scene)


def test_lane_change_into_an_existing_lane_is_fine() -> None:
    scene = make_scene(ego_v=10.0, n_lanes=2, specs=[(12, AgentKind.CAR, 25.0, 0.0, 0.0, 3.0)])
    check_consistency(validate_answer(raw(plan=["LANE_CHANGE_LEFT"])), scene)
    with pytest.raises(ConsistencyError):
        check_consistency(validate_answer(raw(plan=["LANE_CHANGE_RIGHT"])), scene)


def test_target_speed_far_above_the_limit() -> None:
    scene = make_scene(ego_v=10.0, speed_limit=10.0, specs=[(12, AgentKind.CAR, 25, 0, 0, 3)])
    with pytest.raises(ConsistencyError) as err:
        check_consistency(validate_answer(raw(v_target=40.0)), scene)
    assert err.value.reason_code == "v_target_over_limit"


class Scripted:
    """Back end answering from a list, one answer per call."""

    name = "scripted"

    def __init__(self, answers: list[Any]) -> None:
        self.answers = list(answers)

    def ask(self, prompt: Prompt, scene: Scene) -> Any:
        return self.answers.pop(0)


def test_runner_discards_hallucinations_and_keeps_the_valid_feedback() -> None:
    good = raw()
    answers = [good] + [obj for obj, _ in HALLUCINATIONS]
    runner = AsyncSlowRunner(Scripted(answers), ttl_s=100.0, synchronous=True)
    runner.submit(SCENE, None, t=0.0)
    first = runner.poll(0.1, SCENE)
    assert first is not None and first.v_target == 3.0
    for i, _ in enumerate(HALLUCINATIONS):
        runner.submit(SCENE, None, t=0.1 * (i + 1))
        assert runner.poll(0.1 * (i + 2), SCENE) == first  # nothing else changes
    expected = DiscardCounter()
    for _, reason in HALLUCINATIONS:
        expected.add(reason)
    assert runner.discards.as_dict() == expected.as_dict()
    assert runner.discards.total == len(HALLUCINATIONS)
    assert runner.stats["accepted"] == 1
