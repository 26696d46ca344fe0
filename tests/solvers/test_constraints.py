"""Constraint library: analytic violations of each constraint and validation errors."""

from __future__ import annotations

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
from solvers.dynamics import VehicleParams

DT = 0.1
P = VehicleParams()


def traj(v: float = 10.0, t: int = 10) -> tuple[np.ndarray, np.ndarray]:
    s = np.zeros((1, t + 1, 4))
    s[0, :, 0] = np.arange(t + 1) * v * DT
    s[0, :, 3] = v
    return s, np.zeros((1, t, 2))


def test_bounds_zero_inside_and_exact_outside() -> None:
    s, c = traj(10.0)
    assert SpeedBounds(0.0, 12.0).evaluate(s, c, DT).max() == 0.0
    np.testing.assert_allclose(SpeedBounds(0.0, 8.0).evaluate(s, c, DT), 2.0)
    c[0, 3, 0] = -13.0
    viol = AccelBounds(-11.5, 11.5).evaluate(s, c, DT)
    assert viol.shape == (1, 10) and viol[0, 3] == pytest.approx(1.5) and viol.sum() == 1.5
    # engine limit above v_switch: a <= a_max v_switch / v
    c[0, 3, 0] = 9.0
    lim = 11.5 * 7.319 / 10.0
    assert AccelBounds(-11.5, 11.5, 7.319).evaluate(s, c, DT)[0, 3] == pytest.approx(9.0 - lim)
    c[0, :, 1] = np.linspace(0.0, 0.9, 10)  # 0.1 rad per step = 1 rad/s
    np.testing.assert_allclose(SteerRateBounds(-0.4, 0.4).evaluate(s, c, DT)[0, :-1], 0.6)
    assert SteerRateBounds(-0.4, 0.4).evaluate(s, c, DT)[0, -1] == 0.0  # last step held
    assert SteerBounds(-0.5, 0.5).evaluate(s, c, DT)[0, -1] == pytest.approx(0.4)


def test_jerk_lateral_and_friction() -> None:
    s, c = traj(10.0)
    c[0, 5, 0] = 1.0  # jumps of +1 and -1 m/s^2 in one step: 10 m/s^3
    j = JerkBounds(-8.0, 8.0).evaluate(s, c, DT)
    assert j[0, 4] == pytest.approx(2.0) and j[0, 5] == pytest.approx(2.0) and j[0, -1] == 0.0
    c[0, :, 1] = np.arctan(6.0 * P.wheelbase / 100.0)  # 6 m/s^2 lateral at 10 m/s
    np.testing.assert_allclose(LateralAccelBound(5.0, P.wheelbase).evaluate(s, c, DT), 1.0)
    c[0, :, 0] = 0.0
    c[0, 2, 0] = 10.0
    fr = FrictionCircle(11.5, P.wheelbase).evaluate(s, c, DT)
    assert fr[0, 2] == pytest.approx(np.hypot(10.0, 6.0) - 11.5) and fr[0, 0] == 0.0


def test_corridor_stop_line_speed_limit_terminal() -> None:
    s, c = traj(10.0)  # along +x from 0 to 10 m
    ref = np.array([[-5.0, 0.0], [20.0, 0.0]])
    s[0, :, 1] = 1.5
    corr = Corridor(ref, np.full(2, 1.0), np.full(2, -1.0))
    np.testing.assert_allclose(corr.evaluate(s, c, DT), 0.5)
    stop = StopLine(ref, s_stop=5.0 + 8.0)  # arc length from the polyline start
    v = stop.evaluate(s, c, DT)
    np.testing.assert_allclose(v[0, -1], 2.0)
    assert v[0, :9].max() == 0.0
    assert StopLine(ref, 13.0, active=False).evaluate(s, c, DT).max() == 0.0
    lim = SpeedLimit(np.full(11, 9.0)).evaluate(s, c, DT)
    np.testing.assert_allclose(lim, 1.0)
    term = Terminal(v_max=4.0, xy=(10.0, 1.5), xy_tol=0.1).evaluate(s, c, DT)
    assert term[0, -1] == pytest.approx(6.0) and term[0, :-1].max() == 0.0


def test_keep_out_margin() -> None:
    s, c = traj(0.0)
    boxes = np.zeros((11, 1, 5))
    boxes[..., 0] = 4.508 / 2 + 2.0 + 1.0  # 1 m gap to a 4 m long agent
    boxes[..., 3:] = (4.0, 1.6)
    ko = KeepOut(boxes, np.ones((11, 1), bool), margin=1.5)
    np.testing.assert_allclose(ko.evaluate(s, c, DT), 0.5, atol=1e-9)
    assert KeepOut(boxes, np.zeros((11, 1), bool), margin=1.5).evaluate(s, c, DT).max() == 0.0


def test_constraint_set_from_vehicle() -> None:
    cs = ConstraintSet.from_vehicle(P)
    assert cs.speed == SpeedBounds(0.0, P.v_max)
    assert cs.steer_rate == SteerRateBounds(-0.4, 0.4)
    assert cs.accel is not None and cs.accel.v_switch == P.v_switch
    s, c = traj(10.0)
    viol = cs.evaluate(s, c, DT)
    assert set(viol) == {"speed", "accel", "steer", "steer_rate", "friction"}
    assert cs.max_violation(s, c, DT).tolist() == [0.0]
    cs2 = cs.with_(speed_limit=SpeedLimit(5.0))
    assert cs2.max_violation(s, c, DT)[0] == pytest.approx(5.0)


def test_hard_excess_counts_the_hard_constraints_in_the_rows_units() -> None:
    s, c = traj(10.0)
    cs = ConstraintSet.from_vehicle(P).with_(
        jerk=JerkBounds(-8.0, 8.0),
        lateral_accel=LateralAccelBound(5.0, P.wheelbase),
        # the soft ones are not counted, however far off
        speed_limit=SpeedLimit(1.0),
        corridor=Corridor(np.array([[-5.0, 20.0], [20.0, 20.0]]), np.ones(2), -np.ones(2)),
    )
    assert cs.hard_excess(s, c, DT).tolist() == [0.0]
    # jerk as the change of acceleration over a step: 2 m/s^3 beyond over 0.1 s = 0.2 m/s^2
    c[0, 5, 0] = 1.0
    assert cs.hard_excess(s, c, DT)[0] == pytest.approx(0.2)
    # with accel0, the first step's change from it too: (1 - (-0.5)) / 0.1 = 15 m/s^3, 7 beyond
    c[0, 5, 0] = 0.0
    c[0, 0, 0] = 1.0
    assert cs.hard_excess(s, c, DT)[0] == pytest.approx(0.2)  # (a_1 - a_0: -10 m/s^3)
    assert cs.hard_excess(s, c, DT, accel0=-0.5)[0] == pytest.approx(0.7)
    # the engine limit of AccelBounds (a <= a_max v_switch / v above v_switch)
    c[0, 0, 0] = 0.0
    c[0, 3:5, 0] = 9.0  # 9 - 11.5 * 7.319 / 10 = 0.583 beyond (no jerk bound in this set)
    cs_acc = ConstraintSet.from_vehicle(P)
    assert cs_acc.hard_excess(s, c, DT)[0] == pytest.approx(9.0 - 11.5 * P.v_switch / 10.0)
    # stop line [m] and terminal [m/s]
    c[0, 3:5, 0] = 0.0
    ref = np.array([[-5.0, 0.0], [20.0, 0.0]])
    cs_line = ConstraintSet(stop_line=StopLine(ref, 13.0), terminal=Terminal(v_max=9.5))
    assert cs_line.hard_excess(s, c, DT)[0] == pytest.approx(2.0)  # 15 m along, 13 allowed
    assert ConstraintSet(terminal=Terminal(v_max=9.5)).hard_excess(s, c, DT)[0] == 0.5


def test_hard_excess_leaves_out_what_the_start_fixes() -> None:
    s, c = traj(10.0)
    s[0, 0, 3] = 14.0  # the start's speed beyond SpeedBounds(0, 12): given
    c[0, 0, 1] = 0.6  # its steering angle beyond SteerBounds(-0.5, 0.5): given
    cs = ConstraintSet(
        speed=SpeedBounds(0.0, 12.0),
        steer=SteerBounds(-0.5, 0.5),
        lateral_accel=LateralAccelBound(1.0, P.wheelbase),  # 10^2 tan(0.6) / l at step 0: given
    )
    assert cs.hard_excess(s, c, DT)[0] == 0.0
    s[0, 1, 3] = 12.5  # at state 1 it counts
    assert cs.hard_excess(s, c, DT)[0] == pytest.approx(0.5)
    # the friction circle at step 0 only beyond the start's own lateral part
    s, c = traj(10.0)
    c[0, 0, 1] = np.arctan(12.0 * P.wheelbase / 100.0)  # 12 m/s^2 lateral, beyond a_max
    fr = ConstraintSet(friction=FrictionCircle(P.a_max, P.wheelbase))
    assert fr.hard_excess(s, c, DT)[0] == pytest.approx(0.0, abs=1e-12)
    c[0, 0, 0] = 5.0
    assert fr.hard_excess(s, c, DT)[0] == pytest.approx(np.hypot(5.0, 12.0) - 12.0)
    with pytest.raises(ValueError, match="dt"):
        fr.hard_excess(s, c, 0.0)


@pytest.mark.parametrize(
    ("build", "field"),
    [
        (lambda: SpeedBounds(5.0, 1.0), "SpeedBounds"),
        (lambda: Corridor(np.zeros((1, 2)), np.zeros(1), np.zeros(1)), "ref_xy"),
        (lambda: Corridor(np.eye(2), np.zeros(3), np.zeros(2)), "left_offset"),
        (lambda: Corridor(np.eye(2), np.full(2, np.nan), np.zeros(2)), "left_offset"),
        (lambda: Corridor(np.eye(2), np.ones(2), np.full(2, -np.inf)), "right_offset"),
        (lambda: KeepOut(np.zeros((3, 2, 4)), np.ones((3, 2), bool)), "agent_boxes"),
        (lambda: KeepOut(np.zeros((3, 2, 5)), np.ones((3, 1), bool)), "valid"),
        (lambda: SpeedLimit(np.ones((2, 2))), "v_max"),
    ],
)
def test_misuse_raises(build: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        build()  # type: ignore[operator]


def test_trajectory_shapes_checked() -> None:
    with pytest.raises(ValueError, match="controls"):
        ConstraintSet.from_vehicle(P).evaluate(np.zeros((1, 11, 4)), np.zeros((1, 9, 2)), DT)
