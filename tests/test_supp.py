"""End-to-end: both supplementary experiments on the smoke preset (tiny data), every output."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from wmjax.config import ALL_GAMES, SUPP1_GAMES
from wmjax.pipeline.experiments import load_experiment


def run_cli(experiment: str, out: Path, data: Path) -> subprocess.CompletedProcess:
    argv = [sys.executable, "-m", "wmjax.run", "--preset", "smoke", "--experiment", experiment]
    argv += ["--out", str(out), "--data-dir", str(data)]
    env = dict(os.environ, TQDM_DISABLE="1")
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("supp")
    # one dataset of the 13 games for both, and one V: supp2 trains the V supp1 trained (same
    # games, settings and seed), so it starts from supp1's, as a resumed run would
    first, second = (load_experiment(e).config("smoke") for e in ("supp1", "supp2"))
    assert (first.vae, first.vae_games, first.data, first.seed, first.precision) == (
        second.vae,
        second.vae_games,
        second.data,
        second.seed,
        second.precision,
    )
    for experiment in ("supp1", "supp2"):
        if experiment == "supp2":
            shutil.copytree(root / "supp1" / "vae", root / "supp2" / "vae")
        result = run_cli(experiment, root / experiment, root / "data")
        assert result.returncode == 0, result.stderr[-3000:]
    return root


def _report_figures_exist(out: Path) -> str:
    report = (out / "report.md").read_text()
    linked = [
        line.split("](")[1].rstrip(")") for line in report.splitlines() if line.startswith("![")
    ]
    assert linked and all((out / path).stat().st_size > 1000 for path in linked)
    return report


def test_supp1_outputs(runs):
    out = runs / "supp1"
    config = load_experiment("supp1").config("smoke")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["tasks"] == list(SUPP1_GAMES)
    (rep,) = metrics["replications"]
    assert [e["task"] for e in rep["schedule"]] == list(SUPP1_GAMES)  # in sequence, once each
    assert all(e["epochs"] == config.schedule.epochs_per_task for e in rep["schedule"])
    entry = metrics["supp1"]
    proportions = np.array(entry["label_proportions"])
    assert proportions.shape == (len(SUPP1_GAMES) - 1, len(SUPP1_GAMES))
    np.testing.assert_allclose(proportions.sum(axis=1), 1.0, atol=1e-9)
    # one point per (iteration k >= 1, earlier task): 1 + 2 + ... + 5
    assert entry["spearman"]["n"] == sum(range(1, len(SUPP1_GAMES))) == 15
    assert len(entry["loss_increase"]["share"]) == 15
    after = np.array(entry["loss_after_each_iteration"]["with_rehearsal"])
    ends = np.cumsum([e["epochs"] for e in rep["schedule"]]) - 1
    np.testing.assert_allclose(after, np.array(rep["test_loss"]["with_rehearsal"])[ends])
    figures = out / "figures"
    for name in (
        "supp1_label_heatmap.png",
        "supp1_umap.png",
        "supp1_loss_increase.png",
        "supp1_loss_after_each_task.png",
        "task_panels_rep0.png",
        "decompositions.png",
    ):
        assert (figures / name).stat().st_size > 1000, name
    report = _report_figures_exist(out)
    assert "Spearman r" in report and "Supplement 1" in report


def test_supp2_outputs(runs):
    out = runs / "supp2"
    config = load_experiment("supp2").config("smoke")
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["tasks"] == list(ALL_GAMES)
    assert len(metrics["replications"]) == config.replications
    for rep in metrics["replications"]:
        tasks = [e["task"] for e in rep["schedule"]]
        assert sorted(tasks) == sorted(list(ALL_GAMES) * 2)  # two exposures per game
        for game in ALL_GAMES:
            epochs = sum(e["epochs"] for e in rep["schedule"] if e["task"] == game)
            assert epochs == config.schedule.epochs_per_task
    summary = metrics["summary"]
    assert set(summary["decompositions"]) == {"transfer", "preservation", "reconsolidation"}
    for game in ALL_GAMES:
        s = summary["percent_loss"][game]
        assert s["with_rehearsal"]["mean"] + s["without_rehearsal"]["mean"] == pytest.approx(1.0)
    assert "supp1" not in metrics and "percent_reward" not in summary  # M only
    assert "controller_seconds" not in json.loads((out / "timings.json").read_text())
    assert not list(out.glob("controller_seconds*.json"))
    for name in ("task_panels_rep0.png", "percent_loss.png", "decompositions.png"):
        assert (out / "figures" / name).stat().st_size > 1000, name
    _report_figures_exist(out)
