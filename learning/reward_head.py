"""The learned reward head with a Laplace scale (FASIONAD's reward model and its uncertainty).

The planner ranks its candidates by the paper's reward ``F`` computed against the agents as it
**predicts** them. What a candidate would have scored against the agents as they then **drove**
(``f_true``, :mod:`learning.reward_data`) is known only afterwards. The head learns, from the
scene as the planner sees it and each candidate, the gap between the two and how uncertain it
is: for every candidate a Laplace distribution over the hindsight log-cost,

    y_true ~ Laplace(y_pred + delta, b),    y = log(1 + cost),  cost = -F >= 0,

trained by the Laplace negative log-likelihood ``log(2 b) + |y_true - y_pred - delta| / b``
(the paper's uncertainty model, scalar reward). The log-cost, not F itself: F's collision
term ``exp(-d / sigma)`` grows without bound with penetration depth (F spans 1e-3 .. 1e8 on
recorded traffic), so a residual in F units is dominated by a few overlaps; in log-cost a
residual is a factor.

Network (:class:`RewardHead`): the scene encoder of the generator
(:class:`learning.model.SceneEncoder`: ego / agent / lane-piece tokens, transformer), one
token per candidate (:func:`candidate_features`: its states every ``sample_every`` steps in the
ego frame, its predicted log-cost and raw agent terms) through an MLP, one cross-attention
layer from the candidate tokens to the scene tokens, and a linear output ``(delta, log b)``.

:func:`evaluate_head` compares, on held-out samples, the learned Laplace with two baselines
on the same candidates: the planner's own Laplace scale (``b_rule``, the spread of F under its
prediction's covariance, moved to log-cost by the first-order rule ``b / (1 + cost)``) with
``delta = 0``, and one constant scale fitted on the training set (``delta = 0``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn
from tqdm import tqdm

from hybrid_planner.reward import RewardTerm
from hybrid_planner.types import Scene
from learning.dataset import DatasetError, file_stem, split_built, split_files
from learning.features import POS_SCALE, SPEED_SCALE, FeatureConfig, empty_scene, mirror_signs
from learning.model import SceneEncoder, _mlp, check_network
from learning.reward_data import (
    AGENT_TERMS,
    DEFAULT_MAX_PER_FILE,
    DEFAULT_STRIDE_S,
    SCENE_KEYS,
    RewardArrays,
    build_reward_arrays,
)
from learning.train import (
    CheckpointError,
    check_training,
    make_optimizer,
    mirrored,
    optimizer_step,
    read_checkpoint,
    seeded,
    tensors,
    write_checkpoint,
)

FORMAT = "hybrid-planner/reward-head"
VERSION = 1
LOG_B_MIN = -6.0  # log b is clamped here (b >= 2.5e-3: a point mass would make the NLL -inf)
COVERAGE = (0.5, 0.9)  # central Laplace intervals whose coverage evaluate_head reports

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class RewardHeadConfig:
    """Network size and inputs (stored in every checkpoint)."""

    horizon: int = 40  # T of the candidates
    dt: float = 0.1  # [s] their step
    sample_every: int = 4  # candidate states every this many steps are inputs
    d_model: int = 64
    n_heads: int = 4
    n_layers: int = 1
    dropout: float = 0.2

    def __post_init__(self) -> None:
        ints = ("horizon", "sample_every", "d_model", "n_heads", "n_layers")
        check_network("reward_head", self, ints)
        if self.sample_every > self.horizon:
            raise ValueError(
                f"reward_head.sample_every ({self.sample_every}) exceeds the horizon "
                f"({self.horizon})"
            )

    @property
    def steps(self) -> list[int]:
        """The candidate steps that are inputs."""
        return list(range(self.sample_every, self.horizon + 1, self.sample_every))

    @property
    def candidate_dim(self) -> int:
        return 5 * len(self.steps) + 1 + len(AGENT_TERMS)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def log_cost(f: Any) -> Any:
    """``y = log(1 + max(-F, 0))`` of rewards ``F`` (numpy arrays or tensors)."""
    if isinstance(f, Tensor):
        return torch.log1p(torch.clamp(-f, min=0.0))
    return np.log1p(np.maximum(-np.asarray(f, dtype=np.float64), 0.0))


def candidate_features(
    states: FloatArray, agent_terms: FloatArray, f_pred: FloatArray, cfg: RewardHeadConfig
) -> NDArray[np.float32]:
    """Candidate tokens ``(..., K, candidate_dim)``.

    Args:
        states: ``(..., K, T+1, 4)`` centre states in the ego frame (x, y [m], yaw [rad],
            v [m/s]; :func:`learning.reward_data.to_ego_frame`).
        agent_terms: ``(..., K, 2)`` the raw collision and agent-clearance terms as predicted.
        f_pred: ``(..., K)`` F as predicted.
        cfg: which steps.

    Returns:
        Per candidate: x, y (/ ``POS_SCALE``), cos and sin of the yaw, v (/ ``SPEED_SCALE``)
        at ``cfg.steps``, the predicted log-cost, and ``log(1 + term)`` of both agent terms
        (an infinite cost or term counts as the largest float: log 710).

    Raises:
        ValueError: states of another shape or not finite, NaN terms or F.
    """
    states = np.asarray(states, dtype=np.float64)
    if states.shape[-2] != cfg.horizon + 1 or states.shape[-1] != 4:
        raise ValueError(
            f"candidate states must be (..., K, {cfg.horizon + 1}, 4), got {states.shape}"
        )
    terms = np.asarray(agent_terms, dtype=np.float64)
    f = np.asarray(f_pred, dtype=np.float64)
    if not np.isfinite(states).all():
        raise ValueError("candidate states must be finite")
    if np.isnan(terms).any() or np.isnan(f).any():
        raise ValueError("candidate agent terms and F must not be NaN")
    big = np.finfo(np.float64).max  # (an overflowed exp(-d / sigma) is the largest cost)
    s = states[..., cfg.steps, :]
    per_step = np.stack(
        (
            s[..., 0] / POS_SCALE,
            s[..., 1] / POS_SCALE,
            np.cos(s[..., 2]),
            np.sin(s[..., 2]),
            s[..., 3] / SPEED_SCALE,
        ),
        axis=-1,
    )
    lead = per_step.shape[:-2]
    out = np.concatenate(
        (
            per_step.reshape(*lead, -1),
            log_cost(np.maximum(f, -big))[..., None],
            np.log1p(np.clip(terms, 0.0, big)),
        ),
        axis=-1,
    )
    return out.astype(np.float32)


class RewardHead(SceneEncoder):
    """See the module docstring: ``forward(batch) -> (delta (B, K), log_b (B, K))``."""

    def __init__(self, cfg: RewardHeadConfig, feature_cfg: FeatureConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.feature_cfg = feature_cfg
        d = cfg.d_model
        self.init_scene_encoder(feature_cfg, d, cfg.n_heads, cfg.n_layers, cfg.dropout)
        self.cand_enc = _mlp(cfg.candidate_dim, d)
        self.cross = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        last = nn.Linear(d, 2)
        with torch.no_grad():  # start at delta = 0, b = 1
            last.weight.mul_(0.01)
            last.bias.zero_()
        self.out = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(), last)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """``batch``: the scene keys of :func:`learning.features.encode_scene` with a leading
        ``(B,)``, and ``cand (B, K, candidate_dim)``."""
        enc, pad = self.encode_tokens(batch)
        return self.score(enc, pad, batch["cand"])

    def score(self, enc: Tensor, pad: Tensor, cand: Tensor) -> tuple[Tensor, Tensor]:
        """``(delta, log_b)`` of candidates ``cand (B, K, candidate_dim)`` in scenes already
        encoded (:meth:`encode_tokens`: ``enc``, ``pad``)."""
        q = self.cand_enc(cand)
        att, _ = self.cross(q, enc, enc, key_padding_mask=pad, need_weights=False)
        h = torch.cat((att + q, q), dim=-1)
        out = self.out(h)
        return out[..., 0], torch.clamp(out[..., 1], min=LOG_B_MIN)


def candidate_mirror_signs(cfg: RewardHeadConfig) -> NDArray[np.float32]:
    """Per-feature factors (+1 / -1) of :func:`candidate_features` that mirror a candidate
    about the ego's x axis (y and the yaw's sine change sign)."""
    per_step = np.tile(np.array([1.0, -1.0, 1.0, -1.0, 1.0]), len(cfg.steps))
    return np.concatenate((per_step, np.ones(1 + len(AGENT_TERMS)))).astype(np.float32)


def laplace_nll_loss(
    resid: Tensor, log_b: Tensor, mask: Tensor, log_b_floor: float = LOG_B_MIN
) -> Tensor:
    """Mean Laplace negative log-likelihood ``log(2 b) + |resid| / b`` over ``mask``."""
    lb = torch.clamp(log_b, min=log_b_floor)
    nll = math.log(2.0) + lb + resid.abs() * torch.exp(-lb)
    m = mask.float()
    return (nll * m).sum() / m.sum().clamp(min=1.0)


def to_batch(arrays: RewardArrays, cfg: RewardHeadConfig) -> dict[str, Tensor]:
    """The arrays as the tensors the head and its loss take: the scene keys, ``cand``,
    ``mask``, ``y_pred``, ``y_true`` (log-costs) and ``b_rule``, ``rank_score``, ``f_pred``,
    ``f_true``."""
    d = arrays.data
    out = tensors(d, SCENE_KEYS)
    out["cand"] = torch.from_numpy(
        candidate_features(d["cand_states"], d["agent_terms"], d["f_pred"], cfg)
    )
    out["mask"] = torch.from_numpy(np.ascontiguousarray(d["cand_mask"])).bool()
    for k in ("f_pred", "f_true", "b_rule", "rank_score"):
        out[k] = torch.from_numpy(np.ascontiguousarray(d[k], dtype=np.float64))
    out["y_pred"] = log_cost(out["f_pred"]).float()
    out["y_true"] = log_cost(out["f_true"]).float()
    return out


@dataclass(frozen=True, slots=True)
class HeadTrainConfig:
    """Optimisation settings of the reward head."""

    epochs: int = 10
    batch_size: int = 64  # samples (each with its K candidates)
    lr: float = 2e-3
    weight_decay: float = 5e-2
    mirror: float = 0.5  # share of each batch mirrored left-right (augmentation), 0: none
    seed: int = 0
    threads: int = 0  # torch.set_num_threads for the run; 0 leaves torch's setting

    def __post_init__(self) -> None:
        check_training("head_train", self, shares=("mirror",), nonnegative=("lr", "weight_decay"))


def constant_scale(arrays: RewardArrays) -> float:
    """The maximum-likelihood Laplace scale of the log-cost residuals ``y_true - y_pred`` of
    every usable candidate of ``arrays`` with ``delta = 0`` (their mean absolute value): the
    constant-scale baseline."""
    m = arrays.data["cand_mask"]
    r = log_cost(arrays.data["f_true"][m]) - log_cost(arrays.data["f_pred"][m])
    return float(max(np.mean(np.abs(r)), math.exp(LOG_B_MIN)))


def train_head(
    train_arrays: RewardArrays,
    val_arrays: RewardArrays | None,
    cfg: RewardHeadConfig,
    feature_cfg: FeatureConfig,
    train_cfg: HeadTrainConfig | None = None,
    *,
    progress: bool = True,
) -> tuple[RewardHead, list[dict[str, Any]]]:
    """Fit a reward head by the Laplace NLL (AdamW, one-cycle schedule, seeded). Returns the
    model (eval mode) and per epoch ``epoch``, ``train_nll``, ``seconds`` and ``val``
    (:func:`evaluate_head`, None without held-out arrays).

    Raises:
        ValueError: no training samples, or candidates of another horizon than ``cfg``'s.
    """
    tc = train_cfg or HeadTrainConfig()
    n = len(train_arrays)
    if n == 0:
        raise ValueError("no training samples")
    t_arr = train_arrays.data["cand_states"].shape[-2] - 1
    if t_arr != cfg.horizon:
        raise ValueError(f"candidates have {t_arr} steps, the head's horizon is {cfg.horizon}")
    gen = seeded(tc.seed, tc.threads)
    model = RewardHead(cfg, feature_cfg)
    opt, sched = make_optimizer(
        model, tc.lr, tc.weight_decay, tc.epochs * math.ceil(n / tc.batch_size)
    )
    data = to_batch(train_arrays, cfg)
    b_const = constant_scale(train_arrays)
    signs = {k: torch.from_numpy(v).float() for k, v in mirror_signs(feature_cfg).items()}
    signs["cand"] = torch.from_numpy(candidate_mirror_signs(cfg))
    del signs["target"]
    history: list[dict[str, Any]] = []
    bar = tqdm(range(tc.epochs), desc="train reward head", disable=not progress)
    for epoch in bar:
        model.train()
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        tot = 0.0
        for start in range(0, n, tc.batch_size):
            idx = perm[start : start + tc.batch_size]
            b = {k: v[idx] for k, v in data.items()}
            if tc.mirror > 0.0:
                b = mirrored(b, signs, torch.rand(idx.shape[0], generator=gen) < tc.mirror)
            delta, log_b = model(b)
            loss = laplace_nll_loss(b["y_true"] - b["y_pred"] - delta, log_b, b["mask"])
            optimizer_step(model, opt, sched, loss)
            tot += float(loss.detach()) * idx.shape[0]
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "train_nll": tot / n,
            "seconds": time.perf_counter() - t0,
            "val": evaluate_head(model, val_arrays, b_const) if val_arrays else None,
        }
        history.append(row)
        if row["val"] is not None:
            bar.set_postfix(
                nll=f"{row['train_nll']:.3f}", val_nll=f"{row['val']['learned']['nll']:.3f}"
            )
    model.eval()
    return model, history


def _spearman(a: FloatArray, b: FloatArray) -> float:
    """Spearman's rank correlation (ties ranked by their mean rank)."""
    from scipy.stats import spearmanr

    if a.size < 2 or np.all(a == a[0]) or np.all(b == b[0]):
        return float("nan")
    return float(spearmanr(a, b).statistic)


def coverage(resid: FloatArray, b: FloatArray, q: float) -> float:
    """The share of ``resid`` inside the central ``q`` interval of Laplace(0, ``b``)."""
    return float(np.mean(np.abs(resid) <= -b * math.log(1.0 - q)))


def method_residuals(
    arrays: RewardArrays, delta: FloatArray, b: FloatArray, b_const: Any
) -> dict[str, tuple[FloatArray, FloatArray]]:
    """For ``learned`` (the head's ``delta``, ``b`` ``(N, K)``), ``rule`` (the planner's
    scale moved to log-cost by ``b / (1 + cost)``, first order; no correction) and
    ``constant`` (``b_const``, a float or one per sample ``(N,)``; no correction): the
    residuals of the usable candidates' hindsight log-cost and the Laplace scales the method
    gives them (at least ``exp(LOG_B_MIN)``)."""
    d = arrays.data
    mask = d["cand_mask"]
    y_pred = log_cost(d["f_pred"])
    resid = (log_cost(d["f_true"]) - y_pred)[mask]
    b_rule = d["b_rule"] / (1.0 + np.expm1(y_pred))
    b_c = np.broadcast_to(np.reshape(np.asarray(b_const, dtype=np.float64), (-1, 1)), mask.shape)
    floor = math.exp(LOG_B_MIN)
    return {
        "learned": (resid - delta[mask], np.maximum(b[mask], floor)),
        "rule": (resid, np.maximum(b_rule[mask], floor)),
        "constant": (resid, np.maximum(b_c[mask], floor)),
    }


def _laplace_scores(resid: FloatArray, b: FloatArray) -> dict[str, Any]:
    """NLL, MAE and interval coverages of Laplace(0, b) for the residuals ``resid``, and the
    rank correlation of ``b`` with ``|resid|``."""
    nll = math.log(2.0) + np.log(b) + np.abs(resid) / b
    cover = {f"{q:g}": coverage(resid, b, q) for q in COVERAGE}
    return {
        "nll": float(np.mean(nll)),
        "mae": float(np.mean(np.abs(resid))),
        "coverage": cover,
        "spearman_b_abs_error": _spearman(b, np.abs(resid)),
    }


@torch.no_grad()
def predict_head(
    model: RewardHead, batch: dict[str, Tensor], size: int = 256
) -> tuple[FloatArray, FloatArray]:
    """``(delta, b)`` ``(N, K)`` of the head on a :func:`to_batch` batch, in chunks."""
    model.eval()
    n = batch["ego"].shape[0]
    ds, bs = [], []
    for s in range(0, n, size):
        part = {k: v[s : s + size] for k, v in batch.items()}
        delta, log_b = model(part)
        ds.append(delta.double().numpy())
        bs.append(torch.exp(log_b).double().numpy())
    return np.concatenate(ds), np.concatenate(bs)


def evaluate_head(model: RewardHead, arrays: RewardArrays, b_const: float) -> dict[str, Any]:
    """:func:`evaluate_predictions` of ``model`` on ``arrays``."""
    delta, b = predict_head(model, to_batch(arrays, model.cfg))
    return evaluate_predictions(arrays, delta, b, b_const)


def evaluate_predictions(
    arrays: RewardArrays, delta: FloatArray, b: FloatArray, b_const: Any
) -> dict[str, Any]:
    """Held-out comparison over the usable candidates (module docstring) of the head's
    ``delta``, ``b`` ``(N, K)`` (log-cost): for ``learned``, ``rule`` (the planner's scale,
    ``delta = 0``) and ``constant`` (``b_const``, a float or one per sample ``(N,)``, ``delta
    = 0``): ``nll``, ``mae`` (of the log-cost), ``coverage`` of the central 50 / 90 %
    intervals, ``spearman_b_abs_error``. And the choice: the hindsight F (and log-cost) of the
    planner's chosen candidate, of the one the corrected ranking (ranking score with F
    replaced by the head's expected hindsight F) would choose, and of the best in
    hindsight (``choice``, :func:`choice_scores`); how well the chosen candidate's scale
    flags plans that turned out badly (``flags``, :func:`flag_scores`); ``samples``,
    ``candidates``."""
    out: dict[str, Any] = {
        "samples": len(arrays),
        "candidates": int(arrays.data["cand_mask"].sum()),
        "constant_b": float(np.mean(b_const)),
    }
    for method, (resid, scale) in method_residuals(arrays, delta, b, b_const).items():
        out[method] = _laplace_scores(resid, scale)
    out["choice"] = choice_scores(arrays, delta)
    out["flags"] = flag_scores(arrays, delta, b)
    return out


def scale_in_reward_units(f_pred: FloatArray, delta: FloatArray, b: FloatArray) -> FloatArray:
    """The head's log-cost scale ``b`` in F's units at its median, to first order:
    ``b (1 + cost)`` with ``cost = exp(y_pred + delta) - 1`` (what the planner's switch
    compares with ``switch.tau_uncertainty``)."""
    return b * np.exp(log_cost(f_pred) + delta)


def _auc(score: FloatArray, event: NDArray[np.bool_]) -> float:
    """ROC AUC of ``score`` for ``event`` (ties count one half); NaN without both classes."""
    from scipy.stats import rankdata

    n1 = int(event.sum())
    n0 = event.size - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[event].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def flag_scores(arrays: RewardArrays, delta: FloatArray, b: FloatArray) -> dict[str, Any]:
    """How well each scale of the planner's chosen candidate flags the samples where that
    plan turned out badly (what the switch's uncertainty trigger is for): ROC AUC for a
    hindsight contact with a recorded agent (``contact``; split by whether the first overlap
    is with an agent ahead of or beside the ego, ``contact_front``, or behind it,
    ``contact_rear``: :func:`learning.reward_data.rear_contacts`) and for a hindsight cost
    more than twice the predicted (``worse``), of the rule scale ``b_rule`` and of the head's
    scale in F units (:func:`scale_in_reward_units`); ``n_<event>`` counts each."""
    d = arrays.data
    rows = np.arange(len(arrays))
    k = np.argmax(np.where(d["cand_mask"], d["rank_score"].astype(np.float64), -np.inf), 1)
    f_pred = d["f_pred"][rows, k].astype(np.float64)
    y_gap = log_cost(d["f_true"][rows, k]) - log_cost(f_pred)
    contact = d["agent_terms_true"][rows, k, AGENT_TERMS.index(RewardTerm.COLLISION)] >= 1.0
    rear = d["contact_rear"][rows, k] & contact
    events = {
        "contact": contact,
        "contact_front": contact & ~rear,
        "contact_rear": rear,
        "worse": y_gap > math.log(2.0),
    }
    scales = {
        "rule": d["b_rule"][rows, k].astype(np.float64),
        "learned": scale_in_reward_units(f_pred, delta[rows, k], b[rows, k]),
    }
    out: dict[str, Any] = {f"n_{e}": int(v.sum()) for e, v in events.items()}
    for name, sc in scales.items():
        out[name] = {e: _auc(sc, v) for e, v in events.items()}
    return out


def corrected_scores(rank_score: FloatArray, f_pred: FloatArray, delta: FloatArray) -> FloatArray:
    """The ranking score with F replaced by the head's expected hindsight F: the median of
    the Laplace in log-cost, ``-(exp(y_pred + delta) - 1)`` (``-inf`` stays)."""
    f_hat = -np.expm1(log_cost(f_pred) + delta)
    return np.where(np.isfinite(rank_score), rank_score - f_pred + f_hat, -np.inf)


def choice_scores(arrays: RewardArrays, delta: FloatArray) -> dict[str, Any]:
    """Hindsight quality of three choices per sample (:func:`evaluate_head`): median and
    mean hindsight log-cost, contacts with a recorded agent (``collisions``), and how many
    samples the corrected ranking chose another candidate than the planner's in
    (``changed``)."""
    d = arrays.data
    score = np.where(d["cand_mask"], d["rank_score"].astype(np.float64), -np.inf)
    f_pred, f_true = d["f_pred"].astype(np.float64), d["f_true"].astype(np.float64)
    mission = np.where(np.isfinite(score), f_pred - score, 0.0)
    picks = {
        "planner": np.argmax(score, axis=1),
        "corrected": np.argmax(corrected_scores(score, f_pred, delta), axis=1),
        "hindsight_best": np.argmax(np.where(np.isfinite(score), f_true - mission, -np.inf), 1),
    }
    rows = np.arange(len(arrays))
    # (the raw collision term exp(-d / sigma) is 1 at contact)
    contact = d["agent_terms_true"][..., AGENT_TERMS.index(RewardTerm.COLLISION)] >= 1.0
    out: dict[str, Any] = {}
    for name, k in picks.items():
        ft = f_true[rows, k]
        out[name] = {
            "median_log_cost": float(np.median(log_cost(ft))),
            "mean_log_cost": float(np.mean(log_cost(ft))),
            "collisions": int(np.sum(contact[rows, k])),
        }
    out["changed"] = int(np.sum(picks["corrected"] != picks["planner"]))
    return out


def save_head(
    path: str | Path, model: RewardHead, b_const: float, meta: dict[str, Any] | None = None
) -> Path:
    """Write the head, its constant-scale baseline and ``meta`` (plain types) to ``path``."""
    configs = {
        "head": model.cfg.to_dict(),
        "features": model.feature_cfg.to_dict(),
        "constant_b": float(b_const),
    }
    return write_checkpoint(path, FORMAT, VERSION, configs, model, meta)


def load_head(path: str | Path) -> tuple[RewardHead, dict[str, Any]]:
    """The head (eval mode) and metadata (with ``constant_b``) of a :func:`save_head` file.

    Raises:
        CheckpointError: a missing file, not a reward-head checkpoint of this version, or
            configurations / weights that do not fit.
    """
    ck = read_checkpoint(path, FORMAT, VERSION)
    try:
        cfg = RewardHeadConfig(**ck["head"])
        feature_cfg = FeatureConfig.from_dict(ck["features"])
        model = RewardHead(cfg, feature_cfg)
        model.load_state_dict(ck["state_dict"])
        b_const = float(ck["constant_b"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: configuration or weights do not fit ({exc})")
    model.eval()
    meta = dict(ck.get("meta") or {})
    meta["constant_b"] = b_const
    return model, meta


def train_head_on_files(
    files: Sequence[str | Path],
    out: str | Path,
    *,
    holdout: tuple[str, ...],
    cfg: RewardHeadConfig | None = None,
    feature_cfg: FeatureConfig | None = None,
    train_cfg: HeadTrainConfig | None = None,
    stride_s: float = DEFAULT_STRIDE_S,
    max_samples_per_file: int | None = DEFAULT_MAX_PER_FILE,
    progress: bool = True,
    arrays: RewardArrays | None = None,
) -> dict[str, Any]:
    """``hybrid-planner train --stage reward``: the planner's candidates on the files not
    held out, scored in hindsight (:func:`learning.reward_data.build_reward_arrays`), those
    of the held-out files for validation, a fit (:func:`train_head`), and the checkpoint
    written to ``out``.

    Args:
        files: CommonRoad scenario files.
        out: checkpoint path.
        holdout: stems of the files held out (validated on); may be empty.
        cfg, feature_cfg, train_cfg: defaults when None (``cfg.horizon`` / ``dt`` must be the
            planner's: 40 steps of 0.1 s by default).
        stride_s, max_samples_per_file: the samples per file.
        progress: tqdm bars.
        arrays: the samples of ``files`` built before with the same settings, split here by
            file.

    Returns:
        ``checkpoint``, ``train_files``, ``holdout_files``, ``train_samples``,
        ``holdout_samples``, ``history`` (per epoch), ``final`` (the last epoch's held-out
        :func:`evaluate_head`, None without held-out files), ``seconds``.

    Raises:
        DatasetError: no training files (every file held out) or no samples.
    """
    t0 = time.perf_counter()
    hc = cfg or RewardHeadConfig()
    fc = feature_cfg or FeatureConfig()
    tc = train_cfg or HeadTrainConfig()
    tr_files, ho_files = split_files(files, holdout)
    if not tr_files:
        raise DatasetError("every file is held out: nothing to train on")
    if arrays is None:

        def build(part: list[Path]) -> RewardArrays:
            return build_reward_arrays(
                part,
                fc,
                stride_s=stride_s,
                max_samples_per_file=max_samples_per_file,
                progress=progress,
            )

        tr = build(tr_files)
        ho = build(ho_files) if ho_files else None
    else:
        tr, ho = split_built(arrays, files, ho_files)
    model, history = train_head(tr, ho, hc, fc, tc, progress=progress)
    result: dict[str, Any] = {
        "train_files": [file_stem(f) for f in tr_files],
        "holdout_files": [file_stem(f) for f in ho_files],
        "train_samples": len(tr),
        "holdout_samples": len(ho) if ho is not None else 0,
        "train_config": asdict(tc),
        "stride_s": stride_s,
        "max_samples_per_file": max_samples_per_file,
        "history": history,
        "final": history[-1]["val"],
    }
    result["checkpoint"] = str(save_head(out, model, constant_scale(tr), result))
    result["seconds"] = time.perf_counter() - t0
    return result


@torch.no_grad()
def _warm_up(model: RewardHead) -> None:
    """One call on an empty scene and candidate (torch's first call is the slow one)."""
    batch = {k: torch.from_numpy(v) for k, v in empty_scene(model.feature_cfg).items()}
    batch["cand"] = torch.zeros(1, 1, model.cfg.candidate_dim)
    model(batch)


class LearnedReward:
    """A trained :class:`RewardHead` scoring the planner's candidates each cycle
    (``PlannerConfig.learned.reward_checkpoint``): the Laplace scale of every candidate's F in
    F's units (:func:`scale_in_reward_units`), which the planner reports as
    ``PlanResult.uncertainty`` and the switch compares with ``switch.tau_uncertainty``."""

    def __init__(self, model: RewardHead, meta: dict[str, Any] | None = None) -> None:
        self.model = model.eval()
        self.meta = meta or {}
        self.last_ms = 0.0  # the last call's network time [ms]
        self._scene: Scene | None = None  # the last scene encoded (held: its tokens are)
        self._tokens: tuple[Tensor, Tensor] | None = None  # its encoded tokens and padding

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> LearnedReward:
        """Load (raises :class:`learning.train.CheckpointError` with the reason), once per
        process and file (:func:`learning.train.load_once`)."""
        from learning.train import load_once

        model, meta = load_once(path, load_head, _warm_up)
        return cls(model, meta)

    @torch.no_grad()
    def scales(
        self, scene: Scene, states: FloatArray, f_pred: FloatArray, terms: FloatArray
    ) -> tuple[FloatArray, FloatArray]:
        """``(delta (K,), b (K,))`` for the candidates ``states (K, T+1, 4)`` (scene frame)
        with their predicted F ``f_pred (K,)`` and raw reward terms ``terms (K, n_terms)``
        (:func:`hybrid_planner.reward.reward_terms`, against the predicted agents): the
        log-cost correction and the Laplace scale in F's units. The scene is encoded (its
        features and the transformer over them) once per scene: the refinement scores again
        in the same cycle."""
        from learning.features import encode_scene
        from learning.reward_data import to_ego_frame

        t0 = time.perf_counter()
        if self._tokens is None or scene is not self._scene:
            enc = encode_scene(scene, self.model.feature_cfg)
            self._tokens = self.model.encode_tokens(
                {k: torch.from_numpy(v)[None] for k, v in enc.items()}
            )
            self._scene = scene
        local = to_ego_frame(states, scene.ego.state)
        cand = torch.from_numpy(
            candidate_features(local, terms[:, list(AGENT_TERMS)], f_pred, self.model.cfg)
        )[None]
        delta_t, log_b = self.model.score(*self._tokens, cand)
        delta = delta_t[0].double().numpy()
        b = torch.exp(log_b[0]).double().numpy()
        self.last_ms = 1e3 * (time.perf_counter() - t0)
        return delta, scale_in_reward_units(np.asarray(f_pred, dtype=np.float64), delta, b)
