"""Training and checkpoints of the learned fast pathway (``learning.train``) and its data set
arrays (``learning.dataset``), on tiny synthetic data."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from learning.dataset import KEYS, Arrays, DatasetError, file_stem, split_files
from learning.features import FeatureConfig, mirror_signs
from learning.model import TrajectoryGenerator
from learning.train import (
    FORMAT,
    VERSION,
    CheckpointError,
    TrainConfig,
    evaluate,
    load_checkpoint,
    mirrored,
    save_checkpoint,
    to_tensors,
    train,
)
from tests.learning.synthetic import synthetic_arrays, tiny_model_cfg

FC = FeatureConfig()
DT = 0.3  # [s] 10 steps of 0.3 s: the constant-acceleration targets leave CV by metres
FAST = TrainConfig(
    epochs=8, batch_size=16, lr=1e-2, weight_decay=1e-4, cls_weight=0.5, mirror=0.5, seed=2
)


def _arrays() -> Arrays:
    return synthetic_arrays(64, 10, DT)


def _weights(model: TrajectoryGenerator) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def _outputs(model: TrajectoryGenerator, arrays: Arrays) -> tuple[torch.Tensor, torch.Tensor]:
    model.eval()
    with torch.no_grad():
        return model(to_tensors(arrays))


# ------------------------------------------------------------------------ training


def test_training_lowers_the_loss() -> None:
    arrays = _arrays()
    model_cfg = tiny_model_cfg(dt=DT)
    model, history = train(arrays, None, model_cfg, FC, FAST, progress=False)
    assert [r["epoch"] for r in history] == list(range(1, 9))
    assert all(r["val"] is None for r in history)
    losses = [r["train_loss"] for r in history]
    assert all(np.isfinite(losses))
    assert losses[-1] < 0.85 * losses[0], losses
    assert history[-1]["train_min_ade"] < history[0]["train_min_ade"]
    assert not model.training  # returned in eval mode
    # against the same network before training (train seeds torch, then builds the model)
    torch.manual_seed(FAST.seed)
    initial = TrajectoryGenerator(model_cfg, FC)
    before, after = evaluate(initial, arrays), evaluate(model, arrays)
    assert after["loss"] < 0.8 * before["loss"], (before["loss"], after["loss"])
    assert after["min_ade"] < 0.75 * before["min_ade"], (before["min_ade"], after["min_ade"])


def test_the_same_seed_gives_the_same_weights() -> None:
    arrays = _arrays()
    cfg = replace(FAST, epochs=2)
    mc = tiny_model_cfg(dt=DT)
    m1, h1 = train(arrays, None, mc, FC, cfg, progress=False)
    m2, h2 = train(arrays, None, mc, FC, cfg, progress=False)
    w1, w2 = _weights(m1), _weights(m2)
    assert w1.keys() == w2.keys()
    for k in w1:
        torch.testing.assert_close(w1[k], w2[k], atol=0.0, rtol=0.0, msg=k)
    assert [r["train_loss"] for r in h1] == [r["train_loss"] for r in h2]
    m3, _ = train(arrays, None, mc, FC, replace(cfg, seed=1), progress=False)
    w3 = _weights(m3)
    assert any(not torch.equal(w1[k], w3[k]) for k in w1)


def test_training_with_held_out_arrays_evaluates_every_epoch() -> None:
    arrays = synthetic_arrays()
    val_mask = np.arange(len(arrays)) % 4 == 0
    _, history = train(
        arrays.subset(~val_mask),
        arrays.subset(val_mask),
        tiny_model_cfg(),
        FC,
        replace(FAST, epochs=2),
        progress=False,
    )
    for row in history:
        val = row["val"]
        assert val["samples"] == int(val_mask.sum())
        assert val["l2_times_s"] == [pytest.approx(1.0)]  # 10 steps of 0.1 s: only 1 s fits
        assert len(val["l2_top1"]) == len(val["l2_cv"]) == 1
        assert val["min_ade"] <= val["top1_ade"] + 1e-6
        for k in ("loss", "min_ade", "min_fde", "top1_ade", "top1_fde"):
            assert np.isfinite(val[k])


def test_evaluate_measures_constant_velocity_on_the_same_samples() -> None:
    arrays = synthetic_arrays()
    torch.manual_seed(0)
    model = TrajectoryGenerator(tiny_model_cfg(horizon=10), FC)
    out = evaluate(model, arrays, batch_size=7)  # several batches
    assert out["samples"] == len(arrays)
    # constant velocity vs targets of constant acceleration a: |a| t^2 / 2 at 1 s (targets
    # that stop before 1 s are clipped at x >= 0, so take the recorded target itself)
    data = arrays.data
    v = data["ego"][:, 0].astype(np.float64) * 10.0
    a = data["ego"][:, 1].astype(np.float64) * 10.0
    cv_err = np.abs(v * 1.0 - data["target"][:, 9, 0])
    assert out["l2_cv"][0] == pytest.approx(float(cv_err.mean()), abs=1e-4)
    moving = v + a > 0.0  # still moving at 1 s: the error is |a| / 2 exactly
    np.testing.assert_allclose(cv_err[moving], np.abs(a[moving]) / 2.0, atol=1e-4)
    assert 0.0 < out["min_ade"] <= out["top1_ade"] + 1e-6


def test_train_rejects_empty_arrays_and_another_horizon() -> None:
    arrays = synthetic_arrays()
    with pytest.raises(ValueError, match="horizon"):
        train(arrays, None, tiny_model_cfg(horizon=12), FC, FAST, progress=False)
    empty = arrays.subset(np.zeros(len(arrays), dtype=bool))
    with pytest.raises(ValueError, match="no training samples"):
        train(empty, None, tiny_model_cfg(), FC, FAST, progress=False)


@pytest.mark.parametrize(
    "kw",
    [
        {"epochs": 0},
        {"batch_size": 0},
        {"mirror": 1.5},
        {"lr": 0.0},
        {"lr": float("nan")},
        {"weight_decay": -1.0},
        {"epochs": True},
    ],
)
def test_train_config_rejects_bad_values(kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        TrainConfig(**kw)  # type: ignore[arg-type]


def test_mirrored_flips_only_the_chosen_samples() -> None:
    arrays = synthetic_arrays()
    data = to_tensors(arrays.subset(np.arange(len(arrays)) < 4))
    signs = {k: torch.from_numpy(v).float() for k, v in mirror_signs(FC).items()}
    which = torch.tensor([True, False, True, False])
    out = mirrored(data, signs, which)
    for k in ("ego", "agents", "map", "target"):
        torch.testing.assert_close(out[k][which], data[k][which] * signs[k])
        torch.testing.assert_close(out[k][~which], data[k][~which])
    for k in ("agents_mask", "map_mask"):
        assert torch.equal(out[k], data[k])


# ------------------------------------------------------------------------ checkpoints


def _tiny_model(seed: int = 0, **kw: object) -> TrajectoryGenerator:
    torch.manual_seed(seed)
    return TrajectoryGenerator(tiny_model_cfg(**kw), FC).eval()


def test_checkpoint_round_trip_gives_identical_outputs(tmp_path: Path) -> None:
    model = _tiny_model()
    meta = {"train_files": ["a", "b"], "history": [{"epoch": 1, "val": None}], "x": 1.5}
    path = save_checkpoint(tmp_path / "sub" / "ck.pt", model, meta)
    assert path.is_file()
    loaded, got_meta = load_checkpoint(path)
    assert got_meta == meta
    assert loaded.model_cfg == model.model_cfg
    assert loaded.feature_cfg == model.feature_cfg
    assert not loaded.training
    arrays = synthetic_arrays()
    p1, l1 = _outputs(model, arrays)
    p2, l2 = _outputs(loaded, arrays)
    assert torch.equal(p1, p2) and torch.equal(l1, l2)
    # a checkpoint without meta loads with an empty one
    _, m = load_checkpoint(save_checkpoint(tmp_path / "bare.pt", model))
    assert m == {}


def _saved_dict(model: TrajectoryGenerator) -> dict[str, object]:
    return {
        "format": FORMAT,
        "version": VERSION,
        "model": model.model_cfg.to_dict(),
        "features": model.feature_cfg.to_dict(),
        "state_dict": model.state_dict(),
        "meta": {},
    }


def test_load_checkpoint_errors(tmp_path: Path) -> None:
    model = _tiny_model()
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path)  # a folder
    noise = tmp_path / "noise.pt"
    noise.write_bytes(np.random.default_rng(0).bytes(2048))
    with pytest.raises(CheckpointError, match="not a checkpoint torch can load"):
        load_checkpoint(noise)
    cases: dict[str, tuple[object, str]] = {
        "other_dict": ({"weights": torch.zeros(3), "epoch": 4}, "not a"),
        "a_list": ([1, 2, 3], "not a"),
        "bare_state_dict": (model.state_dict(), "not a"),
    }
    good = _saved_dict(model)
    cases["version"] = ({**good, "version": VERSION + 1}, "version")
    cases["no_version"] = ({k: v for k, v in good.items() if k != "version"}, "version")
    other = _tiny_model(d_model=32, n_heads=4)
    cases["weights"] = ({**good, "state_dict": other.state_dict()}, "do not fit")
    sd = dict(model.state_dict())
    sd.pop(next(iter(sd)))
    cases["missing_weight"] = ({**good, "state_dict": sd}, "do not fit")
    cases["bad_model_cfg"] = ({**good, "model": {**good["model"], "d_model": 15}}, "do not fit")
    cases["unknown_key"] = ({**good, "model": {**good["model"], "width": 3}}, "do not fit")
    cases["no_features"] = ({k: v for k, v in good.items() if k != "features"}, "do not fit")
    for name, (obj, match) in cases.items():
        p = tmp_path / f"{name}.pt"
        torch.save(obj, p)
        with pytest.raises(CheckpointError, match=match):
            load_checkpoint(p)
    # and the good dict, saved by hand, loads
    torch.save(good, tmp_path / "good.pt")
    load_checkpoint(tmp_path / "good.pt")


# ------------------------------------------------------------------------ data set arrays


def _complete(arrays: Arrays) -> Arrays:
    """``arrays`` with every array a data set file holds (``KEYS``): the synthetic ones lack
    the conditioning labels, stood in for by small arrays (save / load do not read them)."""
    n = len(arrays)
    data = dict(arrays.data)
    for i, k in enumerate(KEYS):
        data.setdefault(k, np.full((n, 3), float(i), dtype=np.float32))
    return Arrays(data, arrays.file, arrays.obstacle_id, arrays.time_step)


def test_arrays_save_load_round_trip(tmp_path: Path) -> None:
    arrays = _complete(synthetic_arrays())
    path = arrays.save(tmp_path / "deep" / "arrays.npz")
    assert path.is_file()
    back = Arrays.load(path)
    assert len(back) == len(arrays) == 64
    assert set(back.data) == set(KEYS)
    for k in KEYS:
        np.testing.assert_array_equal(back.data[k], arrays.data[k])
        assert back.data[k].dtype == arrays.data[k].dtype
    np.testing.assert_array_equal(back.file, arrays.file)
    np.testing.assert_array_equal(back.obstacle_id, arrays.obstacle_id)
    np.testing.assert_array_equal(back.time_step, arrays.time_step)
    sub = back.subset(back.file == "synthetic_1")
    assert len(sub) == 16 and set(sub.file.tolist()) == {"synthetic_1"}
    np.testing.assert_array_equal(sub.obstacle_id, np.arange(1, 64, 4))


def test_arrays_load_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no such file"):
        Arrays.load(tmp_path / "missing.npz")
    arrays = _complete(synthetic_arrays())
    partial = {k: v for k, v in arrays.data.items() if k != "target"}
    np.savez(tmp_path / "partial.npz", file_stem=arrays.file, **partial)
    with pytest.raises(DatasetError, match="missing arrays") as info:
        Arrays.load(tmp_path / "partial.npz")
    assert "target" in str(info.value) and "obstacle_id" in str(info.value)
    noise = tmp_path / "noise.npz"
    noise.write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(DatasetError, match="not a data set"):
        Arrays.load(noise)


def test_arrays_load_of_a_single_array_file_is_a_dataset_error(tmp_path: Path) -> None:
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(DatasetError):
        Arrays.load(tmp_path / "one.npy")


def test_arrays_save_returns_the_file_it_wrote(tmp_path: Path) -> None:
    path = _complete(synthetic_arrays()).save(tmp_path / "cache.arrays")
    assert path.is_file()
    assert len(Arrays.load(path)) == 64


def test_file_stems_and_split_by_file() -> None:
    assert file_stem("/x/y/DEU_A-1_2_T-3.cr.xml") == "DEU_A-1_2_T-3"
    assert file_stem("CHN_B.xml") == "CHN_B"
    files = [Path(f"/d/{s}.cr.xml") for s in ("a", "b", "c")]
    train_f, held = split_files(files, ("b", "zzz"))
    assert train_f == [files[0], files[2]] and held == [files[1]]
    assert split_files(files, ()) == (files, [])
