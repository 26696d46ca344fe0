"""Trust check of a schema-valid answer against the scene it was asked about.

An answer that cites objects the scene does not have, sees a red light where there is none,
changes into a lane that is not there or contradicts its own planning state is a hallucination:
:func:`check_consistency` raises :class:`ConsistencyError` with a reason code, the runner discards
the answer and counts the reason in a :class:`DiscardCounter`; nothing else changes.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

from hybrid_planner.slow.scene_query import ego_lane
from hybrid_planner.slow.schema import SlowAnswer
from hybrid_planner.types import MetaAction, Scene

#: Reason codes of :class:`ConsistencyError`.
CONSISTENCY_REASONS = (
    "unknown_object_id",  # a key object id is not among scene.agents.ids
    "phantom_red_light",  # red_light set but no stop line of the scene has a must-stop light
    "phantom_stop_line",  # stop_line_ahead set but the scene has no active stop line
    "missing_lane",  # LANE_CHANGE_* towards a side without a neighbour lane
    "contradiction",  # the plan contradicts itself or the planning state
    "v_target_over_limit",  # v_target far above the speed limit
)

_STOPPING = (MetaAction.STOP, MetaAction.WAIT, MetaAction.YIELD, MetaAction.DECELERATE)
_OPPOSITE = (
    (MetaAction.ACCELERATE, MetaAction.DECELERATE),
    (MetaAction.ACCELERATE, MetaAction.STOP),
    (MetaAction.LANE_CHANGE_LEFT, MetaAction.LANE_CHANGE_RIGHT),
    (MetaAction.TURN_LEFT, MetaAction.TURN_RIGHT),
)


class ConsistencyError(ValueError):
    """An answer contradicts the scene or itself.

    Attributes:
        reason_code: one of :data:`CONSISTENCY_REASONS`.
        message: detail naming what is wrong.
    """

    def __init__(self, reason_code: str, message: str) -> None:
        super().__init__(f"{reason_code}: {message}")
        self.reason_code = reason_code
        self.message = message


class DiscardCounter:
    """Thread-safe count of discarded answers per reason code."""

    def __init__(self) -> None:
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, reason: str, n: int = 1) -> None:
        """Count ``n`` discards for ``reason``."""
        with self._lock:
            self._counts[reason] = self._counts.get(reason, 0) + n

    def __getitem__(self, reason: str) -> int:
        with self._lock:
            return self._counts.get(reason, 0)

    def __iter__(self) -> Iterator[str]:
        return iter(self.as_dict())

    def __len__(self) -> int:
        return len(self.as_dict())

    @property
    def total(self) -> int:
        """All discards."""
        with self._lock:
            return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """A copy of the counts, sorted by reason."""
        with self._lock:
            return dict(sorted(self._counts.items()))

    def __repr__(self) -> str:
        return f"DiscardCounter({self.as_dict()})"


def check_consistency(answer: SlowAnswer, scene: Scene, speed_margin: float = 1.5) -> None:
    """Raise :class:`ConsistencyError` if ``answer`` contradicts ``scene`` or itself.

    Args:
        answer: a schema-valid answer.
        scene: the snapshot the question was asked about.
        speed_margin: [-] ``v_target`` above this x the speed limit (+ 2 m/s) is rejected.

    Raises:
        ConsistencyError: the first problem found, with its reason code.
    """
    known = {int(i) for i in scene.agents.ids}
    for obj in answer.key_objects:
        if obj.id not in known:
            raise ConsistencyError(
                "unknown_object_id", f"key object {obj.id} is not in the scene {sorted(known)}"
            )
    ps = answer.planning_state
    if ps.red_light and not any(
        sl.light is not None and sl.light.must_stop for sl in scene.stop_lines
    ):
        raise ConsistencyError("phantom_red_light", "red_light set, the scene has no red light")
    if ps.stop_line_ahead and not any(sl.active for sl in scene.stop_lines):
        raise ConsistencyError(
            "phantom_stop_line", "stop_line_ahead set, the scene has no active stop line"
        )
    plan = set(answer.plan)
    for want, side in (
        (MetaAction.LANE_CHANGE_LEFT, "left"),
        (MetaAction.LANE_CHANGE_RIGHT, "right"),
    ):
        if want not in plan:
            continue
        lane = ego_lane(scene)
        target = None if lane is None else getattr(lane, f"{side}_neighbor")
        if target is None or target not in {ln.id for ln in scene.lanes}:
            where = "the ego is on no lane" if lane is None else f"lane {lane.id} has none"
            raise ConsistencyError("missing_lane", f"{want.value}: no {side} neighbour ({where})")
    for a, b in _OPPOSITE:
        if a in plan and b in plan:
            raise ConsistencyError("contradiction", f"plan has both {a.value} and {b.value}")
    if MetaAction.ACCELERATE in plan and (
        (ps.red_light and ps.stop_line_ahead) or ps.pedestrian_ahead
    ):
        flag = "pedestrian_ahead" if ps.pedestrian_ahead else "red_light and stop_line_ahead"
        raise ConsistencyError("contradiction", f"ACCELERATE with {flag}")
    if ps.red_light and ps.stop_line_ahead and not plan & set(_STOPPING):
        raise ConsistencyError(
            "contradiction", "red_light and stop_line_ahead but the plan neither stops nor slows"
        )
    if answer.v_target is not None:
        limits = [scene.speed_limit]
        lane = ego_lane(scene)
        if lane is not None:
            limits.append(lane.speed_limit)
        limit = min(limits)
        if answer.v_target > speed_margin * limit + 2.0:
            raise ConsistencyError(
                "v_target_over_limit", f"v_target {answer.v_target} m/s, limit {limit} m/s"
            )
        if plan <= {MetaAction.STOP, MetaAction.WAIT} and answer.v_target > 0.5:
            raise ConsistencyError(
                "contradiction", f"plan only stops but v_target is {answer.v_target} m/s"
            )
