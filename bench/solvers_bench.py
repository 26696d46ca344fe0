"""Solver benchmarks: ``python -m bench.solvers_bench [--json out/bench/solvers.json]``.

Prints, from one run, for K=18/T=30 and K=60/T=50 at dt = 0.1 s, and for the planner's case
K=18/T=30 and K=20/T=40 (references that are exact KS rollouts, :func:`make_rollout_scene`):

* the whole smoothing + collision stage (``QPSmoother.smooth`` + ``boxes_collide``) against the
  bare OSQP calls on the same QPs (recorded from the stage, replayed on the already set-up
  solvers: ``update`` + ``warm_start`` + ``solve``, and ``solve`` alone; ``setup`` excluded),
  interleaved with the stage runs, as ratios, median and p95; for a first cycle's call
  repeated (from the second run on, every candidate slot starts from what the identical
  previous call left: its duals and OSQP's adapted step size rho), for that call as a new
  smoother's first call (``QPSmoother.reset`` before each run: zero duals, rho as
  configured), and for the next cycle warm-started from the previous solution;
* the same for the smoother calls of the planner in closed loop (``bench_recorded``: the
  planner's smoothing-stage calls, K=20 candidates of T=40 steps, recorded on CommonRoad dev
  scenarios of ``../shared/data/commonroad``, replayed in order; skipped with a message when
  the data is absent);
* the smoother's per-candidate time against the CasADi refiner (sqpmethod+qrqp and IPOPT) and
  the qpsolvers back ends on the same candidates;
* how far the smoother's answers are from exact ones (the same SQP with exact QP solves, and
  the nonlinear problem's optimum) per OSQP tolerance and SQP iterations, with the cost of each
  (:func:`bench_accuracy`);
* numpy separating-axis collision against python-fcl on the same K x T x M boxes;
* the stage on one thread against two (``SmootherConfig.threads``, :func:`bench_threads`).

Ratios are against baselines measured in the same run; no wall-clock time is asserted.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import numpy as np

from solvers._osqp_compat import osqp_update
from solvers.collision import boxes_collide, signed_distance, state_boxes
from solvers.constraints import ConstraintSet, Corridor, JerkBounds, KeepOut, SpeedLimit
from solvers.dynamics import KSIdx, VehicleParams, centre_state_to_ks, ks_step, ks_to_centre_state
from solvers.geometry import project_to_polyline, wrap_angle
from solvers.qp_smoother import QPSmoother, SmootherConfig, shift_controls, warm_up_kernels
from solvers.status import SolveStatus

DT = 0.1
# regular dev scenarios (highway, highway exit, intersection) for the recorded case
RECORDED = (
    "highD/DEU_LocationALower43-1_431805_T-1880.cr.xml",
    "exiD/DEU_AachenBrand-1_431052_T-1127.cr.xml",
    "SinD/CHN_SIND-831_225_T-300.cr.xml",
)


def lane_arc(radius: float, length: float, n: int = 60) -> np.ndarray:
    """Centreline ``(n, 2)`` of a left-curving arc of ``radius`` [m] starting at the origin."""
    s = np.linspace(-20.0, length, n)
    th = s / radius
    return np.stack((radius * np.sin(th), radius * (1.0 - np.cos(th))), axis=-1)


def _along(lane: np.ndarray, s: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """Points ``(..., 4)`` x, y, yaw, 0 at arc length ``s`` and lateral ``offset`` on ``lane``."""
    seg = np.diff(lane, axis=0)
    cum = np.concatenate(([0.0], np.cumsum(np.linalg.norm(seg, axis=1))))
    s0 = 20.0  # the lane starts 20 m behind the origin
    x = np.interp(s + s0, cum, lane[:, 0])
    y = np.interp(s + s0, cum, lane[:, 1])
    hd = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
    mid = 0.5 * (cum[1:] + cum[:-1])
    yaw = np.interp(s + s0, mid, hd)
    return np.stack(
        (x - offset * np.sin(yaw), y + offset * np.cos(yaw), yaw, np.zeros_like(x)), axis=-1
    )


def make_scene(k: int, t: int, m: int, seed: int = 0) -> dict[str, Any]:
    """A 3-lane curved road, an ego at 15 m/s and K lane-following candidates (speeds x lateral
    targets, not dynamically consistent, as a sampling fast pathway produces them), M agents
    driving along the lanes at constant speed."""
    rng = np.random.default_rng(seed)
    p = VehicleParams()
    lane = lane_arc(250.0, 250.0)
    v0 = 15.0
    x0 = _along(lane, np.array(0.0), np.array(0.0))
    x0[3] = v0
    offsets = np.array([-3.5, 0.0, 3.5])
    n_speed = int(np.ceil(k / len(offsets)))
    speeds = np.linspace(0.5, 1.3, n_speed) * v0
    time_ = np.arange(t + 1) * DT
    states, controls = [], []
    for i in range(k):
        vt = speeds[i % n_speed]
        off_t = offsets[(i // n_speed) % len(offsets)]
        tau = np.clip(time_ / 3.0, 0.0, 1.0)
        blend = 3 * tau**2 - 2 * tau**3  # smooth lane change / speed change over 3 s
        v = v0 + (vt - v0) * np.clip(time_ / 2.5, 0.0, 1.0)
        s = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)))
        st = _along(lane, s, off_t * blend)
        st[:, 3] = v
        states.append(st)
        acc = np.diff(v) / DT
        controls.append(np.stack((acc, np.zeros(t)), axis=-1))
    ref_s = np.stack(states)
    ref_c = np.stack(controls)
    ref_c[..., 1] = np.arctan(p.wheelbase / 250.0)  # the curve's steady-state steering
    # agents on the three lanes, 30-45 m apart, at 12-18 m/s; the ego lane's leader 35 m ahead
    lanes_m = np.arange(m) % 3
    gaps = rng.uniform(30.0, 45.0, m)
    s_m = np.zeros(m)
    for ln in range(3):
        idx = np.flatnonzero(lanes_m == ln)
        start = 35.0 if ln == 1 else rng.uniform(-60.0, 20.0)
        s_m[idx] = start + np.cumsum(gaps[idx]) - gaps[idx[0]]
    v_m = rng.uniform(12.0, 18.0, m)
    boxes = np.zeros((t + 1, m, 5))
    for j in range(m):
        st = _along(lane, s_m[j] + v_m[j] * time_, np.full(t + 1, offsets[lanes_m[j]]))
        boxes[:, j, :3] = st[:, :3]
        boxes[:, j, 3] = 4.5
        boxes[:, j, 4] = 1.9
    valid = np.ones((t + 1, m), dtype=bool)
    cs = ConstraintSet.from_vehicle(p).with_(
        jerk=JerkBounds(-10.0, 10.0),
        corridor=Corridor(lane, np.full(len(lane), 5.0), np.full(len(lane), -5.0)),
        speed_limit=SpeedLimit(25.0),
        keep_out=KeepOut(boxes, valid, margin=0.3),
    )
    return {
        "params": p,
        "x0": x0,
        "steer0": float(np.arctan(p.wheelbase / 250.0)),
        "ref_states": ref_s,
        "ref_controls": ref_c,
        "constraints": cs,
        "agents": boxes,
        "valid": valid,
    }


def make_rollout_scene(k: int, t: int, m: int, seed: int = 0) -> dict[str, Any]:
    """The road and agents of :func:`make_scene`, but the candidates are what the planner's fast
    pathway hands the smoother: exact KS rollouts (``ks_step``, RK4 with one sub-step, as the
    PDM simulation does) of a pure-pursuit + IDM controller following the three lane offsets
    at target speeds 0.6-1.2 x the ego speed (so they are kinematically feasible, and the
    first linearisation around them is exact up to the sub-step count)."""
    sc = make_scene(k, t, m, seed)
    p = sc["params"]
    lane = lane_arc(250.0, 250.0)
    x0, steer0 = sc["x0"], sc["steer0"]
    v0 = float(x0[3])
    offsets = np.array([-3.5, 0.0, 3.5])
    n_speed = int(np.ceil(k / len(offsets)))
    speeds = np.linspace(0.6, 1.2, n_speed) * v0
    off = np.array([offsets[(i // n_speed) % len(offsets)] for i in range(k)])
    v_tgt = np.array([speeds[i % n_speed] for i in range(k)])
    # agents' arc length / lateral offset on the lane (for the IDM leader)
    boxes = sc["agents"]
    proj = project_to_polyline(lane, boxes[..., :2])  # (T+1, M)
    ks = np.tile(centre_state_to_ks(x0, np.asarray(steer0), p), (k, 1))
    states = np.empty((k, t + 1, 4))
    controls = np.empty((k, t, 2))
    states[:, 0] = x0
    for i in range(t):
        cen = ks_to_centre_state(ks, p)
        me = project_to_polyline(lane, cen[:, :2])
        v = ks[:, KSIdx.V]
        look = np.maximum(6.0, 0.9 * v)
        s_t = me.s - 20.0 + look  # the lane polyline starts 20 m behind the origin
        pt = _along(lane, s_t, off)[:, :2]
        alpha = np.arctan2(pt[:, 1] - ks[:, 1], pt[:, 0] - ks[:, 0]) - ks[:, KSIdx.YAW]
        ld = np.maximum(np.hypot(pt[:, 1] - ks[:, 1], pt[:, 0] - ks[:, 0]), 1.0)
        delta = np.arctan(2.0 * p.wheelbase * np.sin(alpha) / ld)
        rate = np.clip((delta - ks[:, KSIdx.STEER]) / DT, -0.35, 0.35)
        if i == t - 1:
            rate[:] = 0.0
        # IDM behind the nearest agent ahead in the candidate's target lane
        same = np.abs(proj.d[i][None, :] - off[:, None]) < 1.75
        gap = np.where(same, proj.s[i][None, :] - me.s[:, None] - 4.5, np.inf)
        gap = np.where(gap > -1.0, gap, np.inf).min(axis=1)
        s_star = 2.0 + v * 1.5
        inter = np.where(np.isfinite(gap), (s_star / np.maximum(gap, 0.5)) ** 2, 0.0)
        acc = np.clip(1.5 * (1.0 - (v / v_tgt) ** 4 - inter), -4.0, 1.5)
        u = np.stack((acc, rate), axis=-1)
        controls[:, i] = np.stack((acc, ks[:, KSIdx.STEER]), axis=-1)
        ks = ks_step(ks, u, DT, p, substeps=1)
        states[:, i + 1] = ks_to_centre_state(ks, p)
    states[..., 2] = wrap_angle(states[..., 2])
    # the planner's constraint set (hybrid_planner.scene_constraints): vehicle bounds, corridor,
    # speed limit, keep-out from the agents ahead of the ego now (no jerk bound)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    ahead = (boxes[0, :, :2] - x0[None, :2]) @ fwd > 0.0
    valid = sc["valid"] & ahead[None, :]
    cs = sc["constraints"].with_(jerk=None, keep_out=KeepOut(boxes, valid, margin=0.3))
    return {
        **sc,
        "ref_states": states,
        "ref_controls": controls,
        "constraints": cs,
        "valid": valid,
    }


# --------------------------------------------------------------------------- timing helpers


def _stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    return {
        "median_ms": float(np.median(a)),
        "p95_ms": float(np.percentile(a, 95)),
        "min_ms": float(a.min()),
        "n": len(samples),
    }


def _time(fn: Callable[[], Any], repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _shift(a: np.ndarray) -> np.ndarray:
    """Drop the first step of ``(K, N, d)`` and extrapolate the last one linearly."""
    return np.concatenate((a[:, 1:], 2.0 * a[:, -1:] - a[:, -2:-1]), axis=1)


def next_cycle(sc: dict[str, Any], res: Any, follow: int) -> dict[str, Any]:
    """The next planning cycle: the ego has moved one step along candidate ``follow``, the
    references and agents are shifted by one step, and last cycle's controls (shifted) are the
    warm start."""
    cs = sc["constraints"]
    ko = cs.keep_out
    boxes = _shift(np.swapaxes(ko.agent_boxes, 0, 1)).swapaxes(0, 1)
    return {
        **sc,
        "x0": res.states[follow, 1].copy(),
        "steer0": float(res.controls[follow, 1, 1]),
        "ref_states": _shift(sc["ref_states"]),
        "ref_controls": _shift(sc["ref_controls"]),
        "constraints": cs.with_(keep_out=KeepOut(boxes, ko.valid, ko.margin)),
        "agents": boxes,
        "warm_controls": shift_controls(res.controls),
    }


def _replay(
    solvers: list[Any], qps: list[dict[str, Any]], config: SmootherConfig
) -> tuple[float, float]:
    """The bare OSQP calls of recorded QPs on the already set-up solvers: seconds for
    ``update`` + ``warm_start`` + ``solve``, and for ``solve`` alone."""
    with_update = solve_only = 0.0
    for qp in qps:
        s = solvers[qp["k"]]
        t0 = time.perf_counter()
        osqp_update(s, qp["q"], qp["l"], qp["u"], qp["Ax"], qp["Px"])
        s.warm_start(x=qp["x0"], y=qp["y0"])
        if qp["eps"] is not None:  # as the stage: a looser first SQP iteration
            s.update_settings(eps_abs=qp["eps"], eps_rel=qp["eps"])
        t1 = time.perf_counter()
        s.solve()
        t2 = time.perf_counter()
        if qp["eps"] is not None:
            s.update_settings(eps_abs=config.eps_abs, eps_rel=config.eps_rel)
        with_update += t2 - t0
        solve_only += t2 - t1
    return with_update, solve_only


def bench_stage(
    k: int,
    t: int,
    m: int,
    repeats: int,
    warm: bool = False,
    vehicle_only: bool = False,
    rollout_refs: bool = False,
    config: SmootherConfig | None = None,
    first_call: bool = False,
) -> dict[str, Any]:
    """Smoothing + collision stage vs the bare OSQP calls of the same QPs.

    ``warm``: the second cycle of a closed loop (previous solution shifted as warm start, so
    ``n_sqp_iter_warm`` SQP iterations) instead of a cold first cycle.
    ``vehicle_only``: only the vehicle's own bounds (no jerk, corridor, speed limit, keep-out),
    which shows what the scene constraints cost.
    ``rollout_refs``: the planner's case (:func:`make_rollout_scene`: references that are exact
    KS rollouts, the planner's constraint set).
    ``first_call``: every run (stage and bare) as a new smoother's first call
    (:meth:`QPSmoother.reset` before it, outside the timing): zero duals and OSQP's configured
    rho, instead of what the identical previous run left in each slot.
    """
    sc = make_rollout_scene(k, t, m) if rollout_refs else make_scene(k, t, m)
    if vehicle_only:
        sc["constraints"] = ConstraintSet.from_vehicle(sc["params"])
    p = sc["params"]
    sm = QPSmoother(p, config)
    if warm:
        sc = _warm_cycle(sm, sc)
    cs = sc["constraints"]
    args = (sc["x0"], sc["steer0"], sc["ref_states"], sc["ref_controls"], DT, cs)
    kwargs = {"warm_controls": sc["warm_controls"]} if warm else {}
    sm.smooth(*args, **kwargs)  # set-up (excluded everywhere)
    agents, valid = sc["agents"], sc["valid"]
    fresh = sm.reset if first_call else (lambda: None)

    stage = _stage_call(sm, sc)

    # the QPs of one call, replayed on the same (already set up) OSQP objects
    sm.record_qps = True
    fresh()
    res = sm.smooth(*args, **kwargs)
    sm.record_qps = False
    qps = list(sm.last_qp)
    solvers = sm.solvers_for(t, DT, cs)

    def bare() -> tuple[float, float]:
        return _replay(solvers, qps, sm.config)

    # interleaved, so that load changes on the machine hit both alike
    stage_t, smooth_t, bare_us, bare_s = [], [], [], []
    for _ in range(repeats):
        fresh()
        stage_t += _time(stage, 1)
        fresh()
        smooth_t += _time(lambda: sm.smooth(*args, **kwargs), 1)
        fresh()
        b_us, b_s = bare()
        bare_us.append(b_us)
        bare_s.append(b_s)
    col_t = _time(
        lambda: boxes_collide(state_boxes(res.states, p.length, p.width), agents, valid), repeats
    )
    st = _stats(stage_t)
    bu = _stats(bare_us)
    bs = _stats(bare_s)
    return {
        "K": k,
        "T": t,
        "M": m,
        "warm_cycle": warm,
        "first_call": first_call,
        "vehicle_only": vehicle_only,
        "max_dynamics_residual": float(res.dynamics_residual.max()),
        "n_qps": len(qps),
        "status_counts": np.bincount(res.status, minlength=5).tolist(),
        "sqp_iterations_mean": float(res.iterations.mean()),
        "osqp_iterations_mean": float(res.qp_iterations.mean()),
        "stage": st,
        "smooth_only": _stats(smooth_t),
        "collision_only": _stats(col_t),
        "bare_update_solve": bu,
        "bare_solve_only": bs,
        "rollout_refs": rollout_refs,
        "n_skipped": int(np.sum(res.unchanged)),
        "n_copies": int(np.sum(res.duplicate_of >= 0)),
        "ratio_stage_vs_bare_update_solve": _ratio(st["median_ms"], bu["median_ms"]),
        "ratio_stage_vs_bare_solve_only": _ratio(st["median_ms"], bs["median_ms"]),
        # the same data paired: median over repetitions of stage_i / bare_i (each pair ran
        # back to back, so a change of the machine's speed between repetitions cancels)
        "ratio_paired_stage_vs_bare_update_solve": _paired_ratio(stage_t, bare_us),
        "ratio_paired_quartiles": _paired_quartiles(stage_t, bare_us),
    }


def _warm_cycle(sm: QPSmoother, sc: dict[str, Any]) -> dict[str, Any]:
    """The next cycle of scene ``sc`` after ``sm`` smoothed it (:func:`next_cycle`, the ego
    having followed the middle candidate)."""
    first = sm.smooth(
        sc["x0"], sc["steer0"], sc["ref_states"], sc["ref_controls"], DT, sc["constraints"]
    )
    return next_cycle(sc, first, follow=sc["ref_states"].shape[0] // 2)


def _stage_call(sm: QPSmoother, sc: dict[str, Any]) -> Callable[[], Any]:
    """One call of the stage on scene ``sc`` (warm-started when it has ``warm_controls``):
    ``sm.smooth`` + ``boxes_collide`` against its agents; returns the smoother's result."""
    kw = {"warm_controls": sc["warm_controls"]} if "warm_controls" in sc else {}
    args = (sc["x0"], sc["steer0"], sc["ref_states"], sc["ref_controls"], DT, sc["constraints"])
    p = sc["params"]

    def stage() -> Any:
        res = sm.smooth(*args, **kw)
        boxes_collide(state_boxes(res.states, p.length, p.width), sc["agents"], sc["valid"])
        return res

    return stage


def bench_threads(
    repeats: int,
    threads: int = 2,
    cases: tuple[tuple[int, int, int], ...] = ((18, 30, 50), (60, 50, 50)),
) -> dict[str, Any]:
    """The stage (smooth + collision) on one thread against ``threads``
    (``SmootherConfig.threads``: the OSQP solves of an SQP iteration in parallel), for the
    sampled scenes' repeated call and warm cycle at K=18/T=30 and K=60/T=50: medians, p95, the
    paired ratio (``threads`` / one, back to back) and whether the outputs are the same bits.
    The matrix updates and the Python stay on one thread, so the gain is at most the solves'
    share; the issue's 10 Hz aim is for one core, so the other cases use one thread.
    ``cases``: (K, T, M agents); K above 20 gets a third of the repetitions."""
    out: dict[str, Any] = {"threads": threads, "cpus": __import__("os").cpu_count()}
    fields = ("states", "controls", "status", "qp_iterations", "dynamics_residual")
    for k, t, m in cases:
        reps = repeats if k <= 20 else max(3, repeats // 3)
        for warm in (False, True):
            sc = make_scene(k, t, m)
            p = sc["params"]
            smoothers = [QPSmoother(p), QPSmoother(p, SmootherConfig(threads=threads))]
            calls = [_stage_call(sm, _warm_cycle(sm, sc) if warm else sc) for sm in smoothers]
            res = [c() for c in calls]  # (set-up, excluded)
            same = all(np.array_equal(getattr(res[0], f), getattr(res[1], f)) for f in fields)
            t_one: list[float] = []
            t_many: list[float] = []
            for _ in range(reps):  # interleaved, as the stage / bare pairs
                t_one += _time(calls[0], 1)
                t_many += _time(calls[1], 1)
            out[f"K{k}_T{t}_{'warm' if warm else 'repeated'}"] = {
                "one_thread": _stats(t_one),
                "threads": _stats(t_many),
                "ratio_paired_threads_vs_one": _paired_ratio(t_many, t_one),
                "same_results": bool(same),
            }
    return out


@contextmanager
def _recording(calls: list[tuple[Any, ...]]) -> Iterator[None]:
    """Record every ``QPSmoother.smooth`` call with more than one candidate (the planner's
    smoothing stage; its refinement re-solves one) as ``(params, config, args, kwargs)``,
    without a ``time_budget_s`` (a replay does the whole work of the call, so that its QPs are
    those of the set-up pass)."""
    warm_up_kernels()  # (before patching: its own small smoothing calls are not the planner's)
    real = QPSmoother.smooth

    def smooth(self: QPSmoother, *args: Any, **kwargs: Any) -> Any:
        if np.shape(args[2])[0] > 1:
            kept = {k: v for k, v in kwargs.items() if k != "time_budget_s"}
            calls.append((self.params, self.config, args, kept))
        return real(self, *args, **kwargs)

    QPSmoother.smooth = smooth  # type: ignore[method-assign]
    try:
        yield
    finally:
        QPSmoother.smooth = real  # type: ignore[method-assign]


def record_planner_calls(files: list[Path], steps: int) -> list[tuple[Any, ...]]:
    """The smoothing-stage calls of the planner (default configuration, smoothing on, no
    smoothing budget) in closed loop on ``files`` for ``steps`` cycles each."""
    from bench.commonroad_bench import variant_config
    from hybrid_planner.runners.commonroad import run_scenario

    calls: list[tuple[Any, ...]] = []
    with _recording(calls):
        for f in files:
            # (without the planner's smoothing budget, which would cut calls by the machine's
            # speed: every candidate smoothed, as in the rounds before it)
            run_scenario(
                f, variant_config("kalman_smoothed_nobudget"), check=False, max_steps=steps
            )
    return calls


def bench_recorded(calls: list[tuple[Any, ...]], passes: int) -> dict[str, Any]:
    """Stage (smooth + collision against the keep-out agents) vs bare OSQP solves, per
    recorded call, replayed in the recorded order on one smoother per scenario (one pass to
    set up the solvers and record the QPs, then ``passes`` timed passes; in each, every
    call's stage run is followed by the bare replay of its QPs, which leaves the solvers'
    warm starts as the stage run does)."""
    smoothers: dict[int, QPSmoother] = {}
    qps: list[list[dict[str, Any]]] = []
    res_all = []
    for params, config, args, kwargs in calls:  # set-up pass (excluded), records the QPs
        sm = smoothers.setdefault(id(params), QPSmoother(params, config))
        sm.record_qps = True
        res_all.append(sm.smooth(*args, **kwargs))
        sm.record_qps = False
        qps.append(list(sm.last_qp))
    stage_t: list[list[float]] = [[] for _ in calls]
    bare_t: list[list[float]] = [[] for _ in calls]
    for _ in range(passes):
        for i, (params, _config, args, kwargs) in enumerate(calls):
            sm = smoothers[id(params)]
            ko = args[5].keep_out
            t0 = time.perf_counter()
            res = sm.smooth(*args, **kwargs)
            if ko is not None:
                boxes_collide(
                    state_boxes(res.states, params.length, params.width), ko.agent_boxes, ko.valid
                )
            stage_t[i].append(time.perf_counter() - t0)
            with_a0 = kwargs.get("accel0") is not None
            solvers = sm.solvers_for(args[2].shape[1] - 1, args[4], args[5], with_a0)
            bare_t[i].append(_replay(solvers, qps[i], sm.config)[0])
    stage = [float(np.median(v)) for v in stage_t]
    bare = [float(np.median(v)) for v in bare_t]
    status = np.sum([np.bincount(r.status, minlength=5) for r in res_all], axis=0)
    n_qp = np.array([len(q) for q in qps])
    shapes = np.array([np.shape(c[2][2])[:2] for c in calls])
    return {
        "calls": len(calls),
        "K_median": int(np.median(shapes[:, 0])),
        "T_median": int(np.median(shapes[:, 1])) - 1,
        "qps_per_call_mean": float(n_qp.mean()),
        "unchanged_per_call_mean": float(np.mean([np.sum(r.unchanged) for r in res_all])),
        "copies_per_call_mean": float(np.mean([np.sum(r.duplicate_of >= 0) for r in res_all])),
        "osqp_iterations_per_qp_mean": float(
            np.sum([r.qp_iterations.sum() for r in res_all]) / max(int(n_qp.sum()), 1)
        ),
        "status_counts": status.tolist(),
        "stage": _stats(stage),
        "bare_update_solve": _stats(bare),
        "ratio_stage_vs_bare_update_solve": _ratio(float(np.median(stage)), float(np.median(bare))),
        "ratio_sum_stage_vs_bare": _ratio(float(np.sum(stage)), float(np.sum(bare))),
        "ratio_paired_stage_vs_bare_update_solve": _paired_ratio(stage, bare),
        "ratio_paired_quartiles": _paired_quartiles(stage, bare),
    }


def _paired_ratio(a: list[float], b: list[float]) -> float | None:
    """Median of ``a_i / b_i`` over paired samples; None when ``b`` is all zero."""
    pairs = [x / y for x, y in zip(a, b, strict=True) if y > 0.0]
    return float(np.median(pairs)) if pairs else None


def _paired_quartiles(a: list[float], b: list[float]) -> list[float] | None:
    """25th and 75th percentiles of ``a_i / b_i`` (the spread of the paired ratio: the
    machine's speed changes between repetitions, and Python slows more than OSQP's C)."""
    pairs = [x / y for x, y in zip(a, b, strict=True) if y > 0.0]
    return [float(q) for q in np.percentile(pairs, [25.0, 75.0])] if pairs else None


def _ratio(a: float, b: float) -> float | None:
    """``a / b``, None when there was nothing to compare against (no QP solved at all)."""
    return a / b if b > 0.0 else None


# the refiner's sqpmethod settings, from those before round 9 to the default
REFINER_SETTINGS: dict[str, dict[str, Any]] = {
    "round 8 (regularize, no active-set guess, qrqp 1000 its)": {
        "convexify": "regularize",
        "active_tol": None,
        "qp_max_iter": 1000,
    },
    "exact Hessian": {"active_tol": None, "qp_max_iter": 1000},
    "+ active-set guess": {"qp_max_iter": 1000},
    "+ qrqp 100 its per QP (default)": {},
}


def bench_refiner_settings(k: int = 18, t: int = 30) -> dict[str, Any]:
    """The NLP refiner (sqpmethod + qrqp) with each of :data:`REFINER_SETTINGS` on every
    candidate of the K/T scene, warm-started from its QP solution (10 s budget, so no budget
    stop), against IPOPT's optimum (tol 1e-8): per-candidate times (a repeated call, the
    structure built), statuses, SQP iterations, largest state gap where both solved."""
    from solvers.nlp_refiner import NLPRefiner, RefinerConfig

    sc = make_scene(k, t, 50)
    p, cs, x0, s0 = sc["params"], sc["constraints"], sc["x0"], sc["steer0"]
    sm = QPSmoother(p)
    cands = []
    for i in range(k):
        rs, rc = sc["ref_states"][i : i + 1], sc["ref_controls"][i : i + 1]
        qp = sm.smooth(x0, s0, rs, rc, DT, cs)
        cands.append((rs, rc, (qp.states, qp.controls)))
    ipopt = NLPRefiner(p, RefinerConfig(solver="ipopt", time_budget_s=10.0, tol=1e-8))
    truth = [ipopt.refine(x0, s0, rs, rc, DT, cs, warm=w) for rs, rc, w in cands]
    out: dict[str, Any] = {"K": k, "T": t}
    for name, kw in REFINER_SETTINGS.items():
        ref = NLPRefiner(p, RefinerConfig(time_budget_s=10.0, **kw))
        times, status, its, gaps = [], [], 0, [0.0]
        for (rs, rc, w), best in zip(cands, truth, strict=True):
            ref.refine(x0, s0, rs, rc, DT, cs, warm=w)
            t0 = time.perf_counter()
            res = ref.refine(x0, s0, rs, rc, DT, cs, warm=w)
            times.append(time.perf_counter() - t0)
            status.append(int(res.status[0]))
            its += int(res.iterations[0])
            if best.status[0] == SolveStatus.SOLVED and res.status[0] == SolveStatus.SOLVED:
                gaps.append(float(np.abs(best.states - res.states).max()))
        out[name] = {
            **_stats(times),
            "max_ms": 1e3 * max(times),
            "sum_ms": 1e3 * sum(times),
            "status_counts": np.bincount(status, minlength=5).tolist(),
            "sqp_iterations": its,
            "max_state_gap_to_ipopt": max(gaps),
        }
    return out


def bench_backends(repeats: int, k: int = 18, t: int = 30) -> dict[str, Any]:
    """Smoother (OSQP) vs qpsolvers back ends and the CasADi refiner, per candidate (three
    candidates of the K/T scene)."""
    from solvers.nlp_refiner import NLPRefiner, RefinerConfig

    sc = make_scene(k, t, 50)
    p = sc["params"]
    cs = sc["constraints"]
    x0, s0 = sc["x0"], sc["steer0"]
    picks = [1, k // 3 + 1, 2 * k // 3 + 1]  # one candidate per lane-offset group
    out: dict[str, Any] = {"candidates": picks, "K": k, "T": t}
    sm = QPSmoother(p)
    one = [(sc["ref_states"][i : i + 1], sc["ref_controls"][i : i + 1]) for i in picks]
    for rs, rc in one:
        sm.smooth(x0, s0, rs, rc, DT, cs)
    osqp_t = _time(lambda: [sm.smooth(x0, s0, rs, rc, DT, cs) for rs, rc in one], repeats)
    base = _stats([x / len(one) for x in osqp_t])
    out["osqp_per_candidate"] = base
    warm = [sm.smooth(x0, s0, rs, rc, DT, cs) for rs, rc in one]
    for name in ("proxqp", "piqp", "clarabel", "daqp"):
        module = {"proxqp": "proxsuite"}.get(name, name)
        if find_spec(module) is None:
            continue
        other = QPSmoother(p, SmootherConfig(backend=f"qpsolvers:{name}"))

        def run_qp(other: QPSmoother = other) -> list[Any]:
            return [other.smooth(x0, s0, rs, rc, DT, cs) for rs, rc in one]

        runs = _time(run_qp, max(2, repeats // 3))
        st = _stats([x / len(one) for x in runs])
        res = [other.smooth(x0, s0, rs, rc, DT, cs) for rs, rc in one]
        gap = max(float(np.abs(a.states - b.states).max()) for a, b in zip(res, warm, strict=True))
        out[f"qpsolvers:{name}"] = {
            **st,
            "ratio_vs_osqp": st["median_ms"] / base["median_ms"],
            "max_state_gap_to_osqp": gap,
        }
    for solver, use_warm in (("sqpmethod", True), ("ipopt", True), ("ipopt", False)):
        ref = NLPRefiner(p, RefinerConfig(solver=solver, time_budget_s=1.0))

        def run(ref: NLPRefiner = ref, use_warm: bool = use_warm) -> list[Any]:
            return [
                ref.refine(
                    x0, s0, rs, rc, DT, cs, warm=(w.states, w.controls) if use_warm else None
                )
                for (rs, rc), w in zip(one, warm, strict=True)
            ]

        res = run()
        runs = _time(run, max(2, repeats // 3))
        st = _stats([x / len(one) for x in runs])
        gap = max(float(np.abs(a.states - b.states).max()) for a, b in zip(res, warm, strict=True))
        name = f"refiner:{solver}:{'warm' if use_warm else 'cold'}"
        out[name] = {
            **st,
            "ratio_vs_osqp": st["median_ms"] / base["median_ms"],
            "statuses": [int(r.status[0]) for r in res],
            "max_state_gap_to_osqp": gap,
        }
    return out


#: OSQP tolerance (eps_abs = eps_rel), SQP iterations and OSQP iteration cap of
#: :func:`bench_accuracy`; the first is the default configuration (tighter tolerances get a
#: higher cap: at the default 200 they end MAX_ITER instead)
ACCURACY_SETTINGS: tuple[tuple[float, int, int], ...] = (
    (1e-4, 2, 200),
    (1e-5, 2, 1000),
    (1e-6, 2, 4000),
    (1e-4, 3, 200),
    (1e-5, 3, 1000),
    (1e-6, 3, 4000),
)


def _gap_stats(gaps: list[float]) -> dict[str, float | int]:
    """Median, p90 and max of per-candidate gaps [m] (nan for none)."""
    if not gaps:
        return {"n": 0, "median_m": float("nan"), "p90_m": float("nan"), "max_m": float("nan")}
    a = np.asarray(gaps)
    return {
        "n": int(a.size),
        "median_m": float(np.median(a)),
        "p90_m": float(np.percentile(a, 90)),
        "max_m": float(a.max()),
    }


def bench_accuracy(
    k: int = 18,
    t: int = 30,
    repeats: int = 3,
    settings: tuple[tuple[float, int, int], ...] = ACCURACY_SETTINGS,
) -> dict[str, Any]:
    """How far the smoother's answers are from exact ones, per OSQP tolerance and SQP iterations.

    Every candidate of the K/T scene (:func:`make_scene`), as a new smoother's first call, with
    OSQP at eps_abs = eps_rel = ``eps``, ``n_sqp`` SQP iterations and ``max_iter`` OSQP
    iterations per QP, against two references:

    * the same smoother with exact QP solves (back end ``qpsolvers:clarabel``, an interior-point
      method, where installed; else OSQP at 1e-9): the error of OSQP's tolerance alone;
    * the optimum of the nonlinear problem (the IPOPT refiner at tol 1e-8, warm-started from the
      exact-QP answer with the most SQP iterations of ``settings``, 3 by default; candidates it
      does not solve are left out): the error of stopping the SQP after ``n_sqp`` iterations
      as well. The smoother caps the keep-out's demanded distance gain per SQP iteration
      (``keepout_max_push``), so candidates driving into an agent are far from it after 2-3
      iterations: a p90 / max in metres is that, not the tolerance.

    Per setting: the largest state difference [m, rad, m/s] per candidate (median, p90, max),
    OSQP iterations summed, statuses, and the call's median time (``repeats`` calls, each after
    :meth:`QPSmoother.reset`) with its ratio to the first setting's, measured in the same run.
    """
    from solvers.nlp_refiner import NLPRefiner, RefinerConfig

    sc = make_scene(k, t, 50)
    p, cs, x0, s0 = sc["params"], sc["constraints"], sc["x0"], sc["steer0"]
    args = (x0, s0, sc["ref_states"], sc["ref_controls"], DT, cs)
    exact_backend = "qpsolvers:clarabel" if find_spec("clarabel") is not None else None

    def exact_cfg(n_sqp: int) -> SmootherConfig:
        if exact_backend is not None:
            return SmootherConfig(n_sqp_iter=n_sqp, backend=exact_backend)
        return SmootherConfig(n_sqp_iter=n_sqp, eps_abs=1e-9, eps_rel=1e-9, max_iter=100_000)

    exact = {n: QPSmoother(p, exact_cfg(n)).smooth(*args) for n in sorted({s[1] for s in settings})}
    best = exact[max(exact)]  # the most SQP iterations: the closest to the NLP optimum
    ipopt = NLPRefiner(p, RefinerConfig(solver="ipopt", time_budget_s=10.0, tol=1e-8))
    nlp = [
        ipopt.refine(
            x0, s0, args[2][i : i + 1], args[3][i : i + 1], DT, cs,
            warm=(best.states[i : i + 1], best.controls[i : i + 1]),
        )
        for i in range(k)
    ]  # fmt: skip
    nlp_ok = [i for i in range(k) if nlp[i].status[0] == SolveStatus.SOLVED]

    def to_nlp(states: np.ndarray) -> dict[str, float | int]:
        return _gap_stats([float(np.abs(states[i] - nlp[i].states[0]).max()) for i in nlp_ok])

    out: dict[str, Any] = {
        "K": k,
        "T": t,
        "exact_qp_backend": exact_backend or "osqp eps 1e-9",
        "nlp_solved": len(nlp_ok),
        # the SQP's own error: exact QPs, n_sqp iterations, against the NLP optimum
        "exact_qp_gap_to_nlp_optimum": {str(n): to_nlp(r.states) for n, r in exact.items()},
        "settings": [],
    }
    base_ms = None
    default = SmootherConfig()
    for eps, n_sqp, max_iter in settings:
        cfg = SmootherConfig(n_sqp_iter=n_sqp, eps_abs=eps, eps_rel=eps, max_iter=max_iter)
        sm = QPSmoother(p, cfg)
        res = sm.smooth(*args)
        times = []
        for _ in range(repeats):
            sm.reset()
            times += _time(lambda sm=sm: sm.smooth(*args), 1)
        st = _stats(times)
        base_ms = st["median_ms"] if base_ms is None else base_ms
        gap_qp = np.abs(res.states - exact[n_sqp].states).max(axis=(1, 2))
        out["settings"].append(
            {
                "eps": eps,
                "n_sqp_iter": n_sqp,
                "max_iter": max_iter,
                "default": cfg == default,
                "osqp_iterations": int(res.qp_iterations.sum()),
                "status_counts": np.bincount(res.status, minlength=5).tolist(),
                "gap_to_exact_qp": _gap_stats(gap_qp.tolist()),
                "gap_to_nlp_optimum": to_nlp(res.states),
                "call": st,
                "time_ratio_vs_first": st["median_ms"] / base_ms,
            }
        )
    return out


def _collision_case(k: int, t: int, repeats: int) -> dict[str, Any]:
    sc = make_scene(k, t, 50)
    boxes = state_boxes(sc["ref_states"], sc["params"].length, sc["params"].width)
    agents, valid = sc["agents"], sc["valid"]
    np_t = _stats(_time(lambda: boxes_collide(boxes, agents, valid), repeats))
    fcl_t = _stats(_time(lambda: boxes_collide(boxes, agents, valid, "fcl"), max(2, repeats // 5)))
    sd_t = _stats(_time(lambda: signed_distance(boxes, agents, valid), max(2, repeats // 3)))
    agree = bool(
        np.array_equal(
            boxes_collide(boxes, agents, valid), boxes_collide(boxes, agents, valid, "fcl")
        )
    )
    return {
        "pairs": int(k * (t + 1) * agents.shape[1]),
        "numpy_collide": np_t,
        "fcl_collide": fcl_t,
        "numpy_signed_distance": sd_t,
        "fcl_over_numpy": fcl_t["median_ms"] / np_t["median_ms"],
        "collide_agree": agree,
    }


def bench_collision(repeats: int) -> dict[str, Any]:
    """numpy SAT vs python-fcl on the same K x (T+1) x M box pairs."""
    return {f"K{k}_T{t}": _collision_case(k, t, repeats) for k, t in ((18, 30), (60, 50))}


def _gaps(g: dict[str, float | int]) -> str:
    return f"{g['median_m']:.1e} / {g['p90_m']:.1e} / {g['max_m']:.1e}"


def _print(results: dict[str, Any]) -> None:
    keys = (
        "stage_K18_T30",
        "stage_K18_T30_first_call",
        "stage_K18_T30_warm",
        "stage_K18_T30_vehicle_only",
        "stage_K18_T30_planner",
        "stage_K20_T40_planner",
        "stage_K20_T40_planner_no_shortcut",
        "stage_K60_T50",
        "stage_K60_T50_first_call",
        "stage_K60_T50_warm",
    )

    def x(v: float | None) -> str:
        return "n/a" if v is None else f"{v:.2f}x"

    def iqr(v: list[float] | None) -> str:
        return "" if v is None else f" [{v[0]:.2f}-{v[1]:.2f}]"

    for key in keys:
        r = results[key]
        print(
            f"{key}: stage median {r['stage']['median_ms']:.2f} ms, p95 {r['stage']['p95_ms']:.2f}"
            f" ms | bare update+solve {r['bare_update_solve']['median_ms']:.2f} ms"
            f" (ratio {x(r['ratio_stage_vs_bare_update_solve'])}, paired"
            f" {x(r['ratio_paired_stage_vs_bare_update_solve'])}"
            f"{iqr(r['ratio_paired_quartiles'])}) | bare solve() only"
            f" {r['bare_solve_only']['median_ms']:.2f} ms (ratio"
            f" {x(r['ratio_stage_vs_bare_solve_only'])}) | collision"
            f" {r['collision_only']['median_ms']:.2f} ms | statuses {r['status_counts']}"
            f" | {r['n_qps']} QPs, {r['n_skipped']} unchanged, mean OSQP iters"
            f" {r['osqp_iterations_mean']:.0f}"
        )
    r = results.get("recorded_planner_calls")
    if r is None:
        print(f"recorded planner calls: skipped ({results.get('recorded_skipped')})")
    else:
        print(
            f"recorded planner calls ({r['calls']} calls, K={r['K_median']}, T={r['T_median']}):"
            f" stage median {r['stage']['median_ms']:.2f} ms, p95 {r['stage']['p95_ms']:.2f} ms"
            f" | bare update+solve {r['bare_update_solve']['median_ms']:.2f} ms (ratio"
            f" {x(r['ratio_stage_vs_bare_update_solve'])}, paired"
            f" {x(r['ratio_paired_stage_vs_bare_update_solve'])}"
            f"{iqr(r['ratio_paired_quartiles'])}, sums"
            f" {x(r['ratio_sum_stage_vs_bare'])}) | statuses {r['status_counts']} |"
            f" {r['qps_per_call_mean']:.1f} QPs, {r['unchanged_per_call_mean']:.1f} unchanged and"
            f" {r['copies_per_call_mean']:.1f} copies per call, mean OSQP iters"
            f" {r['osqp_iterations_per_qp_mean']:.0f}"
        )
    for b in (results["backends"], results["backends_K60_T50"]):
        print(
            f"per candidate (K={b['K']} T={b['T']} scene): osqp smoother"
            f" {b['osqp_per_candidate']['median_ms']:.2f} ms"
        )
        for name, r in b.items():
            if isinstance(r, dict) and "ratio_vs_osqp" in r:
                print(
                    f"  {name}: {r['median_ms']:.2f} ms ({r['ratio_vs_osqp']:.1f}x osqp),"
                    f" max state gap to osqp {r['max_state_gap_to_osqp']:.2e}"
                )
    rs = results["refiner_settings"]
    print(f"NLP refiner settings (sqpmethod, K={rs['K']} T={rs['T']}, each from its QP):")
    for name, r in rs.items():
        if isinstance(r, dict):
            print(
                f"  {name}: median {r['median_ms']:.1f} ms, max {r['max_ms']:.0f} ms, sum"
                f" {r['sum_ms']:.0f} ms | statuses {r['status_counts']} | SQP its"
                f" {r['sqp_iterations']} | gap to IPOPT {r['max_state_gap_to_ipopt']:.1e}"
            )
    for acc in results["accuracy"]:
        ex = acc["exact_qp_gap_to_nlp_optimum"]
        print(
            f"accuracy (K={acc['K']} T={acc['T']}, first call; state gap per candidate, median /"
            f" p90 / max [m]; exact QPs: {acc['exact_qp_backend']}; NLP optimum: IPOPT, solved"
            f" {acc['nlp_solved']}/{acc['K']}):"
        )
        for n, g in ex.items():
            print(f"  exact QPs, {n} SQP its: to NLP {_gaps(g)}")
        for r in acc["settings"]:
            print(
                f"  eps {r['eps']:.0e}, {r['n_sqp_iter']} SQP its, cap {r['max_iter']}"
                f"{' (default)' if r['default'] else ''}: to exact QPs"
                f" {_gaps(r['gap_to_exact_qp'])} | to NLP {_gaps(r['gap_to_nlp_optimum'])} |"
                f" {r['osqp_iterations']} OSQP its, statuses {r['status_counts']} |"
                f" {r['call']['median_ms']:.1f} ms ({r['time_ratio_vs_first']:.2f}x)"
            )
    th = results["threads"]
    for name, r in th.items():
        if isinstance(r, dict):
            print(
                f"threads {name}: stage median {r['one_thread']['median_ms']:.2f} ms on one"
                f" thread, {r['threads']['median_ms']:.2f} ms on {th['threads']} (paired"
                f" {x(r['ratio_paired_threads_vs_one'])}; {th['cpus']} CPUs) | same results"
                f" {r['same_results']}"
            )
    for name, r in results["collision"].items():
        print(
            f"collision {name} ({r['pairs']} pairs): numpy {r['numpy_collide']['median_ms']:.2f}"
            f" ms, fcl {r['fcl_collide']['median_ms']:.1f} ms ({r['fcl_over_numpy']:.0f}x),"
            f" numpy signed distance {r['numpy_signed_distance']['median_ms']:.2f} ms,"
            f" agree={r['collide_agree']}"
        )


STAGE_CASES = (
    ("stage_K18_T30", "K18 repeated"),
    ("stage_K18_T30_first_call", "K18 first call"),
    ("stage_K18_T30_warm", "K18 warm cycle"),
    ("stage_K18_T30_vehicle_only", "K18 vehicle only"),
    ("stage_K18_T30_planner", "K18 planner"),
    ("stage_K20_T40_planner", "K20 planner"),
    ("stage_K60_T50", "K60 repeated"),
    ("stage_K60_T50_first_call", "K60 first call"),
    ("stage_K60_T50_warm", "K60 warm cycle"),
    ("recorded_planner_calls", "recorded calls"),
)


def plot_results(results: dict[str, Any], path: Path) -> Path:
    """The figure of one run: stage vs bare-solve medians per case with the paired ratio (the
    issue's 1.5x and 12 ms marked), per-candidate back ends relative to OSQP for both scenes,
    numpy vs python-fcl collision, and the accuracy per OSQP tolerance / SQP iterations
    against its cost (:func:`bench_accuracy`). Returns the path written (PNG)."""
    from hybrid_planner.viz import pyplot, save_figure

    plt = pyplot()
    fig, axes = plt.subplots(
        1, 5, figsize=(27, 5.2), gridspec_kw={"width_ratios": [3, 2, 1, 1.6, 1.6]}
    )
    ax = axes[0]
    cases = [(k, label) for k, label in STAGE_CASES if k in results]
    y = np.arange(len(cases))
    stage = [results[k]["stage"]["median_ms"] for k, _ in cases]
    bare = [results[k]["bare_update_solve"]["median_ms"] for k, _ in cases]
    ax.barh(y + 0.2, stage, height=0.4, label="smoothing + collision stage")
    ax.barh(y - 0.2, bare, height=0.4, label="bare OSQP update + solve")
    for i, (k, _) in enumerate(cases):
        r = results[k]["ratio_paired_stage_vs_bare_update_solve"]
        if r is not None:
            ax.text(stage[i] * 1.08, y[i] + 0.2, f"{r:.2f}x", va="center", fontsize=8)
    ax.axvline(12.0, color="k", ls=":", lw=1, label="12 ms")
    ax.set_xscale("log")
    ax.set_yticks(y, [label for _, label in cases])
    ax.invert_yaxis()
    ax.set_xlabel("median per call [ms] (paired stage / bare ratio; aim 1.5x)")
    ax.legend(fontsize=8, loc="lower right")
    ax = axes[1]
    names: list[str] = []
    for b in (results["backends"], results["backends_K60_T50"]):
        names += [n for n, r in b.items() if isinstance(r, dict) and "ratio_vs_osqp" in r]
    names = list(dict.fromkeys(names))
    yb = np.arange(len(names))
    for j, b in enumerate((results["backends"], results["backends_K60_T50"])):
        vals = [b[n]["ratio_vs_osqp"] if n in b else np.nan for n in names]
        ax.barh(yb + (0.2 if j == 0 else -0.2), vals, height=0.4, label=f"K={b['K']} T={b['T']}")
    ax.axvline(1.0, color="k", lw=1)
    ax.set_yticks(yb, [n.replace("qpsolvers:", "") for n in names])
    ax.invert_yaxis()
    ax.set_xlabel("per candidate, x the OSQP smoother")
    ax.legend(fontsize=8)
    ax = axes[2]
    col = results["collision"]
    labels = list(col)
    yc = np.arange(len(labels))
    ax.barh(yc + 0.2, [col[n]["numpy_collide"]["median_ms"] for n in labels], 0.4, label="numpy")
    ax.barh(yc - 0.2, [col[n]["fcl_collide"]["median_ms"] for n in labels], 0.4, label="fcl")
    ax.set_xscale("log")
    ax.set_yticks(yc, labels)
    ax.invert_yaxis()
    ax.set_xlabel("collision check [ms]")
    ax.legend(fontsize=8)
    ax = axes[3]
    for acc in results["accuracy"]:
        rows = acc["settings"]
        xs = [r["time_ratio_vs_first"] for r in rows]
        ys = [r["gap_to_nlp_optimum"]["median_m"] for r in rows]
        ax.plot(xs, ys, "o", label=f"K={acc['K']} T={acc['T']}")
        for r, xv, yv in zip(rows, xs, ys, strict=True):
            ax.annotate(f"{r['eps']:.0e}/{r['n_sqp_iter']}", (xv, yv), fontsize=7)
    ax.set_yscale("log")
    ax.set_xlabel("first-call time, x the default (eps 1e-4 / 2 SQP its)")
    ax.set_ylabel("median state gap to the NLP optimum [m]")
    ax.legend(fontsize=8)
    ax = axes[4]
    th = results["threads"]
    names = [n for n, r in th.items() if isinstance(r, dict)]
    yt = np.arange(len(names))
    ax.barh(yt + 0.2, [th[n]["one_thread"]["median_ms"] for n in names], 0.4, label="1 thread")
    many = [th[n]["threads"]["median_ms"] for n in names]
    ax.barh(yt - 0.2, many, 0.4, label=f"{th['threads']} threads")
    for i, n in enumerate(names):
        r = th[n]["ratio_paired_threads_vs_one"]
        if r is not None:
            ax.text(many[i] * 1.08, yt[i] - 0.2, f"{r:.2f}x", va="center", fontsize=8)
    ax.axvline(12.0, color="k", ls=":", lw=1)
    ax.set_yticks(yt, [n.replace("_", " ") for n in names])
    ax.invert_yaxis()
    ax.set_xlabel(f"stage median [ms], {th['cpus']} CPUs (paired: x 1 thread)")
    ax.legend(fontsize=8)
    fig.suptitle(
        "python -m bench.solvers_bench (one run; ratios against baselines of the same run)"
    )
    save_figure(fig, path)
    return path


def _recorded_case(
    data: Path | None, steps: int, passes: int, scenarios: tuple[str, ...] = RECORDED
) -> dict[str, Any]:
    """The recorded case: ``scenarios`` (paths below ``data``; None: the CommonRoad
    benchmark's data directory)."""
    if data is None:
        from bench.commonroad_bench import DATA

        data = DATA
    files = [data / f for f in scenarios]
    missing = [str(f) for f in files if not f.is_file()]
    if missing:
        return {"recorded_skipped": f"CommonRoad dev scenarios not found: {missing}"}
    print(f"recording the planner's smoother calls ({len(files)} scenarios x {steps} cycles)")
    return {"recorded_planner_calls": bench_recorded(record_planner_calls(files, steps), passes)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run every benchmark once, print the table and write the JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", default="out/bench/solvers.json", help="where to write results")
    ap.add_argument("--repeats", type=int, default=30, help="timed repetitions per case")
    ap.add_argument(
        "--data", type=Path, default=None, help="CommonRoad dev scenarios (../shared/data/...)"
    )
    ap.add_argument(
        "--recorded-steps", type=int, default=20, help="closed-loop cycles per scenario recorded"
    )
    ap.add_argument(
        "--recorded",
        default=",".join(RECORDED),
        help="comma-separated scenarios (below --data) whose smoother calls are recorded",
    )
    ns = ap.parse_args(argv)
    rep = max(3, ns.repeats)
    results: dict[str, Any] = {
        "machine": {
            "python": platform.python_version(),
            "processor": platform.processor(),
            "cpus": __import__("os").cpu_count(),
        },
        "dt": DT,
        "stage_K18_T30": bench_stage(18, 30, 50, rep),
        "stage_K18_T30_first_call": bench_stage(18, 30, 50, rep, first_call=True),
        "stage_K18_T30_warm": bench_stage(18, 30, 50, rep, warm=True),
        "stage_K18_T30_vehicle_only": bench_stage(18, 30, 50, rep, vehicle_only=True),
        "stage_K18_T30_planner": bench_stage(18, 30, 50, rep, rollout_refs=True),
        "stage_K20_T40_planner": bench_stage(20, 40, 50, rep, rollout_refs=True),
        "stage_K20_T40_planner_no_shortcut": bench_stage(
            20, 40, 50, rep, rollout_refs=True, config=SmootherConfig(skip_feasible=False)
        ),
        "stage_K60_T50": bench_stage(60, 50, 50, max(3, rep // 3)),
        "stage_K60_T50_first_call": bench_stage(60, 50, 50, max(3, rep // 3), first_call=True),
        "stage_K60_T50_warm": bench_stage(60, 50, 50, max(3, rep // 3), warm=True),
        **_recorded_case(
            ns.data, ns.recorded_steps, max(3, rep // 6), tuple(ns.recorded.split(","))
        ),
        "backends": bench_backends(max(3, rep // 3)),
        "backends_K60_T50": bench_backends(max(3, rep // 6), 60, 50),
        "refiner_settings": bench_refiner_settings(),
        "accuracy": [bench_accuracy(18, 30, max(3, rep // 10)), bench_accuracy(60, 50, 3)],
        "collision": bench_collision(rep),
        "threads": bench_threads(rep),
    }
    _print(results)
    path = Path(ns.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")
    print(f"wrote {plot_results(results, path.with_suffix('.png'))}")
    return results


if __name__ == "__main__":
    main()
