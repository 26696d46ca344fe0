"""The default slow-pathway back end: a deterministic rule-based reasoner, **not a VLM**.

It ignores the images and reads the vectorized scene directly: red lights and stop lines on the
ego's path, a slow or stopped lead vehicle, pedestrians and cyclists near the path, a blocked
lane, merging traffic from adjacent lanes, oncoming traffic and the speed limit. It answers all
five aspects of the schema; the justification cites the ids of the objects (agents and traffic
lights) it used. Every answer says it is rule-based (``scene`` text and ``backend`` field).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from hybrid_planner.slow.prompts import Prompt
from hybrid_planner.slow.scene_query import Path, lane_half_width, path_ahead, project
from hybrid_planner.types import (
    AgentKind,
    BoxIdx,
    MetaAction,
    PlanningState,
    Scene,
    StateIdx,
    TrafficLightState,
    wrap_angle,
)

_VEHICLES = (
    AgentKind.UNKNOWN,
    AgentKind.CAR,
    AgentKind.TRUCK,
    AgentKind.BUS,
    AgentKind.MOTORCYCLE,
    AgentKind.BICYCLE,
)


@dataclass(frozen=True, slots=True)
class RuleBasedConfig:
    """Thresholds of the rule-based reasoner."""

    desired_speed: float = 30.0  # [m/s] cruise speed where no limit is signed
    lookahead_time: float = 6.0  # [s] the path is checked over ego speed x this ...
    min_lookahead: float = 40.0  # [m] ... but at least this far
    comfortable_decel: float = 3.0  # [m/s^2] a yellow light is run if stopping needs more
    slow_ratio: float = 0.7  # [-] a lead slower than this x the reference speed is slow
    slow_delta: float = 3.0  # [m/s] ... or slower than the ego by this much within the headway
    headway_time: float = 3.0  # [s] the lead counts within ego speed x this (or min_lookahead)
    stopped_speed: float = 0.5  # [m/s] below it an agent stands still
    vulnerable_margin: float = 2.0  # [m] pedestrians/cyclists this far beside the lane count
    crossing_horizon: float = 3.0  # [s] pedestrians predicted into the lane within this count
    cyclist_radius: float = 15.0  # [m] a cyclist within this distance is "nearby"
    merge_window: float = 40.0  # [m] merging agents within this distance ahead/behind count
    merge_lateral_speed: float = 0.3  # [m/s] lateral speed towards the ego lane that is merging
    gap_behind: float = 15.0  # [m] a lane change needs the target lane free this far behind ...
    gap_ahead: float = 25.0  # [m] ... and this far ahead
    overtake_ratio: float = 0.5  # [-] overtake a lead slower than this x the reference speed
    goal_near_distance: float = 20.0  # [m] goal region closer than this sets goal_near
    speed_tolerance: float = 0.5  # [m/s] ego above limit + this sets speed_limit_exceeded


@dataclass(slots=True)
class _Rule:
    priority: int
    plan: tuple[MetaAction, ...]
    v_target: float
    reason: str


@dataclass(slots=True)
class _Reasoning:
    flags: dict[str, bool] = field(default_factory=dict)
    rules: list[_Rule] = field(default_factory=list)
    key_objects: dict[int, dict[str, Any]] = field(default_factory=dict)
    signs: list[str] = field(default_factory=list)

    def cite(self, oid: int, kind: AgentKind, behaviour: str) -> None:
        self.key_objects.setdefault(
            oid, {"id": oid, "kind": kind.name.lower(), "behaviour": behaviour}
        )


class RuleBasedBackend:
    """Deterministic rule-based reasoner over the vectorized scene (not a VLM).

    Args:
        config: thresholds (default :class:`RuleBasedConfig`).
    """

    name = "rule_based"

    def __init__(self, config: RuleBasedConfig | None = None, **options: Any) -> None:
        self.config = config or RuleBasedConfig(**options)

    def ask(self, prompt: Prompt | None, scene: Scene) -> dict[str, Any]:
        """Answer the five questions about ``scene`` (``prompt`` is not read).

        Returns:
            A schema dict (see :func:`hybrid_planner.slow.schema.validate_answer`).
        """
        return self.reason(scene)

    def reason(self, scene: Scene) -> dict[str, Any]:
        """The answer dict for ``scene``."""
        cfg = self.config
        ego = scene.ego
        v_ego = float(ego.state[StateIdx.V])
        path = path_ahead(scene, length=max(cfg.min_lookahead, v_ego * cfg.lookahead_time) + 50)
        limit = scene.speed_limit if path is None else path.speed_limit
        v_ref = min(cfg.desired_speed, limit)
        lookahead = max(cfg.min_lookahead, v_ego * cfg.lookahead_time)
        r = _Reasoning(flags={n: False for n in PlanningState.names()})
        if np.isfinite(limit):
            r.signs.append(f"speed limit {limit:.1f} m/s")
        if path is not None:
            self._lights(scene, path, lookahead, r)
            self._agents(scene, path, lookahead, v_ref, r)
        self._speed(scene, limit, r)
        self._goal(scene, r)
        r.rules.append(_Rule(0, self._cruise_plan(v_ego, v_ref), v_ref, ""))
        return self._answer(scene, path, v_ref, r)

    # ------------------------------------------------------------------ rules

    def _lights(self, scene: Scene, path: Path, lookahead: float, r: _Reasoning) -> None:
        cfg = self.config
        ego = scene.ego
        v = float(ego.state[StateIdx.V])
        for sl in scene.stop_lines:
            mid = sl.points.mean(axis=0)[None]
            s, d, _ = project(path.polyline, mid)
            dist = float(s[0]) - path.s_ego - 0.5 * ego.length  # ego front to the line [m]
            on_path = sl.lane_id in path.lane_ids or abs(float(d[0])) <= path.half_width
            if not on_path or dist < -0.5 or dist > lookahead:
                continue
            name = (
                "stop sign"
                if sl.light is None
                else f"traffic light {sl.light_id if sl.light_id is not None else '?'}"
            )
            state = "" if sl.light is None else f" {sl.light.value}"
            r.signs.append(f"{name}{state}, stop line {dist:.1f} m ahead on lane {sl.lane_id}")
            if not sl.active:
                continue
            if sl.light is None:
                r.flags["stop_line_ahead"] = True
                if v < cfg.stopped_speed and dist < 3.0:
                    continue  # stopped at the sign already: may go
                r.rules.append(_Rule(90, (MetaAction.STOP,), 0.0, f"stop sign {dist:.1f} m ahead"))
                continue
            stoppable = dist >= v * v / (2.0 * cfg.comfortable_decel)
            if sl.light == TrafficLightState.YELLOW and not stoppable:
                continue  # too close to stop comfortably on yellow: clear the junction
            r.flags["stop_line_ahead"] = True
            r.flags["red_light"] = True
            r.rules.append(
                _Rule(
                    100, (MetaAction.STOP,), 0.0, f"{name} is {sl.light.value} {dist:.1f} m ahead"
                )
            )

    def _agents(
        self, scene: Scene, path: Path, lookahead: float, v_ref: float, r: _Reasoning
    ) -> None:
        cfg = self.config
        ag = scene.agents
        if ag.n == 0:
            return
        ego = scene.ego
        v_ego = float(ego.state[StateIdx.V])
        s, d, heading = project(path.polyline, ag.boxes[:, : BoxIdx.Y + 1])
        s_rel = s - path.s_ego
        rel_yaw = np.asarray(wrap_angle(ag.boxes[:, BoxIdx.YAW] - heading))
        half = path.half_width
        gap = s_rel - 0.5 * ego.length - 0.5 * ag.boxes[:, BoxIdx.LENGTH]
        in_lane = np.abs(d) < half + 0.25 * ag.boxes[:, BoxIdx.WIDTH]
        ahead = (gap > -0.5) & (s_rel < lookahead)
        # a vehicle in the ego lane whose centre is ahead blocks it even when the boxes overlap
        # (gap < -0.5: already in contact): it is the lead, not "the road ahead is clear"
        ahead_in_lane = ahead | ((s_rel > 0.0) & (s_rel < lookahead))
        kinds = [AgentKind(int(k)) for k in ag.kinds]
        ids = [int(i) for i in ag.ids]

        # vulnerable road users near the path
        heading_xy = np.stack(
            [np.cos(ag.boxes[:, BoxIdx.YAW]), np.sin(ag.boxes[:, BoxIdx.YAW])], axis=1
        )
        fut = ag.boxes[:, : BoxIdx.Y + 1] + cfg.crossing_horizon * ag.velocity[:, None] * heading_xy
        _, d_fut, _ = project(path.polyline, fut)
        dist_ego = np.linalg.norm(ag.boxes[:, :2] - ego.state[:2], axis=1)
        # a stopped lead blocks the lane unless it queues at an active stop line
        queue_s = self._active_stop_s(scene, path)
        lead: int | None = None
        for i in np.argsort(gap, kind="stable"):
            i = int(i)
            kind, oid = kinds[i], ids[i]
            near_path = abs(float(d[i])) < half + cfg.vulnerable_margin
            if kind == AgentKind.PEDESTRIAN:
                crossing = abs(float(d_fut[i])) < half and ag.velocity[i] > cfg.stopped_speed
                if ahead[i] and (near_path or crossing):
                    r.flags["pedestrian_ahead"] = True
                    what = "in the ego lane" if abs(float(d[i])) < half else "beside the path"
                    if crossing and abs(float(d[i])) >= half:
                        what = "about to cross the ego lane"
                    r.cite(oid, kind, f"pedestrian {gap[i]:.1f} m ahead, {what}")
                    in_path = abs(float(d[i])) < half + 0.5 or crossing
                    stop_dist = v_ego * v_ego / (2.0 * cfg.comfortable_decel) + 15.0
                    if in_path and gap[i] < stop_dist:
                        r.rules.append(
                            _Rule(80, (MetaAction.YIELD,), 0.0, f"yield to pedestrian {oid}")
                        )
                    else:
                        r.rules.append(
                            _Rule(
                                40,
                                (MetaAction.DECELERATE, MetaAction.KEEP_LANE),
                                min(v_ref, 5.0),
                                f"slow down for pedestrian {oid}",
                            )
                        )
                continue
            if kind in (AgentKind.BICYCLE,) and (
                dist_ego[i] < cfg.cyclist_radius or (ahead[i] and near_path)
            ):
                r.flags["cyclist_nearby"] = True
                r.cite(oid, kind, f"cyclist {dist_ego[i]:.1f} m away at {ag.velocity[i]:.1f} m/s")
                if ahead[i] and in_lane[i]:
                    r.rules.append(
                        _Rule(
                            45,
                            (MetaAction.DECELERATE, MetaAction.KEEP_LANE),
                            min(v_ref, float(ag.velocity[i]) + 1.0),
                            f"follow cyclist {oid} with care",
                        )
                    )
                continue
            oncoming = abs(float(rel_yaw[i])) > 0.75 * np.pi and ag.velocity[i] > 1.0
            if oncoming and ahead[i] and abs(float(d[i])) < 3.0 * half:
                r.flags["oncoming_traffic"] = True
                where = "in the ego lane" if in_lane[i] else "in the opposite lane"
                r.cite(oid, kind, f"oncoming {gap[i]:.1f} m ahead {where}")
                if in_lane[i]:
                    r.rules.append(
                        _Rule(
                            70,
                            (MetaAction.DECELERATE, MetaAction.KEEP_LANE),
                            min(v_ref, 5.0),
                            f"oncoming {oid} in the ego lane",
                        )
                    )
                continue
            if in_lane[i] and ahead_in_lane[i] and (kind == AgentKind.STATIC or kind in _VEHICLES):
                if lead is not None:
                    continue  # hidden behind the lead: the lead decides
                lead = i
                stopped = ag.velocity[i] < cfg.stopped_speed
                queued = queue_s is not None and s[i] < queue_s + 1.0
                if kind == AgentKind.STATIC or (stopped and not queued):
                    r.flags["lane_blocked"] = True
                    r.cite(oid, kind, f"stands still {gap[i]:.1f} m ahead in the ego lane")
                    self._blocked(scene, path, oid, float(gap[i]), r)
                else:
                    v_i = float(ag.velocity[i])
                    self._lead(scene, path, oid, kind, float(gap[i]), v_i, v_ref, r)
                continue
            self._merging(scene, path, i, float(s_rel[i]), float(d[i]), float(rel_yaw[i]), r)

    def _active_stop_s(self, scene: Scene, path: Path) -> float | None:
        best: float | None = None
        for sl in scene.stop_lines:
            if not sl.active:
                continue
            s, d, _ = project(path.polyline, sl.points.mean(axis=0)[None])
            if sl.lane_id in path.lane_ids or abs(float(d[0])) <= path.half_width:
                if s[0] > path.s_ego and (best is None or s[0] < best):
                    best = float(s[0])
        return best

    def _lane_free(self, scene: Scene, lane_id: int | None, path: Path) -> bool:
        if lane_id is None:
            return False
        try:
            lane = scene.lane(lane_id)
        except KeyError:
            return False
        ag = scene.agents
        if ag.n == 0:
            return True
        cfg = self.config
        s_e, _, _ = project(lane.centerline, scene.ego.state[None, :2])
        s, d, _ = project(lane.centerline, ag.boxes[:, :2])
        rel = s - s_e[0]
        occupied = (
            (np.abs(d) < lane_half_width(lane)) & (rel > -cfg.gap_behind) & (rel < cfg.gap_ahead)
        )
        return not bool(np.any(occupied))

    def _change_lane(self, scene: Scene, path: Path) -> MetaAction | None:
        lane = scene.lane(path.lane_ids[0])
        if self._lane_free(scene, lane.left_neighbor, path):
            return MetaAction.LANE_CHANGE_LEFT
        if self._lane_free(scene, lane.right_neighbor, path):
            return MetaAction.LANE_CHANGE_RIGHT
        return None

    def _blocked(self, scene: Scene, path: Path, oid: int, gap: float, r: _Reasoning) -> None:
        change = self._change_lane(scene, path)
        v_ref = min(self.config.desired_speed, path.speed_limit)
        if change is not None:
            side = "left" if change == MetaAction.LANE_CHANGE_LEFT else "right"
            r.rules.append(
                _Rule(85, (change,), v_ref, f"lane blocked by {oid}, the {side} lane is free")
            )
        else:
            r.rules.append(
                _Rule(
                    85,
                    (MetaAction.STOP,),
                    0.0,
                    f"lane blocked by {oid} {gap:.1f} m ahead and no free neighbour lane",
                )
            )

    def _lead(
        self,
        scene: Scene,
        path: Path,
        oid: int,
        kind: AgentKind,
        gap: float,
        v_lead: float,
        v_ref: float,
        r: _Reasoning,
    ) -> None:
        cfg = self.config
        v_ego = float(scene.ego.state[StateIdx.V])
        within = gap < max(cfg.min_lookahead, v_ego * cfg.headway_time)
        slow = v_lead < cfg.slow_ratio * v_ref or (within and v_lead < v_ego - cfg.slow_delta)
        if not (slow and within):
            return
        r.flags["lead_vehicle_slow"] = True
        r.cite(oid, kind, f"lead vehicle {gap:.1f} m ahead in the ego lane at {v_lead:.1f} m/s")
        change = self._change_lane(scene, path) if v_lead < cfg.overtake_ratio * v_ref else None
        if change == MetaAction.LANE_CHANGE_LEFT:
            r.rules.append(
                _Rule(60, (change,), v_ref, f"overtake slow lead {oid} on the free left lane")
            )
            return
        plan = (
            (MetaAction.DECELERATE, MetaAction.KEEP_LANE)
            if v_ego > v_lead + 1.0
            else (MetaAction.KEEP_LANE,)
        )
        r.rules.append(_Rule(60, plan, max(0.0, v_lead), f"follow slow lead {oid}"))

    def _merging(
        self,
        scene: Scene,
        path: Path,
        i: int,
        s_rel: float,
        d: float,
        rel_yaw: float,
        r: _Reasoning,
    ) -> None:
        cfg = self.config
        ag = scene.agents
        half = path.half_width
        if not (half <= abs(d) < 5.0 * half) or not (-10.0 < s_rel < cfg.merge_window):
            return
        if abs(rel_yaw) > 0.5 * np.pi:
            return
        v_lat = float(ag.velocity[i]) * float(np.sin(rel_yaw))  # left positive
        if v_lat * np.sign(d) > -cfg.merge_lateral_speed:
            return  # not moving towards the ego lane
        oid, kind = int(ag.ids[i]), AgentKind(int(ag.kinds[i]))
        r.flags["merging_traffic"] = True
        side = "left" if d > 0 else "right"
        r.cite(
            oid, kind, f"merging from the {side}, {s_rel:.1f} m ahead, {abs(v_lat):.1f} m/s across"
        )
        v_ref = min(self.config.desired_speed, path.speed_limit)
        v_let_in = max(0.0, min(v_ref, float(ag.velocity[i]) - 1.0))
        r.rules.append(
            _Rule(
                50,
                (MetaAction.DECELERATE, MetaAction.KEEP_LANE),
                v_let_in,
                f"let {oid} merge in ahead",
            )
        )

    def _speed(self, scene: Scene, limit: float, r: _Reasoning) -> None:
        v = float(scene.ego.state[StateIdx.V])
        if np.isfinite(limit) and v > limit + self.config.speed_tolerance:
            r.flags["speed_limit_exceeded"] = True
            r.rules.append(
                _Rule(
                    30,
                    (MetaAction.DECELERATE, MetaAction.KEEP_LANE),
                    float(limit),
                    f"ego at {v:.1f} m/s is above the limit {limit:.1f} m/s",
                )
            )

    def _goal(self, scene: Scene, r: _Reasoning) -> None:
        goal = scene.goal
        if goal is None or not goal.polygons:
            return
        pos = scene.ego.state[:2]
        dist = min(float(np.min(np.linalg.norm(p - pos, axis=1))) for p in goal.polygons)
        if dist < self.config.goal_near_distance:
            r.flags["goal_near"] = True

    @staticmethod
    def _cruise_plan(v_ego: float, v_ref: float) -> tuple[MetaAction, ...]:
        if v_ego < v_ref - 3.0:
            return (MetaAction.ACCELERATE, MetaAction.KEEP_LANE)
        return (MetaAction.KEEP_LANE,)

    # ------------------------------------------------------------------ answer

    @staticmethod
    def _turn(path: Path | None) -> MetaAction | None:
        if path is None:
            return None
        pl = path.polyline
        seg = np.diff(pl, axis=0)
        lengths = np.linalg.norm(seg, axis=1)
        cum = np.concatenate([[0.0], np.cumsum(lengths)])
        keep = (cum[:-1] >= path.s_ego) & (cum[:-1] <= path.s_ego + 50.0) & (lengths > 1e-6)
        if np.count_nonzero(keep) < 2:
            return None
        yaw = np.arctan2(seg[keep, 1], seg[keep, 0])
        turn = float(np.sum(np.asarray(wrap_angle(np.diff(yaw)))))
        if turn > 0.6:
            return MetaAction.TURN_LEFT
        if turn < -0.6:
            return MetaAction.TURN_RIGHT
        return None

    def _answer(
        self, scene: Scene, path: Path | None, v_ref: float, r: _Reasoning
    ) -> dict[str, Any]:
        rules = sorted(r.rules, key=lambda x: -x.priority)
        top = rules[0]
        plan = list(top.plan)
        turn = self._turn(path)
        if turn is not None and MetaAction.STOP not in plan:
            plan.append(turn)
        v_target = min(x.v_target for x in rules)
        if top.plan[0] in (MetaAction.LANE_CHANGE_LEFT, MetaAction.LANE_CHANGE_RIGHT):
            # the obstacle stays behind in the old lane; only keep limits that are not about it
            v_target = min(x.v_target for x in rules if x.priority < 40 or x is top)
        v_target = round(float(v_target), 3)
        reasons = [x.reason for x in rules if x.reason]
        v = float(scene.ego.state[StateIdx.V])
        lane = "off the lane map" if path is None else f"on lane {path.lane_ids[0]}"
        n_kinds: dict[str, int] = {}
        for k in scene.agents.kinds:
            name = AgentKind(int(k)).name.lower()
            n_kinds[name] = n_kinds.get(name, 0) + 1
        agents = ", ".join(f"{n} {k}" for k, n in sorted(n_kinds.items())) or "no other agents"
        scene_text = (
            f"Rule-based reasoner (not a VLM): ego {lane} at {v:.1f} m/s with {agents} around."
        )
        if reasons:
            why = "; ".join(reasons)
        else:
            why = "road ahead is clear"
        justification = (
            f"Rule-based reasoner (not a VLM): {why}. Plan {', '.join(a.value for a in plan)} "
            f"with target speed {v_target:.1f} m/s."
        )
        return {
            "scene": scene_text,
            "traffic_signs": list(r.signs),
            "key_objects": [r.key_objects[k] for k in sorted(r.key_objects)],
            "planning_state": dict(r.flags),
            "plan": [a.value for a in plan],
            "v_target": v_target,
            "justification": justification,
            "backend": self.name,
        }
