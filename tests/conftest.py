"""Shared fixtures: tiny synthetic scenes from a fixed seed."""

from __future__ import annotations

import numpy as np
import pytest

from tests.scenes import straight_road_scene


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def road_scene():
    return straight_road_scene()
