"""Open-loop evaluation on recorded traffic: each recorded vehicle in turn is the ego.

For a sample (a recorded vehicle at a time step k of a CommonRoad file) the planner plans one
cycle from the vehicle's recorded state, with every other road user as it was recorded, and
the plan is compared with what the vehicle did next (the nuScenes-style open-loop metrics the
FASIONAD paper reports):

* **L2 at 1 / 2 / 3 s**: distance [m] between the plan's centre position and the recorded one
  at that time;
* **collision within 1 / 2 / 3 s**: whether the plan's box (the recorded vehicle's size) overlaps
  a box of another recorded road user at any recorded step up to that time (the others as they
  were recorded, not reacting to the plan).

A constant-velocity extrapolation of the same state (straight on at the current speed and
heading) is scored the same way in the same run, as the baseline to read the planner's figures
against.

What the planner gets per sample: the vehicle's recorded state now (its speed along the
heading), its past ``history_len`` recorded states, its acceleration and a steering angle from
its recorded speed and yaw rate (kinematic single-track: ``atan(l_wb psi' / v)``), the other road
users now with their recorded history (never their future), the lanes, stop lines and lights at
k, and a **route** from the lanelet it is on to the lanelet of its last recorded position (the
shortest route, as a navigation system given its destination would plan; the nuScenes
evaluation gives a driving command for the same purpose). There is no goal region: the planner
drives on along the route. It plans one cycle from a reset state, so the slow pathway, whose
answers apply from the next cycle, is off.

The time step is the file's (0.2 s highD / exiD, 0.5 s SinD): the horizons must be multiples of
it. Samples are taken every ``stride_s`` seconds of each vehicle's recording from the step at
which it has ``history_len`` recorded states on, while its recording covers the longest
horizon; ``max_samples_per_file`` spreads a cap evenly over a file's samples.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from hybrid_planner.config import PlannerConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.types import AgentKind, Agents, EgoState, Feedback, Scene, wrap_angle
from solvers.collision import boxes_collide, state_boxes
from solvers.dynamics import VehicleParams

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

HORIZONS_S = (1.0, 2.0, 3.0)  # [s] the paper's (and nuScenes') open-loop horizons
VEHICLE_KINDS = (AgentKind.CAR, AgentKind.TRUCK, AgentKind.BUS, AgentKind.MOTORCYCLE)
HISTORY_LEN = 10  # recorded states the ego's history holds (the closed-loop runner's H)
STEER_SPEED_MIN = 1.0  # [m/s] below this the steering angle is not estimated (left 0)
CRUISE = ("current", "config")  # the planner's cruise speed per sample (evaluate_file)
ANSWERS = ("none", "reasoner", "hindsight")  # the slow-pathway answer per sample (evaluate_file)
CRUISE_MIN = 5.0  # [m/s] below this, cruise="current" keeps the configuration's cruise speed
OVER_LIMIT_TOL = 0.5  # [m/s] a recorded speed this far above the signed limit is speeding
_STEP_TOL = 1e-6  # horizons within this of a multiple of dt count as one


class OpenLoopOptionError(ValueError):
    """Options that cannot evaluate a file (horizons that are not whole steps of its dt, a
    horizon beyond the planner's, a bad stride, cap or cruise): the caller's error, raised,
    never recorded as one file's failure."""


@dataclass(frozen=True, slots=True)
class Sample:
    """One ego (a recorded vehicle) at one time step of a scenario file."""

    file: str
    scenario_id: str
    obstacle_id: int
    time_step: int


def check_sampling(stride_s: float, max_samples: int | None) -> None:
    """Raise :class:`OpenLoopOptionError` unless ``stride_s`` [s] is finite and > 0 and
    ``max_samples`` is None or >= 1."""
    if not (math.isfinite(stride_s) and stride_s > 0.0):
        raise OpenLoopOptionError(f"stride_s must be finite and > 0, got {stride_s}")
    if max_samples is not None and max_samples < 1:
        raise OpenLoopOptionError(f"max_samples_per_file must be >= 1 or None, got {max_samples}")


def horizon_steps(horizons_s: Sequence[float], dt: float) -> list[int]:
    """The horizons [s] as whole steps of ``dt`` [s].

    Raises:
        OpenLoopOptionError: (a ValueError) empty, non-positive or non-increasing horizons,
            or one that is not a multiple of ``dt``.
    """
    if not horizons_s:
        raise OpenLoopOptionError("horizons: at least one is needed")
    if not (math.isfinite(dt) and dt > 0.0):
        raise OpenLoopOptionError(f"dt must be finite and > 0, got {dt}")
    steps = []
    for h in horizons_s:
        if not (math.isfinite(h) and h > 0.0):
            raise OpenLoopOptionError(f"horizons: each must be finite and > 0, got {h}")
        n = round(h / dt)
        if abs(n * dt - h) > _STEP_TOL * max(1.0, h):
            raise OpenLoopOptionError(f"horizon {h} s is not a multiple of the file's dt {dt} s")
        steps.append(int(n))
    if any(b <= a for a, b in zip(steps, steps[1:], strict=False)):
        raise OpenLoopOptionError(f"horizons must increase, got {list(horizons_s)}")
    return steps


def at_times(states: FloatArray, dt: float, times: FloatArray) -> FloatArray:
    """Centre states ``(N, 4)`` of a trajectory ``states (T+1, 4)`` at ``dt`` [s] interpolated
    linearly at ``times (N,)`` [s] from its start (yaw along the shorter way round).

    Raises:
        ValueError: a time outside the trajectory's ``[0, T dt]``.
    """
    states = np.asarray(states, dtype=np.float64)
    times = np.asarray(times, dtype=np.float64)
    t_end = (states.shape[0] - 1) * dt
    if times.size and (times.min() < -_STEP_TOL or times.max() > t_end + _STEP_TOL):
        raise ValueError(f"times must lie within the trajectory's 0..{t_end:.3f} s")
    u = np.clip(times / dt, 0.0, states.shape[0] - 1)
    i = np.minimum(np.floor(u).astype(np.int64), states.shape[0] - 2)
    f = (u - i)[:, None]
    a, b = states[i], states[i + 1]
    out = a + f * (b - a)
    out[:, 2] = wrap_angle(a[:, 2] + f[:, 0] * wrap_angle(b[:, 2] - a[:, 2]))
    return out


def constant_velocity(state: FloatArray, n_steps: int, dt: float) -> FloatArray:
    """States ``(n_steps+1, 4)`` straight on from ``state (4,)`` at its speed and heading."""
    x, y, yaw, v = (float(c) for c in state)
    t = np.arange(n_steps + 1) * dt
    return np.stack(
        (
            x + v * np.cos(yaw) * t,
            y + v * np.sin(yaw) * t,
            np.full_like(t, yaw),
            np.full_like(t, v),
        ),
        axis=1,
    )


def l2_errors(pred_xy: FloatArray, true_xy: FloatArray, steps: Sequence[int]) -> FloatArray:
    """Distances ``(len(steps),)`` [m] between ``pred_xy`` and ``true_xy`` (both ``(F+1, 2)``,
    row 0 = now) at the given step indices."""
    idx = np.asarray(steps, dtype=np.int64)
    return np.linalg.norm(np.asarray(pred_xy)[idx] - np.asarray(true_xy)[idx], axis=1)


def collisions_within(
    ego_states: FloatArray,
    length: float,
    width: float,
    others: FloatArray,
    others_valid: BoolArray,
    steps: Sequence[int],
) -> BoolArray:
    """Whether the ego overlaps another road user at any step ``1..n`` for each ``n`` in
    ``steps``.

    Args:
        ego_states: ``(F+1, >= 3)`` ego centre states, row 0 = now (not checked: the start is
            the recording's, not the plan's).
        length, width: [m] the ego's box.
        others: ``(F+1, M, 5)`` other road users' boxes at the same steps.
        others_valid: ``(F+1, M)`` which of them exist.
        steps: horizons as step indices (each <= F).

    Returns:
        ``(len(steps),)`` bool.
    """
    n_max = max(steps)
    ego_boxes = state_boxes(np.asarray(ego_states)[1 : n_max + 1], length, width)[None]
    if others.shape[1] == 0:
        return np.zeros(len(steps), dtype=bool)
    hit = boxes_collide(ego_boxes, others[1 : n_max + 1], others_valid[1 : n_max + 1])[0]
    first = np.cumsum(hit.any(axis=1)) > 0  # (n_max,) any overlap up to each step
    return np.array([bool(first[n - 1]) for n in steps])


def _history_steer(history: FloatArray, valid: BoolArray, dt: float, wheelbase: float) -> float:
    """Steering angle [rad] from the last two recorded states (yaw rate and speed)."""
    if history.shape[0] < 2 or not (valid[-1] and valid[-2]):
        return 0.0
    v = float(history[-1, 3])
    if abs(v) < STEER_SPEED_MIN:
        return 0.0
    rate = float(wrap_angle(history[-1, 2] - history[-2, 2])) / dt
    return float(math.atan(wheelbase * rate / v))


def ego_from_agent(
    agents: Agents,
    i: int,
    dt: float,
    wheelbase: float,
    steer_range: tuple[float, float] = (-math.inf, math.inf),
) -> EgoState:
    """The recorded road user ``i`` of ``agents`` as an :class:`EgoState` (see the module's
    docstring for the acceleration and steering estimates; the steering clipped to
    ``steer_range`` [rad], the planner's vehicle's: recorded yaw is noisy)."""
    hist, ok = agents.history[i], agents.history_valid[i]
    box = agents.boxes[i]
    accel = None
    if hist.shape[0] >= 2 and ok[-1] and ok[-2]:
        accel = float(hist[-1, 3] - hist[-2, 3]) / dt
    return EgoState(
        state=np.array([box[0], box[1], box[2], agents.velocity[i]]),
        length=float(box[3]),
        width=float(box[4]),
        accel=accel,
        steer=float(np.clip(_history_steer(hist, ok, dt, wheelbase), *steer_range)),
        history=hist[:-1],
        history_valid=ok[:-1],
    )


def without(agents: Agents, i: int) -> Agents:
    """``agents`` without row ``i``, and without their recorded future (never an input)."""
    keep = np.arange(agents.ids.shape[0]) != i
    return Agents(
        ids=agents.ids[keep],
        kinds=agents.kinds[keep],
        boxes=agents.boxes[keep],
        velocity=agents.velocity[keep],
        history=agents.history[keep],
        history_valid=agents.history_valid[keep],
    )


def cruise_speed(ego: EgoState, config: PlannerConfig) -> float:
    """The ``cruise="current"`` cruise speed [m/s]: the vehicle's speed now, or the
    configuration's ``fast.desired_speed`` below ``CRUISE_MIN`` (a standing or crawling
    driver, e.g. at a red light, will not stay at that speed)."""
    v0 = float(ego.state[3])
    return v0 if v0 >= CRUISE_MIN else float(config.fast.desired_speed)


def sample_planner(config: PlannerConfig, ego: EgoState) -> HybridPlanner:
    """A new planner for one sample's cycle (``cruise="current"``): ``config`` with the
    vehicle's speed now as its cruise speed (:func:`cruise_speed`)."""
    fast = replace(config.fast, desired_speed=cruise_speed(ego, config))
    return HybridPlanner(replace(config, fast=fast))


def _future_boxes(agents: Agents, n: int) -> tuple[FloatArray, BoolArray]:
    """Boxes ``(n+1, M, 5)`` and validity ``(n+1, M)`` of every agent now and at the next ``n``
    recorded steps (sizes as now)."""
    assert agents.future is not None and agents.future_valid is not None
    m = agents.ids.shape[0]
    boxes = np.zeros((n + 1, m, 5))
    valid = np.zeros((n + 1, m), dtype=bool)
    boxes[0] = agents.boxes
    valid[0] = True
    boxes[1:, :, :3] = np.swapaxes(agents.future[:, :n, :3], 0, 1)
    boxes[1:, :, 3:] = agents.boxes[None, :, 3:]
    valid[1:] = np.swapaxes(agents.future_valid[:, :n], 0, 1)
    return boxes, valid


def open_loop_config(config: PlannerConfig | None = None) -> PlannerConfig:
    """``config`` (default :class:`PlannerConfig`) with the slow pathway off (one cycle per
    sample: its answers would apply from the next cycle)."""
    cfg = config or PlannerConfig()
    return replace(cfg, slow=replace(cfg.slow, enabled=False))


def evaluate_file(
    path: str | Path,
    config: PlannerConfig | None = None,
    *,
    cruise: str = "current",
    horizons_s: Sequence[float] = HORIZONS_S,
    stride_s: float = 2.0,
    max_samples_per_file: int | None = 20,
    progress: bool = False,
    answer: str = "none",
) -> list[dict[str, Any]]:
    """Open-loop rows (one per sample) of one CommonRoad file; see the module docstring.

    Args:
        path: CommonRoad scenario file.
        config: planner configuration (:func:`open_loop_config` turns the slow pathway off).
        cruise: ``"current"``: the planner's cruise speed (``fast.desired_speed``; signed
            limits still apply) is the vehicle's recorded speed now, the speed its driver
            chose (:func:`cruise_speed`; a new planner per sample); ``"config"``: the
            configuration's (30 m/s by default), one planner for the file.
        horizons_s: [s] horizons, multiples of the file's dt, within the planner's horizon.
        stride_s: [s] time between two samples of one vehicle.
        max_samples_per_file: cap on samples (spread evenly over the file's), None: all.
        progress: a tqdm bar over the samples.
        answer: the slow-pathway answer the planner has for the cycle (:func:`sample_feedback`):
            ``"none"``, ``"reasoner"`` (the rule-based reasoner's, as the slow pathway would
            send it) or ``"hindsight"`` (privileged: the meta-actions the driver's recorded
            future shows, with the reasoner's planning state).

    Each row: ``file``, ``scenario_id``, ``obstacle_id``, ``time_step``, ``t``, ``dt``,
    ``kind``, ``speed`` [m/s], ``speed_limit`` [m/s] (signed limit at the vehicle, inf where
    none), ``route_found``, ``l2_planner`` / ``l2_cv`` (lists [m], one per horizon),
    ``collision_planner`` / ``collision_cv`` (lists of bool), ``fallback`` (the planner used
    its braking fallback), ``plan_ms``; with a learned generator in the configuration
    (``learned.checkpoint``) also ``l2_learned`` / ``collision_learned`` (its most likely
    mode on its own, as proposed) and ``learned_chosen`` (the plan is a learned candidate).

    Raises:
        ScenarioFileError: a missing or malformed file.
        OpenLoopOptionError: (a ValueError) horizons that are not multiples of the file's dt,
            a horizon beyond the planner's, ``stride_s`` not positive, a bad cap or cruise.
    """
    check_sampling(stride_s, max_samples_per_file)  # before the file is read
    if cruise not in CRUISE:
        raise OpenLoopOptionError(f"cruise must be one of {CRUISE}, got {cruise!r}")
    if answer not in ANSWERS:
        raise OpenLoopOptionError(f"answer must be one of {ANSWERS}, got {answer!r}")
    cfg = open_loop_config(config)
    if max(horizons_s) > cfg.fast.horizon_s + _STEP_TOL:
        raise OpenLoopOptionError(
            f"horizon {max(horizons_s)} s is beyond the planner's {cfg.fast.horizon_s} s"
        )
    recording = RecordedFile(path, max(horizons_s))
    steps = horizon_steps(horizons_s, recording.dt)
    samples = recording.samples(stride_s, max_samples_per_file)
    rows: list[dict[str, Any]] = []
    shared = HybridPlanner(cfg) if cruise == "config" else None
    try:
        for smp in tqdm(samples, desc=Path(path).name, disable=not progress, leave=False):
            rec = recording.build(smp, cfg.vehicle)
            if rec is not None:
                fb = sample_feedback(rec, answer, cfg.slow.ttl_s)
                rows.append(_evaluate_sample(rec, cfg, shared, steps, fb))
    finally:
        if shared is not None:
            shared.close()
    return rows


@dataclass(frozen=True, slots=True)
class RecordedSample:
    """A recorded vehicle as the ego at one step, with what it did next.

    Attributes:
        sample: which file, vehicle and step.
        scene: the planner's input (module docstring): the vehicle as ego, the other road
            users now with their history (no future), the route, no goal.
        kind: the vehicle's kind.
        truth: ``(F+1, 4)`` its recorded centre states, row 0 = now, at ``scene.dt``.
        others: ``(F+1, M, 5)`` the other road users' boxes (the scene's agents, same order)
            now and at the next F recorded steps (sizes as now).
        others_valid: ``(F+1, M)`` which of them exist.
    """

    sample: Sample
    scene: Scene
    kind: AgentKind
    truth: FloatArray
    others: FloatArray
    others_valid: BoolArray


class RecordedFile:
    """The samples of one CommonRoad file (module docstring): every vehicle at every step
    with ``history_len`` recorded states up to it and ``future_s`` recorded after it.

    Raises:
        ScenarioFileError: a missing or malformed file.
        OpenLoopOptionError: ``future_s`` is not a multiple of the file's dt.
    """

    def __init__(self, path: str | Path, future_s: float, history_len: int = HISTORY_LEN) -> None:
        from hybrid_planner.adapters.commonroad import CommonRoadWorld, load_scenario

        self.path = str(path)
        self.scenario, pps = load_scenario(path)
        self.dt = float(self.scenario.dt)
        self.n_future = horizon_steps([future_s], self.dt)[0]
        self.history_len = int(history_len)
        self.world = CommonRoadWorld(
            self.scenario,
            pps,
            history_len=self.history_len,
            include_recorded_future=True,
            future_len=self.n_future,
        )

    def samples(self, stride_s: float, max_samples: int | None = None) -> list[Sample]:
        """Every vehicle's steps ``stride_s`` [s] apart (in time-step order), at most
        ``max_samples`` of them spread evenly (None: all); :func:`check_sampling` for bad
        values."""
        from hybrid_planner.adapters.commonroad import agent_kind

        check_sampling(stride_s, max_samples)
        stride = max(1, round(stride_s / self.dt))
        scenario = self.scenario
        out: list[Sample] = []
        for obs in scenario.dynamic_obstacles:
            traj = getattr(obs.prediction, "trajectory", None)
            if agent_kind(obs) not in VEHICLE_KINDS or traj is None or not traj.state_list:
                continue
            first = int(obs.initial_state.time_step)
            last = int(traj.state_list[-1].time_step)
            for k in range(first + self.history_len - 1, last - self.n_future + 1, stride):
                out.append(Sample(self.path, str(scenario.scenario_id), int(obs.obstacle_id), k))
        out.sort(key=lambda s: (s.time_step, s.obstacle_id))
        if max_samples is not None and len(out) > max_samples:
            pick = np.linspace(0, len(out) - 1, max_samples).round().astype(int)
            out = [out[i] for i in np.unique(pick)]
        return out

    def route(self, ego: EgoState, obstacle_id: int) -> tuple[int, ...]:
        """The shortest route from the lanelet ``ego`` is on to that of the vehicle's last
        recorded position (empty where none is found)."""
        from hybrid_planner.adapters._commonroad_map import shortest_route, start_lanelets

        network = self.scenario.lanelet_network
        end = self.scenario.obstacle_by_id(obstacle_id).prediction.trajectory.state_list[-1]
        return shortest_route(
            network,
            start_lanelets(network, ego.state[:2], float(ego.state[2])),
            start_lanelets(network, np.asarray(end.position), float(end.orientation)),
        )

    def build(self, smp: Sample, vehicle: VehicleParams) -> RecordedSample | None:
        """The sample's scene and recorded future; None where the vehicle is not a usable ego
        at that step (not a vehicle, or a gap in its recording). ``vehicle``: the planner's,
        for the steering estimate's wheelbase and range."""
        world = self.world
        n_future = self.n_future
        agents = world.agents_at(smp.time_step)
        hit = np.flatnonzero(agents.ids == smp.obstacle_id)
        if hit.size != 1:
            return None
        i = int(hit[0])
        kind = AgentKind(int(agents.kinds[i]))
        fut, fut_ok = agents.future, agents.future_valid
        if (
            kind not in VEHICLE_KINDS
            or fut is None
            or fut_ok is None
            or not fut_ok[i, :n_future].all()
        ):
            return None
        steer_range = (vehicle.steer_min, vehicle.steer_max)
        ego = ego_from_agent(agents, i, self.dt, vehicle.wheelbase, steer_range)
        route = self.route(ego, smp.obstacle_id)
        base = world.scene(smp.time_step, ego, include_recorded_future=False, route=route)
        scene: Scene = replace(base, agents=without(agents, i), goal=None)
        truth = np.concatenate((ego.state[None], fut[i, :n_future]), axis=0)
        keep = np.arange(agents.ids.shape[0]) != i
        boxes, valid = _future_boxes(agents, n_future)
        return RecordedSample(smp, scene, kind, truth, boxes[:, keep], valid[:, keep])


def reasoner_feedback(scene: Scene, ttl_s: float) -> Feedback | None:
    """The rule-based reasoner's answer for ``scene`` as the slow pathway delivers it: parsed
    and checked against the scene (None where the checks reject it), valid for ``ttl_s``
    [s]. The one way the open-loop evaluation and the learned pathway's labels
    (``learning.dataset``) get it."""
    from hybrid_planner.slow.backends.rule_based import RuleBasedBackend
    from hybrid_planner.slow.consistency import ConsistencyError, check_consistency
    from hybrid_planner.slow.parsing import parse_answer
    from hybrid_planner.slow.schema import AnswerError, to_feedback

    try:
        parsed = parse_answer(RuleBasedBackend().reason(scene), backend="rule_based")
        check_consistency(parsed, scene)
    except (AnswerError, ConsistencyError):
        return None
    return to_feedback(parsed, scene.t, ttl_s)


def sample_feedback(rec: RecordedSample, answer: str, ttl_s: float) -> Feedback | None:
    """The slow-pathway answer for a sample's cycle (``evaluate_file``'s ``answer``): None
    for ``"none"``; for ``"reasoner"`` the rule-based reasoner's answer through the slow
    pathway's own checks (parsed, consistency-checked: None where they reject it) as it
    would arrive; for ``"hindsight"`` the same with its meta-actions replaced by those the
    recorded future shows (``learning.labels.hindsight_actions``, over the recording's
    horizon, privileged) and no target speed."""
    if answer == "none":
        return None
    scene = rec.scene
    fb = reasoner_feedback(scene, ttl_s)
    if fb is None or answer == "reasoner":
        return fb
    from learning.labels import hindsight_actions

    return replace(
        fb,
        meta_actions=hindsight_actions(scene, rec.truth),
        v_target=None,
        justification="hindsight: the meta-actions of the recorded future (privileged)",
        source="hindsight",
    )


def _evaluate_sample(
    rec: RecordedSample,
    cfg: PlannerConfig,
    shared: HybridPlanner | None,
    steps: list[int],
    feedback: Feedback | None = None,
) -> dict[str, Any]:
    """One sample's row (:func:`evaluate_file`)."""
    smp, scene, ego = rec.sample, rec.scene, rec.scene.ego
    dt = float(scene.dt)
    n_future = steps[-1]
    if shared is not None:
        planner = shared
        planner.reset()
    else:
        planner = sample_planner(cfg, ego)
    planner.set_feedback(feedback)
    try:
        t0 = time.perf_counter()
        result = planner.plan(scene)
        plan_ms = 1e3 * (time.perf_counter() - t0)
    finally:
        if shared is None:
            planner.close()
    truth = rec.truth[: n_future + 1]
    times = np.arange(n_future + 1, dtype=np.float64) * dt
    tr = result.trajectory
    plan_at = at_times(tr.states, tr.dt, times)
    cv = constant_velocity(ego.state, n_future, dt)
    boxes, valid = rec.others[: n_future + 1], rec.others_valid[: n_future + 1]
    extra: dict[str, Any] = {}
    if planner.generator is not None:
        # the learned generator's most likely mode on its own (as proposed, not smoothed)
        top = planner.generator.propose(
            scene, planner.horizon, cfg.fast.dt, cfg.vehicle, 1, cfg.fast.max_decel, feedback
        )
        top_at = at_times(top.states[0], top.dt, times)
        extra["l2_learned"] = l2_errors(top_at[:, :2], truth[:, :2], steps).tolist()
        extra["collision_learned"] = collisions_within(
            top_at, ego.length, ego.width, boxes, valid, steps
        ).tolist()
        extra["learned_chosen"] = result.chosen >= 0 and result.candidates.source[
            result.chosen
        ].startswith("learned/")
    return {
        "file": smp.file,
        "scenario_id": smp.scenario_id,
        "obstacle_id": smp.obstacle_id,
        "time_step": smp.time_step,
        "t": smp.time_step * dt,
        "dt": dt,
        "kind": rec.kind.name.lower(),
        "speed": float(ego.state[3]),
        "speed_limit": float(scene.speed_limit),
        "route_found": bool(scene.route),
        "l2_planner": l2_errors(plan_at[:, :2], truth[:, :2], steps).tolist(),
        "l2_cv": l2_errors(cv[:, :2], truth[:, :2], steps).tolist(),
        "collision_planner": collisions_within(
            plan_at, ego.length, ego.width, boxes, valid, steps
        ).tolist(),
        "collision_cv": collisions_within(cv, ego.length, ego.width, boxes, valid, steps).tolist(),
        "fallback": bool(result.chosen < 0),
        "plan_ms": plan_ms,
        "answer": None if feedback is None else [a.value for a in feedback.meta_actions],
        **extra,
    }


def summarize(rows: Iterable[dict[str, Any]], horizons_s: Sequence[float]) -> dict[str, Any]:
    """Mean L2 [m] and collision rate per horizon for the planner and the constant-velocity
    baseline, their ratios (planner / baseline; None where the baseline is 0), the sample count,
    the fallback count and the median planning time [ms]."""
    rows = list(rows)
    out: dict[str, Any] = {"samples": len(rows), "horizons_s": list(horizons_s)}
    if not rows:
        return out
    for who in ("planner", "cv", "learned"):
        if f"l2_{who}" not in rows[0]:
            continue
        l2 = np.array([r[f"l2_{who}"] for r in rows], dtype=np.float64)
        col = np.array([r[f"collision_{who}"] for r in rows], dtype=np.float64)
        out[f"l2_{who}"] = l2.mean(axis=0).tolist()
        out[f"collision_rate_{who}"] = col.mean(axis=0).tolist()
    out["l2_ratio"] = [
        (p / c if c > 0 else None) for p, c in zip(out["l2_planner"], out["l2_cv"], strict=True)
    ]
    out["collision_ratio"] = [
        (p / c if c > 0 else None)
        for p, c in zip(out["collision_rate_planner"], out["collision_rate_cv"], strict=True)
    ]
    if "learned_chosen" in rows[0]:
        out["learned_chosen"] = int(sum(r["learned_chosen"] for r in rows))
    out["fallbacks"] = int(sum(r["fallback"] for r in rows))
    out["routes_missing"] = int(sum(not r["route_found"] for r in rows))
    out["plan_ms_p50"] = float(np.median([r["plan_ms"] for r in rows]))
    return out


def dataset_of(path: str | Path, root: str | Path) -> str:
    """The first folder of ``path`` below ``root`` (e.g. ``highD``), or ``"."``."""
    rel = Path(path).absolute().relative_to(Path(root).absolute())
    return rel.parts[0] if len(rel.parts) > 1 else "."


def run_openloop(
    root: str | Path,
    config: PlannerConfig | None = None,
    *,
    cruise: str = "current",
    horizons_s: Sequence[float] = HORIZONS_S,
    stride_s: float = 2.0,
    max_samples_per_file: int | None = 20,
    progress: bool = True,
    only: Sequence[str] | None = None,
    answer: str = "none",
) -> dict[str, Any]:
    """Open-loop evaluation of every ``*.cr.xml`` under ``root`` (recursively).

    Args: as :func:`evaluate_file`; ``only``: evaluate just the files with these stems
    (``DEU_..._T-1880`` of ``DEU_..._T-1880.cr.xml``), e.g. a learned model's held-out files;
    a stem that names no file is an error.

    Returns:
        ``{"summary": {"all": ..., "all_within_limit": ..., <dataset>: ..., "kind:<kind>":
        ...}, "rows": [...], "files": N, "errors": [{"file", "error"}], "cruise": ...}``
        (a file that cannot be read or evaluated is an entry of ``errors``, the others are
        still evaluated): :func:`summarize` over all
        samples, over those whose driver was not above the signed limit (by more than
        ``OVER_LIMIT_TOL``) at the sample's time (the planner keeps to limits; highD drivers
        often do not), per dataset folder and per vehicle kind (the planner's vehicle model is
        the configuration's, a car by default, whatever the recorded vehicle); rows as
        :func:`evaluate_file`.

    Raises:
        ValueError: no scenario file under ``root``; :class:`OpenLoopOptionError` for bad
            options (:func:`evaluate_file`); a configuration the planner refuses (e.g. a
            learned checkpoint that cannot be loaded: ``learning.train.CheckpointError``).
    """
    files = sorted(Path(root).rglob("*.cr.xml"))
    if not files:
        raise ValueError(f"no *.cr.xml file under {root}")
    if only is not None:
        stems = {f.name.removesuffix(".cr.xml"): f for f in files}
        unknown = sorted(set(only) - set(stems))
        if unknown:
            raise ValueError(f"only: no such file under {root}: {', '.join(unknown)}")
        files = sorted(stems[s] for s in set(only))
    # the configuration once, before any file: a learned checkpoint that cannot be loaded is
    # the caller's error (raised), not every file's
    HybridPlanner(open_loop_config(config)).close()
    rows: list[dict[str, Any]] = []
    errors: list[dict[str, str]] = []
    for f in tqdm(files, desc="openloop", disable=not progress):
        try:
            got = evaluate_file(
                f,
                config,
                cruise=cruise,
                answer=answer,
                horizons_s=horizons_s,
                stride_s=stride_s,
                max_samples_per_file=max_samples_per_file,
            )
        except OpenLoopOptionError:
            raise
        except Exception as exc:  # one broken file is a result, not the end of the run
            errors.append({"file": str(f), "error": f"{type(exc).__name__}: {exc}"})
            continue
        for r in got:
            r["dataset"] = dataset_of(f, root)
            rows.append(r)
    summary = {"all": summarize(rows, horizons_s)}
    # the planner keeps to signed limits, recorded drivers do not always: the samples whose
    # driver was within the limit (+ OVER_LIMIT_TOL) at the sample's time, on their own
    summary["all_within_limit"] = summarize(
        (r for r in rows if r["speed"] <= r["speed_limit"] + OVER_LIMIT_TOL), horizons_s
    )
    for ds in sorted({r["dataset"] for r in rows}):
        summary[ds] = summarize((r for r in rows if r["dataset"] == ds), horizons_s)
    for kind in sorted({r["kind"] for r in rows}):
        summary[f"kind:{kind}"] = summarize((r for r in rows if r["kind"] == kind), horizons_s)
    return {
        "summary": summary,
        "rows": rows,
        "files": len(files),
        "errors": errors,
        "cruise": cruise,
        "answer": answer,
    }


def summary_table(result: dict[str, Any]) -> str:
    """A markdown table of :func:`run_openloop`'s summary: per group, mean L2 [m] and
    collision rate at each horizon for the planner, the learned generator's most likely mode
    (when the planner has one) and the constant-velocity baseline."""
    groups = result["summary"]
    hs = groups["all"]["horizons_s"]
    who = [w for w in ("planner", "learned", "cv") if f"l2_{w}" in groups["all"]]
    names = " / ".join({"planner": "plan", "learned": "learned", "cv": "CV"}[w] for w in who)
    head = ["group", "samples"]
    head += [f"L2 {h:g}s {names}" for h in hs] + [f"coll. {h:g}s {names}" for h in hs]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, s in groups.items():
        if not s["samples"]:
            lines.append(f"| {name} | 0 |" + " - |" * (2 * len(hs)))
            continue
        cells = [name, str(s["samples"])]
        cells += [" / ".join(f"{s[f'l2_{w}'][j]:.2f}" for w in who) for j in range(len(hs))]
        cells += [
            " / ".join(f"{s[f'collision_rate_{w}'][j]:.3f}" for w in who) for j in range(len(hs))
        ]
        lines.append("| " + " | ".join(cells) + " |")
    for err in result.get("errors", []):
        lines.append(f"\nnot evaluated: {err['file']}: {err['error']}")
    return "\n".join(lines)


def plot_summary(result: dict[str, Any], path: str | Path) -> Path:
    """Bar chart of mean L2 per horizon, planner next to the constant-velocity baseline, for
    all samples and per dataset (the per-kind groups are in the table), written to ``path``
    (PNG)."""
    from hybrid_planner.viz import pyplot, save_figure

    plt = pyplot()
    groups = {
        k: v for k, v in result["summary"].items() if v["samples"] and not k.startswith("kind:")
    }
    if not groups:
        raise ValueError("no samples to plot (every file failed or had no usable sample)")
    hs = result["summary"]["all"]["horizons_s"]
    fig, axes = plt.subplots(1, len(groups), figsize=(3.2 * len(groups), 3.2), squeeze=False)
    x = np.arange(len(hs))
    bars = [("planner", "planner"), ("learned", "learned, most likely"), ("cv", "const. velocity")]
    bars = [(w, label) for w, label in bars if f"l2_{w}" in result["summary"]["all"]]
    width = 0.8 / len(bars)
    for ax, (name, s) in zip(axes[0], groups.items(), strict=True):
        for j, (w, label) in enumerate(bars):
            ax.bar(x + (j - (len(bars) - 1) / 2) * width, s[f"l2_{w}"], width, label=label)
        ax.set_xticks(x, [f"{h:g} s" for h in hs])
        ax.set_title(f"{name} ({s['samples']})", fontsize=9)
        ax.set_ylabel("mean L2 [m]")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"open loop, cruise = {result.get('cruise', '?')}", fontsize=10)
    return save_figure(fig, path)
