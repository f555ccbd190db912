"""Peak resident memory of a code region (Linux: reset and read VmHWM of this process)."""

from __future__ import annotations

__all__ = ["PeakMemory", "rss_mb"]


def _status(field):
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def rss_mb():
    """Current resident set size in MiB (None where /proc is unavailable)."""
    return _status("VmRSS")


class PeakMemory:
    """``with PeakMemory() as m: ...`` then ``m.peak_mb`` (process peak RSS during the block)
    and ``m.delta_mb`` (peak minus RSS at entry). Uses ``/proc/self/clear_refs`` to reset
    the high-water mark; where that is refused, the peak is since process start."""

    def __enter__(self):
        self.reset = True
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
        except OSError:
            self.reset = False
        self.start_mb = rss_mb()
        return self

    def __exit__(self, *exc):
        self.peak_mb = _status("VmHWM")
        self.delta_mb = None if self.peak_mb is None else self.peak_mb - (self.start_mb or 0.0)
        return False
