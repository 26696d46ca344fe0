"""CasADi NLP refinement of one candidate: the full nonlinear KS problem with the same constraints.

Multiple shooting over the same RK4 map as :func:`solvers.dynamics.ks_step` (4 sub-steps), the
same cost as :class:`solvers.qp_smoother.QPSmoother` (weights from ``RefinerConfig.weights``),
and the constraints in their exact nonlinear form where they have one:

* hard: inputs (accel, steering rate; the last rate 0), speed and steering-angle bounds,
  the engine limit ``a v <= a_max v_switch`` (exact for v >= 0), the friction circle
  ``a^2 + (v^2 tan(delta)/l)^2 <= a_max^2``, lateral acceleration, jerk, the terminal speed /
  position window, and the stop line (arc length along the line's direction at the warm start);
* soft (slack, exact L1 + L2 penalty): speed limit, corridor (lateral offset of the exact centre
  from the line through the warm start's foot point) and keep-out (the exact disc centres
  against half-planes through the nearest agent-box points of the warm start).

The NLP is built once per structure (T, dt, which constraints) as a CasADi ``nlpsol`` with every
per-cycle quantity a *parameter*; a call only evaluates it (never ``Opti.solve()`` per call).
``sqpmethod`` with ``qrqp`` is the default, ``ipopt`` an option. The time budget is enforced by an
iteration callback that stops the solver (status MAX_ITER) and, for IPOPT, by
``max_wall_time`` as well. An unconverged iterate beyond the vehicle's bounds is returned as
the rollout of its inputs clipped to them (:func:`solvers.qp_smoother.clip_to_vehicle_bounds`,
the smoother's last resort), so either solver's output, NON_FINITE aside, is within them.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from solvers.constraints import ConstraintSet, check_trajectories
from solvers.dynamics import (
    KSIdx,
    VehicleParams,
    centre_state_to_ks,
    centre_to_rear,
    ks_rollout_fast,
    ks_to_centre_state,
    steer_rates,
)
from solvers.geometry import box_closest_point, project_to_polyline, wrap_angle
from solvers.qp_smoother import (
    SmootherConfig,
    SmoothResult,
    _disc_geometry,
    braking_to_line,
    check_call,
    clip_to_vehicle_bounds,
    hold_at_stop_line,
    passes_stop_line,
    solved_excess,
    start_steer_ok,
)
from solvers.status import SolveStatus

FloatArray = NDArray[np.float64]

_BIG = 1e9  # finite stand-in for an absent bound inside parameters


@dataclass(frozen=True, slots=True)
class RefinerConfig:
    """Settings of the NLP refiner."""

    weights: SmootherConfig = field(default_factory=SmootherConfig)  # cost weights (shared)
    solver: str = "sqpmethod"  # "sqpmethod" (with qrqp) or "ipopt"
    max_iter: int = 30  # [-] NLP iterations
    time_budget_s: float = 0.05  # [s] wall-time budget per call
    tol: float = 1e-6  # [-] primal/dual tolerance
    keepout_slots: int = 3  # [-] keep-out half-planes per step
    # sqpmethod: start qrqp's active set from the constraints and bounds that the warm start
    # meets within ``active_tol`` (:func:`initial_multipliers`); None: from no active one
    active_tol: float | None = 1e-4
    # sqpmethod: qrqp's iterations per QP (the budget is checked between SQP iterations only,
    # and each qrqp iteration factorises the KKT system: ~0.3 ms at T = 30)
    qp_max_iter: int = 100
    # sqpmethod's convexification of the Lagrangian Hessian: "regularize", or None for the
    # exact Hessian (see the note in _build)
    convexify: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.weights, SmootherConfig):
            raise ValueError(
                f"RefinerConfig.weights must be a SmootherConfig, got {type(self.weights)}"
            )
        if self.solver not in ("sqpmethod", "ipopt"):
            raise ValueError(
                f"RefinerConfig.solver must be 'sqpmethod' or 'ipopt', got {self.solver!r}"
            )
        for name in ("max_iter", "qp_max_iter", "keepout_slots"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
                raise ValueError(f"RefinerConfig.{name} must be an integer >= 1, got {value!r}")
            object.__setattr__(self, name, int(value))  # (CasADi's options want a Python int)
        if not self.time_budget_s > 0.0:
            raise ValueError("RefinerConfig.time_budget_s must be > 0")
        if not self.tol > 0.0:
            raise ValueError("RefinerConfig.tol must be > 0")
        if self.convexify not in (None, "regularize"):
            raise ValueError(
                f"RefinerConfig.convexify must be None or 'regularize', got {self.convexify!r}"
            )
        if self.active_tol is not None and not self.active_tol >= 0.0:
            raise ValueError("RefinerConfig.active_tol must be >= 0 or None")


class _Budget(ca.Callback):
    """Iteration callback returning 1 (stop) once the wall-time budget is spent."""

    def __init__(self, name: str, nx: int, ng: int, np_: int) -> None:
        ca.Callback.__init__(self)
        self.nx, self.ng, self.np_ = nx, ng, np_
        self.deadline = np.inf
        self.stopped = False
        self.construct(name, {})

    def get_n_in(self) -> int:
        return int(ca.nlpsol_n_out())

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return str(ca.nlpsol_out(i))

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> Any:
        n = ca.nlpsol_out(i)
        if n in ("f",):
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        if n == "lam_p":
            return ca.Sparsity.dense(self.np_)
        return ca.Sparsity(0, 0)

    def eval(self, arg: Any) -> list[int]:
        if time.perf_counter() > self.deadline:
            self.stopped = True
            return [1]
        return [0]


_GUESS_LAM = 1e-8  # magnitude of the initial multipliers that mark a row active for qrqp


def initial_multipliers(
    values: FloatArray, lower: FloatArray, upper: FloatArray, tol: float
) -> FloatArray:
    """Initial multipliers ``(n,)`` that give CasADi's active-set QP solver (qrqp) the rows
    active at a warm start as its first active set: ``+1e-8`` where ``values`` is within
    ``tol`` of (or beyond) ``upper``, ``-1e-8`` where within ``tol`` of ``lower`` (CasADi's
    sign convention: positive for an upper bound), 0 elsewhere and on equality rows (qrqp
    keeps those active anyway). qrqp treats a nonzero multiplier as active; the magnitude is
    too small to change sqpmethod's Lagrangian Hessian or its merit function."""
    lam = np.zeros(values.shape)
    ineq = lower < upper
    lam[ineq & (values <= lower + tol)] = -_GUESS_LAM
    lam[ineq & (values >= upper - tol)] = _GUESS_LAM
    return lam


@dataclass
class _Built:
    solver: Any
    callback: _Budget
    n_x: int
    n_g: int
    lbg: FloatArray
    ubg: FloatArray
    layout: dict[str, Any]
    g_fun: Any  # g(z, p) as a CasADi Function (for the active-set guess)
    slack_fun: Any  # the smallest slacks meeting the soft rows at z's states and inputs


class NLPRefiner:
    """Refine one candidate with the nonlinear problem (see the module docstring).

    Args:
        params: vehicle parameters.
        config: refiner settings.
    """

    def __init__(self, params: VehicleParams, config: RefinerConfig | None = None) -> None:
        self.params = params
        self.config = config if config is not None else RefinerConfig()
        self._cache: dict[tuple[Any, ...], _Built] = {}

    # ------------------------------------------------------------------ public

    def prepare(self, t_n: int, dt: float, constraints: ConstraintSet) -> bool:
        """Build the NLP for ``t_n`` steps of ``dt`` [s] and the constraint types present in
        ``constraints`` ahead of the first :meth:`refine` that needs it (the build, 0.2-0.4
        s at T = 30-40, is otherwise done by that call, outside its time budget). Returns
        whether it built one (False: already built)."""
        if not (isinstance(t_n, int | np.integer) and t_n >= 1):
            raise ValueError(f"prepare: t_n must be an int >= 1, got {t_n!r}")
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"prepare: dt must be finite and > 0, got {dt!r}")
        if not isinstance(constraints, ConstraintSet):
            raise ValueError(
                f"prepare: constraints must be a ConstraintSet, got {type(constraints)}"
            )
        key = self._key(int(t_n), float(dt), constraints)
        if key in self._cache:
            return False
        self._cache[key] = self._build(int(t_n), float(dt), key)
        return True

    def refine(
        self,
        x0: FloatArray,
        steer0: float,
        ref_states: FloatArray,
        ref_controls: FloatArray,
        dt: float,
        constraints: ConstraintSet,
        warm: tuple[FloatArray, FloatArray] | None = None,
        accel0: float | None = None,
        time_budget_s: float | None = None,
    ) -> SmoothResult:
        """Refine ONE candidate (K = 1 arrays), warm-started from ``warm``.

        Args:
            x0: ``(4,)`` centre state; steer0: [rad].
            ref_states: ``(1, T+1, 4)``; ref_controls: ``(1, T, 2)`` (accel, steering angle).
            dt: [s].
            constraints: as for the smoother.
            warm: ``(states (1, T+1, 4), controls (1, T, 2))``, e.g. the smoother's result for
                this candidate; defaults to the reference. Linearised geometry (corridor normals,
                keep-out half-planes, stop-line direction) is taken at the warm trajectory.
            accel0: [m/s^2] the acceleration applied just before this plan, or None. When
                given, the jerk cost also covers the first step, ``w_jerk ((a_0 - accel0) /
                dt)^2``, and a jerk constraint bounds ``(a_0 - accel0) / dt`` as well (the same
                meaning as ``QPSmoother.smooth``'s ``accel0``).
            time_budget_s: [s] wall-time budget of this call, at most the configured one
                (``RefinerConfig.time_budget_s``; None: that one).

        Returns:
            :class:`SmoothResult` with K = 1: states are the KS rollout of the returned controls;
            ``dynamics_residual`` is the NLP's multiple-shooting gap to that rollout (plus the
            change where ``clipped``); ``over_budget``: the time budget stopped the solver.
            Every result but a NON_FINITE one is within the vehicle's bounds (speed, steering
            angle and rate, acceleration with the engine limit, friction circle): an iterate
            beyond them (one the solver did not converge on) comes back as the rollout of its
            inputs clipped to them (``clipped``), as the smoother's last resort does. A solve
            that converged but whose result is beyond a hard constraint (the lines and
            half-planes taken at the warm start, e.g. a stop line on a bend) is solved once
            more from that result, within the budget left, and that one is kept if SOLVED.
        """
        res, converged, deadline = self._refine(
            x0, steer0, ref_states, ref_controls, dt, constraints, warm, accel0, time_budget_s,
            True,
        )  # fmt: skip
        # (converged, not clipped, yet INACCURATE: beyond a hard constraint, see _finish)
        beyond = converged and res.status[0] == SolveStatus.INACCURATE and not res.clipped[0]
        left = deadline - time.perf_counter()
        if not beyond or left <= 0.0:
            return res
        again, _, _ = self._refine(
            x0, steer0, ref_states, ref_controls, dt, constraints,
            (res.states, res.controls), accel0, left, False,
        )  # fmt: skip
        if again.status[0] != SolveStatus.SOLVED:
            return res
        return replace(
            again,
            iterations=again.iterations + res.iterations,
            qp_iterations=again.qp_iterations + res.qp_iterations,
            solve_time_s=res.solve_time_s + again.solve_time_s,
        )

    def _refine(
        self,
        x0: FloatArray,
        steer0: float,
        ref_states: FloatArray,
        ref_controls: FloatArray,
        dt: float,
        constraints: ConstraintSet,
        warm: tuple[FloatArray, FloatArray] | None,
        accel0: float | None,
        time_budget_s: float | None,
        brake_warm: bool,
    ) -> tuple[SmoothResult, bool, float]:
        """:meth:`refine`'s one solve: the result, whether the solver converged (its own
        status SOLVED, before the check of the result against the hard constraints) and the
        call's deadline (``time.perf_counter`` time). ``brake_warm``: a warm start through the
        active stop line is replaced by braking to it (not for the second solve, which is
        linearised at the first one's result on purpose)."""
        t_start = time.perf_counter()
        p = self.params
        # (the smoother's checks: ValueError on misuse)
        x0a, ref_s, ref_c = check_call(
            x0, steer0, ref_states, ref_controls, dt, constraints, accel0, time_budget_s
        )
        if ref_s.shape[0] != 1:
            raise ValueError(f"ref_states must hold exactly one candidate, got K={ref_s.shape[0]}")
        if warm is None:
            warm_s, warm_c = ref_s, ref_c
        else:
            warm_s, warm_c = check_trajectories(*warm)
            if warm_s.shape != ref_s.shape:
                raise ValueError(f"warm states must have shape {ref_s.shape}, got {warm_s.shape}")
        if accel0 is not None and not np.isfinite(accel0):
            failed = self._failed(x0a, steer0, ref_c, dt, SolveStatus.NON_FINITE, t_start)
            return failed, False, t_start
        t_n = ref_c.shape[1]
        arrays = (x0a, ref_s, ref_c, warm_s, warm_c)
        # (a start steering at or beyond +-pi/2 is NON_FINITE, as in the smoother)
        if not (all(np.all(np.isfinite(a)) for a in arrays) and start_steer_ok(steer0)):
            failed = self._failed(x0a, steer0, ref_c, dt, SolveStatus.NON_FINITE, t_start)
            return failed, False, t_start
        # solved in the frame of the start position, as the smoother does (sqpmethod's steps
        # became "too small" for its tolerance at map coordinates of hundreds of metres);
        # results are moved back
        origin = x0a[:2].copy()
        x0a = x0a.copy()
        x0a[:2] = 0.0
        ref_s = ref_s.copy()
        ref_s[..., :2] -= origin
        constraints = constraints.translated(origin)

        key = self._key(t_n, float(dt), constraints)
        built = self._cache.get(key)
        if built is None:
            built = self._build(t_n, float(dt), key)
            self._cache[key] = built
        lay = built.layout

        ks0 = centre_state_to_ks(x0a, np.asarray(float(steer0)), p)
        # warm start: inputs from the warm controls, states = their rollout
        ang = warm_c[0, :, 1].copy()
        ang[0] = steer0
        u_w = np.stack((warm_c[0, :, 0], steer_rates(ang, dt)), axis=-1)[None]
        u_w[:, -1, 1] = 0.0
        s_w, u_w = ks_rollout_fast(ks0[None], u_w, dt, p)
        sl = constraints.stop_line
        if sl is not None and sl.active:
            # as in the smoother: a reference that passes the active stop line is tracked only
            # up to it, and a warm start that passes it is replaced by braking to it with the
            # same steering. The line's row is linearised at the warm start (arc length along
            # its tangent), which beyond the line on a bend is far off, and a reference beyond
            # the line pulls the solution along it: before round 28 a reference through a line
            # on a 15-40 m bend ended up to 15 m past it
            ref_s = hold_at_stop_line(ref_s, sl)[0]
            if brake_warm and passes_stop_line(sl, ks_to_centre_state(s_w, p)[..., :2])[0]:
                a_stop = braking_to_line(constraints, x0a, p, self.config.weights.hard_margin)
                if a_stop is not None:
                    u_w[..., 0] = a_stop
                    s_w, u_w = ks_rollout_fast(ks0[None], u_w, dt, p)
        par = self._parameters(lay, constraints, ks0, x0a, ref_s[0], ref_c[0], s_w[0], dt, accel0)
        x_init = np.concatenate((s_w[0].ravel(), u_w[0].ravel(), np.zeros(lay["n_slack"])))
        lbx, ubx = self._var_bounds(lay, constraints, ks0, s_w[0], dt)
        ubg = self._upper_bounds(built, constraints)
        if np.any(lbx > ubx):
            # bounds that exclude each other (e.g. SpeedBounds above the vehicle's v_max):
            # INFEASIBLE before the solver (CasADi rejects lb > ub), as the smoother; the warm
            # start's rollout, clipped to the vehicle bounds like any unconverged iterate
            infeasible = SolveStatus.INFEASIBLE
            out = self._finish(
                u_w, None, infeasible, 0, False, ks0, dt, constraints, t_start, origin, accel0
            )
            return out, False, t_start
        x_init = np.clip(x_init, lbx, ubx)
        if lay["n_slack"]:
            # slacks that meet the soft rows at the warm start (with zero slacks the keep-out
            # rows, which demand up to keepout_max_push more distance, started violated by
            # up to 1 m, and sqpmethod had to restore feasibility first)
            x_init[lay["ns"] + 2 * t_n :] = np.asarray(built.slack_fun(x_init, par)).ravel()

        # the budget covers the solve; building the NLP (first call per structure) is excluded
        budget = self.config.time_budget_s
        if time_budget_s is not None:
            budget = min(budget, max(float(time_budget_s), 0.0))
        built.callback.deadline = time.perf_counter() + budget
        guess: dict[str, FloatArray] = {}
        tol = self.config.active_tol
        try:
            if tol is not None and self.config.solver == "sqpmethod":
                # qrqp starts from the warm start's active rows instead of none: from none it
                # takes ~50 iterations (a factorisation each) per QP of this problem
                g0 = np.asarray(built.g_fun(x_init, par)).ravel()
                guess = {
                    "lam_g0": initial_multipliers(g0, built.lbg, ubg, tol),
                    "lam_x0": initial_multipliers(x_init, lbx, ubx, tol),
                }
            z, stats, status, stopped = self._solve_nlp(built, x_init, par, lbx, ubx, guess, ubg)
            n_it = int(stats.get("iter_count", 0))
            # the guessed active set can stall sqpmethod on a feasible problem (seen: a
            # reference 0.4 m/s^3 beyond a jerk bound at 3 m/s, INFEASIBLE after 2 iterations,
            # SOLVED in 3 without the guess): once more without it in the budget left, kept
            # only if it solves (an infeasible problem stalls either way and stays INFEASIBLE)
            stalled = "search_direction" in str(stats.get("return_status", "")).lower()
            left = built.callback.deadline - time.perf_counter()
            if guess and stalled and status != SolveStatus.SOLVED and not stopped and left > 0:
                again = self._solve_nlp(built, x_init, par, lbx, ubx, {}, ubg)
                n_it += int(again[1].get("iter_count", 0))
                if again[2] == SolveStatus.SOLVED:
                    z, stats, status, stopped = again
        except RuntimeError:
            failed = self._failed(x0a, steer0, ref_c, dt, SolveStatus.NON_FINITE, t_start)
            return failed, False, t_start
        ns = lay["ns"]
        u = z[ns : ns + 2 * t_n].reshape(1, t_n, 2)
        x_nlp = z[:ns].reshape(1, t_n + 1, 5)
        if status == SolveStatus.NON_FINITE:
            u = u_w
        # the budget stopped it: our callback, or IPOPT's max_wall_time (set to the budget)
        timed_out = stopped or "wall" in str(stats.get("return_status", "")).lower()
        out = self._finish(
            u, x_nlp, status, n_it, timed_out, ks0, dt, constraints, t_start, origin, accel0
        )
        return out, status == SolveStatus.SOLVED, built.callback.deadline

    # ------------------------------------------------------------------ helpers

    def _solve_nlp(
        self,
        built: Any,
        x_init: FloatArray,
        par: FloatArray,
        lbx: FloatArray,
        ubx: FloatArray,
        guess: dict[str, FloatArray],
        ubg: FloatArray,
    ) -> tuple[FloatArray, dict[str, Any], SolveStatus, bool]:
        """One solve from ``x_init``: the iterate, the solver's stats, its status and whether
        the budget's callback stopped it. RuntimeError (CasADi) passes through."""
        built.callback.stopped = False
        sol = built.solver(x0=x_init, p=par, lbx=lbx, ubx=ubx, lbg=built.lbg, ubg=ubg, **guess)
        stats = built.solver.stats()
        z = np.asarray(sol["x"]).ravel()
        g = np.asarray(sol["g"]).ravel()
        violation = float(
            max(
                np.max(np.maximum(built.lbg - g, g - ubg), initial=0.0),
                np.max(np.maximum(lbx - z, z - ubx), initial=0.0),
            )
        )
        stopped = bool(built.callback.stopped)
        return z, stats, self._status(stats, stopped, z, violation, self.config.tol), stopped

    def _finish(
        self,
        u: FloatArray,
        x_nlp: FloatArray | None,
        status: SolveStatus,
        n_it: int,
        timed_out: bool,
        ks0: FloatArray,
        dt: float,
        constraints: ConstraintSet,
        t_start: float,
        origin: FloatArray,
        accel0: float | None,
    ) -> SmoothResult:
        """The result of inputs ``u (1, T, 2)`` (the iterate's, or the warm start's): their
        rollout, clipped to the vehicle bounds unless NON_FINITE; ``x_nlp (1, T+1, 5)``: the
        NLP's states, for the multiple-shooting gap (None: no solve, gap 0). A SOLVED one
        beyond a hard constraint by more than ``repair_tol`` (``ConstraintSet.hard_excess``,
        e.g. within the NLP's tolerance only) is INACCURATE, as in the smoother."""
        p = self.params
        u = u.copy()
        u[:, -1, 1] = 0.0
        v_floor = (
            constraints.speed.v_min
            if constraints.speed is not None and constraints.speed.v_min >= 0.0
            else None
        )
        s_roll, u_roll = ks_rollout_fast(ks0[None], u, dt, p, v_floor=v_floor, steer_box=True)
        resid = 0.0
        if status != SolveStatus.NON_FINITE and x_nlp is not None:
            resid = float(np.abs(x_nlp - s_roll).max())
        clipped = False
        if status != SolveStatus.NON_FINITE:
            # the smoother's last resort, for the same contract: an iterate the solver did not
            # converge on (MAX_ITER, INFEASIBLE) can lie far beyond the friction circle; its
            # rollout is then that of its inputs clipped to every vehicle bound (a solved one
            # meets the exact friction constraint, and is clipped only beyond its tolerance:
            # then INACCURATE)
            s_roll, u_roll, clip, change = clip_to_vehicle_bounds(
                ks0[None], s_roll, u_roll, dt, p, v_floor, self.config.weights.repair_tol
            )
            clipped = bool(clip[0])
            resid += float(change[0])
            if clipped and status == SolveStatus.SOLVED:
                status = SolveStatus.INACCURATE
        if status == SolveStatus.SOLVED:
            centre = ks_to_centre_state(s_roll, p)
            controls = np.stack((u_roll[..., 0], s_roll[:, :-1, KSIdx.STEER]), axis=-1)
            excess = solved_excess(constraints, p, centre, controls, dt, accel0)
            if excess[0] > self.config.weights.repair_tol:
                status = SolveStatus.INACCURATE
        return self._result(
            s_roll, u_roll, status, resid, n_it, t_start, origin, clipped, timed_out
        )

    def _failed(
        self,
        x0: FloatArray,
        steer0: float,
        ref_c: FloatArray,
        dt: float,
        st: SolveStatus,
        t_start: float,
    ) -> SmoothResult:
        p = self.params
        x0f = np.where(np.isfinite(x0), x0, 0.0)
        s0 = float(steer0) if np.isfinite(steer0) else 0.0
        ks0 = centre_state_to_ks(x0f, np.asarray(s0), p)
        t_n = ref_c.shape[1]
        s_roll, u_roll = ks_rollout_fast(ks0[None], np.zeros((1, t_n, 2)), dt, p)
        return self._result(s_roll, u_roll, st, 0.0, 0, t_start)

    def _result(
        self,
        s_roll: FloatArray,
        u_roll: FloatArray,
        st: SolveStatus,
        residual: float,
        iterations: int,
        t_start: float,
        origin: FloatArray | None = None,
        clipped: bool = False,
        over_budget: bool = False,
    ) -> SmoothResult:
        """The K = 1 result of a KS rollout ``s_roll (1, T+1, 5)`` of inputs ``u_roll``, moved
        by ``origin (2,)`` when it was solved in the start frame; ``clipped``: the rollout is
        the clipped one (:func:`~solvers.qp_smoother.clip_to_vehicle_bounds`), ``over_budget``:
        the time budget stopped the solver."""
        centre = ks_to_centre_state(s_roll, self.params)
        if origin is not None:
            centre[..., :2] += origin
        centre[..., 2] = wrap_angle(centre[..., 2])
        controls = np.stack((u_roll[..., 0], s_roll[:, :-1, KSIdx.STEER]), axis=-1)
        return SmoothResult(
            states=centre,
            controls=controls,
            status=np.array([int(st)], dtype=np.int64),
            dynamics_residual=np.array([residual]),
            iterations=np.array([iterations], dtype=np.int64),
            solve_time_s=time.perf_counter() - t_start,
            qp_iterations=np.array([iterations], dtype=np.int64),
            unchanged=np.zeros(1, dtype=bool),
            clipped=np.array([clipped]),
            duplicate_of=np.full(1, -1, dtype=np.int64),
            over_budget=np.array([over_budget]),
        )

    @staticmethod
    def _status(
        stats: dict[str, Any], stopped: bool, z: FloatArray, violation: float, tol: float
    ) -> SolveStatus:
        """SolveStatus of a solve: ``violation`` is the iterate's largest violation of the
        NLP's constraints and variable bounds (dynamics gaps included). A solver that stopped
        for another reason than those named below (e.g. sqpmethod's
        ``Search_Direction_Becomes_Too_Small``, which 1e-12 changes of the warm start can
        bring about on the bench's scenes) returns INACCURATE when its iterate meets the
        constraints to ``10 tol``, else INFEASIBLE."""
        if not np.all(np.isfinite(z)):
            return SolveStatus.NON_FINITE
        if stopped:
            return SolveStatus.MAX_ITER
        text = str(stats.get("return_status", "")).lower()
        if stats.get("success", False):
            return SolveStatus.SOLVED
        if "acceptable" in text:
            return SolveStatus.INACCURATE
        if "infeasib" in text or "restoration" in text:
            return SolveStatus.INFEASIBLE
        if "maximum" in text or "wall" in text or "time" in text or "user" in text:
            return SolveStatus.MAX_ITER
        if "nan" in text or "inf" in text or "invalid" in text:
            return SolveStatus.NON_FINITE
        if violation <= 10.0 * tol:
            return SolveStatus.INACCURATE
        return SolveStatus.INFEASIBLE

    def _key(self, t_n: int, dt: float, cs: ConstraintSet) -> tuple[Any, ...]:
        """Which NLP structure a call needs. The stop line's rows are in every structure,
        neutral when there is no active line (:meth:`_parameters`): a line turns active and
        inactive within a run (at every signalised intersection), and each change would
        otherwise build another NLP (0.2-0.5 s) in that cycle. Rows with slack variables (the
        keep-out, the speed limit) and the lateral-acceleration row stay in the key: neutral,
        they changed sqpmethod's path (a slack at its bound needs a multiplier the warm start
        does not give: a straight reference stalled INACCURATE instead of SOLVED in 0
        iterations; the neutral lateral row stalled one of the bench's 18 candidates)."""
        return (
            t_n,
            dt,
            cs.jerk is not None,
            cs.lateral_accel is not None,
            cs.friction is not None,
            cs.corridor is not None,
            cs.keep_out is not None and cs.keep_out.agent_boxes.shape[1] > 0,
            cs.terminal is not None and cs.terminal.xy is not None,
            cs.speed_limit is not None,
        )

    def _build(self, t_n: int, dt: float, key: tuple[Any, ...]) -> _Built:
        (_, _, has_jerk, has_lat, has_fric, has_corr, has_keep, has_txy, has_vlim) = key
        p = self.params
        w = self.config.weights
        n_slots = self.config.keepout_slots
        l_wb = p.wheelbase
        # one RK4 step (4 sub-steps), as ks_step
        xs = ca.SX.sym("x", 5)
        us = ca.SX.sym("u", 2)

        def f(x: Any) -> Any:
            return ca.vertcat(
                x[3] * ca.cos(x[2]),
                x[3] * ca.sin(x[2]),
                x[3] * ca.tan(x[4]) / l_wb,
                us[0],
                us[1],
            )

        h = dt / 4
        xn = xs
        for _ in range(4):
            k1 = f(xn)
            k2 = f(xn + 0.5 * h * k1)
            k3 = f(xn + 0.5 * h * k2)
            k4 = f(xn + h * k3)
            xn = xn + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        step = ca.Function("step", [xs, us], [xn]).map(t_n)

        ns = 5 * (t_n + 1)
        n_corr = t_n if has_corr else 0
        n_keep = t_n if has_keep else 0
        n_vlim = t_n if has_vlim else 0
        n_slack = n_corr + n_keep + n_vlim
        z = ca.SX.sym("z", ns + 2 * t_n + n_slack)
        X = ca.reshape(z[:ns], 5, t_n + 1)  # column i = state i
        U = ca.reshape(z[ns : ns + 2 * t_n], 2, t_n)
        sl = z[ns + 2 * t_n :]
        sc, sk, sv = sl[:n_corr], sl[n_corr : n_corr + n_keep], sl[n_corr + n_keep :]

        # parameters
        pars: dict[str, Any] = {
            "ref": ca.SX.sym("ref", 5, t_n + 1),
            "aref": ca.SX.sym("aref", t_n),
            # [accel0, on (1/0), jerk0_min, jerk0_max]: continuity with the previous input
            "a0": ca.SX.sym("a0", 4),
        }
        if has_vlim:
            pars["vlim"] = ca.SX.sym("vlim", t_n)
        if has_corr:
            pars["cn"] = ca.SX.sym("cn", 2, t_n)
            pars["cf"] = ca.SX.sym("cf", t_n)
            pars["clo"] = ca.SX.sym("clo", t_n)
            pars["chi"] = ca.SX.sym("chi", t_n)
        pars["st"] = ca.SX.sym("st", 2, t_n)  # (every structure: see _key)
        pars["sc"] = ca.SX.sym("sc", t_n)  # s ~ t . c + sc <= s_stop
        if has_keep:
            pars["kn"] = ca.SX.sym("kn", 2, t_n * n_slots)
            pars["klev"] = ca.SX.sym("klev", t_n * n_slots)
            pars["krhs"] = ca.SX.sym("krhs", t_n * n_slots)
        if has_jerk:
            pars["jerk"] = ca.SX.sym("jerk", 2)
        if has_lat:
            pars["alat"] = ca.SX.sym("alat", 1)
        if has_fric:
            pars["amax"] = ca.SX.sym("amax", 1)
        if has_txy:
            pars["txy"] = ca.SX.sym("txy", 2)
            pars["ttol"] = ca.SX.sym("ttol", 1)
        pvec = ca.vertcat(*[ca.vec(v) for v in pars.values()])
        sizes = {k: int(v.numel()) for k, v in pars.items()}

        # cost
        ref = pars["ref"]
        wf = np.ones(t_n + 1)
        wf[-1] = w.terminal_factor
        wv = ca.DM(np.array([w.w_xy, w.w_xy, w.w_yaw, w.w_v, w.w_steer]))
        err = X[:, 1:] - ref[:, 1:]
        cost = 0
        for i in range(t_n):
            cost += wf[i + 1] * ca.dot(wv, err[:, i] ** 2)
        cost += w.w_accel * ca.sumsqr(U[0, :].T - pars["aref"]) + w.w_rate * ca.sumsqr(U[1, :])
        if t_n > 1:
            cost += w.w_jerk / dt**2 * ca.sumsqr(ca.diff(U[0, :].T))
        a0 = pars["a0"]
        cost += a0[1] * w.w_jerk / dt**2 * (U[0, 0] - a0[0]) ** 2
        if t_n > 2:
            cost += w.w_steer_acc / dt**2 * ca.sumsqr(ca.diff(U[1, : t_n - 1].T))
        if n_slack:
            cost += w.w_slack_l2 * ca.sumsqr(sl) + w.w_slack_l1 * ca.sum1(sl)

        g: list[Any] = []
        lbg: list[FloatArray] = []
        ubg: list[FloatArray] = []

        def add(expr: Any, lo: Any, hi: Any) -> None:
            n = int(expr.numel())
            g.append(ca.vec(expr))
            lbg.append(np.broadcast_to(np.asarray(lo, dtype=np.float64), (n,)).copy())
            ubg.append(np.broadcast_to(np.asarray(hi, dtype=np.float64), (n,)).copy())

        add(X[:, 1:] - step(X[:, :-1], U), 0.0, 0.0)
        v_st, d_st = X[3, :-1], X[4, :-1]
        # engine limit a v <= a_max v_switch (with a <= a_max a bound: exact for v >= 0); the
        # bound is the vehicle's here, a tighter AccelBounds' per call (_upper_bounds)
        eng_at = sum(b.size for b in ubg)
        add(U[0, :] * v_st, -np.inf, p.a_max * p.v_switch)
        ay = v_st**2 * ca.tan(d_st) / l_wb
        if has_fric:
            add(U[0, :] ** 2 + ay**2 - pars["amax"] ** 2, -np.inf, 0.0)
        if has_lat:
            add(ay**2 - pars["alat"] ** 2, -np.inf, 0.0)
        if has_jerk and t_n > 1:
            jd = ca.diff(U[0, :].T) / dt
            add(jd - pars["jerk"][0], 0.0, np.inf)
            add(jd - pars["jerk"][1], -np.inf, 0.0)
        if has_jerk:
            j0 = (U[0, 0] - a0[0]) / dt
            add(j0 - a0[2], 0.0, np.inf)
            add(j0 - a0[3], -np.inf, 0.0)
        cen = X[0:2, 1:] + p.b * ca.vertcat(ca.cos(X[2, 1:]), ca.sin(X[2, 1:]))
        # the smallest slacks that meet the soft rows at given states and inputs (the start
        # point's slacks: see refine), in the order of ``sl``
        need: dict[str, Any] = {}
        if has_vlim:
            add(X[3, 1:].T - sv - pars["vlim"], -np.inf, 0.0)
            need["v"] = ca.fmax(0.0, X[3, 1:].T - pars["vlim"])
        if has_corr:
            d = ca.sum1(pars["cn"] * cen).T - pars["cf"]
            add(d + sc - pars["clo"], 0.0, np.inf)
            add(d - sc - pars["chi"], -np.inf, 0.0)
            need["c"] = ca.fmax(0.0, ca.fmax(pars["clo"] - d, d - pars["chi"]))
        add(ca.sum1(pars["st"] * cen).T + pars["sc"], -np.inf, 0.0)
        if has_keep:
            heading = ca.vertcat(ca.cos(X[2, 1:]), ca.sin(X[2, 1:]))
            rear = X[0:2, 1:]
            cols = []
            deficit = ca.DM.zeros(t_n)
            for j in range(n_slots):
                idx = list(range(j, t_n * n_slots, n_slots))
                lev = pars["klev"][idx].T
                disc = rear + ca.repmat(lev, 2, 1) * heading
                kn = pars["kn"][:, idx]
                gap = ca.sum1(kn * disc).T - pars["krhs"][idx]
                cols.append(gap + sk)
                deficit = ca.fmax(deficit, -gap)
            add(ca.vertcat(*cols), 0.0, np.inf)
            need["k"] = deficit
        if has_txy:
            c_t = cen[:, -1]
            add(c_t - pars["txy"] + pars["ttol"], 0.0, np.inf)
            add(c_t - pars["txy"] - pars["ttol"], -np.inf, 0.0)

        nlp = {"x": z, "f": cost, "g": ca.vertcat(*g), "p": pvec}
        n_g = int(nlp["g"].numel())
        cb = _Budget(
            f"budget_{id(self)}_{len(self._cache)}", int(z.numel()), n_g, int(pvec.numel())
        )
        cfg = self.config
        opts: dict[str, Any] = {
            "print_time": False,
            "iteration_callback": cb,
            "error_on_fail": False,
        }
        if cfg.solver == "sqpmethod":
            opts.update(
                {
                    "qpsol": "qrqp",
                    "qpsol_options": {
                        "print_iter": False,
                        "print_header": False,
                        "error_on_fail": False,
                        "max_iter": cfg.qp_max_iter,
                    },
                    "print_header": False,
                    "print_iteration": False,
                    "print_status": False,
                    "max_iter": cfg.max_iter,
                    "tol_pr": cfg.tol,
                    "tol_du": cfg.tol,
                }
            )
            # no convexification by default: "regularize" (a Gershgorin bound of the
            # Hessian) damped every step here and sqpmethod converged linearly (16 of the
            # bench's 18 candidates in 208 iterations; without it all 18 in 50, to 1e-7 of
            # IPOPT's optimum)
            if cfg.convexify is not None:
                opts["convexify_strategy"] = cfg.convexify
        else:
            opts.update(
                {
                    "ipopt.print_level": 0,
                    "ipopt.sb": "yes",
                    "ipopt.max_iter": cfg.max_iter * 10,
                    "ipopt.tol": cfg.tol,
                    "ipopt.max_wall_time": cfg.time_budget_s,
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.mu_init": 1e-3,
                }
            )
        solver = ca.nlpsol(f"refiner_{cfg.solver}", cfg.solver, nlp, opts)
        layout = {
            "ns": ns,
            "t": t_n,
            "n_slack": n_slack,
            "sizes": sizes,
            "slots": n_slots,
            "n_corr": n_corr,
            "n_keep": n_keep,
            "n_vlim": n_vlim,
            "eng_rows": slice(eng_at, eng_at + t_n),
        }
        return _Built(
            solver,
            cb,
            int(z.numel()),
            n_g,
            np.concatenate(lbg),
            np.concatenate(ubg),
            layout,
            ca.Function("g", [z, pvec], [nlp["g"]]),
            ca.Function("slack0", [z, pvec], [ca.vertcat(*[need[k] for k in "ckv" if k in need])]),
        )

    def _parameters(
        self,
        lay: dict[str, Any],
        cs: ConstraintSet,
        ks0: FloatArray,
        x0: FloatArray,
        ref_s: FloatArray,
        ref_c: FloatArray,
        s_w: FloatArray,
        dt: float,
        accel0: float | None = None,
    ) -> FloatArray:
        p = self.params
        t_n = lay["t"]
        yaw = np.unwrap(ref_s[:, 2])
        yaw += 2.0 * np.pi * np.round((x0[2] - yaw[0]) / (2.0 * np.pi))
        rear = centre_to_rear(ref_s[:, :2], ref_s[:, 2], p.b)
        steer = np.concatenate((ref_c[:, 1], ref_c[-1:, 1]))
        ref = np.stack((rear[:, 0], rear[:, 1], yaw, ref_s[:, 3], steer))  # (5, T+1)
        vals: dict[str, FloatArray] = {"ref": ref, "aref": ref_c[:, 0]}
        if accel0 is None or cs.jerk is None:
            j0 = (-_BIG, _BIG)
        else:
            j0 = (cs.jerk.j_min, cs.jerk.j_max)
        vals["a0"] = np.array([accel0 or 0.0, float(accel0 is not None), *j0])
        sizes = lay["sizes"]
        psi = s_w[1:, 2]
        cen_w = s_w[1:, :2] + p.b * np.stack((np.cos(psi), np.sin(psi)), axis=-1)
        if "vlim" in sizes:
            assert cs.speed_limit is not None
            vals["vlim"] = cs.speed_limit.values(t_n + 1)[1:]
        if "cn" in sizes:
            assert cs.corridor is not None
            lo, hi, proj = cs.corridor.bounds_at(cen_w)
            vals["cn"] = proj.normal.T
            vals["cf"] = np.sum(proj.normal * proj.foot, axis=-1)
            vals["clo"], vals["chi"] = lo, hi
        # (the stop line's rows are in every structure, see _key: neutral without an active one)
        if cs.stop_line is not None and cs.stop_line.active:
            proj = project_to_polyline(cs.stop_line.ref_xy, cen_w, cs.stop_line.frame)
            vals["st"] = proj.tangent.T
            vals["sc"] = proj.s - np.sum(proj.tangent * cen_w, axis=-1) - cs.stop_line.s_stop
        else:  # 0 . c - BIG <= 0
            vals["st"] = np.zeros((2, t_n))
            vals["sc"] = np.full(t_n, -_BIG)
        if "kn" in sizes:
            vals.update(self._keepout_params(cs, s_w, lay["slots"]))
        if "jerk" in sizes:
            assert cs.jerk is not None
            vals["jerk"] = np.array([cs.jerk.j_min, cs.jerk.j_max])
        if "alat" in sizes:
            assert cs.lateral_accel is not None
            vals["alat"] = np.array([cs.lateral_accel.a_lat_max])
        if "amax" in sizes:
            assert cs.friction is not None
            vals["amax"] = np.array([cs.friction.a_max])
        if "txy" in sizes:
            assert cs.terminal is not None and cs.terminal.xy is not None
            vals["txy"] = np.asarray(cs.terminal.xy, dtype=np.float64)
            vals["ttol"] = np.array([cs.terminal.xy_tol])
        # CasADi vec() is column-major
        vec = np.concatenate([np.asarray(vals[k]).reshape(-1, order="F") for k in sizes])
        # an infinite bound (JerkBounds(-inf, j), SpeedLimit entries, LateralAccelBound,
        # FrictionCircle, Terminal.xy_tol: "no bound") becomes the finite stand-in of an
        # absent one: inf in a row gave inf - inf, and CasADi stopped at the first evaluation
        return np.clip(vec, -_BIG, _BIG)

    def _upper_bounds(self, built: _Built, cs: ConstraintSet) -> FloatArray:
        """The rows' upper bounds for ``cs``: the structure's, with the engine limit's rows at
        a tighter ``AccelBounds``' ``a_max v_switch`` (before round 28 only the vehicle's was
        imposed: ``AccelBounds(-2.9, 4.65, v_switch=7.319)`` let a refined 2.2 m/s^2 at 37.9
        m/s through as SOLVED, where 0.9 is allowed)."""
        acc = cs.accel
        if acc is None or acc.v_switch is None:
            return built.ubg
        eng = acc.a_max * acc.v_switch
        # (a_max <= 0: the bound a <= a_max alone is the tighter one)
        if not 0.0 < eng < self.params.a_max * self.params.v_switch:
            return built.ubg
        ubg = built.ubg.copy()
        ubg[built.layout["eng_rows"]] = eng
        return ubg

    def _keepout_params(self, cs: ConstraintSet, s_w: FloatArray, n_slots: int) -> dict[str, Any]:
        ko = cs.keep_out
        assert ko is not None
        p = self.params
        psi = s_w[1:, 2]
        t_n = psi.shape[0]
        offsets, radius = _disc_geometry(ko.ego_length, ko.ego_width)
        heading = np.stack((np.cos(psi), np.sin(psi)), axis=-1)
        cen = s_w[1:, :2] + p.b * heading
        discs = cen[:, None, :] + offsets[None, :, None] * heading[:, None, :]  # (T, 3, 2)
        boxes = ko.agent_boxes[1:]
        valid = ko.valid[1:]
        m_n = boxes.shape[1]
        dist, nrm, foot = box_closest_point(discs[:, :, None, :], boxes[:, None, :, :])
        dist = np.where(valid[:, None, :], dist, np.inf).reshape(t_n, 3 * m_n)
        n_take = min(n_slots, 3 * m_n)
        pick = np.argsort(dist, axis=-1)[:, :n_take]
        d_pick = np.take_along_axis(dist, pick, axis=-1)
        nrm_p = np.take_along_axis(nrm.reshape(t_n, 3 * m_n, 2), pick[..., None], axis=1)
        foot_p = np.take_along_axis(foot.reshape(t_n, 3 * m_n, 2), pick[..., None], axis=1)
        need = radius + ko.margin
        act = d_pick < need + self.config.weights.keepout_activation
        push = self.config.weights.keepout_max_push
        rhs = np.sum(nrm_p * foot_p, axis=-1) + np.minimum(need, d_pick + push)
        lev = p.b + offsets[pick // m_n]
        kn = np.where(act[..., None], nrm_p, 0.0)
        rhs = np.where(act, rhs, -_BIG)
        if n_take < n_slots:
            pad = n_slots - n_take
            kn = np.concatenate((kn, np.zeros((t_n, pad, 2))), axis=1)
            rhs = np.concatenate((rhs, np.full((t_n, pad), -_BIG)), axis=1)
            lev = np.concatenate((lev, np.zeros((t_n, pad))), axis=1)
        # slot-major within each step: index i * n_slots + j
        return {
            "kn": kn.reshape(t_n * n_slots, 2).T,
            "klev": lev.reshape(-1),
            "krhs": rhs.reshape(-1),
        }

    def _var_bounds(
        self, lay: dict[str, Any], cs: ConstraintSet, ks0: FloatArray, s_w: FloatArray, dt: float
    ) -> tuple[FloatArray, FloatArray]:
        p = self.params
        t_n = lay["t"]
        xlo = np.full((t_n + 1, 5), -np.inf)
        xhi = np.full((t_n + 1, 5), np.inf)
        xlo[0] = xhi[0] = ks0
        v_lo, v_hi = p.v_min, p.v_max
        d_lo, d_hi = p.steer_min, p.steer_max
        if cs.speed is not None:
            v_lo, v_hi = max(v_lo, cs.speed.v_min), min(v_hi, cs.speed.v_max)
        if cs.steer is not None:
            d_lo, d_hi = max(d_lo, cs.steer.steer_min), min(d_hi, cs.steer.steer_max)
        xlo[1:, 3], xhi[1:, 3] = v_lo, v_hi
        xlo[1:, 4], xhi[1:, 4] = d_lo, d_hi
        if cs.terminal is not None:
            xlo[-1, 3] = max(xlo[-1, 3], cs.terminal.v_min)
            xhi[-1, 3] = min(xhi[-1, 3], cs.terminal.v_max)
        a_lo, a_hi = -p.a_max, p.a_max
        r_lo, r_hi = p.steer_rate_min, p.steer_rate_max
        if cs.accel is not None:
            a_lo, a_hi = max(a_lo, cs.accel.a_min), min(a_hi, cs.accel.a_max)
        if cs.steer_rate is not None:
            r_lo, r_hi = max(r_lo, cs.steer_rate.rate_min), min(r_hi, cs.steer_rate.rate_max)
        ulo = np.tile([a_lo, r_lo], (t_n, 1))
        uhi = np.tile([a_hi, r_hi], (t_n, 1))
        ulo[-1, 1] = uhi[-1, 1] = 0.0
        slo = np.zeros(lay["n_slack"])
        shi = np.full(lay["n_slack"], np.inf)
        # CasADi stores X column-major as (5, T+1): state i occupies z[5 i : 5 i + 5]
        lbx = np.concatenate((xlo.ravel(), ulo.ravel(), slo))
        ubx = np.concatenate((xhi.ravel(), uhi.ravel(), shi))
        return lbx, ubx
