"""M's real data played by the agent M*/C* (rehearsal.data_mode='agent')."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmjax.config import A2CConfig, ConfigError
from wmjax.config.presets import preset
from wmjax.continual.agent_data import collect_agent_latents
from wmjax.controller import make_controller_trainer
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.vae import VAE, init_vae_params
from wmjax.world_model.encode import encode_dataset, make_vae_encoder

L, H = 32, 16


@pytest.fixture(scope="module")
def world():
    vae = VAE(latent_dim=L)
    mdn = MDNRNN(latent_dim=L, hidden_size=H, n_mixtures=2)
    vae_params = init_vae_params(vae, jax.random.PRNGKey(0))
    mdn_params = mdn.init(jax.random.key(1), jnp.zeros((1, 2, L)), jnp.zeros((1, 2), jnp.int32))
    trainer = make_controller_trainer(A2CConfig(hidden_size=16, n_envs=2), vae, mdn)
    encoder = make_vae_encoder(vae)

    def encode(frames):
        return next(encode_dataset(vae_params, [frames], model=vae, batch_size=32, encoder=encoder))

    collect = functools.partial(
        collect_agent_latents,
        trainer,
        "riverraid",
        controller_params=trainer.init(jax.random.key(2)).params,
        vae_params=vae_params,
        mdn_params=mdn_params,
        encode=encode,
        n_envs=2,
    )
    return collect, encode


def test_rollouts_follow_the_data_rules_and_repeat_for_a_seed(world):
    collect, encode = world
    latents = collect(n_rollouts=3, min_len=10, max_len=25, seed=0)
    assert latents.n_rollouts == 3
    assert np.all((latents.lengths >= 10) & (latents.lengths <= 25))
    assert latents.mu.shape == (latents.offsets[-1], L) and latents.mu.dtype == np.float16
    assert np.all((latents.actions >= 0) & (latents.actions < 6))
    assert set(np.unique(latents.rewards)) <= {-1.0, 0.0, 1.0}
    for r in range(latents.n_rollouts):  # only game over ends a rollout before Tmax
        dones = latents.dones[latents.offsets[r] : latents.offsets[r + 1]]
        assert not dones[:-1].any()
        if latents.lengths[r] < 25:
            assert dones[-1] == 1.0
    again = collect(n_rollouts=3, min_len=10, max_len=25, seed=0)
    np.testing.assert_array_equal(again.mu, latents.mu)
    np.testing.assert_array_equal(again.actions, latents.actions)
    other = collect(n_rollouts=3, min_len=10, max_len=25, seed=1)
    assert not np.array_equal(other.actions[:10], latents.actions[:10])


def test_agent_mode_needs_the_controller():
    smoke = preset("smoke")

    with pytest.raises(ConfigError, match="rehearsal.data_mode"):
        dataclasses.replace(
            smoke,
            a2c=dataclasses.replace(smoke.a2c, enabled=False),
            rehearsal=dataclasses.replace(smoke.rehearsal, data_mode="agent"),
        )
