"""M training: the loss falls on a tiny synthetic task, no recompiles, evaluation == mdn_loss."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.models.losses import mdn_loss
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.world_model.batches import MDNBatch, exact_batch
from wmjax.world_model.train_mdn import (
    init_mdn_state,
    make_mdn_evaluator,
    make_mdn_optimizer,
    make_mdn_train_step,
    sample_z,
)

MODEL = MDNRNN(latent_dim=4, hidden_size=16, n_mixtures=2)
STEPS = 8


def _segments(seed: int, n: int, dtype=np.float16) -> MDNBatch:
    """z_{t+1} = 0.8 z_t + action effect; reward = sign(z_t[0]); a done at the last step."""
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 6, size=(n, STEPS)).astype(np.uint8)
    effects = np.linspace(-1, 1, 6 * 4).reshape(6, 4)
    mu = np.zeros((n, STEPS, 4))
    mu[:, 0] = rng.normal(size=(n, 4))
    for t in range(1, STEPS):
        mu[:, t] = 0.8 * mu[:, t - 1] + effects[actions[:, t - 1]]
    rewards = np.sign(mu[..., 0]).astype(np.float32)
    dones = np.zeros((n, STEPS), np.float32)
    dones[:, -1] = rng.integers(0, 2, size=n)
    mask = np.ones((n, STEPS), np.float32)
    logvar = np.full_like(mu, np.log(1e-3))
    return MDNBatch(mu.astype(dtype), logvar.astype(dtype), actions, rewards, dones, mask)


def _rehearsal_like(real: MDNBatch, seed: int) -> MDNBatch:
    """16 real + 16 'simulated' (exact z, soft dones, a partial mask) in float32."""
    sim = _segments(seed, 16, np.float32)
    mask = sim.mask.copy()
    mask[:4, 5:] = 0.0
    sim = exact_batch(sim.mu, sim.actions, sim.rewards, np.full_like(sim.dones, 0.3), mask)
    return jax.tree.map(
        lambda a, b: jnp.concatenate([jnp.asarray(a, b.dtype), b]), real, sim
    )._replace(actions=jnp.concatenate([real.actions.astype(jnp.int32), sim.actions]))


def test_training_reduces_the_loss_without_recompiling() -> None:
    optimizer = make_mdn_optimizer(learning_rate=1e-2)
    state = init_mdn_state(MODEL, optimizer, jax.random.key(0), seq_len=STEPS)
    train_step = make_mdn_train_step(MODEL, optimizer)
    evaluate = make_mdn_evaluator(MODEL, chunk_size=32)
    test = _segments(100, 64)
    fixed_z = sample_z(test.mu, test.logvar, jax.random.key(7))
    test = exact_batch(fixed_z, test.actions, test.rewards, test.dones, test.mask)
    before = evaluate(state.params, test)
    key = jax.random.key(1)
    for step in range(150):  # "epochs" and "tasks" differ only in data values: one compile
        key, batch_key = jax.random.split(key)
        state, metrics = train_step(state, _segments(step, 16), batch_key)
    after = evaluate(state.params, test)
    assert int(state.step) == 150
    assert np.isfinite(metrics["grad_norm"])
    assert float(after["loss"]) < float(before["loss"]) - 0.5, (before, after)
    assert float(after["gmm"]) < float(before["gmm"])
    assert train_step._cache_size() == 1
    # rehearsal batches (16 real float16 + 16 exact float32, cast) share one more compile
    for seed in range(3):
        state, metrics = train_step(state, _rehearsal_like(_segments(seed, 16), seed + 50), key)
        assert np.isfinite(metrics["loss"])
    assert train_step._cache_size() == 2
    # a different task's test set of the same size: no new evaluation compile
    other = _segments(200, 64)
    evaluate(
        state.params, exact_batch(other.mu, other.actions, other.rewards, other.dones, other.mask)
    )
    assert evaluate._cache_size() == 1


def test_exact_latents_are_not_resampled() -> None:
    z = np.random.default_rng(0).normal(size=(2, STEPS, 4)).astype(np.float32)
    batch = exact_batch(z, *(np.zeros((2, STEPS)) for _ in range(4)))
    np.testing.assert_array_equal(sample_z(batch.mu, batch.logvar, jax.random.key(3)), z)
    mu = np.zeros((20000,), np.float16)
    draws = sample_z(mu, np.full_like(mu, np.log(4.0)), jax.random.key(4))
    assert draws.dtype == jnp.float32
    np.testing.assert_allclose(np.std(draws), 2.0, rtol=0.03)


def test_evaluation_equals_mdn_loss() -> None:
    params = MODEL.init(
        jax.random.key(3), jnp.zeros((1, STEPS, 4)), jnp.zeros((1, STEPS), jnp.int32)
    )
    segments = _segments(5, 10, np.float32)
    mask = segments.mask.copy()
    mask[2, 4:] = 0.0
    z = sample_z(segments.mu, segments.logvar, jax.random.key(0))
    exact = exact_batch(z, segments.actions, segments.rewards, segments.dones, mask)
    evaluate = make_mdn_evaluator(MODEL, chunk_size=4)  # 10 segments: 3 chunks, 2 padded
    scores = evaluate(params, exact)
    total, terms = mdn_loss(
        params,
        z,
        segments.actions.astype(np.int32),
        segments.rewards,
        segments.dones,
        mask,
        model=MODEL,
    )
    np.testing.assert_allclose(scores["loss"], total, rtol=1e-5)
    for name, value in terms.items():
        np.testing.assert_allclose(scores[name], value, rtol=1e-5)
    # a fixed key gives the same score twice (mu/logvar path)
    keyed = segments._replace(mask=mask)
    first = evaluate(params, keyed, jax.random.key(11))
    second = evaluate(params, keyed, jax.random.key(11))
    np.testing.assert_array_equal(first["loss"], second["loss"])
