"""The learned fast pathway inside the planner: checkpoint loading at construction, learned
candidates joining the rule-based proposals, and ``with_candidates``."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid_planner.config import FastConfig, LearnedConfig, PlannerConfig, SlowConfig
from hybrid_planner.fast.pdm import PDMProposer, with_candidates
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.prediction import Predictor
from hybrid_planner.types import Candidates
from learning.features import FeatureConfig
from learning.model import TrajectoryGenerator
from learning.train import CheckpointError, save_checkpoint
from tests.learning.synthetic import tiny_model_cfg
from tests.scenes import LANE_WIDTH, straight_road_scene

ROOT = Path(__file__).resolve().parents[2]


def _checkpoint(path: Path, horizon: int = 40, dt: float = 0.1, n_modes: int = 3) -> Path:
    torch.manual_seed(0)
    model = TrajectoryGenerator(
        tiny_model_cfg(horizon=horizon, dt=dt, n_modes=n_modes), FeatureConfig()
    )
    return save_checkpoint(path, model, {"note": "tiny"})


def _config(checkpoint: str, max_candidates: int = 2, **kw: object) -> PlannerConfig:
    return PlannerConfig(
        learned=LearnedConfig(checkpoint=checkpoint, max_candidates=max_candidates),
        slow=SlowConfig(enabled=False),
        **kw,  # type: ignore[arg-type]
    )


def test_the_planner_adds_the_learned_candidates(tmp_path: Path) -> None:
    ck = _checkpoint(tmp_path / "ck.pt")
    planner = HybridPlanner(_config(str(ck), max_candidates=2))
    assert planner.generator is not None
    result = planner.plan(straight_road_scene())
    learned = [s for s in result.candidates.source if s.startswith("learned/")]
    assert len(learned) == 2
    assert learned[0].startswith("learned/mode0/") and learned[1].startswith("learned/mode1/")
    assert any(s.startswith("pdm/") for s in result.candidates.source)
    assert "learned" in result.timings_s and result.timings_s["learned"] >= 0.0
    k = result.candidates.k
    assert result.scores.shape == (k,) and result.status.shape == (k,)
    assert np.all(np.isfinite(result.trajectory.states))
    # the plan starts at the ego
    np.testing.assert_allclose(result.trajectory.states[0], straight_road_scene().ego.state)


def test_max_candidates_beyond_the_models_modes_gives_every_mode(tmp_path: Path) -> None:
    ck = _checkpoint(tmp_path / "ck.pt", n_modes=3)
    result = HybridPlanner(_config(str(ck), max_candidates=6)).plan(straight_road_scene())
    assert sum(s.startswith("learned/") for s in result.candidates.source) == 3


def test_a_checkpoint_for_another_horizon_fails_at_construction(tmp_path: Path) -> None:
    ck = _checkpoint(tmp_path / "h30.pt", horizon=30)
    with pytest.raises(CheckpointError, match="30 steps"):
        HybridPlanner(_config(str(ck)))
    ck2 = _checkpoint(tmp_path / "dt02.pt", horizon=40, dt=0.2)
    with pytest.raises(CheckpointError, match="steps of"):
        HybridPlanner(_config(str(ck2)))
    # the same checkpoint fits a planner with that horizon (3 s of 0.1 s)
    fast = replace(FastConfig(), horizon_s=3.0)
    planner = HybridPlanner(_config(str(ck), fast=fast))
    assert planner.generator is not None


def test_a_missing_checkpoint_fails_at_construction(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        HybridPlanner(_config(str(tmp_path / "missing.pt")))


def test_no_checkpoint_no_generator() -> None:
    planner = HybridPlanner(PlannerConfig(slow=SlowConfig(enabled=False)))
    assert planner.generator is None
    result = planner.plan(straight_road_scene())
    assert not any(s.startswith("learned/") for s in result.candidates.source)
    assert "learned" not in result.timings_s


def test_importing_the_planner_does_not_import_learning_or_torch() -> None:
    code = (
        "import sys, hybrid_planner.planner; "
        "print(int('learning' in sys.modules), int('torch' in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.returncode == 0, out.stderr
    learning_loaded, torch_loaded = map(int, out.stdout.split())
    assert learning_loaded == 0
    assert torch_loaded == 0


@pytest.mark.parametrize("max_candidates", [0, -1, True])
def test_learned_config_rejects_bad_max_candidates(max_candidates: object) -> None:
    with pytest.raises(ValueError):
        LearnedConfig(max_candidates=max_candidates)  # type: ignore[arg-type]


# ------------------------------------------------------------------------ with_candidates


def _proposal():
    cfg = PlannerConfig()
    scene = straight_road_scene(v=10.0)  # lane 0 of 3: paths along lanes 0 and 1
    proposer = PDMProposer(cfg.fast, cfg.vehicle)
    lanes = LaneGraph(scene.lanes)
    pred = Predictor(cfg.prediction).predict(scene, proposer.horizon, cfg.fast.dt, lanes)
    return proposer.propose(scene, pred, lanes), proposer.horizon, cfg.fast.dt


def _cv_candidates(ys: list[float], t_n: int, dt: float, v: float = 10.0) -> Candidates:
    t = np.arange(t_n + 1) * dt
    states = np.zeros((len(ys), t_n + 1, 4))
    states[..., 0] = v * t
    states[..., 1] = np.asarray(ys)[:, None]
    states[..., 3] = v
    states[:, -1, 3] = v - 1.0  # a final speed to recognise
    return Candidates(
        states,
        np.zeros((len(ys), t_n, 2)),
        dt,
        tuple(f"learned/mode{i}/p0.50" for i in range(len(ys))),
    )


def test_with_candidates_assigns_each_the_nearest_path() -> None:
    proposal, t_n, dt = _proposal()
    assert len(proposal.paths) == 2
    k0 = proposal.candidates.k
    lat0 = [float(p.line.project(np.array([[10.0, 0.0]]))[1][0]) for p in proposal.paths]
    near_lane1 = int(np.argmin(np.abs(np.array(lat0) + LANE_WIDTH)))  # path whose lane is y=3.5
    extra = _cv_candidates([0.3, LANE_WIDTH + 0.2, -0.4], t_n, dt)
    out = with_candidates(proposal, extra)
    assert out.candidates.k == k0 + 3
    assert out.candidates.source[:k0] == proposal.candidates.source
    assert out.candidates.source[k0:] == extra.source
    np.testing.assert_array_equal(out.candidates.states[k0:], extra.states)
    np.testing.assert_array_equal(out.candidates.controls[k0:], extra.controls)
    np.testing.assert_array_equal(out.path_index[:k0], proposal.path_index)
    lane0 = 1 - near_lane1
    np.testing.assert_array_equal(out.path_index[k0:], [lane0, near_lane1, lane0])
    np.testing.assert_allclose(out.offsets[k0:], [0.3, 0.2, -0.4], atol=1e-6)
    np.testing.assert_allclose(out.target_speed[k0:], 9.0)
    np.testing.assert_array_equal(out.offsets[:k0], proposal.offsets)
    assert out.paths is proposal.paths and out.ego_path == proposal.ego_path


def test_with_candidates_rejects_another_horizon_or_step() -> None:
    proposal, t_n, dt = _proposal()
    with pytest.raises(ValueError, match="do not match"):
        with_candidates(proposal, _cv_candidates([0.0], 30, dt))
    with pytest.raises(ValueError, match="do not match"):
        with_candidates(proposal, _cv_candidates([0.0], t_n, 0.2))


# ------------------------------------------------------------------ the safe gap at the end


def test_end_gap_ok_is_a_safe_following_distance() -> None:
    from hybrid_planner.fast.pdm import end_gap_ok

    inf = np.inf
    # min_gap 2 m, reaction 0.5 s, decel 3 m/s^2; the ego ends at s_front 100 m, 10 m/s
    s_front, v = np.array([100.0]), np.array([10.0])

    def ok(obs_s: float, obs_v: float) -> bool:
        return bool(
            end_gap_ok(s_front, v, np.array([[obs_s]]), np.array([[obs_v]]), 2.0, 0.5, 3.0)[0]
        )

    assert ok(inf, 0.0)  # nothing ahead
    assert ok(100.0 + 7.0, 10.0) and not ok(100.0 + 6.99, 10.0)  # as fast: 2 + 5 m
    # standing: 2 + 5 + 100 / 6 m
    need = 7.0 + 100.0 / 6.0
    assert ok(100.0 + need + 1e-9, 0.0) and not ok(100.0 + need - 1e-6, 0.0)
    assert ok(100.0 + 7.0, 12.0)  # faster than the ego: the reaction distance only
    assert not ok(99.0, 10.0)  # already past its rear: no
    # every obstacle counts, per candidate
    both = end_gap_ok(
        np.array([100.0, 0.0]),
        np.array([10.0, 10.0]),
        np.array([[inf, 150.0], [inf, 3.0]]),
        np.array([[0.0, 0.0], [0.0, 10.0]]),
        2.0,
        0.5,
        3.0,
    )
    assert both.tolist() == [True, False]


def test_learned_candidates_ending_too_close_to_a_lead_are_dropped(tmp_path: Path) -> None:
    """An untrained generator drives on at about the current speed; with a standing car 30 m
    ahead every such candidate ends far too close to (or past) it and is not proposed with
    ``learned.end_gap_check`` on (off by default)."""
    ck = _checkpoint(tmp_path / "ck.pt")
    scene = straight_road_scene(v=15.0, agents=[(30.0, 0.0, 0.0, 0.0)], n_lanes=1)
    free = straight_road_scene(v=15.0, n_lanes=1)
    cfg = _config(str(ck), max_candidates=2)
    on = HybridPlanner(replace(cfg, learned=replace(cfg.learned, end_gap_check=True)))
    off = HybridPlanner(cfg)  # the default: no check

    def learned(planner: HybridPlanner, s: object) -> int:
        planner.reset()
        return sum(x.startswith("learned/") for x in planner.plan(s).candidates.source)

    assert learned(on, free) == 2  # nothing ahead: both proposed
    assert learned(on, scene) == 0
    assert learned(off, scene) == 2
