"""Bad and edge-case input to the solvers package: a ValueError naming the argument for misuse,
a documented status otherwise, never NaN states under another status (the defects of the
round-12 probe, one test each; every test here failed before its fix)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from solvers.constraints import (
    AccelBounds,
    ConstraintSet,
    Corridor,
    FrictionCircle,
    JerkBounds,
    KeepOut,
    LateralAccelBound,
    SpeedBounds,
    SpeedLimit,
    SteerBounds,
    SteerRateBounds,
    StopLine,
    Terminal,
)
from solvers.dynamics import (
    VehicleParams,
    centre_state_to_ks,
    ks_linearise,
    ks_rollout,
    ks_rollout_fast,
    ks_rollout_linearised,
    ks_step,
    ks_step_linearised,
    ks_to_centre_state,
    steer_rates,
)
from solvers.fallback import max_brake_trajectory
from solvers.geometry import project_to_polyline, wrap_angle
from solvers.nlp_refiner import NLPRefiner, RefinerConfig
from solvers.qp_smoother import QPSmoother, SmootherConfig
from solvers.status import SolveStatus

P = VehicleParams()
VEHICLE = ConstraintSet.from_vehicle(P)
DT = 0.1


def straight(t: int = 10, v: float = 10.0, yaw: float = 0.0) -> tuple[np.ndarray, ...]:
    """x0 and a straight constant-speed reference (1, T+1, 4) / (1, T, 2) along ``yaw``."""
    x0 = np.array([0.0, 0.0, yaw, v])
    s = np.zeros((1, t + 1, 4))
    dist = v * DT * np.arange(t + 1)
    s[0, :, 0], s[0, :, 1] = dist * np.cos(yaw), dist * np.sin(yaw)
    s[0, :, 2], s[0, :, 3] = yaw, v
    return x0, s, np.zeros((1, t, 2))


def assert_finite_rollout(res: Any, x0: np.ndarray, steer0: float) -> None:
    """Finite states that are the KS rollout of the returned controls from x0 / steer0."""
    assert np.all(np.isfinite(res.states)) and np.all(np.isfinite(res.controls))
    np.testing.assert_array_equal(res.states[:, 0], np.broadcast_to(x0, res.states[:, 0].shape))
    ks0 = centre_state_to_ks(res.states[:, 0], steer0, P)
    ang = res.controls[..., 1].copy()
    ang[:, 0] = steer0
    rates = steer_rates(ang, DT)
    rates[:, -1] = 0.0
    u = np.stack((res.controls[..., 0], rates), axis=-1)
    again = ks_to_centre_state(ks_rollout(ks0, u, DT, P), P)
    again[..., 2] = wrap_angle(again[..., 2])
    np.testing.assert_allclose(again, res.states, atol=1e-6)


# ------------------------------------------------------------------ dynamics


@pytest.mark.parametrize("steer0", [2.0, -3.0, 1.6])
def test_bounded_rollout_from_a_steering_beyond_half_pi_is_finite(steer0: float) -> None:
    # (tan of an angle in (pi/2, pi) is negative: the speed cap's square root was NaN)
    ks0 = centre_state_to_ks(np.array([0.0, 0.0, 0.0, 10.0]), steer0, P)[None]
    states, u = ks_rollout_fast(ks0, np.zeros((1, 10, 2)), DT, P, bounded=True)
    assert np.all(np.isfinite(states)) and np.all(np.isfinite(u))


@pytest.mark.parametrize("steer0", [2.0, -3.0, np.pi / 2, -np.pi / 2, 1e3])
def test_start_steering_at_or_beyond_half_pi_is_non_finite(steer0: float) -> None:
    x0, s, c = straight()
    for res in (
        QPSmoother(P).smooth(x0, steer0, s, c, DT, VEHICLE),
        NLPRefiner(P).refine(x0, steer0, s, c, DT, VEHICLE),
    ):
        assert res.status.tolist() == [SolveStatus.NON_FINITE]
        assert np.all(np.isfinite(res.states))
        np.testing.assert_array_equal(res.states[0, 0], x0)


def test_start_steering_beyond_the_vehicle_limit_is_a_start_beyond_a_bound() -> None:
    # inside (-pi/2, pi/2) but beyond steer_max: solved like any start beyond a bound
    x0, s, c = straight(v=3.0)
    for res in (
        QPSmoother(P).smooth(x0, 1.3, s, c, DT, VEHICLE),
        NLPRefiner(P).refine(x0, 1.3, s, c, DT, VEHICLE),
    ):
        assert res.status[0] != SolveStatus.NON_FINITE
        assert_finite_rollout(res, x0, 1.3)


@pytest.mark.parametrize(
    ("dt", "rate", "steer0"), [(1.0, 0.3, 0.766), (0.5, 0.4, 0.8659999999999999)]
)
def test_fast_rollout_matches_sequential_when_the_angle_lands_on_its_limit(
    dt: float, rate: float, steer0: float
) -> None:
    # (0.766 + 0.3 = 1.066 = steer_max: one rollout landed on it, the other an ulp below and
    # overshot by a whole step, metres apart)
    ks0 = np.array([[0.0, 0.0, 0.0, 10.0, steer0]])
    u = np.zeros((1, 3, 2))
    u[..., 1] = rate
    seq = ks_rollout(ks0, u, dt, P)
    fast, u_clipped = ks_rollout_fast(ks0, u, dt, P)
    np.testing.assert_allclose(fast, seq, atol=1e-9)
    np.testing.assert_allclose(ks_rollout(ks0, u_clipped, dt, P), fast, atol=1e-9)
    assert np.all(fast[0, :, 4] <= P.steer_max + 1e-12)


@pytest.mark.parametrize(("acc", "v0"), [(0.7, 50.099999999999994), (1.3, 49.499999999999986)])
def test_fast_rollout_matches_sequential_when_the_speed_lands_on_v_max(
    acc: float, v0: float
) -> None:
    ks0 = np.array([[0.0, 0.0, 0.0, v0, 0.0]])
    u = np.zeros((1, 3, 2))
    u[..., 0] = acc
    seq = ks_rollout(ks0, u, 1.0, P)
    fast, u_clipped = ks_rollout_fast(ks0, u, 1.0, P)
    np.testing.assert_allclose(fast, seq, atol=1e-9)
    np.testing.assert_allclose(ks_rollout(ks0, u_clipped, 1.0, P), fast, atol=1e-9)
    assert np.all(fast[0, :, 3] <= P.v_max + 1e-12)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"b": np.inf}, "b"),
        ({"a_max": np.inf}, "a_max"),
        ({"length": np.inf}, "length"),
        ({"v_max": np.inf}, "v_max"),
        ({"v_min": np.nan}, "v_min"),
        ({"steer_rate_max": np.inf}, "steer_rate_max"),
        ({"steer_max": 2.0}, "steer_max"),
        ({"steer_min": -np.pi / 2}, "steer_min"),
        ({"steer_max": np.pi / 2}, "steer_max"),
        ({"width": "1.6"}, "width"),
    ],
)
def test_vehicle_params_reject_unusable_values(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=field):
        VehicleParams(**kw)


def test_vehicle_params_accept_commonroads_vehicles() -> None:
    pytest.importorskip("vehiclemodels")

    from vehiclemodels import (
        parameters_vehicle1,
        parameters_vehicle2,
        parameters_vehicle3,
        parameters_vehicle4,
    )

    from hybrid_planner.adapters._commonroad_solution import vehicle_params_from

    for make in (
        parameters_vehicle1.parameters_vehicle1,
        parameters_vehicle2.parameters_vehicle2,
        parameters_vehicle3.parameters_vehicle3,
        parameters_vehicle4.parameters_vehicle4,
    ):
        vehicle_params_from(make())  # (VehicleParams validates on construction)


def test_steer_rates_of_integer_angles_are_not_truncated() -> None:
    np.testing.assert_allclose(steer_rates(np.array([0, 1]), 0.3), [1 / 0.3, 0.0])
    assert steer_rates(np.array([0, 1]), 0.3).dtype == np.float64


def test_centre_state_to_ks_broadcasts_a_scalar_steering() -> None:
    states = np.arange(12.0).reshape(3, 4)
    ks = centre_state_to_ks(states, 0.25, P)
    assert ks.shape == (3, 5)
    np.testing.assert_array_equal(ks[:, 4], 0.25)
    np.testing.assert_array_equal(ks, centre_state_to_ks(states, np.full(3, 0.25), P))


_KS0 = np.array([[0.0, 0.0, 0.3, 10.0, 0.1]])
_U = np.full((1, 5, 2), 0.5)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: ks_rollout_fast(np.zeros((2, 5)), _U, DT, P), "u must have shape"),
        (lambda: ks_rollout_fast(_KS0[0], _U, DT, P), "ks0 must have shape"),
        (lambda: ks_rollout_fast(_KS0, _U[0], DT, P), "u must have shape"),
        (lambda: ks_rollout_fast(_KS0, _U, DT, P, substeps=0), "substeps"),
        (lambda: ks_rollout_fast(_KS0, _U, DT, P, substeps=2.0), "substeps"),
        (lambda: ks_rollout_fast(_KS0, -_U, 0.0, P, v_floor=0.0), "dt"),
        (lambda: ks_rollout_fast(_KS0, _U, DT, P, v_floor=np.nan), "v_floor"),
        (lambda: ks_rollout_fast(_KS0, _U, np.inf, P), "dt"),
        (lambda: ks_rollout_linearised(_KS0, _U, -0.1, P), "dt"),
        (lambda: ks_rollout_linearised(np.zeros((2, 5)), _U, DT, P), "u must have shape"),
        (lambda: ks_rollout(_KS0, _U, np.nan, P), "dt"),
        (lambda: ks_rollout(_KS0[0], _U, DT, P), "ks0 must have shape"),
        (lambda: ks_step(_KS0[0], _U[0, 0], DT, P, substeps=0), "substeps"),
        (lambda: ks_step(_KS0[0], _U[0, 0, :1], DT, P), "inputs must have shape"),
        (lambda: ks_step(_KS0[0, :4], _U[0, 0], DT, P), "KS states must have shape"),
        (lambda: ks_linearise(_KS0, np.zeros((1, 3)), DT, P), "inputs must have shape"),
        (lambda: ks_linearise(_KS0, np.zeros((1, 2)), 0.0, P), "dt"),
        (lambda: ks_step_linearised(_KS0, np.zeros((1, 2)), DT, P, substeps=-1), "substeps"),
    ],
)
def test_dynamics_entry_points_check_their_arguments(call: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_dynamics_entry_points_take_lists() -> None:
    states, u = ks_rollout_fast([[0.0, 0.0, 0.0, 10.0, 0.0]], [[[1.0, 0.1]]], DT, P)
    assert states.shape == (1, 2, 5) and u.shape == (1, 1, 2)
    np.testing.assert_allclose(states, ks_rollout([[0, 0, 0, 10, 0]], [[[1, 0.1]]], DT, P))


# ------------------------------------------------------------------ constraints


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"margin": np.nan}, "margin"),
        ({"margin": -0.1}, "margin"),
        ({"margin": np.inf}, "margin"),
        ({"ego_length": np.nan}, "ego_length"),
        ({"ego_length": 0.0}, "ego_length"),
        ({"ego_width": -1.0}, "ego_width"),
        ({"ego_width": np.inf}, "ego_width"),
    ],
)
def test_keep_out_rejects_a_margin_or_size_the_solvers_would_drop(
    kw: dict[str, float], field: str
) -> None:
    boxes = np.tile([[[20.0, 0.0, 0.0, 4.5, 1.8]]], (11, 1, 1))
    with pytest.raises(ValueError, match=f"KeepOut.{field}"):
        KeepOut(boxes, np.ones((11, 1), bool), **kw)


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"speed": AccelBounds()}, "speed"),
        ({"friction": SteerBounds()}, "friction"),
        ({"keep_out": "x"}, "keep_out"),
        ({"terminal": SpeedBounds()}, "terminal"),
        ({"extra": (object(),)}, "extra"),
        ({"extra": "evaluate"}, "extra"),
    ],
)
def test_constraint_set_checks_its_fields_types(kw: dict[str, Any], field: str) -> None:
    with pytest.raises(ValueError, match=f"ConstraintSet.{field}"):
        ConstraintSet(**kw)
    with pytest.raises(ValueError, match=f"ConstraintSet.{field}"):
        VEHICLE.with_(**kw)


def test_constraint_set_takes_a_list_of_extra_constraints() -> None:
    cs = ConstraintSet(extra=[SpeedBounds(0.0, 1.0)])  # type: ignore[arg-type]
    assert cs.extra == (SpeedBounds(0.0, 1.0),)
    _, s, c = straight()
    assert cs.evaluate(s, c, DT)["extra[0]"].max() == pytest.approx(9.0)


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: Terminal(xy=(np.nan, 0.0)), "Terminal.xy"),
        (lambda: Terminal(xy=5.0), "Terminal.xy"),  # (was taken as (5, 5))
        (lambda: Terminal(xy=(1.0, 2.0, 3.0)), "Terminal.xy"),
        (lambda: Terminal(xy=("a", "b")), "Terminal.xy"),
        (lambda: AccelBounds(v_switch=-1.0), "v_switch"),
        (lambda: AccelBounds(v_switch=0.0), "v_switch"),
        (lambda: AccelBounds(v_switch=np.nan), "v_switch"),
        (lambda: StopLine(np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, active="no"), "active"),
        (lambda: StopLine(np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, active=1), "active"),
        (lambda: LateralAccelBound(2.0, np.inf), "wheelbase"),
        (lambda: FrictionCircle(11.5, np.inf), "wheelbase"),
    ],
)
def test_constraint_constructors_reject_what_they_cannot_mean(build: Any, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        build()


def test_terminal_point_is_stored_as_two_floats() -> None:
    assert Terminal(xy=np.array([1, 2])).xy == (1.0, 2.0)
    assert StopLine(np.array([[0.0, 0.0], [1.0, 0.0]]), 1.0, active=np.bool_(False)).active is False


def _corridor() -> Corridor:
    return Corridor(np.array([[0.0, 0.0], [10.0, 0.0]]), np.ones(2), -np.ones(2))


def test_constraints_holding_arrays_compare_and_hash_by_identity() -> None:
    a, b = _corridor(), _corridor()
    assert a == a and a != b and hash(a) == hash(a)  # (== raised "truth value ambiguous")
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    ko = KeepOut(np.zeros((3, 1, 5)), np.zeros((3, 1), bool))
    for con in (StopLine(line, 5.0), ko, SpeedLimit(np.ones(3)), SpeedLimit(3.0)):
        assert con == con and hash(con) == hash(con)
    cs = ConstraintSet(corridor=a, keep_out=ko)
    assert cs == ConstraintSet(corridor=a, keep_out=ko)
    assert cs != ConstraintSet(corridor=b, keep_out=ko)
    assert len({cs, ConstraintSet(corridor=a, keep_out=ko)}) == 1
    # the scalar constraints and a set of them still compare by value
    assert ConstraintSet.from_vehicle(P) == ConstraintSet.from_vehicle(P)
    assert SpeedBounds(0.0, 3.0) == SpeedBounds(0.0, 3.0)


def test_constraints_copy_the_callers_arrays() -> None:
    line = np.array([[0.0, 0.0], [10.0, 0.0]])
    left, right = np.ones(2), -np.ones(2)
    corr, stop = Corridor(line, left, right), StopLine(line, 5.0)
    valid = np.ones((3, 1), bool)
    ko = KeepOut(np.zeros((3, 1, 5)), valid)
    limit = np.full(3, 5.0)
    vlim = SpeedLimit(limit)
    line[1] = (0.0, 10.0)
    left[:] = 0.0
    valid[:] = False
    limit[:] = 0.0
    for con in (corr, stop):
        np.testing.assert_array_equal(con.ref_xy, [[0.0, 0.0], [10.0, 0.0]])
        np.testing.assert_array_equal(con.frame.tangent, [[1.0, 0.0]])
    np.testing.assert_array_equal(corr.left_offset, [1.0, 1.0])
    assert ko.valid.all()
    np.testing.assert_array_equal(vlim.values(3), 5.0)


def test_jerk_and_rate_violations_of_integer_controls_are_not_truncated() -> None:
    s = np.zeros((1, 4, 4))
    ci = np.array([[[0, 0], [1, 1], [1, 1]]])
    cf = ci.astype(float)
    for con in (JerkBounds(-1.0, 1.0), SteerRateBounds(-1.0, 1.0)):
        np.testing.assert_allclose(con.evaluate(s, ci, 0.3), con.evaluate(s, cf, 0.3))
        assert con.evaluate(s, ci, 0.3)[0, 0] == pytest.approx(1 / 0.3 - 1.0)


# ------------------------------------------------------------------ refiner


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
@pytest.mark.parametrize(
    ("changes", "accel0"),
    [
        ({"jerk": JerkBounds(-np.inf, 8.0)}, 0.0),
        ({"jerk": JerkBounds(-8.0, np.inf)}, None),
        ({"speed_limit": SpeedLimit(np.r_[np.full(6, 20.0), np.full(5, np.inf)])}, None),
        ({"lateral_accel": LateralAccelBound(np.inf, P.wheelbase)}, None),
        ({"terminal": Terminal(xy=(10.0, 0.0), xy_tol=np.inf)}, None),
        ({"friction": FrictionCircle(np.inf, P.wheelbase)}, None),
    ],
)
def test_refiner_takes_an_infinite_bound_as_no_bound(
    solver: str, changes: dict[str, Any], accel0: float | None
) -> None:
    # (inf went into CasADi's parameters: INFEASIBLE / NON_FINITE after 0 iterations)
    x0, s, c = straight()
    cs = VEHICLE.with_(**changes)
    res = NLPRefiner(P, RefinerConfig(solver=solver)).refine(x0, 0.0, s, c, DT, cs, accel0=accel0)
    assert res.status.tolist() == [SolveStatus.SOLVED]
    np.testing.assert_allclose(res.states, s, atol=1e-6)
    assert QPSmoother(P).smooth(x0, 0.0, s, c, DT, cs, accel0=accel0).status.tolist() == [0]


@pytest.mark.parametrize(
    "changes",
    [
        {"speed": SpeedBounds(60.0, 70.0)},
        {"terminal": Terminal(v_min=60.0)},
        {"steer": SteerBounds(1.1, 1.2)},
        {"accel": AccelBounds(12.0, 13.0)},
        {"steer_rate": SteerRateBounds(0.5, 0.6)},
    ],
)
def test_refiner_bounds_that_exclude_each_other_are_infeasible(changes: dict[str, Any]) -> None:
    # (CasADi rejected lb > ub with an exception, reported NON_FINITE)
    x0, s, c = straight()
    cs = VEHICLE.with_(**changes)
    res = NLPRefiner(P).refine(x0, 0.0, s, c, DT, cs)
    assert res.status.tolist() == [SolveStatus.INFEASIBLE]
    assert res.iterations.tolist() == [0]
    assert_finite_rollout(res, x0, 0.0)
    assert QPSmoother(P).smooth(x0, 0.0, s, c, DT, cs).status.tolist() == [SolveStatus.INFEASIBLE]


@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"dt": np.inf}, "dt"),
        ({"dt": np.nan}, "dt"),
        ({"steer0": np.array([0.0, 0.1])}, "steer0"),
        ({"accel0": np.array([0.0, 1.0])}, "accel0"),
        ({"time_budget_s": -1.0}, "time_budget_s"),
        ({"time_budget_s": np.nan}, "time_budget_s"),
        ({"constraints": None}, "ConstraintSet"),
    ],
)
def test_refine_rejects_misuse_as_the_smoother_does(kw: dict[str, Any], match: str) -> None:
    x0, s, c = straight(t=4)
    args: dict[str, Any] = {"steer0": 0.0, "dt": DT, "constraints": VEHICLE, **kw}
    for call in (NLPRefiner(P).refine, QPSmoother(P).smooth):
        with pytest.raises(ValueError, match=match):
            call(
                x0,
                args["steer0"],
                s,
                c,
                args["dt"],
                args["constraints"],
                accel0=args.get("accel0"),
                time_budget_s=args.get("time_budget_s"),
            )


def test_prepare_rejects_a_non_constraint_set() -> None:
    with pytest.raises(ValueError, match="ConstraintSet"):
        NLPRefiner(P).prepare(4, DT, None)  # type: ignore[arg-type]


@pytest.mark.parametrize("field", ["max_iter", "qp_max_iter", "keepout_slots"])
@pytest.mark.parametrize("value", [np.nan, 2.5, True, 0, "3"])
def test_refiner_config_counts_are_integers(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=f"RefinerConfig.{field}"):
        RefinerConfig(**{field: value})


@pytest.mark.parametrize(
    "field",
    [
        "n_sqp_iter",
        "n_sqp_iter_warm",
        "repair_iter",
        "keepout_slots",
        "max_iter",
        "check_termination",
        "scaling_iter",
    ],
)
@pytest.mark.parametrize("value", [np.nan, 2.5, True])
def test_smoother_config_counts_are_integers(field: str, value: Any) -> None:
    with pytest.raises(ValueError, match=f"SmootherConfig.{field}"):
        SmootherConfig(**{field: value})


def test_refiner_config_weights_are_a_smoother_config() -> None:
    with pytest.raises(ValueError, match="RefinerConfig.weights"):
        RefinerConfig(weights=RefinerConfig())  # type: ignore[arg-type]


def test_refiner_config_takes_numpy_integers() -> None:
    cfg = RefinerConfig(max_iter=np.int64(20), keepout_slots=np.int32(2))
    assert type(cfg.max_iter) is int and type(cfg.keepout_slots) is int
    x0, s, c = straight(t=4)
    ko = KeepOut(np.tile([[[30.0, 0, 0, 4.5, 1.8]]], (5, 1, 1)), np.ones((5, 1), bool))
    res = NLPRefiner(P, cfg).refine(x0, 0.0, s, c, DT, VEHICLE.with_(keep_out=ko))
    assert res.status.tolist() == [SolveStatus.SOLVED]


# ------------------------------------------------------------------ fallback, geometry


@pytest.mark.parametrize(
    ("dt", "t", "match"),
    [
        (np.inf, 5, "dt"),
        (np.nan, 5, "dt"),
        ("0.1", 5, "dt"),
        (0.1, float("inf"), "T"),
        (0.1, 2.5, "T"),
        (0.1, True, "T"),
        (0.1, 0, "T"),
    ],
)
def test_max_brake_rejects_a_bad_dt_or_horizon(dt: Any, t: Any, match: str) -> None:
    lane = np.array([[0.0, 0.0], [100.0, 0.0]])
    with pytest.raises(ValueError, match=match):
        max_brake_trajectory(np.array([0.0, 0.0, 0.0, 10.0]), 0.0, lane, dt, t, P)


def test_max_brake_takes_a_numpy_integer_horizon() -> None:
    lane = np.array([[0.0, 0.0], [100.0, 0.0]])
    states, controls = max_brake_trajectory(
        np.array([0, 0, 0, 10.0]), 0.0, lane, DT, np.int64(5), P
    )
    assert states.shape == (6, 4) and controls.shape == (5, 2)


def test_wrap_angle_returns_angles_in_range_unchanged() -> None:
    rng = np.random.default_rng(0)
    a = rng.uniform(-np.pi, np.pi, 1000)
    np.testing.assert_array_equal(wrap_angle(a), a)  # (~20 % moved by an ulp before)
    assert wrap_angle(0.7) == 0.7 and isinstance(wrap_angle(0.7), np.floating)
    assert wrap_angle(np.pi) == np.pi and wrap_angle(-np.pi) == np.pi
    out = wrap_angle(np.array([3.5, -3.5, 7.0, -10.0, np.nan]))
    np.testing.assert_allclose(
        out[:4], [3.5 - 2 * np.pi, 2 * np.pi - 3.5, 7.0 - 2 * np.pi, -10.0 + 4 * np.pi]
    )
    assert np.isnan(out[4])
    assert np.all((out[:4] > -np.pi) & (out[:4] <= np.pi))


@pytest.mark.parametrize("yaw", [0.7, 0.1, -2.0, 3.0])
def test_every_solver_starts_exactly_at_x0(yaw: float) -> None:
    x0, s, c = straight(t=5, yaw=yaw)
    lane = np.array([[0.0, 0.0], [100.0 * np.cos(yaw), 100.0 * np.sin(yaw)]])
    fb, _ = max_brake_trajectory(x0, 0.0, lane, DT, 5, P)
    assert fb[0, 2] == yaw
    for res in (
        QPSmoother(P).smooth(x0, 0.0, s, c, DT, VEHICLE),
        NLPRefiner(P).refine(x0, 0.0, s, c, DT, VEHICLE),
    ):
        np.testing.assert_array_equal(res.states[0, 0], x0)


def test_project_to_polyline_takes_lists_and_checks_the_points() -> None:
    proj = project_to_polyline([[0, 0], [1, 0]], np.array([[0.5, 1.0]]))  # type: ignore[arg-type]
    assert proj.s.tolist() == [0.5] and proj.d.tolist() == [1.0]
    with pytest.raises(ValueError, match="pts"):
        project_to_polyline(np.array([[0.0, 0.0], [1.0, 0.0]]), np.zeros(4))
