"""The highway-env bench's named variants."""

from __future__ import annotations

import pytest

pytest.importorskip("highway_env")

from bench.highway_bench import VARIANTS, variant_config  # noqa: E402


def test_every_variant_builds_and_alpha_safety_1_only_changes_that_weight() -> None:
    for name in VARIANTS:
        variant_config(name)
    default, alpha1 = variant_config("default"), variant_config("alpha_safety_1")
    assert default.reward.alpha_safety == 2.0 and alpha1.reward.alpha_safety == 1.0
    assert alpha1.slow == default.slow and alpha1.smoothing == default.smoothing
    with pytest.raises(ValueError, match="unknown variant"):
        variant_config("nope")
