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

_FCL_HEIGHT = 100.0  # [m] tall prisms so fcl never separates boxes along z
_FCL_TAG_DZ = 0.01  # [m] z offset per object tag (identifies pairs in the callback)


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
    return ego, agents, valid


def _sat_overlap(ego: FloatArray, agents: FloatArray) -> FloatArray:
    """Minimum SAT overlap ``(K, T, M)`` [m] over the 4 box axes (> 0 iff the boxes intersect).

    For two rectangles the minimum overlap over the four edge normals is the exact penetration
    depth (the minimum translation distance).
    """
    e = ego[:, :, None, :]  # (K, T, 1, 5)
    a = agents[None]  # (1, T, M, 5)
    dx = a[..., 0] - e[..., 0]
    dy = a[..., 1] - e[..., 1]
    ce, se = np.cos(e[..., 2]), np.sin(e[..., 2])
    ca, sa = np.cos(a[..., 2]), np.sin(a[..., 2])
    hle, hwe = 0.5 * e[..., 3], 0.5 * e[..., 4]
    hla, hwa = 0.5 * a[..., 3], 0.5 * a[..., 4]
    # cos/sin of the relative heading give every |axis_i . axis_j| term
    cr = np.abs(ce * ca + se * sa)
    sr = np.abs(se * ca - ce * sa)
    # ego axes
    o1 = hle + hla * cr + hwa * sr - np.abs(ce * dx + se * dy)
    o2 = hwe + hla * sr + hwa * cr - np.abs(-se * dx + ce * dy)
    # agent axes
    o3 = hla + hle * cr + hwe * sr - np.abs(ca * dx + sa * dy)
    o4 = hwa + hle * sr + hwe * cr - np.abs(-sa * dx + ca * dy)
    return np.minimum(np.minimum(o1, o2), np.minimum(o3, o4))


def _point_box_dist(pts: FloatArray, boxes: FloatArray) -> FloatArray:
    """Distance ``(..., 4)`` from points ``(..., 4, 2)`` to the boxes ``(..., 5)`` (0 inside)."""
    c, s = np.cos(boxes[..., 2, None]), np.sin(boxes[..., 2, None])
    dx = pts[..., 0] - boxes[..., 0, None]
    dy = pts[..., 1] - boxes[..., 1, None]
    ex = np.maximum(np.abs(c * dx + s * dy) - 0.5 * boxes[..., 3, None], 0.0)
    ey = np.maximum(np.abs(-s * dx + c * dy) - 0.5 * boxes[..., 4, None], 0.0)
    return np.hypot(ex, ey)


def _separation(ego: FloatArray, agents: FloatArray) -> FloatArray:
    """Euclidean distance ``(K, T, M)`` between separated boxes.

    For two disjoint convex polygons the closest pair always involves a vertex of one of them,
    so the minimum over the 8 vertex-to-box distances is exact.
    """
    e = np.broadcast_to(ego[:, :, None, :], (*ego.shape[:2], agents.shape[1], 5))
    a = np.broadcast_to(agents[None], e.shape)
    d1 = _point_box_dist(box_corners(e), a).min(axis=-1)
    d2 = _point_box_dist(box_corners(a), e).min(axis=-1)
    return np.minimum(d1, d2)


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
        ``(K, T, M)`` bool; touching boxes (zero overlap) and invalid agents are False.
    """
    ego, agents, valid = _check(ego, agents, valid)
    if backend == "numpy":
        return (_sat_overlap(ego, agents) > 0.0) & valid[None]
    if backend == "fcl":
        return _fcl_collide(ego, agents, valid)
    raise ValueError(f"backend must be 'numpy' or 'fcl', got {backend!r}")


def signed_distance(
    ego: FloatArray, agents: FloatArray, valid: BoolArray, backend: str = "numpy"
) -> FloatArray:
    """Signed distance ``(K, T, M)`` [m] between ego and agent boxes at the same step.

    Positive: the gap between separated boxes (exact). Negative: minus the penetration depth
    (the shortest translation that separates them, exact for rectangles). Invalid agents: +inf.

    Args:
        ego: ``(K, T, 5)``; agents: ``(T, M, 5)``; valid: ``(T, M)``; backend as in
            :func:`boxes_collide`.
    """
    ego, agents, valid = _check(ego, agents, valid)
    if backend == "numpy":
        overlap = _sat_overlap(ego, agents)
        out = np.where(overlap > 0.0, -overlap, _separation(ego, agents))
        return np.where(valid[None], out, np.inf)
    if backend == "fcl":
        return _fcl_distance(ego, agents, valid)
    raise ValueError(f"backend must be 'numpy' or 'fcl', got {backend!r}")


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
        if idx.size == 0:
            continue
        m_agents = fcl.DynamicAABBTreeCollisionManager()
        m_agents.registerObjects([_fcl_object(agents[t, m], int(m) + 1) for m in idx])
        m_agents.setup()
        m_ego = fcl.DynamicAABBTreeCollisionManager()
        m_ego.registerObjects([_fcl_object(ego[k, t], -(k + 1)) for k in range(k_n)])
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
    req = fcl.DistanceRequest(enable_signed_distance=True)
    for t in range(t_n):
        idx = np.flatnonzero(valid[t])
        agent_objs = [_fcl_object(agents[t, m], 0) for m in idx]
        for k in range(k_n):
            eo = _fcl_object(ego[k, t], 0)
            for m, ao in zip(idx, agent_objs, strict=True):
                out[k, t, m] = fcl.distance(eo, ao, req, fcl.DistanceResult())
    return out
