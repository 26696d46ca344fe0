"""Tiny shim over the osqp Python API differences between 0.6.x and 1.x.

What differs (and is handled here):

* settings renamed in 1.x: ``polish`` -> ``polishing``, ``warm_start`` -> ``warm_starting``;
* numeric status codes (``info.status_val``) were renumbered in 1.x (e.g. max-iterations is -2
  in 0.6 and 7 in 1.x), so statuses are mapped from the status *string* (``info.status``), which
  is the same text in both;
* ``time_limit = 0`` means "no limit" in 0.6 but is rejected in 1.x (must be > 0): it is
  dropped from the settings there (1.x's default is already unlimited);
* 1.x's ``update`` reads the raw buffer of the arrays it is given: a non-contiguous view (a
  row of a fancy-indexed array, for instance) is silently read as if it were contiguous, and a
  feasible QP comes back "primal infeasible" (0.6 copied). :func:`osqp_update` always passes
  C-contiguous float64 copies;
* ``P`` must be upper-triangular CSC in 1.x (0.6 took the triangle itself): we always pass
  ``triu`` with sorted indices.

``setup``, ``update(q=, l=, u=, Px=, Ax=)``, ``warm_start(x=, y=)`` and ``solve()`` keep their
names and meaning in both.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import osqp

from solvers.status import SolveStatus

OSQP_MAJOR = int(str(osqp.__version__).split(".")[0])

_RENAMED_1X = {"polish": "polishing", "warm_start": "warm_starting"}


def osqp_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """Settings dict in 0.6 spelling -> the spelling of the installed osqp."""
    if OSQP_MAJOR < 1:
        return dict(settings)
    out = {_RENAMED_1X.get(k, k): v for k, v in settings.items()}
    if out.get("time_limit", 1.0) <= 0.0:
        del out["time_limit"]
    return out


def osqp_status(info: Any) -> SolveStatus:
    """Map an osqp ``results.info`` onto :class:`SolveStatus` by its status text."""
    text = str(info.status).lower()
    if text == "solved":
        return SolveStatus.SOLVED
    if text.startswith("solved"):  # "solved inaccurate"
        return SolveStatus.INACCURATE
    if "infeasible" in text:  # primal/dual infeasible (inaccurate)
        return SolveStatus.INFEASIBLE
    if "maximum iterations" in text or "time limit" in text:
        return SolveStatus.MAX_ITER
    if "non convex" in text or "nonconvex" in text:
        return SolveStatus.NON_FINITE
    return SolveStatus.NON_FINITE  # "unsolved", "interrupted", NaN in data


def osqp_update(solver: Any, q: Any, lo: Any, hi: Any, ax: Any, px: Any = None) -> None:
    """``solver.update(q=q, l=lo, u=hi, Ax=ax[, Px=px])`` with contiguous float64 arrays (see
    above); ``px``: P's upper-triangle values in its CSC order, None to keep P."""

    def c(x: Any) -> Any:
        return np.ascontiguousarray(x, dtype=np.float64)

    if px is None:
        solver.update(q=c(q), l=c(lo), u=c(hi), Ax=c(ax))
    else:
        solver.update(q=c(q), l=c(lo), u=c(hi), Ax=c(ax), Px=c(px))


def new_solver() -> Any:
    """A fresh ``osqp.OSQP()`` object."""
    return osqp.OSQP()
