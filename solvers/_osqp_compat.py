"""Tiny shim over the osqp Python API differences between 0.6.x and 1.x.

What differs (and is handled here):

* settings renamed in 1.x: ``polish`` -> ``polishing``, ``warm_start`` -> ``warm_starting``;
* numeric status codes (``info.status_val``) were renumbered in 1.x (e.g. max-iterations is -2
  in 0.6 and 7 in 1.x), so statuses are mapped from the status *string* (``info.status``), which
  is the same text in both;
* ``P`` must be upper-triangular CSC in 1.x (0.6 took the triangle itself): we always pass
  ``triu`` with sorted indices.

``setup``, ``update(q=, l=, u=, Px=, Ax=)``, ``warm_start(x=, y=)`` and ``solve()`` keep their
names and meaning in both.
"""

from __future__ import annotations

from typing import Any

import osqp

from solvers.status import SolveStatus

OSQP_MAJOR = int(str(osqp.__version__).split(".")[0])

_RENAMED_1X = {"polish": "polishing", "warm_start": "warm_starting"}


def osqp_settings(settings: dict[str, Any]) -> dict[str, Any]:
    """Settings dict in 0.6 spelling -> the spelling of the installed osqp."""
    if OSQP_MAJOR < 1:
        return dict(settings)
    return {_RENAMED_1X.get(k, k): v for k, v in settings.items()}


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


def new_solver() -> Any:
    """A fresh ``osqp.OSQP()`` object."""
    return osqp.OSQP()
