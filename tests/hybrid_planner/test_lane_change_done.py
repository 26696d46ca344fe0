"""One lane change per LANE_CHANGE_* answer.

The proposer and the lane-change corridor find the target as "the current lane's neighbour on
the asked side". Once the ego is on the target lane that neighbour is the next lane over, so an
answer that stayed active after the change sent the ego on into it: one LANE_CHANGE_LEFT with a
6 s TTL took the ego from lane 0 across lane 1 to y = 8.5 m (lane 2's centre is at 7 m).
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid_planner.config import PlannerConfig, SlowConfig
from hybrid_planner.feedback import LaneChangeProgress, without_lane_change
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.types import Agents, EgoState, Feedback, Lane, MetaAction, PlanningState, Scene
from tests.scenes import LANE_WIDTH, straight_lanes, straight_road_scene

A = MetaAction


def fb(*actions: MetaAction, expires_at: float = 100.0) -> Feedback:
    return Feedback(actions, PlanningState(), 20.0, expires_at=expires_at)


def at(scene: Scene, x: float, y: float, t: float = 0.0) -> Scene:
    state = np.array([x, y, 0.0, float(scene.ego.state[3])])
    return dataclasses.replace(scene, ego=dataclasses.replace(scene.ego, state=state), t=t)


def drive(planner: HybridPlanner, scene: Scene, steps: int) -> np.ndarray:
    """Follow the plan's first step each cycle; returns the ego states ``(steps + 1, 4)``."""
    states = [scene.ego.state.copy()]
    for _ in range(steps):
        result = planner.plan(scene)
        nxt = result.trajectory.states[1].copy()
        ego = dataclasses.replace(scene.ego, state=nxt)
        scene = dataclasses.replace(scene, ego=ego, t=scene.t + scene.dt)
        states.append(nxt)
    return np.asarray(states)


@pytest.mark.parametrize(
    "action,start,target", [(A.LANE_CHANGE_LEFT, 0, 1), (A.LANE_CHANGE_RIGHT, 2, 1)]
)
def test_one_answer_changes_one_lane(action: MetaAction, start: int, target: int) -> None:
    planner = HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False)))
    planner.set_feedback(fb(action, expires_at=6.0))
    scene = straight_road_scene(v=20.0, n_lanes=3, lane=start)
    states = drive(planner, scene, 55)  # (the answer is active throughout)
    y = states[:, 1]
    # the ego reaches the target lane and never goes beyond it towards the next one
    assert abs(y[-1] - target * LANE_WIDTH) < 0.5 * LANE_WIDTH
    side = np.sign(target - start)
    assert np.max(side * (y - target * LANE_WIDTH)) < 0.5 * LANE_WIDTH
    mem = planner.memory.lane_change
    assert mem is not None and mem.done


def test_progress_on_a_straight_road() -> None:
    lanes_t = straight_lanes(3)
    lanes = LaneGraph(lanes_t)
    scene = straight_road_scene(v=20.0, n_lanes=3, lane=0)
    answer = fb(A.LANE_CHANGE_LEFT, A.DECELERATE)
    prog = LaneChangeProgress.start(scene, lanes, answer)
    assert prog.origin == {0} and prog.target == {1}
    assert not prog.update(at(scene, 10.0, 1.0), lanes)  # still nearer lane 0
    assert prog.update(at(scene, 20.0, 3.0), lanes)  # on lane 1
    assert prog.update(at(scene, 30.0, 0.0), lanes)  # done stays done
    # only the lane change is removed; the rest of the answer still applies
    rest = without_lane_change(answer)
    assert rest.meta_actions == (A.DECELERATE,) and rest.v_target == answer.v_target
    # no lane on the asked side: nothing to complete
    none_there = LaneChangeProgress.start(scene, lanes, fb(A.LANE_CHANGE_RIGHT))
    assert none_there.target == frozenset() and not none_there.update(at(scene, 0, -3), lanes)


def _segmented_lanes() -> tuple[Lane, ...]:
    """Two lanes, each in two lanelets (ids 0 -> 2 on the right, 1 -> 3 on the left), where
    the left road's second lanelet is not its first one's successor (a map that names only
    neighbours there)."""
    base = straight_lanes(2, length=200.0, x0=-50.0)
    out = []
    for i, la in enumerate(base):
        half = la.centerline.shape[0] // 2
        for k, sl in enumerate((slice(0, half + 1), slice(half, None))):
            lid = i + 2 * k
            nb_l = lid + 1 if i == 0 else None
            nb_r = lid - 1 if i == 1 else None
            succ = (lid + 2,) if k == 0 and i == 0 else ()
            out.append(
                Lane(
                    id=lid,
                    centerline=la.centerline[sl],
                    left=la.left[sl],
                    right=la.right[sl],
                    speed_limit=30.0,
                    successors=succ,
                    left_neighbor=nb_l,
                    right_neighbor=nb_r,
                )
            )
    return tuple(sorted(out, key=lambda la: la.id))


def test_progress_on_lanelets_beyond_the_target_chain() -> None:
    lanes_t = _segmented_lanes()
    lanes = LaneGraph(lanes_t)
    ego = EgoState(np.array([0.0, 0.0, 0.0, 20.0]), length=4.5, width=1.8)
    scene = Scene(
        t=0.0, dt=0.1, ego=ego, agents=Agents.empty(), lanes=lanes_t, route=(0, 2), speed_limit=30.0
    )
    prog = LaneChangeProgress.start(scene, lanes, fb(A.LANE_CHANGE_LEFT))
    assert prog.origin == {0, 2} and prog.target == {1}
    assert not prog.update(at(scene, 100.0, 0.5), lanes)  # lane 2: still the start road
    # lane 3 is not on lane 1's chain, but its right neighbour is on the start road
    assert prog.update(at(scene, 100.0, LANE_WIDTH), lanes)


def test_a_new_answer_starts_a_new_lane_change() -> None:
    planner = HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False)))
    scene = straight_road_scene(v=20.0, n_lanes=3, lane=1)
    planner.set_feedback(fb(A.LANE_CHANGE_LEFT))
    planner.plan(scene)
    first = planner.memory.lane_change
    assert first is not None and first.origin == {1} and first.target == {2}
    planner.set_feedback(fb(A.LANE_CHANGE_LEFT))  # a new answer (another object)
    planner.plan(scene)
    assert planner.memory.lane_change is not first
    planner.set_feedback(None)
    planner.plan(scene)
    assert planner.memory.lane_change is None
