"""The planning cycle: the only place that orders the stages (see :class:`HybridPlanner`)."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray

from hybrid_planner.config import PlannerConfig
from hybrid_planner.fast.pdm import PDMProposer, Proposal, with_candidates
from hybrid_planner.fast.scoring import Scores, ScoreTerm, mission_cost, score_candidates
from hybrid_planner.feedback import (
    LANE_CHANGES,
    LaneChangeProgress,
    feedback_constraints,
    stop_distance,
    wants_stop,
    without_lane_change,
)
from hybrid_planner.lane_graph import LaneGraph, LanePath
from hybrid_planner.prediction import Prediction, Predictor
from hybrid_planner.reward import (
    TERM_NAMES,
    RewardComponent,
    RewardInputs,
    combine,
    component_costs,
    distribution_stats,
    reward_terms,
    reward_uncertainty,
)
from hybrid_planner.scene_constraints import scene_constraints, stop_line_gap
from hybrid_planner.switching import SwitchDecision, SwitchMemory, decide
from hybrid_planner.traffic_rules import speed_cap
from hybrid_planner.types import (
    VULNERABLE_KINDS,
    Candidates,
    CandidateStatus,
    Feedback,
    FloatArray,
    IntArray,
    Lane,
    Pathway,
    PlanResult,
    Scene,
    Trajectory,
    ValidationError,
)
from solvers.constraints import ConstraintSet, Corridor
from solvers.fallback import max_brake_trajectory
from solvers.nlp_refiner import NLPRefiner, RefinerConfig
from solvers.qp_smoother import QPSmoother, warm_up_kernels

R = TypeVar("R")
# candidates whose smoothing gave one of these may be chosen
USABLE = (
    CandidateStatus.OK,
    CandidateStatus.INACCURATE,
    CandidateStatus.NOT_SMOOTHED,
    CandidateStatus.CLIPPED,
)
RANKINGS = ("reward", "safety_only", "first")
UNCERTAIN_TOP = 3  # candidates whose Laplace scale is sampled (the rest: analytic bound)
STOP_DEADBAND = 1.5  # [m] V_target is 0 this far before where the proposals stop
REFINE_MIN_SPEED = 1.0  # [m/s] below it the chosen candidate is not refined (see _refine)
PATH_TUBE = 0.15  # [m] the refinement keeps the centre this close to its candidate's path
PATH_TUBE_STEP = 0.05  # [m] path points closer than this to the previous one are dropped
BOUND_TOL = 1e-4  # [m/s^2, rad, rad/s, m/s] solver output beyond a vehicle bound by more: unusable
# first-reward terms a refined candidate may not make worse than its original's
SAFETY_TERMS = (ScoreTerm.COLLISION, ScoreTerm.OFFROAD, ScoreTerm.STOP_LINE, ScoreTerm.ROUTE)


@dataclass
class PlannerMemory:
    """Everything the planner keeps between cycles of one scenario.

    Attributes:
        lane_key: the lane set the lane graph was built for (rebuilt when a lane differs in
            any field, not only in its id).
        lanes: lane look-ups for the current map.
        feedback: the active slow-pathway feedback, if any.
        feedback_polled: whether ``feedback`` came from the slow runner's poll (then it ends
            when the runner drops it: TTL, scene change, a vanished key object) rather than
            from :meth:`HybridPlanner.set_feedback` (then its TTL ends it).
        lane_change: the active feedback's LANE_CHANGE_* request, where it started and whether
            the ego has reached the target lane (then the request is removed from the
            feedback the cycle uses: one lane change per answer).
        switch: the switch's hysteresis and budget state.
        previous: the previous cycle's chosen trajectory.
        cycle: number of cycles planned since :meth:`HybridPlanner.reset`.
        last_t: [s] the previous cycle's scene time (None before the first).
    """

    lane_key: tuple[Lane, ...] | None = None
    lanes: LaneGraph | None = None
    feedback: Feedback | None = None
    feedback_polled: bool = False
    lane_change: LaneChangeProgress | None = None
    switch: SwitchMemory = SwitchMemory()
    previous: Trajectory | None = None
    cycle: int = 0
    last_t: float | None = None


@dataclass(frozen=True, slots=True)
class Ranking:
    """Stage 5's output: what the candidates are ranked by, and the paper reward."""

    total: FloatArray  # (K,) ranking score, higher is better, -inf for unusable candidates
    reward: FloatArray  # (K,) the paper's F (minus its weighted costs), higher is better
    terms: FloatArray  # (K, n_first + n_reward) first-reward/mission terms, then reward terms
    status: IntArray  # (K,) CandidateStatus
    usable: np.ndarray  # (K,) bool
    chosen: int  # index of the chosen candidate (argmax of total; -1: none usable)


class HybridPlanner:
    """FASIONAD-style planner: ``HybridPlanner(config).plan(scene) -> PlanResult``.

    Call :meth:`reset` once per scenario; :meth:`plan` once per cycle (a scene earlier than the
    previous cycle's is taken as a new scenario: ``plan`` resets first); :meth:`close` (or use
    it as a context manager) to stop the slow pathway's worker. ``plan`` validates its input,
    times each stage and never raises for solver trouble: failing candidates get a status, and
    when none is usable a braking fallback is returned with ``pathway=FALLBACK``.

    Candidates: the rule-based (PDM-style) proposals, and with ``config.learned.checkpoint``
    also the learned generator's (``learning``, docs/learning.md: loaded when the planner is
    built, given the cycle's active slow-pathway answer), appended to them; every candidate
    then goes through the same constraints, smoothing, collision check and ranking.

    Uncertainty (``PlanResult.uncertainty``, the switch's ``high_uncertainty`` trigger): the
    Laplace scale of each candidate's F under the prediction's covariance
    (:func:`hybrid_planner.reward.reward_uncertainty`), or with
    ``config.learned.reward_checkpoint`` the learned reward head's
    (:mod:`learning.reward_head`). After each cycle ``last_reward_inputs`` holds the cycle's
    :class:`~hybrid_planner.reward.RewardInputs` (agents as predicted), e.g. to score its
    candidates in hindsight.

    Ranking (``config.ranking``): ``"reward"`` (default) ranks by the paper's reward F
    (``hybrid_planner.reward``) minus the mission terms of the first reward (at-fault
    collision, off-road, active stop line, route, goal); ``"safety_only"`` keeps only F's safety
    component; ``"first"`` is the foundation's first reward. The switch always looks at F.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        self.config = config or PlannerConfig()
        if self.config.ranking not in RANKINGS:
            raise ValueError(f"ranking: {self.config.ranking!r} not in {RANKINGS}")
        # numba's kernels (the proposer's input clipping, every projection, the solver stage)
        # are loaded now, once per process, in every configuration: not in the first cycle
        # (~0.15 s when cached; the QPSmoother constructor does it too, but a configuration
        # without the solver stage builds none)
        warm_up_kernels()
        self.proposer = PDMProposer(self.config.fast, self.config.vehicle)
        self.generator = _make_generator(self.config)
        self.reward_head = _make_reward_head(self.config)
        self.predictor = Predictor(self.config.prediction)
        self.smoother = (
            QPSmoother(self.config.vehicle, self.config.smoother)
            if self.config.smoothing.enabled
            else None
        )
        self.refiner = _make_refiner(self.config)
        self.vehicle_bounds = ConstraintSet.from_vehicle(self.config.vehicle)
        self.slow = _make_slow_runner(self.config) if self.config.slow.enabled else None
        self.memory = PlannerMemory()
        self._rng_seed = 0
        # the last cycle's reward inputs (agents as predicted), e.g. to score its candidates
        # in hindsight against what the agents then did (learning.reward_data)
        self.last_reward_inputs: RewardInputs | None = None

    @property
    def horizon(self) -> int:
        """Planning steps T."""
        return self.proposer.horizon

    def reset(self) -> None:
        """Forget everything remembered from a previous scenario (and pending slow answers),
        including the QP solvers' warm starts (their duals and OSQP's adapted step sizes,
        :meth:`QPSmoother.reset`), so that a scenario plans the same after any other."""
        self.predictor.reset()
        self.memory = PlannerMemory()
        self.last_reward_inputs = None
        for solver in (self.smoother, self.refiner):
            if isinstance(solver, QPSmoother):
                solver.reset()
        if self.slow is not None:
            self.slow.close()
            self.slow = _make_slow_runner(self.config)

    def prepare(self, scene: Scene) -> None:
        """Build ahead what the solvers build on first use for scenes like ``scene``, so that
        the first cycle of a loop is not the slow one: plans ``scene`` once without the slow
        pathway (nothing is sent to it) and then forgets that plan (:meth:`reset`). Afterwards
        the planner plans exactly as a new one would; what stays is the solvers' structures:
        the NLP refinement's CasADi NLP (0.2-0.5 s to build at T = 40) and the OSQP set-ups.
        A constraint combination that appears only later (e.g. the slow pathway's lateral
        cap) is still built when it first appears."""
        slow, self.slow = self.slow, None
        try:
            self.plan(scene)
        finally:
            self.slow = slow
        self.reset()

    def close(self) -> None:
        """Stop the slow pathway's worker thread (the planner can still plan without it)."""
        if self.slow is not None:
            self.slow.close()
            self.slow = None

    def __enter__(self) -> HybridPlanner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_feedback(self, feedback: Feedback | None) -> None:
        """Apply a slow-pathway answer from the next cycle on, until its TTL (None clears it)."""
        self.memory.feedback = feedback
        self.memory.feedback_polled = False

    def plan(self, scene: Scene) -> PlanResult:
        """Plan one cycle for ``scene``; see the class docstring."""
        if not isinstance(scene, Scene):
            raise ValidationError(f"plan: expected a Scene, got {type(scene).__name__}")
        if self.memory.last_t is not None and scene.t < self.memory.last_t:
            self.reset()  # time went back: a new scenario without reset(), started as after it
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        result = self._plan_impl(scene, timings)
        timings["total"] = time.perf_counter() - t0
        self.memory.previous = result.trajectory
        self.memory.cycle += 1
        self.memory.last_t = scene.t
        return result

    # ------------------------------------------------------------------------------------

    def _plan_impl(self, scene: Scene, timings: dict[str, float]) -> PlanResult:
        lanes = self._lanes(scene)
        feedback = self._lane_change_feedback(scene, lanes, self._active_feedback(scene))
        dt = self.config.fast.dt
        # 1. predict
        pred = _timed(timings, "predict", self.predictor.predict, scene, self.horizon, dt, lanes)
        # 2. propose
        proposal = _timed(timings, "propose", self.proposer.propose, scene, pred, lanes, feedback)
        if self.generator is not None:  # the learned fast pathway's candidates join them
            proposal = _timed(timings, "learned", self._learned, scene, proposal, pred, feedback)
        # 3. constraints
        cs = _timed(timings, "constraints", self._constraints, scene, proposal, pred, feedback)
        # 4. smooth
        candidates, solve_status = _timed(
            timings, "smooth", self._smooth, scene, proposal, cs, pred
        )

        # 5. score (the reward inputs serve the refinement's re-scoring too)
        inputs = _timed(timings, "score", self._reward_inputs, scene, proposal, pred, feedback)
        self.last_reward_inputs = inputs
        ranking, uncertainty = _timed(
            timings,
            "score",
            self._rank,
            scene,
            proposal,
            candidates,
            pred,
            lanes,
            inputs,
            solve_status,
        )
        # 5b. refine the best few (optional)
        if self.refiner is not None:
            candidates, ranking, uncertainty = _timed(
                timings,
                "refine",
                self._refine,
                scene,
                proposal,
                candidates,
                cs,
                pred,
                lanes,
                inputs,
                ranking,
                uncertainty,
            )
        # 6. switch
        decision = _timed(
            timings, "switch", self._switch, scene, candidates, ranking, uncertainty, feedback
        )
        return self._result(
            scene, proposal, candidates, ranking, uncertainty, decision, feedback, timings
        )

    def _learned(
        self, scene: Scene, proposal: Proposal, pred: Prediction, feedback: Feedback | None
    ) -> Proposal:
        """Stage 2b: the learned generator's candidates appended to the proposals, less those
        that end too close behind what is ahead on their path (``PDMProposer.ends_safe``:
        each one is ranked over its own horizon, and one that closes on a lead leaves the
        next cycles a hard stop; the IDM proposals keep their gap by construction)."""
        cfg = self.config
        assert self.generator is not None
        extra = self.generator.propose(
            scene,
            self.horizon,
            cfg.fast.dt,
            cfg.vehicle,
            cfg.learned.max_candidates,
            cfg.fast.max_decel,
            feedback,
        )
        if extra.k == 0:
            return proposal
        joined = with_candidates(proposal, extra)
        if not cfg.learned.end_gap_check:
            return joined
        rows = np.arange(proposal.candidates.k, joined.candidates.k)
        ok = self.proposer.ends_safe(scene, pred, joined, rows, feedback)
        if ok.all():
            return joined
        keep = np.flatnonzero(ok)
        if keep.size == 0:
            return proposal
        return with_candidates(
            proposal,
            Candidates(
                extra.states[keep],
                extra.controls[keep],
                extra.dt,
                tuple(extra.source[i] for i in keep),
            ),
        )

    def _constraints(
        self, scene: Scene, proposal: Proposal, pred: Prediction, feedback: Feedback | None
    ) -> ConstraintSet:
        cs = scene_constraints(scene, proposal, pred, self.config.vehicle)
        if self.config.slow.feedback != "constraints":
            return cs  # feedback as conditioning of the proposals only
        return feedback_constraints(
            cs, scene, proposal, pred, self._lanes(scene), feedback, self.config.vehicle
        )

    def _smooth(
        self, scene: Scene, proposal: Proposal, constraints: ConstraintSet, pred: Prediction
    ) -> tuple[Candidates, IntArray]:
        raw = proposal.candidates
        if self.smoother is None:
            return raw, np.full(raw.k, CandidateStatus.NOT_SMOOTHED, dtype=np.int64)
        budget = self.config.smoothing.budget_s
        order = None
        if budget is not None:
            # the candidates the first reward ranks best (as proposed) are smoothed first, so
            # that the budget cuts the least promising
            first = score_candidates(
                scene,
                proposal,
                raw,
                pred,
                self.config.scoring,
                self.config.vehicle,
                self._lanes(scene),
            )
            order = np.argsort(-first.total, kind="stable")
        res = self.smoother.smooth(
            scene.ego.state,
            scene.ego.steer,
            raw.states,
            raw.controls,
            raw.dt,
            constraints,
            accel0=self._accel0(scene),
            time_budget_s=budget,
            order=order,
        )
        states = np.where(np.isfinite(res.states), res.states, raw.states)
        controls = np.where(np.isfinite(res.controls), res.controls, raw.controls)
        status = self._checked_status(states, controls, raw.dt, res.status, res.clipped)
        # candidates the budget left without a QP: as proposed (as with smoothing off)
        skipped = res.over_budget & (res.iterations == 0)
        if skipped.any():
            states[skipped], controls[skipped] = raw.states[skipped], raw.controls[skipped]
            status[skipped] = CandidateStatus.NOT_SMOOTHED
        return Candidates(states, controls, raw.dt, raw.source), status

    def _checked_status(
        self,
        states: FloatArray,
        controls: FloatArray,
        dt: float,
        solve_status: IntArray,
        clipped: NDArray[np.bool_] | None = None,
    ) -> IntArray:
        """CandidateStatus of solver output: the solve status (SolveStatus and CandidateStatus
        share their codes 0-4), CLIPPED where the smoother or the refiner clipped an INACCURATE
        candidate's rollout to the vehicle bounds (``SmoothResult.clipped``),
        BOUND_VIOLATION where a solved (OK / INACCURATE / CLIPPED) trajectory still breaks a
        vehicle bound by more than ``BOUND_TOL`` (an independent check of either solver's
        output: the QP's friction rows are linearised)."""
        status = np.asarray(solve_status).astype(np.int64)
        if clipped is not None and clipped.size:
            status[clipped & (status == CandidateStatus.INACCURATE)] = CandidateStatus.CLIPPED
        solved = np.isin(
            status, (CandidateStatus.OK, CandidateStatus.INACCURATE, CandidateStatus.CLIPPED)
        )
        if solved.any():
            viol = self.vehicle_bounds.max_violation(states[solved], controls[solved], dt)
            bad = np.flatnonzero(solved)[viol > BOUND_TOL]
            status[bad] = CandidateStatus.BOUND_VIOLATION
        return status

    def _accel0(self, scene: Scene) -> float | None:
        """The acceleration the plan continues from (jerk continuity), or None when off."""
        return scene.ego.accel if self.config.smoothing.continuity else None

    def _refine(
        self,
        scene: Scene,
        proposal: Proposal,
        candidates: Candidates,
        constraints: ConstraintSet,
        pred: Prediction,
        lanes: LaneGraph,
        inputs: RewardInputs,
        ranking: Ranking,
        uncertainty: FloatArray,
    ) -> tuple[Candidates, Ranking, FloatArray]:
        """Stage 5b: polish the chosen candidate for comfort (select, then refine).

        The best usable candidates, in ranking order, are re-solved without the no-correction
        shortcut, with the refinement's jerk weight and jerk continuity from ``ego.accel``
        (``config.smoothing``), and scored like every candidate. The first refined one whose
        solve is usable and that is no worse than its original in the first reward's
        collision, off-road, stop-line and route terms (``SAFETY_TERMS``) replaces its
        original and is chosen, with its own scores; its source label
        gets ``+refined``. At most ``refine_top`` candidates are tried, within
        ``refine_budget_s``; when none passes, the ranking's choice stays as it was. Below
        ``REFINE_MIN_SPEED`` nothing is refined. The refinement keeps to a tube around the
        candidate's path (:func:`_path_tube`). It never changes *which* manoeuvre is chosen,
        except when the best one's refinement fails the check (choosing by the refined scores
        instead made the choice flip between neighbouring candidates from cycle to cycle).
        """
        sc = self.config.smoothing
        if ranking.chosen < 0 or scene.ego.state[3] < REFINE_MIN_SPEED:
            # near standstill the jerk weight turned a stop into an exponential approach and
            # the proposals' IDM then crept forward again, cycle after cycle
            return candidates, ranking, uncertainty
        order = np.argsort(-ranking.total, kind="stable")
        order = order[ranking.usable[order]][: sc.refine_top]
        deadline = time.perf_counter() + sc.refine_budget_s
        for i in order:
            left = deadline - time.perf_counter()
            if left <= 0.0:
                break
            idx = np.array([i])
            states, controls, solve_status = self._refine_solve(
                scene, candidates, int(i), constraints, left
            )
            sub = Candidates(states, controls, candidates.dt, (candidates.source[i],))
            sub_prop = replace(
                proposal,
                candidates=sub,
                path_index=proposal.path_index[idx],
                offsets=proposal.offsets[idx],
                target_speed=proposal.target_speed[idx],
            )
            # (the reward inputs are the cycle's: the same paths, agents and targets)
            sub_rank, sub_unc = self._rank(
                scene, sub_prop, sub, pred, lanes, inputs, solve_status.astype(np.int64)
            )
            safety = list(SAFETY_TERMS)
            worse = sub_rank.terms[0, safety] > ranking.terms[i, safety] + 1e-9
            if not sub_rank.usable[0] or worse.any():
                continue
            new_states = np.array(candidates.states)
            new_controls = np.array(candidates.controls)
            new_states[i] = states[0]
            new_controls[i] = controls[0]
            source = list(candidates.source)
            source[i] = f"{source[i]}+refined"
            arrays: dict[str, Any] = {}
            for name in ("total", "reward", "terms", "status", "usable"):
                a = np.array(getattr(ranking, name))
                a[i] = getattr(sub_rank, name)[0]
                arrays[name] = a
            unc = np.array(uncertainty)
            unc[i] = sub_unc[0]
            return (
                Candidates(new_states, new_controls, candidates.dt, tuple(source)),
                Ranking(chosen=int(i), **arrays),
                unc,
            )
        return candidates, ranking, uncertainty

    def _refine_solve(
        self, scene: Scene, candidates: Candidates, i: int, constraints: ConstraintSet, left: float
    ) -> tuple[FloatArray, FloatArray, IntArray]:
        """Candidate ``i`` refined: ``(1, T+1, 4)`` states, ``(1, T, 2)`` controls and its
        CandidateStatus ``(1,)``, within ``left`` [s] (the NLP's budget; the QP has none)."""
        ego = scene.ego
        args = (
            ego.state,
            ego.steer,
            candidates.states[i : i + 1],
            candidates.controls[i : i + 1],
            candidates.dt,
            _path_tube(constraints, candidates.states[i]),
        )
        if isinstance(self.refiner, QPSmoother):
            res = self.refiner.smooth(*args, accel0=self._accel0(scene))
        else:
            assert isinstance(self.refiner, NLPRefiner)
            res = self.refiner.refine(*args, accel0=self._accel0(scene), time_budget_s=left)
        status = self._checked_status(
            res.states, res.controls, candidates.dt, res.status, res.clipped
        )
        return res.states, res.controls, status

    def _reward_inputs(
        self, scene: Scene, proposal: Proposal, pred: Prediction, feedback: Feedback | None
    ) -> RewardInputs:
        path = proposal.paths[proposal.ego_path]
        line = path.line
        vulnerable = np.isin(pred.kinds, VULNERABLE_KINDS)
        return RewardInputs(
            ego_length=scene.ego.length,
            ego_width=scene.ego.width,
            agent_boxes=pred.boxes,
            agent_valid=pred.valid,
            ref_xy=line.xy,
            ref_yaw=line.heading(line.s),
            left_offset=path.left,
            right_offset=path.right,
            speed_limit=np.full(self.horizon + 1, speed_cap(scene)),
            v_target=self._reward_v_target(scene, path, pred, feedback),
            dt=self.config.fast.dt,
            agent_vulnerable=vulnerable,
        )

    def _reward_v_target(
        self, scene: Scene, path: LanePath, pred: Prediction, feedback: Feedback | None
    ) -> float:
        """The efficiency term's V_target [m/s]: the cruise speed, lowered to what still stops
        comfortably before an active stop line on the ego's path (0 at the line) and, under a
        slow-pathway STOP / YIELD / WAIT, before its stop point (:func:`stop_distance`: the
        proposals stop there, not at once)."""
        fast = self.config.fast
        # where the proposals' IDM settles, plus a dead band against creeping
        margin = fast.idm_min_gap + STOP_DEADBAND
        gaps = []
        line_gap = stop_line_gap(scene, path)
        if line_gap is not None:
            gaps.append(line_gap - fast.stop_margin)
        if wants_stop(feedback):
            ego = scene.ego
            s_ego = float(path.line.project(ego.state[None, :2])[0][0])
            gaps.append(stop_distance(scene, path, pred) - s_ego)  # (centre to centre)
            v = self.proposer.stop_cruise_speed(scene)
        else:
            v = self.proposer.desired_speed(scene, feedback)
        for gap in gaps:
            v = min(v, float(np.sqrt(2.0 * fast.idm_decel * max(gap - margin, 0.0))))
        return v

    def _rank(
        self,
        scene: Scene,
        proposal: Proposal,
        candidates: Candidates,
        pred: Prediction,
        lanes: LaneGraph,
        inputs: RewardInputs,
        solve_status: IntArray,
    ) -> tuple[Ranking, FloatArray]:
        cfg = self.config
        first: Scores = score_candidates(
            scene, proposal, candidates, pred, cfg.scoring, cfg.vehicle, lanes
        )
        rterms = reward_terms(candidates.states, inputs, cfg.reward)
        reward = combine(rterms, cfg.reward)  # (K,) the paper's F, alphas applied
        if cfg.ranking == "first":
            total = first.total
        elif cfg.ranking == "safety_only":
            safety = component_costs(rterms, cfg.reward)[:, RewardComponent.SAFETY]  # (alpha not)
            total = -cfg.reward.alpha_safety * safety - mission_cost(first.terms, cfg.scoring)
        else:
            total = reward - mission_cost(first.terms, cfg.scoring)
        usable = np.isin(solve_status, USABLE)
        status = np.where(usable & (first.status != CandidateStatus.OK), first.status, solve_status)
        total = np.where(usable, total, -np.inf)
        if self.reward_head is not None:  # the learned Laplace scale, for every candidate
            _, unc = self.reward_head.scales(scene, candidates.states, reward, rterms)
        else:  # Laplace scale of F: analytic bound for all, sampled for the best few
            unc = reward_uncertainty(
                candidates.states,
                inputs,
                pred.cov,
                replace(cfg.reward, uncertainty_method="analytic"),
                np.random.default_rng(0),
            )
            if cfg.reward.uncertainty_method == "sampled" and usable.any():
                top = np.argsort(-total)[: min(UNCERTAIN_TOP, int(usable.sum()))]
                rng = np.random.default_rng(self._rng_seed + self.memory.cycle)
                unc[top] = reward_uncertainty(
                    candidates.states[top], inputs, pred.cov, cfg.reward, rng
                )
        terms = np.concatenate((first.terms, rterms), axis=1)
        chosen = int(np.argmax(total)) if usable.any() else -1
        return Ranking(total, reward, terms, status.astype(np.int64), usable, chosen), unc

    def _switch(
        self,
        scene: Scene,
        candidates: Candidates,
        ranking: Ranking,
        uncertainty: FloatArray,
        feedback: Feedback | None,
    ) -> SwitchDecision:
        cfg = self.config
        # (no usable candidate: the stats say so, and the switch fires all_infeasible through
        # the same hysteresis, interval and budget as every other trigger)
        stats = distribution_stats(
            np.where(ranking.usable, ranking.reward, -np.inf),
            ranking.usable,
            ranking.status == CandidateStatus.COLLISION,
            cfg.switch.temperature,
        )
        best = ranking.chosen
        decision, mem = decide(
            stats,
            float(uncertainty[best]) if best >= 0 else math.nan,
            self.memory.switch,
            scene.t,
            feedback is not None and feedback.active(scene.t),  # (not one held for renewal)
            cfg.switch,
        )
        self.memory.switch = mem
        if decision.ask_slow and self.slow is not None:
            self.slow.submit(scene, candidates, scene.t)
        return decision

    def _result(
        self,
        scene: Scene,
        proposal: Proposal,
        candidates: Candidates,
        ranking: Ranking,
        uncertainty: FloatArray,
        decision: SwitchDecision,
        feedback: Feedback | None,
        timings: dict[str, float],
    ) -> PlanResult:
        pathway = Pathway.FAST if feedback is None else Pathway.FAST_WITH_FEEDBACK
        if ranking.chosen >= 0:
            best = ranking.chosen
            trajectory = candidates[best]
        else:
            best = -1
            pathway = Pathway.FALLBACK
            trajectory = self._fallback(scene, proposal)
        names = tuple(f"first.{t.name.lower()}" for t in ScoreTerm) + tuple(
            f"reward.{n}" for n in TERM_NAMES
        )
        return PlanResult(
            trajectory=trajectory,
            candidates=candidates,
            scores=ranking.total,
            score_terms=ranking.terms,
            term_names=names,
            uncertainty=uncertainty,
            status=ranking.status,
            chosen=best,
            pathway=pathway,
            switch_reason=str(decision.reason),
            ask_slow=decision.ask_slow,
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
        mem = self.memory
        if mem.lanes is None or mem.lane_key is None or not _same_lanes(mem.lane_key, scene.lanes):
            mem.lanes = LaneGraph(scene.lanes)
        mem.lane_key = scene.lanes  # (the same objects next cycle: an identity check only)
        return mem.lanes

    def _active_feedback(self, scene: Scene) -> Feedback | None:
        if self.slow is not None:
            answer = self.slow.poll(scene.t, scene)
            if answer is not None:
                self.memory.feedback = answer
                self.memory.feedback_polled = True
            elif self.memory.feedback_polled and (
                self.memory.feedback is None or self.memory.feedback.active(scene.t)
            ):  # the runner dropped it within its TTL (and counted why)
                self.memory.feedback = None
                self.memory.feedback_polled = False
        fb = self.memory.feedback
        if fb is not None and not fb.active(scene.t):
            # an answer the switch renews (it is unsure) holds until the renewal arrives,
            # within the grace (slow.renew_grace_s); the switch still sees it as expired
            grace = self.config.slow.renew_grace_s
            if self.memory.switch.unsure and scene.t < fb.expires_at + grace:
                return fb
            self.memory.feedback = None
            self.memory.feedback_polled = False
            return None
        return fb

    def _lane_change_feedback(
        self, scene: Scene, lanes: LaneGraph, fb: Feedback | None
    ) -> Feedback | None:
        """``fb`` without its LANE_CHANGE_* once the ego has reached the target lane."""
        mem = self.memory
        if fb is None or not LANE_CHANGES & set(fb.meta_actions):
            mem.lane_change = None
            return fb
        if mem.lane_change is None or mem.lane_change.feedback is not fb:
            mem.lane_change = LaneChangeProgress.start(scene, lanes, fb)
        return without_lane_change(fb) if mem.lane_change.update(scene, lanes) else fb


def _same_lanes(a: tuple[Lane, ...], b: tuple[Lane, ...]) -> bool:
    """Whether two lane sets are equal in every field (the same objects: at once)."""
    if len(a) != len(b):
        return False
    for x, y in zip(a, b, strict=True):
        if x is y:
            continue
        for f in dataclasses.fields(Lane):
            u, v = getattr(x, f.name), getattr(y, f.name)
            if isinstance(u, np.ndarray):
                if not np.array_equal(u, v):
                    return False
            elif u != v:
                return False
    return True


def _path_tube(constraints: ConstraintSet, states: FloatArray) -> ConstraintSet:
    """``constraints`` with the corridor replaced by a tube of +-``PATH_TUBE`` around the
    candidate's own path (``states (T+1, 4)``), for its refinement.

    The refinement tracks the candidate's positions step by step while its speed profile
    changes (jerk weight, continuity); without the tube the lag behind a braking reference
    pulls the car sideways: a lane change at 38 m/s overshot the target lane by 0.5 m and left
    the road (highD LocationAUpper26 263008). The candidate's path was already checked against
    the road edges. A candidate that (nearly) stands still keeps the road corridor.
    """
    xy = np.asarray(states[:, :2])
    keep = [0]
    for i in range(1, xy.shape[0]):
        if np.linalg.norm(xy[i] - xy[keep[-1]]) > PATH_TUBE_STEP:
            keep.append(i)
    if len(keep) < 2:
        return constraints
    n = len(keep)
    tube = Corridor(xy[keep], np.full(n, PATH_TUBE), np.full(n, -PATH_TUBE))
    return constraints.with_(corridor=tube)


def _make_refiner(config: PlannerConfig) -> QPSmoother | NLPRefiner | None:
    """The stage-5b refiner from ``config.smoothing`` (None when ``refine_top`` is 0)."""
    sc = config.smoothing
    if sc.refine_top == 0:
        return None
    weights = replace(
        config.smoother,
        skip_feasible=False,
        w_jerk=sc.refine_w_jerk,
        w_accel=sc.refine_w_accel,
    )
    if sc.refine_backend == "qp":
        return QPSmoother(config.vehicle, weights)
    return NLPRefiner(
        config.vehicle,
        RefinerConfig(
            weights=weights, solver=sc.refine_nlp_solver, time_budget_s=sc.refine_budget_s
        ),
    )


def _make_generator(config: PlannerConfig) -> Any:
    """The learned fast pathway's generator from ``config.learned`` (None without a
    checkpoint). ``learning`` and torch are imported only here (docs/learning.md).

    Raises:
        learning.train.CheckpointError: (a ValueError) the checkpoint cannot be loaded, or
            its model was trained for another horizon or step than ``config.fast``'s.
        ImportError: torch is not installed.
    """
    if not config.learned.checkpoint:
        return None
    from learning.generator import LearnedGenerator

    gen = LearnedGenerator.from_checkpoint(config.learned.checkpoint)
    _torch_threads(config)
    mc = gen.model.model_cfg
    _check_horizon(config.learned.checkpoint, mc.horizon, mc.dt, config)
    return gen


def _make_reward_head(config: PlannerConfig) -> Any:
    """The learned reward head from ``config.learned.reward_checkpoint`` (None without one;
    ``learning`` and torch imported only here).

    Raises:
        learning.train.CheckpointError: the checkpoint cannot be loaded, or its head was
            trained for another horizon or step than ``config.fast``'s.
    """
    path = config.learned.reward_checkpoint
    if not path:
        return None
    from learning.reward_head import LearnedReward

    head = LearnedReward.from_checkpoint(path)
    _torch_threads(config)
    hc = head.model.cfg
    _check_horizon(path, hc.horizon, hc.dt, config)
    return head


def _check_horizon(path: str, horizon: int, dt: float, config: PlannerConfig) -> None:
    """``learning.train.CheckpointError`` unless a model trained for ``horizon`` steps of
    ``dt`` [s] fits the planner's ``fast.horizon_s`` / ``fast.dt``."""
    from learning.train import CheckpointError

    t_n = config.fast.steps
    if horizon != t_n or not math.isclose(dt, config.fast.dt, rel_tol=1e-9):
        raise CheckpointError(
            f"{path}: trained for {horizon} steps of {dt} s, the planner plans {t_n} steps of "
            f"{config.fast.dt} s (fast.horizon_s / fast.dt)"
        )


def _torch_threads(config: PlannerConfig) -> None:
    """``config.learned.torch_threads`` applied (0: torch's setting left)."""
    if config.learned.torch_threads:
        import torch

        torch.set_num_threads(config.learned.torch_threads)


def _make_slow_runner(config: PlannerConfig) -> Any:
    """The slow pathway's runner from ``config.slow`` (imported on demand)."""
    from hybrid_planner.slow.backends import make_backend
    from hybrid_planner.slow.runner import AsyncSlowRunner, ReplayCache

    sc = config.slow
    cache = ReplayCache(sc.cache_path, sc.cache_mode) if sc.cache_mode != "off" else None  # type: ignore[arg-type]
    options = dict(sc.options)
    if sc.backend == "openai":  # its retries end with the runner's timeout (the slot frees)
        options.setdefault("total_timeout_s", sc.timeout_s)
    backend = None if sc.cache_mode == "replay" else make_backend(sc.backend, **options)
    return AsyncSlowRunner(
        backend,
        ttl_s=sc.ttl_s,
        max_scene_change=sc.max_scene_change,
        timeout_s=sc.timeout_s,
        cache=cache,
        synchronous=sc.mode == "sync",
    )


def _timed(timings: dict[str, float], name: str, fn: Callable[..., R], *args: Any) -> R:
    """Call ``fn(*args)`` and add its wall time [s] to ``timings[name]``."""
    t0 = time.perf_counter()
    out = fn(*args)
    timings[name] = timings.get(name, 0.0) + time.perf_counter() - t0
    return out


__all__ = ["HybridPlanner", "PlannerMemory", "Ranking"]
