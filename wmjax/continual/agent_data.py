"""M's real data collected by the agent (SPEC §6 [decision], `rehearsal.data_mode='agent'`).

Instead of the stored random-policy rollouts, an exposure after the first trains M on fresh
rollouts of its task played by the frozen agent M*/C* (as Kaiser et al. 2019 collect with their
current policy): every step, V encodes the frame, M*'s LSTM updates h (reset at episode starts)
and C* samples the action (`wmjax.controller.make_act_fn`). Rollouts follow SPEC §1's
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
from wmjax.data.envs import VectorAtari
from wmjax.data.latents import Latents, from_rollouts
from wmjax.infra.rng import AGENT_ENV_WORD
from wmjax.models.mdn_rnn import zero_carry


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
    (T, 64, 64, 3) uint8 -> (μ, log σ²), e.g. a partial of `wmjax.world_model.train_vae.encode_dataset`).
    Rollouts are kept in the order they end."""
    carry = ActorCarry(zero_carry((n_envs,), trainer.mdn_model.hidden_size), jax.random.key(seed))
    kept: list[Rollout] = []
    encoded: list[tuple[np.ndarray, np.ndarray]] = []
    frames = [[] for _ in range(n_envs)]
    actions = [[] for _ in range(n_envs)]
    rewards = [[] for _ in range(n_envs)]
    dones = [[] for _ in range(n_envs)]
    scores = np.zeros(n_envs)
    rejected = 0
    with VectorAtari(task, n_envs, env_config=trainer.env_config, max_steps=max_len) as env:
        obs = env.reset(env_seeds([seed, AGENT_ENV_WORD], n_envs))  # not C's training seeds
        episode_start = np.ones(n_envs, bool)
        while len(kept) < n_rollouts:
            outputs, carry = trainer.act(
                controller_params, vae_params, mdn_params, carry, obs, episode_start
            )
            chosen = np.asarray(outputs.actions)
            step = env.step(chosen)
            for i in np.flatnonzero(~step.is_reset_step):
                frames[i].append(obs[i])
                actions[i].append(chosen[i])
                rewards[i].append(step.reward[i])
                dones[i].append(float(step.terminated[i]))
                scores[i] += step.raw_reward[i]
            for i in np.flatnonzero(~step.is_reset_step & (step.terminated | step.truncated)):
                if len(actions[i]) >= min_len and len(kept) < n_rollouts:
                    played = np.stack(frames[i])
                    encoded.append(encode(played))
                    kept.append(
                        Rollout(
                            id=len(kept),
                            frames=played[:0],  # encoded: the frames are not kept
                            actions=np.asarray(actions[i], np.int32),
                            rewards=np.asarray(rewards[i], np.float32),
                            dones=np.asarray(dones[i], np.float32),
                            score=float(scores[i]),
                        )
                    )
                elif len(actions[i]) < min_len:
                    rejected += 1
                    if rejected > 50 * n_rollouts + 100:
                        raise DatasetError(
                            f"{task}: {rejected} agent rollouts ended before min_len={min_len} steps; lower --data.min-len"
                        )
                frames[i], actions[i], rewards[i], dones[i] = [], [], [], []
                scores[i] = 0.0
            obs, episode_start = step.obs, step.is_reset_step
    return from_rollouts(kept, encoded)
