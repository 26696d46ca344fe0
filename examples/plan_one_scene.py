"""Plan one cycle on a scene built by hand: a straight two-lane road, a slower car ahead.

Run: ``python examples/plan_one_scene.py``. Prints the chosen candidate, its reward terms, the
switch decision and the stage timings.
"""

from __future__ import annotations

import numpy as np

from hybrid_planner.config import PlannerConfig, SlowConfig
from hybrid_planner.planner import HybridPlanner
from hybrid_planner.types import AgentKind, Agents, EgoState, Lane, Scene


def two_lane_road(length: float = 300.0, width: float = 3.5) -> tuple[Lane, ...]:
    """Lanes 0 (right, y = 0) and 1 (left, y = 3.5) along +x."""
    xs = np.linspace(0.0, length, 61)
    lanes = []
    for i in range(2):
        c = np.column_stack((xs, np.full_like(xs, i * width)))
        lanes.append(
            Lane(
                id=i,
                centerline=c,
                left=c + [0.0, width / 2],
                right=c - [0.0, width / 2],
                speed_limit=25.0,
                left_neighbor=1 if i == 0 else None,
                right_neighbor=0 if i == 1 else None,
            )
        )
    return tuple(lanes)


def main() -> None:
    lead = np.array([[40.0, 0.0, 0.0, 8.0]])  # x, y, yaw, v of a slower car in our lane
    scene = Scene(
        t=0.0,
        dt=0.1,
        ego=EgoState(np.array([5.0, 0.0, 0.0, 20.0]), length=4.5, width=1.8),
        agents=Agents(
            ids=np.array([7]),
            kinds=np.array([AgentKind.CAR]),
            boxes=np.column_stack((lead[:, :3], [[4.5, 1.8]])),
            velocity=lead[:, 3],
            history=lead[:, None, :],
            history_valid=np.ones((1, 1), dtype=bool),
        ),
        lanes=two_lane_road(),
        route=(0,),
        speed_limit=25.0,
    )
    with HybridPlanner(PlannerConfig(slow=SlowConfig(mode="sync"))) as planner:
        result = planner.plan(scene)
    best = result.chosen
    if best < 0:  # no usable candidate: the braking fallback
        print(f"{result.candidates.k} candidates, none usable: {result.pathway.value}")
    else:
        print(f"{result.candidates.k} candidates; chosen {result.candidates.source[best]}")
        terms = dict(zip(result.term_names, result.score_terms[best], strict=True))
        print("non-zero terms:", {k: round(float(v), 3) for k, v in terms.items() if abs(v) > 1e-6})
    print("end state x, y, yaw, v:", np.round(result.trajectory.states[-1], 2))
    print(f"switch: ask_slow={result.ask_slow} reason={result.switch_reason}")
    print("timings [ms]:", {k: round(v * 1e3, 1) for k, v in result.timings_s.items()})


if __name__ == "__main__":
    main()
