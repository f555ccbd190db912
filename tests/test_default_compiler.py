"""The bitwise properties with XLA's default compiler settings, the ones users run.

The rest of the suite compiles with faster-compiling XLA:CPU settings (tests/conftest.py:
no LLVM backend optimisations, the classic fusion emitters, no FMA), which change the
numbers at round-off only. Vectorisation is the optimisation most likely to make a run's
numbers depend on where it sits in a block, so the independence of the device count and of
the block a run lands in is checked here in a subprocess with XLA's defaults: the paper
example on the exponential kernel and with a random digraph per run (per-run matrix
functions), on one device and on two. Its numbers also agree with this process's (the
suite's settings) to round-off.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
from _suite_flags import SUITE_XLA_FLAGS

from formjax.engine import EngineOptions
from formjax.montecarlo import run_study

ROOT = str(pathlib.Path(__file__).resolve().parents[1])

SHORT = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)

SCRIPT = """
import sys
import jax
jax.config.update("jax_num_cpu_devices", 2)
jax.config.update("jax_enable_x64", True)
import numpy as np
import formjax
from formjax import InitialConditions, RandomDigraph
from formjax.engine import EngineOptions
from formjax.montecarlo import run_study

flags = __import__("os").environ.get("XLA_FLAGS", "")
assert not any(f in flags for f in ("optimization_level", "fusion_emitters", "max_isa"))
ex = formjax.paper_example()
short = EngineOptions(horizon=2.0, tail=1.0, dt=0.25, check_dt=False)
graphs = InitialConditions(graphs=RandomDigraph(4, mean_in_degree=2.0))
out = {}
for name, initial in (("fixed", None), ("random", graphs)):
    for devices, chunk in ((1, 16), (2, 48)):
        r = run_study(
            ex.system, ex.params, runs=40, seed=3, options=short, initial=initial,
            chunk=chunk, devices=devices,
        )
        for k, v in r.metrics.items():
            out[f"{name}/{devices}/{k}"] = v
np.savez(sys.argv[1], **out)
"""


def _default_level_env() -> dict:
    env = dict(os.environ, PYTHONPATH=ROOT, JAX_PLATFORMS="cpu")
    # drop the suite's compiler flags (tests/conftest.py), keep any other
    suite = {f.split("=")[0] for f in SUITE_XLA_FLAGS}
    flags = [f for f in env.get("XLA_FLAGS", "").split() if f.split("=")[0] not in suite]
    env["XLA_FLAGS"] = " ".join(flags)
    return env


def run_at_default_level(script: str, *args: str) -> str:
    """Run the Python ``script`` in a subprocess compiling at XLA's default level; its stdout."""
    proc = subprocess.run(
        [sys.executable, "-c", script, *args],
        env=_default_level_env(),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def test_device_and_block_independence_at_the_default_level(paper, tmp_path):
    out = tmp_path / "default.npz"
    run_at_default_level(textwrap.dedent(SCRIPT), str(out))
    got = dict(np.load(out))
    for name in ("fixed", "random"):
        one = {k.split("/", 2)[2]: v for k, v in got.items() if k.startswith(f"{name}/1/")}
        two = {k.split("/", 2)[2]: v for k, v in got.items() if k.startswith(f"{name}/2/")}
        assert one.keys() == two.keys() and "ultimate_bound" in one
        for k in one:
            assert np.array_equal(one[k], two[k], equal_nan=True), (name, k)
        assert np.all(np.isfinite(one["ultimate_bound"])) and one["ultimate_bound"].min() > 0
    # this process (the suite's compiler settings) computes the same numbers to round-off
    mine = run_study(paper.system, paper.params, runs=40, seed=3, options=SHORT, chunk=16)
    for k in ("ultimate_bound", "peak_error", "final_error", "control_energy"):
        np.testing.assert_allclose(mine.metrics[k], got[f"fixed/1/{k}"], rtol=1e-11, atol=0)
    assert np.array_equal(mine.metrics["run"], got["fixed/1/run"])
