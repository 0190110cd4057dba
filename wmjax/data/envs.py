"""Atari on the host (design §1): ALE v5 games through gymnasium + ale-py, the 6-action map and the
random data policy. Any game ale-py ships plays (`wmjax.config.atari_games`), by its snake_case
ROM id (`montezuma_revenge`: the C++ vector env takes the ROM id, gymnasium `ALE/<Name>-v5`).

Every game uses the full action set restricted to its first six actions (NOOP, FIRE, UP, RIGHT,
LEFT, DOWN), frameskip 4, no sticky actions, 64x64x3 uint8 RGB, rewards clipped to their sign
(the raw reward is kept too), terminal = game over (not life loss) and truncation at Tmax steps.

Vectorized stepping uses ale-py's C++ `AtariVectorEnv`, whose defaults are not ours (84x84,
grayscale, frame stack 4, max-pool, noop starts, fire reset, reward clipping); `make_vector_env`
sets every one explicitly. Its autoreset is "next step": the step after a terminal returns the
reset frame and ignores the action. `VectorAtari.step` flags those steps (`is_reset_step`) so
that no collector records them as transitions.
"""

from __future__ import annotations

import os
import weakref
from typing import NamedTuple

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import EnvConfig, ale_env_id, check_game

ACTION_MEANINGS: tuple[str, ...] = ("NOOP", "FIRE", "UP", "RIGHT", "LEFT", "DOWN")


def game_id(game: str) -> str:
    """The gymnasium ALE v5 id of the snake_case ROM id `game` (a one-line ConfigError for a
    game ale-py does not ship)."""
    return ale_env_id(check_game(game))


def clip_reward(raw_reward: np.ndarray) -> np.ndarray:
    """design §1: rewards clipped to their sign (-1, 0, 1), as float32."""
    return np.sign(raw_reward).astype(np.float32)


def random_policy_actions(
    rng: np.random.Generator,
    previous: np.ndarray,
    repeat_prob: float,
    n_actions: int = 6,
) -> np.ndarray:
    """The random data policy, vectorized over envs: with probability `repeat_prob` repeat the
    previous action, else draw one of `n_actions` uniformly. `previous` < 0 marks a rollout start
    (always a fresh draw). Returns int32 actions shaped like `previous`.

    A fresh uniform draw equals the previous action with probability 1/n_actions, so the rate of
    a_t == a_{t-1} is repeat_prob + (1 - repeat_prob) / n_actions (0.583 for 0.5 and 6)."""
    repeat = rng.random(previous.shape) < repeat_prob
    fresh = rng.integers(0, n_actions, size=previous.shape, dtype=np.int32)
    return np.where(repeat & (previous >= 0), previous, fresh).astype(np.int32)


def _check_action_set(action_set, game: str) -> None:
    names = tuple(str(a).split(".")[-1] for a in list(action_set)[:6])
    if names != ACTION_MEANINGS:
        raise RuntimeError(f"{game}: the first six actions are {names}, expected {ACTION_MEANINGS}")


class StepResult(NamedTuple):
    """One vectorized step. Arrays are shaped (N, ...) for N envs."""

    obs: np.ndarray  # (N, 64, 64, 3) uint8, the observation after the step
    raw_reward: np.ndarray  # (N,) float32, unclipped
    reward: np.ndarray  # (N,) float32, clipped to sign
    terminated: np.ndarray  # (N,) bool, game over
    truncated: np.ndarray  # (N,) bool, reached the step limit without game over
    lives: np.ndarray  # (N,) int32
    is_reset_step: np.ndarray  # (N,) bool: this step only reset the env (no transition)


class VectorAtari:
    """N emulators of one game stepped together in C++ threads, with our settings (design §1).

    `max_steps` agent steps end an episode with `truncated` (ALE counts emulator frames, so the
    limit is passed as max_steps * frameskip)."""

    def __init__(
        self,
        game: str,
        n_envs: int,
        *,
        env_config: EnvConfig = EnvConfig(),
        max_steps: int = 1000,
        num_threads: int | None = None,
    ) -> None:
        from ale_py.vector_env import AtariVectorEnv

        check_game(game)
        self.game = game
        self.n_envs = n_envs
        self.max_steps = max_steps
        self.config = env_config
        threads = num_threads if num_threads is not None else min(n_envs, os.cpu_count() or 1)
        self._env = AtariVectorEnv(
            game,
            n_envs,
            num_threads=threads,
            batch_size=0,
            max_num_frames_per_episode=max_steps * env_config.frameskip,
            repeat_action_probability=env_config.repeat_action_probability,
            full_action_space=True,
            continuous=False,
            autoreset_mode="NextStep",
            img_height=env_config.obs_size,
            img_width=env_config.obs_size,
            grayscale=False,
            stack_num=1,
            frameskip=env_config.frameskip,
            maxpool=False,
            noop_max=0,
            episodic_life=False,
            life_loss_info=False,
            reward_clipping=False,
            use_fire_reset=False,
        )
        _check_action_set(self._env.ale.get_action_set(), game)
        self._was_done = np.zeros(n_envs, dtype=bool)

    def reset(self, seeds: np.ndarray) -> np.ndarray:
        """Reset all envs with one seed each; returns (N, 64, 64, 3) uint8 observations."""
        obs, _ = self._env.reset(seed=np.asarray(seeds, dtype=np.int64))
        self._was_done[:] = False
        return obs[:, 0]

    def step(self, actions: np.ndarray) -> StepResult:
        """Step every env with actions in 0..5; envs that ended last step reset instead."""
        self.send(actions)
        return self.recv()

    def send(self, actions: np.ndarray) -> None:
        """Start a step of every env (actions in 0..5) and return at once: the emulators step
        in their C++ threads until `recv`, so the caller can compute meanwhile."""
        actions = np.asarray(actions, dtype=np.int32)
        if (
            actions.shape != (self.n_envs,)
            or actions.min() < 0
            or actions.max() >= self.config.n_actions
        ):
            raise ValueError(
                f"actions must be ({self.n_envs},) ints in 0..{self.config.n_actions - 1}"
            )
        self._env.send(actions)

    def recv(self) -> StepResult:
        """Wait for the step `send` started; envs that ended the step before only reset."""
        obs, raw_reward, terminated, truncated, info = self._env.recv()
        is_reset_step = self._was_done.copy()
        raw_reward, terminated, truncated = flag_resets(
            np, is_reset_step, raw_reward, terminated, truncated
        )
        self._was_done = terminated | truncated
        return StepResult(
            obs=obs[:, 0],
            raw_reward=raw_reward,
            reward=clip_reward(raw_reward),
            terminated=terminated,
            truncated=truncated,
            lives=np.asarray(info["lives"], dtype=np.int32),
            is_reset_step=is_reset_step,
        )

    def xla_handle(self):
        """These envs' handle for `xla_env_step` inside a jitted program ((8,) uint8; the FFI
        targets are registered on first use). Step them either from Python or from XLA: the
        handle does not see `_was_done`, so `recv` after XLA steps would misflag resets."""
        handle, _, _ = self._env.xla()
        return handle

    def close(self) -> None:
        self._env.close()

    def __enter__(self) -> VectorAtari:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class XLAStep(NamedTuple):
    """One vectorized step inside XLA (`xla_env_step`), with `StepResult`'s semantics."""

    obs: jax.Array  # (N, 64, 64, 3) uint8
    raw_reward: jax.Array  # (N,) float32, 0 at reset steps
    terminated: jax.Array  # (N,) bool, game over
    truncated: jax.Array  # (N,) bool, step limit without game over
    is_reset_step: jax.Array  # (N,) bool: this step only reset the env (no transition)


def xla_env_step(handle, actions, was_done, *, obs_size: int = 64):
    """Step the vector env behind `handle` (`VectorAtari.xla_handle`) with `actions` (N,) int32
    from inside a jitted program: ale-py's C++ step as an XLA FFI call (`AtariVectorEnv.xla`'s
    target `atari_vector_xla_step`, called here directly so that one compiled program serves
    every env of the same shape; ale-py's own wrapper is a closure per env). `was_done` (N,)
    bool: the envs whose previous step ended an episode, so this step only resets them (next-step
    autoreset, as `VectorAtari.step` flags it). Returns (handle, `XLAStep`)."""
    n = actions.shape[0]
    vector = (n,)
    handle, obs, reward, terminated, truncated, *_ = jax.ffi.ffi_call(
        "atari_vector_xla_step",
        (
            jax.ShapeDtypeStruct((8,), jnp.uint8),  # handle
            jax.ShapeDtypeStruct((n, 1, obs_size, obs_size, 3), jnp.uint8),  # frames
            jax.ShapeDtypeStruct(vector, jnp.int32),  # rewards
            jax.ShapeDtypeStruct(vector, jnp.bool_),  # terminations
            jax.ShapeDtypeStruct(vector, jnp.bool_),  # truncations
            jax.ShapeDtypeStruct(vector, jnp.int32),  # env ids
            jax.ShapeDtypeStruct(vector, jnp.int32),  # lives
            jax.ShapeDtypeStruct(vector, jnp.int32),  # frame numbers
            jax.ShapeDtypeStruct(vector, jnp.int32),  # episode frame numbers
        ),
        vmap_method="broadcast_all",
        has_side_effect=True,
    )(handle, actions.astype(jnp.int32), jnp.ones(vector, jnp.float32))
    raw, terminated, truncated = flag_resets(jnp, was_done, reward, terminated, truncated)
    return handle, XLAStep(obs[:, 0], raw, terminated, truncated, was_done)


def flag_resets(xp, was_done, reward, terminated, truncated):
    """Next-step autoreset's flags, for `VectorAtari.recv` (`xp` numpy) and `xla_env_step`
    (`xp` jax.numpy): an env whose previous step ended an episode (`was_done`) only resets in
    this step, so it reports no reward and no episode end; truncation excludes termination.
    Returns (raw reward float32, terminated, truncated)."""
    terminated = terminated.astype(bool) & ~was_done
    truncated = truncated.astype(bool) & ~was_done & ~terminated
    raw = xp.where(was_done, 0.0, reward).astype(xp.float32)
    return raw, terminated, truncated


def make_gym_env(game: str, env_config: EnvConfig = EnvConfig(), **kwargs) -> gym.Env:
    """One gymnasium ALE v5 env with design §1's emulator settings (native 210x160 RGB frames).

    Used by the plain-loop benchmark baseline and by the env-settings tests."""
    import ale_py

    gym.register_envs(ale_py)
    env = gym.make(
        game_id(game),
        frameskip=env_config.frameskip,
        repeat_action_probability=env_config.repeat_action_probability,
        full_action_space=True,
        obs_type="rgb",
        **kwargs,
    )
    _check_action_set(env.unwrapped._action_set, game)
    return env


class EnvPool:
    """`VectorAtari`s kept for reuse: one per (game, envs, settings, episode limit, slot), made
    on first use and handed out again afterwards. A reset with seeds makes a used emulator
    step exactly as a new one (tests/test_envs.py), so C's exposures, which reset their envs
    with the exposure's seeds, reuse them instead of loading N ROMs again each time (0.1 s per
    emulator). One user at a time per key; `close` closes them all, as does dropping the pool
    (its owner, a run's C trainer, going away)."""

    def __init__(self) -> None:
        self._envs: dict[tuple, VectorAtari] = {}
        self._finalizer = weakref.finalize(self, _close_all, self._envs)

    def get(
        self, game: str, n_envs: int, env_config: EnvConfig, max_steps: int, slot: int = 0
    ) -> VectorAtari:
        """The pool's envs of these settings (`slot` tells apart several used at once)."""
        key = (game, n_envs, env_config, max_steps, slot)
        if key not in self._envs:
            self._envs[key] = VectorAtari(game, n_envs, env_config=env_config, max_steps=max_steps)
        return self._envs[key]

    def close(self) -> None:
        _close_all(self._envs)


def _close_all(envs: dict[tuple, VectorAtari]) -> None:
    for env in envs.values():
        env.close()
    envs.clear()
