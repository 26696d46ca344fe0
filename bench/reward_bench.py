"""Reward benchmark: ``python -m bench.reward_bench [--json out/bench/reward.json] [--reps N]``.

Prints the per-cycle reward evaluation on the dense highway scene of
``tests/hybrid_planner/test_reward.py`` (K = 18 candidates, T = 30 steps, M = 30 agents): what
``HybridPlanner._rank`` calls from ``hybrid_planner.reward`` each cycle, i.e. ``reward_terms``
+ ``component_costs`` for all K, the analytic Laplace scale for all K and the sampled one
(S = 8) for the 3 best, with a new ``RewardInputs`` object per cycle as in the planner (the
analytic scale reuses the distances of ``reward_terms`` only for the same object). Each part
is also timed on its own, next to the reference implementation kept in the tests (the reward
as it was before its evaluation time was cut), interleaved repetition by repetition in this
one process. Medians and p95 of wall and thread-CPU time, the reference/new ratio, the largest
difference of the results and the load average when run. Times are printed, never asserted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_planner.reward import (
    RewardInputs,
    component_costs,
    reward_terms,
    reward_uncertainty,
    score,
    top_k,
)
from tests.hybrid_planner.test_reward import (
    CFG,
    T,
    highway_scene,
    reference_component_costs,
    reference_reward_terms,
    reference_uncertainty,
)

ANALYTIC = dataclasses.replace(CFG, uncertainty_method="analytic")


def _cases() -> tuple[dict[str, Callable[[], object]], dict[str, float]]:
    """The timed calls (name -> call) and the largest relative difference of new vs reference."""
    states, inputs = highway_scene()
    cov = np.broadcast_to(0.5 * np.eye(2), (T + 1, inputs.n_agents, 2, 2))
    top3 = states[top_k(score(states, inputs, CFG)[1], 3)]
    # two equal inputs objects, alternated: every call of a "new inputs" case misses the memo
    pool = [inputs, dataclasses.replace(inputs)]
    count = iter(range(10**12))

    last = [inputs]  # the inputs object of the last "terms" case

    def fresh() -> RewardInputs:
        return pool[next(count) % 2]

    def new_terms() -> object:
        last[0] = fresh()
        return component_costs(reward_terms(states, last[0], CFG), CFG)

    def new_cycle() -> tuple[Any, ...]:
        inp = fresh()
        comps = component_costs(reward_terms(states, inp, CFG), CFG)
        b_all = reward_uncertainty(states, inp, cov, ANALYTIC, np.random.default_rng(0))
        b_top = reward_uncertainty(top3, inp, cov, CFG, np.random.default_rng(1))
        return comps, b_all, b_top

    def ref_cycle() -> tuple[Any, ...]:
        comps = reference_component_costs(reference_reward_terms(states, inputs, CFG), CFG)
        b_all = reference_uncertainty(states, inputs, cov, ANALYTIC, np.random.default_rng(0))
        b_top = reference_uncertainty(top3, inputs, cov, CFG, np.random.default_rng(1))
        return comps, b_all, b_top

    fields = {f.name: getattr(inputs, f.name) for f in dataclasses.fields(inputs) if f.init}
    cases: dict[str, Callable[[], object]] = {
        "cycle": new_cycle,
        "cycle [reference]": ref_cycle,
        "terms + components, new inputs": new_terms,
        "terms + components [reference]": lambda: reference_component_costs(
            reference_reward_terms(states, inputs, CFG), CFG
        ),
        # right after new_terms (the reference case in between does not touch the memo)
        "analytic b, K=18, after the terms": lambda: reward_uncertainty(
            states, last[0], cov, ANALYTIC, np.random.default_rng(0)
        ),
        "analytic b, K=18, new inputs": lambda: reward_uncertainty(
            states, fresh(), cov, ANALYTIC, np.random.default_rng(0)
        ),
        "analytic b, K=18 [reference]": lambda: reference_uncertainty(
            states, inputs, cov, ANALYTIC, np.random.default_rng(0)
        ),
        "sampled b, S=8, top 3": lambda: reward_uncertainty(
            top3, inputs, cov, CFG, np.random.default_rng(1)
        ),
        "sampled b, S=8, top 3 [reference]": lambda: reference_uncertainty(
            top3, inputs, cov, CFG, np.random.default_rng(1)
        ),
        "RewardInputs construction (planner side)": lambda: RewardInputs(**fields),
    }
    names = ("components", "analytic b", "sampled b")
    diff = {
        name: float(np.max(np.abs(a - b) / (1.0 + np.abs(b))))
        for name, a, b in zip(names, new_cycle(), ref_cycle(), strict=True)
    }
    return cases, diff


def _stats(seconds: list[float]) -> dict[str, float]:
    ms = 1e3 * np.asarray(seconds)
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95))}


def run(reps: int) -> dict[str, Any]:
    cases, diff = _cases()
    wall: dict[str, list[float]] = {name: [] for name in cases}
    cpu: dict[str, list[float]] = {name: [] for name in cases}
    for fn in cases.values():  # warm up
        fn()
    load_before = os.getloadavg()
    for _ in range(reps):  # interleaved, so a change of load hits every case alike
        for name, fn in cases.items():
            w0, c0 = time.perf_counter(), time.thread_time()
            fn()
            cpu[name].append(time.thread_time() - c0)
            wall[name].append(time.perf_counter() - w0)
    rows = {name: {"wall": _stats(wall[name]), "cpu": _stats(cpu[name])} for name in cases}
    pairs = {
        "cycle": "cycle [reference]",
        "terms + components, new inputs": "terms + components [reference]",
        "analytic b, K=18, after the terms": "analytic b, K=18 [reference]",
        "sampled b, S=8, top 3": "sampled b, S=8, top 3 [reference]",
    }
    ratios = {
        new: rows[ref]["cpu"]["median_ms"] / rows[new]["cpu"]["median_ms"]
        for new, ref in pairs.items()
    }
    return {
        "scene": "tests/hybrid_planner/test_reward.py::highway_scene(0): K=18, T=30, M=30",
        "reps": reps,
        "rows": rows,
        "reference_over_new_cpu_median": ratios,
        "max_rel_diff_vs_reference": diff,
        "loadavg_before": load_before,
        "loadavg_after": os.getloadavg(),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "python": platform.python_version(),
        "numpy": np.__version__,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=300, help="repetitions per case (>= 200)")
    ap.add_argument("--json", type=Path, default=None, help="also write the figures here")
    args = ap.parse_args()
    res = run(max(args.reps, 200))
    la, lb = res["loadavg_before"], res["loadavg_after"]
    print(f"reward per cycle, {res['scene']}; {res['reps']} reps, interleaved")
    print(f"load average before {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}, after {lb[0]:.2f}")
    print(f"  {'':46s} {'wall ms':>15s} {'CPU ms':>15s}")
    print(f"  {'':46s} {'median':>7s} {'p95':>7s} {'median':>7s} {'p95':>7s}")
    for name, row in res["rows"].items():
        w, c = row["wall"], row["cpu"]
        print(
            f"  {name:46s} {w['median_ms']:7.3f} {w['p95_ms']:7.3f}"
            f" {c['median_ms']:7.3f} {c['p95_ms']:7.3f}"
        )
    print("reference / new (median CPU time):")
    for name, r in res["reference_over_new_cpu_median"].items():
        print(f"  {name:46s} {r:5.2f}x")
    print("largest relative difference to the reference:")
    for name, d in res["max_rel_diff_vs_reference"].items():
        print(f"  {name:46s} {d:.1e}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
