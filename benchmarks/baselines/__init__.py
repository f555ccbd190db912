"""Baselines: each module integrates the same runs of :mod:`benchmarks.problem`."""
