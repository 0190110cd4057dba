"""C's compiled programs (wmjax.controller.programs): the distillation step, acting shapes
and carry resets."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmjax.config import A2CConfig
from wmjax.controller import (
    ActorCarry,
    ControllerState,
    DistillBatch,
    make_controller_trainer,
    make_distill_step,
)
from wmjax.losses import controller_distillation_loss
from wmjax.models.controller import Controller
from wmjax.models.mdn_rnn import MDNRNN, zero_carry
from wmjax.models.vae import VAE, init_vae_params

L, H, A, HIDDEN = 32, 32, 6, 32  # latent, M's LSTM, actions, C's hidden layer (tiny)
N_ENVS = 2
CONTROLLER = Controller(n_actions=A, hidden_size=HIDDEN)


def _controller_params(seed: int = 0):
    return CONTROLLER.init(jax.random.key(seed), jnp.zeros((1, L)), jnp.zeros((1, H)))


def _features(seed: int, shape: tuple[int, ...]):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(*shape, L)).astype(np.float32)
    h = rng.uniform(-1, 1, size=(*shape, H)).astype(np.float32)
    return z, h


# ---- distillation -------------------------------------------------------------------------------


def _distill_pool(seed: int, n: int = 8, steps: int = 6) -> DistillBatch:
    rng = np.random.default_rng(seed)
    z, h = _features(seed, (n, steps))
    teacher = (3.0 * rng.normal(size=(n, steps, A))).astype(np.float32)
    mask = np.ones((n, steps), np.float32)
    mask[0, 3:] = 0.0
    return DistillBatch(z, h, teacher, mask)


def test_distillation_toward_a_fixed_teacher_reduces_the_loss() -> None:
    optimizer = optax.chain(optax.clip_by_global_norm(5.0), optax.rmsprop(1e-3, 0.99, 1e-5))
    distill = make_distill_step(CONTROLLER, optimizer, tau=0.01, batch_rollouts=4)
    params = _controller_params()
    state = ControllerState(params, (), optimizer.init(params), jnp.zeros((), jnp.int32))
    pool = _distill_pool(2)
    loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=0.01)
    before, _ = loss_fn(state.params, pool)
    for phase in range(3):
        state, metrics = distill(state, pool, jax.random.split(jax.random.key(phase), 10))
    after, _ = loss_fn(state.params, pool)
    chex.assert_shape(metrics["loss"], (10,))
    assert float(after) < 0.5 * float(before), (float(before), float(after))
    assert distill._cache_size() == 1


# ---- acting ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    """A tiny trainer (C and M with 32 units, 2 envs, 5-step rollouts) and frozen V, M params."""
    a2c = A2CConfig(
        hidden_size=HIDDEN,
        n_envs=N_ENVS,
        frames_per_exposure=300,
        distill_every=100,
        distill_frames=64,
        reward_window=100,
    )
    vae = VAE(latent_dim=L)
    mdn = MDNRNN(latent_dim=L, hidden_size=H, n_mixtures=2)
    vae_params = init_vae_params(vae, jax.random.PRNGKey(0))
    mdn_params = mdn.init(jax.random.key(1), jnp.zeros((1, 2, L)), jnp.zeros((1, 2), jnp.int32))
    trainer = make_controller_trainer(a2c, vae, mdn, max_episode_steps=40, distill_batch_rollouts=4)
    return trainer, vae_params, mdn_params


def test_act_shapes_and_carry_reset(world) -> None:
    trainer, vae_params, mdn_params = world
    state = trainer.init(jax.random.key(0))
    frames = np.random.default_rng(0).integers(0, 256, (N_ENVS, 64, 64, 3), dtype=np.uint8)
    rng = np.random.default_rng(1)
    lstm = tuple(jnp.asarray(rng.normal(size=(N_ENVS, H)), jnp.float32) for _ in range(2))
    carry = ActorCarry(lstm, jax.random.key(2))
    outputs, new_carry = trainer.act(
        state.params, vae_params, mdn_params, carry, frames, np.array([True, False])
    )
    chex.assert_shape(outputs.actions, (N_ENVS,))
    chex.assert_shape(outputs.logits, (N_ENVS, A))
    chex.assert_shape(outputs.value, (N_ENVS,))
    chex.assert_shape(outputs.z, (N_ENVS, L))
    chex.assert_shape(outputs.h, (N_ENVS, H))
    chex.assert_shape(new_carry.lstm, ((N_ENVS, H), (N_ENVS, H)))
    assert outputs.actions.dtype == jnp.int32
    assert np.all((np.asarray(outputs.actions) >= 0) & (np.asarray(outputs.actions) < A))
    # env 0 started an episode: its h is LSTM(z, 0); env 1 kept its carry
    fresh = ActorCarry(zero_carry((N_ENVS,), H), jax.random.key(2))
    from_zero, _ = trainer.act(
        state.params, vae_params, mdn_params, fresh, frames, np.array([True, True])
    )
    np.testing.assert_allclose(outputs.h[0], from_zero.h[0], rtol=1e-6, atol=1e-6)
    assert not np.allclose(outputs.h[1], from_zero.h[1])
    # z is V's posterior mean μ
    mu, _ = trainer.vae_model.apply(vae_params, frames / 255.0, method=VAE.encode)
    np.testing.assert_allclose(outputs.z, mu, rtol=1e-4, atol=1e-5)
    # `policy` on act's features is act's last stage
    again, _ = trainer.policy(state.params, outputs.z, outputs.h, carry)
    np.testing.assert_allclose(again.logits, outputs.logits, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(again.actions, outputs.actions)
