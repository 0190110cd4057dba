"""C's host env loop (wmjax.controller.loop): one compile across tasks, same seed → same
episodes, checkpoints of the trained state."""

from __future__ import annotations

import dataclasses

import chex
import jax
import numpy as np
import pytest
from controller_helpers import (
    A,
    features,
    tiny_world,
)

from wmjax.controller import EpisodeLog, make_controller_trainer, train_controller
from wmjax.controller.a2c import env_seeds
from wmjax.controller.loop import _EpisodeTracker, env_groups
from wmjax.data.envs import VectorAtari
from wmjax.infra.checkpoint import restore_checkpoint, save_checkpoint
from wmjax.models.vae import VAE, to_unit_float
from wmjax.world_model.rehearsal import Rollouts


@pytest.fixture(scope="module")
def world():
    return tiny_world()


def _pseudo_samples(n: int = 6, steps: int = 8) -> Rollouts:
    rng = np.random.default_rng(7)
    z, h = features(7, (n, steps))
    return Rollouts(
        z=z,
        actions=rng.integers(0, A, (n, steps)).astype(np.int32),
        rewards=np.zeros((n, steps), np.float32),
        dones=np.zeros((n, steps), np.float32),
        policy_logits=rng.normal(size=(n, steps, A)).astype(np.float32),
        h=h,
        mask=np.ones((n, steps), np.float32),
    )


@pytest.fixture(scope="module")
def exposures(world):
    """Three exposures from the same initial state: riverraid (seed 0), tutankham with
    distillation (seed 1), riverraid (seed 0) again; with the compile counts after each."""
    trainer, vae_params, mdn_params = world
    initial = trainer.init(jax.random.key(0))
    runs, caches = [], []
    for task, seed, pseudo in (
        ("riverraid", 0, None),
        ("tutankham", 1, _pseudo_samples()),
        ("riverraid", 0, None),
    ):
        runs.append(
            train_controller(
                trainer,
                initial,
                task,
                vae_params,
                mdn_params,
                seed=seed,
                pseudo_samples=pseudo,
                progress=False,
            )
        )
        caches.append(
            {
                name: getattr(trainer, name)._cache_size()
                for name in ("act", "policy", "a2c_step", "distill_step")
            }
        )
    return initial, runs, caches


def test_no_recompilation_across_tasks(exposures) -> None:
    _, runs, caches = exposures
    assert caches[0] == {"act": 1, "policy": 1, "a2c_step": 1, "distill_step": 0}
    assert caches[1] == {"act": 1, "policy": 1, "a2c_step": 1, "distill_step": 1}
    assert caches[2] == caches[1]
    state, _ = runs[1]
    assert int(state.step) == 30  # 300 frames / (2 envs · 5 steps)


def test_episode_log_and_determinism(exposures) -> None:
    initial, runs, _ = exposures
    (state_a, log_a), (state_b, log_b), (state_c, log_c) = runs
    assert len(log_a.frame) >= 2  # episodes truncated at 40 steps
    assert np.all(np.diff(log_a.frame) >= 0) and np.all(log_a.frame <= 300)
    assert np.all(log_a.length <= 40) and np.all(log_a.length >= 1)
    for field in EpisodeLog._fields:  # same seed and state: the same numbers
        np.testing.assert_array_equal(getattr(log_a, field), getattr(log_c, field))
    chex.assert_trees_all_equal(state_a.params, state_c.params)
    assert not jax.tree.all(jax.tree.map(np.array_equal, state_a.params, initial.params))
    assert isinstance(log_a.to_dict()["raw_score"], list)


def test_controller_state_checkpoint_round_trip(exposures, tmp_path) -> None:
    _, runs, _ = exposures
    state, _ = runs[1]
    save_checkpoint(tmp_path / "controller", 1, state, {"task": "tutankham"})
    step, restored, metadata = restore_checkpoint(tmp_path / "controller", state)
    assert step == 1 and metadata == {"task": "tutankham"}
    chex.assert_trees_all_equal(jax.device_get(restored), jax.device_get(state))


@pytest.mark.parametrize("acting, groups", [("host", 1), ("host", 2), ("xla", 1)])
def test_rollouts_replay_in_one_lockstep_vector_env(world, acting, groups) -> None:
    """However C's envs are stepped (from Python in lockstep or in double-buffered env groups
    of 1 and 2 envs, or from inside XLA), replaying the rollouts' actions on one lockstep
    VectorAtari with the same reset seeds gives the same frames (C's z features), rewards, dones
    and masks, env for env, across rollouts and episode resets, and the same episode log."""
    _, vae_params, mdn_params = world
    n_envs, n_steps, rollouts = 3, 5, 3
    a2c = dataclasses.replace(
        world[0].a2c,
        n_envs=n_envs,
        n_steps=n_steps,
        env_groups=groups,
        acting=acting,
        reward_window=60,
    )
    trainer = make_controller_trainer(
        a2c, world[0].vae_model, world[0].mdn_model, max_episode_steps=7
    )
    captured = []

    def capture_update(state, rollout):
        captured.append(jax.device_get(rollout))
        return trainer.a2c_step(state, rollout)

    def capture_xla(*args):
        outputs = trainer.xla_rollout(*args)
        captured.append(jax.device_get(outputs[2]))
        return outputs

    recording = dataclasses.replace(trainer, a2c_step=capture_update, xla_rollout=capture_xla)
    _, log = train_controller(
        recording,
        trainer.init(jax.random.key(3)),
        "riverraid",
        vae_params,
        mdn_params,
        seed=5,
        frames=n_envs * n_steps * rollouts,
        progress=False,
    )
    assert len(captured) == rollouts and len(log.frame) >= n_envs  # 7-step episodes ended

    encode = jax.jit(
        lambda x: trainer.vae_model.apply(vae_params, to_unit_float(x), method=VAE.encode)[0]
    )
    replayed = _EpisodeTracker(n_envs)
    with VectorAtari("riverraid", n_envs, max_steps=7) as env:
        obs = env.reset(env_seeds(5, n_envs))
        for r, rollout in enumerate(captured):
            for t in range(n_steps):
                np.testing.assert_allclose(rollout.z[t], encode(obs), rtol=1e-5, atol=1e-5)
                result = env.step(rollout.actions[t])
                np.testing.assert_array_equal(rollout.rewards[t], result.reward)
                np.testing.assert_array_equal(
                    rollout.dones[t], result.terminated | result.truncated
                )
                np.testing.assert_array_equal(rollout.mask[t], ~result.is_reset_step)
                replayed.update(result, (r * n_steps + t + 1) * n_envs)
                obs = result.obs
    for field in EpisodeLog._fields:
        np.testing.assert_array_equal(getattr(log, field), getattr(replayed.log(), field))


def test_env_groups_split_envs_evenly() -> None:
    assert env_groups(16, 2) == [slice(0, 8), slice(8, 16)]
    assert env_groups(5, 2) == [slice(0, 2), slice(2, 5)]
    assert env_groups(3, 3) == [slice(0, 1), slice(1, 2), slice(2, 3)]
    assert env_groups(4, 1) == [slice(0, 4)]
    with pytest.raises(ValueError, match="n_groups"):
        env_groups(2, 3)
