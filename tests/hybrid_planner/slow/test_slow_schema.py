"""Answer schema: validation reasons, round trip, feedback and the JSON schema."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

from hybrid_planner.slow.schema import (
    ANSWER_FIELDS,
    ANSWER_JSON_SCHEMA,
    AnswerError,
    KeyObject,
    to_feedback,
    validate_answer,
)
from hybrid_planner.types import MetaAction, PlanningState


def good() -> dict[str, Any]:
    return {
        "scene": "two-lane road, a slow car ahead",
        "traffic_signs": ["speed limit 13.9 m/s"],
        "key_objects": [{"id": 12, "kind": "car", "behaviour": "slow, 20 m ahead"}],
        "planning_state": {"lead_vehicle_slow": True},
        "plan": ["DECELERATE", "KEEP_LANE"],
        "v_target": 5.0,
        "justification": "car 12 is slow",
    }


def test_valid_answer_round_trips() -> None:
    ans = validate_answer(good(), backend="test")
    assert ans.plan == (MetaAction.DECELERATE, MetaAction.KEEP_LANE)
    assert ans.key_objects == (KeyObject(12, "car", "slow, 20 m ahead"),)
    assert ans.planning_state.lead_vehicle_slow and not ans.planning_state.red_light
    assert ans.backend == "test"
    assert validate_answer(json.loads(json.dumps(ans.to_dict()))) == ans


def _with(**changes: Any) -> dict[str, Any]:
    obj = good()
    for k, v in changes.items():
        if v is KeyError:
            del obj[k]
        else:
            obj[k] = v
    return obj


@pytest.mark.parametrize(
    ("obj", "reason"),
    [
        ([1, 2], "not_object"),
        (_with(plan=KeyError), "missing_field"),
        (_with(v_target=KeyError), "missing_field"),
        (_with(scene=3), "bad_type"),
        (_with(traffic_signs="red"), "bad_type"),
        (_with(key_objects=[{"id": "twelve", "kind": "car", "behaviour": ""}]), "bad_type"),
        (_with(key_objects=[{"id": 12, "kind": "car"}]), "missing_field"),
        (_with(planning_state={"red_light": "yes"}), "bad_type"),
        (_with(planning_state=[True] * 10), "bad_type"),
        (_with(planning_state={"flying_car": True}), "unknown_flag"),
        (_with(plan=["FLY"]), "unknown_meta_action"),
        (_with(plan=[]), "empty_plan"),
        (_with(plan=[3]), "bad_type"),
        (_with(v_target=-1.0), "bad_v_target"),
        (_with(v_target=500.0), "bad_v_target"),
        (_with(v_target=math.inf), "bad_v_target"),
        (_with(v_target="fast"), "bad_type"),
        (_with(v_target=True), "bad_type"),
    ],
)
def test_validation_reasons(obj: Any, reason: str) -> None:
    with pytest.raises(AnswerError) as err:
        validate_answer(obj)
    assert err.value.reason_code == reason


def test_null_v_target_and_missing_flags_are_allowed() -> None:
    ans = validate_answer(_with(v_target=None, planning_state={}))
    assert ans.v_target is None
    assert ans.planning_state == PlanningState()


def test_to_feedback() -> None:
    fb = to_feedback(validate_answer(good(), backend="rule_based"), t_now=4.0, ttl=2.5)
    assert fb.meta_actions == (MetaAction.DECELERATE, MetaAction.KEEP_LANE)
    assert fb.expires_at == pytest.approx(6.5)
    assert fb.v_target == 5.0 and fb.source == "rule_based"
    assert fb.active(6.4) and not fb.active(6.5)


def test_json_schema_matches_vocabulary() -> None:
    json.dumps(ANSWER_JSON_SCHEMA)
    assert ANSWER_JSON_SCHEMA["required"] == list(ANSWER_FIELDS)
    props = ANSWER_JSON_SCHEMA["properties"]
    assert props["plan"]["items"]["enum"] == [a.value for a in MetaAction]
    assert set(props["planning_state"]["properties"]) == set(PlanningState.names())
