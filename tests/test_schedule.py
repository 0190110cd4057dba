import dataclasses
from collections import Counter

import pytest

from wmjax.config import ConfigError
from wmjax.config.presets import preset
from wmjax.continual.schedule import (
    Position,
    default_first,
    exposure_spans,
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
    assert [{m.condition for m in g} for g in stacked] == [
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
