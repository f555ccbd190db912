"""Plotting (matplotlib, imported lazily inside each function).

Every function takes an optional ``ax=`` (or ``fig=``), returns the figure and never
calls ``plt.show()``; computing stays in the other modules. Topic modules:
``paper`` (Figs. 2-6 of the paper), ``synthesis``, ``montecarlo``, ``tuning``.
"""

from .montecarlo import (
    plot_bound_distribution,
    plot_bound_vs_amplitude,
    plot_error_band,
    plot_sweep,
)
from .paper import (
    plot_formation_errors,
    plot_observer_errors,
    plot_snapshots,
    plot_trajectories,
)
from .synthesis import plot_continuation, plot_feasibility_map, plot_gamma_profile
from .tuning import plot_bound_comparison, plot_tuning_history
