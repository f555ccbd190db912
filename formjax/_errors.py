"""Exception and warning types of formjax.

Every domain error is a subclass of :class:`ValueError` and names the assumption or
equation of Wang et al. (2017) that failed, so callers can catch a whole family
(``except AssumptionError``) or one precise failure.
"""

from __future__ import annotations

__all__ = [
    "AssumptionError",
    "ControllabilityError",
    "ExosystemAssumptionError",
    "FormationFeasibilityError",
    "InfeasibleLMIError",
    "LipschitzWarning",
    "NonFiniteError",
    "NonlinearityError",
    "ObservabilityError",
    "OutOfRangeError",
    "PrecisionError",
    "PrecisionWarning",
    "ProblemSizeError",
    "ShapeError",
    "SpanningTreeError",
]


class ShapeError(ValueError):
    """An array argument has the wrong shape."""


class ProblemSizeError(ShapeError):
    """A problem too large for a dense step (see :mod:`formjax._size`)."""


class NonFiniteError(ValueError):
    """An argument holds NaN or infinity where finite values are required."""


class OutOfRangeError(ValueError):
    """A scalar argument is not among the values it may take: of the wrong kind or outside
    its range (a seed beyond 64 bits, a learning rate that overflows the design scalars)."""


class PrecisionError(ValueError):
    """A tolerance is below what the floating dtype JAX computes in can resolve (float32
    when x64 is off): loosen it or enable float64."""


class AssumptionError(ValueError):
    """A standing assumption of the paper does not hold for the given data."""


class ControllabilityError(AssumptionError):
    """(A, B) is not controllable (Section 2, after Eq. (1))."""


class ObservabilityError(AssumptionError):
    """(S, BF) is not observable (Section 2, after Eq. (2))."""


class ExosystemAssumptionError(AssumptionError):
    """Assumption 1: the eigenvalues of S are not distinct or not on the imaginary axis."""


class SpanningTreeError(AssumptionError):
    """Assumption 4: the graph has no directed spanning tree rooted at the leader."""


class NonlinearityError(AssumptionError):
    """The nonlinearity violates phi(0) = 0 or is not JAX-traceable with the right shape."""


class FormationFeasibilityError(AssumptionError):
    """Remark 3, condition (26): Btil (A d_i - d_i') does not vanish."""


class InfeasibleLMIError(ValueError):
    """The LMIs (12)-(13) of Theorem 1 (or another certificate LMI) have no solution."""


class LipschitzWarning(UserWarning):
    """The sampled Lipschitz constant of phi exceeds the declared gamma."""


class SolverFailedError(InfeasibleLMIError):
    """A convex solver failed (numerically) on an LMI, so no certificate was obtained."""


class UnstableLoopWarning(UserWarning):
    """The linear part of the error system (14)/(16) has an eigenvalue with Re >= 0."""


class PrecisionWarning(UserWarning):
    """formjax computes in float32 because JAX's x64 mode is off."""


def saturation_refusal(u_max: float) -> str:
    """Why gradient tuning refuses actuator saturation (one line; pure Python, so the CLI
    can refuse a scenario with ``u_max`` before importing JAX)."""
    return (
        f"`uncertainty.u_max` = {u_max:g}: gradient tuning cannot differentiate through "
        "actuator saturation (clip has no derivative where the input saturates); tune "
        "without u_max and check the saturated loop with `formjax montecarlo`"
    )
