"""Open-loop evaluation (``hybrid_planner.runners.openloop``, CLI ``openloop``): the metric
functions on hand-made data, and a short run on the shared CommonRoad data."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from hybrid_planner.cli import main
from hybrid_planner.runners import openloop as ol
from hybrid_planner.types import AgentKind, Agents
from tests.hybrid_planner.data_paths import require, scenario_params


def test_horizon_steps_are_whole_steps_of_the_files_dt() -> None:
    assert ol.horizon_steps((1.0, 2.0, 3.0), 0.2) == [5, 10, 15]
    assert ol.horizon_steps((1.0, 2.0, 3.0), 0.5) == [2, 4, 6]
    with pytest.raises(ValueError, match="not a multiple"):
        ol.horizon_steps((0.3,), 0.2)
    with pytest.raises(ValueError, match="increase"):
        ol.horizon_steps((2.0, 1.0), 0.5)
    with pytest.raises(ValueError, match="> 0"):
        ol.horizon_steps((0.0,), 0.5)
    with pytest.raises(ValueError, match="at least one"):
        ol.horizon_steps((), 0.5)


def test_at_times_interpolates_and_turns_the_short_way() -> None:
    states = np.array([[0.0, 0.0, 3.1, 0.0], [1.0, 2.0, -3.1, 2.0], [2.0, 4.0, -3.0, 4.0]])
    out = ol.at_times(states, 0.1, np.array([0.0, 0.05, 0.2]))
    np.testing.assert_allclose(out[0], states[0])
    np.testing.assert_allclose(out[1, [0, 1, 3]], [0.5, 1.0, 1.0])
    # 3.1 -> -3.1 crosses +-pi: half way is pi (not 0)
    assert abs(abs(out[1, 2]) - math.pi) < 1e-9
    np.testing.assert_allclose(out[2], states[2])
    with pytest.raises(ValueError, match="within"):
        ol.at_times(states, 0.1, np.array([0.3]))


def test_constant_velocity_and_l2() -> None:
    cv = ol.constant_velocity(np.array([1.0, 2.0, math.pi / 2, 4.0]), 3, 0.5)
    np.testing.assert_allclose(cv[:, 1], [2.0, 4.0, 6.0, 8.0])
    np.testing.assert_allclose(cv[:, 0], 1.0, atol=1e-12)
    truth = cv[:, :2] + np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0], [0.0, 0.0]])
    np.testing.assert_allclose(ol.l2_errors(cv[:, :2], truth, [1, 2, 3]), [5.0, 1.0, 0.0])


def test_collisions_within_counts_from_the_first_overlap_on() -> None:
    # ego along +x at 5 m/s (dt 1 s), a standing car centred at x = 13: boxes 4.5 m long
    ego = ol.constant_velocity(np.array([0.0, 0.0, 0.0, 5.0]), 4, 1.0)
    others = np.zeros((5, 2, 5))
    others[:, 0] = [13.0, 0.0, 0.0, 4.5, 1.8]
    others[:, 1] = [15.0, 30.0, 0.0, 4.5, 1.8]  # far to the side
    valid = np.ones((5, 2), dtype=bool)
    # x_ego = 5, 10, 15, 20 at steps 1..4: overlap from step 2 (10 + 2.25 > 13 - 2.25)
    got = ol.collisions_within(ego, 4.5, 1.8, others, valid, [1, 2, 4])
    assert got.tolist() == [False, True, True]
    valid[:, 0] = False  # an agent that is not there does not count
    assert not ol.collisions_within(ego, 4.5, 1.8, others, valid, [1, 2, 4]).any()
    assert not ol.collisions_within(ego, 4.5, 1.8, others[:, :0], valid[:, :0], [4]).any()


def _agents(history: np.ndarray) -> Agents:
    h = history.shape[0]
    return Agents(
        ids=np.array([7]),
        kinds=np.array([int(AgentKind.CAR)]),
        boxes=np.array([[*history[-1, :3], 4.5, 1.8]]),
        velocity=history[-1:, 3].copy(),
        history=history[None],
        history_valid=np.ones((1, h), dtype=bool),
    )


def test_ego_from_agent_estimates_accel_and_steering() -> None:
    # turning at 0.1 rad per 0.5 s step at 10 m/s, speeding up by 0.5 m/s per step
    dt, wheelbase = 0.5, 2.5
    v = np.array([9.0, 9.5, 10.0])
    yaw = np.array([0.0, 0.095, 0.195])
    hist = np.stack((np.zeros(3), np.zeros(3), yaw, v), axis=1)
    ego = ol.ego_from_agent(_agents(hist), 0, dt, wheelbase)
    assert ego.accel == pytest.approx(1.0)
    assert ego.steer == pytest.approx(math.atan(wheelbase * 0.1 / dt / 10.0))
    assert ego.history.shape == (2, 4)  # now is the state, not a history row
    np.testing.assert_allclose(ego.state, [0.0, 0.0, 0.195, 10.0])
    assert (ego.length, ego.width) == (4.5, 1.8)
    # clipped to the planner's vehicle's steering range
    assert ol.ego_from_agent(_agents(hist), 0, dt, wheelbase, (-0.01, 0.01)).steer == 0.01
    # standing: no steering estimate
    hist[:, 3] = 0.2
    assert ol.ego_from_agent(_agents(hist), 0, dt, wheelbase).steer == 0.0


def test_summarize_means_and_ratios() -> None:
    rows = [
        {
            "l2_planner": [1.0, 2.0],
            "l2_cv": [2.0, 0.0],
            "collision_planner": [False, True],
            "collision_cv": [False, False],
            "fallback": False,
            "route_found": True,
            "plan_ms": 10.0,
        },
        {
            "l2_planner": [3.0, 4.0],
            "l2_cv": [2.0, 0.0],
            "collision_planner": [False, False],
            "collision_cv": [True, True],
            "fallback": True,
            "route_found": False,
            "plan_ms": 30.0,
        },
    ]
    s = ol.summarize(rows, (1.0, 2.0))
    assert s["samples"] == 2
    assert s["l2_planner"] == [2.0, 3.0]
    assert s["l2_ratio"] == [1.0, None]  # no ratio against a zero baseline
    assert s["collision_rate_planner"] == [0.0, 0.5]
    assert s["collision_rate_cv"] == [0.5, 0.5]
    assert (s["fallbacks"], s["routes_missing"], s["plan_ms_p50"]) == (1, 1, 20.0)
    assert ol.summarize([], (1.0,)) == {"samples": 0, "horizons_s": [1.0]}


@pytest.mark.data
@pytest.mark.parametrize("path", scenario_params("SinD", first_only=True))
def test_planner_sees_no_future_and_not_itself(path: Path | None) -> None:
    """Each sample's scene: the ego's own obstacle is not among the agents, no agent has its
    recorded future, the route starts on a lanelet the vehicle is on, no goal."""
    path = require(path)
    seen = []
    real_plan = ol.HybridPlanner.plan

    def spy(self: ol.HybridPlanner, scene: ol.Scene) -> object:
        seen.append(scene)
        return real_plan(self, scene)

    mp = pytest.MonkeyPatch()
    mp.setattr(ol.HybridPlanner, "plan", spy)
    try:
        rows = ol.evaluate_file(path, max_samples_per_file=3)
    finally:
        mp.undo()
    assert len(rows) == len(seen) >= 1
    for row, scene in zip(rows, seen, strict=True):
        assert row["obstacle_id"] not in scene.agents.ids.tolist()
        assert scene.agents.future is None
        assert scene.goal is None
        assert scene.route, "a route from the vehicle's lanelet to its last recorded one"
        assert row["dt"] == 0.5  # SinD: read from the file
        assert len(row["l2_planner"]) == len(row["l2_cv"]) == 3
        assert all(np.isfinite(row["l2_planner"])) and all(np.isfinite(row["l2_cv"]))
        # the planner starts from the recorded state: the cruise speed is the driver's
        assert scene.ego.state[3] == pytest.approx(row["speed"])


@pytest.mark.data
@pytest.mark.parametrize("path", scenario_params("highD", first_only=True))
def test_cli_openloop_writes_summary_rows_and_plot(
    tmp_path: Path, path: Path | None, capsys: pytest.CaptureFixture[str]
) -> None:
    path = require(path)
    root = tmp_path / "data" / "highD"
    root.mkdir(parents=True)
    (root / path.name).symlink_to(path.resolve())
    out, png = tmp_path / "ol.json", tmp_path / "ol.png"
    argv = ["openloop", str(tmp_path / "data"), "--json", str(out), "--plot", str(png)]
    assert main([*argv, "--max-samples-per-file", "2"]) == 0
    table = capsys.readouterr().out
    assert "| all | 2 |" in table and "| highD | 2 |" in table
    data = json.loads(out.read_text())
    assert data["files"] == 1 and data["cruise"] == "current"
    assert {"all", "all_within_limit", "highD"} <= set(data["summary"])
    assert all(
        k.startswith("kind:") for k in set(data["summary"]) - {"all", "all_within_limit", "highD"}
    )
    assert len(data["rows"]) == 2 and data["rows"][0]["dataset"] == "highD"
    assert png.stat().st_size > 0
    assert data["errors"] == []
    # horizons that are not whole steps of the file's 0.2 s: one line, exit 2
    assert main([*argv, "--horizons", "1,2.1"]) == 2
    assert "not a multiple" in capsys.readouterr().err
    # a broken file beside it is reported, the good one still evaluated
    (root / "broken.cr.xml").write_text("<commonRoad><not closed")
    assert main([*argv, "--max-samples-per-file", "2"]) == 0
    assert "not evaluated:" in capsys.readouterr().out
    data = json.loads(out.read_text())
    assert data["files"] == 2 and len(data["rows"]) == 2
    assert [Path(e["file"]).name for e in data["errors"]] == ["broken.cr.xml"]


def test_cli_openloop_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["openloop", str(tmp_path / "nope")]) == 2
    assert "no such directory" in capsys.readouterr().err
    assert main(["openloop", str(tmp_path)]) == 2
    assert "no *.cr.xml" in capsys.readouterr().err
    (tmp_path / "a.cr.xml").write_text("x")
    assert main(["openloop", str(tmp_path), "--horizons", "one"]) == 2
    assert "--horizons" in capsys.readouterr().err


def test_evaluate_file_rejects_bad_options(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="cruise"):
        ol.evaluate_file(tmp_path / "x.cr.xml", cruise="fast")
    with pytest.raises(ValueError, match="stride_s"):
        ol.evaluate_file(tmp_path / "x.cr.xml", stride_s=0.0)
    with pytest.raises(ValueError, match="beyond the planner"):
        ol.evaluate_file(tmp_path / "x.cr.xml", horizons_s=(1.0, 9.0))


def test_cruise_speed_is_the_drivers_unless_standing() -> None:
    cfg = ol.open_loop_config()
    assert not cfg.slow.enabled
    hist = np.array([[0.0, 0.0, 0.0, 12.0], [1.2, 0.0, 0.0, 12.0]])
    assert ol.cruise_speed(ol.ego_from_agent(_agents(hist), 0, 0.1, 2.5), cfg) == 12.0
    hist[:, 3] = 0.0
    standing = ol.ego_from_agent(_agents(hist), 0, 0.1, 2.5)
    assert ol.cruise_speed(standing, cfg) == cfg.fast.desired_speed


def test_check_sampling_is_the_one_check_of_stride_and_cap() -> None:
    ol.check_sampling(0.5, None)
    ol.check_sampling(0.5, 1)
    with pytest.raises(ol.OpenLoopOptionError, match="stride_s"):
        ol.check_sampling(0.0, None)
    with pytest.raises(ol.OpenLoopOptionError, match="stride_s"):
        ol.check_sampling(math.nan, None)
    with pytest.raises(ol.OpenLoopOptionError, match="max_samples_per_file"):
        ol.check_sampling(0.5, 0)


@pytest.mark.parametrize("path", scenario_params("SinD", first_only=True))
def test_recorded_file_samples_reject_a_zero_cap(path: Path | None) -> None:
    """A cap of 0 gave an empty sample list (numpy's linspace of 0 points); now an error."""
    rec = ol.RecordedFile(require(path), 3.0)
    assert len(rec.samples(2.0, 3)) == 3
    with pytest.raises(ol.OpenLoopOptionError, match="max_samples_per_file"):
        rec.samples(2.0, 0)
