"""The solvers' output contract on random, partly hostile calls (hypothesis).

Random constraint sets (every constraint type, with random and partly contradictory
parameters: stop lines behind the start, corridors that exclude the start, agents on the ego),
references that are KS rollouts or arbitrary (kinematically inconsistent) state sequences, some
with a NaN or inf, random starts (map coordinates up to 10 km, standstill, steering), dt and
horizons; the smoother also with warm starts and time budgets. Whatever the case, a call

* never raises (the inputs are well-formed: misuse is tested elsewhere),
* returns the documented shapes, finite states, a status per candidate,
* returns states that are the KS rollout of the returned controls from exactly x0 / steer0,
* returns every candidate but a NON_FINITE one within the vehicle's bounds (from a start whose
  own lateral acceleration is within them: a start beyond a bound is given),
* returns a SOLVED candidate only within every hard constraint of the set
  (``ConstraintSet.hard_excess`` at most ``repair_tol``; round 28: before, the QP's tolerance
  or the rollout's clipping to the engine limit left SOLVED ones beyond jerk, acceleration,
  lateral-acceleration, stop-line or terminal bounds by up to 4e-2 in the rows' units).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from solvers.constraints import (
    AccelBounds,
    ConstraintSet,
    Corridor,
    JerkBounds,
    KeepOut,
    LateralAccelBound,
    SpeedBounds,
    SpeedLimit,
    SteerRateBounds,
    StopLine,
    Terminal,
)
from solvers.dynamics import (
    VehicleParams,
    centre_state_to_ks,
    ks_rollout,
    ks_to_centre_state,
    lateral_accel,
    steer_rates,
)
from solvers.geometry import wrap_angle
from solvers.nlp_refiner import NLPRefiner, RefinerConfig
from solvers.qp_smoother import QPSmoother, SmoothResult
from solvers.status import SolveStatus
from tests.solvers.test_qp_smoother import rollout_of

P = VehicleParams()
VEHICLE = ConstraintSet.from_vehicle(P)
SETTINGS = settings(
    max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


def random_constraints(
    rng: np.random.Generator, t: int, x0: np.ndarray, dt: float
) -> ConstraintSet:
    """The vehicle bounds and a random subset of the scene constraints around ``x0``."""
    kw: dict[str, object] = {}
    fwd = np.array([np.cos(x0[2]), np.sin(x0[2])])
    lane = x0[:2] + np.outer(np.linspace(-20.0, 200.0, int(rng.integers(2, 60))), fwd)
    if rng.random() < 0.3:  # a bend
        lane[:, 1] += rng.normal(0.0, 20.0) * np.linspace(0.0, 1.0, len(lane)) ** 2
    if rng.random() < 0.2:  # bounds tighter than the vehicle's (kept by the QP's rows alone)
        kw["speed"] = SpeedBounds(0.0, rng.uniform(2.0, 40.0))
    if rng.random() < 0.2:
        v_switch = P.v_switch if rng.random() < 0.5 else None
        kw["accel"] = AccelBounds(-rng.uniform(0.5, 10.0), rng.uniform(0.5, 8.0), v_switch)
    if rng.random() < 0.2:
        rate = rng.uniform(0.05, 0.4)
        kw["steer_rate"] = SteerRateBounds(-rate, rate)
    if rng.random() < 0.5:
        kw["jerk"] = JerkBounds(-rng.uniform(0.1, 10.0), rng.uniform(0.1, 10.0))
    if rng.random() < 0.5:
        kw["lateral_accel"] = LateralAccelBound(rng.uniform(0.1, 8.0), P.wheelbase)
    if rng.random() < 0.5:  # offsets of either sign: the start may lie outside
        n = len(lane)
        left, right = rng.uniform(-1.0, 4.0), -rng.uniform(-1.0, 4.0)
        if left >= right:
            kw["corridor"] = Corridor(lane, np.full(n, left), np.full(n, right))
    if rng.random() < 0.4:
        kw["speed_limit"] = SpeedLimit(
            rng.uniform(0.0, 40.0) if rng.random() < 0.7 else rng.uniform(0.0, 40.0, t + 1)
        )
    if rng.random() < 0.4:  # also behind the start
        kw["stop_line"] = StopLine(lane, rng.uniform(-5.0, 80.0), active=bool(rng.random() < 0.8))
    if rng.random() < 0.5:
        m = int(rng.integers(0, 6))
        boxes = np.zeros((t + 1, m, 5))
        boxes[..., 0] = x0[0] + rng.uniform(-10.0, 60.0, m)
        boxes[..., 1] = x0[1] + rng.uniform(-6.0, 6.0, m)
        boxes[..., 0] += np.arange(t + 1)[:, None] * dt * rng.uniform(-10.0, 20.0, m)
        boxes[..., 2] = rng.uniform(-np.pi, np.pi, m)
        boxes[..., 3] = rng.uniform(0.3, 12.0, m)
        boxes[..., 4] = rng.uniform(0.3, 3.0, m)
        kw["keep_out"] = KeepOut(boxes, rng.random((t + 1, m)) < 0.9, rng.uniform(0.0, 1.5))
    if rng.random() < 0.3:
        xy = tuple(x0[:2] + rng.uniform(-10.0, 80.0, 2)) if rng.random() < 0.5 else None
        kw["terminal"] = Terminal(
            v_min=rng.uniform(-1.0, 10.0), v_max=rng.uniform(10.0, 40.0), xy=xy
        )
    return VEHICLE.with_(**kw)


def random_references(
    rng: np.random.Generator, k: int, t: int, dt: float, x0: np.ndarray, steer0: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(K, T+1, 4)`` states and ``(K, T, 2)`` controls: KS rollouts of random inputs, or
    arbitrary state sequences (with a NaN or inf in one of every four cases)."""
    kind = int(rng.integers(0, 4))
    if kind == 0:
        acc = rng.uniform(-8.0, 5.0, (k, t))
        ang = np.clip(steer0 + np.cumsum(rng.uniform(-0.05, 0.05, (k, t)), axis=1), -1.0, 1.0)
        ks0 = np.tile(centre_state_to_ks(x0, np.asarray(steer0), P), (k, 1))
        u = np.stack((acc, steer_rates(ang, dt)), axis=-1)
        states = ks_to_centre_state(ks_rollout(ks0, u, dt, P), P)
        return states, np.stack((acc, ang), axis=-1)
    states = np.zeros((k, t + 1, 4))
    v = np.abs(x0[3] + rng.normal(0.0, 5.0, (k, t + 1)))
    yaw = x0[2] + np.cumsum(rng.normal(0.0, 0.1 if kind == 1 else 0.5, (k, t + 1)), axis=1)
    states[..., 0] = x0[0] + np.cumsum(v * np.cos(yaw) * dt, axis=1)
    states[..., 1] = x0[1] + np.cumsum(v * np.sin(yaw) * dt, axis=1)
    states[..., 2], states[..., 3] = yaw, v
    states[:, 0] = x0
    controls = np.stack((rng.normal(0.0, 3.0, (k, t)), rng.normal(0.0, 0.3, (k, t))), axis=-1)
    if kind == 3:
        bad = (int(rng.integers(0, k)), int(rng.integers(0, t + 1)), int(rng.integers(0, 4)))
        states[bad] = rng.choice([np.nan, np.inf])
    return states, controls


def random_call(seed: int, k_choices: tuple[int, ...]) -> dict[str, object]:
    rng = np.random.default_rng(seed)
    k = int(rng.choice(k_choices))
    t = int(rng.choice([1, 2, 3, 10, 30, 40]))
    dt = float(rng.choice([0.1, 0.2, 0.5]))
    v0 = 0.0 if rng.random() < 0.2 else rng.uniform(0.0, 45.0)
    x0 = np.array([rng.uniform(-1e4, 1e4), rng.uniform(-1e4, 1e4), rng.uniform(-np.pi, np.pi), v0])
    steer0 = 0.0 if rng.random() < 0.5 else float(rng.uniform(-1.0, 1.0))
    states, controls = random_references(rng, k, t, dt, x0, steer0)
    return {
        "rng": rng,
        "x0": x0,
        "steer0": steer0,
        "states": states,
        "controls": controls,
        "dt": dt,
        "cs": random_constraints(rng, t, x0, dt),
        "accel0": None if rng.random() < 0.5 else float(rng.uniform(-12.0, 12.0)),
    }


def assert_contract(res: SmoothResult, call: dict[str, object]) -> None:
    x0, steer0, dt = call["x0"], call["steer0"], call["dt"]
    assert isinstance(x0, np.ndarray) and isinstance(steer0, float) and isinstance(dt, float)
    k, t1 = np.shape(call["states"])[:2]
    assert res.states.shape == (k, t1, 4) and res.controls.shape == (k, t1 - 1, 2)
    assert res.status.shape == (k,) and np.all(np.isin(res.status, [int(s) for s in SolveStatus]))
    assert np.all(np.isfinite(res.states)) and np.all(np.isfinite(res.controls))
    ok = res.status != SolveStatus.NON_FINITE
    if not ok.any():
        return
    # the KS rollout of the returned controls from x0 / steer0
    diff = np.abs(rollout_of(x0, steer0, res.controls[ok], dt) - res.states[ok])
    diff[..., 2] = np.abs(wrap_angle(diff[..., 2]))
    assert diff.max() < 1e-6 * max(1.0, float(np.abs(x0[:2]).max()) * 1e-3), diff.max()
    assert np.all(res.controls[ok, 0, 1] == steer0)
    # within the vehicle's bounds, from a start that is
    if (
        abs(float(lateral_accel(np.asarray(x0[3]), np.asarray(steer0), P.wheelbase)))
        < 0.8 * P.a_max
    ):
        viol = VEHICLE.max_violation(res.states[ok], res.controls[ok], dt)
        assert viol.max() < 1e-4, (viol.max(), res.status)
    # SOLVED: within every hard constraint of the set
    sol = res.status == SolveStatus.SOLVED
    if sol.any():
        cs = call["cs"]
        assert isinstance(cs, ConstraintSet)
        accel0 = call["accel0"]
        assert accel0 is None or isinstance(accel0, float)
        excess = cs.hard_excess(res.states[sol], res.controls[sol], dt, accel0)
        assert excess.max() <= 1e-4, (excess, res.status)


_SMOOTHERS: dict[int, QPSmoother] = {}


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1))
def test_smoother_output_contract_on_random_calls(seed: int) -> None:
    call = random_call(seed, (1, 2, 5, 18))
    rng = call["rng"]
    assert isinstance(rng, np.random.Generator)
    # a few smoothers kept over the examples: calls also start from other calls' duals and rho
    sm = _SMOOTHERS.setdefault(int(rng.integers(0, 3)), QPSmoother(P))
    controls = np.asarray(call["controls"])
    warm = controls + rng.normal(0.0, 0.1, controls.shape) if rng.random() < 0.3 else None
    budget = None if rng.random() < 0.7 else float(rng.uniform(0.0, 0.02))
    res = sm.smooth(
        call["x0"],
        call["steer0"],
        call["states"],
        controls,
        call["dt"],
        call["cs"],
        warm_controls=warm,
        accel0=call["accel0"],  # type: ignore[arg-type]
        time_budget_s=budget,
    )
    assert_contract(res, call)


_REFINERS: dict[str, NLPRefiner] = {}


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
@settings(
    max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(seed=st.integers(0, 2**32 - 1))
def test_refiner_output_contract_on_random_calls(solver: str, seed: int) -> None:
    call = random_call(seed, (1,))
    ref = _REFINERS.setdefault(
        solver, NLPRefiner(P, RefinerConfig(solver=solver, time_budget_s=0.2))
    )
    res = ref.refine(
        call["x0"],
        call["steer0"],
        call["states"],
        call["controls"],
        call["dt"],
        call["cs"],
        accel0=call["accel0"],  # type: ignore[arg-type]
    )
    assert_contract(res, call)
