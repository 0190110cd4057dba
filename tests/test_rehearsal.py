"""Pseudo-rollouts: determinism, the recurrence, sampling statistics, policies, done masks, the
rehearsal batch mixer, and one compile across snapshots."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmjax.models.controller import Controller
from wmjax.models.losses import mdn_loss
from wmjax.models.mdn_rnn import MDNRNN, MDNOutputs
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.rehearsal import (
    Rollouts,
    Snapshot,
    make_generator,
    make_rehearsal_batch,
    mixture_from_noise,
)
from wmjax.world_model.train_mdn import MDNTrainState, make_mdn_optimizer, make_mdn_train_step

L, H, G, A = 4, 8, 2, 6
MODEL = MDNRNN(latent_dim=L, hidden_size=H, n_mixtures=G, n_actions=A)
CONTROLLER = Controller(n_actions=A, hidden_size=16)


def _init_mdn(seed: int = 0):
    return MODEL.init(jax.random.key(seed), jnp.zeros((1, 2, L)), jnp.zeros((1, 2), jnp.int32))


def _init_controller(seed: int = 0):
    return CONTROLLER.init(jax.random.key(seed), jnp.zeros(L), jnp.zeros(H))


def _head_bias(pi, mu, log_sigma, reward=0.0, done_logit=-30.0) -> np.ndarray:
    """Head bias laid out as MDNRNN.head splits it: Π, μ, log σ (each L·G, (L, G) row-major)."""
    parts = [
        np.broadcast_to(np.asarray(x, np.float32), (L, G)).reshape(-1) for x in (pi, mu, log_sigma)
    ]
    return np.concatenate([*parts, [reward, done_logit]]).astype(np.float32)


def _constant_mdn(mu, sigma, reward=0.25, done_logit=-30.0):
    """An M* whose head ignores its input: all weight on mixture 0 = N(mu, sigma²) per dim."""
    params = jax.tree.map(np.array, _init_mdn())
    head = params["params"]["head"]
    head["kernel"] = np.zeros_like(head["kernel"])
    pi = np.zeros((L, G))
    pi[:, 0] = 30.0
    mus = np.full((L, G), 5.0)
    mus[:, 0] = mu
    head["bias"] = _head_bias(pi, mus, np.log(sigma), reward, done_logit)
    return params


GENERATE = make_generator(MODEL, CONTROLLER)


def _assert_rollout_shapes(rollouts: Rollouts, n: int, steps: int) -> None:
    chex.assert_shape(rollouts.z, (n, steps, L))
    chex.assert_shape(
        [rollouts.actions, rollouts.rewards, rollouts.dones, rollouts.mask], (n, steps)
    )
    chex.assert_shape(rollouts.policy_logits, (n, steps, A))
    chex.assert_shape(rollouts.h, (n, steps, H))
    assert rollouts.actions.dtype == jnp.int32
    assert np.all((rollouts.dones >= 0) & (rollouts.dones <= 1))


def test_shapes_with_controller() -> None:
    rollouts = GENERATE(Snapshot(_init_mdn(), _init_controller()), jax.random.key(0), 4, 6)
    _assert_rollout_shapes(rollouts, 4, 6)
    assert np.all(rollouts.policy_logits != 0)  # from C*


def test_same_key_same_rollouts_other_key_other() -> None:
    snapshot = Snapshot(_init_mdn(), _init_controller())
    first = GENERATE(snapshot, jax.random.key(1), 4, 6)
    again = GENERATE(snapshot, jax.random.key(1), 4, 6)
    other = GENERATE(snapshot, jax.random.key(2), 4, 6)
    chex.assert_trees_all_equal(first, again)
    assert not np.allclose(first.z, other.z)
    assert not np.array_equal(first.actions, other.actions)


def test_no_recompilation_across_snapshots() -> None:
    GENERATE(Snapshot(_init_mdn(), _init_controller()), jax.random.key(0), 4, 6)
    compiles = GENERATE.compiled._cache_size()
    for seed in range(1, 4):
        GENERATE(Snapshot(_init_mdn(seed), _init_controller(seed)), jax.random.key(seed), 4, 6)
    GENERATE(Snapshot(_init_mdn(), _init_controller()), jax.random.key(0), 4, 6, temperature=0.5)
    assert GENERATE.compiled._cache_size() == compiles  # temperature is traced too


def test_recurrence_order() -> None:
    """h_t comes from z_t, z_{t+1} from the head on [h_t, a_t], π_t = C*([z_t, h_t])."""
    params = jax.tree.map(np.array, _init_mdn(3))
    lstm = params["params"]["lstm"]
    kernel = np.zeros_like(lstm["input_kernel"])
    kernel[:, 2 * H : 3 * H] = lstm["input_kernel"][:, 2 * H : 3 * H]  # only the g gate reads z
    lstm["input_kernel"] = kernel
    lstm["recurrent_kernel"] = np.zeros_like(lstm["recurrent_kernel"])
    lstm["bias"] = np.concatenate(
        [np.full(H, 30.0), np.full(H, -30.0), np.zeros(H), np.full(H, 30.0)]
    )
    g_kernel = kernel[:, 2 * H : 3 * H]  # so h_t = tanh(tanh(z_t W_g)), from z_t alone
    head = params["params"]["head"]
    pi = np.zeros((L, G))
    pi[:, 0] = 30.0
    head["bias"] = _head_bias(pi, 0.0, -9.0)  # mixture 0, σ = e^-9: z_{t+1} ≈ μ(h_t, a_t)
    head["kernel"][:, : L * G] = 0.0
    head["kernel"][:, 2 * L * G :] = 0.0
    snapshot = Snapshot(params, _init_controller(4))
    rollouts = GENERATE(snapshot, jax.random.key(5), 4, 6)

    np.testing.assert_allclose(rollouts.h, np.tanh(np.tanh(rollouts.z @ g_kernel)), atol=1e-5)
    predicted = MODEL.apply(
        params, rollouts.h[:, :-1], rollouts.actions[:, :-1], method=MDNRNN.head
    )
    np.testing.assert_allclose(rollouts.z[:, 1:], predicted.mu[..., 0], atol=1e-3)
    logits = CONTROLLER.apply(snapshot.controller_params, rollouts.z, rollouts.h).logits
    np.testing.assert_allclose(rollouts.policy_logits, logits, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("temperature", [1.0, 2.0, 0.5])
def test_latent_statistics_match_the_mixture(temperature: float) -> None:
    mu, sigma = np.array([1.5, -2.0, 0.0, 3.0]), 0.3
    snapshot = Snapshot(_constant_mdn(mu, sigma), _init_controller())
    rollouts = GENERATE(snapshot, jax.random.key(0), 500, 16, temperature=temperature)
    z = np.asarray(rollouts.z).reshape(-1, L)  # 8000 draws per dim
    np.testing.assert_allclose(z.mean(0), mu, atol=0.03)
    # σ·sqrt(τ): 0.3, 0.424, 0.212 — a σ·τ or σ-only rule is off by ≥ 17%
    np.testing.assert_allclose(z.std(0), sigma * np.sqrt(temperature), rtol=0.04)
    np.testing.assert_allclose(rollouts.rewards, 0.25, rtol=1e-6)
    assert np.all(rollouts.mask == 1.0)  # done probability ~0: full masks


def test_temperature_sharpens_or_flattens_mixture_choice() -> None:
    params = _constant_mdn(np.zeros(L), 0.01)
    pi = np.zeros((L, G))
    pi[:, 0] = np.log(3.0)  # softmax: 0.75 / 0.25 at τ = 1
    mus = np.zeros((L, G))
    mus[:, 1] = 1.0
    params["params"]["head"]["bias"] = _head_bias(pi, mus, np.log(0.01))
    for temperature, expected in ((1.0, 0.25), (2.0, 1 / (1 + np.sqrt(3.0)))):
        snapshot = Snapshot(params, _init_controller())
        z = GENERATE(snapshot, jax.random.key(1), 500, 16, temperature=temperature).z
        np.testing.assert_allclose(np.mean(np.asarray(z) > 0.5), expected, atol=0.015)


def _one_dim_mixture(pi_logits: np.ndarray, n: int) -> MDNOutputs:
    """Head outputs for n draws of one latent dim whose component g has mean g and σ ≈ 0 (log σ
    at the clamp's floor), so a draw's value is its component index."""
    groups = pi_logits.shape[-1]
    return MDNOutputs(
        pi_logits=np.broadcast_to(pi_logits.astype(np.float32), (n, 1, groups)),
        mu=np.broadcast_to(np.arange(groups, dtype=np.float32), (n, 1, groups)),
        log_sigma=np.full((n, 1, groups), -50.0, np.float32),
        reward=np.zeros(n, np.float32),
        done_logit=np.zeros(n, np.float32),
    )


def test_inverse_cdf_draws_match_the_softmax_exactly() -> None:
    """On an even grid of uniforms the component shares equal softmax(Π/τ) to within the grid
    step, and u just below 1 (or cumulative probabilities that round short of 1) never gives an
    index past the last component."""
    logits = np.array([0.3, -1.0, 2.0, 0.0, -0.5])
    n = 100_000
    u = ((np.arange(n) + 0.5) / n).astype(np.float32)[:, None]  # (n, L = 1)
    sample = jax.jit(mixture_from_noise)
    for temperature in (1.0, 0.5):
        z = sample(_one_dim_mixture(logits, n), u, np.zeros((n, 1), np.float32), temperature)
        components = np.round(np.asarray(z)[:, 0]).astype(int)
        probs = np.exp(logits / temperature) / np.exp(logits / temperature).sum()
        np.testing.assert_allclose(np.bincount(components, minlength=5) / n, probs, atol=2e-5)
    almost_one = np.full((1, 1), np.nextafter(np.float32(1), np.float32(0)))
    top = sample(_one_dim_mixture(np.full(5, 40.0), 1), almost_one, np.zeros((1, 1)), 1.0)
    assert float(top[0, 0]) == pytest.approx(4.0, abs=1e-3)


def test_controller_that_prefers_one_action() -> None:
    controller_params = jax.tree.map(np.array, _init_controller())
    actor = controller_params["params"]["actor"]
    actor["kernel"] = np.zeros_like(actor["kernel"])
    actor["bias"] = np.array([0.0, 0.0, 0.0, 5.0, 0.0, 0.0], np.float32)  # e^5 / (e^5 + 5) = 0.967
    rollouts = GENERATE(Snapshot(_init_mdn(), controller_params), jax.random.key(2), 500, 16)
    share = np.mean(np.asarray(rollouts.actions) == 3)
    np.testing.assert_allclose(share, np.exp(5) / (np.exp(5) + 5), atol=0.01)


def test_random_policy_repeat_rate() -> None:
    """P(a_t = a_{t−1}) = 1/2 + 1/2 · 1/6 = 7/12 (a uniform draw may repeat too)."""
    rollouts = GENERATE(Snapshot(_init_mdn()), jax.random.key(3), 4000, 32)
    _assert_rollout_shapes(rollouts, 4000, 32)
    assert np.all(rollouts.policy_logits == 0)  # no C*: zero (uniform) logits
    actions = np.asarray(rollouts.actions)
    repeat_rate = np.mean(actions[:, 1:] == actions[:, :-1])  # 124,000 transitions, SE 0.0014
    np.testing.assert_allclose(repeat_rate, 7 / 12, atol=0.01)
    np.testing.assert_allclose(
        np.bincount(actions.ravel(), minlength=A) / actions.size, 1 / A, atol=0.01
    )


def test_sampled_done_masks_the_rest() -> None:
    p = 0.2
    params = _constant_mdn(np.zeros(L), 1.0, done_logit=float(np.log(p / (1 - p))))
    T = 32
    rollouts = GENERATE(Snapshot(params), jax.random.key(4), 4000, T)
    mask = np.asarray(rollouts.mask)
    np.testing.assert_allclose(rollouts.dones, p, rtol=1e-5)
    assert np.all(mask[:, 0] == 1.0)
    assert np.all(np.diff(mask, axis=1) <= 0)  # once masked, masked for good
    # the step with the done is valid: E[valid steps] = Σ_{k<T} (1 − p)^k
    expected = (1 - (1 - p) ** T) / p
    np.testing.assert_allclose(mask.sum(1).mean(), expected, atol=0.25)


def test_rehearsal_batch_and_train_step() -> None:
    rng = np.random.default_rng(0)
    T = 6  # a pool of 4 rollouts of length 6: the same compile as the shape tests
    real = MDNBatch(
        mu=rng.normal(size=(4, T, L)).astype(np.float16),
        logvar=np.full((4, T, L), -3.0, np.float16),
        actions=rng.integers(0, A, size=(4, T)).astype(np.uint8),
        rewards=np.zeros((4, T), np.float32),
        dones=np.zeros((4, T), np.float32),
        mask=np.ones((4, T), np.float32),
    )
    params = _constant_mdn(np.zeros(L), 1.0, done_logit=0.0)
    sim = GENERATE(Snapshot(params, _init_controller()), jax.random.key(5), 4, T)
    batch = make_rehearsal_batch(real, sim, jax.random.key(6))
    chex.assert_shape([batch.mu, batch.logvar], (8, T, L))
    chex.assert_shape([batch.actions, batch.rewards, batch.dones, batch.mask], (8, T))
    assert batch.mu.dtype == jnp.float32 and batch.actions.dtype == jnp.int32
    np.testing.assert_array_equal(batch.mu[:4], real.mu.astype(np.float32))
    assert np.all(np.isneginf(batch.logvar[4:]))
    # the simulated half is a draw of distinct pool rollouts, masks and soft dones kept
    matches = [
        int(np.argmin(np.abs(np.asarray(sim.z) - z).sum((1, 2)))) for z in np.asarray(batch.mu[4:])
    ]
    assert len(set(matches)) == 4
    np.testing.assert_array_equal(batch.mask[4:], np.asarray(sim.mask)[matches])
    np.testing.assert_allclose(batch.dones[4:], 0.5)
    assert make_rehearsal_batch(real, sim, jax.random.key(6), n_sim=2).mu.shape == (6, T, L)
    # the train step and the loss accept it; masked simulated steps are out of the loss
    optimizer = make_mdn_optimizer()
    train_step = make_mdn_train_step(MODEL, optimizer)
    state = MDNTrainState(_init_mdn(), optimizer.init(_init_mdn()), jnp.zeros((), jnp.int32))
    _, metrics = train_step(state, batch, jax.random.key(7))
    assert np.isfinite(metrics["loss"])
    sim_only = jax.tree.map(lambda x: x[4:], batch)
    loss, _ = mdn_loss(
        params,
        sim_only.mu,
        sim_only.actions,
        sim_only.rewards,
        sim_only.dones,
        sim_only.mask,
        model=MODEL,
    )
    assert np.isfinite(loss)


def _random_mdn(seed: int):
    """M's parameters as N(0, 0.5²) draws of `MODEL`'s shapes: the head reads h, so every step's
    loss reaches the LSTM's parameters through its gradient."""
    shapes = jax.eval_shape(
        MODEL.init, jax.random.key(0), jnp.zeros((1, 2, L)), jnp.zeros((1, 2), jnp.int32)
    )
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: 0.5 * rng.standard_normal(s.shape, np.float32), shapes)


def _batch_with_garbage_in_masked_steps(garbage: str) -> MDNBatch:
    """Three segments of 8 steps, valid for 8, 5 and 1 steps (prefix masks, as generated);
    the masked steps hold zeros ("none") or large finite garbage of two kinds."""
    rng = np.random.default_rng(0)
    b, t = 3, 8
    mask = (np.arange(t)[None] < np.array([[8], [5], [1]])).astype(np.float32)
    batch = MDNBatch(
        mu=rng.normal(size=(b, t, L)).astype(np.float32),
        logvar=np.full((b, t, L), -3.0, np.float32),
        actions=rng.integers(0, A, (b, t)).astype(np.int32),
        rewards=rng.choice([-1.0, 0.0, 1.0], (b, t)).astype(np.float32),
        dones=np.zeros((b, t), np.float32),
        mask=mask,
    )
    masked = mask == 0
    if garbage == "none":
        fill = dict(mu=0.0, logvar=-3.0, actions=0, rewards=0.0, dones=0.0)
    elif garbage == "large":
        fill = dict(mu=1e4, logvar=20.0, actions=A - 1, rewards=1e6, dones=1.0)
    else:  # "mixed": other large values, different per step
        other = np.random.default_rng(1)
        fill = dict(
            mu=other.normal(scale=3e3, size=(masked.sum(), L)),
            logvar=other.uniform(-20, 20, size=(masked.sum(), L)),
            actions=other.integers(0, A, masked.sum()),
            rewards=other.uniform(-1e5, 1e5, masked.sum()),
            dones=other.uniform(0, 1, masked.sum()),
        )
    fields = {name: np.array(getattr(batch, name)) for name in fill}
    for name, value in fill.items():
        fields[name][masked] = value
    return batch._replace(**fields)


def test_masked_steps_change_neither_the_loss_nor_its_gradients() -> None:
    """Masked steps are out of M's loss: large finite garbage (two kinds) in every field of
    the masked steps (μ, log σ², action, reward, done) gives the same loss, terms and
    gradients under jit, exactly (z = μ + exp(½ log σ²)·ε as the train step draws it, with a
    fixed ε); changing one valid step does not."""
    params = _random_mdn(3)
    value_and_grad = jax.jit(
        jax.value_and_grad(
            lambda p, z, a, r, d, m: mdn_loss(p, z, a, r, d, m, model=MODEL), has_aux=True
        )
    )

    eps = np.random.default_rng(2).normal(size=(3, 8, L))

    def loss_and_grads(batch: MDNBatch):
        z = (batch.mu + np.exp(0.5 * batch.logvar) * eps).astype(np.float32)  # the step's draw
        return value_and_grad(params, z, batch.actions, batch.rewards, batch.dones, batch.mask)

    clean = _batch_with_garbage_in_masked_steps("none")
    reference = loss_and_grads(clean)
    assert np.isfinite(reference[0][0])
    for garbage in ("large", "mixed"):
        chex.assert_trees_all_equal(
            loss_and_grads(_batch_with_garbage_in_masked_steps(garbage)), reference
        )
    # the comparison can fail: the reward of row 1's last valid step (step 4) counts
    clean.rewards[1, 4] += 1.0
    (loss, terms), grads = loss_and_grads(clean)
    assert terms["reward"] != reference[0][1]["reward"] and loss != reference[0][0]
    head_bias = grads["params"]["head"]["bias"]
    assert not np.array_equal(head_bias, reference[1]["params"]["head"]["bias"])


def test_rollouts_fields() -> None:
    assert Rollouts._fields == ("z", "actions", "rewards", "dones", "policy_logits", "h", "mask")
