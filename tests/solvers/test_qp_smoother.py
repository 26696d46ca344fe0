"""QP smoother: analytic, behaviour, infeasible and property cases, for every QP back end."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from solvers.constraints import (
    ConstraintSet,
    Corridor,
    JerkBounds,
    KeepOut,
    LateralAccelBound,
    SpeedLimit,
    StopLine,
    Terminal,
)
from solvers.dynamics import (
    VehicleParams,
    centre_state_to_ks,
    ks_rollout,
    ks_rollout_linearised,
    ks_to_centre_state,
    steer_rates,
)
from solvers.geometry import (
    closest_from_offsets,
    project_to_polyline,
    wrap_angle,
)
from solvers.qp_smoother import (
    QPSmoother,
    SmootherConfig,
    SmoothResult,
    _disc_geometry,
    _linear_prediction,
    _row_limits,
    _step_offsets,
    _vehicle_rows_kernel,
    first_copies,
    hold_at_stop_line,
    shift_controls,
)
from solvers.status import SolveStatus
from tests.solvers.cases import QP_BACKENDS, feasible_reference
from tests.solvers.test_dynamics import two_calls

P = VehicleParams()
DT = 0.1
HARD = ("speed", "accel", "steer", "steer_rate", "friction", "jerk", "lateral_accel")


def smoother(backend: str, **kw: object) -> QPSmoother:
    return QPSmoother(P, SmootherConfig(backend=backend, **kw))  # type: ignore[arg-type]


def rollout_of(x0: np.ndarray, steer0: float, controls: np.ndarray, dt: float = DT) -> np.ndarray:
    ks0 = np.tile(centre_state_to_ks(x0, np.asarray(steer0), P), (controls.shape[0], 1))
    u = np.stack((controls[..., 0], steer_rates(controls[..., 1], dt)), axis=-1)
    s = ks_to_centre_state(ks_rollout(ks0, u, dt, P), P)
    s[..., 2] = wrap_angle(s[..., 2])
    return s


def assert_hard_bounds(cs: ConstraintSet, states: np.ndarray, controls: np.ndarray) -> None:
    viol = cs.evaluate(states, controls, DT)
    for name in HARD:
        if name in viol:
            assert viol[name].max() < 1e-4, (name, viol[name].max())


def straight(v: float, t: int = 30, k: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x0 = np.array([3.0, -1.0, 0.4, v])
    s = np.arange(t + 1) * v * DT
    states = np.zeros((k, t + 1, 4))
    states[..., 0] = x0[0] + s * np.cos(x0[2])
    states[..., 1] = x0[1] + s * np.sin(x0[2])
    states[..., 2] = x0[2]
    states[..., 3] = v
    return x0, states, np.zeros((k, t, 2))


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_straight_reference_needs_no_correction(backend: str) -> None:
    x0, ref_s, ref_c = straight(15.0)
    cs = ConstraintSet.from_vehicle(P)
    res = smoother(backend).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert np.all(res.status == SolveStatus.SOLVED)
    np.testing.assert_allclose(res.states, ref_s, atol=1e-5)
    np.testing.assert_allclose(res.controls, ref_c, atol=1e-5)
    assert res.dynamics_residual.max() < 1e-8


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_circle_at_curvature_limit_stays_feasible(backend: str) -> None:
    # full steering lock at 3 m/s: curvature tan(1.066)/l_wb, lateral accel ~6.3 m/s^2 < a_max
    v, t = 3.0, 30
    ks0 = centre_state_to_ks(np.array([0.0, 0.0, 0.0, v]), np.asarray(P.steer_max), P)
    u = np.zeros((1, t, 2))
    ref_s = ks_to_centre_state(ks_rollout(ks0[None], u, DT, P), P)
    ref_s[..., 2] = wrap_angle(ref_s[..., 2])
    ref_c = np.stack((np.zeros((1, t)), np.full((1, t), P.steer_max)), axis=-1)
    radius = P.wheelbase / np.tan(P.steer_max)
    cs = ConstraintSet.from_vehicle(P)
    res = smoother(backend).smooth(ref_s[0, 0], P.steer_max, ref_s, ref_c, DT, cs)
    assert res.status[0] == SolveStatus.SOLVED
    assert_hard_bounds(cs, res.states, res.controls)
    np.testing.assert_allclose(res.states, ref_s, atol=1e-4 if backend == "osqp" else 1e-3)
    # the rear axle stays on the limit circle
    rear = res.states[0, :, :2] - P.b * np.stack(
        (np.cos(res.states[0, :, 2]), np.sin(res.states[0, :, 2])), axis=-1
    )
    centre = rear[0] + radius * np.array([0.0, 1.0])
    np.testing.assert_allclose(np.linalg.norm(rear - centre, axis=1), radius, atol=1e-3)


@pytest.mark.parametrize("skip", [False, True])
@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_random_feasible_references_meet_bounds(backend: str, skip: bool) -> None:
    x0, steer0, ref_s, ref_c = feasible_reference(3, k=3, v0=14.0, steer0=0.05)
    cs = ConstraintSet.from_vehicle(P).with_(
        jerk=JerkBounds(-10.0, 10.0), lateral_accel=LateralAccelBound(6.0, P.wheelbase)
    )
    sm = smoother(backend, n_sqp_iter=3, skip_feasible=skip)
    res = sm.smooth(x0, steer0, ref_s, ref_c, DT, cs)
    if not skip:
        assert np.all(res.iterations >= 1) and not np.any(res.unchanged)
    assert np.all(res.status == SolveStatus.SOLVED), res.status
    assert res.dynamics_residual.max() < 1e-6
    assert_hard_bounds(cs, res.states, res.controls)
    np.testing.assert_allclose(res.states, rollout_of(x0, steer0, res.controls), atol=1e-9)


def _check_feasible_reference_case(seed: int, v0: float, share: float, cfg: SmootherConfig) -> None:
    # an initial steering angle with a feasible lateral acceleration (<= 4 m/s^2)
    steer0 = share * min(0.05, float(np.arctan(4.0 * P.wheelbase / v0**2)))
    x0, s0, ref_s, ref_c = feasible_reference(seed, k=3, v0=v0, steer0=steer0)
    cs = ConstraintSet.from_vehicle(P)
    res = QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert np.all(res.status == SolveStatus.SOLVED), res.status
    assert res.dynamics_residual.max() < 1e-6
    assert_hard_bounds(cs, res.states, res.controls)
    # starts exactly at x0 / steer0 and is the KS rollout of the returned controls
    np.testing.assert_allclose(res.states[:, 0], np.tile(x0, (3, 1)), atol=1e-12)
    assert np.all(res.controls[:, 0, 1] == s0)
    np.testing.assert_allclose(res.states, rollout_of(x0, s0, res.controls), atol=1e-9)
    if not cfg.skip_feasible:
        assert not np.any(res.unchanged)


@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 10_000),
    v0=st.floats(2.0, 30.0),
    share=st.floats(-1.0, 1.0),
)
def test_property_feasible_references(seed: int, v0: float, share: float) -> None:
    # default config: a feasible KS-rollout reference is returned unchanged (the shortcut)
    _check_feasible_reference_case(seed, v0, share, SmootherConfig(n_sqp_iter=3))


@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(
    seed=st.integers(0, 10_000),
    v0=st.floats(2.0, 30.0),
    share=st.floats(-1.0, 1.0),
)
# with the QP path forced, 3 SQP iterations are not always enough: this reference (0.5 m/s,
# steering 0.67 rad) leaves residuals 3e-3 / 1e-3 / 7e-6 / 1e-9 after 1 / 2 / 3 / 4 iterations
# (the steering trust region limits the first steps; the same with the code before the
# shortcut existed), so the QP-path property is checked with 4
@example(seed=2125, v0=3.0, share=0.0)
def test_property_feasible_references_qp_path(seed: int, v0: float, share: float) -> None:
    cfg = SmootherConfig(n_sqp_iter=4, skip_feasible=False)
    _check_feasible_reference_case(seed, v0, share, cfg)


@pytest.mark.parametrize("skip", [False, True])
def test_default_two_iterations_small_residual(skip: bool) -> None:
    x0, s0, ref_s, ref_c = feasible_reference(11, k=6, v0=10.0)
    cs = ConstraintSet.from_vehicle(P)
    res = QPSmoother(P, SmootherConfig(skip_feasible=skip)).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert np.all(res.iterations <= 2)
    assert np.all(res.status <= SolveStatus.INACCURATE)
    assert np.median(res.dynamics_residual) < 1e-3
    assert_hard_bounds(cs, res.states, res.controls)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_stops_before_stop_line(backend: str) -> None:
    x0, ref_s, ref_c = straight(10.0, t=50, k=1)
    lane = np.stack(
        (
            x0[0] + np.array([-10.0, 80.0]) * np.cos(x0[2]),
            x0[1] + np.array([-10.0, 80.0]) * np.sin(x0[2]),
        ),
        axis=-1,
    )
    s_stop = 10.0 + 20.0  # 20 m ahead of the ego centre (lane starts 10 m behind)
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, s_stop))
    res = smoother(backend, n_sqp_iter=3).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert res.status[0] in (SolveStatus.SOLVED, SolveStatus.INACCURATE)
    s = project_to_polyline(lane, res.states[0, :, :2]).s
    assert s.max() <= s_stop + 1e-3
    assert res.states[0, -1, 3] < 0.5
    assert res.states[0, :, 3].min() >= -1e-6  # never reverses
    assert_hard_bounds(cs, res.states, res.controls)


@pytest.mark.parametrize("backend", QP_BACKENDS)
@pytest.mark.parametrize("gap", [0.005, 0.0])
def test_stopped_within_the_margin_of_the_line_may_stay(backend: str, gap: float) -> None:
    # stopped 5 mm (or 0 mm) before the line: tightened by hard_margin (1 cm) the limit would
    # lie behind the ego, which cannot reverse, and every QP was infeasible (a closed-loop SinD
    # run fell back to emergency braking for 29 cycles); the limit is now never behind the start
    x0, ref_s, ref_c = straight(0.0, t=30, k=2)
    ref_s = ref_s.copy()
    ref_s[1, 5:, :2] += 0.05 * np.array([-np.sin(x0[2]), np.cos(x0[2])])  # needs a QP
    lane = np.stack(
        (
            x0[0] + np.array([-10.0, 80.0]) * np.cos(x0[2]),
            x0[1] + np.array([-10.0, 80.0]) * np.sin(x0[2]),
        ),
        axis=-1,
    )
    s_stop = 10.0 + gap  # the lane starts 10 m behind the ego centre
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, s_stop))
    res = smoother(backend).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert not res.unchanged[1]
    assert np.all(np.isin(res.status, (SolveStatus.SOLVED, SolveStatus.INACCURATE))), res.status
    s = project_to_polyline(lane, res.states[:, :, :2]).s
    assert s.max() <= s_stop + 1e-4  # never past the line itself
    assert res.states[:, :, 3].min() >= -1e-6
    assert_hard_bounds(cs, res.states, res.controls)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_infeasible_problem_returns_status(backend: str) -> None:
    # at 25 m/s a stop line 5 m ahead cannot be respected: a status, never an exception
    x0, ref_s, ref_c = straight(25.0, k=2)
    lane = np.stack(
        (
            x0[0] + np.array([0.0, 100.0]) * np.cos(x0[2]),
            x0[1] + np.array([0.0, 100.0]) * np.sin(x0[2]),
        ),
        axis=-1,
    )
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, 5.0))
    res = smoother(backend).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert np.all(res.status == SolveStatus.INFEASIBLE)
    assert np.all(np.isfinite(res.states))
    np.testing.assert_allclose(res.states, rollout_of(x0, 0.0, res.controls), atol=1e-9)


def through_the_line(t: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A SinD red-light cycle: the ego stopped 0.6 m before an active stop line, three
    feasible candidates (KS rollouts) that drive off through it, two of them turning."""
    x0 = np.array([3.0, -1.0, 1.58, 0.0])
    ctrl = np.zeros((3, t, 2))
    ctrl[..., 0] = np.array([1.5, 1.0, 0.5])[:, None]
    turn = np.minimum(np.arange(t) * 0.04, 0.35)
    ctrl[..., 1] = turn[None] * np.array([-1.0, -0.5, 0.0])[:, None]
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    lane = x0[:2] + np.outer(np.array([-10.0, 80.0]), fwd)  # starts 10 m behind the ego
    return x0, rollout_of(x0, 0.0, ctrl), ctrl, lane


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_candidates_through_an_active_stop_line_converge_behind_it(backend: str) -> None:
    # linearised about the candidates themselves (driving off and turning), the first QPs of
    # such candidates had no feasible point or ran out of iterations (statuses MAX_ITER /
    # INACCURATE, residuals up to 1.2 m); held at the line and started from braking, they stop
    # there and converge
    x0, ref_s, ref_c, lane = through_the_line()
    s_stop = 10.6
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, s_stop))
    assert project_to_polyline(lane, ref_s[..., :2]).s.max(axis=1).min() > s_stop + 3.0
    res = smoother(backend).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert np.all(res.status == SolveStatus.SOLVED), res.status
    assert res.dynamics_residual.max() < 1e-3
    s = project_to_polyline(lane, res.states[..., :2]).s
    assert s.max() <= s_stop + 1e-4
    assert s[:, -1].min() > s_stop - 0.1  # they creep up to the line
    assert_hard_bounds(cs, res.states, res.controls)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_warm_start_through_an_active_stop_line_is_replaced_by_braking(backend: str) -> None:
    # a warm start that drives through the line (e.g. last cycle's plan, before the light
    # turned red) is as far from the solution as the candidate itself: it is replaced by
    # braking too; one that stops before the line is used as given
    x0, ref_s, ref_c, lane = through_the_line()
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, 10.6))
    sm = smoother(backend)
    res = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs, warm_controls=ref_c)
    assert np.all(res.status == SolveStatus.SOLVED), res.status
    assert project_to_polyline(lane, res.states[..., :2]).s.max() <= 10.6 + 1e-4
    again = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs, warm_controls=res.controls)
    assert np.all(again.status == SolveStatus.SOLVED), again.status
    np.testing.assert_allclose(again.states, res.states, atol=2e-2)


def braking_to_a_stop(v0: float, decel: float, t: int = 40) -> tuple[np.ndarray, ...]:
    """A straight candidate that brakes at ``decel`` to a stop and stands (a KS rollout)."""
    x0 = np.array([3.0, -1.0, 0.4, v0])
    ctrl = np.zeros((1, t, 2))
    v = v0
    for i in range(t):
        ctrl[0, i, 0] = decel if v + decel * DT >= 0.0 else -v / DT
        v += ctrl[0, i, 0] * DT
    return x0, rollout_of(x0, 0.0, ctrl), ctrl


@pytest.mark.parametrize(
    ("v0", "decel", "accel0"), [(4.0, -3.0, -1.0), (8.0, -4.0, 0.0), (1.0, -1.5, 0.0)]
)
def test_braking_to_a_stop_has_no_residual(v0: float, decel: float, accel0: float) -> None:
    # smoothed with jerk continuity, a stop on a straight has no linearisation error; but the
    # QP meets v >= 0 and its dynamics rows only to its tolerance, so the linear prediction's
    # speed drifted ~1e-3 m/s below 0 after the stop while the rollout holds 0, and the
    # residual (1e-3 here) made such candidates INACCURATE. The prediction now applies the
    # rollout's speed floor. And a QP that OSQP left inaccurate is followed by the next SQP
    # iteration even when the linearisation holds (1 m/s: 200 + 90 OSQP iterations, SOLVED)
    x0, ref_s, ref_c = braking_to_a_stop(v0, decel)
    res = smoother("osqp").smooth(
        x0, 0.0, ref_s, ref_c, DT, ConstraintSet.from_vehicle(P), accel0=accel0
    )
    assert not res.unchanged[0]
    assert res.status[0] == SolveStatus.SOLVED
    assert res.dynamics_residual[0] < 1e-9
    assert res.states[0, :, 3].min() >= 0.0
    assert res.states[0, -1, 3] < 1e-3


@settings(max_examples=25, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    v0=st.floats(0.0, 15.0),
    gap=st.floats(0.0, 40.0),
)
def test_property_stop_line_is_held_or_reported(seed: int, v0: float, gap: float) -> None:
    # random feasible candidates against an active stop line ``gap`` metres ahead on a straight
    # lane: a status for each (never an exception); every one a KS rollout of its controls;
    # a SOLVED one stays behind the line (the hard row, exact on a straight lane), an
    # INACCURATE one nearly, and both never reverse and meet the vehicle bounds
    x0, s0, ref_s, ref_c = feasible_reference(seed, k=4, t=30, v0=v0)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    lane = x0[:2] + np.outer(np.array([-10.0, 200.0]), fwd)
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, 10.0 + gap))
    res = smoother("osqp").smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert set(res.status.tolist()) <= {int(v) for v in SolveStatus}
    assert np.all(np.isfinite(res.states))
    np.testing.assert_allclose(res.states, rollout_of(x0, s0, res.controls), atol=1e-8)
    ok = np.isin(res.status, (SolveStatus.SOLVED, SolveStatus.INACCURATE))
    past = project_to_polyline(lane, res.states[:, :, :2]).s.max(axis=1) - (10.0 + gap)
    # the line less hard_margin (1 cm) is the limit, but never behind the start: from a start
    # at the line, OSQP's tolerance (eps_rel 1e-4 of the largest row value, ~30 m here) shows
    assert np.all(past[res.status == SolveStatus.SOLVED] <= 5e-3)
    assert np.all(past[ok] <= 5e-2)  # INACCURATE: within the solver's reduced accuracy
    assert np.all(res.states[ok, :, 3] >= -1e-9)
    if ok.any():
        assert_hard_bounds(cs, res.states[ok], res.controls[ok])
    # a line that the start can stop before with the vehicle's braking is held by some candidate
    # (round 6's smoother failed this at 9 m/s with 9 m to go: no usable candidate of four;
    # and it left INACCURATE ones 6 cm past the line; both pass 400 examples now)
    if v0 * v0 / (2.0 * P.a_max) < gap - 0.5:
        assert ok.any(), res.status


def test_hold_at_stop_line() -> None:
    x0, ref_s, _, lane = through_the_line()
    s_stop = 10.6
    line = StopLine(lane, s_stop)
    held, crossing = hold_at_stop_line(ref_s, line)
    assert crossing.tolist() == [True, True, True]
    s_ref = project_to_polyline(lane, ref_s[..., :2]).s
    s_held = project_to_polyline(lane, held[..., :2]).s
    for k in range(3):
        first = int(np.argmax(s_ref[k] > s_stop))
        np.testing.assert_array_equal(held[k, :first], ref_s[k, :first])  # before: unchanged
        np.testing.assert_allclose(s_held[k, first:], s_stop, atol=1e-9)  # then at the line
        assert np.all(held[k, first:] == held[k, first])
        assert held[k, first, 3] == 0.0
        lo, hi = np.sort(ref_s[k, first - 1 : first + 1, 2])
        assert lo <= held[k, first, 2] <= hi
    # not changed: a line the candidates do not reach, an inactive one, a start past it
    for other in (StopLine(lane, 40.0), StopLine(lane, s_stop, active=False), StopLine(lane, 5.0)):
        held, crossing = hold_at_stop_line(ref_s, other)
        assert not crossing.any()
        np.testing.assert_array_equal(held, ref_s)
    assert held is not ref_s


def test_terminal_speed_and_speed_limit() -> None:
    x0, ref_s, ref_c = straight(20.0, k=1)
    cs = ConstraintSet.from_vehicle(P).with_(
        speed_limit=SpeedLimit(np.full(31, 18.0)), terminal=Terminal(v_max=10.0)
    )
    res = QPSmoother(P, SmootherConfig(n_sqp_iter=3)).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert res.status[0] == SolveStatus.SOLVED
    # soft speed limit: brakes hard at first (20 -> 18 m/s needs -20 m/s^2 for one step)
    assert res.states[0, 1, 3] < 20.0 - 1.0
    assert res.states[0, 12:, 3].max() <= 18.0 + 1e-3
    assert res.states[0, -1, 3] <= 10.0 + 1e-4
    assert_hard_bounds(cs, res.states, res.controls)


def test_non_finite_reference_is_a_status() -> None:
    x0, ref_s, ref_c = straight(10.0, k=3)
    ref_s[1, 5, 0] = np.nan
    res = QPSmoother(P).smooth(x0, 0.0, ref_s, ref_c, DT, ConstraintSet.from_vehicle(P))
    assert res.status.tolist() == [SolveStatus.SOLVED, SolveStatus.NON_FINITE, SolveStatus.SOLVED]
    assert np.all(np.isfinite(res.states))


def test_corridor_pulls_inside() -> None:
    # the reference runs 1.5 m left of a lane whose corridor allows +-0.5 m
    x0, ref_s, ref_c = straight(12.0, k=1)
    d = np.array([-np.sin(x0[2]), np.cos(x0[2])])
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    lane = x0[:2] + np.outer(np.linspace(-10, 60, 8), fwd)
    ref_s[..., :2] += 1.5 * d * np.linspace(0, 1, 31)[None, :, None]
    corr = Corridor(lane, np.full(8, 0.5), np.full(8, -0.5))
    cs = ConstraintSet.from_vehicle(P).with_(corridor=corr)
    res = QPSmoother(P, SmootherConfig(n_sqp_iter=3)).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert res.status[0] == SolveStatus.SOLVED
    assert corr.evaluate(res.states, res.controls, DT).max() < 0.02
    assert corr.evaluate(ref_s, ref_c, DT).max() > 0.9


def test_keep_out_avoids_static_agent() -> None:
    x0, ref_s, ref_c = straight(8.0, k=1)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    left = np.array([-np.sin(x0[2]), np.cos(x0[2])])
    # a parked car 20 m ahead, offset 1.2 m to the right: the reference clips it
    centre = x0[:2] + 20.0 * fwd - 1.2 * left
    boxes = np.tile(np.array([*centre, x0[2], 4.5, 1.8]), (31, 1, 1))
    ko = KeepOut(boxes, np.ones((31, 1), dtype=bool), margin=0.3)
    cs = ConstraintSet.from_vehicle(P).with_(keep_out=ko)
    assert ko.evaluate(ref_s, ref_c, DT).max() > 0.5
    res = QPSmoother(P, SmootherConfig(n_sqp_iter=3)).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert res.status[0] in (SolveStatus.SOLVED, SolveStatus.INACCURATE)
    assert ko.evaluate(res.states, res.controls, DT).max() < 0.05
    assert_hard_bounds(cs, res.states, res.controls)


def test_sparsity_cached_and_results_repeatable() -> None:
    x0, s0, ref_s, ref_c = feasible_reference(5, k=4)
    cs = ConstraintSet.from_vehicle(P)
    sm = QPSmoother(P, SmootherConfig(skip_feasible=False))  # solve the QPs (solver reuse)
    r1 = sm.smooth(x0, s0, ref_s, ref_c, DT, cs)
    solvers_before = [id(s) for st_ in sm._cache.values() for s in st_.solvers]
    r2 = sm.smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert len(sm._cache) == 1
    assert [id(s) for st_ in sm._cache.values() for s in st_.solvers] == solvers_before
    # OSQP keeps its adapted step size and the slot's duals between calls: equal to the
    # solver tolerance (eps 1e-4)
    np.testing.assert_allclose(r1.states, r2.states, atol=1e-3)
    # a previous-cycle warm start converges to the same solution
    r3 = sm.smooth(x0, s0, ref_s, ref_c, DT, cs, warm_controls=r1.controls)
    np.testing.assert_allclose(r3.states, r1.states, atol=1e-3)
    assert shift_controls(r1.controls).shape == r1.controls.shape


def keep_out_case() -> tuple[np.ndarray, np.ndarray, np.ndarray, ConstraintSet]:
    """One candidate that clips a parked car (it needs QPs with active soft rows)."""
    x0, ref_s, ref_c = straight(8.0, k=1)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    left = np.array([-np.sin(x0[2]), np.cos(x0[2])])
    boxes = np.tile(np.array([*(x0[:2] + 20.0 * fwd - 1.2 * left), x0[2], 4.5, 1.8]), (31, 1, 1))
    ko = KeepOut(boxes, np.ones((31, 1), dtype=bool), margin=0.3)
    return x0, ref_s, ref_c, ConstraintSet.from_vehicle(P).with_(keep_out=ko)


def test_reused_duals_are_rescaled_to_the_calls_equilibration() -> None:
    # each call equilibrates its QPs from its own candidates' magnitudes; the next call's first
    # QP of a slot starts from the slot's last duals in that call's scaling. Here a second
    # candidate with positions 60 m/s apart changes the scaling: the same first QP of slot 0
    # then converges no slower than when its own call is repeated (before the duals were
    # reused in the old call's units: 170 OSQP iterations against 120)
    x0, ref_s, ref_c, cs = keep_out_case()
    _, far, far_c = straight(60.0, k=1)
    far[..., 3] = 8.0
    sm = QPSmoother(P, SmootherConfig(n_sqp_iter=1))
    sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    again = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    both = sm.smooth(x0, 0.0, np.concatenate((ref_s, far)), np.concatenate((ref_c, far_c)), DT, cs)
    assert again.qp_iterations[0] > 0
    assert both.qp_iterations[0] <= again.qp_iterations[0]


def test_unconverged_duals_are_not_reused() -> None:
    # a slot whose last QP ran out of iterations starts its next call's QP from zero duals,
    # as a fresh smoother does (an unconverged QP's duals can be far off: in closed loop on
    # SinD they left the next calls' QPs at their iteration cap too)
    x0, ref_s, ref_c, cs = keep_out_case()
    sm = QPSmoother(P, SmootherConfig(max_iter=10))
    assert sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs).status[0] == SolveStatus.MAX_ITER
    x1, ref1, ctl1 = straight(12.0, k=1)
    ref1[..., :2] += 0.3 * np.array([-np.sin(x1[2]), np.cos(x1[2])])  # needs a QP
    config = SmootherConfig(max_iter=10)
    after = sm.smooth(x1, 0.0, ref1, ctl1, DT, cs)
    fresh = QPSmoother(P, config).smooth(x1, 0.0, ref1, ctl1, DT, cs)
    assert after.qp_iterations[0] > 0
    np.testing.assert_array_equal(after.states, fresh.states)
    np.testing.assert_array_equal(after.qp_iterations, fresh.qp_iterations)


def test_first_copies_finds_identical_rows_only() -> None:
    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 4, 3))
    b = rng.normal(size=(7, 5))
    a[3], b[3] = a[1], b[1]  # 3 = 1
    a[5], b[5] = a[1], b[1]  # 5 = 1 (its first copy, not 3)
    a[6] = a[2]  # equal in a (the key), not in b
    # 4 and 0 have the same key (the rows of a weighted by linspace(1, 2, 12)) without being
    # equal: 2 * 1 - 1 * 2 = 0 exactly
    a[0], b[4] = 0.0, b[0]
    a[4] = 0.0
    a[4, 0, 0], a[4, -1, -1] = 2.0, -1.0
    usable = np.ones(7, dtype=bool)
    np.testing.assert_array_equal(first_copies([a, b], usable), [-1, -1, -1, 1, -1, 1, -1])
    usable[1] = False  # an unusable candidate is nobody's original: 5 copies 3
    np.testing.assert_array_equal(first_copies([a, b], usable), [-1, -1, -1, -1, -1, 3, -1])
    assert np.all(first_copies([a[:1], b[:1]], usable[:1]) == -1)
    # NaN equals nothing (np.array_equal), -0.0 equals 0.0
    a[2, 0, 0], a[6, 0, 0], b[2], b[6] = np.nan, np.nan, 0.0, -0.0
    usable[:] = True
    np.testing.assert_array_equal(first_copies([a, b], usable), [-1, -1, -1, 1, -1, 1, -1])
    a[2, 0, 0] = a[6, 0, 0] = 1.5
    np.testing.assert_array_equal(first_copies([a, b], usable), [-1, -1, -1, 1, -1, 1, 2])


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_identical_candidates_are_solved_once(backend: str) -> None:
    # candidates with the same reference get the same result, solved once (the copy's work
    # counters are 0); the others as in a call without the copy. Before, each copy was solved
    # in its own slot (on SinD, 16-21 % of the candidates of the planner's calls are copies of
    # another: a stopped ego's lateral variants)
    x0, s0, ref_s, ref_c = feasible_reference(4, k=2, v0=9.0)
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-4.0, 4.0))
    cfg = SmootherConfig(skip_feasible=False, backend=backend)
    both = QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs)
    three = QPSmoother(P, cfg).smooth(x0, s0, ref_s[[0, 0, 1]], ref_c[[0, 0, 1]], DT, cs)
    np.testing.assert_array_equal(three.duplicate_of, [-1, 0, -1])
    np.testing.assert_array_equal(both.duplicate_of, [-1, -1])
    for field in ("states", "controls", "status", "dynamics_residual"):
        got, ref = getattr(three, field), getattr(both, field)
        np.testing.assert_array_equal(got[1], got[0])  # the copy is its original's result
        # the others as without the copy (to rounding: the batched array operations round
        # differently for another K)
        np.testing.assert_allclose(got[[0, 2]], ref, rtol=0.0, atol=1e-9)
    assert three.qp_iterations[1] == 0 and three.iterations[1] == 0
    np.testing.assert_array_equal(three.qp_iterations[[0, 2]], both.qp_iterations)
    assert np.all(three.iterations[[0, 2]] > 0)  # (qpsolvers reports no OSQP iterations)


@pytest.mark.parametrize("reuse_duals", [False, True])
def test_reset_gives_a_first_call(reuse_duals: bool) -> None:
    # OSQP adapts rho during a solve and keeps it, so a slot's next solve starts from it (and,
    # with reuse_duals, from its duals): a repeated call takes other OSQP iterations. After
    # reset() the call is a new smoother's first call, bitwise
    x0, ref_s, ref_c, cs = keep_out_case()
    sm = QPSmoother(P, SmootherConfig(reuse_duals=reuse_duals))
    first = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    again = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    sm.reset()
    after = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert not np.array_equal(again.qp_iterations, first.qp_iterations)
    np.testing.assert_array_equal(after.qp_iterations, first.qp_iterations)
    np.testing.assert_array_equal(after.states, first.states)
    np.testing.assert_array_equal(after.controls, first.controls)


@pytest.mark.parametrize("backend", [b for b in QP_BACKENDS if b != "osqp"])
def test_qpsolvers_backends_agree_with_osqp(backend: str) -> None:
    x0, s0, ref_s, ref_c = feasible_reference(8, k=2, v0=9.0)
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-4.0, 4.0))
    cfg = {"n_sqp_iter": 3, "eps_abs": 1e-8, "eps_rel": 1e-8}
    ref = smoother("osqp", **cfg).smooth(x0, s0, ref_s, ref_c, DT, cs)
    other = smoother(backend, n_sqp_iter=3).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert np.all(other.status == SolveStatus.SOLVED)
    np.testing.assert_allclose(other.states, ref.states, atol=1e-4)
    np.testing.assert_allclose(other.controls, ref.controls, atol=1e-4)


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("x0", {"x0": np.zeros(3)}),
        ("states", {"ref_states": np.zeros((2, 31, 3))}),
        ("controls", {"ref_controls": np.zeros((2, 29, 2))}),
        ("dt", {"dt": 0.0}),
        ("constraints", {"constraints": "vehicle"}),
    ],
)
def test_misuse_raises_value_error(field: str, kwargs: dict[str, object]) -> None:
    x0, ref_s, ref_c = straight(10.0)
    args: dict[str, object] = {
        "x0": x0,
        "steer0": 0.0,
        "ref_states": ref_s,
        "ref_controls": ref_c,
        "dt": DT,
        "constraints": ConstraintSet.from_vehicle(P),
    }
    args.update(kwargs)
    with pytest.raises(ValueError, match=field):
        QPSmoother(P).smooth(**args)  # type: ignore[arg-type]


def test_bad_config_raises() -> None:
    with pytest.raises(ValueError, match="n_sqp_iter"):
        SmootherConfig(n_sqp_iter=0)
    with pytest.raises(ValueError, match="backend"):
        SmootherConfig(backend="gurobi")


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"rho": -1.0}, "rho"),
        ({"rho": float("nan")}, "rho"),
        ({"eps_first": 0.0}, "eps_first"),
        ({"check_termination": -1}, "check_termination"),
        ({"time_limit": -1.0}, "time_limit"),
        ({"converged_tol": -1.0}, "converged_tol"),
        ({"trust_steer": 0.0}, "trust_steer"),
        ({"keepout_max_push": 0.0}, "keepout_max_push"),
        ({"keepout_activation": float("nan")}, "keepout_activation"),
    ],
)
def test_bad_solver_settings_raise_at_construction(change: dict[str, float], match: str) -> None:
    # (before, a negative rho was accepted here and failed inside OSQP's setup at the first
    # smooth call)
    with pytest.raises(ValueError, match=match):
        SmootherConfig(**change)  # type: ignore[arg-type]


# ------------------------------------------------------------------ no-correction shortcut


def test_feasible_rollout_reference_returned_unchanged() -> None:
    # exact KS rollouts inside every bound: returned as they are, SOLVED, without a QP
    x0, s0, ref_s, ref_c = feasible_reference(4, k=5, v0=12.0)
    cs = ConstraintSet.from_vehicle(P)
    res = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert np.all(res.status == SolveStatus.SOLVED)
    assert np.all(res.unchanged)
    assert np.all(res.iterations == 0) and np.all(res.qp_iterations == 0)
    assert np.all(res.dynamics_residual == 0.0)
    np.testing.assert_allclose(res.states, ref_s, atol=1e-9)
    np.testing.assert_allclose(res.controls, ref_c, atol=1e-12)
    # still exactly the KS rollout of the returned controls from x0 / steer0
    np.testing.assert_allclose(res.states, rollout_of(x0, s0, res.controls), atol=1e-9)
    assert_hard_bounds(cs, res.states, res.controls)
    # the same with a previous-cycle warm start (the shortcut does not depend on it)
    warm = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs, warm_controls=ref_c[::-1].copy())
    assert np.all(warm.unchanged) and np.all(warm.status == SolveStatus.SOLVED)
    np.testing.assert_allclose(warm.states, res.states, atol=1e-12)


def test_warm_shortcut_skips_only_references_that_do_not_start_at_x0() -> None:
    # with a warm start the shortcut rolls out only the references that start at x0 (within
    # skip_ref_tol): one 1e-3 m off there is smoothed; one 5e-5 m off is still its own rollout
    # to the tolerance and kept; the kept ones get the bits of the call without a warm start
    x0, s0, ref_s, ref_c = feasible_reference(4, k=4, v0=12.0)
    ref_s = ref_s.copy()
    ref_s[1, 0, 1] += 1e-3
    ref_s[3, 0, 0] += 5e-5
    cs = ConstraintSet.from_vehicle(P)
    cold = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs)
    warm = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs, warm_controls=ref_c[::-1].copy())
    assert cold.unchanged.tolist() == [True, False, True, True]
    np.testing.assert_array_equal(warm.unchanged, cold.unchanged)
    np.testing.assert_array_equal(warm.states[warm.unchanged], cold.states[cold.unchanged])
    assert warm.iterations[1] >= 1


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_straight_reference_unchanged_without_qp(backend: str) -> None:
    x0, ref_s, ref_c = straight(15.0)
    res = smoother(backend).smooth(x0, 0.0, ref_s, ref_c, DT, ConstraintSet.from_vehicle(P))
    assert np.all(res.status == SolveStatus.SOLVED) and np.all(res.unchanged)
    assert np.all(res.iterations == 0)
    np.testing.assert_allclose(res.states, ref_s, atol=1e-9)


def test_shortcut_only_for_consistent_references_meeting_every_row() -> None:
    x0, s0, ref_s, ref_c = feasible_reference(6, k=4, v0=12.0)
    ref_s[1, 10:, 1] += 0.05  # candidate 1: the states are not the rollout of its controls
    # a corridor along candidate 0's path, wide enough for every candidate
    path = ref_s[0, ::5]
    nrm = np.stack((-np.sin(path[:, 2]), np.cos(path[:, 2])), axis=-1)
    lane = (
        path[:, :2]
        - 20.0
        * np.stack((np.cos(path[0, 2]), np.sin(path[0, 2])))[None]
        * (np.arange(len(path)) == 0)[:, None]
    )
    wide = Corridor(lane, np.full(len(lane), 50.0), np.full(len(lane), -50.0))
    cs = ConstraintSet.from_vehicle(P).with_(corridor=wide)
    sm = QPSmoother(P)
    res = sm.smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert res.unchanged.tolist() == [True, False, True, True]
    assert res.iterations[1] >= 1 and np.all(res.iterations[[0, 2, 3]] == 0)
    # the same corridor moved 3 m to the left with +-1 m: candidate 0 runs outside it
    moved = Corridor(lane + 3.0 * nrm, np.full(len(lane), 1.0), np.full(len(lane), -1.0))
    res = sm.smooth(x0, s0, ref_s, ref_c, DT, cs.with_(corridor=moved))
    assert moved.evaluate(ref_s, ref_c, DT)[0].max() > 0.5
    assert not res.unchanged[0] and res.iterations[0] >= 1
    # an agent sitting on candidate 3's path half way
    t = ref_s.shape[1]
    mid = ref_s[3, t // 2]
    boxes = np.tile(np.array([mid[0], mid[1], mid[2], 4.5, 1.8]), (t, 1, 1))
    cs_ko = cs.with_(keep_out=KeepOut(boxes, np.ones((t, 1), dtype=bool), margin=0.3))
    res = sm.smooth(x0, s0, ref_s, ref_c, DT, cs_ko)
    assert not res.unchanged[3] and res.iterations[3] >= 1
    # switched off: every candidate goes through the QP
    off = QPSmoother(P, SmootherConfig(skip_feasible=False)).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert not np.any(off.unchanged) and np.all(off.iterations >= 1)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_stopped_candidate_needs_no_qp(backend: str) -> None:
    # standing still sits exactly on v >= 0 (and a = 0 within its bounds): rows linear in the
    # variables themselves are met without the shortcut's margin, so a stopped ego's
    # stand-still candidates need no QP (before: two QPs each, ~140 OSQP iterations, ending
    # INACCURATE on SinD at a red light)
    x0, ref_s, ref_c = straight(0.0, k=3)
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    lane = x0[:2] + np.outer(np.array([-10.0, 80.0]), fwd)
    cs = ConstraintSet.from_vehicle(P).with_(stop_line=StopLine(lane, 12.0))
    res = smoother(backend).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert res.unchanged.all()
    assert np.all(res.status == SolveStatus.SOLVED)
    assert res.qp_iterations.sum() == 0
    np.testing.assert_allclose(res.states, ref_s, atol=1e-12)
    # a row that is a linearisation keeps the margin: 1 mm from the stop line is not enough
    res = smoother(backend).smooth(
        x0, 0.0, ref_s, ref_c, DT, cs.with_(stop_line=StopLine(lane, 10.0 + 1e-4))
    )
    assert not res.unchanged.any()


def test_keepout_agent_prefilter_changes_no_row() -> None:
    # far-away agents (dropped by the pre-filter) must not change the keep-out rows
    x0, s0, ref_s, ref_c = feasible_reference(7, k=3, v0=10.0)
    t = ref_s.shape[1]
    rng = np.random.default_rng(0)
    near = np.zeros((t, 4, 5))
    near[..., :2] = ref_s[0, :, None, :2] + rng.uniform(-4.0, 4.0, (1, 4, 2))
    near[..., 2] = rng.uniform(-np.pi, np.pi, 4)
    near[..., 3:] = (4.5, 1.9)
    far = near.copy()
    far[..., :2] += 300.0
    valid = np.ones((t, 8), dtype=bool)
    both = KeepOut(np.concatenate((near, far), axis=1), valid, margin=0.3)
    only = KeepOut(near, valid[:, :4], margin=0.3)
    sm = QPSmoother(P)
    psi = ref_s[:, 1:, 2]
    rear = ref_s[:, 1:, :2] - P.b * np.stack((np.cos(psi), np.sin(psi)), axis=-1)
    c1, l1 = keepout_rows(sm, both, rear, psi)
    c2, l2 = keepout_rows(sm, only, rear, psi)
    assert np.isfinite(l2).sum() > 0
    np.testing.assert_array_equal(c1, c2)
    np.testing.assert_array_equal(l1, l2)


def keepout_rows(
    sm: QPSmoother, ko: KeepOut, rear: np.ndarray, psi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The smoother's keep-out rows ``(K, T, slots, 4)`` and lower bounds at nominals whose
    states 1..T have rear axles ``rear (K, T, 2)`` and yaws ``psi (K, T)``."""
    k_n, t_n = psi.shape
    s_bar = np.zeros((k_n, t_n + 1, 5))
    s_bar[:, 1:, :2], s_bar[:, 1:, 2] = rear, psi
    cs = ConstraintSet(keep_out=ko)
    rows = sm._position_rows(sm._layout(t_n, cs), cs, s_bar[:, 0], s_bar)
    return rows[5], rows[6]


def keepout_rows_reference(
    ko: KeepOut, rear: np.ndarray, psi: np.ndarray, cen: np.ndarray, n_slots: int
) -> tuple[np.ndarray, np.ndarray]:
    """The keep-out rows as their docstring states them, one candidate and step at a time in
    numpy with geometry's box functions (the compiled kernel must give the same bits)."""
    k_n, t_n = psi.shape
    offsets, radius = _disc_geometry(ko.ego_length, ko.ego_width)
    need = radius + ko.margin
    act = need + SmootherConfig().keepout_activation
    push = SmootherConfig().keepout_max_push
    boxes, valid = ko.agent_boxes[1:], ko.valid[1:]
    half_diag = 0.5 * np.hypot(boxes[..., 3], boxes[..., 4])
    vals = np.zeros((k_n, t_n, n_slots, 4))
    vals[..., 3] = 1.0
    lo = np.full((k_n, t_n, n_slots), -np.inf)
    # agents that come within act of the candidates' bounding box at some step
    box_lo, box_hi = cen.min(axis=0), cen.max(axis=0)  # (T, 2)
    out = np.maximum(
        np.maximum(box_lo[:, None] - boxes[..., :2], boxes[..., :2] - box_hi[:, None]), 0.0
    )
    lower = np.hypot(out[..., 0], out[..., 1]) - half_diag - np.abs(offsets).max()
    kept = np.flatnonzero(np.any(valid & (lower < act), axis=0))
    for k in range(k_n):
        for t in range(t_n):
            c, s = np.cos(boxes[t, kept, 2]), np.sin(boxes[t, kept, 2])
            gap = np.hypot(*(cen[k, t] - boxes[t, kept, :2]).T) - half_diag[t, kept]
            gap = np.where(valid[t, kept], gap, np.inf)
            near = np.argsort(gap, kind="stable")[: n_slots + 1]  # (the nearest centres)
            discs = cen[k, t] + offsets[:, None] * np.array([np.cos(psi[k, t]), np.sin(psi[k, t])])
            args = [a[near] for a in (c, s, 0.5 * boxes[t, kept, 3], 0.5 * boxes[t, kept, 4])]
            bx, by = boxes[t, kept[near], 0], boxes[t, kept[near], 1]
            pairs = [(d, i) for d in range(3) for i in range(near.size)]
            dist = np.array(
                [
                    closest_from_offsets(
                        discs[d, 0] - bx[i], discs[d, 1] - by[i], *(a[i] for a in args), 0.0, 0.0
                    )[0]
                    if valid[t, kept[near[i]]]
                    else np.inf
                    for d, i in pairs
                ]
            )
            for slot, pair in enumerate(np.argsort(dist, kind="stable")[:n_slots]):
                if not dist[pair] < act:
                    continue
                d, i = pairs[pair]
                px, py = discs[d]
                _, nx, ny, fx, fy = closest_from_offsets(
                    px - bx[i], py - by[i], *(a[i] for a in args), bx[i], by[i]
                )
                lever = P.b + offsets[d]
                g = nx * (lever * -np.sin(psi[k, t])) + ny * (lever * np.cos(psi[k, t]))
                lin = (nx * (px - fx) + ny * (py - fy)) - (nx * rear[k, t, 0] + ny * rear[k, t, 1])
                lin -= g * psi[k, t]
                vals[k, t, slot, :3] = nx, ny, g
                lo[k, t, slot] = min(need, dist[pair] + push) - lin
    return vals, lo


@pytest.mark.parametrize("seed", range(6))
def test_keepout_rows_equal_the_reference(seed: int) -> None:
    # random candidates among random agents: inside boxes, invalid agents, fewer agents than
    # slots and many more (the nearest-centre pre-selection)
    rng = np.random.default_rng(seed)
    k_n, t_n, m_n = 4, 7, [1, 2, 5, 12, 30, 3][seed]
    psi = rng.uniform(-np.pi, np.pi, (k_n, t_n))
    cen = rng.uniform(-8.0, 8.0, (k_n, t_n, 2))
    rear = cen - P.b * np.stack((np.cos(psi), np.sin(psi)), axis=-1)
    boxes = np.concatenate(
        (
            rng.uniform(-10.0, 10.0, (t_n + 1, m_n, 2)),
            rng.uniform(-np.pi, np.pi, (t_n + 1, m_n, 1)),
            rng.uniform(1.0, 6.0, (t_n + 1, m_n, 1)),
            rng.uniform(1.0, 3.0, (t_n + 1, m_n, 1)),
        ),
        axis=-1,
    )
    boxes[1:, 0, :2] = cen[0, :, :] + 0.2  # a centre inside an agent's box
    ko = KeepOut(boxes, rng.random((t_n + 1, m_n)) < 0.8, margin=0.3)
    cen = rear + P.b * np.stack((np.cos(psi), np.sin(psi)), axis=-1)  # (the smoother's)
    for n_slots in (1, 3, 5):
        sm = QPSmoother(P, SmootherConfig(keepout_slots=n_slots))
        got = keepout_rows(sm, ko, rear, psi)
        want = keepout_rows_reference(ko, rear, psi, cen, n_slots)
        assert np.isfinite(want[1]).any()
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def test_vehicle_rows_linearise_the_lateral_acceleration_and_engine_limit() -> None:
    # the compiled rows at random nominals: lateral acceleration and friction rows are the
    # first-order expansion of v^2 tan(delta) / l_wb about the nominal, tightened by at most
    # accel_margin; the acceleration bound is the engine limit a_max v_switch / v above v_switch
    rng = np.random.default_rng(3)
    k_n, t_n = 3, 6
    v = rng.uniform(0.0, 25.0, (k_n, t_n + 1))
    d = rng.uniform(-0.3, 0.3, (k_n, t_n + 1))
    a_mat, b_mat = rng.normal(size=(k_n, t_n, 5, 5)), rng.normal(size=(k_n, t_n, 5, 2))
    sm = QPSmoother(P)
    cs = ConstraintSet.from_vehicle(P).with_(lateral_accel=LateralAccelBound(3.0, P.wheelbase))
    lim = _row_limits(cs, None, DT, sm.config)
    out = _vehicle_rows_kernel(
        a_mat, b_mat, v, d, np.tan(d[:, :-1]), np.cos(d[:, :-1]), sm._veh, lim
    )
    v_dyn, in_lo, in_hi, st_lo, st_hi, lat_v, lat_lo, lat_hi, fr_v, fr_lo, fr_hi = out
    np.testing.assert_array_equal(
        v_dyn[..., 5:18],
        -a_mat[
            :, :, [0, 0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 3, 4], [0, 2, 3, 4, 1, 2, 3, 4, 2, 3, 4, 3, 4]
        ],
    )
    vb, db = v[:, :-1], d[:, :-1]
    ay = vb**2 * np.tan(db) / P.wheelbase
    ay_const = -0.5 * (lat_lo + lat_hi)  # the rows' constant term
    np.testing.assert_allclose(lat_v[..., 0] * vb + lat_v[..., 1] * db + ay_const, ay, atol=1e-9)
    # a small step: first order (the error is quadratic in the step)
    dv, dd = 1e-4, 1e-5
    ay_step = (vb + dv) ** 2 * np.tan(db + dd) / P.wheelbase
    lin = lat_v[..., 0] * (vb + dv) + lat_v[..., 1] * (db + dd) + ay_const
    assert np.abs(lin - ay_step).max() < 1e-6
    half = 0.5 * (lat_hi - lat_lo)
    tight = np.minimum(sm.config.accel_margin, np.abs(ay))
    np.testing.assert_allclose(half[:, 1:], 3.0 - tight[:, 1:], atol=1e-12)
    assert np.all(half[:, 0] >= np.abs(ay[:, 0]))  # the start's window
    np.testing.assert_allclose(fr_v[..., 0, 1:], lat_v, atol=0.0)
    np.testing.assert_allclose(fr_v[..., 1, 1:], -lat_v, atol=0.0)
    engine = np.where(vb > P.v_switch, P.a_max * P.v_switch / np.maximum(vb, 1e-9), P.a_max)
    np.testing.assert_allclose(in_hi[:, 0::2], np.minimum(engine, cs.accel.upper(vb)))
    np.testing.assert_array_equal(in_lo[:, -1], 0.0)  # the last steering rate
    np.testing.assert_array_equal(in_hi[:, -1], 0.0)
    assert np.all(st_lo <= st_hi)


def test_linear_prediction_and_step_offsets_are_the_linear_model() -> None:
    # the compiled recursion against the plain matrix recursion s_i+1 = A_i s_i + B_i u_i + c_i,
    # with Jacobians of the KS structure (unit diagonal, lower-triangular in (v, delta) -> yaw
    # -> (x, y)) from a real linearisation
    x0, s0, ref_s, ref_c = feasible_reference(11, k=3, v0=9.0)
    ks0 = centre_state_to_ks(ref_s[:, 0], np.full(3, s0), P)
    u = np.stack((ref_c[..., 0], steer_rates(ref_c[..., 1], DT)), axis=-1)
    s_bar, u_bar, nxt, a_mat, b_mat = ks_rollout_linearised(ks0, u, DT, P)
    aff = _step_offsets(nxt, a_mat, b_mat, s_bar, u_bar)
    want = nxt - np.einsum("ktij,ktj->kti", a_mat, s_bar[:, :-1])
    want -= np.einsum("ktij,ktj->kti", b_mat, u_bar)
    np.testing.assert_allclose(aff, want, rtol=0.0, atol=1e-9)
    rng = np.random.default_rng(2)
    du = u_bar + rng.normal(0.0, 0.1, u_bar.shape)
    got = _linear_prediction(ks0, a_mat, b_mat, aff, du)
    s = ks0.copy()
    for t in range(du.shape[1]):
        np.testing.assert_allclose(got[:, t], s, rtol=0.0, atol=1e-9)
        s = np.einsum("kij,kj->ki", a_mat[:, t], s) + np.einsum("kij,kj->ki", b_mat[:, t], du[:, t])
        s += aff[:, t]
    np.testing.assert_allclose(got[:, -1], s, rtol=0.0, atol=1e-9)
    # about the nominal itself the prediction is the rollout's next states
    np.testing.assert_allclose(
        _linear_prediction(ks0, a_mat, b_mat, aff, u_bar)[:, 1:], nxt, atol=1e-9
    )


# ------------------------------------------------------------------ accel0 (jerk continuity)


def test_accel0_pulls_first_acceleration_toward_it() -> None:
    # reference a_0 = 0 (steady 12 m/s); the acceleration applied before the plan was -3 m/s^2
    x0, ref_s, ref_c = straight(12.0)
    cs = ConstraintSet.from_vehicle(P)
    sm = QPSmoother(P, SmootherConfig(w_jerk=1.0, skip_feasible=False))
    base = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    res = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs, accel0=-3.0)
    assert np.all(res.status == SolveStatus.SOLVED), res.status
    assert np.all(np.abs(base.controls[:, 0, 0]) < 1e-3)
    assert np.all(res.controls[:, 0, 0] < -1.0), res.controls[:, 0, 0]
    # the jerk from accel0 is the smaller term than the reference's a_0 = 0 would give
    assert np.all(np.abs(res.controls[:, 0, 0] + 3.0) < 1.0)
    np.testing.assert_allclose(res.states, rollout_of(x0, 0.0, res.controls), atol=1e-9)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_accel0_first_step_jerk_within_bound(backend: str) -> None:
    # the reference starts at a_0 = 0 but -4 m/s^2 was applied: a 40 m/s^3 jump against a
    # 10 m/s^3 bound. The shortcut must not return it; the result meets the bound from accel0.
    x0, ref_s, ref_c = straight(12.0)
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-10.0, 10.0))
    sm = smoother(backend)
    plain = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert np.all(plain.unchanged)
    res = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs, accel0=-4.0)
    # (straight() gives two equal candidates: the second is the first's copy, no iterations)
    assert not np.any(res.unchanged) and np.all(res.iterations[res.duplicate_of < 0] >= 1)
    assert np.all(res.status == SolveStatus.SOLVED), res.status
    jerk0 = (res.controls[:, 0, 0] + 4.0) / DT
    assert np.all(np.abs(jerk0) <= 10.0 + 1e-3), jerk0
    assert_hard_bounds(cs, res.states, res.controls)
    np.testing.assert_allclose(res.states, rollout_of(x0, 0.0, res.controls), atol=1e-9)
    # an accel0 within the bound of the reference's a_0 keeps the shortcut
    near = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs, accel0=-0.5)
    assert np.all(near.unchanged)


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_solved_means_within_every_hard_constraint(backend: str) -> None:
    # from standstill a reference accelerating at 8 m/s^2 runs into the engine limit, whose
    # fall with the speed is steeper than the -2 m/s^3 jerk bound: the QP's jerk rows become
    # active. OSQP meets them to its tolerance only (relative to the largest row): its result
    # is 1.1e-3 m/s^2 per step beyond (0.011 m/s^3), with a dynamics residual of 1e-14. That
    # was SOLVED before round 28; SOLVED now also means ConstraintSet.hard_excess <= repair_tol
    # on the returned trajectory (the exact QP solvers of qpsolvers meet the rows and stay SOLVED)
    t = 30
    v = np.minimum(8.0 * np.arange(t + 1) * DT, 40.0)
    x = np.concatenate(([0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)))
    ref_s = np.stack((x, np.zeros_like(x), np.zeros_like(x), v), axis=-1)[None]
    ref_c = np.stack((np.diff(v) / DT, np.zeros(t)), axis=-1)[None]
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-2.0, 5.0))
    res = smoother(backend).smooth(np.zeros(4), 0.0, ref_s, ref_c, DT, cs)
    excess = cs.hard_excess(res.states, res.controls, DT)[0]
    assert res.dynamics_residual[0] < 1e-6 and not res.clipped[0]
    if backend == "osqp":
        assert res.status[0] == SolveStatus.INACCURATE and 1e-4 < excess < 1e-2, excess
    else:
        assert res.status[0] == SolveStatus.SOLVED and excess <= 1e-4, excess
    np.testing.assert_allclose(res.states, rollout_of(np.zeros(4), 0.0, res.controls), atol=1e-9)


def test_accel0_none_changes_nothing() -> None:
    x0, s0, ref_s, ref_c = feasible_reference(9, k=3, v0=12.0)
    ref_s = ref_s.copy()
    ref_s[:, 5:, 1] += 0.3  # not a rollout of its controls: goes through the QP
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-10.0, 10.0))
    a = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs)
    b = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs, accel0=None)
    for name in ("states", "controls", "status", "dynamics_residual", "iterations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    with pytest.raises(ValueError, match="accel0"):
        QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs, accel0=np.zeros(2))  # type: ignore[arg-type]
    nan = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs, accel0=float("nan"))
    assert np.all(nan.status == SolveStatus.NON_FINITE)


def test_accel0_out_of_reach_is_infeasible_status() -> None:
    # a first-step jerk window that the acceleration limits cannot meet: a status, no exception
    x0, ref_s, ref_c = straight(12.0)
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-1.0, 1.0))
    res = QPSmoother(P).smooth(x0, 0.0, ref_s, ref_c, DT, cs, accel0=-20.0)
    assert np.all(res.status == SolveStatus.INFEASIBLE)
    assert np.all(np.isfinite(res.states))


def test_lateral_rows_implied_by_friction_are_dropped() -> None:
    # a lateral bound at or above the friction limit is implied by the friction diamond rows:
    # the same QP as without it (no extra rows), so the same result
    x0, ref_s, ref_c = straight(12.0)
    ref_s = ref_s.copy()
    ref_s[:, 10:, 1] += 0.5  # needs a correction
    cs = ConstraintSet.from_vehicle(P)
    loose = cs.with_(lateral_accel=LateralAccelBound(P.a_max + 1.0, P.wheelbase))
    tight = cs.with_(lateral_accel=LateralAccelBound(4.0, P.wheelbase))
    a = QPSmoother(P).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    sm = QPSmoother(P)
    b = sm.smooth(x0, 0.0, ref_s, ref_c, DT, loose)
    assert not np.any(b.unchanged)
    np.testing.assert_array_equal(b.states, a.states)
    np.testing.assert_array_equal(b.controls, a.controls)
    sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert len(sm._cache) == 1  # the loose bound shares the structure without a lateral bound
    sm.smooth(x0, 0.0, ref_s, ref_c, DT, tight)
    assert len(sm._cache) == 2


def test_eps_first_loose_first_iteration_keeps_bounds() -> None:
    # a loose first QP is always followed by a tight one: the hard bounds hold as tightly
    x0, ref_s, ref_c = straight(12.0)
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-10.0, 10.0))
    res = QPSmoother(P, SmootherConfig(eps_first=1e-3)).smooth(
        x0, 0.0, ref_s, ref_c, DT, cs, accel0=-4.0
    )
    assert np.all(res.status == SolveStatus.SOLVED)
    assert np.all(res.iterations[res.duplicate_of < 0] == 2)  # (the second is a copy)
    assert np.all(np.abs((res.controls[:, 0, 0] + 4.0) / DT) <= 10.0 + 1e-3)
    assert_hard_bounds(cs, res.states, res.controls)


# ------------------------------------------------------------------ fused rollout + linearisation


def _rollout_then_linearise(
    ks0: np.ndarray,
    u: np.ndarray,
    dt: float,
    p: VehicleParams,
    substeps: int = 4,
    v_floor: float | None = None,
    steer_box: bool = False,
) -> tuple[np.ndarray, ...]:
    """ks_rollout_linearised's signature over the two separate calls."""
    return two_calls(ks0, u, dt, substeps, v_floor, steer_box, p)


@pytest.mark.parametrize("warm", [False, True])
def test_fused_linearisation_bookkeeping_matches_separate_calls(
    warm: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the smoother takes each linearisation from the rollout that produced the nominal: the
    # answer must be converged and that of rolling out and linearising separately (lane
    # changes that need two SQP iterations, next to agents, with a corridor)
    import solvers.qp_smoother as qp

    x0, ref_s, ref_c = straight(14.0, k=4)
    lat = np.array([0.0, 1.5, -1.5, 3.0])[:, None] * np.clip(np.arange(31) / 20.0, 0.0, 1.0)
    nrm = np.array([-np.sin(x0[2]), np.cos(x0[2])])
    ref_s[..., :2] += lat[..., None] * nrm
    lane = ref_s[0, :, :2]
    boxes = np.zeros((31, 2, 5))
    boxes[:, 0, :2] = ref_s[0, :, :2] + 25.0 * np.array([np.cos(x0[2]), np.sin(x0[2])])
    boxes[:, 1, :2] = ref_s[0, :, :2] + 3.5 * nrm + 8.0 * np.array([np.cos(x0[2]), np.sin(x0[2])])
    boxes[..., 2] = x0[2]
    boxes[..., 3:] = (4.5, 1.9)
    cs = ConstraintSet.from_vehicle(P).with_(
        corridor=Corridor(lane, np.full(31, 4.0), np.full(31, -4.0)),
        keep_out=KeepOut(boxes, np.ones((31, 2), dtype=bool), margin=0.3),
    )
    kw = {"warm_controls": shift_controls(ref_c)} if warm else {}
    fused = QPSmoother(P).smooth(x0, 0.0, ref_s, ref_c, DT, cs, **kw)  # type: ignore[arg-type]
    # one straight candidate kept by the shortcut, the lane changes through two SQP iterations;
    # the second QP must be linearised about the first one's rollout (a stale linearisation
    # leaves residuals of ~40 and MAX_ITER here)
    np.testing.assert_array_equal(fused.iterations, [0, 2, 2, 2])
    assert np.all(fused.status == SolveStatus.SOLVED)
    assert fused.dynamics_residual.max() < 1e-3
    monkeypatch.setattr(qp, "ks_rollout_linearised", _rollout_then_linearise)
    apart = QPSmoother(P).smooth(x0, 0.0, ref_s, ref_c, DT, cs, **kw)  # type: ignore[arg-type]
    np.testing.assert_array_equal(fused.status, apart.status)
    np.testing.assert_array_equal(fused.qp_iterations, apart.qp_iterations)
    np.testing.assert_allclose(fused.states, apart.states, atol=1e-9)
    np.testing.assert_allclose(fused.controls, apart.controls, atol=1e-9)


# ------------------------------------------------------------------ repair iteration


def test_repair_iteration_brings_a_rollout_back_inside_the_vehicle_bounds() -> None:
    # a 3.5 m lane change within 1 s at 20 m/s: after one QP its rollout leaves the friction
    # circle by ~0.02 m/s^2 (the QP's friction rows are linearised about the straight nominal);
    # the repair QP, linearised at that rollout, brings it back; a candidate already inside
    # the bounds (the mild lane change, second) is not repaired. Without the repair the last
    # resort clips the rollout's inputs to the bounds instead (not SOLVED then).
    x0, ref_s, ref_c = straight(20.0, k=2)
    nrm = np.array([-np.sin(x0[2]), np.cos(x0[2])])
    for i, (amp, ramp) in enumerate(((3.5, 10.0), (0.5, 30.0))):
        ref_s[i, :, :2] += (amp * np.clip(np.arange(31) / ramp, 0.0, 1.0))[:, None] * nrm
    cs = ConstraintSet.from_vehicle(P)
    plain = QPSmoother(P, SmootherConfig(n_sqp_iter=1, repair_iter=0))
    fixed = QPSmoother(P, SmootherConfig(n_sqp_iter=1, repair_iter=1))
    a = plain.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    b = fixed.smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    viol_a = cs.max_violation(a.states, a.controls, DT)
    viol_b = cs.max_violation(b.states, b.controls, DT)
    np.testing.assert_array_equal(a.clipped, [True, False])
    assert viol_a[0] < 1e-9 and a.dynamics_residual[0] > 1e-3
    assert a.status[0] == SolveStatus.INACCURATE
    assert viol_b[0] < 1e-4
    np.testing.assert_array_equal(b.clipped, [False, False])
    np.testing.assert_array_equal(b.iterations, [2, 1])
    assert b.dynamics_residual[0] < a.dynamics_residual[0]
    # the candidate that needed no repair is the same in both
    np.testing.assert_array_equal(a.states[1], b.states[1])


def test_accel_margin_keeps_a_fast_turn_inside_the_friction_circle() -> None:
    # a steady 28 m/s turn at 11.3 of 11.5 m/s^2, nudged 0.6 m in and out: the friction rows
    # are linearised in (v, delta), and without the margin both rollouts end 1e-3 / 9e-3 m/s^2
    # beyond the circle (residuals below residual_tol: no repair), so the last resort clips
    # them (INACCURATE then); with the margin the QPs' own solutions stay inside
    v, ay = 28.0, 11.3
    delta = float(np.arctan(ay * P.wheelbase / v**2))
    x0 = np.array([0.0, 0.0, 0.0, v])
    ctrl = np.zeros((2, 30, 2))
    ctrl[..., 1] = delta
    ref = rollout_of(x0, delta, ctrl)
    nrm = np.stack((-np.sin(ref[..., 2]), np.cos(ref[..., 2])), axis=-1)
    ramp = np.clip(np.arange(31) / 15.0, 0.0, 1.0)[:, None]
    ref[0, :, :2] += 0.6 * ramp * nrm[0]
    ref[1, :, :2] -= 0.6 * ramp * nrm[1]
    cs = ConstraintSet.from_vehicle(P)
    out, clipped, status = {}, {}, {}
    for margin in (0.0, 0.05):
        sm = QPSmoother(P, SmootherConfig(accel_margin=margin))
        res = sm.smooth(x0, delta, ref, ctrl, DT, cs)
        out[margin] = cs.evaluate(res.states, res.controls, DT)["friction"].max(axis=1)
        clipped[margin], status[margin] = res.clipped, res.status
    assert np.all(clipped[0.0]) and np.all(status[0.0] == SolveStatus.INACCURATE)
    assert not np.any(clipped[0.05]) and np.all(status[0.05] == SolveStatus.SOLVED)
    assert np.all(out[0.0] < 1e-9)
    assert np.all(out[0.05] < 1e-6)


def test_repair_config_is_validated() -> None:
    with pytest.raises(ValueError, match="repair_iter"):
        SmootherConfig(repair_iter=-1)
    with pytest.raises(ValueError, match="accel_margin"):
        SmootherConfig(accel_margin=-0.1)


# ------------------------------------------------------------------ last resort: clipped rollout


def test_rollouts_beyond_the_bounds_are_clipped_to_them() -> None:
    # lane changes of 3.5-7 m within 1 s at 20 m/s, one QP each (no repair): the QPs' friction
    # rows are linearised about the straight nominal and the rollouts of their inputs leave the
    # circle; the returned trajectories are the rollouts of those inputs clipped step by step:
    # every vehicle bound met, the KS rollout of the returned controls, never SOLVED
    x0, ref_s, ref_c = straight(20.0, k=3)
    nrm = np.array([-np.sin(x0[2]), np.cos(x0[2])])
    for i, amp in enumerate((3.5, 5.0, 7.0)):
        ref_s[i, :, :2] += (amp * np.clip(np.arange(31) / 10.0, 0.0, 1.0))[:, None] * nrm
    cs = ConstraintSet.from_vehicle(P)
    cfg = SmootherConfig(n_sqp_iter=1, repair_iter=0)
    res = QPSmoother(P, cfg).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert np.all(res.clipped)
    assert np.all(res.status == SolveStatus.INACCURATE)
    assert cs.max_violation(res.states, res.controls, DT).max() < 1e-9
    np.testing.assert_allclose(res.states, rollout_of(x0, 0.0, res.controls), atol=1e-9)
    # with the default iterations (a second QP, a repair) none needs the clip
    ok = QPSmoother(P).smooth(x0, 0.0, ref_s, ref_c, DT, cs)
    assert not np.any(ok.clipped)
    assert cs.max_violation(ok.states, ok.controls, DT).max() < 1e-4


def test_start_beyond_the_friction_circle_still_gets_feasible_qps() -> None:
    # an ego at 25 m/s steering at 14 m/s^2 of lateral acceleration (beyond the 11.5 m/s^2
    # circle): the start is what it is. The first step's friction rows leave a_0 a small
    # window (without it every QP was INFEASIBLE and the planner fell back to braking, which
    # adds to the excess); the last-resort check does not count the start's own excess; the
    # trajectories steer back inside the circle by the next state
    v = 25.0
    steer0 = float(np.arctan(14.0 * P.wheelbase / v**2))
    x0, ref_s, ref_c = straight(v, k=2)
    cs = ConstraintSet.from_vehicle(P)
    res = QPSmoother(P).smooth(x0, steer0, ref_s, ref_c, DT, cs)
    assert np.all(res.status == SolveStatus.INACCURATE)  # (a big correction: residual 0.09)
    assert not np.any(res.clipped)
    assert np.all(np.abs(res.controls[:, 0, 0]) < 0.1)
    fric = cs.friction.evaluate(res.states, res.controls, DT)
    assert fric[:, 1:].max() < 1e-6
    a_lat0 = v**2 * np.tan(steer0) / P.wheelbase
    assert np.all(np.hypot(res.controls[:, 0, 0], a_lat0) - a_lat0 < 1e-4)
    np.testing.assert_allclose(res.states, rollout_of(x0, steer0, res.controls), atol=1e-9)


class _Clock:
    """A clock that advances 1 s per reading (deterministic budgets)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        self.t += 1.0
        return self.t


@pytest.mark.parametrize("backend", QP_BACKENDS)
def test_time_budget_stops_starting_qps_in_the_given_order(
    backend: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    import solvers.qp_smoother as qs

    x0, s0, ref_s, ref_c = feasible_reference(6, k=4, v0=9.0)
    cs = ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds(-4.0, 4.0))
    cfg = SmootherConfig(skip_feasible=False, backend=backend)
    full = QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs)
    assert not full.over_budget.any() and np.all(full.iterations == 2)
    # no budget left: no QP at all; every candidate MAX_ITER with its first nominal's rollout
    none = QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs, time_budget_s=0.0)
    assert none.over_budget.all() and np.all(none.iterations == 0)
    assert np.all(none.status == SolveStatus.MAX_ITER)
    np.testing.assert_allclose(none.states, ref_s, atol=1e-4)  # (the references' rollouts)
    # a clock of 1 s per reading and a budget of 2.5 s: the readings at the start of the call
    # and before the first two QPs fit, the third does not, so the first two candidates in
    # ``order`` get one QP each and the rest none
    monkeypatch.setattr(qs, "_now", _Clock())
    part = QPSmoother(P, cfg).smooth(
        x0, s0, ref_s, ref_c, DT, cs, time_budget_s=2.5, order=np.array([3, 1, 0, 2])
    )
    np.testing.assert_array_equal(part.iterations, [0, 1, 0, 1])
    assert part.over_budget.all()  # (3 and 1 needed a second QP)
    np.testing.assert_array_equal(part.status[[0, 2]], [SolveStatus.MAX_ITER] * 2)
    assert np.all(np.isin(part.status[[1, 3]], (SolveStatus.SOLVED, SolveStatus.INACCURATE)))
    # a copy of a candidate the budget cut is cut with it
    dup = QPSmoother(P, cfg).smooth(
        x0, s0, ref_s[[0, 0, 1]], ref_c[[0, 0, 1]], DT, cs, time_budget_s=0.0
    )
    np.testing.assert_array_equal(dup.duplicate_of, [-1, 0, -1])
    assert dup.over_budget.all() and np.all(dup.status == SolveStatus.MAX_ITER)
    for bad in (np.array([0, 0, 1, 2]), np.array([0.0, 1.0, 2.0, 3.0]), np.arange(3)):
        with pytest.raises(ValueError, match="permutation"):
            QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs, order=bad)
    with pytest.raises(ValueError, match="time_budget_s"):
        QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs, time_budget_s=float("nan"))
    with pytest.raises(ValueError, match="time_budget_s"):
        QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs, time_budget_s=-1.0)


def _sampled_scene() -> tuple[dict[str, object], dict[str, object]]:
    """The bench's sampled K=12/T=30 scene (lane changes, agents ahead: every candidate needs
    QPs, some with active keep-out rows) and its warm-started next cycle."""
    from bench.solvers_bench import DT as BENCH_DT
    from bench.solvers_bench import make_scene, next_cycle

    sc = make_scene(12, 30, 20)
    first = QPSmoother(sc["params"]).smooth(
        sc["x0"], sc["steer0"], sc["ref_states"], sc["ref_controls"], BENCH_DT, sc["constraints"]
    )
    return sc, next_cycle(sc, first, follow=6)


def _smooth_scene(sm: QPSmoother, sc: dict[str, object], **kw: object) -> SmoothResult:
    from bench.solvers_bench import DT as BENCH_DT

    warm = {"warm_controls": sc["warm_controls"]} if "warm_controls" in sc else {}
    return sm.smooth(
        sc["x0"], sc["steer0"], sc["ref_states"], sc["ref_controls"], BENCH_DT,  # type: ignore[arg-type]
        sc["constraints"], **warm, **kw,  # type: ignore[arg-type]
    )  # fmt: skip


_RESULT_FIELDS = (
    "states", "controls", "status", "dynamics_residual", "iterations", "qp_iterations",
    "unchanged", "clipped", "duplicate_of", "over_budget",
)  # fmt: skip


@pytest.mark.parametrize("threads", [2, 3])
def test_threads_give_the_same_bits(threads: int) -> None:
    # the QPs of an SQP iteration on several threads: every slot keeps its own solver (and its
    # adapted rho and duals), so a first call, the repeated call and the warm-started next
    # cycle come out bit for bit as on one thread
    cold, warm = _sampled_scene()
    one, many = QPSmoother(P), QPSmoother(P, SmootherConfig(threads=threads))
    for sc in (cold, cold, warm):
        a, b = _smooth_scene(one, sc), _smooth_scene(many, sc)
        assert a.qp_iterations.sum() > 0 and not a.unchanged.all()
        for name in _RESULT_FIELDS:
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_threads_keep_the_time_budget_and_order(monkeypatch: pytest.MonkeyPatch) -> None:
    import solvers.qp_smoother as qs

    cold, _ = _sampled_scene()
    order = np.arange(12)[::-1].copy()
    # no budget left: no QP on any thread
    none = _smooth_scene(QPSmoother(P, SmootherConfig(threads=2)), cold, time_budget_s=0.0)
    assert none.over_budget.all() and np.all(none.iterations == 0)
    assert np.all(none.status == SolveStatus.MAX_ITER)
    # a clock of 1 s per reading: the threads read it in the order the QPs start (under their
    # lock), so the same QPs start as on one thread (the first 6 in ``order``)
    results = []
    for threads in (1, 2):
        monkeypatch.setattr(qs, "_now", _Clock())
        sm = QPSmoother(P, SmootherConfig(threads=threads))
        results.append(_smooth_scene(sm, cold, time_budget_s=6.5, order=order))
    a, b = results
    np.testing.assert_array_equal(a.iterations, [0] * 6 + [1] * 6)
    for name in _RESULT_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_a_threads_error_reaches_the_caller(monkeypatch: pytest.MonkeyPatch) -> None:
    cold, _ = _sampled_scene()
    sm = QPSmoother(P, SmootherConfig(threads=2))
    real = QPSmoother._solve_one
    seen: list[int] = []

    def failing(self: QPSmoother, struct: object, k: int, *args: object) -> object:
        seen.append(k)
        if k == 7:
            raise RuntimeError("slot 7 failed")
        return real(self, struct, k, *args)  # type: ignore[arg-type]

    monkeypatch.setattr(QPSmoother, "_solve_one", failing)
    with pytest.raises(RuntimeError, match="slot 7 failed"):
        _smooth_scene(sm, cold)
    assert 7 in seen


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"threads": 0}, "threads"),
        ({"threads": 1.5}, "threads"),
        ({"threads": True}, "threads"),
        ({"threads": 2, "backend": "qpsolvers:piqp"}, "threads > 1 needs backend='osqp'"),
    ],
)
def test_bad_threads_raise(kwargs: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SmootherConfig(**kwargs)  # type: ignore[arg-type]


def test_warm_up_loads_every_kernel_the_smoother_uses() -> None:
    # the constructor's warm-up must leave nothing to compile or load for a planning cycle: a
    # smoothing call with every kind of row (and a warm-started one) adds no kernel signature
    import solvers.dynamics as dyn
    import solvers.geometry as geo
    import solvers.qp_smoother as qps

    kernels = [
        qps._centres_kernel,
        qps._position_rows_kernel,  # (_keepout_kernel is compiled into it)
        qps._first_copies_kernel,
        qps._cost_kernel,
        qps._scatter_columns,
        qps._vehicle_rows_kernel,
        qps._ruiz_kernel,
        qps._rows_met_kernel,
        qps._step_offsets,
        qps._linear_prediction,
        qps._solver_qps,
        geo._project_kernel,
        geo._frame_kernel,
        dyn._clip_kernel,
        dyn._grid_kernel,
        dyn._yaw_kernel,
        dyn._position_kernel,
        dyn._clip_arrays,
        dyn._box_floor_arrays,
    ]
    QPSmoother(P)  # (warms up, once per process)
    before = [len(k.signatures) for k in kernels]
    assert min(before) >= 1
    x0, ref_s, ref_c, cs = keep_out_case()
    lane = np.stack((np.linspace(-10.0, 120.0, 40), np.zeros(40)), axis=-1)
    cs = cs.with_(
        corridor=Corridor(lane, np.full(40, 4.0), np.full(40, -4.0)),
        speed_limit=SpeedLimit(20.0),
        jerk=JerkBounds(),
        lateral_accel=LateralAccelBound(3.0, P.wheelbase),
    )
    sm = QPSmoother(P)
    res = sm.smooth(x0, 0.0, ref_s, ref_c, DT, cs, accel0=0.0)
    sm.smooth(res.states[0, 1], float(res.controls[0, 1, 1]), ref_s, ref_c, DT, cs,
              warm_controls=shift_controls(res.controls))  # fmt: skip
    # the clipping outside the rollouts' fixed point: linearisation, last resort, proposer's
    ks0 = np.broadcast_to(np.array([0.0, 0.0, 0.0, 12.0, 0.1]), (4, 5))
    u = np.full((4, 8, 2), 0.3)
    dyn.ks_linearise(ks0, u[:, 0], DT, P)
    dyn.ks_rollout_fast(ks0, u, DT, P, v_floor=0.0, steer_box=True, bounded=True)
    dyn.clip_inputs(ks0, u[:, 0], P)
    dyn.clip_accel_rate(ks0[:, 3], ks0[:, 4], u[:, 0, 0], u[:, 0, 1], P)  # (read-only views)
    # read-only inputs (another numba type) at the other entry points: no new compilation
    u.flags.writeable = False
    dyn.ks_rollout_fast(ks0, u, DT, P)
    dyn.ks_rollout_linearised(ks0, u, DT, P)
    lane.flags.writeable = False
    geo.project_to_polyline(lane, np.broadcast_to(np.array([3.0, 1.0]), (5, 2)))
    geo.polyline_frame(lane)
    assert [len(k.signatures) for k in kernels] == before
