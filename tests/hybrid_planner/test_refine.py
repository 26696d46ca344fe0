"""Stage 5b: the chosen candidate is refined for comfort (QP or NLP), checked, and kept safe."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hybrid_planner.config import ConfigError, PlannerConfig, SlowConfig, SmoothingConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.runners.executor import plan_inputs
from hybrid_planner.types import CandidateStatus, EgoState, Scene
from solvers.dynamics import centre_state_to_ks, ks_step, ks_to_centre_state
from tests.scenes import straight_road_scene

DT_WORLD = 0.2  # [s]


def config(**smoothing: object) -> PlannerConfig:
    """The raw proposals (no smoothing, no refinement) with ``smoothing`` changes."""
    base: dict[str, object] = {"enabled": False, "refine_top": 0}
    return PlannerConfig(
        smoothing=SmoothingConfig(**{**base, **smoothing}),  # type: ignore[arg-type]
        slow=SlowConfig(enabled=False),
    )


def with_accel(scene: Scene, accel: float | None) -> Scene:
    ego = scene.ego
    return dataclasses.replace(
        scene, ego=EgoState(ego.state, ego.length, ego.width, accel=accel, steer=ego.steer)
    )


def test_chosen_candidate_is_refined_and_within_limits() -> None:
    planner = HybridPlanner(config(refine_top=1))
    r = planner.plan(straight_road_scene(v=15.0, agents=[[45, 0, 0, 8]]))
    assert r.chosen >= 0 and r.status[r.chosen] == CandidateStatus.OK
    assert r.candidates.source[r.chosen].endswith("+refined")
    assert "refine" in r.timings_s
    p = planner.config.vehicle
    steer = r.trajectory.controls[:, 1]
    assert np.all(np.abs(np.diff(steer)) / r.trajectory.dt <= p.steer_rate_max + 1e-6)
    assert np.all(r.trajectory.states[:, 3] >= -1e-9)
    np.testing.assert_allclose(r.trajectory.states[0], [0.0, 0.0, 0.0, 15.0], atol=1e-9)


@pytest.mark.parametrize("backend", ["qp", "nlp"])
def test_refined_first_input_continues_from_the_current_acceleration(backend: str) -> None:
    # the ego was braking hard; the proposals accelerate back to the cruise speed at once
    scene = with_accel(straight_road_scene(v=15.0), -3.0)
    raw = HybridPlanner(config()).plan(scene)
    ref = HybridPlanner(config(refine_top=1, refine_backend=backend, refine_budget_s=5.0)).plan(
        scene
    )
    assert ref.candidates.source[ref.chosen].endswith("+refined")
    a_raw, a_ref = raw.trajectory.controls[0, 0], ref.trajectory.controls[0, 0]
    assert abs(a_ref - -3.0) < abs(a_raw - -3.0) - 0.5
    # ... and the continuity can be switched off, and is off when ego.accel is unknown
    off = HybridPlanner(config(refine_top=1, continuity=False)).plan(scene)
    assert abs(off.trajectory.controls[0, 0] - a_raw) < abs(a_ref - a_raw)
    unknown = HybridPlanner(config(refine_top=1)).plan(with_accel(scene, None))
    np.testing.assert_allclose(unknown.trajectory.controls, off.trajectory.controls, atol=1e-6)


def closed_loop_jerk(cfg: PlannerConfig, scene0: Scene, steps: int) -> tuple[float, float]:
    """Executed jerk rms [m/s^3] while faster than 2 m/s (the last metres to standstill end
    with the step that brakes exactly to 0 m/s, in both variants) and the smallest gap to the
    stopped lead [m]."""
    planner = HybridPlanner(cfg)
    p = planner.config.vehicle
    ks = centre_state_to_ks(scene0.ego.state, 0.0, p)
    accel, accels, gaps, speeds = 0.0, [], [], []
    for i in range(steps):
        ego = EgoState(
            ks_to_centre_state(ks, p),
            scene0.ego.length,
            scene0.ego.width,
            accel=accel,
            steer=float(ks[4]),
        )
        r = planner.plan(dataclasses.replace(scene0, t=i * DT_WORLD, dt=DT_WORLD, ego=ego))
        u = plan_inputs(ks, r.trajectory, DT_WORLD, p)
        ks = ks_step(ks, u, DT_WORLD, p, substeps=8)
        accel = float(u[0])
        accels.append(accel)
        speeds.append(float(ks[3]))
        gaps.append(60.0 - 4.5 / 2 - (ks_to_centre_state(ks, p)[0] + scene0.ego.length / 2))
    moving = int(np.argmax(np.array(speeds) < 2.0))
    jerk = np.diff(accels[:moving]) / DT_WORLD
    return float(np.sqrt(np.mean(jerk**2))), float(min(gaps))


def test_refinement_lowers_closed_loop_jerk_and_stays_safe() -> None:
    # a stopped car ahead in every lane: brake to a stop behind it
    scene = straight_road_scene(v=15.0, agents=[[60, 0, 0, 0], [60, 3.5, 0, 0], [60, 7, 0, 0]])
    jerk_raw, gap_raw = closed_loop_jerk(config(), scene, 40)
    jerk_ref, gap_ref = closed_loop_jerk(config(refine_top=1), scene, 40)
    assert gap_raw > 0.5 and gap_ref > 0.5
    assert jerk_ref < 0.8 * jerk_raw


def test_refinement_that_fails_the_check_is_not_taken(monkeypatch: pytest.MonkeyPatch) -> None:
    planner = HybridPlanner(config(refine_top=2))
    scene = straight_road_scene(v=15.0, agents=[[50, 0, 0, 0], [50, 3.5, 0, 0], [50, 7, 0, 0]])

    def drive_through(scene, candidates, i, constraints, left):  # type: ignore[no-untyped-def]
        # a "refinement" that keeps the speed: it runs into the stopped cars
        states = np.array(candidates.states[i : i + 1])
        t = np.arange(states.shape[1]) * candidates.dt
        states[:, :, 0] = 15.0 * t
        states[:, :, 3] = 15.0
        controls = np.array(candidates.controls[i : i + 1])
        controls[:, :, 0] = 0.0
        return states, controls, np.zeros(1, dtype=np.int64)

    monkeypatch.setattr(planner, "_refine_solve", drive_through)
    r = planner.plan(scene)
    assert not any(s.endswith("+refined") for s in r.candidates.source)
    # the choice is the unrefined planner's
    plain = HybridPlanner(config()).plan(scene)
    assert r.chosen == plain.chosen and r.status[r.chosen] == CandidateStatus.NOT_SMOOTHED
    np.testing.assert_array_equal(r.trajectory.states, plain.trajectory.states)


def test_no_budget_no_refinement() -> None:
    r = HybridPlanner(config(refine_top=1, refine_budget_s=1e-12)).plan(straight_road_scene(v=15.0))
    assert not any(s.endswith("+refined") for s in r.candidates.source)
    assert r.chosen >= 0


def test_refinement_after_full_smoothing() -> None:
    r = HybridPlanner(config(enabled=True, refine_top=1)).plan(
        straight_road_scene(v=15.0, agents=[[45, 0, 0, 8]])
    )
    assert r.candidates.source[r.chosen].endswith("+refined")


def test_smoothing_budget_leaves_the_rest_as_proposed() -> None:
    # smoothing every candidate within smoothing.budget_s: with none left, no candidate gets a
    # QP; those that need one stay as proposed (NOT_SMOOTHED, usable, as with smoothing off),
    # those that need none (already feasible: the no-correction shortcut) are OK
    scene = straight_road_scene(v=15.0, agents=[[45, 0, 0, 8]])
    raw = HybridPlanner(config()).plan(scene)
    r = HybridPlanner(config(enabled=True, budget_s=0.0)).plan(scene)
    full = HybridPlanner(config(enabled=True, budget_s=None)).plan(scene)
    assert not np.any(full.status == CandidateStatus.NOT_SMOOTHED)
    left = r.status == CandidateStatus.NOT_SMOOTHED
    assert left.any()
    np.testing.assert_array_equal(r.candidates.states[left], raw.candidates.states[left])
    # the others needed no QP: the shortcut returns a reference's own rollout
    np.testing.assert_allclose(r.candidates.states[~left], raw.candidates.states[~left], atol=1e-3)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"budget_s": -1.0}, "budget_s"),
        ({"refine_top": -1}, "refine_top"),
        ({"refine_backend": "ipopt"}, "refine_backend"),
        ({"refine_budget_s": 0.0}, "refine_budget_s"),
        ({"refine_w_jerk": -1.0}, "refine_w_jerk"),
    ],
)
def test_bad_refinement_config(data: dict[str, object], match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        PlannerConfig.from_dict({"smoothing": data})


def test_solved_trajectory_beyond_a_vehicle_bound_is_not_usable() -> None:
    planner = HybridPlanner(config())
    p = planner.config.vehicle
    t = 10
    states = np.zeros((2, t + 1, 4))
    states[:, :, 3] = 20.0
    controls = np.zeros((2, t, 2))
    controls[1, :, 0] = -p.a_max  # full braking ...
    controls[1, :, 1] = 0.05  # ... while turning: beyond the friction circle
    status = planner._checked_status(states, controls, 0.1, np.array([0, 1]))
    assert list(status) == [CandidateStatus.OK, CandidateStatus.BOUND_VIOLATION]
    # statuses that are unusable anyway are kept
    status = planner._checked_status(states, controls, 0.1, np.array([2, 3]))
    assert list(status) == [CandidateStatus.INFEASIBLE, CandidateStatus.MAX_ITER]


def test_clipped_smoother_output_is_marked_and_usable() -> None:
    from hybrid_planner.planner import USABLE

    planner = HybridPlanner(config())
    t = 10
    states = np.zeros((3, t + 1, 4))
    states[:, :, 3] = 20.0
    controls = np.zeros((3, t, 2))
    clipped = np.array([True, False, True])
    status = planner._checked_status(states, controls, 0.1, np.array([1, 1, 3]), clipped)
    # an INACCURATE clipped candidate is CLIPPED (usable); a clipped MAX_ITER one stays MAX_ITER
    assert list(status) == [
        CandidateStatus.CLIPPED,
        CandidateStatus.INACCURATE,
        CandidateStatus.MAX_ITER,
    ]
    assert CandidateStatus.CLIPPED in USABLE
    # and the independent bound check still applies to it
    controls[0, :, 0] = -planner.config.vehicle.a_max
    controls[0, :, 1] = 0.05
    status = planner._checked_status(states, controls, 0.1, np.array([1, 1, 3]), clipped)
    assert status[0] == CandidateStatus.BOUND_VIOLATION


def test_path_tube_replaces_the_corridor_for_moving_candidates() -> None:
    from hybrid_planner.planner import PATH_TUBE, _path_tube
    from solvers.constraints import ConstraintSet, Corridor

    road = Corridor(np.array([[0.0, 0.0], [100.0, 0.0]]), np.full(2, 5.0), np.full(2, -5.0))
    cs = ConstraintSet(corridor=road)
    moving = np.zeros((11, 4))
    moving[:, 0] = np.linspace(0.0, 10.0, 11)
    moving[:, 1] = 0.1 * moving[:, 0]
    tube = _path_tube(cs, moving).corridor
    assert tube is not None and tube is not road
    np.testing.assert_allclose(tube.ref_xy, moving[:, :2])
    assert np.all(tube.left_offset == PATH_TUBE) and np.all(tube.right_offset == -PATH_TUBE)
    standing = np.zeros((11, 4))
    assert _path_tube(cs, standing).corridor is road
