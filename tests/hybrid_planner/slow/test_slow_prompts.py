"""BEV and visual prompts: shapes, files, hash, pinhole projection."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from slow_scenes import make_scene, straight_candidates

from hybrid_planner.slow.prompts import (
    AGENT_TABLE_COLUMNS,
    KIND_COLOURS,
    Camera,
    _draw_ground_polyline,
    agent_table,
    build_prompt,
    project_waypoints,
    save_prompt_images,
)
from hybrid_planner.types import AgentKind, TrafficLightState

SPECS = [
    (12, AgentKind.CAR, 25.0, 0.2, 0.0, 2.0),
    (3, AgentKind.PEDESTRIAN, 20.0, 6.0, -1.57, 1.2),
    (9, AgentKind.TRUCK, 40.0, -3.5, 3.14159, 10.0),
]


def scene_and_candidates():  # type: ignore[no-untyped-def]
    scene = make_scene(ego_v=10.0, n_lanes=3, ego_lane=1, light=TrafficLightState.RED, specs=SPECS)
    return scene, straight_candidates(scene, k=3, dy=3.0)


def test_images_are_written_with_the_right_shape(tmp_path: Path) -> None:
    scene, cands = scene_and_candidates()
    prompt = build_prompt(scene, cands)
    assert prompt.bev_image.shape == (384, 384, 3) and prompt.bev_image.dtype == np.uint8
    assert prompt.front_image.shape == (360, 640, 3) and prompt.front_image.dtype == np.uint8
    bev_path, front_path = save_prompt_images(prompt, tmp_path / "out")
    bev = cv2.imread(str(bev_path), cv2.IMREAD_COLOR)
    front = cv2.imread(str(front_path), cv2.IMREAD_COLOR)
    assert bev is not None and bev.shape == (384, 384, 3)
    assert front is not None and front.shape == (360, 640, 3)
    # PNGs hold the same pixels (RGB in memory, BGR on disk)
    assert np.array_equal(cv2.cvtColor(front, cv2.COLOR_BGR2RGB), prompt.front_image)
    assert (tmp_path / "out" / "prompt.txt").read_text().startswith("You are")


def test_text_has_the_agent_table_and_the_five_questions() -> None:
    scene, cands = scene_and_candidates()
    prompt = build_prompt(scene, cands)
    assert prompt.agent_table.shape == (3, len(AGENT_TABLE_COLUMNS)) == (3, 7)
    # ego frame: ego sits at y = 3.5, so the car at y = 0.2 is 3.3 m to the right
    row = prompt.agent_table[prompt.agent_table[:, 0] == 12][0]
    assert (
        row[1] == AgentKind.CAR and row[2] == pytest.approx(25.0) and row[3] == pytest.approx(-3.3)
    )
    assert "12 car 25.00 -3.30 0.00 2.00 4.50" in prompt.text
    for q in ("1. Scene", "2. Traffic signs", "3. Key objects", "4. Planning state", "5. Plan"):
        assert q in prompt.text
    assert "traffic light 7 red" in prompt.text
    assert "left neighbour lane: 3, right neighbour lane: 1" in prompt.text


def test_agent_table_is_nearest_first_and_capped() -> None:
    scene, _ = scene_and_candidates()
    table = agent_table(scene, max_agents=2)
    assert table.shape == (2, 7) and list(table[:, 0]) == [3, 12]


def test_hash_is_stable_and_sensitive() -> None:
    scene, cands = scene_and_candidates()
    a, b = build_prompt(scene, cands), build_prompt(scene, cands)
    assert a.hash == b.hash and len(a.hash) == 64
    other = make_scene(ego_v=10.5, n_lanes=3, ego_lane=1, light=TrafficLightState.RED, specs=SPECS)
    assert build_prompt(other, cands).hash != a.hash


def test_straight_ahead_waypoints_land_in_the_lower_middle() -> None:
    scene = make_scene(ego_v=10.0)
    cands = straight_candidates(scene, k=1, horizon=40)
    cam = Camera.default()
    uv = project_waypoints(scene, cands, cam)[0]
    w, h = cam.image_size
    ok = ~np.isnan(uv[:, 0])
    assert ok.sum() >= 30  # all but the points under the bonnet are visible
    assert np.all(np.abs(uv[ok, 0] - w / 2) < 0.05 * w)
    # below the horizon (the camera pitches down a little), the near half in the lower half
    horizon = h / 2 - cam.intrinsics[1, 1] * np.tan(0.05)
    assert np.all(uv[ok, 1] > horizon)
    near = ok & (cands.states[0, 1:, 0] - scene.ego.state[0] < 20.0)
    assert near.sum() >= 10 and np.all(uv[near, 1] > h / 2)
    # further waypoints are higher in the image (closer to the horizon)
    assert np.all(np.diff(uv[ok, 1]) < 0)
    # and they are drawn: the lower-middle strip of the front image holds the candidate colour
    img = build_prompt(scene, cands, cam).front_image
    strip = img[h // 2 :, int(0.45 * w) : int(0.55 * w)].reshape(-1, 3)
    assert np.any(np.all(strip == (0, 255, 255), axis=1))


def test_camera_projects_the_optical_axis_to_the_principal_point() -> None:
    cam = Camera.default(pitch=0.0, mount=(1.0, 0.0, 1.5))
    uv, valid = cam.project(np.array([[21.0, 0.0, 1.5], [-5.0, 0.0, 0.0], [10.0, 2.0, 1.5]]))
    assert valid.tolist() == [True, False, True]
    assert uv[0] == pytest.approx([320.0, 180.0])
    assert uv[2, 0] < 320.0  # a point to the left is left in the image
    with pytest.raises(ValueError):
        Camera(np.eye(2), np.eye(4), (10, 10))


def test_given_camera_image_gets_the_waypoints() -> None:
    scene = make_scene(ego_v=10.0)
    cands = straight_candidates(scene)
    cam = Camera.default(width=320, height=240)
    black = np.zeros((240, 320, 3), dtype=np.uint8)
    prompt = build_prompt(scene, cands, cam, front_image=black)
    assert prompt.front_image.shape == (240, 320, 3)
    assert prompt.front_image.any() and not black.any()
    with pytest.raises(ValueError, match="front image"):
        build_prompt(scene, cands, cam, front_image=np.zeros((10, 10, 3), dtype=np.uint8))


def _pixels(image: np.ndarray, kind: AgentKind) -> int:
    return int(np.sum(np.all(image == np.array(KIND_COLOURS[kind], np.uint8), axis=2)))


@pytest.mark.parametrize("x", [3.0, 3.5])
def test_an_agent_beside_the_ego_is_in_the_front_view(x: float) -> None:
    """A car whose rear was within 0.5 m of the camera plane (a cut-in, a lead at the bumper)
    was dropped from the front view whole; its part in front of the camera is drawn."""
    scene = make_scene(specs=[(1, AgentKind.CAR, x, 3.5, 0.0, 10.0)], n_lanes=2)
    assert _pixels(build_prompt(scene, None).front_image, AgentKind.CAR) > 10_000


def test_lane_lines_stay_on_their_line_for_a_long_lens() -> None:
    """Endpoints beyond OpenCV's range were clipped per coordinate, which moved them off
    the line (a 30-degree lens drew a lane boundary at the wrong slope)."""
    cam = Camera.default(width=1920, height=1080, hfov=np.deg2rad(30.0))
    img = np.zeros((1080, 1920, 3), dtype=np.uint8)
    pts = np.array([[0.0, 21.75], [120.0, 21.75]])
    _draw_ground_polyline(img, cam, pts, (255, 255, 255), 1)
    # every drawn pixel lies on the projected line (to the antialiasing's 2 px)
    rows, cols = np.nonzero(img[..., 0] > 128)
    assert rows.size > 0
    far = cam.to_camera(np.array([[120.0, 21.75, 0.0], [30.0, 21.75, 0.0]]))
    uv = (far @ cam.intrinsics.T)[:, :2] / far[:, 2:3]
    (u0, v0), (u1, v1) = uv
    dist = np.abs((u1 - u0) * (rows - v0) - (v1 - v0) * (cols - u0)) / np.hypot(u1 - u0, v1 - v0)
    assert dist.max() < 2.5


def test_the_images_do_not_depend_on_the_agents_order() -> None:
    """The BEV drew agents in array order: a pedestrian under a car vanished in one order and
    the prompt's hash depended on it."""
    specs = [
        (1, AgentKind.CAR, 12.0, 0.0, 0.0, 5.0),
        (2, AgentKind.PEDESTRIAN, 12.0, 0.5, 1.5, 1.0),
    ]
    a = build_prompt(make_scene(specs=specs), None)
    b = build_prompt(make_scene(specs=specs[::-1]), None)
    assert np.array_equal(a.bev_image, b.bev_image) and a.hash == b.hash
    assert _pixels(a.bev_image, AgentKind.PEDESTRIAN) > 0


def test_a_front_image_of_the_wrong_kind_is_rejected() -> None:
    """A [0, 1] float image became black, a grey one went through unchecked without candidates."""
    scene = make_scene()
    cam = Camera.default(width=320, height=240)
    for bad in (np.full((240, 320, 3), 0.5), np.zeros((240, 320), np.uint8)):
        with pytest.raises(ValueError, match="front image"):
            build_prompt(scene, None, cam, front_image=bad)


def test_float_noise_does_not_change_the_text() -> None:
    a = build_prompt(make_scene(specs=[(1, AgentKind.CAR, 20.0, 1e-12, 0.0, 5.0)]), None)
    b = build_prompt(make_scene(specs=[(1, AgentKind.CAR, 20.0, -1e-12, 0.0, 5.0)]), None)
    assert "-0.00" not in b.text and a.text == b.text
