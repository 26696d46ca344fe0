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


@pytest.fixture(scope="session", autouse=True)
def _compiled_kernels() -> None:
    """numba's kernels compiled (the first run after installing, ~10 s) or loaded from its cache
    once, before any test: otherwise the first test to call one pays for it, and a hypothesis
    test's deadline (200 ms) fails on it (a single test file run on a fresh clone)."""
    from solvers.qp_smoother import warm_up_kernels

    warm_up_kernels()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def road_scene():
    return straight_road_scene()
