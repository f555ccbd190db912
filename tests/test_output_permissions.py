"""Files formjax writes get an ordinary new file's permissions, ``0o666 & ~umask``."""

import os
import stat

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pytest

from formjax._io import atomic_write_text, write_json, write_parquet
from formjax.cli import main
from formjax.cli._files import save_figure


@pytest.fixture
def umask():
    """Set the process umask for one test; restore the old one afterwards."""
    old = os.umask(0o022)
    try:
        yield os.umask
    finally:
        os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def _write_all(folder) -> list:
    write_json(folder / "a.json", {"x": 1.5})
    write_parquet(folder / "b.parquet", {"x": np.arange(3.0)})
    fig, ax = plt.subplots(figsize=(1, 1))
    ax.plot([0, 1])
    save_figure(fig, folder / "c.png", dpi=20)
    atomic_write_text(folder / "d.txt", "text\n")
    return [folder / n for n in ("a.json", "b.parquet", "c.png", "d.txt")]


def test_written_files_are_readable_by_group_and_others_under_umask_022(tmp_path, umask):
    umask(0o022)
    for path in _write_all(tmp_path):
        mode = _mode(path)
        assert mode == 0o644, f"{path.name}: {oct(mode)}"
        assert mode & stat.S_IRGRP and mode & stat.S_IROTH
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]


def test_written_files_follow_a_stricter_umask(tmp_path, umask):
    umask(0o077)
    for path in _write_all(tmp_path):
        assert _mode(path) == 0o600, path.name


def test_cli_output_file_under_umask_022(tmp_path, umask, monkeypatch):
    umask(0o022)
    monkeypatch.chdir(tmp_path)
    assert main(["scenario", "init", "--out", "s.toml"]) == 0
    assert _mode(tmp_path / "s.toml") == 0o644
