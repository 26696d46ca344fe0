"""The osqp 0.6 / 1.x shim: settings spelling, status text mapping, contiguous updates,
iterates the caller owns."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.sparse as sp

from solvers._osqp_compat import (
    OSQP_MAJOR,
    new_solver,
    osqp_iterate,
    osqp_settings,
    osqp_status,
    osqp_update,
)
from solvers.status import SolveStatus


def test_settings_spelling() -> None:
    out = osqp_settings({"polish": False, "warm_start": True, "time_limit": 0.0, "rho": 0.1})
    if OSQP_MAJOR < 1:
        assert out == {"polish": False, "warm_start": True, "time_limit": 0.0, "rho": 0.1}
    else:
        assert out == {"polishing": False, "warm_starting": True, "rho": 0.1}


@pytest.mark.parametrize(
    ("text", "status"),
    [
        ("solved", SolveStatus.SOLVED),
        ("solved inaccurate", SolveStatus.INACCURATE),
        ("primal infeasible", SolveStatus.INFEASIBLE),
        ("primal infeasible inaccurate", SolveStatus.INFEASIBLE),
        ("dual infeasible", SolveStatus.INFEASIBLE),
        ("maximum iterations reached", SolveStatus.MAX_ITER),
        ("run time limit reached", SolveStatus.MAX_ITER),
        ("unsolved", SolveStatus.NON_FINITE),
    ],
)
def test_status_text(text: str, status: SolveStatus) -> None:
    assert osqp_status(SimpleNamespace(status=text)) == status


def test_update_with_non_contiguous_rows() -> None:
    # rows of a fancy-indexed (K, nnz) array are not C-contiguous; osqp 1.x misreads them
    p = sp.csc_matrix(np.eye(2))
    a = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0]]))
    s = new_solver()
    s.setup(
        P=p,
        q=np.zeros(2),
        A=a,
        l=np.array([1.0, -1.0]),
        u=np.array([1.0, 1.0]),
        **osqp_settings({"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8}),
    )
    batch = np.array([[1.0, 1.0, 2.0], [9.0, 9.0, 9.0]])[:, [0, 2, 1]]
    osqp_update(s, np.zeros(2), np.array([1.0, -1.0]), np.array([1.0, 1.0]), batch[0])
    res = s.solve()
    assert osqp_status(res.info) == SolveStatus.SOLVED
    # CSC data [1, 2, 1] = col 0 rows (0, 1), col 1 row 0: A = [[1, 1], [2, 0]]
    # min |x|^2 s.t. x0 + x1 = 1, |2 x0| <= 1  ->  x = (0.5, 0.5)
    np.testing.assert_allclose(res.x, [0.5, 0.5], atol=1e-5)


def test_status_of_a_text_is_the_same_every_time() -> None:
    # (the mapping is cached per text: a second lookup must not differ from the first)
    for text in ("solved inaccurate", "Solved Inaccurate", "maximum iterations reached"):
        first = osqp_status(SimpleNamespace(status=text))
        assert osqp_status(SimpleNamespace(status=text)) == first


def test_iterate_survives_the_next_solve() -> None:
    # osqp 1.x returns views into solver memory: the smoother keeps a slot's iterate across
    # the next solve of that slot, so osqp_iterate must hand out arrays the next solve leaves
    s = new_solver()
    s.setup(
        P=sp.csc_matrix(np.eye(2)),
        q=np.zeros(2),
        A=sp.csc_matrix(np.eye(2)),
        l=np.array([1.0, 1.0]),
        u=np.array([1.0, 1.0]),
        **osqp_settings({"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8}),
    )
    x, y = osqp_iterate(s.solve())
    x_kept, y_kept = x.copy(), y.copy()
    osqp_update(s, np.zeros(2), np.array([-2.0, 3.0]), np.array([-2.0, 3.0]), np.ones(2))
    x2, _ = osqp_iterate(s.solve())
    np.testing.assert_allclose(x2, [-2.0, 3.0], atol=1e-5)
    np.testing.assert_array_equal(x, x_kept)
    np.testing.assert_array_equal(y, y_kept)
