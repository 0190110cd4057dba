"""The stages of an experiment, each a function of (config, run directory): collect, V, encode,
the continual loop with its metrics, then the experiment's own analysis and figures, and the
report. Each stage skips what the run directory (or the dataset) already holds, so the same
command resumes a killed run. `run_experiment` runs them in order for an experiment definition
(`experiments/*.py`), which supplies its analysis as a hook.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from wmjax.analysis.field_metrics import field_metrics
from wmjax.analysis.report import Figures, build_metrics, summary_table, write_report
from wmjax.config import ExperimentConfig
from wmjax.config.cli import flag_of
from wmjax.continual import LoopPrograms, build_loop_programs, run_continual
from wmjax.continual.results import (
    METRICS_CSV,
    controller_seconds,
    metrics_csv_text,
    metrics_rows,
    seconds_per_epoch,
)
from wmjax.continual.state import memory_sizes
from wmjax.data import (
    CollectSettings,
    DatasetError,
    FrameIndex,
    OtherSettings,
    collect,
    is_complete,
    load_split,
)
from wmjax.data.latents import (
    Latents,
    from_rollouts,
    latents_path,
    latents_problem,
    load_latents,
    save_latents,
)
from wmjax.infra import distributed
from wmjax.infra.guards import check_stop, exclusive
from wmjax.infra.io import write_json_atomic, write_text_atomic
from wmjax.infra.progress import Log, progress_iter
from wmjax.infra.rng import Domain, VaeStream, named_rng
from wmjax.infra.tracking import Tracker, open_tracker, summary_scalars
from wmjax.pipeline import provenance
from wmjax.pipeline.machine import machine_record, resolve_for_machine
from wmjax.pipeline.rundir import (  # noqa: F401 (LOCATION_FIELDS, prepare_run_dir: re-exported)
    LOCATION_FIELDS,
    prepare_run_dir,
    with_growth_commands,
)
from wmjax.world_model.encode import encode_dataset
from wmjax.world_model.train_vae import VAEPrograms, make_vae_programs, train_vae

# ---- stages ----------------------------------------------------------------------------------


_RENAMED_DATASET_FIELDS = {
    "n_rollouts": "data.rollouts_per_game",
    "frameskip": "env.frameskip",
    "repeat_action_probability": "env.repeat_action_probability",
}

DATASET_FIELDS = {
    f.name: _RENAMED_DATASET_FIELDS.get(f.name, f"data.{f.name}")
    for f in dataclasses.fields(CollectSettings)
    if f.name != "game"
}
"""The run config's field of each dataset setting (`CollectSettings` but the game): the field
of the same name in `data`, unless `_RENAMED_DATASET_FIELDS` names another."""

RUN_DATA_FLAGS = {setting: flag_of(field) for setting, field in DATASET_FIELDS.items()}
"""The run's flag of each dataset setting (named where a dataset directory holds others),
derived from its config field (a field renamed there fails here, at import)."""


def collect_stage(config: ExperimentConfig, log: Log = print, *, progress: bool = True) -> None:
    """Collect every game V and M need with the dataset's own seed (`data.seed`: every master
    seed shares one dataset), skipping games whose dataset is complete."""
    data = config.data
    recorded = dict(  # what a game's manifest records, and collect draws with
        seed=data.seed,
        min_len=data.min_len,
        max_len=data.max_len,
        repeat_prob=data.repeat_prob,
        train_fraction=data.train_fraction,
    )
    env = config.env
    for game in dict.fromkeys(config.vae_games + config.tasks):
        if is_complete(
            config.data_dir,
            game,
            n_rollouts=data.rollouts_per_game,
            frameskip=env.frameskip,
            repeat_action_probability=env.repeat_action_probability,
            **recorded,
        ):
            log(f"[collect] {game}: complete in {config.data_dir}, skipped")
            continue
        try:
            collect(
                game,
                data.rollouts_per_game,
                config.data_dir,
                rollouts_per_shard=data.rollouts_per_shard,
                n_envs=data.n_envs,
                env_config=env,
                progress=progress,
                **recorded,
            )
        except OtherSettings as error:
            raise DatasetError(error.message(flag_of("data_dir"), RUN_DATA_FLAGS)) from None


def vae_stage(
    config: ExperimentConfig,
    out: Path,
    vae: VAEPrograms,
    log: Log = print,
    *,
    progress: bool = True,
    tracker: Tracker | None = None,
) -> Any:
    """Train V on every V game's training frames, fully interleaved (resumes; returns at once
    when already trained), its losses of every epoch to `tracker`. Returns V's best parameters."""
    train_index = FrameIndex([load_split(config.data_dir, g, "train") for g in config.vae_games])
    test_index = FrameIndex([load_split(config.data_dir, g, "test") for g in config.vae_games])
    rng = named_rng(config.seed, Domain.VAE, VaeStream.TEST_FRAMES)
    n_test = min(test_index.n_frames, config.vae.test_samples)
    test_frames = test_index.get(np.sort(rng.choice(test_index.n_frames, n_test, replace=False)))
    log(
        f"[V] {train_index.n_frames:,} training frames of {len(config.vae_games)} games, {n_test:,} test frames"
    )
    result = train_vae(
        config.vae,
        train_index,
        out,
        test_frames=test_frames,
        seed=config.seed,
        progress=progress,
        programs=vae,
        tracker=tracker,
    )
    log(
        f"[V] best test loss {result.best_test_loss:.2f} at epoch {result.best_epoch} of {result.epochs}"
    )
    return result.params


def encode_stage(
    config: ExperimentConfig,
    out: Path,
    vae: VAEPrograms,
    vae_params: Any,
    games,
    log: Log = print,
    *,
    progress: bool = True,
) -> None:
    """Encode every rollout of `games` (train and test) to μ, log σ² (float16) under
    `out/latents/`, once."""
    directory = out / "latents"
    for game in games:
        for split in ("train", "test"):
            problem = latents_problem(directory, game, split)
            if problem is None:
                continue
            if latents_path(directory, game, split).exists():
                log(
                    f"[encode] {latents_path(directory, game, split)} {problem}: re-encoding it "
                    "from V and the dataset"
                )
            rollouts = load_split(config.data_dir, game, split)
            shown = progress_iter(
                rollouts, f"encode {game} {split}", enabled=progress, unit="rollout"
            )
            encoded = list(
                encode_dataset(
                    vae_params,
                    (r.frames for r in shown),
                    model=vae.model,
                    batch_size=config.vae.encode_batch,
                    encoder=vae.encoder,
                )
            )
            save_latents(directory, game, split, from_rollouts(rollouts, encoded))
        log(f"[encode] {game}: latents in {directory}")


def load_task_latents(out: Path, tasks, split: str) -> dict[str, Latents]:
    """The encoded `split` of every task, from `out/latents/`."""
    return {task: load_latents(out / "latents", task, split) for task in tasks}


def continual_stage(
    config: ExperimentConfig,
    out: Path,
    programs: LoopPrograms,
    vae_params: Any,
    log: Log = print,
    *,
    progress: bool = True,
    tracker: Tracker | None = None,
) -> dict:
    """The continual loop over every member (resumable), then `metrics.json` and its tidy table
    `metrics.csv` (`wmjax.continual.results.metrics_rows`); returns the metrics. A `tracker`
    gets M's and C's curves as they train and the percent-loss summary at the end. In a run
    of several processes only process 0 writes the metrics (the others return {})."""
    train_latents = load_task_latents(out, config.tasks, "train")
    replications = run_continual(
        programs,
        train_latents,
        load_task_latents(out, config.tasks, "test"),
        out,
        vae_params=vae_params,
        progress=progress,
        log=log,
        tracker=tracker,
    )
    if replications is None:  # another process of the run: process 0 writes the metrics
        return {}
    extra = {
        "methods": list(config.methods),
        "memory": memory_sizes(programs, train_latents),
        "field_metrics": field_metrics(replications, config.tasks, config.methods),
    }
    if config.replication_range:  # a slice of the run (`python -m wmjax.merge` joins them)
        ids = config.replication_ids
        extra["replication_range"] = [ids.start, ids.stop]
    metrics = build_metrics(config.tasks, replications, extra=extra)
    write_json_atomic(out / "metrics.json", metrics)
    rows = metrics_rows(config.tasks, metrics["replications"], first=config.replication_ids.start)
    write_text_atomic(out / METRICS_CSV, metrics_csv_text(rows))
    if tracker is not None:
        summary = metrics["summary"]
        tracker.scalars(summary_scalars(summary, config.tasks), 0, axis="summary/step")
        tracker.text(
            "summary/percent_loss", summary_table(summary["percent_loss"], config.tasks), 0
        )
        tracker.flush()
    return metrics


def track_figures(tracker: Tracker, out: Path, figures: Figures) -> None:
    """The run's PNG figures as images (`figures/<name>`) and the GIFs of simulated rollouts
    (`figures/gifs/m.X.<task>.gif`) as animated images `rehearsal/simulated_rollouts/<task>` at
    step X (the iteration)."""
    for _, relative in figures:
        path = out / relative
        if path.suffix == ".png" and path.exists():
            tracker.image(f"figures/{path.stem}", path, 0, axis="figures/step")
    gifs = []
    for path in (out / "figures" / "gifs").glob("m.*.gif"):
        _, iteration, task = path.name.removesuffix(".gif").split(".", 2)
        gifs.append((int(iteration), task, path))
    for iteration, task, path in sorted(gifs):
        tracker.image(
            f"rehearsal/simulated_rollouts/{task}", path, iteration, axis="rehearsal/iteration"
        )
    tracker.flush()


# ---- an experiment, end to end -------------------------------------------------------------


@dataclass
class FinishedRun:
    """What an experiment's analysis hook reads: the run directory and what the stages built."""

    config: ExperimentConfig
    out: Path
    metrics: dict  # the hook may add entries (they are written to metrics.json after it)
    vae: VAEPrograms
    vae_params: Any
    programs: LoopPrograms
    log: Log
    timings: dict[str, float]
    tracker: Tracker | None = None  # the run's TensorBoard / W&B writer (`wmjax.infra.tracking`)

    def timed(self, name: str, fn: Callable[[], Any]) -> Any:
        """`fn()`, its wall time recorded as stage `name` in timings.json; the end of a stage
        is a safe point to honour a stop request (SIGTERM, Ctrl-C)."""
        start = time.perf_counter()
        value = fn()
        self.timings[name] = time.perf_counter() - start
        check_stop()
        return value

    def figures(self, make: Callable[[], Figures]) -> Figures:
        """`make()`'s figures as stage `figures` (`timed`), or none where `figures.enabled`
        is off."""
        if not self.config.figures.enabled:
            self.log("[figures] none drawn (figures.enabled is off)")
            return []
        return self.timed("figures", make)


def run_experiment(
    config: ExperimentConfig,
    analyze: Callable[[FinishedRun], Figures],
    *,
    log: Log = print,
    progress: bool = True,
) -> dict:
    """Every stage for `config`: collect, V, encode, the continual loop and its metrics, then
    `analyze` (the experiment's figures and analysis: (caption, relative path) figures), and
    the report, holding the run directory's lock throughout (a second process is refused).
    Returns the metrics."""
    config = resolve_for_machine(config, log)
    if not distributed.current().is_main:
        return _run_member_process(config, log=log, progress=progress and config.progress)
    with exclusive(config.run_dir, what="a run"):
        out = prepare_run_dir(config, log)
        with open_tracker(out, track=config.track, run_config=config.to_dict()) as tracker:
            return _run_stages(
                config, analyze, out, tracker, log=log, progress=progress and config.progress
            )


def _run_member_process(config: ExperimentConfig, *, log: Log, progress: bool) -> dict:
    """A process other than 0 of a run of several (`wmjax.infra.distributed`): wait until process 0
    has prepared the run (data, V, latents), train this process's groups of members (their
    TensorBoard events in `tensorboard/process<k>/`), wait for every group, return {}:
    process 0 writes the metrics, figures and report."""
    index = distributed.current().index
    out = Path(config.run_dir).absolute()
    distributed.barrier("prepared")
    with exclusive(out / "processes" / str(index), what=f"process {index} of a run"):
        prepare_run_dir(config)  # process 0 wrote it: this only checks the config
        vae = make_vae_programs(config.vae, config.precision.compute_dtype)
        programs = build_loop_programs(config, vae=vae)
        vae_params = vae_stage(config, out, vae, log, progress=False)  # restored, not trained
        with Tracker(out / "tensorboard" / f"process{index}") as tracker:
            continual_stage(
                config, out, programs, vae_params, log, progress=progress, tracker=tracker
            )
    log(f"[run] process {index}: its members are done; process 0 writes the report")
    return {}


def _run_stages(
    config: ExperimentConfig,
    analyze: Callable[[FinishedRun], Figures],
    out: Path,
    tracker: Tracker,
    *,
    log: Log,
    progress: bool,
) -> dict:
    started = time.perf_counter()
    vae = make_vae_programs(config.vae, config.precision.compute_dtype)
    programs = build_loop_programs(config, vae=vae)
    run = FinishedRun(config, out, {}, vae, None, programs, log, {}, tracker=tracker)
    run.timed("collect", lambda: collect_stage(config, log, progress=progress))
    provenance.record(config, out)  # the code and datasets, for `wmjax.merge`
    run.vae_params = run.timed(
        "vae", lambda: vae_stage(config, out, vae, log, progress=progress, tracker=tracker)
    )
    run.timed(
        "encode",
        lambda: encode_stage(
            config, out, vae, run.vae_params, config.tasks, log, progress=progress
        ),
    )
    distributed.barrier("prepared")  # the other processes of the run may start their members
    run.metrics = run.timed(
        "continual",
        lambda: continual_stage(
            config, out, run.programs, run.vae_params, log, progress=progress, tracker=tracker
        ),
    )
    figures = analyze(run)
    track_figures(tracker, out, figures)
    write_json_atomic(out / "metrics.json", run.metrics)
    run.timings["total"] = time.perf_counter() - started
    notes = _write_timings(run)
    report_metrics = with_growth_commands(run.metrics, config)
    write_report(out, dataclasses.asdict(config), report_metrics, figures, notes)
    log(f"[run] done in {run.timings['total']:.0f} s: {out / 'report.md'}")
    return run.metrics


def _write_timings(run: FinishedRun) -> list[str]:
    """Write the finished run's `timings.json` (stage seconds, group-epoch medians, C's
    phases, the machine); returns the report's notes on C's budget and the stage times."""
    config, out = run.config, run.out
    c_seconds = controller_seconds(out) if config.a2c.enabled else {}
    write_json_atomic(
        out / "timings.json",
        {
            **run.timings,
            "seconds_per_group_epoch": seconds_per_epoch(out),
            **({"controller_seconds": c_seconds} if c_seconds else {}),
            "machine": machine_record(config),
        },
    )
    return [
        (
            f"C trained for {config.a2c.frames_per_exposure:,} frames per exposure "
            f"({config.a2c.n_envs} envs, episodes capped at {config.a2c.max_episode_steps:,} steps)."
            if config.a2c.enabled
            else "M-only run (a2c.enabled is off): no controller, pseudo-samples act randomly."
        ),
        "Stage times of this invocation (s): "
        + ", ".join(f"{k} {v:.0f}" for k, v in run.timings.items())
        + (
            f"; of the continual stage, C's phases {sum(c_seconds.values()):.0f}"
            if c_seconds
            else ""
        )
        + " (a resumed run only counts what it did).",
    ]
