"""CommonRoad solutions: vehicle parameters, writing, checking, collision/off-road metrics.

Collision and road-boundary checks use commonroad_dc's own machinery (``pycrcc`` collision
checker of the scenario's obstacles; the road boundary triangulation its solution checker
builds with ``construction.construct(scenario, ["section_triangles", "triangulation"])``), so a
trajectory our metrics call collision-free is one the solution checker accepts as well.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from commonroad.common.solution import (
    CommonRoadSolutionReader,
    CommonRoadSolutionWriter,
    CostFunction,
    PlanningProblemSolution,
    Solution,
    VehicleModel,
    VehicleType,
)
from commonroad.planning.planning_problem import PlanningProblemSet
from commonroad.prediction.prediction import TrajectoryPrediction
from commonroad.scenario.scenario import Scenario
from commonroad.scenario.state import KSState
from commonroad.scenario.trajectory import Trajectory as CrTrajectory

from hybrid_planner.adapters._commonroad_errors import ScenarioFileError, one_line
from solvers.dynamics import VehicleParams


def _dc(module: str) -> Any:
    """Import a commonroad_dc module.

    Through importlib so that mypy does not follow it: commonroad_dc ships a ``pycrcc.pyi``
    stub that is not valid Python syntax and would stop mypy for the whole project.
    """
    return importlib.import_module(module)


#: The checks :func:`check_solution` runs, in order.
CHECKS = (
    "starts_at_correct_state",
    "solution_feasible",
    "goal_reached",
    "obstacle_collision",
    "boundary_collision",
)


def _vehicle_type(vehicle_type: str) -> VehicleType:
    try:
        return VehicleType[vehicle_type]
    except KeyError:
        known = ", ".join(v.name for v in VehicleType)
        raise ValueError(
            f"unknown CommonRoad vehicle type {vehicle_type!r} (known: {known})"
        ) from None


def vehicle_params(vehicle_type: str = "BMW_320i") -> VehicleParams:
    """KS vehicle parameters of a CommonRoad vehicle type from ``vehiclemodels``.

    Args:
        vehicle_type: ``FORD_ESCORT`` (vehicle 1), ``BMW_320i`` (2), ``VW_VANAGON`` (3).

    Returns:
        Geometry [m], steering [rad, rad/s] and longitudinal [m/s, m/s^2] limits.

    Raises:
        ValueError: unknown vehicle type.
    """
    from vehiclemodels import parameters_vehicle1, parameters_vehicle2, parameters_vehicle3

    factories = {
        "FORD_ESCORT": parameters_vehicle1.parameters_vehicle1,
        "BMW_320i": parameters_vehicle2.parameters_vehicle2,
        "VW_VANAGON": parameters_vehicle3.parameters_vehicle3,
    }
    if vehicle_type not in factories:
        raise ValueError(
            f"unknown vehicle type {vehicle_type!r} (known: {', '.join(sorted(factories))})"
        )
    return vehicle_params_from(factories[vehicle_type]())


def vehicle_params_from(p: Any) -> VehicleParams:
    """:class:`VehicleParams` of a ``vehiclemodels`` parameter set (``parameters_vehicleN()``)."""
    return VehicleParams(
        length=float(p.l),
        width=float(p.w),
        a=float(p.a),
        b=float(p.b),
        steer_min=float(p.steering.min),
        steer_max=float(p.steering.max),
        steer_rate_min=float(p.steering.v_min),
        steer_rate_max=float(p.steering.v_max),
        v_min=float(p.longitudinal.v_min),
        v_max=float(p.longitudinal.v_max),
        v_switch=float(p.longitudinal.v_switch),
        a_max=float(p.longitudinal.a_max),
    )


def _ks_array(ks_states: Any) -> np.ndarray:
    arr = np.asarray(ks_states, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 5 or arr.shape[0] < 1:
        raise ValueError(f"ks_states: expected shape (N, 5), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError("ks_states: non-finite values")
    return arr


def make_solution(
    scenario: Scenario,
    planning_problem_set: PlanningProblemSet,
    planning_problem_id: int,
    ks_states: Any,
    initial_time_step: int | None = None,
    vehicle_type: str = "BMW_320i",
    cost_function: str = "SM1",
) -> Solution:
    """A CommonRoad KS-trajectory :class:`Solution` (see :func:`write_solution`)."""
    pps = planning_problem_set.planning_problem_dict
    if planning_problem_id not in pps:
        raise ValueError(f"no planning problem {planning_problem_id} (have {sorted(pps)})")
    arr = _ks_array(ks_states)
    pp = pps[planning_problem_id]
    k0 = int(pp.initial_state.time_step) if initial_time_step is None else int(initial_time_step)
    # continuous yaw (no jumps at +-pi) starting at the branch of the planning problem's yaw,
    # which is what starts_at_correct_state compares against without wrapping
    yaw = np.unwrap(arr[:, 2])
    ref = float(getattr(pp.initial_state, "orientation", yaw[0]))
    yaw = yaw + 2.0 * np.pi * np.round((ref - yaw[0]) / (2.0 * np.pi))
    states = [
        KSState(
            time_step=k0 + i,
            position=np.array([arr[i, 0], arr[i, 1]]),
            orientation=float(yaw[i]),
            velocity=float(arr[i, 3]),
            steering_angle=float(arr[i, 4]),
        )
        for i in range(arr.shape[0])
    ]
    try:
        cost = CostFunction[cost_function]
    except KeyError:
        known = ", ".join(c.name for c in CostFunction)
        raise ValueError(f"unknown cost function {cost_function!r} (known: {known})") from None
    pps_sol = PlanningProblemSolution(
        planning_problem_id=int(planning_problem_id),
        vehicle_model=VehicleModel.KS,
        vehicle_type=_vehicle_type(vehicle_type),
        cost_function=cost,
        trajectory=CrTrajectory(initial_time_step=k0, state_list=states),
    )
    return Solution(scenario.scenario_id, [pps_sol])


def write_solution(
    path: str | os.PathLike[str],
    scenario: Scenario,
    planning_problem_set: PlanningProblemSet,
    planning_problem_id: int,
    ks_states: Any,
    initial_time_step: int | None = None,
    vehicle_type: str = "BMW_320i",
    cost_function: str = "SM1",
) -> Solution:
    """Write a CommonRoad solution XML with a KS-state trajectory.

    Args:
        path: output file (its directory is created; an existing file is overwritten).
        scenario: the scenario solved.
        planning_problem_set: its planning problems.
        planning_problem_id: the problem the trajectory solves.
        ks_states: ``(N, 5)`` x_centre [m], y_centre [m], yaw [rad], v [m/s], steering angle
            [rad] at consecutive scenario time steps; row 0 is the planning problem's initial
            state. Positions are vehicle centres (CommonRoad KS states are; the checker shifts
            to the rear axle itself).
        initial_time_step: time step of row 0; default the planning problem's initial step.
        vehicle_type: ``FORD_ESCORT``, ``BMW_320i`` or ``VW_VANAGON``.
        cost_function: CommonRoad cost function name (``SM1``, ``JB1``, ``WX1``, ...).

    Returns:
        The solution object written.

    Raises:
        ValueError: bad shapes, non-finite values, unknown vehicle type or cost function.
    """
    solution = make_solution(
        scenario,
        planning_problem_set,
        planning_problem_id,
        ks_states,
        initial_time_step,
        vehicle_type,
        cost_function,
    )
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    CommonRoadSolutionWriter(solution).write_to_file(
        output_path=str(out.parent), filename=out.name, overwrite=True
    )
    return solution


def _message(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    cause = exc.__cause__
    if cause is not None and str(cause):
        text += f" ({type(cause).__name__}: {' '.join(str(cause).split())})"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def check_solution(
    scenario: Scenario,
    planning_problem_set: PlanningProblemSet,
    solution: Solution | str | os.PathLike[str],
    checks: Iterable[str] = CHECKS,
) -> dict[str, Any]:
    """Run commonroad_dc's solution checks; never raises.

    Args:
        scenario: the scenario.
        planning_problem_set: its planning problems.
        solution: a :class:`Solution` or the path of a solution XML.
        checks: subset of ``CHECKS`` to run (feasibility costs one small optimisation per step).

    Returns:
        ``{"starts_at_correct_state": bool, "solution_feasible": bool, "goal_reached": bool,
        "obstacle_collision": bool, "boundary_collision": bool, "valid": bool,
        "messages": {check: str}}``. The first three are True when the check passes; the two
        collision flags are True when a collision was found *or the check could not run*
        (its message says which). ``valid`` is True when every check that ran passed. Checks not
        run are absent. ``messages`` holds a line for each failed check.
    """
    wanted = [c for c in CHECKS if c in set(checks)]
    unknown = set(checks) - set(CHECKS)
    result: dict[str, Any] = {}
    messages: dict[str, str] = {}
    for name in unknown:
        messages[name] = "unknown check"
    if not isinstance(solution, Solution):
        try:
            solution = CommonRoadSolutionReader.open(str(solution))
        except Exception as exc:
            for name in wanted:
                result[name] = name.endswith("collision")
                messages[name] = f"cannot read solution: {_message(exc)}"
            result["valid"] = False
            result["messages"] = messages
            return result

    sc = _dc("commonroad_dc.feasibility.solution_checker")

    sol: Solution = solution
    for name in wanted:
        try:
            if name == "starts_at_correct_state":
                result[name] = bool(sc.starts_at_correct_state(sol, planning_problem_set))
            elif name == "solution_feasible":
                res = sc.solution_feasible(sol, scenario.dt, planning_problem_set)
                bad = [pid for pid, r in res.items() if not r[0]]
                result[name] = not bad
                if bad:
                    messages[name] = f"infeasible planning problem solution(s) {bad}"
            elif name == "goal_reached":
                result[name] = bool(sc.goal_reached(scenario, planning_problem_set, sol))
            elif name == "obstacle_collision":
                result[name] = bool(sc.obstacle_collision(scenario, planning_problem_set, sol))
            elif name == "boundary_collision":
                result[name] = bool(sc.boundary_collision(scenario, planning_problem_set, sol))
        except Exception as exc:  # the checker reports failures by raising
            result[name] = name.endswith("collision")
            messages[name] = _message(exc)
        else:
            if name == "starts_at_correct_state" and not result[name]:
                messages[name] = "solution does not start at the initial state"
            if name == "goal_reached" and not result[name]:
                messages[name] = "goal not reached"
    result["valid"] = (
        all((not result[n]) if n.endswith("collision") else result[n] for n in wanted)
        and not unknown
    )
    result["messages"] = messages
    return result


# --------------------------------------------------------------------------------------------
# collision and off-road metrics


@dataclass(frozen=True, slots=True)
class CollisionResult:
    """Outcome of :func:`collision_and_offroad`.

    Attributes:
        collision: the ego's box overlaps a recorded obstacle at some step.
        offroad: the ego's box overlaps the road boundary, or its centre is on no lanelet, at
            some step.
        first_collision_step: scenario time step of the first collision, or None.
        first_offroad_step: scenario time step of the first boundary violation, or None.
        collision_obstacle_ids: ids of the obstacles hit at the first collision step.
    """

    collision: bool
    offroad: bool
    first_collision_step: int | None
    first_offroad_step: int | None
    collision_obstacle_ids: tuple[int, ...] = ()


class ScenarioCollisionChecker:
    """commonroad_dc collision checkers of one scenario, built once, queried per step.

    Args:
        scenario: the scenario (obstacles as time-variant ``pycrcc`` objects).
        params: ego geometry (length, width of the box centred on the state).

    Raises:
        ScenarioFileError: commonroad_dc cannot build its checkers for this scenario: a
            dynamic obstacle state without orientation (named), or any failure inside
            commonroad_dc (no lanelets, degenerate lanelets, ...), as one line naming the
            scenario and the cause.
    """

    def __init__(self, scenario: Scenario, params: VehicleParams | None = None) -> None:
        construction = _dc("commonroad_dc.boundary.construction")
        dispatch = _dc("commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch")

        self.params = params if params is not None else VehicleParams()
        _require_orientation(scenario)
        try:
            self._obstacles = dispatch.create_collision_checker(scenario)
            boundary = construction.construct(scenario, ["section_triangles", "triangulation"])
            self._boundary = _dc("commonroad_dc.pycrcc").CollisionChecker()
            self._boundary.add_collision_object(boundary["triangulation"])
            # the triangulated boundary only covers a band around the road, so a box entirely
            # beyond that band would not touch it: there, "no lanelet under the centre" decides
            road = shapely.union_all(
                [ll.polygon.shapely_object for ll in scenario.lanelet_network.lanelets]
            )
        except Exception as exc:  # commonroad_dc raises anything from IndexError to ValueError
            raise ScenarioFileError(
                f"scenario {scenario.scenario_id}: commonroad_dc cannot build its collision "
                f"checker: {one_line(exc)}"
            ) from exc
        shapely.prepare(road)
        self._road = road
        self._slices: dict[int, Any] = {}
        self._ids = [o.obstacle_id for o in scenario.obstacles]
        self._scenario = scenario

    def _box(self, x: float, y: float, yaw: float) -> Any:
        p = self.params
        return _dc("commonroad_dc.pycrcc").RectOBB(
            0.5 * p.length, 0.5 * p.width, float(yaw), float(x), float(y)
        )

    def _slice(self, time_step: int) -> Any:
        cc = self._slices.get(time_step)
        if cc is None:
            cc = self._obstacles.time_slice(int(time_step))
            if len(self._slices) > 512:
                self._slices.clear()
            self._slices[time_step] = cc
        return cc

    def collides(self, time_step: int, x: float, y: float, yaw: float) -> bool:
        """Ego box at centre (x, y) [m], heading yaw [rad] overlaps an obstacle at this step."""
        return bool(self._slice(time_step).collide(self._box(x, y, yaw)))

    def offroad(self, x: float, y: float, yaw: float) -> bool:
        """Ego box overlaps the road boundary, or its centre is on no lanelet at all.

        The first is commonroad_dc's ``boundary_collision`` verdict (triangulated band outside
        the road); the second catches a box beyond that band, which the band cannot see.
        """
        if self._boundary.collide(self._box(x, y, yaw)):
            return True
        return not bool(shapely.contains_xy(self._road, float(x), float(y)))

    def colliding_ids(self, time_step: int, x: float, y: float, yaw: float) -> tuple[int, ...]:
        """Ids of the obstacles the ego box overlaps at this step (slow; for reporting)."""
        create_collision_object = _dc(
            "commonroad_dc.collision.collision_detection.pycrcc_collision_dispatch"
        ).create_collision_object
        box = self._box(x, y, yaw)
        hit = []
        for obs in self._scenario.obstacles:
            occ = obs.occupancy_at_time(int(time_step))
            if occ is None:
                continue
            if create_collision_object(occ.shape).collide(box):
                hit.append(int(obs.obstacle_id))
        return tuple(hit)

    def check(self, ks_states_centre: Any, initial_time_step: int) -> CollisionResult:
        """Check a trajectory ``(N, >=3)`` [x_centre, y_centre, yaw, ...] from a time step."""
        arr = np.asarray(ks_states_centre, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] < 3:
            raise ValueError(f"ks_states_centre: expected shape (N, 5), got {arr.shape}")
        first_col: int | None = None
        first_off: int | None = None
        ids: tuple[int, ...] = ()
        for i, (x, y, yaw) in enumerate(arr[:, :3]):
            k = int(initial_time_step) + i
            if first_col is None and self.collides(k, x, y, yaw):
                first_col = k
                ids = self.colliding_ids(k, x, y, yaw)
            if first_off is None and self.offroad(x, y, yaw):
                first_off = k
            if first_col is not None and first_off is not None:
                break
        return CollisionResult(
            collision=first_col is not None,
            offroad=first_off is not None,
            first_collision_step=first_col,
            first_offroad_step=first_off,
            collision_obstacle_ids=ids,
        )


def _require_orientation(scenario: Scenario) -> None:
    """commonroad-io builds a trajectory's occupancies from each state's orientation (or
    ``velocity_y``); without either it fails deep inside with an AttributeError."""
    for obs in scenario.dynamic_obstacles:
        pred = obs.prediction
        states = [obs.initial_state]
        if isinstance(pred, TrajectoryPrediction):
            states += list(pred.trajectory.state_list)
        for st in states:
            if getattr(st, "orientation", None) is None and getattr(st, "velocity_y", None) is None:
                raise ScenarioFileError(
                    f"scenario {scenario.scenario_id}: obstacle {obs.obstacle_id}: state at time "
                    f"step {st.time_step} has no orientation (commonroad_dc's collision checker "
                    "needs one)"
                )


def collision_and_offroad(
    scenario: Scenario,
    ks_states_centre: Any,
    initial_time_step: int,
    vehicle_params: VehicleParams | None = None,
    checker: ScenarioCollisionChecker | None = None,
) -> CollisionResult:
    """Collision with recorded obstacles and road-boundary violation of an ego trajectory.

    Uses commonroad_dc (see the module docstring); pass a :class:`ScenarioCollisionChecker`
    to reuse its checkers across calls (building the boundary costs ~0.1-1 s).

    Args:
        scenario: the scenario.
        ks_states_centre: ``(N, 5)`` (or ``(N, 4)``) x_centre [m], y_centre [m], yaw [rad], ...
            at consecutive time steps from ``initial_time_step``.
        initial_time_step: scenario time step of row 0.
        vehicle_params: ego box size; default BMW 320i.
        checker: prebuilt checker for this scenario.
    """
    cc = checker if checker is not None else ScenarioCollisionChecker(scenario, vehicle_params)
    return cc.check(ks_states_centre, initial_time_step)
