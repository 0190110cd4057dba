"""M and C losses against independent numpy/scipy references, with and without jit."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads
from scipy import special, stats

from wmjax.models.losses import (
    LOG_SIGMA_MAX,
    LOG_SIGMA_MIN,
    bce_with_logits,
    distillation_loss,
    gmm_nll,
    mdn_loss,
    mdn_loss_from_outputs,
)
from wmjax.models.mdn_rnn import MDNRNN, MDNOutputs


def _gmm_inputs(seed: int, batch: tuple[int, ...], latent: int, mixtures: int):
    rng = np.random.default_rng(seed)
    shape = (*batch, latent, mixtures)
    pi = rng.normal(size=shape).astype(np.float32)
    mu = rng.normal(size=shape).astype(np.float32)
    log_sigma = rng.uniform(-1.5, 0.5, size=shape).astype(np.float32)
    x = rng.normal(size=(*batch, latent)).astype(np.float32)
    return pi, mu, log_sigma, x


def _numpy_gmm_nll(pi, mu, log_sigma, x) -> np.ndarray:
    pi, mu, log_sigma, x = (np.asarray(a, np.float64) for a in (pi, mu, log_sigma, x))
    weights = special.softmax(pi, axis=-1)
    density = np.sum(weights * stats.norm.pdf(x[..., None], loc=mu, scale=np.exp(log_sigma)), -1)
    return -np.mean(np.log(density), axis=-1)


class GmmNllTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_one_mixture_is_gaussian_nll(self) -> None:
        _, mu, log_sigma, x = _gmm_inputs(0, (4,), 8, 1)
        nll = self.variant(gmm_nll)(np.zeros_like(mu), mu, log_sigma, x)
        expected = -np.mean(stats.norm.logpdf(x, mu[..., 0], np.exp(log_sigma[..., 0])), -1)
        chex.assert_shape(nll, (4,))
        np.testing.assert_allclose(nll, expected, rtol=1e-5, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_mixture_matches_scipy(self) -> None:
        inputs = _gmm_inputs(1, (3, 7), 32, 5)
        nll = self.variant(gmm_nll)(*inputs)
        chex.assert_shape(nll, (3, 7))
        np.testing.assert_allclose(nll, _numpy_gmm_nll(*inputs), rtol=1e-5, atol=1e-5)

    def test_gradients(self) -> None:
        with jax.enable_x64(True):
            inputs = [jnp.asarray(a, jnp.float64) for a in _gmm_inputs(2, (2,), 3, 4)]
            check_grads(lambda *a: jnp.sum(gmm_nll(*a)), inputs, order=1, modes=("fwd", "rev"))

    @chex.variants(with_jit=True, without_jit=True)
    def test_finite_at_extreme_log_sigma(self) -> None:
        pi, mu, _, _ = _gmm_inputs(3, (4,), 8, 5)
        for log_sigma_value in (-50.0, 50.0):
            log_sigma = np.full_like(mu, log_sigma_value)
            # 40σ (of the clamped σ) from the first component, and 40 units away
            sigma = np.exp(np.clip(log_sigma_value, LOG_SIGMA_MIN, LOG_SIGMA_MAX))
            x = mu[..., 0] + 40.0 * sigma
            x_far = mu[..., 0] + 40.0
            for target in (x, x_far):

                def loss(pi, mu, log_sigma, target=target):
                    return jnp.sum(gmm_nll(pi, mu, log_sigma, target))

                value, grads = self.variant(jax.value_and_grad(loss, argnums=(0, 1, 2)))(
                    pi, mu, log_sigma
                )
                assert np.isfinite(value)
                for grad in grads:
                    assert np.all(np.isfinite(grad))

    @chex.variants(with_jit=True, without_jit=True)
    def test_log_sigma_is_clamped(self) -> None:
        pi, mu, _, x = _gmm_inputs(4, (2,), 4, 3)
        nll = self.variant(gmm_nll)
        np.testing.assert_allclose(
            nll(pi, mu, np.full_like(mu, -50.0), x), nll(pi, mu, np.full_like(mu, LOG_SIGMA_MIN), x)
        )
        np.testing.assert_allclose(
            nll(pi, mu, np.full_like(mu, 50.0), x), nll(pi, mu, np.full_like(mu, LOG_SIGMA_MAX), x)
        )


class BceTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_formula(self) -> None:
        logits = np.linspace(-8, 8, 33).astype(np.float32)
        targets = np.linspace(0, 1, 33).astype(np.float32)  # soft targets
        p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
        expected = -(targets * np.log(p) + (1 - targets) * np.log(1 - p))
        np.testing.assert_allclose(
            self.variant(bce_with_logits)(logits, targets), expected, rtol=1e-5
        )

    @chex.variants(with_jit=True, without_jit=True)
    def test_stable_at_large_logits(self) -> None:
        logits = np.array([-500.0, 500.0, -500.0, 500.0], np.float32)
        targets = np.array([0.0, 1.0, 1.0, 0.0], np.float32)
        value, grad = self.variant(
            jax.value_and_grad(lambda x: jnp.sum(bce_with_logits(x, targets)))
        )(logits)
        np.testing.assert_allclose(value, 1000.0, rtol=1e-6)
        assert np.all(np.isfinite(grad))


class DistillationTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_zero_loss_and_gradient_for_identical_logits(self) -> None:
        logits = np.random.default_rng(0).normal(size=(5, 6)).astype(np.float32)
        loss_and_grad = self.variant(
            jax.value_and_grad(lambda s, t: jnp.sum(distillation_loss(s, t, 0.01)))
        )
        for student in (logits, logits + 3.0):  # identical, and equal up to a constant shift
            value, grad = loss_and_grad(student, logits)
            # the gradient (p_S − p_T)/τ carries 1/τ = 100: float32 rounding of p gives ~1e-5
            np.testing.assert_allclose(value, 0.0, atol=1e-5)
            np.testing.assert_allclose(grad, 0.0, atol=1e-4)
        assert loss_and_grad(logits, logits)[0] == 0.0

    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_kl_and_stops_teacher_gradient(self) -> None:
        rng = np.random.default_rng(1)
        student = rng.normal(size=(4, 6)).astype(np.float32) * 0.02
        teacher = rng.normal(size=(4, 6)).astype(np.float32) * 0.02
        tau = 0.01
        p_t = special.softmax(teacher.astype(np.float64) / tau, axis=-1)
        log_p_s = special.log_softmax(student.astype(np.float64) / tau, axis=-1)
        cross_entropy = -np.sum(p_t * log_p_s, -1)
        entropy = -np.sum(p_t * np.log(p_t), -1)
        loss = self.variant(functools.partial(distillation_loss, tau=tau))
        chex.assert_shape(loss(student, teacher), (4,))
        np.testing.assert_allclose(loss(student, teacher), cross_entropy - entropy, rtol=1e-4)
        teacher_grad = jax.grad(lambda t: jnp.sum(distillation_loss(student, t, tau)))(teacher)
        assert np.all(teacher_grad == 0.0)


# ---- model-level M loss --------------------------------------------------------------------

_TINY = MDNRNN(latent_dim=3, hidden_size=8, n_mixtures=2, n_actions=6)


def _tiny_batch(seed: int, batch: int = 2, steps: int = 5):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(batch, steps, 3)).astype(np.float32)
    actions = rng.integers(0, 6, size=(batch, steps)).astype(np.int32)
    rewards = rng.choice([-1.0, 0.0, 1.0], size=(batch, steps)).astype(np.float32)
    dones = rng.uniform(size=(batch, steps)).astype(np.float32)
    mask = np.ones((batch, steps), np.float32)
    return z, actions, rewards, dones, mask


def _numpy_mdn_loss(outputs: MDNOutputs, z, rewards, dones, mask) -> tuple[float, dict]:
    """Loop-over-steps reference of the documented alignment."""
    outputs = MDNOutputs(*(np.asarray(o, np.float64) for o in outputs))
    gmm, reward, done, n_next, n_steps = 0.0, 0.0, 0.0, 0, 0
    for b in range(z.shape[0]):
        for t in range(z.shape[1]):
            if not mask[b, t]:
                continue
            n_steps += 1
            reward += (outputs.reward[b, t] - rewards[b, t]) ** 2
            p = 1.0 / (1.0 + np.exp(-outputs.done_logit[b, t]))
            done += -(dones[b, t] * np.log(p) + (1 - dones[b, t]) * np.log(1 - p))
            if t + 1 < z.shape[1] and mask[b, t + 1]:
                n_next += 1
                gmm += _numpy_gmm_nll(
                    outputs.pi_logits[b, t],
                    outputs.mu[b, t],
                    outputs.log_sigma[b, t],
                    z[b, t + 1],
                )
    terms = {"gmm": gmm / n_next, "reward": reward / n_steps, "done": done / n_steps}
    return sum(terms.values()) / 3.0, terms


class MdnLossTest(chex.TestCase):
    def setUp(self) -> None:
        super().setUp()
        z, actions, *_ = _tiny_batch(0)
        self.params = _TINY.init(jax.random.key(0), z, actions)
        self.loss = functools.partial(mdn_loss, model=_TINY)

    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_numpy_reference(self) -> None:
        z, actions, rewards, dones, mask = _tiny_batch(1)
        mask[1, 3:] = 0.0  # a rollout that ended at step 2
        total, terms = self.variant(self.loss)(self.params, z, actions, rewards, dones, mask)
        outputs, _ = _TINY.apply(self.params, z, actions)
        expected_total, expected_terms = _numpy_mdn_loss(outputs, z, rewards, dones, mask)
        np.testing.assert_allclose(total, expected_total, rtol=1e-5)
        for name, value in expected_terms.items():
            np.testing.assert_allclose(terms[name], value, rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_masked_steps_do_not_change_the_loss(self) -> None:
        z, actions, rewards, dones, mask = _tiny_batch(2)
        mask[0, 2:] = 0.0
        loss = self.variant(self.loss)
        reference = loss(self.params, z, actions, rewards, dones, mask)
        garbage = np.random.default_rng(9)
        z2, actions2, rewards2, dones2 = z.copy(), actions.copy(), rewards.copy(), dones.copy()
        z2[0, 2:] = garbage.normal(size=z2[0, 2:].shape) * 100
        actions2[0, 2:] = garbage.integers(0, 6, size=3)
        rewards2[0, 2:] = 50.0
        dones2[0, 2:] = 1.0 - dones2[0, 2:]
        changed = loss(self.params, z2, actions2, rewards2, dones2, mask)
        chex.assert_trees_all_close(reference, changed, rtol=1e-6)
        # gradients are unchanged too
        grad = jax.jit(jax.grad(lambda p, *a: self.loss(p, *a)[0]))
        chex.assert_trees_all_close(
            grad(self.params, z, actions, rewards, dones, mask),
            grad(self.params, z2, actions2, rewards2, dones2, mask),
            rtol=1e-5,
            atol=1e-7,
        )

    @chex.variants(with_jit=True, without_jit=True)
    def test_total_is_mean_of_terms(self) -> None:
        batch = _tiny_batch(3)
        outputs, _ = _TINY.apply(self.params, batch[0], batch[1])
        total, terms = self.variant(mdn_loss_from_outputs)(
            outputs, batch[0], batch[2], batch[3], batch[4]
        )
        np.testing.assert_allclose(
            total, (terms["gmm"] + terms["reward"] + terms["done"]) / 3, rtol=1e-6
        )


def test_fully_masked_batch_gives_zero() -> None:
    z, actions, rewards, dones, mask = _tiny_batch(4)
    params = _TINY.init(jax.random.key(1), z, actions)
    total, _ = mdn_loss(params, z, actions, rewards, dones, np.zeros_like(mask), model=_TINY)
    assert total == 0.0
