"""Scene encoding of the learned fast pathway (``learning.features``): invariance to where the
scene lies, agent and lane selection, history interpolation, flags, configuration, frames,
targets and the left-right mirror."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from hybrid_planner.geometry import from_frame, to_frame
from hybrid_planner.types import AgentKind, Agents, EgoState, Scene, StopLine, TrafficLightState
from learning.features import (
    N_KINDS,
    POS_SCALE,
    SPEED_SCALE,
    FeatureConfig,
    encode_scene,
    future_targets,
    mirror_signs,
)
from tests.learning.synthetic import mirror_scene, rich_scene, transform_scene
from tests.scenes import LANE_WIDTH, make_agents, straight_road_scene

CFG = FeatureConfig()
P = CFG.segment_points
N_H = len(CFG.history_s)


def _ego_scene(history: np.ndarray, valid: np.ndarray, dt: float, v: float) -> Scene:
    ego = EgoState(np.array([0.0, 0.0, 0.0, v]), 4.5, 1.8, history=history, history_valid=valid)
    return Scene(t=0.0, dt=dt, ego=ego, agents=Agents.empty())


def _straight_history(v: float, n: int, dt: float) -> np.ndarray:
    """``(n, 4)`` rows oldest first, the last one step before now, along +x at speed v."""
    back = np.arange(n, 0, -1) * dt
    return np.stack((-v * back, np.zeros(n), np.zeros(n), np.full(n, v)), axis=1)


# ------------------------------------------------------------------------ invariance


@pytest.mark.parametrize(
    ("theta", "shift"),
    [(0.0, (250.0, -80.0)), (2.1, (-130.0, 47.0)), (-math.pi / 2, (0.0, 0.0)), (3.0, (5e3, 4e3))],
)
def test_features_do_not_depend_on_where_the_scene_lies(
    theta: float, shift: tuple[float, float]
) -> None:
    scene = rich_scene()
    ref = encode_scene(scene, CFG)
    moved = encode_scene(transform_scene(scene, theta, shift), CFG)
    # the scene is rich enough for the comparison to mean something
    assert ref["agents_mask"].sum() == 6 and ref["map_mask"].sum() > 10
    assert ref["agents"][ref["agents_mask"], 10 + N_KINDS].min() == 0.0  # a past not known
    assert ref["agents"][ref["agents_mask"], 10 + N_KINDS].max() == 1.0
    assert 0.0 in ref["ego"][4 + 2 * N_H :] and 1.0 in ref["ego"][4 + 2 * N_H :]
    for k in ("agents_mask", "map_mask"):
        np.testing.assert_array_equal(moved[k], ref[k])
    for k in ("ego", "agents", "map"):
        np.testing.assert_allclose(moved[k], ref[k], atol=1e-5, err_msg=k)


def test_encoded_arrays_have_the_configured_shapes_and_dtypes() -> None:
    cfg = FeatureConfig(max_agents=5, max_map=7, segment_points=4, history_s=(0.5, 0.2))
    enc = encode_scene(rich_scene(), cfg)
    assert enc["ego"].shape == (cfg.ego_dim,) and cfg.ego_dim == 4 + 3 * 2
    assert enc["agents"].shape == (5, cfg.agent_dim)
    assert enc["map"].shape == (7, cfg.map_dim) and cfg.map_dim == 2 * 4 + 5
    assert enc["agents_mask"].shape == (5,) and enc["map_mask"].shape == (7,)
    for k in ("ego", "agents", "map"):
        assert enc[k].dtype == np.float32
    assert enc["agents_mask"].dtype == np.bool_ and enc["map_mask"].dtype == np.bool_
    assert enc["agents_mask"].all() and enc["map_mask"].all()  # more than fit: all rows used


# ------------------------------------------------------------------------ agents and map


def test_agents_beyond_the_radius_are_masked_and_the_nearest_kept_in_order() -> None:
    # distances from the ego (at the origin, heading +x): 30, 70 (beyond 60), 5, 12, 45, 61
    rows = [
        [30, 0, 0, 5],
        [70, 0, 0, 5],
        [0, 5, 0, 5],
        [-12, 0, 0, 5],
        [0, -45, 0, 5],
        [0, 61, 0, 5],
    ]
    scene = straight_road_scene(v=10.0, agents=rows)
    enc = encode_scene(scene, FeatureConfig(max_agents=6))
    np.testing.assert_array_equal(enc["agents_mask"], [True] * 4 + [False] * 2)
    expected = np.array([[0, 5], [-12, 0], [30, 0], [0, -45]], dtype=np.float64)
    np.testing.assert_allclose(enc["agents"][:4, :2] * POS_SCALE, expected, atol=1e-5)
    np.testing.assert_array_equal(enc["agents"][4:], 0.0)
    # only the nearest max_agents are kept, nearest first
    enc3 = encode_scene(scene, FeatureConfig(max_agents=3))
    np.testing.assert_array_equal(enc3["agents_mask"], [True, True, True])
    np.testing.assert_allclose(enc3["agents"][:, :2] * POS_SCALE, expected[:3], atol=1e-5)
    # every agent beyond the radius: none kept
    enc_far = encode_scene(scene, FeatureConfig(radius=4.0))
    assert not enc_far["agents_mask"].any()
    np.testing.assert_array_equal(enc_far["agents"], 0.0)


def test_agent_rows_hold_heading_velocity_size_and_kind_in_the_ego_frame() -> None:
    # ego heading +y (yaw pi/2); an agent 10 m ahead of it heading the same way at 8 m/s
    ego = EgoState(np.array([2.0, 3.0, math.pi / 2, 10.0]), 4.5, 1.8)
    agents = make_agents([[2.0, 13.0, math.pi / 2 + 0.3, 8.0]], kinds=[int(AgentKind.TRUCK)])
    enc = encode_scene(Scene(t=0.0, dt=0.1, ego=ego, agents=agents), CFG)
    row = enc["agents"][0]
    np.testing.assert_allclose(row[:2], [1.0, 0.0], atol=1e-6)  # 10 m ahead
    np.testing.assert_allclose(row[2:4], [math.cos(0.3), math.sin(0.3)], atol=1e-6)
    np.testing.assert_allclose(row[4:6], np.array([math.cos(0.3), math.sin(0.3)]) * 0.8, atol=1e-6)
    np.testing.assert_allclose(row[6:8], [0.45, 0.18], atol=1e-6)
    onehot = np.zeros(N_KINDS)
    onehot[int(AgentKind.TRUCK)] = 1.0
    np.testing.assert_array_equal(row[8 : 8 + N_KINDS], onehot)
    np.testing.assert_array_equal(row[8 + N_KINDS :], 0.0)  # history = now only: no past


def test_a_scene_without_agents_or_lanes_encodes_with_empty_masks() -> None:
    scene = Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([5.0, -2.0, 1.0, 7.0]), 4.5, 1.8),
        agents=Agents.empty(),
    )
    enc = encode_scene(scene, CFG)
    assert not enc["agents_mask"].any() and not enc["map_mask"].any()
    np.testing.assert_array_equal(enc["agents"], 0.0)
    np.testing.assert_array_equal(enc["map"], 0.0)
    assert enc["ego"][0] == pytest.approx(0.7)
    np.testing.assert_array_equal(enc["ego"][4:], 0.0)  # no history: every past invalid


def test_lanes_all_beyond_the_radius_give_an_empty_map() -> None:
    ego = EgoState(np.array([0.0, 500.0, 0.0, 7.0]), 4.5, 1.8)
    far = replace(straight_road_scene(), ego=ego)
    enc = encode_scene(far, CFG)
    assert not enc["map_mask"].any()
    np.testing.assert_array_equal(enc["map"], 0.0)


def test_route_and_active_stop_line_flags_are_on_the_right_lane_pieces() -> None:
    base = straight_road_scene(v=10.0, n_lanes=3, lane=0)
    stops = (
        StopLine(1, np.array([[40.0, 1.75], [40.0, 5.25]]), TrafficLightState.RED, 1),
        StopLine(2, np.array([[40.0, 5.25], [40.0, 8.75]]), TrafficLightState.GREEN, 2),
    )
    enc = encode_scene(replace(base, stop_lines=stops, route=(0,)), CFG)
    rows = enc["map"][enc["map_mask"]]
    assert rows.shape[0] >= 6
    lane_of = np.rint(rows[:, 1 : 2 * P : 2].mean(axis=1) * POS_SCALE / LANE_WIDTH).astype(int)
    assert set(lane_of.tolist()) == {0, 1, 2}
    width, limit, signed, route, stop = rows[:, 2 * P : 2 * P + 5].T
    np.testing.assert_allclose(width, LANE_WIDTH / POS_SCALE, atol=1e-6)
    np.testing.assert_allclose(limit, 30.0 / SPEED_SCALE, atol=1e-6)
    np.testing.assert_array_equal(signed, 1.0)
    np.testing.assert_array_equal(route, (lane_of == 0).astype(float))
    np.testing.assert_array_equal(stop, (lane_of == 1).astype(float))  # green: not active
    # pieces are sorted by distance and a piece holds segment_points points along the lane
    xs = rows[:, 0 : 2 * P : 2] * POS_SCALE
    assert np.all(np.diff(xs, axis=1) > 0)
    assert np.all(np.diff(xs, axis=1).sum(axis=1) <= CFG.segment_length + 1e-4)


def test_unsigned_speed_limit_is_zero_with_its_flag_off() -> None:
    base = straight_road_scene(n_lanes=1)
    lane = replace(base.lanes[0], speed_limit=float("inf"))
    enc = encode_scene(replace(base, lanes=(lane,)), CFG)
    rows = enc["map"][enc["map_mask"]]
    np.testing.assert_array_equal(rows[:, 2 * P + 1 : 2 * P + 3], 0.0)


# ------------------------------------------------------------------------ ego history


@pytest.mark.parametrize(("dt", "n"), [(0.1, 12), (0.2, 6), (0.5, 3), (0.25, 5)])
def test_history_on_a_straight_line_gives_past_positions_minus_v_tau(dt: float, n: int) -> None:
    v = 9.0
    scene = _ego_scene(_straight_history(v, n, dt), np.ones(n, dtype=bool), dt, v)
    enc = encode_scene(scene, CFG)
    taus = np.array(CFG.history_s)
    past = enc["ego"][4 : 4 + 2 * N_H].reshape(N_H, 2)
    good = enc["ego"][4 + 2 * N_H :]
    covered = taus <= n * dt + 1e-9  # the history reaches this far back
    np.testing.assert_array_equal(good, covered.astype(float))
    np.testing.assert_allclose(past[covered, 0], -v * taus[covered] / POS_SCALE, atol=1e-6)
    np.testing.assert_allclose(past[:, 1], 0.0, atol=1e-6)
    np.testing.assert_array_equal(past[~covered], 0.0)  # unknown entries are zero


def test_history_entries_that_need_a_missing_row_are_flagged_invalid() -> None:
    # dt 0.25 s, rows 0..4 at 1.25, 1.0, 0.75, 0.5, 0.25 s ago: 1.0 s ago is row 1 exactly;
    # 0.8 / 0.6 / 0.4 / 0.2 s ago lie between rows 1-2, 2-3, 3-4 and 4-now; row 3 is missing
    v, dt, n = 9.0, 0.25, 5
    valid = np.ones(n, dtype=bool)
    valid[3] = False
    enc = encode_scene(_ego_scene(_straight_history(v, n, dt), valid, dt, v), CFG)
    good = enc["ego"][4 + 2 * N_H :]
    np.testing.assert_array_equal(good, [1.0, 1.0, 0.0, 0.0, 1.0])  # 1.0 .. 0.2 s ago
    past = enc["ego"][4 : 4 + 2 * N_H].reshape(N_H, 2)
    np.testing.assert_array_equal(past[2:4], 0.0)
    np.testing.assert_allclose(past[[0, 1, 4], 0], [-0.9, -0.72, -0.18], atol=1e-6)
    # a history that does not reach back: those entries invalid (and zero)
    enc = encode_scene(_ego_scene(_straight_history(v, 2, dt), np.ones(2, bool), dt, v), CFG)
    np.testing.assert_array_equal(enc["ego"][4 + 2 * N_H :], [0.0, 0.0, 0.0, 1.0, 1.0])
    np.testing.assert_array_equal(enc["ego"][4 : 4 + 6], 0.0)


def test_a_time_exactly_on_a_recorded_row_needs_only_that_row() -> None:
    # dt 0.1 s, 12 rows: 0.4 s ago is row 8 exactly; row 9 (0.3 s ago) is missing
    v, dt, n = 9.0, 0.1, 12
    valid = np.ones(n, dtype=bool)
    valid[9] = False
    enc = encode_scene(_ego_scene(_straight_history(v, n, dt), valid, dt, v), CFG)
    good = enc["ego"][4 + 2 * N_H :]
    assert good[CFG.history_s.index(0.4)] == 1.0


def test_ego_speed_accel_and_steer_features() -> None:
    base = straight_road_scene(v=12.0)
    enc = encode_scene(base, CFG)
    np.testing.assert_allclose(enc["ego"][:4], [1.2, 0.0, 0.0, 0.0], atol=1e-6)  # accel unknown
    ego = replace(base.ego, accel=-1.5, steer=0.02)
    enc = encode_scene(replace(base, ego=ego), CFG)
    np.testing.assert_allclose(enc["ego"][:4], [1.2, -0.15, 1.0, 0.02], atol=1e-6)


# ------------------------------------------------------------------------ configuration


@pytest.mark.parametrize(
    "kw",
    [
        {"max_agents": 0},
        {"max_map": -1},
        {"max_agents": True},
        {"max_agents": 2.0},
        {"segment_points": 1},
        {"radius": float("nan")},
        {"radius": 0.0},
        {"radius": float("inf")},
        {"segment_length": -5.0},
        {"history_s": ()},
        {"history_s": (1.0, -0.2)},
        {"history_s": (float("nan"),)},
    ],
)
def test_feature_config_rejects_bad_values(kw: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        FeatureConfig(**kw)  # type: ignore[arg-type]


def test_feature_config_round_trips_through_a_dict() -> None:
    for cfg in (CFG, FeatureConfig(radius=40.0, max_agents=3, history_s=[0.5, 0.1])):
        d = cfg.to_dict()
        assert isinstance(d["history_s"], list)
        assert FeatureConfig.from_dict(d) == cfg
    assert isinstance(FeatureConfig(history_s=[0.5, 0.1]).history_s, tuple)


# ------------------------------------------------------------------------ frames and targets


def test_ego_frame_transforms_are_inverses() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(0.0, 50.0, (7, 3, 2))
    origin, yaw = np.array([12.0, -4.0]), 2.4
    local = to_frame(pts, origin, yaw)
    np.testing.assert_allclose(from_frame(local, origin, yaw), pts, atol=1e-9)
    np.testing.assert_allclose(to_frame(from_frame(pts, origin, yaw), origin, yaw), pts, atol=1e-9)
    ahead = origin + 3.0 * np.array([math.cos(yaw), math.sin(yaw)])
    left = origin + 2.0 * np.array([-math.sin(yaw), math.cos(yaw)])
    np.testing.assert_allclose(
        to_frame(np.stack((ahead, left)), origin, yaw), [[3.0, 0.0], [0.0, 2.0]], atol=1e-12
    )
    # distances are kept
    np.testing.assert_allclose(
        np.linalg.norm(local - to_frame(origin, origin, yaw), axis=-1),
        np.linalg.norm(pts - origin, axis=-1),
        atol=1e-9,
    )


@pytest.mark.parametrize("dt_file", [0.2, 0.5, 0.04])
def test_future_targets_at_the_planners_steps(dt_file: float) -> None:
    # a recording along heading 0.7 rad from (5, -3) at 8 m/s, 4 s long
    n = int(round(4.0 / dt_file))
    t = np.arange(n + 1) * dt_file
    yaw = 0.7
    truth = np.stack(
        (
            5.0 + 8.0 * t * math.cos(yaw),
            -3.0 + 8.0 * t * math.sin(yaw),
            np.full(n + 1, yaw),
            np.full(n + 1, 8.0),
        ),
        axis=1,
    )
    target, times = future_targets(truth, dt_file, 40, 0.1)
    np.testing.assert_allclose(times, np.arange(1, 41) * 0.1)
    np.testing.assert_allclose(target, np.stack((8.0 * times, np.zeros(40)), axis=1), atol=1e-9)


def test_future_targets_interpolate_linearly_between_recorded_steps() -> None:
    truth = np.zeros((3, 4))
    truth[:, 0] = [0.0, 1.0, 5.0]  # recorded at 0, 0.5 and 1.0 s (heading 0, at the origin)
    target, _ = future_targets(truth, 0.5, 4, 0.25)
    np.testing.assert_allclose(target[:, 0], [0.5, 1.0, 3.0, 5.0], atol=1e-12)
    np.testing.assert_allclose(target[:, 1], 0.0, atol=1e-12)


def test_future_targets_raise_when_the_recording_is_too_short() -> None:
    truth = np.zeros((10, 4))  # 9 steps of 0.2 s = 1.8 s
    truth[:, 0] = np.arange(10)
    with pytest.raises(ValueError, match="horizon"):
        future_targets(truth, 0.2, 20, 0.1)
    target, _ = future_targets(truth, 0.2, 18, 0.1)  # exactly 1.8 s is enough
    assert target.shape == (18, 2)


# ------------------------------------------------------------------------ mirror


def test_mirror_signs_twice_is_the_identity() -> None:
    for cfg in (CFG, FeatureConfig(segment_points=3, history_s=(0.3,))):
        signs = mirror_signs(cfg)
        assert set(signs) == {"ego", "agents", "map", "target"}
        assert signs["ego"].shape == (cfg.ego_dim,)
        assert signs["agents"].shape == (cfg.agent_dim,)
        assert signs["map"].shape == (cfg.map_dim,)
        for v in signs.values():
            assert set(np.unique(v).tolist()) <= {-1.0, 1.0}
            np.testing.assert_array_equal(v * v, 1.0)
        np.testing.assert_array_equal(signs["target"], [1.0, -1.0])


def test_a_scene_built_mirrored_gives_the_mirrored_features() -> None:
    scene = rich_scene()
    ref = encode_scene(scene, CFG)
    mir = encode_scene(mirror_scene(scene), CFG)
    signs = mirror_signs(CFG)
    for k in ("agents_mask", "map_mask"):
        np.testing.assert_array_equal(mir[k], ref[k])
    for k in ("ego", "agents", "map"):
        np.testing.assert_allclose(mir[k], ref[k] * signs[k], atol=1e-5, err_msg=k)
    # and the mirror is not trivial: lateral features changed sign
    assert np.abs(ref["agents"][:, 1]).max() > 0.1
    assert not np.allclose(mir["agents"], ref["agents"])


def test_mirrored_targets_are_the_mirrored_recording() -> None:
    t = np.arange(21) * 0.2
    truth = np.stack((3.0 + 10.0 * t, 1.0 + 0.3 * t**2, np.full(21, 0.4), np.full(21, 10.0)), 1)
    mirrored = truth * np.array([1.0, -1.0, -1.0, 1.0])
    a, _ = future_targets(truth, 0.2, 40, 0.1)
    b, _ = future_targets(mirrored, 0.2, 40, 0.1)
    np.testing.assert_allclose(b, a * mirror_signs(CFG)["target"], atol=1e-9)
