"""The metric writers (`wmjax.infra.tracking`) and metrics.csv: the event files of the smoke run read
back with TensorBoard's own readers (tags, steps, values against metrics.json), no duplicate
point after a reopen, a torn last record or a SIGKILL of a real run, the W&B mirror with a
stand-in module, and metrics.csv against metrics.json and log.jsonl."""

from __future__ import annotations

import collections
import csv
import json
import math
import re
import shutil
import signal
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import run_cli
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.backend.event_processing.event_file_loader import LegacyEventFileLoader

from wmjax.config import ConfigError
from wmjax.continual.results import METRICS_CSV_COLUMNS, read_log
from wmjax.continual.schedule import CONDITIONS
from wmjax.infra.tracking import (
    EVENTS_DIR,
    WANDB_ID_FILE,
    Tracker,
    last_steps,
    open_tracker,
    read_event_file,
)


def points(directory: Path) -> dict[str, list[tuple[int, float]]]:
    """Every (step, simple_value) of every tag in the event files of `directory`, in file order,
    read with TensorBoard's loader (duplicates kept)."""
    found = collections.defaultdict(list)
    for path in sorted(directory.glob("events.out.tfevents.*")):
        for event in LegacyEventFileLoader(str(path)).Load():
            for value in event.summary.value:
                found[value.tag].append((event.step, value.simple_value))
    return dict(found)


def steps_of(found: dict, tag: str) -> list[int]:
    return [step for step, _ in found[tag]]


def f32(x: float) -> float:
    return float(np.float32(x))


# ---- the writer alone ------------------------------------------------------------------------


def test_a_reopened_tracker_skips_the_steps_already_written(tmp_path):
    """A resume: the second writer writes steps 0..9 again (other values, to tell them apart);
    steps 0..4 stay the first writer's, none is written twice."""
    first = Tracker(tmp_path)
    for step in range(5):
        first.scalars({"M/a": step, "M/b": -step}, step, axis="M/epoch")
    first.flush()  # then the process dies: no close
    second = Tracker(tmp_path)
    assert second.last_steps == {"M/a": 4, "M/b": 4}
    for step in range(10):
        second.scalars({"M/a": 100 + step, "M/b": 100 - step}, step, axis="M/epoch")
    second.close()
    found = points(tmp_path)
    assert steps_of(found, "M/a") == steps_of(found, "M/b") == list(range(10))
    assert [v for _, v in found["M/a"]] == [0, 1, 2, 3, 4, 105, 106, 107, 108, 109]
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 2  # never one file reopened
    assert Tracker(tmp_path).last_steps == {"M/a": 9, "M/b": 9}  # a reopen alone writes nothing
    assert len(list(tmp_path.glob("events.out.tfevents.*"))) == 2


def test_non_finite_and_missing_values_are_left_out(tmp_path):
    with Tracker(tmp_path) as tracker:
        tracker.scalars({"C/x": math.nan, "C/y": None, "C/z": 1.5}, 0, axis="C/frame")
    assert points(tmp_path) == {"C/z": [(0, 1.5)]}


def test_a_torn_last_record_is_cut_and_its_step_written_again(tmp_path):
    """A kill can stop a write at any byte of the last record: cut there, the file is repaired
    on opening (TensorBoard reads it whole), the torn step counts as unwritten and is written
    once by the next writer."""
    source = tmp_path / "source"
    with Tracker(source) as tracker:
        for step in range(4):
            tracker.scalars({"V/test_loss": float(step)}, step, axis="V/epoch")
    (path,) = source.glob("events.out.tfevents.*")
    whole = path.read_bytes()
    _, last_record_start = read_event_file_bytes(whole[:-1], tmp_path / "probe")
    for cut in range(1, len(whole) - last_record_start + 1):  # every byte of the last record
        run = tmp_path / f"cut{cut}"
        run.mkdir()
        (run / path.name).write_bytes(whole[:-cut])
        assert last_steps(run) == {"V/test_loss": 2}, cut
        assert (run / path.name).stat().st_size == last_record_start
        assert steps_of(points(run), "V/test_loss") == [0, 1, 2]
        with Tracker(run) as tracker:
            for step in range(6):
                tracker.scalars({"V/test_loss": float(step)}, step, axis="V/epoch")
        assert steps_of(points(run), "V/test_loss") == list(range(6)), cut


def read_event_file_bytes(data: bytes, path: Path) -> tuple[list, int]:
    path.write_bytes(data)
    return read_event_file(path)


# ---- W&B behind --track ----------------------------------------------------------------------


class _FakeRun:
    def __init__(self) -> None:
        self.logged: list[dict] = []
        self.step_metrics: dict[str, str | None] = {}
        self.exit_code: int | None = None

    def define_metric(self, name: str, step_metric: str | None = None, hidden: bool = False):
        self.step_metrics[name] = step_metric

    def log(self, data: dict) -> None:
        self.logged.append(data)

    def finish(self, exit_code: int = 0) -> None:
        self.exit_code = exit_code


def _fake_wandb() -> types.ModuleType:
    module = types.ModuleType("wandb")
    module.inits, module.runs = [], []

    def init(**kwargs):
        module.inits.append(kwargs)
        module.runs.append(_FakeRun())
        return module.runs[-1]

    module.init = init
    return module


def test_track_resumes_the_same_wandb_run_and_logs_each_point_once(tmp_path, monkeypatch):
    wandb = _fake_wandb()
    monkeypatch.setitem(sys.modules, "wandb", wandb)
    with open_tracker(tmp_path, track=True, run_config={"seed": 3}) as tracker:
        tracker.scalars({"M/test_loss/a/with_rehearsal/rep0": 1.0}, 0, axis="M/epoch")
    first_id = (tmp_path / WANDB_ID_FILE).read_text().strip()
    assert re.fullmatch(r"[0-9a-z]{8,}", first_id)  # W&B's id format
    with open_tracker(tmp_path, track=True, run_config={"seed": 3}) as tracker:
        for step in range(2):
            tracker.scalars({"M/test_loss/a/with_rehearsal/rep0": 2.0}, step, axis="M/epoch")
    assert [i["id"] for i in wandb.inits] == [first_id, first_id]
    assert all(i["resume"] == "allow" and i["config"] == {"seed": 3} for i in wandb.inits)
    first, second = wandb.runs
    assert first.logged == [{"M/test_loss/a/with_rehearsal/rep0": 1.0, "M/epoch": 0}]
    assert second.logged == [{"M/test_loss/a/with_rehearsal/rep0": 2.0, "M/epoch": 1}]
    assert second.step_metrics == {"M/epoch": None, "M/test_loss/a/with_rehearsal/rep0": "M/epoch"}
    assert first.exit_code == second.exit_code == 0


def test_track_without_wandb_is_a_one_line_config_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "wandb", None)  # `import wandb` raises ImportError
    with pytest.raises(ConfigError) as error:
        open_tracker(tmp_path, track=True)
    message = str(error.value)
    assert "\n" not in message and "--track" in message and "[track]" in message
    assert not (tmp_path / EVENTS_DIR).exists()
    open_tracker(tmp_path).close()  # without --track wandb is never imported


# ---- the smoke run ---------------------------------------------------------------------------


def _smoke(smoke_run: Path) -> tuple[Path, dict, dict]:
    out = smoke_run / "run"
    return (
        out,
        json.loads((out / "config.json").read_text()),
        json.loads((out / "metrics.json").read_text()),
    )


def test_the_smoke_run_writes_every_tag_once_per_step(smoke_run):
    out, config, metrics = _smoke(smoke_run)
    tasks = config["tasks"]
    replications = metrics["replications"]
    total = sum(e["epochs"] for e in replications[0]["schedule"])
    found = points(out / EVENTS_DIR)
    duplicated = {t: s for t, s in found.items() if len(set(steps_of(found, t))) < len(s)}
    assert not duplicated

    v_steps = steps_of(found, "V/test_loss")
    assert v_steps == list(range(1, len(v_steps) + 1)) and v_steps
    for name in ("train_loss", "test_reconstruction", "test_kl", "images_per_s"):
        assert steps_of(found, f"V/{name}") == v_steps

    for r, replication in enumerate(replications):
        for condition in CONDITIONS:
            member = f"{condition}/rep{r}"
            for j, task in enumerate(tasks):
                curve = found[f"M/test_loss/{task}/{member}"]
                assert steps_of(found, f"M/test_loss/{task}/{member}") == list(range(total))
                expected = [f32(row[j]) for row in replication["test_loss"][condition]]
                assert [v for _, v in curve] == expected
            trained = replication["trained"][condition]
            assert steps_of(found, f"M/train_loss/{member}") == [
                e for e in range(total) if trained[e]
            ]
            fpe = config["a2c"]["frames_per_exposure"]
            for task in tasks:
                exposures = [
                    (e, x)
                    for e, x in enumerate(replication["reward"][condition])
                    if x["task"] == task
                ]
                windows = [
                    (e * fpe + end, f32(raw))
                    for e, x in exposures
                    for end, raw in zip(x["end_frame"], x["median_raw_score"], strict=True)
                    if raw is not None and math.isfinite(raw)
                ]
                assert found.get(f"C/median_raw_score/{task}/{member}", []) == windows
                episodes = [f32(s) for _, x in exposures for s in x["episodes"]["raw_score"]]
                tag = f"C/episode_raw_score/{task}/{member}"
                assert [v for _, v in found.get(tag, [])] == episodes
            episode_steps = sorted(
                s
                for task in tasks
                for s in steps_of(found, f"C/episode_raw_score/{task}/{member}")
                if f"C/episode_raw_score/{task}/{member}" in found
            )
            n_episodes = sum(len(x["episodes"]["frame"]) for x in replication["reward"][condition])
            assert episode_steps == list(range(n_episodes))  # numbered over the member's run

    summary = metrics["summary"]
    for key in ("percent_loss", "percent_reward"):
        for task in tasks:
            for part in ("with_rehearsal", "without_rehearsal", "paired_diff"):
                mean = summary[key][task][part]["mean"]  # null where undefined: not written
                expected = [(0, f32(mean))] if mean is not None else []
                assert found.get(f"summary/{key}/{task}/{part}", []) == expected

    accumulator = EventAccumulator(str(out / EVENTS_DIR), size_guidance={"images": 0, "tensors": 0})
    accumulator.Reload()
    tags = accumulator.Tags()
    assert "summary/percent_loss/text_summary" in tags["tensors"]
    gifs = sorted((out / "figures" / "gifs").glob("m.*.gif"))
    assert gifs
    for path in gifs:
        _, iteration, task = path.name.removesuffix(".gif").split(".", 2)
        images = accumulator.Images(f"rehearsal/simulated_rollouts/{task}")
        (image,) = [i for i in images if i.step == int(iteration)]
        assert image.encoded_image_string == path.read_bytes()  # the GIF itself, animated
    assert "figures/loss_curves_rep0" in tags["images"]
    assert len(accumulator.Scalars("M/test_loss/riverraid/with_rehearsal/rep0")) == total


def test_metrics_csv_equals_metrics_json_and_the_log(smoke_run):
    out, config, metrics = _smoke(smoke_run)
    tasks = config["tasks"]
    with open(out / "metrics.csv", newline="") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames) == METRICS_CSV_COLUMNS
        rows = list(reader)
    replications = metrics["replications"]
    total = sum(e["epochs"] for e in replications[0]["schedule"])
    assert len(rows) == len(replications) * len(CONDITIONS) * total * len(tasks)
    keys = [(int(r["replication"]), r["condition"], int(r["epoch"]), r["task"]) for r in rows]
    assert len(set(keys)) == len(keys)
    by_key = dict(zip(keys, rows, strict=True))
    log_rows = {
        (row["replication"], row["condition"], epoch): row
        for (_, epoch), record in read_log(out).items()
        for row in record["members"]
    }
    for r, replication in enumerate(replications):
        positions = [
            (e, x["task"])
            for e, x in enumerate(replication["schedule"])
            for _ in range(x["epochs"])
        ]
        for condition in CONDITIONS:
            for epoch in range(total):
                logged = log_rows[(r, condition, epoch)]
                for j, task in enumerate(tasks):
                    row = by_key[(r, condition, epoch, task)]
                    loss = replication["test_loss"][condition][epoch][j]
                    assert float(row["test_loss"]) == loss == logged["test_loss"][j]
                    assert float(row["test_gmm"]) == logged["test_terms"]["gmm"][j]
                    assert (int(row["exposure"]), row["trained_task"]) == positions[epoch]
                    assert (row["trained_task"], int(row["exposure"])) == (
                        logged["task"],
                        logged["exposure"],
                    )
                    assert row["trained"] == str(replication["trained"][condition][epoch])


# ---- SIGKILL during the loop, then resume ----------------------------------------------------


def test_sigkill_in_the_loop_then_resume_writes_each_point_once(smoke_run, tmp_path):
    """A real run (the smoke run's V and latents; one replication, three exposures of one
    epoch; no figures) killed with SIGKILL as soon as its first epoch's points are flushed, so
    most often while that epoch's checkpoint is written (the resumed run then recomputes the
    epoch and must skip its points; log.jsonl shows it twice), then resumed: every M and C tag
    has each step once, M's points are the log's."""
    out = tmp_path / "run"
    shutil.copytree(smoke_run / "run", out)
    for name in ("checkpoints", "exposure_params", "exposure_controller", "figures", EVENTS_DIR):
        shutil.rmtree(out / name, ignore_errors=True)
    for name in ("log.jsonl", "rewards.jsonl", "metrics.json", "metrics.csv", "config.json"):
        (out / name).unlink(missing_ok=True)
    (out / ".lock").unlink(missing_ok=True)
    small = ("--figures.no-enabled", "--replications", "1")
    small += ("--schedule.epochs-per-task", "1", "--schedule.exposures-per-task", "1")
    process = run_cli(out, smoke_run / "data", *small, popen=True)
    events = out / EVENTS_DIR

    def flushed() -> bool:  # an epoch's points are on disk: its checkpoint is being written
        return any(p.stat().st_size for p in events.glob("events.out.tfevents.*"))

    deadline = time.time() + 300
    while process.poll() is None and time.time() < deadline and not flushed():
        time.sleep(0.01)
    assert process.poll() is None, "the run ended before the kill"
    process.send_signal(signal.SIGKILL)
    process.wait()
    result = run_cli(out, smoke_run / "data", *small)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "[figures] none drawn" in result.stdout and not (out / "figures").exists()
    assert "![" not in (out / "report.md").read_text()

    found = points(out / EVENTS_DIR)
    for tag, values in found.items():
        assert len(set(steps_of(found, tag))) == len(values), tag
    tasks = json.loads((out / "config.json").read_text())["tasks"]
    records = read_log(out)
    total = 1 + max(epoch for _, epoch in records)
    for (_, epoch), record in sorted(records.items()):
        for row in record["members"]:
            member = f"{row['condition']}/rep{row['replication']}"
            for task, loss in zip(tasks, row["test_loss"], strict=True):
                assert (epoch, f32(loss)) in found[f"M/test_loss/{task}/{member}"]
    m_tags = [t for t in found if t.startswith("M/test_loss/")]
    assert len(m_tags) == len(tasks) * len(CONDITIONS)
    assert all(steps_of(found, t) == list(range(total)) for t in m_tags)
    assert any(t.startswith("C/median_raw_score/") for t in found)
