"""Build the notebooks from their reviewable sources, and optionally run them.

Each notebook is written as a plain Python file in ``notebooks/src/`` in the "percent"
format: ``# %%`` starts a code cell, ``# %% [markdown]`` a markdown cell whose lines are
comments (``# `` is stripped). A code cell header may carry tags, e.g.
``# %% tags=["readme-figure"]``. The ``.ipynb`` files in ``notebooks/`` are generated
from these sources, without outputs, and are what a reader opens.

Usage (from the repository root)::

    python notebooks/_build.py            # write notebooks/*.ipynb from notebooks/src/*.py
    python notebooks/_build.py --check    # fail if a committed .ipynb is out of date
    python notebooks/_build.py --execute  # also run each notebook at its default sizes,
                                          # report the wall time and save the cell tagged
                                          # "readme-figure" as notebooks/figures/<name>.png
    python notebooks/_build.py --execute --keep /tmp/nb   # ... and keep executed copies

``--execute`` runs the notebooks with nbclient (kernel ``python3``) and leaves the
``.ipynb`` files without outputs; the executed copies are not kept.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import pathlib
import re
import sys
import time

import nbformat

HERE = pathlib.Path(__file__).resolve().parent
SRC = HERE / "src"
FIGURES = HERE / "figures"
KERNEL = {"display_name": "Python 3", "language": "python", "name": "python3"}
_HEADER = re.compile(r"^# %%(?P<md> \[markdown\])?(?:\s+tags=(?P<tags>\[.*\]))?\s*$")


def parse(text: str) -> list:
    """The cells of a percent-format source (text before the first ``# %%`` is dropped)."""
    cells, kind, tags, lines = [], None, [], []

    def flush():
        if kind is None:
            return
        body = "\n".join(lines).strip("\n")
        if kind == "markdown":
            cell = nbformat.v4.new_markdown_cell(body)
        else:
            cell = nbformat.v4.new_code_cell(body)
        if tags:
            cell.metadata["tags"] = tags
        cells.append(cell)

    for line in text.splitlines():
        m = _HEADER.match(line)
        if m:
            flush()
            kind = "markdown" if m.group("md") else "code"
            tags = json.loads(m.group("tags")) if m.group("tags") else []
            lines = []
            continue
        if kind == "markdown":
            if line.startswith("# "):
                line = line[2:]
            elif line.startswith("#"):
                line = line[1:]
        lines.append(line)
    flush()
    return cells


def build(source: pathlib.Path) -> nbformat.NotebookNode:
    """The notebook of one source file, without outputs or execution counts."""
    nb = nbformat.v4.new_notebook()
    nb.cells = parse(source.read_text())
    for i, cell in enumerate(nb.cells):
        cell.id = f"{source.stem[:2]}-{i:02d}"  # stable ids keep rebuilds byte-identical
    nb.metadata["kernelspec"] = KERNEL
    nb.metadata["language_info"] = {"name": "python"}
    return nb


def render(nb) -> str:
    return nbformat.writes(nb) + "\n"


def sources() -> list[pathlib.Path]:
    return sorted(SRC.glob("[0-9][0-9]_*.py"))


def target(source: pathlib.Path) -> pathlib.Path:
    return HERE / (source.stem + ".ipynb")


def execute(nb, *, timeout: int = 600, env: dict | None = None, cwd=HERE):
    """Run a notebook in a fresh python3 kernel (environment ``env``); returns the copy."""
    from nbclient import NotebookClient

    client = NotebookClient(
        nbformat.reads(nbformat.writes(nb), as_version=4),
        timeout=timeout,
        kernel_name="python3",
        resources={"metadata": {"path": str(cwd)}},
    )
    kwargs = {} if env is None else {"env": env}
    return client.execute(**kwargs)


def readme_figure(nb) -> bytes | None:
    """The PNG shown by the cell tagged ``readme-figure`` (the last image if several)."""
    png = None
    for cell in nb.cells:
        if "readme-figure" not in cell.metadata.get("tags", []):
            continue
        for out in cell.get("outputs", []):
            data = out.get("data", {})
            if "image/png" in data:
                png = base64.b64decode(data["image/png"])
    return png


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="fail if a .ipynb is out of date")
    ap.add_argument("--execute", action="store_true", help="run at default sizes, save figures")
    ap.add_argument("--keep", metavar="DIR", help="with --execute: save executed copies here")
    ap.add_argument("names", nargs="*", help="notebook name prefixes (default: all)")
    args = ap.parse_args(argv)
    srcs = [s for s in sources() if not args.names or any(s.stem.startswith(n) for n in args.names)]
    stale = []
    for src in srcs:
        nb = build(src)
        text = render(nb)
        out = target(src)
        if args.check:
            if not out.exists() or out.read_text() != text:
                stale.append(out.name)
            continue
        out.write_text(text)
        print(f"wrote {out.relative_to(HERE.parent)}")
        if args.execute:
            env = dict(os.environ)
            env.pop("FORMJAX_NOTEBOOK_SMALL", None)
            env.pop("MPLBACKEND", None)
            root = str(HERE.parent)
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
            t0 = time.perf_counter()
            done = execute(nb, env=env)
            wall = time.perf_counter() - t0
            print(f"  executed {out.name} at default sizes in {wall:.1f} s")
            if args.keep:
                keep = pathlib.Path(args.keep)
                keep.mkdir(parents=True, exist_ok=True)
                nbformat.write(done, keep / out.name)
            png = readme_figure(done)
            if png is not None:
                FIGURES.mkdir(exist_ok=True)
                fig = FIGURES / (src.stem + ".png")
                fig.write_bytes(png)
                print(f"  saved {fig.relative_to(HERE.parent)}")
    if stale:
        print("out of date (run python notebooks/_build.py): " + ", ".join(stale))
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
