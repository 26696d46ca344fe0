"""The learned fast pathway cross-validated over all 21 files: three folds, each file scored
by a generator that never saw it.

Usage::

    python -m bench.learning_cv [--data DIR] [--out out/bench] [--epochs 20] [--seed 0]
        [--workers 2] [--variant kalman_sync]

``FOLDS`` splits the 21 files into three groups of 7 (fold 0 is ``learning.dataset.HOLDOUT``);
each group keeps consecutive pieces of one recording together where it can (the boundaries
between folds still join consecutive SinD / exiD pieces: a vehicle at the end of one file can
be at the start of the next). For each fold an unconditioned generator is trained on the other
14 files (``hybrid-planner train --holdout <fold>``), then

* **open loop** (``hybrid-planner openloop``'s samples, 20 per file) on the fold's files with
  the planner with and without its learned candidates;
* **closed loop** (``bench.commonroad_bench``'s ``--variant``) on the fold's scenarios, with and
  without.

The folds' rows are pooled: every figure is over all 21 files. Writes
``<out>/learning_cv.json`` and ``<out>/learning_cv.md``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from bench.commonroad_bench import comfort, variant_config
from bench.learning_bench import closed_loop_rows, parser, sample_arrays
from hybrid_planner.runners.benchmark import run_benchmark, summarize
from hybrid_planner.runners.openloop import HORIZONS_S, run_openloop, summary_table
from hybrid_planner.runners.openloop import summarize as summarize_openloop
from learning.dataset import HOLDOUT

FOLDS: tuple[tuple[str, ...], ...] = (
    HOLDOUT,
    (
        "DEU_LocationALower43-1_431805_T-1880",
        "DEU_LocationAUpper26-1_261805_T-1880",
        "DEU_AachenBrand-1_431353_T-1428",
        "DEU_AachenBrand-1_431579_T-1654",
        "CHN_SIND-831_1_T-75",
        "CHN_SIND-831_75_T-150",
        "CHN_SIND-831_150_T-225",
    ),
    (
        "DEU_LocationAUpper26-1_261955_T-2030",
        "DEU_LocationAUpper26-1_262105_T-2180",
        "DEU_AachenBrand-1_431654_T-1729",
        "DEU_AachenBrand-1_431729_T-1804",
        "CHN_SIND-831_225_T-300",
        "CHN_SIND-831_300_T-375",
        "CHN_SIND-831_376_T-451",
    ),
)


def folded_files(root: Path) -> list[Path]:
    """The ``*.cr.xml`` files under ``root`` (sorted), which ``FOLDS`` must cover exactly
    (SystemExit otherwise: a cross-validation over other files is no cross-validation)."""
    from learning.dataset import file_stem

    files = sorted(root.rglob("*.cr.xml"))
    if sorted(s for fold in FOLDS for s in fold) != sorted(file_stem(f) for f in files):
        raise SystemExit(f"the folds do not cover the files under {root} exactly")
    return files


def main() -> None:
    from learning.dataset import file_stem
    from learning.train import TrainConfig, train_on_files

    args = parser(__doc__).parse_args()
    root = Path(args.data)
    files = folded_files(root)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    base = variant_config(args.variant)
    rows: dict[str, list[dict[str, Any]]] = {"planner": [], "planner_learned": []}
    cl_rows: dict[str, list[dict[str, Any]]] = {"planner": [], "planner_learned": []}
    folds_out = []
    arrays = sample_arrays(files)  # built once, split per fold
    for i, fold in enumerate(FOLDS):
        ckpt = out / f"learned_fold{i}.pt"
        trained = train_on_files(
            files,
            ckpt,
            holdout=fold,
            train_cfg=TrainConfig(epochs=args.epochs, seed=args.seed),
            arrays=arrays,
        )
        learned = dataclasses.replace(
            base, learned=dataclasses.replace(base.learned, checkpoint=str(ckpt))
        )
        held = [f for f in files if file_stem(f) in set(fold)]
        for name, cfg in (("planner", base), ("planner_learned", learned)):
            got = run_openloop(root, cfg, only=fold)
            if got["errors"]:
                raise SystemExit(f"open loop failed: {got['errors']}")
            rows[name] += got["rows"]
            cl_rows[name] += run_benchmark(held, cfg, workers=args.workers)["scenarios"]
        folds_out.append(
            {"fold": list(fold), "train": {k: v for k, v in trained.items() if k != "history"}}
        )
    result: dict[str, Any] = {"variant": args.variant, "folds": folds_out}
    result["openloop"] = {k: summarize_openloop(v, HORIZONS_S) for k, v in rows.items()}
    result["closed_loop"] = {
        k: {
            "summary": summarize(v, base.prediction.method)["summary"],
            "comfort": comfort(v),
            "scenarios": closed_loop_rows({"scenarios": v}),
        }
        for k, v in cl_rows.items()
    }
    (out / "learning_cv.json").write_text(json.dumps(result, indent=1, default=str))
    md = ["## Open loop, all 21 files, each scored by a generator that never saw it", ""]
    for name in rows:
        md += [f"{name}:", "", summary_table({"summary": {"all": result["openloop"][name]}}), ""]
    md += [f"## Closed loop, all 21 scenarios, variant {args.variant}", ""]
    md += ["| planner | success+feasible | collision | off-road | jerk rms | lat. acc. rms |"]
    md += ["|---|---|---|---|---|---|"]
    for name, c in result["closed_loop"].items():
        s = c["summary"]
        md.append(
            f"| {name} | {s['success_and_feasible']}/{s['scenarios']} | {s['collision']} "
            f"| {s['offroad']} | {c['comfort']['jerk_rms']:.2f} "
            f"| {c['comfort']['lat_accel_rms']:.2f} |"
        )
    (out / "learning_cv.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
