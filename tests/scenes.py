"""Synthetic scenes for tests: a straight multi-lane road along +x, and lanes of any shape."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from hybrid_planner.types import (
    AgentKind,
    Agents,
    EgoState,
    Lane,
    Scene,
    StopLine,
    TrafficLightState,
)

LANE_WIDTH = 3.5  # [m]


def straight_lanes(n_lanes: int = 3, length: float = 400.0, x0: float = -50.0) -> tuple[Lane, ...]:
    """``n_lanes`` parallel lanes along +x; lane 0 is the rightmost, centred on y = 0."""
    xs = np.linspace(x0, x0 + length, 81)
    lanes = []
    for i in range(n_lanes):
        y = i * LANE_WIDTH
        centre = np.stack((xs, np.full_like(xs, y)), axis=1)
        lanes.append(
            Lane(
                id=i,
                centerline=centre,
                left=centre + [0.0, LANE_WIDTH / 2],
                right=centre - [0.0, LANE_WIDTH / 2],
                speed_limit=30.0,
                left_neighbor=i + 1 if i + 1 < n_lanes else None,
                right_neighbor=i - 1 if i > 0 else None,
            )
        )
    return tuple(lanes)


def lane_along(centre: np.ndarray, lane_id: int = 0, speed_limit: float = 30.0) -> Lane:
    """A lane ``LANE_WIDTH`` wide around the centreline ``(P, 2)`` [m] (boundaries offset along
    the normals of the centreline's tangents, by central differences)."""
    c = np.asarray(centre, dtype=np.float64)
    d = np.gradient(c, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    n = 0.5 * LANE_WIDTH * np.stack((-d[:, 1], d[:, 0]), axis=1)
    return Lane(id=lane_id, centerline=c, left=c + n, right=c - n, speed_limit=speed_limit)


def make_agents(states: Sequence[Sequence[float]], kinds: Sequence[int] | None = None) -> Agents:
    """Agents from rows ``[x, y, yaw, v]`` (4.5 m x 1.8 m cars), history = now only."""
    arr = np.asarray(states, dtype=np.float64).reshape(-1, 4)
    n = arr.shape[0]
    if n == 0:
        return Agents.empty()
    kinds_arr = np.full(n, AgentKind.CAR) if kinds is None else np.asarray(kinds)
    boxes = np.column_stack((arr[:, :3], np.full(n, 4.5), np.full(n, 1.8)))
    return Agents(
        ids=np.arange(n) + 100,
        kinds=kinds_arr,
        boxes=boxes,
        velocity=arr[:, 3],
        history=arr[:, None, :],
        history_valid=np.ones((n, 1), dtype=bool),
    )


def straight_road_scene(
    v: float = 15.0,
    agents: Sequence[Sequence[float]] = (),
    light: TrafficLightState | None = None,
    stop_x: float | None = None,
    n_lanes: int = 3,
    lane: int = 0,
) -> Scene:
    """Ego at x = 0 in ``lane`` at speed ``v`` [m/s]; optional stop line across all lanes."""
    lanes = straight_lanes(n_lanes)
    y = lane * LANE_WIDTH
    stops: tuple[StopLine, ...] = ()
    if stop_x is not None:  # one line across every lane, all governed by the same light
        stops = tuple(
            StopLine(
                lane_id=i,
                points=np.array([[stop_x, yi - LANE_WIDTH / 2], [stop_x, yi + LANE_WIDTH / 2]]),
                light=light,
                light_id=1,
            )
            for i, yi in enumerate(np.arange(n_lanes) * LANE_WIDTH)
        )
    return Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([0.0, y, 0.0, v]), length=4.508, width=1.61),
        agents=make_agents(agents),
        lanes=lanes,
        route=(lane,),
        stop_lines=stops,
        speed_limit=30.0,
    )
