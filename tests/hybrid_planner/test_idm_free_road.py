"""The proposals' free-road term: the IDM's below the target speed and above the allowed speed,
the improved IDM's above the target alone (at most ``idm_decel / f`` of braking, f the target's
share of the candidate set's highest)."""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_planner.config import FastConfig, PlannerConfig, SlowConfig
from hybrid_planner.fast.pdm import (
    ABOVE_TARGET_MIN_SHARE,
    IDM_DELTA,
    above_target_decel,
    free_road_term,
)
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Predictor
from hybrid_planner.types import Feedback, MetaAction, PlanningState
from tests.scenes import straight_road_scene

A, B = FastConfig().idm_accel, FastConfig().idm_decel


def test_below_the_target_it_is_the_idm_term() -> None:
    v = np.linspace(0.0, 20.0, 41)
    got = free_road_term(v, 20.0, 25.0, A, B)
    np.testing.assert_array_equal(got, 1.0 - (v / 20.0) ** IDM_DELTA)
    # the allowed speed lower than the target: the IDM towards it, as before
    np.testing.assert_array_equal(
        free_road_term(v, 30.0, 20.0, A, B), 1.0 - (v / 20.0) ** IDM_DELTA
    )


def test_above_the_target_it_brakes_at_most_the_comfortable_deceleration() -> None:
    v = np.linspace(15.0, 200.0, 400)
    acc = A * free_road_term(v, 15.0, np.inf, A, B)
    assert acc[0] == 0.0  # continuous at the target
    assert np.all(np.diff(acc) < 0.0)  # the faster, the harder ...
    assert np.all(acc >= -B) and acc[-1] < -0.99 * B  # ... but never beyond b
    # the improved IDM's formula; the IDM asks for 1.5 (1 - 1.5^4) = -6.1 m/s^2 at 1.5 v0
    got = A * float(free_road_term(22.5, 15.0, np.inf, A, B))
    assert got == pytest.approx(-B * (1.0 - (1 / 1.5) ** (IDM_DELTA * A / B)))
    assert A * (1.0 - 1.5**IDM_DELTA) < -6.0 < got


def test_above_the_allowed_speed_it_is_the_idm_term() -> None:
    # a limit or a curve ahead is tracked as closely as before, however high the target
    got = free_road_term(30.0, 30.0, 20.0, A, B)
    assert got == 1.0 - 1.5**IDM_DELTA
    assert free_road_term(30.0, 20.0, 20.0, A, B) == 1.0 - 1.5**IDM_DELTA  # the stronger one


def test_speeds_are_floored_and_broadcast() -> None:
    got = free_road_term(np.zeros((2, 3)), np.array([0.0, 1.0, 2.0]), 0.0, A, B)
    assert got.shape == (2, 3)
    np.testing.assert_array_equal(got, 1.0)  # standing: nothing to brake


def test_above_target_decel_grows_as_the_target_share_falls() -> None:
    target = np.array([0.0, 3.0, 6.0, 8.5, 10.0, 10.0])
    got = above_target_decel(target, 3.0)
    np.testing.assert_allclose(got, [3.0 / ABOVE_TARGET_MIN_SHARE, 10.0, 5.0, 3.0 / 0.85, 3.0, 3.0])
    np.testing.assert_array_equal(above_target_decel(np.zeros(3), 3.0), 3.0)  # all stops
    assert above_target_decel(np.zeros(0), 3.0).shape == (0,)
    # a larger cap brakes harder at the same speed, a cap of b is the improved IDM's
    v = np.array([12.0])
    soft, hard = (free_road_term(v, 6.0, np.inf, A, b)[0] for b in (3.0, 6.0))
    assert hard < soft < 0.0


def test_proposals_slow_to_a_lower_target_at_most_at_idm_decel() -> None:
    """A DECELERATE answer to 15 m/s at 25 m/s on a free road: the candidates aiming at 15 m/s
    (the set's highest target) start braking at the improved IDM's rate (the IDM's term would
    ask for 1.5 (1 - (5/3)^4) = -9.8 m/s^2, clipped to ``max_decel``), those aiming lower
    harder, each at the loop's inlined copy of :func:`free_road_term`."""
    scene = straight_road_scene(v=25.0)
    feedback = Feedback((MetaAction.DECELERATE,), PlanningState(), 15.0, expires_at=100.0)
    planner = HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False)))
    lanes = LaneGraph(scene.lanes)
    pred = Predictor(planner.config.prediction).predict(scene, planner.horizon, 0.1, lanes)
    prop = planner.proposer.propose(scene, pred, lanes, feedback)
    accel = prop.candidates.controls[..., 0]
    aim = np.flatnonzero(np.isclose(prop.target_speed, 15.0))
    assert aim.size
    cfg = planner.config.fast
    caps = above_target_decel(prop.target_speed, cfg.idm_decel)
    np.testing.assert_array_equal(caps[aim], cfg.idm_decel)
    first = cfg.idm_accel * free_road_term(25.0, prop.target_speed, 30.0, cfg.idm_accel, caps)
    moving = prop.target_speed > 0.0
    np.testing.assert_allclose(accel[moving, 0], np.maximum(first[moving], -cfg.max_decel))
    for k in aim:
        assert np.all(accel[k] >= -cfg.idm_decel - 1e-12)
        v = prop.candidates.states[k, :, 3]
        assert np.all(np.diff(v) < 0.0) and v[-1] > 15.0
    lower = np.flatnonzero(moving & (prop.target_speed < 14.0))
    assert lower.size and np.all(accel[lower, 0] < accel[aim[0], 0])
