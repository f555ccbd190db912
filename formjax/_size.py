"""One size guard for every dense step, checked before the step runs.

A graph is stored as dense ``(N + 1) x (N + 1)`` arrays (the adjacency, L1, one adjacency per
run for random topologies), Lemma 1 solves and diagonalises ``N x N`` matrices, the error
system's modes need ``eig(L1)``, and the S-procedure certificate is an LMI on the stacked
error. Each of these costs ``O(N^2)`` memory and ``O(N^3)`` time, so a problem above the
limits below is refused with one line naming its size and the limit, before anything is
built, instead of running for an unbounded time.
"""

from __future__ import annotations

from ._errors import ProblemSizeError

__all__ = ["MAX_DENSE_STATE", "MAX_FOLLOWERS", "MAX_LMI_STATE", "check_size"]

#: followers N of a graph: dense N x N steps (Lemma 1, eig(L1), the adjacency per run)
MAX_FOLLOWERS = 1024
#: rows of a dense matrix that is formed and diagonalised (the error system (14)/(16))
MAX_DENSE_STATE = 4096
#: rows of the stacked error in an LMI (the S-procedure certificate)
MAX_LMI_STATE = 512


def check_size(what: str, name: str, size: int, limit: int) -> None:
    """Refuse ``size > limit``: ``what`` names the step, ``name`` the size's symbol.

    Raises:
        ProblemSizeError: one line with the size, the limit and why.
    """
    if int(size) > int(limit):
        raise ProblemSizeError(
            f"{what}: {name} = {int(size):,} exceeds the limit {int(limit):,} of formjax's dense "
            f"steps (O({name}^2) memory, O({name}^3) time: it would not finish in reasonable "
            "time); use a smaller network"
        )
