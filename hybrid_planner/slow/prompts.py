"""Prompts for the slow pathway: the BEV prompt, the visual prompt and the five questions.

* **BEV prompt** — the agents as an ``N_A x 7`` text table in the ego frame (see
  :data:`AGENT_TABLE_COLUMNS`) plus a rendered bird's-eye raster (lanes, stop lines, agents
  coloured by kind, candidates, ego).
* **Visual prompt** — the candidate waypoints projected onto a front camera image through a
  pinhole :class:`Camera`. Without a camera image (CommonRoad, highway-env) a synthetic front view
  is rendered: sky and ground, a ground-plane grid, lane lines, stop lines and the agents as
  projected 3-D cuboids, then the waypoints on top.

Images are ``(H, W, 3) uint8`` in **RGB** order; :func:`save_prompt_images` and
:func:`encode_png` convert for OpenCV. :attr:`Prompt.hash` is a sha256 over the text and both
images, stable across runs and processes, and keys the replay cache.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from hybrid_planner.slow.scene_query import ego_lane, to_ego_frame
from hybrid_planner.types import (
    AgentKind,
    BoxIdx,
    Candidates,
    FloatArray,
    MetaAction,
    PlanningState,
    Scene,
    StateIdx,
    TrafficLightState,
    ValidationError,
)

ImageArray = NDArray[np.uint8]

#: Columns of the BEV agent table, all in the ego frame (x forward, y left) at the scene's time.
AGENT_TABLE_COLUMNS = (
    "id",  # agent id (scene.agents.ids)
    "kind",  # AgentKind value; the text table writes its lower-case name
    "x",  # [m] box centre, forward of the ego centre
    "y",  # [m] box centre, left of the ego centre
    "yaw",  # [rad] heading relative to the ego heading, (-pi, pi]
    "v",  # [m/s] speed along the agent's heading
    "length",  # [m] box length (width is left out: the raster shows it)
)

#: RGB colour per agent kind, shared by the BEV raster and the front view.
KIND_COLOURS: dict[AgentKind, tuple[int, int, int]] = {
    AgentKind.UNKNOWN: (160, 160, 160),
    AgentKind.CAR: (40, 110, 230),
    AgentKind.TRUCK: (120, 60, 200),
    AgentKind.BUS: (170, 70, 170),
    AgentKind.MOTORCYCLE: (240, 150, 20),
    AgentKind.BICYCLE: (250, 200, 0),
    AgentKind.PEDESTRIAN: (230, 30, 30),
    AgentKind.STATIC: (90, 60, 40),
}

#: Cuboid heights per kind for the synthetic front view [m].
KIND_HEIGHTS: dict[AgentKind, float] = {
    AgentKind.UNKNOWN: 1.5,
    AgentKind.CAR: 1.5,
    AgentKind.TRUCK: 3.5,
    AgentKind.BUS: 3.2,
    AgentKind.MOTORCYCLE: 1.5,
    AgentKind.BICYCLE: 1.7,
    AgentKind.PEDESTRIAN: 1.8,
    AgentKind.STATIC: 1.0,
}

LIGHT_COLOURS: dict[TrafficLightState | None, tuple[int, int, int]] = {
    None: (255, 255, 255),
    TrafficLightState.RED: (255, 0, 0),
    TrafficLightState.RED_YELLOW: (255, 120, 0),
    TrafficLightState.YELLOW: (255, 220, 0),
    TrafficLightState.GREEN: (0, 220, 0),
    TrafficLightState.INACTIVE: (128, 128, 128),
}

EGO_COLOUR = (20, 200, 90)
LANE_COLOUR = (150, 150, 150)
CENTRE_COLOUR = (80, 80, 80)

#: RGB colours of candidates 0, 1, 2, ... (cycled).
CANDIDATE_PALETTE = (
    (0, 255, 255),
    (255, 0, 255),
    (255, 255, 0),
    (0, 255, 128),
    (255, 128, 0),
    (128, 128, 255),
    (255, 255, 255),
    (128, 255, 0),
)

FIVE_QUESTIONS = (
    "1. Scene: describe the driving scene in one or two sentences.",
    "2. Traffic signs and lights: which signs, signals and speed limits apply to the ego?",
    "3. Key objects: which objects (by id from the agent table) matter for the ego's next "
    "seconds, and what is each doing?",
    "4. Planning state: answer true or false for each flag: " + ", ".join(PlanningState.names()),
    "5. Plan: an ordered list of meta-actions from {"
    + ", ".join(a.value for a in MetaAction)
    + "}, a target speed v_target in m/s (or null) and a justification that cites object ids.",
)

ANSWER_FORMAT = (
    "Reply with a single JSON object and nothing else: "
    '{"scene": string, "traffic_signs": [string], '
    '"key_objects": [{"id": integer, "kind": string, "behaviour": string}], '
    '"planning_state": {' + ", ".join(f'"{n}": boolean' for n in PlanningState.names()) + "}, "
    '"plan": [meta-action], "v_target": number or null, "justification": string}'
)


# --------------------------------------------------------------------------------------------
# camera


@dataclass(frozen=True, slots=True)
class Camera:
    """A pinhole camera on the ego.

    Attributes:
        intrinsics: ``(3, 3)`` K [px]: fx, fy on the diagonal, principal point cx, cy.
        extrinsics: ``(4, 4)`` homogeneous transform ego frame -> camera frame (camera x right,
            y down, z forward), i.e. ``p_cam = extrinsics @ p_ego``; ego frame x forward,
            y left, z up, origin at the ego centre on the ground [m].
        image_size: (width, height) [px].
    """

    intrinsics: FloatArray
    extrinsics: FloatArray
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        k = np.array(self.intrinsics, dtype=np.float64)
        e = np.array(self.extrinsics, dtype=np.float64)
        if k.shape != (3, 3) or e.shape != (4, 4):
            raise ValidationError(
                f"camera: intrinsics must be (3, 3) and extrinsics (4, 4), got {k.shape}, {e.shape}"
            )
        if not (np.all(np.isfinite(k)) and np.all(np.isfinite(e))):
            raise ValidationError("camera: non-finite intrinsics or extrinsics")
        if not (k[0, 0] > 0.0 and k[1, 1] > 0.0):
            raise ValidationError(f"camera: focal lengths must be > 0, got {k[0, 0]}, {k[1, 1]}")
        w, h = (int(x) for x in self.image_size)
        if w <= 0 or h <= 0:
            raise ValidationError(f"camera.image_size: must be positive, got {self.image_size}")
        k.setflags(write=False)
        e.setflags(write=False)
        object.__setattr__(self, "intrinsics", k)
        object.__setattr__(self, "extrinsics", e)
        object.__setattr__(self, "image_size", (w, h))

    @staticmethod
    def default(
        width: int = 640,
        height: int = 360,
        hfov: float = 1.5708,
        mount: tuple[float, float, float] = (1.0, 0.0, 1.5),
        pitch: float = 0.05,
    ) -> Camera:
        """A forward-looking camera behind the windscreen.

        Args:
            width: [px] image width.
            height: [px] image height.
            hfov: [rad] horizontal field of view (default 90 deg).
            mount: [m] camera position in the ego frame (x forward, y left, z up).
            pitch: [rad] downward tilt.
        """
        fx = 0.5 * width / np.tan(0.5 * hfov)
        k = np.array([[fx, 0.0, 0.5 * width], [0.0, fx, 0.5 * height], [0.0, 0.0, 1.0]])
        base = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
        c, s = np.cos(pitch), np.sin(pitch)
        tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        rot = tilt @ base
        ext = np.eye(4)
        ext[:3, :3] = rot
        ext[:3, 3] = -rot @ np.asarray(mount, dtype=np.float64)
        return Camera(intrinsics=k, extrinsics=ext, image_size=(width, height))

    def to_camera(self, points_ego: FloatArray) -> FloatArray:
        """Ego-frame points ``(N, 3)`` [m] -> camera frame ``(N, 3)`` [m]."""
        p = np.asarray(points_ego, dtype=np.float64).reshape(-1, 3)
        return p @ self.extrinsics[:3, :3].T + self.extrinsics[:3, 3]

    def project(self, points_ego: FloatArray, near: float = 0.5) -> tuple[FloatArray, NDArray]:
        """Project ego-frame points ``(N, 3)`` [m] to pixels.

        Returns:
            ``uv (N, 2)`` [px] (column, row) and ``valid (N,)``: in front of the ``near`` plane
            [m] and inside the image.
        """
        cam = self.to_camera(points_ego)
        z = cam[:, 2]
        front = z > near
        zs = np.where(front, z, 1.0)
        uvw = cam @ self.intrinsics.T
        uv = uvw[:, :2] / zs[:, None]
        w, h = self.image_size
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        return uv, front & inside


# --------------------------------------------------------------------------------------------
# prompt


@dataclass(frozen=True, slots=True)
class Prompt:
    """Everything a back end is shown for one request.

    Attributes:
        text: the BEV table, scene facts, the five questions and the answer format.
        bev_image: ``(H, W, 3) uint8`` RGB bird's-eye raster, ego at the bottom centre facing up.
        front_image: ``(H, W, 3) uint8`` RGB front view with the candidates' waypoints.
        hash: sha256 hex digest of text and images.
        agent_table: ``(N_A, 7)`` the agent table as numbers, columns
            :data:`AGENT_TABLE_COLUMNS` (kind as its AgentKind value).
    """

    text: str
    bev_image: ImageArray
    front_image: ImageArray
    hash: str
    agent_table: FloatArray = field(default_factory=lambda: np.zeros((0, 7)))


def prompt_hash(text: str, *images: ImageArray) -> str:
    """Stable sha256 hex digest of a prompt text and its images (shape and bytes)."""
    h = hashlib.sha256()
    h.update(text.encode("utf-8"))
    for img in images:
        arr = np.ascontiguousarray(img, dtype=np.uint8)
        h.update(repr(arr.shape).encode("ascii"))
        h.update(arr.tobytes())
    return h.hexdigest()


def agent_table(scene: Scene, max_agents: int = 32) -> FloatArray:
    """The BEV agent table ``(N_A, 7)``, nearest agents first, at most ``max_agents`` rows.

    Columns are :data:`AGENT_TABLE_COLUMNS` in the ego frame.
    """
    if isinstance(max_agents, bool) or not (isinstance(max_agents, int) and max_agents >= 0):
        raise ValidationError(f"agent_table: max_agents must be an integer >= 0, not {max_agents}")
    ag = scene.agents
    if ag.n == 0:
        return np.zeros((0, 7))
    xy = to_ego_frame(scene, ag.boxes[:, : BoxIdx.Y + 1])
    yaw = np.asarray(wrap(ag.boxes[:, BoxIdx.YAW] - scene.ego.state[StateIdx.YAW]))
    table = np.column_stack(
        [ag.ids.astype(np.float64), ag.kinds, xy, yaw, ag.velocity, ag.boxes[:, BoxIdx.LENGTH]]
    )
    order = np.lexsort((ag.ids, np.linalg.norm(xy, axis=1)))[:max_agents]
    return table[order]


def wrap(a: FloatArray) -> FloatArray:
    """Wrap angles [rad] to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)


def _kind_name(k: float) -> str:
    try:
        return AgentKind(int(k)).name.lower()
    except ValueError:
        return "unknown"


def format_agent_table(table: FloatArray) -> str:
    """The agent table as fixed-width text, one agent per line (header first)."""
    lines = ["id kind x y yaw v length"]
    for row in table:
        lines.append(
            f"{int(row[0])} {_kind_name(row[1])} {_f2(row[2])} {_f2(row[3])} {_yaw2(row[4])} "
            f"{_f2(row[5])} {_f2(row[6])}"
        )
    return "\n".join(lines)


def _fmt_limit(v: float) -> str:
    return "none" if not np.isfinite(v) else f"{v:.2f} m/s"


def build_text(scene: Scene, candidates: Candidates | None, max_agents: int = 32) -> str:
    """The prompt text: scene facts in the ego frame, the agent table, candidates, questions."""
    ego = scene.ego
    lane = ego_lane(scene)
    limit = scene.speed_limit if lane is None else min(scene.speed_limit, lane.speed_limit)
    lines = [
        "You are the slow, deliberate pathway of an automated-driving planner. Two images "
        "follow: image 1 is a bird's-eye view (ego green at the bottom centre facing up, lanes "
        "grey, agents coloured by kind, candidate trajectories as coloured lines); image 2 is "
        "the front view with the candidate waypoints as coloured dots.",
        "Frame: ego-relative, x forward [m], y left [m], yaw counter-clockwise from the ego "
        "heading [rad], speeds in m/s.",
        f"Time: {scene.t:.2f} s.",
        f"Ego: speed {ego.state[StateIdx.V]:.2f} m/s, acceleration {_accel_text(ego.accel)}, "
        f"length {ego.length:.2f} m, width {ego.width:.2f} m.",
    ]
    if lane is None:
        lines.append("Ego lane: unknown (off the lane map).")
    else:
        left = "none" if lane.left_neighbor is None else str(lane.left_neighbor)
        right = "none" if lane.right_neighbor is None else str(lane.right_neighbor)
        lines.append(
            f"Ego lane: {lane.id} (left neighbour lane: {left}, right neighbour lane: {right})."
        )
    lines.append(f"Speed limit: {_fmt_limit(limit)}.")
    if scene.stop_lines:
        lines.append("Stop lines (lane, distance ahead of the ego centre [m], light):")
        for sl in scene.stop_lines:
            mid = to_ego_frame(scene, sl.points.mean(axis=0))
            light = (
                "stop sign"
                if sl.light is None
                else f"traffic light {sl.light_id if sl.light_id is not None else '?'} "
                f"{sl.light.value}"
            )
            lines.append(f"- lane {sl.lane_id}, x {_f2(mid[0])}, y {_f2(mid[1])}, {light}")
    else:
        lines.append("Stop lines: none.")
    table = agent_table(scene, max_agents)
    lines.append(
        f"Agents ({table.shape[0]} x 7, nearest first; columns id, kind, x [m], y [m], "
        "yaw [rad], v [m/s], length [m]):"
    )
    lines.append(format_agent_table(table))
    if candidates is not None:
        lines.append("Candidate trajectories (index, source, end x [m], end y [m], end v [m/s]):")
        ends = to_ego_frame(scene, candidates.states[:, -1, : StateIdx.Y + 1])
        for i in range(candidates.k):
            lines.append(
                f"- {i} {candidates.source[i]} {_f2(ends[i, 0])} {_f2(ends[i, 1])} "
                f"{_f2(candidates.states[i, -1, StateIdx.V])}"
            )
    lines.append("Answer five questions:")
    lines.extend(FIVE_QUESTIONS)
    lines.append(ANSWER_FORMAT)
    return "\n".join(lines)


# --------------------------------------------------------------------------------------------
# BEV raster


@dataclass(frozen=True, slots=True)
class BevView:
    """Geometry of the BEV raster.

    Attributes:
        size: (width, height) [px].
        resolution: [m/px].
        ego_row: fraction of the height at which the ego centre sits (0 = top).
    """

    size: tuple[int, int] = (384, 384)
    resolution: float = 0.25
    ego_row: float = 0.75

    def __post_init__(self) -> None:
        w, h = self.size
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise ValidationError(f"bev_view.size: two integers > 0, got {self.size}")
        if not (np.isfinite(self.resolution) and self.resolution > 0.0):
            raise ValidationError(f"bev_view.resolution: must be > 0 [m/px], not {self.resolution}")
        if not 0.0 <= self.ego_row <= 1.0:
            raise ValidationError(f"bev_view.ego_row: must be in [0, 1], got {self.ego_row}")

    def to_pixels(self, xy_ego: FloatArray) -> FloatArray:
        """Ego-frame points ``(..., 2)`` [m] -> pixel (column, row) ``(..., 2)`` [px]."""
        w, h = self.size
        p = np.asarray(xy_ego, dtype=np.float64)
        col = 0.5 * w - p[..., 1] / self.resolution
        row = self.ego_row * h - p[..., 0] / self.resolution
        return np.stack([col, row], axis=-1)


def _box_corners(x: float, y: float, yaw: float, length: float, width: float) -> FloatArray:
    """``(4, 2)`` corners of an oriented box, counter-clockwise from front-left [m]."""
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array(
        [[0.5 * length, 0.5 * width], [-0.5 * length, 0.5 * width],
         [-0.5 * length, -0.5 * width], [0.5 * length, -0.5 * width]]
    )  # fmt: skip
    return local @ np.array([[c, s], [-s, c]]) + np.array([x, y])


def _px(points: FloatArray) -> NDArray[np.int32]:
    return np.round(points).astype(np.int32).reshape(-1, 1, 2)


_PIXEL_LIMIT = 1e5  # [px] drawing coordinates are clipped to +-this (OpenCV's integer range)


def _clip_to_box(ua: FloatArray, ub: FloatArray, lim: float) -> tuple[FloatArray, FloatArray]:
    """Segments ``ua -> ub (M, 2)`` clipped to the square ``[-lim, lim]^2`` (Liang-Barsky):
    the kept part of each segment on the same line (clipping u and v apart moved endpoints off
    it); segments entirely outside are dropped."""
    d = ub - ua
    t0 = np.zeros(ua.shape[0])
    t1 = np.ones(ua.shape[0])
    keep = np.ones(ua.shape[0], dtype=bool)
    for axis in range(2):
        for p, q in ((-d[:, axis], ua[:, axis] + lim), (d[:, axis], lim - ua[:, axis])):
            parallel = p == 0.0
            keep &= ~(parallel & (q < 0.0))
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
            t0 = np.where(~parallel & (p < 0.0), np.maximum(t0, r), t0)
            t1 = np.where(~parallel & (p > 0.0), np.minimum(t1, r), t1)
    keep &= t0 <= t1
    a = ua + t0[:, None] * d
    b = ua + t1[:, None] * d
    return a[keep], b[keep]


def _clip_polygon_to_box(poly: FloatArray, lim: float) -> FloatArray:
    """A polygon ``(P, 2)`` clipped to ``[-lim, lim]^2`` (Sutherland-Hodgman).

    A concave polygon (a curved lane) may come back with edges along the box's sides joining its
    parts; they lie at +-``lim``, far outside any image, so filling in the image is unchanged."""
    out = poly
    for axis in range(2):
        for sign in (1.0, -1.0):
            if out.shape[0] == 0:
                return out
            inside = sign * out[:, axis] <= lim
            nxt = np.roll(out, -1, axis=0)
            nxt_in = np.roll(inside, -1)
            pts = []
            for p, q, pi, qi in zip(out, nxt, inside, nxt_in, strict=True):
                if pi:
                    pts.append(p)
                if pi != qi:
                    t = (sign * lim - p[axis]) / (q[axis] - p[axis])
                    pts.append(p + t * (q - p))
            out = np.array(pts).reshape(-1, 2)
    return out


def _inside_limit(points: FloatArray) -> bool:
    return bool(np.all(np.abs(points) <= _PIXEL_LIMIT))


def _draw_polyline(
    img: ImageArray, points: FloatArray, colour: tuple[int, int, int], thickness: int
) -> None:
    """Draw a pixel polyline ``(P, 2)`` [px] anti-aliased.

    Points beyond +-``_PIXEL_LIMIT`` (geometry far away: int32 would overflow) are not clamped
    one by one, which would bend the visible part: each segment is clipped to the limit on its
    own line, and segments wholly outside are left out.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if _inside_limit(p):
        cv2.polylines(img, [_px(p)], False, colour, thickness, cv2.LINE_AA)
        return
    a, b = _clip_to_box(p[:-1], p[1:], _PIXEL_LIMIT)
    if a.shape[0]:
        segs = np.round(np.stack([a, b], axis=1)).astype(np.int32)  # (M, 2, 2)
        cv2.polylines(img, list(segs.reshape(-1, 2, 1, 2)), False, colour, thickness, cv2.LINE_AA)


def _fill_polygon(img: ImageArray, points: FloatArray, colour: tuple[int, int, int]) -> None:
    """Fill a pixel polygon ``(P, 2)`` [px], clipped to +-``_PIXEL_LIMIT`` where it reaches out."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if not _inside_limit(p):
        p = _clip_polygon_to_box(p, _PIXEL_LIMIT)
        if p.shape[0] < 3:
            return
    cv2.fillPoly(img, [_px(p)], colour)


def _draw_segment(
    img: ImageArray, pa: FloatArray, pb: FloatArray, colour: tuple[int, int, int]
) -> None:
    """A thin line ``pa -> pb`` [px], clipped on its line to +-``_PIXEL_LIMIT``."""
    a, b = np.asarray(pa, dtype=np.float64)[None], np.asarray(pb, dtype=np.float64)[None]
    if not (_inside_limit(a) and _inside_limit(b)):
        a, b = _clip_to_box(a, b, _PIXEL_LIMIT)
        if a.shape[0] == 0:
            return
    cv2.line(img, tuple(_px(a)[0, 0]), tuple(_px(b)[0, 0]), colour, 1)


def _f2(x: float) -> str:
    """``x`` with two decimals, never ``-0.00`` (float noise around 0 must not change the
    prompt's text, nor so its hash)."""
    return f"{round(float(x), 2) + 0.0:.2f}"


def _yaw2(a: float) -> str:
    """A yaw [rad] with two decimals, wrapped to (-pi, pi] first; a value that rounds to -3.14
    prints as 3.14: pi - eps and -pi + eps are the same heading and must not change the
    prompt's text, nor so its hash (the printed range is [-3.13, 3.14])."""
    r = round(float(wrap(np.array(float(a)))), 2)
    return _f2(3.14 if r <= -3.14 else r)


def _bgr(c: tuple[int, int, int]) -> tuple[int, int, int]:
    # Images stay RGB; OpenCV only sees colours, so drawing with RGB tuples keeps RGB order.
    return (int(c[0]), int(c[1]), int(c[2]))


def render_bev(
    scene: Scene, candidates: Candidates | None = None, view: BevView | None = None
) -> ImageArray:
    """Render the BEV raster.

    Args:
        scene: the scene.
        candidates: ``(K, T+1, 4)`` trajectories to draw, or None.
        view: raster geometry (default :class:`BevView`).

    Returns:
        ``(H, W, 3) uint8`` RGB image, ego at ``view.ego_row`` facing up.
    """
    view = view or BevView()
    w, h = view.size
    img = np.full((h, w, 3), 30, dtype=np.uint8)
    for lane in scene.lanes:
        poly = np.concatenate([lane.left, lane.right[::-1]], axis=0)
        _fill_polygon(img, view.to_pixels(to_ego_frame(scene, poly)), (55, 55, 55))
    for lane in scene.lanes:
        for bound in (lane.left, lane.right):
            pts = view.to_pixels(to_ego_frame(scene, bound))
            _draw_polyline(img, pts, _bgr(LANE_COLOUR), 1)
        pts = view.to_pixels(to_ego_frame(scene, lane.centerline))
        _draw_polyline(img, pts, _bgr(CENTRE_COLOUR), 1)
    for sl in scene.stop_lines:
        pts = view.to_pixels(to_ego_frame(scene, sl.points))
        _draw_polyline(img, pts, _bgr(LIGHT_COLOURS[sl.light]), 2)
    ag = scene.agents
    # larger footprints first, ties by id: a pedestrian is never hidden under a car, and the
    # image does not depend on the order of the agent arrays
    area = ag.boxes[:, BoxIdx.LENGTH] * ag.boxes[:, BoxIdx.WIDTH]
    for i in np.lexsort((ag.ids, -area)):
        b = ag.boxes[i]
        corners = to_ego_frame(scene, _box_corners(*(float(v) for v in b)))
        pix = view.to_pixels(corners)
        colour = KIND_COLOURS.get(AgentKind(int(ag.kinds[i])), KIND_COLOURS[AgentKind.UNKNOWN])
        _fill_polygon(img, pix, _bgr(colour))
        # the front edge in white shows the heading
        _draw_segment(img, pix[3], pix[0], (255, 255, 255))
    if candidates is not None:
        for k in range(candidates.k):
            pts = view.to_pixels(to_ego_frame(scene, candidates.states[k, :, : StateIdx.Y + 1]))
            colour = CANDIDATE_PALETTE[k % len(CANDIDATE_PALETTE)]
            _draw_polyline(img, pts, _bgr(colour), 1)
    ego = scene.ego
    corners = _box_corners(0.0, 0.0, 0.0, ego.length, ego.width)
    pix = view.to_pixels(corners)
    cv2.fillPoly(img, [_px(pix)], _bgr(EGO_COLOUR))
    cv2.line(img, tuple(_px(pix[3])[0, 0]), tuple(_px(pix[0])[0, 0]), (255, 255, 255), 1)
    return img


# --------------------------------------------------------------------------------------------
# front view


def _clip_segments(cam: FloatArray, near: float) -> tuple[FloatArray, FloatArray]:
    """Clip a camera-frame polyline ``(P, 3)`` to ``z >= near``; returns segment ends (M, 3)."""
    a, b = cam[:-1], cam[1:]
    keep = (a[:, 2] >= near) | (b[:, 2] >= near)
    a, b = a[keep].copy(), b[keep].copy()
    for p, q in ((a, b), (b, a)):
        bad = p[:, 2] < near
        if np.any(bad):
            t = (near - p[bad, 2]) / (q[bad, 2] - p[bad, 2])
            p[bad] = p[bad] + t[:, None] * (q[bad] - p[bad])
    return a, b


def _draw_ground_polyline(
    img: ImageArray,
    camera: Camera,
    pts_ego: FloatArray,
    colour: tuple[int, int, int],
    thickness: int = 1,
    near: float = 0.5,
) -> None:
    if pts_ego.shape[0] < 2:
        return
    p3 = np.column_stack([pts_ego, np.zeros(pts_ego.shape[0])])
    a, b = _clip_segments(camera.to_camera(p3), near)
    if a.shape[0] == 0:
        return
    k = camera.intrinsics
    ua = (a @ k.T)[:, :2] / a[:, 2:3]
    ub = (b @ k.T)[:, :2] / b[:, 2:3]
    ua, ub = _clip_to_box(ua, ub, _PIXEL_LIMIT)
    if ua.shape[0] == 0:
        return
    segs = np.round(np.stack([ua, ub], axis=1)).astype(np.int32)  # (M, 2, 2)
    cv2.polylines(img, list(segs.reshape(-1, 2, 1, 2)), False, colour, thickness, cv2.LINE_AA)


def render_front_view(scene: Scene, camera: Camera, max_range: float = 120.0) -> ImageArray:
    """Render a synthetic front view of the scene (no waypoints).

    Args:
        scene: the scene.
        camera: the pinhole camera.
        max_range: [m] ground grid and lanes are drawn up to this distance ahead.

    Returns:
        ``(H, W, 3) uint8`` RGB image of ``camera.image_size``.
    """
    w, h = camera.image_size
    img = np.empty((h, w, 3), dtype=np.uint8)
    img[:] = (135, 190, 235)
    # the horizon is where the ground plane meets infinity straight ahead
    far = camera.to_camera(np.array([[1e6, 0.0, 0.0]]))[0]
    horizon = int(np.clip((camera.intrinsics @ far)[1] / far[2], 0, h))
    img[horizon:] = (95, 100, 95)
    grid = (120, 125, 120)
    # ground lines are straight in a pinhole image: two points each suffice
    for x in np.arange(5.0, max_range + 1e-9, 5.0):
        _draw_ground_polyline(img, camera, np.array([[x, -30.0], [x, 30.0]]), grid)
    for y in np.arange(-30.0, 30.0 + 1e-9, 5.0):
        _draw_ground_polyline(img, camera, np.array([[0.0, y], [max_range, y]]), grid)
    for lane in scene.lanes:
        for bound in (lane.left, lane.right):
            _draw_ground_polyline(img, camera, to_ego_frame(scene, bound), (235, 235, 235), 2)
    for sl in scene.stop_lines:
        pts = to_ego_frame(scene, sl.points)
        _draw_ground_polyline(img, camera, pts, _bgr(LIGHT_COLOURS[sl.light]), 3)
    ag = scene.agents
    if ag.n:
        xy = to_ego_frame(scene, ag.boxes[:, : BoxIdx.Y + 1])
        # far to near; equal distances by id, so that the image does not depend on the
        # order of the agent arrays
        order = np.lexsort((ag.ids, -np.linalg.norm(xy, axis=1)))
        for i in order:
            _draw_cuboid(img, camera, scene, i)
    return img


def _draw_cuboid(img: ImageArray, camera: Camera, scene: Scene, i: int) -> None:
    ag = scene.agents
    kind = AgentKind(int(ag.kinds[i]))
    base = to_ego_frame(scene, _box_corners(*(float(v) for v in ag.boxes[i])))
    height = KIND_HEIGHTS.get(kind, 1.5)
    corners = np.concatenate(
        [np.column_stack([base, np.zeros(4)]), np.column_stack([base, np.full(4, height)])]
    )
    cam = camera.to_camera(corners)
    # the box's edges clipped to the near plane: an agent beside the ego (partly behind the
    # camera) shows its part in front of it, only one wholly behind it is not drawn
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4)]
    edges += [(j, j + 4) for j in range(4)]
    ia, ib = np.array(edges).T
    a, b = [], []
    for j0, j1 in zip(ia, ib, strict=True):
        ea, eb = _clip_segments(cam[[j0, j1]], 0.5)
        a.append(ea)
        b.append(eb)
    ca, cb = np.concatenate(a), np.concatenate(b)
    if ca.shape[0] == 0:
        return  # wholly behind the camera
    k = camera.intrinsics
    ua = (ca @ k.T)[:, :2] / ca[:, 2:3]
    ub = (cb @ k.T)[:, :2] / cb[:, 2:3]
    w, h = camera.image_size
    uv = np.concatenate([ua, ub])
    if uv[:, 0].max() < 0 or uv[:, 0].min() >= w or uv[:, 1].max() < 0 or uv[:, 1].min() >= h:
        return
    colour = KIND_COLOURS.get(kind, KIND_COLOURS[AgentKind.UNKNOWN])
    hull = cv2.convexHull(uv.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    hull = _clip_polygon_to_box(hull, _PIXEL_LIMIT)
    if hull.shape[0] >= 3:
        cv2.fillConvexPoly(img, np.round(hull).astype(np.int32), _bgr(colour), cv2.LINE_AA)
    dark = tuple(int(0.5 * c) for c in colour)
    ua, ub = _clip_to_box(ua, ub, _PIXEL_LIMIT)
    for pa, pb in zip(np.round(ua).astype(int), np.round(ub).astype(int), strict=True):
        cv2.line(img, (int(pa[0]), int(pa[1])), (int(pb[0]), int(pb[1])), dark, 1)


def draw_waypoints(
    image: ImageArray, scene: Scene, candidates: Candidates, camera: Camera, radius: int = 3
) -> ImageArray:
    """Project every candidate's waypoints (on the ground) onto ``image`` and draw them.

    Args:
        image: ``(H, W, 3) uint8`` RGB image of ``camera.image_size``; not modified.
        scene: the scene (gives the ego pose).
        candidates: ``(K, T+1, 4)`` trajectories in the scene frame.
        camera: the pinhole camera.
        radius: [px] dot radius.

    Returns:
        A copy of ``image`` with one colour per candidate and its index at its last visible dot.
    """
    w, h = camera.image_size
    if image.shape != (h, w, 3):
        raise ValidationError(f"front image: expected shape {(h, w, 3)}, got {image.shape}")
    out = np.array(image, dtype=np.uint8, copy=True)
    for k in range(candidates.k):
        xy = to_ego_frame(scene, candidates.states[k, 1:, : StateIdx.Y + 1])
        uv, valid = camera.project(np.column_stack([xy, np.zeros(xy.shape[0])]))
        colour = _bgr(CANDIDATE_PALETTE[k % len(CANDIDATE_PALETTE)])
        pts = np.round(uv[valid]).astype(int)
        for p in pts:
            cv2.circle(out, (int(p[0]), int(p[1])), radius, colour, -1, cv2.LINE_AA)
        if pts.shape[0]:
            org = (int(pts[-1, 0]) + 4, int(pts[-1, 1]) - 4)
            cv2.putText(out, str(k), org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return out


def project_waypoints(scene: Scene, candidates: Candidates, camera: Camera) -> FloatArray:
    """Pixel coordinates ``(K, T, 2)`` of the waypoints ``states[:, 1:]``; NaN where invisible."""
    out = np.full((candidates.k, candidates.horizon, 2), np.nan)
    for k in range(candidates.k):
        xy = to_ego_frame(scene, candidates.states[k, 1:, : StateIdx.Y + 1])
        uv, valid = camera.project(np.column_stack([xy, np.zeros(xy.shape[0])]))
        out[k, valid] = uv[valid]
    return out


# --------------------------------------------------------------------------------------------
# assembly


def build_prompt(
    scene: Scene,
    candidates: Candidates | None,
    camera: Camera | None = None,
    front_image: ImageArray | None = None,
    bev_view: BevView | None = None,
    max_agents: int = 32,
) -> Prompt:
    """Build the text, BEV and visual prompt of one request.

    Args:
        scene: the cycle's scene snapshot.
        candidates: ``(K, T+1, 4)`` candidate trajectories, or None.
        camera: pinhole camera (default :meth:`Camera.default`).
        front_image: ``(H, W, 3) uint8`` RGB camera image matching ``camera.image_size``; when
            None a synthetic front view is rendered.
        bev_view: BEV raster geometry (default :class:`BevView`).
        max_agents: rows of the agent table at most.

    Returns:
        The :class:`Prompt` with its stable hash.
    """
    camera = camera or Camera.default()
    text = build_text(scene, candidates, max_agents)
    bev = render_bev(scene, candidates, bev_view)
    if front_image is not None:
        front_image = np.asarray(front_image)
        w, h = camera.image_size
        if front_image.shape != (h, w, 3) or front_image.dtype != np.uint8:
            raise ValidationError(
                f"build_prompt: the front image must be ({h}, {w}, 3) uint8 RGB (camera image "
                f"size), got {front_image.shape} {front_image.dtype}"
            )
    front = render_front_view(scene, camera) if front_image is None else front_image
    if candidates is not None:
        front = draw_waypoints(front, scene, candidates, camera)
    else:
        front = np.array(front, dtype=np.uint8, copy=True)
    bev.setflags(write=False)
    front.setflags(write=False)
    table = agent_table(scene, max_agents)
    table.setflags(write=False)
    return Prompt(
        text=text,
        bev_image=bev,
        front_image=front,
        hash=prompt_hash(text, bev, front),
        agent_table=table,
    )


def encode_png(image: ImageArray) -> bytes:
    """PNG bytes of an RGB ``(H, W, 3) uint8`` image.

    Raises:
        ValidationError: (a ValueError) for anything else (grey, RGBA, float, uint16, empty):
            the prompt images are RGB uint8, and the caller converts others itself.
    """
    arr = np.asarray(image)
    if not (arr.ndim == 3 and arr.shape[2] == 3 and arr.dtype == np.uint8 and arr.size > 0):
        raise ValidationError(
            f"encode_png: expected an RGB (H, W, 3) uint8 image with H, W > 0, got "
            f"{arr.shape} {arr.dtype}"
        )
    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("cv2.imencode failed to write a PNG")
    return bytes(buf.tobytes())


def save_prompt_images(
    prompt: Prompt, directory: str | Path, stem: str = "prompt"
) -> tuple[Path, Path]:
    """Write ``<stem>_bev.png``, ``<stem>_front.png`` and ``<stem>.txt`` into ``directory``.

    Returns:
        Paths of the BEV and front images.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    bev_path = d / f"{stem}_bev.png"
    front_path = d / f"{stem}_front.png"
    bev_path.write_bytes(encode_png(prompt.bev_image))
    front_path.write_bytes(encode_png(prompt.front_image))
    (d / f"{stem}.txt").write_text(prompt.text + "\n", encoding="utf-8")
    return bev_path, front_path


def _accel_text(accel: float | None) -> str:
    return "unknown" if accel is None else f"{accel:.2f} m/s^2"


__all__ = [
    "AGENT_TABLE_COLUMNS",
    "BevView",
    "Camera",
    "FIVE_QUESTIONS",
    "Prompt",
    "agent_table",
    "build_prompt",
    "build_text",
    "draw_waypoints",
    "encode_png",
    "project_waypoints",
    "prompt_hash",
    "render_bev",
    "render_front_view",
    "save_prompt_images",
]
