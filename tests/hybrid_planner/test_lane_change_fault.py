"""The at-fault collision rule under slow-pathway lane-change feedback.

A follower closing in from behind is not the ego's fault while the ego keeps its lane; when the
ego changes lanes into the follower's way it is. Under ``LANE_CHANGE_*`` feedback
``Proposal.ego_path`` is the target lane's path (the constraints follow it), so the rule has to
use ``Proposal.current_path``: the lane-change candidates were scored as lane keeping and a
follower on the target lane was "not the ego's fault".
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_planner.config import PlannerConfig, SlowConfig, SmoothingConfig
from hybrid_planner.fast.pdm import NO_PATH, Proposal
from hybrid_planner.fast.scoring import ScoreTerm, score_candidates
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Prediction, Predictor
from hybrid_planner.types import Feedback, MetaAction, Pathway, PlanningState, Scene
from tests.scenes import LANE_WIDTH, straight_road_scene

A = MetaAction
# (no refinement: the planner's candidates are the proposals as made)
CFG = PlannerConfig(slow=SlowConfig(enabled=False), smoothing=SmoothingConfig(refine_top=0))
# (ego lane, target lane, feedback) on a two-lane road; lane 0 is the right one
CASES = [(0, 1, A.LANE_CHANGE_LEFT), (1, 0, A.LANE_CHANGE_RIGHT)]


def fb(*actions: MetaAction) -> Feedback:
    return Feedback(actions, PlanningState(), None, expires_at=100.0)


def follower_scene(ego_lane: int, target_lane: int) -> Scene:
    """Ego at 15 m/s; a car 25 m behind on the target lane at 25 m/s (it catches up in ~2 s)."""
    follower = [-25.0, target_lane * LANE_WIDTH, 0.0, 25.0]
    return straight_road_scene(v=15.0, n_lanes=2, lane=ego_lane, agents=[follower])


def parts(scene: Scene, feedback: Feedback | None) -> tuple[LaneGraph, Prediction, Proposal]:
    planner = HybridPlanner(CFG)
    lanes = LaneGraph(scene.lanes)
    pred = Predictor(CFG.prediction).predict(scene, planner.horizon, CFG.fast.dt, lanes)
    return lanes, pred, planner.proposer.propose(scene, pred, lanes, feedback)


def on_lane(prop: Proposal, lane: int) -> np.ndarray:
    """Indices of the centreline (offset 0) candidates whose path starts on ``lane``."""
    starts = np.array([p.lane_ids[0] for p in prop.paths])
    return np.flatnonzero((starts[prop.path_index] == lane) & (prop.offsets == 0.0))


@pytest.mark.parametrize("ego_lane,target,action", CASES)
def test_lane_change_into_a_follower_is_at_fault_with_feedback(
    ego_lane: int, target: int, action: MetaAction
) -> None:
    scene = follower_scene(ego_lane, target)
    scored = {}
    for name, feedback in (("none", None), ("lane_change", fb(action))):
        lanes, pred, prop = parts(scene, feedback)
        sc = score_candidates(scene, prop, prop.candidates, pred, CFG.scoring, CFG.vehicle, lanes)
        sel = on_lane(prop, target)
        assert sel.size == len(CFG.fast.target_speed_factors)
        scored[name] = (prop.candidates.states[sel], sc.terms[sel], sc.collision_step[sel])
    states0, terms0, step0 = scored["none"]
    states1, terms1, step1 = scored["lane_change"]
    # the same manoeuvres (same path, offset and target speeds) ...
    np.testing.assert_array_equal(states1, states0)
    # ... hit by the follower: at fault without feedback, and equally so with it
    assert (step0 >= 0).all()
    np.testing.assert_array_equal(step1, step0)
    np.testing.assert_array_equal(terms1[:, ScoreTerm.COLLISION], terms0[:, ScoreTerm.COLLISION])


@pytest.mark.parametrize("ego_lane,target,action", CASES)
def test_planner_scores_the_lane_change_as_without_feedback(
    ego_lane: int, target: int, action: MetaAction
) -> None:
    scene = follower_scene(ego_lane, target)
    collision: dict[str, dict[str, float]] = {}
    for name, feedback in (("none", None), ("lane_change", fb(action))):
        planner = HybridPlanner(CFG)
        planner.set_feedback(feedback)
        result = planner.plan(scene)
        assert result.pathway == (Pathway.FAST if feedback is None else Pathway.FAST_WITH_FEEDBACK)
        lanes, _, prop = parts(scene, feedback)  # (the same proposal the planner made)
        assert prop.candidates.source == result.candidates.source
        collision[name] = {
            # the speed profile names the manoeuvre (path indices differ with the feedback)
            result.candidates.source[i].rsplit("/", 1)[1]: result.score_terms[
                i, ScoreTerm.COLLISION
            ]
            for i in on_lane(prop, target)
        }
    assert collision["lane_change"] == collision["none"]
    assert all(c > 0.0 for c in collision["none"].values())


def test_current_path_names_the_current_lane() -> None:
    scene = follower_scene(0, 1)
    _, _, keep = parts(scene, None)
    assert keep.current_path == keep.ego_path == 0
    np.testing.assert_array_equal(keep.keeps_lane, keep.path_index == 0)
    assert keep.keeps_lane.any() and not keep.keeps_lane.all()
    # lane change: the target lane is ego_path (the constraints), the current lane is not proposed
    _, _, change = parts(scene, fb(A.LANE_CHANGE_LEFT))
    assert change.ego_path == 0 and change.paths[0].lane_ids[0] == 1
    assert change.current_path == NO_PATH and not change.keeps_lane.any()
    # no lane to the right: the current lane stays the only one, and is kept
    _, _, none_there = parts(scene, fb(A.LANE_CHANGE_RIGHT))
    assert none_there.current_path == 0 and none_there.keeps_lane.all()


def test_current_path_default_and_validation() -> None:
    _, _, prop = parts(follower_scene(0, 1), None)
    old_style = Proposal(
        prop.candidates, prop.paths, prop.path_index, prop.offsets, prop.target_speed, 0
    )
    assert old_style.current_path is None  # the default: the same as ego_path
    np.testing.assert_array_equal(old_style.keeps_lane, prop.keeps_lane)
    with pytest.raises(ValueError, match="current_path"):
        Proposal(
            prop.candidates,
            prop.paths,
            prop.path_index,
            prop.offsets,
            prop.target_speed,
            0,
            len(prop.paths),
        )
