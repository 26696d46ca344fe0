"""The learned fast pathway: train it, then measure what it changes, on files it never saw.

Usage::

    python -m bench.learning_bench [--data DIR] [--out out/bench] [--epochs 20] [--seed 0]
        [--checkpoint CKPT] [--workers 2] [--variant kalman_sync]

1. **Train** (``hybrid-planner train``'s code) on the files not in
   ``learning.dataset.HOLDOUT`` (14 of the 21), validating on the 7 held out; or, with
   ``--checkpoint``, use a checkpoint trained before (its metadata must name the held-out
   files it was validated on, which must be ``HOLDOUT``).
2. **Open loop** on the held-out files' recorded vehicles (``hybrid-planner openloop --only
   holdout``): the planner without and with the learned candidates, the learned generator's
   most likely mode on its own, and constant velocity, scored in the same run.
3. **Closed loop** on the held-out scenarios (``bench.commonroad_bench``'s ``--variant``,
   default ``kalman_sync``: the slow pathway answers within the cycle, so two runs of the same
   configuration are identical): without and with the learned candidates.

Writes ``<out>/learning.json`` (everything), ``<out>/learning.md`` (the tables),
``<out>/learning_train.png`` (training curves) and ``<out>/learning_openloop.png``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from bench.commonroad_bench import comfort, variant_config
from hybrid_planner.runners.benchmark import run_benchmark
from hybrid_planner.runners.openloop import plot_summary, run_openloop, summary_table

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "commonroad"


def closed_loop_rows(table: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per scenario: outcome, steps, comfort, and the cycles per source of the chosen
    candidate."""
    out = {}
    for r in table["scenarios"]:
        out[r["scenario"]] = {
            k: r.get(k)
            for k in (
                "success",
                "termination",
                "steps",
                "jerk_rms",
                "lat_accel_rms",
                "chosen_source_counts",
            )
        }
    return out


def main() -> None:
    from learning.dataset import HOLDOUT
    from learning.train import TrainConfig, load_checkpoint, plot_history, train_on_files

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(DATA), help="folder with the *.cr.xml scenarios")
    ap.add_argument("--out", default="out/bench", help="output folder")
    ap.add_argument("--epochs", type=int, default=20, help="training epochs")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--checkpoint", help="use this checkpoint instead of training one")
    ap.add_argument("--workers", type=int, default=2, help="closed-loop processes")
    ap.add_argument("--variant", default="kalman_sync", help="closed-loop planner variant")
    args = ap.parse_args()
    root = Path(args.data)
    files = sorted(root.rglob("*.cr.xml"))
    if not files:
        raise SystemExit(f"no scenarios under {args.data}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"holdout": list(HOLDOUT), "variant": args.variant}
    if args.checkpoint:
        ckpt = Path(args.checkpoint)
        _, meta = load_checkpoint(ckpt)
        if sorted(meta.get("holdout_files", [])) != sorted(HOLDOUT):
            raise SystemExit(f"{ckpt} was not validated on learning.dataset.HOLDOUT")
        result["train"] = {k: v for k, v in meta.items() if k != "history"}
        result["train"]["history"] = meta.get("history", [])
    else:
        ckpt = out / "learned.pt"
        result["train"] = train_on_files(
            files, ckpt, holdout=HOLDOUT, train_cfg=TrainConfig(epochs=args.epochs, seed=args.seed)
        )
    plot_history(result["train"], out / "learning_train.png")
    base = variant_config(args.variant)
    learned = dataclasses.replace(
        base, learned=dataclasses.replace(base.learned, checkpoint=str(ckpt))
    )
    # open loop
    ol_base = run_openloop(root, base, only=HOLDOUT)
    ol_learned = run_openloop(root, learned, only=HOLDOUT)
    failed = ol_base["errors"] + ol_learned["errors"]
    if failed:  # a benchmark over fewer files than it says is no benchmark
        raise SystemExit(
            "open loop failed on:\n" + "\n".join(f"{e['file']}: {e['error']}" for e in failed)
        )
    result["openloop"] = {"planner": ol_base["summary"], "planner_learned": ol_learned["summary"]}
    plot_summary(ol_learned, out / "learning_openloop.png")
    # closed loop
    held = [f for f in files if f.name.removesuffix(".cr.xml") in set(HOLDOUT)]
    cl = {}
    for name, cfg in (("planner", base), ("planner_learned", learned)):
        table = run_benchmark(held, cfg, workers=args.workers)
        cl[name] = {
            "summary": table["summary"],
            "comfort": comfort(table["scenarios"]),
            "scenarios": closed_loop_rows(table),
        }
    result["closed_loop"] = cl
    (out / "learning.json").write_text(json.dumps(result, indent=1, default=str))
    md = [f"## Open loop, held-out files ({len(held)})", "", "without learned candidates:", ""]
    md += [summary_table(ol_base), "", "with learned candidates:", "", summary_table(ol_learned)]
    md += ["", f"## Closed loop, held-out scenarios, variant {args.variant}", ""]
    md += ["| planner | success+feasible | collision | off-road | jerk rms | lat. acc. rms |"]
    md += ["|---|---|---|---|---|---|"]
    for name, c in cl.items():
        s = c["summary"]
        md.append(
            f"| {name} | {s['success_and_feasible']}/{s['scenarios']} | {s['collision']} "
            f"| {s['offroad']} | {c['comfort']['jerk_rms']:.2f} "
            f"| {c['comfort']['lat_accel_rms']:.2f} |"
        )
    md += ["", "| scenario | without | with |", "|---|---|---|"]
    for scen, r0 in cl["planner"]["scenarios"].items():
        r1 = cl["planner_learned"]["scenarios"].get(scen, {})
        md.append(f"| {scen} | {_cell(r0)} | {_cell(r1)} |")
    (out / "learning.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


def _cell(r: dict[str, Any]) -> str:
    jerk = r.get("jerk_rms")
    j = "-" if jerk is None or not np.isfinite(jerk) else f"{jerk:.2f}"
    learned = (r.get("chosen_source_counts") or {}).get("learned", 0)
    return f"{r.get('termination')} ({r.get('steps')} steps, jerk {j}, {learned} learned)"


if __name__ == "__main__":
    main()
