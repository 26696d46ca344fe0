"""The planning cycle on synthetic scenes: stop lines, red lights, lead vehicles, prediction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybrid_planner.config import PlannerConfig, PredictionConfig, SlowConfig, SmoothingConfig
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Predictor
from hybrid_planner.runners.executor import execute
from hybrid_planner.slow.backends import available_backends, register_backend
from hybrid_planner.switching import SwitchConfig
from hybrid_planner.types import (
    Agents,
    CandidateStatus,
    EgoState,
    Pathway,
    PlanResult,
    Scene,
    TrafficLightState,
    ValidationError,
)
from solvers.dynamics import centre_state_to_ks, ks_to_centre_state
from solvers.nlp_refiner import NLPRefiner
from solvers.qp_smoother import SmootherConfig
from tests.scenes import lane_along, make_agents, straight_road_scene

DT_WORLD = 0.2  # [s]


def closed_loop(
    scene0: Scene, steps: int, planner: HybridPlanner | None = None, move_agents: bool = False
) -> tuple[np.ndarray, list[PlanResult]]:
    """Replan every 0.2 s and execute on the KS model; agents move at constant velocity."""
    planner = planner or HybridPlanner()
    p = planner.config.vehicle
    ks = centre_state_to_ks(scene0.ego.state, 0.0, p)
    states, results = [scene0.ego.state.copy()], []
    agents = scene0.agents
    for i in range(steps):
        ego = ks_to_centre_state(ks, p)
        if move_agents and agents.n:
            rows = agents.boxes.copy()
            t = i * DT_WORLD
            rows[:, 0] = scene0.agents.boxes[:, 0] + scene0.agents.velocity * t
            agents = make_agents(np.column_stack((rows[:, :3], scene0.agents.velocity)))
        scene = dataclasses.replace(
            scene0,
            t=i * DT_WORLD,
            dt=DT_WORLD,
            agents=agents,
            ego=EgoState(ego, scene0.ego.length, scene0.ego.width, steer=float(ks[4])),
        )
        results.append(planner.plan(scene))
        ks = execute(ks, results[-1].trajectory, DT_WORLD, p)
        states.append(ks_to_centre_state(ks, p))
    return np.array(states), results


@pytest.mark.parametrize("light", [TrafficLightState.RED, None])
def test_stops_before_red_light_or_stop_line(light: TrafficLightState | None) -> None:
    stop_x = 50.0
    scene = straight_road_scene(v=12.0, light=light, stop_x=stop_x)
    states, _ = closed_loop(scene, 60)
    front = states[:, 0] + scene.ego.length / 2
    assert front.max() < stop_x, "the ego's front crossed the active stop line"
    assert states[-1, 3] < 0.05, "the ego did not come to a stop"
    assert front[-1] > stop_x - 12.0, "stopped far too early"


def test_green_light_is_passed() -> None:
    scene = straight_road_scene(v=12.0, light=TrafficLightState.GREEN, stop_x=50.0)
    states, _ = closed_loop(scene, 40)
    assert states[-1, 0] > 60.0 and states[-1, 3] > 8.0


def test_follows_stopped_lead_without_collision() -> None:
    # a stopped car in the ego's lane, both neighbour lanes blocked too
    scene = straight_road_scene(v=15.0, agents=[[60, 0, 0, 0], [60, 3.5, 0, 0], [60, 7, 0, 0]])
    states, results = closed_loop(scene, 60)
    gap = 60.0 - 4.5 / 2 - (states[:, 0] + scene.ego.length / 2)
    assert gap.min() > 0.5
    assert states[-1, 3] < 0.1
    assert all(r.status[r.chosen] != CandidateStatus.COLLISION for r in results)


def test_overtakes_slow_lead_by_changing_lane() -> None:
    scene = straight_road_scene(v=20.0, agents=[[40, 0, 0, 5]])
    states, _ = closed_loop(scene, 40, move_agents=True)
    assert states[-1, 1] > 2.0, "expected a lane change to the left lane"
    assert states[:, 3].min() > 10.0


def test_reset_plans_a_scenario_as_a_new_planner_does() -> None:
    # the QP solvers keep warm starts between calls (duals, OSQP's adapted rho); reset() drops
    # them with the rest of the planner's memory, so results do not depend on what ran before
    # (e.g. one planner over many seeds)
    cfg = PlannerConfig(slow=SlowConfig(mode="sync"), smoothing=SmoothingConfig(enabled=True))
    follow = straight_road_scene(v=15.0, agents=[[45, 0, 0, 0], [45, 3.5, 0, 0], [45, 7, 0, 0]])
    alone, _ = closed_loop(follow, 12, HybridPlanner(cfg))
    planner = HybridPlanner(cfg)
    closed_loop(straight_road_scene(v=20.0, agents=[[40, 0, 0, 5]]), 8, planner)
    planner.reset()
    after, _ = closed_loop(follow, 12, planner)
    np.testing.assert_array_equal(after, alone)


def test_plan_result_contract() -> None:
    planner = HybridPlanner()
    r = planner.plan(straight_road_scene(v=10.0, agents=[[30, 0, 0, 8]]))
    k, t = r.candidates.k, planner.horizon
    assert 15 <= k <= 30
    assert r.candidates.states.shape == (k, t + 1, 4)
    assert r.trajectory.states.shape == (t + 1, 4) and r.trajectory.controls.shape == (t, 2)
    np.testing.assert_allclose(r.trajectory.states[0], [0.0, 0.0, 0.0, 10.0])
    assert r.scores.shape == (k,) and r.score_terms.shape == (k, len(r.term_names))
    assert {"predict", "propose", "score", "total"} <= set(r.timings_s)
    with pytest.raises(ValidationError, match="expected a Scene"):
        planner.plan("not a scene")  # type: ignore[arg-type]


def test_candidates_respect_vehicle_limits() -> None:
    planner = HybridPlanner()
    p = planner.config.vehicle
    r = planner.plan(straight_road_scene(v=25.0, agents=[[25, 0, 0, 3]]))
    # every candidate the planner may choose; the others carry a status saying why not
    usable = np.isin(
        r.status, [CandidateStatus.OK, CandidateStatus.INACCURATE, CandidateStatus.NOT_SMOOTHED]
    )
    assert usable[r.chosen]
    steer = r.candidates.controls[usable, :, 1]
    rate = np.diff(steer, axis=1) / r.candidates.dt
    assert np.all(np.abs(rate) <= p.steer_rate_max + 1e-9)
    assert np.all(r.candidates.states[usable, :, 3] >= 0.0)
    v = r.candidates.states[usable, :-1, 3]
    yaw_rate = v * np.tan(steer) / p.wheelbase
    acc = r.candidates.controls[usable, :, 0]
    assert np.all(acc**2 + (v * yaw_rate) ** 2 <= p.a_max**2 + 1e-6)


def test_kalman_prediction_constant_velocity() -> None:
    scene = straight_road_scene(agents=[[10, 0, 0, 8]])
    lanes = LaneGraph(scene.lanes)
    pred = Predictor(PredictionConfig()).predict(scene, 30, 0.1, lanes)
    assert pred.boxes.shape == (31, 1, 5) and pred.cov.shape == (31, 1, 2, 2)
    np.testing.assert_allclose(pred.boxes[-1, 0, :2], [10 + 8 * 3.0, 0.0], atol=0.3)
    # uncertainty grows with the horizon
    assert pred.cov[-1, 0, 0, 0] > pred.cov[1, 0, 0, 0] > 0


def test_lane_cv_follows_curved_lane() -> None:
    from hybrid_planner.types import Lane

    th = np.linspace(-np.pi / 2, 0.0, 60)
    r = 50.0
    centre = np.column_stack((r * np.cos(th), r * np.sin(th) + r))
    normal = np.column_stack((np.cos(th), np.sin(th)))
    lane = Lane(0, centre, centre - 1.75 * normal, centre + 1.75 * normal)
    base = straight_road_scene()
    scene = dataclasses.replace(
        base, lanes=(lane,), route=(), agents=make_agents([[0.0, 0.0, 0.0, 10.0]])
    )
    pred = Predictor(PredictionConfig(method="lane_cv")).predict(scene, 30, 0.1, LaneGraph((lane,)))
    end = pred.boxes[-1, 0, :2]
    assert abs(np.hypot(end[0], end[1] - r) - r) < 0.3  # still on the circle


def test_recorded_prediction_needs_future() -> None:
    scene = straight_road_scene(agents=[[10, 0, 0, 8]])
    with pytest.raises(ValueError, match="needs the scene's recorded future"):
        Predictor(PredictionConfig(method="recorded")).predict(
            scene, 10, 0.1, LaneGraph(scene.lanes)
        )
    with pytest.raises(ValueError, match="prediction.method"):
        Predictor(PredictionConfig(method="psychic"))


def test_scene_without_lanes_still_plans() -> None:
    base = straight_road_scene(v=5.0)
    scene = dataclasses.replace(base, lanes=(), route=(), stop_lines=())
    r = HybridPlanner().plan(scene)
    assert r.trajectory.states[-1, 0] > 5.0  # drives on along its heading


def test_planner_config_speed_target_from_config() -> None:
    cfg = PlannerConfig()
    cfg = dataclasses.replace(cfg, fast=dataclasses.replace(cfg.fast, desired_speed=10.0))
    states, _ = closed_loop(straight_road_scene(v=10.0), 30, HybridPlanner(cfg))
    assert abs(states[-1, 3] - 10.0) < 1.0


def test_prepare_builds_the_nlp_ahead_and_plans_as_a_new_planner() -> None:
    # with the NLP refinement the first refining cycle builds a CasADi NLP (0.2-0.5 s);
    # prepare() does that ahead and leaves a planner that plans exactly as a new one
    # (a budget that never stops the refiner here: plans must not depend on the machine's speed)
    smoothing = SmoothingConfig(refine_backend="nlp", refine_budget_s=10.0)
    cfg = PlannerConfig(slow=SlowConfig(mode="sync"), smoothing=smoothing)
    scene = straight_road_scene(v=15.0, agents=[[45, 0, 0, 5], [30, 3.5, 0, 12]])
    alone, _ = closed_loop(scene, 6, HybridPlanner(cfg))
    planner = HybridPlanner(cfg)
    assert isinstance(planner.refiner, NLPRefiner) and not planner.refiner._cache
    planner.prepare(scene)
    built = dict(planner.refiner._cache)
    assert len(built) == 1
    after, _ = closed_loop(scene, 6, planner)
    np.testing.assert_array_equal(after, alone)
    assert planner.refiner._cache == built  # the loop built nothing more


_CONTRACT_PLANNERS: dict[str, HybridPlanner] = {}


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_plan_contract_on_random_scenes(seed: int) -> None:
    # random straight-road scenes (standstill to 40 m/s, off-centre and yawed, steering,
    # unknown or harsh current acceleration; up to 7 cars anywhere around, some stopped or
    # oncoming; a stop line ahead or behind under any light) with each solver-stage set-up
    # (refinement by QP or NLP, smoothing of every candidate, none): plan() never raises and
    # returns a finite plan within the vehicle's bounds, starting at the ego's state
    rng = np.random.default_rng(seed)
    setups = {
        "refine_qp": SmoothingConfig(),
        "refine_nlp": SmoothingConfig(refine_backend="nlp"),
        "smooth_all": SmoothingConfig(enabled=True),
        "raw": SmoothingConfig(enabled=False, refine_top=0),
    }
    name = list(setups)[int(rng.integers(0, len(setups)))]
    if name not in _CONTRACT_PLANNERS:
        cfg = PlannerConfig(slow=SlowConfig(mode="sync"), smoothing=setups[name])
        _CONTRACT_PLANNERS[name] = HybridPlanner(cfg)
    planner = _CONTRACT_PLANNERS[name]
    cars = [
        [
            rng.uniform(-30.0, 80.0),
            rng.choice([0.0, 3.5, 7.0]) + rng.normal(0.0, 0.5),
            rng.choice([0.0, np.pi, rng.uniform(-np.pi, np.pi)]),
            rng.uniform(0.0, 35.0),
        ]
        for _ in range(int(rng.integers(0, 8)))
    ]
    light = [None, TrafficLightState.RED, TrafficLightState.GREEN][int(rng.integers(0, 3))]
    stop_x = None if rng.random() < 0.5 else float(rng.uniform(-5.0, 80.0))
    v0 = 0.0 if rng.random() < 0.2 else float(rng.uniform(0.0, 40.0))
    scene = straight_road_scene(
        v=v0, agents=cars, light=light, stop_x=stop_x, lane=int(rng.integers(0, 3))
    )
    state = scene.ego.state.copy()
    state[1] += rng.normal(0.0, 1.0)
    state[2] += rng.normal(0.0, 0.2)
    steer = 0.0 if rng.random() < 0.5 else float(rng.uniform(-0.3, 0.3))
    accel = None if rng.random() < 0.3 else float(rng.uniform(-10.0, 4.0))
    ego = EgoState(state, scene.ego.length, scene.ego.width, accel=accel, steer=steer)
    result = planner.plan(dataclasses.replace(scene, ego=ego))
    tr = result.trajectory
    assert np.all(np.isfinite(tr.states)) and np.all(np.isfinite(tr.controls))
    np.testing.assert_allclose(tr.states[0], state, atol=1e-9)
    p = planner.config.vehicle
    if v0**2 * abs(np.tan(steer)) / p.wheelbase < 0.8 * p.a_max:  # (a start within them)
        viol = planner.vehicle_bounds.max_violation(tr.states[None], tr.controls[None], tr.dt)
        assert viol[0] < 1e-4, (name, viol)


_XS = np.linspace(-50.0, 350.0, 81)
_STRAIGHT = np.stack((_XS, np.zeros_like(_XS)), axis=1)
_HALF_TURN = np.linspace(0.0, np.pi, 40)
_ODD_SCENES = {
    # lane geometry the planner must survive: (centreline, ego [x, y, yaw, v])
    "5 m lane": (np.array([[0.0, 0.0], [5.0, 0.0]]), [0.0, 0.0, 0.0, 15.0]),
    "repeated vertex": (np.insert(_STRAIGHT, 40, _STRAIGHT[40], axis=0), [0.0, 0.0, 0.0, 15.0]),
    "U-turn r=8 m": (
        np.stack((8.0 * np.sin(_HALF_TURN), 8.0 - 8.0 * np.cos(_HALF_TURN)), axis=1),
        [0.0, 0.0, 0.0, 10.0],
    ),
    "90 degree kink": (np.array([[-50.0, 0.0], [20.0, 0.0], [20.0, 100.0]]), [0, 0, 0, 15.0]),
    "50 m off the lane": (_STRAIGHT, [0.0, 50.0, 0.0, 15.0]),
    "facing backwards": (_STRAIGHT, [0.0, 0.0, np.pi, 15.0]),
    "beyond the lane's end": (_STRAIGHT, [400.0, 0.0, 0.0, 15.0]),
    "above v_max": (_STRAIGHT, [0.0, 0.0, 0.0, 60.0]),
}


@pytest.mark.parametrize("name", list(_ODD_SCENES))
def test_plan_survives_odd_lanes_and_starts(name: str) -> None:
    # (probed in round 11 with every solver-stage set-up; the default set-up is kept here)
    centre, ego = _ODD_SCENES[name]
    base = straight_road_scene()
    scene = dataclasses.replace(
        base,
        lanes=(lane_along(centre),),
        route=(0,),
        stop_lines=(),
        ego=EgoState(np.asarray(ego, dtype=np.float64), 4.508, 1.61),
    )
    planner = _CONTRACT_PLANNERS.setdefault(
        "odd", HybridPlanner(PlannerConfig(slow=SlowConfig(mode="sync")))
    )
    planner.reset()
    tr = planner.plan(scene).trajectory
    assert np.all(np.isfinite(tr.states)) and np.all(np.isfinite(tr.controls))
    np.testing.assert_allclose(tr.states[0], scene.ego.state, atol=1e-9)


class _ScriptedVLM:
    """A back end whose answer cites a lead vehicle (id 100) and asks to slow to 3 m/s."""

    name = "test_scripted_vlm"
    calls: list[float] = []

    def ask(self, prompt: object, scene: Scene) -> str:
        _ScriptedVLM.calls.append(scene.t)
        return (
            '{"scene":"s","traffic_signs":[],"key_objects":[{"id":100,"kind":"car",'
            '"behaviour":"slow lead"}],"planning_state":{"lead_vehicle_slow":true},'
            '"plan":["DECELERATE"],"v_target":3.0,"justification":"car 100 is slow"}'
        )


if _ScriptedVLM.name not in available_backends():
    register_backend(_ScriptedVLM.name, lambda **kw: _ScriptedVLM())


def test_an_answer_the_runner_dropped_is_no_longer_applied() -> None:
    """The runner dropped the answer once its key object left the scene (and counted it), but
    the planner kept applying it from its memory until the TTL ran out."""
    cfg = PlannerConfig(
        slow=SlowConfig(backend=_ScriptedVLM.name, mode="sync", ttl_s=3.0),
        switch=SwitchConfig(tau_reward=1e9, n_enter=1, min_interval_s=100.0),  # asks once
    )
    planner = HybridPlanner(cfg)
    with_lead = straight_road_scene(v=15.0, agents=[[40.0, 0.0, 0.0, 10.0]])
    with_lead = dataclasses.replace(
        with_lead, agents=dataclasses.replace(with_lead.agents, ids=np.array([100]))
    )
    without = dataclasses.replace(with_lead, agents=Agents.empty())
    pathways = []
    for i in range(4):
        res = planner.plan(dataclasses.replace(with_lead if i < 2 else without, t=0.2 * i))
        pathways.append(res.pathway)
    assert pathways == [Pathway.FAST, Pathway.FAST_WITH_FEEDBACK, Pathway.FAST, Pathway.FAST]
    assert planner.slow is not None
    assert planner.slow.discards.as_dict() == {"key_object_vanished": 1}
    assert planner.memory.feedback is None


def test_no_usable_candidate_asks_within_the_switch_budget() -> None:
    """With every candidate unusable the planner asked on every cycle, past the switch's
    hysteresis, minimum interval, budget and active answer, and recorded none of it."""
    _ScriptedVLM.calls.clear()
    cfg = PlannerConfig(
        smoothing=SmoothingConfig(enabled=True, refine_top=0, budget_s=None),
        smoother=SmootherConfig(max_iter=1, check_termination=1, skip_feasible=False),
        slow=SlowConfig(backend=_ScriptedVLM.name, mode="sync", ttl_s=3.0),
        switch=SwitchConfig(min_interval_s=2.0, max_calls_per_window=3, budget_window_s=60.0),
    )
    planner = HybridPlanner(cfg)
    scene = straight_road_scene(v=15.0)
    reasons = []
    for i in range(20):  # 2 s at 10 Hz
        res = planner.plan(dataclasses.replace(scene, t=0.1 * i))
        assert res.pathway == Pathway.FALLBACK
        reasons.append(res.switch_reason)
    assert reasons[:3] == ["hysteresis_hold", "hysteresis_hold", "all_infeasible"]
    assert _ScriptedVLM.calls == [pytest.approx(0.2)]
    assert planner.memory.switch.request_times == (pytest.approx(0.2),)


def test_lanes_that_change_under_the_same_ids_rebuild_the_lane_graph() -> None:
    """The lane graph was cached by lane ids only: a lane moved by 3 m under the same id was
    planned on with the old geometry."""
    scene = straight_road_scene(v=10.0, n_lanes=1)
    (lane,) = scene.lanes
    moved = dataclasses.replace(
        lane,
        centerline=lane.centerline + [0.0, 3.0],
        left=lane.left + [0.0, 3.0],
        right=lane.right + [0.0, 3.0],
    )
    shifted = dataclasses.replace(scene, lanes=(moved,), t=0.1)
    fresh = HybridPlanner().plan(shifted).trajectory.states[-1, 1]
    reused = HybridPlanner()
    reused.plan(scene)
    # (not bitwise: the reused planner also has its previous plan)
    assert reused.plan(shifted).trajectory.states[-1, 1] == pytest.approx(fresh, abs=0.05)
    assert fresh > 1.0  # it does steer towards the moved lane


@pytest.mark.parametrize("ranking", ["reward", "safety_only"])
def test_the_ranking_uses_the_papers_reward_with_its_alphas(
    ranking: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``Ranking.reward`` is F = -(2 C_safety + C_comfort + ...) (reward.combine); it was the
    sum of the components without the alphas, so safety counted half of what the paper says
    in the ranking and in the switch's reward statistics."""
    from hybrid_planner.fast.scoring import mission_cost
    from hybrid_planner.reward import RewardComponent, RewardTerm, combine, component_costs

    cfg = PlannerConfig(slow=SlowConfig(enabled=False), ranking=ranking)
    planner = HybridPlanner(cfg)
    seen = []
    rank = planner._rank

    def spy(*args: object) -> object:
        out = rank(*args)  # type: ignore[arg-type]
        seen.append(out[0])
        return out

    monkeypatch.setattr(planner, "_rank", spy)
    # a slower car ahead and one beside: a safety cost that differs between candidates
    scene = straight_road_scene(v=15.0, agents=[[25.0, 0.0, 0.0, 8.0], [5.0, 3.5, 0.0, 15.0]])
    planner.plan(scene)
    r = seen[0]
    n_first = r.terms.shape[1] - len(RewardTerm)
    rterms, first = r.terms[:, n_first:], r.terms[:, :n_first]
    safety = component_costs(rterms, cfg.reward)[:, RewardComponent.SAFETY]
    assert np.ptp(safety) > 1e-3  # (the alpha matters in this scene)
    np.testing.assert_allclose(r.reward, combine(rterms, cfg.reward), rtol=0, atol=1e-12)
    if ranking == "safety_only":
        expected = -cfg.reward.alpha_safety * safety - mission_cost(first, cfg.scoring)
        np.testing.assert_allclose(r.total[r.usable], expected[r.usable], rtol=0, atol=1e-12)


def test_a_scene_earlier_than_the_last_cycle_starts_a_new_scenario() -> None:
    """Planning an earlier time without reset() (a new scenario) raised in the switch once
    the previous scenario had asked the slow pathway ("t before the last request")."""
    cfg = PlannerConfig(slow=SlowConfig(mode="sync"), switch=SwitchConfig(n_enter=1))
    with HybridPlanner(cfg) as planner:
        scene = straight_road_scene(v=15.0, agents=[[12.0, 0.0, 0.0, 0.0]])
        asked = False
        for i in range(10):
            res = planner.plan(dataclasses.replace(scene, t=5.0 + 0.1 * i))
            asked = asked or res.ask_slow
        assert asked  # (the switch holds a request time of >= 5 s)
        res = planner.plan(dataclasses.replace(scene, t=0.0))
        assert planner.memory.cycle == 1 and planner.memory.last_t == 0.0  # as after reset()
        fresh = HybridPlanner(cfg)
        try:
            expected = fresh.plan(dataclasses.replace(scene, t=0.0))
        finally:
            fresh.close()
        np.testing.assert_allclose(res.trajectory.states, expected.trajectory.states, atol=1e-9)


def test_a_planner_without_solver_stage_loads_the_compiled_kernels_at_construction() -> None:
    """The proposer's input clipping and the projections are numba kernels: a new process's
    planner must load them when it is built, not in its first cycle, also when no QPSmoother
    is built (smoothing and refinement off). In a subprocess: this one has them loaded."""
    import subprocess
    import sys

    code = (
        "import dataclasses\n"
        "import solvers.dynamics as dyn, solvers.geometry as geo\n"
        "from hybrid_planner.config import PlannerConfig\n"
        "from hybrid_planner.planner import HybridPlanner\n"
        "cfg = PlannerConfig()\n"
        "cfg = dataclasses.replace(cfg, smoothing=dataclasses.replace(\n"
        "    cfg.smoothing, enabled=False, refine_top=0))\n"
        "assert not dyn._clip_arrays.signatures\n"
        "planner = HybridPlanner(cfg)\n"
        "assert planner.smoother is None\n"
        "print(len(dyn._clip_arrays.signatures), len(geo._project_kernel.signatures))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=300
    )
    assert out.stdout.split() == ["1", "1"], out.stdout + out.stderr
