"""What the continual loop writes and checks about each epoch, beside the training: the epoch's
log record, the divergence guard, the summary line of each finished exposure, and the check
that the log holds every epoch a group's checkpoint has passed. `loop` is the shell's `Loop`
(`wmjax.continual.shell`), `state` a group's `GroupState`."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wmjax.continual.plan import MemberPlan
from wmjax.continual.results import EPOCH_LOG, read_log
from wmjax.continual.schedule import Member
from wmjax.infra.guards import Diverged
from wmjax.infra.io import DamagedFile


def check_logged(out: Path, group_index: int, start_epoch: int, ckpt_dir: Path) -> None:
    """`DamagedFile` (one line) where log.jsonl lacks epochs the group's checkpoint has passed:
    their record is lost, and only retraining the group brings it back."""
    logged = {epoch for group, epoch in read_log(out) if group == group_index}
    lost = [epoch for epoch in range(start_epoch) if epoch not in logged]
    if lost:
        raise DamagedFile(
            f"{out / EPOCH_LOG} lacks epochs {lost[0]}..{lost[-1]} of group {group_index}, which "
            f"its checkpoint has passed: restore the file, or delete {ckpt_dir} to train that "
            "group again"
        )


def epoch_record(
    group_index: int,
    epoch: int,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    active: np.ndarray,
    losses: np.ndarray,
    scores: dict,
) -> dict:
    """The epoch's line of `log.jsonl`: per real member, its task, train and test losses."""
    return {
        "group": group_index,
        "epoch": epoch,
        "members": [
            {
                "replication": m.replication,
                "condition": m.method,
                "task": p.position.task,
                "exposure": p.position.exposure,
                "trained": bool(active[i]),
                "train_loss": float(np.mean(losses[i])) if active[i] else None,
                "test_loss": [float(x) for x in scores["loss"][i]],
                "test_terms": {
                    k: [float(x) for x in scores[k][i]] for k in ("gmm", "reward", "done")
                },
            }
            for i, (m, p) in enumerate(zip(members, plans, strict=True))
            if not m.padding
        ],
    }


def check_divergence(
    loop: Any, members: Sequence[Member], epoch: int, state: Any, record: dict
) -> None:
    """Raise `Diverged` (before anything of this epoch is logged or checkpointed) when a
    member's M parameters or losses are not finite, or a loss exceeds mdn.divergence_loss."""
    limit = loop.config.mdn.divergence_loss
    finite_params = np.asarray(loop.programs.finite_per_member(state.train.params))
    real = [(i, m) for i, m in enumerate(members) if not m.padding]
    for (i, member), row in zip(real, record["members"], strict=True):
        losses = {
            f"test loss of {t}": x for t, x in zip(loop.config.tasks, row["test_loss"], strict=True)
        }
        if row["train_loss"] is not None:
            losses["train loss"] = row["train_loss"]
        bad = [f"{name} {x:.3g}" for name, x in losses.items() if not abs(x) <= limit]
        if not finite_params[i]:
            bad.insert(0, "non-finite parameters")
        if bad:
            raise Diverged(
                f"M diverged: member {member.name}, task {row['task']} (exposure "
                f"{row['exposure'] + 1}), epoch {epoch + 1}: {bad[0]} (limit: non-finite or "
                f"|loss| > mdn.divergence_loss={limit:g}); the last good checkpoint is kept"
            )


def summarize_exposures(
    loop: Any, members: Sequence[Member], plans: Sequence[MemberPlan], epoch: int, record: dict
) -> None:
    """One line per member whose exposure ended with this epoch: every task's test loss."""
    real = [(m, p) for m, p in zip(members, plans, strict=True) if not m.padding]
    for (member, plan), row in zip(real, record["members"], strict=True):
        if not plan.ends_exposure:
            continue
        pos = plan.position
        schedule = loop.schedules[member.replication]
        losses = ", ".join(
            f"{t} {x:.3f}" for t, x in zip(loop.config.tasks, row["test_loss"], strict=True)
        )
        loop.log(
            f"[M] {member.name} exposure {pos.exposure + 1}/{len(schedule)} {pos.task} "
            f"({schedule[pos.exposure].epochs} epochs, to epoch {epoch + 1}"
            + (", stopped early" if not row["trained"] else "")
            + f"): test loss {losses}"
        )
