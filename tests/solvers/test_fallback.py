"""Maximum-braking fallback: feasible, stops, never reverses, follows the lane."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from solvers.constraints import ConstraintSet
from solvers.dynamics import VehicleParams
from solvers.fallback import max_brake_trajectory
from solvers.geometry import project_to_polyline

P = VehicleParams()


def arc(radius: float, n: int = 80) -> np.ndarray:
    th = np.linspace(-0.2, 2.0, n)
    return np.stack((radius * np.sin(th), radius * (1 - np.cos(th))), axis=-1)


@settings(max_examples=15, deadline=None)
@example(v0=1e-9, radius=30.0, lateral=0.0, share=0.0)  # exactly the standstill threshold
@given(
    v0=st.floats(0.0, 40.0),
    radius=st.sampled_from([30.0, 80.0, 400.0]),
    lateral=st.floats(-1.0, 1.0),
    share=st.floats(-1.0, 1.0),
)
def test_feasible_stopping_trajectory(
    v0: float, radius: float, lateral: float, share: float
) -> None:
    # an initial steering angle whose lateral acceleration is feasible (up to 0.9 a_max)
    steer0 = share * min(0.1, float(np.arctan(0.9 * P.a_max * P.wheelbase / max(v0, 1.0) ** 2)))
    lane = arc(radius)
    x0 = np.array([0.0, lateral, 0.0, v0])
    states, controls = max_brake_trajectory(x0, steer0, lane, 0.1, 50, P)
    assert states.shape == (51, 4) and controls.shape == (50, 2)
    np.testing.assert_allclose(states[0], x0, atol=1e-12)
    assert controls[0, 1] == pytest.approx(steer0)
    viol = ConstraintSet.from_vehicle(P).evaluate(states[None], controls[None], 0.1)
    for name, v in viol.items():
        assert v.max() < 1e-9, name
    assert states[:, 3].min() >= 0.0
    assert np.all(np.diff(states[:, 3]) <= 1e-12)
    # 5 s is enough to stop from 40 m/s at the friction-limited deceleration
    assert states[-1, 3] == 0.0


def test_follows_the_lane_while_braking() -> None:
    lane = arc(60.0)
    states, _ = max_brake_trajectory(np.array([0.0, 0.0, 0.0, 12.0]), 0.0, lane, 0.1, 40, P)
    d = project_to_polyline(lane, states[:, :2]).d
    assert np.abs(d).max() < 0.5


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="x0"):
        max_brake_trajectory(np.zeros(3), 0.0, arc(50.0), 0.1, 10, P)
    with pytest.raises(ValueError, match="ref_xy"):
        max_brake_trajectory(np.zeros(4), 0.0, np.zeros((1, 2)), 0.1, 10, P)
    with pytest.raises(ValueError, match="T must"):
        max_brake_trajectory(np.zeros(4), 0.0, arc(50.0), 0.1, 0, P)
