"""highway-env adapter, tracking controller and closed-loop runner (real envs, no mocks)."""

from __future__ import annotations

import json
import math
import os
from typing import Any

import numpy as np
import pytest

pytest.importorskip("highway_env")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

from highway_env.vehicle.behavior import IDMVehicle  # noqa: E402

from hybrid_planner.adapters.highway_env import (  # noqa: E402
    ACCEL_LIMIT,
    STEER_LIMIT,
    SceneHistory,
    TrackingController,
    arrival_status,
    lane_map,
    make_env,
    scene_from_env,
    to_action,
    to_scene_xy,
)
from hybrid_planner.runners.highway import (  # noqa: E402
    EpisodeResult,
    run_episode,
    run_idm_baseline,
    summarize,
)
from hybrid_planner.types import (  # noqa: E402
    AgentKind,
    Candidates,
    Pathway,
    PlanResult,
    Scene,
    StateIdx,
    Trajectory,
)
from solvers.dynamics import cg_bicycle_step  # noqa: E402

ENV_IDS = ("highway-fast-v0", "merge-v0", "roundabout-v0", "intersection-v0")


# --------------------------------------------------------------------------------------------
# helpers


def _dist_to_polyline(path: np.ndarray, q: np.ndarray) -> float:
    seg = np.diff(path, axis=0)
    rel = q - path[:-1]
    u = np.clip(np.sum(rel * seg, 1) / np.maximum(np.sum(seg**2, 1), 1e-12), 0.0, 1.0)
    return float(np.min(np.linalg.norm(path[:-1] + u[:, None] * seg - q, axis=1)))


def _lane_change_trajectory(
    v: float, dy: float, *, y0: float = 0.0, steps: int = 100, dt: float = 0.1
) -> Trajectory:
    """Constant speed along +x, quintic lateral move of ``dy`` between t = 1 s and 5 s."""
    t = np.arange(steps + 1) * dt
    tau = np.clip((t - 1.0) / 4.0, 0.0, 1.0)
    y = y0 + dy * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)
    x = v * t
    yaw = np.arctan2(np.gradient(y, t), np.gradient(x, t))
    states = np.stack((x, y, yaw, np.full_like(t, v)), axis=1)
    return Trajectory(states, np.zeros((steps, 2)), dt)


def _simulate(
    traj: Trajectory, state: np.ndarray, n: int, hold: float = 0.1, sub: int = 2
) -> tuple[np.ndarray, list[float]]:
    """Track ``traj`` open loop on highway-env's bicycle; returns states and lateral errors."""
    ctrl = TrackingController(hold_dt=hold)
    out, errs = [state], []
    for k in range(n):
        a, d = ctrl.control(traj, state, t_since_plan=k * hold)
        assert abs(a) <= ACCEL_LIMIT + 1e-9 and abs(d) <= STEER_LIMIT + 1e-9
        for _ in range(sub):
            state = cg_bicycle_step(state, np.asarray(a), np.asarray(d), hold / sub, 5.0)
        out.append(state)
        errs.append(_dist_to_polyline(traj.states[:, :2], state[:2]))
    return np.asarray(out), errs


class LaneFollowPlanner:
    """Constant speed along the route's centrelines (no obstacle handling): a test planner."""

    def __init__(self, horizon: int = 30, dt: float = 0.1) -> None:
        self.horizon, self.dt = horizon, dt
        self.calls = 0

    def reset(self) -> None:
        self.calls = 0

    def plan(self, scene: Scene) -> PlanResult:
        self.calls += 1
        ego = scene.ego.state
        pts = np.concatenate([scene.lane(r).centerline for r in scene.route])
        keep = np.concatenate(([True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6))
        pts = pts[keep]
        cum = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))))
        i = int(np.argmin(np.linalg.norm(pts - ego[:2], axis=1)))
        v = float(min(ego[StateIdx.V], scene.speed_limit))
        s = cum[i] + v * self.dt * np.arange(self.horizon + 1)
        x, y = np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])
        yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
        states = np.stack((x, y, yaw, np.full_like(x, v)), axis=1)
        states[0] = ego
        controls = np.zeros((self.horizon, 2))
        cand = Candidates(states[None], controls[None], self.dt, ("lane_follow",))
        return PlanResult(
            trajectory=Trajectory(states, controls, self.dt),
            candidates=cand,
            scores=np.zeros(1),
            score_terms=np.zeros((1, 0)),
            term_names=(),
            uncertainty=np.zeros(1),
            status=np.zeros(1, dtype=np.int64),
            chosen=0,
            pathway=Pathway.FAST,
            switch_reason="none",
            ask_slow=False,
            timings_s={"plan": 0.0},
        )


# --------------------------------------------------------------------------------------------
# environment and lanes


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_lanes_built_and_valid(env_id: str) -> None:
    env = make_env(env_id, seed=0)
    try:
        u: Any = env.unwrapped
        net = u.road.network
        lm = lane_map(env)
        assert lane_map(env) is lm  # cached per network
        graph_idx = {(a, b, i) for a, tos in net.graph.items() for b, ls in tos.items()
                     for i in range(len(ls))}  # fmt: skip
        assert set(lm.ids) == graph_idx
        assert [lane.id for lane in lm.lanes] == list(range(len(graph_idx)))
        for lane in lm.lanes:
            hw = net.get_lane(lm.indices[lane.id])
            p = lane.centerline.shape[0]
            assert 2 <= p <= 400
            step = np.linalg.norm(np.diff(lane.centerline, axis=0), axis=1)
            # s is along the base line for sine lanes, so chords may be a little longer
            assert step.max() <= 1.1 * max(2.0, hw.length / 399)
            for pt in lane.centerline[:: max(1, p // 7)]:
                # the Scene is highway-env's world reflected in the x axis (an involution)
                _, lat = hw.local_coordinates(to_scene_xy(pt))
                assert abs(lat) < 1e-6
            # the left boundary is width/2 to the left of the Scene's driving direction
            for k in (0, p // 2, p - 1):
                w = float(np.linalg.norm(lane.left[k] - lane.right[k]))
                assert w == pytest.approx(hw.width_at(0.0), abs=1e-6)
                if k == 0:
                    h = -float(hw.heading_at(0.0))  # Scene yaw
                    tangent = np.array([math.cos(h), math.sin(h)])
                    rel = lane.left[0] - lane.centerline[0]
                    assert tangent[0] * rel[1] - tangent[1] * rel[0] > 0.0
            assert lane.speed_limit == pytest.approx(float(hw.speed_limit))
            for s in lane.successors:
                assert lm.lane(s).predecessors.count(lane.id) == 1
                gap = np.linalg.norm(lm.lane(s).centerline[0] - lane.centerline[-1])
                assert gap < 8.5
            pairs = ((lane.left_neighbor, "right_neighbor"), (lane.right_neighbor, "left_neighbor"))
            for nb, back in pairs:
                if nb is not None:
                    assert getattr(lm.lane(nb), back) == lane.id
                    assert lm.indices[nb][:2] == lm.indices[lane.id][:2]

        history = SceneHistory()
        scene = scene_from_env(env, history)
        assert scene.route and scene.route[0] == lm.ids[tuple(u.vehicle.lane_index)]
        for a, b in zip(scene.route[:-1], scene.route[1:], strict=True):
            assert b in lm.lane(a).successors
        route_idx = [lm.indices[r] for r in scene.route]
        if env_id == "highway-fast-v0":
            assert len(lm.lanes) == 3 and scene.goal is None
            # highway-env's LANE_LEFT lane (index - 1) is the Scene's left neighbour
            assert lm.lane(lm.ids[("0", "1", 1)]).left_neighbor == lm.ids[("0", "1", 0)]
            assert lm.lane(lm.ids[("0", "1", 1)]).right_neighbor == lm.ids[("0", "1", 2)]
        elif env_id == "merge-v0":
            assert route_idx[-1][:2] == ("c", "d") and scene.goal is not None
        elif env_id == "roundabout-v0":
            assert route_idx[-1] == ("nx", "nxs", 0)
            assert scene.goal is not None and len(scene.goal.polygons) == 2
        else:
            assert route_idx[-1] == ("il1", "o1", 0)
            assert scene.goal is not None and scene.goal.lane_ids == (lm.ids[("il1", "o1", 0)],)
        assert arrival_status(env) in ((None,) if env_id == "highway-fast-v0" else (False,))
    finally:
        env.close()


def test_env_workarounds() -> None:
    pristine = {n: getattr(IDMVehicle, n) for n in ("DISTANCE_WANTED", "COMFORT_ACC_MAX")}
    inter = make_env("intersection-v0", seed=1)
    assert IDMVehicle.DISTANCE_WANTED == 7  # intersection-v0 sets its own values ...
    merge = make_env("merge-v0", seed=1)  # ... and merge must not inherit them
    assert {n: getattr(IDMVehicle, n) for n in pristine} == pristine
    assert merge.max_duration == 60.0  # merge-v0 has no time limit of its own
    inter.step(to_action(0.0, 0.0))
    assert IDMVehicle.DISTANCE_WANTED == 7  # each env steps with its own values
    mu: Any = merge.unwrapped
    merge.step(to_action(0.0, 0.0))
    assert IDMVehicle.DISTANCE_WANTED == pristine["DISTANCE_WANTED"]
    sim, pol = (mu.config[k] for k in ("simulation_frequency", "policy_frequency"))
    assert sim % pol == 0
    t0 = mu.time
    merge.step(to_action(0.0, 0.0))
    assert mu.time == pytest.approx(t0 + 0.1)
    inter.close()
    merge.close()


def test_scene_agents_match_road_vehicles() -> None:
    env = make_env("merge-v0", seed=3)
    try:
        u: Any = env.unwrapped
        history = SceneHistory(length=5)
        ids_seen: list[dict[int, int]] = []
        for step in range(4):
            scene = scene_from_env(env, history)
            others = [v for v in u.road.vehicles if v is not u.vehicle]
            n_obj = len(u.road.objects)
            assert scene.agents.n == len(others) + n_obj
            assert np.allclose(scene.ego.state[:2], to_scene_xy(u.vehicle.position))
            assert scene.ego.state[2] == pytest.approx(-u.vehicle.heading, abs=1e-12)
            assert scene.ego.state[3] == pytest.approx(u.vehicle.speed)
            assert (scene.ego.length, scene.ego.width) == (5.0, 2.0)
            for j, v in enumerate(others):
                assert np.allclose(scene.agents.boxes[j, :2], to_scene_xy(v.position))
                assert scene.agents.velocity[j] == pytest.approx(v.speed)
                assert scene.agents.kinds[j] == AgentKind.CAR
            assert np.all(
                scene.agents.kinds[len(others) :] == AgentKind.STATIC
            )  # ramp-end obstacle
            # the last history row is now; validity grows one step at a time
            assert np.allclose(scene.agents.history[:, -1, :2], scene.agents.boxes[:, :2])
            assert np.all(scene.agents.history_valid[: len(others)].sum(axis=1) == step + 1)
            assert scene.ego.history_valid.sum() == step  # ego history ends one step before now
            agent_ids = scene.agents.ids[: len(others)]
            ids_seen.append({id(v): int(k) for v, k in zip(others, agent_ids, strict=True)})
            env.step(to_action(0.0, 0.0))
        for a, b in zip(ids_seen[:-1], ids_seen[1:], strict=True):
            assert all(b[key] == a[key] for key in a if key in b)  # stable ids
        assert scene.t == pytest.approx(0.3) and scene.dt == pytest.approx(0.1)
        assert scene.speed_limit == pytest.approx(u.vehicle.lane.speed_limit)
    finally:
        env.close()


# --------------------------------------------------------------------------------------------
# controller


def test_to_action_normalisation() -> None:
    # highway-env's steering is the Scene's mirrored (module docstring)
    assert np.allclose(to_action(2.5, math.pi / 8), [0.5, -0.5])
    assert np.allclose(to_action(-20.0, -3.0), [-1.0, 1.0])


def _heading_change(line: np.ndarray) -> float:
    d = np.diff(line, axis=0)
    yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    return float(yaw[-1] - yaw[0])


def _lane_map_of(env_id: str) -> Any:
    env = make_env(env_id, seed=0)
    try:
        return lane_map(env)
    finally:
        env.close()


def test_scene_left_and_right_are_highway_env_left_and_right() -> None:
    """The Scene is highway-env's world as its screen shows it, in a y-up frame."""
    lm = _lane_map_of("highway-fast-v0")
    lanes = [lm.lane(lm.ids[("0", "1", i)]) for i in range(3)]
    # highway-env's LANE_LEFT goes to index - 1: the Scene's left neighbour, on the left
    assert [la.left_neighbor for la in lanes] == [None, lanes[0].id, lanes[1].id]
    assert [la.right_neighbor for la in lanes] == [lanes[1].id, lanes[2].id, None]
    assert lanes[0].centerline[0, 1] > lanes[1].centerline[0, 1]  # driving +x: left is +y
    lm = _lane_map_of("intersection-v0")
    # highway-env's _make_road: ir0 -> il1 is its "left turn", ir0 -> il3 its "right turn"
    left = lm.lane(lm.ids[("ir0", "il1", 0)]).centerline
    right = lm.lane(lm.ids[("ir0", "il3", 0)]).centerline
    assert _heading_change(left) == pytest.approx(math.pi / 2, abs=0.2)  # (chords)
    assert _heading_change(right) == pytest.approx(-math.pi / 2, abs=0.2)
    lm = _lane_map_of("roundabout-v0")
    ring = lm.lane(lm.ids[("se", "ex", 0)]).centerline
    assert _heading_change(ring) > 0.5  # right-hand traffic: counter-clockwise ring


def test_positive_scene_steering_turns_left_in_the_scene() -> None:
    env = make_env("highway-fast-v0", seed=0, config_overrides={"vehicles_count": 0})
    try:
        history = SceneHistory()
        yaw0 = scene_from_env(env, history).ego.state[2]
        for _ in range(3):
            env.step(to_action(0.0, 0.02))
        scene = scene_from_env(env, history)
        assert scene.ego.state[2] > yaw0 + 0.01
        assert scene.ego.steer == pytest.approx(0.02, abs=1e-6)  # read back in the Scene frame
    finally:
        env.close()


@pytest.mark.parametrize("v", [10.0, 20.0, 30.0])
def test_controller_lane_keeping_open_loop(v: float) -> None:
    traj = _lane_change_trajectory(v, dy=0.0)
    states, errs = _simulate(traj, np.array([0.0, 0.3, 0.0, v]), 60)
    assert max(errs[20:]) < 0.05  # converged from a 0.3 m offset within 2 s
    assert errs[-1] < 0.01
    assert np.allclose(states[:, 3], v, atol=1e-6)


@pytest.mark.parametrize("v", [10.0, 20.0, 30.0])
def test_controller_lane_change_open_loop(v: float) -> None:
    traj = _lane_change_trajectory(v, dy=4.0)
    states, errs = _simulate(traj, traj.states[0].copy(), 80)
    assert max(errs) < 0.25
    assert abs(states[-1, 1] - 4.0) < 0.05 and abs(states[-1, 2]) < 0.02


def test_controller_speed_tracking_and_no_reverse() -> None:
    dt, n = 0.1, 60
    t = np.arange(n + 1) * dt
    v_plan = np.maximum(10.0 - 3.0 * t, 0.0)  # brake at 3 m/s^2 to a stop
    x = np.concatenate(([0.0], np.cumsum(0.5 * (v_plan[1:] + v_plan[:-1]) * dt)))
    states = np.stack((x, np.zeros_like(x), np.zeros_like(x), v_plan), axis=1)
    controls = np.stack((np.diff(v_plan) / dt, np.zeros(n)), axis=1)
    traj = Trajectory(states, controls, dt)
    out, _ = _simulate(traj, states[0].copy(), n)
    assert np.all(out[:, 3] >= -1e-9)  # never reverses
    assert np.max(np.abs(out[:30, 3] - v_plan[:30])) < 0.2
    assert out[-1, 3] < 0.05 and abs(out[-1, 0] - x[-1]) < 1.0


def test_controller_in_env_lane_change() -> None:
    env = make_env("highway-fast-v0", seed=0, config_overrides={"vehicles_count": 0})
    try:
        u: Any = env.unwrapped
        lm = lane_map(env)
        ego_lane = lm.lane(lm.ids[tuple(u.vehicle.lane_index)])
        target_id = ego_lane.left_neighbor if ego_lane.left_neighbor is not None else (
            ego_lane.right_neighbor
        )  # fmt: skip
        assert target_id is not None
        target = u.road.network.get_lane(lm.indices[target_id])
        history = SceneHistory()
        ego0 = scene_from_env(env, history).ego.state
        v = float(ego0[3])
        dy = float(lm.lane(target_id).centerline[0, 1] - ego0[1])  # Scene frame, lanes along +x
        base = _lane_change_trajectory(v, dy=dy, steps=80)
        states = base.states.copy()
        states[:, 0] += ego0[0]
        states[:, 1] += ego0[1]
        traj = Trajectory(states, base.controls, base.dt)
        ctrl = TrackingController(hold_dt=0.1)
        errs = []
        for k in range(70):
            state = scene_from_env(env, history).ego.state
            env.step(to_action(*ctrl.control(traj, state, t_since_plan=k * 0.1)))
            pos = to_scene_xy(u.vehicle.position)
            errs.append(_dist_to_polyline(traj.states[:, :2], pos))
        assert not u.vehicle.crashed
        assert max(errs) < 0.3
        assert u.vehicle.lane_index == lm.indices[target_id]
        assert abs(target.local_coordinates(u.vehicle.position)[1]) < 0.1
    finally:
        env.close()


# --------------------------------------------------------------------------------------------
# closed loop


def test_short_episode_lane_follow() -> None:
    planner = LaneFollowPlanner()
    res = run_episode(planner, "highway-fast-v0", seed=0, max_steps=30)
    assert isinstance(res, EpisodeResult)
    assert not res.crashed and not res.offroad and res.arrived is None
    assert res.steps == 30 and planner.calls == 30
    assert res.duration_s == pytest.approx(3.0)
    assert res.mean_speed > 20.0
    assert res.distance_m == pytest.approx(res.mean_speed * 3.0, rel=0.1)
    assert len(res.cycle_ms) == len(res.cycle_cpu_ms) == 30
    assert 0.0 < res.cycle_ms_p50 <= res.cycle_ms_p95 <= res.cycle_ms_max
    assert res.pathways == {"fast": 30}
    summary = summarize([res])
    assert summary["crash_rate"] == 0.0 and summary["arrival_rate"] is None


def test_intersection_lane_follow_arrives() -> None:
    """Following the route through the turn (no traffic) reaches the env's exit."""
    res = run_episode(
        LaneFollowPlanner(),
        "intersection-v0",
        seed=0,
        config_overrides={"initial_vehicle_count": 0, "spawn_probability": 0.0},
        stop_on_arrival=True,
    )
    assert not res.crashed and not res.offroad and res.arrived is True


def test_hybrid_planner_short_episode() -> None:
    planner_mod = pytest.importorskip("hybrid_planner.planner")
    try:
        planner = planner_mod.HybridPlanner()
    except Exception as exc:  # the planner is still being built by its owner
        pytest.skip(f"HybridPlanner() not constructible yet: {exc}")
    res = run_episode(planner, "highway-fast-v0", seed=0, max_steps=15)
    assert not res.crashed and res.steps == 15
    assert len(res.cycle_ms) == 15


def test_idm_baseline_one_seed() -> None:
    res = run_idm_baseline("merge-v0", seed=0)
    assert not res.crashed and res.arrived is True and res.completed
    assert res.cycle_ms == [] and res.steps > 50
    assert 15.0 < res.mean_speed < 30.0


# --------------------------------------------------------------------------------------------
# roundabout joins and route, highway-env preset


def test_roundabout_route_path_is_smooth() -> None:
    """The route's reference path joins entry, ring and exit without jumps or kinks."""
    from hybrid_planner.lane_graph import LaneGraph

    env = make_env("roundabout-v0", seed=0)
    try:
        scene = scene_from_env(env, SceneHistory())
        g = LaneGraph(scene.lanes)
        p = g.path(scene.route)
        xy = p.line.xy
        steps = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert steps.max() < 1.5
        d = np.diff(xy, axis=0)
        h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        rate = np.abs(np.diff(h)) / steps[1:]
        assert rate.max() < 0.2  # [rad/m]; a straight jump across the 5.6 m gaps gives ~0.8
    finally:
        env.close()


def test_roundabout_route_leaving_the_ring() -> None:
    """Just past the ring's lane end highway-env may call the ego's lane the next ring lane;
    the route then still takes the exit instead of going round again."""
    env = make_env("roundabout-v0", seed=0)
    try:
        u: Any = env.unwrapped
        lm = lane_map(env)
        from hybrid_planner.adapters.highway_env import route_lane_ids

        ego = u.vehicle
        ego.position = np.array([8.4, -21.7])
        ego.heading = -2.22
        ego.lane_index = ("nx", "ne", 1)
        route = [lm.indices[r] for r in route_lane_ids(env)]
        assert route == [("nx", "nxs", 0)]
        # far along the ring lane it is the ring lane
        lane = u.road.network.get_lane(("nx", "ne", 1))
        ego.position = np.asarray(lane.position(18.0, 0.0))
        route = [lm.indices[r] for r in route_lane_ids(env)]
        assert route[0] == ("nx", "ne", 1)
    finally:
        env.close()


def test_highway_env_preset() -> None:
    from hybrid_planner.config import PlannerConfig
    from hybrid_planner.configs import highway_env_config
    from hybrid_planner.runners.highway import default_planner

    base = PlannerConfig()
    cfg = highway_env_config(base)
    assert cfg.vehicle.length == 5.0 and cfg.vehicle.width == 2.0
    assert cfg.vehicle.wheelbase == pytest.approx(5.0) and cfg.vehicle.b == pytest.approx(2.5)
    assert cfg.vehicle.steer_max == pytest.approx(STEER_LIMIT)
    assert cfg.fast.max_decel == pytest.approx(ACCEL_LIMIT)
    assert cfg.fast.curve_lat_accel > base.fast.curve_lat_accel
    # everything else is the base's
    assert cfg.scoring == base.scoring and cfg.reward == base.reward and cfg.slow == base.slow
    assert highway_env_config() == cfg
    assert default_planner().config == cfg


# --------------------------------------------------------------------------------------------
# completion and the per-cycle log


def test_completion_needs_the_time_limit_or_arrival() -> None:
    # highway has no arrival: completed = the env ended the episode at its time limit
    full = run_episode(
        LaneFollowPlanner(), "highway-fast-v0", seed=0, config_overrides={"duration": 2}
    )
    assert not full.crashed and full.steps == 20 and full.completed
    capped = run_episode(LaneFollowPlanner(), "highway-fast-v0", seed=0, max_steps=5)
    assert not capped.crashed and capped.steps == 5 and not capped.completed
    base = run_idm_baseline("highway-fast-v0", seed=0, max_steps=5)
    assert not base.crashed and not base.completed
    assert summarize([full, capped])["completion_rate"] == 0.5
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(LaneFollowPlanner(), "highway-fast-v0", seed=0, max_steps=0)


def test_cycle_log_has_the_documented_fields(tmp_path: Any) -> None:
    log = tmp_path / "cycles.jsonl"
    run_episode(LaneFollowPlanner(), "highway-fast-v0", seed=0, max_steps=3, log_path=log)
    lines = [json.loads(line) for line in log.read_text().splitlines()]
    cycles, final = lines[:-1], lines[-1]
    assert "episode" in final and len(cycles) == 3
    documented = {
        "step", "chosen", "source", "pathway", "switch_reason", "ask_slow", "best_score",
        "uncertainty", "n_ok", "wall_ms", "cpu_ms", "timings_ms",
    }  # fmt: skip
    for k, rec in enumerate(cycles):
        assert documented <= set(rec)
        assert rec["step"] == k and rec["t"] == pytest.approx(0.1 * k)  # the step planned at
        assert rec["source"] == "lane_follow" and rec["timings_ms"] == {"plan": 0.0}


def test_intersection_arrival_needs_the_route_exit() -> None:
    """highway-env's has_arrived accepts any exit: leaving by the wrong one counted as an
    arrival (and so as completed)."""
    env = make_env("intersection-v0", seed=0)
    u = env.unwrapped
    ego = u.vehicle
    got = {}
    for idx in [("il1", "o1", 0), ("il2", "o2", 0), ("il3", "o3", 0)]:
        lane = u.road.network.get_lane(idx)
        ego.position = lane.position(30.0, 0.0)
        ego.heading = lane.heading_at(30.0)
        ego.on_state_update()
        got[idx[1]] = arrival_status(env)
    env.close()
    assert got == {"o1": True, "o2": False, "o3": False}


def test_an_intersection_exit_does_not_continue_into_the_opposite_lane() -> None:
    """The 8.5 m 'near successor' rule for roundabout gaps linked every intersection exit to
    the same arm's incoming lane 4 m away: a U-turn."""
    env = make_env("intersection-v0", seed=0)
    lm = lane_map(env)
    env.close()
    for lane in lm.lanes:
        idx = lm.indices[lane.id]
        if idx[0].startswith("il") and idx[1].startswith("o"):
            succ = [lm.indices[s] for s in lane.successors]
            assert not any(s[1].startswith("ir") for s in succ), (idx, succ)


def test_roundabout_entries_still_join_the_ring() -> None:
    env = make_env("roundabout-v0", seed=0)
    lm = lane_map(env)
    env.close()
    ends = {lm.indices[lane.id] for lane in lm.lanes if not lane.successors}
    # only the four exits' last lanes end (the ring and its entries keep their successors)
    assert ends == {("sxs", "sxr", 0), ("exs", "exr", 0), ("nxs", "nxr", 0), ("wxs", "wxr", 0)}


def test_an_episode_off_the_road_is_not_completed() -> None:
    """completed ignored off-road: a planner driving 12 m beside the road 'completed'
    highway-fast and 'arrived' on merge (the CommonRoad runner's success needs no off-road)."""
    from hybrid_planner.runners.highway import _Recorder

    env = make_env("highway-fast-v0", seed=0, config_overrides={"vehicles_count": 0})
    rec = _Recorder(env, record_frames=False)
    rec.truncated = True  # the env's time limit
    assert rec.result("highway-fast-v0", 0, 300).completed
    rec.offroad = True
    res = rec.result("highway-fast-v0", 0, 300)
    env.close()
    assert res.offroad and not res.completed
