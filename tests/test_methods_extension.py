"""docs/methods.md, "Add a method": the worked example, a method defined and registered outside
`wmjax.methods` in one file that is also an experiment definition, runs through the continual
loop at the smoke scale; the loop trains it from its declarations alone, and an `ast` walk of the
loop's modules finds no comparison with a method's name or its rows' source."""

from __future__ import annotations

import ast
import dataclasses
import json
import re
from pathlib import Path

import jax
import numpy as np
import pytest

import wmjax.config.methods as config_methods
import wmjax.methods
from wmjax.config import ConfigError, ExperimentConfig
from wmjax.continual import build_loop_programs, run_continual
from wmjax.continual.schedule import member_groups
from wmjax.continual.state import initial_state, memory_sizes
from wmjax.infra.checkpoint import restore_latest_verified
from wmjax.methods import REGISTRY, Method, register
from wmjax.methods.base import ROWS
from wmjax.pipeline.experiments import load_experiment

ROOT = Path(__file__).resolve().parents[1]


def example_code() -> str:
    """The ```python block of docs/methods.md's "Add a method" section."""
    text = (ROOT / "docs" / "methods.md").read_text(encoding="utf-8")
    section = text.split("## Add a method", 1)[1].split("\n## ", 1)[0]
    (code,) = re.findall(r"```python\n(.*?)```", section, re.S)
    return code


@pytest.fixture
def registry(monkeypatch):
    """The methods' registry, restored after the test (the example registers a method)."""
    monkeypatch.setattr(wmjax.methods, "REGISTRY", dict(REGISTRY))
    monkeypatch.setattr(config_methods, "_REGISTERED", dict(config_methods._REGISTERED))
    return wmjax.methods.REGISTRY


def test_the_worked_example_trains_beside_the_papers_methods(fake_latents, tmp_path, registry):
    path = tmp_path / "grad_magnitude.py"
    path.write_text(example_code(), encoding="utf-8")
    assert len(example_code().splitlines()) <= 60
    experiment = load_experiment(str(path))  # registers the method
    assert "grad_magnitude" in registry
    config = experiment.config("smoke")
    assert config.methods[-1] == "grad_magnitude" and not config.a2c.enabled
    methods = ("with_rehearsal", "without_rehearsal", "grad_magnitude")
    config = dataclasses.replace(config, methods=methods, replications=1)
    assert ExperimentConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config

    rng = np.random.default_rng(0)
    train = {t: fake_latents(rng, i) for i, t in enumerate(config.tasks)}
    test = {t: fake_latents(rng, i, 2) for i, t in enumerate(config.tasks)}
    programs = build_loop_programs(config)
    (results,) = run_continual(programs, train, test, tmp_path / "run", progress=False, log=print)

    first = results["schedule"][0]["epochs"]
    mine = np.asarray(results["test_loss"]["grad_magnitude"])
    fine_tuning = np.asarray(results["test_loss"]["without_rehearsal"])
    np.testing.assert_allclose(mine[:first], fine_tuning[:first], rtol=1e-6)  # nothing kept yet
    assert not np.allclose(mine[first:], fine_tuning[first:], rtol=0, atol=0)  # its pull acts
    assert "train_and_score[rows=none,penalty=grad_magnitude,fills_reservoir=False]" in (
        programs.trace_counts
    )
    sizes = memory_sizes(programs)
    assert sizes["stored_bytes"]["grad_magnitude"] == 2 * sizes["snapshot_bytes"]

    groups = member_groups(config, 1)
    index = next(i for i, g in enumerate(groups) if g[0].method == "grad_magnitude")
    template = initial_state(programs, groups[index])
    _, final, _ = restore_latest_verified(
        tmp_path / "run" / "checkpoints" / f"group{index}", template
    )
    total = np.concatenate([np.ravel(x) for x in jax.tree.leaves(final.penalty_state.total)])
    assert np.all(np.isfinite(total)) and np.all(total >= 0) and total.max() > 0


def test_register_refuses_a_builtin_name_and_a_config_refuses_an_unregistered_one(registry):
    with pytest.raises(ValueError, match="built-in"):
        register(Method(name="ewc", summary="another EWC"))
    with pytest.raises(ValueError, match="identifier"):
        register(Method(name="my method", summary="spaces"))
    assert "nowhere" not in registry
    with pytest.raises(ConfigError, match="names among"):
        ExperimentConfig(methods=("with_rehearsal", "without_rehearsal", "nowhere"))


LOOP_PACKAGES = ("continual", "controller", "world_model", "models", "pipeline")
"""The loop: what trains a method from its declarations (`wmjax/methods/` holds the methods)."""


def compared_tags(source: str) -> list[tuple[int, str]]:
    """(line, tag) of each comparison in `source` against a method's name or a `Method.rows`
    source, as a string constant: `x == "ewc"`, `x != "pool"`, `x in ("si", "mas")`."""
    tags = set(config_methods.BUILTIN_METHODS) | set(ROWS)
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Compare):
            for operand in (node.left, *node.comparators):
                items = (
                    operand.elts
                    if isinstance(operand, (ast.Tuple, ast.List, ast.Set))
                    else [operand]
                )
                found += [
                    (node.lineno, item.value)
                    for item in items
                    if isinstance(item, ast.Constant) and item.value in tags
                ]
    return found


def test_the_loop_compares_no_method_name_or_tag() -> None:
    files = [
        p for package in LOOP_PACKAGES for p in sorted((ROOT / "wmjax" / package).rglob("*.py"))
    ]
    assert len(files) > 30  # the walk saw the loop's modules
    found = [
        f"{path.relative_to(ROOT)}:{line} compares {tag!r}"
        for path in files
        for line, tag in compared_tags(path.read_text(encoding="utf-8"))
    ]
    assert found == []


@pytest.mark.parametrize(
    ("source", "expected"),
    [
        ("if method == 'ewc':\n    pass\n", [(1, "ewc")]),
        ('ok = spec.rows != "pool"\n', [(1, "pool")]),
        ("x = name in ('si', 'other', 'joint')\n", [(1, "si"), (1, "joint")]),
        ("y = penalty is None and rows == ROWS[0]\n", []),
    ],
)
def test_a_planted_comparison_is_found(source: str, expected: list) -> None:
    assert compared_tags(source) == expected
