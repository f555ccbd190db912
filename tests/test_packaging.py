"""Packaging: the README Quickstart, .ci/run and the console script stay in sync."""

import importlib
import pathlib
import re
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _quickstart_commands():
    text = (ROOT / "README.md").read_text()
    match = re.search(r"^## Quickstart\s*$(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert match, "README.md has no '## Quickstart' section"
    blocks = re.findall(r"```bash\n(.*?)```", match.group(1), flags=re.S)
    return [line.strip() for b in blocks for line in b.strip().splitlines() if line.strip()]


def test_quickstart_has_exactly_two_commands():
    cmds = _quickstart_commands()
    assert len(cmds) == 2, cmds
    assert "formjax paper" in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_the_quickstart_test_command_verbatim():
    lines = [
        ln.strip()
        for ln in (ROOT / ".ci" / "run").read_text().splitlines()
        if ln.strip() and not ln.strip().startswith("#")
    ]
    assert lines[-1] == _quickstart_commands()[1]


def test_console_script_exists_and_resolves():
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    target = meta["project"]["scripts"]["formjax"]
    module, func = target.split(":")
    assert callable(getattr(importlib.import_module(module), func))
    assert meta["project"]["requires-python"].startswith(">=3.11")
    deps = " ".join(meta["project"]["dependencies"])
    for pkg in (
        "jax",
        "diffrax",
        "optax",
        "cvxpy",
        "clarabel",
        "matplotlib",
        "numpy",
        "scipy",
        "tqdm",
    ):
        assert pkg in deps
    assert "test" in meta["project"]["optional-dependencies"]
