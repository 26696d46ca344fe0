"""Conditioning of the smoother's OSQP problems: its own equilibration (``ruiz_scaling``) and
the frame of the ego's start (``ConstraintSet.translated``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import scipy.sparse as sp

from solvers.constraints import (
    ConstraintSet,
    Corridor,
    JerkBounds,
    KeepOut,
    SpeedLimit,
    StopLine,
    Terminal,
)
from solvers.dynamics import VehicleParams
from solvers.geometry import polyline_frame
from solvers.qp_smoother import (
    QPSmoother,
    SmootherConfig,
    _pairwise_sum,
    _seg_max,
    _solver_qps,
    _Structure,
    ruiz_scaling,
)
from tests.solvers.cases import feasible_reference

P = VehicleParams()
DT = 0.1


def scene() -> tuple[np.ndarray, float, np.ndarray, np.ndarray, ConstraintSet]:
    """Four references that need correcting (offset sideways from their rollout) against a
    parked car on the first one's path, a corridor, a speed limit and jerk bounds."""
    x0, s0, ref_s, ref_c = feasible_reference(3, k=4, v0=12.0)
    ref_s = ref_s.copy()
    ref_s[:, 8:, :2] += 0.4 * np.stack((-np.sin(ref_s[:, 8:, 2]), np.cos(ref_s[:, 8:, 2])), -1)
    boxes = np.zeros((31, 1, 5))
    boxes[:, 0, :3] = ref_s[0, 20, :3]
    boxes[:, 0, 2] += 0.3
    boxes[:, 0, 3:] = (4.5, 1.9)
    cs = ConstraintSet.from_vehicle(P).with_(
        jerk=JerkBounds(-10.0, 10.0),
        corridor=Corridor(ref_s[0, :, :2], np.full(31, 4.0), np.full(31, -4.0)),
        speed_limit=SpeedLimit(14.0),
        keep_out=KeepOut(boxes, np.ones((31, 1), dtype=bool), margin=0.3),
    )
    return x0, s0, ref_s, ref_c, cs


def test_segment_max_matches_a_loop_with_empty_segments() -> None:
    rng = np.random.default_rng(0)
    starts = np.array([0, 0, 2, 2, 5, 9])  # empty first, middle and last segments (of 9)
    for v in rng.uniform(0.0, 5.0, (3, 9)):
        ends = np.append(starts[1:], v.size)
        for s, (a, b) in enumerate(zip(starts, ends, strict=True)):
            assert _seg_max(v, starts, s) == (v[a:b].max() if b > a else 0.0)
    v[4] = np.nan
    assert np.isnan(_seg_max(v, starts, 3))  # (as np.maximum.reduceat)


@pytest.mark.parametrize("n", [1, 7, 8, 9, 127, 128, 129, 300, 1000, 4099])
def test_pairwise_sum_is_numpys_sum_bit_for_bit(n: int) -> None:
    # the cost normalisation's mean is numpy's: the compiled scaling must sum the same way
    rng = np.random.default_rng(n)
    for _ in range(20):
        v = rng.random(n) * 10.0 ** rng.uniform(-6.0, 6.0, n)
        assert _pairwise_sum(v) == v.sum()


def _structure_and_qp(sm: QPSmoother, cs: ConstraintSet) -> tuple[_Structure, dict[str, Any]]:
    x0, s0, ref_s, ref_c, _ = scene()
    sm.record_qps = True
    sm.smooth(x0, s0, ref_s, ref_c, DT, cs)
    (struct,) = sm._cache.values()
    return struct, sm.last_qp[0]


def test_ruiz_scaling_equilibrates_the_kkt_columns() -> None:
    # the raw QP (no scaling) of the scene, then its scaling by many passes: the KKT matrix
    # [[P, A^T], [A, 0]] ends with column infinity norms at most 1, row norms of A ~1, and the
    # rows' spread (in decades) smaller than before
    cs = scene()[-1]
    sm = QPSmoother(P, SmootherConfig(scaling_iter=0))
    struct, qp = _structure_and_qp(sm, cs)
    ax, q = np.abs(qp["Ax"]), np.abs(qp["q"])
    d, e, c = ruiz_scaling(struct, ax, q, 0)
    assert np.all(d == 1.0) and np.all(e == 1.0) and c == 1.0
    d, e, c = ruiz_scaling(struct, ax, q, 25)
    assert np.all(d > 0) and np.all(e > 0) and c > 0
    a = sp.csc_matrix(
        (qp["Ax"], struct.a_indices, struct.a_indptr), shape=(struct.m, struct.layout.n)
    )
    p_full = struct.p_full
    a_s = sp.diags(e) @ a @ sp.diags(d)
    p_s = c * (sp.diags(d) @ p_full @ sp.diags(d))
    col = np.maximum(abs(a_s).max(axis=0).toarray().ravel(), abs(p_s).max(axis=0).toarray().ravel())
    row = abs(a_s).max(axis=1).toarray().ravel()
    raw_col = np.maximum(
        abs(a).max(axis=0).toarray().ravel(), abs(p_full).max(axis=0).toarray().ravel()
    )
    used = raw_col > 1e-4
    # the cost factor c scales P's part of a column down, so columns are at most ~1
    assert col[used].max() < 1.0 + 1e-6
    assert row[row > 1e-4].max() == pytest.approx(1.0, abs=0.05)
    assert np.ptp(np.log10(row[row > 1e-4])) < np.ptp(
        np.log10(abs(a).max(axis=1).toarray().ravel()[row > 1e-4])
    )


def dense_ruiz(
    p_full: np.ndarray, a: np.ndarray, q: np.ndarray, n_iter: int
) -> tuple[np.ndarray, np.ndarray, float]:
    """OSQP's modified Ruiz equilibration (``scale_data``) on dense matrices, as written in its
    paper: per pass D, E from the KKT columns' infinity norms, then the cost factor."""
    n, m = p_full.shape[0], a.shape[0]

    def lim(v: Any) -> Any:  # (a norm below 1e-4 counts as 1, one above 1e4 is capped)
        return np.minimum(np.where(v < 1e-4, 1.0, v), 1e4)

    d, e, c = np.ones(n), np.ones(m), 1.0
    for _ in range(n_iter):
        p_s = c * d[:, None] * p_full * d[None, :]
        a_s = e[:, None] * a * d[None, :]
        col = np.maximum(np.abs(p_s).max(axis=0), np.abs(a_s).max(axis=0))
        row = np.abs(a_s).max(axis=1)
        d_step = 1.0 / np.sqrt(lim(col))
        d, e = d * d_step, e / np.sqrt(lim(row))
        p_s = c * d[:, None] * p_full * d[None, :]
        cost = float(np.abs(p_s).max(axis=0).mean())
        q_norm = float(lim(c * np.max(d * q)))
        c /= float(lim(max(cost, q_norm)))
    return d, e, c


def test_ruiz_scaling_equals_a_dense_implementation() -> None:
    # the compiled passes against the textbook form on dense matrices (another summation order:
    # equal to rounding)
    cs = scene()[-1]
    sm = QPSmoother(P, SmootherConfig(scaling_iter=0))
    struct, qp = _structure_and_qp(sm, cs)
    a = sp.csc_matrix(
        (qp["Ax"], struct.a_indices, struct.a_indptr), shape=(struct.m, struct.layout.n)
    ).toarray()
    for n_iter in (1, 4, 10):
        got = ruiz_scaling(struct, np.abs(qp["Ax"]), np.abs(qp["q"]), n_iter)
        want = dense_ruiz(struct.p_full.toarray(), a, np.abs(qp["q"]), n_iter)
        np.testing.assert_allclose(got[0], want[0], rtol=1e-12)
        np.testing.assert_allclose(got[1], want[1], rtol=1e-12)
        assert got[2] == pytest.approx(want[2], rel=1e-12)


def test_equilibrated_and_raw_qps_have_the_same_solution() -> None:
    # one QP per candidate, solved tightly: the result must not depend on the scaling
    # (x = D x', the duals kept in scaled units, the free rows as zero rows, P updated)
    x0, s0, ref_s, ref_c, cs = scene()
    out = []
    for n_pass in (0, 4):
        cfg = SmootherConfig(
            scaling_iter=n_pass, n_sqp_iter=1, eps_abs=1e-8, eps_rel=1e-8, max_iter=100000
        )
        out.append(QPSmoother(P, cfg).smooth(x0, s0, ref_s, ref_c, DT, cs))
    raw, eq = out
    assert not np.any(eq.unchanged)
    assert np.all(raw.qp_iterations < 100000) and np.all(eq.qp_iterations < 100000)
    np.testing.assert_array_equal(eq.status, raw.status)
    np.testing.assert_allclose(eq.states, raw.states, atol=1e-5)
    np.testing.assert_allclose(
        eq.controls, raw.controls, atol=1e-4
    )  # (the last accel: weakly tied)


def test_osqp_scaling_setting_is_refused() -> None:
    with pytest.raises(ValueError, match="scaling"):
        SmootherConfig(osqp_extra=(("scaling", 10),))
    with pytest.raises(ValueError, match="scaling_iter"):
        SmootherConfig(scaling_iter=-1)


def _shift(states: np.ndarray, o: np.ndarray) -> np.ndarray:
    out = states.copy()
    out[..., :2] += o
    return out


def test_translated_constraints_evaluate_alike() -> None:
    x0, s0, ref_s, ref_c, cs = scene()
    cs = cs.with_(
        stop_line=StopLine(ref_s[0, :, :2], 20.0),
        terminal=Terminal(xy=(float(ref_s[0, -1, 0]), float(ref_s[0, -1, 1])), xy_tol=0.5),
    )
    o = np.array([812.5, -344.25])
    # (the first 2 s: later states of the other candidates are up to 16 m off the corridor,
    # where two segments can be equally near and rounding picks either)
    ref_s, ref_c = ref_s[:, :21], ref_c[:, :20]
    boxes = cs.keep_out.agent_boxes[:21] if cs.keep_out is not None else None
    cs = cs.with_(keep_out=KeepOut(boxes, np.ones((21, 1), dtype=bool), margin=0.3))
    moved = cs.translated(o)
    a = cs.evaluate(ref_s, ref_c, DT)
    b = moved.evaluate(_shift(ref_s, -o), ref_c, DT)
    assert set(a) == set(b) and {"corridor", "stop_line", "keep_out", "terminal"} <= set(a)
    for name in a:
        np.testing.assert_allclose(b[name], a[name], atol=1e-9, err_msg=name)
    assert cs.translated(np.zeros(2)).keep_out is not None
    assert ConstraintSet().translated(o) == ConstraintSet()
    # the moved polylines carry their own frames (translated() skips the validation that
    # computes them), the same as building the constraints anew
    for moved_c, name in ((moved.corridor, "Corridor"), (moved.stop_line, "StopLine")):
        assert moved_c is not None
        fresh = polyline_frame(moved_c.ref_xy)
        for field in ("seg_len", "tangent", "cum"):
            np.testing.assert_array_equal(
                getattr(moved_c.frame, field), getattr(fresh, field), err_msg=name
            )


def test_smoothing_does_not_depend_on_the_map_origin() -> None:
    # map coordinates of hundreds of metres (highD, exiD) must not loosen the QPs: the
    # smoother solves in the frame of the start position. (The first 2 s, as in the test
    # above: later the other candidates run up to 16 m off the corridor, where two of its
    # segments can be equally near and rounding picks either; such a flip moved candidate 1's
    # result by 0.47 m at (3000, -2000) m.)
    x0, s0, ref_s, ref_c, cs = scene()
    ref_s, ref_c = ref_s[:, :21], ref_c[:, :20]
    assert cs.keep_out is not None
    boxes = cs.keep_out.agent_boxes[:21]
    cs = cs.with_(keep_out=KeepOut(boxes, np.ones((21, 1), dtype=bool), margin=0.3))
    base = QPSmoother(P).smooth(x0, s0, ref_s, ref_c, DT, cs)
    origins = ((3000.0, -2000.0), (-5000.0, 7000.0), (812.5, -344.25))
    for o in map(np.array, origins):
        far = QPSmoother(P).smooth(
            _shift(x0, o), s0, _shift(ref_s, o), ref_c, DT, cs.translated(-o)
        )
        np.testing.assert_array_equal(far.status, base.status)
        np.testing.assert_array_equal(far.qp_iterations, base.qp_iterations)
        # the inputs differ by rounding (~1e-13 at 3000 m), which ADMM's path turns into up to
        # 3e-4 m on the hardest candidate (within OSQP's tolerance; the iteration counts above
        # are the same); solved in map coordinates the QPs stopped earlier and the gap was 1e-2
        # to 0.3 m
        np.testing.assert_allclose(far.states, _shift(base.states, o), atol=2e-3)
        np.testing.assert_allclose(far.controls, base.controls, atol=2e-3)


def _solver_qps_numpy(vals, lo, hi, q, a_rows, scale, s_bar, u_bar, slacks, has_slacks):
    """The numpy formulation ``_solver_qps`` replaced (round 21), kept as its reference."""
    k_n, n = q.shape
    n_s, n_fix = s_bar[0].size, s_bar[0].size + u_bar[0].size
    q_s, ax, lo_s, hi_s = q, vals, lo, hi
    if scale is not None:
        dd, ee, cc, a_fac = scale
        q_s = (cc * dd) * q_s
        ax = vals * a_fac
        lo_s, hi_s = lo * ee, hi * ee
        free = (lo_s == -np.inf) & (hi_s == np.inf)
        if free.any():
            np.copyto(ax, 0.0, where=free[:, a_rows])
            lo_s[free], hi_s[free] = -1e20, 1e20
    z = np.zeros((k_n, n))
    z[:, :n_s] = s_bar.reshape(k_n, -1)
    z[:, n_s:n_fix] = u_bar.reshape(k_n, -1)
    if np.any(has_slacks):
        z[has_slacks, n_fix:] = slacks[has_slacks, n_fix:]
    if scale is not None:
        z /= scale[0]
    return ax, lo_s, hi_s, q_s, z


@pytest.mark.parametrize("scaled", [True, False])
def test_solver_qps_kernel_is_the_numpy_formulation_bit_for_bit(scaled: bool) -> None:
    # free rows (no bound on either side) become zero rows with +-1e20 bounds when scaled;
    # one-sided, crossed, NaN and signed-zero entries pass through as numpy computes them
    rng = np.random.default_rng(4)
    k_n, t_n, m, nnz = 5, 6, 40, 120
    n = 5 * (t_n + 1) + 2 * t_n + 7
    a_rows = np.sort(rng.integers(0, m, nnz))
    for _ in range(20):
        vals = rng.normal(0.0, 3.0, (k_n, nnz))
        vals[rng.random((k_n, nnz)) < 0.1] = -0.0
        lo = rng.normal(-1.0, 2.0, (k_n, m))
        hi = lo + rng.uniform(-0.5, 3.0, (k_n, m))  # (some crossed)
        lo[rng.random((k_n, m)) < 0.3] = -np.inf
        hi[rng.random((k_n, m)) < 0.3] = np.inf
        lo[0, 3] = np.nan
        q = rng.normal(0.0, 10.0, (k_n, n))
        s_bar = rng.normal(0.0, 5.0, (k_n, t_n + 1, 5))
        u_bar = rng.normal(0.0, 1.0, (k_n, t_n, 2))
        slacks = rng.uniform(0.0, 2.0, (k_n, n))
        has = rng.random(k_n) < 0.5
        scale = None
        if scaled:
            scale = (
                rng.uniform(1e-3, 1e3, n),
                rng.uniform(1.0, 1e3, m),
                float(rng.uniform(1e-3, 1.0)),
                rng.uniform(1e-4, 1e4, nnz),
            )
        want = _solver_qps_numpy(
            vals, lo.copy(), hi.copy(), q, a_rows, scale, s_bar, u_bar, slacks, has
        )
        none = np.empty(0)
        got = _solver_qps(
            vals, lo, hi, q, a_rows,
            none if scale is None else scale[3],
            none if scale is None else scale[1],
            none if scale is None else scale[2] * scale[0],
            none if scale is None else scale[0],
            scaled, s_bar, u_bar, slacks, has,
        )  # fmt: skip
        for w, g in zip(want, got, strict=True):
            assert g.shape == w.shape
            assert np.array_equal(g, w, equal_nan=True)
            assert np.array_equal(np.signbit(g), np.signbit(w))
