"""Every Python block of README.md and docs/*.md runs as a newcomer would type it, on copies of
the suite's smoke run: its run and data directories stand in for the paths the blocks name."""

from __future__ import annotations

import os
import re
import shutil
import sys
import types
from pathlib import Path

import pytest

import wmjax.config.methods as config_methods
import wmjax.methods

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"```python\n(.*?)```", re.S)
RUN_PATHS = ("runs/cpu/seed0", "runs/nb")
"""The run directories the blocks name: each becomes a copy of the smoke run."""
DATA_PATHS = ("data/nb",)


def python_blocks() -> list[tuple[str, str]]:
    """(file:block number, code) of every ```python block of README.md and docs/*.md."""
    blocks = []
    for path in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        for index, match in enumerate(BLOCK.finditer(path.read_text(encoding="utf-8")), 1):
            blocks.append((f"{path.relative_to(ROOT)}#{index}", match.group(1)))
    return blocks


def test_the_docs_have_python_blocks():
    assert len(python_blocks()) >= 2  # docs/api.md's two, at least


@pytest.mark.parametrize("where,code", python_blocks(), ids=[w for w, _ in python_blocks()])
def test_a_docs_block_runs(where, code, smoke_run, tmp_path, monkeypatch):
    for name in RUN_PATHS:
        shutil.copytree(smoke_run / "run", tmp_path / name)
    for name in DATA_PATHS:
        shutil.copytree(smoke_run / "data", tmp_path / name)
    monkeypatch.chdir(tmp_path)  # the blocks' relative paths, and what they write, stay here
    monkeypatch.setitem(os.environ, "MPLBACKEND", "Agg")
    module = types.ModuleType("__docs__")  # a block runs as a module would (dataclasses
    monkeypatch.setitem(sys.modules, "__docs__", module)  # look their module up)
    monkeypatch.setattr(wmjax.methods, "REGISTRY", dict(wmjax.methods.REGISTRY))
    monkeypatch.setattr(config_methods, "_REGISTERED", dict(config_methods._REGISTERED))
    exec(compile(code, where, "exec"), module.__dict__)
