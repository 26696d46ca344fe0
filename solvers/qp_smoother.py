"""Batched LTV-QP smoothing of K candidate trajectories with OSQP (SQP over the KS model).

Per candidate, each SQP iteration linearises the KS model (:mod:`solvers.dynamics`, exact RK4
Jacobians) around the current nominal (s_bar, u_bar) = (rollout of u_bar, u_bar) and solves

    min  sum_i  w_xy |p_i - p_ref|^2 + w_yaw (psi_i - psi_ref)^2 + w_v (v_i - v_ref)^2
              + w_steer (delta_i - delta_ref)^2 + w_accel (a_i - a_ref)^2 + w_rate r_i^2
              + w_jerk ((a_i+1 - a_i)/dt)^2 + w_steer_acc ((r_i+1 - r_i)/dt)^2
              + w_slack_l2 |slack|^2 + w_slack_l1 sum(slack)
    s.t. s_0 = x0 (with steer0),  s_i+1 = A_i s_i + B_i u_i + c_i,
         hard: accel (incl. the engine limit at v_bar), steering rate (0 on the last step),
               steering angle, speed (bounds, terminal), jerk, lateral
               acceleration and the friction diamond |a| + |v psi'| <= a_max (linearised),
               stop line and terminal position (linearised);
         soft: speed limit (one slack per step: the ego may start above it), corridor
               (lateral offset of the centre, one slack per step) and keep-out (ego as
               three covering discs vs agent boxes, half-planes through the nearest box point,
               ``keepout_slots`` rows per step, one slack per step), slack >= 0.

Variables: KS states s_0..s_T (rear axle, 5 each), inputs u_0..u_T-1 (accel, steering rate),
then the slacks. The sparsity pattern depends only on the *structure* (T, dt, which
constraints are present, the back end), so one OSQP object per candidate slot is set up once
per structure and cached; each solve only calls ``update(q, l, u, Px, Ax)`` and
``warm_start``. The smoother equilibrates the QPs itself (:func:`ruiz_scaling`, once per call
for all its candidates) and keeps OSQP's scaling off, since osqp 0.6 recomputes its scaling on
every matrix update. After each QP the inputs are rolled out through the nonlinear model (clipped
as CommonRoad's checker does), so the returned states are exactly the KS rollout of the
returned controls; the *dynamics residual* is the largest gap between the linearised model's
prediction for those inputs and that rollout. A candidate is SOLVED only if its last QP was,
its residual is at most ``residual_tol`` and its returned trajectory meets every hard
constraint of the set within ``repair_tol`` (:func:`solved_excess`); OSQP meets the rows only
to its tolerance, which is relative to the largest row.

Candidates that pass an active stop line are tracked only up to it (:func:`hold_at_stop_line`),
and a first linearisation point that passes it is replaced by braking to it: the hard stop-line
row keeps every solution behind the line, and the linearisation about a nominal that drives on
is far from all of them.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import wait as futures_wait
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from solvers._osqp_compat import (
    new_solver,
    osqp_iterate,
    osqp_settings,
    osqp_status,
    osqp_update,
)
from solvers.constraints import (
    ConstraintSet,
    Corridor,
    JerkBounds,
    KeepOut,
    LateralAccelBound,
    SpeedLimit,
    StopLine,
    check_trajectories,
)
from solvers.dynamics import (
    V_FLOOR_TOL,
    KSIdx,
    VehicleParams,
    centre_state_to_ks,
    ks_linearise,
    ks_rollout_fast,
    ks_rollout_linearised,
    ks_to_centre_state,
    lateral_accel,
    steer_rates,
)
from solvers.geometry import (
    kernel_array,
    project_flat,
    project_to_polyline,
    wrap_angle,
)
from solvers.status import SolveStatus

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

NX = 5
NU = 2
_INF = np.inf
_FREE_BOUND = 1e20  # a bound OSQP treats as finite (its "loose" rows are beyond 1e26)
# SolveStatus values as plain ints for the status arrays: numpy compares an array or a scalar
# of one with an IntEnum member ~50x slower than with an int (~5 us each)
_SOLVED, _INACCURATE, _INFEASIBLE, _MAX_ITER, _NON_FINITE = (int(s) for s in SolveStatus)
_now = time.perf_counter  # the clock of the time budget (a module attribute, for tests)
# one QP's (status, primal, dual, OSQP iterations)
_QPResult = tuple[SolveStatus, FloatArray | None, FloatArray | None, int]
# one QP to solve: (slot, q, l, u, A's values, primal and dual warm starts)
_QPJob = tuple[int, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
_START_WINDOW = 1e-3  # [m/s^2] a_0's window when the start's lateral acceleration leaves none
# structural non-zeros (row, col) of the KS step Jacobians A (5x5) and B (5x2)
_A_PATTERN = (
    np.array([0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 3, 4]),
    np.array([0, 2, 3, 4, 1, 2, 3, 4, 2, 3, 4, 3, 4]),
)
_B_PATTERN = (np.array([0, 0, 1, 1, 2, 2, 3, 4]), np.array([0, 1, 0, 1, 0, 1, 0, 1]))


@dataclass(frozen=True, slots=True)
class SmootherConfig:
    """Weights and solver settings of the QP smoother (defaults tuned for T=30, dt=0.1 s)."""

    w_xy: float = 1.0  # [1/m^2] position tracking (rear axle of the reference)
    w_yaw: float = 2.0  # [1/rad^2] heading tracking
    w_v: float = 0.5  # [s^2/m^2] speed tracking
    w_steer: float = 0.5  # [1/rad^2] steering-angle tracking
    w_accel: float = 0.05  # [s^4/m^2] acceleration tracking
    w_rate: float = 1.0  # [s^2/rad^2] steering rate
    w_jerk: float = 0.02  # [s^6/m^2] jerk
    w_steer_acc: float = 0.05  # [s^4/rad^2] steering acceleration
    terminal_factor: float = 2.0  # [-] multiplies the state weights at the last step
    w_slack_l2: float = 1.0e3  # [1/m^2] quadratic slack penalty
    w_slack_l1: float = 1.0e3  # [1/m] linear (exact-penalty) slack weight
    keepout_slots: int = 3  # [-] keep-out rows per step (nearest disc/agent pairs)
    keepout_activation: float = 6.0  # [m] only pairs closer than this (plus radius) get rows
    keepout_max_push: float = 1.0  # [m] largest distance gain demanded per SQP iteration
    n_sqp_iter: int = 2  # [-] SQP iterations (1-3)
    n_sqp_iter_warm: int = 2  # [-] SQP iterations when warm_controls are given (1 is faster
    # but leaves ~1e-3 residuals when the warm start is far from the new initial state)
    converged_tol: float = 1e-6  # [-] stop iterating a candidate below this dynamics residual
    residual_tol: float = 1e-3  # [-] above this final residual the status is INACCURATE
    repair_iter: int = 1  # [-] more SQP iterations for a solved candidate whose final residual
    # is above residual_tol and whose rollout breaks one of the vehicle's own bounds (speed,
    # accel with the engine limit, steering angle and rate, friction circle) by more than
    # repair_tol: the linearised friction rows of a candidate pushed far from its reference can
    # leave its rollout beyond them; the next QP is linearised at that rollout (exact rows).
    # Also for a candidate that passes an active stop line (it starts from braking to the
    # line, far from its solution: hold_at_stop_line)
    repair_tol: float = 1e-4  # [m/s, m/s^2, rad, rad/s] bound violation that triggers a repair;
    # also the tolerance of SOLVED: a result beyond a hard constraint of the set by more
    # (ConstraintSet.hard_excess, in the rows' units) is INACCURATE
    trust_v: float = np.inf  # [m/s] per-iteration trust region on the speed (off: it would
    # make stop lines / terminal speeds infeasible in the first iteration)
    trust_steer: float = 0.15  # [rad] per-iteration trust region on the steering angle
    eps_abs: float = 1e-4  # OSQP absolute tolerance (checked on the equilibrated QP, whose
    # rows are never scaled down, so a hard row's violation stays within it in its own units)
    eps_rel: float = 1e-4  # OSQP relative tolerance (relative to the largest row value and
    # linear cost: absolute positions and the slacks' L1 weight here, so eps bounds no state
    # error; the defaults end ~1 mm from the NLP optimum: docs/solvers.md, "Accuracy")
    eps_first: float | None = None  # OSQP eps_abs/eps_rel of the first SQP iteration when
    # another one follows (its QP only gives the next linearisation point; the tight one then
    # always follows); None: eps_* throughout. 1e-3 saves 6-16 % of the OSQP iterations of
    # the bench's K=18/T=30 calls (11-31 % at K=60/T=50) but turns up to 9 of the 60 K=60
    # candidates INACCURATE and moves SOLVED ones by up to 6 cm (round 25), so it is off
    check_termination: int = 10  # OSQP: check convergence every this many iterations
    max_iter: int = 200  # OSQP iterations per QP (real-time cap; beyond it: MAX_ITER status)
    rho: float = 0.1  # OSQP initial step size
    scaling_iter: int = 4  # [-] equilibration passes (Ruiz, as OSQP's ``scaling`` setting) of
    # each candidate's QP, computed by the smoother for all candidates of a call at once and
    # kept over the call's SQP iterations; OSQP's own scaling is off because osqp 0.6 recomputes
    # it on every matrix update (0.17 of its 0.21 ms per update of the bench's T=30 QP)
    polish: bool = False  # OSQP solution polishing
    time_limit: float = 0.0  # [s] OSQP time limit per QP (0 = none)
    accel_margin: float = 0.05  # [m/s^2] friction diamond and lateral-acceleration rows
    # tightened by this (by at most the nominal's lateral acceleration, so not on a straight):
    # they are linearised in (v, delta), and at 30 m/s a step of 0.5 m/s and 0.01 rad leaves
    # the rollout ~0.03 m/s^2 beyond a row that the QP met
    hard_margin: float = 0.01  # [m] stop line tightened by this (covers solver tolerance), but
    # never to behind the start: an ego within it of the line may creep up to the line
    reuse_duals: bool = True  # a slot's first QP of a call starts from the duals of the
    # slot's last solve (the previous call's candidate in that slot) when that one converged,
    # rescaled to this call's equilibration
    skip_feasible: bool = True  # a reference that is already a KS rollout meeting every QP
    # constraint with ``skip_margin`` is returned unchanged (no QP; status SOLVED, iterations 0,
    # ``SmoothResult.unchanged``): it is not smoothed further for comfort
    skip_ref_tol: float = 1e-4  # [m, rad, m/s, m/s^2] rollout of the reference vs the reference
    skip_margin: float = 1e-3  # [row units] every inequality row of the QP met by this much
    # (a candidate standing still meets the rows linear in the variables themselves, e.g.
    # v >= 0, only to 1e-9)
    backend: str = "osqp"  # "osqp" or "qpsolvers:<name>" (e.g. "qpsolvers:proxqp")
    threads: int = 1  # [-] threads for the QPs of one SQP iteration (OSQP releases the GIL
    # while it iterates, and every candidate slot has its own solver, so the results are the
    # same for any count, bit for bit, unless a time budget cuts the call; the matrix updates
    # and the Python between the solves stay on one thread). 1: a plain loop, no pool. More
    # than the free cores only adds switching; osqp back end only
    osqp_extra: tuple[tuple[str, Any], ...] = field(default=())  # more OSQP settings

    def __post_init__(self) -> None:
        for name in (
            "w_xy",
            "w_yaw",
            "w_v",
            "w_steer",
            "w_accel",
            "w_rate",
            "w_jerk",
            "w_steer_acc",
            "terminal_factor",
            "w_slack_l2",
            "w_slack_l1",
        ):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"SmootherConfig.{name} must be >= 0")
        if not self.w_slack_l2 > 0.0:
            raise ValueError("SmootherConfig.w_slack_l2 must be > 0 (keeps the QP strictly convex)")
        # (NaN and 2.5 passed the range checks below and failed later, inside range() or OSQP)
        for name in (
            "n_sqp_iter",
            "n_sqp_iter_warm",
            "repair_iter",
            "keepout_slots",
            "max_iter",
            "check_termination",
            "scaling_iter",
            "threads",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"SmootherConfig.{name} must be an integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if not 1 <= self.n_sqp_iter <= 10:
            raise ValueError("SmootherConfig.n_sqp_iter must be in 1..10")
        if not 1 <= self.n_sqp_iter_warm <= 10:
            raise ValueError("SmootherConfig.n_sqp_iter_warm must be in 1..10")
        if not (0 <= self.repair_iter <= 10 and self.repair_tol >= 0.0):
            raise ValueError("SmootherConfig.repair_iter must be in 0..10, repair_tol >= 0")
        if self.keepout_slots < 1:
            raise ValueError("SmootherConfig.keepout_slots must be >= 1")
        if not (self.eps_abs > 0.0 and self.eps_rel >= 0.0 and self.max_iter > 0):
            raise ValueError("SmootherConfig: bad OSQP tolerances / max_iter")
        if self.eps_first is not None and not self.eps_first > 0.0:
            raise ValueError("SmootherConfig.eps_first must be > 0 or None")
        if not (self.rho > 0.0 and self.check_termination >= 0 and self.time_limit >= 0.0):
            raise ValueError(
                "SmootherConfig: need rho > 0, check_termination >= 0, time_limit >= 0"
            )
        if not (self.converged_tol >= 0.0 and self.residual_tol >= 0.0):
            raise ValueError("SmootherConfig.converged_tol / residual_tol must be >= 0")
        if not (self.trust_v > 0.0 and self.trust_steer > 0.0):
            raise ValueError("SmootherConfig.trust_v / trust_steer must be > 0 (inf: none)")
        if not (self.keepout_activation >= 0.0 and self.keepout_max_push > 0.0):
            raise ValueError("SmootherConfig: need keepout_activation >= 0, keepout_max_push > 0")
        if not (self.skip_ref_tol >= 0.0 and self.skip_margin >= 0.0):
            raise ValueError("SmootherConfig.skip_ref_tol / skip_margin must be >= 0")
        if not (self.accel_margin >= 0.0 and self.hard_margin >= 0.0):
            raise ValueError("SmootherConfig.accel_margin / hard_margin must be >= 0")
        if not 0 <= self.scaling_iter <= 50:
            raise ValueError("SmootherConfig.scaling_iter must be in 0..50")
        if any(k == "scaling" for k, _ in self.osqp_extra):
            raise ValueError(
                "SmootherConfig.osqp_extra may not set 'scaling': the smoother equilibrates the "
                "QPs itself (SmootherConfig.scaling_iter) and keeps OSQP's scaling off"
            )
        if not 1 <= self.threads <= 256:
            raise ValueError(f"SmootherConfig.threads must be in 1..256, got {self.threads}")
        if self.threads > 1 and self.backend != "osqp":
            raise ValueError(
                "SmootherConfig.threads > 1 needs backend='osqp' (the qpsolvers back ends are "
                "cross-checks and are not known to release the GIL)"
            )
        if not (self.backend == "osqp" or self.backend.startswith("qpsolvers:")):
            raise ValueError(
                f"SmootherConfig.backend must be 'osqp' or 'qpsolvers:<name>', got {self.backend!r}"
            )


@dataclass(frozen=True, slots=True)
class SmoothResult:
    """Smoothed candidates.

    Attributes:
        states: ``(K, T+1, 4)`` centre states x, y [m], yaw [rad, wrapped], v [m/s]: the KS
            rollout of ``controls`` from x0/steer0.
        controls: ``(K, T, 2)`` accel [m/s^2] (as applied after clipping), steering angle [rad]
            at each state.
        status: ``(K,)`` int, :class:`SolveStatus` values.
        dynamics_residual: ``(K,)`` max |linearised prediction - nonlinear rollout| over the KS
            state components of the last QP (m, rad, m/s mixed).
        iterations: ``(K,)`` SQP iterations done.
        solve_time_s: [s] wall time of the whole call.
        qp_iterations: ``(K,)`` solver iterations summed over the SQP iterations.
        unchanged: ``(K,)`` bool: the reference was already a KS rollout meeting every
            constraint of the QP with ``SmootherConfig.skip_margin`` (``skip_feasible``), so it
            was returned as it is (its rollout, status SOLVED, 0 iterations, residual 0)
            without solving a QP.
        clipped: ``(K,)`` bool: the rollout of the last QP's (or the NLP's) inputs broke the
            friction circle or a speed bound (an unconverged solve), so the trajectory is the
            rollout of those inputs clipped to every vehicle bound step by step
            (:func:`clip_to_vehicle_bounds`); never SOLVED, and its residual includes the
            change.
        duplicate_of: ``(K,)`` int: -1, or the first candidate with the same reference (and
            warm start), whose result this one is (only the first of identical candidates is
            solved: its ``iterations`` and ``qp_iterations`` say what was spent, those of the
            copies are 0).
        over_budget: ``(K,)`` bool: the call's ``time_budget_s`` ran out before this
            candidate's next QP. With ``iterations == 0`` it got none (status MAX_ITER, the
            trajectory the rollout of its first linearisation point, i.e. of its reference
            controls or warm start); otherwise it is the result of the QPs it got (its status
            and residual say how good that is).
    """

    states: FloatArray
    controls: FloatArray
    status: IntArray
    dynamics_residual: FloatArray
    iterations: IntArray
    solve_time_s: float
    qp_iterations: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    unchanged: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    clipped: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    duplicate_of: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    over_budget: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))


def first_copies(arrays: list[FloatArray], usable: NDArray[np.bool_]) -> IntArray:
    """``(K,)``: for each candidate ``k`` with ``usable[k]``, the first usable candidate whose
    rows ``a[k]`` of every array in ``arrays`` (each ``(K, ...)``) equal its own
    (``np.array_equal``) and that is no copy itself, if that is an earlier one; else -1
    (compiled: :func:`_first_copies_kernel`, on the arrays' rows side by side)."""
    k_n = usable.shape[0]
    if np.count_nonzero(usable) < 2:
        return np.full(k_n, -1, dtype=np.int64)
    rows = np.concatenate([np.asarray(a, dtype=np.float64).reshape(k_n, -1) for a in arrays], 1)
    return _first_copies_kernel(rows, np.ascontiguousarray(usable, dtype=np.bool_))


@numba.njit(cache=True)
def _first_copies_kernel(rows: FloatArray, usable: NDArray[np.bool_]) -> IntArray:
    """:func:`first_copies` on the rows ``(K, N)`` (element by element ``==``, so NaN equals
    nothing and -0.0 equals 0.0, as ``np.array_equal``; the first difference ends a pair)."""
    k_n, n = rows.shape
    out = np.full(k_n, -1, dtype=np.int64)
    for k in range(k_n):
        if not usable[k]:
            continue
        for j in range(k):
            if not usable[j] or out[j] >= 0:
                continue
            same = True
            for i in range(n):
                if rows[j, i] != rows[k, i]:
                    same = False
                    break
            if same:
                out[k] = j
                break
    return out


def shift_controls(controls: FloatArray) -> FloatArray:
    """Previous-cycle controls ``(K, T, 2)`` shifted by one step (last step repeated), for
    ``QPSmoother.smooth(..., warm_controls=...)``."""
    c = np.asarray(controls, dtype=np.float64)
    return np.concatenate((c[:, 1:], c[:, -1:]), axis=1)


def hold_at_stop_line(
    states: FloatArray, stop_line: StopLine
) -> tuple[FloatArray, NDArray[np.bool_]]:
    """Candidates ``(K, T+1, 4)`` (centre x, y, yaw, v) that pass an active stop line, held
    at it: from their first state past ``s_stop`` on, the point where they cross it (linear
    between the states either side; yaw likewise, along the shorter way) with speed 0.

    The smoother tracks these instead of the candidates themselves: the hard stop-line row
    keeps every solution behind the line anyway, and tracking targets beyond it only pull
    against that row (on the SinD dev scenarios with a red light, ADMM then needed
    1000-2000 iterations per QP). Returns the held states (a copy; the input is not changed)
    and ``(K,)`` bool: which candidates pass the line (a candidate whose start is already
    past it is not changed: no QP can meet the line then).
    """
    held = states.copy()
    if not stop_line.active:
        return held, np.zeros(states.shape[0], dtype=bool)
    s = project_to_polyline(stop_line.ref_xy, states[..., :2], stop_line.frame).s
    past = s > stop_line.s_stop
    first = np.argmax(past, axis=1)  # (K,) first state past the line
    crossing = past.any(axis=1) & (first > 0)
    if not crossing.any():
        return held, crossing
    k = np.flatnonzero(crossing)
    i = first[k]
    before, after = states[k, i - 1], states[k, i]
    f = (stop_line.s_stop - s[k, i - 1]) / (s[k, i] - s[k, i - 1])  # in [0, 1)
    at = np.empty_like(before)
    at[:, :2] = before[:, :2] + f[:, None] * (after[:, :2] - before[:, :2])
    at[:, 2] = before[:, 2] + f * wrap_angle(after[:, 2] - before[:, 2])
    at[:, 3] = 0.0
    hold = np.arange(states.shape[1])[None, :] >= i[:, None]  # (n, T+1)
    sub = held[k]
    sub[hold] = np.broadcast_to(at[:, None, :], sub.shape)[hold]
    held[k] = sub
    return held, crossing


def passes_stop_line(sl: StopLine, centre_xy: FloatArray) -> NDArray[np.bool_]:
    """``(K,)`` bool: the centre positions ``centre_xy (K, T+1, 2)`` [m] of a trajectory go
    past the stop line ``sl`` (its arc length beyond ``s_stop``; all False when inactive).
    Both solvers replace a first nominal that does by braking to the line."""
    if not sl.active:
        return np.zeros(centre_xy.shape[0], dtype=bool)
    s_cen = project_to_polyline(sl.ref_xy, centre_xy, sl.frame).s
    return np.asarray(np.any(s_cen > sl.s_stop, axis=1))


def stop_limit(sl: StopLine, x0: FloatArray, hard_margin: float) -> tuple[float, float]:
    """The stop-line row's limit on the centre's arc length [m] for a start at centre state
    ``x0 (4,)``, and the start's arc length [m]: the line less ``hard_margin`` (solver
    tolerance), but never behind the start (see the stop-line rows)."""
    s0 = float(project_to_polyline(sl.ref_xy, x0[None, :2], sl.frame).s[0])
    return max(sl.s_stop - hard_margin, min(s0 + hard_margin, sl.s_stop)), s0


def braking_to_line(
    cs: ConstraintSet, x0: FloatArray, params: VehicleParams, hard_margin: float
) -> float | None:
    """[m/s^2] the constant acceleration that stops the start's speed (centre state ``x0
    (4,)``) at the limit of the stop-line rows of ``cs`` (:func:`stop_limit`); None where that
    takes more braking than the acceleration bounds allow (the vehicle's ``a_max``,
    ``cs.accel``). Both solvers start a nominal that passes the line from it."""
    assert cs.stop_line is not None
    s_lim, s0 = stop_limit(cs.stop_line, x0, hard_margin)
    v0 = max(float(x0[3]), 0.0)
    gap = s_lim - s0
    brake = params.a_max
    if cs.accel is not None:
        brake = min(brake, -cs.accel.a_min)
    if v0 == 0.0:
        return 0.0
    if not gap > 0.0 or 0.5 * v0 * v0 / gap > brake:
        return None
    return -0.5 * v0 * v0 / gap


# --------------------------------------------------------------------------- problem layout


@dataclass(frozen=True, slots=True)
class _Layout:
    t: int
    has_jerk: bool
    has_lat: bool
    has_fric: bool
    has_corr: bool
    has_stop: bool
    has_keep: bool
    has_term_xy: bool
    has_vlim: bool
    slots: int
    has_a0: bool = False  # accel0 given: w_jerk ((a_0 - accel0)/dt)^2 in P

    @property
    def ns(self) -> int:
        return NX * (self.t + 1)

    @property
    def n_corr(self) -> int:
        return self.t if self.has_corr else 0

    @property
    def n_keep(self) -> int:
        return self.t if self.has_keep else 0

    @property
    def n_vlim(self) -> int:
        return self.t if self.has_vlim else 0

    @property
    def n(self) -> int:
        return self.ns + NU * self.t + self.n_corr + self.n_keep + self.n_vlim

    def s(self, i: Any, j: Any) -> Any:
        return NX * np.asarray(i) + np.asarray(j)

    def u(self, i: Any, j: Any) -> Any:
        return self.ns + NU * np.asarray(i) + np.asarray(j)

    def sc(self, i: Any) -> Any:  # corridor slack of state i (1..T)
        return self.ns + NU * self.t + np.asarray(i) - 1

    def sk(self, i: Any) -> Any:  # keep-out slack of state i (1..T)
        return self.ns + NU * self.t + self.n_corr + np.asarray(i) - 1

    def sv(self, i: Any) -> Any:  # speed-limit slack of state i (1..T)
        return self.ns + NU * self.t + self.n_corr + self.n_keep + np.asarray(i) - 1


@numba.njit(cache=True)
def _scatter_columns(out: FloatArray, dest: IntArray, vals: FloatArray) -> None:
    """``out[:, dest] = vals`` for ``vals (K, len(dest))`` (compiled: numba; a plain copy, so the
    same values as numpy's fancy assignment, in half its time at the assemblies' sizes)."""
    for k in range(out.shape[0]):
        for i in range(dest.size):
            out[k, dest[i]] = vals[k, i]


class _Blocks:
    """Accumulates constraint rows.

    Pattern mode (``struct=None``): COO pattern + per-candidate values and bounds, and which
    blocks have constant values (``vals`` given as a scalar or 1-D array). Value mode (the
    cached ``struct`` of the pattern): the values are written straight into ``ax`` (K, nnz) in
    the solver's CSC order, starting from the structure's template (so constant blocks cost
    nothing), and the bounds into ``lo``/``hi`` (K, m).
    """

    def __init__(self, k: int, struct: _Structure | None = None) -> None:
        self.k = k
        self.m = 0
        self.struct = struct
        self.n_blocks = 0
        self.rows: list[IntArray] = []
        self.cols: list[IntArray] = []
        self.vals: list[FloatArray] = []
        self.lo: list[FloatArray] = []
        self.hi: list[FloatArray] = []
        self.const: list[bool] = []
        if struct is not None:
            self.ax = np.empty((k, struct.template.size))
            self.ax[:] = struct.template
            self.lo_out = np.empty((k, struct.m))
            self.hi_out = np.empty((k, struct.m))

    def add(self, rows: Any, cols: Any, vals: Any, lo: Any, hi: Any, n_rows: int) -> None:
        """``rows``/``cols`` (nnz,) local row / column indices; ``vals`` (K, nnz), or a scalar
        / (nnz,) for values that never change; ``lo``/``hi`` (K, n_rows) or broadcastable."""
        st = self.struct
        if st is not None:
            b = self.n_blocks
            if not st.block_const[b]:
                _scatter_columns(self.ax, st.block_dest[b], np.ascontiguousarray(vals))
            self.lo_out[:, self.m : self.m + n_rows] = lo
            self.hi_out[:, self.m : self.m + n_rows] = hi
            self.m += n_rows
            self.n_blocks += 1
            return
        r = np.asarray(rows, dtype=np.int64).ravel()
        self.rows.append(r + self.m)
        self.cols.append(np.asarray(cols, dtype=np.int64).ravel())
        self.vals.append(np.broadcast_to(vals, (self.k, r.size)).reshape(self.k, r.size))
        self.lo.append(np.broadcast_to(lo, (self.k, n_rows)).reshape(self.k, n_rows))
        self.hi.append(np.broadcast_to(hi, (self.k, n_rows)).reshape(self.k, n_rows))
        self.const.append(np.ndim(vals) <= 1)
        self.m += n_rows
        self.n_blocks += 1

    def finish(self) -> tuple[IntArray, IntArray, FloatArray, FloatArray, FloatArray]:
        return (
            np.concatenate(self.rows),
            np.concatenate(self.cols),
            np.concatenate(self.vals, axis=1),
            np.concatenate(self.lo, axis=1),
            np.concatenate(self.hi, axis=1),
        )


@dataclass
class _Structure:
    """Cached per structure: the CSC pattern of A, P, and one solver per candidate slot."""

    layout: _Layout
    perm: IntArray  # COO value order -> CSC data order
    template: FloatArray  # (nnz,) CSC values of the constant blocks
    block_const: list[bool]  # per assembly block: values never change
    block_dest: list[IntArray]  # per assembly block: CSC positions of its values
    csc_cols: IntArray  # column of each CSC value
    a_indices: IntArray
    a_indptr: IntArray
    m: int
    p_triu: sp.csc_matrix
    p_full: sp.csc_matrix
    n_slack_rows: int  # the last rows: slack >= 0
    exact_rows: NDArray[np.bool_]  # (m,) rows with constant coefficients and no slack: linear
    # in the variables themselves (bounds on inputs, speed and steering angle; jerk), so met at
    # the nominal means met, without the shortcut's skip_margin
    a_csr_order: IntArray  # CSC value positions in row-major order (row norms by segments)
    a_csr_indptr: IntArray  # (m+1,) row starts in that order
    p_triu_rows: IntArray  # row of each ``p_triu`` value
    p_triu_cols: IntArray  # column of each ``p_triu`` value
    p_full_rows: IntArray  # row of each ``p_full`` value
    p_full_cols: IntArray  # column of each ``p_full`` value
    kkt_col_order: IntArray  # (P, A) values (p_full's, then A's) grouped by column
    kkt_indptr: IntArray  # (n+1,) column starts in that order
    solvers: list[Any] = field(default_factory=list)
    # per slot: the duals of its last solve, unscaled (the next call's first QP of the slot
    # starts from them, in that call's scaling: SmootherConfig.reuse_duals)
    last_duals: list[FloatArray | None] = field(default_factory=list)
    ruiz: _RuizIndex | None = None  # ruiz_scaling's index arrays, built on first use


_SCALE_MIN, _SCALE_MAX = 1e-4, 1e4  # OSQP's MIN_SCALING / MAX_SCALING


@dataclass(frozen=True, slots=True)
class _RuizIndex:
    """Index arrays of :func:`ruiz_scaling` for one structure, the KKT values kept in KKT
    column order (P's, then A's CSC values, grouped by column); a segment's end is the next
    one's start (the last one's, the end of its values)."""

    left: IntArray  # per KKT value: its factor's index into concat(c d (n,), e (m,))
    right: IntArray  # per KKT value: its column (into d)
    starts: IntArray  # (n,) column starts
    row_pos: IntArray  # A's values in row-major order, as positions in KKT order
    row_starts: IntArray  # (m,) row starts in that order
    p_pos: IntArray  # P's values (p_full order), as positions in KKT order
    p_starts: IntArray  # (n,) p_full column starts


def _ruiz_index(struct: _Structure) -> _RuizIndex:
    if struct.ruiz is None:
        n, n_p = struct.layout.n, struct.p_full_rows.size
        order = struct.kkt_col_order
        left = np.concatenate((struct.p_full_rows, n + struct.a_indices))[order]
        right = np.concatenate((struct.p_full_cols, struct.csc_cols))[order]
        inv = np.empty_like(order)
        inv[order] = np.arange(order.size)
        struct.ruiz = _RuizIndex(
            left, right, struct.kkt_indptr[:-1].copy(), inv[n_p + struct.a_csr_order],
            struct.a_csr_indptr[:-1].copy(), inv[:n_p],
            struct.p_full.indptr[:-1].astype(np.int64),
        )  # fmt: skip
    return struct.ruiz


def ruiz_scaling(
    struct: _Structure, a_abs: FloatArray, q_abs: FloatArray, n_iter: int
) -> tuple[FloatArray, FloatArray, float]:
    """Equilibration of a QP of one structure, as OSQP's own ``scale_data`` computes it.

    Each pass scales the columns of the KKT matrix ``[[P, A^T], [A, 0]]`` by one over the
    square root of their infinity norms (modified Ruiz), then the cost by one over
    ``max(mean column norm of P, |q|_inf)``. The scaled QP is ``P' = c D P D``, ``q' = c D q``,
    ``A' = E A D``, ``l' = E l``, ``u' = E u``; its solution maps back as ``x = D x'``,
    ``y = E y' / c``. The smoother passes the largest magnitudes over a call's candidates, so
    one scaling serves them all.

    Args:
        struct: the structure (patterns of A and P; P's values are the structure's).
        a_abs: ``(nnz,)`` magnitudes of A's values in CSC order.
        q_abs: ``(n,)`` magnitudes of the linear cost.
        n_iter: passes (OSQP's ``scaling`` setting; 0: no scaling).

    Returns:
        ``d`` ``(n,)``, ``e`` ``(m,)``, ``c``, all positive.
    """
    ix = _ruiz_index(struct)
    # the KKT magnitudes in KKT column order
    kkt_abs = np.concatenate((np.abs(struct.p_full.data), a_abs))[struct.kkt_col_order]
    return _ruiz_kernel(
        kkt_abs, ix.left, ix.right, ix.starts, ix.row_pos, ix.row_starts, ix.p_pos,
        ix.p_starts, struct.p_full_rows, struct.p_full_cols, np.ascontiguousarray(q_abs),
        struct.m, n_iter,
    )  # fmt: skip


@numba.njit(cache=True, inline="always")
def _seg_max(buf: FloatArray, starts: IntArray, s: int) -> float:
    """Largest of the non-negative ``buf[starts[s]:starts[s+1]]`` (the last segment to the
    end), 0 for an empty one; NaN if one is NaN (as ``np.maximum.reduceat``)."""
    end = starts[s + 1] if s + 1 < starts.size else buf.size
    out = 0.0
    for i in range(starts[s], end):
        v = buf[i]
        if v > out or v != v:
            out = v
            if v != v:
                break
    return out


@numba.njit(cache=True, inline="always")
def _limit_one(v: float) -> float:
    """OSQP's ``limit_scaling`` of one value: a norm below 1e-4 counts as 1 (nothing to
    equilibrate), one above 1e4 is capped; NaN stays NaN."""
    return 1.0 if v < _SCALE_MIN else (v if v != v else min(v, _SCALE_MAX))


@numba.njit(cache=True, inline="always")
def _block_sum(a: FloatArray, lo: int, n: int) -> float:
    """numpy's pairwise summation of a block of ``n <= 128`` values (eight accumulators)."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r = a[lo : lo + 8].copy()
    i = 8
    while i < n - (n % 8):
        for j in range(8):
            r[j] += a[lo + i + j]
        i += 8
    res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True)
def _pairwise_sum(a: FloatArray) -> float:
    """``a.sum()`` as numpy sums (pairwise: halves rounded to multiples of 8 down to blocks of
    at most 128, :func:`_block_sum`), so the same bits. Its recursion is walked with explicit
    stacks (numba's cached code of a recursive function crashes when loaded)."""
    frames = np.empty((64, 3), dtype=np.int64)  # (start, length, halves summed yet)
    vals = np.empty(64)
    n_f, n_v = 1, 0
    frames[0, 0], frames[0, 1], frames[0, 2] = 0, a.size, 0
    while n_f:
        n_f -= 1
        lo, n, done = frames[n_f, 0], frames[n_f, 1], frames[n_f, 2]
        if n <= 128:
            vals[n_v] = _block_sum(a, lo, n)
            n_v += 1
        elif done:
            n_v -= 1
            vals[n_v - 1] += vals[n_v]
        else:
            n2 = n // 2
            n2 -= n2 % 8
            frames[n_f, 2] = 1  # (this frame again, after both halves)
            frames[n_f + 1, 0], frames[n_f + 1, 1], frames[n_f + 1, 2] = lo + n2, n - n2, 0
            frames[n_f + 2, 0], frames[n_f + 2, 1], frames[n_f + 2, 2] = lo, n2, 0
            n_f += 3
    return vals[0]


@numba.njit(cache=True)
def _rows_met_kernel(
    vals: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    s_bar: FloatArray,
    u_bar: FloatArray,
    csc_cols: IntArray,
    row_order: IntArray,
    row_indptr: IntArray,
    exact_rows: NDArray[np.bool_],
    n_chk: int,
    margin: float,
) -> NDArray[np.bool_]:
    """:meth:`QPSmoother._rows_met` (compiled: numba): per candidate, ``A z`` of the nominal
    ``z = (s_bar, u_bar, 0)`` row by row (the CSC values ``vals (K, nnz)`` of each row in
    ``row_order``, summed in that order from 0, as scipy's CSR product did, so the same
    bits), checked against ``lo``/``hi (K, m)`` on the first ``n_chk`` rows."""
    k_n = vals.shape[0]
    n_s = s_bar.shape[1] * s_bar.shape[2]
    n_u = u_bar.shape[1] * u_bar.shape[2]
    s_flat = s_bar.reshape(k_n, n_s)
    u_flat = u_bar.reshape(k_n, n_u)
    met = np.ones(k_n, dtype=np.bool_)
    for k in range(k_n):
        still = True
        for t in range(1, s_bar.shape[1]):
            if not abs(s_bar[k, t, 3]) <= 1e-9:  # (speed: KSIdx.V; NaN: not still)
                still = False
                break
        for r in range(n_chk):
            az = 0.0
            for i in range(row_indptr[r], row_indptr[r + 1]):
                pos = row_order[i]
                col = csc_cols[pos]
                if col < n_s:
                    zc = s_flat[k, col]
                elif col < n_s + n_u:
                    zc = u_flat[k, col - n_s]
                else:
                    zc = 0.0
                az += vals[k, pos] * zc
            lo_r, hi_r = lo[k, r], hi[k, r]
            if lo_r == hi_r:
                ok = abs(az - lo_r) <= 1e-9 * (1.0 + abs(lo_r))
            else:
                mg = -1e-9 if still and exact_rows[r] else margin
                ok = (az >= lo_r + mg) and (az <= hi_r - mg)
            if not ok:
                met[k] = False
                break
    return met


@numba.njit(cache=True)
def _ruiz_kernel(
    kkt_abs: FloatArray,
    left: IntArray,
    right: IntArray,
    starts: IntArray,
    row_pos: IntArray,
    row_starts: IntArray,
    p_pos: IntArray,
    p_starts: IntArray,
    p_rows: IntArray,
    p_cols: IntArray,
    q_abs: FloatArray,
    m: int,
    n_iter: int,
) -> tuple[FloatArray, FloatArray, float]:
    """The passes of :func:`ruiz_scaling` (compiled: numba; its index arrays are
    :class:`_RuizIndex`'s): per pass the columns of ``|[[c D P D, (E A D)^T], [E A D, 0]]|``
    (KKT values ``kkt_abs`` in column order) scaled by one over the square roots of their
    largest values, the rows of A by theirs, then the cost by one over ``max(mean column
    maximum of c D P D, c |D q|_inf)``. Term by term the arithmetic of the numpy formulation
    it replaced (the mean by numpy's pairwise sum): the same scaling, bit for bit."""
    n = starts.size
    d = np.ones(n)
    e = np.ones(m)
    c = 1.0
    kkt = np.empty(kkt_abs.size)
    rows = np.empty(row_pos.size)
    p_s = np.empty(p_pos.size)
    d_step = np.empty(n)
    col_max = np.empty(n)
    for _ in range(n_iter):
        for i in range(kkt.size):  # the scaled magnitudes |E A D| and |c D P D|
            li = left[i]
            f = c * d[li] if li < n else e[li - n]
            kkt[i] = kkt_abs[i] * (f * d[right[i]])
        for j in range(n):
            d_step[j] = 1.0 / math.sqrt(_limit_one(_seg_max(kkt, starts, j)))
        for i in range(rows.size):
            rows[i] = kkt[row_pos[i]]
        for r in range(m):
            e[r] /= math.sqrt(_limit_one(_seg_max(rows, row_starts, r)))
        for j in range(n):
            d[j] *= d_step[j]
        # cost normalisation on the re-scaled P and q
        for i in range(p_s.size):
            p_s[i] = kkt[p_pos[i]] * (d_step[p_rows[i]] * d_step[p_cols[i]])
        for j in range(n):
            col_max[j] = _seg_max(p_s, p_starts, j)
        cost = _pairwise_sum(col_max) / n
        q_max = -np.inf
        for j in range(n):
            v = d[j] * q_abs[j]
            if v > q_max or v != v:
                q_max = v
                if v != v:
                    break
        q_norm = _limit_one(c * q_max)
        c /= _limit_one(max(cost, q_norm))
    return d, e, c


def _disc_geometry(length: float, width: float) -> tuple[FloatArray, float]:
    """Three discs covering an ``length x width`` box: centre offsets (3,) [m], radius [m]."""
    offsets = np.array([-length / 3.0, 0.0, length / 3.0])
    return offsets, float(np.hypot(length / 6.0, width / 2.0))


# the arguments of _position_rows_kernel for a row kind that is absent (of the right types)
_NO_CORRIDOR = (np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(2), np.zeros(2),
                np.zeros(2))  # fmt: skip
_NO_STOP = (np.zeros(0), np.zeros((0, 2)))
_NO_AGENTS = (np.zeros((1, 0, 5)), np.zeros((1, 0)), np.zeros((1, 0)),
              np.zeros((1, 0), dtype=np.bool_), np.zeros(3))  # fmt: skip
_NO_TERMINAL = np.zeros(3)


@numba.njit(cache=True)
def _keepout_kernel(
    cen: FloatArray,
    rear: FloatArray,
    psi: FloatArray,
    c_psi: FloatArray,
    s_psi: FloatArray,
    boxes: FloatArray,
    cb: FloatArray,
    sb: FloatArray,
    valid: NDArray[np.bool_],
    offsets: FloatArray,
    b_rear: float,
    need: float,
    act_thr: float,
    max_push: float,
    n_slots: int,
) -> tuple[FloatArray, FloatArray]:
    """The keep-out rows of :func:`_position_rows_kernel` (compiled: numba).

    Inputs at states 1..T of K candidates: centres ``cen (K, T, 2)``, rear axles ``rear (K, T,
    2)``, yaws ``psi (K, T)`` with their cosines / sines; agents ``boxes (T, M, 5)`` with the
    cosines / sines of their yaws ``cb``, ``sb (T, M)`` and ``valid (T, M)``; the three disc
    offsets from the centre (:func:`_disc_geometry`), the rear-axle distance b, ``need`` =
    disc radius + margin, ``act_thr`` = need + the activation distance.

    Per candidate and step, among the pairs (disc, agent): an agent pre-filter over all
    candidates (an agent whose box stays farther than ``act_thr`` from the bounding box of the
    candidates' discs at every step can only give inactive rows, so dropping it changes no
    row), then the ``n_slots + 1`` kept agents whose centres are nearest (distance minus half
    diagonal), their exact disc-to-box distances, and the ``n_slots`` nearest pairs (ties to
    the lower pair index, disc-major). A pair nearer than ``act_thr`` gets the half-plane
    through the nearest box point, linearised in (x, y, psi) of the rear axle:
    ``n . (disc(s) - foot) + slack >= min(need, d + max_push)``; the others a zero row without
    a lower bound. The arithmetic is that of :func:`closest_from_offsets` term by term (no
    fused multiply-adds), so the rows equal the numpy formulation's bit for bit.
    """
    k_n, t_n = psi.shape
    m_all = boxes.shape[1]
    vals = np.zeros((k_n, t_n, n_slots, 4))
    vals[..., 3] = 1.0  # the slack's coefficient
    lo_out = np.full((k_n, t_n, n_slots), -np.inf)
    max_off = 0.0
    for d in range(3):
        max_off = max(max_off, abs(offsets[d]))
    # agent pre-filter: lower bound on the distance from each box to the bounding box of all
    # candidates' centres, minus the box's half diagonal and the largest disc offset
    reach = np.zeros(m_all, dtype=np.bool_)
    half_diag = np.empty((t_n, m_all))
    for t in range(t_n):
        x_lo = x_hi = cen[0, t, 0]
        y_lo = y_hi = cen[0, t, 1]
        for k in range(1, k_n):
            x_lo = min(x_lo, cen[k, t, 0])
            x_hi = max(x_hi, cen[k, t, 0])
            y_lo = min(y_lo, cen[k, t, 1])
            y_hi = max(y_hi, cen[k, t, 1])
        for m in range(m_all):
            hd = 0.5 * math.hypot(boxes[t, m, 3], boxes[t, m, 4])
            half_diag[t, m] = hd
            if valid[t, m] and not reach[m]:
                ox = max(max(x_lo - boxes[t, m, 0], boxes[t, m, 0] - x_hi), 0.0)
                oy = max(max(y_lo - boxes[t, m, 1], boxes[t, m, 1] - y_hi), 0.0)
                reach[m] = math.hypot(ox, oy) - hd - max_off < act_thr
    keep = np.flatnonzero(reach)
    m_k = keep.size
    if m_k == 0:
        return vals, lo_out
    n_near = min(m_k, n_slots + 1)
    n_pair = 3 * n_near
    n_take = min(n_slots, n_pair)
    near = np.empty(n_near, dtype=np.int64)
    near_gap = np.empty(n_near)
    dist = np.empty(n_pair)
    order = np.empty(n_pair, dtype=np.int64)
    for k in range(k_n):
        for t in range(t_n):
            cx, cy = cen[k, t, 0], cen[k, t, 1]
            cp, sp = c_psi[k, t], s_psi[k, t]
            if m_k > n_near:  # the n_near nearest centres (a sorted buffer)
                n_buf = 0
                for j in range(m_k):
                    m = keep[j]
                    gap = np.inf
                    if valid[t, m]:
                        gap = math.hypot(cx - boxes[t, m, 0], cy - boxes[t, m, 1])
                        gap -= half_diag[t, m]
                    if n_buf == n_near and not gap < near_gap[n_near - 1]:
                        continue
                    i = n_buf if n_buf < n_near else n_near - 1
                    while i > 0 and near_gap[i - 1] > gap:
                        near_gap[i], near[i] = near_gap[i - 1], near[i - 1]
                        i -= 1
                    near_gap[i], near[i] = gap, m
                    n_buf = min(n_buf + 1, n_near)
            else:
                near[:] = keep[:n_near]
            # exact distances of every disc / near agent pair (pair index d * n_near + i)
            for d in range(3):
                px = offsets[d] * cp + cx
                py = offsets[d] * sp + cy
                for i in range(n_near):
                    m = near[i]
                    dist[d * n_near + i] = (
                        _box_distance(
                            px - boxes[t, m, 0],
                            py - boxes[t, m, 1],
                            cb[t, m],
                            sb[t, m],
                            0.5 * boxes[t, m, 3],
                            0.5 * boxes[t, m, 4],
                        )
                        if valid[t, m]
                        else np.inf
                    )
            for i in range(n_pair):  # stable insertion sort of the few pairs by distance
                v = i
                j = i - 1
                while j >= 0 and dist[order[j]] > dist[v]:
                    order[j + 1] = order[j]
                    j -= 1
                order[j + 1] = v
            for sl in range(n_take):
                pair = order[sl]
                dp = dist[pair]
                if not dp < act_thr:
                    continue  # (the remaining pairs are farther: inactive too)
                d, i = divmod(pair, n_near)
                m = near[i]
                px = offsets[d] * cp + cx
                py = offsets[d] * sp + cy
                c, s = cb[t, m], sb[t, m]
                bx, by = boxes[t, m, 0], boxes[t, m, 1]
                hl, hw = 0.5 * boxes[t, m, 3], 0.5 * boxes[t, m, 4]
                lx = c * (px - bx) + s * (py - by)
                ly = -s * (px - bx) + c * (py - by)
                qx = min(max(lx, -hl), hl)
                qy = min(max(ly, -hw), hw)
                ex, ey = lx - qx, ly - qy
                out_d = math.hypot(ex, ey)
                if out_d > 0.0:
                    nlx, nly = ex / out_d, ey / out_d
                elif hl - abs(lx) <= hw - abs(ly):  # inside: the nearest face
                    nlx, nly = (1.0 if lx >= 0.0 else -1.0), 0.0
                    qx = nlx * hl
                else:
                    nlx, nly = 0.0, (1.0 if ly >= 0.0 else -1.0)
                    qy = nly * hw
                nx, ny = c * nlx - s * nly, s * nlx + c * nly
                fx, fy = bx + c * qx - s * qy, by + s * qx + c * qy
                lever = b_rear + offsets[d]  # rear axle to disc centre [m]
                g = nx * (lever * -sp) + ny * (lever * cp)
                # n . (disc(s) - foot) >= need  with  disc(s) ~ disc_bar + d/d(x,y,psi) delta;
                # at most max_push more distance than the nominal has: a candidate that drives
                # into an agent is the collision check's and the reward's business, and a
                # bigger step would leave the region where the linearisation holds
                lin = (
                    (nx * (px - fx) + ny * (py - fy))
                    - (nx * rear[k, t, 0] + ny * rear[k, t, 1])
                    - g * psi[k, t]
                )
                vals[k, t, sl, 0], vals[k, t, sl, 1], vals[k, t, sl, 2] = nx, ny, g
                lo_out[k, t, sl] = min(need, dp + max_push) - lin
    return vals, lo_out


@numba.njit(cache=True, inline="always")
def _line_coeffs(
    frame: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
    b_rear: float,
    k: int,
    t: int,
    nx: float,
    ny: float,
) -> tuple[float, float]:
    """The row ``(nx, ny) . c(s)`` at candidate k's state t + 1 (``frame``:
    :func:`_centres_kernel`'s output) linearised on (x, y, psi) of the rear axle: its psi
    coefficient ``g = n . dc/dpsi`` (dc/dpsi = b (-sin psi, cos psi)) and the constant
    ``n . c_bar - n . rear_bar - g psi_bar`` (the coefficients on x, y are nx, ny)."""
    cen, rear, psi, c_psi, s_psi = frame
    g = nx * (b_rear * -s_psi[k, t]) + ny * (b_rear * c_psi[k, t])
    const = nx * cen[k, t, 0] + ny * cen[k, t, 1]
    const -= nx * rear[k, t, 0] + ny * rear[k, t, 1]
    const -= g * psi[k, t]
    return g, const


@numba.njit(cache=True)
def _centres_kernel(
    s_bar: FloatArray, b_rear: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """At states 1..T of the nominals ``s_bar (K, T+1, 5)``: the centres ``c = rear + b (cos
    psi, sin psi)`` ``(K, T, 2)``, the rear axles ``(K, T, 2)``, the yaws and their cos / sin
    ``(K, T)`` (compiled: numba; numpy's arithmetic, bit for bit)."""
    k_n, t_n = s_bar.shape[0], s_bar.shape[1] - 1
    cen = np.empty((k_n, t_n, 2))
    rear = np.empty((k_n, t_n, 2))
    psi = np.empty((k_n, t_n))
    c_psi = np.empty((k_n, t_n))
    s_psi = np.empty((k_n, t_n))
    for k in range(k_n):
        for t in range(t_n):
            yaw = s_bar[k, t + 1, 2]
            c, s = np.cos(yaw), np.sin(yaw)
            rear[k, t, 0], rear[k, t, 1] = s_bar[k, t + 1, 0], s_bar[k, t + 1, 1]
            cen[k, t, 0] = rear[k, t, 0] + b_rear * c
            cen[k, t, 1] = rear[k, t, 1] + b_rear * s
            psi[k, t], c_psi[k, t], s_psi[k, t] = yaw, c, s
    return cen, rear, psi, c_psi, s_psi


@numba.njit(cache=True)
def _position_rows_kernel(
    frame: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
    b_rear: float,
    corr: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray],
    stop: tuple[FloatArray, FloatArray],
    s_lim: float,
    keep: tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_], FloatArray],
    keep_par: tuple[float, float, float, int],
    term: FloatArray,
    flags: tuple[bool, bool, bool, bool],
) -> tuple[FloatArray, ...]:
    """The rows on the centre position (compiled: numba): corridor, stop line, keep-out and
    terminal box, linearised on (x, y, psi) of the rear axle at the nominals' states 1..T.

    ``frame``: :func:`_centres_kernel`'s output. ``corr``: the centres' projections onto the
    corridor's polyline (arc length ``(N,)``, normal and foot point ``(N, 2)``, N = K T) and
    the polyline's vertex arc lengths with its (right, left) offsets; ``stop``: the
    projections onto the stop line's (arc length, tangent), ``s_lim`` the rows' limit;
    ``keep``: the agents' boxes, their yaws' cos / sin, validity and the disc offsets,
    ``keep_par`` = (need, activation threshold, largest push, slots) as
    :func:`_keepout_kernel` takes them; ``term`` = (x, y, tolerance); ``flags``: which of the
    four are present (the others get placeholders and return empty arrays).

    Returns ``corridor values (K, T, 2, 4)`` (lower and upper row on x, y, psi and the slack),
    bounds ``(K, T, 2)`` each; ``stop values (K, T, 3)``, upper bounds ``(K, T)``; ``keep-out
    values (K, T, slots, 4)``, lower bounds ``(K, T, slots)``; ``terminal values (K, 4)`` (on
    x, psi, y, psi), bounds ``(K, 2)`` each. Term by term the arithmetic of the numpy
    formulation it replaced (no fused multiply-adds): the same values, bit for bit.
    """
    has_corr, has_stop, has_keep, has_term = flags
    cen, rear, psi, c_psi, s_psi = frame
    k_n, t_n = psi.shape
    n_c = k_n if has_corr else 0
    c_vals = np.zeros((n_c, t_n, 2, 4))
    c_lo = np.empty((n_c, t_n, 2))
    c_hi = np.empty((n_c, t_n, 2))
    if has_corr:
        s_proj, nrm, foot, cum, right, left = corr
        off_lo = np.interp(s_proj, cum, right)
        off_hi = np.interp(s_proj, cum, left)
        for k in range(k_n):
            for t in range(t_n):
                i = k * t_n + t
                nx, ny = nrm[i, 0], nrm[i, 1]
                g, const = _line_coeffs(frame, b_rear, k, t, nx, ny)
                const -= nx * foot[i, 0] + ny * foot[i, 1]
                for r in range(2):
                    c_vals[k, t, r, 0], c_vals[k, t, r, 1], c_vals[k, t, r, 2] = nx, ny, g
                c_vals[k, t, 0, 3], c_vals[k, t, 1, 3] = 1.0, -1.0  # the slack's
                c_lo[k, t, 0], c_hi[k, t, 0] = off_lo[i] - const, np.inf
                c_lo[k, t, 1], c_hi[k, t, 1] = -np.inf, off_hi[i] - const
    n_s = k_n if has_stop else 0
    s_vals = np.zeros((n_s, t_n, 3))
    s_hi = np.empty((n_s, t_n))
    if has_stop:
        s_arc, tang = stop
        for k in range(k_n):
            for t in range(t_n):
                i = k * t_n + t
                tx, ty = tang[i, 0], tang[i, 1]
                g, const = _line_coeffs(frame, b_rear, k, t, tx, ty)
                const += s_arc[i]
                const -= tx * cen[k, t, 0] + ty * cen[k, t, 1]
                s_vals[k, t, 0], s_vals[k, t, 1], s_vals[k, t, 2] = tx, ty, g
                s_hi[k, t] = s_lim - const
    if has_keep:
        k_vals, k_lo = _keepout_kernel(cen, rear, psi, c_psi, s_psi, *keep, b_rear, *keep_par)
    else:
        k_vals, k_lo = np.zeros((0, t_n, 1, 4)), np.empty((0, t_n, 1))
    n_t = k_n if has_term else 0
    t_vals = np.empty((n_t, 4))
    t_lo = np.empty((n_t, 2))
    t_hi = np.empty((n_t, 2))
    if has_term:
        x, y, tol = term[0], term[1], term[2]
        for k in range(k_n):
            g0, g1 = b_rear * -s_psi[k, t_n - 1], b_rear * c_psi[k, t_n - 1]
            const0 = cen[k, t_n - 1, 0] - rear[k, t_n - 1, 0] - g0 * psi[k, t_n - 1]
            const1 = cen[k, t_n - 1, 1] - rear[k, t_n - 1, 1] - g1 * psi[k, t_n - 1]
            t_vals[k, 0], t_vals[k, 1], t_vals[k, 2], t_vals[k, 3] = 1.0, g0, 1.0, g1
            t_lo[k, 0], t_lo[k, 1] = x - tol - const0, y - tol - const1
            t_hi[k, 0], t_hi[k, 1] = x + tol - const0, y + tol - const1
    return c_vals, c_lo, c_hi, s_vals, s_hi, k_vals, k_lo, t_vals, t_lo, t_hi


@numba.njit(cache=True, inline="always")
def _box_distance(dx: float, dy: float, c: float, s: float, hl: float, hw: float) -> float:
    """The signed distance of :func:`closest_from_offsets` for one point (compiled; the same
    arithmetic)."""
    lx = c * dx + s * dy
    ly = -s * dx + c * dy
    out_d = math.hypot(lx - min(max(lx, -hl), hl), ly - min(max(ly, -hw), hw))
    if out_d > 0.0:
        return out_d
    return -min(hl - abs(lx), hw - abs(ly))


@numba.njit(cache=True)
def _vehicle_rows_kernel(
    a_mat: FloatArray,
    b_mat: FloatArray,
    v_bar: FloatArray,
    d_bar: FloatArray,
    tan_d: FloatArray,
    cos_d: FloatArray,
    veh: FloatArray,
    lim: FloatArray,
) -> tuple[FloatArray, ...]:
    """Values and bounds of the rows that only involve the vehicle (compiled: numba): the
    dynamics' Jacobian values, the input and state bounds (with the trust region), and the
    linearised lateral-acceleration and friction-diamond rows, at the nominal speeds ``v_bar``
    and steering angles ``d_bar (K, T+1)`` with ``tan_d``, ``cos_d (K, T)`` of ``d_bar[:,
    :-1]`` (numpy's, as the rows had them). ``veh`` holds the vehicle's limits and ``lim``
    those of the constraint set, absent ones as +-inf (:func:`_row_limits` builds both).
    Term by term the arithmetic of the numpy formulation it replaced (no fused multiply-adds):
    the same values, bit for bit.

    Returns ``v_dyn (K, T, NX + 21)``, input bounds ``(K, 2 T)`` lower, upper (accel, rate
    interleaved), state bounds ``(K, 2 T)`` (speed, angle at states 1..T), lateral rows
    ``(K, T, 2)`` (on v, delta) with bounds ``(K, T)``, friction rows ``(K, T, 2, 3)`` (on a, v,
    delta; + and - the lateral part) with bounds ``(K, T, 2)``.
    """
    k_n, t_n = tan_d.shape
    a_max, v_switch, rate_min, rate_max = veh[0], veh[1], veh[2], veh[3]
    v_min, v_max, steer_min, steer_max = veh[4], veh[5], veh[6], veh[7]
    l_wb, margin, window = veh[8], veh[9], veh[10]
    a_min_c, a_max_c, vs_c, rate_min_c, rate_max_c = lim[0], lim[1], lim[2], lim[3], lim[4]
    a0_lo, a0_hi, sp_min, sp_max, term_min, term_max = (
        lim[5],
        lim[6],
        lim[7],
        lim[8],
        lim[9],
        lim[10],
    )
    steer_min_c, steer_max_c, trust_v, trust_d = lim[11], lim[12], lim[13], lim[14]
    a_lat, a_fric = lim[15], lim[16]
    n_a, n_b = _A_PATTERN[0].size, _B_PATTERN[0].size
    v_dyn = np.empty((k_n, t_n, NX + n_a + n_b))
    in_lo = np.empty((k_n, 2 * t_n))
    in_hi = np.empty((k_n, 2 * t_n))
    st_lo = np.empty((k_n, 2 * t_n))
    st_hi = np.empty((k_n, 2 * t_n))
    lat_v = np.empty((k_n, t_n, 2))
    lat_lo = np.empty((k_n, t_n))
    lat_hi = np.empty((k_n, t_n))
    fr_v = np.empty((k_n, t_n, 2, 3))
    fr_lo = np.empty((k_n, t_n, 2))
    fr_hi = np.empty((k_n, t_n, 2))
    ar, ac = _A_PATTERN
    br, bc = _B_PATTERN
    for k in range(k_n):
        for t in range(t_n):
            for i in range(NX):
                v_dyn[k, t, i] = 1.0
            for i in range(n_a):
                v_dyn[k, t, NX + i] = -a_mat[k, t, ar[i], ac[i]]
            for i in range(n_b):
                v_dyn[k, t, NX + n_a + i] = -b_mat[k, t, br[i], bc[i]]
            # inputs (the last steering rate is 0: the angle is held over the last step)
            v = v_bar[k, t]
            a_lo = max(-a_max, a_min_c)
            a_hi = a_max * v_switch / max(v, 1e-9) if v > v_switch else a_max
            if vs_c == vs_c:  # (NaN: no engine limit in the constraint's bound)
                a_hi = min(a_hi, a_max_c * vs_c / max(v, 1e-9) if v > vs_c else a_max_c)
            else:
                a_hi = min(a_hi, a_max_c)
            if t == 0:
                a_lo, a_hi = max(a_lo, a0_lo), min(a_hi, a0_hi)
            r_lo, r_hi = max(rate_min, rate_min_c), min(rate_max, rate_max_c)
            if t == t_n - 1:
                r_lo = r_hi = 0.0
            in_lo[k, 2 * t], in_lo[k, 2 * t + 1] = a_lo, r_lo
            in_hi[k, 2 * t], in_hi[k, 2 * t + 1] = a_hi, r_hi
            # speed and steering angle at state t + 1, within the trust region of the nominal
            v_lo, v_hi = max(v_min, sp_min), min(v_max, sp_max)
            if t == t_n - 1:
                v_lo, v_hi = max(v_lo, term_min), min(v_hi, term_max)
            d_lo, d_hi = max(steer_min, steer_min_c), min(steer_max, steer_max_c)
            vn, dn = v_bar[k, t + 1], d_bar[k, t + 1]
            v_lo = max(v_lo, min(vn - trust_v, v_hi))
            v_hi = min(v_hi, max(vn + trust_v, v_lo))
            d_lo = max(d_lo, min(dn - trust_d, d_hi))
            d_hi = min(d_hi, max(dn + trust_d, d_lo))
            st_lo[k, 2 * t], st_lo[k, 2 * t + 1] = v_lo, d_lo
            st_hi[k, 2 * t], st_hi[k, 2 * t + 1] = v_hi, d_hi
            # lateral acceleration ay = v^2 tan(delta) / l ~ ay_const + cv v + cd delta; the
            # rows are tightened by up to the margin, never by more than the nominal's own
            # lateral acceleration; at the start (v_0, delta_0 fixed) a bound at or beyond it
            # leaves a_0 a window instead of making every QP infeasible
            db = d_bar[k, t]
            ay = v * v * tan_d[k, t] / l_wb
            cv = 2.0 * v * tan_d[k, t] / l_wb
            cd = v * v / (l_wb * (cos_d[k, t] * cos_d[k, t]))
            ay_c = ay - cv * v - cd * db
            tight = min(margin, abs(ay))
            a_lat_t = max(a_lat - tight, 0.0)
            a_fr_t = max(a_fric - tight, 0.0)
            if t == 0:
                floor = abs(ay) + window
                a_lat_t, a_fr_t = max(a_lat_t, floor), max(a_fr_t, floor)
            lat_v[k, t, 0], lat_v[k, t, 1] = cv, cd
            lat_lo[k, t], lat_hi[k, t] = -a_lat_t - ay_c, a_lat_t - ay_c
            for j in range(2):  # friction diamond |a| + |ay| <= a_max as a +- ay
                sgn = 1.0 if j == 0 else -1.0
                fr_v[k, t, j, 0], fr_v[k, t, j, 1], fr_v[k, t, j, 2] = 1.0, sgn * cv, sgn * cd
                const = sgn * ay_c
                fr_lo[k, t, j], fr_hi[k, t, j] = -a_fr_t - const, a_fr_t - const
    return v_dyn, in_lo, in_hi, st_lo, st_hi, lat_v, lat_lo, lat_hi, fr_v, fr_lo, fr_hi


def _row_limits(
    cs: ConstraintSet | None, accel0: float | None, dt: float, cfg: SmootherConfig
) -> FloatArray:
    """The constraint set's limits for :func:`_vehicle_rows_kernel` (absent ones +-inf, no
    engine limit NaN; the lateral and friction bounds 1 when absent: their rows are then only
    a pattern)."""
    inf = np.inf
    lim = np.array([-inf, inf, np.nan, -inf, inf, -inf, inf, -inf, inf, -inf, inf, -inf, inf,
                    cfg.trust_v, cfg.trust_steer, 1.0, 1.0])  # fmt: skip
    if cs is None:
        return lim
    if cs.accel is not None:
        vs = cs.accel.v_switch
        lim[0:3] = cs.accel.a_min, cs.accel.a_max, np.nan if vs is None else vs
    if cs.steer_rate is not None:
        lim[3:5] = cs.steer_rate.rate_min, cs.steer_rate.rate_max
    if cs.jerk is not None and accel0 is not None:
        # first-step jerk (a_0 - accel0)/dt in [j_min, j_max], merged into a_0's row
        lim[5:7] = accel0 + cs.jerk.j_min * dt, accel0 + cs.jerk.j_max * dt
    if cs.speed is not None:
        lim[7:9] = cs.speed.v_min, cs.speed.v_max
    if cs.terminal is not None:
        lim[9:11] = cs.terminal.v_min, cs.terminal.v_max
    if cs.steer is not None:
        lim[11:13] = cs.steer.steer_min, cs.steer.steer_max
    if cs.lateral_accel is not None:
        lim[15] = cs.lateral_accel.a_lat_max
    if cs.friction is not None:
        lim[16] = cs.friction.a_max
    return lim


@numba.njit(cache=True)
def _step_offsets(
    nxt: FloatArray, a_mat: FloatArray, b_mat: FloatArray, s_bar: FloatArray, u_bar: FloatArray
) -> FloatArray:
    """Offsets ``c_i = next_i - A_i s_i - B_i u_i`` ``(K, T, 5)`` of the linearised step model
    about the nominal states ``s_bar (K, T+1, 5)`` and inputs ``u_bar (K, T, 2)`` (compiled:
    numba). The products are summed as the numpy build measured sums them in ``np.einsum``
    (two lanes: even terms, odd terms, then the lanes), so the offsets are those of the numpy
    formulation it replaced, bit for bit, on that build."""
    k_n, t_n = u_bar.shape[0], u_bar.shape[1]
    out = np.empty((k_n, t_n, NX))
    for k in range(k_n):
        for t in range(t_n):
            for i in range(NX):
                a = a_mat[k, t, i]
                s = s_bar[k, t]
                a_s = ((a[0] * s[0] + a[2] * s[2]) + a[4] * s[4]) + (a[1] * s[1] + a[3] * s[3])
                b_u = b_mat[k, t, i, 0] * u_bar[k, t, 0] + b_mat[k, t, i, 1] * u_bar[k, t, 1]
                out[k, t, i] = (nxt[k, t, i] - a_s) - b_u
    return out


@numba.njit(cache=True)
def _linear_prediction(
    ks0: FloatArray, a_mat: FloatArray, b_mat: FloatArray, aff: FloatArray, u: FloatArray
) -> FloatArray:
    """States ``(K, T+1, 5)`` of the linearised model s_i+1 = A_i s_i + B_i u_i + c_i from
    ``ks0`` (compiled: numba). The KS step Jacobians are lower-triangular in the order (v,
    delta) -> yaw -> (x, y) with a unit diagonal (``_A_PATTERN``), so each component is a
    cumulative sum of its increments, added to the start after summing (the order of the numpy
    formulation it replaced: the same bits)."""
    k_n, t_n = u.shape[0], u.shape[1]
    out = np.empty((k_n, t_n + 1, NX))
    x, y, yaw, v, d = 0, 1, 2, 3, 4  # (KSIdx)
    acc = np.empty(NX)  # cumulative sums of the increments
    bu = np.empty(NX)
    for k in range(k_n):
        out[k, 0] = ks0[k]
        for t in range(t_n):
            a, b = a_mat[k, t], b_mat[k, t]
            for i in range(NX):
                bu[i] = (b[i, 0] * u[k, t, 0] + b[i, 1] * u[k, t, 1]) + aff[k, t, i]
            vs, ds, ys = out[k, t, v], out[k, t, d], out[k, t, yaw]
            inc_yaw = (a[yaw, v] * vs + a[yaw, d] * ds) + bu[yaw]
            inc_x = ((a[x, yaw] * ys + a[x, v] * vs) + a[x, d] * ds) + bu[x]
            inc_y = ((a[y, yaw] * ys + a[y, v] * vs) + a[y, d] * ds) + bu[y]
            acc[v] = bu[v] if t == 0 else acc[v] + bu[v]
            acc[d] = bu[d] if t == 0 else acc[d] + bu[d]
            acc[yaw] = inc_yaw if t == 0 else acc[yaw] + inc_yaw
            acc[x] = inc_x if t == 0 else acc[x] + inc_x
            acc[y] = inc_y if t == 0 else acc[y] + inc_y
            for i in range(NX):
                out[k, t + 1, i] = acc[i] + ks0[k, i]
    return out


@numba.njit(cache=True)
def _solver_qps(
    vals: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
    q: FloatArray,
    a_rows: IntArray,
    a_fac: FloatArray,
    e: FloatArray,
    cd: FloatArray,
    d: FloatArray,
    scaled: bool,
    s_bar: FloatArray,
    u_bar: FloatArray,
    slacks: FloatArray,
    has_slacks: NDArray[np.bool_],
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """The QPs of one SQP iteration as the solver gets them (compiled: numba): ``(ax, lo_s,
    hi_s, q_s, z0)`` from the constraint values ``vals (K, nnz)`` (CSC order, rows
    ``a_rows``), bounds ``lo``/``hi (K, m)`` and costs ``q (K, n)``.

    With ``scaled`` (the OSQP back end) in the equilibrated units: values ``vals a_fac``, bounds
    ``lo e``, ``hi e``, costs ``cd q``; a row with no bound on either side there (a keep-out
    slot without a close pair) becomes a zero row with the bounds ``-+_FREE_BOUND`` (OSQP then
    never changes the row's type between solves of a slot, which would cost a second
    refactorisation). Primal warm starts ``z0 (K, n)``: the nominal's states ``s_bar`` and inputs
    ``u_bar``, the slot's last slacks ``slacks`` where ``has_slacks``, else 0 (divided by ``d``
    when scaled). Element by element the operations of the numpy formulation it replaced, so
    the same bits."""
    k_n, nnz = vals.shape
    m, n = lo.shape[1], q.shape[1]
    n_s = s_bar.shape[1] * s_bar.shape[2]
    n_fix = n_s + u_bar.shape[1] * u_bar.shape[2]
    ax = np.empty((k_n, nnz))
    lo_s = np.empty((k_n, m))
    hi_s = np.empty((k_n, m))
    q_s = np.empty((k_n, n))
    z0 = np.zeros((k_n, n))
    free = np.zeros(m, dtype=np.bool_)
    for k in range(k_n):
        for r in range(m):
            if scaled:
                lo_r, hi_r = lo[k, r] * e[r], hi[k, r] * e[r]
                free[r] = lo_r == -np.inf and hi_r == np.inf
                lo_s[k, r] = -_FREE_BOUND if free[r] else lo_r
                hi_s[k, r] = _FREE_BOUND if free[r] else hi_r
            else:
                lo_s[k, r], hi_s[k, r] = lo[k, r], hi[k, r]
        for i in range(nnz):
            if scaled:
                ax[k, i] = 0.0 if free[a_rows[i]] else vals[k, i] * a_fac[i]
            else:
                ax[k, i] = vals[k, i]
        s_flat = s_bar[k].ravel()
        u_flat = u_bar[k].ravel()
        for i in range(n):
            q_s[k, i] = cd[i] * q[k, i] if scaled else q[k, i]
            if i < n_s:
                z = s_flat[i]
            elif i < n_fix:
                z = u_flat[i - n_s]
            else:
                z = slacks[k, i] if has_slacks[k] else 0.0
            z0[k, i] = z / d[i] if scaled else z
    return ax, lo_s, hi_s, q_s, z0


@functools.lru_cache(maxsize=64)
def _indices(lay: _Layout) -> tuple[dict[str, tuple[IntArray, IntArray]], dict[str, FloatArray]]:
    """Local (row, column) index arrays of every constraint block of ``lay`` (and the values
    of the constant difference rows), in :meth:`QPSmoother._assemble`'s block order. They
    depend only on the layout, so they are built once; the value mode never reads them."""
    t_n = lay.t
    i_all = np.arange(t_n)
    i_st = np.arange(1, t_n + 1)
    ar, ac = _A_PATTERN
    br, bc = _B_PATTERN
    per = np.concatenate((np.arange(NX), ar, br))  # row within the step's 5 rows
    cols_vd = lay.s(i_all[:, None], np.array([KSIdx.V, KSIdx.STEER])[None])  # (T, 2)
    cols_xyp = lay.s(i_st[:, None], np.array([KSIdx.X, KSIdx.Y, KSIdx.YAW])[None])  # (T, 3)
    n_sl = lay.slots
    n_slack = lay.n - lay.ns - NU * t_n
    ix: dict[str, tuple[IntArray, IntArray]] = {
        "init": (np.arange(NX), lay.s(0, np.arange(NX))),
        "dyn": (
            NX * i_all[:, None] + per[None, :],
            np.concatenate(
                (
                    lay.s(i_all[:, None] + 1, np.arange(NX)[None, :]),
                    lay.s(i_all[:, None], ac[None, :]),
                    lay.u(i_all[:, None], bc[None, :]),
                ),
                axis=1,
            ),
        ),
        "inputs": (np.arange(NU * t_n), lay.u(i_all[:, None], np.arange(NU)[None])),
        "states": (
            np.arange(2 * t_n),
            lay.s(i_st[:, None], np.array([KSIdx.V, KSIdx.STEER])[None]),
        ),
        "vlim": (
            np.repeat(np.arange(t_n), 2),
            np.stack((lay.s(i_st, KSIdx.V), lay.sv(i_st)), axis=1),
        ),
        "jerk": (
            np.repeat(np.arange(t_n - 1), 2),
            np.stack((lay.u(np.arange(t_n - 1), 0), lay.u(np.arange(1, t_n), 0)), axis=1),
        ),
        "lat": (np.repeat(np.arange(t_n), 2), cols_vd),
        "fric": (
            np.repeat(np.arange(2 * t_n), 3),
            np.concatenate(
                (
                    lay.u(i_all, 0)[:, None, None].repeat(2, axis=1),
                    np.broadcast_to(cols_vd[:, None, :], (t_n, 2, 2)),
                ),
                axis=2,
            ),
        ),
        "corr": (
            np.repeat(np.arange(2 * t_n), 4),
            np.concatenate(
                (
                    np.broadcast_to(cols_xyp[:, None, :], (t_n, 2, 3)),
                    lay.sc(i_st)[:, None, None].repeat(2, axis=1),
                ),
                axis=2,
            ),
        ),
        "stop": (np.repeat(np.arange(t_n), 3), cols_xyp),
        "keep": (
            np.repeat(np.arange(t_n * n_sl), 4),
            np.concatenate(
                (
                    np.broadcast_to(cols_xyp[:, None, :], (t_n, n_sl, 3)),
                    lay.sk(i_st)[:, None, None].repeat(n_sl, axis=1),
                ),
                axis=2,
            ),
        ),
        "term": (
            np.repeat(np.arange(2), 2),
            np.array(
                [
                    lay.s(t_n, KSIdx.X),
                    lay.s(t_n, KSIdx.YAW),
                    lay.s(t_n, KSIdx.Y),
                    lay.s(t_n, KSIdx.YAW),
                ]
            ),
        ),
        "slack": (np.arange(n_slack), lay.ns + NU * t_n + np.arange(n_slack)),
    }
    vals = {
        "vlim": np.tile(np.array([1.0, -1.0]), t_n),
        "jerk": np.tile(np.array([-1.0, 1.0]), t_n - 1),
    }
    for a in [*vals.values(), *(x for pair in ix.values() for x in pair)]:
        a.flags.writeable = False  # shared by every call
    return ix, vals


_KERNELS_READY: list[bool] = []  # (set once per process by warm_up_kernels)


def warm_up_kernels() -> None:
    """Load the compiled kernels (numba) into this process by smoothing a small problem that
    uses every kind of row, once per process: the first time after installing, numba compiles
    and caches them (~11 s on the bench's VM), later it loads them (~0.3 s). The
    :class:`QPSmoother` constructor calls it, so that no planning cycle, and no time budget,
    pays for it."""
    if _KERNELS_READY:
        return
    _KERNELS_READY.append(True)
    p = VehicleParams()
    k_n, t_n, dt = 3, 6, 0.1
    t = np.arange(t_n + 1) * dt
    ref_s = np.zeros((k_n, t_n + 1, 4))
    ref_s[..., 0] = 10.0 * t
    ref_s[..., 1] = np.array([-0.3, 0.0, 0.4])[:, None] * t  # (off their rollouts: QPs)
    ref_s[..., 3] = 10.0
    ref_c = np.zeros((k_n, t_n, 2))
    boxes = np.zeros((t_n + 1, 2, 5))
    boxes[:, :, 0] = np.array([9.0, 40.0]) + 8.0 * t[:, None]
    boxes[:, :, 1] = (1.5, 0.0)
    boxes[:, :, 3:] = (4.5, 1.9)
    road = np.stack((np.linspace(-5.0, 60.0, 14), np.zeros(14)), axis=-1)
    cs = ConstraintSet.from_vehicle(p).with_(
        jerk=JerkBounds(),
        lateral_accel=LateralAccelBound(3.0, p.wheelbase),
        speed_limit=SpeedLimit(13.0),
        corridor=Corridor(road, np.full(14, 3.0), np.full(14, -3.0)),
        stop_line=StopLine(road, 50.0),
        keep_out=KeepOut(boxes, np.ones((t_n + 1, 2), dtype=bool), margin=0.3),
    )
    sm = QPSmoother(p)  # (its call of this function returns at once: the flag is set)
    first = sm.smooth(ref_s[0, 0], 0.0, ref_s, ref_c, dt, cs, accel0=0.0)
    sm.smooth(ref_s[0, 1], 0.0, ref_s, ref_c, dt, cs, warm_controls=shift_controls(first.controls))
    # the input clipping outside the rollouts' fixed point, which those calls need not reach:
    # the linearisation's (the kernel the proposer's clip_accel_rate also calls) and the last
    # resort's step by step (clip_to_vehicle_bounds)
    ks0 = centre_state_to_ks(ref_s[:, 0], np.zeros(k_n), p)
    ks_linearise(ks0, ref_c[:, 0], dt, p)
    ks_rollout_fast(ks0, ref_c, dt, p, v_floor=0.0, steer_box=True, bounded=True)


@numba.njit(cache=True, inline="always")
def _np_mod(a: float, b: float) -> float:
    """``np.mod(a, b)`` for floats (numpy's ``npy_divmod``: the remainder with the sign of b,
    +-0 with b's sign)."""
    m = np.fmod(a, b)
    if m != 0.0:  # (NaN too, as numpy's C)
        if (b < 0.0) != (m < 0.0):
            m += b
    else:
        m = math.copysign(0.0, b)
    return m


@numba.njit(cache=True)
def _cost_kernel(
    ref_s: FloatArray,
    ref_c: FloatArray,
    yaw0: float,
    b_rear: float,
    p_indptr: IntArray,
    p_indices: IntArray,
    p_data: FloatArray,
    n: int,
    w_acc2: float,
    has_a0: bool,
    a0_term: float,
    n_sl: int,
    w_l1: float,
) -> FloatArray:
    """The linear costs ``(K, n)`` of :meth:`QPSmoother._q` (compiled: numba): the targets z_ref
    (states ``x, y`` of the rear axle ``c - b (cos, sin)(psi_ref)``, the yaw unwrapped as
    ``np.unwrap`` and shifted by ``2 pi round((yaw0 - yaw_0) / 2 pi)``, v, the angles with the
    last held; the accelerations), ``q = -P z_ref`` with P ``(n, n)`` in CSC summed as scipy's
    ``csc_matvecs`` (column by column), the accelerations' entries replaced by ``w_acc2 a``
    (``w_acc2 = -2 w_accel``), ``a0_term`` taken off the first one with ``has_a0`` and the
    ``n_sl`` slacks' costs ``w_l1``. numpy's and scipy's arithmetic in their order: the same
    bits."""
    k_n, t1 = ref_s.shape[0], ref_s.shape[1]
    t_n = t1 - 1
    ns = 5 * t1
    period = 2.0 * np.pi
    half = period / 2.0
    z = np.zeros((n, k_n))  # z_ref transposed, C order (what scipy multiplies)
    yaw = np.empty(t1)
    for k in range(k_n):
        # np.unwrap(ref_s[k, :, 2]) (discont = period / 2)
        yaw[0] = ref_s[k, 0, 2]
        acc = 0.0
        for t in range(1, t1):
            dd = ref_s[k, t, 2] - ref_s[k, t - 1, 2]
            ddmod = _np_mod(dd - -half, period) + -half
            if ddmod == -half and dd > 0.0:
                ddmod = half
            corr = ddmod - dd
            if abs(dd) < half:
                corr = 0.0
            acc = corr if t == 1 else acc + corr
            yaw[t] = ref_s[k, t, 2] + acc
        shift = 2.0 * np.pi * np.rint((yaw0 - yaw[0]) / (2.0 * np.pi))
        for t in range(t1):
            psi = ref_s[k, t, 2]
            z[5 * t, k] = ref_s[k, t, 0] - b_rear * np.cos(psi)
            z[5 * t + 1, k] = ref_s[k, t, 1] - b_rear * np.sin(psi)
            z[5 * t + 2, k] = yaw[t] + shift
            z[5 * t + 3, k] = ref_s[k, t, 3]
            z[5 * t + 4, k] = ref_c[k, min(t, t_n - 1), 1]
        for t in range(t_n):
            z[ns + 2 * t, k] = ref_c[k, t, 0]
    pz = np.zeros((n, k_n))
    for j in range(n):
        for ii in range(p_indptr[j], p_indptr[j + 1]):
            i = p_indices[ii]
            a = p_data[ii]
            for v in range(k_n):
                pz[i, v] += a * z[j, v]
    q = np.empty((k_n, n))
    for k in range(k_n):
        for i in range(n):
            q[k, i] = -pz[i, k]
        for t in range(t_n):
            q[k, ns + 2 * t] = w_acc2 * ref_c[k, t, 0]
        if has_a0:
            q[k, ns] -= a0_term
        for i in range(n - n_sl, n):
            q[k, i] = w_l1
    return q


class QPSmoother:
    """Batched OSQP LTV-QP smoother; see the module docstring for the problem.

    Args:
        params: vehicle parameters (the rollout and the hard vehicle limits).
        config: weights and solver settings.
    """

    def __init__(self, params: VehicleParams, config: SmootherConfig | None = None) -> None:
        self.params = params
        self.config = config if config is not None else SmootherConfig()
        self._cache: dict[tuple[Any, ...], _Structure] = {}
        # the keep-out's agent-box arrays of the KeepOut last assembled (_position_rows)
        self._boxes_of: (
            tuple[KeepOut, tuple[FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]] | None
        ) = None
        p = params
        warm_up_kernels()
        # the vehicle's limits as _vehicle_rows_kernel reads them
        self._veh = np.array(
            [p.a_max, p.v_switch, p.steer_rate_min, p.steer_rate_max, p.v_min, p.v_max,
             p.steer_min, p.steer_max, p.wheelbase, self.config.accel_margin, _START_WINDOW]
        )  # fmt: skip
        self._settings = osqp_settings(
            {
                "verbose": False,
                "eps_abs": self.config.eps_abs,
                "eps_rel": self.config.eps_rel,
                "max_iter": self.config.max_iter,
                "rho": self.config.rho,
                "polish": self.config.polish,
                "warm_start": True,
                "adaptive_rho": True,
                "adaptive_rho_interval": 25,  # fixed (not time-based) so results are repeatable
                "time_limit": self.config.time_limit,
                "check_termination": self.config.check_termination,
                "scaling": 0,  # (the smoother scales: SmootherConfig.scaling_iter)
                **dict(self.config.osqp_extra),
            }
        )
        #: when True, ``last_qp`` records every QP of the last call (for bare-solve benchmarks)
        self.record_qps = False
        #: the last call's QPs as the solver got them (equilibrated), as dicts (candidate
        #: index, q, l, u, Ax, Px: None for the structure's, x0, y0, eps: the OSQP eps_abs =
        #: eps_rel it was solved with, None for the configured ones), in solve order
        self.last_qp: list[dict[str, Any]] = []
        self._pool: ThreadPoolExecutor | None = None  # (SmootherConfig.threads > 1, on use)

    # ------------------------------------------------------------------ public API

    def reset(self) -> None:
        """Forget what earlier calls left to the next one, keeping the OSQP set-up: each
        candidate slot's duals (``SmootherConfig.reuse_duals``) and its OSQP step size rho,
        which OSQP adapts during a solve and keeps (the next solve of the slot starts from the
        adapted value, a warm start that halves the OSQP iterations of repeated calls on the
        bench scenes). After it the next call gives exactly what a new smoother's first call
        gives; use it where the scene jumps (a new episode, a relocalised ego)."""
        for st in self._cache.values():
            st.last_duals[:] = [None] * len(st.last_duals)
            for solver in st.solvers:
                if solver is not None:
                    solver.update_settings(rho=self.config.rho)

    def smooth(
        self,
        x0: FloatArray,
        steer0: float,
        ref_states: FloatArray,
        ref_controls: FloatArray,
        dt: float,
        constraints: ConstraintSet,
        warm_controls: FloatArray | None = None,
        accel0: float | None = None,
        time_budget_s: float | None = None,
        order: IntArray | None = None,
    ) -> SmoothResult:
        """Smooth K candidates from the same initial state.

        Args:
            x0: ``(4,)`` centre state x, y [m], yaw [rad], v [m/s] the trajectories start from.
            steer0: [rad] current steering angle.
            ref_states: ``(K, T+1, 4)`` candidate centre states to track.
            ref_controls: ``(K, T, 2)`` candidate accel [m/s^2], steering angle [rad].
            dt: [s] step.
            constraints: hard/soft constraints (vehicle limits from ``params`` always apply).
            warm_controls: optional ``(K, T, 2)`` controls (accel, steering angle) to linearise
                around first, e.g. :func:`shift_controls` of the previous cycle's result.
                A candidate that passes an active stop line is tracked only up to it
                (:func:`hold_at_stop_line`), and a first nominal that passes it (the rollout of
                the candidate's controls, or of ``warm_controls``) is replaced by braking to
                the line with the same steering.
            accel0: optional [m/s^2] longitudinal acceleration applied just before this plan
                (e.g. the previous plan's first one). When given, the jerk cost gets the term
                ``w_jerk ((a_0 - accel0)/dt)^2`` and, with a jerk bound in ``constraints``,
                the bound also holds for ``(a_0 - accel0)/dt`` (a hard bound: a window that
                the acceleration limits at x0 cannot meet makes the QP INFEASIBLE); the
                no-correction shortcut checks that first-step row too. None: neither.
            time_budget_s: optional [s] wall-time budget of the call: no QP starts after it
                (a started one runs to OSQP's own limits). The candidates left are flagged
                ``SmoothResult.over_budget``; those that got no QP come back as MAX_ITER with
                the rollout of their first linearisation point. None: no budget.
            order: optional ``(K,)`` permutation: the order in which the candidates' QPs are
                solved within each SQP iteration (most important first, so that a budget
                cuts the least important). None: index order.

        Returns:
            :class:`SmoothResult`; infeasible / max-iterations / non-finite candidates come back
            as a status (their trajectory is the rollout of their last linearisation point).

        Raises:
            ValueError: on bad shapes, dt or constraint types (misuse), never for a hard problem.
        """
        t_start = _now()
        x0a, ref_s, ref_c = check_call(
            x0, steer0, ref_states, ref_controls, dt, constraints, accel0, time_budget_s
        )
        rank = np.arange(ref_c.shape[0])
        if order is not None:
            order = np.asarray(order)
            if (
                order.dtype.kind not in "iu"
                or order.shape != rank.shape
                or not np.array_equal(np.sort(order), rank)
            ):
                raise ValueError(f"order must be a permutation of range({rank.size})")
            rank[order] = np.arange(rank.size)  # rank[k]: position of candidate k
        deadline = None if time_budget_s is None else t_start + float(time_budget_s)
        out_of_time = False
        if warm_controls is not None:
            warm = np.asarray(warm_controls, dtype=np.float64)
            if warm.shape != ref_c.shape:
                raise ValueError(f"warm_controls must have shape {ref_c.shape}, got {warm.shape}")
        else:
            warm = None
        cfg = self.config
        p = self.params
        k_n, t_n = ref_c.shape[0], ref_c.shape[1]

        status = np.full(k_n, _SOLVED, dtype=np.int64)
        finite = (
            np.all(np.isfinite(ref_s), axis=(1, 2))
            & np.all(np.isfinite(ref_c), axis=(1, 2))
            & (np.all(np.isfinite(warm), axis=(1, 2)) if warm is not None else True)
        )
        if not (np.all(np.isfinite(x0a)) and start_steer_ok(steer0)):
            finite[:] = False
        if accel0 is not None and not np.isfinite(accel0):
            finite[:] = False
        a0f = None if accel0 is None else (float(accel0) if np.isfinite(accel0) else 0.0)
        status[~finite] = _NON_FINITE
        # identical candidates (e.g. the proposals of a stopped ego, whose lateral variants do
        # not move it) are solved once: the first of them in its slot, the others copy it
        dup_of = first_copies([ref_c, ref_s] + ([warm] if warm is not None else []), finite)
        copies = np.flatnonzero(dup_of >= 0)
        ref_s = np.where(np.isfinite(ref_s), ref_s, 0.0)
        ref_c = np.where(np.isfinite(ref_c), ref_c, 0.0)
        x0f = np.where(np.isfinite(x0a), x0a, 0.0)
        steer0f = float(steer0) if np.isfinite(steer0) else 0.0
        # solved in the frame of the start position (ConstraintSet.translated: OSQP's relative
        # tolerance would otherwise scale with map coordinates); results moved back at the end
        origin = x0f[:2].copy()
        x0f[:2] = 0.0
        ref_s[..., :2] -= origin
        constraints = constraints.translated(origin)

        ks0 = np.broadcast_to(centre_state_to_ks(x0f, np.asarray(steer0f), p), (k_n, NX)).copy()
        # candidates that pass an active stop line are tracked only up to it, and a first
        # nominal that passes it (the candidate's rollout, or the warm start's) is replaced by
        # braking to the line at a constant rate with the same steering, where the
        # acceleration bounds allow that (else the QPs are infeasible or nearly, and OSQP tells
        # sooner from the nominal as it is): the linearisation about a nominal that drives on
        # is far from any solution, and its QP can have no feasible point (a start stopped at
        # the line against a nominal that moves and turns)
        crossing = np.zeros(k_n, dtype=bool)
        tracked = ref_s
        if constraints.stop_line is not None:
            held, crossing = hold_at_stop_line(ref_s, constraints.stop_line)
            crossing &= finite
            if crossing.any():
                tracked = held
        v_floor = None
        if constraints.speed is not None and constraints.speed.v_min >= 0.0:
            v_floor = constraints.speed.v_min
        # initial nominal: the given angles, starting from steer0, as rates
        base = warm if warm is not None else ref_c
        braked = crossing  # (the reference's rollout passes where the reference does)
        if warm is not None:
            braked = self._passes_line(constraints, ks0, warm, steer0f, dt, v_floor) & finite
        a_stop = None
        if braked.any():
            a_stop = braking_to_line(constraints, x0f, p, cfg.hard_margin)
        if a_stop is not None:
            base = base.copy()
            base[braked, :, 0] = a_stop
        else:
            braked = np.zeros(k_n, dtype=bool)
        # the nominal and its linearisation (next, A, B) in one pass; ``lin_ok`` marks the
        # rows of ``lin`` that linearise the current (s_bar, u_bar)
        s_bar, u_bar, *lin = ks_rollout_linearised(
            ks0, self._nominal_inputs(base, steer0f, dt), dt, p, v_floor=v_floor, steer_box=True
        )
        lin_ok = np.ones(k_n, dtype=bool)

        layout = self._layout(t_n, constraints, a0f is not None)
        struct = self._structure(layout, dt, k_n)
        active = status == _SOLVED
        active[copies] = False
        residual = np.zeros(k_n)
        iters = np.zeros(k_n, dtype=np.int64)
        qp_iters = np.zeros(k_n, dtype=np.int64)
        unchanged = np.zeros(k_n, dtype=bool)
        clipped = np.zeros(k_n, dtype=bool)
        over_budget = np.zeros(k_n, dtype=bool)
        if warm is not None and cfg.skip_feasible and np.any(active):
            # the same shortcut as without a warm start (the result must not depend on it):
            # check the reference's own rollout, then start the others from the warm start. A
            # reference that does not start at x0 is not its own rollout from there: only the
            # others are rolled out (each on its own, so with the bits of the whole batch)
            idx = np.flatnonzero(active)
            idx = idx[self._starts_at(x0f, ref_s[idx])]
            if idx.size:
                r_bar, ur_bar = ks_rollout_fast(
                    ks0[idx],
                    self._nominal_inputs(ref_c[idx], steer0f, dt),
                    dt,
                    p,
                    v_floor=v_floor,
                    steer_box=True,
                )
                close = self._tracks_reference(r_bar, ur_bar, ref_s[idx], ref_c[idx])
                # only references whose rollout reproduces them can be kept: linearise just those
                sel = np.flatnonzero(close)
                if sel.size:
                    r_bar, ur_bar, idx = r_bar[sel], ur_bar[sel], idx[sel]
                    nxt, a_mat, b_mat = ks_linearise(r_bar[:, :-1], ur_bar, dt, p)
                    aff = _step_offsets(nxt, a_mat, b_mat, r_bar, ur_bar)
                    vals, lo, hi = self._constraint_values(
                        struct, constraints, ks0[idx], r_bar, ur_bar, a_mat, b_mat, aff, dt, a0f
                    )
                    keep = self._rows_met(struct, vals, lo, hi, r_bar, ur_bar)
                    kept = idx[keep]
                    s_bar[kept], u_bar[kept] = r_bar[keep], ur_bar[keep]
                    unchanged[kept] = True
                    active[kept] = False
                    lin_ok[kept] = False
        duals: list[FloatArray | None] = [None] * k_n  # (in the scaled QP's units)
        primals = np.zeros((k_n, struct.layout.n))  # the slots' last iterates (unscaled)
        has_primal = np.zeros(k_n, dtype=bool)
        # one equilibration of the call's OSQP problems (x = D x', y = E y' / c), computed
        # at its first QPs: (D, E, c, A's value factors E_row D_col, P's scaled values)
        use_scaling = cfg.backend == "osqp"
        scale: tuple[FloatArray, FloatArray, float, FloatArray, FloatArray] | None = None
        y_fac: FloatArray | None = None  # with ``scale``: the duals' factors
        q_vec = self._q(layout, x0f, tracked, ref_c, struct, dt, a0f)
        self.last_qp = []
        n_fixed = layout.ns + NU * t_n
        usable = (SolveStatus.SOLVED, SolveStatus.INACCURATE, SolveStatus.MAX_ITER)

        n_iter = cfg.n_sqp_iter if warm is None else cfg.n_sqp_iter_warm
        for it in range(n_iter + cfg.repair_iter):
            if it >= n_iter:  # repair iterations: only rollouts beyond a vehicle bound
                active = self._needs_repair(
                    status, residual, unchanged, braked, s_bar, u_bar, v_floor
                )
            if out_of_time:  # the budget ran out: the candidates still iterating stop here
                over_budget |= active
                break
            idx = np.flatnonzero(active)
            if idx.size == 0:
                if it < n_iter:
                    continue  # (on to the repair check)
                break
            # linearise and assemble only the candidates still iterating (their nominal
            # copied once per iteration)
            sb, ub = s_bar[idx], u_bar[idx]
            if idx.size == k_n and np.all(lin_ok):
                nxt, a_mat, b_mat = lin  # (all of them: no copies)
            elif np.all(lin_ok[idx]):
                nxt, a_mat, b_mat = lin[0][idx], lin[1][idx], lin[2][idx]
            else:
                nxt, a_mat, b_mat = ks_linearise(sb[:, :-1], ub, dt, p)
            aff = _step_offsets(nxt, a_mat, b_mat, sb, ub)
            vals, lo, hi = self._constraint_values(
                struct, constraints, ks0[idx], sb, ub, a_mat, b_mat, aff, dt, a0f
            )
            solve = np.ones(idx.size, dtype=bool)
            if it == 0 and warm is None and cfg.skip_feasible:
                # the nominal is the reference's rollout: its rows decide the shortcut
                keep = self._tracks_reference(sb, ub, ref_s[idx], ref_c[idx])
                if np.any(keep):
                    keep &= self._rows_met(struct, vals, lo, hi, sb, ub)
                unchanged[idx[keep]] = True
                active[idx[keep]] = False
                solve = ~keep
            u_new = u_bar.copy()
            # crossed bounds (e.g. a first-step jerk window from accel0 outside the
            # acceleration limits): infeasible without calling the solver (OSQP rejects l > u)
            crossed = np.any(lo > hi, axis=1)
            if use_scaling:
                if scale is None and np.any(solve & ~crossed):
                    # from the largest magnitudes over the candidates solved first (every
                    # later QP of the call is one of theirs), kept for the whole call
                    first = np.flatnonzero(solve & ~crossed)
                    v_first = vals if first.size == vals.shape[0] else vals[first]
                    d1, e1, c1 = ruiz_scaling(
                        struct,
                        # (|v| max as max(max v, -min v): the same value, no |v| array)
                        np.maximum(v_first.max(axis=0), -v_first.min(axis=0)),
                        np.abs(q_vec[idx[first]]).max(axis=0),
                        cfg.scaling_iter,
                    )
                    # no row scaled down overall (smallest E = 1): OSQP checks its tolerances
                    # on the scaled problem, and so a row's violation in its own units stays
                    # within eps_abs, as with OSQP's own scaling (it checks unscaled residuals)
                    e1 /= min(1.0, float(e1.min()))
                    a_fac = e1[struct.a_indices] * d1[struct.csc_cols]
                    p_val = (c1 * struct.p_triu.data) * d1[struct.p_triu_rows]
                    scale = (d1, e1, c1, a_fac, p_val * d1[struct.p_triu_cols])
                    y_fac = c1 / e1  # scaled duals y' = c y / E
            # the QPs as the solver gets them (``vals`` is already in its CSC order), in the
            # equilibrated units when scaled, with the primal warm starts: the nominal's
            # states and inputs, the slot's last slacks
            px = None if scale is None else scale[4]
            none = np.empty(0)  # (the factors when not scaled: not read)
            ax, lo_s, hi_s, q_s, z_all = _solver_qps(
                vals,
                lo,
                hi,
                q_vec[idx],
                struct.a_indices,
                none if scale is None else scale[3],
                none if scale is None else scale[1],
                none if scale is None else scale[2] * scale[0],
                none if scale is None else scale[0],
                scale is not None,
                sb,
                ub,
                primals[idx],
                has_primal[idx],
            )
            eps = None
            if cfg.eps_first is not None and it == 0 and n_iter > 1:
                eps = cfg.eps_first
            z_out = np.empty((idx.size, layout.n))
            got = np.zeros(idx.size, dtype=bool)  # a usable iterate came back
            y_out: list[FloatArray | None] = [None] * idx.size
            # (the bookkeeping per QP in Python lists, written to the arrays after the loop)
            solve_j = np.flatnonzero(solve)
            if order is not None:
                solve_j = solve_j[np.argsort(rank[idx[solve_j]], kind="stable")]
            crossed_l = crossed.tolist()
            idx_l = idx.tolist()
            done_j: list[int] = []
            done_st: list[int] = []
            done_it: list[int] = []
            started: list[int] = []  # (their iteration counts grow by one after the loop)
            solve_l = solve_j.tolist()
            # one job per QP (None: crossed bounds, no QP), its dual warm start its own
            # iterate's, or the slot's last duals (last cycle's candidate in that slot) in this
            # call's scaling (y' = c y / E: each call has its own equilibration), or zeros
            jobs: list[_QPJob | None] = []
            for j in solve_l:
                k = idx_l[j]
                if crossed_l[j]:
                    jobs.append(None)
                    continue
                y0, last = duals[k], struct.last_duals[k]
                if y0 is None and cfg.reuse_duals and last is not None:
                    y0 = last if y_fac is None else last * y_fac
                y0 = np.zeros(struct.m) if y0 is None else y0
                jobs.append((k, q_s[j], lo_s[j], hi_s[j], ax[j], z_all[j], y0))
            recorded = [  # (the primal warm start copied before the solves)
                None
                if job is None
                else {
                    "k": job[0],
                    "q": job[1],
                    "l": job[2],
                    "u": job[3],
                    "Ax": job[4],
                    "Px": px,
                    "x0": job[5].copy(),
                    "y0": job[6],
                    "eps": eps,
                }
                for job in (jobs if self.record_qps else [])
            ]
            # no QP starts after the budget: the candidates from the first late one on stop
            # where they are (MAX_ITER if they got no QP)
            solved, n_started = self._run_qps(
                functools.partial(self._solve_job, struct, eps, px), jobs, deadline
            )
            if n_started < len(solve_l):
                out_of_time = True
                left = idx[solve_l[n_started:]]
                over_budget[left] = True
                active[left] = False
                status[left[iters[left] == 0]] = _MAX_ITER
            for pos in range(n_started):
                j = solve_l[pos]
                k = idx_l[j]
                started.append(k)
                if crossed_l[j]:
                    status[k] = _INFEASIBLE
                    active[k] = False
                    continue
                if self.record_qps:
                    rec = recorded[pos]
                    assert rec is not None
                    self.last_qp.append(rec)
                result = solved[pos]
                assert result is not None
                st, z, y, n_it = result
                done_j.append(j)
                done_st.append(int(st))
                done_it.append(n_it)
                if st in usable and z is not None:
                    z_out[j] = z
                    got[j] = True
                    y_out[j] = y
            iters[started] += 1
            if done_j:
                kd = idx[done_j]
                qp_iters[kd] += done_it
                st_d = np.array(done_st, dtype=np.int64)
                status[kd] = st_d
                active[kd[~got[done_j]]] = False
            # the iterates: non-finite ones end their candidate; an iterate at max_iter is still
            # used (the rollout keeps it dynamically feasible); the last QP's status is reported
            rows = np.flatnonzero(got)
            if rows.size:
                z_finite = np.isfinite(z_out[rows]).all(axis=1)
                bad = idx[rows[~z_finite]]
                status[bad] = _NON_FINITE
                active[bad] = False
                rows = rows[z_finite]
                z_ok = z_out[rows]
                if scale is not None:
                    z_ok *= scale[0]
                kk = idx[rows]
                u_new[kk] = z_ok[:, layout.ns : n_fixed].reshape(rows.size, t_n, NU)
                primals[kk] = z_ok
                has_primal[kk] = True
                for row, slot, st_k in zip(
                    rows.tolist(), kk.tolist(), status[kk].tolist(), strict=True
                ):
                    y = y_out[row]
                    duals[slot] = y
                    # a later call starts from converged duals only (an unconverged QP's
                    # duals can be far off, and ADMM then needs its whole budget again)
                    if y is not None and st_k == _SOLVED:
                        struct.last_duals[slot] = y if y_fac is None else y / y_fac
                    else:
                        struct.last_duals[slot] = None
            # nonlinear rollout of the new inputs, and the linear model's prediction for them
            sel = active[idx]
            upd = idx[sel]
            if upd.size:
                u_cand = u_new[upd]
                u_cand[:, -1, 1] = 0.0
                lin_upd: list[FloatArray] | None = None
                if it < n_iter - 1:  # another QP may follow: linearise about the rollout too
                    s_roll, u_roll, *lin_upd = ks_rollout_linearised(
                        ks0[upd], u_cand, dt, p, v_floor=v_floor, steer_box=True
                    )
                else:
                    s_roll, u_roll = ks_rollout_fast(
                        ks0[upd], u_cand, dt, p, v_floor=v_floor, steer_box=True
                    )
                # the linear prediction for the inputs with the rollout's speed floor applied
                # (it raises an acceleration that would take the speed below the floor, as
                # the QP's hard v >= v_min rows ask): the QP meets those rows, and its dynamics
                # rows, to its tolerance, and a stopped candidate's predicted speed then drifts
                # ~1e-3 m/s below 0 over the horizon, which is not a linearisation error
                u_lin = u_cand
                if v_floor is not None:
                    raised = (u_roll[..., 0] > u_cand[..., 0]) & (
                        s_roll[:, 1:, KSIdx.V] <= v_floor + V_FLOOR_TOL
                    )
                    if raised.any():
                        u_lin = u_cand.copy()
                        u_lin[..., 0][raised] = u_roll[..., 0][raised]
                if sel.all():
                    s_lin = _linear_prediction(ks0[upd], a_mat, b_mat, aff, u_lin)
                else:
                    s_lin = _linear_prediction(ks0[upd], a_mat[sel], b_mat[sel], aff[sel], u_lin)
                # (a_mat / b_mat may be views of lin: written only now)
                if lin_upd is not None:
                    if upd.size == k_n:
                        lin = lin_upd
                    else:
                        for store, new in zip(lin, lin_upd, strict=True):
                            store[upd] = new
                    lin_ok[upd] = True
                else:
                    lin_ok[upd] = False
                res = np.abs(s_lin - s_roll).max(axis=(1, 2))
                s_bar[upd] = s_roll
                u_bar[upd] = u_roll
                residual[upd] = res
                if not (cfg.eps_first is not None and it == 0 and n_iter > 1):
                    # converged: the QP solved and its linearisation holds (after a loose first
                    # QP the next, tight one always follows; after one that OSQP left
                    # inaccurate, the next, warm-started one goes on from its iterate)
                    done = (res < cfg.converged_tol) & (status[upd] == _SOLVED)
                    active[upd[done]] = False

        if copies.size:  # the copies' results (their work counters stay 0)
            src = dup_of[copies]
            for arr in (s_bar, u_bar, status, residual, unchanged, over_budget):
                arr[copies] = arr[src]
            for k, j in zip(copies.tolist(), src.tolist(), strict=True):
                struct.last_duals[k] = struct.last_duals[j]
        # last resort: a rollout that its QPs left beyond the friction circle or v_max (those
        # of an unconverged QP; the rollout's own clipping keeps the other vehicle bounds) is
        # replaced by the rollout of its inputs clipped to every bound step by step; it is not
        # the QP's solution any more, so not SOLVED, and its residual grows by the change
        chk = np.flatnonzero(finite & ~unchanged)
        if chk.size:
            s_chk, u_chk, clip, change = clip_to_vehicle_bounds(
                ks0[chk], s_bar[chk], u_bar[chk], dt, p, v_floor, cfg.repair_tol
            )
            over = chk[clip]
            residual[over] += change[clip]
            s_bar[over], u_bar[over] = s_chk[clip], u_chk[clip]
            clipped[over] = True
        solved_like = (status == _SOLVED) & ((residual > cfg.residual_tol) | clipped)
        status[solved_like] = _INACCURATE
        centre = ks_to_centre_state(s_bar, p)
        controls = np.stack((u_bar[..., 0], s_bar[:, :-1, KSIdx.STEER]), axis=-1)
        # SOLVED also means that the returned trajectory meets the hard constraints (the QP
        # meets its rows only to OSQP's tolerance, and the rollout's clipping, e.g. to the
        # engine limit at the rollout's speed, can move a row beyond its bound)
        sol = np.flatnonzero((status == _SOLVED) & ~unchanged)
        if sol.size:
            excess = solved_excess(constraints, p, centre[sol], controls[sol], dt, a0f)
            status[sol[excess > cfg.repair_tol]] = _INACCURATE
        centre[..., :2] += origin
        centre[..., 2] = wrap_angle(centre[..., 2])
        return SmoothResult(
            states=centre,
            controls=controls,
            status=status,
            dynamics_residual=residual,
            iterations=iters,
            solve_time_s=_now() - t_start,
            qp_iterations=qp_iters,
            unchanged=unchanged,
            clipped=clipped,
            duplicate_of=dup_of,
            over_budget=over_budget,
        )

    def _passes_line(
        self,
        cs: ConstraintSet,
        ks0: FloatArray,
        controls: FloatArray,
        steer0: float,
        dt: float,
        v_floor: float | None,
    ) -> NDArray[np.bool_]:
        """``(K,)`` bool: the rollout of ``controls (K, T, 2)`` (accel, steering angle) from
        ``ks0 (K, 5)`` passes the active stop line of ``cs`` (none without one)."""
        sl = cs.stop_line
        if sl is None or not sl.active:
            return np.zeros(ks0.shape[0], dtype=bool)
        s_nom, _ = ks_rollout_fast(
            ks0,
            self._nominal_inputs(controls, steer0, dt),
            dt,
            self.params,
            v_floor=v_floor,
            steer_box=True,
        )
        return passes_stop_line(sl, ks_to_centre_state(s_nom, self.params)[..., :2])

    def _nominal_inputs(self, controls: FloatArray, steer0: float, dt: float) -> FloatArray:
        """KS inputs ``(K, T, 2)`` (accel, steering rate) that replay ``controls`` (accel,
        angle; non-finite entries as 0): the angles, starting from steer0, as rates, the last
        rate 0 (the angle is held over the last step). Their rollout is the first nominal."""
        base = np.where(np.isfinite(controls), controls, 0.0)
        angles = base[..., 1].copy()
        angles[:, 0] = steer0
        u = np.stack((base[..., 0], steer_rates(angles, dt)), axis=-1)
        u[:, -1, 1] = 0.0
        return u

    def _needs_repair(
        self,
        status: IntArray,
        residual: FloatArray,
        unchanged: NDArray[np.bool_],
        braked: NDArray[np.bool_],
        s_bar: FloatArray,
        u_bar: FloatArray,
        v_floor: float | None,
    ) -> NDArray[np.bool_]:
        """``(K,)`` bool: candidates for a repair iteration (``SmootherConfig.repair_iter``):
        solved by their last QP (not MAX_ITER: a QP that ran out of iterations would likely do
        so again), not unchanged, final residual above ``residual_tol``, and either a rollout
        that breaks a vehicle bound by more than ``repair_tol`` (:func:`vehicle_bound_excess`: the
        others the rollout's clipping keeps) or a first nominal that was braking to the
        active stop line (``braked``: it started far from its solution)."""
        cfg = self.config
        solved = (status == _SOLVED) | (status == _INACCURATE)
        out = solved & ~unchanged & (residual > cfg.residual_tol)
        idx = np.flatnonzero(out & ~braked)
        if idx.size:
            out[idx] = (
                vehicle_bound_excess(s_bar[idx], u_bar[idx], self.params, v_floor) > cfg.repair_tol
            )
        return out

    def _starts_at(self, x0: FloatArray, ref_s: FloatArray) -> NDArray[np.bool_]:
        """``(K,)`` bool: the references ``ref_s (K, T+1, 4)`` start at the centre state ``x0
        (4,)`` within ``skip_ref_tol`` (+1e-9 for the rollout's rear-axle round trip): those
        that do not cannot pass :meth:`_tracks_reference`, whose rollouts start at ``x0``."""
        err = np.abs(ref_s[:, 0] - x0)
        err[:, 2] = np.abs(wrap_angle(ref_s[:, 0, 2] - x0[2]))
        ok: NDArray[np.bool_] = err.max(axis=1) <= self.config.skip_ref_tol + 1e-9
        return ok

    def _tracks_reference(
        self, s_bar: FloatArray, u_bar: FloatArray, ref_s: FloatArray, ref_c: FloatArray
    ) -> NDArray[np.bool_]:
        """``(K,)`` bool: the rollout ``s_bar``/``u_bar`` of the reference inputs reproduces the
        reference states and controls within ``skip_ref_tol`` (first half of the no-correction
        shortcut; :meth:`_rows_met` is the second)."""
        tol = self.config.skip_ref_tol
        cen = ks_to_centre_state(s_bar, self.params)
        err = np.abs(cen - ref_s)
        err[..., 2] = np.abs(wrap_angle(cen[..., 2] - ref_s[..., 2]))
        ok: NDArray[np.bool_] = err.max(axis=(1, 2)) <= tol
        ok &= np.abs(u_bar[..., 0] - ref_c[..., 0]).max(axis=1) <= tol
        ok &= np.abs(s_bar[:, :-1, KSIdx.STEER] - ref_c[..., 1]).max(axis=1) <= tol
        return ok

    def _rows_met(
        self,
        struct: _Structure,
        vals: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        s_bar: FloatArray,
        u_bar: FloatArray,
    ) -> NDArray[np.bool_]:
        """``(K,)`` bool: the nominal (s_bar, u_bar, zero slack), where the linearised rows equal
        the constraint functions, meets every equality row to 1e-9 and every inequality row
        with ``skip_margin`` (so the hard bounds hold and the soft corridor / speed-limit /
        keep-out rows need no slack). A candidate that stands still (speed 0 at states 1..T)
        meets the rows that are linear in the variables themselves (``_Structure.exact_rows``:
        bounds on the inputs, speed and steering angle, jerk) to 1e-9 only: it sits exactly on
        v >= 0, and no QP can move it (the others keep the margin: one that brakes to a stop
        on that row gets the QP's jerk smoothing). With :meth:`_tracks_reference` this is the
        no-correction shortcut: such a candidate is returned unchanged."""
        return _rows_met_kernel(
            vals, lo, hi, np.ascontiguousarray(s_bar), np.ascontiguousarray(u_bar),
            struct.csc_cols, struct.a_csr_order, struct.a_csr_indptr, struct.exact_rows,
            struct.m - struct.n_slack_rows,  # (slack >= 0 rows hold with zero slack)
            self.config.skip_margin,
        )  # fmt: skip

    # ------------------------------------------------------------------ structure

    def _layout(self, t_n: int, cs: ConstraintSet, has_a0: bool = False) -> _Layout:
        return _Layout(
            t=t_n,
            has_jerk=cs.jerk is not None,
            # the friction diamond rows (a +- ay within +-a_max, same ay linearisation) imply
            # |ay| <= a_max: a lateral bound at or above a_max would only add redundant rows
            has_lat=cs.lateral_accel is not None
            and not (cs.friction is not None and cs.lateral_accel.a_lat_max >= cs.friction.a_max),
            has_fric=cs.friction is not None,
            has_corr=cs.corridor is not None,
            has_stop=cs.stop_line is not None and cs.stop_line.active,
            has_keep=cs.keep_out is not None and cs.keep_out.agent_boxes.shape[1] > 0,
            has_term_xy=cs.terminal is not None and cs.terminal.xy is not None,
            has_vlim=cs.speed_limit is not None,
            slots=self.config.keepout_slots,
            has_a0=has_a0,
        )

    def solvers_for(
        self, t_n: int, dt: float, constraints: ConstraintSet, with_accel0: bool = False
    ) -> list[Any]:
        """The cached per-candidate OSQP objects of a structure (for bare-solve benchmarks)."""
        key = (self._layout(t_n, constraints, with_accel0), float(dt))
        return list(self._cache[key].solvers) if key in self._cache else []

    def _structure(self, layout: _Layout, dt: float, k_n: int) -> _Structure:
        key = (layout, float(dt))
        st = self._cache.get(key)
        if st is None:
            st = self._build_structure(layout, dt)
            self._cache[key] = st
        while len(st.solvers) < k_n:
            st.solvers.append(None)  # set up lazily with the first data
            st.last_duals.append(None)
        return st

    def _build_structure(self, layout: _Layout, dt: float) -> _Structure:
        blocks = self._pattern(layout)
        rows, cols, vals, _, _ = blocks.finish()
        m = int(rows.max()) + 1
        coo = sp.coo_matrix(
            (np.arange(rows.size, dtype=np.float64) + 1.0, (rows, cols)), shape=(m, layout.n)
        )
        csc = coo.tocsc()
        csc.sort_indices()
        if csc.nnz != rows.size:
            raise RuntimeError("internal: duplicate entries in the QP pattern")
        perm = (csc.data - 1.0).astype(np.int64)
        inv = np.empty_like(perm)
        inv[perm] = np.arange(perm.size)
        starts = np.cumsum([0] + [r.size for r in blocks.rows])
        block_dest = [inv[a:b] for a, b in zip(starts[:-1], starts[1:], strict=True)]
        template = np.zeros(perm.size)
        for const, dest, a in zip(blocks.const, block_dest, starts[:-1], strict=False):
            if const:
                template[dest] = vals[0, a : a + dest.size]
        a_indices = csc.indices.astype(np.int64)
        p_full = self._p_matrix(layout, dt)
        p_triu = sp.triu(p_full, format="csc")
        p_triu.sort_indices()
        a_csr_order = np.argsort(a_indices, kind="stable").astype(np.int64)
        a_csr_indptr = np.concatenate(([0], np.cumsum(np.bincount(a_indices, minlength=m))))
        n_fixed = layout.ns + NU * layout.t
        varying = np.ones(perm.size, dtype=bool)  # CSC values that change with the nominal
        for const, dest in zip(blocks.const, block_dest, strict=True):
            varying[dest] = not const
        csc_cols = cols[perm]
        per_row = np.bincount(a_indices, weights=varying | (csc_cols >= n_fixed), minlength=m)
        p_triu_cols = np.repeat(np.arange(layout.n), np.diff(p_triu.indptr)).astype(np.int64)
        p_full_cols = np.repeat(np.arange(layout.n), np.diff(p_full.indptr)).astype(np.int64)
        both_cols = np.concatenate((p_full_cols, cols[perm]))
        kkt_col_order = np.argsort(both_cols, kind="stable").astype(np.int64)
        kkt_indptr = np.concatenate(([0], np.cumsum(np.bincount(both_cols, minlength=layout.n))))
        return _Structure(
            layout=layout,
            perm=perm,
            template=template,
            block_const=list(blocks.const),
            block_dest=block_dest,
            csc_cols=csc_cols.astype(np.int64),
            a_indices=a_indices,
            a_indptr=csc.indptr.astype(np.int64),
            m=m,
            p_triu=p_triu,
            p_full=p_full,
            n_slack_rows=layout.n - n_fixed,
            exact_rows=per_row == 0,
            a_csr_order=a_csr_order,
            a_csr_indptr=a_csr_indptr.astype(np.int64),
            p_triu_rows=p_triu.indices.astype(np.int64),
            p_triu_cols=p_triu_cols,
            p_full_rows=p_full.indices.astype(np.int64),
            p_full_cols=p_full_cols,
            kkt_col_order=kkt_col_order,
            kkt_indptr=kkt_indptr.astype(np.int64),
        )

    def _pattern(self, layout: _Layout) -> _Blocks:
        """The pattern-mode blocks (row, col pattern, constant values), built by the same code
        path as the values."""
        t_n = layout.t
        ks0 = np.zeros((1, NX))
        s_bar = np.zeros((1, t_n + 1, NX))
        s_bar[..., KSIdx.V] = 1.0
        u_bar = np.zeros((1, t_n, NU))
        a_mat = np.zeros((1, t_n, NX, NX))
        b_mat = np.zeros((1, t_n, NX, NU))
        aff = np.zeros((1, t_n, NX))
        return self._assemble(layout, None, ks0, s_bar, u_bar, a_mat, b_mat, aff, 0.1, None)

    def _p_matrix(self, layout: _Layout, dt: float) -> sp.csc_matrix:
        cfg = self.config
        t_n = layout.t
        diag = np.zeros(layout.n)
        wf = np.ones(t_n + 1)
        wf[-1] = cfg.terminal_factor
        i = np.arange(1, t_n + 1)
        diag[layout.s(i, KSIdx.X)] = cfg.w_xy * wf[i]
        diag[layout.s(i, KSIdx.Y)] = cfg.w_xy * wf[i]
        diag[layout.s(i, KSIdx.YAW)] = cfg.w_yaw * wf[i]
        diag[layout.s(i, KSIdx.V)] = cfg.w_v * wf[i]
        diag[layout.s(i, KSIdx.STEER)] = cfg.w_steer * wf[i]
        j = np.arange(t_n)
        diag[layout.u(j, 0)] = cfg.w_accel
        diag[layout.u(j, 1)] = cfg.w_rate
        n_sl = layout.n - layout.ns - NU * t_n
        diag[layout.n - n_sl :] = cfg.w_slack_l2
        p = sp.diags(2.0 * diag, format="csc")
        # jerk and steering-acceleration differences: w ((x_i+1 - x_i)/dt)^2
        for w, comp, n_pairs in ((cfg.w_jerk, 0, t_n - 1), (cfg.w_steer_acc, 1, t_n - 2)):
            if w <= 0.0 or n_pairs <= 0:
                continue
            a_idx = layout.u(np.arange(n_pairs), comp)
            b_idx = layout.u(np.arange(1, n_pairs + 1), comp)
            d = sp.coo_matrix(
                (
                    np.concatenate((-np.ones(n_pairs), np.ones(n_pairs))),
                    (np.r_[np.arange(n_pairs), np.arange(n_pairs)], np.r_[a_idx, b_idx]),
                ),
                shape=(n_pairs, layout.n),
            ).tocsc()
            p = p + (2.0 * w / dt**2) * (d.T @ d)
        if layout.has_a0 and cfg.w_jerk > 0.0:
            # first-step jerk against the acceleration applied before the plan
            e0 = np.zeros(layout.n)
            e0[layout.u(0, 0)] = 2.0 * cfg.w_jerk / dt**2
            p = p + sp.diags(e0, format="csc")
        p = sp.csc_matrix(p)
        p.sort_indices()
        return p

    # ------------------------------------------------------------------ data

    def _q(
        self,
        layout: _Layout,
        x0: FloatArray,
        ref_s: FloatArray,
        ref_c: FloatArray,
        struct: _Structure,
        dt: float,
        accel0: float | None,
    ) -> FloatArray:
        """The QPs' linear costs ``(K, n)`` for tracking the references (:func:`_cost_kernel`):
        centre states ``ref_s (K, T+1, 4)`` as KS targets (rear axle, yaw unwrapped along the
        reference and shifted by whole turns to the start's ``x0[2]``, speed, angle; the last
        angle held), accelerations ``ref_c[..., 0]``."""
        cfg = self.config
        t_n = layout.t
        has_a0 = accel0 is not None and layout.has_a0
        a0_term = 2.0 * cfg.w_jerk / dt**2 * accel0 if has_a0 and accel0 is not None else 0.0
        p = struct.p_full
        return _cost_kernel(
            kernel_array(ref_s), kernel_array(ref_c), float(x0[2]), self.params.b, p.indptr,
            p.indices, p.data, layout.n, -2.0 * cfg.w_accel, has_a0, a0_term,
            layout.n - layout.ns - NU * t_n, cfg.w_slack_l1,
        )  # fmt: skip

    def _constraint_values(
        self,
        struct: _Structure,
        cs: ConstraintSet,
        ks0: FloatArray,
        s_bar: FloatArray,
        u_bar: FloatArray,
        a_mat: FloatArray,
        b_mat: FloatArray,
        aff: FloatArray,
        dt: float,
        accel0: float | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Constraint values ``(K, nnz)`` in the solvers' CSC order and bounds ``(K, m)``."""
        blk = self._assemble(
            struct.layout, cs, ks0, s_bar, u_bar, a_mat, b_mat, aff, dt, accel0, struct
        )
        return blk.ax, blk.lo_out, blk.hi_out

    def _assemble(
        self,
        lay: _Layout,
        cs: ConstraintSet | None,
        ks0: FloatArray,
        s_bar: FloatArray,
        u_bar: FloatArray,
        a_mat: FloatArray,
        b_mat: FloatArray,
        aff: FloatArray,
        dt: float,
        accel0: float | None,
        struct: _Structure | None = None,
    ) -> _Blocks:
        """All constraint rows. With ``cs=None`` only the pattern matters (dummy values);
        with ``struct`` the values go straight into its CSC order."""
        k_n = s_bar.shape[0]
        t_n = lay.t
        blk = _Blocks(k_n, struct)
        v_bar = s_bar[..., KSIdx.V]
        d_bar = s_bar[..., KSIdx.STEER]

        # 1. initial state
        ix, ix_vals = _indices(lay)  # row / column patterns (constant per layout)
        blk.add(*ix["init"], 1.0, ks0, ks0, NX)

        # 2.-7. the rows of the vehicle alone (compiled: _vehicle_rows_kernel)
        db = d_bar[:, :-1]
        v_dyn, in_lo, in_hi, st_lo, st_hi, lat_v, lat_lo, lat_hi, fr_v, fr_lo, fr_hi = (
            _vehicle_rows_kernel(
                a_mat, b_mat, v_bar, d_bar, np.tan(db), np.cos(db), self._veh,
                _row_limits(cs, accel0, dt, self.config),
            )
        )  # fmt: skip
        # 2. dynamics: s_i+1 - A s_i - B u_i = c_i (only the structural non-zeros of A, B)
        aff_rows = aff.reshape(k_n, -1)
        blk.add(*ix["dyn"], v_dyn.reshape(k_n, -1), aff_rows, aff_rows, NX * t_n)
        # 3. input bounds (the last steering rate is 0: the angle is held over the last step)
        blk.add(*ix["inputs"], 1.0, in_lo, in_hi, NU * t_n)
        # 4. state bounds on v and delta at states 1..T, within a trust region around the
        # nominal (keeps the linearisation valid for big corrections)
        blk.add(*ix["states"], 1.0, st_lo, st_hi, 2 * t_n)

        # 4b. speed limit (soft: the ego may start above it): v_i - sv_i <= limit_i
        if lay.has_vlim:
            if cs is not None and cs.speed_limit is not None:
                lim = np.broadcast_to(cs.speed_limit.values(t_n + 1)[None, 1:], (k_n, t_n))
            else:
                lim = np.zeros((k_n, t_n))
            blk.add(
                *ix["vlim"],
                ix_vals["vlim"],
                -_INF,
                lim,
                t_n,
            )

        # 5. jerk
        if lay.has_jerk and t_n > 1:
            jl, jh = (cs.jerk.j_min, cs.jerk.j_max) if cs is not None and cs.jerk else (-1, 1)
            blk.add(*ix["jerk"], ix_vals["jerk"], jl * dt, jh * dt, t_n - 1)

        # 6. lateral acceleration bound (linearised, tightened by up to accel_margin)
        if lay.has_lat:
            blk.add(*ix["lat"], lat_v.reshape(k_n, -1), lat_lo, lat_hi, t_n)

        # 7. friction diamond |a| + |ay| <= a_max  as  a +- ay in [-a_max, a_max]
        if lay.has_fric:
            blk.add(
                *ix["fric"],
                fr_v.reshape(k_n, -1),
                fr_lo.reshape(k_n, -1),
                fr_hi.reshape(k_n, -1),
                2 * t_n,
            )

        # 8.-11. the rows on the centre position c = rear + b (cos psi, sin psi), linearised
        # at states 1..T (compiled: _position_rows_kernel): corridor (soft: lo <= d + sc,
        # d - sc <= hi), stop line (hard, linearised arc length: s_bar + t . (c - c_bar) <=
        # s_stop), keep-out (soft: disc-to-box distance (linearised) + sk >= radius + margin),
        # terminal centre position box
        if lay.has_corr or lay.has_stop or lay.has_keep or lay.has_term_xy:
            c_v, c_lo, c_hi, s_v, s_hi, k_v, k_lo, t_v, t_lo, t_hi = self._position_rows(
                lay, cs, ks0, s_bar
            )
            if lay.has_corr:
                blk.add(
                    *ix["corr"],
                    c_v.reshape(k_n, -1),
                    c_lo.reshape(k_n, -1),
                    c_hi.reshape(k_n, -1),
                    2 * t_n,
                )
            if lay.has_stop:
                blk.add(*ix["stop"], s_v.reshape(k_n, -1), -_INF, s_hi, t_n)
            if lay.has_keep:
                n_sl = lay.slots
                blk.add(*ix["keep"], k_v.reshape(k_n, -1), k_lo.reshape(k_n, -1), _INF, t_n * n_sl)
            if lay.has_term_xy:
                blk.add(*ix["term"], t_v, t_lo, t_hi, 2)

        # 12. slack >= 0
        n_slack = lay.n - lay.ns - NU * t_n
        if n_slack:
            blk.add(*ix["slack"], 1.0, 0.0, _INF, n_slack)
        return blk

    def _position_rows(
        self, lay: _Layout, cs: ConstraintSet | None, ks0: FloatArray, s_bar: FloatArray
    ) -> tuple[FloatArray, ...]:
        """The values and bounds of :func:`_position_rows_kernel` for the rows of ``lay`` at
        the nominals ``s_bar (K, T+1, 5)``; without ``cs`` (the pattern) zeros of those
        shapes. The keep-out's agent-box arrays (cos/sin of the yaws, contiguous copies) are
        derived once per call's translated KeepOut (``_boxes_of``)."""
        k_n, t_n = s_bar.shape[0], lay.t
        n_sl = lay.slots
        if cs is None:
            return (
                np.zeros((k_n, t_n, 2, 4)), np.zeros((k_n, t_n, 2)), np.zeros((k_n, t_n, 2)),
                np.zeros((k_n, t_n, 3)), np.zeros((k_n, t_n)),
                np.zeros((k_n, t_n, n_sl, 4)), np.zeros((k_n, t_n, n_sl)),
                np.zeros((k_n, 4)), np.zeros((k_n, 2)), np.zeros((k_n, 2)),
            )  # fmt: skip
        frame = _centres_kernel(s_bar, self.params.b)
        flat = frame[0].reshape(-1, 2)
        corr = _NO_CORRIDOR
        if lay.has_corr:
            co = cs.corridor
            assert co is not None
            s_c, _, _, nrm, foot = project_flat(co.ref_xy, co.frame, flat)
            corr = (s_c, nrm, foot, co.frame.cum, co.right_offset, co.left_offset)
        stop, s_lim = _NO_STOP, 0.0
        if lay.has_stop:
            sl = cs.stop_line
            assert sl is not None
            s_s, _, tang, _, _ = project_flat(sl.ref_xy, sl.frame, flat)
            stop = (s_s, tang)
            # the margin (solver tolerance) never asks for going back: an ego that starts
            # within it of the line (stopped there) may stay or creep up to the line (a
            # limit exactly at the start would leave only v = 0, a set without interior on
            # which ADMM stalls); one already past the line has no feasible QP
            x0c = ks_to_centre_state(ks0[0], self.params)
            s_lim = stop_limit(sl, x0c, self.config.hard_margin)[0]
        keep, keep_par = _NO_AGENTS, (0.0, 0.0, 0.0, n_sl)
        if lay.has_keep:
            ko = cs.keep_out
            assert ko is not None
            offsets, radius = _disc_geometry(ko.ego_length, ko.ego_width)
            if self._boxes_of is None or self._boxes_of[0] is not ko:
                # the agents' boxes at states 1..T (T, M, 5), their yaws' cos / sin and
                # validity: the same for every assembly of a call (kept with the call's
                # KeepOut, so the identity test cannot meet a reused id)
                boxes = np.ascontiguousarray(ko.agent_boxes[1:])
                self._boxes_of = (
                    ko,
                    (boxes, np.cos(boxes[..., 2]), np.sin(boxes[..., 2]),
                     np.ascontiguousarray(ko.valid[1:])),
                )  # fmt: skip
            keep = (*self._boxes_of[1], offsets)
            need = radius + ko.margin
            cfg = self.config
            keep_par = (need, need + cfg.keepout_activation, cfg.keepout_max_push, n_sl)
        term = _NO_TERMINAL
        if lay.has_term_xy:
            assert cs.terminal is not None and cs.terminal.xy is not None
            term = np.array([*cs.terminal.xy, cs.terminal.xy_tol], dtype=np.float64)
        return _position_rows_kernel(
            frame, self.params.b, corr, stop, s_lim, keep, keep_par, term,
            (lay.has_corr, lay.has_stop, lay.has_keep, lay.has_term_xy),
        )  # fmt: skip

    def _run_qps(
        self,
        solve: Callable[[_QPJob], _QPResult],
        jobs: list[_QPJob | None],
        deadline: float | None,
    ) -> tuple[list[_QPResult | None], int]:
        """``solve(job)`` for each job that is not None, in list order, on
        ``SmootherConfig.threads`` threads (this one and ``threads - 1`` pool workers, each
        taking the next job when it is free). A job that is not reached before ``deadline``
        is not started, nor is any after it. Returns the results (None where not run) and
        the number of jobs started (the ones before the first late one; a None job counts as
        started). Each job must touch only its own candidate slot: OSQP releases the GIL
        while it iterates, and the slots' solvers are separate objects, so the results do not
        depend on the threads."""
        n = len(jobs)
        out: list[_QPResult | None] = [None] * n
        threads = min(self.config.threads, n - jobs.count(None))
        if threads <= 1:
            for pos in range(n):
                if deadline is not None and _now() > deadline:
                    return out, pos
                job = jobs[pos]
                if job is not None:
                    out[pos] = solve(job)
            return out, n
        lock = threading.Lock()
        state = [0, n]  # the next position to take, the first late one (n: none)

        def work() -> None:
            while True:
                with lock:  # take positions in order; the deadline is read under the lock
                    pos = state[0]
                    if pos >= state[1]:
                        return
                    if deadline is not None and _now() > deadline:
                        state[1] = pos
                        return
                    state[0] = pos + 1
                job = jobs[pos]
                if job is not None:
                    out[pos] = solve(job)

        if self._pool is None:
            self._pool = ThreadPoolExecutor(
                max_workers=self.config.threads - 1, thread_name_prefix="qp-smoother"
            )
        helpers = [self._pool.submit(work) for _ in range(threads - 1)]
        try:
            work()
        finally:
            futures_wait(helpers)
        for h in helpers:
            h.result()  # a helper's exception, re-raised here
        return out, state[1]

    def _solve_job(
        self, struct: _Structure, eps: float | None, px: FloatArray | None, job: _QPJob
    ) -> _QPResult:
        k, q, lo, hi, ax, z_init, y_init = job
        return self._solve_one(struct, k, q, lo, hi, ax, z_init, y_init, eps, px)

    def _solve_one(
        self,
        struct: _Structure,
        k: int,
        q: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        ax: FloatArray,
        z_init: FloatArray,
        y_init: FloatArray,
        eps: float | None = None,
        px: FloatArray | None = None,
    ) -> tuple[SolveStatus, FloatArray | None, FloatArray | None, int]:
        if self.config.backend == "osqp":
            return self._solve_osqp(struct, k, q, lo, hi, ax, z_init, y_init, eps, px)
        return self._solve_qpsolvers(struct, q, lo, hi, ax, z_init)

    def _solve_osqp(
        self,
        struct: _Structure,
        k: int,
        q: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        ax: FloatArray,
        z_init: FloatArray,
        y_init: FloatArray,
        eps: float | None = None,
        px: FloatArray | None = None,
    ) -> tuple[SolveStatus, FloatArray | None, FloatArray | None, int]:
        """One QP on candidate slot ``k``'s OSQP object; ``px``: P's values (``p_triu``'s
        order) when they differ from the structure's (the equilibrated QP)."""
        solver = struct.solvers[k]
        if solver is None:
            a = sp.csc_matrix(
                (ax, struct.a_indices, struct.a_indptr), shape=(struct.m, struct.layout.n)
            )
            p_mat = struct.p_triu.copy()
            if px is not None:
                p_mat.data = np.array(px, dtype=np.float64)
            solver = new_solver()
            # private copies: osqp 1.x may keep (and scale) the caller's buffers
            solver.setup(
                P=p_mat,
                q=q.copy(),
                A=a.copy(),
                l=lo.copy(),
                u=hi.copy(),
                **self._settings,
            )
            struct.solvers[k] = solver
        else:
            osqp_update(solver, q, lo, hi, ax, px)
        solver.warm_start(x=np.ascontiguousarray(z_init), y=np.ascontiguousarray(y_init))
        if eps is not None:
            solver.update_settings(eps_abs=eps, eps_rel=eps)
        res = solver.solve()
        if eps is not None:
            solver.update_settings(eps_abs=self.config.eps_abs, eps_rel=self.config.eps_rel)
        x, y = osqp_iterate(res)
        return osqp_status(res.info), x, y, int(res.info.iter)

    def _solve_qpsolvers(
        self,
        struct: _Structure,
        q: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        ax: FloatArray,
        z_init: FloatArray,
    ) -> tuple[SolveStatus, FloatArray | None, FloatArray | None, int]:
        return solve_qpsolvers(
            self.config.backend.split(":", 1)[1],
            struct.p_full,
            q,
            sp.csc_matrix(
                (ax, struct.a_indices, struct.a_indptr), shape=(struct.m, struct.layout.n)
            ),
            lo,
            hi,
            z_init,
        )


def solve_qpsolvers(
    name: str,
    p: sp.csc_matrix,
    q: FloatArray,
    a: sp.csc_matrix,
    lo: FloatArray,
    hi: FloatArray,
    z_init: FloatArray | None = None,
) -> tuple[SolveStatus, FloatArray | None, FloatArray | None, int]:
    """Solve ``min 1/2 z'Pz + q'z, lo <= A z <= hi`` through qpsolvers with solver ``name``.

    Rows with ``lo == hi`` become equalities, the finite sides of the others inequalities.
    Every sparse matrix is handed over in canonical form (sorted indices): PIQP through
    qpsolvers returns wrong answers marked solved on unsorted indices.

    Returns:
        status (SOLVED when qpsolvers reports a found solution, else INFEASIBLE; NON_FINITE on
        NaN), the primal solution or None, None (no duals), 0 (iterations not reported).
    """
    import qpsolvers

    a_csr = sp.csr_matrix(a)
    eq = lo == hi
    up = ~eq & np.isfinite(hi)
    dn = ~eq & np.isfinite(lo)
    g = sp.vstack((a_csr[up], -a_csr[dn]), format="csc")
    h = np.concatenate((hi[up], -lo[dn]))
    a_eq = sp.csc_matrix(a_csr[eq])
    p_c = sp.csc_matrix(p)
    for mat in (g, a_eq, p_c):
        mat.sum_duplicates()
        mat.sort_indices()
    problem = qpsolvers.Problem(p_c, q, g, h, a_eq, lo[eq])
    kwargs: dict[str, Any] = {"eps_abs": 1e-8} if name in ("proxqp", "piqp") else {}
    if name == "daqp":  # dense-only solver
        problem = qpsolvers.Problem(p_c.toarray(), q, g.toarray(), h, a_eq.toarray(), lo[eq])
    try:
        sol = qpsolvers.solve_problem(problem, solver=name, initvals=z_init, **kwargs)
    except Exception:  # noqa: BLE001 - a back end failure is a status, never an exception
        return SolveStatus.NON_FINITE, None, None, 0
    if sol.x is None or not sol.found:
        return SolveStatus.INFEASIBLE, None, None, 0
    if not np.all(np.isfinite(sol.x)):
        return SolveStatus.NON_FINITE, None, None, 0
    return SolveStatus.SOLVED, np.asarray(sol.x, dtype=np.float64), None, 0


__all__ = [
    "QPSmoother",
    "SmoothResult",
    "SmootherConfig",
    "shift_controls",
    "solve_qpsolvers",
]


def start_steer_ok(steer0: Any) -> bool:
    """Whether a start steering angle ``steer0`` [rad] can be planned from: finite and inside
    (-pi/2, pi/2), where the KS model's ``tan(delta)`` keeps its sign (an angle beyond the
    vehicle's own limits but inside that is a start beyond a bound, given like any other).
    Both solvers make every candidate NON_FINITE otherwise."""
    return bool(abs(steer0) < 0.5 * np.pi)  # (False for NaN)


def check_call(
    x0: Any,
    steer0: Any,
    ref_states: Any,
    ref_controls: Any,
    dt: Any,
    constraints: Any,
    accel0: Any = None,
    time_budget_s: Any = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The misuse checks of :meth:`QPSmoother.smooth` and :meth:`NLPRefiner.refine` (shared):
    ``(x0, ref_states, ref_controls)`` as float64 arrays; ValueError naming the argument on
    bad shapes or types, a dt that is not a finite scalar > 0, a non-scalar ``steer0`` or
    ``accel0``, a ``time_budget_s`` that is not a scalar >= 0 (NaN included), a constraints
    object that is not a :class:`ConstraintSet` or whose keep-out / speed limit does not have
    T+1 steps. Non-finite values of ``x0``, ``steer0``, the references and ``accel0`` are not
    misuse: they make candidates NON_FINITE."""
    x0a = np.asarray(x0, dtype=np.float64)
    if x0a.shape != (4,):
        raise ValueError(f"x0 must have shape (4,), got {x0a.shape}")
    if np.ndim(steer0) != 0:
        raise ValueError("steer0 must be a scalar [rad]")
    ref_s, ref_c = check_trajectories(ref_states, ref_controls)
    if ref_s.shape[0] < 1:
        raise ValueError("ref_states must hold at least one candidate (K >= 1)")
    if isinstance(dt, bool) or not (
        isinstance(dt, (int, float, np.floating)) and dt > 0.0 and np.isfinite(dt)
    ):
        raise ValueError(f"dt must be a finite scalar > 0, got {dt}")
    if not isinstance(constraints, ConstraintSet):
        raise ValueError(f"constraints must be a ConstraintSet, got {type(constraints)}")
    ko = constraints.keep_out
    if ko is not None and ko.agent_boxes.shape[0] != ref_s.shape[1]:
        raise ValueError(
            f"constraints.keep_out.agent_boxes has {ko.agent_boxes.shape[0]} steps, "
            f"need T+1 = {ref_s.shape[1]}"
        )
    if constraints.speed_limit is not None:
        constraints.speed_limit.values(ref_s.shape[1])  # raises on a bad length
    if accel0 is not None and np.ndim(accel0) != 0:
        raise ValueError("accel0 must be a scalar [m/s^2] or None")
    if time_budget_s is not None and not (np.ndim(time_budget_s) == 0 and time_budget_s >= 0):
        raise ValueError("time_budget_s must be a scalar >= 0 [s] or None")
    return x0a, ref_s, ref_c


def vehicle_bound_excess(
    s_ks: FloatArray, u_ks: FloatArray, params: VehicleParams, v_floor: float | None
) -> FloatArray:
    """``(K,)`` largest violation of the friction circle [m/s^2] and of the vehicle's speed
    bounds [m/s] (``ConstraintSet.from_vehicle``: from 0, or from v_min when there is no speed
    floor, to v_max) by KS rollouts ``s_ks (K, T+1, 5)`` of inputs ``u_ks (K, T, 2)``: the
    vehicle bounds that the rollout's own clipping does not keep. The start's own speed and
    lateral acceleration are not counted (a start beyond a bound is given)."""
    v, steer = s_ks[..., KSIdx.V], s_ks[:, :-1, KSIdx.STEER]
    a_lat = lateral_accel(v[:, :-1], steer, params.wheelbase)
    fric = np.hypot(u_ks[..., 0], a_lat) - params.a_max
    # what the start forces is not the solver's doing: its lateral part and speed are given
    fric[:, 0] = np.hypot(u_ks[:, 0, 0], a_lat[:, 0]) - np.maximum(
        params.a_max, np.abs(a_lat[:, 0])
    )
    v_lo = params.v_min if v_floor is None else 0.0
    speed = np.maximum(v[:, 1:] - params.v_max, v_lo - v[:, 1:])
    return np.maximum(fric.max(axis=1, initial=0.0), speed.max(axis=1, initial=0.0))


@functools.lru_cache(maxsize=16)
def _vehicle_set(params: VehicleParams) -> ConstraintSet:
    return ConstraintSet.from_vehicle(params)


def solved_excess(
    cs: ConstraintSet,
    params: VehicleParams,
    states: FloatArray,
    controls: FloatArray,
    dt: float,
    accel0: float | None,
) -> FloatArray:
    """``(K,)`` :meth:`ConstraintSet.hard_excess` of the centre trajectories ``states (K, T+1,
    4)`` / ``controls (K, T, 2)`` that both solvers return, without the set's bounds that are
    the vehicle's own (those of ``ConstraintSet.from_vehicle(params)``): their rollouts keep
    those to ``repair_tol`` already (the rollout's clipping, :func:`clip_to_vehicle_bounds`).
    A SOLVED result is beyond none of the others by more than ``repair_tol``."""
    own = _vehicle_set(params)
    drop = {
        name: None
        for name in ("speed", "accel", "steer", "steer_rate", "friction")
        if getattr(cs, name) is not None and getattr(cs, name) == getattr(own, name)
    }
    return (cs.with_(**drop) if drop else cs).hard_excess(states, controls, dt, accel0)


def clip_to_vehicle_bounds(
    ks0: FloatArray,
    s_ks: FloatArray,
    u_ks: FloatArray,
    dt: float,
    params: VehicleParams,
    v_floor: float | None,
    tol: float,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_], FloatArray]:
    """The last resort of both solvers for an iterate they did not converge on: a rollout
    ``s_ks (K, T+1, 5)`` of inputs ``u_ks (K, T, 2)`` from ``ks0 (K, 5)`` that breaks the
    friction circle or a speed bound by more than ``tol`` (:func:`vehicle_bound_excess`) is
    replaced by the rollout of its inputs clipped to every vehicle bound step by step
    (``ks_rollout_fast(..., bounded=True)``).

    Returns:
        states ``(K, T+1, 5)`` and inputs ``(K, T, 2)`` (the replaced ones where clipped),
        ``clipped (K,)`` and ``change (K,)``: the largest state change of a replaced rollout
        (0 where not clipped).
    """
    clipped = vehicle_bound_excess(s_ks, u_ks, params, v_floor) > tol
    change = np.zeros(s_ks.shape[0])
    if not clipped.any():
        return s_ks, u_ks, clipped, change
    s_out, u_out = s_ks.copy(), u_ks.copy()
    s_sat, u_sat = ks_rollout_fast(
        ks0[clipped], u_ks[clipped], dt, params, v_floor=v_floor, steer_box=True, bounded=True
    )
    change[clipped] = np.abs(s_sat - s_ks[clipped]).max(axis=(1, 2))
    s_out[clipped], u_out[clipped] = s_sat, u_sat
    return s_out, u_out, clipped, change
