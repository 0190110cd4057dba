"""The epoch plan, as a table: no JAX, only the schedule."""

import numpy as np
import pytest

from wmjax.continual.plan import member_mask, plan_epoch, plan_member
from wmjax.continual.schedule import Exposure, Member

SCHEDULE = [Exposure("a", 2), Exposure("b", 1), Exposure("a", 2)]
WITH, WITHOUT = Member(0, "with_rehearsal"), Member(0, "without_rehearsal")
FIELDS = ("freezes", "new_exposure", "rehearses", "regenerates", "draw", "ends_exposure")


def row(member, epoch, first_epoch=0, on_demand=False):
    plan = plan_member(SCHEDULE, member, epoch, first_epoch=first_epoch, on_demand=on_demand)
    return tuple(int(getattr(plan, f)) for f in FIELDS)


@pytest.mark.parametrize(
    "epoch, expected",
    [  # freezes, new_exposure, rehearses, regenerates, draw, ends_exposure
        (0, (0, 1, 0, 0, 0, 0)),  # the first exposure: no M*, no rehearsal
        (1, (0, 0, 0, 0, 0, 1)),
        (2, (1, 1, 1, 1, 0, 1)),  # a one-epoch exposure: freeze, build the pool, C follows
        (3, (1, 1, 1, 1, 0, 0)),
        (4, (0, 0, 1, 0, 0, 1)),  # stored pool: kept within the exposure
    ],
)
def test_with_rehearsal_stored(epoch, expected):
    assert row(WITH, epoch) == expected


def test_without_rehearsal_never_rehearses_but_freezes():
    table = [row(WITHOUT, e) for e in range(5)]
    assert [r[0] for r in table] == [0, 0, 1, 1, 0]  # M* is frozen in both conditions
    assert all(r[2] == r[3] == 0 for r in table)


def test_resume_rebuilds_the_pool_mid_exposure():
    assert row(WITH, 4, first_epoch=4) == (0, 0, 1, 1, 0, 1)
    assert row(WITH, 1, first_epoch=1) == (0, 0, 0, 0, 0, 1)  # nothing to rebuild before M*


def test_on_demand_draws_a_fresh_pool_every_epoch():
    assert row(WITH, 3, on_demand=True) == (1, 1, 1, 1, 0, 0)
    assert row(WITH, 4, on_demand=True) == (0, 0, 1, 1, 1, 1)


def test_plan_epoch_follows_each_replications_schedule():
    schedules = [SCHEDULE, [Exposure("b", 1), Exposure("a", 4)]]
    members = [Member(0, "with_rehearsal"), Member(1, "with_rehearsal")]
    plans = plan_epoch(schedules, members, 1, first_epoch=0, on_demand=False)
    assert [p.position.task for p in plans] == ["a", "a"]
    np.testing.assert_array_equal(member_mask(plans, "freezes"), [False, True])
    np.testing.assert_array_equal(member_mask(plans, "ends_exposure"), [True, False])
