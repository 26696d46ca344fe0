"""The learned reward head and its data: hindsight rewards, features, the Laplace loss,
training, evaluation, checkpoints."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from hybrid_planner.config import PlannerConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.reward import RewardConfig, combine, laplace_nll
from learning.dataset import DatasetError
from learning.features import FeatureConfig, encode_scene
from learning.reward_data import (
    CANDIDATE_KEYS,
    MAX_CANDIDATES,
    SCENE_KEYS,
    RewardArrays,
    build_reward_arrays,
    hindsight_inputs,
    rear_contacts,
    recorded_boxes,
    rewards_in_hindsight,
    to_ego_frame,
)
from learning.reward_head import (
    HeadTrainConfig,
    RewardHead,
    RewardHeadConfig,
    candidate_features,
    choice_scores,
    constant_scale,
    corrected_scores,
    evaluate_head,
    laplace_nll_loss,
    load_head,
    log_cost,
    save_head,
    to_batch,
    train_head,
)
from learning.train import CheckpointError
from tests.hybrid_planner.data_paths import require, scenario_files
from tests.learning.synthetic import rich_scene

TINY = RewardHeadConfig(horizon=10, dt=0.1, sample_every=5, d_model=16, n_heads=2, dropout=0.0)


# ---------------------------------------------------------------- hindsight rewards


def test_recorded_boxes_interpolates_at_the_planner_steps() -> None:
    # one agent driving +x at 5 m/s recorded every 0.5 s, its yaw crossing +-pi
    rows = 5
    others = np.zeros((rows, 1, 5))
    others[:, 0, 0] = 2.5 * np.arange(rows)
    others[:, 0, 2] = [3.0, 3.1, -3.1, -3.0, -2.9]
    others[:, 0, 3:] = (4.0, 2.0)
    valid = np.ones((rows, 1), dtype=bool)
    boxes, ok = recorded_boxes(others, valid, 0.5, horizon=20, dt=0.1)
    assert boxes.shape == (21, 1, 5) and ok.all()
    np.testing.assert_allclose(boxes[:, 0, 0], 0.5 * np.arange(21), atol=1e-12)
    # between 3.1 and -3.1 the yaw goes the short way round (through pi)
    mid = boxes[7, 0, 2]  # t = 0.7 s: 40 % from 3.1 to -3.1 + 2 pi
    assert math.isclose(mid, 3.1 + 0.4 * (2 * math.pi - 6.2), abs_tol=1e-12)
    np.testing.assert_array_equal(boxes[:, 0, 3:], np.tile([4.0, 2.0], (21, 1)))


def test_recorded_boxes_validity_and_short_recordings() -> None:
    others = np.zeros((3, 1, 5))
    others[..., 3:] = 1.0
    valid = np.array([[True], [False], [True]])
    boxes, ok = recorded_boxes(others, valid, 0.2, horizon=4, dt=0.1)
    # t = 0, 0.1 (rows 0-1: row 1 missing), 0.2 (row 1), 0.3 (rows 1-2), 0.4 (row 2)
    np.testing.assert_array_equal(ok[:, 0], [True, False, False, False, True])
    assert np.isnan(boxes[1, 0, 0]) and np.isfinite(boxes[4, 0, 0])
    with pytest.raises(ValueError, match="recording covers"):
        recorded_boxes(others, valid, 0.2, horizon=5, dt=0.1)


def _plan(scene):  # type: ignore[no-untyped-def]
    planner = HybridPlanner(PlannerConfig())
    try:
        return planner.plan(scene), planner.last_reward_inputs
    finally:
        planner.close()


def test_hindsight_equals_prediction_when_the_agents_did_what_was_predicted() -> None:
    scene = rich_scene()
    result, inputs = _plan(scene)
    assert inputs is not None
    same = hindsight_inputs(inputs, inputs.agent_boxes, inputs.agent_valid, inputs.agent_vulnerable)
    f_pred, f_true, terms, terms_true = rewards_in_hindsight(
        result.candidates.states, inputs, same, RewardConfig()
    )
    np.testing.assert_array_equal(f_pred, f_true)
    np.testing.assert_array_equal(terms, terms_true)
    # and f_pred is the reward the planner ranked by (its reward terms in score_terms)
    n_reward = 12
    planner_f = combine(result.score_terms[:, -n_reward:], RewardConfig())
    np.testing.assert_allclose(f_pred, planner_f, rtol=1e-12)


def test_an_agent_recorded_on_the_plan_lowers_the_hindsight_reward() -> None:
    scene = rich_scene()
    result, inputs = _plan(scene)
    assert inputs is not None
    k = result.chosen
    states = result.candidates.states
    # one more "agent" sitting on the chosen plan's position at every step
    boxes = np.concatenate((inputs.agent_boxes, np.zeros((states.shape[1], 1, 5))), axis=1)
    boxes[:, -1, :3] = states[k, :, :3]
    boxes[:, -1, 3:] = (4.0, 1.8)
    valid = np.concatenate((inputs.agent_valid, np.ones((states.shape[1], 1), bool)), axis=1)
    vulnerable = np.append(inputs.agent_vulnerable, False)
    hit = hindsight_inputs(inputs, boxes, valid, vulnerable)
    f_pred, f_true, _, terms_true = rewards_in_hindsight(states, inputs, hit, RewardConfig())
    assert f_true[k] < f_pred[k] - 100.0
    assert terms_true[k, 0] >= 1.0  # contact: the raw collision term is 1 or more


def test_rear_contacts_tell_who_was_behind() -> None:
    # the ego drives +x at 5 m/s for 1 s; candidate 0 stops, candidate 1 keeps going
    t = np.arange(11) * 0.1
    states = np.zeros((3, 11, 4))
    states[1, :, 0] = 5.0 * t
    states[2, :, 0] = 5.0 * t
    states[2, :, 1] = 20.0  # far from everything
    # a follower closing from 6 m behind at 10 m/s, a parked car 8 m ahead
    boxes = np.zeros((11, 2, 5))
    boxes[:, 0, 0] = -6.0 + 10.0 * t
    boxes[:, 1, 0] = 8.0
    boxes[..., 3:] = (4.0, 1.8)
    valid = np.ones((11, 2), dtype=bool)
    got = rear_contacts(states, 4.0, 1.8, boxes, valid)
    # candidate 0 (stopped) is hit from behind first; candidate 1 meets the follower too
    # (it closes at 5 m/s) before reaching the parked car; candidate 2 touches nothing
    np.testing.assert_array_equal(got, [True, True, False])
    boxes[:, 0, 0] = -50.0  # no follower: candidate 1 runs into the parked car ahead
    got = rear_contacts(states, 4.0, 1.8, boxes, valid)
    np.testing.assert_array_equal(got, [False, False, False])
    assert not rear_contacts(states, 4.0, 1.8, boxes[:, :0], valid[:, :0]).any()


def test_to_ego_frame() -> None:
    origin = np.array([3.0, -2.0, 0.5 * math.pi, 7.0])
    states = np.array([[3.0, 0.0, 0.5 * math.pi + 0.1, 4.0], [4.0, -2.0, -math.pi, 1.0]])
    local = to_ego_frame(states, origin)
    np.testing.assert_allclose(local[0], [2.0, 0.0, 0.1, 4.0], atol=1e-12)
    np.testing.assert_allclose(local[1], [0.0, -1.0, 0.5 * math.pi, 1.0], atol=1e-12)


# ---------------------------------------------------------------- features, model, loss


def test_candidate_features_shape_and_content() -> None:
    states = np.zeros((2, 3, 11, 4))
    states[..., 0] = np.arange(11)
    states[..., 3] = 10.0
    terms = np.full((2, 3, 2), math.e - 1.0)
    f = np.full((2, 3), -(math.e - 1.0))
    x = candidate_features(states, terms, f, TINY)
    assert x.shape == (2, 3, TINY.candidate_dim) == (2, 3, 13) and x.dtype == np.float32
    # steps 5 and 10: x / 10, y, cos, sin, v / 10; then the log-cost and log(1 + terms)
    np.testing.assert_allclose(x[0, 0], [0.5, 0, 1, 0, 1, 1.0, 0, 1, 0, 1, 1, 1, 1], rtol=1e-6)
    with pytest.raises(ValueError, match="candidate states"):
        candidate_features(states[..., :10, :], terms, f, TINY)


def test_log_cost_numpy_and_torch_agree() -> None:
    f = np.array([0.0, -1.0, -1e8, 0.5])  # a positive F (no cost) counts as 0
    y = log_cost(f)
    np.testing.assert_allclose(y, [0.0, math.log(2.0), math.log1p(1e8), 0.0])
    np.testing.assert_allclose(log_cost(torch.tensor(f)).numpy(), y)


def test_laplace_loss_is_the_laplace_nll() -> None:
    resid = torch.tensor([[0.3, -2.0, 5.0]])
    log_b = torch.tensor([[0.0, math.log(0.5), math.log(3.0)]])
    mask = torch.tensor([[True, True, False]])
    ref = laplace_nll(np.array([0.3, -2.0]), np.array([1.0, 0.5])).mean()
    assert math.isclose(float(laplace_nll_loss(resid, log_b, mask)), ref, rel_tol=1e-6)


def test_untrained_head_starts_near_no_correction() -> None:
    torch.manual_seed(0)
    head = RewardHead(TINY, FeatureConfig()).eval()
    enc = encode_scene(rich_scene(), FeatureConfig())
    batch = {k: torch.from_numpy(v)[None] for k, v in enc.items()}
    batch["cand"] = torch.zeros(1, 4, TINY.candidate_dim)
    delta, log_b = head(batch)
    assert delta.shape == log_b.shape == (1, 4)
    assert float(delta.abs().max()) < 0.05 and float(log_b.abs().max()) < 0.05


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="sample_every"):
        RewardHeadConfig(horizon=4, sample_every=5)
    with pytest.raises(ValueError, match="multiple of n_heads"):
        RewardHeadConfig(d_model=10, n_heads=4)
    with pytest.raises(ValueError, match="batch_size"):
        HeadTrainConfig(batch_size=0)


# ---------------------------------------------------------------- synthetic arrays


def synthetic_reward_arrays(n: int, seed: int = 0, k: int = 4) -> RewardArrays:
    """``n`` samples of the rich scene with ``k`` straight candidates at random lateral
    offsets; the hindsight log-cost exceeds the predicted one by 2 for candidates left of the
    ego (y > 0) and by 0 for the others, with Laplace noise of scale 0.1."""
    rng = np.random.default_rng(seed)
    enc = encode_scene(rich_scene(), FeatureConfig())
    t_n = TINY.horizon
    data = {key: np.stack([enc[key]] * n) for key in SCENE_KEYS}
    states = np.zeros((n, k, t_n + 1, 4))
    off = rng.uniform(-3.0, 3.0, (n, k))
    states[..., 0] = np.linspace(0.0, 10.0, t_n + 1)
    states[..., 1] = off[..., None]
    states[..., 3] = 10.0
    y_pred = rng.uniform(0.0, 3.0, (n, k))
    y_true = y_pred + np.where(off > 0.0, 2.0, 0.0) + rng.laplace(0.0, 0.1, (n, k))
    y_true = np.maximum(y_true, 0.0)
    f_pred, f_true = -np.expm1(y_pred), -np.expm1(y_true)
    mask = np.ones((n, k), dtype=bool)
    mask[:, -1] = rng.random(n) < 0.5
    data.update(
        {
            "cand_states": states.astype(np.float32),
            "cand_mask": mask,
            "agent_terms": np.zeros((n, k, 2), np.float32),
            "agent_terms_true": np.where(off > 2.5, 1.0, 0.0)[..., None].repeat(2, -1),
            "contact_rear": off > 2.8,
            "f_pred": f_pred.astype(np.float32),
            "f_true": f_true.astype(np.float32),
            "b_rule": np.full((n, k), 0.5, np.float32),
            "rank_score": np.where(mask, f_pred, -np.inf).astype(np.float32),
        }
    )
    return RewardArrays(
        data,
        np.array(["synthetic"] * n),
        np.arange(n, dtype=np.int64),
        np.zeros(n, dtype=np.int64),
        np.zeros(n, dtype=np.int64),
    )


def test_training_learns_the_residual_and_its_scale() -> None:
    tr, va = synthetic_reward_arrays(96, seed=1), synthetic_reward_arrays(48, seed=2)
    cfg = HeadTrainConfig(epochs=40, batch_size=16, lr=5e-3, mirror=0.0, threads=1)
    model, hist = train_head(tr, va, TINY, FeatureConfig(), cfg, progress=False)
    ev = hist[-1]["val"]
    assert ev is not None and ev["candidates"] == int(va.data["cand_mask"].sum())
    # the learned Laplace explains the residuals far better than either baseline
    assert ev["learned"]["nll"] < ev["constant"]["nll"] - 0.8
    assert ev["learned"]["nll"] < ev["rule"]["nll"] - 0.8
    assert ev["learned"]["mae"] < 0.4 < ev["constant"]["mae"]
    # its 90 % interval covers most residuals
    assert ev["learned"]["coverage"]["0.9"] > 0.75
    assert hist[-1]["train_nll"] < hist[0]["train_nll"]


def test_training_is_deterministic() -> None:
    tr = synthetic_reward_arrays(32)
    cfg = HeadTrainConfig(epochs=2, batch_size=8, threads=1)
    a, _ = train_head(tr, None, TINY, FeatureConfig(), cfg, progress=False)
    b, _ = train_head(tr, None, TINY, FeatureConfig(), cfg, progress=False)
    for (name, p), q in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.equal(p, q), name


def test_training_refuses_bad_arrays() -> None:
    arrays = synthetic_reward_arrays(4)
    with pytest.raises(ValueError, match="no training samples"):
        train_head(arrays.subset(np.zeros(4, bool)), None, TINY, FeatureConfig(), progress=False)
    with pytest.raises(ValueError, match="horizon"):
        train_head(arrays, None, replace(TINY, horizon=20), FeatureConfig(), progress=False)


def test_choice_and_corrected_scores() -> None:
    arrays = synthetic_reward_arrays(3, k=2)
    d = arrays.data
    d["cand_mask"][:] = True
    d["f_pred"][:] = [[-1.0, -2.0]] * 3
    d["rank_score"][:] = [[-1.5, -2.5]] * 3  # mission cost 0.5 for both
    d["f_true"][:] = [[-50.0, -2.0]] * 3  # the first is much worse in hindsight
    d["agent_terms_true"][:] = 0.0
    d["agent_terms_true"][:, 0, 0] = 1.0  # and touches an agent
    delta = np.zeros((3, 2))
    np.testing.assert_allclose(
        corrected_scores(d["rank_score"], d["f_pred"], delta), d["rank_score"], rtol=1e-6
    )
    delta[:, 0] = math.log(51.0) - math.log(2.0)  # the head expects the first's hindsight
    out = choice_scores(arrays, delta)
    assert out["planner"]["collisions"] == 3 and out["corrected"]["collisions"] == 0
    assert out["hindsight_best"]["collisions"] == 0 and out["changed"] == 3
    assert math.isclose(out["corrected"]["median_log_cost"], math.log(3.0), rel_tol=1e-6)


# ---------------------------------------------------------------- arrays and checkpoints


def test_arrays_round_trip(tmp_path) -> None:  # type: ignore[no-untyped-def]
    arrays = synthetic_reward_arrays(5)
    path = arrays.save(tmp_path / "r")
    back = RewardArrays.load(path)
    for key in (*SCENE_KEYS, *CANDIDATE_KEYS):
        np.testing.assert_array_equal(back.data[key], arrays.data[key])
    np.testing.assert_array_equal(back.chosen, arrays.chosen)
    np.savez(tmp_path / "bad.npz", ego=np.zeros(3))
    with pytest.raises(DatasetError, match="missing arrays"):
        RewardArrays.load(tmp_path / "bad.npz")
    with pytest.raises(DatasetError, match="no such file"):
        RewardArrays.load(tmp_path / "none.npz")


def test_checkpoint_round_trip_and_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    tr = synthetic_reward_arrays(16)
    model, _ = train_head(
        tr, None, TINY, FeatureConfig(), HeadTrainConfig(epochs=1, threads=1), progress=False
    )
    b0 = constant_scale(tr)
    path = save_head(tmp_path / "head.pt", model, b0, {"note": "test"})
    back, meta = load_head(path)
    assert meta["note"] == "test" and meta["constant_b"] == b0 and back.cfg == TINY
    batch = to_batch(tr, TINY)
    with torch.no_grad():
        for x, y in zip(model(batch), back(batch), strict=True):
            assert torch.equal(x, y)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_head(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_head(tmp_path / "junk.pt")
    torch.save({"format": "hybrid-planner/trajectory-generator", "version": 1}, tmp_path / "g.pt")
    with pytest.raises(CheckpointError, match="not a hybrid-planner/reward-head"):
        load_head(tmp_path / "g.pt")
    ck = torch.load(path, weights_only=True)
    ck["head"]["d_model"] = 32
    torch.save(ck, tmp_path / "wrong.pt")
    with pytest.raises(CheckpointError, match="do not fit"):
        load_head(tmp_path / "wrong.pt")


def test_evaluate_head_on_an_untrained_head() -> None:
    arrays = synthetic_reward_arrays(8)
    torch.manual_seed(0)
    ev = evaluate_head(RewardHead(TINY, FeatureConfig()), arrays, constant_scale(arrays))
    assert set(ev) >= {"learned", "rule", "constant", "choice", "samples", "candidates"}
    # an untrained head corrects nothing: the corrected ranking mostly keeps the planner's
    assert ev["learned"]["mae"] == pytest.approx(ev["constant"]["mae"], abs=0.05)


# ---------------------------------------------------------------- real recordings


def test_build_reward_arrays_on_a_recording() -> None:
    files = scenario_files("highD")
    src = require(files[0] if files else None)
    arrays = build_reward_arrays([src], FeatureConfig(), max_samples_per_file=3, progress=False)
    n = len(arrays)
    assert 1 <= n <= 3
    d = arrays.data
    assert d["cand_states"].shape == (n, MAX_CANDIDATES, 41, 4)
    m = d["cand_mask"]
    assert m.any(axis=1).all()
    assert np.isfinite(d["f_pred"][m]).all() and np.isfinite(d["f_true"][m]).all()
    # each sample's chosen candidate is usable and has the best ranking score
    rows = np.arange(n)
    assert m[rows, arrays.chosen].all()
    np.testing.assert_array_equal(arrays.chosen, np.argmax(d["rank_score"], axis=1))
    # candidates start at the ego (the ego frame's origin)
    np.testing.assert_allclose(d["cand_states"][rows, arrays.chosen, 0, :3], 0.0, atol=1e-5)
    with pytest.raises(DatasetError, match="no scenario files"):
        build_reward_arrays([], FeatureConfig())
