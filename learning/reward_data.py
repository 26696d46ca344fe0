"""Training data for the learned reward head (:mod:`learning.reward_head`): the rule-based
planner's candidates on recorded traffic, scored as predicted and in hindsight.

Every sample is built as the open-loop evaluation builds it
(:class:`hybrid_planner.runners.openloop.RecordedFile`: a recorded vehicle as the ego at one
step, the others as recorded then, with their history only). The planner plans that scene
once, as in ``hybrid-planner openloop`` (a new planner per sample, the vehicle's speed as its
cruise speed, no slow pathway), and every one of its K candidates gets two rewards, the paper's
``F`` (:func:`hybrid_planner.reward.combine`) with the same inputs but for the agents:

* ``f_pred``: against the agents as the planner **predicted** them (what it ranked by);
* ``f_true``: against the agents as they were **recorded** over the horizon (hindsight:
  known only afterwards; the recorded others do not react to the planned ego, so this is the
  reward of the plan in the world where the vehicle did what the recording shows).

Only the agent terms of F (collision, agent clearance) differ between the two, so the head
learns the residual ``f_true - f_pred`` and its Laplace scale. The planner's own Laplace scale
(``PlanResult.uncertainty``, the spread of F under its prediction's covariance) is kept as
``b_rule``, the baseline the learned scale is compared with.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from hybrid_planner.config import PlannerConfig
from hybrid_planner.geometry import to_frame
from hybrid_planner.reward import RewardConfig, RewardInputs, RewardTerm, combine, reward_terms
from hybrid_planner.types import VULNERABLE_KINDS, wrap_angle
from learning.dataset import DatasetError, file_stem, load_npz, save_npz
from learning.features import FeatureConfig, encode_scene

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

SCENE_KEYS = ("ego", "agents", "agents_mask", "map", "map_mask")
CANDIDATE_KEYS = (
    "cand_states",  # (K, T+1, 4) the candidates' centre states in the ego frame [m, rad, m/s]
    "cand_mask",  # (K,) a usable candidate in this slot (padded slots False)
    "agent_terms",  # (K, 2) raw collision and agent-clearance terms as predicted
    "agent_terms_true",  # (K, 2) the same against the recorded agents
    "contact_rear",  # (K,) its first overlap with a recorded agent is with one behind the ego
    "f_pred",  # (K,) F against the predicted agents
    "f_true",  # (K,) F against the recorded agents (hindsight)
    "b_rule",  # (K,) the planner's Laplace scale of F
    "rank_score",  # (K,) the planner's ranking score (-inf where unusable)
)
AGENT_TERMS = (RewardTerm.COLLISION, RewardTerm.AGENT_CLEARANCE)
MAX_CANDIDATES = 32  # K slots per sample (the default planner proposes 15-25)
DEFAULT_STRIDE_S = 1.0  # [s] between two samples of one vehicle
DEFAULT_MAX_PER_FILE = 300


def recorded_boxes(
    others: FloatArray, others_valid: BoolArray, dt_file: float, horizon: int, dt: float
) -> tuple[FloatArray, BoolArray]:
    """The recorded others' boxes at the planner's steps.

    Args:
        others: ``(F+1, M, 5)`` boxes at ``dt_file`` [s], row 0 = now
            (:attr:`RecordedSample.others`).
        others_valid: ``(F+1, M)``.
        horizon, dt: the planner's T and step [s].

    Returns:
        ``(T+1, M, 5)`` boxes (x, y, yaw linear between recorded rows, the yaw the shorter way
        round; sizes as now) and ``(T+1, M)`` validity (both rows around a time recorded).

    Raises:
        ValueError: the recording is shorter than ``T dt``.
    """
    others = np.asarray(others, dtype=np.float64)
    n_rows = others.shape[0]
    t = np.arange(horizon + 1, dtype=np.float64) * dt
    u = t / dt_file
    if u[-1] > n_rows - 1 + 1e-9:
        raise ValueError(
            f"the recording covers {(n_rows - 1) * dt_file:.2f} s, the horizon {t[-1]:.2f} s"
        )
    u = np.minimum(u, n_rows - 1)
    # a time on a recorded row (to 1e-9 rows) is that row alone: both neighbours are that row
    on_row = np.abs(u - np.round(u)) < 1e-9
    i = np.where(on_row, np.round(u), np.floor(u)).astype(np.int64)
    j = np.where(on_row, i, np.minimum(i + 1, n_rows - 1))
    f = np.where(on_row, 0.0, u - i)[:, None]
    a, b = others[i], others[j]
    out = a.copy()
    out[..., :2] = a[..., :2] + f[..., None] * (b[..., :2] - a[..., :2])
    out[..., 2] = wrap_angle(a[..., 2] + f * wrap_angle(b[..., 2] - a[..., 2]))
    valid = others_valid[i] & others_valid[j]
    out[~valid] = np.nan
    out[..., 3:] = others[0][None, :, 3:]
    return out, valid


def hindsight_inputs(
    inputs: RewardInputs, boxes: FloatArray, valid: BoolArray, vulnerable: BoolArray
) -> RewardInputs:
    """``inputs`` with the agents replaced by ``boxes (T+1, M, 5)`` / ``valid (T+1, M)``
    (their ``vulnerable (M,)`` flags)."""
    return replace(inputs, agent_boxes=boxes, agent_valid=valid, agent_vulnerable=vulnerable)


def rear_contacts(
    states: FloatArray, length: float, width: float, boxes: FloatArray, valid: BoolArray
) -> NDArray[np.bool_]:
    """``(K,)``: whether each candidate's first overlap with a recorded agent (the earliest
    step, then the nearest agent) is with one whose centre is behind the ego's, in the ego's
    frame at that step (a follower driving into a plan slower than the recording: the
    recorded agents do not react). False for a candidate without an overlap.

    Args:
        states: ``(K, T+1, 4)`` centre states; ``length``, ``width`` [m] the ego's box.
        boxes, valid: ``(T+1, M, 5)`` / ``(T+1, M)`` the recorded agents
            (:func:`recorded_boxes`).
    """
    from solvers.collision import boxes_collide, state_boxes

    k_n = states.shape[0]
    out = np.zeros(k_n, dtype=bool)
    if boxes.shape[1] == 0:
        return out
    safe = np.where(valid[..., None], boxes, np.array([0.0, 0.0, 0.0, 1.0, 1.0]))
    hit = boxes_collide(state_boxes(states, length, width), safe, valid)  # (K, T+1, M)
    for k in np.flatnonzero(hit.any(axis=(1, 2))):
        t = int(np.flatnonzero(hit[k].any(axis=1))[0])
        ms = np.flatnonzero(hit[k, t])
        local = to_frame(boxes[t, ms, :2], states[k, t, :2], float(states[k, t, 2]))
        nearest = int(np.argmin(np.hypot(local[:, 0], local[:, 1])))
        out[k] = bool(local[nearest, 0] < 0.0)
    return out


def rewards_in_hindsight(
    states: FloatArray,
    predicted: RewardInputs,
    recorded: RewardInputs,
    config: RewardConfig,
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """``(f_pred (K,), f_true (K,), agent_terms (K, 2), agent_terms_true (K, 2))``: F of
    ``states (K, T+1, 4)`` with the predicted and with the recorded agents, and the raw agent
    terms (``AGENT_TERMS``) of both."""
    t_pred = reward_terms(states, predicted, config)
    t_true = reward_terms(states, recorded, config)
    cols = list(AGENT_TERMS)
    return combine(t_pred, config), combine(t_true, config), t_pred[:, cols], t_true[:, cols]


@dataclass
class RewardArrays:
    """Stacked samples: the scene features of :func:`learning.features.encode_scene` and the
    per-candidate arrays of ``CANDIDATE_KEYS`` with leading ``(N,)`` / ``(N, K)`` axes, and
    per sample the ``file`` (stem), ``obstacle_id``, ``time_step`` and the planner's
    ``chosen`` candidate."""

    data: dict[str, NDArray[Any]]
    file: NDArray[np.str_]
    obstacle_id: NDArray[np.int64]
    time_step: NDArray[np.int64]
    chosen: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.chosen.shape[0])

    def subset(self, mask: NDArray[np.bool_]) -> RewardArrays:
        return RewardArrays(
            {k: v[mask] for k, v in self.data.items()},
            self.file[mask],
            self.obstacle_id[mask],
            self.time_step[mask],
            self.chosen[mask],
        )

    def save(self, path: str | Path) -> Path:
        return save_npz(
            path,
            {
                "file_stem": self.file,
                "obstacle_id": self.obstacle_id,
                "time_step": self.time_step,
                "chosen": self.chosen,
                **self.data,
            },
        )

    @staticmethod
    def load(path: str | Path) -> RewardArrays:
        keys = (*SCENE_KEYS, *CANDIDATE_KEYS)
        z = load_npz(path, (*keys, "file_stem", "obstacle_id", "time_step", "chosen"))
        return RewardArrays(
            {k: z[k] for k in keys}, z["file_stem"], z["obstacle_id"], z["time_step"], z["chosen"]
        )


def to_ego_frame(states: FloatArray, origin: FloatArray) -> FloatArray:
    """Centre states ``(..., 4)`` in the frame of ``origin (>=3,)`` (x, y, yaw): positions
    rotated and shifted, yaw relative, speed as is."""
    out = np.array(states, dtype=np.float64)
    out[..., :2] = to_frame(out[..., :2], origin[:2], float(origin[2]))
    out[..., 2] = wrap_angle(out[..., 2] - origin[2])
    return out


def build_reward_arrays(
    files: Sequence[str | Path],
    feature_cfg: FeatureConfig,
    config: PlannerConfig | None = None,
    *,
    stride_s: float = DEFAULT_STRIDE_S,
    max_samples_per_file: int | None = DEFAULT_MAX_PER_FILE,
    progress: bool = True,
) -> RewardArrays:
    """The samples of ``files`` (module docstring).

    Args:
        files: CommonRoad scenario files.
        feature_cfg: what the head's scene encoder sees.
        config: the planner (default :func:`hybrid_planner.runners.openloop.open_loop_config`
            of the default configuration: no slow pathway, no learned checkpoint).
        stride_s: [s] between two samples of one vehicle.
        max_samples_per_file: cap per file (spread evenly), None: all.
        progress: a tqdm bar over the files.

    Raises:
        DatasetError: no files, or no sample in any of them.
        ScenarioFileError: a missing or malformed file.
    """
    from hybrid_planner.runners.openloop import RecordedFile, open_loop_config, sample_planner

    if not files:
        raise DatasetError("no scenario files given")
    cfg = open_loop_config(config)
    horizon = cfg.fast.steps
    dt = cfg.fast.dt
    scene_cols: dict[str, list[NDArray[Any]]] = {k: [] for k in SCENE_KEYS}
    cand_cols: dict[str, list[NDArray[Any]]] = {k: [] for k in CANDIDATE_KEYS}
    meta: list[tuple[str, int, int, int]] = []
    for f in tqdm(list(files), desc="reward samples", disable=not progress):
        rec_file = RecordedFile(f, horizon * dt)
        for smp in rec_file.samples(stride_s, max_samples_per_file):
            rec = rec_file.build(smp, cfg.vehicle)
            if rec is None:
                continue
            scene = rec.scene
            planner = sample_planner(cfg, scene.ego)
            try:
                result = planner.plan(scene)
                predicted = planner.last_reward_inputs
            finally:
                planner.close()
            assert predicted is not None
            boxes, valid = recorded_boxes(rec.others, rec.others_valid, rec_file.dt, horizon, dt)
            vulnerable = np.isin(scene.agents.kinds, VULNERABLE_KINDS)
            recorded = hindsight_inputs(predicted, boxes, valid, vulnerable)
            states = result.candidates.states
            f_pred, f_true, agent_terms, agent_true = rewards_in_hindsight(
                states, predicted, recorded, cfg.reward
            )
            usable = np.isfinite(result.scores)
            k = min(states.shape[0], MAX_CANDIDATES)
            row = {
                "cand_states": np.zeros((MAX_CANDIDATES, horizon + 1, 4)),
                "cand_mask": np.zeros(MAX_CANDIDATES, dtype=bool),
                "agent_terms": np.zeros((MAX_CANDIDATES, len(AGENT_TERMS))),
                "agent_terms_true": np.zeros((MAX_CANDIDATES, len(AGENT_TERMS))),
                "contact_rear": np.zeros(MAX_CANDIDATES, dtype=bool),
                "f_pred": np.zeros(MAX_CANDIDATES),
                "f_true": np.zeros(MAX_CANDIDATES),
                "b_rule": np.zeros(MAX_CANDIDATES),
                "rank_score": np.full(MAX_CANDIDATES, -np.inf),
            }
            row["cand_states"][:k] = to_ego_frame(states[:k], scene.ego.state)
            row["cand_mask"][:k] = usable[:k]
            row["agent_terms"][:k] = agent_terms[:k]
            row["agent_terms_true"][:k] = agent_true[:k]
            row["contact_rear"][:k] = rear_contacts(
                states[:k], scene.ego.length, scene.ego.width, boxes, valid
            )
            row["f_pred"][:k] = f_pred[:k]
            row["f_true"][:k] = f_true[:k]
            row["b_rule"][:k] = result.uncertainty[:k]
            row["rank_score"][:k] = result.scores[:k]
            if not row["cand_mask"].any():
                continue  # (the braking fallback: nothing to rank)
            enc = encode_scene(scene, feature_cfg)
            for key in SCENE_KEYS:
                scene_cols[key].append(enc[key])
            for key in CANDIDATE_KEYS:
                arr = row[key]
                cand_cols[key].append(arr.astype(np.float32) if arr.dtype.kind == "f" else arr)
            chosen = result.chosen if 0 <= result.chosen < k else -1
            meta.append((file_stem(f), smp.obstacle_id, smp.time_step, chosen))
    if not meta:
        raise DatasetError(f"no sample in {len(files)} file(s)")
    data = {k: np.stack(v) for k, v in scene_cols.items()}
    data.update({k: np.stack(v) for k, v in cand_cols.items()})
    return RewardArrays(
        data,
        np.array([m[0] for m in meta]),
        np.array([m[1] for m in meta], dtype=np.int64),
        np.array([m[2] for m in meta], dtype=np.int64),
        np.array([m[3] for m in meta], dtype=np.int64),
    )
