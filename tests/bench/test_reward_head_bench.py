"""The reward head's benchmark: its switch counts, reliability curve and figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.reward_head_bench import METHODS, _switch_counts, plot, reliability_curve
from learning.reward_head import constant_scale, evaluate_predictions
from tests.learning.test_reward_head import synthetic_reward_arrays


def test_switch_counts_sum_over_scenarios() -> None:
    table = {
        "scenarios": [
            {"slow_calls": 2, "steps": 10, "switch_reasons": {"confident": 8, "low_reward": 2}},
            {"slow_calls": 1, "steps": 5, "switch_reasons": {"confident": 5}},
            {"error": "unreadable"},  # a failed scenario counts nothing
        ]
    }
    got = _switch_counts(table)
    assert got == {
        "slow_calls": 3,
        "cycles": 15,
        "switch_reasons": {"confident": 13, "low_reward": 2},
    }


def test_reliability_curve_and_figure(tmp_path: Path) -> None:
    arrays = synthetic_reward_arrays(20, seed=3)
    n, k = arrays.data["cand_mask"].shape
    delta, b = np.zeros((n, k)), np.full((n, k), 0.5)
    b_const = np.full(n, constant_scale(arrays))
    rel = reliability_curve(arrays, delta, b, b_const)
    assert set(rel) == {"levels", *METHODS}
    for m in METHODS:  # coverage grows with the level and stays in [0, 1]
        cov = np.array(rel[m])
        assert np.all(np.diff(cov) >= 0.0) and cov.min() >= 0.0 and cov.max() <= 1.0
    # the curve's 50 % point is evaluate_predictions' 50 % coverage
    pooled = evaluate_predictions(arrays, delta, b, b_const)
    i = rel["levels"].index(0.5)
    for m in METHODS:
        assert abs(rel[m][i] - pooled[m]["coverage"]["0.5"]) < 1e-12
    out = plot(pooled, rel, tmp_path / "rh.png")
    assert out.is_file() and out.stat().st_size > 10_000
