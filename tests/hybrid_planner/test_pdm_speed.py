"""The fast pathway's forward simulation: equal to a frozen reference, and fast enough.

``data/pdm_reference.npz`` holds, for three synthetic scenes, the inputs of
``PDMProposer._simulate`` that come from other modules (predicted boxes, reference paths,
candidate set, configuration) and the states and controls the proposer produced before it was
rewritten for speed (commit d9b4032, the per-step ``solvers.dynamics.ks_step`` loop). Storing
the inputs keeps the comparison about the simulation alone: changes to prediction, lane paths
or config defaults do not invalidate it.

The file was written by ``python -m tests.hybrid_planner.test_pdm_speed`` (see ``_write``);
regenerate it only when the proposer's behaviour is changed on purpose. Regenerated in round 17
for the improved IDM's free-road term above the target speed (``free_road_term``): in the three
scenes whose inputs were unchanged, exactly the candidates that had been faster than their
target speed changed (19 of 70); the curve scene's stored inputs had drifted since d9b4032.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from hybrid_planner.config import FastConfig, PlannerConfig, PredictionConfig
from hybrid_planner.fast._ks_fast import FusedKSStep
from hybrid_planner.fast.pdm import PDMProposer
from hybrid_planner.geometry import Polyline
from hybrid_planner.lane_graph import LaneGraph, LanePath
from hybrid_planner.prediction import Prediction, Predictor
from hybrid_planner.types import (
    EgoState,
    Lane,
    Scene,
    TrafficLightState,
)
from solvers.dynamics import KSIdx, VehicleParams, ks_step
from tests.scenes import make_agents, straight_road_scene

DATA = Path(__file__).parent / "data" / "pdm_reference.npz"
TOL = 1e-9


def _straight20() -> Scene:
    """20 agents on a straight 3-lane road, ego in the right lane (K = 20)."""
    rng = np.random.default_rng(0)
    agents = [
        [
            rng.uniform(-30.0, 150.0),
            rng.integers(0, 3) * 3.5 + rng.normal(0.0, 0.2),
            rng.normal(0.0, 0.02),
            rng.uniform(5.0, 20.0),
        ]
        for _ in range(20)
    ]
    return straight_road_scene(v=15.0, agents=agents, lane=0)


def _stop_line() -> Scene:
    """Middle lane (K = 25), a red light 45 m ahead, a slow lead and a left-lane agent."""
    agents = [[30.0, 3.5, 0.0, 8.0], [25.0, 7.0, 0.0, 5.0], [-12.0, 0.0, 0.0, 18.0]]
    return straight_road_scene(
        v=12.0, agents=agents, light=TrafficLightState.RED, stop_x=45.0, lane=1
    )


def _curve() -> Scene:
    """Two lanes on a 60 m radius left bend, ego steering, agents on the bend."""
    radius, width = 60.0, 3.5
    ang = np.linspace(-0.6, 2.4, 121)
    lanes = []
    for i in range(2):
        r = radius - i * width  # lane 1 is the inner (left) lane
        c = np.stack((r * np.sin(ang), radius - r * np.cos(ang)), axis=1)
        normal = np.stack((-np.sin(ang), np.cos(ang)), axis=1)
        lanes.append(
            Lane(
                id=i,
                centerline=c,
                left=c + 0.5 * width * normal,
                right=c - 0.5 * width * normal,
                speed_limit=20.0,
                left_neighbor=1 if i == 0 else None,
                right_neighbor=0 if i == 1 else None,
            )
        )
    rows = []
    for th, lane, v in ((0.35, 0, 9.0), (0.5, 1, 12.0), (0.9, 0, 10.0), (-0.2, 1, 14.0)):
        r = radius - lane * width
        rows.append([r * np.sin(th), radius - r * np.cos(th), th, v])
    ego = EgoState(np.array([0.3, 0.1, 0.02, 13.0]), length=4.508, width=1.61, steer=0.04)
    return Scene(
        t=0.0,
        dt=0.1,
        ego=ego,
        agents=make_agents(rows),
        lanes=tuple(lanes),
        route=(0,),
        speed_limit=20.0,
    )


def _nothing_blocks() -> Scene:
    """Agents only behind the ego or off the road: no path has an obstacle."""
    agents = [[-40.0, 0.0, 0.0, 10.0], [20.0, 30.0, 0.0, 10.0], [-30.0, 7.0, 0.0, 5.0]]
    return straight_road_scene(v=20.0, agents=agents, lane=1)


SCENES: dict[str, Callable[[], Scene]] = {
    "straight20": _straight20,
    "stop_line": _stop_line,
    "curve": _curve,
    "nothing_blocks": _nothing_blocks,
}


def _proposer() -> PDMProposer:
    cfg = PlannerConfig()
    return PDMProposer(cfg.fast, cfg.vehicle)


def _write(path: Path = DATA) -> None:
    """Run the proposer on every scene and store its ``_simulate`` inputs and outputs."""
    out: dict[str, np.ndarray] = {}
    prop = _proposer()
    out["fast_config"] = np.array(json.dumps(dataclasses.asdict(prop.config)))
    out["vehicle"] = np.array(json.dumps(dataclasses.asdict(prop.vehicle)))
    for name, build in SCENES.items():
        scene = build()
        lanes = LaneGraph(scene.lanes)
        pred = Predictor(PredictionConfig()).predict(scene, prop.horizon, prop.config.dt, lanes)
        res = prop.propose(scene, pred, lanes)
        out[f"{name}__n_paths"] = np.array(len(res.paths))
        for j, pp in enumerate(res.paths):
            out[f"{name}__path{j}_xy"] = pp.line.xy
            out[f"{name}__path{j}_s"] = pp.line.s
            out[f"{name}__path{j}_lanes"] = np.array(pp.lane_ids, dtype=np.int64)
        for field in ("ids", "kinds", "boxes", "speed", "valid"):
            out[f"{name}__pred_{field}"] = getattr(pred, field)
        out[f"{name}__path_index"] = res.path_index
        out[f"{name}__offsets"] = res.offsets
        out[f"{name}__target"] = res.target_speed
        out[f"{name}__states"] = res.candidates.states
        out[f"{name}__controls"] = res.candidates.controls
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)  # type: ignore[arg-type]


def _load(
    name: str,
) -> tuple[PDMProposer, Scene, Prediction, list[LanePath], dict[str, np.ndarray]]:
    data = np.load(DATA, allow_pickle=False)
    fast = {
        k: tuple(v) if isinstance(v, list) else v
        for k, v in json.loads(str(data["fast_config"])).items()
    }
    vehicle = VehicleParams(**json.loads(str(data["vehicle"])))
    prop = PDMProposer(dataclasses.replace(FastConfig(), **fast), vehicle)  # type: ignore[arg-type]
    g = {k.split("__", 1)[1]: data[k] for k in data.files if k.startswith(f"{name}__")}
    pred = Prediction(
        g["pred_ids"],
        g["pred_kinds"],
        g["pred_boxes"],
        g["pred_speed"],
        g["pred_valid"],
        np.zeros((*g["pred_speed"].shape, 2, 2)),  # unused by the proposer
        "kalman",
    )
    paths = []
    for j in range(int(g["n_paths"])):
        line = Polyline(g[f"path{j}_xy"], g[f"path{j}_s"])
        n = line.xy.shape[0]
        lane_ids = tuple(int(i) for i in g[f"path{j}_lanes"])
        paths.append(
            LanePath(
                lane_ids,
                line,
                np.full(n, 1.75),
                np.full(n, -1.75),
                np.full(n, np.inf),
                np.zeros(len(lane_ids)),
            )
        )
    return prop, SCENES[name](), pred, paths, g


@pytest.mark.parametrize("name", list(SCENES))
def test_simulate_matches_frozen_reference(name: str) -> None:
    prop, scene, pred, paths, g = _load(name)
    states, controls = prop._simulate(
        scene, pred, paths, g["path_index"], g["offsets"], g["target"]
    )
    assert states.shape == g["states"].shape and controls.shape == g["controls"].shape
    np.testing.assert_allclose(states, g["states"], rtol=0.0, atol=TOL)
    np.testing.assert_allclose(controls, g["controls"], rtol=0.0, atol=TOL)


def test_reference_scenes_are_not_trivial() -> None:
    """The frozen scenes exercise braking, steering and the stop line."""
    _, _, _, _, g = _load("curve")
    assert np.abs(g["controls"][..., 1]).max() > 0.05  # steering through the bend
    _, _, _, _, g = _load("stop_line")
    assert g["controls"][..., 0].min() < -2.0  # braking for the red light
    _, _, _, _, g = _load("straight20")
    assert g["states"].shape[0] == 20


@pytest.mark.parametrize("seed", range(5))
def test_fused_ks_step_matches_ks_step(seed: int) -> None:
    """Every branch of the input clipping (angle and speed limits, engine power, braking)."""
    rng = np.random.default_rng(seed)
    p = VehicleParams()
    k = 64
    ks = np.column_stack(
        (
            rng.normal(0.0, 50.0, k),
            rng.normal(0.0, 50.0, k),
            rng.uniform(-np.pi, np.pi, k),
            rng.uniform(p.v_min - 2.0, p.v_max + 2.0, k),
            rng.uniform(p.steer_min - 0.1, p.steer_max + 0.1, k),
        )
    )
    ks[:4, KSIdx.STEER] = (p.steer_min, p.steer_max, p.steer_min, p.steer_max)
    ks[4:8, KSIdx.V] = (p.v_min, p.v_max, p.v_switch, 0.0)
    u = np.column_stack((rng.uniform(-15.0, 15.0, k), rng.uniform(-0.6, 0.6, k)))
    u[:4, 1] = (-0.1, 0.1, 0.0, 0.0)
    if seed == 0:  # everything inside the limits: the clipping short cuts
        ks[:, KSIdx.V] = rng.uniform(0.0, p.v_switch, k)
        ks[:, KSIdx.STEER] = rng.uniform(-0.5, 0.5, k)
        u[:, 0] = rng.uniform(-p.a_max, p.a_max, k)
    if seed == 1:  # within LIMIT_TOL of a limit (counts as at it), and a NaN input in the batch
        ks[8:10, KSIdx.STEER] = (p.steer_max - 5e-10, p.steer_min + 5e-10)
        ks[10, KSIdx.V] = p.v_max - 5e-10
        u[8:11] = ((0.0, 0.2), (0.0, -0.2), (1.0, 0.0))
        u[11, 0] = np.nan
    with np.errstate(invalid="ignore"):
        expected = ks_step(ks, u, 0.1, p, substeps=1)
        s = np.ascontiguousarray(ks.T)
        FusedKSStep(k, 0.1, p)(s, u[:, 0].copy(), u[:, 1].copy())
    np.testing.assert_array_equal(s.T, expected)
    if seed == 1:  # the rate and the acceleration were held at the limits
        np.testing.assert_array_equal(s[4, 8:10], ks[8:10, KSIdx.STEER])
        assert s[3, 10] == ks[10, KSIdx.V]


if __name__ == "__main__":
    _write()
