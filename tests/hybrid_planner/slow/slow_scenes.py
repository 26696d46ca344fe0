"""Tiny synthetic scenes for the slow-pathway tests (straight multi-lane road along +x)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hybrid_planner.types import (
    AgentKind,
    Agents,
    Candidates,
    EgoState,
    Lane,
    Scene,
    StopLine,
    TrafficLightState,
)

LANE_WIDTH = 3.5  # [m]

AgentSpec = tuple[int, AgentKind, float, float, float, float]  # id, kind, x, y, yaw, v


def straight_lanes(
    n_lanes: int = 1, length: float = 300.0, speed_limit: float = float("inf")
) -> tuple[Lane, ...]:
    """``n_lanes`` parallel lanes along +x from x=-50; lane i (id i+1) is centred at y = 3.5 i."""
    xs = np.linspace(-50.0, length - 50.0, 61)
    lanes = []
    for i in range(n_lanes):
        y = i * LANE_WIDTH
        c = np.column_stack([xs, np.full_like(xs, y)])
        lanes.append(
            Lane(
                id=i + 1,
                centerline=c,
                left=c + [0.0, LANE_WIDTH / 2],
                right=c - [0.0, LANE_WIDTH / 2],
                speed_limit=speed_limit,
                left_neighbor=i + 2 if i + 1 < n_lanes else None,
                right_neighbor=i if i > 0 else None,
            )
        )
    return tuple(lanes)


def agents(specs: Sequence[AgentSpec]) -> Agents:
    """Agents from (id, kind, x, y, yaw, v) rows; box sizes by kind."""
    if not specs:
        return Agents.empty()
    size = {
        AgentKind.PEDESTRIAN: (0.6, 0.6),
        AgentKind.BICYCLE: (1.8, 0.6),
        AgentKind.TRUCK: (10.0, 2.5),
        AgentKind.STATIC: (2.0, 2.0),
    }
    boxes, kinds, ids, vel = [], [], [], []
    for oid, kind, x, y, yaw, v in specs:
        length, width = size.get(kind, (4.5, 1.8))
        boxes.append([x, y, yaw, length, width])
        kinds.append(int(kind))
        ids.append(oid)
        vel.append(v)
    b = np.array(boxes)
    hist = np.concatenate([b[:, None, :3], np.array(vel)[:, None, None]], axis=2)
    return Agents(
        ids=np.array(ids),
        kinds=np.array(kinds),
        boxes=b,
        velocity=np.array(vel),
        history=hist,
        history_valid=np.ones((len(specs), 1), dtype=bool),
    )


def make_scene(
    ego_v: float = 10.0,
    specs: Sequence[AgentSpec] = (),
    n_lanes: int = 1,
    ego_lane: int = 0,
    ego_x: float = 0.0,
    light: TrafficLightState | None | str = "none",
    stop_x: float = 30.0,
    speed_limit: float = float("inf"),
    t: float = 0.0,
) -> Scene:
    """A straight road; ego in lane ``ego_lane`` at x=``ego_x`` heading +x.

    ``light="none"`` means no stop line; None means a stop sign; a state means a traffic light
    with id 7 governing a stop line at ``stop_x`` on the ego's lane.
    """
    lanes = straight_lanes(n_lanes, speed_limit=speed_limit)
    y = ego_lane * LANE_WIDTH
    stops: tuple[StopLine, ...] = ()
    if light != "none":
        assert light is None or isinstance(light, TrafficLightState)
        stops = (
            StopLine(
                lane_id=ego_lane + 1,
                points=np.array([[stop_x, y - LANE_WIDTH / 2], [stop_x, y + LANE_WIDTH / 2]]),
                light=light,
                light_id=None if light is None else 7,
            ),
        )
    return Scene(
        t=t,
        dt=0.1,
        ego=EgoState(state=np.array([ego_x, y, 0.0, ego_v]), length=4.5, width=1.8),
        agents=agents(specs),
        lanes=lanes,
        route=(ego_lane + 1,),
        stop_lines=stops,
        speed_limit=speed_limit,
    )


def straight_candidates(scene: Scene, k: int = 1, horizon: int = 40, dy: float = 0.0) -> Candidates:
    """``k`` candidates at constant speed straight ahead, candidate i offset by i*dy laterally."""
    ego = scene.ego.state
    dt = 0.1
    v = max(float(ego[3]), 5.0)
    ts = np.arange(horizon + 1) * dt
    states = np.zeros((k, horizon + 1, 4))
    for i in range(k):
        states[i, :, 0] = ego[0] + v * ts
        states[i, :, 1] = ego[1] + i * dy * ts / ts[-1]
        states[i, :, 3] = v
    return Candidates(
        states=states,
        controls=np.zeros((k, horizon, 2)),
        dt=dt,
        source=tuple(f"cand{i}" for i in range(k)),
    )
