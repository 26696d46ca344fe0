"""The learned reward head's Laplace scale against the planner's own, cross-validated over the
21 files, and the switch it drives in closed loop.

Usage::

    python -m bench.reward_head_bench [--data DIR] [--out out/bench] [--epochs 10] [--seed 0]
        [--workers 2] [--variant kalman_sync] [--no-closed-loop]

* **Data** (:func:`learning.reward_data.build_reward_arrays`, built once): the rule-based
  planner plans every recorded vehicle of every file once per second (at most 300 samples per
  file), as ``hybrid-planner openloop`` does; each candidate's F against the predicted and
  against the recorded agents.
* **Open loop, cross-validated** (the folds of :mod:`bench.learning_cv`): for each fold a head
  is trained on the other 14 files (``hybrid-planner train --stage reward --holdout <fold>``)
  and predicts the fold's candidates; the folds' predictions are pooled and scored
  (:func:`learning.reward_head.evaluate_predictions`): Laplace NLL, MAE, interval coverage
  and rank correlation with the error for the learned scale, the planner's rule scale and a
  constant scale (fitted per fold on its training files); how well the chosen plan's scale
  flags the samples where that plan turned out badly (ROC AUC); what the corrected ranking
  would choose.
* **Closed loop** (``bench.commonroad_bench``'s ``--variant``) on all 21 scenarios, each with
  the head of the fold that held it out: the planner with its own uncertainty and with the
  learned one (``learned.reward_checkpoint``): outcomes, comfort, slow-pathway calls and the
  switch's reasons.

Writes ``<out>/reward_head.json``, ``<out>/reward_head.md`` and ``<out>/reward_head.png``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from bench.commonroad_bench import comfort, variant_config
from bench.learning_bench import closed_loop_rows, parser
from bench.learning_cv import FOLDS, folded_files
from hybrid_planner.runners.benchmark import run_benchmark, summarize

METHODS = ("learned", "rule", "constant")
COLORS = {"learned": "C1", "rule": "C0", "constant": "C2"}  # the same in both panels


def _switch_counts(table: dict[str, Any]) -> dict[str, Any]:
    """Slow-pathway calls and switch reasons summed over a benchmark table's scenarios."""
    calls = cycles = 0
    reasons: dict[str, int] = {}
    for r in table["scenarios"]:
        calls += int(r.get("slow_calls", 0))
        cycles += int(r.get("steps", 0))
        for k, v in (r.get("switch_reasons") or {}).items():
            reasons[k] = reasons.get(k, 0) + int(v)
    return {"slow_calls": calls, "cycles": cycles, "switch_reasons": dict(sorted(reasons.items()))}


def plot(pooled: dict[str, Any], reliability: dict[str, list[float]], path: Path) -> Path:
    """Two panels: the empirical coverage of the central Laplace intervals against their
    nominal level per method, and the ROC AUCs of the flags."""
    from hybrid_planner.viz import pyplot, save_figure

    plt = pyplot()
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4))
    levels = reliability["levels"]
    for m in METHODS:
        ax1.plot(levels, reliability[m], marker="o", ms=3, label=m, color=COLORS[m])
    ax1.plot([0, 1], [0, 1], "k--", lw=0.8)
    ax1.set_xlabel("nominal coverage of the central interval")
    ax1.set_ylabel("empirical coverage")
    ax1.set_title("Laplace intervals of the hindsight log-cost", fontsize=9)
    ax1.legend(fontsize=7)
    flags = pooled["flags"]
    names = ("contact_front", "contact_rear", "worse")
    x = np.arange(len(names))
    for j, m in enumerate(("rule", "learned")):
        ax2.bar(x + 0.35 * j, [flags[m][n] for n in names], 0.35, label=m, color=COLORS[m])
    ax2.axhline(0.5, color="k", lw=0.8, ls="--")
    ax2.set_xticks(x + 0.175, [f"{n} ({flags['n_' + n]})" for n in names], fontsize=8)
    ax2.set_ylim(0.4, 1.0)
    ax2.set_ylabel("ROC AUC of the chosen plan's scale")
    ax2.legend(fontsize=7)
    ax2.set_title("flags plans that turned out badly", fontsize=9)
    return save_figure(fig, path)


def reliability_curve(
    arrays: Any, delta: np.ndarray, b: np.ndarray, b_const: np.ndarray
) -> dict[str, list[float]]:
    """Empirical coverage of the central intervals at 10 levels, per method."""
    from learning.reward_head import coverage, method_residuals

    levels = [0.1 * i for i in range(1, 10)] + [0.95]
    out: dict[str, list[float]] = {"levels": levels}
    for m, (r, sc) in method_residuals(arrays, delta, b, b_const).items():
        out[m] = [coverage(r, sc, q) for q in levels]
    return out


def main() -> None:
    from learning.dataset import file_stem
    from learning.features import FeatureConfig
    from learning.reward_data import build_reward_arrays
    from learning.reward_head import (
        HeadTrainConfig,
        evaluate_predictions,
        load_head,
        predict_head,
        to_batch,
        train_head_on_files,
    )

    ap = parser(__doc__)
    ap.set_defaults(epochs=HeadTrainConfig().epochs)
    ap.add_argument("--no-closed-loop", action="store_true", help="open loop only")
    args = ap.parse_args()
    files = folded_files(Path(args.data))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = build_reward_arrays(files, FeatureConfig())
    n, k = arrays.data["cand_mask"].shape
    delta, b = np.zeros((n, k)), np.ones((n, k))
    b_const = np.zeros(n)
    folds: list[dict[str, Any]] = []
    for i, fold in enumerate(FOLDS):
        ckpt = out / f"reward_head_fold{i}.pt"
        summary = train_head_on_files(
            files,
            ckpt,
            holdout=fold,
            train_cfg=HeadTrainConfig(epochs=args.epochs, seed=args.seed),
            arrays=arrays,
        )
        model, meta = load_head(ckpt)
        rows = np.isin(arrays.file, list(fold))
        part = arrays.subset(rows)
        delta[rows], b[rows] = predict_head(model, to_batch(part, model.cfg))
        b_const[rows] = meta["constant_b"]
        folds.append(
            {
                "files": list(fold),
                "train_samples": summary["train_samples"],
                "holdout_samples": summary["holdout_samples"],
                "seconds": summary["seconds"],
                "constant_b": meta["constant_b"],
                "final": summary["final"],
                "train_nll": [h["train_nll"] for h in summary["history"]],
            }
        )
    pooled = evaluate_predictions(arrays, delta, b, b_const)
    rel = reliability_curve(arrays, delta, b, b_const)
    result: dict[str, Any] = {
        "samples": len(arrays),
        "files": len(files),
        "pooled": pooled,
        "reliability": rel,
        "folds": folds,
    }
    plot(pooled, rel, out / "reward_head.png")
    md = [
        f"## Open loop, cross-validated ({len(arrays)} samples of {len(files)} files, "
        f"{pooled['candidates']} candidates)",
        "",
    ]
    md += [
        "| scale | Laplace NLL | MAE log-cost | coverage 50 % / 90 % | Spearman b vs abs. error |",
        "|---|---|---|---|---|",
    ]
    for m in METHODS:
        s = pooled[m]
        md.append(
            f"| {m} | {s['nll']:.3f} | {s['mae']:.3f} | {s['coverage']['0.5']:.3f} / "
            f"{s['coverage']['0.9']:.3f} | {s['spearman_b_abs_error']:.3f} |"
        )
    fl = pooled["flags"]
    md += [
        "",
        "| flag (chosen plan) | events | ROC AUC rule | ROC AUC learned |",
        "|---|---|---|---|",
    ]
    for name in ("contact", "contact_front", "contact_rear", "worse"):
        md.append(
            f"| {name} | {fl['n_' + name]} | {fl['rule'][name]:.3f} | {fl['learned'][name]:.3f} |"
        )
    ch = pooled["choice"]
    md += ["", "| choice | median / mean hindsight log-cost | contacts |", "|---|---|---|"]
    for name in ("planner", "corrected", "hindsight_best"):
        c = ch[name]
        md.append(
            f"| {name} | {c['median_log_cost']:.3f} / {c['mean_log_cost']:.3f} "
            f"| {c['collisions']} |"
        )
    md.append(f"\n(the corrected ranking chose another candidate in {ch['changed']} samples)")
    if not args.no_closed_loop:
        base = variant_config(args.variant)
        names = ("planner", "planner_learned_uncertainty")
        cl_rows: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
        for i, fold in enumerate(FOLDS):  # each scenario with the head that never saw it
            head = dataclasses.replace(
                base.learned, reward_checkpoint=str(out / f"reward_head_fold{i}.pt")
            )
            cfgs = {"planner": base, names[1]: dataclasses.replace(base, learned=head)}
            held = [f for f in files if file_stem(f) in set(fold)]
            for name, cfg in cfgs.items():
                cl_rows[name] += run_benchmark(held, cfg, workers=args.workers)["scenarios"]
        cl: dict[str, Any] = {}
        for name, rows_ in cl_rows.items():
            table = {"scenarios": rows_}
            cl[name] = {
                "summary": summarize(rows_, base.prediction.method)["summary"],
                "comfort": comfort(rows_),
                "switch": _switch_counts(table),
                "scenarios": closed_loop_rows(table),
            }
        result["closed_loop"] = cl
        md += ["", f"## Closed loop, all {len(files)} scenarios, variant {args.variant}", ""]
        md += [
            "| uncertainty | success+feasible | collision | jerk rms | slow calls / cycles "
            "| high_uncertainty cycles | cycle CPU p50 [ms] |",
            "|---|---|---|---|---|---|---|",
        ]
        for name, c in cl.items():
            s, sw = c["summary"], c["switch"]
            cpu = s["cycle_cpu_ms_p50_median"] or float("nan")
            md.append(
                f"| {name} | {s['success_and_feasible']}/{s['scenarios']} | {s['collision']} "
                f"| {c['comfort']['jerk_rms']:.2f} | {sw['slow_calls']} / {sw['cycles']} "
                f"| {sw['switch_reasons'].get('high_uncertainty', 0)} | {cpu:.1f} |"
            )
    (out / "reward_head.json").write_text(json.dumps(result, indent=1, default=str))
    (out / "reward_head.md").write_text("\n".join(md) + "\n")
    print("\n".join(md))


if __name__ == "__main__":
    main()
