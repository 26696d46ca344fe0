"""CLI of the learned fast pathway: ``train`` on two small shared CommonRoad files (symlinked
into a temporary folder, never copied), ``openloop --learned`` with the checkpoint, and the
error paths (one line on stderr, exit 2)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from hybrid_planner.cli import main
from learning.train import load_checkpoint
from tests.hybrid_planner.data_paths import require, scenario_files

SMALL = {  # small recordings of two data sets (about 5 and 10 s of samples)
    "SinD": "CHN_SIND-831_150_T-225",
    "highD": "DEU_LocationALower43-1_431805_T-1880",
}


def _pick(dataset: str) -> Path | None:
    files = scenario_files(dataset)
    named = [f for f in files if f.name == f"{SMALL[dataset]}.cr.xml"]
    return (named or files or [None])[0]


@pytest.fixture
def two_files(tmp_path: Path) -> tuple[Path, list[str]]:
    """A folder with symlinks to one SinD and one highD file, and their stems."""
    folder = tmp_path / "data"
    folder.mkdir()
    stems = []
    for dataset in ("SinD", "highD"):
        src = require(_pick(dataset))
        (folder / src.name).symlink_to(src)
        stems.append(src.name.removesuffix(".cr.xml"))
    return folder, stems


def _err_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, f"expected one line on stderr, got {err}"
    assert err[0].startswith("hybrid-planner: error: ")
    return err[0]


def test_train_then_openloop_with_the_checkpoint(
    two_files: tuple[Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, (sind, highd) = two_files
    ck, j, png = tmp_path / "out" / "ck.pt", tmp_path / "train.json", tmp_path / "train.png"
    argv = [
        "train",
        str(folder),
        "--out",
        str(ck),
        "--epochs",
        "1",
        "--holdout",
        sind,
        "--json",
        str(j),
        "--plot",
        str(png),
        "--stride",
        "1.0",
    ]
    assert main(argv) == 0
    assert "trained on" in capsys.readouterr().out
    assert ck.is_file()
    model, meta = load_checkpoint(ck)
    assert (model.model_cfg.horizon, model.model_cfg.dt) == (40, 0.1)  # the planner's
    assert meta["train_files"] == [highd] and meta["holdout_files"] == [sind]
    result = json.loads(j.read_text())
    assert result["train_files"] == [highd]
    assert result["holdout_files"] == [sind]
    assert result["train_samples"] > 0 and result["holdout_samples"] > 0
    assert len(result["history"]) == 1 and result["history"][0]["epoch"] == 1
    assert result["history"][0]["val"]["samples"] == result["holdout_samples"]
    assert result["final"] == result["history"][0]["val"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    j2 = tmp_path / "openloop.json"
    argv = [
        "openloop",
        str(folder),
        "--learned",
        str(ck),
        "--json",
        str(j2),
        "--max-samples-per-file",
        "2",
    ]
    assert main(argv) == 0
    ol = json.loads(j2.read_text())
    assert ol["errors"] == []
    summary = ol["summary"]["all"]
    assert summary["samples"] > 0
    assert len(summary["l2_learned"]) == len(summary["horizons_s"])
    assert len(summary["collision_rate_learned"]) == len(summary["horizons_s"])
    assert 0 <= summary["learned_chosen"] <= summary["samples"]
    for row in ol["rows"]:
        assert len(row["l2_learned"]) == len(row["collision_learned"])
        assert isinstance(row["learned_chosen"], bool)
    assert "learned" in capsys.readouterr().out  # the table has the learned column


def test_train_holdout_of_an_unknown_file(
    two_files: tuple[Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, _ = two_files
    ck = tmp_path / "ck.pt"
    assert main(["train", str(folder), "--out", str(ck), "--holdout", "NOPE_1_T-2"]) == 2
    assert "NOPE_1_T-2" in _err_line(capsys)
    assert not ck.exists()


def test_train_holding_out_every_file(
    two_files: tuple[Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, stems = two_files
    ck = tmp_path / "ck.pt"
    assert main(["train", str(folder), "--out", str(ck), "--holdout", ",".join(stems)]) == 2
    assert "held out" in _err_line(capsys)
    assert not ck.exists()


def test_train_without_scenarios(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train", str(tmp_path), "--out", str(tmp_path / "ck.pt")]) == 2
    assert "no *.cr.xml" in _err_line(capsys)
    assert main(["train", str(tmp_path / "nope"), "--out", str(tmp_path / "ck.pt")]) == 2
    assert "no such directory" in _err_line(capsys)


def test_learned_with_a_missing_checkpoint(
    two_files: tuple[Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, _ = two_files
    missing = str(tmp_path / "missing.pt")
    assert main(["openloop", str(folder), "--learned", missing]) == 2
    assert "no such checkpoint" in _err_line(capsys)
    scenario = sorted(folder.iterdir())[0]
    assert main(["commonroad", str(scenario), "--learned", missing, "--no-check"]) == 2
    assert "no such checkpoint" in _err_line(capsys)


def test_commonroad_with_a_broken_checkpoint_is_an_error_line(
    two_files: tuple[Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, _ = two_files
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a torch file" * 64)
    scenario = sorted(folder.iterdir())[0]
    assert main(["commonroad", str(scenario), "--learned", str(bad), "--no-check"]) == 2
    assert "bad.pt" in _err_line(capsys)


def test_openloop_with_a_broken_checkpoint_is_an_error_line(
    two_files: tuple[Path, list[str]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder, _ = two_files
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00not a torch file" * 64)
    argv = [
        "openloop",
        str(folder),
        "--learned",
        str(bad),
        "--max-samples-per-file",
        "1",
        "--json",
        str(tmp_path / "o.json"),
    ]
    assert main(argv) == 2
    assert "bad.pt" in _err_line(capsys)


def test_training_on_arrays_built_before_gives_the_same_model(tmp_path: Path) -> None:
    """``train_on_files(arrays=...)`` (the benchmarks build the samples once and split them by
    file) trains the same weights as building the split's samples itself."""
    from learning.dataset import build_arrays, file_stem
    from learning.features import FeatureConfig
    from learning.model import ModelConfig
    from learning.train import TrainConfig, load_checkpoint, train_on_files

    files = [require(_pick("SinD")), require(_pick("highD"))]
    mc = ModelConfig(d_model=16, n_heads=2, n_layers=1, n_modes=2)
    tc = TrainConfig(epochs=1, batch_size=64)
    kw = {"holdout": (file_stem(files[0]),), "model_cfg": mc, "train_cfg": tc, "stride_s": 2.0}
    a = train_on_files(files, tmp_path / "a.pt", progress=False, **kw)  # type: ignore[arg-type]
    pre = build_arrays(files, FeatureConfig(), mc.horizon, mc.dt, stride_s=2.0, progress=False)
    b = train_on_files(
        files,
        tmp_path / "b.pt",
        progress=False,
        arrays=pre,
        **kw,  # type: ignore[arg-type]
    )
    assert (a["train_samples"], a["holdout_samples"]) == (b["train_samples"], b["holdout_samples"])
    ma, _ = load_checkpoint(tmp_path / "a.pt")
    mb, _ = load_checkpoint(tmp_path / "b.pt")
    for x, y in zip(ma.state_dict().values(), mb.state_dict().values(), strict=True):
        assert torch.equal(x, y)
