"""Tolerant parsing: JSON recovery and simplification of verbose answers."""

from __future__ import annotations

import json

import pytest

from hybrid_planner.slow.parsing import extract_json, meta_actions_from_text, parse_answer
from hybrid_planner.slow.schema import AnswerError
from hybrid_planner.types import MetaAction

ANSWER = {
    "scene": "a red light ahead; the driver's view is clear",
    "traffic_signs": ["red light 7"],
    "key_objects": [],
    "planning_state": {"red_light": True, "stop_line_ahead": True},
    "plan": ["STOP"],
    "v_target": 0.0,
    "justification": "light 7 is red",
}


def test_plain_and_fenced_json_with_prose() -> None:
    text = json.dumps(ANSWER)
    assert extract_json(text) == ANSWER
    wrapped = f"Sure! Here is my analysis.\n```json\n{text}\n```\nDrive safely."
    assert extract_json(wrapped) == ANSWER
    assert extract_json("The answer is " + text + " -- hope that helps {really}") == ANSWER


def test_trailing_commas_single_quotes_and_python_literals() -> None:
    text = """{'scene': 'red light', 'traffic_signs': ['red light 7',],
    'key_objects': [], 'planning_state': {'red_light': True, 'stop_line_ahead': True,},
    'plan': ['STOP'], 'v_target': 0.0, 'justification': "light 7 isn't green",}"""
    ans = parse_answer(text)
    assert ans.plan == (MetaAction.STOP,)
    assert ans.planning_state.red_light
    assert ans.justification == "light 7 isn't green"


def test_json_literals_inside_python_style_object() -> None:
    obj = extract_json("{'a': true, 'b': null, 'c': [1, 2,]}")
    assert obj == {"a": True, "b": None, "c": [1, 2]}


@pytest.mark.parametrize(
    "text", ["", "I think we should stop.", "{not json at all", "```json\n{'a': }\n```"]
)
def test_not_json(text: str) -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer(text)
    assert err.value.reason_code == "not_json"


def test_top_level_list_is_not_an_object() -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer("[1, 2, 3]")
    assert err.value.reason_code == "not_object"


@pytest.mark.parametrize(
    ("text", "actions"),
    [
        ("DECELERATE", (MetaAction.DECELERATE,)),
        ("lane change left", (MetaAction.LANE_CHANGE_LEFT,)),
        ("Slow down, then stop at the stop line.", (MetaAction.DECELERATE, MetaAction.STOP)),
        (
            "Change lanes to the left and then speed up",
            (MetaAction.LANE_CHANGE_LEFT, MetaAction.ACCELERATE),
        ),
        ("keep lane", (MetaAction.KEEP_LANE,)),
        ("give way to the pedestrian", (MetaAction.YIELD,)),
        ("turn-right", (MetaAction.TURN_RIGHT,)),
        ("stop or turn left", None),  # one clause, two actions: ambiguous
        ("drive nicely", None),
    ],
)
def test_meta_actions_from_text(text: str, actions: tuple[MetaAction, ...] | None) -> None:
    assert meta_actions_from_text(text) == actions


def test_verbose_answer_is_simplified() -> None:
    verbose = {
        "Scene Description": "urban road",
        "Traffic Signs": "none",
        "Key Objects": [{"object_id": "agent 12", "type": "car", "behavior": "braking"}],
        "Planning State": {"Lead Vehicle Slow": "yes", "red_light": "no", "lane_blocked": 0},
        "Meta Actions": "Slow down and keep the lane",
        "Target Speed": "18 km/h",
        "Reasoning": "car 12 brakes",
    }
    ans = parse_answer(verbose, backend="vlm")
    assert ans.plan == (MetaAction.DECELERATE, MetaAction.KEEP_LANE)
    assert ans.v_target == pytest.approx(5.0)
    assert ans.key_objects[0].id == 12 and ans.key_objects[0].behaviour == "braking"
    assert ans.planning_state.lead_vehicle_slow and not ans.planning_state.red_light
    assert ans.traffic_signs == ("none",)
    assert ans.backend == "vlm"


def test_flags_as_list_of_set_names() -> None:
    ans = parse_answer(dict(ANSWER, planning_state=["red_light", "stop line ahead"]))
    assert ans.planning_state.red_light and ans.planning_state.stop_line_ahead


def test_ambiguous_plan_is_not_guessed() -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer(dict(ANSWER, plan=["stop or turn left"]))
    assert err.value.reason_code == "unknown_meta_action"


def test_wrong_schema_still_fails_after_simplification() -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer('{"answer": "stop", "confidence": 0.9}')
    assert err.value.reason_code == "missing_field"


@pytest.mark.parametrize(
    "text",
    [
        "do not stop",
        "keep lane, do not stop",
        "don't accelerate",
        "never change lanes to the left",
        "no need to brake",
        "without stopping",
        "non-stop",
        "go straight, don't turn right",
        "avoid turning left",
    ],
)
def test_negated_actions_are_not_read_as_actions(text: str) -> None:
    """'Keep the lane and do not stop' was read as [KEEP_LANE, STOP]: the opposite action."""
    assert meta_actions_from_text(text) is None
    with pytest.raises(AnswerError) as err:
        parse_answer(dict(ANSWER, plan=[text]))
    assert err.value.reason_code == "unknown_meta_action"


def test_two_different_answers_in_one_text_are_ambiguous() -> None:
    """A draft and a correction: the first object used to win silently."""
    first = json.dumps(dict(ANSWER, plan=["ACCELERATE"], v_target=20.0))
    second = json.dumps(ANSWER)
    with pytest.raises(AnswerError) as err:
        parse_answer(f"First attempt: {first}\nCorrected answer: {second}")
    assert err.value.reason_code == "ambiguous"
    # the same object twice (prose and a fence) is not ambiguous, nor a non-answer object
    ans = parse_answer(f'{second}\n```json\n{second}\n```\nnote: {{"confidence": 0.9}}')
    assert ans.plan == (MetaAction.STOP,)


def test_two_spellings_of_a_plan_field_that_differ_are_ambiguous() -> None:
    with pytest.raises(AnswerError) as err:
        parse_answer(dict(ANSWER, actions=["ACCELERATE"]))
    assert err.value.reason_code == "ambiguous"
    # the same value twice, or two spellings of the free-text scene: the schema's own wins
    assert parse_answer(dict(ANSWER, actions=["STOP"])).plan == (MetaAction.STOP,)
    ans = parse_answer(dict(ANSWER, description="another text"))
    assert ans.scene == ANSWER["scene"]
