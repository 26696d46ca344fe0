"""NLP refiner: agrees with the smoother on easy cases, statuses, built once; the issue's solver
cases (straight, curvature limit, random feasible references, infeasible) for both solvers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from solvers.constraints import (
    AccelBounds,
    ConstraintSet,
    JerkBounds,
    LateralAccelBound,
    StopLine,
)
from solvers.dynamics import VehicleParams, centre_state_to_ks, ks_rollout, ks_to_centre_state
from solvers.geometry import project_to_polyline, wrap_angle
from solvers.nlp_refiner import NLPRefiner, RefinerConfig
from solvers.qp_smoother import QPSmoother, SmootherConfig, SmoothResult
from solvers.status import SolveStatus
from tests.solvers.cases import feasible_reference
from tests.solvers.test_qp_smoother import assert_hard_bounds, rollout_of, straight

P = VehicleParams()
DT = 0.1


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
def test_refines_to_the_qp_optimum(solver: str) -> None:
    x0, s0, ref_s, ref_c = feasible_reference(2, k=1, t=20, v0=10.0)
    cs = ConstraintSet.from_vehicle(P)
    # the QP optimum itself (not the shortcut that returns an already feasible reference)
    cfg = SmootherConfig(n_sqp_iter=4, eps_abs=1e-7, eps_rel=1e-7, skip_feasible=False)
    qp = QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs)
    ref = NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=5.0, tol=1e-8))
    out = ref.refine(x0, s0, ref_s, ref_c, DT, cs, warm=(qp.states, qp.controls))
    assert out.status[0] == SolveStatus.SOLVED
    assert out.dynamics_residual[0] < 1e-6
    # without friction-diamond or keep-out linearisation the two solve the same problem
    np.testing.assert_allclose(out.states, qp.states, atol=1e-3)
    assert len(ref._cache) == 1
    out2 = ref.refine(x0, s0, ref_s, ref_c, DT, cs, warm=(qp.states, qp.controls))
    assert len(ref._cache) == 1 and out2.status[0] == SolveStatus.SOLVED


def test_infeasible_and_budget_statuses() -> None:
    x0 = np.array([0.0, 0.0, 0.0, 25.0])
    t = 20
    ref_s = np.zeros((1, t + 1, 4))
    ref_s[0, :, 0] = np.arange(t + 1) * 2.5
    ref_s[0, :, 3] = 25.0
    ref_c = np.zeros((1, t, 2))
    lane = np.array([[0.0, 0.0], [100.0, 0.0]])
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, 5.0))
    out = NLPRefiner(P, RefinerConfig(time_budget_s=5.0)).refine(x0, 0.0, ref_s, ref_c, DT, cs)
    assert out.status[0] in (SolveStatus.INFEASIBLE, SolveStatus.MAX_ITER)
    assert np.all(np.isfinite(out.states))
    tiny = NLPRefiner(P, RefinerConfig(time_budget_s=1e-6, max_iter=50))
    out = tiny.refine(x0, 0.0, ref_s, ref_c, DT, ConstraintSet.from_vehicle(P))
    assert out.status[0] in (SolveStatus.MAX_ITER, SolveStatus.SOLVED)


def test_misuse() -> None:
    x0, s0, ref_s, ref_c = feasible_reference(2, k=2, t=10)
    with pytest.raises(ValueError, match="one candidate"):
        NLPRefiner(P).refine(x0, s0, ref_s, ref_c, DT, ConstraintSet.from_vehicle(P))
    with pytest.raises(ValueError, match="solver"):
        RefinerConfig(solver="snopt")


def test_accel0_continuity_and_first_step_jerk_bound() -> None:
    from solvers.constraints import JerkBounds

    x0, s0, ref_s, ref_c = feasible_reference(3, k=1, t=20, v0=10.0)
    cs = ConstraintSet.from_vehicle(P)
    cfg = RefinerConfig(
        weights=SmootherConfig(w_jerk=1.0), solver="ipopt", time_budget_s=5.0, tol=1e-8
    )
    ref = NLPRefiner(P, cfg)
    a_ref0 = float(ref_c[0, 0, 0])
    free = ref.refine(x0, s0, ref_s, ref_c, DT, cs)
    # accel0=None is the same problem as before: the first input stays near the reference
    assert free.status[0] == SolveStatus.SOLVED
    pulled = ref.refine(x0, s0, ref_s, ref_c, DT, cs, accel0=a_ref0 - 4.0)
    assert pulled.status[0] == SolveStatus.SOLVED
    # the continuity term pulls a_0 towards accel0
    assert pulled.controls[0, 0, 0] < free.controls[0, 0, 0] - 0.1
    # with a jerk bound, (a_0 - accel0) / dt stays within it
    bounded = cs.with_(jerk=JerkBounds(-5.0, 5.0))
    out = ref.refine(x0, s0, ref_s, ref_c, DT, bounded, accel0=a_ref0 - 4.0)
    assert out.status[0] == SolveStatus.SOLVED
    assert (out.controls[0, 0, 0] - (a_ref0 - 4.0)) / DT <= 5.0 + 1e-4
    assert ref.refine(x0, s0, ref_s, ref_c, DT, cs, accel0=float("nan")).status[0] == (
        SolveStatus.NON_FINITE
    )


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
def test_the_sets_own_engine_limit_holds(solver: str) -> None:
    # AccelBounds with v_switch tighter than the vehicle's: a <= 4.65 * 7.319 / v above
    # 7.319 m/s, 0.9 m/s^2 at 37.9 m/s. Before round 28 the refiner imposed the vehicle's
    # engine limit only (11.5 * 7.319 / v = 2.2 m/s^2 there) and returned SOLVED 1.3 beyond
    # (found by a random probe of the public API)
    v0, t = 37.9, 10
    x0 = np.array([0.0, 0.0, 0.0, v0])
    x = v0 * np.arange(t + 1) * DT + 0.5 * 2.0 * (np.arange(t + 1) * DT) ** 2
    v = v0 + 2.0 * np.arange(t + 1) * DT  # the reference accelerates at 2 m/s^2
    ref_s = np.stack((x, np.zeros(t + 1), np.zeros(t + 1), v), axis=-1)[None]
    ref_c = np.stack((np.full(t, 2.0), np.zeros(t)), axis=-1)[None]
    acc = AccelBounds(-2.9, 4.65, v_switch=7.319)
    cs = ConstraintSet.from_vehicle(P).with_(accel=acc)
    res = NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=5.0)).refine(
        x0, 0.0, ref_s, ref_c, DT, cs
    )
    assert res.status[0] == SolveStatus.SOLVED
    limit = acc.upper(res.states[0, :-1, 3])
    assert np.all(res.controls[0, :, 0] <= limit + 1e-6), res.controls[0, :, 0] - limit
    assert res.controls[0, 0, 0] > 0.8  # on the limit, not below it
    assert cs.hard_excess(res.states, res.controls, DT)[0] <= 1e-4


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
@pytest.mark.parametrize(
    ("radius", "v0", "dt", "s_stop"), [(15.0, 8.0, 0.1, 30.0), (25.0, 12.0, 0.5, 20.0)]
)
def test_a_stop_line_on_a_bend_holds(
    solver: str, radius: float, v0: float, dt: float, s_stop: float
) -> None:
    # a reference through an active stop line on a bend, the refiner warm-started from it.
    # The line's row is the arc length linearised at the warm start. Until round 28 the
    # refiner linearised at the reference itself, far round the bend beyond the line, and
    # tracked it there: SOLVED results up to 15 m past the line. Now, as in
    # the smoother, the reference is held at the line, a warm start through it brakes to it,
    # and a converged result still beyond it (the linearisation at the braking warm start)
    # is solved once more from itself
    t = int(round(4.0 / dt)) if dt < 0.5 else 10
    th = np.linspace(0.0, 3.0, 200)
    lane = np.stack((radius * np.sin(th), radius * (1.0 - np.cos(th))), axis=-1)
    ang = v0 * np.arange(t + 1) * dt / radius
    ref_s = np.stack(
        (radius * np.sin(ang), radius * (1.0 - np.cos(ang)), ang, np.full(t + 1, v0)), axis=-1
    )[None]
    ref_c = np.stack((np.zeros(t), np.full(t, np.arctan(P.wheelbase / radius))), axis=-1)[None]
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, s_stop))
    res = NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=5.0)).refine(
        ref_s[0, 0], float(ref_c[0, 0, 1]), ref_s, ref_c, dt, cs
    )
    assert res.status[0] == SolveStatus.SOLVED
    assert project_to_polyline(lane, res.states[0, :, :2]).s.max() <= s_stop + 1e-4
    assert cs.hard_excess(res.states, res.controls, dt)[0] <= 1e-4


def test_a_stalled_solve_is_inaccurate_when_its_iterate_is_feasible() -> None:
    # sqpmethod's "Search_Direction_Becomes_Too_Small" (seen on bench candidates whose warm
    # start differs by rounding): the iterate is kept; it is INACCURATE when it meets the
    # constraints (to 10 tol), INFEASIBLE otherwise; the named statuses keep their meaning
    z = np.zeros(4)
    stats = {"return_status": "Search_Direction_Becomes_Too_Small", "success": False}
    assert NLPRefiner._status(stats, False, z, 1e-9, 1e-6) == SolveStatus.INACCURATE
    assert NLPRefiner._status(stats, False, z, 1e-3, 1e-6) == SolveStatus.INFEASIBLE
    infeasible = {"return_status": "Infeasible_Problem_Detected", "success": False}
    assert NLPRefiner._status(infeasible, False, z, 0.0, 1e-6) == SolveStatus.INFEASIBLE
    assert NLPRefiner._status(stats, True, z, 0.0, 1e-6) == SolveStatus.MAX_ITER
    assert NLPRefiner._status({"success": True}, False, z, 0.0, 1e-6) == SolveStatus.SOLVED
    assert NLPRefiner._status(stats, False, z * np.nan, 0.0, 1e-6) == SolveStatus.NON_FINITE


def test_refinement_does_not_depend_on_the_map_origin() -> None:
    # solved in the start frame, as the smoother: the same candidate 3 km away gives the same
    # (moved) result
    x0, s0, ref_s, ref_c = feasible_reference(5, k=1, t=20, v0=12.0)
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(ref_s[0, :, :2], 60.0))
    o = np.array([3000.0, -2000.0])
    moved_s = ref_s.copy()
    moved_s[..., :2] += o
    moved_x0 = x0.copy()
    moved_x0[:2] += o
    cfg = RefinerConfig(solver="ipopt", time_budget_s=5.0)
    a = NLPRefiner(P, cfg).refine(x0, s0, ref_s, ref_c, DT, cs)
    b = NLPRefiner(P, cfg).refine(moved_x0, s0, moved_s, ref_c, DT, cs.translated(-o))
    assert a.status[0] == b.status[0] == SolveStatus.SOLVED
    back = b.states.copy()
    back[..., :2] -= o
    np.testing.assert_allclose(back, a.states, atol=1e-8)


def test_initial_multipliers_mark_the_rows_active_at_the_warm_start() -> None:
    from solvers.nlp_refiner import initial_multipliers

    lower = np.array([0.0, 0.0, -np.inf, 1.0, -1.0, 2.0])
    upper = np.array([1.0, 1.0, 3.0, np.inf, 1.0, 2.0])
    values = np.array([0.5, 1.0 - 1e-5, 3.5, 1.0 + 1e-5, -1.0, 2.0])
    lam = initial_multipliers(values, lower, upper, 1e-4)
    # inactive; at the upper bound (within tol); beyond it; at the lower bound; at the lower
    # bound; an equality row (qrqp keeps it active without a guess)
    np.testing.assert_array_equal(np.sign(lam), [0, 1, 1, -1, -1, 0])
    assert np.all(np.abs(lam) <= 1e-8)
    assert not initial_multipliers(values, lower, upper, 0.0)[1]  # 1e-5 inside: not at it


def test_the_active_set_guess_changes_no_solution() -> None:
    # qrqp from the warm start's active rows instead of none (RefinerConfig.active_tol): the
    # same optimum, also where bounds are active (tighter acceleration and lateral bounds than
    # the reference's [-3, 2] m/s^2 and 5 m/s^2)
    from solvers.constraints import AccelBounds, LateralAccelBound
    from solvers.dynamics import lateral_accel

    x0, s0, ref_s, ref_c = feasible_reference(4, k=1, t=25, v0=14.0)
    cs = ConstraintSet.from_vehicle(P).with_(
        accel=AccelBounds(-2.0, 1.5, P.v_switch),
        lateral_accel=LateralAccelBound(3.0, P.wheelbase),
    )
    qp = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert qp.status[0] == SolveStatus.SOLVED
    out = {}
    for tol in (None, 1e-4):
        cfg = RefinerConfig(time_budget_s=10.0, active_tol=tol, tol=1e-8)
        out[tol] = NLPRefiner(P, cfg).refine(
            x0, s0, ref_s, ref_c, DT, cs, warm=(qp.states, qp.controls)
        )
        assert out[tol].status[0] == SolveStatus.SOLVED
    np.testing.assert_allclose(out[1e-4].states, out[None].states, atol=1e-6)
    np.testing.assert_allclose(out[1e-4].controls, out[None].controls, atol=1e-6)
    # the lateral bound is active along the bend (the reference reaches 5 m/s^2)
    ay = lateral_accel(out[None].states[0, :-1, 3], out[None].controls[0, :, 1], P.wheelbase)
    assert np.abs(ay).max() > 3.0 - 1e-4


def test_refiner_config_checks_the_qp_settings() -> None:
    with pytest.raises(ValueError, match="qp_max_iter"):
        RefinerConfig(qp_max_iter=0)
    with pytest.raises(ValueError, match="active_tol"):
        RefinerConfig(active_tol=-1.0)
    with pytest.raises(ValueError, match="convexify"):
        RefinerConfig(convexify="eigen")
    with pytest.raises(ValueError, match="keepout_slots"):
        RefinerConfig(keepout_slots=0)
    # one qrqp iteration per QP still ends in a status, not an exception
    x0, s0, ref_s, ref_c = feasible_reference(2, k=1, t=15, v0=10.0)
    out = NLPRefiner(P, RefinerConfig(qp_max_iter=1, time_budget_s=5.0)).refine(
        x0, s0, ref_s, ref_c, DT, ConstraintSet.from_vehicle(P)
    )
    assert out.status[0] in tuple(SolveStatus)
    assert np.all(np.isfinite(out.states))


def test_sqpmethod_converges_along_an_active_lateral_bound() -> None:
    # with sqpmethod's "regularize" convexification (RefinerConfig(convexify="regularize"),
    # the default before) the steps were damped and 5 of these 8 ended MAX_ITER after 30
    # iterations (linear convergence); IPOPT solves all of them
    from solvers.constraints import LateralAccelBound

    cs = ConstraintSet.from_vehicle(P).with_(lateral_accel=LateralAccelBound(3.0, P.wheelbase))
    stalled = 0
    for seed in range(8):
        x0, s0, ref_s, ref_c = feasible_reference(seed, k=1, t=25, v0=14.0)
        qp = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs)
        warm = (qp.states, qp.controls)
        out = NLPRefiner(P, RefinerConfig(time_budget_s=10.0)).refine(
            x0, s0, ref_s, ref_c, DT, cs, warm=warm
        )
        assert out.status[0] == SolveStatus.SOLVED, seed
        assert out.iterations[0] <= 8, seed
        damped = NLPRefiner(P, RefinerConfig(time_budget_s=10.0, convexify="regularize"))
        stalled += damped.refine(x0, s0, ref_s, ref_c, DT, cs, warm=warm).status[0] != 0
    assert stalled >= 3  # (the option still gives what it gave)


def test_prepare_builds_ahead_of_refine() -> None:
    x0, s0, ref_s, ref_c = feasible_reference(3, k=1, t=15, v0=10.0)
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(ref_s[0, :, :2], 80.0))
    ref = NLPRefiner(P, RefinerConfig(time_budget_s=5.0))
    assert ref.prepare(15, DT, cs) and not ref.prepare(15, DT, cs)
    assert ref.prepare(15, DT, cs.with_(jerk=JerkBounds(-5.0, 5.0)))  # another structure
    built = dict(ref._cache)
    out = ref.refine(x0, s0, ref_s, ref_c, DT, cs)
    assert ref._cache == built  # refine built nothing
    fresh = NLPRefiner(P, RefinerConfig(time_budget_s=5.0)).refine(x0, s0, ref_s, ref_c, DT, cs)
    np.testing.assert_array_equal(out.states, fresh.states)
    for t_n, dt in ((0, DT), (15, 0.0), (15, float("nan")), (1.5, DT)):
        with pytest.raises(ValueError, match="prepare"):
            ref.prepare(t_n, dt, cs)  # type: ignore[arg-type]


def test_one_structure_serves_a_stop_line_coming_and_going() -> None:
    # at a signalised intersection the stop line turns active and inactive within a run: its
    # rows are in every structure (neutral without an active line), so that builds no other NLP
    # in that cycle; no line, a far one and an inactive one give the same solution, and a near
    # one is held
    x0, s0, ref_s, ref_c = feasible_reference(6, k=1, t=20, v0=12.0)
    # (straight: the NLP measures the arc length along the line's direction at the warm start)
    line = x0[:2] + np.outer([0.0, 300.0], [np.cos(x0[2]), np.sin(x0[2])])
    base = ConstraintSet.from_vehicle(P)
    sets = {
        "none": base,
        "far": base.with_(stop_line=StopLine(line, 900.0)),
        "inactive": base.with_(stop_line=StopLine(line, 5.0, active=False)),
    }
    near = base.with_(stop_line=StopLine(line, 20.0))
    for solver in NLP_SOLVERS:
        ref = NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=10.0, tol=1e-9))
        assert ref.prepare(20, DT, base) and not ref.prepare(20, DT, near)
        out = {name: ref.refine(x0, s0, ref_s, ref_c, DT, cs) for name, cs in sets.items()}
        for name, res in out.items():
            assert res.status[0] == SolveStatus.SOLVED, (solver, name)
            np.testing.assert_allclose(res.states, out["none"].states, atol=1e-6, err_msg=name)
        held = ref.refine(x0, s0, ref_s, ref_c, DT, near)
        assert held.status[0] == SolveStatus.SOLVED, solver
        assert project_to_polyline(line, out["none"].states[0, :, :2]).s.max() > 25.0
        assert project_to_polyline(line, held.states[0, :, :2]).s.max() <= 20.0 + 1e-4
        assert len(ref._cache) == 1


# --- the solver cases (item 8) for both NLP solvers, as tests/solvers/test_qp_smoother.py
# runs them for every QP back end. One refiner per solver and module: each NLP structure is
# built once (0.2-0.4 s) and reused by every example that needs it.

NLP_SOLVERS = ["sqpmethod", "ipopt"]
_REFINERS: dict[str, NLPRefiner] = {}


def refiner(solver: str) -> NLPRefiner:
    if solver not in _REFINERS:
        _REFINERS[solver] = NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=10.0))
    return _REFINERS[solver]


def _assert_refined(out: SmoothResult, x0: np.ndarray, steer0: float, cs: ConstraintSet) -> None:
    """SOLVED, multiple-shooting gap below 1e-5, every hard bound met, and the states are the
    KS rollout of the returned controls from exactly x0 / steer0. (sqpmethod's tolerance,
    1e-6, bounds each step's defect; the gap to the rollout adds them up over the steps:
    1.1e-6 at 3 m/s in the pinned example of the property test, below 7e-7 in 150 random
    ones.)"""
    assert out.status[0] == SolveStatus.SOLVED, out.status
    assert out.dynamics_residual[0] < 1e-5, out.dynamics_residual
    assert_hard_bounds(cs, out.states, out.controls)
    np.testing.assert_allclose(out.states[0, 0], x0, atol=1e-12)
    assert out.controls[0, 0, 1] == steer0
    np.testing.assert_allclose(out.states, rollout_of(x0, steer0, out.controls), atol=1e-9)


@pytest.mark.parametrize("solver", NLP_SOLVERS)
def test_refiner_straight_reference_needs_no_correction(solver: str) -> None:
    x0, ref_s, ref_c = straight(15.0, k=1)
    cs = ConstraintSet.from_vehicle(P)
    out = refiner(solver).refine(x0, 0.0, ref_s, ref_c, DT, cs)
    _assert_refined(out, x0, 0.0, cs)
    # sqpmethod starts at the optimum (no iteration); IPOPT's interior point ends within 1e-7
    np.testing.assert_allclose(out.states, ref_s, atol=1e-6)
    np.testing.assert_allclose(out.controls, ref_c, atol=1e-6)


@pytest.mark.parametrize("solver", NLP_SOLVERS)
def test_refiner_circle_at_curvature_limit_stays_feasible(solver: str) -> None:
    # full steering lock at 3 m/s (the smoother's case): the steering bound is active at every
    # step; IPOPT keeps its iterates strictly inside it, so its circle is ~1e-3 m wider
    v, t = 3.0, 30
    ks0 = centre_state_to_ks(np.array([0.0, 0.0, 0.0, v]), np.asarray(P.steer_max), P)
    ref_s = ks_to_centre_state(ks_rollout(ks0[None], np.zeros((1, t, 2)), DT, P), P)
    ref_s[..., 2] = wrap_angle(ref_s[..., 2])
    ref_c = np.stack((np.zeros((1, t)), np.full((1, t), P.steer_max)), axis=-1)
    cs = ConstraintSet.from_vehicle(P)
    out = refiner(solver).refine(ref_s[0, 0], P.steer_max, ref_s, ref_c, DT, cs)
    _assert_refined(out, ref_s[0, 0], P.steer_max, cs)
    np.testing.assert_allclose(out.states, ref_s, atol=1e-3)
    radius = P.wheelbase / np.tan(P.steer_max)
    rear = out.states[0, :, :2] - P.b * np.stack(
        (np.cos(out.states[0, :, 2]), np.sin(out.states[0, :, 2])), axis=-1
    )
    centre = rear[0] + radius * np.array([0.0, 1.0])
    np.testing.assert_allclose(np.linalg.norm(rear - centre, axis=1), radius, atol=2e-3)


@pytest.mark.parametrize("solver", NLP_SOLVERS)
@settings(
    max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 10_000),
    v0=st.floats(2.0, 30.0),
    share=st.floats(-1.0, 1.0),
    scene=st.booleans(),
)
@example(seed=117, v0=3.0, share=1.0, scene=False)  # (sqpmethod: gap 1.1e-6)
# (sqpmethod stalled from its guessed active set: the reference is 0.4 m/s^3 beyond the jerk
# bound; INFEASIBLE after 2 iterations before the retry without the guess)
@example(seed=578, v0=3.0, share=0.0, scene=True)
def test_property_refiner_feasible_references(
    solver: str, seed: int, v0: float, share: float, scene: bool
) -> None:
    # random feasible references (KS rollouts, the smoother's property case), with the vehicle
    # bounds alone or also a jerk and a lateral-acceleration bound: SOLVED within every bound
    steer0 = share * min(0.05, float(np.arctan(4.0 * P.wheelbase / v0**2)))
    x0, s0, ref_s, ref_c = feasible_reference(seed, k=1, v0=v0, steer0=steer0)
    cs = ConstraintSet.from_vehicle(P)
    if scene:
        cs = cs.with_(
            jerk=JerkBounds(-10.0, 10.0), lateral_accel=LateralAccelBound(6.0, P.wheelbase)
        )
    _assert_refined(refiner(solver).refine(x0, s0, ref_s, ref_c, DT, cs), x0, s0, cs)


@pytest.mark.parametrize("solver", NLP_SOLVERS)
def test_refiner_infeasible_problem_returns_status(solver: str) -> None:
    # the smoother's infeasible case (a stop line 5 m ahead at 25 m/s): a status, never an
    # exception. sqpmethod stalls at an iterate beyond the line (INFEASIBLE, ~20 iterations);
    # IPOPT did not certify it within its 10 x max_iter iterations (MAX_ITER) until round 28,
    # when the reference began to be tracked only up to the line (as the smoother tracks it):
    # now its restoration phase fails (INFEASIBLE). In the planner its 30 ms budget may stop
    # it first (MAX_ITER)
    x0, ref_s, ref_c = straight(25.0, k=1)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    lane = x0[:2] + np.outer(np.array([0.0, 100.0]), fwd)
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, 5.0))
    out = refiner(solver).refine(x0, 0.0, ref_s, ref_c, DT, cs)
    expected = {"sqpmethod": (SolveStatus.INFEASIBLE,), "ipopt": (SolveStatus.INFEASIBLE,)}
    assert out.status[0] in expected[solver], out.status
    assert np.all(np.isfinite(out.states))
    np.testing.assert_allclose(out.states, rollout_of(x0, 0.0, out.controls), atol=1e-9)
    # the rollout of what it returns does pass the line (no feasible point exists)
    assert project_to_polyline(lane, out.states[0, :, :2]).s.max() > 5.0


@pytest.mark.parametrize("solver", NLP_SOLVERS)
def test_unconverged_iterate_comes_back_clipped_to_the_vehicle_bounds(solver: str) -> None:
    # a reference steering up to 0.2 rad at 30 m/s (~70 m/s^2 lateral): stopped after one NLP
    # iteration the solver's iterate lies far beyond the friction circle; as the smoother's,
    # the refiner's result is then the rollout of its inputs clipped to the vehicle bounds
    x0, _, _ = straight(30.0, k=1, t=20)
    ctrl = np.zeros((1, 20, 2))
    ctrl[..., 1] = np.minimum(np.arange(20) * 0.02, 0.2)
    ref_s = rollout_of(x0, 0.0, ctrl)
    cs = ConstraintSet.from_vehicle(P)
    assert cs.max_violation(ref_s, ctrl, DT)[0] > 10.0
    stopped = NLPRefiner(P, RefinerConfig(solver=solver, max_iter=1, time_budget_s=5.0))
    out = stopped.refine(x0, 0.0, ref_s, ctrl, DT, cs)
    assert out.status[0] == SolveStatus.MAX_ITER and out.clipped[0] and not out.over_budget[0]
    assert cs.max_violation(out.states, out.controls, DT)[0] < 1e-9
    np.testing.assert_allclose(out.states, rollout_of(x0, 0.0, out.controls), atol=1e-9)
    assert out.dynamics_residual[0] > 1e-3  # the change is in the residual
    # converged, it needs no clipping
    done = refiner(solver).refine(x0, 0.0, ref_s, ctrl, DT, cs)
    assert done.status[0] == SolveStatus.SOLVED and not done.clipped[0]
    assert cs.max_violation(done.states, done.controls, DT)[0] < 1e-6
    # a budget stop says so
    tiny = NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=1e-6))
    assert tiny.refine(x0, 0.0, ref_s, ctrl, DT, cs).over_budget[0]


def test_start_point_slacks_meet_the_soft_rows() -> None:
    # a straight warm start (a feasible rollout) above the speed limit, off the corridor and
    # close beside a parked car: the start point's slacks cover every soft row, so that the
    # solver starts feasible (with zero slacks the keep-out rows, which ask up to
    # keepout_max_push more distance, started violated by up to 1 m)
    from solvers.constraints import Corridor, KeepOut, SpeedLimit

    x0, ref_s, ref_c = straight(15.0, k=1, t=20)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    left = np.array([-fwd[1], fwd[0]])
    lane = x0[:2] + np.outer(np.array([-10.0, 400.0]), fwd) + 1.0 * left
    car = np.zeros((21, 1, 5))
    car[..., :2] = x0[:2] + 30.0 * fwd + 2.3 * left
    car[..., 2], car[..., 3], car[..., 4] = x0[2], 4.5, 1.8
    cs = ConstraintSet.from_vehicle(P).with_(
        corridor=Corridor(lane, np.full(2, 0.5), np.full(2, -0.5)),
        speed_limit=SpeedLimit(12.0),
        keep_out=KeepOut(car, np.ones((21, 1), dtype=bool)),
    )
    ref = NLPRefiner(P, RefinerConfig(time_budget_s=10.0))
    ref.prepare(20, DT, cs)
    built = next(iter(ref._cache.values()))
    seen: dict[str, np.ndarray] = {}
    solver = built.solver

    def spy(**kw: np.ndarray) -> dict[str, object]:
        seen.update(kw)
        return solver(**kw)

    built.solver = spy
    built.solver.stats = solver.stats  # type: ignore[attr-defined]
    out = ref.refine(x0, 0.0, ref_s, ref_c, DT, cs)
    assert out.status[0] == SolveStatus.SOLVED

    def worst(z: np.ndarray) -> float:
        g = np.asarray(built.g_fun(z, seen["p"])).ravel()
        ineq = built.lbg < built.ubg
        return float(np.max(np.maximum(built.lbg - g, g - built.ubg)[ineq]))

    z0 = np.asarray(seen["x0"], dtype=np.float64).ravel()
    n_fixed = built.layout["ns"] + 2 * 20
    assert np.all(z0[n_fixed:] >= 0.0) and z0[n_fixed:].max() > 0.5
    assert worst(z0) < 1e-9
    zero = z0.copy()
    zero[n_fixed:] = 0.0
    assert worst(zero) > 0.5
