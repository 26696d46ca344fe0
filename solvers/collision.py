"""Oriented-box collision and signed distance, ego candidates vs predicted agents.

Boxes are ``(..., 5)`` = x [m], y [m] (centre), yaw [rad], length [m], width [m]. Two back ends
with the same functions: ``"numpy"`` (vectorised separating-axis test over K x T x M, the hot
path) and ``"fcl"`` (python-fcl: a dynamic AABB-tree broad-phase manager per time step, narrow
phase per candidate pair; boxes are extruded to 3-D prisms of height ``_FCL_HEIGHT``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
BoxParts = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
"""x [m], y [m], yaw [rad], length [m], width [m] of boxes as separate arrays that broadcast."""

_FCL_HEIGHT = 100.0  # [m] tall prisms so fcl never separates boxes along z
_FCL_TAG_DZ = 0.01  # [m] z offset per object tag (identifies pairs in the callback)


def state_boxes(states: FloatArray, length: float, width: float, margin: float = 0.0) -> FloatArray:
    """Boxes ``(..., 5)`` of vehicles at centre states ``(..., >= 3)`` (x [m], y [m], yaw [rad],
    ...), all ``length`` x ``width`` [m], each side moved out by ``margin`` [m]."""
    states = np.asarray(states, dtype=np.float64)
    if states.ndim < 1 or states.shape[-1] < 3:
        raise ValueError(f"states must have shape (..., >= 3), got {states.shape}")
    boxes = np.empty((*states.shape[:-1], 5))
    boxes[..., :3] = states[..., :3]
    boxes[..., 3] = length + 2.0 * margin
    boxes[..., 4] = width + 2.0 * margin
    return boxes


def box_corners(boxes: FloatArray) -> FloatArray:
    """Corners ``(..., 4, 2)`` [m] of boxes ``(..., 5)``, counter-clockwise from front-left."""
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.shape[-1] != 5:
        raise ValueError(f"boxes must have shape (..., 5), got {boxes.shape}")
    c, s = np.cos(boxes[..., 2]), np.sin(boxes[..., 2])
    hl, hw = 0.5 * boxes[..., 3], 0.5 * boxes[..., 4]
    sign_l = np.array([1.0, -1.0, -1.0, 1.0])
    sign_w = np.array([1.0, 1.0, -1.0, -1.0])
    lx = sign_l * hl[..., None]
    ly = sign_w * hw[..., None]
    x = boxes[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = boxes[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return np.stack((x, y), axis=-1)


def _check(ego: FloatArray, agents: FloatArray, valid: BoolArray) -> tuple[Any, Any, Any]:
    ego = np.asarray(ego, dtype=np.float64)
    agents = np.asarray(agents, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if ego.ndim != 3 or ego.shape[-1] != 5:
        raise ValueError(f"ego must have shape (K, T, 5), got {ego.shape}")
    if agents.ndim != 3 or agents.shape[-1] != 5:
        raise ValueError(f"agents must have shape (T, M, 5), got {agents.shape}")
    if agents.shape[0] != ego.shape[1]:
        raise ValueError(f"agents has T={agents.shape[0]} steps, ego has T={ego.shape[1]}")
    if valid.shape != agents.shape[:2]:
        raise ValueError(f"valid must have shape {agents.shape[:2]}, got {valid.shape}")
    if np.any(ego[..., 3:5] < 0.0):
        raise ValueError("ego boxes must have length and width >= 0")
    shown = agents[valid]  # (the boxes of the agents that exist)
    if not np.all(np.isfinite(shown)):
        raise ValueError("agents must be finite where valid (an invalid agent may hold NaN)")
    if np.any(shown[:, 3:5] < 0.0):
        raise ValueError("agent boxes must have length and width >= 0")
    return ego, agents, valid


def _parts(boxes: FloatArray) -> BoxParts:
    """The five columns of boxes ``(..., 5)`` (views)."""
    return (boxes[..., 0], boxes[..., 1], boxes[..., 2], boxes[..., 3], boxes[..., 4])


def _frames(box: BoxParts) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """cos and sin of the heading, half length and half width of boxes."""
    yaw = box[2]
    return np.cos(yaw), np.sin(yaw), 0.5 * box[3], 0.5 * box[4]


def _box_pair_distance(ego: BoxParts, agents: BoxParts, separation: bool) -> FloatArray:
    """SAT overlap or signed distance [m] of ego and agent boxes, given by parts that broadcast.

    Everything is computed at the shape of the parts it depends on: the trigonometry once per
    box, not per pair (with ``ego`` parts ``(K, T, 1)`` and ``agents`` parts ``(1, T, M)``
    that is K*T + T*M cos/sin instead of 2 K*T*M), the relative rotation and the extents once
    per pair of headings and sizes (``(U, 1)`` headings with ``(U, S)`` centres: once per U).

    Overlap (``separation=False``): the minimum over the 4 box axes of the SAT overlap (> 0 iff
    the boxes intersect); for two rectangles it is the exact penetration depth (the minimum
    translation distance). Signed distance (``separation=True``): minus the overlap where it is
    > 0, else the gap. For two disjoint convex polygons the closest pair always involves a
    vertex of one of them, so the minimum over the 8 vertex-to-box distances is exact.
    """
    ce, se, hle, hwe = _frames(ego)
    ca, sa, hla, hwa = _frames(agents)
    dx = agents[0] - ego[0]
    dy = agents[1] - ego[1]
    crs = ce * ca + se * sa  # cos(yaw_agent - yaw_ego)
    srs = ce * sa - se * ca  # sin(yaw_agent - yaw_ego)
    # the agent's centre in the ego frame, and minus the ego's centre in the agent frame
    px = ce * dx + se * dy
    py = ce * dy - se * dx
    qx = ca * dx + sa * dy
    qy = ca * dy - sa * dx
    # |cos| and |sin| of the relative heading give every |axis_i . axis_j| term
    cr = np.abs(crs)
    sr = np.abs(srs)
    # ego axes
    o1 = hle + hla * cr + hwa * sr - np.abs(px)
    o2 = hwe + hla * sr + hwa * cr - np.abs(py)
    # agent axes
    o3 = hla + hle * cr + hwe * sr - np.abs(qx)
    o4 = hwa + hle * sr + hwe * cr - np.abs(qy)
    np.minimum(o1, o2, out=o1)
    np.minimum(o3, o4, out=o3)
    overlap = np.minimum(o1, o3, out=o1)
    if not separation:
        return overlap
    # Corners, as (8, ...) rows: the agent's in the ego frame, p +- (u + w) and p +- (u - w)
    # with its half axes u = hla (cos, sin), w = hwa (-sin, cos) of the relative heading; then
    # the ego's in the agent frame, reflected through its centre (a box is symmetric), with
    # u' = hle (cos, -sin), w' = hwe (sin, cos).
    hla_c, hla_s, hwa_c, hwa_s = hla * crs, hla * srs, hwa * crs, hwa * srs
    hle_c, hle_s, hwe_c, hwe_s = hle * crs, hle * srs, hwe * crs, hwe * srs
    cx = np.empty((8, *overlap.shape))
    cy = np.empty((8, *overlap.shape))
    for i, (p_x, p_y, o_x, o_y) in enumerate(
        (
            (px, py, hla_c - hwa_s, hla_s + hwa_c),
            (px, py, hla_c + hwa_s, hla_s - hwa_c),
            (qx, qy, hle_c + hwe_s, hwe_c - hle_s),
            (qx, qy, hle_c - hwe_s, -hle_s - hwe_c),
        )
    ):
        np.add(p_x, o_x, out=cx[2 * i])
        np.subtract(p_x, o_x, out=cx[2 * i + 1])
        np.add(p_y, o_y, out=cy[2 * i])
        np.subtract(p_y, o_y, out=cy[2 * i + 1])
    # squared distance of each corner to the other box: max(|c| - half extent, 0) per axis
    np.abs(cx, out=cx)
    np.abs(cy, out=cy)
    cx[:4] -= hle
    cx[4:] -= hla
    cy[:4] -= hwe
    cy[4:] -= hwa
    np.maximum(cx, 0.0, out=cx)
    np.maximum(cy, 0.0, out=cy)
    cx *= cx
    cy *= cy
    cx += cy
    gap = np.sqrt(cx.min(axis=0))
    return np.where(overlap > 0.0, -overlap, gap)


def boxes_collide(
    ego: FloatArray, agents: FloatArray, valid: BoolArray, backend: str = "numpy"
) -> BoolArray:
    """Whether each ego box overlaps each agent box at the same step.

    Args:
        ego: ``(K, T, 5)`` ego boxes per candidate and step.
        agents: ``(T, M, 5)`` predicted agent boxes.
        valid: ``(T, M)`` which agent boxes exist.
        backend: ``"numpy"`` (separating-axis test) or ``"fcl"``.

    Returns:
        ``(K, T, M)`` bool; touching boxes (zero overlap) and invalid agents are False, and so
        is an ego box with a non-finite entry (a candidate that failed upstream hides no
        other candidate's collision).

    Raises:
        ValueError: on bad shapes, a negative length or width, or a non-finite box of an agent
            marked valid.
    """
    ego, agents, valid = _check(ego, agents, valid)
    if backend == "numpy":
        # broad phase (exact): boxes whose circumscribed circles do not overlap cannot overlap,
        # so the separating-axis test runs only on the pairs whose circles do
        r_e = 0.5 * np.hypot(ego[..., 3], ego[..., 4])  # (K, T)
        r_a = 0.5 * np.hypot(agents[..., 3], agents[..., 4])  # (T, M)
        out = np.zeros((ego.shape[0], *valid.shape), dtype=bool)
        if out.size == 0:  # no candidate, step or agent
            return out
        # first per step against the box around all candidates' circles: an agent whose circle
        # misses it at a step misses every candidate there
        # (fmin / fmax skip NaN: a candidate with NaN states must not hide the others' pairs)
        lo = np.fmin.reduce(ego[..., :2] - r_e[..., None], axis=0)  # (T, 2)
        hi = np.fmax.reduce(ego[..., :2] + r_e[..., None], axis=0)
        gap = np.maximum(lo[:, None] - agents[..., :2], agents[..., :2] - hi[:, None])
        np.maximum(gap, 0.0, out=gap)
        # (<=, as below: a point agent, r_a = 0, inside that box is near; the narrow phase
        # decides touching pairs)
        near = valid & (gap[..., 0] ** 2 + gap[..., 1] ** 2 <= r_a**2)  # (T, M)
        t_n, m_n = np.nonzero(near)
        if t_n.size == 0:
            return out
        dx = agents[t_n, m_n, 0][None] - ego[:, t_n, 0]  # (K, P) for the P near pairs
        dy = agents[t_n, m_n, 1][None] - ego[:, t_n, 1]
        reach = r_e[:, t_n] + r_a[t_n, m_n][None]
        dx *= dx
        dy *= dy
        dx += dy
        reach *= reach
        k_i, p_i = np.nonzero(dx <= reach)
        if k_i.size:
            t_i, m_i = t_n[p_i], m_n[p_i]
            overlap = _box_pair_distance(_parts(ego[k_i, t_i]), _parts(agents[t_i, m_i]), False)
            out[k_i, t_i, m_i] = overlap > 0.0
        return out
    if backend == "fcl":
        return _fcl_collide(ego, agents, valid)
    raise ValueError(f"backend must be 'numpy' or 'fcl', got {backend!r}")


def signed_distance(
    ego: FloatArray, agents: FloatArray, valid: BoolArray, backend: str = "numpy"
) -> FloatArray:
    """Signed distance ``(K, T, M)`` [m] between ego and agent boxes at the same step.

    Positive: the gap between separated boxes (exact). Negative: minus the penetration depth
    (the shortest translation that separates them, exact for rectangles). Invalid agents: +inf;
    an ego box with a non-finite entry: NaN. Raises as :func:`boxes_collide`.

    Args:
        ego: ``(K, T, 5)``; agents: ``(T, M, 5)``; valid: ``(T, M)``; backend as in
            :func:`boxes_collide`.
    """
    ego, agents, valid = _check(ego, agents, valid)
    if backend == "numpy":
        out = _box_pair_distance(_parts(ego[:, :, None]), _parts(agents[None]), True)
        return np.where(valid[None], out, np.inf)
    if backend == "fcl":
        return _fcl_distance(ego, agents, valid)
    raise ValueError(f"backend must be 'numpy' or 'fcl', got {backend!r}")


def box_signed_distance(ego: BoxParts, agents: BoxParts) -> FloatArray:
    """Signed distance [m] of boxes given by parts, for callers with a broad phase of their own.

    The same value as :func:`signed_distance` (numpy back end) for each pair, at the broadcast
    shape of all ten parts; validity is the caller's business. Each per-box or per-pair
    quantity is computed at the shape of the parts it depends on, so give parts that do not
    vary along an axis a length-1 axis there: e.g. one heading and size per pair ``(U, 1)``
    with ``(U, S)`` sampled centres.

    Args:
        ego: ``(x, y, yaw, length, width)`` of the ego boxes [m, m, rad, m, m].
        agents: the same for the agent boxes; all parts broadcast together.
    """
    if len(ego) != 5 or len(agents) != 5:
        raise ValueError("ego and agents must each be 5 parts: x, y, yaw, length, width")
    return _box_pair_distance(_as_float(ego), _as_float(agents), True)


def _as_float(parts: BoxParts) -> BoxParts:
    x, y, yaw, length, width = (np.asarray(p, dtype=np.float64) for p in parts)
    return x, y, yaw, length, width


# --------------------------------------------------------------------------- fcl back end


def _fcl_object(box: FloatArray, tag: int) -> Any:
    """A 3-D prism for ``box``; ``tag`` is encoded in the z translation (python-fcl hands new
    wrapper objects to callbacks, so object identity cannot be used to find the pair)."""
    import fcl

    c, s = np.cos(box[2]), np.sin(box[2])
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    geom = fcl.Box(float(box[3]), float(box[4]), _FCL_HEIGHT)
    pos = np.array([box[0], box[1], tag * _FCL_TAG_DZ])
    return fcl.CollisionObject(geom, fcl.Transform(rot, pos))


def _fcl_tag(obj: Any) -> int:
    return int(round(float(obj.getTranslation()[2]) / _FCL_TAG_DZ))


def _fcl_collide(ego: FloatArray, agents: FloatArray, valid: BoolArray) -> BoolArray:
    import fcl

    k_n, t_n, _ = ego.shape
    m_n = agents.shape[1]
    if max(k_n, m_n) * _FCL_TAG_DZ > 0.25 * _FCL_HEIGHT:
        raise ValueError("fcl back end: too many boxes for the z-tag encoding")
    out = np.zeros((k_n, t_n, m_n), dtype=bool)
    for t in range(t_n):
        idx = np.flatnonzero(valid[t])
        # (a candidate with a non-finite box collides with nothing, as in the numpy back end;
        # python-fcl must not see it: it can crash the process on NaN)
        ks = np.flatnonzero(np.all(np.isfinite(ego[:, t]), axis=1))
        if idx.size == 0 or ks.size == 0:
            continue
        m_agents = fcl.DynamicAABBTreeCollisionManager()
        m_agents.registerObjects([_fcl_object(agents[t, m], int(m) + 1) for m in idx])
        m_agents.setup()
        m_ego = fcl.DynamicAABBTreeCollisionManager()
        m_ego.registerObjects([_fcl_object(ego[k, t], -(int(k) + 1)) for k in ks])
        m_ego.setup()
        hits: list[tuple[int, int]] = []

        def callback(o1: Any, o2: Any, data: Any, hits: list[tuple[int, int]] = hits) -> bool:
            if fcl.collide(o1, o2, fcl.CollisionRequest(), fcl.CollisionResult()) > 0:
                hits.append((_fcl_tag(o1), _fcl_tag(o2)))
            return False

        m_ego.collide(m_agents, None, callback)
        for g1, g2 in hits:
            ke, ma = (g1, g2) if g1 < 0 else (g2, g1)
            out[-ke - 1, t, ma - 1] = True
    return out


def _fcl_distance(ego: FloatArray, agents: FloatArray, valid: BoolArray) -> FloatArray:
    import fcl

    k_n, t_n, _ = ego.shape
    out = np.full((k_n, t_n, agents.shape[1]), np.inf)
    # fcl's signed distance (GJK + EPA through libccd) throws a C++ std::logic_error on some
    # touching boxes, which python-fcl does not catch: the process aborted (round 28; fcl
    # issues #319, #390). So the depth of an overlapping pair comes from the box-box
    # collision test's contact (the exact SAT depth, as the numpy back end's), and the gap of
    # a separated one from the unsigned distance (0 for touching ones).
    col_req = fcl.CollisionRequest(enable_contact=True, num_max_contacts=1)
    req = fcl.DistanceRequest(enable_signed_distance=False)
    for t in range(t_n):
        idx = np.flatnonzero(valid[t])
        agent_objs = [_fcl_object(agents[t, m], 0) for m in idx]
        for k in range(k_n):
            if not np.all(np.isfinite(ego[k, t])):  # (NaN, as the numpy back end gives)
                out[k, t, idx] = np.nan
                continue
            eo = _fcl_object(ego[k, t], 0)
            for m, ao in zip(idx, agent_objs, strict=True):
                hit = fcl.CollisionResult()
                if fcl.collide(eo, ao, col_req, hit) > 0:
                    out[k, t, m] = -hit.contacts[0].penetration_depth
                else:  # (the unsigned distance is -1 for boxes in contact: touching ones)
                    out[k, t, m] = max(fcl.distance(eo, ao, req, fcl.DistanceResult()), 0.0)
    return out
