"""One size guard for every dense step, checked before the step runs.

A graph is stored as dense ``(N + 1) x (N + 1)`` arrays (the adjacency, L1, one adjacency per
run for random topologies), Lemma 1 solves and diagonalises ``N x N`` matrices, the error
system's modes need ``eig(L1)``, and the S-procedure certificate is an LMI on the stacked
error. Each of these costs ``O(N^2)`` memory and ``O(N^3)`` time, so a problem above the
limits below is refused with one line naming its size and the limit, before anything is
built, instead of running for an unbounded time.
"""

from __future__ import annotations

import os

from ._errors import ProblemSizeError

__all__ = [
    "COMPILE_BYTES",
    "MAX_DENSE_STATE",
    "MAX_FOLLOWERS",
    "MAX_LMI_STATE",
    "ResourceError",
    "check_size",
    "memory_available",
    "memory_budget",
    "process_rss",
]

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


class ResourceError(ValueError):
    """A study that cannot fit the machine's memory or disk (see
    :func:`formjax.resources.estimate_resources`)."""


#: working memory of compiling one chunk or pilot program (XLA's own), beyond the arrays
COMPILE_BYTES = 256 * 2**20


def memory_available() -> int:
    """Bytes of memory available to new allocations now (``MemAvailable``)."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


#: the share of the memory available now that one study (or step pilot) may plan to use: the
#: machine may be shared, and XLA's temporaries are estimated, not measured
MEMORY_FRACTION = 0.5


def memory_budget() -> int:
    """Bytes a study may plan to allocate: :data:`MEMORY_FRACTION` of the available."""
    return int(MEMORY_FRACTION * memory_available())


def process_rss() -> int:
    """Resident bytes of this process now (0 where ``/proc`` is missing)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, IndexError, ValueError):
        return 0
