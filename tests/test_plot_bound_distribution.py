"""The Monte Carlo histogram keeps the data readable when the certificate is far away."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from formjax.plotting.montecarlo import plot_bound_distribution


@pytest.fixture
def metrics():
    rng = np.random.default_rng(3)
    return {"failed": np.zeros(500, bool), "ultimate_bound": rng.gamma(5.0, 0.004, 500)}


def test_far_certificate_is_an_arrow_not_a_stretched_axis(metrics):
    top = metrics["ultimate_bound"].max()
    fig = plot_bound_distribution(metrics, certified_bound=100 * top)
    try:
        for ax in fig.axes[:2]:
            assert ax.get_xlim()[1] < 1.2 * top  # the data fill the axis
            notes = [t.get_text() for t in ax.texts]
            assert any("certified" in n and "x the largest run" in n for n in notes), notes
            assert not ax.lines[1:]  # no vertical line drawn off scale
    finally:
        plt.close(fig)


def test_near_certificate_is_a_line(metrics):
    bound = 1.2 * metrics["ultimate_bound"].max()
    fig = plot_bound_distribution(metrics, certified_bound=bound)
    try:
        hist = fig.axes[0]
        assert hist.get_xlim()[1] >= bound and not hist.texts
        assert any(np.allclose(ln.get_xdata(), bound) for ln in hist.lines)
    finally:
        plt.close(fig)
