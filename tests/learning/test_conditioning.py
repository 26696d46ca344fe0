"""Conditioning the learned fast pathway on the slow pathway's answer: the network's answer
tokens, the training's answer dropout and mirroring of meta-actions, evaluation with and
without answers, the generator and planner passing the active feedback, and the open-loop
``--answer`` runs and data set labels on the shared CommonRoad data."""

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
from hybrid_planner.runners import openloop as ol
from hybrid_planner.types import Feedback, MetaAction, PlanningState, PlanResult, Scene
from learning.dataset import KEYS, Arrays, build_arrays
from learning.features import FeatureConfig, encode_scene, mirror_signs
from learning.generator import LearnedGenerator
from learning.labels import ACTIONS, STATE_NAMES, hindsight_actions
from learning.model import ModelConfig, TrajectoryGenerator
from learning.train import (
    TrainConfig,
    evaluate,
    mirrored,
    save_checkpoint,
    to_tensors,
    train,
    without_answer,
)
from solvers.dynamics import VehicleParams
from tests.hybrid_planner.data_paths import require, scenario_files
from tests.learning.synthetic import rich_scene, synthetic_arrays, tiny_model_cfg
from tests.scenes import straight_road_scene

M = MetaAction
FC = FeatureConfig()
N_A, N_P = len(ACTIONS), len(STATE_NAMES)
COND_KEYS = ("meta", "state", "cond", "meta_reasoner")


def _scene_batch(*scenes: Scene) -> dict[str, torch.Tensor]:
    encs = [encode_scene(s, FC) for s in scenes]
    return {k: torch.from_numpy(np.stack([e[k] for e in encs])) for k in encs[0]}


def _model(cfg: ModelConfig, seed: int = 0) -> TrajectoryGenerator:
    torch.manual_seed(seed)
    return TrajectoryGenerator(cfg, FC).eval()


def _with_answer(
    batch: dict[str, torch.Tensor],
    cond: float,
    meta: torch.Tensor | None = None,
    state: torch.Tensor | None = None,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """``batch`` with ``meta`` / ``state`` (random multi-hot where None) and ``cond``."""
    b = batch["ego"].shape[0]
    g = torch.Generator().manual_seed(seed)
    if meta is None:
        meta = (torch.rand(b, N_A, generator=g) > 0.5).float()
    if state is None:
        state = (torch.rand(b, N_P, generator=g) > 0.5).float()
    return dict(batch, meta=meta, state=state, cond=torch.full((b,), float(cond)))


def _one_hot(b: int, *actions: MetaAction) -> torch.Tensor:
    out = torch.zeros(b, N_A)
    for a in actions:
        out[:, ACTIONS.index(a)] = 1.0
    return out


SCENES = (straight_road_scene(v=5.0), rich_scene(), straight_road_scene(v=12.0))


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """Tiny networks run fastest on one thread, and two threads on two busy cores wait for
    each other (a 2-epoch fit took 8 s instead of 0.1 s beside a benchmark); restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ------------------------------------------------------------------------ the network


def test_without_an_answer_the_meta_actions_and_state_do_not_matter() -> None:
    model = _model(tiny_model_cfg(conditioned=True))
    batch = _scene_batch(*SCENES)
    with torch.no_grad():
        p0, l0 = model(_with_answer(batch, 0.0, seed=1))
        for seed in (2, 3):
            p, logit = model(_with_answer(batch, 0.0, seed=seed))
            torch.testing.assert_close(p, p0, atol=1e-6, rtol=0.0)
            torch.testing.assert_close(logit, l0, atol=1e-6, rtol=0.0)
        # all zeros (the "no answer" encoding) too
        zeros = _with_answer(batch, 0.0, torch.zeros(3, N_A), torch.zeros(3, N_P))
        p, logit = model(zeros)
    torch.testing.assert_close(p, p0, atol=1e-6, rtol=0.0)
    torch.testing.assert_close(logit, l0, atol=1e-6, rtol=0.0)


def test_with_an_answer_other_meta_actions_give_other_outputs() -> None:
    model = _model(tiny_model_cfg(conditioned=True))
    batch = _scene_batch(*SCENES)
    state = torch.zeros(3, N_P)
    with torch.no_grad():
        pa, la = model(_with_answer(batch, 1.0, _one_hot(3, M.KEEP_LANE), state))
        pb, lb = model(_with_answer(batch, 1.0, _one_hot(3, M.LANE_CHANGE_LEFT), state))
        pn, ln = model(_with_answer(batch, 0.0, _one_hot(3, M.KEEP_LANE), state))
    for x, y in ((pa, pb), (pa, pn), (pb, pn)):
        assert not torch.allclose(x, y, atol=1e-6, rtol=0.0)
    assert not torch.allclose(la, lb, atol=1e-6, rtol=0.0)
    # per sample: each row differs, not only the batch as a whole
    diff = (pa - pb).abs().flatten(1).max(dim=1).values
    assert bool((diff > 1e-6).all())


def test_with_an_answer_another_planning_state_gives_other_outputs() -> None:
    model = _model(tiny_model_cfg(conditioned=True))
    batch = _scene_batch(*SCENES)
    meta = _one_hot(3, M.KEEP_LANE)
    red = torch.zeros(3, N_P)
    red[:, STATE_NAMES.index("red_light")] = 1.0
    with torch.no_grad():
        pa, _ = model(_with_answer(batch, 1.0, meta, torch.zeros(3, N_P)))
        pb, _ = model(_with_answer(batch, 1.0, meta, red))
    assert not torch.allclose(pa, pb, atol=1e-6, rtol=0.0)


def test_an_unconditioned_model_ignores_the_answer_keys() -> None:
    model = _model(tiny_model_cfg())
    assert not hasattr(model, "action_emb")
    batch = _scene_batch(*SCENES)
    with torch.no_grad():
        p0, l0 = model(batch)
        p1, l1 = model(_with_answer(batch, 1.0, seed=4))
        p2, l2 = model(_with_answer(batch, 0.0, seed=5))
    for p, logit in ((p1, l1), (p2, l2)):
        assert torch.equal(p, p0) and torch.equal(logit, l0)


def test_a_conditioned_model_has_the_answer_parameters() -> None:
    model = _model(tiny_model_cfg(conditioned=True))
    assert tuple(model.action_emb.shape) == (N_A, model.model_cfg.d_model)
    assert tuple(model.none_emb.shape) == (1, model.model_cfg.d_model)
    assert model.state_enc.in_features == N_P


# ------------------------------------------------------------------------ training helpers


def _answer_batch(n: int = 6, seed: int = 0) -> dict[str, torch.Tensor]:
    """``n`` synthetic samples as tensors with random answers (and reasoner meta-actions)."""
    data = to_tensors(synthetic_arrays().subset(np.arange(len(synthetic_arrays())) < n))
    g = torch.Generator().manual_seed(seed)
    data["meta"] = (torch.rand(n, N_A, generator=g) > 0.5).float()
    data["state"] = (torch.rand(n, N_P, generator=g) > 0.5).float()
    data["cond"] = torch.ones(n)
    data["meta_reasoner"] = (torch.rand(n, N_A, generator=g) > 0.5).float()
    return data


def test_without_answer_removes_only_the_chosen_samples_answers() -> None:
    data = _answer_batch()
    which = torch.tensor([True, False, False, True, True, False])
    out = without_answer(data, which)
    assert torch.equal(out["cond"][which], torch.zeros(3))
    assert torch.equal(out["cond"][~which], data["cond"][~which])
    for k in ("meta", "state"):
        assert torch.equal(out[k][which], torch.zeros_like(data[k][which]))
        assert torch.equal(out[k][~which], data[k][~which])
    for k in data:  # everything else as it was (the reasoner's meta-actions too)
        if k not in ("meta", "state", "cond"):
            assert torch.equal(out[k], data[k]), k
    # the input is not changed
    assert torch.equal(data["cond"], torch.ones(6))
    # none chosen: the same batch
    same = without_answer(data, torch.zeros(6, dtype=torch.bool))
    for k in data:
        assert torch.equal(same[k], data[k])


def _swapped(a: MetaAction) -> MetaAction:
    return {
        M.LANE_CHANGE_LEFT: M.LANE_CHANGE_RIGHT,
        M.LANE_CHANGE_RIGHT: M.LANE_CHANGE_LEFT,
        M.TURN_LEFT: M.TURN_RIGHT,
        M.TURN_RIGHT: M.TURN_LEFT,
    }.get(a, a)


def _signs() -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(v).float() for k, v in mirror_signs(FC).items()}


def test_mirrored_swaps_left_and_right_meta_actions_of_the_mirrored_samples() -> None:
    data = _answer_batch(4)
    data["meta"] = torch.stack(
        (
            _one_hot(1, M.LANE_CHANGE_LEFT, M.ACCELERATE)[0],
            _one_hot(1, M.TURN_RIGHT, M.KEEP_LANE)[0],
            _one_hot(1, M.LANE_CHANGE_RIGHT, M.TURN_LEFT, M.STOP)[0],
            _one_hot(1, M.LANE_CHANGE_LEFT)[0],
        )
    )
    data["meta_reasoner"] = data["meta"].flip(0).clone()
    which = torch.tensor([True, True, True, False])
    out = mirrored(data, _signs(), which)
    for k in ("meta", "meta_reasoner"):
        for i in range(4):
            had = {a for j, a in enumerate(ACTIONS) if data[k][i, j] > 0.5}
            got = {a for j, a in enumerate(ACTIONS) if out[k][i, j] > 0.5}
            assert got == ({_swapped(a) for a in had} if which[i] else had), (k, i)
    assert out["meta"][0, ACTIONS.index(M.LANE_CHANGE_RIGHT)] == 1.0
    assert out["meta"][0, ACTIONS.index(M.ACCELERATE)] == 1.0
    assert out["meta"][1, ACTIONS.index(M.TURN_LEFT)] == 1.0
    assert out["meta"][1, ACTIONS.index(M.KEEP_LANE)] == 1.0
    assert out["meta"][3, ACTIONS.index(M.LANE_CHANGE_LEFT)] == 1.0  # not mirrored
    # the planning state and the answer flag are not sided
    assert torch.equal(out["state"], data["state"]) and torch.equal(out["cond"], data["cond"])


def test_mirrored_keeps_every_unsided_meta_action() -> None:
    unsided = [a for a in ACTIONS if _swapped(a) is a]
    assert set(ACTIONS) - set(unsided) == {
        M.LANE_CHANGE_LEFT,
        M.LANE_CHANGE_RIGHT,
        M.TURN_LEFT,
        M.TURN_RIGHT,
    }
    data = _answer_batch(len(ACTIONS))
    data["meta"] = torch.eye(N_A)  # sample i: action i alone
    out = mirrored(data, _signs(), torch.ones(N_A, dtype=torch.bool))
    for i, a in enumerate(ACTIONS):
        assert torch.equal(out["meta"][i], _one_hot(1, _swapped(a))[0]), a


def test_mirroring_twice_is_the_identity() -> None:
    data = _answer_batch(6, seed=3)
    which = torch.tensor([True, False, True, True, False, True])
    twice = mirrored(mirrored(data, _signs(), which), _signs(), which)
    assert set(twice) == set(data)
    for k in data:
        assert torch.equal(twice[k], data[k]), k


# ------------------------------------------------------------------------ train / evaluate


def _conditioned_arrays(n: int = 48, seed: int = 0) -> Arrays:
    """Tiny synthetic arrays with every conditioning key (a fresh copy: the synthetic ones
    are cached read-only)."""
    base = synthetic_arrays()  # (cached) 64 samples
    base = base.subset(np.arange(len(base)) < n)
    rng = np.random.default_rng(seed)
    data = dict(base.data)
    data["meta"] = (rng.random((n, N_A)) > 0.6).astype(np.float32)
    data["state"] = (rng.random((n, N_P)) > 0.7).astype(np.float32)
    data["cond"] = np.ones(n, dtype=np.float32)
    data["meta_reasoner"] = (rng.random((n, N_A)) > 0.6).astype(np.float32)
    return Arrays(data, base.file, base.obstacle_id, base.time_step)


def test_training_a_conditioned_model_and_evaluating_it_with_and_without_answers() -> None:
    arrays = _conditioned_arrays()
    assert set(KEYS) == set(arrays.data)
    val = arrays.subset(np.arange(len(arrays)) < 16)
    cfg = tiny_model_cfg(conditioned=True)
    tc = TrainConfig(epochs=2, batch_size=16, cond_drop=0.5, mirror=0.5)
    model, history = train(arrays, val, cfg, FC, tc, progress=False)
    assert model.model_cfg.conditioned and not model.training
    assert len(history) == 2
    assert all(math.isfinite(r["train_loss"]) for r in history)
    res = history[-1]["val"]
    for how in ("uncond", "reasoner"):
        assert set(res[how]) == {"min_ade", "top1_ade", "l2_top1"}, how
        assert math.isfinite(res[how]["min_ade"]) and math.isfinite(res[how]["top1_ade"])
        assert len(res[how]["l2_top1"]) == len(res["l2_top1"]) == 1  # 1 s of a 1 s horizon
        assert all(math.isfinite(x) for x in res[how]["l2_top1"])
    # evaluate on its own gives the same figures (eval mode, no randomness)
    again = evaluate(model, val)
    for how in ("uncond", "reasoner"):
        for k in ("min_ade", "top1_ade"):
            assert again[how][k] == pytest.approx(res[how][k]), (how, k)
        assert again[how]["l2_top1"] == pytest.approx(res[how]["l2_top1"]), how


def test_evaluate_scores_the_answers_it_is_told_to() -> None:
    arrays = _conditioned_arrays(16)
    model = _model(tiny_model_cfg(conditioned=True))
    res = evaluate(model, arrays)
    # "uncond" is the model with every answer removed
    no_answer = Arrays(
        dict(
            arrays.data,
            meta=np.zeros_like(arrays.data["meta"]),
            state=np.zeros_like(arrays.data["state"]),
            cond=np.zeros_like(arrays.data["cond"]),
        ),
        arrays.file,
        arrays.obstacle_id,
        arrays.time_step,
    )
    plain = evaluate(model, no_answer)
    assert res["uncond"]["min_ade"] == pytest.approx(plain["min_ade"], abs=1e-6)
    assert res["uncond"]["top1_ade"] == pytest.approx(plain["top1_ade"], abs=1e-6)
    # "reasoner": the reasoner's meta-actions in place of the hindsight ones
    swapped = Arrays(
        dict(arrays.data, meta=arrays.data["meta_reasoner"]),
        arrays.file,
        arrays.obstacle_id,
        arrays.time_step,
    )
    by_reasoner = evaluate(model, swapped)
    assert res["reasoner"]["min_ade"] == pytest.approx(by_reasoner["min_ade"], abs=1e-6)
    assert res["reasoner"]["top1_ade"] == pytest.approx(by_reasoner["top1_ade"], abs=1e-6)


def test_an_unconditioned_model_is_evaluated_without_answer_entries() -> None:
    res = evaluate(_model(tiny_model_cfg()), _conditioned_arrays(16))
    assert "uncond" not in res and "reasoner" not in res
    assert math.isfinite(res["min_ade"])


# ------------------------------------------------------------------------ generator, planner

PLANNER_TINY = dict(n_modes=2, d_model=16, n_heads=2, n_layers=1, dropout=0.0)


def _checkpoint(path: Path, conditioned: bool) -> Path:
    cfg = ModelConfig(horizon=40, dt=0.1, conditioned=conditioned, **PLANNER_TINY)  # type: ignore[arg-type]
    return save_checkpoint(path, _model(cfg), {"note": "tiny"})


def _feedback(scene: Scene, *actions: MetaAction, **flags: bool) -> Feedback:
    acts = actions or (M.ACCELERATE, M.KEEP_LANE)
    return Feedback(acts, PlanningState(**flags), None, scene.t + 5.0, "test", "test")


def test_a_conditioned_generator_reads_the_feedback(tmp_path: Path) -> None:
    gen = LearnedGenerator.from_checkpoint(_checkpoint(tmp_path / "c.pt", conditioned=True))
    scene = straight_road_scene()
    none_paths, none_prob = gen.modes(scene, None)
    again, _ = gen.modes(scene)
    np.testing.assert_array_equal(again, none_paths)
    fb_paths, fb_prob = gen.modes(scene, _feedback(scene))
    assert not np.allclose(fb_paths, none_paths, atol=1e-6, rtol=0.0)
    other, _ = gen.modes(scene, _feedback(scene, M.STOP, red_light=True))
    assert not np.allclose(other, fb_paths, atol=1e-6, rtol=0.0)
    for p in (none_prob, fb_prob):
        assert p.sum() == pytest.approx(1.0)
    # propose passes it on
    vp = VehicleParams()
    c_none = gen.propose(scene, 40, 0.1, vp, 2)
    c_fb = gen.propose(scene, 40, 0.1, vp, 2, feedback=_feedback(scene))
    assert not np.allclose(c_none.states, c_fb.states, atol=1e-6, rtol=0.0)


def test_an_unconditioned_generator_ignores_the_feedback(tmp_path: Path) -> None:
    gen = LearnedGenerator.from_checkpoint(_checkpoint(tmp_path / "u.pt", conditioned=False))
    scene = straight_road_scene()
    p0, pr0 = gen.modes(scene, None)
    p1, pr1 = gen.modes(scene, _feedback(scene, M.STOP, red_light=True))
    np.testing.assert_array_equal(p1, p0)
    np.testing.assert_array_equal(pr1, pr0)


def _learned_states(result: PlanResult) -> np.ndarray:
    idx = [i for i, s in enumerate(result.candidates.source) if s.startswith("learned/")]
    assert idx, result.candidates.source
    return np.asarray(result.candidates.states)[idx]


def test_the_planner_passes_its_active_feedback_to_the_generator(tmp_path: Path) -> None:
    ck = _checkpoint(tmp_path / "c.pt", conditioned=True)
    cfg = PlannerConfig(learned=LearnedConfig(checkpoint=str(ck)), slow=SlowConfig(enabled=False))
    scene = straight_road_scene()
    planner = HybridPlanner(cfg)
    try:
        without = _learned_states(planner.plan(scene))
        planner.set_feedback(_feedback(scene))
        with_fb = _learned_states(planner.plan(scene))
        assert with_fb.shape == without.shape
        assert np.all(np.isfinite(with_fb))
        assert not np.allclose(with_fb, without, atol=1e-6, rtol=0.0)
        planner.set_feedback(None)  # cleared: as without
        np.testing.assert_allclose(_learned_states(planner.plan(scene)), without, atol=1e-9)
        # expired feedback (the scene's time is past it) is no answer either
        planner.set_feedback(replace(_feedback(scene), expires_at=scene.t))
        np.testing.assert_allclose(_learned_states(planner.plan(scene)), without, atol=1e-9)
    finally:
        planner.close()


def test_the_planner_with_an_unconditioned_generator_ignores_the_feedback_there(
    tmp_path: Path,
) -> None:
    ck = _checkpoint(tmp_path / "u.pt", conditioned=False)
    gen = LearnedGenerator.from_checkpoint(ck)
    cfg = PlannerConfig(learned=LearnedConfig(checkpoint=str(ck)), slow=SlowConfig(enabled=False))
    scene = straight_road_scene()
    planner = HybridPlanner(cfg)
    try:
        planner.set_feedback(_feedback(scene))
        result = planner.plan(scene)
    finally:
        planner.close()
    idx = [i for i, s in enumerate(result.candidates.source) if s.startswith("learned/")]
    proposed = gen.propose(scene, 40, 0.1, cfg.vehicle, len(idx))
    assert [result.candidates.source[i] for i in idx] == list(proposed.source)


# ------------------------------------------------------------------------ shared data

SMALL_SIND = "CHN_SIND-831_150_T-225"  # about 5 s of samples


def _sind_file() -> Path:
    files = scenario_files("SinD")
    named = [f for f in files if f.name == f"{SMALL_SIND}.cr.xml"]
    pick = (named or files)[:1]
    return require(pick[0] if pick else None)


def test_a_bad_answer_is_an_option_error_before_the_file_is_read(tmp_path: Path) -> None:
    with pytest.raises(ol.OpenLoopOptionError, match="answer must be one of"):
        ol.evaluate_file(tmp_path / "missing.cr.xml", answer="bogus")
    assert ol.ANSWERS == ("none", "reasoner", "hindsight")


def test_evaluate_file_with_a_bad_answer_raises() -> None:
    with pytest.raises(ol.OpenLoopOptionError, match="bogus"):
        ol.evaluate_file(_sind_file(), max_samples_per_file=1, answer="bogus")


def test_evaluate_file_without_an_answer_has_none_in_the_rows() -> None:
    rows = ol.evaluate_file(_sind_file(), max_samples_per_file=3, answer="none")
    assert rows
    assert all(r["answer"] is None for r in rows)


@pytest.mark.parametrize("answer", ["reasoner", "hindsight"])
def test_evaluate_file_with_an_answer_records_its_meta_actions(answer: str) -> None:
    path = _sind_file()
    rows = ol.evaluate_file(path, max_samples_per_file=3, answer=answer)
    assert rows
    values = {a.value for a in MetaAction}
    for r in rows:
        assert r["answer"] is None or (
            isinstance(r["answer"], list) and r["answer"] and set(r["answer"]) <= values
        ), r["answer"]
    assert any(r["answer"] is not None for r in rows)
    if answer == "hindsight":  # the meta-actions of each sample's recorded future
        rec_file = ol.RecordedFile(path, max(ol.HORIZONS_S))
        by_key = {(s.obstacle_id, s.time_step): s for s in rec_file.samples(2.0, 3)}
        for r in rows:
            if r["answer"] is None:
                continue
            rec = rec_file.build(by_key[(r["obstacle_id"], r["time_step"])], VehicleParams())
            assert rec is not None
            assert r["answer"] == [a.value for a in hindsight_actions(rec.scene, rec.truth)]


def test_sample_feedback_of_each_answer() -> None:
    rec_file = ol.RecordedFile(_sind_file(), 3.0)
    built = [rec_file.build(s, VehicleParams()) for s in rec_file.samples(2.0, 4)]
    recs = [r for r in built if r is not None]
    assert recs
    seen = 0
    for rec in recs:
        assert ol.sample_feedback(rec, "none", 5.0) is None
        reasoner = ol.sample_feedback(rec, "reasoner", 5.0)
        hind = ol.sample_feedback(rec, "hindsight", 5.0)
        assert (reasoner is None) == (hind is None)  # the reasoner's checks decide both
        if hind is None or reasoner is None:
            continue
        seen += 1
        assert hind.source == "hindsight" and hind.v_target is None
        assert hind.meta_actions == hindsight_actions(rec.scene, rec.truth)
        assert hind.planning_state == reasoner.planning_state
        assert hind.expires_at == pytest.approx(rec.scene.t + 5.0)
        assert hind.active(rec.scene.t)
        assert reasoner.source != "hindsight"
    assert seen


@pytest.fixture
def sind_folder(tmp_path: Path) -> Path:
    """A folder with a symlink to one small SinD file (never a copy)."""
    src = _sind_file()
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / src.name).symlink_to(src)
    return folder


def test_run_openloop_with_a_bad_answer_raises(sind_folder: Path) -> None:
    with pytest.raises(ol.OpenLoopOptionError, match="answer must be one of"):
        ol.run_openloop(sind_folder, answer="bogus", max_samples_per_file=1, progress=False)


def test_cli_openloop_rejects_an_unknown_answer(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["openloop", str(tmp_path), "--answer", "bogus"])
    assert exc.value.code == 2
    assert "invalid choice: 'bogus'" in capsys.readouterr().err


def test_cli_openloop_with_hindsight_answers(
    sind_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = sind_folder
    j = tmp_path / "out.json"
    argv = ["openloop", str(folder), "--answer", "hindsight", "--max-samples-per-file", "2"]
    assert main([*argv, "--json", str(j)]) == 0
    assert "| all |" in capsys.readouterr().out
    result = json.loads(j.read_text())
    assert result["answer"] == "hindsight"
    assert result["errors"] == []
    assert 0 < len(result["rows"]) <= 2
    values = {a.value for a in MetaAction}
    for r in result["rows"]:
        assert r["answer"] is None or set(r["answer"]) <= values


def test_build_arrays_fills_the_conditioning_labels() -> None:
    arrays = build_arrays([_sind_file()], FC, 40, 0.1, max_samples_per_file=3, progress=False)
    n = len(arrays)
    assert 0 < n <= 3
    assert set(KEYS) <= set(arrays.data)
    assert arrays.data["meta"].shape == (n, N_A)
    assert arrays.data["meta_reasoner"].shape == (n, N_A)
    assert arrays.data["state"].shape == (n, N_P)
    assert arrays.data["cond"].shape == (n,)
    np.testing.assert_array_equal(arrays.data["cond"], np.ones(n, dtype=np.float32))
    for k in ("meta", "meta_reasoner", "state"):
        assert arrays.data[k].dtype == np.float32
        assert set(np.unique(arrays.data[k]).tolist()) <= {0.0, 1.0}, k
    # every recorded future shows at least one meta-action (KEEP_LANE, a turn or a change)
    assert (arrays.data["meta"].sum(axis=1) >= 1).all()
