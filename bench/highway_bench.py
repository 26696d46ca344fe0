"""highway-env closed loop: our planner next to highway-env's own IDM/MOBIL ego, same seeds.

Usage::

    python -m bench.highway_bench [--envs highway-fast-v0,merge-v0,roundabout-v0,intersection-v0]
        [--seeds 0-49] [--workers 2] [--out out/bench] [--variant NAME]

Writes ``<out>/highway_<variant>.json`` (per-env summaries and episodes) and a markdown table
``<out>/highway_<variant>.md``: crash rate, completion, arrival, mean speed, slow-call rate and
cycle times of both, measured in the same run. Each env runs in its own process.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import warnings
from pathlib import Path
from typing import Any

from hybrid_planner.cli import HIGHWAY_ENVS, parse_seeds
from hybrid_planner.config import PlannerConfig
from hybrid_planner.configs import highway_env_config

VARIANTS = ("default", "fast_only", "first_reward", "safety_only", "raw", "alpha_safety_1")


def variant_config(name: str) -> PlannerConfig:
    """The planner configuration of a named variant (on the highway-env preset)."""
    cfg = highway_env_config(PlannerConfig())
    if name == "fast_only":
        return dataclasses.replace(cfg, slow=dataclasses.replace(cfg.slow, enabled=False))
    if name == "first_reward":
        return dataclasses.replace(cfg, ranking="first")
    if name == "safety_only":
        return dataclasses.replace(cfg, ranking="safety_only")
    if name == "alpha_safety_1":  # the reward's safety weighed as the other components
        return dataclasses.replace(cfg, reward=dataclasses.replace(cfg.reward, alpha_safety=1.0))
    if name == "raw":  # the solver stage off: no smoothing, no refinement
        raw = dataclasses.replace(cfg.smoothing, enabled=False, refine_top=0)
        return dataclasses.replace(cfg, smoothing=raw)
    if name != "default":
        raise ValueError(f"unknown variant {name!r} (known: {', '.join(VARIANTS)})")
    return cfg


def _one(job: tuple[str, list[int], str, bool]) -> dict[str, Any]:
    from hybrid_planner.planner import HybridPlanner
    from hybrid_planner.runners.highway import run_many

    env_id, seeds, variant, baseline = job
    warnings.filterwarnings("ignore")
    cfg = variant_config(variant)
    return run_many(lambda: HybridPlanner(cfg), env_id, seeds, baseline=baseline, progress=True)


def table(results: list[dict[str, Any]]) -> str:
    """Markdown table of per-env summaries (ours next to IDM/MOBIL)."""

    def f(v: Any, nd: int = 2) -> str:
        return "-" if v is None else f"{v:.{nd}f}"

    rows = [
        "| env | planner | crash rate | completion | arrival | mean speed [m/s] | slow calls "
        "| cycle p50 / p95 [ms] | cycle CPU p50 [ms] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        for name, key in (("hybrid-planner", "planner"), ("IDM/MOBIL", "idm_baseline")):
            s = r.get(key)
            if not s:
                continue
            rows.append(
                f"| {r['env_id']} | {name} | {f(s['crash_rate'])} | {f(s['completion_rate'])} "
                f"| {f(s['arrival_rate'])} | {f(s['mean_speed'], 1)} "
                f"| {f(s.get('slow_call_rate') if key == 'planner' else None, 3)} "
                f"| {f(s['cycle_ms_p50'], 1)} / {f(s['cycle_ms_p95'], 1)} "
                f"| {f(s['cycle_cpu_ms_p50'], 1)} |"
            )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--envs", default=",".join(HIGHWAY_ENVS), help="comma-separated env ids")
    ap.add_argument("--seeds", default="0-49", help="seeds, e.g. 0-49")
    ap.add_argument("--workers", type=int, default=2, help="parallel processes (one env each)")
    ap.add_argument("--out", default="out/bench", help="output folder")
    ap.add_argument("--variant", default="default", choices=VARIANTS, help="planner variant")
    ap.add_argument("--no-baseline", action="store_true", help="skip the IDM/MOBIL baseline")
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds)
    jobs = [(e, seeds, args.variant, not args.no_baseline) for e in args.envs.split(",")]
    with mp.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(_one, jobs, chunksize=1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / f"highway_{args.variant}.json").write_text(json.dumps(results, indent=1, default=str))
    md = table(results)
    (out / f"highway_{args.variant}.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()
