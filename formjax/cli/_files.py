"""Writing figures from the commands: PNG bytes moved into place atomically."""

from __future__ import annotations

import io
import os

from .._io import atomic_write_bytes


def save_figure(fig, path: str | os.PathLike, *, dpi: int) -> None:
    """Render ``fig`` as PNG, write it to ``path`` atomically and close the figure."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=dpi)
    finally:
        plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
