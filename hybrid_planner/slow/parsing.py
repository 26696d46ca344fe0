"""Tolerant parsing of raw back-end answers into a :class:`~hybrid_planner.slow.schema.SlowAnswer`.

Language models wrap JSON in prose and code fences, leave trailing commas, use single quotes or
Python literals, and write plans as sentences. :func:`extract_json` recovers the object where it
can do so unambiguously; :func:`simplify` maps common variations (key spellings, ``"yes"`` for
true, ``"5 m/s"``, ``"slow down, then stop"``) onto the schema; :func:`parse_answer` chains both
with :func:`~hybrid_planner.slow.schema.validate_answer`. Anything still ambiguous fails with an
:class:`~hybrid_planner.slow.schema.AnswerError` rather than being guessed.
"""

from __future__ import annotations

import ast
import json
import re
from typing import Any

from hybrid_planner.slow.schema import ANSWER_FIELDS, AnswerError, SlowAnswer, validate_answer
from hybrid_planner.types import MetaAction, PlanningState

_FENCE = re.compile(r"```(?:json|JSON)?\s*(.*?)```", re.DOTALL)
_TRAILING_COMMA = re.compile(r",(\s*[}\]])")


def _balanced_objects(text: str) -> list[str]:
    """Every top-level ``{...}`` span of ``text``, string-aware (both quote kinds)."""
    spans = []
    depth = 0
    start = -1
    quote: str | None = None
    escape = False
    for i, ch in enumerate(text):
        if quote is not None:
            if escape:
                escape = False
            elif ch == "\\":
                escape = True
            elif ch == quote:
                quote = None
            continue
        if ch == '"' or (ch == "'" and depth > 0 and _opens_single_quote(text, i)):
            quote = ch
        elif ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}" and depth > 0:
            depth -= 1
            if depth == 0:
                spans.append(text[start : i + 1])
    return spans


def _opens_single_quote(text: str, i: int) -> bool:
    """A ``'`` opens a string only after ``{ [ , :`` (so apostrophes in prose don't)."""
    j = i - 1
    while j >= 0 and text[j].isspace():
        j -= 1
    return j >= 0 and text[j] in "{[,:"


def _replace_outside_strings(text: str, mapping: dict[str, str]) -> str:
    """Replace bare words (``true``/``True``...) outside double-quoted strings."""
    out = []
    i = 0
    n = len(text)
    while i < n:
        ch = text[i]
        if ch in "\"'":
            j = i + 1
            while j < n and text[j] != ch:
                j += 2 if text[j] == "\\" else 1
            out.append(text[i : j + 1])
            i = j + 1
            continue
        m = re.match(r"[A-Za-z_]+", text[i:])
        if m:
            word = m.group(0)
            out.append(mapping.get(word, word))
            i += len(word)
            continue
        out.append(ch)
        i += 1
    return "".join(out)


def _loads(candidate: str) -> Any:
    """json.loads, then with trailing commas removed, then as a Python literal.

    Raises:
        ValueError: when none of them parses (also for nesting too deep for the decoders and
            for literals that are not data, e.g. ``{[1]: 2}``).
    """
    try:
        return _loads_unchecked(candidate)
    except (RecursionError, TypeError, MemoryError):
        raise ValueError("not JSON") from None


def _loads_unchecked(candidate: str) -> Any:
    try:
        return json.loads(candidate)
    except json.JSONDecodeError:
        pass
    fixed = _TRAILING_COMMA.sub(r"\1", candidate)
    try:
        return json.loads(fixed)
    except json.JSONDecodeError:
        pass
    fixed = _replace_outside_strings(fixed, {"True": "true", "False": "false", "None": "null"})
    try:
        return json.loads(fixed)
    except json.JSONDecodeError:
        pass
    # Single quotes: only as a Python literal, which either parses whole or not at all.
    py = _replace_outside_strings(fixed, {"true": "True", "false": "False", "null": "None"})
    try:
        value = ast.literal_eval(py)
    except (ValueError, SyntaxError):
        raise ValueError("not JSON") from None
    return value


def _answer_like(obj: dict[str, Any]) -> bool:
    """Whether a decoded object names at least one answer field (under any spelling)."""
    return any(_KEY_ALIASES.get(_norm_key(k)) in ANSWER_FIELDS for k in obj)


def extract_json(text: str) -> dict[str, Any]:
    """The JSON object in a raw answer.

    Tries the whole text, then the contents of ```` ```json ```` fences and every balanced
    ``{...}`` span. Each candidate may have trailing commas, Python literals (``True``/``None``)
    or single-quoted strings. Where the text holds more than one *different* object naming
    answer fields (a draft and a correction), the answer is ambiguous and rejected; otherwise
    the answer-like object (or the first object) is returned.

    Raises:
        AnswerError: ``not_json`` when nothing parses, ``not_object`` when the JSON found is not
            an object, ``ambiguous`` for several different answer objects.
    """
    if not isinstance(text, str):
        raise AnswerError("bad_type", f"raw answer: expected text, got {type(text).__name__}")
    stripped = text.strip()
    candidates = [stripped]
    candidates += [m.group(1).strip() for m in _FENCE.finditer(text)]
    for c in list(candidates):
        candidates += _balanced_objects(c)
    found_other: Any = None
    found: list[dict[str, Any]] = []
    for n, c in enumerate(candidates):
        if not c:
            continue
        try:
            value = _loads(c)
        except ValueError:
            continue
        if isinstance(value, dict):
            if n == 0:
                return value  # the whole text
            if value not in found:
                found.append(value)
            continue
        found_other = value if found_other is None else found_other
    answers = [v for v in found if _answer_like(v)]
    if len(answers) > 1:
        raise AnswerError(
            "ambiguous",
            f"{len(answers)} different answer objects in the text (a draft and a "
            "correction?): not guessing which one is meant",
        )
    if answers or found:
        return answers[0] if answers else found[0]
    if found_other is not None:
        raise AnswerError("not_object", f"JSON found, but it is a {type(found_other).__name__}")
    raise AnswerError("not_json", f"no JSON object in the answer ({stripped[:80]!r})")


# --------------------------------------------------------------------------------------------
# simplification

_KEY_ALIASES = {
    "scene": "scene",
    "scene_description": "scene",
    "description": "scene",
    "traffic_signs": "traffic_signs",
    "traffic_signs_and_lights": "traffic_signs",
    "traffic_lights": "traffic_signs",
    "signs": "traffic_signs",
    "key_objects": "key_objects",
    "objects": "key_objects",
    "planning_state": "planning_state",
    "state": "planning_state",
    "plan": "plan",
    "meta_actions": "plan",
    "actions": "plan",
    "v_target": "v_target",
    "target_speed": "v_target",
    "speed_target": "v_target",
    "justification": "justification",
    "reason": "justification",
    "reasoning": "justification",
    "backend": "backend",
}
# fields whose value steers the plan: two different spellings of one are ambiguous
_DECISIVE = frozenset({"plan", "planning_state", "v_target", "key_objects"})
_OBJECT_ALIASES = {
    "id": "id",
    "object_id": "id",
    "agent_id": "id",
    "kind": "kind",
    "type": "kind",
    "class": "kind",
    "behaviour": "behaviour",
    "behavior": "behaviour",
    "action": "behaviour",
}

# phrase -> meta-action; a clause must match exactly one action to be mapped
_PHRASES: tuple[tuple[MetaAction, re.Pattern[str]], ...] = (
    (
        MetaAction.LANE_CHANGE_LEFT,
        re.compile(
            r"\b(lane[ _-]?change[ _-]?(to[ _-]?the[ _-]?)?left|change[ _]lanes?[ _]"
            r"(to[ _](the[ _])?)?left|(move|merge|switch|change)[ _](in)?to[ _]the[ _]left[ _]lane)"
        ),
    ),
    (
        MetaAction.LANE_CHANGE_RIGHT,
        re.compile(
            r"\b(lane[ _-]?change[ _-]?(to[ _-]?the[ _-]?)?right|change[ _]lanes?[ _]"
            r"(to[ _](the[ _])?)?right|(move|merge|switch|change)[ _](in)?to[ _]the[ _]right[ _]"
            r"lane)"
        ),
    ),
    (MetaAction.TURN_LEFT, re.compile(r"\bturn(ing)?[ _]left\b")),
    (MetaAction.TURN_RIGHT, re.compile(r"\bturn(ing)?[ _]right\b")),
    (MetaAction.GO_STRAIGHT, re.compile(r"\b(go(ing)?|drive|continue)[ _]straight\b")),
    (
        MetaAction.KEEP_LANE,
        re.compile(
            r"\b(keep[ _](the[ _]|current[ _]|your[ _])?lane|stay[ _]in[ _](the[ _])?lane"
            r"|lane[ _]keep)"
        ),
    ),
    (MetaAction.ACCELERATE, re.compile(r"\b(accelerat\w*|speed[ _]up)\b")),
    (MetaAction.DECELERATE, re.compile(r"\b(decelerat\w*|slow[ _]down|brak\w*|reduce[ _]speed)\b")),
    (MetaAction.STOP, re.compile(r"\b(stop|stopping|come[ _]to[ _]a[ _](full[ _])?stop|halt)\b")),
    (MetaAction.YIELD, re.compile(r"\b(yield\w*|give[ _]way)\b")),
    (MetaAction.WAIT, re.compile(r"\b(wait\w*)\b")),
)
# a negated clause ("do not stop", "no need to brake", "without stopping", "non-stop") is
# never mapped: the answer is rejected rather than read as the opposite action
_NEGATION = re.compile(
    r"\b(not|don'?t|doesn'?t|never|no[ _]need|without|avoid\w*|non|instead[ _]of|rather[ _]than)"
    r"\b|n't\b"
)
_CLAUSE_SPLIT = re.compile(r"\s*(?:,|;|\.|->|=>|\band then\b|\bthen\b|\band\b|\n)\s*")
_TRUE = {"true", "yes", "y", "1"}
_FALSE = {"false", "no", "n", "0", "none"}
_SPEED = re.compile(r"^\s*(-?\d+(?:\.\d+)?)\s*(m/s|mps|km/h|kmh|kph|mph)?\s*$", re.IGNORECASE)
_OBJECT_ID = re.compile(r"^\s*(?:[A-Za-z_ ]*?[ #_-])?(\d+)\s*$")


def _norm_key(key: Any) -> str:
    return re.sub(r"[^a-z0-9]+", "_", str(key).strip().lower()).strip("_")


def meta_actions_from_text(text: str) -> tuple[MetaAction, ...] | None:
    """Meta-actions named in ``text``, in order, or None when a clause is ambiguous or empty.

    ``"DECELERATE"`` or ``"slow down, then stop"`` map; ``"stop or turn left"`` (one clause, two
    actions), ``"drive nicely"`` (no action) and a clause with a negation (``"do not stop"``,
    ``"no need to brake"``, ``"without stopping"``) do not.
    """
    exact = text.strip().upper().replace(" ", "_").replace("-", "_")
    if exact in MetaAction.__members__:
        return (MetaAction[exact],)
    actions: list[MetaAction] = []
    for clause in _CLAUSE_SPLIT.split(text.strip().lower()):
        if not clause:
            continue
        c = clause.replace("-", " ")
        up = c.strip().upper().replace(" ", "_")
        if up in MetaAction.__members__:
            actions.append(MetaAction[up])
            continue
        # "stop line" and "stop sign" are nouns, not actions
        c = re.sub(r"\bstop[ _](lines?|signs?)\b", "", c)
        hits = [a for a, pat in _PHRASES if pat.search(c)]
        if len(hits) > 1 or (hits and _NEGATION.search(c)):
            return None
        if len(hits) == 1:
            actions.append(hits[0])
    return tuple(actions) if actions else None


def _simplify_plan(value: Any) -> Any:
    items = value if isinstance(value, list | tuple) else [value]
    if not all(isinstance(x, str) for x in items):
        return value
    out: list[str] = []
    for item in items:
        acts = meta_actions_from_text(item)
        if acts is None:
            out.append(item)  # left as is: validation reports it as unknown
        else:
            out.extend(a.value for a in acts)
    return out


def _simplify_flags(value: Any) -> Any:
    known = set(PlanningState.names())
    if isinstance(value, list | tuple) and all(isinstance(x, str) for x in value):
        # a list of the flags that are set
        return {_norm_key(x): True for x in value}
    if not isinstance(value, dict):
        return value
    out: dict[str, Any] = {}
    for k, v in value.items():
        key = _norm_key(k)
        if isinstance(v, str) and v.strip().lower() in _TRUE | _FALSE:
            v = v.strip().lower() in _TRUE
        elif isinstance(v, int) and not isinstance(v, bool) and v in (0, 1):
            v = bool(v)
        out[key if key in known else str(k)] = v
    return out


def _simplify_speed(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    if value.strip().lower() in ("", "null", "none", "n/a"):
        return None
    m = _SPEED.match(value)
    if not m:
        return value
    v = float(m.group(1))
    unit = (m.group(2) or "m/s").lower()
    if unit in ("km/h", "kmh", "kph"):
        v /= 3.6
    elif unit == "mph":
        v *= 0.44704
    return v


def _simplify_objects(value: Any) -> Any:
    if not isinstance(value, list | tuple):
        return value
    out: list[Any] = []
    for item in value:
        if not isinstance(item, dict):
            out.append(item)
            continue
        obj: dict[str, Any] = {}
        for k, v in item.items():
            obj[_OBJECT_ALIASES.get(_norm_key(k), str(k))] = v
        oid = obj.get("id")
        if isinstance(oid, str):
            m = _OBJECT_ID.match(oid)
            if m:
                obj["id"] = int(m.group(1))
        out.append(obj)
    return out


def simplify(obj: dict[str, Any]) -> dict[str, Any]:
    """Map common variations of an answer onto the schema (returns a new dict).

    Key spellings (``"Key Objects"``, ``"meta_actions"``, ``"behavior"``), flags as
    ``"yes"``/``"no"``/0/1 or as a list of set flag names, speeds as ``"18 km/h"``, object ids
    as ``"agent 12"``, traffic signs as one string, and plans written as sentences (each clause
    naming exactly one meta-action). Values it cannot map unambiguously are left unchanged so
    that validation reports them.
    """
    out: dict[str, Any] = {}
    spelled: dict[str, str] = {}  # schema key -> the key of obj it was taken from
    for k, v in obj.items():
        key = _KEY_ALIASES.get(_norm_key(k), str(k))
        if key in out and out[key] != v and key in _DECISIVE:
            # two spellings of a field that steers the plan, with different values
            raise AnswerError("ambiguous", f"{spelled[key]!r} and {k!r} both give {key!r}")
        if key not in out or k == key:  # the schema's own spelling beats an alias
            out[key] = v
            spelled[key] = str(k)
    if isinstance(out.get("traffic_signs"), str):
        out["traffic_signs"] = [out["traffic_signs"]] if out["traffic_signs"].strip() else []
    if out.get("traffic_signs") is None and "traffic_signs" in out:
        out["traffic_signs"] = []
    if out.get("key_objects") is None and "key_objects" in out:
        out["key_objects"] = []
    if "plan" in out:
        out["plan"] = _simplify_plan(out["plan"])
    if "planning_state" in out:
        out["planning_state"] = _simplify_flags(out["planning_state"])
    if "v_target" in out:
        out["v_target"] = _simplify_speed(out["v_target"])
    if "key_objects" in out:
        out["key_objects"] = _simplify_objects(out["key_objects"])
    return out


def parse_answer(raw: str | dict[str, Any], backend: str = "") -> SlowAnswer:
    """Raw answer (text or decoded dict) -> validated :class:`SlowAnswer`.

    Raises:
        AnswerError: with the reason code of the first problem found.
    """
    obj = extract_json(raw) if isinstance(raw, str) else raw
    if not isinstance(obj, dict):
        raise AnswerError("not_object", f"expected a JSON object, got {type(obj).__name__}")
    return validate_answer(simplify(obj), backend=backend)


__all__ = ["extract_json", "meta_actions_from_text", "parse_answer", "simplify"]
