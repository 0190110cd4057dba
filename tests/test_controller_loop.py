"""C's host env loop (wmjax.controller.loop): one compile across tasks, same seed → same
episodes, checkpoints of the trained state."""

from __future__ import annotations

import chex
import jax
import numpy as np
import pytest
from controller_helpers import (
    A,
    features,
    tiny_world,
)

from wmjax.checkpoint import restore_checkpoint, save_checkpoint
from wmjax.controller import EpisodeLog, train_controller
from wmjax.rehearsal import Rollouts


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
