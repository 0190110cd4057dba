"""C's host env loop (SPEC §4): one exposure of A2C (with distillation from C*) in real envs,
driving a `ControllerTrainer`'s compiled programs, and the random-policy baseline.

Real env semantics (`wmjax.data.envs.VectorAtari`, next-step autoreset): the step after an episode
end only resets that env (its action is ignored). Such steps are stored with mask 0 and are in
no loss; the frame they return starts the new episode, so the LSTM carry is zeroed before it.
An episode ends at game over (SPEC §1) or at `max_episode_steps`; both cut the returns (no
bootstrap at a time limit, as in the DeepRL reference). The bootstrap value V(s_n) of a rollout
comes from one more `act` call on the frame after its last step, with the same (pre-update)
parameters; its carry is kept and its features [z_n, h_n] become the next rollout's first step,
where `make_policy_fn` (C and the action draw only) samples a_n with the updated parameters. So
every frame goes through V and M exactly once and the rollouts stay exactly on-policy (DeepRL,
baselines and purejaxrl instead re-run the whole network on s_n, here +20% of V's work).

Env groups (`a2c.env_groups` = G) [decision]: the N envs are G vector envs of consecutive envs
(reset seeds as for one: `env_seeds(seed, N)` split), and each step runs group by group: receive
group g's previous step, act on it, send its actions, so group g's emulators step in their C++
threads while C acts on the groups after it (double-buffered sampling, as in Sample Factory or
envpool's async mode). Each group acts with its own LSTM carries and its own key (split from the
exposure's); G = 1 is the plain lockstep loop, bit for bit. Only the order in which the
emulators are stepped changes: every env still takes its step t with the actions of the same
parameters, the rollout is the same (n, N) block in env order and the update the same
synchronous A2C step over all N envs (so is the bootstrap, per group).

Acting inside XLA (`a2c.acting = "xla"`) [decision]: each rollout and its update are one jitted
program (`wmjax.controller.programs.make_xla_rollout_fn`) that steps the envs through ale-py's
XLA env step; the same rollout, computed in another order (C's draw, the env step, then V and M
on the returned frame), and the host reads each step's rewards and episode ends back for the
episode log.

Frames: a frame is one agent step of one env (SPEC §4), reset steps included; an exposure runs
ceil(frames / (N·n)) rollouts of N envs × n steps. Frame indices in the episode log count from
the exposure's start.

Distillation [decision]: for every `distill_every` real frames, after the rollout that completes
them, one phase of ≈ `distill_frames` simulated frames: round(distill_frames / (B·S))
minibatches (at least 1) of B = 16 pseudo-rollouts × S steps (16 × 32 = 512 frames, the
simulated half of M's rehearsal batch, SPEC §5), each drawn uniformly without replacement from
the exposure's pool; the loss is `controller_distillation_loss` (masked KL to softmax(π*/τ)),
on its own RMSprop statistics (`wmjax.controller.a2c`).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import EnvConfig
from wmjax.controller.a2c import (
    MAX_EPISODE_STEPS,
    A2CRollout,
    ActorCarry,
    ActOutputs,
    ControllerState,
    EpisodeLog,
    distill_pool,
    env_seeds,
)
from wmjax.controller.programs import ControllerTrainer
from wmjax.data.envs import StepResult, VectorAtari, clip_reward, random_policy_actions
from wmjax.infra.guards import Diverged, all_finite, check_stop
from wmjax.infra.progress import progress_bar
from wmjax.models.mdn_rnn import zero_carry

_PROGRESS_EVERY = 25  # rollouts between progress-bar refreshes


# ---- episodes ----------------------------------------------------------------------------------


class _EpisodeTracker:
    """Host-side running sums per env; records an episode at game over or time limit."""

    def __init__(self, n_envs: int) -> None:
        self.raw = np.zeros(n_envs)
        self.clipped = np.zeros(n_envs)
        self.length = np.zeros(n_envs, np.int64)
        self.records: list[tuple[int, float, float, int]] = []

    def update(self, result: StepResult, frame: int) -> None:
        self.raw += result.raw_reward  # 0 at reset steps
        self.clipped += result.reward
        self.length += ~result.is_reset_step
        for env in np.flatnonzero(result.terminated | result.truncated):
            self.records.append(
                (frame, float(self.raw[env]), float(self.clipped[env]), int(self.length[env]))
            )
            self.raw[env] = self.clipped[env] = 0.0
            self.length[env] = 0

    def log(self) -> EpisodeLog:
        columns = list(zip(*self.records, strict=True)) if self.records else [(), (), (), ()]
        dtypes = (np.int64, np.float64, np.float64, np.int64)
        return EpisodeLog(*(np.asarray(c, d) for c, d in zip(columns, dtypes, strict=True)))

    def recent_median(self, since_frame: int) -> float:
        """Median raw score of the episodes ending after `since_frame` (NaN if none)."""
        scores = [raw for frame, raw, _, _ in self.records if frame > since_frame]
        return float(np.median(scores)) if scores else float("nan")


# ---- env groups ------------------------------------------------------------------------------


def env_groups(n_envs: int, n_groups: int) -> list[slice]:
    """The envs 0..n_envs-1 as `n_groups` consecutive slices, sizes differing by at most one."""
    if not 1 <= n_groups <= n_envs:
        raise ValueError(f"n_groups must be in 1..{n_envs}, got {n_groups}")
    bounds = [round(i * n_envs / n_groups) for i in range(n_groups + 1)]
    return [slice(lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True)]


def _joined(parts: list[Any]) -> Any:
    """The groups' parts of one step along the env axis (arrays or `StepResult`s)."""
    if len(parts) == 1:
        return parts[0]
    if isinstance(parts[0], StepResult):
        return StepResult(*(np.concatenate(field) for field in zip(*parts, strict=True)))
    return jnp.concatenate(parts)


# ---- the exposure loop -------------------------------------------------------------------------


def train_controller(
    trainer: ControllerTrainer,
    state: ControllerState,
    task: str,
    vae_params: Any,
    mdn_params: Any,
    *,
    seed: int,
    pseudo_samples: Any | None = None,
    frames: int | None = None,
    progress: bool = True,
) -> tuple[ControllerState, EpisodeLog]:
    """One exposure of C to `task`: A2C over `a2c.n_envs` fresh `VectorAtari` envs for
    ceil(frames / (N·n)) rollouts of n = a2c.n_steps steps, with V (`vae_params`) and M
    (`mdn_params`) frozen. With `pseudo_samples` (Rollouts of M*/C*), a distillation phase
    follows every `a2c.distill_every` real frames (module docstring); they must come from a
    snapshot with C* (without one their policy_logits are zeros, a uniform teacher).

    `seed` fixes everything random here: the envs' reset seeds, action sampling and
    distillation minibatches (same state and seed → the same episode log). Returns the new
    state and the exposure's `EpisodeLog`. The progress bar shows frames, frames/s and the
    median raw score of the episodes that ended in the last `a2c.reward_window` frames."""
    a2c = trainer.a2c
    n_envs, n_steps = a2c.n_envs, a2c.n_steps
    frames = a2c.frames_per_exposure if frames is None else frames
    rollout_frames = n_envs * n_steps
    n_rollouts = max(1, math.ceil(frames / rollout_frames))

    act_key, distill_key = jax.random.split(jax.random.key(seed))
    pool = distill_pool(pseudo_samples) if pseudo_samples is not None else None
    if pool is not None:
        n_minibatches = trainer.distill_minibatches(pool.z.shape[1])

    tracker = _EpisodeTracker(n_envs)
    bar = progress_bar(
        n_rollouts * rollout_frames,
        f"C {task}",
        enabled=progress,
        unit="frame",
        leave=False,
        unit_scale=True,
    )
    frames_since_distill = distill_phases = 0
    next_check = a2c.reward_window
    acting = _xla_acting if a2c.acting == "xla" else _host_acting
    with acting(trainer, task, seed, act_key, vae_params, mdn_params, tracker) as rollout_step:
        for rollout_index in range(n_rollouts):
            state = rollout_step(state)  # n steps of the envs and one A2C update
            frame = (rollout_index + 1) * rollout_frames

            # ---- distillation from C* every distill_every real frames
            frames_since_distill += rollout_frames
            if pool is not None and frames_since_distill >= a2c.distill_every:
                frames_since_distill -= a2c.distill_every
                keys = jax.random.split(
                    jax.random.fold_in(distill_key, distill_phases), n_minibatches
                )
                state, _ = trainer.distill_step(state, pool, keys)
                distill_phases += 1

            check_stop()  # C's phase restarts from the epoch's checkpoint: any rollout is safe
            if frame >= next_check or rollout_index + 1 == n_rollouts:  # once per reward window
                next_check += a2c.reward_window
                if not all_finite(state.params):
                    raise Diverged(
                        f"C diverged: task {task}, frame {frame:,} of the exposure: non-finite "
                        "parameters"
                    )
            if progress and (
                (rollout_index + 1) % _PROGRESS_EVERY == 0 or rollout_index + 1 == n_rollouts
            ):
                bar.set_postfix(
                    median_score=f"{tracker.recent_median(frame - a2c.reward_window):.0f}",
                    episodes=len(tracker.records),
                )
                bar.update(frame - bar.n)
    bar.close()
    return state, tracker.log()


RolloutStep = Callable[[ControllerState], ControllerState]


@contextlib.contextmanager
def _host_acting(
    trainer: ControllerTrainer,
    task: str,
    seed: int,
    key: jax.Array,
    vae_params: Any,
    mdn_params: Any,
    tracker: _EpisodeTracker,
) -> Iterator[RolloutStep]:
    """`a2c.acting = "host"`: the envs stepped from Python, one jitted `act` per step and env
    group (`a2c.env_groups`, module docstring); yields `rollout_step(state) -> state`, one
    rollout and its A2C update."""
    a2c = trainer.a2c
    n_envs, n_steps = a2c.n_envs, a2c.n_steps
    groups = env_groups(n_envs, a2c.env_groups)
    group_keys = [key] if len(groups) == 1 else list(jax.random.split(key, len(groups)))
    sizes = [g.stop - g.start for g in groups]
    hidden = trainer.mdn_model.hidden_size
    carries = [
        ActorCarry(zero_carry((n,), hidden), k) for n, k in zip(sizes, group_keys, strict=True)
    ]
    seeds = env_seeds(seed, n_envs)
    frame = 0
    with contextlib.ExitStack() as stack:
        envs = [
            stack.enter_context(
                VectorAtari(
                    task, n, env_config=trainer.env_config, max_steps=trainer.max_episode_steps
                )
            )
            for n in sizes
        ]
        obs = [env.reset(seeds[g]) for env, g in zip(envs, groups, strict=True)]
        episode_start = [np.ones(n, bool) for n in sizes]
        rewards = np.zeros((n_steps, n_envs), np.float32)
        dones = np.zeros((n_steps, n_envs), np.float32)
        mask = np.zeros((n_steps, n_envs), np.float32)
        observed: list[ActOutputs | None] = [None] * len(groups)
        pending: list[StepResult | None] = [None] * len(groups)  # a step's results so far

        def receive(g: int, t: int) -> None:
            """Group g's step t from its emulators; once every group has it, step t is logged."""
            nonlocal frame
            result = envs[g].recv()
            rows = groups[g]
            rewards[t, rows] = result.reward
            dones[t, rows] = result.terminated | result.truncated
            mask[t, rows] = ~result.is_reset_step
            obs[g], episode_start[g] = result.obs, result.is_reset_step
            pending[g] = result
            if g == len(groups) - 1:
                frame += n_envs
                tracker.update(_joined(pending), frame)

        def rollout_step(state: ControllerState) -> ControllerState:
            # ---- act for n steps, storing [z_t, h_t] of each step. Group g's step t is sent to
            # its emulators as soon as C has acted on it, and received just before C acts on
            # g's step t+1: meanwhile C acts on the other groups (module docstring).
            features_z, features_h, actions = [], [], []
            for t in range(n_steps):
                step_z, step_h, step_actions = [], [], []
                for g in range(len(groups)):
                    if t > 0:
                        receive(g, t - 1)
                    if t == 0 and observed[g] is not None:  # s_0 went through V and M already
                        outputs, carries[g] = trainer.policy(
                            state.params, observed[g].z, observed[g].h, carries[g]
                        )
                    else:
                        outputs, carries[g] = trainer.act(
                            state.params,
                            vae_params,
                            mdn_params,
                            carries[g],
                            obs[g],
                            episode_start[g],
                        )
                    envs[g].send(np.asarray(outputs.actions))
                    step_z.append(outputs.z)
                    step_h.append(outputs.h)
                    step_actions.append(outputs.actions)
                features_z.append(_joined(step_z))
                features_h.append(_joined(step_h))
                actions.append(_joined(step_actions))
            # ---- bootstrap V(s_n) with the same parameters; s_n's features start the next rollout
            for g in range(len(groups)):
                receive(g, n_steps - 1)
                observed[g], carries[g] = trainer.act(
                    state.params, vae_params, mdn_params, carries[g], obs[g], episode_start[g]
                )
            rollout = A2CRollout(
                jnp.stack(features_z),
                jnp.stack(features_h),
                jnp.stack(actions),
                rewards.copy(),
                dones.copy(),
                mask.copy(),
                _joined([o.value for o in observed]),
            )
            state, _ = trainer.a2c_step(state, rollout)
            return state

        yield rollout_step


@contextlib.contextmanager
def _xla_acting(
    trainer: ControllerTrainer,
    task: str,
    seed: int,
    key: jax.Array,
    vae_params: Any,
    mdn_params: Any,
    tracker: _EpisodeTracker,
) -> Iterator[RolloutStep]:
    """`a2c.acting = "xla"`: each rollout and its update one jitted program
    (`make_xla_rollout_fn`), stepping the envs from inside XLA; the host reads each step's
    rewards and episode ends back for the episode log (module docstring)."""
    n_envs = trainer.a2c.n_envs
    with VectorAtari(
        task, n_envs, env_config=trainer.env_config, max_steps=trainer.max_episode_steps
    ) as env:
        frames = env.reset(env_seeds(seed, n_envs))
        acting = trainer.xla_start(vae_params, mdn_params, env.xla_handle(), frames, key)
        frame = 0

        def rollout_step(state: ControllerState) -> ControllerState:
            nonlocal acting, frame
            state, acting, _, log = trainer.xla_rollout(state, vae_params, mdn_params, acting)
            raw, terminated, truncated, reset = jax.device_get(log)
            for t in range(raw.shape[0]):
                frame += n_envs
                step = StepResult(
                    obs=None,
                    raw_reward=raw[t],
                    reward=clip_reward(raw[t]),
                    terminated=terminated[t],
                    truncated=truncated[t],
                    lives=None,
                    is_reset_step=reset[t],
                )
                tracker.update(step, frame)
            return state

        yield rollout_step


# ---- baseline ----------------------------------------------------------------------------------


def random_policy_episodes(
    task: str,
    frames: int,
    *,
    n_envs: int,
    seed: int,
    repeat_prob: float = 0.5,
    env_config: EnvConfig = EnvConfig(),
    max_episode_steps: int = MAX_EPISODE_STEPS,
) -> EpisodeLog:
    """The episode log of SPEC §1's random data policy on `n_envs` envs of `task` for
    ceil(frames / n_envs) vector steps, counted as C's training counts frames (the yardstick
    of C's learning: same envs, same frames)."""
    rng = np.random.default_rng(seed)
    tracker = _EpisodeTracker(n_envs)
    previous = np.full(n_envs, -1, np.int32)
    with VectorAtari(task, n_envs, env_config=env_config, max_steps=max_episode_steps) as env:
        env.reset(env_seeds(seed, n_envs))
        for step in range(math.ceil(frames / n_envs)):
            actions = random_policy_actions(rng, previous, repeat_prob, env_config.n_actions)
            result = env.step(actions)
            tracker.update(result, (step + 1) * n_envs)
            previous = np.where(result.is_reset_step, -1, actions).astype(np.int32)
    return tracker.log()
