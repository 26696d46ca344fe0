"""Metrics shared by the closed-loop runners (keys documented in docs/metrics.md)."""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from hybrid_planner.geometry import FloatArray
from hybrid_planner.types import CandidateStatus, PlanResult
from solvers.dynamics import lateral_accel


def cycle_stats(wall_s: Sequence[float], cpu_s: Sequence[float]) -> dict[str, float]:
    """p50/p95/max of cycle wall time and p50/p95 of process CPU time, in ms."""
    if len(wall_s) == 0:
        nan = float("nan")
        return {k: nan for k in _CYCLE_KEYS}
    w = np.asarray(wall_s) * 1e3
    c = np.asarray(cpu_s) * 1e3
    return {
        "cycle_ms_p50": float(np.percentile(w, 50)),
        "cycle_ms_p95": float(np.percentile(w, 95)),
        "cycle_ms_max": float(np.max(w)),
        "cycle_cpu_ms_p50": float(np.percentile(c, 50)),
        "cycle_cpu_ms_p95": float(np.percentile(c, 95)),
    }


_CYCLE_KEYS = (
    "cycle_ms_p50",
    "cycle_ms_p95",
    "cycle_ms_max",
    "cycle_cpu_ms_p50",
    "cycle_cpu_ms_p95",
)


def comfort_stats(
    states: FloatArray, accel: FloatArray, dt: float, wheelbase: float, steer: FloatArray
) -> dict[str, float]:
    """Jerk and lateral acceleration of an executed trajectory.

    Args:
        states: ``(N, 4)`` x, y, yaw, v.
        accel: ``(N-1,)`` [m/s^2] longitudinal acceleration held over each step.
        dt: [s] step.
        wheelbase: [m] for the kinematic lateral acceleration ``v^2 tan(delta) / l_wb``.
        steer: ``(N,)`` [rad] steering angles.
    """
    n = states.shape[0]
    if accel.shape != (max(n - 1, 0),) or steer.shape != (n,):
        raise ValueError(
            f"comfort_stats: states {states.shape} need accel ({n - 1},) and steer ({n},), got "
            f"{accel.shape} and {steer.shape}"
        )
    if not (np.isfinite(dt) and dt > 0.0):
        raise ValueError(f"comfort_stats: dt must be finite and > 0, got {dt}")
    jerk = np.diff(accel) / dt if accel.shape[0] > 1 else np.zeros(1)
    a_lat = lateral_accel(states[:, 3], steer, wheelbase)
    return {
        "jerk_rms": float(np.sqrt(np.mean(jerk**2))),
        "jerk_max": float(np.max(np.abs(jerk))),
        "lat_accel_rms": float(np.sqrt(np.mean(a_lat**2))),
        "lat_accel_max": float(np.max(np.abs(a_lat))),
        "accel_max": float(np.max(np.abs(accel))) if accel.size else 0.0,
    }


def travelled(states: FloatArray) -> float:
    """Path length [m] of ``(N, >=2)`` positions."""
    return float(np.sum(np.linalg.norm(np.diff(states[:, :2], axis=0), axis=1)))


class SwitchLog:
    """Counts, over the cycles of a run, of pathways, switch reasons and slow-pathway asks."""

    def __init__(self) -> None:
        self.cycles = 0
        self.asks = 0
        self.reasons: dict[str, int] = {}
        self.pathways: dict[str, int] = {}

    def add(self, pathway: str, reason: str, ask_slow: bool) -> None:
        """Record one cycle."""
        self.cycles += 1
        self.asks += int(ask_slow)
        self.reasons[reason] = self.reasons.get(reason, 0) + 1
        self.pathways[pathway] = self.pathways.get(pathway, 0) + 1

    def summary(self) -> dict[str, object]:
        """``slow_call_rate`` (asks per cycle), ``slow_calls``, ``switch_reasons``, ``pathways``."""
        return {
            "slow_call_rate": self.asks / self.cycles if self.cycles else 0.0,
            "slow_calls": self.asks,
            "switch_reasons": dict(sorted(self.reasons.items())),
            "pathways": dict(sorted(self.pathways.items())),
        }


def cycle_record(step: int, result: PlanResult, wall_s: float, cpu_s: float) -> dict[str, Any]:
    """One line of a per-cycle log (``--log``, ``cycles.jsonl``; docs/metrics.md).

    Args:
        step: the step the cycle planned at (the scene's step: scenario time step in CommonRoad,
            0-based policy step in highway-env).
        result: the cycle's plan.
        wall_s: [s] wall time of the ``plan`` call.
        cpu_s: [s] process CPU time of the ``plan`` call.
    """
    r = result
    chosen = int(r.chosen)
    return {
        "step": int(step),
        "chosen": chosen,
        "source": str(r.candidates.source[chosen]) if chosen >= 0 else "fallback",
        "pathway": getattr(r.pathway, "value", str(r.pathway)),
        "switch_reason": r.switch_reason,
        "ask_slow": bool(r.ask_slow),
        # (null on a fallback cycle: every score is -inf)
        "best_score": float(np.max(r.scores)) if np.isfinite(r.scores).any() else None,
        "uncertainty": float(r.uncertainty[chosen]) if chosen >= 0 else None,
        "n_ok": int(np.sum(r.status == CandidateStatus.OK)),
        "wall_ms": wall_s * 1e3,
        "cpu_ms": cpu_s * 1e3,
        "timings_ms": {k: float(v) * 1e3 for k, v in r.timings_s.items()},
    }


def to_json(obj: Any) -> Any:
    """``obj`` with numpy values as Python ones, non-finite floats as None, unknown types as
    strings: what ``json.dumps(..., allow_nan=False)`` accepts."""
    if isinstance(obj, dict):
        return {str(k): to_json(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_json(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_json(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, bool | int | str) or obj is None:
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return str(obj)


def json_line(record: Any) -> str:
    """One line of a JSON-lines log: strict JSON (:func:`to_json`; never ``NaN`` or
    ``-Infinity``, e.g. a fallback cycle's best score of -inf is null)."""
    return json.dumps(to_json(record), allow_nan=False)
