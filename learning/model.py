"""The learned fast pathway's network: a scene encoder over ego / agent / map tokens and a
multi-modal trajectory decoder.

``TrajectoryGenerator(model_cfg, feature_cfg)`` maps a batch of encoded scenes
(:func:`learning.features.encode_scene`, stacked) to ``n_modes`` future centre paths in the
ego frame, ``(B, n_modes, T, 2)`` [m] at ``t = dt, .., T dt``, and their logits ``(B,
n_modes)``:

* each token type has its own two-layer MLP into ``d_model``, plus a learned type embedding;
* a pre-norm transformer encoder (``n_layers`` layers, ``n_heads`` heads) attends over all
  tokens, padded ones masked out;
* with ``conditioned``, the slow pathway's answer (``meta`` multi-hot over the meta-actions,
  ``state`` the planning-state vector, ``cond`` whether there is an answer;
  :mod:`learning.labels`) enters as in the paper: the ego token queries learned meta-action
  embeddings (one per meta-action in the answer), a planning-state embedding and a learned
  "no answer" token (always there) by multi-head attention, the result is added to it, and
  the mode queries start from it;
* ``n_modes`` learned mode queries attend to the encoded tokens (one multi-head
  cross-attention layer and an MLP), and each query's output is decoded into T offsets from
  the **constant-velocity** path (straight on at the current speed) and a logit.

Predicting offsets from constant velocity (the decoder's last layer starts near zero) makes an
untrained model a constant-velocity extrapolator rather than noise, which matters with the few
hours of recorded traffic we have.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import Tensor, nn

from learning.features import SPEED_SCALE, FeatureConfig


@dataclass(frozen=True, slots=True)
class ModelConfig:
    """Network size and output (stored in every checkpoint)."""

    horizon: int = 40  # T: output steps
    dt: float = 0.1  # [s] output step
    n_modes: int = 6  # trajectories per scene
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 2
    dropout: float = 0.1
    # conditioned on a slow-pathway answer (learning.labels: meta-actions, planning state)
    conditioned: bool = False

    def __post_init__(self) -> None:
        check_network("model", self, ("horizon", "n_modes", "d_model", "n_heads", "n_layers"))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_positive_ints(prefix: str, obj: Any, names: tuple[str, ...]) -> None:
    """ValueError ``<prefix>.<name>: a positive int`` for each of ``names`` that is not."""
    for name in names:
        v = getattr(obj, name)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{prefix}.{name}: a positive int, got {v!r}")


def check_network(prefix: str, obj: Any, ints: tuple[str, ...]) -> None:
    """The checks of a network configuration (``ModelConfig``, the reward head's): the
    positive ints ``ints``, ``d_model`` a multiple of ``n_heads``, ``dt`` finite and > 0,
    ``dropout`` in [0, 1)."""
    check_positive_ints(prefix, obj, ints)
    if obj.d_model % obj.n_heads:
        raise ValueError(
            f"{prefix}.d_model ({obj.d_model}) must be a multiple of n_heads ({obj.n_heads})"
        )
    if not (math.isfinite(obj.dt) and obj.dt > 0):
        raise ValueError(f"{prefix}.dt: finite and > 0, got {obj.dt!r}")
    if not 0.0 <= obj.dropout < 1.0:
        raise ValueError(f"{prefix}.dropout: in [0, 1), got {obj.dropout!r}")


def _mlp(d_in: int, d: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d), nn.ReLU(), nn.Linear(d, d))


class SceneEncoder(nn.Module):
    """Base of the networks that encode a scene (the generator, the reward head
    :class:`learning.reward_head.RewardHead`): :meth:`init_scene_encoder` makes the layers,
    :meth:`encode_tokens` runs them."""

    ego_enc: nn.Sequential
    agent_enc: nn.Sequential
    map_enc: nn.Sequential
    type_emb: nn.Parameter
    encoder: nn.TransformerEncoder
    norm: nn.LayerNorm

    def init_scene_encoder(
        self, feature_cfg: FeatureConfig, d: int, n_heads: int, n_layers: int, dropout: float
    ) -> None:
        """One two-layer MLP per token type into ``d``, a learned type embedding, a pre-norm
        transformer encoder."""
        self.ego_enc = _mlp(feature_cfg.ego_dim, d)
        self.agent_enc = _mlp(feature_cfg.agent_dim, d)
        self.map_enc = _mlp(feature_cfg.map_dim, d)
        self.type_emb = nn.Parameter(torch.zeros(3, d))
        layer = nn.TransformerEncoderLayer(
            d, n_heads, dim_feedforward=2 * d, dropout=dropout, batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)

    def encode_tokens(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The encoded tokens ``(B, 1 + Na + Nm, d)`` (the ego's first) of a batch of scenes
        and the padding mask ``(B, 1 + Na + Nm)`` (True: no token)."""
        ego = batch["ego"]
        b = ego.shape[0]
        tok = torch.cat(
            (
                self.ego_enc(ego)[:, None] + self.type_emb[0],
                self.agent_enc(batch["agents"]) + self.type_emb[1],
                self.map_enc(batch["map"]) + self.type_emb[2],
            ),
            dim=1,
        )
        pad = torch.cat(
            (
                torch.zeros(b, 1, dtype=torch.bool, device=ego.device),
                ~batch["agents_mask"].bool(),
                ~batch["map_mask"].bool(),
            ),
            dim=1,
        )
        return self.norm(self.encoder(tok, src_key_padding_mask=pad)), pad


class TrajectoryGenerator(SceneEncoder):
    """See the module docstring."""

    times: Tensor  # (T,) [s] the output steps' times (a buffer)

    def __init__(self, model_cfg: ModelConfig, feature_cfg: FeatureConfig) -> None:
        super().__init__()
        self.model_cfg = model_cfg
        self.feature_cfg = feature_cfg
        d = model_cfg.d_model
        self.init_scene_encoder(
            feature_cfg, d, model_cfg.n_heads, model_cfg.n_layers, model_cfg.dropout
        )
        self.mode_query = nn.Parameter(torch.randn(model_cfg.n_modes, d) * 0.1)
        self.cross = nn.MultiheadAttention(d, model_cfg.n_heads, batch_first=True)
        self.head = nn.Sequential(nn.Linear(2 * d, 2 * d), nn.ReLU())
        self.traj_out = nn.Linear(2 * d, 2 * model_cfg.horizon)
        self.logit_out = nn.Linear(2 * d, 1)
        with torch.no_grad():  # start as constant velocity (module docstring)
            self.traj_out.weight.mul_(0.01)
            self.traj_out.bias.zero_()
        if model_cfg.conditioned:
            from learning.labels import ACTIONS, STATE_NAMES

            self.action_emb = nn.Parameter(torch.randn(len(ACTIONS), d) * 0.1)
            self.none_emb = nn.Parameter(torch.randn(1, d) * 0.1)
            self.state_enc = nn.Linear(len(STATE_NAMES), d)
            self.cond_att = nn.MultiheadAttention(d, model_cfg.n_heads, batch_first=True)
        t = torch.arange(1, model_cfg.horizon + 1, dtype=torch.float32) * model_cfg.dt
        self.register_buffer("times", t, persistent=False)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``batch``: ``ego (B, E)``, ``agents (B, Na, A)``, ``agents_mask (B, Na)``, ``map
        (B, Nm, M)``, ``map_mask (B, Nm)``. Returns paths ``(B, n_modes, T, 2)`` [m] in the
        ego frame and logits ``(B, n_modes)``."""
        ego = batch["ego"]
        b = ego.shape[0]
        enc, pad = self.encode_tokens(batch)
        ego_enc = enc[:, :1]
        q = self.mode_query[None].expand(b, -1, -1)
        if self.model_cfg.conditioned:
            ego_enc = ego_enc + self._condition(ego_enc, batch)
            q = q + ego_enc
        att, _ = self.cross(q, enc, enc, key_padding_mask=pad, need_weights=False)
        ego_tok = ego_enc.expand(-1, q.shape[1], -1)
        h = self.head(torch.cat((att + q, ego_tok), dim=-1))
        offsets = self.traj_out(h).view(b, -1, self.model_cfg.horizon, 2)
        v0 = ego[:, 0] * SPEED_SCALE  # [m/s]
        cv = torch.zeros(b, 1, self.model_cfg.horizon, 2, device=ego.device, dtype=ego.dtype)
        cv[..., 0] = v0[:, None, None] * self.times
        # offsets grow with time (a path's error does): scaled by t / 1 s
        paths = cv + offsets * self.times[None, None, :, None]
        return paths, self.logit_out(h)[..., 0]

    def _condition(self, ego: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """The answer's contribution to the ego token ``(B, 1, d)``."""
        b = ego.shape[0]
        cond = batch["cond"].reshape(b, 1) > 0.5
        keys = torch.cat(
            (
                self.none_emb[None].expand(b, -1, -1),
                self.action_emb[None].expand(b, -1, -1),
                self.state_enc(batch["state"])[:, None],
            ),
            dim=1,
        )
        visible = torch.cat((torch.ones_like(cond), (batch["meta"] > 0.5) & cond, cond), dim=1)
        out, _ = self.cond_att(ego, keys, keys, key_padding_mask=~visible, need_weights=False)
        return out


def wta_loss(
    paths: Tensor, logits: Tensor, target: Tensor, cls_weight: float = 0.5
) -> tuple[Tensor, dict[str, float]]:
    """Winner-takes-all loss: the mode nearest the target (mean L2 over its steps) is
    regressed (smooth L1, per coordinate) and classified (cross-entropy on the logits).

    Args:
        paths: ``(B, M, T, 2)`` [m].
        logits: ``(B, M)``.
        target: ``(B, T, 2)`` [m].

    Returns:
        The loss, and its parts for logging: ``reg``, ``cls``, ``min_ade`` [m], ``min_fde``
        [m].
    """
    err = torch.linalg.norm(paths - target[:, None], dim=-1)  # (B, M, T)
    ade = err.mean(dim=-1)
    best = ade.argmin(dim=1)
    idx = torch.arange(paths.shape[0], device=paths.device)
    reg = nn.functional.smooth_l1_loss(paths[idx, best], target)
    cls = nn.functional.cross_entropy(logits, best)
    loss = reg + cls_weight * cls
    parts = {
        "reg": float(reg.detach()),
        "cls": float(cls.detach()),
        "min_ade": float(ade[idx, best].mean().detach()),
        "min_fde": float(err[idx, best, -1].mean().detach()),
    }
    return loss, parts
