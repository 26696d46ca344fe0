"""Training the learned fast pathway's generator, and its checkpoints.

``train(train_arrays, val_arrays, model_cfg, train_cfg) -> (model, history)`` fits a
:class:`~learning.model.TrajectoryGenerator` with the winner-takes-all loss
(:func:`~learning.model.wta_loss`), AdamW and a cosine learning-rate schedule, on the CPU,
seeded (the same data, configuration and seed give the same weights on one machine). After
every epoch it evaluates the held-out arrays: the loss, min-over-modes ADE / FDE, and the most
likely mode's L2 at 1 / 2 / 3 s next to constant velocity's on the same samples.

A checkpoint (:func:`save_checkpoint`) is one ``torch.save`` file of plain types and tensors
(loaded with ``weights_only=True``: no code runs on load): the format tag and version, both
configurations, the weights and free-form metadata (training files, history).
:func:`load_checkpoint` gives clear errors for a missing file, another format or version, or
weights that do not fit the configuration.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from tqdm import tqdm

from hybrid_planner.types import MetaAction
from learning.dataset import STRIDE_S, Arrays
from learning.features import SPEED_SCALE, FeatureConfig, mirror_signs
from learning.labels import ACTIONS
from learning.model import ModelConfig, TrajectoryGenerator, check_positive_ints, wta_loss

FORMAT = "hybrid-planner/trajectory-generator"
_SWAP = {"LEFT": "RIGHT", "RIGHT": "LEFT"}
# the meta-action index each one becomes when left and right are swapped
_MIRROR_ACTIONS = [
    ACTIONS.index(MetaAction("_".join(_SWAP.get(w, w) for w in a.value.split("_"))))
    for a in ACTIONS
]
VERSION = 1
L2_TIMES_S = (1.0, 2.0, 3.0)


class CheckpointError(ValueError):
    """A checkpoint that cannot be used (missing, another format, weights that do not fit)."""


@dataclass(frozen=True, slots=True)
class TrainConfig:
    """Optimisation settings."""

    epochs: int = 20
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-2
    cls_weight: float = 0.5  # cross-entropy weight in the loss
    mirror: float = 0.5  # share of each batch mirrored left-right (augmentation), 0: none
    cond_drop: float = 0.3  # share of samples trained without their answer (conditioned models)
    seed: int = 0
    threads: int = 0  # torch CPU threads, 0: torch's default

    def __post_init__(self) -> None:
        check_training(
            "train",
            self,
            shares=("mirror", "cond_drop"),
            nonnegative=("lr", "weight_decay", "cls_weight"),
        )


def check_training(
    prefix: str, obj: Any, shares: tuple[str, ...], nonnegative: tuple[str, ...]
) -> None:
    """The checks of an optimisation configuration (``TrainConfig``, the reward head's):
    ``epochs`` and ``batch_size`` positive ints, the ``shares`` in [0, 1], the
    ``nonnegative`` numbers finite and >= 0 (``lr`` > 0)."""
    check_positive_ints(prefix, obj, ("epochs", "batch_size"))
    for name in shares:
        v = getattr(obj, name)
        if not 0.0 <= v <= 1.0:
            raise ValueError(f"{prefix}.{name}: a share in [0, 1], got {v!r}")
    for name in nonnegative:
        v = getattr(obj, name)
        if not (math.isfinite(v) and v >= 0) or (name == "lr" and v == 0):
            raise ValueError(f"{prefix}.{name}: finite and >= 0 (lr > 0), got {v!r}")


def to_tensors(arrays: Arrays) -> dict[str, torch.Tensor]:
    """The arrays as tensors (float32, masks bool)."""
    return tensors(arrays.data, tuple(arrays.data))


def tensors(data: dict[str, Any], keys: Sequence[str]) -> dict[str, torch.Tensor]:
    """``data[k]`` for each of ``keys`` as a tensor: float32, bool for the ``*_mask`` keys."""
    out = {}
    for k in keys:
        t = torch.from_numpy(np.ascontiguousarray(data[k]))
        out[k] = t.bool() if k.endswith("_mask") else t.float()
    return out


def _batch(data: dict[str, torch.Tensor], idx: torch.Tensor) -> dict[str, torch.Tensor]:
    return {k: v[idx] for k, v in data.items()}


def mirrored(
    b: dict[str, torch.Tensor], signs: dict[str, torch.Tensor], which: torch.Tensor
) -> dict[str, torch.Tensor]:
    """The batch with the samples ``which (B,)`` mirrored left-right
    (:func:`learning.features.mirror_signs`)."""
    out = dict(b)
    for k, s in signs.items():
        shape = (-1,) + (1,) * (b[k].dim() - 1)
        out[k] = torch.where(which.view(shape), b[k] * s, b[k])
    for k in ("meta", "meta_reasoner"):  # left and right meta-actions swap
        if k in b:
            out[k] = torch.where(which[:, None], b[k][:, _MIRROR_ACTIONS], b[k])
    return out


def without_answer(b: dict[str, torch.Tensor], which: torch.Tensor) -> dict[str, torch.Tensor]:
    """The batch with the answer of the samples ``which (B,)`` removed (``cond`` 0, no
    meta-actions, no planning state)."""
    out = dict(b)
    out["cond"] = torch.where(which, torch.zeros_like(b["cond"]), b["cond"])
    for k in ("meta", "state"):
        out[k] = torch.where(which[:, None], torch.zeros_like(b[k]), b[k])
    return out


@torch.no_grad()
def evaluate(
    model: TrajectoryGenerator, arrays: Arrays, batch_size: int = 512, cls_weight: float = 0.5
) -> dict[str, Any]:
    """Held-out metrics (module docstring): ``loss``, ``min_ade``, ``min_fde``, ``top1_ade``,
    ``top1_fde`` [m], ``l2_top1`` / ``l2_cv`` (lists [m] at ``L2_TIMES_S``), ``samples``.

    A conditioned model is scored with the arrays' answers (hindsight meta-actions and the
    reasoner's planning state: the figures above), and also without any answer
    (``uncond``) and with the rule-based reasoner's meta-actions (``reasoner``): a dict of
    ``min_ade``, ``top1_ade``, ``l2_top1`` under each of these keys."""
    model.eval()
    data = to_tensors(arrays)
    n = len(arrays)
    cfg = model.model_cfg
    steps = [round(t / cfg.dt) - 1 for t in L2_TIMES_S if round(t / cfg.dt) <= cfg.horizon]

    def errors(how: str) -> tuple[dict[str, float], torch.Tensor, torch.Tensor]:
        sums = {"loss": 0.0, "min_ade": 0.0, "min_fde": 0.0}
        top1, cv_err = [], []
        for start in range(0, n, batch_size):
            idx = torch.arange(start, min(n, start + batch_size))
            b = _batch(data, idx)
            if how == "uncond":
                b = without_answer(b, torch.ones(idx.shape[0], dtype=torch.bool))
            elif how == "reasoner":
                b = dict(b, meta=b["meta_reasoner"])
            paths, logits = model(b)
            loss, parts = wta_loss(paths, logits, b["target"], cls_weight)
            w = idx.shape[0]
            sums["loss"] += float(loss) * w
            sums["min_ade"] += parts["min_ade"] * w
            sums["min_fde"] += parts["min_fde"] * w
            top = paths[torch.arange(w), logits.argmax(dim=1)]
            top1.append(torch.linalg.norm(top - b["target"], dim=-1))
            cv = torch.zeros_like(b["target"])
            cv[..., 0] = b["ego"][:, :1] * SPEED_SCALE * model.times
            cv_err.append(torch.linalg.norm(cv - b["target"], dim=-1))
        return {k: v / n for k, v in sums.items()}, torch.cat(top1), torch.cat(cv_err)

    out: dict[str, Any]
    sums, e1, ecv = errors("given")
    out = dict(sums)
    out["top1_ade"] = float(e1.mean())
    out["top1_fde"] = float(e1[:, -1].mean())
    out["l2_times_s"] = [float((s + 1) * cfg.dt) for s in steps]
    out["l2_top1"] = [float(e1[:, s].mean()) for s in steps]
    out["l2_cv"] = [float(ecv[:, s].mean()) for s in steps]
    out["samples"] = n
    if cfg.conditioned:
        for how in ("uncond", "reasoner"):
            sums, e1, _ = errors(how)
            out[how] = {
                "min_ade": sums["min_ade"],
                "top1_ade": float(e1.mean()),
                "l2_top1": [float(e1[:, s].mean()) for s in steps],
            }
    return out


def seeded(seed: int, threads: int = 0) -> torch.Generator:
    """Seed torch's global generator (the weights' initialisation) and return a generator
    for the batches' order and augmentation, both from ``seed``; ``threads`` > 0 sets
    torch's intra-op threads. The same data, settings and seed then give the same weights on
    one machine."""
    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def make_optimizer(
    model: torch.nn.Module, lr: float, weight_decay: float, total_steps: int
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.OneCycleLR]:
    """AdamW with a one-cycle learning-rate schedule peaking at ``lr`` over ``total_steps``
    (a tenth of them warming up): the optimiser of every training here."""
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=lr, total_steps=total_steps, pct_start=0.1
    )
    return opt, sched


def optimizer_step(
    model: torch.nn.Module,
    opt: torch.optim.Optimizer,
    sched: torch.optim.lr_scheduler.OneCycleLR,
    loss: torch.Tensor,
) -> None:
    """One step on ``loss``: gradients clipped to norm 5, then the schedule's next rate."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
    opt.step()
    sched.step()


def train(
    train_arrays: Arrays,
    val_arrays: Arrays | None,
    model_cfg: ModelConfig,
    feature_cfg: FeatureConfig,
    train_cfg: TrainConfig | None = None,
    *,
    progress: bool = True,
) -> tuple[TrajectoryGenerator, list[dict[str, Any]]]:
    """Fit a generator (module docstring). Returns the model (eval mode) and one dict per
    epoch: ``epoch``, ``train_loss``, ``train_min_ade``, ``seconds``, and ``val`` (the
    :func:`evaluate` dict, None without held-out arrays).

    Raises:
        ValueError: empty training arrays, or targets whose horizon is not the model's.
    """
    tc = train_cfg or TrainConfig()
    n = len(train_arrays)
    if n == 0:
        raise ValueError("no training samples")
    t_arr = train_arrays.data["target"].shape[1]
    if t_arr != model_cfg.horizon:
        raise ValueError(f"targets have {t_arr} steps, the model's horizon is {model_cfg.horizon}")
    gen = seeded(tc.seed, tc.threads)
    model = TrajectoryGenerator(model_cfg, feature_cfg)
    opt, sched = make_optimizer(
        model, tc.lr, tc.weight_decay, tc.epochs * math.ceil(n / tc.batch_size)
    )
    data = to_tensors(train_arrays)
    signs = {k: torch.from_numpy(v).float() for k, v in mirror_signs(feature_cfg).items()}
    history: list[dict[str, Any]] = []
    bar = tqdm(range(tc.epochs), desc="train", disable=not progress)
    for epoch in bar:
        model.train()
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        tot, ade = 0.0, 0.0
        for start in range(0, n, tc.batch_size):
            idx = perm[start : start + tc.batch_size]
            b = _batch(data, idx)
            if tc.mirror > 0.0:
                b = mirrored(b, signs, torch.rand(idx.shape[0], generator=gen) < tc.mirror)
            if model_cfg.conditioned and tc.cond_drop > 0.0:
                b = without_answer(b, torch.rand(idx.shape[0], generator=gen) < tc.cond_drop)
            paths, logits = model(b)
            loss, parts = wta_loss(paths, logits, b["target"], tc.cls_weight)
            optimizer_step(model, opt, sched, loss)
            tot += float(loss.detach()) * idx.shape[0]
            ade += parts["min_ade"] * idx.shape[0]
        row: dict[str, Any] = {
            "epoch": epoch + 1,
            "train_loss": tot / n,
            "train_min_ade": ade / n,
            "seconds": time.perf_counter() - t0,
            "val": evaluate(model, val_arrays, cls_weight=tc.cls_weight) if val_arrays else None,
        }
        history.append(row)
        if row["val"] is not None:
            bar.set_postfix(loss=f"{row['train_loss']:.3f}", val_ade=f"{row['val']['min_ade']:.2f}")
    model.eval()
    return model, history


def save_checkpoint(
    path: str | Path, model: TrajectoryGenerator, meta: dict[str, Any] | None = None
) -> Path:
    """Write ``model`` and ``meta`` (plain types only) to ``path``."""
    return write_checkpoint(
        path,
        FORMAT,
        VERSION,
        {"model": model.model_cfg.to_dict(), "features": model.feature_cfg.to_dict()},
        model,
        meta,
    )


def write_checkpoint(
    path: str | Path,
    fmt: str,
    version: int,
    configs: dict[str, Any],
    model: torch.nn.Module,
    meta: dict[str, Any] | None = None,
) -> Path:
    """One ``torch.save`` file (parent folders made) of plain types and tensors, for
    :func:`read_checkpoint`: ``format``, ``version``, the ``configs`` entries, the weights
    (``state_dict``) and ``meta``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    torch.save(
        {
            "format": fmt,
            "version": version,
            **configs,
            "state_dict": model.state_dict(),
            "meta": meta or {},
        },
        p,
    )
    return p


_LOADED: dict[tuple[str, str, int, int], tuple[Any, dict[str, Any]]] = {}
ModelT = TypeVar("ModelT")


def load_once(
    path: str | Path,
    loader: Callable[[Path], tuple[ModelT, dict[str, Any]]],
    warm_up: Callable[[ModelT], None],
) -> tuple[ModelT, dict[str, Any]]:
    """``loader(path)``, once per process and file: the model is shared by every caller (it
    is only ever evaluated, never changed; a planner per open-loop sample does not reload it)
    and ``warm_up`` runs on it once (torch's first call is ~0.3 s slower than the next). A
    file changed on disk (size or modification time) is loaded again. Returns the model and
    a copy of its metadata; the loader's errors pass through."""
    p = Path(path)
    try:
        st = p.stat()
        key = (loader.__qualname__, str(p.resolve()), st.st_mtime_ns, st.st_size)
    except OSError:
        key = None  # the loader names the problem
    if key is None or key not in _LOADED:
        model, meta = loader(p)
        warm_up(model)
        if key is None:
            return model, dict(meta)
        _LOADED[key] = (model, meta)
    model, meta = _LOADED[key]
    return model, dict(meta)


def read_checkpoint(path: str | Path, fmt: str, version: int) -> dict[str, Any]:
    """The dict of a checkpoint file of format ``fmt`` and ``version`` (loaded with
    ``weights_only=True``: no code runs on load).

    Raises:
        CheckpointError: a missing file, not a torch file, another format or version.
    """
    p = Path(path)
    if not p.is_file():
        raise CheckpointError(f"{p}: no such checkpoint file")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many kinds for a file that is not its format
        first = (str(exc).strip().splitlines() or [""])[0][:200]
        raise CheckpointError(
            f"{p}: not a checkpoint torch can load with weights_only=True "
            f"({type(exc).__name__}: {first})"
        )
    if not isinstance(ck, dict) or ck.get("format") != fmt:
        raise CheckpointError(f"{p}: not a {fmt} checkpoint")
    if ck.get("version") != version:
        raise CheckpointError(f"{p}: checkpoint version {ck.get('version')}, expected {version}")
    return ck


def load_checkpoint(path: str | Path) -> tuple[TrajectoryGenerator, dict[str, Any]]:
    """The model (eval mode) and metadata of a :func:`save_checkpoint` file.

    Raises:
        CheckpointError: a missing file, not a checkpoint of this format and version, or
            configurations / weights that do not fit.
    """
    ck = read_checkpoint(path, FORMAT, VERSION)
    try:
        model_cfg = ModelConfig(**ck["model"])
        feature_cfg = FeatureConfig.from_dict(ck["features"])
        model = TrajectoryGenerator(model_cfg, feature_cfg)
        model.load_state_dict(ck["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: configuration or weights do not fit ({exc})")
    model.eval()
    return model, dict(ck.get("meta") or {})


def train_on_files(
    files: list[Path],
    out: str | Path,
    *,
    holdout: tuple[str, ...],
    model_cfg: ModelConfig | None = None,
    feature_cfg: FeatureConfig | None = None,
    train_cfg: TrainConfig | None = None,
    stride_s: float = STRIDE_S,
    progress: bool = True,
    arrays: Arrays | None = None,
) -> dict[str, Any]:
    """``hybrid-planner train``: samples of the files not held out
    (:func:`learning.dataset.build_arrays`), the held-out files' samples for validation, a
    fit (:func:`train`), and the checkpoint written to ``out``.

    Args:
        files: CommonRoad scenario files.
        out: checkpoint path.
        holdout: stems of the files held out from training (validated on); may be empty.
        model_cfg, feature_cfg, train_cfg: defaults when None (``model_cfg.horizon`` /
            ``dt`` must be the planner's: 40 steps of 0.1 s by default).
        stride_s: [s] between two samples of one vehicle.
        progress: tqdm bars.
        arrays: the samples of ``files`` built before (:func:`learning.dataset.build_arrays`
            with the same features, horizon and stride), split here by file: a benchmark that
            trains several models on the same files builds them once.

    Returns:
        ``checkpoint``, ``train_files``, ``holdout_files``, ``train_samples``,
        ``holdout_samples``, ``history`` (per epoch, :func:`train`), ``final`` (the last
        epoch's held-out metrics, None without held-out files), ``seconds``.

    Raises:
        DatasetError: no training files (every file held out) or no samples.
    """
    from learning.dataset import DatasetError, build_arrays, file_stem, split_built, split_files

    t0 = time.perf_counter()
    mc = model_cfg or ModelConfig()
    fc = feature_cfg or FeatureConfig()
    tr_files, ho_files = split_files(files, holdout)
    if not tr_files:
        raise DatasetError("every file is held out: nothing to train on")
    if arrays is None:
        tr = build_arrays(tr_files, fc, mc.horizon, mc.dt, stride_s=stride_s, progress=progress)
        ho = (
            build_arrays(ho_files, fc, mc.horizon, mc.dt, stride_s=stride_s, progress=progress)
            if ho_files
            else None
        )
    else:
        tr, ho = split_built(arrays, files, ho_files)
    model, history = train(tr, ho, mc, fc, train_cfg, progress=progress)
    result: dict[str, Any] = {
        "train_files": [file_stem(f) for f in tr_files],
        "holdout_files": [file_stem(f) for f in ho_files],
        "train_samples": len(tr),
        "holdout_samples": len(ho) if ho is not None else 0,
        "train_config": asdict(train_cfg or TrainConfig()),
        "stride_s": stride_s,
        "history": history,
        "final": history[-1]["val"],
    }
    result["checkpoint"] = str(save_checkpoint(out, model, result))
    result["seconds"] = time.perf_counter() - t0
    return result


def plot_history(result: dict[str, Any], path: str | Path) -> Path:
    """Training curves of :func:`train_on_files`' result: training loss and min-over-modes
    ADE per epoch, held-out min ADE and the most likely mode's L2 at 3 s next to constant
    velocity's (PNG)."""
    from hybrid_planner.viz import pyplot, save_figure

    plt = pyplot()
    hist = result["history"]
    ep = [r["epoch"] for r in hist]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.2))
    ax1.plot(ep, [r["train_loss"] for r in hist], label="train loss")
    ax1.plot(ep, [r["train_min_ade"] for r in hist], label="train min ADE [m]")
    if hist and hist[0]["val"] is not None:
        ax1.plot(ep, [r["val"]["min_ade"] for r in hist], label="held-out min ADE [m]")
        last = hist[0]["val"]["l2_times_s"]
        for j, t in enumerate(last):
            ax2.plot(ep, [r["val"]["l2_top1"][j] for r in hist], label=f"most likely, {t:g} s")
            ax2.axhline(hist[0]["val"]["l2_cv"][j], ls="--", lw=0.8, color=f"C{j}")
        ax2.set_title("held-out L2 (dashed: const. velocity)", fontsize=9)
        ax2.set_ylabel("L2 [m]")
        ax2.legend(fontsize=7)
    ax1.set_xlabel("epoch")
    ax2.set_xlabel("epoch")
    ax1.legend(fontsize=7)
    return save_figure(fig, path)
