"""The task-exposure schedule of the continual experiment (design §6), and who follows it.

Each task gets `epochs_per_task` M-epochs split into `exposures_per_task` exposures: exposure k
(of the n the task has left) lasts a uniform integer in [min_epochs, floor(epochs_left / n)],
the last one takes the rest. All exposures are shuffled, except the first, which is the same task
and duration for every seed of a run.

A *member* is one (replication, condition) pair, a condition being one of `config.methods`;
every replication has its own schedule (`schedules_for`), shared by its paired conditions. `position` says where a global epoch
falls in a schedule.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from wmjax.config import ConfigError, ExperimentConfig
from wmjax.config.methods import PAPER_METHODS
from wmjax.infra.rng import first_exposure_entropy, replication_seed
from wmjax.methods import Method, method_of

CONDITIONS = PAPER_METHODS
"""The paper's paired conditions, in every run (`config.methods` may add baselines)."""


class Exposure(NamedTuple):
    """One stretch of training on one task."""

    task: str
    epochs: int


def _check(
    tasks: Sequence[str], epochs_per_task: int, exposures_per_task: int, min_epochs: int
) -> None:
    if not tasks:
        raise ConfigError("tasks=() is invalid: allowed a non-empty list of games")
    if len(set(tasks)) != len(tasks):
        raise ConfigError(f"tasks={tuple(tasks)!r} is invalid: allowed each game at most once")
    if exposures_per_task < 1 or min_epochs < 1:
        raise ConfigError(
            "schedule.exposures_per_task and schedule.min_epochs are invalid: allowed integers >= 1"
        )
    if exposures_per_task * min_epochs > epochs_per_task:
        raise ConfigError(
            f"schedule.min_epochs={min_epochs} is invalid: allowed exposures_per_task * min_epochs <= "
            f"epochs_per_task ({exposures_per_task} * {min_epochs} > {epochs_per_task})"
        )


def _durations(
    rng: np.random.Generator, total: int, n: int, min_epochs: int, first: int | None = None
) -> list[int]:
    durations, left = [], total
    for k in range(n - 1):
        high = left // (n - k)
        d = first if (k == 0 and first is not None) else int(rng.integers(min_epochs, high + 1))
        durations.append(d)
        left -= d
    durations.append(left if n > 1 or first is None else first)
    return durations


def default_first(
    tasks: Sequence[str],
    *,
    epochs_per_task: int = 30,
    exposures_per_task: int = 3,
    min_epochs: int = 3,
) -> Exposure:
    """The fixed first exposure when none is given: the first task, for a duration drawn from a
    stream that depends on the tasks and schedule sizes only (never on a replication's seed)."""
    _check(tasks, epochs_per_task, exposures_per_task, min_epochs)
    rng = np.random.default_rng(
        first_exposure_entropy(tasks, epochs_per_task, exposures_per_task, min_epochs)
    )
    return Exposure(tasks[0], _durations(rng, epochs_per_task, exposures_per_task, min_epochs)[0])


def make_schedule(
    tasks: Sequence[str],
    *,
    epochs_per_task: int = 30,
    exposures_per_task: int = 3,
    min_epochs: int = 3,
    seed: int,
    first: Exposure | tuple[str, int] | None = None,
) -> list[Exposure]:
    """The exposure order of one replication: `len(tasks) * exposures_per_task` exposures whose
    durations per task sum to `epochs_per_task`. `first` (task, epochs) fixes the first exposure;
    by default it is `default_first(tasks, ...)`, the same for every seed."""
    _check(tasks, epochs_per_task, exposures_per_task, min_epochs)
    if first is None:
        first = default_first(
            tasks,
            epochs_per_task=epochs_per_task,
            exposures_per_task=exposures_per_task,
            min_epochs=min_epochs,
        )
    first = Exposure(*first)
    if first.task not in tasks:
        raise ConfigError(
            f"first task {first.task!r} is invalid: allowed one of {', '.join(tasks)}"
        )
    high = epochs_per_task // exposures_per_task if exposures_per_task > 1 else epochs_per_task
    low = min_epochs if exposures_per_task > 1 else epochs_per_task
    if not low <= first.epochs <= high:
        raise ConfigError(f"first exposure epochs={first.epochs} is invalid: allowed {low}..{high}")

    rng = np.random.default_rng(seed)
    rest: list[Exposure] = []
    for task in tasks:
        fixed = first.epochs if task == first.task else None
        durations = _durations(rng, epochs_per_task, exposures_per_task, min_epochs, first=fixed)
        start = 1 if task == first.task else 0
        rest.extend(Exposure(task, d) for d in durations[start:])
    order = rng.permutation(len(rest))
    return [first] + [rest[i] for i in order]


def given_schedule(
    tasks: Sequence[str],
    *,
    epochs_per_task: int = 30,
    exposures_per_task: int = 1,
    min_epochs: int = 3,
    seed: int,
) -> list[Exposure]:
    """The tasks in the given order, the whole sequence repeated `exposures_per_task` times;
    each task's durations are drawn as in `make_schedule` (one exposure: all its epochs)."""
    _check(tasks, epochs_per_task, exposures_per_task, min_epochs)
    rng = np.random.default_rng(seed)
    durations = {t: _durations(rng, epochs_per_task, exposures_per_task, min_epochs) for t in tasks}
    return [Exposure(t, durations[t][k]) for k in range(exposures_per_task) for t in tasks]


def exposure_spans(schedule: Sequence[Exposure]) -> list[tuple[str, int, int]]:
    """(task, first epoch, end epoch) of each exposure, epochs counted from 0 over the run."""
    spans, start = [], 0
    for task, epochs in schedule:
        spans.append((task, start, start + epochs))
        start += epochs
    return spans


class Position(NamedTuple):
    """Where a global epoch falls in a schedule."""

    exposure: int
    epoch_in_exposure: int
    task: str


def position(schedule: Sequence[Exposure], epoch: int) -> Position:
    """The exposure, the epoch within it and the task of global epoch `epoch` (from 0)."""
    start = 0
    for index, (task, epochs) in enumerate(schedule):
        if epoch < start + epochs:
            return Position(index, epoch - start, task)
        start += epochs
    raise IndexError(f"epoch {epoch} is past the schedule's {start} epochs")


def schedules_for(config: ExperimentConfig) -> list[list[Exposure]]:
    """Every replication's exposure order (all `config.replications`, indexed by replication,
    whatever `replication_range` trains); the first exposure is shared by all of them."""
    sizes = dict(
        epochs_per_task=config.schedule.epochs_per_task,
        exposures_per_task=config.schedule.exposures_per_task,
        min_epochs=config.schedule.min_epochs,
    )
    if config.schedule.order == "given":
        return [
            given_schedule(config.tasks, seed=replication_seed(config.seed, r), **sizes)
            for r in range(config.replications)
        ]
    first = default_first(config.tasks, **sizes)
    return [
        make_schedule(config.tasks, seed=replication_seed(config.seed, r), first=first, **sizes)
        for r in range(config.replications)
    ]


@dataclass(frozen=True)
class Member:
    """One (replication, method) of the experiment (`method`: a name of
    `wmjax.methods.METHODS`, the paper's two conditions among them); a `padding` member
    is a masked copy that fills a group's last devices (`member_groups`): it computes but never
    trains, and nothing of it is logged or saved."""

    replication: int
    method: str
    padding: bool = False

    @property
    def spec(self) -> Method:
        """How the member's method keeps earlier tasks (`wmjax.methods`)."""
        return method_of(self.method)

    @property
    def rehearses(self) -> bool:
        """Its batches get extra rows (simulated rollouts or replayed segments) after the first
        exposure."""
        return self.spec.rehearses

    @property
    def remembers(self) -> bool:
        """Its method keeps earlier tasks after the first exposure (extra rows or a penalty)."""
        return self.spec.remembers

    @property
    def name(self) -> str:
        return f"rep{self.replication}.{self.method}" + (".padding" if self.padding else "")

    @classmethod
    def from_name(cls, name: str) -> Member:
        """The member of a `name` (as layout.json records it); ValueError where malformed."""
        padding = name.endswith(".padding")
        head, _, condition = name.removesuffix(".padding").partition(".")
        if not head.startswith("rep") or not head[3:].isdigit() or not condition:
            raise ValueError(f"not a member's name: {name!r}")
        return cls(int(head[3:]), condition, padding)


GROUPINGS = ("condition", "replication")
"""How members fill a group: one condition's replications (`condition`), or a replication's
two conditions side by side (`replication`)."""


def member_groups(
    config: ExperimentConfig,
    group_size: int = 1,
    *,
    grouping: str = "condition",
    replications: Sequence[int] | None = None,
) -> list[list[Member]]:
    """Members that train together as one program over a member axis of `group_size` (the
    devices times the members per device, `wmjax.continual.placement`), padded to that size
    with masked copies of the group's first member, never dropped.

    With `grouping="condition"` a group holds consecutive replications of one condition (the
    group without rehearsal trains on its real batches alone: no masked simulated half); with
    `"replication"` the members in replication order, both conditions of a replication side
    by side. Groups are ordered chunk by chunk, conditions within a chunk, so one member per
    group gives rep0.with, rep0.without, rep1.with, ... (the order checkpoints were named in
    before groups could hold several members). `replications` (default: the config's
    `replication_ids`) are the replications to lay out, e.g. those a grown run lacks."""
    if grouping not in GROUPINGS:
        raise ConfigError(f"grouping={grouping!r} is invalid: allowed {' | '.join(GROUPINGS)}")
    if group_size < 1:
        raise ConfigError(f"group_size={group_size} is invalid: allowed an integer >= 1")
    reps = list(config.replication_ids if replications is None else replications)
    if grouping == "replication":
        flat = [Member(r, c) for r in reps for c in config.methods]
        chunks = [flat[i : i + group_size] for i in range(0, len(flat), group_size)]
    else:
        chunks = [
            [Member(r, c) for r in reps[i : i + group_size]]
            for i in range(0, len(reps), group_size)
            for c in config.methods
        ]
    return [
        chunk
        + [Member(chunk[0].replication, chunk[0].method, padding=True)] * (group_size - len(chunk))
        for chunk in chunks
    ]
