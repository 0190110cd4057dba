"""The plan of one epoch of the continual loop: what each member of a group does in it, derived
from the schedules alone (no JAX, no state), so the loop's control flow is a table to test.

Per member and global epoch (design §5, §6):
- `freezes`: the epoch starts an exposure after the first, so M and C are frozen as M*, C*
  before it trains;
- `new_exposure`: early stopping starts afresh;
- `freezes` holds only for methods that update M*/C* (`noise_rehearsal` keeps the untrained
  ones);
- `remembers`: the member's method is in use (extra rows or a penalty; after the first
  exposure, which keeps nothing);
- `rehearses`: the batches get extra rows: simulated rollouts (pool methods) or replayed real
  segments (`real_replay`), after the first exposure;
- `regenerates`: the member's pool of simulated rollouts is (re)built from M*/C* before the
  epoch: at an exposure's first epoch, at the first epoch of a resumed run (pools are not
  checkpointed), and every epoch with `on_demand` generation; `draw` names the pool (0 when
  stored, the epoch in the exposure on demand);
- `ends_exposure`: C's exposure phase follows the epoch.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from wmjax.continual.schedule import Exposure, Member, Position, position


class MemberPlan(NamedTuple):
    """What one member does in one epoch (module docstring)."""

    position: Position
    freezes: bool
    new_exposure: bool
    rehearses: bool
    regenerates: bool
    draw: int
    ends_exposure: bool
    remembers: bool = False


def plan_member(
    schedule: Sequence[Exposure],
    member: Member,
    epoch: int,
    *,
    first_epoch: int,
    on_demand: bool,
) -> MemberPlan:
    """The plan of `member` (following `schedule`) at global `epoch` of a run (or resumed run)
    whose first epoch is `first_epoch`."""
    pos = position(schedule, epoch)
    starts = pos.epoch_in_exposure == 0
    rehearses = member.rehearses and pos.exposure >= 1
    fresh_pool = starts or epoch == first_epoch or on_demand
    return MemberPlan(
        position=pos,
        freezes=starts and pos.exposure >= 1 and member.spec.freezes,
        new_exposure=starts,
        rehearses=rehearses,
        regenerates=rehearses and member.spec.has_pool and fresh_pool,
        draw=pos.epoch_in_exposure if on_demand else 0,
        ends_exposure=pos.epoch_in_exposure == schedule[pos.exposure].epochs - 1,
        remembers=member.remembers and pos.exposure >= 1,
    )


def plan_epoch(
    schedules: Sequence[Sequence[Exposure]],
    members: Sequence[Member],
    epoch: int,
    *,
    first_epoch: int,
    on_demand: bool,
) -> list[MemberPlan]:
    """Every member's plan at `epoch` (each follows its replication's schedule)."""
    return [
        plan_member(
            schedules[m.replication], m, epoch, first_epoch=first_epoch, on_demand=on_demand
        )
        for m in members
    ]


def member_mask(plans: Sequence[MemberPlan], field: str) -> np.ndarray:
    """One boolean per member: the plans' `field` (e.g. 'freezes') as a member-axis mask."""
    return np.array([bool(getattr(p, field)) for p in plans], bool)
