"""V's losses (wmjax.models.losses, V section) against numpy recomputations."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from wmjax.models.losses import (
    KL_TOLERANCE,
    gaussian_kl,
    make_vae_loss,
    vae_loss,
    vae_loss_from_outputs,
)
from wmjax.models.vae import VAE, init_vae_params

B, L = 4, 32


def numpy_kl(mu: np.ndarray, logvar: np.ndarray) -> np.ndarray:
    """Closed form KL(N(mu, sigma^2) || N(0, 1)) per dimension, summed over the last axis."""
    var = np.exp(logvar)
    return np.sum(0.5 * (var + mu**2 - 1.0 - logvar), axis=-1)


def numpy_vae_loss(images, reconstruction, mu, logvar, kl_tolerance):
    reconstruction_b = np.sum((images - reconstruction) ** 2, axis=(1, 2, 3))
    kl_b = numpy_kl(mu, logvar)
    floored = kl_b if kl_tolerance is None else np.maximum(kl_b, kl_tolerance)
    return np.mean(reconstruction_b + floored), np.mean(reconstruction_b), np.mean(kl_b)


def random_outputs(seed: int, size: int = 8):
    rng = np.random.default_rng(seed)
    images = rng.uniform(size=(B, size, size, 3)).astype(np.float32)
    reconstruction = rng.uniform(size=(B, size, size, 3)).astype(np.float32)
    mu = rng.normal(size=(B, L)).astype(np.float32)
    logvar = rng.normal(scale=0.5, size=(B, L)).astype(np.float32)
    return images, reconstruction, mu, logvar


class GaussianKLTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_standard_normal_is_zero(self):
        kl = self.variant(gaussian_kl)(jnp.zeros((B, L)), jnp.zeros((B, L)))
        chex.assert_shape(kl, (B,))
        np.testing.assert_allclose(kl, 0.0, atol=1e-7)

    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_numpy_closed_form(self):
        _, _, mu, logvar = random_outputs(0)
        kl = self.variant(gaussian_kl)(mu, logvar)
        np.testing.assert_allclose(kl, numpy_kl(mu, logvar), rtol=1e-5)
        self.assertTrue(np.all(np.asarray(kl) > 0))

    @chex.variants(with_jit=True, without_jit=True)
    def test_reduces_only_the_last_axis(self):
        mu = jnp.ones((2, 3, L))
        kl = self.variant(gaussian_kl)(mu, jnp.zeros((2, 3, L)))
        chex.assert_shape(kl, (2, 3))
        np.testing.assert_allclose(kl, 0.5 * L, rtol=1e-6)

    def test_gradients(self):
        _, _, mu, logvar = random_outputs(1)
        check_grads(gaussian_kl, (jnp.asarray(mu[:1, :4]), jnp.asarray(logvar[:1, :4])), order=2)

    def test_finite_at_extreme_logvar(self):
        logvar = jnp.array([[-30.0, 30.0, 0.0]])
        kl, grads = jax.value_and_grad(lambda lv: gaussian_kl(jnp.zeros((1, 3)), lv).sum())(logvar)
        self.assertTrue(np.isfinite(kl) and np.all(np.isfinite(grads)))


class VAELossFromOutputsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_numpy(self):
        images, reconstruction, mu, logvar = random_outputs(2)
        for tolerance in (None, KL_TOLERANCE, 1e3):
            loss_fn = self.variant(functools.partial(vae_loss_from_outputs, kl_tolerance=tolerance))
            loss, aux = loss_fn(images, reconstruction, mu, logvar)
            expected = numpy_vae_loss(images, reconstruction, mu, logvar, tolerance)
            np.testing.assert_allclose(loss, expected[0], rtol=1e-5)
            np.testing.assert_allclose(aux["reconstruction"], expected[1], rtol=1e-5)
            np.testing.assert_allclose(aux["kl"], expected[2], rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_tolerance_floor(self):
        images = np.zeros((B, 4, 4, 3), np.float32)
        mu = np.zeros((B, L), np.float32)
        mu[0] = 2.0  # KL 64 > 16; the other rows have KL 0 < 16
        logvar = np.zeros((B, L), np.float32)
        loss_fn = self.variant(functools.partial(vae_loss_from_outputs, kl_tolerance=16.0))
        loss, aux = loss_fn(images, images, mu, logvar)
        np.testing.assert_allclose(loss, (64.0 + 3 * 16.0) / B, rtol=1e-6)
        np.testing.assert_allclose(aux["kl"], 64.0 / B, rtol=1e-6)  # the unfloored mean
        # no gradient reaches the floored rows
        grad_mu = jax.grad(lambda m: loss_fn(images, images, m, logvar)[0])(mu)
        np.testing.assert_allclose(grad_mu[1:], 0.0)
        np.testing.assert_allclose(grad_mu[0], 2.0 / B, rtol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_weights_mask_rows(self):
        images, reconstruction, mu, logvar = random_outputs(3)
        weights = jnp.array([1.0, 1.0, 0.0, 0.0])
        loss_fn = self.variant(functools.partial(vae_loss_from_outputs, kl_tolerance=KL_TOLERANCE))
        masked, masked_aux = loss_fn(images, reconstruction, mu, logvar, weights=weights)
        first_two, first_two_aux = loss_fn(images[:2], reconstruction[:2], mu[:2], logvar[:2])
        np.testing.assert_allclose(masked, first_two, rtol=1e-6)
        np.testing.assert_allclose(masked_aux["kl"], first_two_aux["kl"], rtol=1e-6)


class VAELossTest(chex.TestCase):
    @classmethod
    def setUpClass(cls):
        super().setUpClass()
        cls.model = VAE(formulation="plain")
        cls.params = init_vae_params(cls.model, jax.random.PRNGKey(0))
        cls.images = jnp.asarray(np.random.default_rng(1).uniform(size=(2, 64, 64, 3)), jnp.float32)
        cls.key = jax.random.PRNGKey(2)

    def numpy_reference(self, kl_tolerance):
        """Recompute the loss in numpy from V's encoder/decoder and the documented ε draw."""
        mu, logvar = self.model.apply(self.params, self.images, method=VAE.encode)
        eps = jax.random.normal(self.key, mu.shape)
        z = np.asarray(mu) + np.exp(0.5 * np.asarray(logvar)) * np.asarray(eps)
        recon = self.model.apply(self.params, jnp.asarray(z), method=VAE.decode)
        return numpy_vae_loss(
            np.asarray(self.images),
            np.asarray(recon),
            np.asarray(mu),
            np.asarray(logvar),
            kl_tolerance,
        )

    @chex.variants(with_jit=True, without_jit=True)
    def test_matches_numpy_recomputation(self):
        for tolerance in (KL_TOLERANCE, None):
            loss_fn = self.variant(
                functools.partial(vae_loss, model=self.model, kl_tolerance=tolerance)
            )
            loss, aux = loss_fn(self.params, self.images, self.key)
            expected = self.numpy_reference(tolerance)
            np.testing.assert_allclose(loss, expected[0], rtol=1e-5)
            np.testing.assert_allclose(aux["reconstruction"], expected[1], rtol=1e-5)
            np.testing.assert_allclose(aux["kl"], expected[2], rtol=1e-4)

    @chex.variants(with_jit=True, without_jit=True)
    def test_make_vae_loss_closes_over_model(self):
        loss, _ = self.variant(make_vae_loss(self.model))(self.params, self.images, self.key)
        direct, _ = vae_loss(self.params, self.images, self.key, model=self.model)
        np.testing.assert_allclose(loss, direct, rtol=1e-6)
