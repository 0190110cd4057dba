"""The shell of the continual loop (SPEC §5, §6): restore or initialise each group, loop over
its epochs, and do the loop's only I/O: logs, checkpoints, progress, the exposure parameters
the figures read, and C's phase in real envs. The maths is in `wmjax.continual.core`; what
each epoch does is `wmjax.continual.plan`.

A *member* is one (replication, condition) pair; members train in lockstep over the run's
global epochs in groups (`wmjax.schedule.member_groups`). Per global epoch and group:

1. `begin_epoch`: freeze M*, C* for members starting an exposure after the first (their
   parameters are saved as the previous exposure's, replication 0 only), restart early
   stopping; regenerate pools where the plan says so;
2. `train_and_score`: one compiled call trains every active member's epoch and scores every
   member on every task's fixed test segments (`score` alone when early stopping left no
   member to train);
3. append the epoch's record to `log.jsonl` (and write it to the run's tracker);
4. with the controller enabled, C's phase for members whose exposure ends
   (`wmjax.continual.phases`);
5. flush the tracker, then checkpoint the group (M and C states, M*/C* snapshots, early
   stopping, epoch index): every checkpointed epoch's points are on disk (`wmjax.tracking`).

Every random draw derives from (seed, replication, exposure, epoch, step, stream), so a resumed
run repeats exactly what the killed one would have done; a kill during C's phase resumes from
the epoch before (M's last epoch of the exposure is recomputed identically).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.batches import MDNBatch
from wmjax.checkpoint import restore_latest_verified, save_checkpoint
from wmjax.config import ExperimentConfig
from wmjax.continual.core import (
    GroupState,
    LoopPrograms,
    early_stopping_update,
    empty_pools,
    initial_state,
    member_slice,
    pool_keys,
    stack_members,
    train_keys,
)
from wmjax.continual.phases import RealData, train_controllers
from wmjax.continual.plan import MemberPlan, member_mask, plan_epoch
from wmjax.continual.results import EPOCH_LOG, REWARDS_LOG, collect_results
from wmjax.continual.segments import fixed_test_segments, real_epoch_batches
from wmjax.guards import Diverged, check_stop
from wmjax.io import append_jsonl, repair_jsonl
from wmjax.latents import Latents
from wmjax.progress import progress_bar
from wmjax.schedule import Exposure, Member, member_groups, schedules_for
from wmjax.tracking import Tracker, mdn_epoch_scalars


@dataclass(frozen=True, eq=False)
class Loop:
    """What every group of one run shares."""

    programs: LoopPrograms
    out: Path
    schedules: list[list[Exposure]]
    test_segments: MDNBatch  # (tasks, N, T, ...): every task's fixed test segments
    real_data: RealData
    vae_params: Any
    log: Callable[[str], None]
    progress: bool
    tracker: Tracker | None = None  # TensorBoard / W&B (`wmjax.tracking`)

    @property
    def config(self) -> ExperimentConfig:
        return self.programs.config

    @property
    def total_epochs(self) -> int:
        return sum(e.epochs for e in self.schedules[0])


def run_continual(
    programs: LoopPrograms,
    train_latents: dict[str, Latents],
    test_latents: dict[str, Latents],
    out_dir: str | os.PathLike,
    *,
    vae_params: Any = None,
    progress: bool = True,
    log: Callable[[str], None] = print,
    tracker: Tracker | None = None,
) -> list[dict]:
    """Run every member group of `programs.config` through the whole schedule in `out_dir`
    (resuming each from its last checkpoint) and return the per-replication results
    (`wmjax.continual.results.collect_results`). `vae_params` (V's trained parameters) are
    needed when the controller is enabled: C acts on V's encoding of the real frames. A
    `tracker` gets M's losses of every epoch and C's rewards of every exposure."""
    config = programs.config
    if config.a2c.enabled and vae_params is None:
        raise ValueError("a2c.enabled needs vae_params: C acts on V's latents of real frames")
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    for name in (EPOCH_LOG, REWARDS_LOG):
        repair_jsonl(out / name)
    mdn = config.mdn
    test_segments = stack_members(
        [
            fixed_test_segments(test_latents[t], mdn.eval_segments, mdn.seq_len, mdn.eval_seed + j)
            for j, t in enumerate(config.tasks)
        ]
    )
    loop = Loop(
        programs=programs,
        out=out,
        schedules=schedules_for(config),
        test_segments=test_segments,
        real_data=RealData(programs, train_latents, vae_params, log),
        vae_params=vae_params,
        log=log,
        progress=progress,
        tracker=tracker,
    )
    groups = member_groups(config)
    for index, members in enumerate(groups):
        run_group(loop, index, members, n_groups=len(groups))
    return collect_results(out, config, loop.schedules)


def run_group(loop: Loop, group_index: int, members: Sequence[Member], *, n_groups: int) -> None:
    """Train `members` through every epoch, resuming from the group's last checkpoint."""
    config, programs = loop.config, loop.programs
    ckpt_dir = loop.out / "checkpoints" / f"group{group_index}"
    state = initial_state(programs, members)
    start_epoch = 0
    restored = restore_latest_verified(ckpt_dir, state, warn=loop.log)  # None: no checkpoint
    if restored is not None:
        start_epoch, state, _ = restored
    if start_epoch >= loop.total_epochs:
        return
    pools = empty_pools(config, members)
    on_demand = config.rehearsal.generation == "on_demand"
    bar = progress_bar(
        loop.total_epochs,
        f"M group {group_index + 1}/{n_groups}",
        enabled=loop.progress,
        unit="epoch",
        initial=start_epoch,
    )
    try:
        for epoch in range(start_epoch, loop.total_epochs):
            plans = plan_epoch(
                loop.schedules, members, epoch, first_epoch=start_epoch, on_demand=on_demand
            )
            state, pools = _begin_epoch(loop, members, plans, state, pools)
            state, record = _train_and_score(loop, group_index, epoch, members, plans, state, pools)
            _check_divergence(loop, members, epoch, state, record)
            append_jsonl(loop.out / EPOCH_LOG, record)
            if loop.tracker is not None:
                loop.tracker.scalars(mdn_epoch_scalars(record, config.tasks), epoch, axis="M/epoch")
            if programs.controller is not None:
                state = train_controllers(
                    programs,
                    members,
                    plans,
                    state,
                    vae_params=loop.vae_params,
                    out=loop.out,
                    n_exposures=lambda m: len(loop.schedules[m.replication]),
                    log=loop.log,
                    progress=loop.progress,
                    tracker=loop.tracker,
                )
            if loop.tracker is not None:
                loop.tracker.flush()  # before the checkpoint: a resumed run skips these points
            save_checkpoint(
                ckpt_dir,
                epoch + 1,
                state,
                {"epoch": epoch + 1, "members": [m.name for m in members]},
                max_to_keep=2,
            )
            check_stop()  # a safe point: this epoch is checkpointed
            bar.update(1)
            shown = record["members"][0]["train_loss"]
            bar.set_postfix(loss="stopped" if shown is None else f"{shown:.3f}")
            _summarize_exposures(loop, members, plans, epoch, record)
    finally:
        bar.close()
    for i, member in enumerate(members):  # the final parameters, for the figures
        _save_exposure_params(loop, member, len(loop.schedules[member.replication]) - 1, state, i)


def _begin_epoch(
    loop: Loop,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    state: GroupState,
    pools: Any,
) -> tuple[GroupState, Any]:
    """Freeze M*/C* and restart early stopping where the plan says so (saving the frozen
    parameters as the previous exposure's), then regenerate the pools that need it."""
    programs = loop.programs
    freezes = member_mask(plans, "freezes")
    state = programs.begin_epoch(
        state, jnp.asarray(freezes), jnp.asarray(member_mask(plans, "new_exposure"))
    )
    for i in np.flatnonzero(freezes):
        _save_exposure_params(loop, members[i], plans[i].position.exposure - 1, state, int(i))
    regenerates = member_mask(plans, "regenerates")
    if regenerates.any():
        pools = programs.make_pools(
            state.snapshot,
            state.controller_snapshot,
            pool_keys(loop.config, members, plans),
            jnp.asarray(regenerates),
            pools,
        )
    return state, pools


def _train_and_score(
    loop: Loop,
    group_index: int,
    epoch: int,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    state: GroupState,
    pools: Any,
) -> tuple[GroupState, dict]:
    """One epoch of M for the group's active members (early-stopped ones keep their state),
    every member's test loss, early stopping's update; returns the state and the log record."""
    config, programs = loop.config, loop.programs
    active = ~np.asarray(state.stopping.stopped)
    train = state.train
    if active.any():
        rehearses = member_mask(plans, "rehearses")
        with_sim = bool(rehearses.any())
        train, losses, scores = programs.train_and_score[with_sim](
            train,
            _real_batches(loop, members, plans, state),
            pools if with_sim else None,
            jnp.asarray(rehearses, jnp.float32),
            train_keys(config, members, plans),
            jnp.asarray(active),
            loop.test_segments,
        )
    else:
        losses, scores = None, programs.score(train.params, loop.test_segments)
    scores = jax.device_get(scores)
    stopping = state.stopping
    if config.schedule.early_stopping:
        current = np.array(
            [scores["loss"][i][config.tasks.index(p.position.task)] for i, p in enumerate(plans)]
        )
        stopping = early_stopping_update(stopping, current, active, config.schedule.early_stopping)
    record = {
        "group": group_index,
        "epoch": epoch,
        "members": [
            {
                "replication": m.replication,
                "condition": m.condition,
                "task": p.position.task,
                "exposure": p.position.exposure,
                "trained": bool(active[i]),
                "train_loss": float(np.mean(np.asarray(losses[i]))) if active[i] else None,
                "test_loss": [float(x) for x in scores["loss"][i]],
                "test_terms": {
                    k: [float(x) for x in scores[k][i]] for k in ("gmm", "reward", "done")
                },
            }
            for i, (m, p) in enumerate(zip(members, plans, strict=True))
        ],
    }
    return state._replace(train=train, stopping=stopping), record


def _check_divergence(
    loop: Loop, members: Sequence[Member], epoch: int, state: GroupState, record: dict
) -> None:
    """Raise `Diverged` (before anything of this epoch is logged or checkpointed) when a
    member's M parameters or losses are not finite, or a loss exceeds mdn.divergence_loss."""
    limit = loop.config.mdn.divergence_loss
    finite_params = np.asarray(loop.programs.finite_per_member(state.train.params))
    for i, (member, row) in enumerate(zip(members, record["members"], strict=True)):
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


def _real_batches(
    loop: Loop, members: Sequence[Member], plans: Sequence[MemberPlan], state: GroupState
) -> MDNBatch:
    """The epoch's real segments of every member (S, B, T, ...) stacked over members; the
    conditions of a replication share them, except on agent data."""
    config = loop.config
    agent = config.rehearsal.data_mode == "agent"
    sources = loop.real_data.sources(members, plans, state)
    by_key: dict[Any, MDNBatch] = {}
    for member, plan, source in zip(members, plans, sources, strict=True):
        key = (member.replication, member.condition if agent else None)
        if key not in by_key:
            by_key[key] = real_epoch_batches(
                source,
                seed=config.seed,
                replication=member.replication,
                position=plan.position,
                n_steps=config.mdn.batches_per_epoch,
                batch_size=config.rehearsal.real_per_batch,
                seq_len=config.mdn.seq_len,
            )
    return stack_members([by_key[(m.replication, m.condition if agent else None)] for m in members])


def _save_exposure_params(
    loop: Loop, member: Member, exposure: int, state: GroupState, index: int
) -> None:
    """M's (and C's) parameters at the end of `exposure` (for the reconstruction grids, GIFs
    and the supplements' analysis); only replication 0 is kept. At an exposure boundary these
    are the just-frozen M*/C*; after the last epoch, the final M and C."""
    if member.replication != 0:
        return
    last = exposure == len(loop.schedules[member.replication]) - 1
    params = state.train.params if last else state.snapshot
    c_params = state.controller_snapshot
    if last and state.controller is not None:
        c_params = state.controller.params
    for folder, tree in (("exposure_params", params), ("exposure_controller", c_params)):
        if tree is None:
            continue
        try:
            save_checkpoint(
                loop.out / folder / member.condition,
                exposure,
                member_slice(tree, index),
                {"exposure": exposure},
            )
        except FileExistsError:  # saved before the run was interrupted
            pass


def _summarize_exposures(
    loop: Loop, members: Sequence[Member], plans: Sequence[MemberPlan], epoch: int, record: dict
) -> None:
    """One line per member whose exposure ended with this epoch: every task's test loss."""
    for member, plan, row in zip(members, plans, record["members"], strict=True):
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
