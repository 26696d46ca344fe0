"""Per-candidate solve status shared by the smoother, the refiner and the fallback."""

from __future__ import annotations

from enum import IntEnum


class SolveStatus(IntEnum):
    """Outcome of one candidate's solve. The numbers are stable (the planner maps them 1:1).

    SOLVED: the QP/NLP converged and the returned rollout meets the hard bounds.
    INACCURATE: the solver stopped at reduced accuracy, or the dynamics residual of the last
        linearisation is above the configured tolerance; the trajectory is still the rollout of
        the returned controls and usable with care.
    INFEASIBLE: the hard constraints cannot be met (primal infeasible); the returned trajectory
        is the last linearisation point, not a solution.
    MAX_ITER: the solver hit its iteration or time budget.
    NON_FINITE: the inputs or the solver output contained NaN/inf.
    """

    SOLVED = 0
    INACCURATE = 1
    INFEASIBLE = 2
    MAX_ITER = 3
    NON_FINITE = 4


def worst(a: SolveStatus, b: SolveStatus) -> SolveStatus:
    """The more severe of two statuses (higher number = worse)."""
    return a if a >= b else b
