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


def _status_of(text: str) -> SolveStatus:
    text = text.lower()
    if text == "solved":
        return SolveStatus.SOLVED
    if text.startswith("solved"):  # "solved inaccurate"
        return SolveStatus.INACCURATE
    if "infeasible" in text:  # primal/dual infeasible (inaccurate)
        return SolveStatus.INFEASIBLE
    if "maximum iterations" in text or "time limit" in text:
        return SolveStatus.MAX_ITER
    return SolveStatus.NON_FINITE  # "unsolved", "interrupted", "non convex", NaN in data


_STATUS_OF: dict[str, SolveStatus] = {}  # status text -> SolveStatus (a handful of texts)


def osqp_status(info: Any) -> SolveStatus:
    """Map an osqp ``results.info`` onto :class:`SolveStatus` by its status text."""
    text = str(info.status)
    st = _STATUS_OF.get(text)
    if st is None:
        st = _STATUS_OF[text] = _status_of(text)
    return st


def _c(x: Any) -> Any:
    return np.ascontiguousarray(x, dtype=np.float64)


def osqp_update(solver: Any, q: Any, lo: Any, hi: Any, ax: Any, px: Any = None) -> None:
    """``solver.update(q=q, l=lo, u=hi, Ax=ax[, Px=px])`` with contiguous float64 arrays (see
    above); ``px``: P's upper-triangle values in its CSC order, None to keep P."""
    if px is None:
        solver.update(q=_c(q), l=_c(lo), u=_c(hi), Ax=_c(ax))
    else:
        solver.update(q=_c(q), l=_c(lo), u=_c(hi), Ax=_c(ax), Px=_c(px))


def osqp_iterate(res: Any) -> tuple[Any, Any]:
    """``(res.x, res.y)`` of a ``solve()`` result as arrays the caller owns, which the next
    solve leaves alone: 0.6 returns new arrays on every solve (returned as they are); 1.x is
    copied (1.1.3 returns fresh arrays too, but its results wrap solver-owned C memory, so
    this does not rely on it)."""
    if OSQP_MAJOR < 1:
        return res.x, res.y
    return np.array(res.x), np.array(res.y)


def new_solver() -> Any:
    """A fresh ``osqp.OSQP()`` object."""
    return osqp.OSQP()
