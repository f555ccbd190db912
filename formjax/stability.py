"""Stability of the linear part of the error system (14)/(16), mode by mode.

The stacked matrix of (14)/(16) is block upper triangular with, after a Schur (or Jordan)
transformation of L1, one block ``A + c lam B K`` (formation error) and one block
``S - lam L B F`` (observer error) per eigenvalue ``lam`` of L1. The loop is stable
exactly when all these blocks are Hurwitz; when one is not, the offending mode is named.
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from ._errors import UnstableLoopWarning

__all__ = ["ModeStability", "check_error_system", "error_system_modes"]


@dataclasses.dataclass(frozen=True)
class ModeStability:
    """The worst mode of the error system (14)/(16).

    Attributes:
        stable: every block is Hurwitz.
        max_real: the largest real part over all blocks.
        block: ``"formation"`` (``A + c lam B K``) or ``"observer"`` (``S - lam L B F``)
            for the worst block.
        lam: the eigenvalue of L1 of the worst block.
        formation_max_real, observer_max_real: the largest real part of each family.
    """

    stable: bool
    max_real: float
    block: str
    lam: complex
    formation_max_real: float
    observer_max_real: float

    def describe(self) -> str:
        """One line naming the worst mode."""
        mat = "A + c lam B K" if self.block == "formation" else "S - lam L B F"
        verdict = "stable" if self.stable else "UNSTABLE"
        return (
            f"error system (14)/(16) {verdict}: max Re eig({mat}) = {self.max_real:.4g} at the "
            f"eigenvalue lam = {complex(self.lam):.4g} of L1"
        )


_EIG_CACHE: dict[str, np.ndarray] = {}


def l1_eigenvalues(L1) -> np.ndarray:
    """``eig(L1)``, kept per process for the last few graphs: the N x N eigenvalue problem
    is the one O(N^3) step of the modes, and loading a scenario, checking its gains and
    describing it ask for the same graph's."""
    import hashlib

    L1 = np.ascontiguousarray(L1, dtype=np.float64)
    key = hashlib.sha256(str(L1.shape).encode() + L1.tobytes()).hexdigest()
    hit = _EIG_CACHE.get(key)
    if hit is None:
        hit = np.linalg.eigvals(L1)
        hit.setflags(write=False)
        if len(_EIG_CACHE) >= 8:
            _EIG_CACHE.clear()
        _EIG_CACHE[key] = hit
    return hit


def error_system_modes(A, B, F, S, L1, c, K, observer_gain) -> ModeStability:
    """Largest real parts of ``A + c lam B K`` and ``S - lam L B F`` over ``lam in eig(L1)``."""
    A, B, F, S, L1, K, Lo = (
        np.asarray(a, dtype=np.float64) for a in (A, B, F, S, L1, K, observer_gain)
    )
    rows = []
    for lam in l1_eigenvalues(L1):
        rows.append(("formation", lam, float(np.max(np.linalg.eigvals(A + c * lam * B @ K).real))))
        rows.append(("observer", lam, float(np.max(np.linalg.eigvals(S - lam * Lo @ B @ F).real))))
    block, lam, worst = max(rows, key=lambda r: r[2])
    return ModeStability(
        stable=bool(worst < 0),
        max_real=worst,
        block=block,
        lam=complex(lam),
        formation_max_real=max(r[2] for r in rows if r[0] == "formation"),
        observer_max_real=max(r[2] for r in rows if r[0] == "observer"),
    )


def check_error_system(system, params, *, stacklevel: int = 3) -> ModeStability:
    """Warn (:class:`UnstableLoopWarning`) when the linear error system is not Hurwitz.

    A gain from a ``u = -K x`` convention (``control.lqr``, ``scipy.signal.place_poles``)
    used as the K of (5), where ``u = +c K z``, is the usual cause; the message says so.
    """
    res = error_system_modes(
        system.A, system.B, system.F, system.S, system.L1, float(params.c), params.K,
        params.observer_gain,
    )  # fmt: skip
    if not res.stable:
        hint = (
            " (protocol (5) uses u = +c K z: a K from a u = -K x convention must be negated, "
            "see formjax.design.from_standard_gain)"
            if res.block == "formation"
            else " (the observer (6) needs S - lam L B F Hurwitz for every eigenvalue of L1)"
        )
        warnings.warn(res.describe() + hint, UnstableLoopWarning, stacklevel=stacklevel)
    return res
