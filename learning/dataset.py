"""Training data for the learned fast pathway from recorded CommonRoad traffic.

Every recorded vehicle (car, truck, bus, motorcycle) at every ``stride_s`` of its recording is
a sample, exactly as the open-loop evaluation builds them
(:class:`hybrid_planner.runners.openloop.RecordedFile`: the vehicle as the ego with its
recorded history, acceleration and steering estimate, the others as recorded now, the lanes
and lights, the shortest route to its last recorded lanelet, no goal). The input is
:func:`learning.features.encode_scene` of that scene; the target is what the vehicle did next,
its centre positions in its own frame at the planner's steps (:func:`learning.features.
future_targets`). Each sample also carries its conditioning labels (:mod:`learning.labels`):
the meta-actions the driver's future shows (``meta``), and the rule-based reasoner's planning
state (``state``) and meta-actions (``meta_reasoner``) for the scene.

Files are split **by file**, never by sample: the samples of one file share vehicles and
seconds. ``HOLDOUT`` names the files held out from training by default; neighbouring SinD and
exiD files are consecutive pieces of one recording, so a held-out file's first seconds can
share vehicles with the training file before it (the held-out ones are chosen to be the
recordings' last pieces or ones with a gap before them, see ``docs/learning.md``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from learning.features import FeatureConfig, encode_scene, future_targets
from learning.labels import encode_conditioning, feedback_conditioning, hindsight_actions
from solvers.dynamics import VehicleParams

FloatArray = NDArray[np.float64]

# held out from training by default (docs/learning.md: why these)
HOLDOUT = (
    "DEU_LocationAUpper26-1_263008_T-3083",
    "DEU_LocationAUpper26-1_263685_T-3760",
    "DEU_AachenBrand-1_431052_T-1127",
    "DEU_AachenBrand-1_431880_T-1955",
    "CHN_SIND-831_451_T-526",
    "CHN_SIND-831_526_T-601",
    "CHN_SIND-831_601_T-676",
)
STRIDE_S = 0.2  # [s] default time between two samples of one vehicle (every highD / exiD step)
KEYS = (
    "ego",
    "agents",
    "agents_mask",
    "map",
    "map_mask",
    "target",
    "meta",  # hindsight meta-actions (learning.labels), multi-hot
    "state",  # the rule-based reasoner's planning state
    "cond",  # 1: the sample has an answer (always, in a built data set)
    "meta_reasoner",  # the rule-based reasoner's meta-actions, multi-hot
)


class DatasetError(ValueError):
    """A data set that cannot be built or read (no files, a malformed cache)."""


@dataclass
class Arrays:
    """Stacked samples: the feature arrays of :func:`encode_scene` with a leading ``(N,)``
    axis, ``target (N, T, 2)`` [m], and per sample the ``file`` (stem), ``obstacle_id`` and
    ``time_step``."""

    data: dict[str, NDArray[Any]]
    file: NDArray[np.str_]
    obstacle_id: NDArray[np.int64]
    time_step: NDArray[np.int64]

    def __len__(self) -> int:
        return int(self.data["target"].shape[0])

    def subset(self, mask: NDArray[np.bool_]) -> Arrays:
        return Arrays(
            {k: v[mask] for k, v in self.data.items()},
            self.file[mask],
            self.obstacle_id[mask],
            self.time_step[mask],
        )

    def save(self, path: str | Path) -> Path:
        return save_npz(
            path,
            {
                "file_stem": self.file,
                "obstacle_id": self.obstacle_id,
                "time_step": self.time_step,
                **self.data,
            },
        )

    @staticmethod
    def load(path: str | Path) -> Arrays:
        z = load_npz(path, (*KEYS, "file_stem", "obstacle_id", "time_step"))
        return Arrays({k: z[k] for k in KEYS}, z["file_stem"], z["obstacle_id"], z["time_step"])


def save_npz(path: str | Path, arrays: dict[str, NDArray[Any]]) -> Path:
    """``arrays`` as one compressed ``.npz`` (parent folders made); the path written (numpy
    appends ``.npz`` to a name without it)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    # (numpy's stub types savez_compressed's keyword arrays as its allow_pickle flag)
    np.savez_compressed(p, **arrays)  # type: ignore[arg-type]
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


def load_npz(path: str | Path, need: Sequence[str]) -> Any:
    """The ``.npz`` archive at ``path`` (no pickles) holding at least the arrays ``need``.

    Raises:
        DatasetError: a missing file, not an ``.npz`` archive, or arrays missing.
    """
    try:
        z = np.load(Path(path), allow_pickle=False)
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such file")
    except (ValueError, OSError) as exc:
        raise DatasetError(f"{path}: not a data set ({exc})")
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise DatasetError(f"{path}: not a data set (one array, not an .npz archive)")
    missing = [k for k in need if k not in z.files]
    if missing:
        raise DatasetError(f"{path}: missing arrays {missing}")
    return z


class _FileSplit(Protocol):
    file: NDArray[np.str_]

    def subset(self, mask: NDArray[np.bool_]) -> Any: ...


SplitT = TypeVar("SplitT", bound=_FileSplit)


def split_built(
    arrays: SplitT, files: Sequence[str | Path], held_files: Sequence[str | Path]
) -> tuple[SplitT, SplitT | None]:
    """``(train, held_out)`` of samples built before for ``files`` (an :class:`Arrays` or a
    :class:`learning.reward_data.RewardArrays`), split by the stems of ``held_files``;
    ``held_out`` None when none is held out.

    Raises:
        DatasetError: samples of a file that is not among ``files``.
    """
    unknown = sorted(set(arrays.file.tolist()) - {file_stem(f) for f in files})
    if unknown:
        raise DatasetError(f"arrays: samples of files not given: {unknown}")
    held = np.isin(arrays.file, [file_stem(f) for f in held_files])
    return arrays.subset(~held), (arrays.subset(held) if held_files else None)


def file_stem(path: str | Path) -> str:
    """``DEU_..._T-1880`` of ``.../DEU_..._T-1880.cr.xml``."""
    name = Path(path).name
    return name[: -len(".cr.xml")] if name.endswith(".cr.xml") else Path(path).stem


def split_files(
    files: Sequence[str | Path], holdout: Sequence[str] = HOLDOUT
) -> tuple[list[Path], list[Path]]:
    """``(train, held_out)``: files whose stem is in ``holdout`` are held out."""
    held = set(holdout)
    train = [Path(f) for f in files if file_stem(f) not in held]
    test = [Path(f) for f in files if file_stem(f) in held]
    return train, test


def build_arrays(
    files: Sequence[str | Path],
    feature_cfg: FeatureConfig,
    horizon: int,
    dt: float,
    vehicle: VehicleParams | None = None,
    *,
    stride_s: float = STRIDE_S,
    max_samples_per_file: int | None = None,
    progress: bool = True,
) -> Arrays:
    """The samples of ``files`` (module docstring).

    Args:
        files: CommonRoad scenario files.
        feature_cfg: what the encoder sees.
        horizon, dt: the planner's T and step [s]; ``horizon * dt`` must be a multiple of each
            file's step.
        vehicle: the planner's vehicle (steering estimate's wheelbase and range), default
            BMW 320i.
        stride_s: [s] between two samples of one vehicle.
        max_samples_per_file: cap per file (spread evenly), None: all.
        progress: a tqdm bar over the files.

    Raises:
        DatasetError: no files, or no sample in any of them.
        ScenarioFileError: a missing or malformed file.
    """
    from hybrid_planner.runners.openloop import RecordedFile, reasoner_feedback

    if not files:
        raise DatasetError("no scenario files given")
    veh = vehicle or VehicleParams()
    future_s = horizon * dt
    if not (math.isfinite(future_s) and future_s > 0):
        raise DatasetError(f"horizon * dt must be > 0, got {future_s}")
    cols: dict[str, list[NDArray[Any]]] = {k: [] for k in KEYS}
    meta_file: list[str] = []
    meta_obs: list[int] = []
    meta_k: list[int] = []
    for f in tqdm(list(files), desc="samples", disable=not progress):
        rec_file = RecordedFile(f, future_s)
        for smp in rec_file.samples(stride_s, max_samples_per_file):
            rec = rec_file.build(smp, veh)
            if rec is None:
                continue
            enc = encode_scene(rec.scene, feature_cfg)
            target, _ = future_targets(rec.truth, rec_file.dt, horizon, dt)
            # the reasoner's answer as the planner gets it (parsed, checked; no answer where
            # the checks reject it): its planning state with the hindsight meta-actions, and
            # its own meta-actions
            reasoner = feedback_conditioning(reasoner_feedback(rec.scene, future_s))
            enc.update(encode_conditioning(hindsight_actions(rec.scene, rec.truth), None))
            enc["state"] = reasoner["state"]
            enc["meta_reasoner"] = reasoner["meta"]
            enc["target"] = target.astype(np.float32)
            for k, v in enc.items():
                cols[k].append(v)
            meta_file.append(file_stem(f))
            meta_obs.append(smp.obstacle_id)
            meta_k.append(smp.time_step)
    if not meta_file:
        raise DatasetError(f"no sample in {len(files)} file(s)")
    return Arrays(
        {k: np.stack(v) for k, v in cols.items()},
        np.array(meta_file),
        np.array(meta_obs, dtype=np.int64),
        np.array(meta_k, dtype=np.int64),
    )
