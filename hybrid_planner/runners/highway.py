"""Closed-loop highway-env episodes: our planner, or highway-env's own IDM/MOBIL ego as baseline.

Each policy step: :func:`~hybrid_planner.adapters.highway_env.scene_from_env` -> ``planner.plan``
(timed in wall and process CPU time) -> :class:`TrackingController` -> ``env.step``. The IDM
baseline replaces the ego by highway-env's ``IDMVehicle`` (IDM longitudinal, MOBIL lane changes,
route to the env's destination) and steps the env with no action; it is measured the same way
(crash, arrival, distance, speed) with the same env configuration.

Success definitions (``arrival_status``): intersection ``has_arrived``, merge ``x > 370 m``,
roundabout on ``('nx','nxs')``/``('nxs','nxr')``; highway has none, there completion means the
episode ran to its time limit without a crash (the env truncated it: a run cut short by
``max_steps`` has not completed). ``arrived`` is True once the ego has met its definition at
any step; the episode still runs until the env ends it (``stop_on_arrival`` ends it at once).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from tqdm import tqdm

from hybrid_planner.adapters.highway_env import (
    HighwayEnvWrapper,
    SceneHistory,
    TrackingController,
    arrival_status,
    env_dt,
    make_env,
    route_destination,
    scene_from_env,
    to_action,
)
from hybrid_planner.config import PlannerConfig
from hybrid_planner.configs import highway_env_config
from hybrid_planner.metrics import SwitchLog, cycle_record, json_line
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.types import PlanResult, Scene


def default_planner(config: PlannerConfig | None = None) -> HybridPlanner:
    """A :class:`HybridPlanner` with highway-env's preset applied to ``config`` (default: the
    package defaults), see :func:`hybrid_planner.configs.highway_env_config`."""
    return HybridPlanner(highway_env_config(config))


class Planner(Protocol):
    """What :func:`run_episode` needs of a planner."""

    def reset(self) -> None: ...

    def plan(self, scene: Scene) -> PlanResult: ...


@dataclass
class EpisodeResult:
    """Outcome and metrics of one closed-loop episode.

    Attributes:
        env_id: highway-env id.
        seed: the reset seed.
        crashed: the ego collided at some step.
        arrived: the ego met the env's success definition at some step; None where undefined.
        completed: arrived where defined, else (highway) ran to the env's time limit (the env
            truncated the episode); without a crash and never off the road; never for an
            episode without a step.
        offroad: the ego was off every lane (``not on_road``) at some step.
        steps: policy steps taken.
        duration_s: [s] simulated time.
        distance_m: [m] path length driven by the ego.
        mean_speed: [m/s] mean of the ego speed over the steps.
        cycle_ms: [ms] wall time of each ``plan`` call (empty for the IDM baseline).
        cycle_cpu_ms: [ms] process CPU time of each ``plan`` call.
        stage_ms: [ms] mean wall time per stage from ``PlanResult.timings_s``.
        scene_ms: [ms] wall time of each :func:`scene_from_env` call.
        env_step_ms: [ms] wall time of each ``env.step`` call.
        pathways: number of cycles per ``PlanResult.pathway`` value.
        switch_reasons: number of cycles per ``PlanResult.switch_reason``.
        slow_calls: cycles that asked the slow pathway.
        frames: rgb frames ``(H, W, 3)`` uint8 when recorded, else empty.
    """

    env_id: str
    seed: int
    crashed: bool
    arrived: bool | None
    completed: bool
    offroad: bool
    steps: int
    duration_s: float
    distance_m: float
    mean_speed: float
    cycle_ms: list[float] = field(default_factory=list)
    cycle_cpu_ms: list[float] = field(default_factory=list)
    stage_ms: dict[str, float] = field(default_factory=dict)
    scene_ms: list[float] = field(default_factory=list)
    env_step_ms: list[float] = field(default_factory=list)
    pathways: dict[str, int] = field(default_factory=dict)
    switch_reasons: dict[str, int] = field(default_factory=dict)
    slow_calls: int = 0
    frames: list[np.ndarray] = field(default_factory=list, repr=False)

    @staticmethod
    def _pct(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else float("nan")

    @property
    def cycle_ms_p50(self) -> float:
        """[ms] median cycle wall time."""
        return self._pct(self.cycle_ms, 50)

    @property
    def cycle_ms_p95(self) -> float:
        """[ms] 95th-percentile cycle wall time."""
        return self._pct(self.cycle_ms, 95)

    @property
    def cycle_ms_max(self) -> float:
        """[ms] longest cycle wall time."""
        return float(max(self.cycle_ms)) if self.cycle_ms else float("nan")

    @property
    def cycle_cpu_ms_p50(self) -> float:
        """[ms] median cycle CPU time."""
        return self._pct(self.cycle_cpu_ms, 50)

    @property
    def cycle_cpu_ms_p95(self) -> float:
        """[ms] 95th-percentile cycle CPU time."""
        return self._pct(self.cycle_cpu_ms, 95)

    def metrics(self) -> dict[str, Any]:
        """JSON-ready scalar metrics (no per-step lists, no frames)."""
        out = {
            k: v
            for k, v in asdict(self).items()
            if k not in ("cycle_ms", "cycle_cpu_ms", "scene_ms", "env_step_ms", "frames")
        }
        out.update(
            cycle_ms_p50=self.cycle_ms_p50,
            cycle_ms_p95=self.cycle_ms_p95,
            cycle_ms_max=self.cycle_ms_max,
            cycle_cpu_ms_p50=self.cycle_cpu_ms_p50,
            cycle_cpu_ms_p95=self.cycle_cpu_ms_p95,
            scene_ms_p50=self._pct(self.scene_ms, 50),
            env_step_ms_p50=self._pct(self.env_step_ms, 50),
        )
        return out


class _Recorder:
    """Per-step bookkeeping shared by the planner and the baseline loops."""

    def __init__(self, env: HighwayEnvWrapper, record_frames: bool) -> None:
        self.env = env
        self.record_frames = record_frames
        self.crashed = False
        self.offroad = False
        self.truncated = False  # the env ended the episode at its time limit
        self.arrived: bool | None = arrival_status(env)
        self.distance = 0.0
        self.speeds: list[float] = []
        self.frames: list[np.ndarray] = []
        self.env_step_ms: list[float] = []
        u: Any = env.unwrapped
        self._last_pos = np.array(u.vehicle.position, dtype=np.float64)
        self.observe()

    def observe(self) -> None:
        u: Any = self.env.unwrapped
        ego = u.vehicle
        pos = np.array(ego.position, dtype=np.float64)
        self.distance += float(np.linalg.norm(pos - self._last_pos))
        self._last_pos = pos
        self.speeds.append(float(ego.speed))
        self.crashed = self.crashed or bool(ego.crashed)
        self.offroad = self.offroad or not bool(ego.on_road)
        arr = arrival_status(self.env)
        if arr is not None:
            self.arrived = bool(self.arrived) or arr
        if self.record_frames:
            frame = self.env.render()
            if frame is not None:
                self.frames.append(np.asarray(frame))

    def step(self, action: Any) -> bool:
        """Step the env; returns True when the episode is over."""
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = self.env.step(action)
        self.env_step_ms.append((time.perf_counter() - t0) * 1e3)
        self.truncated = bool(truncated) and not bool(terminated)
        self.observe()
        return terminated or truncated

    def result(self, env_id: str, seed: int, steps: int) -> EpisodeResult:
        duration = steps * env_dt(self.env)
        timed_out = self.truncated and not self.crashed
        completed = bool(self.arrived) if self.arrived is not None else timed_out
        completed = completed and steps > 0
        return EpisodeResult(
            env_id=env_id,
            seed=seed,
            crashed=self.crashed,
            arrived=self.arrived,
            # (as the CommonRoad runner's success: no crash and never off the road)
            completed=completed and not self.crashed and not self.offroad,
            offroad=self.offroad,
            steps=steps,
            duration_s=duration,
            distance_m=self.distance,
            mean_speed=float(np.mean(self.speeds)) if self.speeds else 0.0,
            env_step_ms=self.env_step_ms,
            frames=self.frames,
        )


def _max_steps(env: HighwayEnvWrapper, max_steps: int | None) -> int:
    if max_steps is not None:
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        return max_steps
    u: Any = env.unwrapped
    limit = env.max_duration or float(u.config.get("duration", 60.0))
    return int(np.ceil(limit * float(u.config["policy_frequency"]))) + 2


def run_episode(
    planner: Planner,
    env_id: str,
    seed: int,
    *,
    policy_frequency: int = 10,
    max_steps: int | None = None,
    record_frames: bool = False,
    log_path: str | Path | None = None,
    stop_on_arrival: bool = False,
    history_length: int = 10,
    controller: TrackingController | None = None,
    config_overrides: dict[str, Any] | None = None,
) -> EpisodeResult:
    """Run ``planner`` closed loop for one episode of ``env_id`` reset with ``seed``.

    Args:
        planner: any object with ``reset()`` and ``plan(scene) -> PlanResult``; the chosen
            ``PlanResult.trajectory`` is tracked by the controller.
        env_id: highway-env id.
        seed: reset seed (same seed -> same traffic).
        policy_frequency: [Hz] planning and action frequency.
        max_steps: cap on policy steps (default: the env's time limit).
        record_frames: keep rgb frames in ``EpisodeResult.frames`` (the initial one, then one
            per step).
        log_path: write one JSON line per cycle (the fields of
            :func:`hybrid_planner.metrics.cycle_record`, ``step`` = the 0-based policy step
            planned at, plus time, ego state, action, crashed, arrived after the step) and a
            final line with the episode metrics.
        stop_on_arrival: end the episode as soon as the ego has arrived.
        history_length: H of the scene's history buffers.
        controller: tracking controller (default :class:`TrackingController` at the policy
            period).
        config_overrides: extra highway-env config keys.

    Returns:
        The episode's :class:`EpisodeResult`.
    """
    env = make_env(
        env_id,
        seed,
        policy_frequency=policy_frequency,
        render=record_frames,
        config_overrides=config_overrides,
    )
    try:
        planner.reset()
        history = SceneHistory(length=history_length)
        ctrl = controller or TrackingController(hold_dt=env_dt(env))
        ctrl.reset()
        rec = _Recorder(env, record_frames)
        limit = _max_steps(env, max_steps)
        cycle_ms: list[float] = []
        cycle_cpu_ms: list[float] = []
        scene_ms: list[float] = []
        stage_sum: dict[str, float] = {}
        switch_log = SwitchLog()
        log = open(log_path, "w") if log_path is not None else None
        steps = 0
        try:
            while steps < limit and not rec.crashed:
                t0 = time.perf_counter()
                scene = scene_from_env(env, history)
                scene_ms.append((time.perf_counter() - t0) * 1e3)
                w0, c0 = time.perf_counter(), time.process_time()
                result = planner.plan(scene)
                cycle_ms.append((time.perf_counter() - w0) * 1e3)
                cycle_cpu_ms.append((time.process_time() - c0) * 1e3)
                for stage, sec in result.timings_s.items():
                    stage_sum[stage] = stage_sum.get(stage, 0.0) + 1e3 * float(sec)
                pw = getattr(result.pathway, "value", str(result.pathway))
                switch_log.add(pw, result.switch_reason, result.ask_slow)
                accel, steer = ctrl.control(result.trajectory, scene.ego.state)
                done = rec.step(to_action(accel, steer))
                if log is not None:
                    rec_line = cycle_record(
                        steps, result, cycle_ms[-1] * 1e-3, cycle_cpu_ms[-1] * 1e-3
                    )
                    rec_line.update(
                        t=scene.t,
                        ego=[float(x) for x in scene.ego.state],
                        accel=accel,
                        steer=steer,
                        cycle_ms=cycle_ms[-1],
                        cycle_cpu_ms=cycle_cpu_ms[-1],
                        crashed=rec.crashed,
                        arrived=rec.arrived,
                    )
                    log.write(json_line(rec_line) + "\n")
                steps += 1
                if done or (stop_on_arrival and rec.arrived):
                    break
            out = rec.result(env_id, seed, steps)
            out.cycle_ms = cycle_ms
            out.cycle_cpu_ms = cycle_cpu_ms
            out.scene_ms = scene_ms
            out.stage_ms = {k: v / max(steps, 1) for k, v in stage_sum.items()}
            out.pathways = dict(switch_log.pathways)
            out.switch_reasons = dict(switch_log.reasons)
            out.slow_calls = switch_log.asks
            if log is not None:
                log.write(json_line({"episode": out.metrics()}) + "\n")
        finally:
            if log is not None:
                log.close()
    finally:
        env.close()
    return out


def _install_idm_ego(env: HighwayEnvWrapper) -> None:
    """Replace the ego by highway-env's ``IDMVehicle`` (IDM + MOBIL) routed to the destination."""
    from highway_env.vehicle.behavior import IDMVehicle

    u: Any = env.unwrapped
    ego = u.vehicle
    idm = IDMVehicle(
        u.road, ego.position.copy(), heading=ego.heading, speed=ego.speed, target_speed=ego.speed
    )
    dest = route_destination(env)
    if dest is not None:
        idm.plan_route_to(dest)
    u.road.vehicles[u.road.vehicles.index(ego)] = idm
    u.controlled_vehicles = [idm]


def run_idm_baseline(
    env_id: str,
    seed: int,
    *,
    policy_frequency: int = 10,
    max_steps: int | None = None,
    record_frames: bool = False,
    stop_on_arrival: bool = False,
    config_overrides: dict[str, Any] | None = None,
) -> EpisodeResult:
    """One episode with highway-env's own IDM/MOBIL ego, measured like :func:`run_episode`.

    The ego's target speed is its initial speed (``ControlledVehicle``'s default); in
    intersection and roundabout it follows the route to the env's destination. The env is
    stepped with no action, so the ego acts only through ``road.act()``.

    Args:
        env_id: highway-env id.
        seed: reset seed.
        policy_frequency: [Hz] same env configuration as the planner runs.
        max_steps: cap on policy steps (default: the env's time limit).
        record_frames: keep an rgb frame per step.
        stop_on_arrival: end the episode as soon as the ego has arrived.
        config_overrides: extra highway-env config keys.

    Returns:
        The episode's :class:`EpisodeResult` (no cycle times).
    """
    env = make_env(
        env_id,
        seed,
        policy_frequency=policy_frequency,
        render=record_frames,
        config_overrides=config_overrides,
    )
    try:
        _install_idm_ego(env)
        rec = _Recorder(env, record_frames)
        limit = _max_steps(env, max_steps)
        steps = 0
        while steps < limit and not rec.crashed:
            done = rec.step(None)
            steps += 1
            if done or (stop_on_arrival and rec.arrived):
                break
        out = rec.result(env_id, seed, steps)
    finally:
        env.close()
    return out


def summarize(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    """Aggregate metrics over episodes (rates in [0, 1], speeds [m/s], times [ms]).

    ``arrival_rate`` is None where the env defines no arrival; cycle percentiles are over all
    cycles of all episodes.
    """
    n = len(results)
    if n == 0:
        return {"episodes": 0}
    arrivals = [r.arrived for r in results if r.arrived is not None]
    cycles = [c for r in results for c in r.cycle_ms]
    cpu = [c for r in results for c in r.cycle_cpu_ms]
    scene = [c for r in results for c in r.scene_ms]
    steps = [c for r in results for c in r.env_step_ms]

    def pct(v: list[float], q: float) -> float | None:
        return float(np.percentile(v, q)) if v else None

    return {
        "episodes": n,
        "crash_rate": float(np.mean([r.crashed for r in results])),
        "completion_rate": float(np.mean([r.completed for r in results])),
        "arrival_rate": float(np.mean(arrivals)) if arrivals else None,
        "offroad_rate": float(np.mean([r.offroad for r in results])),
        "mean_speed": float(np.mean([r.mean_speed for r in results])),
        "mean_distance_m": float(np.mean([r.distance_m for r in results])),
        "mean_duration_s": float(np.mean([r.duration_s for r in results])),
        "cycle_ms_p50": pct(cycles, 50),
        "cycle_ms_p95": pct(cycles, 95),
        "cycle_ms_max": float(max(cycles)) if cycles else None,
        "cycle_cpu_ms_p50": pct(cpu, 50),
        "cycle_cpu_ms_p95": pct(cpu, 95),
        "scene_ms_p50": pct(scene, 50),
        "env_step_ms_p50": pct(steps, 50),
        "slow_call_rate": (
            sum(r.slow_calls for r in results) / max(1, sum(r.steps for r in results))
        ),
        "switch_reasons": _merge([r.switch_reasons for r in results]),
    }


def _merge(counts: Sequence[dict[str, int]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for c in counts:
        for k, v in c.items():
            out[k] = out.get(k, 0) + v
    return dict(sorted(out.items()))


def run_many(
    planner_factory: Callable[[], Planner] | None,
    env_id: str,
    seeds: Sequence[int],
    *,
    baseline: bool,
    policy_frequency: int = 10,
    max_steps: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Run the planner (and optionally the IDM baseline) on every seed of ``env_id``.

    Args:
        planner_factory: builds a fresh planner (called once; ``reset`` per episode), e.g.
            ``default_planner`` (highway-env's preset); None runs the baseline only.
        env_id: highway-env id.
        seeds: reset seeds.
        baseline: also run :func:`run_idm_baseline` on the same seeds.
        policy_frequency: [Hz].
        max_steps: cap on policy steps per episode.
        progress: show tqdm progress bars.

    Returns:
        ``{"env_id", "seeds", "planner": summary | None, "idm_baseline": summary | None,
        "episodes": {"planner": [metrics...], "idm_baseline": [metrics...]}}`` with summaries
        from :func:`summarize`.
    """
    out: dict[str, Any] = {
        "env_id": env_id,
        "seeds": [int(s) for s in seeds],
        "planner": None,
        "idm_baseline": None,
        "episodes": {},
    }
    if planner_factory is not None:
        planner = planner_factory()
        results = [
            run_episode(
                planner, env_id, int(s), policy_frequency=policy_frequency, max_steps=max_steps
            )
            for s in tqdm(seeds, desc=f"{env_id} planner", disable=not progress)
        ]
        out["planner"] = summarize(results)
        out["episodes"]["planner"] = [r.metrics() for r in results]
    if baseline:
        base = [
            run_idm_baseline(env_id, int(s), policy_frequency=policy_frequency, max_steps=max_steps)
            for s in tqdm(seeds, desc=f"{env_id} IDM baseline", disable=not progress)
        ]
        out["idm_baseline"] = summarize(base)
        out["episodes"]["idm_baseline"] = [r.metrics() for r in base]
    return out
