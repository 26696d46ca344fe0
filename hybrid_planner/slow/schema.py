"""One answer schema for every slow-pathway back end (docs/slow_pathway.md).

A back end answers five aspects — the scene, traffic signs and lights, key objects and their
behaviour, a binary planning state and a plan of meta-actions with a target speed and a
justification. :func:`validate_answer` turns a decoded JSON object into a :class:`SlowAnswer` or
raises :class:`AnswerError` with a machine-readable ``reason_code`` that the runner counts.
:data:`ANSWER_JSON_SCHEMA` is the same schema for servers that support structured output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hybrid_planner.types import Feedback, MetaAction, PlanningState

#: Highest target speed an answer may ask for [m/s] (250 km/h); anything above is nonsense.
V_TARGET_MAX = 70.0

#: Top-level fields every answer must have, in the order of the five questions.
ANSWER_FIELDS = (
    "scene",
    "traffic_signs",
    "key_objects",
    "planning_state",
    "plan",
    "v_target",
    "justification",
)

#: Reason codes of :class:`AnswerError` (the runner counts discards under these names).
REASON_CODES = (
    "not_json",  # no JSON object could be extracted from the raw answer
    "not_object",  # JSON, but the top level is not an object
    "missing_field",  # one of ANSWER_FIELDS (or a key object's id/kind/behaviour) is absent
    "bad_type",  # a field has the wrong JSON type
    "unknown_meta_action",  # a plan entry is not in the MetaAction vocabulary
    "unknown_flag",  # planning_state names a flag PlanningState does not have
    "empty_plan",  # the plan has no meta-action
    "bad_v_target",  # v_target is negative, non-finite or above V_TARGET_MAX
    "ambiguous",  # several different answers (objects in the text, or aliases of one field)
)


class AnswerError(ValueError):
    """A raw answer does not follow the schema.

    Attributes:
        reason_code: one of :data:`REASON_CODES` (parsing may add ``not_json``).
        message: human-readable detail naming the field.
    """

    def __init__(self, reason_code: str, message: str) -> None:
        super().__init__(f"{reason_code}: {message}")
        self.reason_code = reason_code
        self.message = message


@dataclass(frozen=True, slots=True)
class KeyObject:
    """An object the answer relies on.

    Attributes:
        id: agent id as in ``scene.agents.ids`` (the BEV table's first column).
        kind: what it is, free text (``"car"``, ``"pedestrian"``...).
        behaviour: what it does, free text (``"stopped 12 m ahead in the ego lane"``).
    """

    id: int
    kind: str
    behaviour: str


@dataclass(frozen=True, slots=True)
class SlowAnswer:
    """A schema-valid answer to the five questions.

    Attributes:
        scene: short description of the scene.
        traffic_signs: traffic signs and lights that apply to the ego.
        key_objects: objects the decision relies on.
        planning_state: the binary planning-state vector.
        plan: ordered meta-actions, at least one.
        v_target: [m/s] target speed, or None to leave the speed to the fast pathway.
        justification: why this plan; should cite key-object ids.
        backend: name of the back end that produced the answer (``"rule_based"``...).
    """

    scene: str
    traffic_signs: tuple[str, ...]
    key_objects: tuple[KeyObject, ...]
    planning_state: PlanningState
    plan: tuple[MetaAction, ...]
    v_target: float | None
    justification: str
    backend: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The answer as a JSON-ready dict that :func:`validate_answer` reads back unchanged."""
        return {
            "scene": self.scene,
            "traffic_signs": list(self.traffic_signs),
            "key_objects": [
                {"id": o.id, "kind": o.kind, "behaviour": o.behaviour} for o in self.key_objects
            ],
            "planning_state": {
                n: bool(getattr(self.planning_state, n)) for n in PlanningState.names()
            },
            "plan": [a.value for a in self.plan],
            "v_target": self.v_target,
            "justification": self.justification,
            "backend": self.backend,
        }


def _require_str(obj: dict[str, Any], name: str) -> str:
    value = obj[name]
    if not isinstance(value, str):
        raise AnswerError("bad_type", f"{name}: expected a string, got {type(value).__name__}")
    return value


def _require_list(obj: dict[str, Any], name: str) -> list[Any]:
    value = obj[name]
    if not isinstance(value, list | tuple):
        raise AnswerError("bad_type", f"{name}: expected a list, got {type(value).__name__}")
    return list(value)


def _is_integral(value: int | float) -> bool:
    """An int, or a finite float with an integral value (NaN / inf / 1e400 are not ids)."""
    if isinstance(value, int):
        return True
    return math.isfinite(value) and float(value).is_integer()


def _key_object(i: int, item: Any) -> KeyObject:
    if not isinstance(item, dict):
        raise AnswerError(
            "bad_type", f"key_objects[{i}]: expected an object, got {type(item).__name__}"
        )
    for name in ("id", "kind", "behaviour"):
        if name not in item:
            raise AnswerError("missing_field", f"key_objects[{i}].{name}")
    oid = item["id"]
    if isinstance(oid, bool) or not isinstance(oid, int | float) or not _is_integral(oid):
        raise AnswerError("bad_type", f"key_objects[{i}].id: expected an integer, got {oid!r}")
    for name in ("kind", "behaviour"):
        if not isinstance(item[name], str):
            raise AnswerError("bad_type", f"key_objects[{i}].{name}: expected a string")
    return KeyObject(id=int(oid), kind=item["kind"], behaviour=item["behaviour"])


def _planning_state(value: Any) -> PlanningState:
    if not isinstance(value, dict):
        raise AnswerError(
            "bad_type", f"planning_state: expected an object, got {type(value).__name__}"
        )
    known = set(PlanningState.names())
    flags: dict[str, bool] = {}
    for name, flag in value.items():
        if name not in known:
            raise AnswerError("unknown_flag", f"planning_state.{name} (known: {sorted(known)})")
        if not isinstance(flag, bool):
            raise AnswerError(
                "bad_type", f"planning_state.{name}: expected a boolean, got {flag!r}"
            )
        flags[name] = flag
    # Flags left out are False: a model that only lists what it sees still answers the question.
    return PlanningState(**flags)


def _plan(items: list[Any]) -> tuple[MetaAction, ...]:
    plan = []
    for i, item in enumerate(items):
        if not isinstance(item, str):
            raise AnswerError("bad_type", f"plan[{i}]: expected a string, got {item!r}")
        try:
            plan.append(MetaAction(item))
        except ValueError:
            raise AnswerError(
                "unknown_meta_action",
                f"plan[{i}]: {item!r} is not one of {[a.value for a in MetaAction]}",
            ) from None
    if not plan:
        raise AnswerError("empty_plan", "plan: at least one meta-action is required")
    return tuple(plan)


def _v_target(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise AnswerError("bad_type", f"v_target: expected a number or null, got {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an integer with hundreds of digits
        msg = f"v_target: a {len(str(value))}-digit number, not in [0, {V_TARGET_MAX}] m/s"
        raise AnswerError("bad_v_target", msg) from None
    if not math.isfinite(v) or v < 0.0 or v > V_TARGET_MAX:
        raise AnswerError("bad_v_target", f"v_target: {v} not in [0, {V_TARGET_MAX}] m/s")
    return v


def validate_answer(obj: Any, backend: str = "") -> SlowAnswer:
    """Check a decoded JSON answer against the schema.

    Extra top-level keys are ignored; planning-state flags left out are False. The ``backend``
    argument names the producer; an optional ``"backend"`` key in ``obj`` is used only when the
    argument is empty (a model cannot claim to be another back end).

    Args:
        obj: the decoded JSON object (a dict).
        backend: name of the back end, stored in the answer.

    Returns:
        The validated :class:`SlowAnswer`.

    Raises:
        AnswerError: with a ``reason_code`` from :data:`REASON_CODES`.
    """
    if not isinstance(obj, dict):
        raise AnswerError("not_object", f"expected a JSON object, got {type(obj).__name__}")
    for name in ANSWER_FIELDS:
        if name not in obj:
            raise AnswerError("missing_field", name)
    signs = _require_list(obj, "traffic_signs")
    for i, s in enumerate(signs):
        if not isinstance(s, str):
            raise AnswerError("bad_type", f"traffic_signs[{i}]: expected a string, got {s!r}")
    key_objects = tuple(_key_object(i, o) for i, o in enumerate(_require_list(obj, "key_objects")))
    src = obj.get("backend", backend)
    return SlowAnswer(
        scene=_require_str(obj, "scene"),
        traffic_signs=tuple(signs),
        key_objects=key_objects,
        planning_state=_planning_state(obj["planning_state"]),
        plan=_plan(_require_list(obj, "plan")),
        v_target=_v_target(obj["v_target"]),
        justification=_require_str(obj, "justification"),
        backend=backend or (src if isinstance(src, str) else ""),
    )


def to_feedback(answer: SlowAnswer, t_now: float, ttl: float) -> Feedback:
    """Turn an answer into the planner's :class:`~hybrid_planner.types.Feedback`.

    Args:
        answer: a validated (and consistency-checked) answer.
        t_now: [s] scene time the answer refers to (the request's snapshot time).
        ttl: [s] how long the answer stays valid.

    Returns:
        Feedback active until ``t_now + ttl``.
    """
    return Feedback(
        meta_actions=answer.plan,
        planning_state=answer.planning_state,
        v_target=answer.v_target,
        expires_at=float(t_now) + float(ttl),
        justification=answer.justification,
        source=answer.backend,
    )


def _answer_json_schema() -> dict[str, Any]:
    flags = {n: {"type": "boolean"} for n in PlanningState.names()}
    return {
        "type": "object",
        "additionalProperties": False,
        "required": list(ANSWER_FIELDS),
        "properties": {
            "scene": {"type": "string"},
            "traffic_signs": {"type": "array", "items": {"type": "string"}},
            "key_objects": {
                "type": "array",
                "items": {
                    "type": "object",
                    "additionalProperties": False,
                    "required": ["id", "kind", "behaviour"],
                    "properties": {
                        "id": {"type": "integer"},
                        "kind": {"type": "string"},
                        "behaviour": {"type": "string"},
                    },
                },
            },
            "planning_state": {
                "type": "object",
                "additionalProperties": False,
                "required": list(PlanningState.names()),
                "properties": flags,
            },
            "plan": {
                "type": "array",
                "minItems": 1,
                "items": {"type": "string", "enum": [a.value for a in MetaAction]},
            },
            "v_target": {"type": ["number", "null"], "minimum": 0.0, "maximum": V_TARGET_MAX},
            "justification": {"type": "string"},
        },
    }


#: JSON schema of an answer, for ``response_format={"type": "json_schema", ...}``.
ANSWER_JSON_SCHEMA: dict[str, Any] = _answer_json_schema()
