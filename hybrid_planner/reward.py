"""Reward of candidate trajectories (FASIONAD, supplementary "Reward Model"), its distribution
over candidates, and its Laplace uncertainty.

The reward of a candidate is minus a weighted sum of non-negative costs,

    F = -(alpha_safety C_safety + alpha_comfort C_comfort + alpha_efficiency C_efficiency
          + alpha_economic C_economic),

with the paper's alphas (2, 1, 1, 1) as defaults. Each component is itself a weighted sum of raw
terms, named by :class:`RewardTerm`. :func:`reward_terms` returns the *raw* terms ``(K, n_terms)``
(each in its own unit, see the enum); :func:`combine` is the one place where the weights ``W``,
``k``, ``c`` and ``alpha`` of :class:`RewardConfig` are applied. Everything is computed over
steps ``1..T`` of the trajectories: state 0 is the common present and no candidate can change it.

Distances to agents are the signed box distances of :mod:`solvers.collision` (negative =
penetration), so the reward sees exactly the geometry the smoothed candidates have.

Uncertainty (:func:`reward_uncertainty`): a Laplace scale ``b`` per candidate, the spread of the
reward under the prediction uncertainty of the agents, either sampled (default) or from a
first-order analytic bound; see ``docs/reward.md``.
"""

from __future__ import annotations

import functools
import math
import operator
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from hybrid_planner.types import BoxIdx, StateIdx, ValidationError, _array, wrap_angle
from solvers.collision import box_signed_distance, state_boxes

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]


class RewardTerm(IntEnum):
    """Columns of the raw term array ``(K, n_terms)`` returned by :func:`reward_terms`."""

    COLLISION = 0  # safety   [-]     exp(-d_coll / sigma_coll), d_coll closest signed distance
    AGENT_CLEARANCE = 1  # safety   [m]     mean_t max(0, margin - d_t) to the nearest agent
    EDGE_CLEARANCE = 2  # safety   [m]     mean_t max(0, margin - clearance) to both road edges
    HEADING = 3  # safety   [-]     sum_t (1 - cos(yaw_t - yaw_ref_t))
    OVERSPEED = 4  # safety   [m/s]   mean_t max(0, v_t - speed_limit_t)
    LAT_ACCEL = 5  # comfort  [-]     mean_t (d''_t / lat_limit)^2, d = offset from the route
    LON_ACCEL = 6  # comfort  [-]     mean_t (a_t / lon_limit)^2, accel and decel limits apart
    CENTRIFUGAL = 7  # comfort  [-]     mean_t (v_t^2 kappa_t / cent_limit)^2
    SPEED_ERROR = 8  # efficiency [m/s] mean_t |v_t - v_target|
    PROGRESS = 9  # efficiency [-]   max(0, 1 - progress / (v_target T dt)), route shortfall
    ENERGY_SPEED = 10  # economy  [m/s]   mean_t |v_t|
    ENERGY_ACCEL = 11  # economy  [m/s^2] mean_t |a_t|


class RewardComponent(IntEnum):
    """The paper's four reward components."""

    SAFETY = 0
    COMFORT = 1
    EFFICIENCY = 2
    ECONOMY = 3


TERM_NAMES: tuple[str, ...] = tuple(t.name.lower() for t in RewardTerm)
"""Names of the :class:`RewardTerm` columns, in order (for ``PlanResult.term_names``)."""

TERM_COMPONENT: dict[RewardTerm, RewardComponent] = {
    RewardTerm.COLLISION: RewardComponent.SAFETY,
    RewardTerm.AGENT_CLEARANCE: RewardComponent.SAFETY,
    RewardTerm.EDGE_CLEARANCE: RewardComponent.SAFETY,
    RewardTerm.HEADING: RewardComponent.SAFETY,
    RewardTerm.OVERSPEED: RewardComponent.SAFETY,
    RewardTerm.LAT_ACCEL: RewardComponent.COMFORT,
    RewardTerm.LON_ACCEL: RewardComponent.COMFORT,
    RewardTerm.CENTRIFUGAL: RewardComponent.COMFORT,
    RewardTerm.SPEED_ERROR: RewardComponent.EFFICIENCY,
    RewardTerm.PROGRESS: RewardComponent.EFFICIENCY,
    RewardTerm.ENERGY_SPEED: RewardComponent.ECONOMY,
    RewardTerm.ENERGY_ACCEL: RewardComponent.ECONOMY,
}
"""Which component each raw term belongs to."""

_COMPONENT_START = np.array(
    [min(t for t in RewardTerm if TERM_COMPONENT[t] == c) for c in RewardComponent]
)
"""First column of each component's terms; :func:`component_costs` relies on the terms of a
component being adjacent and the components coming in :class:`RewardComponent` order."""
if [TERM_COMPONENT[t] for t in RewardTerm] != sorted(TERM_COMPONENT[t] for t in RewardTerm):
    raise AssertionError("RewardTerm: the terms of each component must be adjacent, in order")

UNCERTAINTY_METHODS = ("sampled", "analytic")

CUTOFF_NEGLECTED_COLLISION = 1e-4
"""[-] Largest raw collision term ``exp(-d / sigma_coll)`` (1 at contact) that
``RewardConfig.distance_cutoff`` may neglect: the cutoff must leave at least
``ln(1 / CUTOFF_NEGLECTED_COLLISION)`` = 9.2 decay lengths beyond the vulnerable margin."""

_SHARP_TURN = 0.35
"""[rad] Turn of the reference at a vertex (between its two segments) above which
:func:`_project` compares both segments at that vertex. A lane resampled at 1 m turns by at
most 0.2 rad per vertex down to a 5 m radius, so its projection never needs the comparison."""

_PLACEHOLDER_BOX = np.array([0.0, 0.0, 0.0, 1.0, 1.0])
"""Box put in place of a non-finite or unsized one of an *invalid* agent step (never used)."""


@dataclass(frozen=True, slots=True)
class RewardConfig:
    """Weights and limits of the reward; alphas are the paper's, the rest are ours."""

    alpha_safety: float = 2.0  # [-] weight of C_safety (paper)
    alpha_comfort: float = 1.0  # [-] weight of C_comfort (paper)
    alpha_efficiency: float = 1.0  # [-] weight of C_efficiency (paper)
    alpha_economic: float = 1.0  # [-] weight of C_economic (paper)
    # safety
    w_coll: float = 100.0  # [-] W_coll, weight of exp(-d_coll / sigma_coll)
    sigma_coll: float = 0.3  # [m] decay length of the collision risk
    w_dist: float = 10.0  # [1/m] W_dist, weight of both clearance terms
    margin_agent: float = 1.0  # [m] clearance to agents below which C_dist grows
    margin_vulnerable: float = 1.0  # [m] extra clearance to pedestrians, cyclists, motorcycles
    margin_edge: float = 0.3  # [m] clearance to road edges below which C_dist grows
    # [m] exact box distances only below this circle-bound gap; >= margin_agent +
    # margin_vulnerable and >= margin_vulnerable + 9.2 sigma_coll (see __post_init__)
    distance_cutoff: float = 5.0
    w_dev: float = 1.0  # [-] W_deviation, weight of sum (1 - cos(heading error))
    w_overspeed: float = 2.0  # [s/m] W_speed of safety, per m/s above the limit
    # comfort (limits after nuPlan's comfort thresholds where it has one)
    w_lat: float = 1.0  # [-] W_lat, weight of the squared normalised lateral acceleration
    w_lon: float = 1.0  # [-] W_lon, weight of the squared normalised longitudinal acceleration
    w_cent: float = 1.0  # [-] W_cent, weight of the squared normalised centrifugal acceleration
    lat_accel_limit: float = 2.0  # [m/s^2] comfortable acceleration across the route
    lon_accel_limit: float = 2.4  # [m/s^2] comfortable acceleration (nuPlan max_lon_accel)
    lon_decel_limit: float = 4.05  # [m/s^2] comfortable deceleration (nuPlan -min_lon_accel)
    cent_accel_limit: float = 4.89  # [m/s^2] comfortable v^2 kappa (nuPlan max_lat_accel)
    # efficiency
    w_speed_error: float = 0.5  # [s/m] W_speed of efficiency, per m/s from V_target
    w_time: float = 1.0  # [-] W_time, weight of the relative progress shortfall
    # economy: per-step energy model k * x + c
    k_v: float = 0.01  # [s/m] energy per m/s of speed
    c_v: float = 0.0  # [-] baseline energy of the speed part
    k_a: float = 0.05  # [s^2/m] energy per m/s^2 of |acceleration|
    c_a: float = 0.0  # [-] baseline energy of the acceleration part
    # uncertainty
    uncertainty_method: str = "sampled"  # "sampled" (default) or "analytic" first-order bound
    uncertainty_samples: int = 8  # [-] S, samples of the agents' predicted positions per cycle

    def __post_init__(self) -> None:
        for f in (
            "alpha_safety alpha_comfort alpha_efficiency alpha_economic w_coll w_dist margin_agent"
            " margin_vulnerable margin_edge w_dev w_overspeed w_lat w_lon w_cent w_speed_error"
            " w_time k_v c_v k_a c_a"
        ).split():
            v = getattr(self, f)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"RewardConfig.{f}: must be finite and >= 0, got {v}")
        for (
            f
        ) in "sigma_coll lat_accel_limit lon_accel_limit lon_decel_limit cent_accel_limit".split():
            v = getattr(self, f)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"RewardConfig.{f}: must be finite and > 0, got {v}")
        if not (
            math.isfinite(self.distance_cutoff)
            and self.distance_cutoff >= self.margin_agent + self.margin_vulnerable
        ):
            raise ValueError(
                "RewardConfig.distance_cutoff: must be >= margin_agent + margin_vulnerable, "
                f"got {self.distance_cutoff}"
            )
        # Beyond the cutoff a pair's effective distance is >= distance_cutoff -
        # margin_vulnerable and its collision term is dropped: keep that term negligible.
        decay = math.log(1.0 / CUTOFF_NEGLECTED_COLLISION)
        need = self.margin_vulnerable + decay * self.sigma_coll
        if self.distance_cutoff < need:
            raise ValueError(
                f"RewardConfig.distance_cutoff / sigma_coll: distance_cutoff "
                f"({self.distance_cutoff} m) must be >= margin_vulnerable + {decay:.2f} "
                f"sigma_coll = {need:.3f} m for sigma_coll = {self.sigma_coll} m, or the "
                f"collision term exp(-d / sigma_coll) it neglects exceeds "
                f"{CUTOFF_NEGLECTED_COLLISION:g}; raise distance_cutoff or lower sigma_coll"
            )
        if self.uncertainty_method not in UNCERTAINTY_METHODS:
            raise ValueError(
                f"RewardConfig.uncertainty_method: one of {UNCERTAINTY_METHODS}, "
                f"got {self.uncertainty_method!r}"
            )
        if isinstance(self.uncertainty_samples, bool) or not (
            isinstance(self.uncertainty_samples, int | np.integer) and self.uncertainty_samples >= 2
        ):
            raise ValueError(
                f"RewardConfig.uncertainty_samples: must be >= 2, got {self.uncertainty_samples}"
            )


@dataclass(frozen=True, slots=True)
class RewardInputs:
    """What the reward needs besides the candidates; the planner fills it each cycle.

    Attributes:
        ego_length: [m] ego bounding-box length.
        ego_width: [m] ego bounding-box width.
        agent_boxes: ``(T+1, M, 5)`` predicted agent boxes x [m], y [m], yaw [rad], length [m],
            width [m] at the candidates' time steps (row 0 = now). Finite with length and
            width > 0 where ``agent_valid``; elsewhere anything (NaN placeholders too), never
            read: such a box is replaced by a finite dummy box when it is not finite and sized.
        agent_valid: ``(T+1, M)`` which predicted boxes exist.
        ref_xy: ``(P, 2)`` [m] route reference polyline (P >= 2), in driving direction.
        ref_yaw: ``(P,)`` [rad] reference heading at each point.
        left_offset: ``(P,)`` [m] signed lateral offset of the left road edge from the reference
            (left of the reference is positive); ``+inf`` where there is no left edge.
        right_offset: ``(P,)`` [m] signed lateral offset of the right road edge (usually < 0);
            ``right_offset <= left_offset``; ``-inf`` where there is no right edge. (An edge at
            ``-inf`` on the left or ``+inf`` on the right would put the whole road off it: an
            error.)
        speed_limit: ``(T+1,)`` [m/s] limit at each step, ``inf`` where none.
        v_target: [m/s] target speed (scene or slow-pathway feedback), >= 0.
        dt: [s] step of the candidates.
        agent_vulnerable: ``(M,)`` pedestrians, cyclists, motorcyclists get the extra margin;
            None = none is.
    """

    ego_length: float
    ego_width: float
    agent_boxes: FloatArray
    agent_valid: BoolArray
    ref_xy: FloatArray
    ref_yaw: FloatArray
    left_offset: FloatArray
    right_offset: FloatArray
    speed_limit: FloatArray
    v_target: float
    dt: float
    agent_vulnerable: BoolArray | None = None
    # derived from ref_xy in __post_init__
    ref_s: FloatArray = field(init=False, repr=False)  # (P,) [m] arc length at each point
    seg_vec: FloatArray = field(init=False, repr=False)  # (P-1, 2) [m] segment vectors
    seg_len: FloatArray = field(init=False, repr=False)  # (P-1,) [m] segment lengths
    ref_local: FloatArray = field(init=False, repr=False)  # (P, 2) [m] ref_xy - ref_xy[0]
    ref_sq: FloatArray = field(init=False, repr=False)  # (P,) [m^2] |ref_local|^2
    # lookup tables of the projection (one gather per point instead of one per quantity)
    ref_m2t: FloatArray = field(init=False, repr=False)  # (2, P) [m] -2 ref_local.T
    segment_table: FloatArray = field(init=False, repr=False)  # (n_SEG, P-1), see _SEG
    # (P,) vertices where the reference turns by more than _SHARP_TURN (never the end points)
    sharp_vertex: BoolArray = field(init=False, repr=False)
    any_sharp: bool = field(init=False, repr=False)  # sharp_vertex.any()
    edges_finite: bool = field(init=False, repr=False)  # both edge offsets finite everywhere

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name in ("ego_length", "ego_width", "dt"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0.0):
                raise ValidationError(f"reward_inputs.{name}: must be finite and > 0, got {v}")
            set_(self, name, v)
        vt = float(self.v_target)
        if not (math.isfinite(vt) and vt >= 0.0):
            raise ValidationError(f"reward_inputs.v_target: must be finite and >= 0, got {vt}")
        set_(self, "v_target", vt)
        boxes = _array("reward_inputs.agent_boxes", self.agent_boxes, (None, None, 5), finite=False)
        t1, m = boxes.shape[:2]
        if t1 < 2:
            raise ValidationError("reward_inputs.agent_boxes: needs T+1 >= 2 steps")
        valid = _array("reward_inputs.agent_valid", self.agent_valid, (t1, m), dtype=np.bool_)
        set_(self, "agent_boxes", _checked_boxes(boxes, valid))
        set_(self, "agent_valid", valid)
        vul = np.zeros(m, dtype=bool) if self.agent_vulnerable is None else self.agent_vulnerable
        set_(
            self,
            "agent_vulnerable",
            _array("reward_inputs.agent_vulnerable", vul, (m,), dtype=np.bool_),
        )
        ref = _array("reward_inputs.ref_xy", self.ref_xy, (None, 2))
        p = ref.shape[0]
        if p < 2:
            raise ValidationError("reward_inputs.ref_xy: needs at least 2 points")
        seg = np.diff(ref, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        if np.any(seg_len <= 1e-9):
            raise ValidationError("reward_inputs.ref_xy: repeated consecutive points")
        set_(self, "ref_xy", ref)
        set_(self, "ref_yaw", _array("reward_inputs.ref_yaw", self.ref_yaw, (p,)))
        left = _array("reward_inputs.left_offset", self.left_offset, (p,), finite=False)
        right = _array("reward_inputs.right_offset", self.right_offset, (p,), finite=False)
        if np.any(np.isnan(left)) or np.any(np.isnan(right)):
            raise ValidationError("reward_inputs.left_offset/right_offset: NaN")
        if np.any(left == -np.inf):
            raise ValidationError(
                "reward_inputs.left_offset: -inf (no left edge is +inf, the left offset of an "
                "edge infinitely far to the left)"
            )
        if np.any(right == np.inf):
            raise ValidationError(
                "reward_inputs.right_offset: +inf (no right edge is -inf, the right offset of "
                "an edge infinitely far to the right)"
            )
        if np.any(right > left):
            raise ValidationError("reward_inputs.right_offset: must be <= left_offset")
        set_(self, "left_offset", left)
        set_(self, "right_offset", right)
        lim = _array("reward_inputs.speed_limit", self.speed_limit, (t1,), finite=False)
        if np.any(np.isnan(lim)) or np.any(lim <= 0.0):
            raise ValidationError("reward_inputs.speed_limit: must be > 0 or inf, no NaN")
        set_(self, "speed_limit", lim)
        s = np.concatenate([[0.0], np.cumsum(seg_len)])
        local = ref - ref[0]
        # per segment, from its first vertex (rows: _SEG); edge changes only where finite
        edges_finite = bool(np.all(np.isfinite(left)) and np.all(np.isfinite(right)))
        segment = np.zeros((len(_SEG), p - 1))
        segment[_SEG.X : _SEG.Y + 1] = local[:-1].T
        segment[_SEG.VX : _SEG.VY + 1] = seg.T
        segment[_SEG.LEN] = seg_len
        np.multiply(seg_len, seg_len, out=segment[_SEG.LEN_SQ])
        segment[_SEG.S] = s[:-1]
        segment[_SEG.YAW] = self.ref_yaw[:-1]
        segment[_SEG.DYAW] = wrap_angle(self.ref_yaw[1:] - self.ref_yaw[:-1])
        segment[_SEG.LEFT] = left[:-1]
        segment[_SEG.RIGHT] = right[:-1]
        if edges_finite:
            np.subtract(left[1:], left[:-1], out=segment[_SEG.DLEFT])
            np.subtract(right[1:], right[:-1], out=segment[_SEG.DRIGHT])
        # turn at each interior vertex, from the two segments' directions (not ref_yaw)
        cos_turn = np.einsum("ij,ij->i", seg[:-1], seg[1:]) / (seg_len[:-1] * seg_len[1:])
        sharp = np.zeros(p, dtype=bool)
        sharp[1:-1] = cos_turn < math.cos(_SHARP_TURN)
        derived = (
            ("ref_s", s),
            ("seg_vec", seg),
            ("seg_len", seg_len),
            ("ref_local", local),
            ("ref_sq", np.sum(local * local, axis=1)),
            ("ref_m2t", np.ascontiguousarray(-2.0 * local.T)),
            ("segment_table", segment),
            ("sharp_vertex", sharp),
        )
        for name, arr in derived:
            arr.setflags(write=False)
            set_(self, name, arr)
        set_(self, "edges_finite", edges_finite)
        set_(self, "any_sharp", bool(sharp.any()))

    @property
    def horizon(self) -> int:
        """Number of steps T."""
        return int(self.agent_boxes.shape[0] - 1)

    @property
    def vulnerable(self) -> BoolArray:
        """``(M,)`` which agents are vulnerable (all False when none was given)."""
        assert self.agent_vulnerable is not None  # set in __post_init__
        return self.agent_vulnerable

    @property
    def n_agents(self) -> int:
        """Number of agents M."""
        return int(self.agent_boxes.shape[1])


def _checked_boxes(boxes: FloatArray, valid: BoolArray) -> FloatArray:
    """``boxes (T+1, M, 5)`` checked where ``valid``: finite, length and width > 0. Invalid steps
    are never read (their pairs are skipped, their covariance zeroed); the ones that are not
    finite and sized are replaced by :data:`_PLACEHOLDER_BOX` so that no NaN or inf gets into
    the vectorised geometry at all. Returns ``boxes`` itself when nothing is replaced."""
    size = boxes[..., BoxIdx.LENGTH : BoxIdx.WIDTH + 1]
    if boxes.size == 0 or (np.isfinite(boxes).all() and size.min() > 0.0):
        return boxes  # the common case, in two reductions
    finite = np.isfinite(boxes)
    good = np.all(finite, axis=-1) & np.all(size > 0.0, axis=-1)  # (T+1, M); NaN size: False
    bad_valid = ~good & valid
    if bad_valid.any():
        t, m = (int(i) for i in np.argwhere(bad_valid)[0])
        if not finite[t, m].all():
            c = int(np.flatnonzero(~finite[t, m])[0])
            raise ValidationError(
                f"reward_inputs.agent_boxes: non-finite value at index {(t, m, c)} "
                "(a valid agent step)"
            )
        raise ValidationError(
            f"reward_inputs.agent_boxes: length and width must be > 0 (a valid agent step), "
            f"got {boxes[t, m, BoxIdx.LENGTH]}, {boxes[t, m, BoxIdx.WIDTH]} at index {(t, m)}"
        )
    out = np.where(good[..., None], boxes, _PLACEHOLDER_BOX)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, slots=True)
class DistributionStats:
    """The reward distribution over the candidates of one cycle (the "distribution check").

    Statistics are over the *admissible* candidates: feasible with a finite score.

    Attributes:
        best: [reward] highest admissible score, ``-inf`` when none is admissible.
        margin_top2: [reward] best minus second best, ``inf`` when fewer than two.
        spread: [reward] best minus worst admissible score (0 when fewer than two).
        entropy: [-] entropy of softmax(score / temperature) over the admissible candidates,
            divided by log(number admissible): 1 = all equal (flat), 0 = one dominates (or at
            most one admissible).
        share_infeasible: [-] share of all K candidates that are infeasible.
        share_colliding: [-] share of all K candidates that collide.
    """

    best: float
    margin_top2: float
    spread: float
    entropy: float
    share_infeasible: float
    share_colliding: float

    def __post_init__(self) -> None:
        # a NaN compares false everywhere and would read as "confident" in the switch
        best = float(self.best)
        if math.isnan(best) or best == math.inf:
            raise ValueError(f"DistributionStats.best: must be finite or -inf, got {best}")
        for name in ("margin_top2", "spread"):
            v = float(getattr(self, name))
            if not v >= 0.0:  # NaN too; inf allowed
                raise ValueError(f"DistributionStats.{name}: must be >= 0 (or inf), got {v}")
        for name in ("entropy", "share_infeasible", "share_colliding"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:  # NaN too
                raise ValueError(f"DistributionStats.{name}: must be in [0, 1], got {v}")


# --------------------------------------------------------------------------------------------
# geometry helpers


@dataclass(frozen=True, slots=True)
class _Frenet:
    """Projection of ego positions onto the reference, ``(K, T+1)`` each."""

    s: FloatArray  # [m] arc length
    lat: FloatArray  # [m] signed lateral offset, left positive
    ref_yaw: FloatArray  # [rad] reference heading at the projection
    left: FloatArray  # [m] left edge offset at the projection
    right: FloatArray  # [m] right edge offset at the projection


class _SEG(IntEnum):
    """Rows of ``RewardInputs.segment_table`` (per segment, from its first vertex)."""

    X = 0  # [m] first vertex, relative to the reference's first point
    Y = 1
    VX = 2  # [m] segment vector
    VY = 3
    LEN = 4  # [m]
    LEN_SQ = 5  # [m^2]
    S = 6  # [m] arc length at the first vertex
    YAW = 7  # [rad] reference heading at the first vertex
    DYAW = 8  # [rad] wrapped heading change along the segment
    LEFT = 9  # [m] left edge offset at the first vertex
    DLEFT = 10  # [m] its change along the segment (finite edges only)
    RIGHT = 11
    DRIGHT = 12


def _project(xy: FloatArray, inputs: RewardInputs) -> _Frenet:
    """Project ``xy (..., 2)`` onto the reference polyline.

    The segment is one of the two at the nearest vertex: the one after it if the point lies
    ahead of that vertex, else the one before it. Where the reference turns by more than
    :data:`_SHARP_TURN` at that vertex (a coarse or kinked reference) both are compared and
    the closer projection is taken (ties keep the first choice); at gentler vertices the first
    choice is kept as it is (its distance then exceeds the closer one's by at most
    ``d (1 - cos _SHARP_TURN)``, 6 % of the distance ``d``, and only in a thin wedge on the
    inside of a bend), so that finely resampled lanes give exactly what they always gave.
    Beyond the first and last point the end segments are extended, so progress keeps counting
    past the reference's end.
    """
    shape = xy.shape[:-1]
    q = xy.reshape(-1, 2) - inputs.ref_xy[0]  # local origin: large map coordinates lose no bits
    qx, qy = q[:, 0], q[:, 1]
    # nearest vertex: argmin over |r|^2 - 2 q.r (|q|^2 is the same for every vertex)
    d2 = q @ inputs.ref_m2t
    d2 += inputs.ref_sq
    v = np.argmin(d2, axis=1)
    last = inputs.seg_len.shape[0] - 1
    rel_v = q - inputs.ref_local[v]
    seg_a = inputs.seg_vec[np.minimum(v, last)]  # the segment after the vertex
    fwd = rel_v[:, 0] * seg_a[:, 0] + rel_v[:, 1] * seg_a[:, 1] >= 0.0
    fwd &= v <= last
    idx = np.where(fwd, v, np.maximum(v - 1, 0))
    if inputs.any_sharp:
        _closer_at_sharp(q, v, idx, inputs)
    seg = np.take(inputs.segment_table, idx, axis=1)  # (n_SEG, N)
    rel_x = qx - seg[_SEG.X]
    rel_y = qy - seg[_SEG.Y]
    sx, sy, len_i = seg[_SEG.VX], seg[_SEG.VY], seg[_SEG.LEN]
    u_i = (rel_x * sx + rel_y * sy) / seg[_SEG.LEN_SQ]
    w = np.minimum(np.maximum(u_i, 0.0), 1.0)
    extrapolate = ((idx == 0) & (u_i < 0.0)) | ((idx == last) & (u_i > 1.0))
    u_i = np.where(extrapolate, u_i, w)
    lat = (sx * rel_y - sy * rel_x) / len_i
    s = seg[_SEG.S] + u_i * len_i
    ref_yaw = seg[_SEG.YAW] + w * seg[_SEG.DYAW]

    if inputs.edges_finite:
        left = seg[_SEG.LEFT] + w * seg[_SEG.DLEFT]
        right = seg[_SEG.RIGHT] + w * seg[_SEG.DRIGHT]
    else:
        left, right = (
            _interp_edge(inputs.left_offset, idx, w),
            _interp_edge(inputs.right_offset, idx, w),
        )
    return _Frenet(
        s=s.reshape(shape),
        lat=lat.reshape(shape),
        ref_yaw=ref_yaw.reshape(shape),
        left=left.reshape(shape),
        right=right.reshape(shape),
    )


def _closer_at_sharp(q: FloatArray, v: IntArray, idx: IntArray, inputs: RewardInputs) -> None:
    """For the points ``q (N, 2)`` (relative to the reference's first point) whose nearest
    vertex ``v (N,)`` is sharp, set ``idx (N,)`` in place to the closer of the two segments
    at ``v``, measured to each segment's projected point as :func:`_project` takes it (clamped
    to the segment, extended beyond the reference's ends)."""
    pts = np.flatnonzero(inputs.sharp_vertex[v])
    if pts.size == 0:
        return
    qp, vp, first = q[pts], v[pts], idx[pts]
    other = np.where(first == vp, vp - 1, vp)  # a sharp vertex has a segment on either side
    d_first = _segment_dist_sq(qp, first, inputs)
    d_other = _segment_dist_sq(qp, other, inputs)
    idx[pts] = np.where(d_other < d_first, other, first)


def _segment_dist_sq(q: FloatArray, i: IntArray, inputs: RewardInputs) -> FloatArray:
    """``(N,)`` [m^2] squared distance of ``q (N, 2)`` to its projection on segments ``i``."""
    rel = q - inputs.ref_local[i]
    sv = inputs.seg_vec[i]
    u = (rel[:, 0] * sv[:, 0] + rel[:, 1] * sv[:, 1]) / (inputs.seg_len[i] ** 2)
    last = inputs.seg_len.shape[0] - 1
    extrapolate = ((i == 0) & (u < 0.0)) | ((i == last) & (u > 1.0))
    u = np.where(extrapolate, u, np.clip(u, 0.0, 1.0))
    gap = rel - u[:, None] * sv
    return np.asarray(np.sum(gap * gap, axis=1))


def _interp_edge(a: FloatArray, idx: IntArray, w: FloatArray) -> FloatArray:
    """Edge offsets ``a (P,)`` interpolated on segments ``idx`` at fractions ``w`` [m]; an
    infinite offset (no edge) is taken from the nearer point, never inf - inf = nan."""
    a0, a1 = a[idx], a[idx + 1]
    both = np.isfinite(a0) & np.isfinite(a1)
    nearer = np.where(w < 0.5, a0, a1)
    step = np.where(both, a1, 0.0) - np.where(both, a0, 0.0)
    return np.asarray(np.where(both, a0 + w * step, nearer))


def _ego_boxes(states: FloatArray, inputs: RewardInputs) -> FloatArray:
    """``(K, T, 5)`` ego boxes at steps 1..T."""
    return state_boxes(states[:, 1:], inputs.ego_length, inputs.ego_width)


def _check_states(states: FloatArray, inputs: RewardInputs) -> FloatArray:
    s = np.asarray(states, dtype=np.float64)
    if s.ndim != 3 or s.shape[2] != 4:
        raise ValidationError(f"states: expected shape (K, T+1, 4), got {s.shape}")
    if s.shape[0] < 1:
        raise ValidationError(f"states: needs K >= 1 candidates, got shape {s.shape}")
    if s.shape[1] != inputs.horizon + 1:
        raise ValidationError(
            f"states: {s.shape[1]} steps, but reward inputs have T+1 = {inputs.horizon + 1}"
        )
    if not np.all(np.isfinite(s)):
        raise ValidationError("states: non-finite value")
    return s


def _agent_terms(d_t: FloatArray, config: RewardConfig) -> tuple[FloatArray, FloatArray]:
    """Collision and agent-clearance terms ``(K, ...)`` from the effective distance to the
    nearest agent per step ``d_t (K, T, ...)`` [m] (vulnerable agents' extra margin already
    subtracted, +inf where no agent is near)."""
    d_coll = np.min(d_t, axis=1)  # (K, ...) closest approach over the horizon
    # exp(-inf) = 0 without agents; the clip only guards against overflow for deep overlaps
    coll = np.exp(np.minimum(-d_coll / config.sigma_coll, 50.0))
    clear = np.mean(np.maximum(config.margin_agent - d_t, 0.0), axis=1)
    return coll, clear


def _vulnerable_offset(inputs: RewardInputs, config: RewardConfig) -> FloatArray:
    """``(M,)`` [m] subtracted from the distance to each agent (the vulnerable margin)."""
    return np.asarray(config.margin_vulnerable * inputs.vulnerable, dtype=np.float64)


def _reach_sq(r_pair: FloatArray, agent_valid: BoolArray, cutoff: FloatArray) -> FloatArray:
    """``(T, M)`` [m^2] squared centre distance below which a pair's bounding circles, of
    summed radii ``r_pair (T, M)``, come closer than ``cutoff`` (broadcast against it); -1 for
    invalid agents (no pair)."""
    return np.where(agent_valid, (r_pair + cutoff) ** 2, -1.0)


def _pair_radius(ego_boxes: FloatArray, agent_boxes: FloatArray) -> FloatArray:
    """``(T, M)`` [m] ego plus agent bounding-circle radius (one ego size for all steps)."""
    r_ego = 0.5 * float(np.hypot(ego_boxes[0, 0, BoxIdx.LENGTH], ego_boxes[0, 0, BoxIdx.WIDTH]))
    r_ag = 0.5 * np.hypot(agent_boxes[..., BoxIdx.LENGTH], agent_boxes[..., BoxIdx.WIDTH])
    return np.asarray(r_ego + r_ag)


def _near_columns(
    ex: FloatArray, ey: FloatArray, ax: FloatArray, ay: FloatArray, reach_sq: FloatArray
) -> IntArray:
    """Broad phase: the flat ``(t, m)`` indices, ascending, whose agent centre ``ax, ay (T, M)``
    comes within ``sqrt(reach_sq)`` of the bounding box of the K ego centres ``ex, ey (K, T)``.

    The gap to the bounding box is never larger than the gap to any one centre, also after
    rounding (rounding is monotone and the box corners are ego coordinates), so every pair
    that passes the exact test of :func:`_near_pairs` with the same ``reach_sq`` is kept.
    """
    gx = np.maximum(ex.min(axis=0)[:, None] - ax, ax - ex.max(axis=0)[:, None])
    gy = np.maximum(ey.min(axis=0)[:, None] - ay, ay - ey.max(axis=0)[:, None])
    np.maximum(gx, 0.0, out=gx)
    np.maximum(gy, 0.0, out=gy)
    gx *= gx
    gy *= gy
    gx += gy
    return np.flatnonzero(gx < reach_sq)


def _near_pairs(
    ex: FloatArray,
    ey: FloatArray,
    step: IntArray,
    x: FloatArray,
    y: FloatArray,
    reach_sq: FloatArray,
) -> tuple[IntArray, IntArray]:
    """The exact bounding-circle test: ``(k, c)`` indices, ordered by k then c, of the pairs of
    ego centres ``ex, ey (K, T)`` and agent centres ``x, y (C,)`` at steps ``step (C,)`` that
    are closer than ``sqrt(reach_sq) (C,)``."""
    dx = x - ex[:, step]  # (K, C)
    dy = y - ey[:, step]
    dx *= dx
    dy *= dy
    dx += dy
    ki, ci = np.nonzero(dx < reach_sq)
    return ki, ci


def _groups(key: IntArray) -> IntArray:
    """Start of each run of equal values in the sorted ``key (N,)``, N >= 1."""
    new = np.empty(key.shape[0], dtype=bool)
    new[0] = True
    np.not_equal(key[1:], key[:-1], out=new[1:])
    return np.flatnonzero(new)


def _nearest_agent_boxes(
    ego_boxes: FloatArray,
    agent_boxes: FloatArray,
    agent_valid: BoolArray,
    cutoff: float,
    offset: FloatArray,
) -> tuple[FloatArray, IntArray]:
    """Distance [m] to the nearest agent per candidate and step, ``(K, T)``, and which agent it
    is (the lowest index among equals; 0 where none is near), ``(K, T)``.

    The distance of a pair is its signed box distance minus the agent's ``offset`` (the
    vulnerable margin): exact (:func:`solvers.collision.box_signed_distance`, negative =
    penetration) for every valid pair whose bounding circles come closer than ``cutoff``,
    ``+inf`` for the others and for invalid agents. Beyond the cutoff the clearance terms are
    zero anyway and the collision term is below ``exp(-(cutoff - offset) / sigma_coll)``, at
    most :data:`CUTOFF_NEGLECTED_COLLISION` (see ``RewardConfig.distance_cutoff``), so only the
    few near pairs pay for the exact box distance. A broad phase against the bounding box of
    all K ego centres per step (:func:`_near_columns`) first drops the agents that are far
    from every candidate, without changing which pairs are computed. The minimum is taken over
    the pairs of each (k, t) directly, never over a dense ``(K, T, M)`` array.

    All ego boxes must have the same length and width (one ego).

    Args:
        ego_boxes: ``(K, T, 5)`` ego boxes.
        agent_boxes: ``(T, M, 5)`` agent boxes at the same steps.
        agent_valid: ``(T, M)`` which agent boxes exist.
        cutoff: [m] bounding-circle gap below which the exact distance is computed.
        offset: ``(M,)`` [m] subtracted from each agent's distances (the vulnerable margin).
    """
    k, t = ego_boxes.shape[:2]
    m = agent_boxes.shape[1]
    d_t = np.full(k * t, np.inf)
    m_t = np.zeros(k * t, dtype=np.int64)
    if m == 0:
        return d_t.reshape(k, t), m_t.reshape(k, t)
    ex, ey = ego_boxes[..., BoxIdx.X], ego_boxes[..., BoxIdx.Y]
    reach_sq = _reach_sq(_pair_radius(ego_boxes, agent_boxes), agent_valid, np.asarray(cutoff))
    cols = _near_columns(ex, ey, agent_boxes[..., BoxIdx.X], agent_boxes[..., BoxIdx.Y], reach_sq)
    near = agent_boxes.reshape(t * m, 5)[cols]
    tc = cols // m
    ki, ci = _near_pairs(ex, ey, tc, near[:, BoxIdx.X], near[:, BoxIdx.Y], reach_sq.ravel()[cols])
    if ki.size:
        ti, mi = tc[ci], cols[ci] % m
        e, a = ego_boxes[ki, ti], near[ci]  # (N, 5) each
        dist = box_signed_distance(
            (e[:, 0], e[:, 1], e[:, 2], e[:, 3], e[:, 4]),
            (a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4]),
        )
        dist -= offset[mi]
        # pairs come ordered by (k, t, m): each (k, t) is one run, its agents ascending
        key = ki * t + ti
        starts = _groups(key)
        best = np.minimum.reduceat(dist, starts)
        at_best = dist == np.repeat(best, np.diff(starts, append=dist.shape[0]))
        d_t[key[starts]] = best
        m_t[key[starts]] = np.minimum.reduceat(np.where(at_best, mi, m), starts)
    return d_t.reshape(k, t), m_t.reshape(k, t)


def _sampled_nearest(
    ego_boxes: FloatArray,
    agent_boxes: FloatArray,
    agent_valid: BoolArray,
    root: tuple[FloatArray, FloatArray, FloatArray],
    eps: FloatArray,
    cutoff: float,
    offset: FloatArray,
) -> FloatArray:
    """``(K, T, S)`` distance [m] to the nearest agent per step and sample, as
    :func:`_nearest_agent_boxes` gives it for the agents shifted per sample.

    Sample s moves the centre of agent m at step t by ``root[t, m] @ eps[s, m]``. The broad
    phase runs on the unshifted centres with the reach widened by a bound on every sample's
    shift (|root|_F max_s |eps[s, m]|, plus a margin far above rounding): first against the
    candidates' bounding box per step, then per (candidate, step, agent). Only the U pairs left
    are shifted, each in all S samples at once (their rotation and extents are computed once),
    and a sample counts where it passes the exact bounding-circle test of
    :func:`_nearest_agent_boxes`, so the result is the one of shifting every agent everywhere.

    Args:
        ego_boxes: ``(K, T, 5)``; agent_boxes: ``(T, M, 5)``; agent_valid: ``(T, M)``.
        root: ``(xx, xy, yy)`` entries ``(T, M)`` [m] of the symmetric square roots of the
            position covariances.
        eps: ``(S, M, 2)`` standard-normal draws.
        cutoff, offset: as in :func:`_nearest_agent_boxes`.
    """
    k, t = ego_boxes.shape[:2]
    n_s, m = eps.shape[:2]
    d_t = np.full((k * t, n_s), np.inf)
    ex, ey = ego_boxes[..., BoxIdx.X], ego_boxes[..., BoxIdx.Y]
    r_xx, r_xy, r_yy = root
    r_norm = np.sqrt(r_xx * r_xx + 2.0 * (r_xy * r_xy) + r_yy * r_yy)  # Frobenius >= spectral
    shift_max = r_norm * np.max(np.sqrt(np.sum(eps * eps, axis=-1)), axis=0)  # (T, M) [m]
    r_pair = _pair_radius(ego_boxes, agent_boxes)
    reach_sq = _reach_sq(r_pair, agent_valid, np.asarray(cutoff)).ravel()
    wide_sq = _reach_sq(r_pair, agent_valid, cutoff + shift_max * (1.0 + 1e-6) + 1e-6)
    cols = _near_columns(ex, ey, agent_boxes[..., BoxIdx.X], agent_boxes[..., BoxIdx.Y], wide_sq)
    near = agent_boxes.reshape(t * m, 5)[cols]  # (C, 5)
    tc = cols // m
    ku, cu = _near_pairs(
        ex, ey, tc, near[:, BoxIdx.X], near[:, BoxIdx.Y], wide_sq.ravel()[cols]
    )  # U pairs, ordered by (k, t, m)
    if ku.size:
        flat = cols[cu]
        tu, mu = tc[cu], flat % m
        a = near[cu][..., None]  # (U, 5, 1)
        e0, e1 = eps[:, mu, 0].T, eps[:, mu, 1].T  # (U, S)
        rxx, rxy, ryy = (r.ravel()[flat, None] for r in root)  # (U, 1)
        # the shifted centres (U, S): centre + root @ eps
        x = a[:, BoxIdx.X] + (rxx * e0 + rxy * e1)
        y = a[:, BoxIdx.Y] + (rxy * e0 + ryy * e1)
        e = ego_boxes[ku, tu][..., None]  # (U, 5, 1)
        ex_u, ey_u = e[:, BoxIdx.X], e[:, BoxIdx.Y]
        dx = x - ex_u
        dy = y - ey_u
        far = dx * dx + dy * dy >= reach_sq[flat, None]  # the exact test, failed
        dist = box_signed_distance(
            (ex_u, ey_u, e[:, BoxIdx.YAW], e[:, BoxIdx.LENGTH], e[:, BoxIdx.WIDTH]),
            (x, y, a[:, BoxIdx.YAW], a[:, BoxIdx.LENGTH], a[:, BoxIdx.WIDTH]),
        )
        dist -= offset[mu, None]
        dist[far] = np.inf
        key = ku * t + tu
        starts = _groups(key)
        d_t[key[starts]] = np.minimum.reduceat(dist, starts, axis=0)
    return d_t.reshape(k, t, n_s)


# the last nominal query: (inputs, (cutoff, margin_vulnerable), ego poses, (d_t, m_t))
_last_nearest: (
    tuple[RewardInputs, tuple[float, float], FloatArray, tuple[FloatArray, IntArray]] | None
) = None


def _nearest_agent(
    states: FloatArray, inputs: RewardInputs, config: RewardConfig
) -> tuple[FloatArray, IntArray]:
    """Effective distance ``d_t (K, T)`` [m] to the nearest predicted agent at steps 1..T and
    which agent it is, ``m_t (K, T)`` (0 where none is near), both read-only.

    From :func:`_nearest_agent_boxes`. A planner cycle asks for them twice
    (:func:`reward_terms`, then the analytic :func:`reward_uncertainty`), so the last answer
    is kept. It is reused only for the very same ``inputs`` object (frozen, with
    read-only arrays of its own), the same cutoff and margin and ego poses equal to the last
    ones, so it is always what a fresh computation gives.
    """
    global _last_nearest
    pose = states[:, 1:, : StateIdx.YAW + 1]
    key = (config.distance_cutoff, config.margin_vulnerable)
    last = _last_nearest
    if (
        last is not None
        and last[0] is inputs
        and last[1] == key
        and last[2].shape == pose.shape
        and np.array_equal(last[2], pose)
    ):
        return last[3]
    d_t, m_t = _nearest_agent_boxes(
        _ego_boxes(states, inputs),
        inputs.agent_boxes[1:],
        inputs.agent_valid[1:],
        config.distance_cutoff,
        _vulnerable_offset(inputs, config),
    )
    d_t.setflags(write=False)
    m_t.setflags(write=False)
    _last_nearest = (inputs, key, pose.copy(), (d_t, m_t))
    return d_t, m_t


# --------------------------------------------------------------------------------------------
# terms and their combination


def reward_terms(states: FloatArray, inputs: RewardInputs, config: RewardConfig) -> FloatArray:
    """Raw cost terms of each candidate, all >= 0 (units in :class:`RewardTerm`).

    Args:
        states: ``(K, T+1, 4)`` candidate states x [m], y [m], yaw [rad], v [m/s]; row 0 is now.
        inputs: agents, reference and limits of this cycle (same T and dt as ``states``).
        config: margins and comfort limits (the weights are applied in :func:`combine`).

    Returns:
        ``(K, len(RewardTerm))`` raw terms, columns indexed by :class:`RewardTerm`.
    """
    states = _check_states(states, inputs)
    k, t1 = states.shape[:2]
    t = t1 - 1
    dt = inputs.dt

    def mean(x: FloatArray) -> FloatArray:
        """np.mean(x, axis=1): the same sum and division, without np.mean's overhead."""
        return np.asarray(np.add.reduce(x, axis=1) / t)

    out = np.empty((k, len(RewardTerm)))
    yaw = states[..., StateIdx.YAW]
    v = states[..., StateIdx.V]
    fr = _project(states[..., : StateIdx.Y + 1], inputs)

    # safety
    d_t, _ = _nearest_agent(states, inputs, config)
    out[:, RewardTerm.COLLISION], out[:, RewardTerm.AGENT_CLEARANCE] = _agent_terms(d_t, config)

    head_err = yaw[:, 1:] - fr.ref_yaw[:, 1:]
    cos_err = np.cos(head_err)
    half_lat = 0.5 * (
        inputs.ego_length * np.abs(np.sin(head_err)) + inputs.ego_width * np.abs(cos_err)
    )
    lat = fr.lat[:, 1:]
    clear_left = fr.left[:, 1:] - (lat + half_lat)
    clear_right = (lat - half_lat) - fr.right[:, 1:]
    edge = np.maximum(config.margin_edge - clear_left, 0.0)
    edge += np.maximum(config.margin_edge - clear_right, 0.0)
    out[:, RewardTerm.EDGE_CLEARANCE] = mean(edge)
    out[:, RewardTerm.HEADING] = np.add.reduce(1.0 - cos_err, axis=1)
    v1 = v[:, 1:]
    out[:, RewardTerm.OVERSPEED] = mean(np.maximum(v1 - inputs.speed_limit[1:], 0.0))

    # comfort
    accel = (v1 - v[:, :-1]) / dt  # (K, T) over each step
    lon_lim = np.where(accel >= 0.0, config.lon_accel_limit, config.lon_decel_limit)
    out[:, RewardTerm.LON_ACCEL] = mean(np.square(accel / lon_lim))
    if t >= 2:
        d_lat = fr.lat[:, 1:] - fr.lat[:, :-1]
        lat_acc = (d_lat[:, 1:] - d_lat[:, :-1]) / (dt * dt)  # (K, T-1) across the route
        lat_acc /= config.lat_accel_limit
        out[:, RewardTerm.LAT_ACCEL] = np.add.reduce(np.square(lat_acc), axis=1) / (t - 1)
    else:
        out[:, RewardTerm.LAT_ACCEL] = 0.0
    # v^2 kappa = v * yaw rate (kappa = dyaw/ds, ds = v dt), well defined also near standstill
    abs_v = np.abs(v)
    abs_v1 = abs_v[:, 1:]
    v_mid = 0.5 * (abs_v1 + abs_v[:, :-1])
    cent = v_mid * wrap_angle(yaw[:, 1:] - yaw[:, :-1]) / dt
    out[:, RewardTerm.CENTRIFUGAL] = mean(np.square(cent / config.cent_accel_limit))

    # efficiency
    out[:, RewardTerm.SPEED_ERROR] = mean(np.abs(v1 - inputs.v_target))
    wanted = inputs.v_target * t * dt
    if wanted > 0.0:
        progress = fr.s[:, -1] - fr.s[:, 0]
        out[:, RewardTerm.PROGRESS] = np.maximum(1.0 - progress / wanted, 0.0)
    else:
        out[:, RewardTerm.PROGRESS] = 0.0

    # economy
    out[:, RewardTerm.ENERGY_SPEED] = mean(abs_v1)
    out[:, RewardTerm.ENERGY_ACCEL] = mean(np.abs(accel))
    return out


@functools.lru_cache(maxsize=16)
def _weights(config: RewardConfig) -> tuple[FloatArray, FloatArray]:
    """Per-term weight ``W * alpha`` and offset ``c * alpha``; read-only, cached per (frozen,
    hashable) config."""
    w, c = _term_weights(config)
    alpha = _term_alpha(config)
    scale, offset = w * alpha, c * alpha
    scale.setflags(write=False)
    offset.setflags(write=False)
    return scale, offset


@functools.lru_cache(maxsize=16)
def _term_weights(config: RewardConfig) -> tuple[FloatArray, FloatArray]:
    """Per-term weight ``W`` and offset ``c``, alpha not applied (the only place weights
    live); read-only, cached per config."""
    w = {
        RewardTerm.COLLISION: config.w_coll,
        RewardTerm.AGENT_CLEARANCE: config.w_dist,
        RewardTerm.EDGE_CLEARANCE: config.w_dist,
        RewardTerm.HEADING: config.w_dev,
        RewardTerm.OVERSPEED: config.w_overspeed,
        RewardTerm.LAT_ACCEL: config.w_lat,
        RewardTerm.LON_ACCEL: config.w_lon,
        RewardTerm.CENTRIFUGAL: config.w_cent,
        RewardTerm.SPEED_ERROR: config.w_speed_error,
        RewardTerm.PROGRESS: config.w_time,
        RewardTerm.ENERGY_SPEED: config.k_v,
        RewardTerm.ENERGY_ACCEL: config.k_a,
    }
    c = {RewardTerm.ENERGY_SPEED: config.c_v, RewardTerm.ENERGY_ACCEL: config.c_a}
    scale = np.array([float(w[term]) for term in RewardTerm])
    offset = np.array([float(c.get(term, 0.0)) for term in RewardTerm])
    scale.setflags(write=False)
    offset.setflags(write=False)
    return scale, offset


def _check_terms(terms: ArrayLike, caller: str) -> FloatArray:
    """``terms`` as float64 with ``len(RewardTerm)`` columns on the last axis, each a cost
    >= 0 (``+inf`` allowed: an infinite cost); NaN or a negative value (``-inf`` too) is a
    ValueError naming the first such term and its index."""
    t = np.asarray(terms, dtype=np.float64)
    if t.ndim == 0 or t.shape[-1] != len(RewardTerm):
        raise ValueError(
            f"{caller}: terms must be (..., {len(RewardTerm)}), one column per RewardTerm, "
            f"got shape {t.shape}"
        )
    if not (t >= 0.0).all():  # False for NaN too
        at = tuple(int(i) for i in np.argwhere(~(t >= 0.0))[0])
        value = float(t[at])
        what = "NaN" if math.isnan(value) else f"negative ({value})"
        name = RewardTerm(at[-1]).name
        lead = at[:-1]
        where = "" if not lead else f" of candidate {lead[0] if len(lead) == 1 else lead}"
        raise ValueError(
            f"{caller}: raw term {name}{where} is {what} (terms[{', '.join(map(str, at))}]); "
            "raw terms are costs, >= 0 (+inf allowed)"
        )
    return t


def _weighted(t: FloatArray, scale: FloatArray, offset: FloatArray) -> FloatArray:
    """``t * scale + offset`` for checked terms ``t`` (weights finite and >= 0), a ``+inf``
    term's cost ``+inf`` whatever its weight (``0 * inf`` would be NaN)."""
    if np.isfinite(t).all():
        return t * scale + offset
    with np.errstate(invalid="ignore"):
        out = t * scale + offset
    out[np.isposinf(t)] = np.inf
    return out


def weighted_costs(terms: FloatArray, config: RewardConfig) -> FloatArray:
    """Each raw term times its weight and alpha, plus its alpha-weighted constant.

    Args:
        terms: ``(..., len(RewardTerm))`` raw terms from :func:`reward_terms`.
        config: the weights.

    Returns:
        ``(..., len(RewardTerm))`` weighted costs [reward units], >= 0; their sum is ``-combine``.
        The terms are checked as in :func:`combine` (NaN or negative: ValueError; ``+inf``
        gives an infinite cost whatever the weight).
    """
    return _weighted_costs(terms, config, "weighted_costs")


def _weighted_costs(terms: ArrayLike, config: RewardConfig, caller: str) -> FloatArray:
    """:func:`weighted_costs`, naming ``caller`` in the shape error."""
    scale, offset = _weights(config)
    return _weighted(_check_terms(terms, caller), scale, offset)


def combine(terms: FloatArray, config: RewardConfig) -> FloatArray:
    """The reward: minus the weighted sum of the raw terms (higher is better).

    Args:
        terms: ``(K, len(RewardTerm))`` (or any leading shape) raw terms, costs >= 0 as
            :func:`reward_terms` returns them; ``+inf`` is an infinite cost (F = ``-inf``, a
            rejected candidate, whatever the term's weight).
        config: the weights.

    Returns:
        ``(K,)`` reward [reward units], <= 0 (``-inf`` where a term is ``+inf``).

    Raises:
        ValueError: for a wrong shape, or a NaN or negative term (naming it and its index).
    """
    return -np.sum(_weighted_costs(terms, config, "combine"), axis=-1)


def component_costs(terms: FloatArray, config: RewardConfig) -> FloatArray:
    """The paper's C_safety, C_comfort, C_efficiency, C_economic (W applied, alpha not).

    Each is the sum of its raw terms times ``W`` plus the economy's ``c``, whatever its alpha
    (also 0); ``combine`` is ``-sum(alpha * component_costs)``.

    Args:
        terms: ``(K, len(RewardTerm))`` raw terms.
        config: the weights.

    Returns:
        ``(K, 4)`` component costs, columns indexed by :class:`RewardComponent`.

    Raises:
        ValueError: as :func:`combine` (wrong shape, NaN or negative term).
    """
    w, c = _term_weights(config)
    # W and c alone: never alpha applied and divided back out, so a zero alpha keeps its cost
    per_term = _weighted(_check_terms(terms, "component_costs"), w, c)
    # the terms of a component are adjacent columns (checked at import), summed in order
    return np.add.reduceat(per_term, _COMPONENT_START, axis=-1)


def _term_alpha(config: RewardConfig) -> FloatArray:
    """``(n_terms,)`` alpha of each term's component."""
    alpha = (
        config.alpha_safety,
        config.alpha_comfort,
        config.alpha_efficiency,
        config.alpha_economic,
    )
    return np.array([float(alpha[TERM_COMPONENT[term]]) for term in RewardTerm])


def score(
    states: FloatArray, inputs: RewardInputs, config: RewardConfig
) -> tuple[FloatArray, FloatArray]:
    """Raw terms and reward of each candidate.

    Args:
        states: ``(K, T+1, 4)`` candidate states.
        inputs: this cycle's reward inputs.
        config: reward configuration.

    Returns:
        ``(terms (K, len(RewardTerm)), reward (K,))``.
    """
    terms = reward_terms(states, inputs, config)
    return terms, combine(terms, config)


# --------------------------------------------------------------------------------------------
# top-K and the distribution check


def top_k(scores: FloatArray, k: int) -> IntArray:
    """Indices of the ``k`` highest scores, best first; ties keep the lower index first.

    Args:
        scores: ``(K,)`` rewards, finite or ``-inf`` (rejected candidates); NaN and ``+inf``
            are errors.
        k: how many, an int >= 0 (not a bool); clipped to K.

    Returns:
        ``(min(k, K),)`` int64 indices.
    """
    n = _int_arg(k, "top_k: k", "an int >= 0")
    s = _check_scores(scores, "top_k")
    if n < 0:
        raise ValueError(f"top_k: k must be an int >= 0, got {n}")
    return np.argsort(-s, kind="stable")[:n].astype(np.int64)


def _int_arg(value: Any, name: str, what: str) -> int:
    """``value`` as an int (numpy ints too); TypeError naming ``name`` for a bool or a
    non-integer."""
    if isinstance(value, bool | np.bool_):
        raise TypeError(f"{name} must be {what}, got the bool {value}")
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be {what}, got {value!r}") from None


def _check_scores(scores: ArrayLike, caller: str) -> FloatArray:
    """``scores`` as a float64 ``(K,)`` array, finite or ``-inf``."""
    s = np.asarray(scores, dtype=np.float64)
    if s.ndim != 1:
        raise ValueError(f"{caller}: scores must be (K,), got shape {s.shape}")
    if np.any(np.isnan(s)):
        raise ValueError(f"{caller}: NaN score")
    if np.any(s == np.inf):
        raise ValueError(f"{caller}: +inf score (scores must be finite, or -inf if rejected)")
    return s


def distribution_stats(
    scores: FloatArray, feasible: BoolArray, colliding: BoolArray, temperature: float
) -> DistributionStats:
    """The reward distribution check over the candidates.

    Args:
        scores: ``(K,)`` rewards, higher is better: finite, or ``-inf`` for rejected candidates
            (NaN and ``+inf`` are errors).
        feasible: ``(K,)`` which candidates are dynamically feasible.
        colliding: ``(K,)`` which candidates collide.
        temperature: [reward] softmax temperature, > 0: reward differences well below it count
            as "flat".

    Returns:
        The statistics (see :class:`DistributionStats`).
    """
    s = np.asarray(scores, dtype=np.float64)
    feas = np.asarray(feasible, dtype=bool)
    coll = np.asarray(colliding, dtype=bool)
    if s.ndim != 1 or s.shape[0] < 1:
        raise ValueError(f"distribution_stats: scores must be (K,) with K >= 1, got {s.shape}")
    if feas.shape != s.shape or coll.shape != s.shape:
        raise ValueError("distribution_stats: feasible and colliding must have the shape of scores")
    s = _check_scores(s, "distribution_stats")
    if not (math.isfinite(temperature) and temperature > 0.0):
        raise ValueError(f"distribution_stats: temperature must be > 0, got {temperature}")
    adm = np.sort(s[feas & np.isfinite(s)])[::-1]
    n = adm.shape[0]
    if n == 0:
        best, margin, spread, entropy = -math.inf, math.inf, 0.0, 0.0
    else:
        best = float(adm[0])
        margin = float(adm[0] - adm[1]) if n > 1 else math.inf
        spread = float(adm[0] - adm[-1])
        if n > 1:
            z = (adm - adm[0]) / temperature
            p = np.exp(z)
            p /= p.sum()
            h = -float(np.sum(p * np.log(np.where(p > 0.0, p, 1.0))))
            entropy = min(max(h / math.log(n), 0.0), 1.0)
        else:
            entropy = 0.0
    return DistributionStats(
        best=best,
        margin_top2=margin,
        spread=spread,
        entropy=entropy,
        share_infeasible=float(np.mean(~feas)),
        share_colliding=float(np.mean(coll)),
    )


# --------------------------------------------------------------------------------------------
# Laplace uncertainty


def laplace_scale(samples: ArrayLike, axis: int = -1) -> FloatArray:
    """Maximum-likelihood Laplace scale: mean absolute deviation from the median.

    Args:
        samples: reward samples, finite, at least one dimension, at least one sample along
            ``axis``.
        axis: the sample axis.

    Returns:
        ``b`` [units of the samples] with ``axis`` removed, >= 0.

    Raises:
        ValueError: for a scalar, an ``axis`` out of range, no samples, or a non-finite sample.
        TypeError: for an ``axis`` that is not an int (a bool neither).
    """
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 0:
        raise ValueError("laplace_scale: samples must have a sample axis, got a scalar")
    axis = _int_arg(axis, "laplace_scale: axis", "an int")
    if not -x.ndim <= axis < x.ndim:
        raise ValueError(
            f"laplace_scale: axis {axis} out of range for samples of shape {x.shape} "
            f"(ndim {x.ndim}: -{x.ndim} <= axis < {x.ndim})"
        )
    n = x.shape[axis]
    if n == 0:
        raise ValueError(f"laplace_scale: no samples along axis {axis} (shape {x.shape})")
    if not np.isfinite(x).all():
        raise ValueError("laplace_scale: non-finite sample")
    # the median from a sort: for a few samples much cheaper than np.median, same value
    xs = np.sort(x, axis=axis)
    med = np.take(xs, [n // 2], axis=axis)
    if n % 2 == 0:
        med = (np.take(xs, [n // 2 - 1], axis=axis) + med) / 2.0
    return np.asarray(np.mean(np.abs(x - med), axis=axis))


def laplace_nll(residual: ArrayLike, b: ArrayLike, eps: float = 1e-6) -> FloatArray:
    """Negative log-likelihood of a Laplace(0, b): ``log(2 b) + |residual| / b``, elementwise.

    The loss of a learned reward head that predicts a reward and its scale; ``b`` is floored at
    ``eps`` so a collapsing scale gives a large finite loss, not inf.

    Args:
        residual: reward minus predicted reward [reward], any shape.
        b: predicted scale [reward], broadcastable to ``residual``, >= 0 (NaN propagates).
        eps: [reward] floor on ``b``, finite and > 0.

    Returns:
        Elementwise NLL [nats], broadcast shape (average it for a loss).

    Raises:
        ValueError: for a negative ``b`` or ``eps`` not finite and > 0.
    """
    if not (math.isfinite(eps) and eps > 0.0):
        raise ValueError(f"laplace_nll: eps must be finite and > 0, got {eps}")
    b_arr = np.asarray(b, dtype=np.float64)
    if np.any(b_arr < 0.0):
        raise ValueError("laplace_nll: negative scale b (a Laplace scale is >= 0)")
    bb = np.maximum(b_arr, eps)
    return np.asarray(np.log(2.0 * bb) + np.abs(np.asarray(residual, dtype=np.float64)) / bb)


def _cov_entries(cov: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Entries ``a = cov_xx``, ``b`` (symmetrised ``cov_xy``), ``d = cov_yy`` and the
    determinant of ``(..., 2, 2)`` covariances, after checking they are positive
    semi-definite (zero matrices allowed)."""
    a, b, d = cov[..., 0, 0], 0.5 * (cov[..., 0, 1] + cov[..., 1, 0]), cov[..., 1, 1]
    det = a * d - b * b
    tol = 1e-12 * np.maximum(1.0, np.abs(a) + np.abs(d))
    bad = (a < -tol) | (d < -tol) | (det < -tol * np.maximum(1.0, a + d))
    if bad.any():
        raise ValidationError("cov: position covariances must be positive semi-definite")
    return a, b, d, det


def _cov_sqrt(
    a: FloatArray, b: FloatArray, d: FloatArray, det: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Entries ``(xx, xy = yx, yy)`` of the symmetric square roots of the PSD matrices
    ``[[a, b], [b, d]]`` with determinant ``det`` (see :func:`_cov_entries`).

    Closed form for 2 x 2: ``sqrt(A) = (A + s I) / t`` with ``s = sqrt(det A)``,
    ``t = sqrt(tr A + 2 s)``.
    """
    sq = np.sqrt(np.maximum(det, 0.0))
    tr = np.sqrt(np.maximum(a + d + 2.0 * sq, 0.0))
    inv = np.where(tr > 0.0, 1.0 / np.where(tr > 0.0, tr, 1.0), 0.0)
    return (a + sq) * inv, b * inv, (d + sq) * inv


def _cov_max_std(a: FloatArray, b: FloatArray, d: FloatArray) -> FloatArray:
    """Square root of the largest eigenvalue of the symmetric ``[[a, b], [b, d]]`` [m]."""
    lam = 0.5 * (a + d) + np.sqrt(0.25 * (a - d) ** 2 + b * b)
    return np.asarray(np.sqrt(np.maximum(lam, 0.0)))


def _check_cov(cov: FloatArray, inputs: RewardInputs) -> FloatArray:
    """``cov`` as float64 of the right shape, zero where the agent is invalid."""
    want = (inputs.horizon + 1, inputs.n_agents, 2, 2)
    c = np.asarray(cov, dtype=np.float64)
    if c.shape != want:
        raise ValidationError(f"cov: expected shape {want}, got {c.shape}")
    valid = inputs.agent_valid
    if valid.all():
        if not np.isfinite(c).all():
            raise ValidationError("cov: non-finite covariance of a valid agent")
        return c
    if not np.all(np.isfinite(c[valid])):
        raise ValidationError("cov: non-finite covariance of a valid agent")
    return np.where(valid[..., None, None], c, 0.0)


def reward_uncertainty(
    states: FloatArray,
    inputs: RewardInputs,
    cov: FloatArray,
    config: RewardConfig,
    rng: np.random.Generator,
) -> FloatArray:
    """Laplace scale b of each candidate's reward under the agents' prediction uncertainty.

    Only the agent-dependent safety terms (collision, agent clearance) depend on the agents'
    positions; the other terms are deterministic given the candidate.

    ``"sampled"`` (default): S joint samples of the agents' positions, the centre of agent m at
    step t shifted by ``cov[t, m]^(1/2) eps_m`` with one standard-normal ``eps_m`` per sample
    and agent, shared over the horizon (a prediction error persists along a predicted
    trajectory; independent per-step draws would make the closest approach spuriously small).
    The reward is re-evaluated per sample and b is the ML Laplace scale of the S rewards.

    ``"analytic"``: first order in the distances. A distance moves by at most
    ``sqrt(lambda_max(cov))`` per unit of eps, the reward's sensitivity to it is the derivative
    of the collision and clearance terms at the nominal distances; summing the absolute
    contributions (errors shared over the horizon) gives a bound on the reward's std sigma_r,
    reported as the Laplace-scale estimate of a Gaussian, ``b = sqrt(2 / pi) sigma_r``.

    Args:
        states: ``(K, T+1, 4)`` candidate states.
        inputs: this cycle's reward inputs.
        cov: ``(T+1, M, 2, 2)`` [m^2] position covariance of each predicted agent centre
            (ignored where the agent is invalid).
        config: reward configuration (method and S).
        rng: the cycle's generator (a ``np.random.Generator``, needed by ``"sampled"``; unused
            by ``"analytic"``); seed it per cycle for reproducible plans.

    Returns:
        ``(K,)`` b [reward units], >= 0; exactly 0 without agents or with zero covariance.
    """
    if config.uncertainty_method == "sampled" and not isinstance(rng, np.random.Generator):
        raise TypeError(
            "reward_uncertainty: the sampled method needs rng, a np.random.Generator "
            f"(np.random.default_rng(seed)), got {type(rng).__name__}"
        )
    states = _check_states(states, inputs)
    c = _check_cov(cov, inputs)
    a, b, d, det = _cov_entries(c)  # (T+1, M) each; also the PSD check for both methods
    k = states.shape[0]
    m = inputs.n_agents
    if m == 0:
        return np.zeros(k)
    scale, _ = _weights(config)
    w_coll, w_clear = scale[RewardTerm.COLLISION], scale[RewardTerm.AGENT_CLEARANCE]
    if config.uncertainty_method == "analytic":
        sig = _cov_max_std(a[1:], b[1:], d[1:])  # (T, M)
        return _uncertainty_analytic(states, inputs, sig, config, w_coll, w_clear)
    ego = _ego_boxes(states, inputs)
    root = _cov_sqrt(a[1:], b[1:], d[1:], det[1:])  # (T, M) each

    eps = rng.standard_normal((config.uncertainty_samples, m, 2))
    d_t = _sampled_nearest(
        ego,
        inputs.agent_boxes[1:],
        inputs.agent_valid[1:],
        root,
        eps,
        config.distance_cutoff,
        _vulnerable_offset(inputs, config),
    )  # (K, T, S)
    coll, clear = _agent_terms(d_t, config)  # (K, S) each
    # The other terms are the same in every sample and cancel in the deviation from the median.
    samples = -(w_coll * coll + w_clear * clear)
    return laplace_scale(samples, axis=-1)


def _uncertainty_analytic(
    states: FloatArray,
    inputs: RewardInputs,
    sig: FloatArray,
    config: RewardConfig,
    w_coll: float,
    w_clear: float,
) -> FloatArray:
    """First-order bound of :func:`reward_uncertainty` (see there); ``sig (T, M)`` [m] is
    the largest std of each agent's position along any direction at steps 1..T."""
    k, t = states.shape[0], inputs.horizon
    d_t, m_t = _nearest_agent(states, inputs, config)  # (K, T) each
    # per (t, m): the largest std of the position along any direction bounds the distance's std
    sig = np.where(inputs.agent_valid[1:], sig, 0.0)
    # the nearest agent per step, and the closest approach over the horizon
    sig_t = sig[np.arange(t)[None, :], m_t]  # (K, T)
    t_star = np.argmin(d_t, axis=1)  # (K,)
    d_star = d_t[np.arange(k), t_star]
    sig_star = sig_t[np.arange(k), t_star]
    finite = np.isfinite(d_star)
    slope_coll = np.where(
        finite,
        w_coll
        * np.exp(np.minimum(-np.where(finite, d_star, 0.0) / config.sigma_coll, 50.0))
        / config.sigma_coll,
        0.0,
    )
    active = np.isfinite(d_t) & (d_t < config.margin_agent)
    sigma_r = slope_coll * sig_star + w_clear / t * np.sum(np.where(active, sig_t, 0.0), axis=1)
    return np.asarray(math.sqrt(2.0 / math.pi) * sigma_r)
