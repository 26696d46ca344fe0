"""An answer that expires while the switch renews it holds until the renewal arrives
(``slow.renew_grace_s``): no cycle between two answers plans without one."""

from __future__ import annotations

from dataclasses import replace

from hybrid_planner.config import PlannerConfig, SlowConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.switching import SwitchMemory, SwitchReason
from hybrid_planner.types import Feedback, MetaAction, Pathway, PlanningState
from tests.scenes import straight_road_scene

FB = Feedback((MetaAction.KEEP_LANE,), PlanningState(), v_target=5.0, expires_at=3.0)


def _planner(grace: float = 1.0) -> HybridPlanner:
    # no slow runner: the test sets the answer and the switch's state itself
    return HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False, renew_grace_s=grace)))


def test_an_expired_answer_holds_while_the_switch_renews_it() -> None:
    p = _planner()
    p.set_feedback(FB)
    p.memory.switch = SwitchMemory(unsure=True)
    assert p._active_feedback(replace(straight_road_scene(), t=2.9)) is FB  # (active)
    assert p._active_feedback(replace(straight_road_scene(), t=3.5)) is FB  # held
    assert p._active_feedback(replace(straight_road_scene(), t=4.0)) is None  # grace over
    assert p.memory.feedback is None


def test_no_hold_when_the_switch_is_sure_or_without_grace() -> None:
    for unsure, grace in ((False, 1.0), (True, 0.0)):
        p = _planner(grace)
        p.set_feedback(FB)
        p.memory.switch = SwitchMemory(unsure=unsure)
        assert p._active_feedback(replace(straight_road_scene(), t=3.0)) is None


def test_a_held_answer_is_planned_with_and_counts_as_expired_for_the_switch() -> None:
    p = _planner()
    p.set_feedback(FB)
    # an unsure switch whose answer was active on the previous cycle
    p.memory.switch = SwitchMemory(unsure=True, feedback_was_active=True, last_t=2.9)
    result = p.plan(replace(straight_road_scene(), t=3.1))
    assert result.pathway == Pathway.FAST_WITH_FEEDBACK
    assert result.switch_reason == SwitchReason.FEEDBACK_EXPIRED.value and result.ask_slow


def test_renew_grace_is_checked() -> None:
    import pytest

    with pytest.raises(ValueError, match="renew_grace_s"):
        SlowConfig(renew_grace_s=-1.0)
