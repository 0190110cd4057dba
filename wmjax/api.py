"""wmjax from Python (a notebook): read a run directory back, and run the stages one by one.

    import wmjax
    run = wmjax.load_run("runs/smoke/seed0")   # config and metrics now; parameters on first use
    run.metrics["summary"]["percent_loss"]
    run.vae_params                             # V's parameters
    run.m_params["with_rehearsal"][2]          # M after the third exposure (replication 0)
    wmjax.analysis.plots.loss_curves(run.metrics["replications"][0], run.config.tasks)  # a Figure

    from wmjax import api
    config = api.experiment_config("main", "smoke", out="runs/nb", data_dir="data/nb")
    api.collect(config)
    vae_params = api.train_v(config)
    api.encode(config, vae_params)
    metrics = api.continual(config, vae_params)
    api.figures(wmjax.load_run("runs/nb"), format="pdf")

Every stage is a thin wrapper of `wmjax.pipeline.stages` on the run directory `config.run_dir`, holding
its lock while it runs (V's and the loop's curves go to the run's TensorBoard events, as from
the CLI), and resumes or skips what the directory already holds, exactly as
`python -m wmjax.run` does: a notebook and the CLI can finish each other's runs. Importing this
module is light (no JAX): `load_run` reads two JSON files, and JAX starts when a parameter or a
stage is first asked for.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from wmjax.config import ConfigError, ExperimentConfig, FiguresConfig, upgrade_recorded

if TYPE_CHECKING:  # only for annotations: importing them would start JAX
    from wmjax.analysis.report import Figures
    from wmjax.continual import LoopPrograms
    from wmjax.continual.schedule import Exposure
    from wmjax.infra.progress import Log
    from wmjax.world_model.train_vae import VAEPrograms


# ---- the config of a run directory ----------------------------------------------------------


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ConfigError(
            f"{path} is not valid JSON ({error}); the run directory is damaged"
        ) from None


# ---- a run directory, read back -------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Run:
    """A run directory read back (`load_run`). The config and metrics are read at once; the
    models, their parameters and the compiled programs are built or restored on first use and
    kept (cached properties), so `load_run` is fast and never starts JAX by itself.

    The parameters after each exposure are replication 0's (the only one the loop keeps), per
    condition, one entry per exposure of `schedule`: at an exposure's end, the M*/C* frozen for
    the next (the final M and C after the last)."""

    path: Path
    """The run directory (absolute), where it is now (it may have moved since the run)."""
    config: ExperimentConfig
    """The run's resolved config, rebuilt from its config.json (sections newer than the run
    take their defaults)."""
    metrics: dict | None
    """metrics.json (per replication the schedule and every task's test loss after every epoch,
    the summaries, the scorecard); None while the run has not finished its continual stage."""

    @property
    def schedule(self) -> list[Exposure]:
        """Replication 0's exposures, in order (what `m_params[condition][e]` follows)."""
        from wmjax.continual.schedule import schedules_for

        return schedules_for(self.config)[0]

    @cached_property
    def vae_programs(self) -> VAEPrograms:
        """V's module, optimizer and jitted programs for this config (built on first use)."""
        from wmjax.world_model.train_vae import make_vae_programs

        return make_vae_programs(self.config.vae, self.config.precision.compute_dtype)

    @cached_property
    def programs(self) -> LoopPrograms:
        """M's (and C's) modules and the loop's jitted programs for this config (built on first
        use; `wmjax.continual.build_loop_programs`)."""
        from wmjax.continual import build_loop_programs

        return build_loop_programs(self.config, vae=self.vae_programs)

    @cached_property
    def vae_params(self) -> Any:
        """V's best parameters (lowest test loss; the best so far while V still trains), from
        the newest checkpoint in `vae/` (CheckpointCorruptError when it fails its SHA-256
        check; FileNotFoundError when V has none yet)."""
        import jax

        from wmjax.infra.checkpoint import restore_checkpoint, restore_template
        from wmjax.world_model.train_vae import CHECKPOINT_SUBDIR, init_vae_train_state

        vae = self.vae_programs
        state = restore_template(
            lambda: init_vae_train_state(vae.model, vae.optimizer, jax.random.PRNGKey(0))
        )
        # the layout `train_vae` saves: the train state and the best parameters
        template = {"state": state, "best_params": state.params}
        directory = self.path / CHECKPOINT_SUBDIR
        restored = restore_checkpoint(directory, template)
        if restored is None:
            raise FileNotFoundError(f"{directory} holds no checkpoint of V: V is not trained yet")
        return restored[1]["best_params"]

    @cached_property
    def m_params(self) -> dict[str, list[Any]]:
        """M's parameters after each exposure of replication 0, per condition
        (`exposure_params/<condition>/<exposure>`): a list as long as `schedule` in a finished
        run (shorter while it runs: the exposures saved so far)."""
        from wmjax.continual import param_template

        return self._exposures("exposure_params", param_template(self.programs))

    @cached_property
    def c_params(self) -> dict[str, list[Any]] | None:
        """C's parameters after each exposure of replication 0, per condition
        (`exposure_controller/<condition>/<exposure>`), as `m_params`; None in a run without C
        (`a2c.enabled` off)."""
        from wmjax.continual import controller_template

        template = controller_template(self.programs)
        if template is None:
            return None
        return self._exposures("exposure_controller", template)

    def _exposures(self, folder: str, template: Any) -> dict[str, list[Any]]:
        from wmjax.infra.checkpoint import restore_checkpoint

        restored: dict[str, list[Any]] = {}
        for condition in self.config.methods:
            restored[condition] = []
            for exposure in range(len(self.schedule)):
                step = restore_checkpoint(self.path / folder / condition, template, exposure)
                if step is None:  # saved in order: the run has not got further
                    break
                restored[condition].append(step[1])
        return restored


def load_run(path: str | os.PathLike) -> Run:
    """The run in directory `path` (the `--out` of `python -m wmjax.run`): its config and
    metrics; V's, M's and C's parameters are restored on first use (`Run`). A path that is not
    a run directory is a one-line FileNotFoundError; a config.json this version of wmjax
    cannot read, a one-line ConfigError."""
    path = Path(path).absolute()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such run directory")
    if not path.is_dir():
        raise FileNotFoundError(f"{path} is not a run directory: it is a file")
    config_path = path / "config.json"
    if not config_path.is_file():
        raise FileNotFoundError(
            f"{path} is not a run directory: it has no config.json (a run directory is the "
            "--out of python -m wmjax.run)"
        )
    config = ExperimentConfig.from_dict(upgrade_recorded(_read_json(config_path)))
    metrics_path = path / "metrics.json"
    metrics = _read_json(metrics_path) if metrics_path.is_file() else None
    return Run(path, config, metrics)


# ---- the stages, one by one ---------------------------------------------------------------


def experiment_config(
    experiment: str = "main", preset: str = "cpu", **changes: Any
) -> ExperimentConfig:
    """The config `python -m wmjax.run --experiment E --preset P` starts from, with top-level
    fields replaced (`out=`, `data_dir=`, `seed=`...; a section with `dataclasses.replace`)."""
    from wmjax.pipeline.experiments import load_experiment

    return dataclasses.replace(load_experiment(experiment).config(preset), **changes)


def _progress(config: ExperimentConfig, progress: bool | None) -> bool:
    return config.progress if progress is None else progress


def collect(config: ExperimentConfig, *, log: Log = print, progress: bool | None = None) -> None:
    """Stage 1: collect the random-policy rollouts of every game V and M need into
    `config.data_dir` (complete games are skipped; each game's folder is locked while it is
    written)."""
    from wmjax.pipeline.stages import collect_stage

    collect_stage(config, log, progress=_progress(config, progress))


def train_v(
    config: ExperimentConfig,
    *,
    vae: VAEPrograms | None = None,
    log: Log = print,
    progress: bool | None = None,
) -> Any:
    """Stage 2: train V on the collected frames in `config.run_dir` (resumes; returns at once
    when trained) and return its best parameters. `vae`: V's programs to reuse
    (`make_vae_programs(config.vae, config.precision.compute_dtype)`, built here by default)."""
    from wmjax.infra.guards import exclusive
    from wmjax.infra.tracking import open_tracker
    from wmjax.pipeline.stages import prepare_run_dir, vae_stage
    from wmjax.world_model.train_vae import make_vae_programs

    vae = make_vae_programs(config.vae, config.precision.compute_dtype) if vae is None else vae
    with exclusive(config.run_dir, what="a run"):
        out = prepare_run_dir(config)
        with open_tracker(out, track=config.track, run_config=config.to_dict()) as tracker:
            return vae_stage(
                config, out, vae, log, progress=_progress(config, progress), tracker=tracker
            )


def encode(
    config: ExperimentConfig,
    vae_params: Any,
    *,
    games: tuple[str, ...] | None = None,
    vae: VAEPrograms | None = None,
    log: Log = print,
    progress: bool | None = None,
) -> None:
    """Stage 3: encode every rollout of `games` (default: the tasks) with V to
    `<run>/latents/` (games already encoded are skipped)."""
    from wmjax.infra.guards import exclusive
    from wmjax.pipeline.stages import encode_stage, prepare_run_dir
    from wmjax.world_model.train_vae import make_vae_programs

    vae = make_vae_programs(config.vae, config.precision.compute_dtype) if vae is None else vae
    games = config.tasks if games is None else games
    with exclusive(config.run_dir, what="a run"):
        out = prepare_run_dir(config)
        encode_stage(config, out, vae, vae_params, games, log, progress=_progress(config, progress))


def continual(
    config: ExperimentConfig,
    vae_params: Any,
    *,
    programs: LoopPrograms | None = None,
    log: Log = print,
    progress: bool | None = None,
) -> dict:
    """Stage 4: the continual loop of M (and C) over every replication and condition
    (resumes from its last checkpoint), then metrics.json; returns the metrics (without the
    experiment's analysis entries, which `figures` adds). `programs`: the loop's programs to
    reuse (`build_loop_programs(config)`, built here by default)."""
    from wmjax.continual import build_loop_programs
    from wmjax.infra.guards import exclusive
    from wmjax.infra.tracking import open_tracker
    from wmjax.pipeline.stages import continual_stage, prepare_run_dir

    programs = build_loop_programs(config) if programs is None else programs
    with exclusive(config.run_dir, what="a run"):
        out = prepare_run_dir(config)
        with open_tracker(out, track=config.track, run_config=config.to_dict()) as tracker:
            return continual_stage(
                config,
                out,
                programs,
                vae_params,
                log,
                progress=_progress(config, progress),
                tracker=tracker,
            )


def figures(run: Run, *, format: str | None = None, log: Log = print) -> Figures:
    """Stage 5: the experiment's figures and analysis (its `analyze` hook) of a finished run,
    written under `<run>/figures/` in `format` (png | pdf; default the run's `figures.format`);
    returns the (caption, path relative to the run directory) of every figure. Reads the
    run's metrics and never writes them (metrics.json and report.md stay as they are)."""
    from wmjax.infra.guards import exclusive
    from wmjax.pipeline.experiments import load_experiment
    from wmjax.pipeline.stages import FinishedRun

    if run.metrics is None:
        raise FileNotFoundError(f"{run.path} has no metrics.json: run the continual stage first")
    config = run.config
    if format is not None:
        config = dataclasses.replace(config, figures=FiguresConfig(format=format))
    analyze = getattr(load_experiment(config.experiment), "analyze", None)
    if not callable(analyze):
        raise ConfigError(
            f"experiment={config.experiment!r} defines no analyze(): no figures to make"
        )
    finished = FinishedRun(
        config,
        run.path,
        copy.deepcopy(run.metrics),  # the hook adds its entries to its own copy
        run.vae_programs,
        run.vae_params,
        run.programs,
        log,
        {},
    )
    with exclusive(run.path, what="a run"):
        return analyze(finished)
