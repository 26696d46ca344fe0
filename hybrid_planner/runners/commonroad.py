"""Closed loop against a CommonRoad scenario's recorded traffic (non-reactive log replay).

Each scenario step the planner sees the scene observable at that step, plans, and the ego
executes the plan for one step on the KS model (``runners/executor.py``). Dynamic obstacles
follow their log (trajectory, or occupancy centres of a set-based prediction) and vanish when
their recording ends; static obstacles stay for the whole run. The run ends when the goal is
reached, the goal's time window has closed, the ego has driven past the goal region and moved
away from it (it cannot reverse), or the ego collides with a recorded obstacle (the outcome is
decided).
The executed trajectory is written as a CommonRoad solution and checked with commonroad_dc's
solution checker; a solution that cannot be made or written (or a run of zero steps, which has
none) is recorded as ``metrics["solution_error"]``, the metrics are kept.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from hybrid_planner.adapters._commonroad_errors import one_line
from hybrid_planner.adapters.commonroad import (
    CommonRoadWorld,
    ScenarioCollisionChecker,
    ScenarioFileError,
    check_solution,
    check_time_step,
    load_scenario,
    make_solution,
    vehicle_params,
    write_solution,
)
from hybrid_planner.adapters.commonroad_goal import goal_reached, goal_time_window
from hybrid_planner.config import PlannerConfig
from hybrid_planner.metrics import (
    SwitchLog,
    comfort_stats,
    cycle_record,
    cycle_stats,
    json_line,
    travelled,
)
from hybrid_planner.planner import BOUND_TOL, HybridPlanner
from hybrid_planner.runners.executor import EXEC_SUBSTEPS, execution_error, plan_inputs
from hybrid_planner.types import CandidateStatus, EgoState, PlanResult
from solvers.constraints import ConstraintSet
from solvers.dynamics import centre_state_to_ks, ks_step, ks_to_centre_state

PASSED_MARGIN = 15.0  # [m] this much farther from the goal than the closest approach = passed
HISTORY_LEN = 10  # ego history rows in the scene


@dataclass
class ScenarioRun:
    """Outcome of one closed-loop run.

    Attributes:
        metrics: JSON-ready metrics (keys in docs/metrics.md).
        ks_centre: ``(N, 5)`` executed states x, y (centre), yaw, v, steering angle.
        inputs: ``(N-1, 2)`` accel [m/s^2], steering rate [rad/s] held over each step.
        results: the planner's result of every cycle (only when ``keep_results``).
        world: the scenario world (lanes, goal) for plotting.
    """

    metrics: dict[str, Any]
    ks_centre: np.ndarray
    inputs: np.ndarray
    results: list[PlanResult] = field(default_factory=list)
    world: CommonRoadWorld | None = None


def run_scenario(
    scenario_path: str | Path,
    config: PlannerConfig | None = None,
    *,
    solution_path: str | Path | None = None,
    vehicle_type: str = "BMW_320i",
    cost_function: str = "SM1",
    log_path: str | Path | None = None,
    check: bool = True,
    keep_results: bool = False,
    max_steps: int | None = None,
) -> ScenarioRun:
    """Run the planner in closed loop on one scenario file.

    Args:
        scenario_path: CommonRoad scenario XML.
        config: planner configuration (its ``vehicle`` is replaced by ``vehicle_type``'s).
        solution_path: where to write the solution XML (None: not written, still checked).
            When it cannot be written (or the run has no step), ``metrics["solution_error"]``
            says why; nothing raises.
        vehicle_type: CommonRoad vehicle (BMW_320i, FORD_ESCORT, VW_VANAGON).
        cost_function: CommonRoad cost function id written into the solution.
        log_path: JSON lines, one record per cycle (its folder is created).
        check: run commonroad_dc's solution checks (feasibility costs ~10 ms per step).
        keep_results: keep every PlanResult (memory!).
        max_steps: stop after this many steps (None: until the goal's time window closes).

    Raises:
        ScenarioFileError: missing or malformed scenario file, or one whose content
            commonroad_dc cannot check (the message names the file and the cause).
    """
    scenario, pps = load_scenario(scenario_path)
    dt_warnings = check_time_step(scenario)  # load_scenario warned; the metrics keep them too
    params = vehicle_params(vehicle_type)
    cfg = replace(config or PlannerConfig(), vehicle=params)
    planner = HybridPlanner(cfg)
    recorded = cfg.prediction.method == "recorded"
    future_len = int(math.ceil(cfg.fast.horizon_s / scenario.dt)) + 1
    world = CommonRoadWorld(
        scenario,
        pps,
        history_len=HISTORY_LEN,
        include_recorded_future=recorded,
        future_len=future_len,
    )
    problem = world.planning_problem
    k0 = world.initial_time_step
    window = goal_time_window(problem)
    last_step = window[1] if window is not None else world.final_time_step
    if max_steps is not None:
        last_step = min(last_step, k0 + max_steps)
    goal_polys = [shapely.Polygon(p) for p in world.goal.polygons]
    try:
        checker = ScenarioCollisionChecker(scenario, params)
    except ScenarioFileError as exc:
        raise ScenarioFileError(f"{scenario_path}: {exc}") from None

    ego0 = world.initial_ego(params)
    ks = centre_state_to_ks(ego0.state, 0.0, params)
    centre = [np.append(ego0.state, 0.0)]
    inputs: list[np.ndarray] = []
    wall: list[float] = []
    cpu: list[float] = []
    solver_s: list[float] = []  # per cycle: the solver stage (smoothing + refinement) [s]
    results: list[PlanResult] = []
    fallback_cycles = 0
    switch_log = SwitchLog()
    over_limit = 0.0  # [m/s] largest excess of the ego's speed over the signed limit
    bounds = ConstraintSet.from_vehicle(params)
    plan_violation = 0.0  # largest vehicle-bound violation of a chosen plan (mixed units)
    smoothed_violation = 0.0  # the same over every candidate a solver returned
    smoothed_beyond = 0  # such candidates beyond a vehicle bound by more than BOUND_TOL
    exec_lat: list[float] = []  # per step: |executed centre - plan at dt| across the plan [m]
    exec_yaw: list[float] = []  # per step: |executed yaw - plan's yaw at dt| [rad]
    status_counts: dict[str, int] = {}
    chosen_counts: dict[str, int] = {}  # cycles per source of the chosen candidate
    initial_in_goal = goal_reached(problem, k0, centre[0])
    reason = "time_window_closed"
    best_dist = math.inf
    if log_path is not None:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
    log = open(log_path, "w") if log_path is not None else None  # noqa: SIM115
    try:
        k = k0
        while k < last_step:
            hist = np.array([c[:4] for c in centre[-HISTORY_LEN - 1 : -1]]).reshape(-1, 4)
            ego = EgoState(
                state=centre[-1][:4],
                length=params.length,
                width=params.width,
                accel=float(inputs[-1][0]) if inputs else ego0.accel,
                steer=float(ks[4]),
                history=hist,
                history_valid=np.ones(hist.shape[0], dtype=bool),
            )
            scene = world.scene(k, ego)
            over_limit = max(over_limit, float(ego.state[3]) - scene.speed_limit)
            w0, c0 = time.perf_counter(), time.process_time()
            result = planner.plan(scene)
            wall.append(time.perf_counter() - w0)
            cpu.append(time.process_time() - c0)
            solver_s.append(
                result.timings_s.get("smooth", 0.0) + result.timings_s.get("refine", 0.0)
            )
            if result.chosen < 0:
                fallback_cycles += 1
            family = (
                result.candidates.source[result.chosen].split("/")[0]
                if result.chosen >= 0
                else "fallback"
            )
            chosen_counts[family] = chosen_counts.get(family, 0) + 1
            switch_log.add(result.pathway.value, result.switch_reason, result.ask_slow)
            tr = result.trajectory
            viol = bounds.max_violation(tr.states[None], tr.controls[None], tr.dt)
            plan_violation = max(plan_violation, float(viol[0]))
            solved = ~np.isin(
                result.status, (CandidateStatus.NOT_SMOOTHED, CandidateStatus.NON_FINITE)
            )
            if solved.any():
                cand = result.candidates
                viol = bounds.max_violation(cand.states[solved], cand.controls[solved], cand.dt)
                smoothed_violation = max(smoothed_violation, float(viol.max()))
                smoothed_beyond += int(np.count_nonzero(viol > BOUND_TOL))
            for s in result.status:
                name = CandidateStatus(int(s)).name.lower()
                status_counts[name] = status_counts.get(name, 0) + 1
            if keep_results:
                results.append(result)
            u = plan_inputs(ks, result.trajectory, scenario.dt, params)
            ks = ks_step(ks, u, scenario.dt, params, substeps=EXEC_SUBSTEPS)
            lat_err, yaw_err = execution_error(ks, result.trajectory, scenario.dt, params)
            exec_lat.append(abs(lat_err))
            exec_yaw.append(abs(yaw_err))
            inputs.append(u)
            k += 1
            c = np.concatenate((ks_to_centre_state(ks, params), ks[4:5]))
            centre.append(c)
            if log is not None:
                log.write(json_line(cycle_record(k - 1, result, wall[-1], cpu[-1])) + "\n")
            if goal_reached(problem, k, c):
                reason = "goal_reached"
                break
            if checker.collides(k, float(c[0]), float(c[1]), float(c[2])):
                reason = "collision"  # the outcome is decided; replay stops here
                break
            if goal_polys:
                dist = min(p.distance(shapely.Point(c[0], c[1])) for p in goal_polys)
                best_dist = min(best_dist, dist)
                if dist > best_dist + PASSED_MARGIN:
                    reason = "passed_goal"
                    break
    finally:
        if log is not None:
            log.close()

    ks_centre = np.array(centre)
    inputs_arr = np.array(inputs).reshape(-1, 2)
    coll = checker.check(ks_centre, k0)
    metrics: dict[str, Any] = {
        "scenario": str(scenario.scenario_id),
        "file": str(scenario_path),
        "dt": float(scenario.dt),
        "dt_warnings": dt_warnings,
        "prediction": cfg.prediction.method,
        "privileged_prediction": recorded,
        "goal_reached": reason == "goal_reached",
        "termination": reason,
        "initial_in_goal": bool(initial_in_goal),
        "collision": bool(coll.collision),
        "first_collision_step": coll.first_collision_step,
        "collision_obstacle_ids": list(coll.collision_obstacle_ids),
        "offroad": bool(coll.offroad),
        "first_offroad_step": coll.first_offroad_step,
        "steps": int(ks_centre.shape[0] - 1),
        "distance_m": travelled(ks_centre),
        "mean_speed": float(np.mean(ks_centre[:, 3])),
        "fallback_cycles": fallback_cycles,
        **switch_log.summary(),
        "slow_discards": planner.slow.discards.as_dict() if planner.slow is not None else {},
        "candidate_status_counts": status_counts,
        "chosen_source_counts": chosen_counts,
        **cycle_stats(wall, cpu),
        # the solver stage's wall time per cycle (PlanResult.timings_s "smooth" + "refine")
        "solver_stage_ms_p50": float(np.percentile(solver_s, 50)) * 1e3 if solver_s else math.nan,
        "solver_stage_ms_p95": float(np.percentile(solver_s, 95)) * 1e3 if solver_s else math.nan,
        **comfort_stats(
            ks_centre[:, :4], inputs_arr[:, 0], scenario.dt, params.wheelbase, ks_centre[:, 4]
        ),
    }
    planner.close()
    metrics["speed_over_limit_max"] = over_limit
    metrics["plan_bound_violation_max"] = plan_violation
    metrics["smoothed_bound_violation_max"] = smoothed_violation
    metrics["smoothed_beyond_bounds"] = smoothed_beyond
    # how closely the one-input-pair-per-world-step execution followed the chosen plans
    # (runners.executor.execution_error; 0 where a plan is a linear steering ramp over the step)
    metrics["execution_lat_error_max"] = max(exec_lat, default=0.0)
    metrics["execution_lat_error_mean"] = float(np.mean(exec_lat)) if exec_lat else 0.0
    metrics["execution_yaw_error_max"] = max(exec_yaw, default=0.0)
    metrics["success"] = bool(
        metrics["goal_reached"] and not metrics["collision"] and not metrics["offroad"]
    )
    if ks_centre.shape[0] >= 2:
        pp_id = world.planning_problem_id
        # the run's metrics are worth keeping whatever goes wrong with its solution
        solution = None
        try:
            solution = make_solution(
                scenario, pps, pp_id, ks_centre, k0, vehicle_type, cost_function
            )
        except Exception as exc:
            metrics["solution_error"] = f"cannot make the solution: {one_line(exc, whole=True)}"
        if solution is not None and solution_path is not None:
            try:
                write_solution(
                    solution_path, scenario, pps, pp_id, ks_centre, k0, vehicle_type, cost_function
                )
            except Exception as exc:
                metrics["solution_error"] = (
                    f"cannot write {solution_path}: {one_line(exc, whole=True)}"
                )
        if check and solution is not None:
            res = check_solution(scenario, pps, solution)
            metrics["solution_check"] = {k: v for k, v in res.items() if k != "messages"} | {
                "messages": res.get("messages", {})
            }
            metrics["feasible"] = bool(res.get("solution_feasible", False))
            metrics["starts_at_correct_state"] = bool(res.get("starts_at_correct_state", False))
    else:
        metrics["solution_error"] = (
            f"no step executed (termination: {reason}): there is no trajectory to write"
        )
    return ScenarioRun(metrics, ks_centre, inputs_arr, results, world)
