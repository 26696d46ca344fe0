"""The learned fast pathway: train it, then measure what it changes, on files it never saw.

Usage::

    python -m bench.learning_bench [--data DIR] [--out out/bench] [--epochs 20] [--seed 0]
        [--checkpoint CKPT] [--checkpoint-conditioned CKPT] [--workers 2]
        [--variant kalman_sync] [--end-gap-check]

1. **Train** two generators (``hybrid-planner train``'s code, with and without
   ``--conditioned``) on the files not in ``learning.dataset.HOLDOUT`` (14 of the 21),
   validating on the 7 held out; or use checkpoints trained before (their metadata must
   name ``HOLDOUT`` as the held-out files).
2. **Open loop** on the held-out files' recorded vehicles (``hybrid-planner openloop --only
   holdout``): the planner without learned candidates, with the unconditioned generator's,
   and with the answer-conditioned generator's; each with no slow-pathway answer, and the
   plain and the conditioned planner also with the rule-based reasoner's answer and with the
   hindsight answer (privileged: the meta-actions the driver's future shows). The learned
   generator's most likely mode on its own and constant velocity are scored in the same runs.
3. **Closed loop** on the held-out scenarios (``bench.commonroad_bench``'s ``--variant``,
   default ``kalman_sync``: the slow pathway answers within the cycle, so two runs of the same
   configuration are identical), for the three planners.

Writes ``<out>/learning.json`` (everything), ``<out>/learning.md`` (the tables),
``<out>/learned_train.png`` / ``<out>/learned_conditioned_train.png`` (training curves) and
``<out>/learning_openloop.png``.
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
from hybrid_planner.runners.openloop import run_openloop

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


def sample_arrays(files: list[Path]) -> Any:
    """Every training sample of ``files`` (``hybrid-planner train``'s features, horizon and
    stride), for :func:`learning.train.train_on_files` to split by file."""
    from learning.dataset import STRIDE_S, build_arrays
    from learning.features import FeatureConfig
    from learning.model import ModelConfig

    mc = ModelConfig()
    return build_arrays(files, FeatureConfig(), mc.horizon, mc.dt, stride_s=STRIDE_S)


def parser(doc: str | None) -> argparse.ArgumentParser:
    """The options the learned pathway's benchmarks share."""
    ap = argparse.ArgumentParser(description=" ".join((doc or "").split("\n\n")[0].split()))
    ap.add_argument("--data", default=str(DATA), help="folder with the *.cr.xml scenarios")
    ap.add_argument("--out", default="out/bench", help="output folder")
    ap.add_argument("--epochs", type=int, default=20, help="training epochs")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--workers", type=int, default=2, help="closed-loop processes")
    ap.add_argument("--variant", default="kalman_sync", help="closed-loop planner variant")
    return ap


def _checkpoint(
    args: argparse.Namespace,
    given: str | None,
    name: str,
    conditioned: bool,
    files: list[Path],
    arrays: Any = None,
) -> tuple[Path, dict[str, Any]]:
    """A checkpoint and its training summary: ``given`` (trained before, validated on
    ``HOLDOUT``) or one trained now."""
    from learning.dataset import HOLDOUT
    from learning.model import ModelConfig
    from learning.train import TrainConfig, load_checkpoint, train_on_files

    if given:
        ckpt = Path(given)
        model, meta = load_checkpoint(ckpt)
        if sorted(meta.get("holdout_files", [])) != sorted(HOLDOUT):
            raise SystemExit(f"{ckpt} was not validated on learning.dataset.HOLDOUT")
        if model.model_cfg.conditioned != conditioned:
            raise SystemExit(f"{ckpt}: conditioned is {model.model_cfg.conditioned}")
        return ckpt, meta
    ckpt = Path(args.out) / f"{name}.pt"
    summary = train_on_files(
        files,
        ckpt,
        holdout=HOLDOUT,
        model_cfg=ModelConfig(conditioned=conditioned),
        train_cfg=TrainConfig(epochs=args.epochs, seed=args.seed),
        arrays=arrays,
    )
    return ckpt, summary


def main() -> None:
    from learning.dataset import HOLDOUT
    from learning.train import plot_history

    ap = parser(__doc__)
    ap.add_argument("--checkpoint", help="the unconditioned checkpoint, instead of training it")
    ap.add_argument(
        "--checkpoint-conditioned", help="the answer-conditioned checkpoint, instead of training it"
    )
    ap.add_argument(
        "--end-gap-check",
        action="store_true",
        help="learned.end_gap_check on: drop learned candidates ending too close to a lead",
    )
    args = ap.parse_args()
    root = Path(args.data)
    files = sorted(root.rglob("*.cr.xml"))
    if not files:
        raise SystemExit(f"no scenarios under {args.data}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {
        "holdout": list(HOLDOUT),
        "variant": args.variant,
        "end_gap_check": args.end_gap_check,
        "train": {},
    }
    ckpts = {}
    arrays = None
    if not (args.checkpoint and args.checkpoint_conditioned):  # the samples, built once
        arrays = sample_arrays(files)
    for name, given, cond in (
        ("learned", args.checkpoint, False),
        ("learned_conditioned", args.checkpoint_conditioned, True),
    ):
        ckpts[name], result["train"][name] = _checkpoint(args, given, name, cond, files, arrays)
        plot_history(result["train"][name], out / f"{name}_train.png")
    base = variant_config(args.variant)
    cfgs = {"planner": base}
    for name, ckpt in ckpts.items():
        cfgs[f"planner_{name}"] = dataclasses.replace(
            base,
            learned=dataclasses.replace(
                base.learned, checkpoint=str(ckpt), end_gap_check=args.end_gap_check
            ),
        )
    # open loop: (planner, answer) pairs, every one on the same samples
    runs = [
        ("planner", "none"),
        ("planner", "reasoner"),
        ("planner", "hindsight"),
        ("planner_learned", "none"),
        ("planner_learned_conditioned", "none"),
        ("planner_learned_conditioned", "reasoner"),
        ("planner_learned_conditioned", "hindsight"),
    ]
    ol: dict[str, Any] = {}
    for name, answer in runs:
        got = run_openloop(root, cfgs[name], only=HOLDOUT, answer=answer)
        if got["errors"]:  # a benchmark over fewer files than it says is no benchmark
            raise SystemExit(
                "open loop failed on:\n"
                + "\n".join(f"{e['file']}: {e['error']}" for e in got["errors"])
            )
        ol[f"{name}/{answer}"] = got
    result["openloop"] = {k: v["summary"] for k, v in ol.items()}
    plot_openloop(result["openloop"], out / "learning_openloop.png")
    # closed loop
    held = [f for f in files if f.name.removesuffix(".cr.xml") in set(HOLDOUT)]
    cl = {}
    for name, cfg in cfgs.items():
        table = run_benchmark(held, cfg, workers=args.workers)
        cl[name] = {
            "summary": table["summary"],
            "comfort": comfort(table["scenarios"]),
            "scenarios": closed_loop_rows(table),
        }
    result["closed_loop"] = cl
    (out / "learning.json").write_text(json.dumps(result, indent=1, default=str))
    md = [f"## Open loop, held-out files ({len(held)})", ""]
    md += [
        "| planner | answer | samples | L2 1 / 2 / 3 s [m] | learned alone | constant velocity "
        "| collisions within 3 s | learned chosen |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for key, got in ol.items():
        name, answer = key.split("/")
        s = got["summary"]["all"]
        coll = s["collision_rate_planner"][-1]
        md.append(
            f"| {name} | {answer} | {s['samples']} | {_l2(s, 'planner')} | {_l2(s, 'learned')} "
            f"| {_l2(s, 'cv')} | {coll:.3f} | {s.get('learned_chosen', '-')} |"
        )
    md += ["", f"## Closed loop, held-out scenarios, variant {args.variant}", ""]
    md += [
        "| planner | success+feasible | collision | off-road | jerk rms | lat. acc. rms "
        "| cycle CPU p50 [ms] |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c in cl.items():
        s = c["summary"]
        cpu = s["cycle_cpu_ms_p50_median"] or float("nan")
        md.append(
            f"| {name} | {s['success_and_feasible']}/{s['scenarios']} | {s['collision']} "
            f"| {s['offroad']} | {c['comfort']['jerk_rms']:.2f} "
            f"| {c['comfort']['lat_accel_rms']:.2f} | {cpu:.1f} |"
        )
    names = list(cl)
    md += ["", "| scenario | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for scen in cl["planner"]["scenarios"]:
        md.append(
            f"| {scen} | "
            + " | ".join(_cell(cl[n]["scenarios"].get(scen, {})) for n in names)
            + " |"
        )
    (out / "learning.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


# (label, open-loop run, who in its summary) of the open-loop figure's bars
BARS = (
    ("planner (rule-based)", "planner/none", "planner"),
    ("planner + learned", "planner_learned/none", "planner"),
    ("learned alone", "planner_learned/none", "learned"),
    ("conditioned alone, reasoner's answer", "planner_learned_conditioned/reasoner", "learned"),
    ("conditioned alone, hindsight answer", "planner_learned_conditioned/hindsight", "learned"),
    ("constant velocity", "planner/none", "cv"),
)


def plot_openloop(summaries: dict[str, Any], path: Path) -> Path:
    """Mean L2 per horizon for ``BARS``, over all held-out samples and per data set."""
    from hybrid_planner.viz import pyplot, save_figure

    plt = pyplot()
    groups = [g for g in ("all", "highD", "exiD", "SinD") if g in summaries["planner/none"]]
    hs = summaries["planner/none"]["all"]["horizons_s"]
    fig, axes = plt.subplots(1, len(groups), figsize=(3.6 * len(groups), 3.4), squeeze=False)
    width = 0.8 / len(BARS)
    x = np.arange(len(hs))
    for ax, g in zip(axes[0], groups, strict=True):
        for j, (label, run, who) in enumerate(BARS):
            vals = summaries[run][g][f"l2_{who}"]
            ax.bar(x + (j - (len(BARS) - 1) / 2) * width, vals, width, label=label)
        ax.set_xticks(x, [f"{h:g} s" for h in hs])
        ax.set_title(f"{g} ({summaries['planner/none'][g]['samples']} samples)", fontsize=9)
        ax.set_ylabel("mean L2 [m]")
    axes[0][0].legend(fontsize=6.5)
    fig.suptitle("open loop on the held-out files (python -m bench.learning_bench)", fontsize=10)
    return save_figure(fig, path)


def _l2(summary: dict[str, Any], who: str) -> str:
    vals = summary.get(f"l2_{who}")
    return "-" if vals is None else " / ".join(f"{x:.2f}" for x in vals)


def _cell(r: dict[str, Any]) -> str:
    jerk = r.get("jerk_rms")
    j = "-" if jerk is None or not np.isfinite(jerk) else f"{jerk:.2f}"
    learned = (r.get("chosen_source_counts") or {}).get("learned", 0)
    return f"{r.get('termination')} ({r.get('steps')} steps, jerk {j}, {learned} learned)"


if __name__ == "__main__":
    main()
