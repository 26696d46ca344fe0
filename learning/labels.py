"""Auto-labelling: meta-actions and planning states for recorded samples, and the
conditioning arrays the generator reads.

The paper's third training stage conditions the fast pathway on the slow pathway's answer
(planning-state vector and meta-actions, through learned meta-action embeddings the ego token
attends to). We have no annotated answers, so a recorded sample gets

* **meta-actions in hindsight**, from what the driver then did over the horizon
  (:func:`hindsight_actions`): STOP (comes to a standstill), WAIT (stays standing),
  ACCELERATE / DECELERATE (speed change beyond ``SPEED_CHANGE``), TURN_LEFT / TURN_RIGHT
  (heading change beyond ``TURN_ANGLE``), LANE_CHANGE_LEFT / _RIGHT (ends on a lane to the
  left / right of its lane or of the lanes it follows: a neighbour, a neighbour's neighbour,
  or a successor of one), KEEP_LANE otherwise (no lane change and
  no turn). YIELD and GO_STRAIGHT are not labelled (motion alone does not tell them);
* the **planning state** the built-in rule-based reasoner (not a VLM,
  :class:`hybrid_planner.slow.backends.rule_based.RuleBasedBackend`) gives for the scene, as
  the slow pathway delivers it at run time (parsed and consistency-checked:
  :func:`hybrid_planner.runners.openloop.reasoner_feedback`).

:func:`encode_conditioning` turns either (or a :class:`~hybrid_planner.types.Feedback` at
planning time) into ``meta (N_A,)`` multi-hot over :class:`MetaAction`, ``state (N_P,)`` over
:class:`PlanningState`'s fields, and ``cond ()`` (1: an answer is given, 0: none).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from hybrid_planner.lane_graph import LaneGraph
from hybrid_planner.types import Feedback, MetaAction, PlanningState, Scene, wrap_angle

FloatArray = NDArray[np.float64]
F32Array = NDArray[np.float32]

ACTIONS = tuple(MetaAction)  # the multi-hot's order
STATE_NAMES = tuple(PlanningState.names())  # the planning-state vector's order
STANDSTILL = 0.5  # [m/s] below this the vehicle stands
SPEED_CHANGE = 1.0  # [m/s] change over the horizon that counts as accelerating / decelerating
TURN_ANGLE = 0.35  # [rad] (20 deg) heading change beyond which it is a turn
ANGLE_TOL = 1e-9  # [rad] a change within this of TURN_ANGLE is TURN_ANGLE
LANE_MATCH_DIST = 3.0  # [m] the end position must lie this close to a lane's centreline


def hindsight_actions(
    scene: Scene, truth: FloatArray, lanes: LaneGraph | None = None
) -> tuple[MetaAction, ...]:
    """The meta-actions a recorded future shows (module docstring).

    Args:
        scene: the sample's scene (the ego now, the lanes).
        truth: ``(F+1, 4)`` the recorded centre states over the horizon, row 0 = now.
        lanes: the scene's lane graph (built when None).
    """
    truth = np.asarray(truth, dtype=np.float64)
    v0, v_end, v_min = float(truth[0, 3]), float(truth[-1, 3]), float(truth[:, 3].min())
    out: list[MetaAction] = []
    if v0 < STANDSTILL and v_end < STANDSTILL:
        out.append(MetaAction.WAIT)
    elif v0 >= STANDSTILL and v_min < STANDSTILL:
        out.append(MetaAction.STOP)
    elif v_end - v0 > SPEED_CHANGE:
        out.append(MetaAction.ACCELERATE)
    elif v0 - v_end > SPEED_CHANGE:
        out.append(MetaAction.DECELERATE)
    turn = float(wrap_angle(truth[-1, 2] - truth[0, 2]))
    turning = abs(turn) > TURN_ANGLE + ANGLE_TOL  # (wrap_angle rounds 0.35 to 0.35 + 1 ulp)
    if turning:
        out.append(MetaAction.TURN_LEFT if turn > 0.0 else MetaAction.TURN_RIGHT)
    change = _lane_change(scene, truth, lanes)
    if change is not None:
        out.append(change)
    if not turning and change is None:
        out.append(MetaAction.KEEP_LANE)
    return tuple(out)


def _lane_change(scene: Scene, truth: FloatArray, lanes: LaneGraph | None) -> MetaAction | None:
    if not scene.lanes:
        return None
    graph = lanes if lanes is not None else LaneGraph(scene.lanes)
    now = graph.ego_lane(scene)
    end = graph.nearest_lane(truth[-1, :2], float(truth[-1, 2]), max_dist=LANE_MATCH_DIST)
    if now is None or end is None or end == now:
        return None
    travelled = float(np.linalg.norm(np.diff(truth[:, :2], axis=0), axis=1).sum())
    chain = graph.lane_sequence(now, travelled + 10.0)
    if end in chain:
        return None
    by_id = {lane.id: lane for lane in scene.lanes}

    def side(attr: str) -> set[int]:
        # the neighbours on that side, their neighbours beyond (a change over two lanes is
        # still one to that side) and their successors (lanelets split where a neighbour's
        # topology changes)
        seen: set[int] = set()
        todo = [getattr(by_id[c], attr) for c in chain if c in by_id]
        while todo:
            i = todo.pop()
            if i is None or i in seen or i not in by_id or i in chain:
                continue
            seen.add(int(i))
            todo.append(getattr(by_id[i], attr))
        return seen | {s for i in seen for s in by_id[i].successors}

    if end in side("left_neighbor"):
        return MetaAction.LANE_CHANGE_LEFT
    if end in side("right_neighbor"):
        return MetaAction.LANE_CHANGE_RIGHT
    return None


def encode_conditioning(
    actions: Iterable[MetaAction] | None, state: dict[str, bool] | None
) -> dict[str, F32Array]:
    """``meta (N_A,)``, ``state (N_P,)`` float32 and ``cond ()`` (module docstring); None for
    both: no answer (``cond`` 0, the rest zeros)."""
    meta = np.zeros(len(ACTIONS), dtype=np.float32)
    vec = np.zeros(len(STATE_NAMES), dtype=np.float32)
    given = actions is not None or state is not None
    for a in actions or ():
        meta[ACTIONS.index(MetaAction(a))] = 1.0
    for k, v in (state or {}).items():
        if k not in STATE_NAMES:
            raise ValueError(f"unknown planning-state name {k!r}; known: {STATE_NAMES}")
        vec[STATE_NAMES.index(k)] = float(bool(v))
    return {"meta": meta, "state": vec, "cond": np.array(1.0 if given else 0.0, dtype=np.float32)}


def feedback_conditioning(feedback: Feedback | None) -> dict[str, F32Array]:
    """:func:`encode_conditioning` of a slow-pathway answer (None: no answer)."""
    if feedback is None:
        return encode_conditioning(None, None)
    ps = feedback.planning_state
    return encode_conditioning(
        feedback.meta_actions, {n: bool(getattr(ps, n)) for n in STATE_NAMES}
    )
