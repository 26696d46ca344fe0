"""The smoother's compiled QP data against the numpy formulations they replaced (round 23),
bit for bit: the rows on the centre position (corridor, stop line, keep-out, terminal box) and
the linear costs of tracking the references."""

from __future__ import annotations

import numpy as np
import pytest

from solvers.constraints import ConstraintSet, Corridor, JerkBounds, KeepOut, StopLine, Terminal
from solvers.dynamics import VehicleParams, centre_to_rear, ks_to_centre_state
from solvers.geometry import interp_along, project_to_polyline
from solvers.qp_smoother import QPSmoother, _disc_geometry, _keepout_kernel, stop_limit

P = VehicleParams()


def _position_rows_numpy(
    sm: QPSmoother, cs: ConstraintSet, ks0: np.ndarray, s_bar: np.ndarray
) -> dict[str, tuple[np.ndarray, ...]]:
    """The numpy formulation of ``QPSmoother._assemble``'s position rows before round 23."""
    cfg = sm.config
    k_n, t_n = s_bar.shape[0], s_bar.shape[1] - 1
    psi_s = s_bar[:, 1:, 2]
    rear_s = s_bar[:, 1:, :2]
    c_psi, s_psi = np.cos(psi_s), np.sin(psi_s)
    cen_s = rear_s + P.b * np.stack((c_psi, s_psi), axis=-1)
    dcen_x, dcen_y = P.b * -s_psi, P.b * c_psi

    def line_row(nx: np.ndarray, ny: np.ndarray, out: np.ndarray) -> np.ndarray:
        g = nx * dcen_x + ny * dcen_y
        for i, v in enumerate((nx, ny, g)):
            np.copyto(out[..., i], v.reshape(*v.shape, *(1,) * (out.ndim - 3)))
        const = nx * cen_s[..., 0] + ny * cen_s[..., 1]
        const -= nx * rear_s[..., 0] + ny * rear_s[..., 1]
        const -= g * psi_s
        return const

    out: dict[str, tuple[np.ndarray, ...]] = {}
    if cs.corridor is not None:
        vals = np.zeros((k_n, t_n, 2, 4))
        vals[..., 0, 3], vals[..., 1, 3] = 1.0, -1.0
        proj = project_to_polyline(cs.corridor.ref_xy, cen_s, cs.corridor.frame)
        c_lo = interp_along(cs.corridor.ref_xy, cs.corridor.right_offset, proj.s)
        c_hi = interp_along(cs.corridor.ref_xy, cs.corridor.left_offset, proj.s)
        nx, ny = proj.normal[..., 0], proj.normal[..., 1]
        const = line_row(nx, ny, vals)
        const -= nx * proj.foot[..., 0] + ny * proj.foot[..., 1]
        lo = np.empty((k_n, t_n, 2))
        hi = np.empty((k_n, t_n, 2))
        np.subtract(c_lo, const, out=lo[..., 0])
        np.subtract(c_hi, const, out=hi[..., 1])
        lo[..., 1], hi[..., 0] = -np.inf, np.inf
        out["corr"] = (vals, lo, hi)
    if cs.stop_line is not None:
        sl = cs.stop_line
        coef = np.zeros((k_n, t_n, 3))
        proj = project_to_polyline(sl.ref_xy, cen_s, sl.frame)
        tx, ty = proj.tangent[..., 0], proj.tangent[..., 1]
        const = line_row(tx, ty, coef)
        const += proj.s
        const -= tx * cen_s[..., 0] + ty * cen_s[..., 1]
        x0c = ks_to_centre_state(ks0[0], P)
        s_lim = np.full(k_n, stop_limit(sl, x0c, sm.config.hard_margin)[0])
        out["stop"] = (coef, s_lim[:, None] - const)
    if cs.keep_out is not None:
        ko = cs.keep_out
        offsets, radius = _disc_geometry(ko.ego_length, ko.ego_width)
        boxes = np.ascontiguousarray(ko.agent_boxes[1:])
        need = radius + ko.margin
        out["keep"] = _keepout_kernel(
            np.ascontiguousarray(cen_s), np.ascontiguousarray(rear_s),
            np.ascontiguousarray(psi_s), c_psi, s_psi, boxes, np.cos(boxes[..., 2]),
            np.sin(boxes[..., 2]), np.ascontiguousarray(ko.valid[1:]), offsets, P.b, need,
            need + cfg.keepout_activation, cfg.keepout_max_push, cfg.keepout_slots,
        )  # fmt: skip
    if cs.terminal is not None and cs.terminal.xy is not None:
        tol, xy = cs.terminal.xy_tol, np.asarray(cs.terminal.xy, dtype=np.float64)
        g = np.stack((dcen_x[:, -1], dcen_y[:, -1]), axis=-1)
        vals = np.stack((np.ones(k_n), g[:, 0], np.ones(k_n), g[:, 1]), axis=-1)
        const = cen_s[:, -1] - rear_s[:, -1] - g * psi_s[:, -1, None]
        out["term"] = (vals, xy - tol - const, xy + tol - const)
    return out


def _case(seed: int, k_n: int, t_n: int) -> tuple[np.ndarray, np.ndarray, ConstraintSet]:
    """Nominals along a curved road at map coordinates, some of them off its ends, with every
    kind of position row (a stop line along the road, cars beside and ahead, a terminal box)."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0.0, 120.0, 25)
    road = np.stack((400.0 + s, -250.0 + 0.004 * s**2), axis=-1)
    t = np.arange(t_n + 1) * 0.2
    s_bar = np.zeros((k_n, t_n + 1, 5))
    start = rng.uniform(-15.0, 30.0, k_n)
    speed = rng.uniform(2.0, 25.0, k_n)
    along = start[:, None] + speed[:, None] * t
    s_bar[..., 0] = 400.0 + along
    s_bar[..., 1] = -250.0 + 0.004 * along**2 + rng.normal(0.0, 1.5, (k_n, 1))
    s_bar[..., 2] = np.arctan(0.008 * along) + rng.normal(0.0, 0.2, (k_n, t_n + 1))
    s_bar[..., 3] = speed[:, None]
    s_bar[..., 4] = rng.normal(0.0, 0.05, (k_n, t_n + 1))
    boxes = np.zeros((t_n + 1, 4, 5))
    boxes[..., 0] = 400.0 + rng.uniform(0.0, 80.0, 4) + 8.0 * t[:, None]
    boxes[..., 1] = -250.0 + 0.004 * (boxes[..., 0] - 400.0) ** 2 + rng.choice([-3.5, 0.0], 4)
    boxes[..., 2] = rng.normal(0.0, 0.1, 4)
    boxes[..., 3:] = (4.5, 1.9)
    valid = rng.random((t_n + 1, 4)) < 0.9
    cs = ConstraintSet.from_vehicle(P).with_(
        corridor=Corridor(road, rng.uniform(2.0, 5.0, 25), -rng.uniform(2.0, 5.0, 25)),
        stop_line=StopLine(road, float(rng.uniform(30.0, 90.0))),
        keep_out=KeepOut(boxes, valid, margin=0.3),
        terminal=Terminal(xy=(float(s_bar[0, -1, 0]), float(s_bar[0, -1, 1])), xy_tol=0.5),
    )
    return s_bar[:, 0].copy(), s_bar, cs


@pytest.mark.parametrize(("k_n", "t_n"), [(1, 1), (6, 12), (18, 30)])
def test_position_rows_kernel_is_the_numpy_formulation_bit_for_bit(k_n: int, t_n: int) -> None:
    sm = QPSmoother(P)
    names = ("corr", "stop", "keep", "term")
    for seed in range(6):
        ks0, s_bar, cs = _case(seed, k_n, t_n)
        for drop in ((), ("corridor",), ("stop_line", "keep_out"), ("terminal", "corridor")):
            c = cs.with_(**dict.fromkeys(drop))
            lay = sm._layout(t_n, c)
            got = sm._position_rows(lay, c, ks0, s_bar)
            want = _position_rows_numpy(sm, c, ks0, s_bar)
            parts = dict(zip(names, (got[0:3], got[3:5], got[5:7], got[7:10]), strict=True))
            assert set(want) == {n for n, f in zip(names, _fields(lay), strict=True) if f}
            for name, arrays in want.items():
                for w, g in zip(arrays, parts[name], strict=True):
                    np.testing.assert_array_equal(g, w, err_msg=f"{name} {seed} {drop}")


def _fields(lay: object) -> tuple[bool, bool, bool, bool]:
    return (lay.has_corr, lay.has_stop, lay.has_keep, lay.has_term_xy)  # type: ignore[attr-defined]


def _q_numpy(
    sm: QPSmoother,
    lay: object,
    x0: np.ndarray,
    ref_s: np.ndarray,
    ref_c: np.ndarray,
    struct: object,
    dt: float,
    accel0: float | None,
) -> np.ndarray:
    """The numpy formulation of ``QPSmoother._q`` (with its ``_targets``) before round 23."""
    cfg = sm.config
    yaw = np.unwrap(ref_s[..., 2], axis=1)
    yaw += 2.0 * np.pi * np.round((x0[2] - yaw[:, :1]) / (2.0 * np.pi))
    rear = centre_to_rear(ref_s[..., :2], ref_s[..., 2], P.b)
    steer = np.concatenate((ref_c[..., 1], ref_c[:, -1:, 1]), axis=1)
    k_n, t_n = ref_c.shape[0], ref_c.shape[1]
    n, ns = lay.n, lay.ns  # type: ignore[attr-defined]
    z_ref = np.zeros((k_n, n))
    s_ref = np.zeros((k_n, t_n + 1, 5))
    s_ref[..., 0], s_ref[..., 1], s_ref[..., 2] = rear[..., 0], rear[..., 1], yaw
    s_ref[..., 3], s_ref[..., 4] = ref_s[..., 3], steer
    z_ref[:, :ns] = s_ref.reshape(k_n, -1)
    acc_idx = ns + 2 * np.arange(t_n)
    z_ref[:, acc_idx] = ref_c[..., 0]
    q = -(struct.p_full @ z_ref.T).T  # type: ignore[attr-defined]
    q[:, acc_idx] = -2.0 * cfg.w_accel * ref_c[..., 0]
    if accel0 is not None and lay.has_a0:  # type: ignore[attr-defined]
        q[:, ns] -= 2.0 * cfg.w_jerk / dt**2 * accel0
    n_sl = n - ns - 2 * t_n
    if n_sl:
        q[:, n - n_sl :] = cfg.w_slack_l1
    return np.ascontiguousarray(q)


@pytest.mark.parametrize(("k_n", "t_n"), [(1, 1), (5, 12), (18, 30)])
def test_cost_kernel_is_the_numpy_formulation_bit_for_bit(k_n: int, t_n: int) -> None:
    # yaws that cross +-pi (np.unwrap's turns, its boundary case of exactly pi), starts whole
    # turns away, with and without a first-step jerk term and slack variables
    sm = QPSmoother(P)
    dt = 0.1
    rng = np.random.default_rng(k_n * 100 + t_n)
    for trial in range(8):
        ks0, s_bar, cs = _case(trial, k_n, t_n)
        ref_s = np.concatenate((s_bar[..., :2], s_bar[..., 2:4]), axis=-1).copy()
        ref_s[..., 2] = np.pi - 0.3 + rng.normal(0.0, 0.4, (k_n, t_n + 1)).cumsum(axis=1)
        ref_s[..., 2] = (ref_s[..., 2] + np.pi) % (2.0 * np.pi) - np.pi  # (wrapped)
        if t_n > 1:
            ref_s[0, 1, 2] = ref_s[0, 0, 2] + np.pi  # a step of exactly pi
        ref_c = rng.normal(0.0, 1.0, (k_n, t_n, 2))
        x0 = ref_s[0, 0].copy()
        x0[2] += 2.0 * np.pi * rng.integers(-3, 4)
        for c, accel0 in (
            (ConstraintSet.from_vehicle(P), None),
            (cs.with_(jerk=JerkBounds()), 0.7),
            (ConstraintSet.from_vehicle(P).with_(jerk=JerkBounds()), -1.3),
        ):
            lay = sm._layout(t_n, c, accel0 is not None)
            struct = sm._structure(lay, dt, k_n)
            got = sm._q(lay, x0, ref_s, ref_c, struct, dt, accel0)
            want = _q_numpy(sm, lay, x0, ref_s, ref_c, struct, dt, accel0)
            np.testing.assert_array_equal(got, want)
