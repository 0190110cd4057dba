import dataclasses
from collections import Counter

import pytest

from wmjax.config import ConfigError
from wmjax.presets import preset
from wmjax.schedule import (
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
    assert len(member_groups(config)) == 2 * config.replications
    vmapped = member_groups(dataclasses.replace(config, vmap_replications=True))
    assert [{m.condition for m in group} for group in vmapped] == [
        {"with_rehearsal"},
        {"without_rehearsal"},
    ]
    assert all(len(group) == config.replications for group in vmapped)
