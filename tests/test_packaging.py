"""The install is reproducible: every declared dependency is pinned by the lock
(constraints.txt), each pin satisfies pyproject's lower bound, and this environment (made by
`make install`) holds exactly the locked versions."""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
INSTALLED_EXTRAS = ("dev", "analysis")  # what `make install` asks for


def _name(requirement: str) -> str:
    return re.split(r"[\[<>=!~ ;]", requirement, maxsplit=1)[0].strip().lower().replace("_", "-")


def _version_tuple(version: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", version.split("+")[0]))


def _declared() -> dict[str, str]:
    """name -> requirement, for the dependencies and the extras make install installs."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = list(project["dependencies"])
    for extra in INSTALLED_EXTRAS:
        requirements += project["optional-dependencies"][extra]
    return {_name(r): r for r in requirements}


def _lock() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            name, version = line.split("==")
            pins[name.strip().lower().replace("_", "-")] = version.strip()
    return pins


def test_every_declared_dependency_is_locked_at_or_above_its_lower_bound():
    lock = _lock()
    for name, requirement in _declared().items():
        assert name in lock, (
            f"{name} is declared in pyproject.toml but not pinned in constraints.txt"
        )
        bound = re.search(r">=\s*([\w.]+)", requirement) or re.search(
            r"==\s*([\w.+]+)", requirement
        )
        assert bound, f"{requirement} has no lower bound"
        assert _version_tuple(lock[name]) >= _version_tuple(bound.group(1)), (name, lock[name])


def test_ruff_is_pinned_exactly():
    assert re.fullmatch(r"ruff==[\d.]+", _declared()["ruff"])


def test_this_environment_has_the_locked_versions():
    lock = _lock()
    for name in _declared():
        try:
            installed = metadata.version(name)
        except metadata.PackageNotFoundError:
            pytest.fail(f"{name} is declared but not installed: run make install")
        assert installed == lock[name], f"{name}: installed {installed}, locked {lock[name]}"


def test_the_long_files_run_first_in_make_test():
    """`make test` keeps the suite's order (conftest's LONG_FILES first): every file named
    there exists, once, and xdist is told not to re-sort the files by their number of tests."""
    from conftest import LONG_FILES

    assert len(set(LONG_FILES)) == len(LONG_FILES)
    assert [name for name in LONG_FILES if not (ROOT / "tests" / name).is_file()] == []
    test_recipe = re.search(r"^test:.*\n\t(.*)$", (ROOT / "Makefile").read_text(), re.M)
    assert test_recipe and "--dist loadfile --no-loadscope-reorder" in test_recipe.group(1)
