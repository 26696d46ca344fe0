"""Slow-pathway figures: never-blocking latency, prompt pictures, and the feedback ablation.

Usage::

    python -m bench.slow_bench latency [--steps 150] [--delay 2.0] [--out out/bench]
    python -m bench.slow_bench pictures [--out docs/img]
    python -m bench.slow_bench ablation [--seeds 0-9] [--workers 2] [--out out/bench]

``latency``: highway-fast-v0 seed 0, the same episode twice: fast pathway only, and with the
``openai`` back end pointed at a loopback chat-completions server that answers after ``--delay``
seconds; the switch is forced to ask whenever no request is in flight. Prints p50/p95 cycle
wall and CPU time of both and their ratio. Process CPU time counts the slow worker thread's
prompt rendering too, so the wall-time p95 is the figure that says whether a cycle waited.

``pictures``: the BEV and visual prompts of a SinD intersection scene with a red light
(``../shared/data/commonroad/SinD``) and the planner's candidates.

``ablation``: fast only; fast + slow (rule-based back end) with feedback as conditioning only;
with feedback as constraints (conditioning + constraints, which only act where the OSQP stage
runs, so that row has smoothing on, next to fast only with smoothing on) — on the 21 CommonRoad
dev scenarios and on highway-env (4 envs, ``--seeds``). Slow answers are computed synchronously
(``slow.mode = "sync"``) so that the tables are reproducible.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from hybrid_planner.config import PlannerConfig, SlowConfig
from hybrid_planner.configs import highway_env_config
from hybrid_planner.switching import SwitchConfig

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "commonroad"
# variant -> (slow pathway, solver stage on); constraints act only where the smoother runs
ABLATION = {
    "fast_only": (SlowConfig(enabled=False), False),
    "slow_conditioning": (SlowConfig(mode="sync", feedback="conditioning"), False),
    "slow_constraints_smoothed": (SlowConfig(mode="sync", feedback="constraints"), True),
    "fast_only_smoothed": (SlowConfig(enabled=False), True),
}


def _ablation_config(variant: str) -> PlannerConfig:
    slow, smooth = ABLATION[variant]
    cfg = PlannerConfig()
    # the solver stage: smoothing of every candidate and refinement of the chosen one
    smoothing = dataclasses.replace(cfg.smoothing, enabled=smooth, refine_top=int(smooth))
    return dataclasses.replace(cfg, slow=slow, smoothing=smoothing)


# ---------------------------------------------------------------- latency


def _keep_lane_answer() -> str:
    return json.dumps(
        {
            "scene": "test server",
            "traffic_signs": [],
            "key_objects": [],
            "planning_state": {},
            "plan": ["KEEP_LANE"],
            "v_target": None,
            "justification": "loopback test server, fixed answer",
        }
    )


def latency(steps: int, delay: float) -> dict[str, Any]:
    """p50/p95 cycle times without and with a slow server (see the module docstring)."""
    from hybrid_planner.planner import HybridPlanner
    from hybrid_planner.runners.highway import run_episode
    from hybrid_planner.slow.loopback import ChatServer, Reply

    always_unsure = SwitchConfig(
        tau_reward=1e9, n_enter=1, min_interval_s=0.0, max_calls_per_window=100000
    )
    out: dict[str, Any] = {"steps": steps, "server_delay_s": delay}
    base = highway_env_config(PlannerConfig(slow=SlowConfig(enabled=False)))
    r_fast = run_episode(HybridPlanner(base), "highway-fast-v0", 0, max_steps=steps)
    with ChatServer(replies=[Reply(content=_keep_lane_answer(), delay_s=delay)]) as server:
        slow = SlowConfig(
            backend="openai",
            options=(("base_url", server.base_url), ("model", "test"), ("timeout_s", 10.0)),
            timeout_s=10.0,
            ttl_s=3.0,
            # at 25 m/s the ego moves 50 m while the server thinks: keep answers applicable
            max_scene_change=100.0,
        )
        cfg = dataclasses.replace(base, slow=slow, switch=always_unsure)
        planner = HybridPlanner(cfg)
        t0 = time.perf_counter()
        r_slow = run_episode(planner, "highway-fast-v0", 0, max_steps=steps)
        wall = time.perf_counter() - t0
        runner = planner.slow
        stats = dict(runner.stats) if runner is not None else {}
        discards = runner.discards.as_dict() if runner is not None else {}
        planner.close()
        n_requests = len(server.requests)
    for name, r in (("fast_only", r_fast), ("with_slow_server", r_slow)):
        out[name] = {
            "cycle_ms_p50": r.cycle_ms_p50,
            "cycle_ms_p95": r.cycle_ms_p95,
            "cycle_cpu_ms_p50": r.cycle_cpu_ms_p50,
            "cycle_cpu_ms_p95": r.cycle_cpu_ms_p95,
            "slow_calls": r.slow_calls,
            "pathways": r.pathways,
        }
    out["server_requests"] = n_requests
    out["runner_stats"] = stats
    out["discards"] = discards
    out["episode_wall_s"] = wall
    out["p95_ratio"] = r_slow.cycle_ms_p95 / r_fast.cycle_ms_p95
    return out


# ---------------------------------------------------------------- pictures


def pictures(out: Path) -> list[Path]:
    """Prompt images of a SinD scene with a red light ahead of the ego."""
    from hybrid_planner.adapters.commonroad import CommonRoadWorld, load_scenario, vehicle_params
    from hybrid_planner.planner import HybridPlanner
    from hybrid_planner.slow.prompts import build_prompt, save_prompt_images

    path = DATA / "SinD" / "CHN_SIND-831_1_T-75.cr.xml"
    scenario, pps = load_scenario(path)
    world = CommonRoadWorld(scenario, pps)
    params = vehicle_params()
    planner = HybridPlanner(
        dataclasses.replace(PlannerConfig(slow=SlowConfig(enabled=False)), vehicle=params)
    )
    ego = world.initial_ego(params)
    # the first step at which a light on the ego's route is red, else the initial step
    k = world.initial_time_step
    for step in range(k, k + 60):
        scene = world.scene(step, ego)
        if any(sl.light is not None and sl.light.must_stop for sl in scene.stop_lines):
            k = step
            break
    scene = world.scene(k, ego)
    result = planner.plan(scene)
    prompt = build_prompt(scene, result.candidates)
    out.mkdir(parents=True, exist_ok=True)
    bev, front = save_prompt_images(prompt, out, stem="sind_prompt")
    return [bev, front]


# ---------------------------------------------------------------- ablation


def _cr_job(job: tuple[str, str]) -> dict[str, Any]:
    from hybrid_planner.runners.commonroad import run_scenario

    warnings.filterwarnings("ignore")
    path, variant = job
    cfg = _ablation_config(variant)
    try:
        m = run_scenario(path, cfg, check=False).metrics
    except Exception as exc:  # one failing scenario is a row, not the end of the table
        return {"file": path, "variant": variant, "error": f"{type(exc).__name__}: {exc}"}
    m["variant"] = variant
    return m


def _hw_job(job: tuple[str, list[int], str]) -> dict[str, Any]:
    from hybrid_planner.planner import HybridPlanner
    from hybrid_planner.runners.highway import run_many

    warnings.filterwarnings("ignore")
    env_id, seeds, variant = job
    cfg = highway_env_config(_ablation_config(variant))
    res = run_many(lambda: HybridPlanner(cfg), env_id, seeds, baseline=False, progress=False)
    eps = res["episodes"]["planner"]
    s = res["planner"]
    s["discards"] = None  # per-episode runners are recreated on reset; not aggregated here
    return {"env_id": env_id, "variant": variant, "summary": s, "episodes": eps}


def ablation(seeds: list[int], workers: int, envs: list[str]) -> dict[str, Any]:
    """The ablation rows (see the module docstring)."""
    files = sorted(DATA.rglob("*.cr.xml"))
    jobs_cr = [(str(f), v) for v in ABLATION for f in files]
    jobs_hw = [(e, seeds, v) for v in ABLATION for e in envs]
    with mp.get_context("spawn").Pool(workers) as pool:
        cr = pool.map(_cr_job, jobs_cr, chunksize=1)
        hw = pool.map(_hw_job, jobs_hw, chunksize=1)
    rows: dict[str, Any] = {}
    for v in ABLATION:
        ms = [m for m in cr if m.get("variant") == v and "error" not in m]
        hws = [h for h in hw if h["variant"] == v]
        cycles = sum(m["steps"] for m in ms)
        rows[v] = {
            "commonroad_success": sum(bool(m["success"]) for m in ms),
            "commonroad_scenarios": len(ms),
            "commonroad_collision": sum(bool(m["collision"]) for m in ms),
            "commonroad_jerk_rms_median": float(np.median([m["jerk_rms"] for m in ms])),
            "commonroad_lat_accel_rms_median": float(np.median([m["lat_accel_rms"] for m in ms])),
            "commonroad_slow_call_rate": sum(m["slow_calls"] for m in ms) / max(cycles, 1),
            "commonroad_discards": sum(sum(m["slow_discards"].values()) for m in ms),
            "highway": {
                h["env_id"]: {
                    k: h["summary"][k]
                    for k in (
                        "crash_rate",
                        "arrival_rate",
                        "completion_rate",
                        "mean_speed",
                        "slow_call_rate",
                    )
                }
                for h in hws
            },
        }
    return {"seeds": seeds, "rows": rows, "commonroad": cr}


def ablation_table(res: dict[str, Any]) -> str:
    """Markdown table of :func:`ablation`."""
    envs = sorted(next(iter(res["rows"].values()))["highway"])  # may be empty
    head = (
        "| variant | CommonRoad success | collisions | jerk rms | lat. acc. rms | slow-call rate "
        "| discarded |" + "".join(f" {e} crash / arrival |" for e in envs)
    )
    lines = [head, "|" + "---|" * (7 + len(envs))]
    for v, r in res["rows"].items():
        hw = "".join(
            f" {r['highway'][e]['crash_rate']:.2f} / "
            + (
                "-"
                if r["highway"][e]["arrival_rate"] is None
                else f"{r['highway'][e]['arrival_rate']:.2f}"
            )
            + " |"
            for e in envs
        )
        lines.append(
            f"| {v} | {r['commonroad_success']}/{r['commonroad_scenarios']} "
            f"| {r['commonroad_collision']} | {r['commonroad_jerk_rms_median']:.2f} "
            f"| {r['commonroad_lat_accel_rms_median']:.2f} "
            f"| {r['commonroad_slow_call_rate']:.3f} | {r['commonroad_discards']} |{hw}"
        )
    return "\n".join(lines)


def main() -> None:
    from hybrid_planner.cli import parse_seeds

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("latency", "pictures", "ablation"), help="which figure")
    ap.add_argument("--out", default=None, help="output folder")
    ap.add_argument("--steps", type=int, default=150, help="latency: policy steps")
    ap.add_argument("--delay", type=float, default=2.0, help="latency: server delay [s]")
    ap.add_argument("--seeds", default="0-9", help="ablation: highway-env seeds")
    ap.add_argument("--workers", type=int, default=2, help="ablation: processes")
    ap.add_argument(
        "--envs",
        default="highway-fast-v0,merge-v0,roundabout-v0,intersection-v0",
        help="ablation: highway-env ids (empty: CommonRoad only)",
    )
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    if args.what == "pictures":
        for p in pictures(Path(args.out or "docs/img")):
            print(p)
        return
    out = Path(args.out or "out/bench")
    out.mkdir(parents=True, exist_ok=True)
    if args.what == "latency":
        res = latency(args.steps, args.delay)
        (out / "slow_latency.json").write_text(json.dumps(res, indent=1, default=str))
        print(json.dumps(res, indent=1, default=str))
        return
    envs = [e for e in args.envs.split(",") if e]
    res = ablation(parse_seeds(args.seeds), args.workers, envs)
    (out / "slow_ablation.json").write_text(json.dumps(res, indent=1, default=str))
    md = ablation_table(res)
    (out / "slow_ablation.md").write_text(md + "\n")
    print(md)


if __name__ == "__main__":
    main()
