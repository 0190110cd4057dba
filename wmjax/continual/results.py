"""The continual loop's results, read back from its run directory: M's per-epoch records
(`log.jsonl`) and C's per-exposure records (`rewards.jsonl`), as per-replication curves, and
those curves as one tidy table (`metrics.csv`: one row per replication, condition, epoch and
task, so `pandas.read_csv` gives the curves directly)."""

from __future__ import annotations

import csv
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from wmjax.config import ExperimentConfig
from wmjax.continual.schedule import Exposure, schedules_for
from wmjax.infra.io import DamagedFile, read_jsonl
from wmjax.infra.rng import replication_seed

EPOCH_LOG = "log.jsonl"
REWARDS_LOG = "rewards.jsonl"
METRICS_CSV = "metrics.csv"
METRICS_CSV_COLUMNS = (
    "replication",
    "condition",
    "epoch",
    "task",
    "test_loss",
    "test_gmm",
    "test_reward",
    "test_done",
    "trained_task",
    "exposure",
    "trained",
)
"""metrics.csv's columns: M's test loss (and its GMM, reward and done terms) on `task` after
`epoch` (from 0) of the run, while it trained on `trained_task` in exposure `exposure` (from 0);
`trained` is False for the epochs early stopping skipped."""


def exposure_params_dir(out: Path, replication: int, condition: str, folder: str) -> Path:
    """Where a member's parameters after each exposure are kept (`folder`: exposure_params for
    M, exposure_controller for C): replication 0's under `<folder>/<condition>/` (what the
    figures read), any other's under `<folder>/rep<r>/<condition>/`."""
    base = Path(out) / folder
    return base / condition if replication == 0 else base / f"rep{replication}" / condition


def _keyed(path: Path, fields: Sequence[str]) -> dict[tuple, dict]:
    """The records of an append-only JSONL file keyed by their `fields`; a line repeated by a
    resumed run (identical by construction) counts once, a torn last line is ignored."""
    return {tuple(record[f] for f in fields): record for record in read_jsonl(path)}


def read_rewards(out_dir: str | os.PathLike) -> dict[tuple[int, str, int], dict]:
    """C's per-exposure entries keyed by (replication, condition, exposure)."""
    return _keyed(Path(out_dir) / REWARDS_LOG, ("replication", "condition", "exposure"))


EPOCH_SECONDS = "epoch_seconds{process}.json"
"""Per method, the wall seconds of each group-epoch an invocation trained (process k)."""
CONTROLLER_SECONDS = "controller_seconds{process}.json"
"""Per method, the wall seconds of C's phase in each of those group-epochs (C on only)."""


def _seconds(out_dir: str | os.PathLike, name: str) -> dict[str, list[float]]:
    """Per method, the times of every process's file `name` of the last invocation. A timing
    is not a result: a damaged file only loses its times."""
    times: dict[str, list[float]] = {}
    for path in sorted(Path(out_dir).glob(name.format(process="*"))):
        try:
            for method, values in json.loads(path.read_text()).items():
                times.setdefault(method, []).extend(float(v) for v in values)
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return {m: v for m, v in times.items() if v}


def seconds_per_epoch(out_dir: str | os.PathLike) -> dict[str, float]:
    """Per method, the median wall seconds of its group-epochs in the last invocation (every
    process's `epoch_seconds<k>.json`; the median leaves out the epochs that compiled)."""
    return {m: float(np.median(v)) for m, v in _seconds(out_dir, EPOCH_SECONDS).items()}


def controller_seconds(out_dir: str | os.PathLike) -> dict[str, float]:
    """Per method, the wall seconds of C's phases in the last invocation (C's training at the
    exposures' ends, `wmjax.continual.phases.train_controllers`), summed over its group-epochs
    and processes (`controller_seconds<k>.json`)."""
    return {m: float(np.sum(v)) for m, v in _seconds(out_dir, CONTROLLER_SECONDS).items()}


def read_log(out_dir: str | os.PathLike) -> dict[tuple[int, int], dict]:
    """M's per-epoch metrics keyed by (group, epoch)."""
    return _keyed(Path(out_dir) / EPOCH_LOG, ("group", "epoch"))


def collect_results(
    out_dir: str | os.PathLike,
    config: ExperimentConfig,
    schedules: Sequence[Sequence[Exposure]] | None = None,
) -> list[dict]:
    """Per replication of `config.replication_ids`, in order: {seed, schedule, test_loss:
    {condition: [[loss of task j after epoch i]]} (a condition per method of the run),
    test_terms, trained, and C's reward entries when the controller is enabled}."""
    schedules = schedules_for(config) if schedules is None else schedules
    records = read_log(out_dir)
    rewards = read_rewards(out_dir) if config.a2c.enabled else {}
    total = sum(e.epochs for e in schedules[0])
    replications = []
    for r in config.replication_ids:
        schedule = schedules[r]
        curves: dict[str, list] = {c: [None] * total for c in config.methods}
        terms: dict[str, list] = {c: [None] * total for c in config.methods}
        trained: dict[str, list] = {c: [True] * total for c in config.methods}
        for (_, epoch), record in records.items():
            for row in record["members"]:
                if row["replication"] == r and epoch < total:
                    curves[row["condition"]][epoch] = row["test_loss"]
                    terms[row["condition"]][epoch] = row["test_terms"]
                    trained[row["condition"]][epoch] = row.get("trained", True)
        missing = [c for c in config.methods if any(v is None for v in curves[c])]
        if missing:
            raise DamagedFile(
                f"{Path(out_dir) / EPOCH_LOG} lacks epochs of replication {r} ({', '.join(missing)}) "
                "that the run has passed: restore the file, or delete the run directory and run again"
            )
        result = {
            "seed": replication_seed(config.seed, r),
            "schedule": [{"task": e.task, "epochs": e.epochs} for e in schedule],
            "test_loss": curves,
            "test_terms": terms,
            "trained": trained,  # False for the epochs early stopping skipped
        }
        if config.a2c.enabled:
            result["reward"] = {}
            for c in config.methods:
                entries = [rewards.get((r, c, e)) for e in range(len(schedule))]
                if any(x is None for x in entries):
                    raise DamagedFile(
                        f"{Path(out_dir) / REWARDS_LOG} lacks C's reward of some exposures of "
                        f"replication {r} ({c}) that the run has passed: restore the file, or "
                        "delete the run directory and run again"
                    )
                result["reward"][c] = [
                    {k: v for k, v in x.items() if k not in ("replication", "condition")}
                    for x in entries
                ]
        replications.append(result)
    return replications


def metrics_rows(
    tasks: Sequence[str], replications: Sequence[dict], *, first: int = 0
) -> list[dict]:
    """metrics.csv's rows (`METRICS_CSV_COLUMNS`) from the per-replication results
    (`collect_results`, metrics.json's `replications`, the first of which is replication
    `first`), ordered by replication, condition (as in the run's methods), epoch and task (as
    in the config)."""
    rows = []
    for r, replication in enumerate(replications, start=first):
        positions = [
            (exposure, entry["task"])
            for exposure, entry in enumerate(replication["schedule"])
            for _ in range(entry["epochs"])
        ]
        for condition in replication["test_loss"]:
            curve = replication["test_loss"][condition]
            terms, trained = replication["test_terms"][condition], replication["trained"][condition]
            for epoch, ((exposure, trained_task), losses) in enumerate(
                zip(positions, curve, strict=True)
            ):
                for j, task in enumerate(tasks):
                    rows.append(
                        {
                            "replication": r,
                            "condition": condition,
                            "epoch": epoch,
                            "task": task,
                            "test_loss": losses[j],
                            "test_gmm": terms[epoch]["gmm"][j],
                            "test_reward": terms[epoch]["reward"][j],
                            "test_done": terms[epoch]["done"][j],
                            "trained_task": trained_task,
                            "exposure": exposure,
                            "trained": trained[epoch],
                        }
                    )
    return rows


def metrics_csv_text(rows: Sequence[dict]) -> str:
    """`rows` as CSV with a header of METRICS_CSV_COLUMNS (floats written exactly, by repr)."""
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, METRICS_CSV_COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()
