"""Validation of the scene and result types: errors name the field."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from hybrid_planner.config import ConfigError, PlannerConfig
from hybrid_planner.switching import SwitchConfig
from hybrid_planner.types import (
    Agents,
    Candidates,
    EgoState,
    Feedback,
    GoalRegion,
    Lane,
    MetaAction,
    PlanningState,
    Scene,
    Trajectory,
    ValidationError,
    wrap_angle,
)
from tests.scenes import make_agents, straight_road_scene


def test_ego_nan_names_field() -> None:
    with pytest.raises(ValidationError, match=r"ego.state: non-finite value at index \(2,\)"):
        EgoState(np.array([0.0, 0.0, np.nan, 1.0]), length=4.5, width=1.8)


def test_ego_negative_size() -> None:
    with pytest.raises(ValidationError, match="ego.width"):
        EgoState(np.zeros(4), length=4.5, width=-1.0)


def test_agents_shapes_and_sizes() -> None:
    good = make_agents([[10, 0, 0, 5]])
    with pytest.raises(ValidationError, match=r"agents.boxes: expected shape \(1, 5\)"):
        Agents(
            good.ids, good.kinds, np.zeros((1, 4)), good.velocity, good.history, good.history_valid
        )
    bad = good.boxes.copy()
    bad[0, 3] = 0.0
    with pytest.raises(ValidationError, match="length and width must be > 0"):
        Agents(good.ids, good.kinds, bad, good.velocity, good.history, good.history_valid)
    with pytest.raises(ValidationError, match="ids must be unique"):
        Agents(
            np.array([1, 1]),
            np.zeros(2),
            np.ones((2, 5)),
            np.zeros(2),
            np.zeros((2, 1, 4)),
            np.ones((2, 1), dtype=bool),
        )
    with pytest.raises(ValidationError, match="future and future_valid go together"):
        Agents(
            good.ids,
            good.kinds,
            good.boxes,
            good.velocity,
            good.history,
            good.history_valid,
            future=np.zeros((1, 3, 4)),
        )


def test_arrays_are_read_only() -> None:
    scene = straight_road_scene()
    with pytest.raises(ValueError):
        scene.ego.state[0] = 1.0


def test_scene_dt_and_route() -> None:
    scene = straight_road_scene()
    with pytest.raises(ValidationError, match="scene.dt"):
        Scene(t=0.0, dt=0.0, ego=scene.ego, agents=scene.agents)
    with pytest.raises(ValidationError, match=r"scene.route: lane ids \[99\]"):
        Scene(t=0.0, dt=0.1, ego=scene.ego, agents=scene.agents, lanes=scene.lanes, route=(99,))


def test_lane_and_goal_validation() -> None:
    with pytest.raises(ValidationError, match=r"lane\[3\].centerline: needs at least 2"):
        Lane(3, np.zeros((1, 2)), np.zeros((1, 2)), np.zeros((1, 2)))
    with pytest.raises(ValidationError, match=r"lane\[3\].left: expected shape \(2, 2\)"):
        Lane(3, np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValidationError, match="goal.velocity: bad interval"):
        GoalRegion(velocity=(5.0, 1.0))
    with pytest.raises(ValidationError, match=r"goal.polygons\[0\]: needs at least 3"):
        GoalRegion(polygons=(np.zeros((2, 2)),))


def test_trajectory_and_candidates() -> None:
    with pytest.raises(ValidationError, match=r"trajectory.controls: expected shape \(3, 2\)"):
        Trajectory(np.zeros((4, 4)), np.zeros((2, 2)), 0.1)
    with pytest.raises(ValidationError, match="trajectory.dt"):
        Trajectory(np.zeros((4, 4)), np.zeros((3, 2)), -0.1)
    c = Candidates(np.zeros((2, 4, 4)), np.zeros((2, 3, 2)), 0.1, ("a", "b"))
    assert c.k == 2 and c.horizon == 3 and c[1].states.shape == (4, 4)
    with pytest.raises(ValidationError, match="candidates.source"):
        Candidates(np.zeros((2, 4, 4)), np.zeros((2, 3, 2)), 0.1, ("a",))


def test_planning_state_and_feedback() -> None:
    ps = PlanningState(red_light=True, lane_blocked=True)
    vec = ps.to_array()
    assert vec.shape == (len(PlanningState.names()),) and vec.sum() == 2
    assert PlanningState.from_array(vec) == ps
    with pytest.raises(ValidationError, match="unknown meta-action 'FLY'"):
        Feedback(("FLY",), ps, None, 1.0)
    with pytest.raises(ValidationError, match="feedback.v_target"):
        Feedback(("STOP",), ps, -1.0, 1.0)
    fb = Feedback(("STOP",), ps, 0.0, expires_at=2.0)
    assert fb.active(1.9) and not fb.active(2.0)


def test_wrap_angle() -> None:
    assert wrap_angle(3 * np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)
    np.testing.assert_allclose(wrap_angle(np.array([0.1, 2 * np.pi + 0.1])), [0.1, 0.1])


def test_config_rejects_unknown_keys_and_types(tmp_path) -> None:
    with pytest.raises(ConfigError, match="fast.horizn_s: unknown key"):
        PlannerConfig.from_dict({"fast": {"horizn_s": 3.0}})
    with pytest.raises(ConfigError, match="fast.horizon_s: expected float, got str"):
        PlannerConfig.from_dict({"fast": {"horizon_s": "3"}})
    with pytest.raises(ConfigError, match=r"fast.lateral_offsets\[1\]: expected float"):
        PlannerConfig.from_dict({"fast": {"lateral_offsets": [0.0, "x"]}})
    cfg = PlannerConfig.from_dict({"fast": {"horizon_s": 3, "lateral_offsets": [0, 1]}})
    assert cfg.fast.horizon_s == 3.0 and cfg.fast.lateral_offsets == (0.0, 1.0)
    assert PlannerConfig.from_dict(cfg.to_dict()) == cfg
    bad = tmp_path / "bad.yaml"
    bad.write_text("fast: [1, 2")
    with pytest.raises(ConfigError, match="not valid YAML"):
        PlannerConfig.from_yaml(bad)
    with pytest.raises(ConfigError, match="no such file"):
        PlannerConfig.from_yaml(tmp_path / "missing.yaml")


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"reward": {"distance_cutoff": float("nan")}}, "reward: RewardConfig.distance_cutoff"),
        ({"slow": {"ttl_s": float("nan")}}, "slow.ttl_s"),
        ({"slow": {"timeout_s": float("nan")}}, "slow.timeout_s"),
        ({"slow": {"timeout_s": 0.0}}, "slow.timeout_s"),
        ({"slow": {"max_scene_change": float("inf")}}, "slow.max_scene_change"),
        ({"switch": {"min_interval_s": float("inf")}}, "min_interval_s"),
        ({"switch": {"budget_window_s": float("nan")}}, "budget_window_s"),
    ],
)
def test_config_rejects_non_finite_settings(data: dict[str, Any], match: str) -> None:
    """NaN passed the `x < limit` / `x <= 0` checks and silently changed behaviour (a NaN
    distance cutoff zeroed every collision term, a NaN timeout never fired)."""
    with pytest.raises(ConfigError, match=match):
        PlannerConfig.from_dict(data)


def test_switch_budget_counts_must_be_integers() -> None:
    for name in ("max_calls_per_window", "n_enter", "n_exit"):
        with pytest.raises(ValueError, match=name):
            SwitchConfig(**{name: float("nan")})
        with pytest.raises(ValueError, match=name):
            SwitchConfig(**{name: 2.5})


def test_scene_and_feedback_fields_have_their_types() -> None:
    """Scene(ego=None), Scene(stop_lines=("x",)) and Feedback(planning_state=None) were accepted
    and failed later inside plan() with an AttributeError."""
    scene = straight_road_scene()
    for field, value in (
        ("ego", None),
        ("agents", None),
        ("lanes", (None,)),
        ("stop_lines", ("x",)),
        ("goal", "somewhere"),
    ):
        with pytest.raises(ValidationError, match=f"scene.{field}"):
            dataclasses.replace(scene, **{field: value})
    with pytest.raises(ValidationError, match="feedback.planning_state"):
        Feedback((MetaAction.STOP,), None, None, 1.0)  # type: ignore[arg-type]


def test_a_lane_needs_two_distinct_points() -> None:
    pts = np.zeros((3, 2))
    with pytest.raises(ValidationError, match=r"lane\[4\].centerline: needs at least 2 distinct"):
        Lane(4, pts, pts, pts)
