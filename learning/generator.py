"""The learned fast pathway at planning time: a checkpoint's generator as candidates.

``LearnedGenerator.from_checkpoint(path)`` loads a :mod:`learning.train` checkpoint;
``propose(scene, horizon, dt, vehicle, max_candidates)`` encodes the scene
(:func:`learning.features.encode_scene`), runs the network once and returns the most likely
modes as :class:`~hybrid_planner.types.Candidates`.

The network outputs centre paths with a speed profile, which need not be drivable. Each mode is
turned into a kinematically feasible candidate the way the rule-based proposals are: the KS
model (:func:`solvers.dynamics.ks_step` with one RK4 step per planner step, as the
rule-based proposer integrates it; the vehicle's input limits) is driven along it by a
pure-pursuit steering controller (look-ahead ``max(LOOKAHEAD_MIN, LOOKAHEAD_GAIN v)``, the
steering rate within the vehicle's) and an acceleration that tracks the mode's speed (within
``[-max_decel, ACCEL_MAX]``, never below standstill). So every learned candidate satisfies the
vehicle model as proposed, and the smoothing stage then fits it to the scene's constraints
like any other (:func:`tracking_rollout`).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from hybrid_planner.fast._ks_fast import FusedKSStep
from hybrid_planner.geometry import from_frame
from hybrid_planner.types import Candidates, Feedback, Scene, wrap_angle
from learning.features import empty_scene, encode_scene
from learning.labels import feedback_conditioning
from learning.model import TrajectoryGenerator
from learning.train import load_checkpoint, load_once
from solvers.dynamics import VehicleParams, centre_state_to_ks, clip_accel_rate, ks_to_centre_state

FloatArray = NDArray[np.float64]

LOOKAHEAD_MIN = 3.0  # [m] pure-pursuit look-ahead at low speed
LOOKAHEAD_GAIN = 0.5  # [s] look-ahead per m/s
ACCEL_MAX = 3.0  # [m/s^2] the tracker's largest acceleration


def tracking_rollout(
    x0: FloatArray,
    steer0: float,
    paths_xy: FloatArray,
    dt: float,
    vehicle: VehicleParams,
    max_decel: float = 8.0,
) -> tuple[FloatArray, FloatArray]:
    """Drive the KS model along centre paths (module docstring).

    Args:
        x0: ``(4,)`` centre state now (x, y, yaw, v).
        steer0: [rad] steering angle now.
        paths_xy: ``(M, T, 2)`` [m] the paths' centre positions at ``dt, .., T dt`` in the
            scene's frame.
        dt: [s] step.
        vehicle: model and limits.
        max_decel: [m/s^2] hardest braking.

    Returns:
        states ``(M, T+1, 4)`` (row 0 = ``x0``) and controls ``(M, T, 2)`` (acceleration,
        steering angle at each state), as ``Candidates`` holds them.
    """
    paths_xy = np.asarray(paths_xy, dtype=np.float64)
    m, t_n = paths_xy.shape[0], paths_xy.shape[1]
    p = vehicle
    x0 = np.asarray(x0, dtype=np.float64)
    full = np.concatenate((np.broadcast_to(x0[:2], (m, 1, 2)), paths_xy), axis=1)  # (M, T+1, 2)
    # the paths' speeds over each step, and points beyond the end straight on
    v_ref = np.linalg.norm(np.diff(full, axis=1), axis=-1) / dt  # (M, T)
    last = full[:, -1] - full[:, -2]
    n_last = np.linalg.norm(last, axis=-1, keepdims=True)
    heading_end = np.where(n_last > 1e-6, last / np.maximum(n_last, 1e-9), 0.0)
    ks = np.ascontiguousarray(centre_state_to_ks(np.broadcast_to(x0, (m, 4)).copy(), steer0, p).T)
    step = FusedKSStep(m, dt, p)  # ks_step(..., substeps=1) on (5, M) states, in place
    states = np.empty((m, t_n + 1, 4))
    controls = np.empty((m, t_n, 2))
    states[:, 0] = x0
    travelled = np.cumsum(v_ref * dt, axis=1)  # (M, T) arc length of each path point
    look_s = travelled - v_ref * dt  # arc length of the path's point now, per step
    rows = np.arange(m)
    two_l = 2.0 * p.wheelbase
    for i in range(t_n):
        v, delta = ks[3], ks[4]
        # longitudinal: reach the path's speed of this step, never below standstill
        acc = np.maximum(np.clip((v_ref[:, i] - v) / dt, -max_decel, ACCEL_MAX), -v / dt)
        # lateral: pure pursuit from the rear axle to the path point one look-ahead ahead
        target_s = look_s[:, i] + np.maximum(LOOKAHEAD_MIN, LOOKAHEAD_GAIN * v)
        j = (travelled < target_s[:, None]).sum(axis=1)
        extra = np.maximum(target_s - travelled[:, -1], 0.0)  # beyond the end: straight on
        tgt = paths_xy[rows, np.minimum(j, t_n - 1)] + extra[:, None] * heading_end
        dx, dy = tgt[:, 0] - ks[0], tgt[:, 1] - ks[1]
        ld = np.hypot(dx, dy)
        want = np.arctan(two_l * np.sin(np.arctan2(dy, dx) - ks[2]) / np.maximum(ld, 1e-6))
        want = np.clip(np.where(ld > 0.5, want, delta), p.steer_min, p.steer_max)
        rate = np.clip((want - delta) / dt, p.steer_rate_min, p.steer_rate_max)
        if i == t_n - 1:
            rate = np.zeros(m)  # steering is held over the last step (Trajectory's convention)
        # the inputs as the model applies them (engine-power limit above v_switch, ...)
        acc, rate = clip_accel_rate(ks[3], ks[4], acc, rate, p)
        controls[:, i, 0] = acc
        controls[:, i, 1] = delta
        step(ks, acc, rate)
        states[:, i + 1] = ks_to_centre_state(ks.T, p)
    states[:, :, 2] = wrap_angle(states[:, :, 2])
    return states, controls


@torch.no_grad()
def _warm_up(model: TrajectoryGenerator) -> None:
    """One call on an empty scene: torch's first call is ~0.3 s slower than the next ones, and
    it should not be the first planning cycle's."""
    batch = {k: torch.from_numpy(v) for k, v in empty_scene(model.feature_cfg).items()}
    if model.model_cfg.conditioned:
        batch.update({k: torch.from_numpy(v)[None] for k, v in feedback_conditioning(None).items()})
    model(batch)


class LearnedGenerator:
    """A trained :class:`~learning.model.TrajectoryGenerator` proposing candidates."""

    def __init__(self, model: TrajectoryGenerator, meta: dict[str, Any] | None = None) -> None:
        self.model = model.eval()
        self.meta = meta or {}
        self.last_ms = 0.0  # the last call's network time [ms]

    @classmethod
    def from_checkpoint(cls, path: str | Path) -> LearnedGenerator:
        """Load (raises :class:`learning.train.CheckpointError` with the reason), once per
        process and file (:func:`learning.train.load_once`)."""
        model, meta = load_once(path, load_checkpoint, _warm_up)
        return cls(model, meta)

    @torch.no_grad()
    def modes(
        self, scene: Scene, feedback: Feedback | None = None
    ) -> tuple[FloatArray, FloatArray]:
        """The network's paths ``(M, T, 2)`` [m] in the scene's frame and their
        probabilities ``(M,)``, most likely first; a conditioned model reads ``feedback`` (the
        slow pathway's active answer, None: none), an unconditioned one ignores it."""
        enc = encode_scene(scene, self.model.feature_cfg)
        if self.model.model_cfg.conditioned:
            enc.update(feedback_conditioning(feedback))
        batch = {
            k: torch.from_numpy(np.asarray(v)).reshape(1, *np.shape(v)) for k, v in enc.items()
        }
        t0 = time.perf_counter()
        paths, logits = self.model(batch)
        self.last_ms = 1e3 * (time.perf_counter() - t0)
        prob = torch.softmax(logits[0], dim=0).double().numpy()
        order = np.argsort(-prob, kind="stable")
        ego = scene.ego.state
        world = from_frame(paths[0].double().numpy(), ego[:2], float(ego[2]))
        return world[order], prob[order]

    def propose(
        self,
        scene: Scene,
        horizon: int,
        dt: float,
        vehicle: VehicleParams,
        max_candidates: int,
        max_decel: float = 8.0,
        feedback: Feedback | None = None,
    ) -> Candidates:
        """The ``max_candidates`` most likely modes as feasible candidates
        (:func:`tracking_rollout`), sources ``learned/mode{rank}/p{probability}``; ``feedback``
        as in :meth:`modes`.

        Raises:
            ValueError: ``horizon`` / ``dt`` other than the model's (it was trained for one
                horizon), ``max_candidates < 1``.
        """
        cfg = self.model.model_cfg
        if horizon != cfg.horizon or not math.isclose(dt, cfg.dt, rel_tol=1e-9):
            raise ValueError(
                f"the learned generator was trained for T = {cfg.horizon} steps of {cfg.dt} s, "
                f"the planner asks for {horizon} of {dt} s"
            )
        if max_candidates < 1:
            raise ValueError(f"max_candidates must be >= 1, got {max_candidates}")
        paths, prob = self.modes(scene, feedback)
        n = min(max_candidates, paths.shape[0])
        states, controls = tracking_rollout(
            scene.ego.state, scene.ego.steer, paths[:n], dt, vehicle, max_decel
        )
        source = tuple(f"learned/mode{r}/p{prob[r]:.2f}" for r in range(n))
        return Candidates(states, controls, dt, source)
