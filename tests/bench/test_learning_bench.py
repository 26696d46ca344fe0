"""The learned pathway's benchmark: its figure from open-loop summaries, and the checks on
checkpoints it is handed instead of training them."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from bench.learning_bench import BARS, _checkpoint, plot_openloop
from learning.dataset import HOLDOUT
from learning.model import TrajectoryGenerator
from learning.train import save_checkpoint
from tests.learning.synthetic import tiny_model_cfg


def _summary(scale: float) -> dict[str, object]:
    group = {
        "samples": 5,
        "horizons_s": [1.0, 2.0, 3.0],
        "l2_planner": [scale, 2 * scale, 3 * scale],
        "l2_cv": [0.2, 0.8, 1.8],
        "l2_learned": [0.1, 0.7, 1.6],
    }
    return {"all": group, "highD": group, "exiD": group, "SinD": group}


def test_plot_openloop_draws_every_bar(tmp_path: Path) -> None:
    summaries = {run: _summary(1.0) for _, run, _ in BARS}
    out = plot_openloop(summaries, tmp_path / "ol.png")
    assert out.is_file() and out.stat().st_size > 10_000


def test_a_given_checkpoint_must_be_validated_on_the_holdout(tmp_path: Path) -> None:
    from learning.features import FeatureConfig

    args = argparse.Namespace(out=str(tmp_path), epochs=1, seed=0)
    model = TrajectoryGenerator(tiny_model_cfg(), FeatureConfig())
    wrong = save_checkpoint(tmp_path / "wrong.pt", model, {"holdout_files": ["x"]})
    with pytest.raises(SystemExit, match="HOLDOUT"):
        _checkpoint(args, str(wrong), "learned", False, [])
    right = save_checkpoint(tmp_path / "right.pt", model, {"holdout_files": list(HOLDOUT)})
    ckpt, meta = _checkpoint(args, str(right), "learned", False, [])
    assert ckpt == right and meta["holdout_files"] == list(HOLDOUT)
    # an unconditioned checkpoint where a conditioned one is asked for
    with pytest.raises(SystemExit, match="conditioned"):
        _checkpoint(args, str(right), "learned_conditioned", True, [])


def test_the_cross_validation_folds_partition_the_files() -> None:
    from bench.learning_cv import FOLDS
    from learning.dataset import file_stem
    from tests.hybrid_planner.data_paths import data_dir, scenario_files

    data_dir()  # skips without the shared data (fails under CI=true)
    stems = sorted(file_stem(f) for f in scenario_files())
    folded = [s for fold in FOLDS for s in fold]
    assert sorted(folded) == stems and len(set(folded)) == len(folded)
    assert FOLDS[0] == HOLDOUT


def test_folded_files_refuses_a_folder_the_folds_do_not_cover() -> None:
    from bench.learning_cv import FOLDS, folded_files
    from tests.hybrid_planner.data_paths import data_dir

    root = data_dir()  # skips without the shared data (fails under CI=true)
    assert len(folded_files(root)) == sum(len(f) for f in FOLDS)
    with pytest.raises(SystemExit, match="do not cover"):
        folded_files(root / "SinD")
