"""Progress reporting of the long-running commands (tqdm bars on stderr)."""

from __future__ import annotations

import sys
import time


def announce_compile(what: str, *, enabled: bool = True) -> None:
    """Print the one line shown while XLA compiles (nothing else moves meanwhile)."""
    if enabled:
        print(
            f"compiling {what} (once per process; this can take tens of seconds) ...",
            file=sys.stderr,
            flush=True,
        )


class StudyProgress:
    """``progress(done, total, seconds)`` callback of :func:`formjax.run_study` as a tqdm bar.

    The bar starts at the first completed chunk and its clock is ``seconds`` (the time
    since the compiled loop started), so its rate and ETA exclude the compile time.
    Chunks finished before a ``--resume`` count as done.
    """

    def __init__(self, unit: str = "runs"):
        self.unit = unit
        self.bar = None

    def __call__(self, done: int, total: int, seconds: float) -> None:
        from tqdm import tqdm

        if self.bar is None:
            self.bar = tqdm(
                total=total,
                unit=self.unit,
                file=sys.stderr,
                dynamic_ncols=True,
                bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} {unit} "
                "[{elapsed}, ETA {remaining}, {rate_fmt}]",
            )
        self.bar.start_t = time.time() - seconds  # elapsed = run_study's clock
        self.bar.n = done
        self.bar.refresh()
        if done >= total:
            self.close()

    def close(self) -> None:
        """Close the bar (idempotent)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class StepProgress:
    """A tqdm bar over optimiser steps; each step's record line is written above it."""

    def __init__(self, total: int, format_record):
        from tqdm import tqdm

        self.format_record = format_record
        self.bar = tqdm(total=total, unit="step", file=sys.stderr, dynamic_ncols=True)

    def __call__(self, record: dict) -> None:
        from tqdm import tqdm

        tqdm.write(self.format_record(record), file=sys.stdout)
        if record["step"] > 0:
            self.bar.update(1)
        self.bar.set_postfix(loss=f"{record['loss']:.5g}", refresh=True)

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()
