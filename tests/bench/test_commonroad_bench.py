"""The CommonRoad benchmark's variant names map onto planner configurations."""

from __future__ import annotations

import pytest

from bench.commonroad_bench import variant_config


def test_variant_options() -> None:
    cfg = variant_config("kalman_smoothed_sync")
    assert cfg.prediction.method == "kalman"
    assert cfg.smoothing.enabled and cfg.slow.enabled and cfg.slow.mode == "sync"
    assert variant_config("kalman").slow.mode == "async"
    assert not variant_config("recorded_fastonly").slow.enabled
    raw = variant_config("kalman_raw").smoothing
    assert not raw.enabled and raw.refine_top == 0
    nlp = variant_config("kalman_refinednlp").smoothing
    assert nlp.refine_backend == "nlp" and nlp.refine_nlp_solver == "sqpmethod"
    assert variant_config("kalman_refinednlp_ipopt").smoothing.refine_nlp_solver == "ipopt"
    assert variant_config("kalman_smoothed").smoothing.budget_s == 0.05
    assert variant_config("kalman_smoothed_nobudget").smoothing.budget_s is None
    with pytest.raises(SystemExit, match="unknown variant option"):
        variant_config("kalman_bogus")


def test_lane_cv_is_one_prediction_name() -> None:
    """``lane_cv`` was split at its underscore: 'unknown variant option cv'."""
    assert variant_config("lane_cv").prediction.method == "lane_cv"
    cfg = variant_config("lane_cv_fastonly_sync")
    assert cfg.prediction.method == "lane_cv" and not cfg.slow.enabled and cfg.slow.mode == "sync"
