"""Constraints from the scene: which stop lines are on a (cropped) path, which agents get a
keep-out. Found by a probe of the geometry modules."""

from __future__ import annotations

import numpy as np

from hybrid_planner.fast.pdm import Proposal
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.prediction import Prediction
from hybrid_planner.scene_constraints import scene_constraints, stop_line_gap
from hybrid_planner.traffic_rules import stop_line_on
from hybrid_planner.types import Candidates, TrafficLightState
from solvers.dynamics import VehicleParams
from tests.scenes import straight_road_scene


def test_a_stop_line_beyond_a_cropped_path_is_not_on_it() -> None:
    """The proposer's paths are crops that keep every lane id: a red line 200 m ahead was
    projected onto the crop's end and reported 98.75 m ahead."""
    for stop_x, near in ((40.0, True), (200.0, False), (300.0, False)):
        scene = straight_road_scene(v=10.0, light=TrafficLightState.RED, stop_x=stop_x, n_lanes=1)
        full = LaneGraph(scene.lanes).path((0,))
        s_ego = float(full.line.project(scene.ego.state[None, :2])[0][0])
        crop = full.crop(s_ego - 10.0, s_ego + 100.0)
        front = scene.ego.length / 2.0
        assert stop_line_gap(scene, full) == np.float64(stop_x - front)
        gap = stop_line_gap(scene, crop)
        assert (gap == stop_x - front) if near else gap is None
        assert (stop_line_on(crop, scene.stop_lines[0]) is not None) == near


def test_a_far_yellow_line_is_no_phantom_line_at_a_crops_end() -> None:
    """A yellow line 300 m ahead at 25 m/s binds (far enough to stop); on a 150 m crop it was
    reported at the crop's end, 147 m ahead, a line the ego would stop at."""
    scene = straight_road_scene(v=25.0, light=TrafficLightState.YELLOW, stop_x=300.0, n_lanes=1)
    full = LaneGraph(scene.lanes).path((0,))
    s_ego = float(full.line.project(scene.ego.state[None, :2])[0][0])
    assert stop_line_gap(scene, full) == np.float64(300.0 - scene.ego.length / 2.0)
    assert stop_line_gap(scene, full.crop(s_ego - 10.0, s_ego + 150.0)) is None


def _pred(boxes_now: list[list[float]], steps: int = 11) -> Prediction:
    b = np.asarray(boxes_now, float)[None].repeat(steps, 0)
    m = b.shape[1]
    return Prediction(
        ids=np.arange(m),
        kinds=np.ones(m, int),
        boxes=b,
        speed=np.zeros((steps, m)),
        valid=np.ones((steps, m), bool),
        cov=np.zeros((steps, m, 2, 2)),
        method="test",
    )


def test_a_car_beside_the_ego_gets_a_keep_out() -> None:
    """The 'ahead' test compared centres: a car in the next lane with its centre 0.2 m behind
    the ego's was left out of the keep-out."""
    scene = straight_road_scene(v=10.0, n_lanes=2)
    path = LaneGraph(scene.lanes).path((0,))
    cand = Candidates(np.zeros((1, 11, 4)), np.zeros((1, 10, 2)), 0.1, ("x",))
    prop = Proposal(cand, (path,), np.zeros(1, int), np.zeros(1), np.zeros(1), 0)
    boxes = [[-0.2, 3.5, 0, 4.5, 1.8], [20, 0, 0, 4.5, 1.8], [-20, 0, 0, 4.5, 1.8]]
    cs = scene_constraints(scene, prop, _pred(boxes), VehicleParams())
    assert cs.keep_out is not None
    assert cs.keep_out.valid[0].tolist() == [True, True, False]  # beside, ahead, behind


def test_keep_out_ahead_is_along_the_path_not_the_heading() -> None:
    """After a hairpin the agents ahead on the path lie behind the ego's heading: the old test
    (along the ego's heading) left such an agent out of the keep-out."""
    from hybrid_planner.types import EgoState, Scene
    from tests.scenes import lane_along, make_agents

    # out along +x to x = 60, a half circle of radius 12 m, back along -x at y = 24
    out = np.stack((np.linspace(-60.0, 60.0, 121), np.zeros(121)), axis=1)
    a = np.linspace(-np.pi / 2, np.pi / 2, 40)[1:-1]
    turn = np.stack((60.0 + 12.0 * np.cos(a), 12.0 + 12.0 * np.sin(a)), axis=1)
    back = np.stack((np.linspace(60.0, -60.0, 121), np.full(121, 24.0)), axis=1)
    lane = lane_along(np.concatenate((out, turn, back)))
    scene = Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([0.0, 0.0, 0.0, 10.0]), length=4.5, width=1.8),
        agents=make_agents([]),
        lanes=(lane,),
        route=(0,),
    )
    path = LaneGraph(scene.lanes).path((0,))
    cand = Candidates(np.zeros((1, 11, 4)), np.zeros((1, 10, 2)), 0.1, ("x",))
    prop = Proposal(cand, (path,), np.zeros(1, int), np.zeros(1), np.zeros(1), 0)
    # on the way back (behind the ego's heading, 110 m ahead on the path), a follower, a lead
    boxes = [[-10.0, 24.0, np.pi, 4.5, 1.8], [-20.0, 0.0, 0.0, 4.5, 1.8], [20, 0, 0, 4.5, 1.8]]
    cs = scene_constraints(scene, prop, _pred(boxes), VehicleParams())
    assert cs.keep_out is not None
    assert cs.keep_out.valid[0].tolist() == [True, False, True]


def test_a_follower_behind_the_paths_start_gets_no_keep_out() -> None:
    """An agent before the start of a path cropped just behind the ego projects onto the
    start (s = 0) and must not count as ahead on the path (a follower 25 m behind did, and
    the keep-out pushed the ego at a highway-env junction)."""
    scene = straight_road_scene(v=10.0, n_lanes=1)
    full = LaneGraph(scene.lanes).path((0,))
    s_ego = float(full.line.project(scene.ego.state[None, :2])[0][0])
    path = full.crop(s_ego - 1.0, s_ego + 100.0)  # starts 1 m behind the ego's centre
    cand = Candidates(np.zeros((1, 11, 4)), np.zeros((1, 10, 2)), 0.1, ("x",))
    prop = Proposal(cand, (path,), np.zeros(1, int), np.zeros(1), np.zeros(1), 0)
    boxes = [[-25.0, 0, 0, 4.5, 1.8], [-3.0, 0, 0, 4.5, 1.8], [20, 0, 0, 4.5, 1.8]]
    cs = scene_constraints(scene, prop, _pred(boxes), VehicleParams())
    assert cs.keep_out is not None
    assert cs.keep_out.valid[0].tolist() == [False, False, True]
