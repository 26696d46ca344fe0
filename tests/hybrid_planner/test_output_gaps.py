"""Edge cases of the output code: PNG encoding, the run plot, far-away BEV geometry, yaw text."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import numpy as np
import pytest

from hybrid_planner.runners.commonroad import ScenarioRun
from hybrid_planner.slow.prompts import Prompt, build_prompt, encode_png, render_bev
from hybrid_planner.types import AgentKind, Lane, Scene
from hybrid_planner.viz import commonroad_plot
from tests.hybrid_planner.slow.slow_scenes import make_scene, straight_candidates

FAR = 1e12  # [m] far beyond int32 pixels at any resolution


# ---------------------------------------------------------------- encode_png


@pytest.mark.parametrize(
    "bad",
    [
        np.full((8, 8, 3), 0.5),  # float
        np.full((8, 8, 3), 0.5, dtype=np.float32),
        np.zeros((8, 8), dtype=np.uint8),  # grey
        np.zeros((8, 8, 4), dtype=np.uint8),  # RGBA
        np.zeros((8, 8, 3), dtype=np.uint16),
        np.zeros((0, 8, 3), dtype=np.uint8),  # empty
    ],
    ids=["float64", "float32", "grey", "rgba", "uint16", "empty"],
)
def test_encode_png_rejects_anything_but_rgb_uint8(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match=r"encode_png: expected an RGB \(H, W, 3\) uint8"):
        encode_png(bad)


def test_encode_png_round_trips_an_rgb_image() -> None:
    import cv2

    img = np.zeros((4, 5, 3), dtype=np.uint8)
    img[..., 0] = 200  # red
    back = cv2.imdecode(np.frombuffer(encode_png(img), np.uint8), cv2.IMREAD_COLOR)
    assert back is not None
    assert back.shape == (4, 5, 3) and np.all(back[..., 2] == 200) and np.all(back[..., 0] == 0)


# ---------------------------------------------------------------- commonroad_plot


def _run(ks_centre: np.ndarray, inputs: np.ndarray | None = None) -> ScenarioRun:
    n = ks_centre.shape[0]
    metrics = {
        "scenario": "TEST-1",
        "prediction": "constant_velocity",
        "success": True,
        "collision": False,
        "offroad": False,
        "dt": 0.1,
    }
    if inputs is None:
        inputs = np.zeros((max(n - 1, 0), 2))
    return ScenarioRun(metrics=metrics, ks_centre=ks_centre, inputs=inputs)


def _states(n: int) -> np.ndarray:
    ks = np.zeros((n, 5))
    ks[:, 0] = np.arange(n) * 1.0
    ks[:, 3] = 10.0
    return ks


def test_commonroad_plot_draws_a_plain_run(tmp_path: Path) -> None:
    p = commonroad_plot(_run(_states(5)), tmp_path / "run.png")
    assert p.is_file() and p.stat().st_size > 0


@pytest.mark.parametrize("col", [0, 1, 3])
def test_commonroad_plot_rejects_a_nan_state_before_drawing(tmp_path: Path, col: int) -> None:
    ks = _states(5)
    ks[2, col] = np.nan
    out = tmp_path / "sub" / "run.png"
    with pytest.raises(ValueError, match=r"run\.ks_centre: non-finite state at row\(s\) \[2\]"):
        commonroad_plot(_run(ks), out)
    assert not out.parent.exists()


def test_commonroad_plot_rejects_a_run_without_states(tmp_path: Path) -> None:
    out = tmp_path / "sub" / "run.png"
    with pytest.raises(ValueError, match=r"run\.ks_centre: .*at least one state"):
        commonroad_plot(_run(np.zeros((0, 5))), out)
    assert not out.parent.exists()


def test_commonroad_plot_rejects_inputs_of_the_wrong_length(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"run\.inputs: expected \(4, 2\)"):
        commonroad_plot(_run(_states(5), np.zeros((5, 2))), tmp_path / "run.png")


# ---------------------------------------------------------------- far-away BEV geometry


def _with_lane(scene: Scene, lane: Lane) -> Scene:
    return dataclasses.replace(scene, lanes=(*scene.lanes, lane))


def _straight_lane(lane_id: int, x0: float, x1: float, y0: float, slope: float = 0.0) -> Lane:
    """A two-point lane from ``(x0, y0)`` to ``x1`` [m] rising ``slope`` [m/m] to the left."""
    c = np.array([[x0, y0], [x1, y0 + slope * (x1 - x0)]])
    return Lane(
        id=lane_id, centerline=c, left=c + [0.0, 1.75], right=c - [0.0, 1.75], speed_limit=30.0
    )


def test_a_lane_far_away_leaves_the_bev_as_it_was() -> None:
    scene = make_scene(specs=[(1, AgentKind.CAR, 20.0, 0.0, 0.0, 5.0)])
    cands = straight_candidates(scene, k=2, dy=2.0)
    far = _with_lane(scene, _straight_lane(9, FAR, FAR + 100.0, FAR))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning from a cast to int32
        img = render_bev(far, cands)
        build_prompt(far, cands)
    np.testing.assert_array_equal(img, render_bev(scene, cands))


def test_a_lane_running_far_away_is_drawn_where_it_is_near() -> None:
    scene = make_scene()
    # the same line, once ending 1 km ahead (pixels within int32), once 1e12 m ahead
    ref = render_bev(_with_lane(scene, _straight_lane(9, -20.0, 1e3, 8.0, slope=0.05)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lane = _straight_lane(9, -20.0, FAR, 8.0, slope=0.05)
        img = render_bev(_with_lane(scene, lane))
        build_prompt(_with_lane(scene, lane), None)
    # a long segment clipped to the pixel limit can land a pixel apart (anti-aliasing)
    assert np.any(ref != render_bev(scene), axis=2).mean() > 0.02  # the lane is in view
    assert np.any(img != ref, axis=2).mean() < 0.005


def test_an_agent_far_away_is_left_out_of_the_bev() -> None:
    near = [(1, AgentKind.CAR, 20.0, 0.0, 0.0, 5.0)]
    far = near + [(2, AgentKind.TRUCK, FAR, -FAR, 1.0, 5.0)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img = render_bev(make_scene(specs=far))
        build_prompt(make_scene(specs=far), None)
    np.testing.assert_array_equal(img, render_bev(make_scene(specs=near)))


# ---------------------------------------------------------------- yaw text


@pytest.mark.parametrize("ego_yaw", [0.0, 0.3])
def test_a_yaw_of_plus_or_minus_pi_gives_the_same_text(ego_yaw: float) -> None:
    def prompt(rel: float) -> Prompt:
        scene = make_scene(specs=[(1, AgentKind.CAR, 20.0, 3.0, ego_yaw + rel, 5.0)])
        st = np.array(scene.ego.state)
        st[2] = ego_yaw
        ego = dataclasses.replace(scene.ego, state=st)
        return build_prompt(dataclasses.replace(scene, ego=ego), None)

    a, b = prompt(np.pi - 1e-12), prompt(-np.pi + 1e-12)
    assert "-3.14" not in a.text + b.text
    assert a.text == b.text
    assert " 3.14 " in a.text


def test_yaws_near_pi_and_near_zero_print_as_usual() -> None:
    from hybrid_planner.slow.prompts import format_agent_table

    table = np.zeros((5, 7))
    table[:, 4] = [3.13, -3.13, -3.1349, 1e-13, -1e-13]
    yaws = [line.split()[4] for line in format_agent_table(table).splitlines()[1:]]
    assert yaws == ["3.13", "-3.13", "-3.13", "0.00", "0.00"]
