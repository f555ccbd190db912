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


def test_every_scheduled_group_is_a_test_group():
    """The workers' schedule (tests/conftest.py, slowest first) names only groups that exist:
    test files, notebooks and the presets the README's own-system block runs on."""
    import conftest
    from test_docs import OWN_SYSTEM_PRESETS

    notebooks = (p.stem for p in (ROOT / "notebooks" / "src").glob("[0-9][0-9]_*.py"))
    items = {f"test_notebook_runs_at_small_sizes[{n}]" for n in notebooks}
    items |= {f"test_readme_own_system_block_runs_verbatim[{p}]" for p in OWN_SYSTEM_PRESETS}
    for group in conftest._SLOW_FIRST:
        assert group in items or (ROOT / group).is_file(), group
    assert len(set(conftest._SLOW_FIRST)) == len(conftest._SLOW_FIRST)
