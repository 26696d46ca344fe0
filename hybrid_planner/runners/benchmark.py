"""Closed loop on many CommonRoad scenarios in parallel processes, one table out.

A scenario that fails is a row with ``error``; one whose solution cannot be written keeps its
metrics with ``solution_error``. ``timeStepSize`` warnings (:func:`check_time_step`) are kept
in each row's ``dt_warnings`` and counted in the summary.
"""

from __future__ import annotations

import math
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

    path, cfg, sol = job
    # only library deprecations are noise; the dt warning is also in the row's dt_warnings
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    try:
        return run_scenario(path, cfg, solution_path=sol).metrics
    except Exception as exc:  # a crash in one scenario is a result, not the end of the table
        return {"file": path, "scenario": Path(path).name, "error": f"{type(exc).__name__}: {exc}"}


def solution_paths(
    files: Sequence[str | Path], out_dir: str | Path, root: str | Path | None = None
) -> list[Path]:
    """Where each scenario's solution goes: ``out_dir / <path relative to root>`` with
    ``.cr.xml`` replaced by ``.solution.xml`` (the file name alone when ``root`` is None).

    Raises:
        ValueError: two scenarios would write the same solution file (the message names them).
    """
    out: list[Path] = []
    seen: dict[Path, Path] = {}
    for f in files:
        fp = Path(f)
        rel = Path(fp.name) if root is None else _relative(fp, Path(root))
        name = rel.name.removesuffix(".cr.xml").removesuffix(".xml") + ".solution.xml"
        sol = Path(out_dir) / rel.parent / name
        if sol in seen:
            raise ValueError(f"{seen[sol]} and {fp} would both write the solution {sol}")
        seen[sol] = fp
        out.append(sol)
    return out


def _relative(path: Path, root: Path) -> Path:
    """``path`` relative to ``root`` (also through symlinks); its name if it is not below it."""
    for p, r in (
        (path, root),
        (path.absolute(), root.absolute()),
        (path.resolve(), root.resolve()),
    ):
        if p.is_relative_to(r):
            return p.relative_to(r)
    return Path(path.name)


def run_benchmark(
    files: Sequence[str | Path],
    config: PlannerConfig,
    *,
    workers: int = 1,
    out_dir: str | Path | None = None,
    root: str | Path | None = None,
) -> dict[str, Any]:
    """Run every scenario file; returns ``{"scenarios": [...], "summary": {...}, ...}``.

    Scenarios whose initial state already lies in the goal region are counted apart.

    Args:
        files: scenario files.
        config: planner configuration.
        workers: parallel processes (>= 1; 1 runs in this process).
        out_dir: write each solution here (see :func:`solution_paths`); None: none written.
        root: the folder ``files`` were found in: solutions keep their paths relative to it,
            so equal names in different subfolders do not collide.

    Raises:
        ValueError: ``workers`` < 1, or two scenarios would write the same solution file.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    sols: list[Path | None] = (
        [None] * len(files) if out_dir is None else list(solution_paths(files, out_dir, root))
    )
    jobs = [
        (str(f), config, None if sol is None else str(sol))
        for f, sol in zip(files, sols, strict=True)
    ]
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

    def finite(key: str) -> list[float]:
        # zero-step runs have NaN (or, read back from JSON, null) cycle times: left out
        vals = [r.get(key) for r in ok]
        return [float(v) for v in vals if isinstance(v, int | float) and math.isfinite(v)]

    cpu = finite("cycle_cpu_ms_p50")
    cpu95 = finite("cycle_cpu_ms_p95")
    solver = finite("solver_stage_ms_p50")
    dt_warned = [r for r in rows if r.get("dt_warnings")]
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
        "cycle_cpu_ms_p95_max": max(cpu95, default=None),
        "solver_stage_ms_p50_median": float(np.median(solver)) if solver else None,
        "plan_bound_violation_max": max(
            (r.get("plan_bound_violation_max", 0.0) for r in ok), default=0.0
        ),
        "smoothed_beyond_bounds": int(sum(r.get("smoothed_beyond_bounds", 0) for r in ok)),
        "smoothed_bound_violation_max": max(
            (r.get("smoothed_bound_violation_max", 0.0) for r in ok), default=0.0
        ),
        "execution_lat_error_max": max(
            (r.get("execution_lat_error_max", 0.0) for r in ok), default=0.0
        ),
        "dt_warnings": len(dt_warned),
        "solution_errors": sum(bool(r.get("solution_error")) for r in ok),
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
        if r.get("dt_warnings"):
            tag += " (dt warning)"
        cpu50 = r.get("cycle_cpu_ms_p50")
        cpu50 = float(cpu50) if isinstance(cpu50, int | float) else math.nan
        lines.append(
            f"{r['scenario']:<42} {int(good(r)):>3} {int(r['goal_reached']):>5} "
            f"{int(r['collision']):>5} {int(r['offroad']):>4} {int(bool(r.get('feasible'))):>5} "
            f"{r['steps']:>5} {cpu50:>8.1f}{tag}"
        )
        if r.get("solution_error"):
            lines.append(f"    no solution: {r['solution_error']}")
    lines.append(
        f"success (goal, no collision, no off-road, feasible): "
        f"{summary['regular_success_and_feasible']}/{summary['regular']} regular, "
        f"{summary['initial_in_goal_success_and_feasible']}/{summary['initial_in_goal']} "
        f"starting in the goal; errors {summary['errors']}"
    )
    for r in dt_warned:
        for msg in r["dt_warnings"]:
            lines.append(f"dt warning: {r['scenario']}: {msg}")
    return {"summary": summary, "summary_text": "\n".join(lines)}
