"""Edge cases of the fast pathway and the prediction that a probe of the public API found."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid_planner.config import FastConfig, PlannerConfig, PredictionConfig, SlowConfig
from hybrid_planner.fast.pdm import curve_speed_profile
from hybrid_planner.geometry import Polyline
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Predictor
from hybrid_planner.types import Agents, EgoState, Scene, TrafficLightState
from solvers.collision import boxes_collide, state_boxes
from solvers.constraints import ConstraintSet
from tests.scenes import straight_lanes, straight_road_scene

EGO_LENGTH = 4.508
CFG = PlannerConfig(slow=SlowConfig(enabled=False))


def _one_lane(t: float, rows: list[list[float]], v: float = 10.0) -> Scene:
    return dataclasses.replace(straight_road_scene(v=v, agents=rows, n_lanes=1), t=t)


def _hits(states: np.ndarray, box: np.ndarray) -> bool:
    eb = state_boxes(states[None], EGO_LENGTH, 1.61, 0.0)
    ab = np.broadcast_to(np.asarray(box, float), (eb.shape[1], 1, 5))
    return bool(boxes_collide(eb, ab, np.ones((eb.shape[1], 1), bool)).any())


@pytest.mark.parametrize("case", ["jump", "same_time", "time_back"])
def test_kalman_track_follows_the_observation(case: str) -> None:
    """The filter kept a track whose id now named an object 45 m away (step 0 predicted 45 m
    from the observation, with a covariance of 0.016 m^2), dropped a second observation at the
    same time, and ignored observations once time went backwards (a new scenario without
    reset): the plan drove into a car it could see."""
    planner = HybridPlanner(CFG)
    if case == "jump":
        for i in range(10):
            planner.plan(_one_lane(0.1 * i, [[80.0 + i, 0.0, 0.0, 10.0]]))
        scene = _one_lane(1.0, [[14.0, 0.0, 0.0, 0.0]])
    elif case == "same_time":
        planner.plan(_one_lane(0.0, [[80.0, 0.0, 0.0, 10.0]]))
        scene = _one_lane(0.0, [[14.0, 0.0, 0.0, 0.0]])
    else:
        for i in range(5):
            planner.plan(_one_lane(5.0 + 0.1 * i, [[80.0 + i, 7.0, 0.0, 10.0]]))
        scene = _one_lane(0.0, [[14.0, 0.0, 0.0, 0.0]])
    res = planner.plan(scene)
    assert not _hits(res.trajectory.states, scene.agents.boxes[0])
    pred = planner.predictor.predict(scene, 10, 0.1, LaneGraph(scene.lanes))
    assert pred.boxes[0, 0, :2] == pytest.approx([14.0, 0.0], abs=0.05)


def test_lane_cv_keeps_an_agent_before_its_lane_start_where_it_is() -> None:
    """An agent 1-3 m before its lane's first point was moved onto that point at step 0, with
    the distance as a lateral offset."""
    lanes = LaneGraph(straight_lanes(1))  # from x = -50
    pred = Predictor(PredictionConfig(method="lane_cv"))
    for x in (-51.0, -52.9):
        scene = straight_road_scene(v=10.0, agents=[[x, 0.0, 0.0, 10.0]], n_lanes=1)
        p = pred.predict(scene, 40, 0.1, lanes)
        assert p.boxes[0, 0, :2] == pytest.approx([x, 0.0], abs=1e-9)
        assert p.boxes[10, 0, :2] == pytest.approx([x + 10.0, 0.0], abs=1e-9)


@pytest.mark.parametrize("gap", [12.0, 18.0])
def test_yellow_too_close_to_stop_is_passed_without_braking(gap: float) -> None:
    """The proposer went on a yellow light that needed more than 4 m/s^2 to stop at, but the
    scoring, the refinement's constraint and the reward's target speed still treated it as a
    stop: the chosen plan braked at 8-11 m/s^2, with the refinement off over the line."""
    scene = straight_road_scene(v=15.0, light=TrafficLightState.YELLOW, stop_x=EGO_LENGTH / 2 + gap)
    res = HybridPlanner(CFG).plan(scene)
    assert res.trajectory.controls[:, 0].min() > -4.0
    assert res.trajectory.states[-1, 3] > 10.0


def test_yellow_far_enough_still_stops() -> None:
    gap = 40.0  # 2.8 m/s^2 to stop
    scene = straight_road_scene(v=15.0, light=TrafficLightState.YELLOW, stop_x=EGO_LENGTH / 2 + gap)
    tr = HybridPlanner(CFG).plan(scene).trajectory
    assert tr.states[:, 0].max() + EGO_LENGTH / 2 < EGO_LENGTH / 2 + gap


@pytest.mark.parametrize("ahead", [0.05, 0.0, -0.2])
def test_a_standing_ego_at_a_red_line_stays(ahead: float) -> None:
    """With its front exactly at the line or a few cm over it, the standing ego drove off
    through the red light (the line was ignored as 'passed' by the proposer's obstacle, the
    constraints and the scoring alike)."""
    scene = straight_road_scene(v=0.0, light=TrafficLightState.RED, stop_x=EGO_LENGTH / 2 + ahead)
    tr = HybridPlanner(CFG).plan(scene).trajectory
    assert tr.states[:, 0].max() < 0.05 and tr.states[-1, 3] < 0.05


def test_a_reversing_start_brakes_within_the_limits() -> None:
    """From -3 m/s the first control was 30 m/s^2 (-v/dt, past the friction limit)."""
    res = HybridPlanner(CFG).plan(straight_road_scene(v=-3.0))
    tr = res.trajectory
    p = CFG.vehicle
    assert np.abs(tr.controls[:, 0]).max() <= p.a_max + 1e-9
    # the speeds are those the accelerations give (until it stands)
    v = tr.states[:, 3]
    moving = v[:-1] < -1e-9
    np.testing.assert_allclose(
        v[1:][moving], (v[:-1] + tr.controls[:, 0] * tr.dt)[moving], atol=1e-6
    )
    bounds = ConstraintSet.from_vehicle(p)
    viol = bounds.evaluate(tr.states[None], tr.controls[None], tr.dt)
    assert max(float(np.max(viol[name][:, 1:])) for name in viol if name != "speed") <= 1e-9


@pytest.mark.parametrize("n", [3, 4])
def test_curve_speed_profile_on_short_paths(n: int) -> None:
    """Paths of 3 or 4 points crashed (np.convolve 'same' returns the window's length)."""
    xy = np.stack((np.arange(n, dtype=float), 0.1 * np.arange(n) ** 2), axis=1)
    v = curve_speed_profile(Polyline.from_points(xy), 3.0, 2.0)
    assert v.shape == (n,) and np.all(v > 0)


def test_the_map_end_is_not_a_wall_at_motorway_speed() -> None:
    """At 45 m/s, 5 m before the map's end, the 4 s horizon ran past the 150 m straight
    continuation: its candidates scored off-road and the ego braked at 6.7 m/s^2."""
    # ends at x = 150 (lanes signed as the scene: the proposals keep to the lanes' limits)
    lanes = tuple(dataclasses.replace(la, speed_limit=50.0) for la in straight_lanes(1, 200.0))
    scene = Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([145.0, 0.0, 0.0, 45.0]), EGO_LENGTH, 1.61),
        agents=Agents.empty(),
        lanes=lanes,
        route=(0,),
        speed_limit=50.0,
    )
    cfg = dataclasses.replace(CFG, fast=FastConfig(desired_speed=45.0))
    tr = HybridPlanner(cfg).plan(scene).trajectory
    assert tr.controls[:, 0].min() > -0.5 and tr.states[-1, 3] > 44.0


@pytest.mark.parametrize(
    ("section", "field", "value"),
    [
        ("fast", "dt", float("nan")),
        ("fast", "horizon_s", float("inf")),
        ("fast", "horizon_s", 0.04),
        ("fast", "desired_speed", float("nan")),
        ("fast", "idm_decel", 0.0),
        ("fast", "lateral_offsets", ()),
        ("prediction", "ctrv_min_yaw_rate", -1.0),
        ("prediction", "process_noise_accel", float("nan")),
    ],
)
def test_fast_and_prediction_settings_are_checked(section: str, field: str, value: object) -> None:
    """These failed late (IndexError at index -9e18, NaN boxes, 'K >= 1 and T >= 1')."""
    with pytest.raises(ValueError, match=f"{section}.{field}"):
        PlannerConfig.from_dict({section: {field: value}})


def test_curve_speed_profile_slows_before_a_lower_limit_ahead() -> None:
    line = Polyline.from_points(np.stack((np.linspace(0, 200, 201), np.zeros(201)), axis=1))
    limit = np.where(line.s < 100.0, 30.0, 10.0)
    v = curve_speed_profile(line, 3.0, 2.0, limit)
    at = np.searchsorted(line.s, [0.0, 50.0, 100.0, 150.0])
    assert v[at[2]] == pytest.approx(10.0) and v[at[3]] == pytest.approx(10.0)
    # braking at 2 m/s^2 towards it
    assert v[at[1]] == pytest.approx(np.sqrt(10.0**2 + 2 * 2.0 * 50.0))
    assert v[at[0]] == pytest.approx(np.sqrt(10.0**2 + 2 * 2.0 * 100.0))
    assert curve_speed_profile(line, 3.0, 2.0, np.full(201, 30.0))[0] == pytest.approx(30.0)
    with pytest.raises(ValueError, match="v_max"):
        curve_speed_profile(line, 3.0, 2.0, limit[:-1])


def test_the_ego_slows_for_a_lower_limit_on_the_lane_ahead() -> None:
    """``Scene.speed_limit`` is the limit at the ego; the proposals used only that one and
    drove into a 10 m/s lane at 25 m/s."""
    fast, slow = straight_lanes(1, length=300.0, x0=-200.0)[0], straight_lanes(1, 300.0, 100.0)[0]
    lanes = (
        dataclasses.replace(fast, successors=(1,)),
        dataclasses.replace(slow, id=1, speed_limit=10.0, predecessors=(0,)),
    )
    scene = Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([-100.0, 0.0, 0.0, 25.0]), EGO_LENGTH, 1.61),
        agents=Agents.empty(),
        lanes=lanes,
        route=(0, 1),
        speed_limit=30.0,
    )
    planner = HybridPlanner(CFG)
    at_limit = None
    for _ in range(150):
        nxt = planner.plan(scene).trajectory.states[1].copy()
        lane_limit = 30.0 if nxt[0] < 100.0 else 10.0
        scene = dataclasses.replace(
            scene,
            ego=dataclasses.replace(scene.ego, state=nxt),
            t=scene.t + 0.1,
            speed_limit=lane_limit,
        )
        if at_limit is None and nxt[0] >= 100.0:
            at_limit = float(nxt[3])
    # braking before it, as for a curve ahead (the IDM's free-road term lags a falling target
    # speed by ~25 %: 13.6 m/s at the limit's start; the code before arrived at 25 m/s) ...
    assert at_limit is not None and at_limit < 15.0
    assert scene.ego.state[3] <= 10.5  # ... and at the limit on the lane
