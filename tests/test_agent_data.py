"""M's real data played by the agent M*/C* (rehearsal.data_mode='agent')."""

import dataclasses
import functools
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmjax.config import A2CConfig, ConfigError
from wmjax.config.presets import preset
from wmjax.continual.agent_data import collect_agent_latents
from wmjax.controller import make_controller_trainer
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.vae import VAE, init_vae_params, to_unit_float
from wmjax.world_model.encode import encode_dataset, make_vae_encoder

L, H = 32, 16


@pytest.fixture(scope="module")
def models():
    """V, M (random) and the trainer of a C with 16 hidden units, built once."""
    vae = VAE(latent_dim=L)
    mdn = MDNRNN(latent_dim=L, hidden_size=H, n_mixtures=2)
    vae_params = init_vae_params(vae, jax.random.PRNGKey(0))
    mdn_params = mdn.init(jax.random.key(1), jnp.zeros((1, 2, L)), jnp.zeros((1, 2), jnp.int32))
    trainer = make_controller_trainer(A2CConfig(hidden_size=16, n_envs=2), vae, mdn)
    return types.SimpleNamespace(
        vae=vae, mdn=mdn, vae_params=vae_params, mdn_params=mdn_params, trainer=trainer
    )


@pytest.fixture(scope="module")
def world(models):
    vae, vae_params, trainer = models.vae, models.vae_params, models.trainer
    mdn_params = models.mdn_params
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


def _controller(models, *, hidden=None, actor=None):
    """C's initial parameters (numpy) with its hidden and/or actor layer replaced."""
    params = jax.tree.map(np.array, models.trainer.init(jax.random.key(2)).params)
    for name, layer in (("hidden", hidden), ("actor", actor)):
        if layer is not None:
            kernel, bias = layer
            params["params"][name] = {"kernel": np.float32(kernel), "bias": np.float32(bias)}
    return params


def _constant_policy(models, action: int):
    """C whose logits are 50 at `action` and 0 elsewhere whatever its input: softmax gives every
    other action e^-50 of the mass, so a draw is `action`."""
    bias = np.zeros(6)
    bias[action] = 50.0
    return _controller(models, actor=(np.zeros((16, 6)), bias))


def test_the_actions_are_the_snapshots(world, models):
    """Two snapshots C*, two action streams: each constant policy's rollouts hold its action
    only (a collector that ignored `controller_params` would play the same for both)."""
    collect, _ = world
    for action in (1, 4):
        latents = collect(
            controller_params=_constant_policy(models, action),
            n_rollouts=1,
            min_len=5,
            max_len=10,
            seed=0,
        )
        assert latents.n_rollouts == 1
        np.testing.assert_array_equal(latents.actions, action)


def _make_features(models, max_len: int):
    """`features(frames, actions) -> [z_t, h_t]` (T, L + H) of one rollout recomputed from its
    frames: z = V's μ (the conv formulation of `encode`, not the agent's patch products), h from
    M's sequence path (one scan over the rollout from h = 0), not the agent's step-by-step LSTM.
    Rollouts are padded to `max_len` (one compile; V is per frame and M causal)."""

    @jax.jit
    def padded_features(frames, actions):
        z, _ = models.vae.apply(models.vae_params, to_unit_float(frames), method=VAE.encode)
        _, h = models.mdn.apply(models.mdn_params, z[None], actions[None])
        return jnp.concatenate([z, h[0]], -1)

    def features(frames: np.ndarray, actions: np.ndarray) -> np.ndarray:
        pad = max_len - len(frames)
        frames = np.pad(frames, ((0, pad), (0, 0), (0, 0), (0, 0)))
        out = padded_features(frames, np.pad(actions, (0, pad)).astype(np.int32))
        return np.asarray(out, np.float64)[: max_len - pad]

    return features


def _numpy_logits(params, features: np.ndarray) -> np.ndarray:
    """C's actor in numpy: relu([z, h] W1 + b1) W2 + b2."""
    layers = {
        k: {n: np.asarray(v, np.float64) for n, v in p.items()} for k, p in params["params"].items()
    }
    hidden = np.maximum(features @ layers["hidden"]["kernel"] + layers["hidden"]["bias"], 0.0)
    return hidden @ layers["actor"]["kernel"] + layers["actor"]["bias"]


def test_recorded_actions_are_the_policy_on_the_played_frames(world, models):
    """Every recorded action is C*'s choice on [z_t, h_t] of the frame it was taken on: the
    frames each kept rollout hands to `encode` are re-encoded by V, run through M from h = 0
    and scored by C in numpy. C is made sharp and input-dependent: its hidden layer carries 8
    centred random projections p of [z, h] as relu(p) and relu(−p), its actor 1000·(p Q) with Q
    random, so the argmax moves between actions from frame to frame while its margin keeps the
    draw deterministic."""
    collect, encode = world
    # centre the projections on the features of a first run (a constant policy)
    seen = []

    def keep_and_encode(frames):
        seen.append(np.array(frames))
        return encode(frames)

    first = collect(
        controller_params=_constant_policy(models, 0),
        encode=keep_and_encode,
        n_rollouts=1,
        min_len=10,
        max_len=25,
        seed=0,
    )
    features = _make_features(models, max_len=25)
    reference = features(seen[0], first.actions)
    rng = np.random.default_rng(0)
    projection = rng.normal(size=(L + H, 8)) / reference.std(0)[:, None]
    centre = reference.mean(0) @ projection
    mixing = 1000.0 * rng.normal(size=(8, 6))
    sharp = _controller(
        models,
        hidden=(np.concatenate([projection, -projection], 1), np.concatenate([-centre, centre])),
        actor=(np.concatenate([mixing, -mixing], 0), np.zeros(6)),
    )
    seen.clear()
    latents = collect(
        controller_params=sharp,
        encode=keep_and_encode,
        n_rollouts=2,
        min_len=10,
        max_len=25,
        seed=0,
    )
    assert len(seen) == latents.n_rollouts == 2
    decisive = []
    for r in range(latents.n_rollouts):
        actions = latents.actions[latents.offsets[r] : latents.offsets[r + 1]]
        logits = _numpy_logits(sharp, features(seen[r], actions))
        top_two = np.sort(logits, -1)[:, -2:]
        sure = top_two[:, 1] - top_two[:, 0] > 20.0  # any other draw has mass < 5·e^-20
        np.testing.assert_array_equal(actions[sure], np.argmax(logits, -1)[sure])
        decisive.append(actions[sure])
    decisive = np.concatenate(decisive)
    assert decisive.size >= 0.9 * latents.offsets[-1]
    assert len(np.unique(decisive)) >= 3  # the choice follows the input, not one action
