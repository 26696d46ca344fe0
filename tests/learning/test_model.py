"""The learned fast pathway's network (``learning.model``): shapes, the constant-velocity
start, masking of padded tokens, the winner-takes-all loss and the configuration."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learning.features import FeatureConfig, encode_scene
from learning.model import ModelConfig, TrajectoryGenerator, wta_loss
from tests.learning.synthetic import rich_scene, tiny_model_cfg
from tests.scenes import straight_road_scene

FC = FeatureConfig()


def _batch(*scenes, cfg: FeatureConfig = FC) -> dict[str, torch.Tensor]:
    encs = [encode_scene(s, cfg) for s in scenes]
    return {k: torch.from_numpy(np.stack([e[k] for e in encs])) for k in encs[0]}


def _model(cfg: ModelConfig, seed: int = 0) -> TrajectoryGenerator:
    torch.manual_seed(seed)
    return TrajectoryGenerator(cfg, FC).eval()


def test_output_shapes() -> None:
    cfg = tiny_model_cfg(n_modes=3, horizon=7)
    model = _model(cfg)
    batch = _batch(straight_road_scene(v=5.0), rich_scene(), straight_road_scene(v=0.0))
    with torch.no_grad():
        paths, logits = model(batch)
    assert paths.shape == (3, 3, 7, 2)
    assert logits.shape == (3, 3)
    assert paths.dtype == torch.float32 and torch.isfinite(paths).all()
    assert torch.isfinite(logits).all()
    torch.testing.assert_close(model.times, torch.arange(1, 8, dtype=torch.float32) * 0.1)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_untrained_model_is_near_constant_velocity(seed: int) -> None:
    cfg = ModelConfig()  # the planner's: 40 steps of 0.1 s
    model = _model(cfg, seed)
    v = 10.0
    scene = straight_road_scene(v=v, agents=[[25.0, 0.0, 0.0, 8.0], [-10.0, 3.5, 0.0, 12.0]])
    with torch.no_grad():
        paths, _ = model(_batch(scene, rich_scene()))
    t = model.times.double()
    cv = torch.stack((v * t, torch.zeros_like(t)), dim=-1)
    err = torch.linalg.norm(paths[0].double() - cv, dim=-1)  # (M, T)
    assert err.shape == (cfg.n_modes, 40)
    assert float(err[:, -1].max()) < 0.5  # at 4 s
    assert float(err.max()) < 0.5
    # the second scene (12 m/s, turned): constant velocity along its own heading
    cv2 = torch.stack((12.0 * t, torch.zeros_like(t)), dim=-1)
    assert float(torch.linalg.norm(paths[1].double() - cv2, dim=-1).max()) < 0.5


@pytest.mark.parametrize("grad", [False, True])
def test_padded_tokens_do_not_change_the_output(grad: bool) -> None:
    model = _model(tiny_model_cfg(n_modes=3, dropout=0.0))
    model.train(grad)  # both modes (dropout 0): the fast inference path and the training one
    batch = _batch(rich_scene(), straight_road_scene(v=8.0, agents=[[20.0, 0.0, 0.0, 5.0]]))
    am, mm = ~batch["agents_mask"], ~batch["map_mask"]
    assert am.any() and mm.any()  # padding to fill
    rng = np.random.default_rng(0)
    noisy = {k: v.clone() for k, v in batch.items()}
    noisy["agents"][am] = torch.from_numpy(
        rng.normal(0.0, 5.0, (int(am.sum()), FC.agent_dim)).astype(np.float32)
    )
    noisy["map"][mm] = torch.from_numpy(
        rng.normal(0.0, 5.0, (int(mm.sum()), FC.map_dim)).astype(np.float32)
    )
    with torch.set_grad_enabled(grad):
        p1, l1 = model(batch)
        p2, l2 = model(noisy)
    torch.testing.assert_close(p2, p1, atol=1e-5, rtol=0.0)
    torch.testing.assert_close(l2, l1, atol=1e-5, rtol=0.0)
    # while a real token does change it (the test would pass on a model that ignores agents)
    changed = {k: v.clone() for k, v in batch.items()}
    changed["agents"][0, 0, 0] += 1.0
    with torch.no_grad():
        p3, _ = model(changed)
    assert float((p3[0] - p1[0].detach()).abs().max()) > 1e-6


def test_wta_loss_regresses_the_nearest_mode_only() -> None:
    t_n = 5
    target = torch.zeros(2, t_n, 2)
    target[1, :, 0] = torch.arange(1, t_n + 1, dtype=torch.float32)
    paths = torch.zeros(2, 3, t_n, 2)
    # sample 0: modes 1.0, 0.2 and 3.0 m beside the target -> mode 1 wins
    paths[0, 0, :, 1], paths[0, 1, :, 1], paths[0, 2, :, 1] = 1.0, 0.2, 3.0
    # sample 1: mode 2 is the target shifted by 0.1 m; the others far off
    paths[1, 0] = target[1] + 5.0
    paths[1, 1] = -target[1]
    paths[1, 2] = target[1] + torch.tensor([0.0, 0.1])
    paths.requires_grad_(True)
    logits = torch.tensor([[0.3, -0.2, 0.1], [1.0, 0.0, -1.0]], requires_grad=True)
    loss, parts = wta_loss(paths, logits, target, cls_weight=0.5)
    best = torch.tensor([1, 2])
    reg = torch.nn.functional.smooth_l1_loss(paths[torch.arange(2), best], target)
    cls = torch.nn.functional.cross_entropy(logits, best)
    torch.testing.assert_close(loss, reg + 0.5 * cls)
    assert parts["min_ade"] == pytest.approx((0.2 + 0.1) / 2, abs=1e-6)
    assert parts["min_fde"] == pytest.approx((0.2 + 0.1) / 2, abs=1e-6)
    assert parts["reg"] == pytest.approx(float(reg.detach()), abs=1e-6)
    assert parts["cls"] == pytest.approx(float(cls.detach()), abs=1e-6)
    loss.backward()
    g = paths.grad
    assert g is not None
    assert float(g[0, 1].abs().sum()) > 0 and float(g[1, 2].abs().sum()) > 0
    for b, m in [(0, 0), (0, 2), (1, 0), (1, 1)]:
        assert float(g[b, m].abs().sum()) == 0.0, (b, m)
    assert logits.grad is not None and float(logits.grad.abs().sum()) > 0


def test_wta_loss_is_zero_regression_for_an_exact_mode() -> None:
    target = torch.randn(3, 4, 2)
    paths = torch.stack((target + 1.0, target), dim=1)
    loss, parts = wta_loss(paths, torch.tensor([[0.0, 10.0]] * 3), target)
    assert parts["reg"] == 0.0 and parts["min_ade"] == 0.0
    assert float(loss) < 1e-3  # and the confident right logit: tiny cross-entropy


@pytest.mark.parametrize(
    "kw",
    [
        {"d_model": 10, "n_heads": 4},
        {"d_model": 16, "n_heads": 3},
        {"horizon": 0},
        {"n_modes": 0},
        {"n_layers": 0},
        {"horizon": 4.0},
        {"dt": 0.0},
        {"dt": float("nan")},
        {"dropout": 1.0},
        {"dropout": -0.1},
    ],
)
def test_model_config_rejects_bad_values(kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        ModelConfig(**kw)  # type: ignore[arg-type]


def test_model_config_to_dict_round_trips() -> None:
    cfg = tiny_model_cfg()
    assert ModelConfig(**cfg.to_dict()) == cfg
