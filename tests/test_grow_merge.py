"""A run grows in place, and slices trained apart merge into one run, with real processes and
files (the loop-level equalities with a fresh run are in test_continual_shell): the reference
smoke run (2 replications) grown into the slice 0:2 of a 4-replication run trains nothing and
keeps its files; the slice 2:4 trains replications 2 and 3 alone (two members, as the
reference's groups: the session's compiled programs serve it); `python -m wmjax.merge` joins
the two into a run whose metrics.json holds each slice's replications, every number, and the
summaries of all four. What is not one experiment is refused in one line."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import run_cli

from wmjax.analysis.report import build_metrics
from wmjax.config import ConfigError, ExperimentConfig
from wmjax.infra.io import json_text
from wmjax.pipeline.merge import merge_runs
from wmjax.pipeline.rundir import prepare_run_dir


def _copy_v(smoke_run: Path, out: Path) -> Path:
    """A new run directory holding the reference run's V and latents only (V trains once)."""
    out.mkdir(parents=True)
    for name in ("vae", "latents"):
        shutil.copytree(smoke_run / "run" / name, out / name)
    return out


def _merge(*args: str | Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, TQDM_DISABLE="1")
    argv = [sys.executable, "-m", "wmjax.merge", *map(str, args)]
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)


def _digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def runs(smoke_run, tmp_path_factory):
    """{slice0, slice1, merged, before, data}: the two slices of a 4-replication run, their
    merge, and the digests of what the reference held before it grew into slice 0."""
    root = tmp_path_factory.mktemp("grow_merge")
    data = smoke_run / "data"
    first = root / "slice0"
    shutil.copytree(smoke_run / "run", first)
    (first / ".lock").unlink(missing_ok=True)
    before = {n: _digests(first / n) for n in ("checkpoints", "exposure_params", "vae")}
    before["log"] = (first / "log.jsonl").read_text()
    # the slices draw no figures (a sweep's slices need none): the merged run draws them
    result = run_cli(
        first, data, "--replications", "4", "--replication-range", "0:2", figures=False
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "growing" in result.stdout and "only the analysis runs again" in result.stdout
    second = _copy_v(smoke_run, root / "slice1")
    result = run_cli(
        second, data, "--replications", "4", "--replication-range", "2:4", figures=False
    )
    assert result.returncode == 0, result.stderr[-3000:]
    merged = root / "merged"
    result = _merge(merged, second, first, "--data-dir", data, "--no-progress")
    assert result.returncode == 0, result.stderr[-3000:]
    return {"slice0": first, "slice1": second, "merged": merged, "before": before, "data": data}


def _numbers(tree):
    """`tree` with NaN as a marker (NaN != NaN)."""
    if isinstance(tree, dict):
        return {k: _numbers(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_numbers(v) for v in tree]
    return "NaN" if isinstance(tree, float) and math.isnan(tree) else tree


def _metrics(out: Path) -> dict:
    return _numbers(json.loads((out / "metrics.json").read_text()))


def test_two_slices_merged_are_one_run_metric_for_metric(runs, smoke_run):
    merged, first, second = (_metrics(runs[k]) for k in ("merged", "slice0", "slice1"))
    reference = _metrics(smoke_run / "run")
    assert first["replications"] == reference["replications"]  # growing trained nothing
    assert first["replication_range"] == [0, 2] and second["replication_range"] == [2, 4]
    assert merged["replications"] == first["replications"] + second["replications"]
    assert "replication_range" not in merged
    recomputed = build_metrics(merged["tasks"], merged["replications"])["summary"]
    assert merged["summary"] == _numbers(json.loads(json_text(recomputed)))  # strict JSON
    assert len(merged["field_metrics"]["per_member"]["with_rehearsal"]["final_loss"]) == 4
    csv = (runs["merged"] / "metrics.csv").read_text().splitlines()
    first_csv = (runs["slice0"] / "metrics.csv").read_text().splitlines()
    second_csv = (runs["slice1"] / "metrics.csv").read_text().splitlines()
    assert csv == first_csv + second_csv[1:]  # the slice names its replications: 2, 3
    report = (runs["merged"] / "report.md").read_text()
    assert "loss_curves_rep3" in report and "4 replications" in report
    assert not (runs["slice1"] / "figures").exists()  # drawn by the merge alone
    layout = json.loads((runs["merged"] / "layout.json").read_text())
    assert [m for g in layout["groups"] for m in g if m.startswith("rep2.")]


def test_a_report_row_names_the_replications_it_needs_and_the_command(runs):
    rows = _metrics(runs["merged"])["scorecard"]
    needs = [r["needed"] for r in rows if (r.get("needed") or {}).get("replications")]
    assert needs and all("command" not in n for n in needs)  # metrics.json: no paths
    report = (runs["merged"] / "report.md").read_text()
    count = needs[0]["replications"]
    assert f"{count} replications would exclude 0 with 80% probability" in report
    command = f"`python -m wmjax.run --preset smoke --seed 0 --data-dir {runs['data']} --out "
    assert command in report and f"--replications {count}`" in report


def test_growing_leaves_the_finished_replications_untouched(runs):
    first, before = runs["slice0"], runs["before"]
    for name in ("checkpoints", "exposure_params", "vae"):
        assert _digests(first / name) == before[name], name
    assert (first / "log.jsonl").read_text() == before["log"]
    config = json.loads((first / "config.json").read_text())
    assert config["replications"] == 4 and config["replication_range"] == "0:2"


def test_a_run_never_shrinks_and_keeps_its_other_fields(runs):
    first, data = runs["slice0"], runs["data"]
    shrink = run_cli(first, data, "--replications", "4", "--replication-range", "0:1")
    assert shrink.returncode == 2
    line = shrink.stderr.strip()
    assert "\n" not in line and "replications=4" in line and "never shrinks" in line
    config = ExperimentConfig.from_dict(json.loads((first / "config.json").read_text()))
    other = dataclasses.replace(config, mdn=dataclasses.replace(config.mdn, batches_per_epoch=3))
    with pytest.raises(ConfigError, match=r"changed: mdn\.batches_per_epoch\)"):
        prepare_run_dir(dataclasses.replace(other, replications=5, replication_range=""))
    assert json.loads((first / "config.json").read_text())["replications"] == 4


def test_merge_refuses_what_is_not_one_experiment(runs, tmp_path):
    first, second = runs["slice0"], runs["slice1"]
    gap = _merge(tmp_path / "a", second)  # the command: one line, status 2
    assert gap.returncode == 2 and gap.stderr.count("\n") == 1
    assert "replications 0, 1 of 4 are in none of the runs" in gap.stderr
    refused = {
        "is in both": [first, first, second],
        "config differs in seed": [first, _changed(second, tmp_path / "c", "config.json", seed=5)],
        "other code": [first, _changed(second, tmp_path / "d", "provenance.json", code=True)],
        "another dataset of riverraid": [
            first,
            _changed(second, tmp_path / "e", "provenance.json", dataset="riverraid"),
        ],
    }
    for message, sources in refused.items():
        with pytest.raises(ConfigError, match=message):
            merge_runs(tmp_path / "out", sources)
    with pytest.raises(ConfigError, match="is not empty"):  # an existing directory: left as is
        merge_runs(tmp_path / "c", [first, second])
    assert json.loads((tmp_path / "c" / "config.json").read_text())["seed"] == 5
    assert not (tmp_path / "out").exists() and not (tmp_path / "a").exists()


def _changed(source: Path, out: Path, name: str, **change) -> Path:
    """A copy of the run `source` (no checkpoints) with one recorded fact changed."""
    shutil.copytree(source, out, ignore=shutil.ignore_patterns("checkpoints", "tensorboard"))
    recorded = json.loads((out / name).read_text())
    if "seed" in change:
        recorded["seed"] = change["seed"]
    if change.get("code"):
        recorded["code"]["source_sha256"] = "0" * 64
    if "dataset" in change:
        recorded["datasets"][change["dataset"]] = "0" * 64
    (out / name).write_text(json.dumps(recorded))
    return out


def test_the_growth_command_gives_back_the_run_with_more_replications():
    """The command an open verdict prints parses (the run's own CLI) to the run's config with
    only the replications changed: fields off the preset, booleans and tuples included (how
    the run shows progress is left out)."""
    import shlex

    from wmjax.config.cli import parse_experiment
    from wmjax.pipeline.experiments import load_experiment
    from wmjax.pipeline.rundir import growth_command

    experiment = load_experiment("methods")
    base = experiment.config("smoke")
    config = dataclasses.replace(
        base,
        seed=7,
        tasks=("riverraid", "tutankham"),
        progress=False,
        precision=dataclasses.replace(base.precision, compute_dtype="float32"),  # from auto
        mdn=dataclasses.replace(base.mdn, batches_per_epoch=3),
        a2c=dataclasses.replace(base.a2c, enabled=True),
    )
    command = growth_command(config, 11)
    words = shlex.split(command)
    assert words[:3] == ["python", "-m", "wmjax.run"] and "--precision.compute-dtype" not in words
    parsed = parse_experiment(words[3:], default=experiment.config(_preset_of(words)))
    # how a run shows progress is not part of it: the command leaves it to the user
    wanted = dataclasses.replace(
        config, replications=11, precision=base.precision, progress=base.progress
    )
    assert parsed == wanted


def _preset_of(words: list[str]) -> str:
    return words[words.index("--preset") + 1]
