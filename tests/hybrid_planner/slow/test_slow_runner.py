"""Async runner: never blocks, next-cycle application, TTL, scene change, record/replay."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest
from slow_scenes import make_scene, straight_candidates

from hybrid_planner.slow.backends.rule_based import RuleBasedBackend
from hybrid_planner.slow.prompts import Prompt
from hybrid_planner.slow.runner import AsyncSlowRunner, ReplayCache
from hybrid_planner.types import AgentKind, Feedback, MetaAction, Scene, TrafficLightState

LEAD = [(12, AgentKind.CAR, 25.0, 0.0, 0.0, 2.0)]


class Gated:
    """Rule-based answers released only when the test opens the gate (bounded wait)."""

    name = "gated"

    def __init__(self) -> None:
        self.gate = threading.Event()
        self.inner = RuleBasedBackend()

    def ask(self, prompt: Prompt, scene: Scene) -> dict[str, Any]:
        self.gate.wait(5.0)
        return self.inner.ask(prompt, scene)


class Broken:
    name = "broken"

    def ask(self, prompt: Prompt, scene: Scene) -> Any:
        raise ZeroDivisionError("boom")


def timed(fn: Any, *args: Any) -> tuple[Any, float]:
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def test_async_submit_and_poll_never_wait_for_the_backend() -> None:
    scene = make_scene(ego_v=15.0, specs=LEAD)
    backend = Gated()
    with AsyncSlowRunner(backend, ttl_s=2.0, timeout_s=5.0) as runner:
        ok, dt_submit = timed(runner.submit, scene, straight_candidates(scene), 0.0)
        assert ok and dt_submit < 5e-3
        fb, dt_poll = timed(runner.poll, 0.1, scene)
        assert fb is None and dt_poll < 5e-3
        # at most one request in flight: a second submit is skipped, not queued
        assert runner.submit(scene, None, 0.1) is False and runner.stats["skipped_busy"] == 1
        backend.gate.set()
        assert runner.wait(5.0)
        assert runner.poll(0.0, scene) is None  # same cycle as the request: not yet
        fb = runner.poll(0.2, scene)
        assert fb is not None and fb.meta_actions[0] == MetaAction.DECELERATE
        assert fb.expires_at == pytest.approx(2.0) and fb.source == "gated"
        assert runner.poll(1.9, scene) == fb
        assert runner.poll(2.0, scene) is None and runner.stats["expired"] == 1
        assert runner.discards.total == 0


def test_backend_exception_is_a_counted_discard() -> None:
    scene = make_scene()
    with AsyncSlowRunner(Broken()) as runner:
        assert runner.submit(scene, None, 0.0)
        assert runner.wait(5.0)
        assert runner.poll(0.1, scene) is None
        assert runner.discards.as_dict() == {"backend_error": 1}


def test_runner_timeout_discards_a_late_answer() -> None:
    scene = make_scene(ego_v=15.0, specs=LEAD)
    backend = Gated()
    with AsyncSlowRunner(backend, timeout_s=0.05) as runner:
        runner.submit(scene, None, 0.0)
        time.sleep(0.1)
        assert runner.poll(0.1, scene) is None
        assert runner.discards["timeout"] == 1
        backend.gate.set()
        assert runner.wait(5.0)
        assert runner.poll(0.2, scene) is None
        assert runner.discards.as_dict() == {"timeout": 1}  # counted once


def test_answer_dropped_when_the_scene_changes() -> None:
    scene = make_scene(ego_v=15.0, specs=LEAD)
    runner = AsyncSlowRunner(RuleBasedBackend(), ttl_s=10.0, max_scene_change=5.0, synchronous=True)
    runner.submit(scene, None, 0.0)
    assert runner.poll(0.1, make_scene(ego_v=15.0, ego_x=2.0, specs=LEAD)) is not None
    assert runner.poll(0.2, make_scene(ego_v=15.0, ego_x=6.0, specs=LEAD)) is None
    assert runner.discards.as_dict() == {"scene_changed": 1}
    runner.submit(scene, None, 1.0)
    assert runner.poll(1.1, make_scene(ego_v=15.0)) is None  # lead 12 vanished
    assert runner.discards["key_object_vanished"] == 1


def test_stale_answer_is_dropped() -> None:
    scene = make_scene()
    runner = AsyncSlowRunner(RuleBasedBackend(), ttl_s=1.0, synchronous=True)
    runner.submit(scene, None, 0.0)
    assert runner.poll(1.5, scene) is None
    assert runner.discards.as_dict() == {"stale": 1}


def drive(runner: AsyncSlowRunner, n: int = 12) -> list[Feedback | None]:
    """A short synthetic run: ego approaches a red light behind a slow lead, asks every cycle."""
    out: list[Feedback | None] = []
    for i in range(n):
        t = 0.5 * i
        light = TrafficLightState.RED if i < 6 else TrafficLightState.GREEN
        specs = LEAD if i % 4 != 3 else []  # the lead is sometimes occluded
        scene = make_scene(ego_v=10.0, ego_x=2.0 * i, light=light, stop_x=60.0, specs=specs, t=t)
        out.append(runner.poll(t, scene))
        runner.submit(scene, straight_candidates(scene, k=2, dy=2.0), t)
    return out


def test_replay_reproduces_a_recorded_run_exactly(tmp_path: Path) -> None:
    path = tmp_path / "slow.jsonl"
    rec = AsyncSlowRunner(
        RuleBasedBackend(), ttl_s=1.0, cache=ReplayCache(path, "record"), synchronous=True
    )
    recorded = drive(rec)
    assert sum(fb is not None for fb in recorded) >= 8
    assert len(ReplayCache(path, "replay")) == 12
    rep = AsyncSlowRunner(None, ttl_s=1.0, cache=ReplayCache(path, "replay"), synchronous=True)
    replayed = drive(rep)
    assert replayed == recorded
    assert rep.discards.as_dict() == rec.discards.as_dict()
    assert rep.stats == rec.stats


def test_replay_of_an_unknown_prompt_is_a_cache_miss(tmp_path: Path) -> None:
    path = tmp_path / "slow.jsonl"
    path.write_text("")
    runner = AsyncSlowRunner(None, cache=ReplayCache(path, "replay"), synchronous=True)
    scene = make_scene()
    runner.submit(scene, None, 0.0)
    assert runner.poll(0.1, scene) is None
    assert runner.discards.as_dict() == {"cache_miss": 1}
    with pytest.raises(ValueError):
        AsyncSlowRunner(None)  # a back end is needed unless replaying


class Fixed:
    """Always the same raw answer (possibly garbage)."""

    name = "fixed"

    def __init__(self, raw: Any) -> None:
        self.raw = raw

    def ask(self, prompt: Prompt, scene: Scene) -> Any:
        return self.raw


GOOD = (
    '{"scene":"s","traffic_signs":[],"key_objects":[],"planning_state":{},'
    '"plan":["KEEP_LANE"],"v_target":10,"justification":"j"}'
)


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (
            GOOD.replace(
                '"key_objects":[]', '"key_objects":[{"id":NaN,"kind":"c","behaviour":"b"}]'
            ),
            "bad_type",
        ),
        (
            GOOD.replace(
                '"key_objects":[]', '"key_objects":[{"id":Infinity,"kind":"c","behaviour":"b"}]'
            ),
            "bad_type",
        ),
        (GOOD.replace('"v_target":10', '"v_target":' + "9" * 400), "bad_v_target"),
        ("[" * 50000 + "]" * 50000, "not_json"),
        ("{[1]: 2}", "not_json"),
        (None, "not_json"),
    ],
)
@pytest.mark.parametrize("synchronous", [True, False])
def test_garbage_answers_are_counted_never_raised(raw: Any, reason: str, synchronous: bool) -> None:
    """Answers that made the parser raise something other than AnswerError (ValueError on a NaN
    id, OverflowError, RecursionError, TypeError, an assert on None) escaped submit() in sync
    mode and killed the worker thread in async mode, uncounted."""
    scene = make_scene(ego_v=10.0)
    errors: list[str] = []
    old_hook = threading.excepthook
    threading.excepthook = lambda a: errors.append(a.exc_type.__name__)
    try:
        with AsyncSlowRunner(Fixed(raw), synchronous=synchronous) as runner:
            assert runner.submit(scene, straight_candidates(scene), 0.0)
            assert runner.wait(5.0)
            assert runner.discards.as_dict() == {reason: 1}
            assert runner.poll(0.1, scene) is None
            assert runner._thread is not None and runner._thread.is_alive()
    finally:
        threading.excepthook = old_hook
    assert errors == []


def test_sync_submit_waits_at_most_the_timeout() -> None:
    """Sync mode ran the back end inside submit() without a deadline: a hung back end blocked
    the planner's cycle for as long as it took."""
    scene = make_scene(ego_v=15.0, specs=LEAD)
    backend = Gated()
    runner = AsyncSlowRunner(backend, timeout_s=0.2, synchronous=True)
    ok, took = timed(runner.submit, scene, None, 0.0)
    assert ok and 0.15 < took < 1.0
    assert runner.discards.as_dict() == {"timeout": 1}
    assert runner.submit(scene, None, 0.1) is False  # the abandoned call still holds the slot
    backend.gate.set()
    assert runner.wait(5.0)
    assert runner.poll(0.2, scene) is None  # its late answer is not applied
    assert runner.discards.as_dict() == {"timeout": 1}
    # a prompt answer within the timeout is waited for (deterministic runs)
    runner.submit(scene, None, 1.0)
    assert runner.poll(1.1, scene) is not None
    runner.close()


def test_close_does_not_wait_for_a_hung_call() -> None:
    backend = Gated()
    runner = AsyncSlowRunner(backend)
    runner.submit(make_scene(), None, 0.0)
    _, took = timed(runner.close)
    assert took < 0.5
    backend.gate.set()


@pytest.mark.parametrize("name", ["ttl_s", "timeout_s", "max_scene_change"])
@pytest.mark.parametrize("value", [float("nan"), float("inf"), 0.0, -1.0])
def test_runner_rejects_unusable_times(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=name):
        AsyncSlowRunner(RuleBasedBackend(), synchronous=True, **{name: value})
