"""Closed loop on the 21 CommonRoad dev scenarios: one table per configuration.

Usage::

    python -m bench.commonroad_bench [--data DIR] [--workers N] [--out out/bench]
        [--variants kalman,recorded,kalman_smoothed,...]

Each variant runs every scenario (goal reached, collision, off-road, commonroad_dc feasibility,
cycle CPU time, the solver stage's wall time per cycle (smoothing + refinement), comfort, and
how many of the candidates a solver returned end beyond a vehicle bound, with the largest
violation) and writes ``<out>/commonroad_<variant>.json``; a markdown summary of all variants
goes to ``<out>/commonroad.md``. The reactive planner's figures quoted in
issue 2 come from the issue, not from this run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_planner.config import PlannerConfig
from hybrid_planner.runners.benchmark import run_benchmark

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "commonroad"


def variant_config(name: str) -> PlannerConfig:
    """``<prediction>[_<option>...]``: prediction ``kalman`` | ``lane_cv`` | ``recorded``;
    options ``raw`` (solver stage off: no smoothing, no refinement), ``nosmooth`` (refinement
    of the chosen candidate only: the default configuration already), ``norefine`` (smoothing
    only), ``smoothed`` (smoothing of every candidate on, besides the refinement), ``safety``
    (safety-only ranking),
    ``first`` (the foundation's first reward), ``fastonly`` (no slow pathway), ``sync`` (the
    slow pathway answers within the cycle: runs repeat exactly, for A/B comparisons),
    ``refined[N][nlp]`` (stage 5b on: refine the best N candidates, default 1, with the QP or,
    with ``nlp``, the CasADi refiner), ``ipopt`` (that refiner with IPOPT instead of
    sqpmethod + qrqp), ``nobudget`` (smoothing every candidate without
    ``smoothing.budget_s``), ``wj<w>`` (the refinement's jerk weight), ``nocont`` (no jerk
    continuity from ego.accel)."""
    base = PlannerConfig()
    # (lane_cv is one prediction name with an underscore)
    pred, *opts = (
        ["lane_cv", *name[len("lane_cv_") :].split("_")]
        if (name == "lane_cv" or name.startswith("lane_cv_"))
        else name.split("_")
    )
    opts = [o for o in opts if o]
    cfg = dataclasses.replace(base, prediction=dataclasses.replace(base.prediction, method=pred))
    for opt in opts:
        if opt == "smoothed":
            smoothing = dataclasses.replace(cfg.smoothing, enabled=True)
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "raw":  # the proposals as they are: no smoothing, no refinement
            smoothing = dataclasses.replace(cfg.smoothing, enabled=False, refine_top=0)
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "nosmooth":  # refinement of the chosen candidate only
            smoothing = dataclasses.replace(cfg.smoothing, enabled=False)
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "norefine":
            smoothing = dataclasses.replace(cfg.smoothing, refine_top=0)
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "safety":
            cfg = dataclasses.replace(cfg, ranking="safety_only")
        elif opt == "first":
            cfg = dataclasses.replace(cfg, ranking="first")
        elif opt.startswith("refined"):
            rest = opt[len("refined") :]
            backend = "nlp" if rest.endswith("nlp") else "qp"
            rest = rest.removesuffix("nlp")
            smoothing = dataclasses.replace(
                cfg.smoothing, refine_top=int(rest or 1), refine_backend=backend
            )
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt.startswith("wj"):  # refinement jerk weight, e.g. wj2 or wj0.2
            smoothing = dataclasses.replace(cfg.smoothing, refine_w_jerk=float(opt[2:]))
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "nocont":
            smoothing = dataclasses.replace(cfg.smoothing, continuity=False)
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "nobudget":  # smoothing every candidate without the per-cycle budget
            smoothing = dataclasses.replace(cfg.smoothing, budget_s=None)
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "ipopt":  # the NLP refinement with IPOPT instead of sqpmethod + qrqp
            smoothing = dataclasses.replace(cfg.smoothing, refine_nlp_solver="ipopt")
            cfg = dataclasses.replace(cfg, smoothing=smoothing)
        elif opt == "fastonly":
            cfg = dataclasses.replace(cfg, slow=dataclasses.replace(cfg.slow, enabled=False))
        elif opt == "sync":
            cfg = dataclasses.replace(cfg, slow=dataclasses.replace(cfg.slow, mode="sync"))
        else:
            raise SystemExit(f"unknown variant option {opt!r} in {name!r}")
    return cfg


def slow_rate(rows: list[dict[str, Any]]) -> float:
    """Slow-pathway asks per planning cycle over all scenarios."""
    ok = [r for r in rows if "error" not in r]
    cycles = sum(r.get("steps", 0) for r in ok)
    return sum(r.get("slow_calls", 0) for r in ok) / max(cycles, 1)


def comfort(rows: list[dict[str, Any]]) -> dict[str, float]:
    ok = [r for r in rows if "error" not in r and r.get("steps", 0) > 2]
    return {
        k: float(np.median([r[k] for r in ok])) if ok else float("nan")
        for k in ("jerk_rms", "jerk_max", "lat_accel_rms", "lat_accel_max")
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=str(DATA), help="folder with the *.cr.xml scenarios")
    ap.add_argument("--workers", type=int, default=2, help="parallel processes")
    ap.add_argument("--out", default="out/bench", help="output folder")
    ap.add_argument("--variants", default="kalman,recorded", help="comma-separated variants")
    args = ap.parse_args()
    files = sorted(Path(args.data).rglob("*.cr.xml"))
    if not files:
        raise SystemExit(f"no scenarios under {args.data}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = [
        "| variant | success+feasible (regular) | starting in goal | collision | off-road "
        "| feasible | cycle CPU p50 (median) [ms] | solver stage p50 (median) [ms] | jerk rms "
        "| lat. accel rms | slow-call rate | solver outputs beyond a vehicle bound (largest) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for v in args.variants.split(","):
        table = run_benchmark(files, variant_config(v), workers=args.workers)
        (out / f"commonroad_{v}.json").write_text(json.dumps(table, indent=1, default=str))
        s = table["summary"]
        c = comfort(table["scenarios"])
        print(f"\n== {v}\n{table['summary_text']}")
        md.append(
            f"| {v} | {s['regular_success_and_feasible']}/{s['regular']} "
            f"| {s['initial_in_goal_success_and_feasible']}/{s['initial_in_goal']} "
            f"| {s['collision']} | {s['offroad']} | {s['feasible']}/{s['scenarios']} "
            f"| {s['cycle_cpu_ms_p50_median'] or float('nan'):.1f} "
            f"| {s['solver_stage_ms_p50_median'] or float('nan'):.1f} | {c['jerk_rms']:.2f} "
            f"| {c['lat_accel_rms']:.2f} | {slow_rate(table['scenarios']):.3f} "
            f"| {s['smoothed_beyond_bounds']} ({s['smoothed_bound_violation_max']:.1e}) |"
        )
    (out / "commonroad.md").write_text("\n".join(md) + "\n")
    print("\n" + "\n".join(md))


if __name__ == "__main__":
    main()
