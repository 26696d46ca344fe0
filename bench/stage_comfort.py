"""Per-scenario comfort with and without the solver stage, from ``bench.commonroad_bench`` runs.

Usage::

    python -m bench.stage_comfort --runs out/bench_r18_cr2 out/bench_r19_cr \\
        --labels "angle rule (round 18)" "heading rule (round 19)" \\
        --out docs/img/stage_comfort_round19.png

Each run folder needs the ``commonroad_<variant>.json`` files of the pairs in ``PAIRS`` (the
before/after variants of docs/results.md, "Solver stage in closed loop"). For every run and pair
it prints how many of the regular scenarios (those not starting in their goal) the stage makes
smoother and the median paired change, and it draws one scatter per run and comfort figure:
each scenario's value without the stage (x) against with it (y); points below the diagonal are
smoother with the stage.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

PAIRS: tuple[tuple[str, str, str], ...] = (
    ("kalman_raw_sync", "kalman_sync", "slow pathway (sync)"),
    ("kalman_fastonly_raw", "kalman_fastonly", "fast pathway only"),
)
"""(without the stage, with the refinement, legend) per pair of variants."""

METRICS: tuple[tuple[str, str], ...] = (
    ("lat_accel_rms", "lateral acceleration rms [m/s^2]"),
    ("jerk_rms", "jerk rms [m/s^3]"),
)


def regular_rows(run: Path, variant: str) -> dict[str, dict[str, Any]]:
    """The run's rows of ``variant`` by scenario, those starting in their goal left out."""
    path = run / f"commonroad_{variant}.json"
    if not path.is_file():
        raise SystemExit(f"stage_comfort: {path} is missing (run bench.commonroad_bench first)")
    rows = json.loads(path.read_text())["scenarios"]
    return {r["scenario"]: r for r in rows if not r.get("initial_in_goal") and "error" not in r}


def paired(run: Path, before: str, after: str, metric: str) -> tuple[np.ndarray, np.ndarray]:
    """``(x, y)``: ``metric`` per scenario without (x) and with (y) the stage, same order."""
    a, b = regular_rows(run, before), regular_rows(run, after)
    names = sorted(set(a) & set(b))
    if not names:
        raise SystemExit(f"stage_comfort: no scenario in both {before} and {after} of {run}")
    x = np.array([float(a[n][metric]) for n in names])
    y = np.array([float(b[n][metric]) for n in names])
    return x, y


def summary(x: np.ndarray, y: np.ndarray) -> dict[str, float]:
    """Scenarios smoother / rougher with the stage, the median change and both medians."""
    d = y - x
    return {
        "n": float(d.size),
        "lower": float(np.sum(d < -1e-9)),
        "higher": float(np.sum(d > 1e-9)),
        "median_change": float(np.median(d)),
        "median_before": float(np.median(x)),
        "median_after": float(np.median(y)),
    }


def plot(runs: list[Path], labels: list[str], out: Path) -> list[str]:
    """Draw the scatters to ``out`` and return the printed summary lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(labels) != len(runs):
        raise SystemExit("stage_comfort: one label per run")
    fig, axes = plt.subplots(
        len(METRICS), len(runs), figsize=(4.2 * len(runs), 4.0 * len(METRICS)), squeeze=False
    )
    lines = []
    for j, (run, label) in enumerate(zip(runs, labels, strict=True)):
        for i, (metric, name) in enumerate(METRICS):
            ax = axes[i][j]
            top = 0.0
            for before, after, legend in PAIRS:
                x, y = paired(run, before, after, metric)
                s = summary(x, y)
                ax.scatter(x, y, s=18, label=legend, alpha=0.8)
                top = max(top, float(x.max()), float(y.max()))
                lines.append(
                    f"{label}: {metric} {before} -> {after}: lower in {s['lower']:.0f}, higher "
                    f"in {s['higher']:.0f} of {s['n']:.0f}; median {s['median_before']:.2f} -> "
                    f"{s['median_after']:.2f} (paired change {s['median_change']:+.3f})"
                )
            ax.plot([0.0, 1.05 * top], [0.0, 1.05 * top], color="0.6", lw=0.8)
            ax.set_xlabel(f"without the stage: {name}")
            ax.set_ylabel("with the refinement")
            ax.set_title(label, fontsize=10)
            ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="run folders")
    ap.add_argument("--labels", nargs="+", required=True, help="one title per run")
    ap.add_argument("--out", type=Path, required=True, help="figure (.png)")
    args = ap.parse_args(argv)
    for line in plot(args.runs, args.labels, args.out):
        print(line)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
