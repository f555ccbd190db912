"""Benchmarks of formjax against the tools a user would pick instead (issue 7).

Run ``python benchmarks/run_all.py`` (or ``formjax bench``) from the repository root.
"""
