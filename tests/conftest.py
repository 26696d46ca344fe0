"""Shared fixtures: tiny synthetic scenes from a fixed seed; hypothesis' CI profile."""

from __future__ import annotations

import os

import numpy as np
import pytest
from hypothesis import settings

from tests.scenes import straight_road_scene

# CI draws the property tests' examples from a fixed seed (derandomize): a CI run tests the
# same examples every time, so it cannot fail on an example that the previous run of the same
# code did not draw. Local runs keep drawing new ones (and replay what failed from the
# .hypothesis database): that is where new counter-examples are found, then pinned with
# @example.
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI", "").lower() == "true":
    settings.load_profile("ci")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def road_scene():
    return straight_road_scene()
