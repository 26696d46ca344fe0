"""Per-candidate solve status shared by the smoother, the refiner and the fallback."""

from __future__ import annotations

from enum import IntEnum


class SolveStatus(IntEnum):
    """Outcome of one candidate's solve. The numbers are stable (the planner maps them 1:1).

    SOLVED: the QP/NLP converged and the returned rollout meets every hard constraint of the
        set within ``SmootherConfig.repair_tol`` (``ConstraintSet.hard_excess``, in the units
        of the solvers' rows; since round 28, before which the solvers' tolerances could leave
        a SOLVED result up to ~4e-2 beyond).
    INACCURATE: the solver stopped at reduced accuracy, or the dynamics residual of the last
        linearisation is above the configured tolerance, or the rollout is beyond a hard
        constraint by more than ``repair_tol`` (e.g. met to the solver's tolerance only); the
        trajectory is still the rollout of the returned controls and usable with care.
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
