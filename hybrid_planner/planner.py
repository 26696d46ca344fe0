"""The planning cycle (DESIGN.md, "One planning cycle"): the only place that orders the stages."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from hybrid_planner.config import PlannerConfig
from hybrid_planner.fast.pdm import PDMProposer, Proposal
from hybrid_planner.fast.scoring import Scores, ScoreTerm, score_candidates
from hybrid_planner.feedback import feedback_constraints
from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.prediction import Prediction, Predictor
from hybrid_planner.scene_constraints import scene_constraints
from hybrid_planner.types import (
    Candidates,
    CandidateStatus,
    Feedback,
    IntArray,
    Pathway,
    PlanResult,
    Scene,
    Trajectory,
    ValidationError,
)
from solvers.constraints import ConstraintSet
from solvers.fallback import max_brake_trajectory
from solvers.qp_smoother import QPSmoother

R = TypeVar("R")
# candidates whose smoothing gave one of these may be chosen
USABLE = (CandidateStatus.OK, CandidateStatus.INACCURATE, CandidateStatus.NOT_SMOOTHED)


@dataclass
class PlannerMemory:
    """Everything the planner keeps between cycles of one scenario.

    Attributes:
        lane_key: identity of the lane set the lane graph was built for.
        lanes: lane look-ups for the current map.
        feedback: the active slow-pathway feedback, if any.
        previous: the previous cycle's chosen trajectory (warm starts).
        cycle: number of cycles planned since :meth:`HybridPlanner.reset`.
    """

    lane_key: tuple[int, ...] | None = None
    lanes: LaneGraph | None = None
    feedback: Feedback | None = None
    previous: Trajectory | None = None
    cycle: int = 0
    extra: dict[str, object] = field(default_factory=dict)


class HybridPlanner:
    """FASIONAD-style planner: ``HybridPlanner(config).plan(scene) -> PlanResult``.

    Call :meth:`reset` once per scenario; :meth:`plan` once per cycle. ``plan`` validates its
    input, times each stage and never raises for solver trouble: failing candidates get a
    status, and when none is usable a braking fallback is returned with ``pathway=FALLBACK``.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        self.proposer = PDMProposer(self.config.fast, self.config.vehicle)
        self.predictor = Predictor(self.config.prediction)
        self.smoother = (
            QPSmoother(self.config.vehicle, self.config.smoother)
            if self.config.smoothing.enabled
            else None
        )
        self.memory = PlannerMemory()

    @property
    def horizon(self) -> int:
        """Planning steps T."""
        return self.proposer.horizon

    def reset(self) -> None:
        """Forget everything remembered from a previous scenario."""
        self.predictor.reset()
        self.memory = PlannerMemory()

    def set_feedback(self, feedback: Feedback | None) -> None:
        """Apply a slow-pathway answer from the next cycle on (None clears it)."""
        self.memory.feedback = feedback

    def plan(self, scene: Scene) -> PlanResult:
        """Plan one cycle for ``scene``; see the class docstring."""
        if not isinstance(scene, Scene):
            raise ValidationError(f"plan: expected a Scene, got {type(scene).__name__}")
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        result = self._plan_impl(scene, timings)
        timings["total"] = time.perf_counter() - t0
        self.memory.previous = result.trajectory
        self.memory.cycle += 1
        return result

    # ------------------------------------------------------------------------------------

    def _plan_impl(self, scene: Scene, timings: dict[str, float]) -> PlanResult:
        lanes = self._lanes(scene)
        feedback = self._active_feedback(scene)
        dt = self.config.fast.dt
        # 1. predict
        pred = _timed(timings, "predict", self.predictor.predict, scene, self.horizon, dt, lanes)
        # 2. propose
        proposal = _timed(timings, "propose", self.proposer.propose, scene, pred, lanes, feedback)
        # 3. constraints
        constraints = _timed(
            timings, "constraints", self._constraints, scene, proposal, pred, feedback
        )
        # 4. smooth
        candidates, solve_status = _timed(
            timings, "smooth", self._smooth, scene, proposal, constraints
        )
        # 5. score
        scores = _timed(timings, "score", self._score, scene, proposal, candidates, pred, lanes)
        # 6. choose (or fall back)
        return self._result(scene, proposal, candidates, scores, solve_status, feedback, timings)

    def _constraints(
        self, scene: Scene, proposal: Proposal, pred: Prediction, feedback: Feedback | None
    ) -> ConstraintSet:
        cs = scene_constraints(scene, proposal, pred, self.config.vehicle)
        return feedback_constraints(
            cs, scene, proposal, pred, self._lanes(scene), feedback, self.config.vehicle
        )

    def _smooth(
        self, scene: Scene, proposal: Proposal, constraints: ConstraintSet
    ) -> tuple[Candidates, IntArray]:
        raw = proposal.candidates
        if self.smoother is None:
            return raw, np.full(raw.k, CandidateStatus.NOT_SMOOTHED, dtype=np.int64)
        res = self.smoother.smooth(
            scene.ego.state, scene.ego.steer, raw.states, raw.controls, raw.dt, constraints
        )
        # SolveStatus and CandidateStatus share their codes 0-4
        status = res.status.astype(np.int64)
        states = np.where(np.isfinite(res.states), res.states, raw.states)
        controls = np.where(np.isfinite(res.controls), res.controls, raw.controls)
        return Candidates(states, controls, raw.dt, raw.source), status

    def _score(
        self,
        scene: Scene,
        proposal: Proposal,
        candidates: Candidates,
        pred: Prediction,
        lanes: LaneGraph,
    ) -> Scores:
        return score_candidates(
            scene, proposal, candidates, pred, self.config.scoring, self.config.vehicle, lanes
        )

    def _result(
        self,
        scene: Scene,
        proposal: Proposal,
        candidates: Candidates,
        scores: Scores,
        solve_status: IntArray,
        feedback: Feedback | None,
        timings: dict[str, float],
    ) -> PlanResult:
        usable = np.isin(solve_status, USABLE)
        status = np.where(
            usable & (scores.status != CandidateStatus.OK), scores.status, solve_status
        )
        total = np.where(usable, scores.total, -np.inf)
        pathway = Pathway.FAST if feedback is None else Pathway.FAST_WITH_FEEDBACK
        if usable.any():
            best = int(np.argmax(total))
            trajectory = candidates[best]
        else:
            best = -1
            pathway = Pathway.FALLBACK
            trajectory = self._fallback(scene, proposal)
        return PlanResult(
            trajectory=trajectory,
            candidates=candidates,
            scores=total,
            score_terms=scores.terms,
            term_names=tuple(t.name.lower() for t in ScoreTerm),
            uncertainty=np.zeros(candidates.k),
            status=status,
            chosen=best,
            pathway=pathway,
            switch_reason="not_evaluated" if best >= 0 else "all_infeasible",
            ask_slow=False,
            timings_s=timings,
        )

    def _fallback(self, scene: Scene, proposal: Proposal) -> Trajectory:
        """Maximum braking along the current lane (kinematically feasible, documented)."""
        path = proposal.paths[proposal.ego_path]
        states, controls = max_brake_trajectory(
            scene.ego.state,
            scene.ego.steer,
            path.line.xy,
            self.config.fast.dt,
            self.horizon,
            self.config.vehicle,
        )
        return Trajectory(states, controls, self.config.fast.dt)

    def _lanes(self, scene: Scene) -> LaneGraph:
        key = tuple(lane.id for lane in scene.lanes)
        mem = self.memory
        if mem.lanes is None or mem.lane_key != key:
            mem.lanes = LaneGraph(scene.lanes)
            mem.lane_key = key
        return mem.lanes

    def _active_feedback(self, scene: Scene) -> Feedback | None:
        fb = self.memory.feedback
        if fb is not None and not fb.active(scene.t):
            self.memory.feedback = None
            return None
        return fb


def _timed(timings: dict[str, float], name: str, fn: Callable[..., R], *args: Any) -> R:
    """Call ``fn(*args)`` and record its wall time [s] under ``name``."""
    t0 = time.perf_counter()
    out = fn(*args)
    timings[name] = time.perf_counter() - t0
    return out


__all__ = ["CandidateStatus", "HybridPlanner", "PlannerMemory"]
