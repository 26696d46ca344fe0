"""Traffic-rule helpers: the speed cap from the signed limit and the goal's velocity interval."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hybrid_planner.config import PlannerConfig, SlowConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.traffic_rules import goal_speed_band, goal_speed_need, speed_cap
from hybrid_planner.types import GoalRegion, Scene
from tests.scenes import straight_road_scene


def with_goal(velocity: tuple[float, float] | None, limit: float = 13.9) -> Scene:
    scene = straight_road_scene(v=10.0)
    return dataclasses.replace(scene, goal=GoalRegion(velocity=velocity), speed_limit=limit)


@pytest.mark.parametrize(
    "velocity,cap",
    [
        (None, 13.9),
        ((0.0, 20.0), 13.9),  # reachable below the sign
        ((15.0, 20.0), 15.5),  # the recorded driver sped: the band's lower end
        ((10.0, 50.0), 14.0),  # reaches just above the sign: the band keeps its margin
        # open intervals: the cap was inf (10 % of an infinite width), the limit was gone
        ((0.0, math.inf), 13.9),
        ((5.0, math.inf), 13.9),
        ((20.0, math.inf), 21.0),
        ((-math.inf, 5.0), 13.9),
        ((-math.inf, math.inf), 13.9),
    ],
)
def test_speed_cap(velocity: tuple[float, float] | None, cap: float) -> None:
    scene = with_goal(velocity)
    assert speed_cap(scene) == pytest.approx(cap)
    need = goal_speed_need(scene)
    assert (need is None) == (cap == 13.9)


def test_goal_speed_band_of_open_intervals_is_finite_where_the_interval_is() -> None:
    assert goal_speed_band(with_goal((5.0, math.inf))) == (6.0, math.inf)
    assert goal_speed_band(with_goal((-math.inf, 5.0))) == (-math.inf, 4.0)
    assert goal_speed_band(with_goal((10.0, 20.0))) == pytest.approx((11.0, 19.0))
    assert goal_speed_band(with_goal(None)) is None


def test_an_open_goal_interval_keeps_the_signed_limit_in_the_plan() -> None:
    scene = dataclasses.replace(with_goal((5.0, math.inf)), speed_limit=13.9)
    scene = dataclasses.replace(scene, ego=dataclasses.replace(scene.ego))
    tr = HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False))).plan(scene).trajectory
    assert all(math.isfinite(v) for v in tr.states[:, 3])
    assert tr.states[:, 3].max() <= 13.9 + 0.5
