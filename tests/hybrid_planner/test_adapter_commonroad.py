"""CommonRoad adapter on the shared dev scenarios (and synthetic error cases).

Reference values come from commonroad-io itself (``obstacle.state_at_time``, traffic lights'
``get_state_at_time_step``, ``goal.is_reached``) and from commonroad_dc's solution checker, so
the tests check our conversion against the library, not against itself.
"""

from __future__ import annotations

import math
import time
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable
from functools import cache
from pathlib import Path

import numpy as np
import pytest
import shapely
from commonroad.planning.planning_problem import PlanningProblemSet
from commonroad.scenario.scenario import Scenario
from vehiclemodels import parameters_vehicle2

from hybrid_planner.adapters.commonroad import (
    CommonRoadWorld,
    ScenarioCollisionChecker,
    ScenarioFileError,
    check_solution,
    check_time_step,
    collision_and_offroad,
    load_scenario,
    plan_route,
    vehicle_params,
    write_solution,
)
from hybrid_planner.types import AgentKind, EgoState, TrafficLightState
from solvers.dynamics import centre_state_to_ks, ks_step, ks_to_centre_state
from tests.hybrid_planner.data_paths import require, scenario_files, scenario_params

pytestmark = pytest.mark.data

ONE_PER_DATASET = [p for ds in ("highD", "exiD", "SinD") for p in scenario_params(ds, True)]
ALL = scenario_params()
SOLUTION_STEPS = 15


@cache
def _load(path: Path) -> tuple[Scenario, PlanningProblemSet]:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the dev files carry corrected headers: no dt warning
        return load_scenario(path)


@cache
def _world(path: Path) -> CommonRoadWorld:
    sc, pps = _load(path)
    return CommonRoadWorld(sc, pps, history_len=10, include_recorded_future=False)


def _recorded(sc: Scenario, step: int) -> dict[int, tuple[float, float, float, float]]:
    """Obstacle id -> (x, y, yaw, v) of every obstacle with a recorded state at ``step``."""
    out = {}
    for obs in sc.dynamic_obstacles:
        st = obs.state_at_time(step)
        if st is not None:
            out[obs.obstacle_id] = (*st.position, st.orientation, st.velocity)
    return out


def _simulate(path: Path, steps: int = SOLUTION_STEPS, steer: bool = False) -> np.ndarray:
    """KS rollout from the planning problem's initial state with gentle braking.

    With ``steer``, the steering angle ramps up and back down over the first 6 steps, to at
    most the angle that gives 1 m/s^2 of lateral acceleration at the initial speed (a lane
    keeping correction), at a rate within the steering-rate limit.

    Returns ``(steps+1, 5)`` x_centre, y_centre, yaw, v, steering angle.
    """
    sc, pps = _load(path)
    st = next(iter(pps.planning_problem_dict.values())).initial_state
    p = vehicle_params()
    ks = [centre_state_to_ks(np.array([*st.position, st.orientation, st.velocity]), 0.0, p)]
    delta_max = min(0.1, p.wheelbase / max(float(st.velocity), 1.0) ** 2)
    rate = min(p.steer_rate_max, delta_max / (3 * sc.dt)) if steer else 0.0
    for i in range(steps):
        acc = -0.5 if ks[-1][3] > 1.0 else 0.0
        r = rate if i < 3 else (-rate if i < 6 else 0.0)
        ks.append(ks_step(ks[-1], np.array([acc, r]), sc.dt, p))
    arr = np.array(ks)
    return np.concatenate((ks_to_centre_state(arr, p), arr[:, 4:5]), axis=1)


# --------------------------------------------------------------------------------------------
# loading and the dt guard (synthetic files)


def test_missing_file_is_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioFileError) as err:
        load_scenario(tmp_path / "nope.xml")
    assert "not found" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ScenarioFileError, match="not a file"):
        load_scenario(tmp_path)


@pytest.mark.parametrize(
    "text",
    [
        "this is not xml",
        '<commonRoad timeStepSize="0.1" commonRoadVersion="2020a"><lanelet id="1">',
        "",
    ],
    ids=["garbage", "truncated", "empty"],
)
def test_malformed_file_is_one_line_error(tmp_path: Path, text: str) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text(text)
    with pytest.raises(ScenarioFileError) as err:
        load_scenario(bad)
    assert isinstance(err.value, ValueError)
    assert "bad.xml" in str(err.value) and "\n" not in str(err.value)


def test_truncated_real_file_is_error(tmp_path: Path) -> None:
    src = require(scenario_params("highD", True)[0].values[0])
    bad = tmp_path / "cut.xml"
    bad.write_text(src.read_text()[:5000])
    with pytest.raises(ScenarioFileError, match="malformed"):
        load_scenario(bad)


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_dt_guard_warns_on_wrong_header(tmp_path: Path, path: Path | None) -> None:
    src = require(path)
    sc, _ = _load(src)
    assert check_time_step(sc) == []
    text = src.read_text()
    good = f'timeStepSize="{sc.dt:g}"'
    assert good in text
    wrong = tmp_path / src.name
    wrong.write_text(text.replace(good, 'timeStepSize="0.1"', 1))
    with pytest.warns(UserWarning, match="timeStepSize=0.1 s disagrees"):
        sc_wrong, _ = load_scenario(wrong)
    assert sc_wrong.dt == pytest.approx(0.1)


@pytest.mark.parametrize("path", ALL)
def test_dt_read_from_file_and_consistent(path: Path | None) -> None:
    p = require(path)
    sc, pps = _load(p)  # raises on any warning, i.e. a dt disagreement
    expected = 0.5 if p.parent.name == "SinD" else 0.2
    assert sc.dt == pytest.approx(expected)
    assert _world(p).dt == sc.dt


# --------------------------------------------------------------------------------------------
# scene building


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_scene_agents_are_observable_only(path: Path | None) -> None:
    p = require(path)
    sc, _ = _load(p)
    world = _world(p)
    ego = world.initial_ego()
    h = world.history_len
    for k in (0, 1, 5, 20, 40, 74):
        scene = world.scene(k, ego)
        assert scene.t == pytest.approx(k * sc.dt)
        assert scene.dt == sc.dt
        ag = scene.agents
        assert ag.future is None and ag.future_valid is None  # never the future by default
        rec = _recorded(sc, k)
        assert set(ag.ids.tolist()) == set(rec)  # exactly the agents present at k
        for i, oid in enumerate(ag.ids):
            x, y, yaw, v = rec[int(oid)]
            np.testing.assert_allclose(ag.boxes[i, :2], (x, y))
            assert math.isclose(math.remainder(ag.boxes[i, 2] - yaw, 2 * math.pi), 0, abs_tol=1e-9)
            assert ag.velocity[i] == pytest.approx(v)
            # history: the last row is now; a row is valid iff the recording has that step
            assert ag.history.shape[1:] == (h, 4) and ag.history_valid[i, -1]
            for j in range(h):
                past = _recorded_one(sc, int(oid), k - h + 1 + j)
                assert ag.history_valid[i, j] == (past is not None)
                if past is not None:
                    np.testing.assert_allclose(ag.history[i, j, :2], past[:2])
                else:
                    assert np.all(ag.history[i, j] == 0.0)
        assert set(AgentKind(int(x)) for x in ag.kinds) <= set(AgentKind)


def _recorded_one(sc: Scenario, oid: int, step: int) -> tuple[float, ...] | None:
    if step < 0:
        return None
    st = sc.obstacle_by_id(oid).state_at_time(step)
    return None if st is None else (*st.position, st.orientation, st.velocity)


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_obstacles_vanish_when_recording_ends(path: Path | None) -> None:
    p = require(path)
    sc, _ = _load(p)
    world = _world(p)
    ego = world.initial_ego()
    ended = [
        o for o in sc.dynamic_obstacles if o.prediction.final_time_step < world.final_time_step
    ]
    assert ended, "expected some recording to end before the scenario does"
    obs = ended[0]
    last = obs.prediction.final_time_step
    assert obs.obstacle_id in world.scene(last, ego).agents.ids
    assert obs.obstacle_id not in world.scene(last + 1, ego).agents.ids


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_recorded_future_only_when_asked(path: Path | None) -> None:
    p = require(path)
    sc, _ = _load(p)
    world = _world(p)
    k, f = 10, 8
    ag = world.scene(k, world.initial_ego(), include_recorded_future=True, future_len=f).agents
    assert ag.future is not None and ag.future_valid is not None
    assert ag.future.shape == (ag.n, f, 4)
    for i, oid in enumerate(ag.ids):
        for j in range(f):
            rec = _recorded_one(sc, int(oid), k + 1 + j)
            assert ag.future_valid[i, j] == (rec is not None)
            if rec is not None:
                np.testing.assert_allclose(ag.future[i, j, :2], rec[:2])


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_lanes_route_and_goal(path: Path | None) -> None:
    p = require(path)
    sc, pps = _load(p)
    world = _world(p)
    scene = world.scene(0, world.initial_ego())
    net = sc.lanelet_network
    ids = {lane.id for lane in scene.lanes}
    assert set(world.route) <= ids and scene.route and scene.route[-1] == world.route[-1]
    for lane in scene.lanes:
        assert lane.centerline.shape == lane.left.shape == lane.right.shape
        np.testing.assert_allclose(lane.centerline, 0.5 * (lane.left + lane.right))
        ll = net.find_lanelet_by_id(lane.id)
        assert set(lane.successors) == set(ll.successor)
        assert set(lane.predecessors) == set(ll.predecessor)
        for nb, adj, same in (
            (lane.left_neighbor, ll.adj_left, ll.adj_left_same_direction),
            (lane.right_neighbor, ll.adj_right, ll.adj_right_same_direction),
        ):
            assert nb == (adj if same else None)
        assert lane.speed_limit > 0
    if p.parent.name == "highD":  # MAX_SPEED sign, stored in m/s in CommonRoad files
        assert scene.speed_limit == pytest.approx(33.33)
    else:
        assert math.isinf(scene.speed_limit)
    # the goal: same time window in seconds, same verdict on the initial state as commonroad-io
    pp = next(iter(pps.planning_problem_dict.values()))
    goal = scene.goal
    assert goal is not None and goal.polygons and goal.time is not None
    gs = pp.goal.state_list[0]
    assert goal.time == pytest.approx((gs.time_step.start * sc.dt, gs.time_step.end * sc.dt))
    st = pp.initial_state
    inside = any(shapely.Polygon(poly).covers(shapely.Point(st.position)) for poly in goal.polygons)
    assert goal.velocity is not None and goal.yaw is not None
    v_ok = goal.velocity[0] <= st.velocity <= goal.velocity[1]
    mid, half = 0.5 * (goal.yaw[0] + goal.yaw[1]), 0.5 * (goal.yaw[1] - goal.yaw[0])
    yaw_ok = abs(math.remainder(st.orientation - mid, 2 * math.pi)) <= half
    assert (inside and v_ok and yaw_ok) == pp.goal.is_reached(st)


def test_lanes_outside_radius_are_dropped() -> None:
    p = require(scenario_params("exiD", True)[0].values[0])
    sc, pps = _load(p)
    near = CommonRoadWorld(sc, pps, lane_radius=30.0)
    far = CommonRoadWorld(sc, pps, lane_radius=1e4)
    ego = near.initial_ego()
    n_near = len(near.scene(0, ego).lanes)
    n_far = len(far.scene(0, ego).lanes)
    assert n_far == len(sc.lanelet_network.lanelets) and n_near < n_far
    assert set(near.route) <= {lane.id for lane in near.scene(0, ego).lanes}


def test_traffic_lights_change_over_time() -> None:
    p = require(scenario_params("SinD", True)[0].values[0])
    sc, _ = _load(p)
    world = _world(p)
    ego = world.initial_ego()
    seen: dict[int, set[TrafficLightState]] = {}
    for k in range(0, 75):
        scene = world.scene(k, ego)
        lit = [s for s in scene.stop_lines if s.light_id is not None]
        assert lit, "SinD stop lines are signalled"
        for s in lit:
            assert s.light_id is not None and s.light is not None
            light = sc.lanelet_network.find_traffic_light_by_id(s.light_id)
            assert s.light.value == _cr_light_value(light.get_state_at_time_step(k))
            assert s.active == s.light.must_stop
            seen.setdefault(s.light_id, set()).add(s.light)
    assert any(len(v) >= 2 for v in seen.values()), "no light changed over 75 steps"
    assert any(TrafficLightState.RED in v and TrafficLightState.GREEN in v for v in seen.values())


def _cr_light_value(state: object) -> str:
    value = str(getattr(state, "value", state))
    return {"redYellow": "red_yellow"}.get(value, value)


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_scene_build_is_fast(path: Path | None) -> None:
    p = require(path)
    world = _world(p)
    ego = world.initial_ego()
    times = []
    for k in range(75):
        t0 = time.perf_counter()
        world.scene(k, ego)
        times.append(time.perf_counter() - t0)
    # target < 5 ms per step (measured ~0.2-1 ms); loose bound for a loaded shared machine
    assert float(np.median(times)) < 0.02


def test_ego_comes_from_caller() -> None:
    p = require(scenario_params("highD", True)[0].values[0])
    world = _world(p)
    ego = EgoState(
        state=np.array([100.0, -30.0, 0.1, 12.0]),
        length=4.5,
        width=1.8,
        history=np.zeros((3, 4)),
        history_valid=np.array([False, True, True]),
    )
    scene = world.scene(3, ego)
    assert scene.ego is ego


def test_scene_takes_a_route_of_the_callers() -> None:
    """``route=`` replaces the planning problem's route (open-loop evaluation: another road
    user's route); its lanes are in the scene, an unknown lanelet is an error."""
    p = require(scenario_params("highD", True)[0].values[0])
    world = _world(p)
    ego = world.initial_ego()
    own = world.scene(3, ego)
    other = tuple(i for i in world.lanes if i not in own.route)[:1]
    assert other, "a highD map has lanelets off the planning problem's route"
    scene = world.scene(3, ego, route=other)
    assert scene.route == other
    assert set(other) <= {lane.id for lane in scene.lanes}
    with pytest.raises(ValueError, match="not in the map"):
        world.scene(3, ego, route=(-12345,))


# --------------------------------------------------------------------------------------------
# routes


@pytest.mark.parametrize("path", ALL)
def test_route_found(path: Path | None) -> None:
    p = require(path)
    sc, pps = _load(p)
    pp = next(iter(pps.planning_problem_dict.values()))
    net = sc.lanelet_network
    route = plan_route(net, pp.initial_state, pp.goal)
    assert route, f"no route in {p.name}"
    first = net.find_lanelet_by_id(route[0])
    assert first.polygon.shapely_object.buffer(0.5).contains(
        shapely.Point(pp.initial_state.position)
    )
    assert route[-1] in _world(p).goal_lane_ids
    # the route ends in a lanelet that covers part of the goal, not one that touches its edge
    last = net.find_lanelet_by_id(route[-1]).polygon.shapely_object
    goal = shapely.union_all([shapely.Polygon(g) for g in _world(p).goal.polygons])
    assert last.intersection(goal).area > 0.05 * goal.area
    for a, b in zip(route, route[1:], strict=False):
        ll = net.find_lanelet_by_id(a)
        lane_change = (b == ll.adj_left and ll.adj_left_same_direction) or (
            b == ll.adj_right and ll.adj_right_same_direction
        )
        assert b in ll.successor or lane_change, f"{a} -> {b} is not a drivable edge"
    assert _world(p).route == route


# --------------------------------------------------------------------------------------------
# vehicle parameters, solutions, collision metrics


def test_vehicle_params_from_vehiclemodels() -> None:
    p = vehicle_params("BMW_320i")
    ref = parameters_vehicle2.parameters_vehicle2()
    assert (p.length, p.width, p.a, p.b) == (ref.l, ref.w, ref.a, ref.b)
    assert (p.steer_max, p.steer_rate_max) == (ref.steering.max, ref.steering.v_max)
    assert (p.v_switch, p.a_max) == (ref.longitudinal.v_switch, ref.longitudinal.a_max)
    assert vehicle_params("FORD_ESCORT").length != p.length
    assert vehicle_params("VW_VANAGON").length != p.length
    with pytest.raises(ValueError, match="unknown vehicle type"):
        vehicle_params("TESLA")


def test_write_solution_rejects_bad_input(tmp_path: Path) -> None:
    p = require(scenario_params("highD", True)[0].values[0])
    sc, pps = _load(p)
    pid = next(iter(pps.planning_problem_dict))
    with pytest.raises(ValueError, match="shape"):
        write_solution(tmp_path / "s.xml", sc, pps, pid, np.zeros((5, 4)))
    with pytest.raises(ValueError, match="non-finite"):
        write_solution(tmp_path / "s.xml", sc, pps, pid, np.full((5, 5), np.nan))
    with pytest.raises(ValueError, match="cost function"):
        write_solution(tmp_path / "s.xml", sc, pps, pid, np.zeros((5, 5)), cost_function="XX")


def test_check_solution_never_raises(tmp_path: Path) -> None:
    p = require(scenario_params("highD", True)[0].values[0])
    sc, pps = _load(p)
    bad = tmp_path / "broken.xml"
    bad.write_text("<nope")
    res = check_solution(sc, pps, bad)
    assert res["valid"] is False and res["solution_feasible"] is False
    assert res["obstacle_collision"] is True and "cannot read" in res["messages"]["goal_reached"]


def _solution_checks(path: Path, tmp_path: Path) -> dict[str, object]:
    sc, pps = _load(path)
    pid = next(iter(pps.planning_problem_dict))
    traj = _simulate(path, steps=10)
    out = tmp_path / f"{path.stem}.solution.xml"
    write_solution(out, sc, pps, pid, traj)
    assert out.is_file()
    return check_solution(sc, pps, out, checks=("starts_at_correct_state", "solution_feasible"))


@pytest.mark.parametrize("path", ONE_PER_DATASET)
def test_written_solution_passes_checker(tmp_path: Path, path: Path | None) -> None:
    p = require(path)
    sc, pps = _load(p)
    pid = next(iter(pps.planning_problem_dict))
    traj = _simulate(p, steer=True)
    out = tmp_path / "sol.xml"
    write_solution(out, sc, pps, pid, traj)
    res = check_solution(sc, pps, out)
    assert res["starts_at_correct_state"], res["messages"]
    assert res["solution_feasible"], res["messages"]
    # our collision metric agrees with the checker's obstacle and boundary verdicts
    col = collision_and_offroad(sc, traj, 0, vehicle_params())
    assert col.collision == res["obstacle_collision"]
    assert col.offroad == res["boundary_collision"]
    # a solution with a step out of the KS limits is caught, not crashed on
    jump = traj.copy()
    jump[5:, 0] += 5.0
    bad = write_solution(out, sc, pps, pid, jump)
    res_bad = check_solution(sc, pps, bad, checks=("starts_at_correct_state", "solution_feasible"))
    assert res_bad["solution_feasible"] is False and not res_bad["valid"]


@pytest.mark.slow
@pytest.mark.parametrize("path", [p for p in ALL if p not in ONE_PER_DATASET] or ALL)
def test_all_dev_solutions_start_right_and_are_feasible(tmp_path: Path, path: Path | None) -> None:
    p = require(path)
    res = _solution_checks(p, tmp_path)
    assert res["starts_at_correct_state"] and res["solution_feasible"], res["messages"]


def test_collision_metric_finds_first_step() -> None:
    p = require(scenario_params("highD", True)[0].values[0])
    sc, _ = _load(p)
    checker = ScenarioCollisionChecker(sc, vehicle_params())
    obs = sc.dynamic_obstacles[0]
    # an ego parked on an obstacle's recorded position at step 3 collides exactly from there
    states = []
    for k in range(0, 6):
        st = obs.state_at_time(3)
        states.append([*st.position, st.orientation, 0.0, 0.0] if k >= 3 else [0.0, 1e4, 0, 0, 0])
    res = collision_and_offroad(sc, np.array(states), 0, checker=checker)
    assert res.collision and res.first_collision_step == 3
    assert obs.obstacle_id in res.collision_obstacle_ids
    assert res.offroad and res.first_offroad_step == 0  # (0, 1e4) is far off the road
    # on an outer lane's centreline: on the road; 3 m beyond its right boundary: off it
    lane = next(ln for ln in _world(p).lanes.values() if ln.right_neighbor is None)
    mid = len(lane.right) // 2
    d = lane.right[mid] - lane.left[mid]
    beside = lane.right[mid] + 3.0 * d / np.linalg.norm(d)
    t = lane.centerline[mid + 1] - lane.centerline[mid]
    yaw = math.atan2(t[1], t[0])
    assert not checker.offroad(lane.centerline[mid, 0], lane.centerline[mid, 1], yaw)
    assert checker.offroad(beside[0], beside[1], yaw)


def test_data_present_or_skipped() -> None:
    # documents the data contract: 21 dev scenarios, each with its recorded solution beside it
    files = scenario_files()
    if not files:
        require(None)
    assert len(files) == 21
    assert all(f.with_name(f.name.replace(".cr.xml", ".solution.xml")).is_file() for f in files)


# --------------------------------------------------------------------------------------------
# edited copies of a real file: static obstacles, set-based predictions, broken content


def _edit(src: Path, dst: Path, fn: Callable[[ET.Element], None]) -> Path:
    """Copy a scenario file with ``fn`` applied to its XML root."""
    tree = ET.parse(src)
    fn(tree.getroot())
    tree.write(dst, encoding="unicode")
    return dst


def _before_problem(root: ET.Element, elem: ET.Element) -> None:
    root.insert(list(root).index(root.find("planningProblem")), elem)  # type: ignore[arg-type]


def _parked(oid: int, x: float, y: float, yaw: float = 0.0) -> ET.Element:
    return ET.fromstring(
        f'<staticObstacle id="{oid}"><type>parkedVehicle</type><shape><rectangle>'
        "<length>4.5</length><width>2.0</width></rectangle></shape><initialState>"
        "<time><exact>0</exact></time><position><point>"
        f"<x>{x}</x><y>{y}</y></point></position><orientation><exact>{yaw}</exact></orientation>"
        "<velocity><exact>0.0</exact></velocity></initialState></staticObstacle>"
    )


def _highd() -> Path:
    return require(scenario_params("highD", True)[0].values[0])


@pytest.mark.parametrize("keep_traffic", [True, False], ids=["with-traffic", "alone"])
def test_static_obstacles_present_at_every_step(tmp_path: Path, keep_traffic: bool) -> None:
    def add(root: ET.Element) -> None:
        if not keep_traffic:
            for e in root.findall("dynamicObstacle"):
                root.remove(e)
        _before_problem(root, _parked(900, 300.0, -33.2, 0.1))

    sc, pps = load_scenario(_edit(_highd(), tmp_path / "s.cr.xml", add))
    world = CommonRoadWorld(sc, pps, history_len=5, future_len=4)
    last = world.final_time_step
    assert last == (75 if keep_traffic else 0)
    for k in (0, 1, last, last + 1, 500, 1879):
        ag = world.agents_at(k, include_recorded_future=True)
        assert 900 in ag.ids.tolist(), k
        i = ag.ids.tolist().index(900)
        np.testing.assert_allclose(ag.boxes[i], (300.0, -33.2, 0.1, 4.5, 2.0))
        assert ag.velocity[i] == 0.0 and ag.kinds[i] == AgentKind.STATIC
        # the whole history (also before step 0) and the whole recorded future are valid
        assert ag.history_valid[i].all() and ag.future_valid is not None
        assert ag.future_valid[i].all() and ag.future is not None
        np.testing.assert_allclose(ag.history[i, :, :2], np.tile((300.0, -33.2), (5, 1)))
        np.testing.assert_allclose(ag.future[i, :, :2], np.tile((300.0, -33.2), (4, 1)))
        if k > last:  # dynamic obstacles still vanish after their recording
            assert ag.ids.tolist() == [900]


def _occupancy_set(shapes: list[str], start: int) -> str:
    occ = "".join(
        f"<occupancy><shape>{shp}</shape><time><exact>{start + j}</exact></time></occupancy>"
        for j, shp in enumerate(shapes)
    )
    return f"<occupancySet>{occ}</occupancySet>"


def _set_based(oid: int, x0: float, y: float, shapes: list[str]) -> ET.Element:
    return ET.fromstring(
        f'<dynamicObstacle id="{oid}"><type>car</type><shape><rectangle><length>4.0</length>'
        "<width>2.0</width></rectangle></shape><initialState><time><exact>0</exact></time>"
        f"<position><point><x>{x0}</x><y>{y}</y></point></position><orientation><exact>0.0"
        "</exact></orientation><velocity><exact>10.0</exact></velocity></initialState>"
        f"{_occupancy_set(shapes, 1)}</dynamicObstacle>"
    )


def test_set_based_prediction_becomes_states(tmp_path: Path) -> None:
    n, step = 20, 2.0  # occupancies at steps 1..20, centres 2 m apart: 10 m/s at dt 0.2 s
    rects = [
        f"<rectangle><length>4.6</length><width>2.2</width><orientation>0.05</orientation>"
        f"<center><x>{50.0 + step * k}</x><y>-37.1</y></center></rectangle>"
        for k in range(1, n + 1)
    ]
    circles = [
        f"<circle><radius>1.5</radius><center><x>{80.0 + step * k}</x><y>-41.1</y></center>"
        "</circle>"
        for k in range(1, n + 1)
    ]

    def add(root: ET.Element) -> None:
        for e in root.findall("dynamicObstacle"):
            root.remove(e)
        _before_problem(root, _set_based(901, 50.0, -37.1, rects))
        _before_problem(root, _set_based(902, 80.0, -41.1, circles))

    sc, pps = load_scenario(_edit(_highd(), tmp_path / "s.cr.xml", add))
    assert type(sc.obstacle_by_id(901).prediction).__name__ == "SetBasedPrediction"
    world = CommonRoadWorld(sc, pps)
    assert world.final_time_step == n
    for k in (1, 7, n):
        ag = world.agents_at(k)
        assert sorted(ag.ids.tolist()) == [901, 902]
        i, j = ag.ids.tolist().index(901), ag.ids.tolist().index(902)
        # rectangle: its centre and orientation; circle: its centre, heading along the motion
        np.testing.assert_allclose(ag.boxes[i, :3], (50.0 + step * k, -37.1, 0.05))
        np.testing.assert_allclose(ag.boxes[j, :3], (80.0 + step * k, -41.1, 0.0), atol=1e-9)
        np.testing.assert_allclose(ag.boxes[i, 3:], (4.0, 2.0))  # the obstacle's own shape
        assert ag.velocity[i] == pytest.approx(step / sc.dt)
        assert ag.velocity[j] == pytest.approx(step / sc.dt)
    assert world.agents_at(n + 1).n == 0  # gone when the occupancies end


def _no_lanelets(root: ET.Element) -> None:
    for e in root.findall("lanelet") + root.findall("trafficSign"):
        root.remove(e)


def _zero_length_lanelet(root: ET.Element) -> None:
    lanelet = ET.fromstring(
        '<lanelet id="77"><leftBound><point><x>30</x><y>-20</y></point><point><x>30</x>'
        "<y>-20</y></point></leftBound><rightBound><point><x>30</x><y>-23</y></point>"
        "<point><x>30</x><y>-23</y></point></rightBound>"
        "<laneletType>unknown</laneletType></lanelet>"
    )
    root.insert(1 + list(root).index(root.find("lanelet")), lanelet)  # type: ignore[arg-type]


def _set_text(path: str, text: str) -> Callable[[ET.Element], None]:
    def fn(root: ET.Element) -> None:
        elem = root.find(path)
        assert elem is not None, path
        elem.text = text

    return fn


CONTENT_ERRORS: dict[str, tuple[Callable[[ET.Element], None], str]] = {
    "no_lanelets": (_no_lanelets, "no lanelets"),
    "zero_length_lanelet": (_zero_length_lanelet, "lanelet 77: zero length"),
    "dt_inf": (lambda r: r.set("timeStepSize", "inf"), "timeStepSize must be finite"),
    "nan_initial_position": (
        _set_text("planningProblem/initialState/position/point/x", "nan"),
        "planning problem 100781: initial position",
    ),
    "nan_obstacle_position": (
        _set_text("dynamicObstacle/trajectory/state/position/point/y", "nan"),
        r"obstacle \d+: position at time step",
    ),
}


@pytest.mark.parametrize("case", sorted(CONTENT_ERRORS))
def test_broken_content_is_one_line_error_naming_it(tmp_path: Path, case: str) -> None:
    fn, match = CONTENT_ERRORS[case]
    bad = _edit(_highd(), tmp_path / f"{case}.cr.xml", fn)
    with pytest.raises(ScenarioFileError, match=match) as err:
        load_scenario(bad)
    assert str(bad) in str(err.value) and "\n" not in str(err.value)


def test_obstacle_states_without_orientation(tmp_path: Path) -> None:
    def strip(root: ET.Element) -> None:
        for st in root.findall("dynamicObstacle/trajectory/state"):
            st.remove(st.find("orientation"))  # type: ignore[arg-type]

    bad = _edit(_highd(), tmp_path / "noyaw.cr.xml", strip)
    sc, pps = load_scenario(bad)
    ref, _ = _load(_highd())
    # the world copes (heading from the motion) ...
    world = CommonRoadWorld(sc, pps)
    ag = world.agents_at(10)
    for i, oid in enumerate(ag.ids):
        yaw = ref.obstacle_by_id(int(oid)).state_at_time(10).orientation
        assert abs(math.remainder(ag.boxes[i, 2] - yaw, 2 * math.pi)) < 0.05
    # ... commonroad_dc does not: a clear error naming the obstacle, not an AttributeError
    with pytest.raises(ScenarioFileError, match=r"obstacle \d+: state at time step \d+ has no"):
        ScenarioCollisionChecker(sc)
    from hybrid_planner.runners.commonroad import run_scenario

    with pytest.raises(ScenarioFileError, match="noyaw.cr.xml: .*no orientation"):
        run_scenario(bad, max_steps=1, check=False)


def test_collision_checker_failure_is_scenario_error(tmp_path: Path) -> None:
    # bypassing load_scenario's checks: commonroad_dc's own failure, named and in one line
    from commonroad.common.file_reader import CommonRoadFileReader

    fn, _ = CONTENT_ERRORS["no_lanelets"]
    bad = _edit(_highd(), tmp_path / "nolanes.cr.xml", fn)
    sc, _ = CommonRoadFileReader(str(bad)).open()
    with pytest.raises(ScenarioFileError, match="cannot build its collision checker: IndexError"):
        ScenarioCollisionChecker(sc)
