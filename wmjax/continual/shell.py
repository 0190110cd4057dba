"""The shell of the continual loop (design §5, §6): restore or initialise each group, loop over
its epochs, and do the loop's only I/O: logs, checkpoints, progress, the exposure parameters
the figures read, and C's phase in real envs. The maths is in `wmjax.continual.core`; what
each epoch does is `wmjax.continual.plan`.

A *member* is one (replication, condition) pair; members train in lockstep over the run's
global epochs in groups (`wmjax.continual.schedule.member_groups`). Per global epoch and group:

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
   stopping, epoch index): every checkpointed epoch's points are on disk (`wmjax.infra.tracking`).

Every random draw derives from (seed, replication, exposure, epoch, step, stream), so a resumed
run repeats exactly what the killed one would have done; a kill during C's phase resumes from
the epoch before (M's last epoch of the exposure is recomputed identically).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import ExperimentConfig
from wmjax.continual.core import (
    GroupState,
    LoopPrograms,
    early_stopping_update,
    member_slice,
    stack_members,
)
from wmjax.continual.epoch import Memory
from wmjax.continual.phases import RealData, train_controllers
from wmjax.continual.placement import LAYOUT_FILE, Placement, member_layout  # noqa: F401 (re-exported)
from wmjax.continual.plan import MemberPlan, member_mask, plan_epoch
from wmjax.continual.records import (
    check_divergence,
    check_logged,
    epoch_record,
    summarize_exposures,
)
from wmjax.continual.results import (
    CONTROLLER_SECONDS,
    EPOCH_LOG,
    EPOCH_SECONDS,
    REWARDS_LOG,
    collect_results,
    exposure_params_dir,
)
from wmjax.continual.schedule import Exposure, Member, schedules_for
from wmjax.continual.segments import fixed_test_segments, real_epoch_batches
from wmjax.continual.state import (
    empty_pools,
    initial_state,
    memory_weights,
    pool_keys,
    train_keys,
    untrained_losses,
)
from wmjax.data.latents import Latents
from wmjax.infra import distributed
from wmjax.infra.checkpoint import restore_latest_verified, save_checkpoint
from wmjax.infra.guards import check_stop
from wmjax.infra.io import (
    append_jsonl,
    repair_jsonl,
    verify_jsonl,
    write_json_atomic,
)
from wmjax.infra.progress import progress_bar
from wmjax.infra.rng import EpochStream, test_segments_seed
from wmjax.infra.tracking import Tracker, mdn_epoch_scalars
from wmjax.methods.variant import epoch_variant
from wmjax.world_model.batches import MDNBatch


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
    placement: Placement  # the devices of every group (`wmjax.continual.placement`)
    tracker: Tracker | None = None  # TensorBoard / W&B (`wmjax.infra.tracking`)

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
) -> list[dict] | None:
    """Run every member group of `programs.config` through the whole schedule in `out_dir`
    (resuming each from its last checkpoint) and return the per-replication results
    (`wmjax.continual.results.collect_results`). `vae_params` (V's trained parameters) are
    needed when the controller is enabled: C acts on V's encoding of the real frames. A
    `tracker` gets M's losses of every epoch and C's rewards of every exposure. In a run of
    several processes (`wmjax.infra.distributed`) each trains its own groups; process 0 returns
    the results once all have finished, the others None."""
    config = programs.config
    if config.a2c.enabled and vae_params is None:
        raise ValueError("a2c.enabled needs vae_params: C acts on V's latents of real frames")
    processes = distributed.current()
    out = Path(out_dir).absolute()
    out.mkdir(parents=True, exist_ok=True)
    if processes.is_main:
        for name in (EPOCH_LOG, REWARDS_LOG):
            repair_jsonl(out / name)
            verify_jsonl(out / name)  # a damaged record is found before any training
    placement, groups = member_layout(out, config, jax.local_devices(), processes)
    distributed.barrier("continual-start")  # the logs are repaired, the layout recorded
    loop = Loop(
        programs=programs,
        out=out,
        schedules=schedules_for(config),
        test_segments=placement.replicate(_test_segments(config, test_latents)),
        real_data=RealData(programs, train_latents, vae_params, log),
        vae_params=vae_params,
        log=log,
        progress=progress,
        placement=placement,
        tracker=tracker,
    )
    seconds: dict[str, list[float]] = {}
    controller: dict[str, list[float]] = {}
    for index, members in enumerate(groups):
        if processes.owns(index):
            times, c_times = run_group(loop, index, members, n_groups=len(groups))
            seconds.setdefault(members[0].method, []).extend(times)
            controller.setdefault(members[0].method, []).extend(c_times)
    _write_seconds(out, EPOCH_SECONDS, seconds, processes.index)
    if programs.controller is not None:
        _write_seconds(out, CONTROLLER_SECONDS, controller, processes.index)
    distributed.barrier("continual-done")
    if not processes.is_main:
        return None
    results = collect_results(out, config, loop.schedules)
    untrained = untrained_losses(programs, jax.device_get(loop.test_segments))
    for replication, losses in zip(results, untrained, strict=True):
        replication["untrained_loss"] = losses
    return results


def _write_seconds(out: Path, name: str, seconds: dict[str, list[float]], process: int) -> None:
    """Record this invocation's per-group-epoch times in file `name` (`EPOCH_SECONDS`,
    `CONTROLLER_SECONDS`) of process `process` (a resumed run only what it did)."""
    if seconds:
        write_json_atomic(out / name.format(process=process), seconds)


def _test_segments(config: ExperimentConfig, test_latents: dict[str, Latents]) -> MDNBatch:
    """Every task's fixed test segments, stacked over the tasks."""
    mdn = config.mdn
    return stack_members(
        [
            fixed_test_segments(
                test_latents[t],
                mdn.eval_segments,
                mdn.seq_len,
                test_segments_seed(mdn.eval_seed, j),
            )
            for j, t in enumerate(config.tasks)
        ]
    )


def run_group(
    loop: Loop, group_index: int, members: Sequence[Member], *, n_groups: int
) -> tuple[list[float], list[float]]:
    """Train `members` through every epoch, resuming from the group's last checkpoint; returns
    the wall seconds of each epoch it trained (C's phase included) and of C's phase in each."""
    config, placement = loop.config, loop.placement
    ckpt_dir = loop.out / "checkpoints" / f"group{group_index}"
    state = initial_state(loop.programs, members)
    start_epoch = 0
    restored = restore_latest_verified(ckpt_dir, state, warn=loop.log)  # None: no checkpoint
    if restored is not None:
        start_epoch, state, _ = restored
        check_logged(loop.out, group_index, start_epoch, ckpt_dir)
    if start_epoch >= loop.total_epochs:
        return [], []
    state = placement.place(state)
    pools = placement.place(empty_pools(config, members))
    on_demand = config.rehearsal.generation == "on_demand"
    bar = progress_bar(
        loop.total_epochs,
        f"M group {group_index + 1}/{n_groups}",
        enabled=loop.progress,
        unit="epoch",
        initial=start_epoch,
    )
    times, c_times = [], []
    try:
        for epoch in range(start_epoch, loop.total_epochs):
            started = time.perf_counter()
            plans = plan_epoch(
                loop.schedules, members, epoch, first_epoch=start_epoch, on_demand=on_demand
            )
            state, pools, record, c_seconds = _run_epoch(
                loop, group_index, epoch, members, plans, state, pools
            )
            _checkpoint_epoch(loop, ckpt_dir, epoch, members, state)
            times.append(time.perf_counter() - started)
            c_times.append(c_seconds)
            check_stop()  # a safe point: this epoch is checkpointed
            bar.update(1)
            shown = record["members"][0]["train_loss"]
            bar.set_postfix(loss="stopped" if shown is None else f"{shown:.3f}")
            summarize_exposures(loop, members, plans, epoch, record)
    finally:
        bar.close()
    for i, member in enumerate(members):  # the final parameters, for the figures
        _save_exposure_params(loop, member, len(loop.schedules[member.replication]) - 1, state, i)
    return times, c_times


def _run_epoch(
    loop: Loop,
    group_index: int,
    epoch: int,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    state: GroupState,
    pools: Any,
) -> tuple[GroupState, Any, dict, float]:
    """One global epoch of the group, up to its checkpoint (steps 1 to 4 of the module
    docstring); returns the state, the pools, the epoch's log record and the wall seconds of
    C's phase in it."""
    programs = loop.programs
    state, pools = _begin_epoch(loop, members, plans, state, pools)
    state, record = _train_and_score(loop, group_index, epoch, members, plans, state, pools)
    check_divergence(loop, members, epoch, state, record)
    append_jsonl(loop.out / EPOCH_LOG, record)
    if loop.tracker is not None:
        loop.tracker.scalars(mdn_epoch_scalars(record, loop.config.tasks), epoch, axis="M/epoch")
    started = time.perf_counter()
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
    return state, pools, record, time.perf_counter() - started


def _checkpoint_epoch(
    loop: Loop, ckpt_dir: Path, epoch: int, members: Sequence[Member], state: GroupState
) -> None:
    """Flush the tracker, then checkpoint the group after `epoch` (step 5 of the module
    docstring): a resumed run skips the flushed points."""
    if loop.tracker is not None:
        loop.tracker.flush()
    save_checkpoint(
        ckpt_dir,
        epoch + 1,
        state,
        {"epoch": epoch + 1, "members": [m.name for m in members]},
        max_to_keep=2,
    )


def _begin_epoch(
    loop: Loop,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    state: GroupState,
    pools: Any,
) -> tuple[GroupState, Any]:
    """Freeze M*/C* and restart early stopping where the plan says so (saving the frozen
    parameters as the previous exposure's), then regenerate the pools that need it, on each
    device for its own members."""
    programs, placement = loop.programs, loop.placement
    freezes = member_mask(plans, "freezes")
    method = members[0].spec  # one penalty method per group (`ExperimentConfig` checks it)
    penalty = method.penalty_for(loop.config.baselines)
    state = programs.begin_epoch(  # elementwise: one call over every device
        state, jnp.asarray(freezes), jnp.asarray(member_mask(plans, "new_exposure")), penalty
    )
    state = placement.place(state)  # XLA may return a leaf replicated: keep members apart
    for i in np.flatnonzero(freezes):
        _save_exposure_params(loop, members[i], plans[i].position.exposure - 1, state, int(i))
    regenerates = member_mask(plans, "regenerates")
    if regenerates.any():

        def one(d, snapshot, c_snapshot, keys, regenerate, old, _):
            if not regenerates[placement.shard_range(d)].any():
                return old
            return programs.make_pools(snapshot, c_snapshot, keys, regenerate, old)

        pools = placement.map(
            one,
            state.snapshot,
            state.controller_snapshot,
            pool_keys(loop.config, members, plans),
            regenerates,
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
    """One epoch of M for the group's active members (early-stopped ones and padding keep
    their state), every member's test loss, early stopping's update; returns the state and
    the log record (of the real members). Each device runs its own members' program: the
    variant of their method at this epoch (`wmjax.methods.variant.epoch_variant`), the test
    loss alone when none trains."""
    config = loop.config
    padding = np.array([m.padding for m in members])
    active = ~np.asarray(state.stopping.stopped) & ~padding
    memory = Memory(state.snapshot, state.reservoir, state.penalty_state)
    train, memory, losses, scores = loop.placement.map(
        _device_epoch(loop, members, plans, active),
        state.train,
        memory,
        _real_batches(loop, members, plans, state) if active.any() else None,
        pools,
        memory_weights(config, members, plans),
        train_keys(config, members, plans),
        # the reservoir's keys, only where a member records (no key work on other groups)
        train_keys(config, members, plans, EpochStream.RESERVOIR)
        if any(m.spec.has_reservoir for m in members)
        else None,
        active,
        shared=loop.test_segments,
    )
    losses, scores = jax.device_get((losses, scores))
    stopping = _update_stopping(loop, plans, state.stopping, scores, active)
    record = epoch_record(group_index, epoch, members, plans, active, losses, scores)
    state = state._replace(
        train=train,
        reservoir=memory.reservoir,
        penalty_state=memory.penalty_state,
        stopping=stopping,
    )
    return state, record


def _device_epoch(
    loop: Loop, members: Sequence[Member], plans: Sequence[MemberPlan], active: np.ndarray
) -> Callable[..., tuple[Any, Memory, jax.Array, dict]]:
    """What `placement.map` runs on device d in `_train_and_score`: the compiled epoch of the
    variant of its members' method at this epoch, or their test loss alone (and zero train
    losses) when none of them trains."""
    programs, placement = loop.programs, loop.placement
    remembers = member_mask(plans, "remembers")
    n_steps = loop.config.mdn.batches_per_epoch

    def one(d, train, memory, real, pools, weights, keys, record_keys, active_d, segments):
        rows = placement.shard_range(d)
        if not active[rows].any():
            losses = jax.device_put(
                np.zeros((len(rows), n_steps), np.float32), placement.devices[d]
            )
            return train, memory, losses, programs.score(train.params, segments)
        variant = epoch_variant(
            [members[i].spec for i in rows], remembers[rows], loop.config.baselines
        )
        return programs.train_and_score[variant](
            train,
            memory,
            real,
            pools if variant.reads_pool else None,
            weights,
            keys,
            record_keys if variant.fills_reservoir else None,
            active_d,
            segments,
        )

    return one


def _update_stopping(
    loop: Loop, plans: Sequence[MemberPlan], stopping: Any, scores: dict, active: np.ndarray
) -> Any:
    """Early stopping after the epoch, on each member's test loss of its current task
    (unchanged when `schedule.early_stopping` is off)."""
    config = loop.config
    if not config.schedule.early_stopping:
        return stopping
    current = np.array(
        [scores["loss"][i][config.tasks.index(p.position.task)] for i, p in enumerate(plans)]
    )
    stopping = early_stopping_update(stopping, current, active, config.schedule.early_stopping)
    return loop.placement.place(stopping)


def _real_batches(
    loop: Loop, members: Sequence[Member], plans: Sequence[MemberPlan], state: GroupState
) -> MDNBatch:
    """The epoch's real segments of every member (S, B, T, ...) stacked over members; the
    methods of a replication share them, except on agent data and for a joint method (every
    task's data)."""
    config = loop.config
    agent = config.rehearsal.data_mode == "agent"
    sources = loop.real_data.sources(members, plans, state)

    def key_of(member: Member) -> tuple:
        return (member.replication, member.method if agent or member.spec.joint else None)

    by_key: dict[Any, MDNBatch] = {}
    for member, plan, source in zip(members, plans, sources, strict=True):
        key = key_of(member)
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
    return stack_members([by_key[key_of(m)] for m in members])


def _save_exposure_params(
    loop: Loop, member: Member, exposure: int, state: GroupState, index: int
) -> None:
    """M's (and C's) parameters at the end of `exposure` (for the reconstruction grids, GIFs
    and the supplements' analysis); replication 0's, or every replication's where
    `analysis.exposure_params` says so (`exposure_params_dir`). At an exposure boundary these
    are the just-frozen M*/C*; after the last epoch, the final M and C."""
    every = loop.config.analysis.exposure_params == "every"
    if member.padding or (member.replication != 0 and not every):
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
                exposure_params_dir(loop.out, member.replication, member.method, folder),
                exposure,
                member_slice(tree, index),
                {"exposure": exposure},
            )
        except FileExistsError:  # saved before the run was interrupted
            pass
