"""Every code block of the README and of docs/*.md runs, as written.

- ``python`` blocks: the blocks of one page, in order, as one script in a fresh process
  (they may configure JAX's devices, which only a fresh process allows), in a temporary
  folder; it must exit 0 without a traceback.
- ``bash`` blocks: the README's "Your own system" block, line by line in a temporary
  folder, each line a ``formjax`` command run through ``formjax.cli.main`` in this process
  (each must return 0, with no traceback), on every shipped system it is meant for, with
  its plots. Other pages show commands inline, not as blocks.
- ``toml`` blocks parse, and a block with a ``[model]`` table loads as a scenario.

The Quickstart's two commands are the exception: ``tests/test_packaging.py`` checks that
they are what CI runs (installing the package and running this suite), and
``tests/test_paper_cli.py`` runs ``formjax paper``.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from formjax.cli import main

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted(
    p
    for p in [ROOT / "README.md", ROOT / "benchmarks" / "README.md", *(ROOT / "docs").glob("*.md")]
    if p.is_file()
)
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", flags=re.M | re.S)
OWN_SYSTEM = "Your own system"
# the systems the README's "Your own system" block is run on (its own preset first)
OWN_SYSTEM_PRESETS = ("double_integrator", "flexible_joint")
# The arm has no certified design at its own gamma 3.33: `synthesize --method
# s-procedure` walks gamma up by continuation to the largest gamma it certifies (about
# 0.126, minutes: every stage solves LMIs of dimension 70) and exits 1, saying so. Here
# the walk is cut to its coarse start (the largest gamma the file's gains certify, to 50 %)
# without a re-design stage or the final polish: the same report and exit; the stages
# are exercised by tests/test_design.py and notebook 07, the full walk is `formjax
# synthesize --scenario flexible_joint --method s-procedure`.
SHORT_WALK = {"flexible_joint": {"max_stages": 1, "rounds": 1, "gamma_rtol": 0.5, "polish": False}}
NOT_REACHED = "NOT certified at the asked gamma"


def _blocks(page: Path):
    """``(section, language, code)`` of every fenced block of ``page``."""
    text = page.read_text()
    out = []
    for m in FENCE.finditer(text):
        heads = re.findall(r"^#+ (.*)$", text[: m.start()], flags=re.M)
        out.append((heads[-1].strip() if heads else "", m.group(1), m.group(2)))
    return out


def _rel(page):
    return str(page.relative_to(ROOT))


def _commands(code: str):
    """The command lines of a bash block (comments and blank lines dropped)."""
    lines = []
    for raw in code.splitlines():
        words = shlex.split(raw, comments=True)
        if words:
            lines.append(words)
    return lines


def _run_formjax(words, cwd: Path, capsys, *, exit_one_if=None):
    """Run one command line; it must return 0 (or 1 when ``exit_one_if`` is in its
    output: a documented refusal, not a failure), with no traceback."""
    assert words[0] == "formjax", f"a bash block may hold formjax commands only: {words}"
    old = os.getcwd()
    os.chdir(cwd)
    try:
        try:
            rc = main(words[1:])
        except SystemExit as exc:  # argparse's error path
            rc = exc.code
    finally:
        os.chdir(old)
    out, err = capsys.readouterr()
    ok = rc == 0 or (rc == 1 and exit_one_if is not None and exit_one_if in out)
    assert ok, f"`{shlex.join(words)}` exited {rc}:\n{out[-2000:]}\n{err[-2000:]}"
    assert "Traceback" not in out + err
    return out


PYTHON_PAGES = [p for p in PAGES if any(lang == "python" for _, lang, _ in _blocks(p))]
TOML_BLOCKS = [
    pytest.param(code, id=f"{_rel(page)}-{i}")
    for page in PAGES
    for i, (_, lang, code) in enumerate(_blocks(page))
    if lang == "toml"
]


def test_every_block_is_of_a_kind_the_suite_runs():
    for page in PAGES:
        for section, lang, _ in _blocks(page):
            where = f"{_rel(page)} [{section}]: ```{lang}"
            assert lang in ("python", "bash", "toml"), where
            if lang == "bash":  # the two kinds of command block this file runs
                assert page.name == "README.md", where
                assert section in ("Quickstart", OWN_SYSTEM), where


def test_readme_is_a_guide_and_its_links_resolve():
    assert len((ROOT / "README.md").read_text().splitlines()) < 250
    for page in PAGES:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", page.read_text()):
            if not target.startswith(("http://", "https://")):
                assert (page.parent / target).exists(), f"{_rel(page)} links to {target}"


@pytest.mark.parametrize("page", PYTHON_PAGES, ids=_rel)
def test_python_blocks_run(page, tmp_path):
    code = "\n\n".join(c for _, lang, c in _blocks(page) if lang == "python")
    script = tmp_path / "blocks.py"
    script.write_text(code)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    proc = subprocess.run(
        [sys.executable, str(script)], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr


@pytest.mark.parametrize("code", TOML_BLOCKS)
def test_toml_blocks_parse(code):
    import formjax as fj

    data = tomllib.loads(code)
    if "model" in data:
        assert fj.load_scenario(data).system is not None


def _own_system_block() -> str:
    found = [c for s, lang, c in _blocks(ROOT / "README.md") if s == OWN_SYSTEM and lang == "bash"]
    assert len(found) == 1, "README.md needs one bash block under 'Your own system'"
    return found[0]


@pytest.mark.slow
@pytest.mark.parametrize("preset", OWN_SYSTEM_PRESETS)
def test_readme_own_system_block_runs_verbatim(preset, tmp_path, capsys, monkeypatch):
    import functools
    import importlib

    # the module (the package's `formjax.design` attribute is the function of that name)
    design_module = importlib.import_module("formjax.design")
    if preset in SHORT_WALK:
        walk = functools.partial(design_module.continuation_design, **SHORT_WALK[preset])
        monkeypatch.setattr(design_module, "continuation_design", walk)
    code = _own_system_block()
    own = re.search(r"--preset (\w+)", code)
    assert own and own.group(1) == OWN_SYSTEM_PRESETS[0], "the block starts from a preset"
    lines = _commands(code.replace(f"--preset {own.group(1)}", f"--preset {preset}"))
    assert [w[1] for w in lines] == [
        "scenario",
        "scenario",
        "montecarlo",
        "synthesize",
        "tune",
        "montecarlo",
    ]
    for words in lines:
        refusal = NOT_REACHED if preset in SHORT_WALK and words[1] == "synthesize" else None
        out = _run_formjax(words, tmp_path, capsys, exit_one_if=refusal)
        if refusal:  # the walk's report: its stages and why it stopped
            assert "S-procedure design by continuation to gamma = 3.33" in out
            assert "the target 3.33 NOT reached" in out
    for folder in ("study", "tuned", "tuned_study"):
        assert list((tmp_path / folder).glob("*.png")), f"no plot in {folder}/"
    assert (tmp_path / "tuned" / "scenario.toml").is_file()
    assert (tmp_path / "tuned_study" / "summary.json").is_file()
