"""Shared builders for the learned fast pathway's tests: a feature-rich synthetic scene, its
rigid motions and mirror image, tiny model configurations and tiny training arrays."""

from __future__ import annotations

import functools
import math
from dataclasses import replace

import numpy as np

from hybrid_planner.types import (
    AgentKind,
    Agents,
    EgoState,
    Scene,
    StopLine,
    TrafficLightState,
)
from learning.dataset import Arrays
from learning.features import FeatureConfig, encode_scene
from learning.model import ModelConfig
from tests.scenes import lane_along, straight_lanes, straight_road_scene

TINY = ModelConfig(horizon=10, dt=0.1, n_modes=2, d_model=16, n_heads=2, n_layers=1, dropout=0.0)


def tiny_model_cfg(**kw: object) -> ModelConfig:
    """A network small enough to train in well under a second on two cores."""
    return replace(TINY, **kw)


def _constant_velocity_history(
    x: float, y: float, yaw: float, v: float, n: int, dt: float, include_now: bool
) -> np.ndarray:
    """``(n, 4)`` rows oldest first of a straight drive at speed ``v`` ending at (x, y) (now
    included as the last row when ``include_now``, else the last row is one step before)."""
    back = np.arange(n - 1, -1, -1) + (0 if include_now else 1)  # steps before now
    d = back * v * dt
    return np.stack(
        (x - d * math.cos(yaw), y - d * math.sin(yaw), np.full(n, yaw), np.full(n, v)), axis=1
    )


def rich_scene() -> Scene:
    """A scene that exercises every feature: ego history with a gap, accel and steering;
    agents of several kinds with histories (one with a gap), one beyond the default radius;
    straight and curved lanes with speed limits (one unsigned), a route and stop lines (one
    red, one green, one stop sign). No two distances tie (the encoder sorts by distance)."""
    dt = 0.2
    ex, ey, eyaw, ev = 3.3, 0.4, 0.1, 12.0
    hist = _constant_velocity_history(ex, ey, eyaw, ev, 8, dt, include_now=False)
    hist_valid = np.ones(8, dtype=bool)
    hist_valid[2] = False
    hist_valid[5] = False  # the 0.6 s-ago position needs rows 5 and 6: not known
    ego = EgoState(
        np.array([ex, ey, eyaw, ev]),
        length=4.5,
        width=1.8,
        accel=-0.7,
        steer=0.03,
        history=hist,
        history_valid=hist_valid,
    )
    rows = [  # x, y, yaw, v, kind
        (25.1, 0.3, 0.05, 10.0, AgentKind.CAR),
        (-14.2, 3.9, -0.02, 14.0, AgentKind.TRUCK),
        (41.7, 7.2, 0.1, 9.0, AgentKind.BUS),
        (12.6, -6.8, 1.4, 1.2, AgentKind.PEDESTRIAN),
        (-31.9, 0.1, 0.0, 16.0, AgentKind.MOTORCYCLE),
        (8.4, 11.3, -2.9, 5.0, AgentKind.BICYCLE),
        (95.0, 2.0, 0.0, 20.0, AgentKind.CAR),  # beyond 60 m
    ]
    n, h = len(rows), 8
    history = np.stack(
        [_constant_velocity_history(r[0], r[1], r[2], r[3], h, dt, include_now=True) for r in rows]
    )
    valid = np.ones((n, h), dtype=bool)
    valid[1, 3] = False  # a gap in the truck's history (its 1 s-ago position needs row 3)
    valid[4, :4] = False  # the motorcycle was not seen 1 s ago
    agents = Agents(
        ids=np.arange(n) + 10,
        kinds=np.array([int(r[4]) for r in rows]),
        boxes=np.array(
            [[r[0], r[1], r[2], 4.4 + 0.1 * i, 1.7 + 0.05 * i] for i, r in enumerate(rows)]
        ),
        velocity=np.array([r[3] for r in rows]),
        history=history,
        history_valid=valid,
    )
    lanes = list(straight_lanes(3, length=300.0, x0=-120.0))
    lanes[2] = replace(lanes[2], speed_limit=float("inf"))
    ang = np.linspace(-0.3, 1.2, 40)
    arc = np.stack((20.0 + 35.0 * np.sin(ang), -40.0 + 35.0 * np.cos(ang)), axis=1)
    lanes.append(lane_along(arc[::-1], lane_id=7, speed_limit=13.9))
    stops = (
        StopLine(1, np.array([[30.0, 1.75], [30.0, 5.25]]), TrafficLightState.RED, 1),
        StopLine(2, np.array([[30.0, 5.25], [30.0, 8.75]]), TrafficLightState.GREEN, 2),
        StopLine(7, arc[[10, 10]] + np.array([[0.0, -1.0], [0.0, 1.0]])),  # stop sign
    )
    return Scene(
        t=3.0,
        dt=dt,
        ego=ego,
        agents=agents,
        lanes=tuple(lanes),
        route=(0, 7),
        stop_lines=stops,
        speed_limit=30.0,
    )


def transform_scene(scene: Scene, theta: float, shift: tuple[float, float]) -> Scene:
    """The whole scene turned by ``theta`` [rad] about the origin, then moved by ``shift``."""
    c, s = math.cos(theta), math.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    t = np.asarray(shift, dtype=np.float64)

    def pts(xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, dtype=np.float64) @ rot.T + t

    def states(x: np.ndarray) -> np.ndarray:  # (..., >=3) x, y, yaw, ...
        out = np.array(x, dtype=np.float64, copy=True)
        out[..., :2] = pts(out[..., :2])
        out[..., 2] = out[..., 2] + theta
        return out

    return _rebuild(scene, pts, states, lambda lane: (pts(lane.left), pts(lane.right)))


def mirror_scene(scene: Scene) -> Scene:
    """The scene mirrored about the x axis: y -> -y, yaw -> -yaw, steering -> -steering (a
    lane's left boundary becomes its right one)."""

    def pts(xy: np.ndarray) -> np.ndarray:
        return np.asarray(xy, dtype=np.float64) * np.array([1.0, -1.0])

    def states(x: np.ndarray) -> np.ndarray:
        out = np.array(x, dtype=np.float64, copy=True)
        out[..., 1] = -out[..., 1]
        out[..., 2] = -out[..., 2]
        return out

    return _rebuild(
        scene,
        pts,
        states,
        lambda lane: (pts(lane.right), pts(lane.left)),
        steer_sign=-1.0,
    )


def _rebuild(scene, pts, states, bounds, steer_sign: float = 1.0) -> Scene:
    """``scene`` with positions mapped by ``pts``, state rows by ``states`` and lane
    boundaries by ``bounds``."""
    ego = scene.ego
    new_ego = replace(
        ego,
        state=states(ego.state),
        steer=steer_sign * ego.steer,
        history=states(ego.history),
    )
    ag = scene.agents
    new_agents = replace(ag, boxes=states(ag.boxes), history=states(ag.history))
    lanes = []
    for lane in scene.lanes:
        left, right = bounds(lane)
        lanes.append(replace(lane, centerline=pts(lane.centerline), left=left, right=right))
    stops = tuple(replace(sl, points=pts(sl.points)) for sl in scene.stop_lines)
    return replace(scene, ego=new_ego, agents=new_agents, lanes=tuple(lanes), stop_lines=stops)


@functools.lru_cache(maxsize=4)
def synthetic_arrays(n: int = 64, horizon: int = 10, dt: float = 0.1, seed: int = 0) -> Arrays:
    """``n`` samples of straight-road scenes (speed 4..16 m/s, a lead car or none, known
    acceleration -2..1.5 m/s^2) whose targets drive on at that constant acceleration (the
    features say how: the acceleration is an input). Cached: treat as read-only."""
    rng = np.random.default_rng(seed)
    cfg = FeatureConfig()
    cols: dict[str, list[np.ndarray]] = {}
    t = np.arange(1, horizon + 1) * dt
    for i in range(n):
        v = float(rng.uniform(4.0, 16.0))
        a = float(rng.uniform(-2.0, 1.5))
        agents = [[float(rng.uniform(15.0, 50.0)), 0.0, 0.0, v]] if i % 2 else []
        base = straight_road_scene(v=v, agents=agents)
        scene = replace(base, ego=replace(base.ego, accel=a))
        enc = encode_scene(scene, cfg)
        x = np.maximum(v * t + 0.5 * a * t**2, 0.0)
        enc["target"] = np.stack((x, np.zeros_like(x)), axis=1).astype(np.float32)
        for k, val in enc.items():
            cols.setdefault(k, []).append(val)
    return Arrays(
        {k: np.stack(v) for k, v in cols.items()},
        np.array([f"synthetic_{i % 4}" for i in range(n)]),
        np.arange(n, dtype=np.int64),
        np.arange(n, dtype=np.int64) * 2,
    )
