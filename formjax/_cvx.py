"""One place that calls cvxpy solvers: a choice of solver, a fallback, failures explained."""

from __future__ import annotations

import warnings

from ._errors import SolverFailedError

__all__ = ["DEFAULT_SOLVER", "FALLBACK_SOLVER", "SOLVED", "solve"]

DEFAULT_SOLVER = "CLARABEL"
FALLBACK_SOLVER = "SCS"
SOLVED = ("optimal", "optimal_inaccurate")
# a fallback is a second opinion, not a long search: bounded work (its answers are
# re-checked in NumPy like every other solver's)
_FALLBACK_OPTIONS = {"SCS": {"max_iters": 5000}}


def solve(prob, solver: str | None = None, *, fallback: str | None = FALLBACK_SOLVER, **opts):
    """Solve a cvxpy problem; returns its status (``"optimal"``, ``"infeasible"``, ...).

    ``solver`` (default Clarabel) is tried first; when it raises a ``SolverError`` (a
    numerical failure, not a verdict of infeasibility) ``fallback`` is tried, if it is
    installed and different. When every solver fails the status is
    ``"solver_error: ..."`` naming them; :func:`raise_for` turns that into a typed error.
    """
    import cvxpy as cp

    names = [(solver or DEFAULT_SOLVER).upper()]
    if fallback and fallback.upper() not in names and fallback.upper() in cp.installed_solvers():
        names.append(fallback.upper())
    if names[0] not in cp.installed_solvers():
        raise ValueError(
            f"`solver` must be one of the installed cvxpy solvers {cp.installed_solvers()}, "
            f"got {solver!r}"
        )
    errors = []
    for name in names:
        kw = opts if name == names[0] else _FALLBACK_OPTIONS.get(name, {})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            try:
                prob.solve(solver=name, **kw)
                return prob.status
            except cp.error.SolverError as exc:
                errors.append(f"{name}: {str(exc).splitlines()[0][:120]}")
    return "solver_error: " + "; ".join(errors)


def raise_for(status: str, what: str) -> None:
    """Raise :class:`SolverFailedError` (one line) when ``status`` is a solver failure."""
    if status.startswith("solver_error"):
        raise SolverFailedError(
            f"{what}: the convex solver failed numerically ({status[14:]}); the problem is "
            "badly scaled or at the edge of feasibility: try another `solver` (e.g. 'SCS') "
            "or move the design scalars inside the feasible region"
        )
