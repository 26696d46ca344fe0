"""Planner configuration: nested frozen dataclasses with the paper's values as defaults.

``PlannerConfig.from_dict`` / ``from_yaml`` reject unknown keys and wrong types with a message
that names the offending key path, e.g. ``fast.horizon_s: expected float, got str``.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from hybrid_planner.reward import RewardConfig
from hybrid_planner.switching import SwitchConfig
from solvers.dynamics import VehicleParams
from solvers.qp_smoother import SmootherConfig


class ConfigError(ValueError):
    """A configuration key is unknown or has the wrong type or value."""


def check_number(name: str, value: Any, *, zero_ok: bool = False) -> None:
    """ValueError naming ``name`` unless ``value`` is a finite real number > 0 (>= 0 with
    ``zero_ok``); a bool is not a number here. One check for every setting of that kind."""
    ok = not isinstance(value, bool) and isinstance(value, int | float) and math.isfinite(value)
    if not (ok and (value >= 0 if zero_ok else value > 0)):
        raise ValueError(f"{name}: must be finite and {'>=' if zero_ok else '>'} 0, got {value!r}")


def _positive_fields(obj: Any, section: str, names: str) -> None:
    for name in names.split():
        check_number(f"{section}.{name}", getattr(obj, name))


def _nonnegative_fields(obj: Any, section: str, names: str) -> None:
    for name in names.split():
        check_number(f"{section}.{name}", getattr(obj, name), zero_ok=True)


@dataclass(frozen=True, slots=True)
class FastConfig:
    """Rule-based fast pathway (PDM-style proposals)."""

    horizon_s: float = 4.0  # [s] planning horizon
    dt: float = 0.1  # [s] planning step
    lateral_offsets: tuple[float, ...] = (-0.5, 0.0, 0.5)  # [m] offsets from lane centreline
    use_neighbor_lanes: bool = True  # also propose the left and right neighbour lanes
    target_speed_factors: tuple[float, ...] = (0.0, 0.3, 0.6, 0.85, 1.0)  # x the desired speed
    desired_speed: float = 30.0  # [m/s] cruise speed when no limit is signed
    idm_time_headway: float = 1.5  # [s] IDM T
    idm_min_gap: float = 2.0  # [m] IDM s0
    idm_accel: float = 1.5  # [m/s^2] IDM a
    idm_decel: float = 3.0  # [m/s^2] IDM comfortable b
    max_decel: float = 8.0  # [m/s^2] hardest braking a proposal may use
    lookahead_gain: float = 0.6  # [s] pure-pursuit look-ahead per m/s
    lookahead_min: float = 4.0  # [m] minimum look-ahead distance
    stop_margin: float = 1.0  # [m] ego front stays this far before a stop line
    curve_lat_accel: float = 3.0  # [m/s^2] proposals slow down for curves to keep below this
    curve_decel: float = 2.0  # [m/s^2] braking allowed when slowing down for a curve ahead

    def __post_init__(self) -> None:
        _positive_fields(
            self,
            "fast",
            "horizon_s dt desired_speed idm_time_headway idm_accel idm_decel max_decel"
            " lookahead_gain lookahead_min curve_lat_accel curve_decel",
        )
        _nonnegative_fields(self, "fast", "idm_min_gap stop_margin")
        if self.steps < 1:
            raise ValueError(
                f"fast.horizon_s: {self.horizon_s} s is less than one step of {self.dt} s"
            )
        for name in ("lateral_offsets", "target_speed_factors"):
            values = getattr(self, name)
            if not values or not all(
                isinstance(v, int | float) and math.isfinite(v) for v in values
            ):
                raise ValueError(f"fast.{name}: a non-empty tuple of finite numbers, got {values}")

    @property
    def steps(self) -> int:
        """The planning horizon in steps, T = ``horizon_s / dt`` rounded."""
        return int(round(self.horizon_s / self.dt))


@dataclass(frozen=True, slots=True)
class PredictionConfig:
    """Prediction of other agents over the horizon."""

    method: str = "kalman"  # "kalman" (CV/CTRV filterpy KF), "lane_cv", or "recorded" (privileged)
    process_noise_accel: float = 1.0  # [m/s^2] white-noise acceleration std of the CV model
    process_noise_yaw_rate: float = 0.2  # [rad/s^2] yaw acceleration std of the CTRV model
    measurement_noise_pos: float = 0.3  # [m] position measurement std
    ctrv_min_yaw_rate: float = 0.05  # [rad/s] below it the CV model is used

    def __post_init__(self) -> None:
        _positive_fields(self, "prediction", "process_noise_accel measurement_noise_pos")
        _nonnegative_fields(self, "prediction", "process_noise_yaw_rate ctrv_min_yaw_rate")


@dataclass(frozen=True, slots=True)
class ScoringConfig:
    """First reward of the foundation (collision, drivable area, progress, comfort)."""

    w_collision: float = 1000.0  # [-] cost of a predicted collision
    w_offroad: float = 200.0  # [-] cost of leaving the drivable area
    w_progress: float = 1.0  # [1/m] reward per metre of progress along the route
    w_comfort: float = 0.5  # [s^4/m^2] cost per squared jerk and lateral acceleration
    w_speed_limit: float = 5.0  # [s/m] cost per m/s above the speed limit
    w_stop_line: float = 500.0  # [-] cost of crossing an active stop line
    w_route: float = 200.0  # [-] cost of a candidate whose lanes leave the route
    w_lane_offset: float = 2.0  # [1/m] cost per metre of mean offset from the lane centre
    w_goal: float = 3.0  # [1/m] cost per metre the candidate stays away from the goal region
    w_route_lane: float = 40.0  # [-] cost of ending on a lane that still needs a lane change
    safety_margin: float = 0.3  # [m] boxes are inflated by this for the collision test
    ttc_margin: float = 1.0  # [s] below this time to collision costs grow


@dataclass(frozen=True, slots=True)
class SmoothingConfig:
    """Whether and how the solver stage runs (the smoother's own settings: ``smoother``)."""

    enabled: bool = False  # smooth every candidate with the OSQP LTV-QP (docs/results.md:
    # on the 21 CommonRoad scenarios it gave the same success and similar comfort as refining
    # only the chosen candidate, at 2.4x the CPU per cycle)
    budget_s: float | None = 0.05  # [s] per cycle for smoothing every candidate: no QP starts
    # after it; the candidates left without one stay as proposed (NOT_SMOOTHED), and the first
    # reward's best are smoothed first. None: no budget
    # refinement after ranking (docs/solvers.md, "Refinement in the planner"): the best
    # ``refine_top`` usable candidates are re-solved without the no-correction shortcut, with a
    # higher jerk weight and jerk continuity from the ego's current acceleration; a refined
    # candidate replaces its original when it is usable and no worse in the first reward's
    # collision, off-road, stop-line and route terms
    refine_top: int = 1  # [-] candidates tried for the refinement per cycle (0: off)
    refine_backend: str = "qp"  # "qp": QPSmoother (OSQP); "nlp": NLPRefiner (CasADi)
    refine_nlp_solver: str = "sqpmethod"  # the NLP's solver: "sqpmethod" (qrqp) or "ipopt"
    refine_budget_s: float = 0.03  # [s] per cycle: no refinement starts after it, the NLP
    # stops at it (the QP has OSQP's own iteration cap)
    refine_w_jerk: float = 0.5  # [s^6/m^2] jerk weight of the refinement (smoother: w_jerk)
    refine_w_accel: float = 0.01  # [s^4/m^2] acceleration tracking weight of the refinement
    continuity: bool = True  # jerk cost from the ego's current acceleration into the first step

    def __post_init__(self) -> None:
        if self.refine_top < 0:
            raise ValueError(f"smoothing.refine_top: must be >= 0, got {self.refine_top}")
        if self.refine_backend not in ("qp", "nlp"):
            raise ValueError(
                f"smoothing.refine_backend: 'qp' or 'nlp', got {self.refine_backend!r}"
            )
        if self.refine_nlp_solver not in ("ipopt", "sqpmethod"):
            raise ValueError(
                f"smoothing.refine_nlp_solver: 'ipopt' or 'sqpmethod', got "
                f"{self.refine_nlp_solver!r}"
            )
        if self.budget_s is not None and not self.budget_s >= 0.0:
            raise ValueError(f"smoothing.budget_s: must be >= 0 or None, got {self.budget_s}")
        if not self.refine_budget_s > 0.0:
            raise ValueError("smoothing.refine_budget_s: must be > 0")
        if not (self.refine_w_jerk >= 0.0 and self.refine_w_accel >= 0.0):
            raise ValueError("smoothing.refine_w_jerk / refine_w_accel: must be >= 0")


@dataclass(frozen=True, slots=True)
class SlowConfig:
    """The slow pathway: back end, timing and how its answers act on the plan."""

    enabled: bool = True  # ask the slow pathway when the switch says so
    backend: str = "rule_based"  # registry name: rule_based (default, not a VLM), openai, ...
    options: tuple[tuple[str, Any], ...] = ()  # keyword options of the back end
    mode: str = "async"  # "async": never blocks a cycle; "sync": answer within the cycle
    ttl_s: float = 3.0  # [s] an answer applies this long after its request
    # [s] an answer that expires while the switch is unsure (so it is renewed at once) stays
    # in effect until the renewal arrives, at most this long past its TTL: otherwise every
    # renewal leaves a cycle without it (the cruise speed jumps back and forth). 0: none
    renew_grace_s: float = 1.0
    timeout_s: float = 5.0  # [s] a back-end call may take this long
    max_scene_change: float = 50.0  # [m] answers are dropped once the ego moved this far
    feedback: str = "constraints"  # "constraints" (+ conditioning) or "conditioning" only
    cache_mode: str = "off"  # "off", "record" or "replay" (prompt-hash keyed answers)
    cache_path: str = ""  # JSON-lines file of the record/replay cache

    def __post_init__(self) -> None:
        if self.mode not in ("async", "sync"):
            raise ValueError(f"slow.mode: 'async' or 'sync', got {self.mode!r}")
        if self.feedback not in ("constraints", "conditioning"):
            raise ValueError(
                f"slow.feedback: 'constraints' or 'conditioning', got {self.feedback!r}"
            )
        if self.cache_mode not in ("off", "record", "replay"):
            raise ValueError(f"slow.cache_mode: off, record or replay, got {self.cache_mode!r}")
        if self.cache_mode != "off" and not self.cache_path:
            raise ValueError("slow.cache_path: needed when cache_mode is record or replay")
        _positive_fields(self, "slow", "ttl_s timeout_s max_scene_change")
        _nonnegative_fields(self, "slow", "renew_grace_s")


@dataclass(frozen=True, slots=True)
class LearnedConfig:
    """The learned fast pathway (package ``learning``, docs/learning.md): a trained generator
    whose candidates join the rule-based proposals before smoothing, and a trained reward head
    whose Laplace scale is the candidates' uncertainty. Both off (no checkpoint) by default;
    torch and a checkpoint are loaded only when one is named."""

    checkpoint: str = ""  # path of a ``hybrid-planner train`` checkpoint; "" = no learned pathway
    # path of a ``hybrid-planner train --stage reward`` checkpoint (learning.reward_head): its
    # Laplace scale of every candidate's reward replaces the sampled one as the uncertainty
    # (PlanResult.uncertainty, the switch's trigger); the ranking is unchanged. "" = none
    reward_checkpoint: str = ""
    max_candidates: int = 6  # the most likely modes proposed per cycle
    # torch's intra-op threads for the process (torch.set_num_threads) when a checkpoint is
    # loaded; 0 leaves torch's setting. One network call on one scene is ~2 ms on one thread
    # and several times slower with threads competing (benchmark workers, the slow pathway)
    torch_threads: int = 1
    # drop learned candidates that end too close behind a lead or an active stop line
    # (PDMProposer.ends_safe). Off by default: on the held-out files it removed one hard
    # braking but cost success, comfort and open-loop L2 (docs/learning.md, "end-gap check")
    end_gap_check: bool = False

    def __post_init__(self) -> None:
        for name, least in (("max_candidates", 1), ("torch_threads", 0)):
            n = getattr(self, name)
            if not isinstance(n, int) or isinstance(n, bool) or n < least:
                raise ValueError(f"learned.{name}: an int >= {least}, got {n!r}")


@dataclass(frozen=True, slots=True)
class PlannerConfig:
    """Top-level configuration of :class:`hybrid_planner.planner.HybridPlanner`."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    fast: FastConfig = field(default_factory=FastConfig)
    learned: LearnedConfig = field(default_factory=LearnedConfig)
    prediction: PredictionConfig = field(default_factory=PredictionConfig)
    scoring: ScoringConfig = field(default_factory=ScoringConfig)
    smoothing: SmoothingConfig = field(default_factory=SmoothingConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    switch: SwitchConfig = field(default_factory=SwitchConfig)
    slow: SlowConfig = field(default_factory=SlowConfig)
    ranking: str = "reward"  # "reward" (paper F + mission terms), "safety_only", "first"

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PlannerConfig:
        """Build from a nested dict; unknown keys and wrong types raise :class:`ConfigError`."""
        return _from_dict(cls, data, "")

    @classmethod
    def from_yaml(cls, path: str | Path) -> PlannerConfig:
        """Load a YAML file (see :meth:`from_dict`)."""
        import yaml

        p = Path(path)
        try:
            data = yaml.safe_load(p.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{p}: no such file")
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML ({exc})")
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: top level must be a mapping")
        return cls.from_dict(data)

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict (round-trips through :meth:`from_dict`)."""
        return dataclasses.asdict(self)


T = TypeVar("T")


def _from_dict(cls: type[T], data: Any, prefix: str) -> T:
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{prefix}{unknown[0]}: unknown key (known: {', '.join(sorted(fields))})")
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        kwargs[name] = _coerce(hints[name], value, f"{prefix}{name}")
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix.rstrip('.') or 'config'}: {exc}")


def _coerce(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        return _from_dict(tp, value, path + ".")  # type: ignore[arg-type]
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        last: ConfigError | None = None
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(a, value, path)
            except ConfigError as exc:
                last = exc
        raise last or ConfigError(f"{path}: bad value {value!r}")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{path}: expected a list, got {type(value).__name__}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{path}: expected {len(args)} entries, got {len(value)}")
        return tuple(
            _coerce(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{path}: expected float, got {type(value).__name__}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected int, got {type(value).__name__}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected bool, got {type(value).__name__}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected str, got {type(value).__name__}")
        return value
    return value
