"""Slow-pathway feedback -> constraints: each mapping, and that smoothed plans honour it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid_planner.config import PlannerConfig, SlowConfig, SmoothingConfig
from hybrid_planner.feedback import (
    VULNERABLE_MARGIN,
    lane_change_corridor,
    safety_margins,
    speed_target,
    stop_constraint,
    stop_distance,
)
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Predictor
from hybrid_planner.switching import SwitchConfig
from hybrid_planner.types import (
    AgentKind,
    Feedback,
    MetaAction,
    Pathway,
    PlanningState,
    Scene,
    StateIdx,
    TrafficLightState,
)
from solvers.collision import signed_distance
from tests.scenes import LANE_WIDTH, make_agents, straight_road_scene

A = MetaAction


def fb(*actions: MetaAction, v: float | None = None, **flags: bool) -> Feedback:
    return Feedback(actions, PlanningState(**flags), v, expires_at=100.0)


def smoothed_planner(**slow: object) -> HybridPlanner:
    cfg = PlannerConfig(
        smoothing=SmoothingConfig(enabled=True), slow=SlowConfig(enabled=False, **slow)
    )
    return HybridPlanner(cfg)


def parts(scene: Scene, feedback: Feedback | None):
    planner = HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False)))
    lanes = LaneGraph(scene.lanes)
    pred = Predictor(planner.config.prediction).predict(scene, planner.horizon, 0.1, lanes)
    proposal = planner.proposer.propose(scene, pred, lanes, feedback)
    return lanes, pred, proposal


# ---------------------------------------------------------------- pure mappings


def test_speed_target_mapping() -> None:
    assert speed_target(None, 10.0, 30.0) is None
    assert speed_target(fb(A.KEEP_LANE), 10.0, 30.0) is None
    assert speed_target(fb(A.STOP), 10.0, 30.0) == 0.0
    assert speed_target(fb(A.YIELD, v=5.0), 10.0, 30.0) == 0.0  # stopping wins over v_target
    assert speed_target(fb(A.DECELERATE), 10.0, 30.0) == pytest.approx(6.0)
    assert speed_target(fb(A.ACCELERATE), 10.0, 30.0) == pytest.approx(15.0)
    assert speed_target(fb(A.ACCELERATE), 28.0, 30.0) == pytest.approx(30.0)  # capped
    assert speed_target(fb(A.KEEP_LANE, v=12.0), 20.0, 30.0) == pytest.approx(12.0)


def test_stop_distance_prefers_stop_line_then_agent_then_comfort() -> None:
    with_line = straight_road_scene(v=10.0, stop_x=40.0, agents=[[25, 0, 0, 0]])
    lanes, pred, prop = parts(with_line, None)
    path = prop.paths[prop.ego_path]
    half = with_line.ego.length / 2
    s0 = float(path.line.project(np.zeros((1, 2)))[0][0])
    assert stop_distance(with_line, path, pred) - s0 == pytest.approx(40.0 - half, abs=0.6)
    behind_agent = straight_road_scene(v=10.0, agents=[[25, 0, 0, 0]])
    lanes, pred, prop = parts(behind_agent, None)
    path = prop.paths[prop.ego_path]
    expected = 25.0 - 4.5 / 2 - 2.0 - half
    assert stop_distance(behind_agent, path, pred) - s0 == pytest.approx(expected, abs=0.6)
    free = straight_road_scene(v=12.0)
    lanes, pred, prop = parts(free, None)
    path = prop.paths[prop.ego_path]
    assert stop_distance(free, path, pred) - s0 == pytest.approx(12.0**2 / 6.0, abs=0.6)
    assert stop_constraint(free, prop, pred, fb(A.KEEP_LANE)) is None


def test_lane_change_corridor_spans_current_and_target_lane() -> None:
    scene = straight_road_scene(v=15.0, lane=1)
    lanes, pred, prop = parts(scene, fb(A.LANE_CHANGE_LEFT))
    cor = lane_change_corridor(scene, prop, lanes, fb(A.LANE_CHANGE_LEFT))
    assert cor is not None
    lo, hi, _ = cor.bounds_at(np.array([[10.0, LANE_WIDTH]]))
    # from the ego lane's right edge to the left lane's left edge
    assert lo[0] + LANE_WIDTH == pytest.approx(LANE_WIDTH - LANE_WIDTH / 2 - LANE_WIDTH, abs=0.1)
    assert hi[0] - lo[0] == pytest.approx(2 * LANE_WIDTH, abs=0.1)
    # no lane on the right of lane 0: the mapping gives nothing (the answer is discarded earlier)
    scene0 = straight_road_scene(v=15.0, lane=0)
    lanes0, _, prop0 = parts(scene0, None)
    assert lane_change_corridor(scene0, prop0, lanes0, fb(A.LANE_CHANGE_RIGHT)) is None


def test_safety_margins_for_vulnerable_users() -> None:
    assert safety_margins(PlanningState()) == (None, None)
    margin, a_lat = safety_margins(PlanningState(pedestrian_ahead=True))
    assert margin == VULNERABLE_MARGIN and a_lat is not None and a_lat < 4.0


# ---------------------------------------------------------------- honoured after smoothing


def _plan(scene: Scene, feedback: Feedback):
    planner = smoothed_planner()
    planner.set_feedback(feedback)
    result = planner.plan(scene)
    assert result.pathway == Pathway.FAST_WITH_FEEDBACK
    return planner, result


def _drive(planner: HybridPlanner, scene: Scene, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Follow each plan's first step: executed states ``(steps + 1, 4)``, accelerations."""
    states, accel = [scene.ego.state.copy()], []
    for _ in range(steps):
        traj = planner.plan(scene).trajectory
        accel.append(float(traj.controls[0, 0]))
        ego = dataclasses.replace(scene.ego, state=traj.states[1].copy())
        scene = dataclasses.replace(scene, ego=ego, t=scene.t + scene.dt)
        states.append(scene.ego.state.copy())
    return np.asarray(states), np.asarray(accel)


@pytest.mark.parametrize("action", [A.STOP, A.WAIT, A.YIELD])
def test_stopping_actions_are_honoured(action: MetaAction) -> None:
    scene = straight_road_scene(v=12.0)
    planner, result = _plan(scene, fb(action))
    traj = result.trajectory
    limit = 12.0**2 / 6.0  # comfortable stopping distance: nothing to stop at
    assert traj.states[:, 0].max() <= limit + 0.3
    assert np.all(np.diff(traj.states[:, StateIdx.V]) <= 1e-9)  # braking all along
    # in closed loop the ego stops there, braking as that stop needs, not as hard as it can
    # (the proposals stopped at once, at max_decel: 8 m/s^2 from 12 m/s)
    states, accel = _drive(planner, scene, 60)
    assert states[-1, StateIdx.V] < 0.05 and states[:, 0].max() <= limit + 0.3
    assert accel.min() > -0.7 * planner.config.fast.max_decel


def test_stop_answer_stops_at_the_red_line_not_short_of_it() -> None:
    """A STOP 55 m before a red line stops the ego at the line, as without the answer."""
    scene = straight_road_scene(v=12.0, light=TrafficLightState.RED, stop_x=60.0)
    ends = {}
    for name, answer in (("none", None), ("stop", fb(A.STOP))):
        planner = smoothed_planner()
        planner.set_feedback(answer)
        states, accel = _drive(planner, scene, 120)
        front = states[:, 0] + scene.ego.length / 2
        assert states[-1, StateIdx.V] < 0.05 and front.max() <= 60.0
        assert accel.min() > -0.6 * planner.config.fast.max_decel
        ends[name] = front[-1]
    assert abs(ends["stop"] - ends["none"]) < 1.0  # (the old proposals stopped 47 m short)


@pytest.mark.parametrize("v0", [0.0, -5.551115123125783e-17])  # (the second seen in SinD 451)
def test_stop_answer_keeps_a_standing_ego_standing(v0: float) -> None:
    scene = straight_road_scene(v=v0)
    planner = smoothed_planner()
    planner.set_feedback(fb(A.STOP))
    source = planner.plan(scene).candidates.source
    assert len(set(source)) == len(source)  # one standing candidate per path and offset
    states, _ = _drive(planner, scene, 20)
    assert np.abs(states[:, StateIdx.V]).max() < 1e-6 and np.ptp(states[:, 0]) < 1e-6


def test_yield_stops_behind_the_agent() -> None:
    scene = straight_road_scene(v=10.0, agents=[[30, 0, 0, 0]])
    _, result = _plan(scene, fb(A.YIELD))
    front = result.trajectory.states[:, 0] + scene.ego.length / 2
    assert front.max() <= 30.0 - 4.5 / 2 - 2.0 + 0.3


def test_lane_change_left_is_honoured() -> None:
    scene = straight_road_scene(v=15.0, lane=0)
    _, result = _plan(scene, fb(A.LANE_CHANGE_LEFT))
    y = result.trajectory.states[:, 1]
    assert abs(y[-1] - LANE_WIDTH) < LANE_WIDTH / 2 - scene.ego.width / 2  # inside the left lane
    assert y.min() > -LANE_WIDTH / 2  # never towards the other side
    assert all("path0" in s for s in result.candidates.source)  # only target-lane candidates


@pytest.mark.parametrize("action,check", [(A.DECELERATE, "slower"), (A.ACCELERATE, "faster")])
def test_speed_actions_are_honoured(action: MetaAction, check: str) -> None:
    scene = straight_road_scene(v=15.0)
    _, result = _plan(scene, fb(action))
    v_end = result.trajectory.states[-1, StateIdx.V]
    if check == "slower":
        assert v_end < 15.0 * 0.8
    else:
        assert v_end > 17.0


def test_pedestrian_flag_widens_the_clearance() -> None:
    # a pedestrian standing at the right lane edge, 25 m ahead
    base = straight_road_scene(v=10.0)
    agents = make_agents([[25.0, -1.9, np.pi / 2, 0.0]], kinds=[AgentKind.PEDESTRIAN])
    scene = dataclasses.replace(base, agents=agents)
    _, result = _plan(scene, fb(A.KEEP_LANE, pedestrian_ahead=True))
    st = result.trajectory.states
    ego = np.concatenate((st[None, :, :3], np.broadcast_to([4.508, 1.61], (1, st.shape[0], 2))), -1)
    ped = np.broadcast_to(agents.boxes[None], (st.shape[0], 1, 5))
    d = signed_distance(ego, ped, np.ones((st.shape[0], 1), dtype=bool))
    assert d.min() >= VULNERABLE_MARGIN - 0.15


# ---------------------------------------------------------------- the slow pathway in the loop


def test_slow_pathway_answer_applies_from_the_next_cycle() -> None:
    # a switch that is always unsure, the rule-based back end answering synchronously
    cfg = PlannerConfig(
        slow=SlowConfig(mode="sync", ttl_s=5.0),
        switch=SwitchConfig(tau_reward=1e6, n_enter=1, min_interval_s=0.0),
    )
    scene = straight_road_scene(v=12.0, light=TrafficLightState.RED, stop_x=40.0)
    with HybridPlanner(cfg) as planner:
        first = planner.plan(scene)
        assert first.ask_slow and first.switch_reason == "low_reward"
        assert first.pathway == Pathway.FAST
        second = planner.plan(dataclasses.replace(scene, t=0.1))
        assert second.pathway == Pathway.FAST_WITH_FEEDBACK
        fbk = planner.memory.feedback
        assert fbk is not None and fbk.source == "rule_based"
        assert A.STOP in fbk.meta_actions and fbk.planning_state.red_light
        assert planner.slow is not None and planner.slow.discards.total == 0
