"""C's host env loop (design §4): one exposure of A2C (with distillation from C*) in real envs,
driving a `ControllerTrainer`'s compiled programs, and the random-policy baseline.

Real env semantics (`wmjax.data.envs.VectorAtari`, next-step autoreset): the step after an episode
end only resets that env (its action is ignored). Such steps are stored with mask 0 and are in
no loss; the frame they return starts the new episode, so the LSTM carry is zeroed before it.
An episode ends at game over (design §1) or at `max_episode_steps`; both cut the returns (no
bootstrap at a time limit, as in the DeepRL reference). The bootstrap value V(s_n) of a rollout
comes from one more `act` call on the frame after its last step, with the same (pre-update)
parameters; its carry is kept and its features [z_n, h_n] become the next rollout's first step,
where `make_policy_fn` (C and the action draw only) samples a_n with the updated parameters. So
every frame goes through V and M exactly once and the rollouts stay exactly on-policy (DeepRL,
baselines and purejaxrl instead re-run the whole network on s_n, V and M included).

Env groups (`a2c.env_groups` = G) (choice): the N envs are G vector envs of consecutive envs
(reset seeds as for one: `env_seeds(seed, N)` split), and each step runs group by group: receive
group g's previous step, act on it, send its actions, so group g's emulators step in their C++
threads while C acts on the groups after it (double-buffered sampling, as in Sample Factory or
envpool's async mode). Each group acts with its own LSTM carries and its own key (split from the
exposure's); G = 1 is the plain lockstep loop, bit for bit. Only the order in which the
emulators are stepped changes: every env still takes its step t with the actions of the same
parameters, the rollout is the same (n, N) block in env order and the update the same
synchronous A2C step over all N envs (so is the bootstrap, per group).

Acting inside XLA (`a2c.acting = "xla"`) (choice): each rollout and its update are one jitted
program (`wmjax.controller.programs.make_xla_rollout_fn`) that steps the envs through ale-py's
XLA env step; the same rollout, computed in another order (C's draw, the env step, then V and M
on the returned frame), and the host reads each step's rewards and episode ends back for the
episode log.

Frames: a frame is one agent step of one env (design §4), reset steps included; an exposure runs
ceil(frames / (N·n)) rollouts of N envs × n steps. Frame indices in the episode log count from
the exposure's start.

Distillation (choice): for every `distill_every` real frames, after the rollout that completes
them, one phase of ≈ `distill_frames` simulated frames: round(distill_frames / (B·S))
minibatches (at least 1) of B = 16 pseudo-rollouts × S steps (16 × 32 = 512 frames, the
simulated half of M's rehearsal batch, design §5), each drawn uniformly without replacement from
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
    ControllerPenalty,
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


class _Distillation:
    """The exposure's distillation phases from C*: one after each rollout that completes
    another `a2c.distill_every` real frames (none without pseudo-samples)."""

    def __init__(self, trainer: ControllerTrainer, pseudo_samples: Any | None, key: jax.Array):
        self.trainer, self.key = trainer, key
        self.pool = distill_pool(pseudo_samples) if pseudo_samples is not None else None
        if self.pool is not None:
            self.n_minibatches = trainer.distill_minibatches(self.pool.z.shape[1])
        self.frames_since = self.phases = 0

    def after_rollout(self, state: ControllerState, rollout_frames: int) -> ControllerState:
        every = self.trainer.a2c.distill_every
        self.frames_since += rollout_frames
        if self.pool is None or self.frames_since < every:
            return state
        self.frames_since -= every
        keys = jax.random.split(jax.random.fold_in(self.key, self.phases), self.n_minibatches)
        state, _ = self.trainer.distill_step(state, self.pool, keys)
        self.phases += 1
        return state


def _check_finite(state: ControllerState, task: str, frame: int) -> None:
    """Raise `Diverged` when C's parameters are not finite."""
    if not all_finite(state.params):
        raise Diverged(
            f"C diverged: task {task}, frame {frame:,} of the exposure: non-finite parameters"
        )


def train_controller(
    trainer: ControllerTrainer,
    state: ControllerState,
    task: str,
    vae_params: Any,
    mdn_params: Any,
    *,
    seed: int,
    pseudo_samples: Any | None = None,
    penalty: ControllerPenalty | None = None,
    frames: int | None = None,
    progress: bool = True,
) -> tuple[ControllerState, EpisodeLog]:
    """One exposure of C to `task`: A2C over `a2c.n_envs` `VectorAtari` envs (the trainer's
    `EnvPool`, reset with this exposure's seeds) for ceil(frames / (N·n)) rollouts of
    n = a2c.n_steps steps, with V (`vae_params`) and M
    (`mdn_params`) frozen. With `pseudo_samples` (Rollouts of M*/C*), a distillation phase
    follows every `a2c.distill_every` real frames (module docstring); they must come from a
    snapshot with C* (without one their policy_logits are zeros, a uniform teacher). With
    `penalty`, every A2C update adds its pull toward C* (`make_a2c_step(penalized=True)`; with
    a Fisher in `state`, EWC's, whose exposure sum the updates accumulate).

    `seed` fixes everything random here: the envs' reset seeds, action sampling and
    distillation minibatches (same state and seed → the same episode log). Returns the new
    state and the exposure's `EpisodeLog`. The progress bar shows frames, frames/s and the
    median raw score of the episodes that ended in the last `a2c.reward_window` frames."""
    a2c = trainer.a2c
    frames = a2c.frames_per_exposure if frames is None else frames
    rollout_frames = a2c.n_envs * a2c.n_steps
    n_rollouts = max(1, math.ceil(frames / rollout_frames))

    act_key, distill_key = jax.random.split(jax.random.key(seed))
    distillation = _Distillation(trainer, pseudo_samples, distill_key)
    tracker = _EpisodeTracker(a2c.n_envs)
    bar = progress_bar(
        n_rollouts * rollout_frames,
        f"C {task}",
        enabled=progress,
        unit="frame",
        leave=False,
        unit_scale=True,
    )
    next_check = a2c.reward_window
    acting = _xla_acting if a2c.acting == "xla" else _host_acting
    with acting(
        trainer, task, seed, act_key, vae_params, mdn_params, tracker, penalty
    ) as rollout_step:
        for rollout_index in range(n_rollouts):
            state = rollout_step(state)  # n steps of the envs and one A2C update
            state = distillation.after_rollout(state, rollout_frames)
            frame = (rollout_index + 1) * rollout_frames
            last = rollout_index + 1 == n_rollouts
            check_stop()  # C's phase restarts from the epoch's checkpoint: any rollout is safe
            if frame >= next_check or last:  # once per reward window
                next_check += a2c.reward_window
                _check_finite(state, task, frame)
            if progress and ((rollout_index + 1) % _PROGRESS_EVERY == 0 or last):
                _show(bar, tracker, frame, a2c.reward_window)
    bar.close()
    return state, tracker.log()


def _show(bar: Any, tracker: _EpisodeTracker, frame: int, reward_window: int) -> None:
    """The progress bar at `frame`: frames, the median raw score of the last window, episodes."""
    bar.set_postfix(
        median_score=f"{tracker.recent_median(frame - reward_window):.0f}",
        episodes=len(tracker.records),
    )
    bar.update(frame - bar.n)


RolloutStep = Callable[[ControllerState], ControllerState]


class _HostActor:
    """The envs as `a2c.env_groups` vector envs stepped from Python (`_host_acting`): each
    group's LSTM carries, frames and episode starts, and the rollout's reward, done and mask
    buffers."""

    def __init__(
        self,
        trainer: ControllerTrainer,
        envs: list[VectorAtari],
        groups: list[slice],
        key: jax.Array,
        vae_params: Any,
        mdn_params: Any,
        tracker: _EpisodeTracker,
        penalty: ControllerPenalty | None = None,
    ) -> None:
        self.trainer, self.envs, self.groups, self.tracker = trainer, envs, groups, tracker
        self.penalty = penalty
        self.vae_params, self.mdn_params = vae_params, mdn_params
        n_envs, n_steps = trainer.a2c.n_envs, trainer.a2c.n_steps
        keys = [key] if len(groups) == 1 else list(jax.random.split(key, len(groups)))
        sizes = [g.stop - g.start for g in groups]
        hidden = trainer.mdn_model.hidden_size
        self.carries = [
            ActorCarry(zero_carry((n,), hidden), k) for n, k in zip(sizes, keys, strict=True)
        ]
        self.obs: list[np.ndarray | None] = [None] * len(groups)
        self.episode_start = [np.ones(n, bool) for n in sizes]
        self.rewards = np.zeros((n_steps, n_envs), np.float32)
        self.dones = np.zeros((n_steps, n_envs), np.float32)
        self.mask = np.zeros((n_steps, n_envs), np.float32)
        # per group, s_n's outputs from the last bootstrap: they start the next rollout
        self.observed: list[ActOutputs | None] = [None] * len(groups)
        self.pending: list[StepResult | None] = [None] * len(groups)  # a step's results so far
        self.frame = 0

    def reset(self, seeds: np.ndarray) -> None:
        self.obs = [env.reset(seeds[g]) for env, g in zip(self.envs, self.groups, strict=True)]

    def receive(self, g: int, t: int) -> None:
        """Group g's step t from its emulators; once every group has it, step t is logged."""
        result = self.envs[g].recv()
        rows = self.groups[g]
        self.rewards[t, rows] = result.reward
        self.dones[t, rows] = result.terminated | result.truncated
        self.mask[t, rows] = ~result.is_reset_step
        self.obs[g], self.episode_start[g] = result.obs, result.is_reset_step
        self.pending[g] = result
        if g == len(self.groups) - 1:
            self.frame += self.trainer.a2c.n_envs
            self.tracker.update(_joined(self.pending), self.frame)

    def act(self, state: ControllerState, g: int, t: int) -> ActOutputs:
        """C acts on group g's frame of step t and sends the actions to its emulators; s_0 of a
        rollout after the first went through V and M in the last bootstrap."""
        observed = self.observed[g]
        if t == 0 and observed is not None:
            outputs, self.carries[g] = self.trainer.policy(
                state.params, observed.z, observed.h, self.carries[g]
            )
        else:
            outputs, self.carries[g] = self._act_on_frame(state, g)
        self.envs[g].send(np.asarray(outputs.actions))
        return outputs

    def rollout_step(self, state: ControllerState) -> ControllerState:
        """One rollout of n steps and its A2C update. Group g's step t is sent to its
        emulators as soon as C has acted on it, and received just before C acts on g's step
        t+1: meanwhile C acts on the other groups (module docstring)."""
        features_z, features_h, actions = [], [], []
        for t in range(self.trainer.a2c.n_steps):
            outputs = []
            for g in range(len(self.groups)):
                if t > 0:
                    self.receive(g, t - 1)
                outputs.append(self.act(state, g, t))
            features_z.append(_joined([o.z for o in outputs]))
            features_h.append(_joined([o.h for o in outputs]))
            actions.append(_joined([o.actions for o in outputs]))
        self._bootstrap(state)
        rollout = A2CRollout(
            jnp.stack(features_z),
            jnp.stack(features_h),
            jnp.stack(actions),
            self.rewards.copy(),
            self.dones.copy(),
            self.mask.copy(),
            _joined([o.value for o in self.observed]),
        )
        if self.penalty is None:
            state, _ = self.trainer.a2c_step(state, rollout)
        else:
            state, _ = self.trainer.penalized_a2c_step(state, rollout, self.penalty)
        return state

    def _bootstrap(self, state: ControllerState) -> None:
        """V(s_n) with the same parameters; s_n's features start the next rollout."""
        for g in range(len(self.groups)):
            self.receive(g, self.trainer.a2c.n_steps - 1)
            self.observed[g], self.carries[g] = self._act_on_frame(state, g)

    def _act_on_frame(self, state: ControllerState, g: int) -> tuple[ActOutputs, ActorCarry]:
        return self.trainer.act(
            state.params,
            self.vae_params,
            self.mdn_params,
            self.carries[g],
            self.obs[g],
            self.episode_start[g],
        )


@contextlib.contextmanager
def _host_acting(
    trainer: ControllerTrainer,
    task: str,
    seed: int,
    key: jax.Array,
    vae_params: Any,
    mdn_params: Any,
    tracker: _EpisodeTracker,
    penalty: ControllerPenalty | None = None,
) -> Iterator[RolloutStep]:
    """`a2c.acting = "host"`: the envs stepped from Python, one jitted `act` per step and env
    group (`a2c.env_groups`, module docstring); yields `rollout_step(state) -> state`, one
    rollout and its A2C update."""
    n_envs = trainer.a2c.n_envs
    groups = env_groups(n_envs, trainer.a2c.env_groups)
    envs = [
        trainer.envs.get(
            task, g.stop - g.start, trainer.env_config, trainer.max_episode_steps, slot=i
        )
        for i, g in enumerate(groups)
    ]
    actor = _HostActor(trainer, envs, groups, key, vae_params, mdn_params, tracker, penalty)
    actor.reset(env_seeds(seed, n_envs))
    yield actor.rollout_step


@contextlib.contextmanager
def _xla_acting(
    trainer: ControllerTrainer,
    task: str,
    seed: int,
    key: jax.Array,
    vae_params: Any,
    mdn_params: Any,
    tracker: _EpisodeTracker,
    penalty: ControllerPenalty | None = None,
) -> Iterator[RolloutStep]:
    """`a2c.acting = "xla"`: each rollout and its update one jitted program
    (`make_xla_rollout_fn`), stepping the envs from inside XLA; the host reads each step's
    rewards and episode ends back for the episode log (module docstring)."""
    n_envs = trainer.a2c.n_envs
    env = trainer.envs.get(task, n_envs, trainer.env_config, trainer.max_episode_steps)
    frames = env.reset(env_seeds(seed, n_envs))
    acting = trainer.xla_start(vae_params, mdn_params, env.xla_handle(), frames, key)
    frame = 0

    def rollout_step(state: ControllerState) -> ControllerState:
        nonlocal acting, frame
        if penalty is None:
            state, acting, _, log = trainer.xla_rollout(state, vae_params, mdn_params, acting)
        else:
            state, acting, _, log = trainer.xla_rollout_penalized(
                state, vae_params, mdn_params, acting, penalty
            )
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
    """The episode log of design §1's random data policy on `n_envs` envs of `task` for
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
