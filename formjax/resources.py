"""What a Monte Carlo study needs (memory, disk, time), estimated before anything is allocated.

:func:`estimate_resources` works from sizes alone (nothing is compiled or simulated), and a
study that cannot fit is refused with the estimate (:class:`formjax._size.ResourceError`)
unless ``allow_large=True``; the chunk machinery (:mod:`formjax.chunks`) sizes its compiled
block from the same estimate.
"""

from __future__ import annotations

import dataclasses
import os
import shutil

from ._size import COMPILE_BYTES, ResourceError, memory_budget, process_rss
from .dynamics import FormationSystem
from .engine import EngineOptions, exp_table_bytes

__all__ = ["ResourceError", "ResourceEstimate", "estimate_resources"]


# A rough cost model for the time estimate only (never for a refusal): seconds per state
# element and RK4 step on one device, a conservative figure for a current CPU core.
_SECONDS_PER_ELEMENT_STEP = 1.5e-8


@dataclasses.dataclass(frozen=True)
class ResourceEstimate:
    """What a study will need, estimated before anything is allocated.

    Attributes:
        chunk_bytes: working memory of one compiled chunk (states, RK4 stages, outputs).
        table_bytes: memory to hold, concatenate and summarise the per-run table.
        disk_bytes: size of the Parquet chunks (``out`` only; 0 otherwise).
        memory_limit: memory a study may use (:func:`formjax._size.memory_budget`, half
            the memory available now); disk_limit: free space under ``out`` or None.
        seconds_per_chunk, seconds_total: rough times from a cost model (not refused on).
        integrator_bytes: the exponential kernel's per-study tables and their temporaries
            (:func:`formjax.engine.exp_table_bytes`; 0 for RK4 or while dt is automatic)
            plus the compiler's working memory.
        process_bytes: what this process holds already (resident now).
    """

    chunk_bytes: int
    table_bytes: int
    disk_bytes: int
    memory_limit: int
    disk_limit: int | None
    seconds_per_chunk: float
    seconds_total: float
    integrator_bytes: int = 0
    process_bytes: int = 0

    @property
    def peak_bytes(self) -> int:
        """The estimated peak resident memory of the process running the study."""
        return self.process_bytes + self.chunk_bytes + self.table_bytes + self.integrator_bytes

    def problems(self) -> list[str]:
        """One line per estimate that exceeds its limit."""
        out = []
        gib = 2.0**30
        need = self.chunk_bytes + self.table_bytes + self.integrator_bytes
        if need > self.memory_limit:
            out.append(
                f"needs about {need / gib:,.2f} GiB of memory (chunk working set "
                f"{self.chunk_bytes / gib:,.2f} GiB + per-run table {self.table_bytes / gib:,.2f}"
                f" GiB + integrator tables and compiler {self.integrator_bytes / gib:,.2f} GiB)"
                f" but {self.memory_limit / gib:,.1f} GiB are available (half the memory free "
                "now)"
            )
        if self.disk_limit is not None and self.disk_bytes > self.disk_limit:
            out.append(
                f"needs about {self.disk_bytes / gib:,.1f} GiB of disk under `out` but "
                f"{self.disk_limit / gib:,.1f} GiB are free"
            )
        return out


_memory_available = memory_budget


def estimate_resources(
    system: FormationSystem,
    options: EngineOptions,
    *,
    runs: int,
    chunk: int,
    devices: int = 1,
    out: str | os.PathLike | None = None,
) -> ResourceEstimate:
    """Memory, disk and time a study needs, from sizes only (nothing compiled or allocated).

    The chunk's working set counts the stacked state ``D = n + N n + 2 N s`` per run about
    24 times (RK4 stages, the linear form's temporaries, the running metrics) plus the
    envelope blocks and the optional ``||e||`` record; the table counts one 8-byte value
    per column and run, three times (read, concatenated, sorted for the percentiles). With
    a resolved dt and the exponential integrator, its per-study tables, which grow with
    ``horizon / dt`` (:func:`formjax.engine.exp_table_bytes`), and the compiler's working
    memory are counted too; with dt automatic the step choice checks them per candidate.
    """
    N, n, _, s = system.dims
    D = n + N * n + 2 * N * s
    n_blocks = max(1, round(options.horizon / options.envelope_dt))
    per_run = 24 * D + n_blocks + 2 * N + 32
    if options.record_error_norm:
        per_run += options.n_obs + 1
    chunk_bytes = 8 * per_run * int(chunk)
    n_cols = 14 + N + (options.soft_temperature is not None)
    table_bytes = 3 * 8 * n_cols * int(runs)
    disk_bytes, disk_limit = 0, None
    if out is not None:
        disk_bytes = 8 * n_cols * int(runs)
        probe = os.path.abspath(os.fspath(out))
        while not os.path.exists(probe):
            probe = os.path.dirname(probe)
        disk_limit = shutil.disk_usage(probe).free
    # with dt still automatic the step is at most obs_dt: the time is then a lower bound
    steps = options.horizon / (options.obs_dt if options.dt is None else options.dt)
    per_chunk = steps * D * int(chunk) * _SECONDS_PER_ELEMENT_STEP / max(1, int(devices))
    n_chunks = -(-int(runs) // int(chunk))
    integ = exp_table_bytes(system, options) if options.dt is not None else 0
    return ResourceEstimate(
        chunk_bytes=chunk_bytes,
        table_bytes=table_bytes,
        disk_bytes=disk_bytes,
        memory_limit=_memory_available(),
        disk_limit=disk_limit,
        seconds_per_chunk=per_chunk,
        seconds_total=per_chunk * n_chunks,
        integrator_bytes=integ + COMPILE_BYTES,
        process_bytes=process_rss(),
    )


def _guard(est: ResourceEstimate, allow_large: bool) -> None:
    problems = est.problems()
    if problems and not allow_large:
        raise ResourceError(
            "the study does not fit this machine: "
            + "; ".join(problems)
            + f" (estimated {est.seconds_total / 3600:,.3g} h of compute); lower `runs` or "
            "`chunk`, or pass allow_large=True (--allow-large) to try anyway"
        )
