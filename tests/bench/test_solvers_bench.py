"""The solver benchmark's recorded closed-loop case runs end to end (tiny sizes)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench import solvers_bench
from solvers.qp_smoother import QPSmoother
from tests.hybrid_planner.data_paths import data_dir


def test_recorded_planner_calls_are_replayed() -> None:
    files = [data_dir() / solvers_bench.RECORDED[0]]
    calls = solvers_bench.record_planner_calls(files, steps=3)
    assert len(calls) == 3  # one smoothing-stage call per cycle (refinement calls are K = 1)
    assert all(np.shape(c[2][2])[0] > 1 for c in calls)
    # replays do each call's whole work: no time budget is recorded
    assert all("time_budget_s" not in c[3] for c in calls)
    out = solvers_bench.bench_recorded(calls, passes=1)
    assert out["calls"] == 3 and out["K_median"] > 1 and out["T_median"] > 1
    assert out["stage"]["median_ms"] > 0.0 and out["bare_update_solve"]["median_ms"] > 0.0
    assert sum(out["status_counts"]) == 3 * out["K_median"]
    # the bare replay solves the QPs the stage solved (every stage call ran some QPs here)
    assert out["qps_per_call_mean"] >= 1.0


def test_recorded_case_skips_without_data(tmp_path: Path) -> None:
    out = solvers_bench._recorded_case(tmp_path, steps=3, passes=1)
    assert "recorded_planner_calls" not in out
    assert "not found" in out["recorded_skipped"]


def test_recorded_case_takes_the_scenarios_it_is_given(tmp_path: Path) -> None:
    out = solvers_bench._recorded_case(tmp_path, 3, 1, ("SinD/none.cr.xml",))
    assert "SinD/none.cr.xml" in out["recorded_skipped"]
    assert solvers_bench.RECORDED[0] not in out["recorded_skipped"]


def test_first_call_case_times_a_new_smoothers_first_call() -> None:
    # the bench's first-call case measures what a new smoother's first call solves (zero duals,
    # OSQP's configured rho); the default case the identical call repeated, whose slots start
    # from what the previous run left (here fewer OSQP iterations)
    sc = solvers_bench.make_scene(6, 20, 10)
    args = (sc["x0"], sc["steer0"], sc["ref_states"], sc["ref_controls"], 0.1, sc["constraints"])
    first = QPSmoother(sc["params"]).smooth(*args)
    fresh = solvers_bench.bench_stage(6, 20, 10, 3, first_call=True)
    repeated = solvers_bench.bench_stage(6, 20, 10, 3)
    assert fresh["first_call"] and not repeated["first_call"]
    assert fresh["osqp_iterations_mean"] == float(first.qp_iterations.mean())
    assert repeated["osqp_iterations_mean"] < fresh["osqp_iterations_mean"]
    assert fresh["ratio_paired_stage_vs_bare_update_solve"] is not None
    lo, hi = fresh["ratio_paired_quartiles"]
    assert 0.0 < lo <= fresh["ratio_paired_stage_vs_bare_update_solve"] <= hi


def test_refiner_settings_case_runs_every_setting() -> None:
    from bench.solvers_bench import REFINER_SETTINGS, bench_refiner_settings

    out = bench_refiner_settings(k=3, t=10)
    for name in REFINER_SETTINGS:
        r = out[name]
        assert sum(r["status_counts"]) == 3 and r["sqp_iterations"] >= 0
        assert r["median_ms"] > 0.0 and r["max_ms"] >= r["median_ms"]
    # the default solves these as IPOPT does
    default = out["+ qrqp 100 its per QP (default)"]
    assert default["status_counts"][0] == 3 and default["max_state_gap_to_ipopt"] < 1e-4


def test_accuracy_case_measures_the_gaps_to_exact_answers() -> None:
    out = solvers_bench.bench_accuracy(4, 12, 1, ((1e-4, 2, 200), (1e-8, 3, 100_000)))
    assert out["K"] == 4 and out["nlp_solved"] == 4
    default, tight = out["settings"]
    assert default["default"] and not tight["default"]
    assert sum(default["status_counts"]) == 4 and default["osqp_iterations"] > 0
    # OSQP at 1e-8 gives the exact QPs' answers; 3 SQP iterations of them come close to the
    # NLP optimum on these candidates, closer than the default's 2 at 1e-4
    assert tight["gap_to_exact_qp"]["max_m"] < 1e-5
    assert tight["gap_to_nlp_optimum"]["median_m"] < default["gap_to_nlp_optimum"]["median_m"]
    assert tight["osqp_iterations"] > default["osqp_iterations"]
    assert default["time_ratio_vs_first"] == 1.0
    for r in out["settings"]:
        g = r["gap_to_exact_qp"]
        assert g["n"] == 4 and 0.0 <= g["median_m"] <= g["p90_m"] <= g["max_m"]


def test_plot_results_writes_the_figure(tmp_path: Path) -> None:
    # the figure make bench writes beside the JSON (out/bench/solvers.png), from the same dict
    stage = solvers_bench.bench_stage(4, 10, 5, 3)
    be = {"K": 4, "T": 10, "osqp_per_candidate": {"median_ms": 1.0}}
    be["qpsolvers:piqp"] = {"ratio_vs_osqp": 2.0, "median_ms": 2.0, "max_state_gap_to_osqp": 0.0}
    col = {"numpy_collide": {"median_ms": 0.1}, "fcl_collide": {"median_ms": 10.0}}
    results = {
        "stage_K18_T30": stage,
        "stage_K60_T50": stage,
        "backends": be,
        "backends_K60_T50": {**be, "K": 60, "T": 50},
        "collision": {"K18_T30": col},
        "accuracy": [solvers_bench.bench_accuracy(3, 10, 1, ((1e-4, 2, 200), (1e-6, 3, 4000)))],
        "threads": solvers_bench.bench_threads(3, cases=((4, 10, 5),)),
    }
    out = solvers_bench.plot_results(results, tmp_path / "solvers.png")
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_threads_case_compares_one_thread_with_two() -> None:
    out = solvers_bench.bench_threads(3, cases=((6, 20, 10),))
    assert out["threads"] == 2 and set(out) == {"threads", "cpus", "K6_T20_repeated", "K6_T20_warm"}
    for name in ("K6_T20_repeated", "K6_T20_warm"):
        r = out[name]
        assert r["same_results"]  # (SmootherConfig.threads gives the same bits)
        assert r["one_thread"]["n"] == 3 and r["threads"]["median_ms"] > 0.0
        assert r["ratio_paired_threads_vs_one"] is not None


def test_recorded_planner_calls_give_the_same_bits_on_two_threads() -> None:
    # the planner's own smoothing calls (closed loop on highD: corridor, speed limit, keep-out,
    # accel0, warm starts), replayed in order on one smoother per thread count
    from dataclasses import replace

    calls = solvers_bench.record_planner_calls([data_dir() / solvers_bench.RECORDED[0]], steps=4)
    assert len(calls) == 4
    params, config = calls[0][0], calls[0][1]
    one = QPSmoother(params, config)
    two = QPSmoother(params, replace(config, threads=2))
    solved = 0
    for _params, _config, args, kwargs in calls:
        a, b = one.smooth(*args, **kwargs), two.smooth(*args, **kwargs)
        solved += int(a.qp_iterations.sum() > 0)
        for name in ("states", "controls", "status", "qp_iterations", "dynamics_residual"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert solved >= 2  # (calls that solved QPs, not only shortcuts)
