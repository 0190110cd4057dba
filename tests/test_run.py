"""End-to-end: the whole CLI on the smoke preset (tiny data), its outputs, resume and refusal."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import pytest
from cli_helpers import run_cli

from wmjax.config import ConfigError, FiguresConfig
from wmjax.config.presets import preset
from wmjax.data import DatasetError
from wmjax.pipeline.stages import collect_stage, prepare_run_dir

SMOKE = preset("smoke")


def test_outputs(smoke_run):
    out = smoke_run / "run"
    metrics = json.loads((out / "metrics.json").read_text())
    tasks = list(SMOKE.tasks)
    assert metrics["tasks"] == tasks
    assert metrics["conditions"] == ["with_rehearsal", "without_rehearsal"]
    assert len(metrics["replications"]) == SMOKE.replications
    epochs = SMOKE.schedule.epochs_per_task * len(tasks)
    for rep in metrics["replications"]:
        assert sum(e["epochs"] for e in rep["schedule"]) == epochs
        for condition in metrics["conditions"]:
            curve = rep["test_loss"][condition]
            assert len(curve) == epochs and all(len(row) == len(tasks) for row in curve)
    for task in tasks:
        s = metrics["summary"]["percent_loss"][task]
        assert s["with_rehearsal"]["mean"] + s["without_rehearsal"]["mean"] == pytest.approx(1.0)
        assert set(s["paired_diff"]) == {"mean", "ci95", "n"}
    assert set(metrics["summary"]["decompositions"]) == {
        "transfer",
        "preservation",
        "reconsolidation",
    }
    # C: one reward entry per exposure and condition, windows of a2c.reward_window frames
    a2c = SMOKE.a2c
    n_windows = -(-a2c.frames_per_exposure // a2c.reward_window)
    for rep in metrics["replications"]:
        for condition in metrics["conditions"]:
            entries = rep["reward"][condition]
            assert [e["task"] for e in entries] == [e["task"] for e in rep["schedule"]]
            for entry in entries:
                assert len(entry["median_raw_score"]) == n_windows
                assert sum(entry["n_episodes"]) == len(entry["episodes"]["frame"])
    for name in ("percent_reward", "percent_reward_clipped"):
        for task in tasks:
            s = metrics["summary"][name][task]
            shares = (s["with_rehearsal"]["mean"], s["without_rehearsal"]["mean"])
            # a share is undefined (null) only where neither condition scored at all
            assert shares == (None, None) or sum(shares) == pytest.approx(1.0)
    assert any(
        (metrics["summary"]["percent_reward"][t]["with_rehearsal"]["mean"] or 0) > 0 for t in tasks
    ), "the smoke run scored nowhere: percent_reward is untested"
    figures = out / "figures"
    for name in [
        "percent_reward.png",
        "reward_curves_rep0.png",
        "percent_loss.png",
        "decompositions.png",
        "loss_curves_rep0.png",
        *[f"reconstruction_{t}.png" for t in tasks],
    ]:
        assert (figures / name).stat().st_size > 1000, name
    gifs = sorted(p.name for p in (figures / "gifs").glob("m.*.*.gif"))
    # one GIF per exposure that rehearses (all but the first)
    assert len(gifs) == len(metrics["replications"][0]["schedule"]) - 1
    report = (out / "report.md").read_text()
    for line in report.splitlines():
        if line.startswith("!["):
            assert (out / line.split("](")[1].rstrip(")")).exists()
    assert (
        "percent_loss.png" in report
        and json.loads((out / "config.json").read_text())["preset"] == "smoke"
    )


def test_refuses_to_resume_under_a_changed_config(smoke_run):
    result = run_cli(smoke_run / "run", smoke_run / "data", "--seed", "5")
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "another config" in lines[0] and "seed" in lines[0]


def test_each_seed_has_its_own_run_and_every_seed_shares_the_dataset(smoke_run, tmp_path):
    """After a seed-0 run (run and dataset where the smoke preset puts them), `python -m
    wmjax.run --preset smoke --seed 1` with no other flag runs in runs/smoke/seed1 on the seed-0
    dataset, collecting nothing."""
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "smoke").symlink_to(smoke_run / "data")
    (tmp_path / "runs" / "smoke").mkdir(parents=True)
    (tmp_path / "runs" / "smoke" / "seed0").symlink_to(smoke_run / "run")
    dataset_before = sorted(p for p in (smoke_run / "data").rglob("*"))
    result = subprocess.run(
        [sys.executable, "-m", "wmjax.run", "--preset", "smoke", "--seed", "1"],
        cwd=tmp_path,
        env=dict(os.environ, TQDM_DISABLE="1"),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    for game in SMOKE.tasks:
        assert f"[collect] {game}: complete in data/smoke, skipped" in result.stdout
    assert sorted(p for p in (smoke_run / "data").rglob("*")) == dataset_before
    out = tmp_path / "runs" / "smoke" / "seed1"
    recorded = json.loads((out / "config.json").read_text())
    assert (recorded["seed"], recorded["data"]["seed"]) == (1, 0)
    seed0 = json.loads((smoke_run / "run" / "metrics.json").read_text())
    seed1 = json.loads((out / "metrics.json").read_text())
    assert seed1["replications"] != seed0["replications"]


def test_a_dataset_of_other_settings_names_the_run_flags(tiny_dataset, tmp_path):
    shutil.copytree(tiny_dataset / "riverraid", tmp_path / "riverraid")
    config = dataclasses.replace(
        SMOKE,
        data_dir=str(tmp_path),
        tasks=("riverraid",),
        vae_games=("riverraid",),
        data=dataclasses.replace(SMOKE.data, rollouts_per_game=5, seed=1),
    )
    with pytest.raises(DatasetError) as info:
        collect_stage(config, log=lambda _: None)
    message = str(info.value)
    assert "seed 0 (asked 1)" in message and "--data-dir" in message
    assert "(--data.seed 0)" in message and "--out" not in message


def test_a_run_recorded_before_data_seed_existed_resumes(tmp_path):
    """Such a run collected its data with the master seed: data.seed = seed resumes it."""
    config = dataclasses.replace(
        SMOKE, out=str(tmp_path / "run"), seed=2, data=dataclasses.replace(SMOKE.data, seed=2)
    )
    path = prepare_run_dir(config) / "config.json"
    legacy = json.loads(path.read_text())
    del legacy["data"]["seed"]
    path.write_text(json.dumps(legacy))
    assert prepare_run_dir(config) == path.parent
    with pytest.raises(ConfigError, match="data.seed"):
        prepare_run_dir(dataclasses.replace(config, data=SMOKE.data))


def test_presentation_fields_may_change_on_resume_and_a_run_predating_them_resumes(tmp_path):
    """figures.format, progress and track change no number: a resume may change them, and a
    run recorded before they existed resumes; any other field is refused, named."""
    config = dataclasses.replace(SMOKE, out=str(tmp_path / "run"))
    path = prepare_run_dir(config) / "config.json"
    legacy = json.loads(path.read_text())
    for newer in ("figures", "progress", "track"):
        del legacy[newer]
    path.write_text(json.dumps(legacy))
    changed = dataclasses.replace(
        config, figures=FiguresConfig(format="pdf"), progress=False, track=True
    )
    assert prepare_run_dir(changed) == path.parent
    with pytest.raises(ConfigError, match=r"changed: mdn\.hidden_size"):
        prepare_run_dir(
            dataclasses.replace(config, mdn=dataclasses.replace(SMOKE.mdn, hidden_size=7))
        )
