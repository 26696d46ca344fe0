"""``make bench``: every benchmark, one after the other; tables land in ``out/bench/``.

Solvers (``bench.solvers_bench``), the 21 CommonRoad dev scenarios for several planner variants
(``bench.commonroad_bench``) and their comfort with and without the solver stage
(``bench.stage_comfort``), open loop on their recorded vehicles next to constant velocity
(``hybrid-planner openloop``), the learned fast pathway trained and measured on held-out files
(``bench.learning_bench``) and cross-validated over all 21 (``bench.learning_cv``), the learned
reward head's Laplace scale cross-validated against the planner's (``bench.reward_head_bench``),
highway-env
4 envs x 50 seeds next to IDM/MOBIL (``bench.highway_bench``) and the slow-pathway figures
(``bench.slow_bench``). Benchmarks print ratios against baselines measured in the same run and
never assert times.
"""

from __future__ import annotations

import subprocess
import sys

STEPS = [
    ["bench.solvers_bench", "--json", "out/bench/solvers.json"],
    ["bench.reward_bench", "--json", "out/bench/reward.json"],
    [
        "bench.commonroad_bench",
        "--variants",
        "kalman,recorded,kalman_safety,kalman_fastonly,kalman_first,kalman_raw,kalman_smoothed,"
        "kalman_fastonly_raw,kalman_fastonly_smoothed,recorded_smoothed,kalman_fastonly_refinednlp,"
        "kalman_raw_sync,kalman_sync",
        "--out",
        "out/bench",
    ],
    [
        "bench.stage_comfort",
        "--runs",
        "out/bench",
        "--labels",
        "make bench",
        "--out",
        "out/bench/stage_comfort.png",
    ],
    [
        "hybrid_planner.cli",
        "openloop",
        "../shared/data/commonroad",
        "--json",
        "out/bench/openloop.json",
        "--plot",
        "out/bench/openloop.png",
    ],
    ["bench.learning_bench", "--out", "out/bench"],
    ["bench.learning_cv", "--out", "out/bench"],
    ["bench.reward_head_bench", "--out", "out/bench"],
    ["bench.highway_bench", "--seeds", "0-49", "--out", "out/bench"],
    [
        "bench.highway_bench",
        "--seeds",
        "0-49",
        "--variant",
        "safety_only",
        "--no-baseline",
        "--out",
        "out/bench",
    ],
    ["bench.slow_bench", "latency", "--out", "out/bench"],
    ["bench.slow_bench", "ablation", "--seeds", "0-9", "--out", "out/bench"],
    ["bench.slow_bench", "pictures", "--out", "out/bench/img"],
]


def main() -> int:
    if len(sys.argv) > 1:  # (no options: `--help` must not start an hour of benchmarks)
        print(__doc__.strip() + "\n\nusage: python -m bench.run_all   (no options; or: make bench)")
        return 0 if sys.argv[1] in ("-h", "--help") else 2
    failed = []
    for step in STEPS:
        print(f"\n>>> python -m {' '.join(step)}", flush=True)
        if subprocess.call([sys.executable, "-m", *step]) != 0:
            failed.append(step[0])
    if failed:
        print(f"failed: {', '.join(failed)}")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
