"""Metrics, logs, the executor, videos and lane queries on edge cases a probe found."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from hybrid_planner.metrics import cycle_record, cycle_stats, json_line
from hybrid_planner.runners.executor import (
    EXEC_SUBSTEPS,
    HEADING_MIN_SPEED,
    execution_error,
    plan_inputs,
)
from hybrid_planner.slow.scene_query import project
from hybrid_planner.types import Candidates, CandidateStatus, Pathway, PlanResult, Trajectory
from hybrid_planner.viz import save_video
from solvers.dynamics import VehicleParams, ks_rollout, ks_step, ks_to_centre_state


def _fallback_result() -> PlanResult:
    k, t = 3, 10
    states = np.zeros((k, t + 1, 4))
    controls = np.zeros((k, t, 2))
    cands = Candidates(states, controls, 0.1, tuple(f"c{i}" for i in range(k)))
    return PlanResult(
        trajectory=Trajectory(states[0], controls[0], 0.1),
        candidates=cands,
        scores=np.full(k, -np.inf),
        score_terms=np.zeros((k, 1)),
        term_names=("x",),
        uncertainty=np.zeros(k),
        status=np.full(k, int(CandidateStatus.INFEASIBLE)),
        chosen=-1,
        pathway=Pathway.FALLBACK,
        switch_reason="all_infeasible",
        ask_slow=True,
        timings_s={"total": 0.01},
    )


def test_a_fallback_cycle_logs_strict_json() -> None:
    """Every score is -inf on a fallback cycle: the log line held -Infinity."""
    line = json_line(cycle_record(5, _fallback_result(), 0.01, 0.01))
    rec = json.loads(line)
    assert rec["best_score"] is None and rec["chosen"] == -1
    assert "Infinity" not in line and "NaN" not in line


def test_cycle_stats_take_arrays() -> None:
    """`if not wall_s` failed on arrays ('truth value ambiguous')."""
    out = cycle_stats(np.array([0.01, 0.02]), np.array([0.01, 0.02]))
    assert out["cycle_ms_max"] == pytest.approx(20.0)
    assert np.isnan(cycle_stats(np.array([]), np.array([]))["cycle_ms_p50"])


def test_the_executor_rejects_a_bad_world_step_or_a_plan_too_short() -> None:
    """dt_world 0 divided by zero, -0.1 accelerated on a braking plan, and a plan shorter than
    the world step diluted its braking (-3 m/s^2 executed as -0.6)."""
    p = VehicleParams()
    ks = np.array([0.0, 0.0, 0.0, 10.0, 0.0])
    states = np.column_stack((np.zeros(3), np.zeros(3), np.zeros(3), [10.0, 9.7, 9.4]))
    plan = Trajectory(states, np.column_stack((np.full(2, -3.0), np.zeros(2))), 0.1)
    for bad in (0.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="dt_world"):
            plan_inputs(ks, plan, bad, p)
    with pytest.raises(ValueError, match="less than the world step"):
        plan_inputs(ks, plan, 0.5, p)
    assert plan_inputs(ks, plan, 0.2, p)[0] == pytest.approx(-3.0)


def _plan_from_rates(ks0: np.ndarray, u: np.ndarray, dt: float, p: VehicleParams) -> Trajectory:
    """The plan a KS rollout of ``u`` (accel, steering rate) is: centre states, angles."""
    ks = ks_rollout(ks0[None], u[None], dt, p)[0]
    return Trajectory(ks_to_centre_state(ks, p), np.column_stack((u[:, 0], ks[:-1, 4])), dt)


def test_execution_error_is_zero_for_a_plan_the_step_can_follow() -> None:
    """A plan with one steering rate and acceleration over the world step is what the executor
    holds: it ends where the plan is (to the integrators' difference)."""
    p = VehicleParams()
    ks0 = np.array([3.0, -2.0, 0.4, 9.0, 0.01])
    plan = _plan_from_rates(ks0, np.tile([0.8, 0.05], (20, 1)), 0.1, p)
    nxt = ks_step(ks0, plan_inputs(ks0, plan, 0.5, p), 0.5, p, substeps=8)
    lat, yaw = execution_error(nxt, plan, 0.5, p)
    assert abs(lat) < 1e-5 and abs(yaw) < 1e-6


def _dodge_plan(p: VehicleParams, v0: float = 9.0) -> tuple[np.ndarray, Trajectory]:
    """A dodge to the left that steers hard in its first 0.2 s and back by 0.5 s."""
    ks0 = np.array([0.0, 0.0, 0.0, v0, 0.0])
    rates = np.array([0.35, 0.35, -0.1, -0.1, -0.1] + [0.0] * 15)
    return ks0, _plan_from_rates(ks0, np.column_stack((np.zeros(20), rates)), 0.1, p)


def test_a_quick_dodge_at_a_long_world_step_ends_with_the_plans_heading() -> None:
    """One input pair cannot follow a plan that steers hard and back within the world step: the
    executor's rate reaches the plan's heading at the step's end (to 1e-6 rad), and the step ends
    4 cm to the right of the plan. The angle rule it replaced (a ramp to the plan's angle at 0.5
    s) ended 18 cm to the right, turned 0.047 rad less."""
    p = VehicleParams()
    ks0, plan = _dodge_plan(p)
    nxt = ks_step(ks0, plan_inputs(ks0, plan, 0.5, p), 0.5, p, substeps=EXEC_SUBSTEPS)
    lat, yaw = execution_error(nxt, plan, 0.5, p)
    assert abs(yaw) < 1e-6 and -0.05 < lat < -0.03
    steer_end = np.interp(0.5, np.arange(21) * 0.1, np.append(plan.controls[:, 1], 0.0))
    ramp = np.array([0.0, (steer_end - ks0[4]) / 0.5])
    lat_a, yaw_a = execution_error(ks_step(ks0, ramp, 0.5, p, substeps=8), plan, 0.5, p)
    assert lat_a < -0.15 and yaw_a < -0.04  # (what the angle rule did)
    # at a world step equal to the plan's step the plan is followed exactly
    nxt1 = ks_step(ks0, plan_inputs(ks0, plan, 0.1, p), 0.1, p, substeps=EXEC_SUBSTEPS)
    assert np.max(np.abs(execution_error(nxt1, plan, 0.1, p))) < 1e-5


@pytest.mark.parametrize("seed", range(8))
def test_the_executed_step_ends_with_the_plans_heading_on_random_plans(seed: int) -> None:
    """The rate comes from a quadrature of the KS yaw rate; the executed RK4 step (which the
    solution holds) ends with the plan's heading to 1e-7 rad wherever the rate is not at a
    limit, at the world steps of the data (0.2 s, 0.5 s), braking or accelerating."""
    p = VehicleParams()
    rng = np.random.default_rng(seed)
    for _ in range(20):
        ks0 = np.array([0.0, 0.0, rng.uniform(-3.0, 3.0), rng.uniform(1.0, 30.0), 0.0])
        ks0[4] = rng.uniform(-0.3, 0.3) * min(1.0, 5.0 / ks0[3])
        u = np.column_stack((rng.uniform(-2.0, 2.0, 20), rng.uniform(-0.2, 0.2, 20)))
        plan = _plan_from_rates(ks0, u, 0.1, p)
        for dt_world in (0.2, 0.5):
            inp = plan_inputs(ks0, plan, dt_world, p)
            nxt = ks_step(ks0, inp, dt_world, p, substeps=EXEC_SUBSTEPS)
            at_limit = abs(abs(inp[1]) - 0.999 * p.steer_rate_max) < 1e-9
            assert at_limit or abs(execution_error(nxt, plan, dt_world, p)[1]) < 1e-7


def test_the_executor_keeps_the_limits_when_the_plans_heading_is_out_of_reach() -> None:
    """A plan heading 1 rad off after 0.5 s at 9 m/s cannot be reached: the executed rate is
    the steering limit's, and the angle stays within the steering limits."""
    p = VehicleParams()
    ks0 = np.array([0.0, 0.0, 0.0, 9.0, 0.0])
    plan = _plan_from_rates(ks0, np.zeros((20, 2)), 0.1, p)
    turned = np.array(plan.states)
    turned[1:, 2] = 1.0
    for sign in (1.0, -1.0):
        far = Trajectory(turned * np.array([1.0, 1.0, sign, 1.0]), plan.controls, 0.1)
        u = plan_inputs(ks0, far, 0.5, p)
        nxt = ks_step(ks0, u, 0.5, p, substeps=EXEC_SUBSTEPS)
        assert p.steer_min - 1e-9 <= nxt[4] <= p.steer_max + 1e-9
        assert sign * u[1] > 0.0
        assert sign * execution_error(nxt, far, 0.5, p)[1] < -0.5  # turned less than planned
    # the limit is the angle's: the largest rate that keeps it, not the rate limit
    assert plan_inputs(ks0, Trajectory(turned, plan.controls, 0.1), 0.5, p)[1] == pytest.approx(
        min(0.999 * p.steer_rate_max, p.steer_max / 0.5)
    )


def test_near_standstill_the_executor_reaches_the_plans_steering_angle() -> None:
    """At 0.3 m/s the heading barely answers the steering (a root would need any rate): below
    HEADING_MIN_SPEED the rate reaches the plan's angle at the step's end, as CommonRoad's
    checker can reconstruct."""
    p = VehicleParams()
    ks0 = np.array([0.0, 0.0, 0.0, 0.3, 0.0])
    plan = _plan_from_rates(ks0, np.tile([0.0, 0.2], (20, 1)), 0.1, p)
    u = plan_inputs(ks0, plan, 0.5, p)
    assert u[1] == pytest.approx(0.2, rel=1e-9)
    assert HEADING_MIN_SPEED > 0.3


def test_execution_error_wraps_the_yaw() -> None:
    """A plan heading just below +pi and an ego just above -pi differ by a small angle."""
    p = VehicleParams()
    ks0 = np.array([0.0, 0.0, np.pi - 1e-3, 5.0, 0.0])
    plan = _plan_from_rates(ks0, np.zeros((10, 2)), 0.1, p)
    ego = ks0 + np.array([0.0, 0.0, 2e-3 - 2.0 * np.pi, 0.0, 0.0])
    ego = ks_step(ego, np.zeros(2), 0.5, p, substeps=8)
    lat, yaw = execution_error(ego, plan, 0.5, p)
    assert yaw == pytest.approx(2e-3, abs=1e-9)
    assert abs(lat) < 0.02


def test_gif_frames_last_one_period(tmp_path: Path) -> None:
    """imageio's pillow writer takes milliseconds: 1 / fps gave 0 ms frames."""
    from PIL import Image

    frames = [np.full((8, 8, 3), i * 40, dtype=np.uint8) for i in range(4)]
    path = save_video(frames, tmp_path / "v.gif", fps=10)
    with Image.open(path) as im:
        im.seek(1)
        assert im.info["duration"] == 100
    with pytest.raises(ValueError, match=".mp4 or .gif"):
        save_video(frames, tmp_path / "v")


def test_lane_projection_ignores_a_repeated_vertex() -> None:
    """A zero-length first segment won the tie, with heading 0 and no extrapolation before
    the start (the prompt then said the ego was on no lane)."""
    line = np.array([[0.0, 0.0], [0.0, 0.0], [-10.0, 0.0], [-20.0, 0.0]])
    s, d, heading = project(line, np.array([[0.5, 0.0], [-5.0, 1.0]]))
    assert s == pytest.approx([-0.5, 5.0]) and d == pytest.approx([0.0, -1.0])
    assert heading == pytest.approx([np.pi, np.pi])


def test_prompt_views_and_tables_reject_unusable_settings() -> None:
    """A resolution of 0 drew garbage (division by zero), a negative one mirrored the raster,
    max_agents=-1 cut one agent, a zero focal length was accepted."""
    from hybrid_planner.slow.prompts import BevView, Camera, agent_table
    from hybrid_planner.types import ValidationError
    from tests.scenes import straight_road_scene

    for bad in ({"resolution": 0.0}, {"resolution": -0.25}, {"size": (0, 0)}, {"ego_row": 2.0}):
        with pytest.raises(ValidationError, match="bev_view"):
            BevView(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="max_agents"):
        agent_table(straight_road_scene(agents=[[20.0, 0.0, 0.0, 5.0]]), -1)
    k = np.array(Camera.default().intrinsics)
    k[0, 0] = 0.0
    with pytest.raises(ValidationError, match="focal"):
        Camera(k, Camera.default().extrinsics, Camera.default().image_size)


def test_comfort_stats_check_their_inputs() -> None:
    from hybrid_planner.metrics import comfort_stats

    states = np.zeros((4, 4))
    with pytest.raises(ValueError, match="accel"):
        comfort_stats(states, np.zeros(5), 0.1, 2.6, np.zeros(4))
    with pytest.raises(ValueError, match="dt"):
        comfort_stats(states, np.zeros(3), 0.0, 2.6, np.zeros(4))
    assert comfort_stats(states, np.zeros(3), 0.1, 2.6, np.zeros(4))["jerk_rms"] == 0.0
