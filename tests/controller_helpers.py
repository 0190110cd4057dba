"""Shared pieces of the controller tests: tiny sizes, C, synthetic features and a tiny world."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import A2CConfig
from wmjax.controller import DistillBatch, make_controller_trainer
from wmjax.models.controller import Controller
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.vae import VAE, init_vae_params

L, H, A, HIDDEN = 32, 32, 6, 32  # latent, M's LSTM, actions, C's hidden layer (tiny)
N_ENVS = 2
CONTROLLER = Controller(n_actions=A, hidden_size=HIDDEN)


def controller_params(seed: int = 0):
    """C's parameters for features of sizes L and H."""
    return CONTROLLER.init(jax.random.key(seed), jnp.zeros((1, L)), jnp.zeros((1, H)))


def features(seed: int, shape: tuple[int, ...]):
    """Random features z (..., L) ~ N(0, 1) and h (..., H) ~ U(-1, 1)."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(*shape, L)).astype(np.float32)
    h = rng.uniform(-1, 1, size=(*shape, H)).astype(np.float32)
    return z, h


def distill_pool(seed: int, n: int = 8, steps: int = 6) -> DistillBatch:
    """Simulated steps with a sharp random teacher; one rollout masked after step 3."""
    rng = np.random.default_rng(seed)
    z, h = features(seed, (n, steps))
    teacher = (3.0 * rng.normal(size=(n, steps, A))).astype(np.float32)
    mask = np.ones((n, steps), np.float32)
    mask[0, 3:] = 0.0
    return DistillBatch(z, h, teacher, mask)


def tiny_world():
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
