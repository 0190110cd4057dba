"""`ExperimentConfig`, a whole run's config over the sections, its JSON round trip, and the
upgrade of a config recorded by an older wmjax."""

from __future__ import annotations

import copy
import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from wmjax.config.checks import (
    MAIN_GAMES,
    PRESETS,
    ConfigError,
    _check,
    _check_run_dir_template,
    check_games,
)
from wmjax.config.methods import (
    PAPER_METHODS,
    BaselinesConfig,
    check_methods,
)
from wmjax.config.sections import (
    A2CConfig,
    AnalysisConfig,
    DataConfig,
    DistributedConfig,
    EnvConfig,
    FiguresConfig,
    MDNConfig,
    PrecisionConfig,
    RehearsalConfig,
    ScheduleConfig,
    VAEConfig,
)


@dataclass(frozen=True)
class ExperimentConfig:
    """A whole run: which experiment, its tasks, the stage configs, and where outputs go."""

    preset: Literal["smoke", "cpu", "paper"] = "cpu"
    """The preset these values started from (recorded in the run directory)."""
    experiment: str = "main"
    """The experiment definition this run follows: a file of `experiments/` (main | supp1 |
    supp2: the paper's main experiment and supplements 1 and 2) or a path to one."""
    seed: int = 0
    """Master seed: V, schedules and every replication derive from it (the dataset has its own,
    `data.seed`)."""
    out: str = "runs/cpu/seed{seed}"
    """Run directory (config, checkpoints, metrics, figures, report): a path, where `{seed}`
    stands for the master seed (`run_dir` resolves it); a path without it is used as is."""
    data_dir: str = "data/cpu"
    """Dataset directory (shared between runs with the same data settings)."""
    tasks: tuple[str, ...] = MAIN_GAMES
    """Games M (and C) learn in sequence."""
    vae_games: tuple[str, ...] = MAIN_GAMES
    """Games whose training frames V learns (the supplements use all 13)."""
    replications: int = 10
    """Independent replications, each with its own exposure order (a run directory that holds
    fewer grows to this many: only the missing ones train)."""
    replication_range: str = ""
    """The replications this invocation trains, `a:b` (a..b-1, as a Python slice) or `a` (one):
    a slice of the run's `replications`, for a job array over machines whose run directories
    `python -m wmjax.merge` joins; empty: all of them."""
    vmap_replications: bool = False
    """Stack several members per device (vmap): a condition's replications form one group,
    spread over the devices; off, each device trains one member of a group at a time."""
    devices: int = 0
    """Devices per process that a group's members are sharded over (0: every local device;
    on a CPU the entry point exposes one XLA host device per core)."""
    grouping: Literal["condition", "replication"] = "condition"
    """What fills a group: replications of one condition (`condition`: members of one
    condition do the same work, so none waits), or both conditions of a replication side by
    side (`replication`)."""
    methods: tuple[str, ...] = PAPER_METHODS
    """The continual-learning methods compared, paired (`wmjax.config.methods`): the paper's
    with_rehearsal and without_rehearsal, and any of real_replay, noise_rehearsal, ewc,
    l2_snapshot."""
    baselines: BaselinesConfig = field(default_factory=BaselinesConfig)
    distributed: DistributedConfig = field(default_factory=DistributedConfig)
    precision: PrecisionConfig = field(default_factory=PrecisionConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    vae: VAEConfig = field(default_factory=VAEConfig)
    mdn: MDNConfig = field(default_factory=MDNConfig)
    a2c: A2CConfig = field(default_factory=A2CConfig)
    rehearsal: RehearsalConfig = field(default_factory=RehearsalConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    analysis: AnalysisConfig = field(default_factory=AnalysisConfig)
    figures: FiguresConfig = field(default_factory=FiguresConfig)
    progress: bool = True
    """Progress bars on long work (`--no-progress` for batch jobs and logs; TQDM_DISABLE=1 too)."""
    track: bool = False
    """Also log to Weights & Biases (the `track` extra); TensorBoard events are always written."""

    def __post_init__(self) -> None:
        _check(self.preset in PRESETS, "preset", " | ".join(PRESETS), self.preset)
        _check(
            bool(self.experiment), "experiment", "a name in experiments/ or a path", self.experiment
        )
        _check(self.seed >= 0, "seed", "an integer >= 0", self.seed)
        _check_run_dir_template(self.out)
        _check(bool(self.data_dir), "data_dir", "a non-empty path", self.data_dir)
        check_games("tasks", self.tasks)
        check_games("vae_games", self.vae_games)
        missing = [g for g in self.tasks if g not in self.vae_games]
        _check(
            not missing,
            "vae_games",
            f"a superset of tasks (missing {', '.join(missing)})",
            self.vae_games,
        )
        _check(self.replications >= 1, "replications", "an integer >= 1", self.replications)
        _check(
            parse_replication_range(self.replication_range, self.replications) is not None,
            "replication_range",
            f"'a:b' or 'a' with 0 <= a < b <= replications ({self.replications}), or empty",
            self.replication_range,
        )
        check_methods(self.methods)
        _check(
            self.grouping == "condition" or set(self.methods) == set(PAPER_METHODS),
            "grouping",
            "'condition' with the baseline methods (each group trains one method)",
            self.grouping,
        )
        _check(self.devices >= 0, "devices", "0 (every local device) or a count", self.devices)
        _check(
            self.grouping in ("condition", "replication"),
            "grouping",
            "'condition' or 'replication'",
            self.grouping,
        )
        _check(
            self.precision.compute_dtype == "float32" or self.vae.formulation == "fast",
            "precision.compute_dtype",
            "float32 with vae.formulation=plain (the reference formulation)",
            self.precision.compute_dtype,
        )
        _check(
            self.rehearsal.data_mode == "random" or self.a2c.enabled,
            "rehearsal.data_mode",
            "'random' when a2c.enabled is off ('agent' needs C* to act)",
            self.rehearsal.data_mode,
        )
        _check(
            self.mdn.seq_len == self.rehearsal.length,
            "rehearsal.length",
            f"equal to mdn.seq_len ({self.mdn.seq_len}) so real and simulated segments share a batch",
            self.rehearsal.length,
        )

    @property
    def replication_ids(self) -> range:
        """The replications this invocation trains and analyses (`replication_range`)."""
        ids = parse_replication_range(self.replication_range, self.replications)
        assert ids is not None  # validated in __post_init__
        return ids

    @property
    def run_dir(self) -> str:
        """The run directory: `out` with `{seed}` replaced by the master seed."""
        return self.out.format(seed=self.seed)

    def to_dict(self) -> dict:
        """A JSON-ready dict of every field (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> ExperimentConfig:
        """The config of `to_dict()` (as a run's config.json holds it): lists become tuples,
        sections are rebuilt, and a field or section the dict lacks (a run recorded before it
        existed, e.g. `figures`, `progress`, `track`) takes its default. An unknown field, or a
        value the validation refuses, is a one-line ConfigError."""
        return _from_dict(data, cls)


def parse_replication_range(text: str, replications: int) -> range | None:
    """The replications `text` names ('a:b' half-open, 'a' alone, '' all of `replications`);
    None where it is malformed or outside 0..replications-1."""
    if not text:
        return range(replications)
    first, colon, last = text.partition(":")
    try:
        start = int(first)
        stop = int(last) if colon else start + 1
    except ValueError:
        return None
    return range(start, stop) if 0 <= start < stop <= replications else None


def _from_dict(data: dict, cls: type, prefix: str = "") -> Any:
    """The config dataclass `cls` from its dict (see `ExperimentConfig.from_dict`); `prefix`
    names the section in errors."""
    if not isinstance(data, dict):
        raise ConfigError(
            f"{prefix.rstrip('.') or 'config'}={data!r} is invalid: allowed a section"
        )
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{prefix}{unknown[0]} is not a field of {cls.__name__} (a run of another wmjax "
            "version?)"
        )
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            value = _from_dict(value, hint, f"{prefix}{name}.")
        elif typing.get_origin(hint) is tuple and isinstance(value, list):
            value = tuple(value)
        values[name] = value
    return cls(**values)


def upgrade_recorded(data: dict) -> dict:
    """config.json of an older run, in today's fields: a run recorded before `data.seed`
    existed collected its data with the master seed; one recorded before `grouping` existed
    grouped by condition; one recorded before `a2c.env_groups` existed stepped its envs in
    lockstep; one recorded before `vae.patch_products` existed trained V with XLA's
    convolutions. `stages.prepare_run_dir` and `wmjax.load_run` both read a recorded
    config through this."""
    data = copy.deepcopy(data)
    data.setdefault("grouping", "condition")  # before groups could hold several members
    data.setdefault("replication_range", "")  # before a run could be sliced over machines
    if isinstance(data.get("a2c"), dict):
        data["a2c"].setdefault("env_groups", 1)  # before double-buffered acting
        data["a2c"].setdefault("acting", "host")  # before acting inside XLA
    if isinstance(data.get("analysis"), dict):
        data["analysis"].setdefault("exposure_params", "first")  # before supp1 used every one
    if isinstance(data.get("vae"), dict):
        data["vae"].setdefault("patch_products", False)  # before V trained in patch products
    if "seed" in data and isinstance(data.get("data"), dict):
        data["data"].setdefault("seed", data["seed"])
    return data
