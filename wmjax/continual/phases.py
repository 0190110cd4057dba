"""The host-side phases of an exposure, which step real emulators: C's training at the end of
every exposure (design §4, §6), and with `rehearsal.data_mode = 'agent'` the real rollouts M*/C*
play for M after the first exposure (`wmjax.continual.agent_data`).

C's phase, per member whose exposure ends with the epoch: train C on the exposure's task in
real envs (`wmjax.controller.train_controller`), acting on V's z and the just-trained M's h;
with rehearsal (after the first exposure) C also distills from C* on the exposure's
pseudo-samples, which M*/C* generated (the very rollouts M rehearsed on: the same key
regenerates them, so the pool is never stored twice); so does the noise control, from its
untrained M*/C*, and real replay on segments of its reservoir as the exposure leaves it (M*'s h,
C*'s logits: `wmjax.methods.replay.replay_teacher`). The penalty methods' C adds the pull
toward C* to its A2C loss instead (`ControllerPenalty`, with the method's penalty and its own
state of C: EWC's Fisher of C's loss, SI's path integral, MAS's output sensitivities; L2 with
F = 1), with the strength λ of M's. Env seeds and action draws come from (seed,
replication, exposure) alone, so the methods stay paired.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np

from wmjax.continual.agent_data import collect_agent_latents
from wmjax.continual.core import GroupState, LoopPrograms, member_slice, set_member
from wmjax.continual.plan import MemberPlan
from wmjax.continual.results import REWARDS_LOG, read_rewards
from wmjax.continual.schedule import Member
from wmjax.continual.state import pseudo_samples, replayed_samples
from wmjax.controller import ControllerPenalty, train_controller
from wmjax.controller.reward import median_reward_windows
from wmjax.data.latents import Latents, concat_latents
from wmjax.infra.guards import Diverged
from wmjax.infra.io import append_jsonl
from wmjax.infra.rng import ExposureStream, exposure_seed
from wmjax.infra.tracking import Tracker, controller_episode_scalars, controller_window_scalars
from wmjax.methods import method_strength
from wmjax.world_model.encode import encode_dataset


def train_controllers(
    programs: LoopPrograms,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    state: GroupState,
    *,
    vae_params: Any,
    out: Path,
    n_exposures: Callable[[Member], int],
    log: Callable[[str], None],
    progress: bool,
    tracker: Tracker | None = None,
) -> GroupState:
    """C's phase for every member whose exposure ends with this epoch (module docstring);
    appends each exposure's episodes and reward windows to `out/rewards.jsonl` (and writes them
    to `tracker`, which the shell flushes before the epoch's checkpoint)."""
    config, controller = programs.config, state.controller
    for i, (member, plan) in enumerate(zip(members, plans, strict=True)):
        if not plan.ends_exposure or member.padding:
            continue
        pos = plan.position
        pseudo = _teacher_samples(programs, member, plan, state, i)
        penalty = _controller_penalty(programs, member, plan, state, i)
        try:
            c_state, episodes = train_controller(
                programs.controller,
                member_slice(controller, i),
                pos.task,
                vae_params,
                member_slice(state.train.params, i),
                seed=exposure_seed(
                    config.seed, member.replication, pos.exposure, ExposureStream.CONTROLLER
                ),
                pseudo_samples=pseudo,
                penalty=penalty,
                progress=progress,
            )
        except Diverged as error:
            raise Diverged(f"{error} (member {member.name}, exposure {pos.exposure + 1})") from None
        controller = set_member(controller, i, c_state)
        entry = reward_entry(programs, member, plan, episodes)
        append_jsonl(out / REWARDS_LOG, entry)
        if tracker is not None:
            track_exposure(tracker, entry, out, config.a2c.frames_per_exposure)
        medians = np.asarray(entry["median_raw_score"], float)
        shown = f"{np.nanmedian(medians):.0f}" if np.isfinite(medians).any() else "n/a"
        log(
            f"[C] {member.name} exposure {pos.exposure + 1}/{n_exposures(member)} {pos.task}: "
            f"{config.a2c.frames_per_exposure:,} frames, {len(episodes.frame)} episodes, "
            f"median raw score {shown}"
            + (" (distilled from C*)" if pseudo is not None else "")
            + (" (penalty toward C*)" if penalty is not None and plan.remembers else "")
        )
    return state._replace(controller=controller)


def _teacher_samples(
    programs: LoopPrograms, member: Member, plan: MemberPlan, state: GroupState, index: int
) -> Any:
    """What member `index`'s C distils from C* on at the end of this exposure (module
    docstring): M*/C*'s rollouts for the pool methods, reservoir segments for real replay;
    None before the method keeps anything, and for the other methods."""
    method = member.spec
    if not plan.rehearses or not method.rehearses:
        return None
    snapshot = member_slice(state.snapshot, index)
    teacher = member_slice(state.controller_snapshot, index)
    pos = plan.position
    if method.has_pool:  # the very rollouts M rehearsed on in this exposure
        return pseudo_samples(programs, snapshot, member.replication, pos.exposure, 0, teacher)
    reservoir = member_slice(state.reservoir, index)  # a replay method's
    return replayed_samples(
        programs, reservoir, snapshot, teacher, member.replication, pos.exposure
    )


def _controller_penalty(
    programs: LoopPrograms, member: Member, plan: MemberPlan, state: GroupState, index: int
) -> ControllerPenalty | None:
    """The pull toward C* on member `index`'s A2C loss for the penalty methods, None for the
    others: in every exposure where the penalty `accumulates_from_start` (EWC's Fisher of C's
    loss, SI's path integral, MAS's sensitivities gather from the first on, and are 0 until the
    first boundary, as M's), else (L2) once C* is a trained C (as M's)."""
    penalty = member.spec.penalty_for(programs.config.baselines)
    if penalty is None or not (plan.remembers or penalty.accumulates_from_start):
        return None
    strength = method_strength(member.method, programs.config.baselines)
    anchor = member_slice(state.controller_snapshot, index)
    return ControllerPenalty(anchor, jnp.asarray(strength, jnp.float32), penalty)


def reward_entry(programs: LoopPrograms, member: Member, plan: MemberPlan, episodes) -> dict:
    """The `rewards.jsonl` record of one member's exposure: its episodes and median windows."""
    a2c = programs.config.a2c
    windows = median_reward_windows(episodes, a2c.reward_window, a2c.frames_per_exposure)
    return {
        "replication": member.replication,
        "condition": member.method,
        "exposure": plan.position.exposure,
        "task": plan.position.task,
        "end_frame": windows.end_frame.tolist(),
        "median_raw_score": windows.median_raw_score.tolist(),
        "median_clipped_return": windows.median_clipped_return.tolist(),
        "n_episodes": windows.n_episodes.tolist(),
        "episodes": episodes.to_dict(),
    }


def episodes_before(rewards: dict[tuple[int, str, int], dict], entry: dict) -> int:
    """How many episodes the member of `entry` finished in its exposures before entry's, from
    `rewards` (`read_rewards`): the number of its first episode over the run."""
    return sum(
        len(earlier["episodes"]["frame"])
        for (replication, condition, exposure), earlier in rewards.items()
        if (replication, condition) == (entry["replication"], entry["condition"])
        and exposure < entry["exposure"]
    )


def track_exposure(tracker: Tracker, entry: dict, out: Path, frames_per_exposure: int) -> None:
    """C's reward windows (at C's frame in the run) and episodes (numbered over the member's
    run, counting its earlier exposures' episodes in `out/rewards.jsonl`) of one exposure."""
    for step, values in controller_window_scalars(entry, frames_per_exposure):
        tracker.scalars(values, step, axis="C/frame")
    first_episode = episodes_before(read_rewards(out), entry)
    for step, values in controller_episode_scalars(entry, first_episode):
        tracker.scalars(values, step, axis="C/episode")


class RealData:
    """The real data M trains on per member and epoch: the task's stored random rollouts, or
    (data_mode 'agent', after the first exposure) rollouts M*/C* play in the task, collected
    once per exposure and member and kept while that exposure lasts; a `joint` method's are
    every task's stored rollouts at once, whatever the epoch."""

    def __init__(
        self,
        programs: LoopPrograms,
        train_latents: dict[str, Latents],
        vae_params: Any,
        log: Callable[[str], None],
    ) -> None:
        self.programs = programs
        self.train_latents = train_latents
        self.vae_params = vae_params
        self.log = log
        self._played: dict[tuple[str, int], Latents] = {}
        self._every_task: Latents | None = None

    def sources(
        self, members: Sequence[Member], plans: Sequence[MemberPlan], state: GroupState
    ) -> list[Latents]:
        """One Latents per member for this epoch."""
        return [
            self._source(m, p, state, i)
            for i, (m, p) in enumerate(zip(members, plans, strict=True))
        ]

    def _source(self, member: Member, plan: MemberPlan, state: GroupState, index: int) -> Latents:
        config, pos = self.programs.config, plan.position
        if member.spec.joint:
            if self._every_task is None:
                self._every_task = concat_latents([self.train_latents[t] for t in config.tasks])
            return self._every_task
        if config.rehearsal.data_mode != "agent" or pos.exposure == 0:
            return self.train_latents[pos.task]
        name = Member(member.replication, member.method).name  # a padding copy shares it
        key = (name, pos.exposure)
        if key not in self._played:
            # one exposure's data per member at a time
            self._played = {k: v for k, v in self._played.items() if k[0] != name}
            self._played[key] = collect_agent_latents(
                self.programs.controller,
                pos.task,
                controller_params=member_slice(state.controller_snapshot, index),
                vae_params=self.vae_params,
                mdn_params=member_slice(state.snapshot, index),
                encode=self._encode_frames,
                n_rollouts=config.rehearsal.agent_rollouts,
                min_len=max(config.data.min_len, config.mdn.seq_len),
                max_len=config.data.max_len,
                seed=exposure_seed(
                    config.seed, member.replication, pos.exposure, ExposureStream.AGENT_DATA
                ),
                n_envs=config.a2c.n_envs,
            )
            self.log(
                f"[data] {member.name} exposure {pos.exposure + 1} {pos.task}: "
                f"{config.rehearsal.agent_rollouts} rollouts played by M*/C*"
            )
        return self._played[key]

    def _encode_frames(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        config = self.programs.config
        return next(
            encode_dataset(
                self.vae_params,
                [frames],
                model=self.programs.vae_model,
                batch_size=min(config.vae.encode_batch, 256),
                encoder=self.programs.vae_encoder,
            )
        )
