"""Closed loop on many CommonRoad scenarios in parallel processes, one table out."""

from __future__ import annotations

import multiprocessing as mp
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from hybrid_planner.config import PlannerConfig


def _one(job: tuple[str, PlannerConfig, str | None]) -> dict[str, Any]:
    from hybrid_planner.runners.commonroad import run_scenario

    path, cfg, out_dir = job
    warnings.filterwarnings("ignore")
    sol = None
    if out_dir is not None:
        sol = Path(out_dir) / (Path(path).name.replace(".cr.xml", "") + ".solution.xml")
    try:
        return run_scenario(path, cfg, solution_path=sol).metrics
    except Exception as exc:  # a crash in one scenario is a result, not the end of the table
        return {"file": path, "scenario": Path(path).name, "error": f"{type(exc).__name__}: {exc}"}


def run_benchmark(
    files: Sequence[str | Path],
    config: PlannerConfig,
    *,
    workers: int = 1,
    out_dir: str | Path | None = None,
) -> dict[str, Any]:
    """Run every scenario file; returns ``{"scenarios": [...], "summary": {...}, ...}``.

    Scenarios whose initial state already lies in the goal region are counted apart.
    """
    jobs = [(str(f), config, None if out_dir is None else str(out_dir)) for f in files]
    if workers > 1:
        with mp.get_context("spawn").Pool(workers) as pool:
            rows = list(tqdm(pool.imap(_one, jobs), total=len(jobs), desc="scenarios"))
    else:
        rows = [_one(j) for j in tqdm(jobs, desc="scenarios")]
    return {"scenarios": rows, **summarize(rows, config.prediction.method)}


def summarize(rows: list[dict[str, Any]], prediction: str) -> dict[str, Any]:
    """Counts over scenario metrics (see :func:`run_benchmark`)."""
    ok = [r for r in rows if "error" not in r]
    regular = [r for r in ok if not r.get("initial_in_goal")]
    in_goal = [r for r in ok if r.get("initial_in_goal")]

    def count(rs: list[dict[str, Any]], key: str) -> int:
        return int(sum(bool(r.get(key)) for r in rs))

    def good(r: dict[str, Any]) -> bool:
        return bool(r.get("success")) and bool(r.get("feasible"))

    cpu = [r["cycle_cpu_ms_p50"] for r in ok if np.isfinite(r.get("cycle_cpu_ms_p50", np.nan))]
    solver = [
        r["solver_stage_ms_p50"] for r in ok if np.isfinite(r.get("solver_stage_ms_p50", np.nan))
    ]
    summary = {
        "prediction": prediction,
        "privileged_prediction": prediction == "recorded",
        "scenarios": len(rows),
        "errors": len(rows) - len(ok),
        "success_and_feasible": sum(good(r) for r in ok),
        "regular": len(regular),
        "regular_success_and_feasible": sum(good(r) for r in regular),
        "initial_in_goal": len(in_goal),
        "initial_in_goal_success_and_feasible": sum(good(r) for r in in_goal),
        "goal_reached": count(ok, "goal_reached"),
        "collision": count(ok, "collision"),
        "offroad": count(ok, "offroad"),
        "feasible": count(ok, "feasible"),
        "cycle_cpu_ms_p50_median": float(np.median(cpu)) if cpu else None,
        "cycle_cpu_ms_p95_max": max((r["cycle_cpu_ms_p95"] for r in ok), default=None),
        "solver_stage_ms_p50_median": float(np.median(solver)) if solver else None,
        "plan_bound_violation_max": max(
            (r.get("plan_bound_violation_max", 0.0) for r in ok), default=0.0
        ),
        "smoothed_beyond_bounds": int(sum(r.get("smoothed_beyond_bounds", 0) for r in ok)),
        "smoothed_bound_violation_max": max(
            (r.get("smoothed_bound_violation_max", 0.0) for r in ok), default=0.0
        ),
    }
    privileged = " (privileged: recorded future)" if prediction == "recorded" else ""
    lines = [
        f"prediction={prediction}{privileged}",
        f"{'scenario':<42} {'ok':>3} {'goal':>5} {'coll':>5} {'off':>4} {'feas':>5} "
        f"{'steps':>5} {'cpu p50':>8}",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['scenario']:<42} ERROR {r['error']}")
            continue
        tag = " (initial state in goal)" if r.get("initial_in_goal") else ""
        lines.append(
            f"{r['scenario']:<42} {int(good(r)):>3} {int(r['goal_reached']):>5} "
            f"{int(r['collision']):>5} {int(r['offroad']):>4} {int(bool(r.get('feasible'))):>5} "
            f"{r['steps']:>5} {r['cycle_cpu_ms_p50']:>8.1f}{tag}"
        )
    lines.append(
        f"success (goal, no collision, no off-road, feasible): "
        f"{summary['regular_success_and_feasible']}/{summary['regular']} regular, "
        f"{summary['initial_in_goal_success_and_feasible']}/{summary['initial_in_goal']} "
        f"starting in the goal; errors {summary['errors']}"
    )
    return {"summary": summary, "summary_text": "\n".join(lines)}
