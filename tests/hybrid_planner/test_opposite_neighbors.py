"""A lane's left/right neighbour must run the same way: the lane graph refuses one that does not.

``Lane.left_neighbor`` / ``right_neighbor`` are documented as same-direction lanes. A Scene
that names an oncoming lane as a neighbour would otherwise let every consumer (lane-graph walks,
the LANE_CHANGE_* corridor, the proposer's lane-change paths, the slow pathway) steer the ego
into oncoming traffic; the planner refuses such a Scene before any of them sees it.
"""

from __future__ import annotations

import numpy as np
import pytest

from hybrid_planner.config import PlannerConfig, SlowConfig
from hybrid_planner.feedback import lane_change_corridor
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Predictor
from hybrid_planner.types import (
    EgoState,
    Feedback,
    Lane,
    MetaAction,
    PlanningState,
    Scene,
    ValidationError,
)
from tests.scenes import LANE_WIDTH, make_agents

XS = np.linspace(-50.0, 350.0, 81)


def _lane(lid: int, y: float, forward: bool, left: int | None = None) -> Lane:
    """A straight lane along y = ``y``, driving towards +x (``forward``) or -x."""
    centre = np.stack((XS, np.full_like(XS, y)), axis=1)
    # the boundaries follow the driving direction: left is +y driving +x, -y driving -x
    side = np.array([0.0, LANE_WIDTH / 2]) if forward else np.array([0.0, -LANE_WIDTH / 2])
    if not forward:
        centre = centre[::-1]
    return Lane(lid, centre, centre + side, centre - side, 30.0, left_neighbor=left)


def _scene(b_forward: bool) -> Scene:
    """Ego in lane 0 (towards +x) at x = 0; lane 1 beside it on the left, named its left
    neighbour, running towards +x (``b_forward``) or towards -x (oncoming)."""
    lanes = (_lane(0, 0.0, True, left=1), _lane(1, LANE_WIDTH, b_forward))
    return Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([0.0, 0.0, 0.0, 15.0]), length=4.508, width=1.61),
        agents=make_agents([]),
        lanes=lanes,
        route=(0,),
        speed_limit=30.0,
    )


def _change_left() -> Feedback:
    return Feedback((MetaAction.LANE_CHANGE_LEFT,), PlanningState(), None, expires_at=100.0)


def _planner() -> HybridPlanner:
    return HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False)))


def test_lane_graph_refuses_an_oncoming_left_neighbor() -> None:
    with pytest.raises(ValidationError, match=r"lane 0: left_neighbor 1 .*opposite"):
        LaneGraph(_scene(b_forward=False).lanes)


def test_lane_graph_refuses_an_oncoming_right_neighbor() -> None:
    # lane 1 (towards -x) names lane 0 on its right: seen from lane 1 it is on its left side,
    # but either side is refused when the directions differ
    a = _lane(0, 0.0, True)
    b = _lane(1, LANE_WIDTH, False)
    b_bad = Lane(b.id, b.centerline, b.left, b.right, 30.0, right_neighbor=0)
    with pytest.raises(ValidationError, match=r"lane 1: right_neighbor 0 .*opposite"):
        LaneGraph((a, b_bad))


def test_planner_refuses_the_scene_before_any_lane_change() -> None:
    # with a LANE_CHANGE_LEFT active, nothing is proposed into the oncoming lane: plan raises
    # on the scene's lanes first (misuse raises at once, CONVENTIONS "Solvers")
    planner = _planner()
    planner.set_feedback(_change_left())
    with pytest.raises(ValueError, match="opposite"):
        planner.plan(_scene(b_forward=False))


def test_same_direction_left_neighbor_is_still_a_lane_change_target() -> None:
    scene = _scene(b_forward=True)
    lanes = LaneGraph(scene.lanes)
    assert lanes.lanes[0].left_neighbor == 1
    assert lanes.route_corridor((0,)) == frozenset({0, 1})
    planner = _planner()
    pred = Predictor(planner.config.prediction).predict(scene, planner.horizon, 0.1, lanes)
    prop = planner.proposer.propose(scene, pred, lanes, _change_left())
    # the proposer leaves the current lane for the left one ...
    assert [p.lane_ids[0] for p in prop.paths] == [1]
    # ... and the corridor spans both lanes: from lane 1's centre up to its left edge and down
    # to lane 0's right edge
    corridor = lane_change_corridor(scene, prop, lanes, _change_left())
    assert corridor is not None
    assert np.allclose(corridor.left_offset, 0.5 * LANE_WIDTH, atol=0.05)
    assert np.allclose(corridor.right_offset, -1.5 * LANE_WIDTH, atol=0.05)
    # and the planner plans the scene
    result = planner.plan(scene)
    assert np.all(np.isfinite(result.trajectory.states))


def test_a_neighbor_outside_the_lanes_is_still_ignored() -> None:
    # cropped maps name neighbours that are not in the scene: that stays allowed
    lanes = LaneGraph((_lane(0, 0.0, True, left=7),))
    assert 7 not in lanes.lanes
