"""M's real data collected by the agent (design §6 (choice), `rehearsal.data_mode='agent'`).

Instead of the stored random-policy rollouts, an exposure after the first trains M on fresh
rollouts of its task played by the frozen agent M*/C* (as Kaiser et al. 2019 collect with their
current policy): every step, V encodes the frame, M*'s LSTM updates h (reset at episode starts)
and C* samples the action (`wmjax.controller.make_act_fn`). Rollouts follow design §1's
rules: at most `max_len` steps (then truncated, last done 0), rollouts shorter than `min_len`
are dropped and another is played. Each kept rollout is encoded by V at once (μ, log σ² as
float16), so memory holds latents, not frames.

Everything derives from `seed` and the parameters: the same inputs give the same rollouts, so a
resumed run recollects exactly the data the killed one trained on (nothing is stored on disk).
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np

from wmjax.controller import ActorCarry, env_seeds
from wmjax.data import DatasetError, Rollout
from wmjax.data.envs import StepResult, VectorAtari
from wmjax.data.latents import Latents, from_rollouts
from wmjax.infra.rng import AGENT_ENV_WORD
from wmjax.models.mdn_rnn import zero_carry


class _AgentRollouts:
    """Per env, the rollout it is playing; the kept rollouts (in the order they end) and their
    latents."""

    def __init__(
        self, task: str, n_envs: int, *, encode: Any, n_rollouts: int, min_len: int
    ) -> None:
        self.task, self.encode, self.n_rollouts, self.min_len = task, encode, n_rollouts, min_len
        self.kept: list[Rollout] = []
        self.encoded: list[tuple[np.ndarray, np.ndarray]] = []
        self.frames: list[list] = [[] for _ in range(n_envs)]
        self.actions: list[list] = [[] for _ in range(n_envs)]
        self.rewards: list[list] = [[] for _ in range(n_envs)]
        self.dones: list[list] = [[] for _ in range(n_envs)]
        self.scores = np.zeros(n_envs)
        self.rejected = 0

    @property
    def complete(self) -> bool:
        return len(self.kept) >= self.n_rollouts

    def record(self, obs: np.ndarray, chosen: np.ndarray, step: StepResult) -> None:
        """Add the step taken from frames `obs` with actions `chosen` (reset steps skipped)."""
        for i in np.flatnonzero(~step.is_reset_step):
            self.frames[i].append(obs[i])
            self.actions[i].append(chosen[i])
            self.rewards[i].append(step.reward[i])
            self.dones[i].append(float(step.terminated[i]))
            self.scores[i] += step.raw_reward[i]

    def end(self, i: int) -> None:
        """Env i's rollout ended: keep it (encoded) when long enough and still needed, count
        it when too short; env i starts a new one."""
        n_steps = len(self.actions[i])
        if n_steps >= self.min_len and not self.complete:
            played = np.stack(self.frames[i])
            self.encoded.append(self.encode(played))
            self.kept.append(
                Rollout(
                    id=len(self.kept),
                    frames=played[:0],  # encoded: the frames are not kept
                    actions=np.asarray(self.actions[i], np.int32),
                    rewards=np.asarray(self.rewards[i], np.float32),
                    dones=np.asarray(self.dones[i], np.float32),
                    score=float(self.scores[i]),
                )
            )
        elif n_steps < self.min_len:
            self.rejected += 1
            if self.rejected > 50 * self.n_rollouts + 100:
                raise DatasetError(
                    f"{self.task}: {self.rejected} agent rollouts ended before "
                    f"min_len={self.min_len} steps; lower --data.min-len"
                )
        self.frames[i], self.actions[i], self.rewards[i], self.dones[i] = [], [], [], []
        self.scores[i] = 0.0


def collect_agent_latents(
    trainer: Any,
    task: str,
    *,
    controller_params: Any,
    vae_params: Any,
    mdn_params: Any,
    encode: Any,
    n_rollouts: int,
    min_len: int,
    max_len: int,
    seed: int,
    n_envs: int = 8,
) -> Latents:
    """`n_rollouts` rollouts of `task` played by C (`controller_params`) on V's z and M's h
    (`trainer` from `make_controller_trainer`, its jitted `act`), encoded by `encode` (frames
    (T, 64, 64, 3) uint8 -> (μ, log σ²), e.g. a partial of
    `wmjax.world_model.encode.encode_dataset`). Rollouts are kept in the order they end."""
    carry = ActorCarry(zero_carry((n_envs,), trainer.mdn_model.hidden_size), jax.random.key(seed))
    played = _AgentRollouts(task, n_envs, encode=encode, n_rollouts=n_rollouts, min_len=min_len)
    with VectorAtari(task, n_envs, env_config=trainer.env_config, max_steps=max_len) as env:
        obs = env.reset(env_seeds([seed, AGENT_ENV_WORD], n_envs))  # not C's training seeds
        episode_start = np.ones(n_envs, bool)
        while not played.complete:
            outputs, carry = trainer.act(
                controller_params, vae_params, mdn_params, carry, obs, episode_start
            )
            chosen = np.asarray(outputs.actions)
            step = env.step(chosen)
            played.record(obs, chosen, step)
            for i in np.flatnonzero(~step.is_reset_step & (step.terminated | step.truncated)):
                played.end(i)
            obs, episode_start = step.obs, step.is_reset_step
    return from_rollouts(played.kept, played.encoded)
