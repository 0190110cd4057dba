"""Metric writers: TensorBoard event files for every run (`<run>/tensorboard/`, written with
tensorboardX, no TensorFlow), and with `track` a Weights & Biases run mirroring them. I/O at the
edges only: `open_tracker` is called by `wmjax.pipeline.stages.run_experiment`, which passes the tracker
down to V's training, the continual loop and C's phase; nothing here computes a number of the
run, it only writes what the run already logs.

Tags, [step]:
- `V/train_loss`, `V/test_loss`, `V/test_reconstruction`, `V/test_kl`, `V/images_per_s`
  [V's epoch, from 1];
- `M/test_loss/<task>/<condition>/rep<r>` [the run's epoch, from 0, as in log.jsonl]: every
  task's test loss of each member; `M/train_loss/<condition>/rep<r>` [epoch] (none for the
  epochs early stopping skipped);
- `C/median_raw_score/<task>/<condition>/rep<r>`, `C/median_clipped_return/...` [C's frame in
  the run: exposure · a2c.frames_per_exposure + the window's end frame; windows where no
  episode ended are not written]; `C/episode_raw_score/...`, `C/episode_clipped_return/...`
  [the member's episode number over the run, from 0];
- `summary/percent_loss/<task>/{with_rehearsal,without_rehearsal,paired_diff}` [0] (means over
  replications; `summary/percent_reward/...` too with C), and the text `summary/percent_loss`;
- `figures/<name>` (the PNG figures) [0]; `rehearsal/simulated_rollouts/<task>` (the GIFs of
  M*/C*'s rollouts, animated) [iteration X of figures/gifs/m.X.<task>.gif].

A resumed run writes no point twice, whenever a kill -9 came: events are written synchronously
and flushed (fsynced) before the checkpoint they belong to; on opening, the tracker reads the
run's event files, cuts off a record a kill tore at the end of one, and takes the last step of
every tag; a later write at a step not above it is skipped. A resumed run recomputes identical
epochs after its checkpoint, so what it skips is exactly what was already written. The W&B
run's id is kept in `<run>/wandb_run_id.txt`, so a resumed run continues the same W&B run.
"""

from __future__ import annotations

import contextlib
import math
import os
import struct
import time
import uuid
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wmjax.config import ConfigError
from wmjax.infra.io import write_text_atomic

if TYPE_CHECKING:  # tensorboardX is imported at the first read or write, not when a run starts
    from tensorboardX.event_file_writer import EventsWriter
    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.proto.summary_pb2 import Summary

EVENTS_DIR = "tensorboard"
"""The run directory's folder of TensorBoard event files (`tensorboard --logdir runs/`)."""
WANDB_ID_FILE = "wandb_run_id.txt"
_EVENT_FILE_GLOB = "events.out.tfevents.*"
_HEADER = 12  # a TFRecord: uint64 length, uint32 masked CRC of it, data, uint32 masked CRC of data


# ---- reading event files back ------------------------------------------------------------------


def read_event_file(path: str | os.PathLike) -> tuple[list[Event], int]:
    """The complete records of a TFRecord event file, parsed, and the bytes they span: a record a
    kill tore at the end (and anything after it) is left out."""
    from tensorboardX.proto.event_pb2 import Event
    from tensorboardX.record_writer import masked_crc32c

    data = Path(path).read_bytes()
    events, offset = [], 0
    while offset + _HEADER <= len(data):
        header = data[offset : offset + 8]
        (length,) = struct.unpack("<Q", header)
        (header_crc,) = struct.unpack("<I", data[offset + 8 : offset + _HEADER])
        end = offset + _HEADER + length + 4
        if header_crc != masked_crc32c(header) or end > len(data):
            break
        payload = data[offset + _HEADER : end - 4]
        if end == len(data):  # the last record, the only one a kill can tear: check its data
            (data_crc,) = struct.unpack("<I", data[end - 4 : end])
            if data_crc != masked_crc32c(payload):
                break
        events.append(Event.FromString(payload))
        offset = end
    return events, offset


def last_steps(directory: str | os.PathLike, *, repair: bool = True) -> dict[str, int]:
    """The last step of every tag in the event files of `directory`; with `repair`, a record a
    kill tore off the end of a file is cut, so TensorBoard and the next writer read clean files."""
    steps: dict[str, int] = {}
    for path in sorted(Path(directory).glob(_EVENT_FILE_GLOB)):
        events, complete = read_event_file(path)
        if repair and complete < path.stat().st_size:
            with open(path, "r+b") as handle:
                handle.truncate(complete)
                handle.flush()
                os.fsync(handle.fileno())
        for event in events:
            for value in event.summary.value:
                steps[value.tag] = max(steps.get(value.tag, event.step), event.step)
    return steps


# ---- the writer --------------------------------------------------------------------------------


class Tracker:
    """Writes a run's metrics to TensorBoard event files in `directory` (and to a W&B run when
    given one), skipping every (tag, step) at or below the tag's last step already on disk.
    Writes are synchronous; `flush` makes them durable (call it before the checkpoint they
    belong to). `axis` names the step's meaning for W&B (each tag is plotted against it)."""

    def __init__(self, directory: str | os.PathLike, *, wandb_run: Any = None) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.last_steps = last_steps(self.directory)
        self._wandb = wandb_run
        self._wandb_defined: set[str] = set()
        self._writer: EventsWriter | None = None  # a new event file at the first write

    def __enter__(self) -> Tracker:
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close(failed=exc_info[0] is not None)

    def scalars(self, values: Mapping[str, float | None], step: int, *, axis: str) -> None:
        """Scalars of one step (None and non-finite values are left out)."""
        kept = {
            tag: float(value)
            for tag, value in values.items()
            if value is not None and math.isfinite(value) and self._is_new(tag, step)
        }
        if not kept:
            return
        from tensorboardX.proto.summary_pb2 import Summary

        self._write(
            Summary(value=[Summary.Value(tag=t, simple_value=v) for t, v in kept.items()]), step
        )
        self._wandb_log(kept, step, axis)

    def text(self, tag: str, markdown: str, step: int) -> None:
        """A markdown text (TensorBoard's Text tab; not sent to W&B)."""
        from tensorboardX.summary import text as text_summary

        summary = text_summary(tag, markdown)
        if self._is_new(summary.value[0].tag, step):
            self._write(summary, step)

    def image(self, tag: str, path: str | os.PathLike, step: int, *, axis: str) -> None:
        """The PNG or GIF file `path` as an image (a GIF plays animated in TensorBoard)."""
        if not self._is_new(tag, step):
            return
        from PIL import Image
        from tensorboardX.proto.summary_pb2 import Summary

        path = Path(path)
        with Image.open(path) as opened:
            (width, height), channels = opened.size, len(opened.getbands())
        image = Summary.Image(
            height=height, width=width, colorspace=channels, encoded_image_string=path.read_bytes()
        )
        self._write(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        if self._wandb is not None:
            import wandb

            is_gif = path.suffix.lower() == ".gif"
            media = wandb.Video(str(path)) if is_gif else wandb.Image(str(path))
            self._wandb_log({tag: media}, step, axis)

    def flush(self) -> None:
        """Make every write so far durable (flushed and fsynced)."""
        if self._writer is not None:
            with self._naming_the_directory():
                self._writer.flush()

    def close(self, *, failed: bool = False) -> None:
        """Flush and close the event file, and finish the W&B run (exit code 1 if `failed`)."""
        if self._writer is not None:
            with self._naming_the_directory():
                self._writer.close()
            self._writer = None
        if self._wandb is not None:
            self._wandb.finish(exit_code=1 if failed else 0)
            self._wandb = None

    def _is_new(self, tag: str, step: int) -> bool:
        if step <= self.last_steps.get(tag, step - 1):
            return False
        self.last_steps[tag] = step
        return True

    def _write(self, summary: Summary, step: int) -> None:
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event

        if self._writer is None:
            # numbered by the files already there: two trackers opened in the same second (the
            # file name's time) never share a file
            n_files = len(list(self.directory.glob(_EVENT_FILE_GLOB)))
            self._writer = EventsWriter(str(self.directory / "events"), f".{n_files}")
        with self._naming_the_directory():
            self._writer.write_event(Event(wall_time=time.time(), step=step, summary=summary))

    @contextlib.contextmanager
    def _naming_the_directory(self) -> Iterator[None]:
        """An OSError of the event writer (a full disk) names the event files' folder."""
        try:
            yield
        except OSError as error:
            if error.filename:
                raise
            raise OSError(error.errno, error.strerror, str(self.directory)) from None

    def _wandb_log(self, values: dict[str, Any], step: int, axis: str) -> None:
        if self._wandb is None:
            return
        if axis not in self._wandb_defined:
            self._wandb.define_metric(axis, hidden=True)
            self._wandb_defined.add(axis)
        for tag in values:
            if tag not in self._wandb_defined:
                self._wandb.define_metric(tag, step_metric=axis)
                self._wandb_defined.add(tag)
        self._wandb.log({**values, axis: step})


def open_tracker(
    out: str | os.PathLike, *, track: bool = False, run_config: dict | None = None
) -> Tracker:
    """The tracker of the run directory `out` (event files in `out/tensorboard/`); with `track`,
    also the run's W&B run, created or resumed by the id in `out/wandb_run_id.txt` (project from
    $WANDB_PROJECT, default `wmjax`). A ConfigError if `track` is set and wandb is missing."""
    out = Path(out)
    wandb_run = _open_wandb_run(out, run_config or {}) if track else None
    return Tracker(out / EVENTS_DIR, wandb_run=wandb_run)


def _open_wandb_run(out: Path, run_config: dict) -> Any:
    try:
        import wandb
    except ImportError as error:
        missing = isinstance(error, ModuleNotFoundError) and error.name == "wandb"
        reason = "which is not installed" if missing else f"which fails to import ({error})"
        raise ConfigError(
            f"track=True needs Weights & Biases, {reason}: "
            "pip install -e '.[track]' (or run without --track)"
        ) from None
    id_path = out / WANDB_ID_FILE
    if id_path.exists():
        run_id = id_path.read_text().strip()
    else:
        run_id = uuid.uuid4().hex[:12]  # W&B's id format: lowercase letters and digits
        write_text_atomic(id_path, run_id + "\n")  # before init: a kill after it resumes this id
    return wandb.init(
        project=os.environ.get("WANDB_PROJECT", "wmjax"),
        id=run_id,
        resume="allow",
        name=f"{out.parent.name}/{out.name}",  # e.g. cpu/seed0
        dir=str(out),
        config=run_config,
    )


# ---- what each stage writes (pure: tag → value) ------------------------------------------------


def _member(condition: str, replication: int) -> str:
    return f"{condition}/rep{replication}"


def vae_epoch_scalars(entry: Mapping[str, float]) -> dict[str, float]:
    """V's tags of one entry of its history (`VAETrainResult.history`)."""
    names = ("train_loss", "test_loss", "test_reconstruction", "test_kl", "images_per_s")
    return {f"V/{name}": entry[name] for name in names if name in entry}


def mdn_epoch_scalars(record: Mapping[str, Any], tasks: Sequence[str]) -> dict[str, float | None]:
    """M's tags of one epoch's `log.jsonl` record (every member of the group)."""
    values: dict[str, float | None] = {}
    for row in record["members"]:
        member = _member(row["condition"], row["replication"])
        for task, loss in zip(tasks, row["test_loss"], strict=True):
            values[f"M/test_loss/{task}/{member}"] = loss
        values[f"M/train_loss/{member}"] = row["train_loss"]  # None when early-stopped
    return values


def controller_window_scalars(
    entry: Mapping[str, Any], frames_per_exposure: int
) -> list[tuple[int, dict[str, float | None]]]:
    """(step, values) of C's median reward windows of one `rewards.jsonl` entry, at C's frame in
    the run (exposure · frames_per_exposure + the window's end frame)."""
    suffix = f"{entry['task']}/{_member(entry['condition'], entry['replication'])}"
    first_frame = entry["exposure"] * frames_per_exposure
    return [
        (
            first_frame + int(end),
            {f"C/median_raw_score/{suffix}": raw, f"C/median_clipped_return/{suffix}": clipped},
        )
        for end, raw, clipped in zip(
            entry["end_frame"],
            entry["median_raw_score"],
            entry["median_clipped_return"],
            strict=True,
        )
    ]


def controller_episode_scalars(
    entry: Mapping[str, Any], first_episode: int
) -> list[tuple[int, dict[str, float]]]:
    """(step, values) of every episode of one `rewards.jsonl` entry, numbered from
    `first_episode` (the member's episodes in its earlier exposures)."""
    suffix = f"{entry['task']}/{_member(entry['condition'], entry['replication'])}"
    episodes = entry["episodes"]
    return [
        (
            first_episode + i,
            {f"C/episode_raw_score/{suffix}": raw, f"C/episode_clipped_return/{suffix}": clipped},
        )
        for i, (raw, clipped) in enumerate(
            zip(episodes["raw_score"], episodes["clipped_return"], strict=True)
        )
    ]


def summary_scalars(summary: Mapping[str, Any], tasks: Sequence[str]) -> dict[str, float | None]:
    """The percent-loss (and with C percent-reward) summary of `metrics.json`: per task the
    means over replications with and without rehearsal and their paired difference."""
    values: dict[str, float | None] = {}
    for key in ("percent_loss", "percent_reward"):
        for task in tasks if key in summary else ():
            shares = summary[key][task]
            for condition in ("with_rehearsal", "without_rehearsal", "paired_diff"):
                values[f"summary/{key}/{task}/{condition}"] = shares[condition]["mean"]
    return values
