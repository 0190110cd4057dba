"""The import contract of `wmjax.levels`: an `ast` walk of every module of the package and of
`experiments/` finds no import from a higher level or of an entry point, and importing every
library module changes nothing in the process (no `XLA_FLAGS`, no JAX backend started)."""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from wmjax.levels import ENTRY_POINTS, LEVELS, level_of

ROOT = Path(__file__).resolve().parents[1]


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imported_modules(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, module) of every wmjax/experiments import in `source`, relative ones resolved;
    `from wmjax.x import y` counts as `wmjax.x.y` where y is a module, else `wmjax.x` (both
    belong to the same level unless y is a subpackage, which is what the longest prefix checks)."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
    return [(line, name) for line, name in found if name.split(".")[0] in ("wmjax", "experiments")]


def violations(source: str, module: str, is_package: bool = False) -> list[str]:
    """Each import of `source` (the text of `module`) that breaks the contract, as one line."""
    own = level_of(module)
    bad = []
    for line, target in imported_modules(source, module, is_package):
        name = target
        while name not in ("wmjax", "experiments") and not _is_module(name):
            name = name.rpartition(".")[0]  # `from wmjax.x import function`: the module x
        if name == "wmjax" and target != "wmjax":
            name = target  # `from wmjax import x`: the module x
        if name in ENTRY_POINTS and name != module and module not in ENTRY_POINTS[:1]:
            bad.append(f"{module}:{line} imports the entry point {name}")
        elif level_of(name) < own:
            bad.append(
                f"{module}:{line} imports {name} ({LEVELS[level_of(name)][0]}) from below it "
                f"({LEVELS[own][0]})"
            )
    return bad


def _is_module(name: str) -> bool:
    path = ROOT.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def library_files() -> list[Path]:
    return sorted([*(ROOT / "wmjax").rglob("*.py"), *(ROOT / "experiments").glob("*.py")])


def test_every_module_has_a_level() -> None:
    for path in library_files():
        level_of(module_name(path))  # raises for a module in no level


def test_no_module_imports_upward_or_an_entry_point() -> None:
    found = []
    for path in library_files():
        found += violations(path.read_text(), module_name(path), path.name == "__init__.py")
    assert not found, "\n".join(found)


@pytest.mark.parametrize(
    ("module", "source", "expected"),
    [
        ("wmjax.data.store", "from wmjax.continual import schedule\n", "from below it"),
        ("wmjax.models.vae", "import wmjax.analysis.plots\n", "from below it"),
        ("wmjax.pipeline.stages", "from wmjax.run import main\n", "entry point wmjax.run"),
        ("wmjax.infra.io", "from ..analysis.report import write_report\n", "from below it"),
    ],
)
def test_a_planted_upward_import_is_found(module: str, source: str, expected: str) -> None:
    """The checker itself can fail: a planted upward import (absolute, relative, of an entry
    point) is reported."""
    found = violations(source, module)
    assert len(found) == 1 and expected in found[0], found


def test_a_downward_import_passes() -> None:
    assert violations("from wmjax.infra.io import write_json\n", "wmjax.data.store") == []
    assert violations("from . import plan\n", "wmjax.continual.core") == []


IMPORT_ALL = """
import importlib, json, os, sys
import tensorboardX  # sets CRC32C_SW_MODE on import (its crc32c helper): not ours to check
before = dict(os.environ)
for name in json.loads(sys.argv[1]):
    importlib.import_module(name)
import jax._src.xla_bridge as xb
changed = sorted(k for k in set(before) | set(os.environ) if before.get(k) != os.environ.get(k))
print(json.dumps({"changed": changed, "backends": sorted(xb._backends)}))
"""


def test_importing_the_library_has_no_side_effects() -> None:
    """Every library module (all but the entry points) imported in a fresh interpreter without
    `XLA_FLAGS`: the environment is unchanged and no JAX backend has started."""
    names = [
        module_name(p)
        for p in sorted((ROOT / "wmjax").rglob("*.py"))
        if module_name(p) not in ENTRY_POINTS
    ]
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    done = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL, json.dumps(names)],
        capture_output=True,
        text=True,
        env=env,
        cwd=ROOT,
        check=True,
        timeout=300,
    )
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result == {"changed": [], "backends": []}, result
