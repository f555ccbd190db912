"""``formjax --help``, every subcommand's ``--help`` and every argument error answer before
JAX (or equinox, diffrax, cvxpy, matplotlib) is imported.

Structural, not timed: a fresh interpreter runs the command line and reports which heavy
packages ended up in ``sys.modules`` (``benchmarks/cli_startup.py`` times it).
"""

import json
import os
import pathlib
import subprocess
import sys

import pytest

from formjax.cli import COMMANDS

ROOT = pathlib.Path(__file__).resolve().parents[1]
HEAVY = ("jax", "jaxlib", "equinox", "diffrax", "optax", "cvxpy", "matplotlib", "pyarrow")

PROBE = """
import contextlib, io, json, sys
from formjax.cli import main
out, err = io.StringIO(), io.StringIO()
with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
    try:
        code = main(sys.argv[1:])
    except SystemExit as exc:
        code = exc.code
heavy = sorted({m.split('.')[0] for m in sys.modules} & set(HEAVY))
print(json.dumps({"code": code, "heavy": heavy, "out": out.getvalue(), "err": err.getvalue()}))
"""


def _probe(argv, tmp_path):
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    code = f"HEAVY = {HEAVY!r}\n" + PROBE
    done = subprocess.run(
        [sys.executable, "-c", code, *argv],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


CASES = [
    ["--help"],
    ["--version"],
    *[[name, "--help"] for name in COMMANDS],
    ["scenario", "init", "--help"],
    ["montecarlo", "--runs", "0"],
    ["montecarlo", "--horizon", "10", "--tail", "20"],
    ["paper", "--gamma", "nan"],
    ["synthesize", "--kappa", "1"],
    ["tune", "--tune", "c,nope"],
    ["no-such-command"],
]


@pytest.mark.parametrize("argv", CASES, ids=" ".join)
def test_help_and_argument_errors_do_not_import_jax(argv, tmp_path):
    res = _probe(argv, tmp_path)
    assert res["heavy"] == [], f"{argv} imported {res['heavy']}"
    if "--help" in argv or "--version" in argv:
        assert res["code"] == 0 and ("usage: formjax" in res["out"] or "formjax " in res["out"])
    else:
        assert res["code"] == 2, res
        assert "error:" in res["err"] and "Traceback" not in res["err"]
    assert not list(tmp_path.iterdir())  # nothing written


def test_the_probe_sees_heavy_imports(tmp_path):
    """The check can fail: a command that runs does import JAX."""
    res = _probe(
        ["scenario", "check", str(ROOT / "formjax" / "scenarios" / "paper.toml")], tmp_path
    )
    assert res["code"] == 0, res
    assert "jax" in res["heavy"]


def test_import_formjax_is_lazy_and_complete():
    code = (
        "import sys, formjax\n"
        "before = 'jax' in sys.modules\n"
        "names = formjax.__all__\n"
        "ok = all(hasattr(formjax, n) for n in names)\n"
        "print(before, ok, len(names), 'run_study' in names, formjax.engine.__name__)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    assert done.stdout.split()[:2] == ["False", "True"], done.stdout
    assert done.stdout.split()[3:] == ["True", "formjax.engine"], done.stdout


def test_public_names_shadow_submodules_of_the_same_name():
    code = (
        "import pkgutil, formjax\n"
        "from formjax import simulate, design\n"
        "subs = {m.name for m in pkgutil.iter_modules(formjax.__path__)}\n"
        "both = sorted(subs & set(formjax.__all__))\n"
        "print(callable(simulate), callable(design), callable(formjax.simulate), both,\n"
        "      sorted(formjax._SHADOWED))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    )
    flags, both, shadowed = done.stdout.strip().split(" [")
    assert flags == "True True True"
    assert both == shadowed, done.stdout  # every collision is listed in formjax._SHADOWED
