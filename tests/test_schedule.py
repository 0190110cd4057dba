import dataclasses
from collections import Counter

import numpy as np
import pytest

from wmjax.config import ConfigError
from wmjax.config.presets import preset
from wmjax.continual.schedule import (
    Position,
    default_first,
    exposure_spans,
    given_schedule,
    make_schedule,
    member_groups,
    position,
    schedules_for,
)

TASKS = ("riverraid", "tutankham", "crazy_climber")


@pytest.mark.parametrize("seed", range(200))
def test_invariants_over_many_seeds(seed):
    schedule = make_schedule(TASKS, seed=seed)
    assert len(schedule) == 9
    assert Counter(e.task for e in schedule) == {t: 3 for t in TASKS}
    for task in TASKS:
        assert sum(e.epochs for e in schedule if e.task == task) == 30
    assert all(e.epochs >= 3 for e in schedule)
    # the first two exposures of a task are at most floor(30/3) and floor((30-d1)/2) long
    assert all(e.epochs <= 30 - 2 * 3 for e in schedule)
    assert schedule[0] == default_first(TASKS)


def test_first_exposure_fixed_and_rest_varies():
    schedules = [make_schedule(TASKS, seed=s) for s in range(20)]
    assert len({s[0] for s in schedules}) == 1
    assert len({tuple(s) for s in schedules}) == 20
    fixed = make_schedule(TASKS, seed=4, first=("tutankham", 5))
    assert fixed[0] == ("tutankham", 5)
    assert sum(e.epochs for e in fixed if e.task == "tutankham") == 30


def test_duration_bounds_follow_the_rule():
    # exposure k of n lasts in [min, floor(left / n_left)]: with 30 and 3, the first is <= 10
    firsts = {
        make_schedule(TASKS, seed=s, first=("riverraid", d))[0].epochs for s, d in [(0, 3), (1, 10)]
    }
    assert firsts == {3, 10}
    with pytest.raises(ConfigError, match="first exposure epochs=11"):
        make_schedule(TASKS, seed=0, first=("riverraid", 11))


def test_deterministic():
    assert make_schedule(TASKS, seed=7) == make_schedule(TASKS, seed=7)


def test_invalid_combination_is_a_config_error():
    with pytest.raises(ConfigError, match="schedule.min_epochs"):
        make_schedule(TASKS, epochs_per_task=8, exposures_per_task=3, min_epochs=3, seed=0)


def test_spans():
    spans = exposure_spans([("a", 3), ("b", 2), ("a", 4)])
    assert spans == [("a", 0, 3), ("b", 3, 5), ("a", 5, 9)]


def test_position_and_member_groups():
    config = preset("smoke")
    schedule = schedules_for(config)[0]
    assert position(schedule, 0) == Position(0, 0, schedule[0].task)
    last = sum(e.epochs for e in schedule) - 1
    assert position(schedule, last) == Position(
        len(schedule) - 1, schedule[-1].epochs - 1, schedule[-1].task
    )
    with pytest.raises(IndexError):
        position(schedule, last + 1)


def names(groups):
    return [[m.name for m in group] for group in groups]


def test_member_groups_fill_devices_and_pad_never_drop():
    config = dataclasses.replace(preset("smoke"), replications=3)
    # one member per group: the order checkpoints were named in before groups held several
    assert names(member_groups(config)) == [
        [f"rep{r}.{c}"] for r in range(3) for c in ("with_rehearsal", "without_rehearsal")
    ]
    by_condition = member_groups(config, 2)
    assert names(by_condition) == [
        ["rep0.with_rehearsal", "rep1.with_rehearsal"],
        ["rep0.without_rehearsal", "rep1.without_rehearsal"],
        ["rep2.with_rehearsal", "rep2.with_rehearsal.padding"],
        ["rep2.without_rehearsal", "rep2.without_rehearsal.padding"],
    ]
    assert [m.padding for g in by_condition for m in g] == [False] * 5 + [True, False, True]
    assert names(member_groups(config, 2, grouping="replication")) == [
        [f"rep{r}.with_rehearsal", f"rep{r}.without_rehearsal"] for r in range(3)
    ]
    stacked = member_groups(config, 4)  # e.g. --vmap-replications on 2 devices: 2 per device
    assert [len(g) for g in stacked] == [4, 4]
    assert [{m.method for m in g} for g in stacked] == [
        {"with_rehearsal"},
        {"without_rehearsal"},
    ]
    for size in (1, 2, 3, 4, 7):
        for grouping in ("condition", "replication"):
            groups = member_groups(config, size, grouping=grouping)
            real = [m.name for g in groups for m in g if not m.padding]
            assert sorted(real) == sorted(m.name for g in member_groups(config) for m in g)
            assert all(len(g) == size for g in groups)
    with pytest.raises(ConfigError, match="grouping='members' is invalid"):
        member_groups(config, 2, grouping="members")


def _durations_by_rule(rng, total, n, min_epochs, first=None):
    """Design §6's drawing rule written out: exposure k of n (k < n − 1) draws
    rng.integers(min_epochs, left_k // (n − k) + 1) (a fixed `first` replaces the draw of
    k = 0), left_{k+1} = left_k − d_k; the last exposure takes what is left."""
    durations, left = [], total
    for k in range(n - 1):
        if k == 0 and first is not None:
            d = first
        else:
            d = int(rng.integers(min_epochs, left // (n - k) + 1))
        durations.append(d)
        left -= d
    return durations + [left]


def test_one_seed_reproduces_from_the_rule():
    """make_schedule's draws in its order: per task (in `tasks` order) the durations, the first
    task's first duration fixed (no draw), then one permutation of the rest; 4 exposures of 40
    epochs, min 2, so the bounds of later draws depend on the earlier ones."""
    sizes = dict(epochs_per_task=40, exposures_per_task=4, min_epochs=2)
    first = ("riverraid", 7)
    for seed in (3, 11):
        rng = np.random.default_rng(seed)
        rest = []
        for task in TASKS:
            fixed = first[1] if task == first[0] else None
            durations = _durations_by_rule(rng, 40, 4, 2, first=fixed)
            rest += [(task, d) for d in durations[1 if fixed else 0 :]]
        order = rng.permutation(len(rest))
        expected = [first] + [rest[i] for i in order]
        assert make_schedule(TASKS, seed=seed, first=first, **sizes) == expected


@pytest.mark.parametrize(
    "epochs_per_task, exposures_per_task, min_epochs", [(30, 3, 3), (40, 4, 2), (17, 5, 1)]
)
def test_unshuffled_durations_follow_the_bounds_over_many_seeds(
    epochs_per_task, exposures_per_task, min_epochs
):
    """given_schedule keeps the drawing order (no shuffle): over 300 seeds every non-last
    duration d_k is in [min_epochs, left_k // (n − k)], every bound is attained by some seed
    (a uniform draw: each end has probability ≥ 1/(high − low + 1)), and a task's durations
    sum to epochs_per_task (the last takes the rest, so it may pass the bound)."""
    n = exposures_per_task
    hit_low, hit_high = np.zeros(n - 1, bool), np.zeros(n - 1, bool)
    last_above_bound = False
    for seed in range(300):
        schedule = given_schedule(
            TASKS,
            epochs_per_task=epochs_per_task,
            exposures_per_task=n,
            min_epochs=min_epochs,
            seed=seed,
        )
        for task in TASKS:
            durations = [e.epochs for e in schedule if e.task == task]  # in drawing order
            assert len(durations) == n and sum(durations) == epochs_per_task
            left = epochs_per_task
            for k, d in enumerate(durations[:-1]):
                high = left // (n - k)
                assert min_epochs <= d <= high, (seed, task, k, d, high)
                hit_low[k] |= d == min_epochs
                hit_high[k] |= d == high
                left -= d
            assert durations[-1] == left >= min_epochs
            last_above_bound |= durations[-1] > epochs_per_task // n
    assert hit_low.all() and hit_high.all()
    assert last_above_bound
