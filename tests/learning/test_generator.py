"""The learned generator at planning time (``learning.generator``): the tracking rollout that
makes its paths drivable, the candidates it proposes and the per-process checkpoint cache."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from hybrid_planner.types import Candidates, wrap_angle
from learning.features import FeatureConfig, encode_scene
from learning.generator import LearnedGenerator, tracking_rollout
from learning.model import TrajectoryGenerator
from learning.train import CheckpointError, save_checkpoint
from solvers.dynamics import (
    VehicleParams,
    centre_state_to_ks,
    ks_rollout,
    ks_to_centre_state,
    steer_rates,
)
from tests.learning.synthetic import rich_scene, tiny_model_cfg
from tests.scenes import straight_road_scene

P = VehicleParams()
DT = 0.1
T = 40
TIMES = np.arange(1, T + 1) * DT


def _circle(radius: float, v: float) -> np.ndarray:
    """``(1, T, 2)`` a left turn on a circle through the origin (heading +x), centre (0, R)."""
    ang = v * TIMES / radius
    return np.stack((radius * np.sin(ang), radius - radius * np.cos(ang)), axis=-1)[None]


def _paths() -> dict[str, tuple[np.ndarray, float, float]]:
    """name -> (paths, speed now, steering now)."""
    stop_x = np.where(TIMES < 2.0, 10.0 * TIMES - 2.5 * TIMES**2, 10.0)  # 5 m/s^2 to a stop
    ang = 3.0 * TIMES / 3.0
    tight = np.stack((3.0 * np.sin(ang), 3.0 - 3.0 * np.cos(ang)), axis=-1)[None] * 0.4
    back = np.stack((-5.0 * TIMES, np.zeros(T)), axis=-1)[None]  # behind the ego
    wiggle = np.stack((8.0 * TIMES, 2.0 * np.sin(2.0 * TIMES)), axis=-1)[None]
    return {
        "straight": (np.stack((10.0 * TIMES, np.zeros(T)), axis=-1)[None], 10.0, 0.0),
        "circle": (_circle(30.0, 8.0), 8.0, 0.0),
        "stop": (np.stack((stop_x, np.zeros(T)), axis=-1)[None], 10.0, 0.0),
        "tight": (tight, 3.0, 1.05),
        "backwards": (back, 2.0, 0.0),
        "wiggle": (wiggle, 8.0, -0.2),
    }


def _rollout(name: str) -> tuple[np.ndarray, np.ndarray, float]:
    paths, v, steer0 = _paths()[name]
    states, controls = tracking_rollout(np.array([0.0, 0.0, 0.0, v]), steer0, paths, DT, P)
    return states, controls, steer0


# ------------------------------------------------------------------------ tracking rollout


def test_a_straight_path_at_constant_speed_is_reproduced() -> None:
    states, controls, _ = _rollout("straight")
    assert states.shape == (1, T + 1, 4) and controls.shape == (1, T, 2)
    np.testing.assert_array_equal(states[0, 0], [0.0, 0.0, 0.0, 10.0])
    np.testing.assert_allclose(states[0, 1:, :2], _paths()["straight"][0][0], atol=0.1)
    np.testing.assert_allclose(states[0, :, 3], 10.0, atol=1e-6)
    np.testing.assert_allclose(controls[0], 0.0, atol=1e-6)


def test_a_circle_is_followed_after_the_first_second() -> None:
    states, controls, _ = _rollout("circle")
    r = np.hypot(states[0, :, 0], states[0, :, 1] - 30.0)
    assert np.abs(r[10:] - 30.0).max() < 0.5
    pos_err = np.linalg.norm(states[0, 1:, :2] - _circle(30.0, 8.0)[0], axis=1)
    assert pos_err[10:].max() < 0.5
    # it steers into the turn: the steady-state angle atan(L / R)
    assert controls[0, -1, 1] == pytest.approx(math.atan(P.wheelbase / 30.0), abs=0.02)
    np.testing.assert_allclose(states[0, :, 3], 8.0, atol=0.01)


@pytest.mark.parametrize("name", list(_paths()))
def test_steering_angle_and_rate_stay_within_the_vehicles_limits(name: str) -> None:
    states, controls, steer0 = _rollout(name)
    steer = controls[0, :, 1]
    assert steer[0] == pytest.approx(steer0)
    assert steer.min() >= P.steer_min - 1e-9 and steer.max() <= P.steer_max + 1e-9
    rates = np.diff(steer) / DT
    assert rates.min() >= P.steer_rate_min - 1e-9, name
    assert rates.max() <= P.steer_rate_max + 1e-9, name
    assert np.all(np.isfinite(states)) and np.all(np.isfinite(controls))
    assert np.all(states[0, :, 3] >= 0.0), name  # never backwards
    if name == "tight":  # the limits are what holds it here
        assert steer.max() == pytest.approx(P.steer_max, abs=1e-6)


def test_a_path_that_stops_is_braked_to_a_standstill_never_backwards() -> None:
    states, controls, _ = _rollout("stop")
    v = states[0, :, 3]
    assert v.min() >= 0.0
    assert v[-1] == pytest.approx(0.0, abs=1e-9)
    assert controls[0, :, 0].min() >= -8.0 - 1e-9  # max_decel
    # it stops near the path's end (10 m): a step's lag at most
    assert abs(states[0, -1, 0] - 10.0) < 10.0 * DT
    assert np.all(np.diff(states[0, :, 0]) >= -1e-9)  # and does not roll back


def test_acceleration_is_within_the_trackers_limits() -> None:
    fast = np.stack((5.0 * TIMES + 10.0 * TIMES**2, np.zeros(T)), axis=-1)[None]  # 20 m/s^2
    states, controls = tracking_rollout(
        np.array([0.0, 0.0, 0.0, 5.0]), 0.0, fast, DT, P, max_decel=4.0
    )
    assert controls[0, :, 0].max() <= 3.0 + 1e-9  # ACCEL_MAX
    _, controls = tracking_rollout(
        np.array([0.0, 0.0, 0.0, 20.0]), 0.0, _paths()["stop"][0], DT, P, max_decel=4.0
    )
    assert controls[0, :, 0].min() >= -4.0 - 1e-9


def _reroll(states: np.ndarray, controls: np.ndarray, steer0: float) -> np.ndarray:
    ks0 = centre_state_to_ks(states[:, 0], steer0, P)
    u = np.stack((controls[..., 0], steer_rates(controls[..., 1], DT)), axis=-1)
    again = ks_to_centre_state(ks_rollout(ks0, u, DT, P), P)
    again[..., 2] = wrap_angle(again[..., 2])
    return again


@pytest.mark.parametrize("name", list(_paths()))
def test_states_are_the_rollout_of_the_controls(name: str) -> None:
    """Re-rolling the controls (steering moving linearly to the next angle, as Candidates
    hold them) reproduces the states up to the last one (the tracker integrates with one RK4
    sub-step, ks_rollout with four: ~1e-6 m)."""
    states, controls, steer0 = _rollout(name)
    again = _reroll(states, controls, steer0)
    d = again[:, :-1] - states[:, :-1]
    d[..., 2] = wrap_angle(d[..., 2])
    np.testing.assert_allclose(d, 0.0, atol=1e-4)


def test_the_last_state_is_the_rollout_of_the_controls_too() -> None:
    states, controls, steer0 = _rollout("circle")
    again = _reroll(states, controls, steer0)
    np.testing.assert_allclose(again[:, -1], states[:, -1], atol=1e-4)


def test_several_paths_at_once_are_independent() -> None:
    names = ("straight", "wiggle")
    both = np.concatenate([_paths()[n][0] for n in names])
    states, controls = tracking_rollout(np.array([0.0, 0.0, 0.0, 9.0]), 0.0, both, DT, P)
    for i, n in enumerate(names):
        s1, c1 = tracking_rollout(np.array([0.0, 0.0, 0.0, 9.0]), 0.0, both[i : i + 1], DT, P)
        np.testing.assert_allclose(states[i], s1[0], atol=1e-12, err_msg=n)
        np.testing.assert_allclose(controls[i], c1[0], atol=1e-12, err_msg=n)


# ------------------------------------------------------------------------ LearnedGenerator


def _generator(seed: int = 0, **kw: object) -> LearnedGenerator:
    torch.manual_seed(seed)
    return LearnedGenerator(TrajectoryGenerator(tiny_model_cfg(**kw), FeatureConfig()))


def _probs(source: tuple[str, ...]) -> list[float]:
    return [float(s.split("/p")[-1]) for s in source]


def test_propose_returns_candidates_most_likely_first() -> None:
    gen = _generator(n_modes=4)
    scene = rich_scene()
    cands = gen.propose(scene, 10, 0.1, P, max_candidates=3)
    assert isinstance(cands, Candidates)
    assert cands.k == 3 and cands.horizon == 10 and cands.dt == pytest.approx(0.1)
    assert [s.rsplit("/", 1)[0] for s in cands.source] == [f"learned/mode{r}" for r in range(3)]
    probs = _probs(cands.source)
    assert probs == sorted(probs, reverse=True)
    np.testing.assert_allclose(
        cands.states[:, 0], np.broadcast_to(scene.ego.state, (3, 4)), atol=1e-12
    )
    np.testing.assert_allclose(cands.controls[:, 0, 1], scene.ego.steer)
    assert gen.last_ms > 0.0
    # more candidates asked than there are modes: every mode, once
    assert gen.propose(scene, 10, 0.1, P, max_candidates=10).k == 4


def test_modes_are_the_networks_paths_in_the_scenes_frame_sorted_by_probability() -> None:
    gen = _generator(n_modes=3)
    scene = rich_scene()
    paths, prob = gen.modes(scene)
    assert paths.shape == (3, 10, 2)
    assert prob.sum() == pytest.approx(1.0)
    assert np.all(np.diff(prob) <= 0.0)
    enc = encode_scene(scene, gen.model.feature_cfg)
    with torch.no_grad():
        local, logits = gen.model({k: torch.from_numpy(v)[None] for k, v in enc.items()})
    order = torch.argsort(logits[0], descending=True).numpy()
    np.testing.assert_allclose(prob, torch.softmax(logits[0], 0).numpy()[order], atol=1e-6)
    x, y, yaw = scene.ego.state[:3]
    c, s = math.cos(yaw), math.sin(yaw)
    loc = local[0].double().numpy()[order]
    world = np.stack(
        (x + c * loc[..., 0] - s * loc[..., 1], y + s * loc[..., 0] + c * loc[..., 1]), axis=-1
    )
    np.testing.assert_allclose(paths, world, atol=1e-5)
    # an untrained model: about constant velocity along the ego's heading
    v = scene.ego.state[3]
    cv = np.stack((x + c * v * 0.1 * np.arange(1, 11), y + s * v * 0.1 * np.arange(1, 11)), -1)
    assert np.linalg.norm(paths - cv, axis=-1).max() < 0.5


def test_propose_rejects_another_horizon_or_step_and_no_candidates() -> None:
    gen = _generator()
    scene = straight_road_scene()
    with pytest.raises(ValueError, match="trained for"):
        gen.propose(scene, 40, 0.1, P, 2)
    with pytest.raises(ValueError, match="trained for"):
        gen.propose(scene, 10, 0.2, P, 2)
    with pytest.raises(ValueError, match="max_candidates"):
        gen.propose(scene, 10, 0.1, P, 0)


def test_from_checkpoint_shares_the_model_until_the_file_changes(tmp_path: Path) -> None:
    path = tmp_path / "ck.pt"
    torch.manual_seed(0)
    save_checkpoint(path, TrajectoryGenerator(tiny_model_cfg(), FeatureConfig()), {"run": 1})
    g1 = LearnedGenerator.from_checkpoint(path)
    g2 = LearnedGenerator.from_checkpoint(str(path))
    assert g1.model is g2.model
    assert g1.meta == {"run": 1} and g1.meta is not g2.meta  # meta copied per generator
    # the same file through another spelling of its path
    g3 = LearnedGenerator.from_checkpoint(tmp_path / "." / "ck.pt")
    assert g3.model is g1.model
    # rewritten with other weights (same size: the modification time tells)
    torch.manual_seed(1)
    save_checkpoint(path, TrajectoryGenerator(tiny_model_cfg(), FeatureConfig()), {"run": 2})
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))
    g4 = LearnedGenerator.from_checkpoint(path)
    assert g4.model is not g1.model and g4.meta == {"run": 2}
    w1 = dict(g1.model.state_dict())
    w4 = dict(g4.model.state_dict())
    assert any(not torch.equal(w1[k], w4[k]) for k in w1)
    assert LearnedGenerator.from_checkpoint(path).model is g4.model


def test_from_checkpoint_of_a_missing_or_broken_file_raises(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        LearnedGenerator.from_checkpoint(tmp_path / "missing.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError):
        LearnedGenerator.from_checkpoint(bad)
