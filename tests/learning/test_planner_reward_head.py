"""The learned reward head inside the planner (``learned.reward_checkpoint``) and on the
command line (``train --stage reward``, ``--learned-reward``)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid_planner.cli import main
from hybrid_planner.config import LearnedConfig, PlannerConfig, SlowConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.reward import combine, reward_terms
from learning.features import FeatureConfig
from learning.reward_data import to_ego_frame
from learning.reward_head import (
    LearnedReward,
    RewardHead,
    RewardHeadConfig,
    candidate_features,
    candidate_mirror_signs,
    load_head,
    save_head,
)
from learning.train import CheckpointError
from tests.hybrid_planner.data_paths import require
from tests.learning.synthetic import rich_scene
from tests.learning.test_cli_learned import _pick
from tests.scenes import straight_road_scene

SMALL = RewardHeadConfig(sample_every=10, d_model=16, n_heads=2, dropout=0.0)


def _head(path: Path, horizon: int = 40, scale_bias: float = 0.0) -> Path:
    torch.manual_seed(0)
    model = RewardHead(
        RewardHeadConfig(horizon=horizon, sample_every=10, d_model=16, n_heads=2, dropout=0.0),
        FeatureConfig(),
    )
    with torch.no_grad():
        model.out[-1].bias[1] = scale_bias  # log b
    return save_head(path, model, 0.5, {"note": "tiny"})


def _planner(reward_checkpoint: str = "") -> HybridPlanner:
    return HybridPlanner(
        PlannerConfig(
            learned=LearnedConfig(reward_checkpoint=reward_checkpoint),
            slow=SlowConfig(enabled=False),
        )
    )


def test_the_head_gives_the_uncertainty_and_leaves_the_ranking(tmp_path: Path) -> None:
    ck = _head(tmp_path / "head.pt", scale_bias=1.0)
    scene = straight_road_scene()
    plain, learned = _planner(), _planner(str(ck))
    assert plain.reward_head is None and learned.reward_head is not None
    a, b = plain.plan(scene), learned.plan(scene)
    # the same candidates, scores and choice: only the uncertainty differs
    np.testing.assert_array_equal(a.candidates.states, b.candidates.states)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert a.chosen == b.chosen
    assert not np.array_equal(a.uncertainty, b.uncertainty)
    # it is the head's scale in F's units for every candidate
    inputs = learned.last_reward_inputs
    assert inputs is not None
    head = LearnedReward(load_head(ck)[0])
    terms = reward_terms(b.candidates.states, inputs, learned.config.reward)
    f_pred = combine(terms, learned.config.reward)
    _, scale = head.scales(scene, b.candidates.states, f_pred, terms)
    np.testing.assert_allclose(b.uncertainty, scale, rtol=1e-5)
    assert np.all(np.isfinite(b.uncertainty)) and np.all(b.uncertainty > 0.0)


def test_a_large_learned_scale_triggers_the_uncertainty_switch(tmp_path: Path) -> None:
    scene = straight_road_scene()
    big = HybridPlanner(
        PlannerConfig(
            learned=LearnedConfig(reward_checkpoint=str(_head(tmp_path / "b.pt", 40, 8.0)))
        )
    )
    small = HybridPlanner(
        PlannerConfig(
            learned=LearnedConfig(reward_checkpoint=str(_head(tmp_path / "s.pt", 40, -5.0)))
        )
    )
    try:  # (a few cycles: the switch asks only after its hysteresis)
        runs = [(big.plan(s), small.plan(s)) for s in (replace(scene, t=0.1 * i) for i in range(5))]
    finally:
        big.close()
        small.close()
    tau = big.config.switch.tau_uncertainty
    for rb, rs in runs:
        assert rb.uncertainty[rb.chosen] > tau > rs.uncertainty[rs.chosen]
        assert rs.switch_reason == "confident" and not rs.ask_slow
    asked = [rb.switch_reason for rb, _ in runs if rb.ask_slow]
    assert asked == ["high_uncertainty"]


def test_bad_reward_checkpoints_are_refused(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        _planner(str(tmp_path / "none.pt"))
    with pytest.raises(CheckpointError, match="trained for 30 steps"):
        _planner(str(_head(tmp_path / "h30.pt", horizon=30)))


def test_the_scene_is_encoded_once_per_scene(tmp_path: Path) -> None:
    head = LearnedReward(load_head(_head(tmp_path / "h.pt"))[0])
    scene = rich_scene()
    states = np.tile(scene.ego.state, (3, 41, 1))
    terms = np.zeros((3, 12))
    f = np.full(3, -2.0)
    d1, b1 = head.scales(scene, states, f, terms)
    cached = head._tokens
    d2, b2 = head.scales(scene, states[:1], f[:1], terms[:1])
    assert head._tokens is cached
    np.testing.assert_allclose(d2, d1[:1], rtol=1e-6)
    np.testing.assert_allclose(b2, b1[:1], rtol=1e-6)


def test_candidate_features_refuse_nan_and_bound_infinite_costs() -> None:
    states = np.zeros((2, 41, 4))
    terms, f = np.zeros((2, 2)), np.zeros(2)
    bad = states.copy()
    bad[1, 5, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        candidate_features(bad, terms, f, SMALL)
    with pytest.raises(ValueError, match="NaN"):
        candidate_features(states, np.full((2, 2), np.nan), f, SMALL)
    huge = candidate_features(states, np.full((2, 2), np.inf), np.full(2, -np.inf), SMALL)
    assert np.isfinite(huge).all() and huge[0, -1] == pytest.approx(math.log(np.finfo(float).max))


def test_mirror_signs_mirror_the_candidate_features() -> None:
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 41, 4))
    mirrored = states * np.array([1.0, -1.0, -1.0, 1.0])
    terms, f = rng.uniform(0.0, 2.0, (3, 2)), rng.uniform(-5.0, 0.0, 3)
    a = candidate_features(states, terms, f, SMALL)
    b = candidate_features(mirrored, terms, f, SMALL)
    np.testing.assert_allclose(a * candidate_mirror_signs(SMALL), b, rtol=1e-6, atol=1e-7)


def test_candidates_in_the_ego_frame_do_not_depend_on_where_the_scene_lies() -> None:
    scene = rich_scene()
    states = np.tile(scene.ego.state, (2, 41, 1))
    states[:, :, 0] += np.linspace(0.0, 20.0, 41)
    local = to_ego_frame(states, scene.ego.state)
    yaw = scene.ego.state[2]
    np.testing.assert_allclose(local[0, -1, :2], [20.0 * math.cos(yaw), -20.0 * math.sin(yaw)])


# ---------------------------------------------------------------- command line


def _one_file(tmp_path: Path) -> Path:
    src = require(_pick("highD"))
    d = tmp_path / "data"
    d.mkdir()
    (d / src.name).symlink_to(src)
    return d


def test_train_stage_reward_and_learned_reward(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    data = _one_file(tmp_path)
    out = tmp_path / "head.pt"
    js = tmp_path / "head.json"
    rc = main(
        [
            "train",
            str(data),
            "--stage",
            "reward",
            "--out",
            str(out),
            "--holdout",
            "none",
            "--epochs",
            "1",
            "--stride",
            "20",
            "--json",
            str(js),
        ]
    )
    assert rc == 0 and out.is_file()
    assert "trained the reward head" in capsys.readouterr().out
    summary = json.loads(js.read_text())
    assert summary["holdout_files"] == [] and summary["final"] is None
    assert summary["train_samples"] >= 1
    model, meta = load_head(out)
    assert meta["train_samples"] == summary["train_samples"]
    # --learned-reward plans with it: the open-loop samples' uncertainty comes from the head
    metrics = tmp_path / "ol.json"
    argv = ["openloop", str(data), "--json", str(metrics), "--max-samples-per-file", "2"]
    assert main([*argv, "--learned-reward", str(out)]) == 0
    assert json.loads(metrics.read_text())["summary"]["all"]["samples"] == 2


def test_train_stage_reward_refuses_generator_options(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    rc = main(
        [
            "train",
            str(tmp_path),
            "--stage",
            "reward",
            "--out",
            str(tmp_path / "h.pt"),
            "--conditioned",
        ]
    )
    assert rc == 2 and "--conditioned: only for --stage generator" in capsys.readouterr().err
    rc = main(
        ["demo", "--learned-reward", str(tmp_path / "missing.pt"), "--out-dir", str(tmp_path)]
    )
    assert rc == 2 and "--learned-reward" in capsys.readouterr().err


def test_train_stage_reward_reports_the_held_out_comparison(
    tmp_path: Path, capsys, monkeypatch
) -> None:  # type: ignore[no-untyped-def]
    """The summary lines with held-out files (the training itself stubbed: its result is
    the evaluation of a fixed prediction on synthetic arrays)."""
    import learning.reward_head as rh
    from learning.reward_head import evaluate_predictions
    from tests.learning.test_reward_head import synthetic_reward_arrays

    arrays = synthetic_reward_arrays(12)
    n, k = arrays.data["cand_mask"].shape
    final = evaluate_predictions(arrays, np.zeros((n, k)), np.full((n, k), 0.5), 0.7)

    def fake(files, out, **kw):  # type: ignore[no-untyped-def]
        Path(out).write_bytes(b"")
        return {
            "train_samples": 30,
            "train_files": ["a"],
            "holdout_samples": 12,
            "holdout_files": ["b"],
            "seconds": 1.0,
            "checkpoint": str(out),
            "final": final,
        }

    monkeypatch.setattr(rh, "train_head_on_files", fake)
    (tmp_path / "x.cr.xml").write_text("")
    rc = main(["train", str(tmp_path), "--stage", "reward", "--out", str(tmp_path / "h.pt")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "held out (12 samples of 1 files" in text
    assert f"{final['learned']['nll']:.2f} / {final['rule']['nll']:.2f}" in text
    assert "ROC AUC" in text
