"""The fast/slow switch: every reason on a constructed case, hysteresis, interval and budget."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid_planner.reward import DistributionStats, distribution_stats
from hybrid_planner.switching import (
    TRIGGERS,
    SwitchConfig,
    SwitchDecision,
    SwitchMemory,
    SwitchReason,
    decide,
    trigger,
)

DT = 0.1  # [s] cycle period of the runs below
CFG = SwitchConfig()
K = 18
YES = np.ones(K, dtype=bool)
NO = np.zeros(K, dtype=bool)

# a confident cycle: good best reward, clear winner, small uncertainty
TEMP = CFG.temperature
GOOD = distribution_stats(np.r_[-1.0, np.linspace(-8.0, -15.0, K - 1)], YES, NO, TEMP)
LOW = distribution_stats(np.r_[-50.0, np.linspace(-60.0, -90.0, K - 1)], YES, NO, TEMP)
FLAT = distribution_stats(np.full(K, -2.0) + np.linspace(0.0, 0.01, K), YES, NO, TEMP)
INFEASIBLE = distribution_stats(np.full(K, -3.0), NO, NO, TEMP)
B_LOW, B_HIGH = 0.1, 50.0


def run(
    cycles: list[tuple[DistributionStats, float, bool]],
    config: SwitchConfig = CFG,
    memory: SwitchMemory | None = None,
    t0: float = 0.0,
) -> tuple[list[SwitchDecision], SwitchMemory]:
    """Feed (stats, b_best, feedback_active) per cycle at DT spacing."""
    mem = SwitchMemory() if memory is None else memory
    out = []
    for i, (stats, b, active) in enumerate(cycles):
        dec, mem = decide(stats, b, mem, t0 + i * DT, active, config)
        out.append(dec)
    return out, mem


def test_stats_fixtures_are_what_they_claim() -> None:
    assert GOOD.entropy < CFG.flat_entropy and GOOD.best > CFG.tau_reward
    assert LOW.best < CFG.tau_reward
    assert FLAT.entropy > CFG.flat_entropy and FLAT.best > CFG.tau_reward
    assert INFEASIBLE.share_infeasible == 1.0


@pytest.mark.parametrize(
    ("stats", "b", "reason"),
    [
        (LOW, B_LOW, SwitchReason.LOW_REWARD),
        (GOOD, B_HIGH, SwitchReason.HIGH_UNCERTAINTY),
        (GOOD, math.nan, SwitchReason.HIGH_UNCERTAINTY),
        (FLAT, B_LOW, SwitchReason.FLAT_DISTRIBUTION),
        (INFEASIBLE, B_LOW, SwitchReason.ALL_INFEASIBLE),
    ],
)
def test_each_trigger_asks_after_n_enter_cycles(
    stats: DistributionStats, b: float, reason: SwitchReason
) -> None:
    assert trigger(stats, b, CFG) is reason
    decisions, mem = run([(stats, b, False)] * CFG.n_enter)
    assert [d.reason for d in decisions[:-1]] == [SwitchReason.HYSTERESIS_HOLD] * (CFG.n_enter - 1)
    assert not any(d.ask_slow for d in decisions[:-1])
    assert decisions[-1] == SwitchDecision(True, reason)
    assert mem.unsure and mem.request_times == ((CFG.n_enter - 1) * DT,)


def test_trigger_priority() -> None:
    # infeasible beats low reward beats uncertainty beats flatness
    assert trigger(INFEASIBLE, B_HIGH, CFG) is SwitchReason.ALL_INFEASIBLE
    low_flat = distribution_stats(np.full(K, -50.0), YES, NO, TEMP)
    assert trigger(low_flat, B_HIGH, CFG) is SwitchReason.LOW_REWARD
    assert trigger(FLAT, B_HIGH, CFG) is SwitchReason.HIGH_UNCERTAINTY
    assert TRIGGERS[0] is SwitchReason.ALL_INFEASIBLE


def test_confident_never_asks() -> None:
    decisions, mem = run([(GOOD, B_LOW, False)] * 50)
    assert all(d == SwitchDecision(False, SwitchReason.CONFIDENT) for d in decisions)
    assert not mem.unsure and mem.request_times == ()


def test_feedback_active_suppresses_asking_and_expiry_renews() -> None:
    cfg = dataclasses.replace(CFG, min_interval_s=0.0)
    # hard scene throughout; an answer is active from cycle 3 to cycle 9
    cycles = [(LOW, B_LOW, 3 <= i < 10) for i in range(12)]
    decisions, _ = run(cycles, cfg)
    reasons = [d.reason for d in decisions]
    assert reasons[:3] == [SwitchReason.HYSTERESIS_HOLD] * 2 + [SwitchReason.LOW_REWARD]
    assert reasons[3:10] == [SwitchReason.FEEDBACK_ACTIVE] * 7
    assert not any(d.ask_slow for d in decisions[3:10])
    assert decisions[10] == SwitchDecision(True, SwitchReason.FEEDBACK_EXPIRED)
    assert decisions[11] == SwitchDecision(True, SwitchReason.LOW_REWARD)


def test_expiry_while_confident_does_not_ask() -> None:
    decisions, _ = run([(GOOD, B_LOW, i < 5) for i in range(10)])
    assert [d.reason for d in decisions[5:]] == [SwitchReason.CONFIDENT] * 5


def test_expiry_held_by_the_interval_is_renewed_later() -> None:
    cfg = dataclasses.replace(CFG, min_interval_s=1.0)
    # enter unsure and ask at cycle 2; an answer arrives for cycles 3-4; the scene becomes
    # fine right away (no trigger), but the switch is still unsure when the answer expires
    cycles = [(LOW, B_LOW, False)] * 3 + [(GOOD, B_LOW, True)] * 2 + [(GOOD, B_LOW, False)] * 4
    decisions, _ = run(cycles, cfg)
    reasons = [d.reason for d in decisions]
    # cycle 5 (t=0.5) is < 1 s after the request at t=0.2: held, not forgotten
    assert reasons[5] is SwitchReason.HYSTERESIS_HOLD
    assert not decisions[5].ask_slow
    # n_exit = 5 clean cycles (3..7) end the unsure state before the interval has passed
    assert all(r is SwitchReason.CONFIDENT for r in reasons[8:])
    # with a shorter interval the renewal goes out as soon as allowed
    cfg2 = dataclasses.replace(CFG, min_interval_s=0.35, n_exit=20)
    decisions2, _ = run(cycles, cfg2)
    assert decisions2[6] == SwitchDecision(True, SwitchReason.FEEDBACK_EXPIRED)


def test_hysteresis_suppresses_flapping() -> None:
    # a trigger on every other cycle never reaches n_enter = 3 consecutive cycles
    cycles = [(LOW if i % 2 == 0 else GOOD, B_LOW, False) for i in range(600)]
    decisions, mem = run(cycles)
    assert not any(d.ask_slow for d in decisions)
    assert not mem.unsure
    assert {d.reason for d in decisions} == {
        SwitchReason.HYSTERESIS_HOLD,
        SwitchReason.CONFIDENT,
    }


def test_flapping_while_unsure_asks_at_most_once_per_interval() -> None:
    # enter unsure, then alternate: requests stay min_interval_s apart, never every other cycle
    warm = [(LOW, B_LOW, False)] * CFG.n_enter
    flap = [(LOW if i % 2 == 0 else GOOD, B_LOW, False) for i in range(200)]
    decisions, mem = run(warm + flap)
    asked = [i for i, d in enumerate(decisions) if d.ask_slow]
    assert mem.unsure  # n_exit = 5 clean cycles in a row never happen
    gaps = np.diff(np.array(asked) * DT)
    assert len(asked) >= 5
    assert np.all(gaps >= CFG.min_interval_s - 1e-9)
    # the alternating pattern would have asked on 100 of the 200 cycles without hysteresis
    assert len(asked) <= 1 + 200 * DT / CFG.min_interval_s


def test_unsure_state_is_left_after_n_exit_clean_cycles() -> None:
    cycles = [(LOW, B_LOW, False)] * CFG.n_enter + [(GOOD, B_LOW, False)] * CFG.n_exit
    _, mem = run(cycles[:-1])
    assert mem.unsure
    _, mem = run(cycles)
    assert not mem.unsure
    # and then a single trigger does not ask again
    dec, _ = decide(LOW, B_LOW, mem, 10.0, False, CFG)
    assert dec == SwitchDecision(False, SwitchReason.HYSTERESIS_HOLD)


def test_budget_caps_calls_per_rolling_minute() -> None:
    cfg = dataclasses.replace(CFG, min_interval_s=0.0, max_calls_per_window=7)
    n = int(150.0 / DT)  # 150 s of a permanently hard scene at 10 Hz
    decisions, _ = run([(LOW, B_LOW, False)] * n, cfg)
    times = np.array([i * DT for i, d in enumerate(decisions) if d.ask_slow])
    # at most 7 requests in any 60 s window (check every window that starts at a request)
    for t in times:
        in_window = np.sum((times >= t - 1e-9) & (times < t + cfg.budget_window_s - 1e-9))
        assert in_window <= 7
    # the budget is used fully, once per window, and the rest is reported as exhausted
    assert len(times) == 7 * 3
    assert sum(d.reason is SwitchReason.BUDGET_EXHAUSTED for d in decisions) == n - len(times) - 2
    assert decisions[9].reason is SwitchReason.BUDGET_EXHAUSTED


def test_min_interval_holds_requests() -> None:
    cfg = dataclasses.replace(CFG, n_enter=1, min_interval_s=1.0)
    decisions, _ = run([(LOW, B_LOW, False)] * 25, cfg)
    asked = [i for i, d in enumerate(decisions) if d.ask_slow]
    assert asked == [0, 10, 20]
    assert decisions[1].reason is SwitchReason.HYSTERESIS_HOLD


def test_decide_is_pure_and_replayable() -> None:
    mem0 = SwitchMemory()
    cycles = [(LOW, B_LOW, False)] * 4 + [(GOOD, B_HIGH, False)] * 3
    a, mem_a = run(cycles, memory=mem0)
    b, mem_b = run(cycles, memory=mem0)
    assert a == b and mem_a == mem_b
    assert mem0 == SwitchMemory()
    with pytest.raises(dataclasses.FrozenInstanceError):
        mem_a.unsure = False  # type: ignore[misc]
    with pytest.raises(ValueError, match="backwards"):
        decide(LOW, B_LOW, mem_a, 0.0, False, CFG)


def test_reason_values_are_the_logged_strings() -> None:
    assert {r.value for r in SwitchReason} == {
        "low_reward",
        "high_uncertainty",
        "flat_distribution",
        "all_infeasible",
        "feedback_expired",
        "confident",
        "budget_exhausted",
        "hysteresis_hold",
        "feedback_active",
    }
    assert SwitchReason.LOW_REWARD == "low_reward" and str(SwitchReason.LOW_REWARD) == "low_reward"


def test_bad_config_raises() -> None:
    with pytest.raises(ValueError, match="flat_entropy"):
        SwitchConfig(flat_entropy=1.5)
    with pytest.raises(ValueError, match="n_enter"):
        SwitchConfig(n_enter=0)


@settings(max_examples=80, deadline=None)
@given(
    pattern=st.lists(
        st.tuples(st.sampled_from(["good", "low", "flat", "unsure", "infeasible"]), st.booleans()),
        min_size=1,
        max_size=400,
    ),
    n_enter=st.integers(1, 4),
    n_exit=st.integers(1, 6),
    min_interval=st.sampled_from([0.0, 0.3, 2.0]),
    budget=st.integers(0, 6),
)
def test_interval_budget_and_reasons_hold_for_any_sequence(
    pattern: list[tuple[str, bool]], n_enter: int, n_exit: int, min_interval: float, budget: int
) -> None:
    cfg = SwitchConfig(
        n_enter=n_enter,
        n_exit=n_exit,
        min_interval_s=min_interval,
        max_calls_per_window=budget,
        budget_window_s=10.0,
    )
    table = {
        "good": (GOOD, B_LOW),
        "low": (LOW, B_LOW),
        "flat": (FLAT, B_LOW),
        "unsure": (GOOD, B_HIGH),
        "infeasible": (INFEASIBLE, B_LOW),
    }
    decisions, _ = run([(*table[name], active) for name, active in pattern], cfg)
    asked = np.array([i * DT for i, d in enumerate(decisions) if d.ask_slow])
    if asked.size > 1:
        assert np.all(np.diff(asked) >= min_interval - 1e-9)
    for t in asked:
        assert np.sum((asked >= t - 1e-9) & (asked < t + 10.0 - 1e-9)) <= budget
    for d, (_name, active) in zip(decisions, pattern, strict=True):
        if d.ask_slow:
            assert d.reason in (*TRIGGERS, SwitchReason.FEEDBACK_EXPIRED)
            assert not active
        if active:
            assert d.reason is SwitchReason.FEEDBACK_ACTIVE


def test_decide_rejects_a_non_finite_time() -> None:
    """t = NaN passed `t < last_request_t` and the interval test, so it asked past both."""
    with pytest.raises(ValueError, match="t must be finite"):
        decide(LOW, B_LOW, SwitchMemory(unsure=True), math.nan, False, CFG)
