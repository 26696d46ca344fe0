"""Fast/slow switch: a pure decision over the reward distribution, with hysteresis and a budget.

Each cycle the planner passes the reward distribution of its candidates
(:class:`~hybrid_planner.reward.DistributionStats`), the Laplace scale ``b`` of the chosen
candidate's reward, whether a slow-pathway answer is still active, and the previous
:class:`SwitchMemory`. :func:`decide` returns whether to ask the slow pathway now, why, and the
next memory. It never mutates anything, so a decision can be replayed from a log.

Triggers, checked in this priority order (the first that fires names the cycle):

- ``all_infeasible``: no candidate is feasible with a finite score (no usable plan at all);
- ``low_reward``: the best reward is below ``tau_reward``;
- ``high_uncertainty``: the best candidate's Laplace scale ``b`` exceeds ``tau_uncertainty``;
- ``flat_distribution``: the softmax entropy of the rewards is above ``flat_entropy`` (the
  ranking cannot tell the candidates apart).

Hysteresis: the switch enters the *unsure* state after a trigger fired on ``n_enter``
consecutive cycles, and leaves it only after ``n_exit`` consecutive cycles without any. Only an
unsure switch asks, and only on a cycle on which a trigger fires; between two requests at least
``min_interval_s`` pass, and at most ``max_calls_per_window`` requests fall in any rolling
``budget_window_s`` window. While an answer
is active nothing is asked (``feedback_active``); when it expires while the switch is still
unsure it is renewed at once (``feedback_expired``), subject to the same interval and budget.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from hybrid_planner.reward import DistributionStats


class SwitchReason(StrEnum):
    """Why a cycle asked (or did not ask) the slow pathway; the value is what logs record."""

    LOW_REWARD = "low_reward"  # best reward below tau_reward
    HIGH_UNCERTAINTY = "high_uncertainty"  # Laplace scale of the best above tau_uncertainty
    FLAT_DISTRIBUTION = "flat_distribution"  # softmax entropy above flat_entropy
    ALL_INFEASIBLE = "all_infeasible"  # no candidate is feasible with a finite score
    FEEDBACK_EXPIRED = "feedback_expired"  # the active answer ran out while still unsure
    CONFIDENT = "confident"  # no trigger and not unsure: no ask
    BUDGET_EXHAUSTED = "budget_exhausted"  # wanted to ask, the rolling-window budget is used
    HYSTERESIS_HOLD = "hysteresis_hold"  # a trigger fired but hysteresis/min interval holds it
    FEEDBACK_ACTIVE = "feedback_active"  # an answer is still valid: no ask


# Triggers in priority order; the first that fires names the cycle.
TRIGGERS: tuple[SwitchReason, ...] = (
    SwitchReason.ALL_INFEASIBLE,
    SwitchReason.LOW_REWARD,
    SwitchReason.HIGH_UNCERTAINTY,
    SwitchReason.FLAT_DISTRIBUTION,
)


@dataclass(frozen=True, slots=True)
class SwitchConfig:
    """Thresholds of the switch. Reward values are in the units of ``reward.combine``.

    The reward thresholds are first settings from synthetic highway scenes (docs/reward.md),
    not yet tuned in closed loop; the budget bounds the ask rate whatever they are.
    """

    tau_reward: float = -20.0  # [reward] best reward below this triggers low_reward
    tau_uncertainty: float = 10.0  # [reward] Laplace scale b of the best above this triggers
    temperature: float = 0.5  # [reward] softmax temperature of reward.distribution_stats
    flat_entropy: float = 0.95  # [-] normalised softmax entropy above this triggers (in [0, 1])
    n_enter: int = 3  # [cycles] consecutive triggered cycles to enter the unsure state
    n_exit: int = 5  # [cycles] consecutive untriggered cycles to leave the unsure state
    min_interval_s: float = 2.0  # [s] least time between two slow-pathway requests
    max_calls_per_window: int = 10  # [-] most requests in any rolling budget window
    budget_window_s: float = 60.0  # [s] length of the rolling budget window

    def __post_init__(self) -> None:
        if not math.isfinite(self.tau_reward):
            raise ValueError(f"SwitchConfig.tau_reward: must be finite, got {self.tau_reward}")
        if not (math.isfinite(self.tau_uncertainty) and self.tau_uncertainty >= 0.0):
            raise ValueError(
                f"SwitchConfig.tau_uncertainty: must be finite and >= 0, got {self.tau_uncertainty}"
            )
        if not (math.isfinite(self.temperature) and self.temperature > 0.0):
            raise ValueError(f"SwitchConfig.temperature: must be > 0, not {self.temperature}")
        if not 0.0 <= self.flat_entropy <= 1.0:
            raise ValueError(
                f"SwitchConfig.flat_entropy: must be in [0, 1], got {self.flat_entropy}"
            )
        for name, least in (("n_enter", 1), ("n_exit", 1), ("max_calls_per_window", 0)):
            value = getattr(self, name)
            # numpy integers are ints here (a config built from arrays); bools are not
            if isinstance(value, bool | np.bool_) or not (
                isinstance(value, int | np.integer) and value >= least
            ):
                raise ValueError(f"SwitchConfig.{name}: must be an int >= {least}, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not (math.isfinite(self.min_interval_s) and self.min_interval_s >= 0.0):
            raise ValueError(
                f"SwitchConfig.min_interval_s: must be >= 0, got {self.min_interval_s}"
            )
        if not (math.isfinite(self.budget_window_s) and self.budget_window_s > 0.0):
            raise ValueError(
                f"SwitchConfig.budget_window_s: must be > 0, got {self.budget_window_s}"
            )


@dataclass(frozen=True, slots=True)
class SwitchMemory:
    """What the switch remembers between cycles (kept in the planner's memory object).

    Attributes:
        unsure: whether the switch is in the unsure state (it asks only then).
        trigger_streak: consecutive cycles, up to now, on which a trigger fired.
        clear_streak: consecutive cycles, up to now, on which no trigger fired.
        last_trigger: the most recent trigger that fired, or None.
        request_times: [s] times of the requests inside the current budget window, oldest first.
        last_request_t: [s] time of the latest request ever, ``-inf`` if none.
        feedback_was_active: whether an answer was active on the previous cycle.
        renew_pending: an answer expired while unsure and has not been renewed yet.
        last_t: [s] time of the previous cycle, ``-inf`` before the first; the next cycle's
            ``t`` must not be earlier.
    """

    unsure: bool = False
    trigger_streak: int = 0
    clear_streak: int = 0
    last_trigger: SwitchReason | None = None
    request_times: tuple[float, ...] = ()
    last_request_t: float = -math.inf
    feedback_was_active: bool = False
    renew_pending: bool = False
    last_t: float = -math.inf


@dataclass(frozen=True, slots=True)
class SwitchDecision:
    """Outcome of one cycle: ask the slow pathway or not, and why."""

    ask_slow: bool
    reason: SwitchReason


def trigger(
    stats: DistributionStats, uncertainty_best: float, config: SwitchConfig
) -> SwitchReason | None:
    """The first trigger that fires on this cycle's reward distribution, or None.

    Args:
        stats: reward distribution of this cycle's candidates.
        uncertainty_best: [reward] Laplace scale b of the best candidate's reward, >= 0, or NaN
            when it could not be estimated (then it counts as high).
        config: thresholds.

    Returns:
        One of :data:`TRIGGERS`, or None when the fast pathway is confident.

    Raises:
        ValueError: for a negative ``uncertainty_best`` (a scale is >= 0; ``-inf`` included).
    """
    if uncertainty_best < 0.0:
        raise ValueError(
            f"trigger: uncertainty_best is a Laplace scale, must be >= 0 (or NaN when it "
            f"could not be estimated), got {uncertainty_best}"
        )
    if stats.share_infeasible >= 1.0 or not math.isfinite(stats.best):
        return SwitchReason.ALL_INFEASIBLE
    if stats.best < config.tau_reward:
        return SwitchReason.LOW_REWARD
    # NaN uncertainty means it could not be estimated: treat it as high, never as confident.
    if not uncertainty_best <= config.tau_uncertainty:
        return SwitchReason.HIGH_UNCERTAINTY
    if stats.entropy > config.flat_entropy:
        return SwitchReason.FLAT_DISTRIBUTION
    return None


def decide(
    stats: DistributionStats,
    uncertainty_best: float,
    memory: SwitchMemory,
    t: float,
    feedback_active: bool,
    config: SwitchConfig,
) -> tuple[SwitchDecision, SwitchMemory]:
    """Decide whether this cycle asks the slow pathway.

    Args:
        stats: reward distribution of this cycle's candidates (``reward.distribution_stats``).
        uncertainty_best: [reward] Laplace scale b of the best candidate's reward, >= 0 or NaN
            (see :func:`trigger`).
        memory: the switch's memory after the previous cycle (``SwitchMemory()`` at reset).
        t: [s] scene time of this cycle; must not decrease between cycles (checked against
            ``memory.last_t``).
        feedback_active: whether a slow-pathway answer is still valid at ``t``.
        config: thresholds, hysteresis and budget.

    Returns:
        The decision with its reason, and the memory to pass to the next cycle.
    """
    if not math.isfinite(t):
        raise ValueError(f"decide: t must be finite, got {t}")
    last = max(memory.last_t, memory.last_request_t)
    if t < last:
        raise ValueError(f"decide: time went backwards ({t} < {last}, the previous cycle's)")
    fired = trigger(stats, uncertainty_best, config)

    # Hysteresis counters run every cycle, also while an answer is active, so that the state
    # at expiry reflects the recent cycles.
    if fired is not None:
        trigger_streak, clear_streak = memory.trigger_streak + 1, 0
        last_trigger: SwitchReason | None = fired
    else:
        trigger_streak, clear_streak = 0, memory.clear_streak + 1
        last_trigger = memory.last_trigger
    unsure = memory.unsure
    if not unsure and trigger_streak >= config.n_enter:
        unsure = True
    elif unsure and clear_streak >= config.n_exit:
        unsure = False

    expired_now = memory.feedback_was_active and not feedback_active
    renew = unsure and not feedback_active and (memory.renew_pending or expired_now)
    window_start = t - config.budget_window_s
    requests = tuple(r for r in memory.request_times if r > window_start)
    nxt = replace(
        memory,
        unsure=unsure,
        trigger_streak=trigger_streak,
        clear_streak=clear_streak,
        last_trigger=last_trigger,
        request_times=requests,
        feedback_was_active=feedback_active,
        renew_pending=renew,
        last_t=t,
    )

    if feedback_active:
        return SwitchDecision(False, SwitchReason.FEEDBACK_ACTIVE), nxt
    if renew:
        want = SwitchReason.FEEDBACK_EXPIRED
    elif fired is None:
        # Not triggered now (also while an unsure switch counts down n_exit): nothing to ask.
        return SwitchDecision(False, SwitchReason.CONFIDENT), nxt
    elif not unsure:
        # Triggered, but not yet on n_enter consecutive cycles.
        return SwitchDecision(False, SwitchReason.HYSTERESIS_HOLD), nxt
    else:
        want = fired
    if t - memory.last_request_t < config.min_interval_s:
        return SwitchDecision(False, SwitchReason.HYSTERESIS_HOLD), nxt
    if len(requests) >= config.max_calls_per_window:
        return SwitchDecision(False, SwitchReason.BUDGET_EXHAUSTED), nxt
    asked = replace(nxt, request_times=(*requests, t), last_request_t=t, renew_pending=False)
    return SwitchDecision(True, want), asked
