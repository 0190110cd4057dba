"""Experiment definitions by name or path: a Python file of `experiments/` (or any path to one)
that defines `config(preset_name) -> ExperimentConfig` and `run(config, *, log, progress)`."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import ModuleType

from wmjax.config import ConfigError

EXPERIMENTS_DIR = Path(__file__).resolve().parents[2] / "experiments"
"""The paper's experiment definitions (main, supp1, supp2), beside the package."""


def experiment_path(name: str) -> Path:
    """The file of experiment `name`: `experiments/<name>.py`, or `name` itself if it is a path
    to a .py file; a ConfigError naming the known experiments otherwise."""
    if name.endswith(".py"):
        path = Path(name)
    else:
        path = EXPERIMENTS_DIR / f"{name}.py"
    if not path.is_file():
        known = sorted(p.stem for p in EXPERIMENTS_DIR.glob("*.py") if not p.stem.startswith("_"))
        raise ConfigError(
            f"experiment={name!r} is invalid: allowed {' | '.join(known)} (files in "
            f"{EXPERIMENTS_DIR}) or a path to an experiment .py file"
        )
    return path


def load_experiment(name: str) -> ModuleType:
    """Load the experiment definition `name` (see `experiment_path`) as a module."""
    path = experiment_path(name)
    spec = importlib.util.spec_from_file_location(f"wmjax_experiment_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    for hook in ("config", "run"):
        if not callable(getattr(module, hook, None)):
            raise ConfigError(f"experiment={name!r} is invalid: {path} defines no {hook}()")
    return module
