"""V: the conv VAE module (both formulations), its train step, training loop and encoder."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmjax.config import VAEConfig
from wmjax.models import vae as vae_lib
from wmjax.models.losses import KL_TOLERANCE, chained_vae_loss, make_vae_loss
from wmjax.models.vae import VAE, init_vae_params
from wmjax.world_model.encode import encode_dataset, make_vae_encoder
from wmjax.world_model.train_vae import (
    _encoder_chunks,
    evaluate_vae,
    init_vae_train_state,
    make_vae_eval_step,
    make_vae_train_step,
    stored_state,
    train_vae,
    training_state,
)

FAST, PLAIN = VAE(formulation="fast"), VAE(formulation="plain")
FAST_XLA_CONV = VAE(formulation="fast", patches=False)  # vae.patch_products=false
PARAM_COUNT = 4_348_547


@pytest.fixture(scope="module")
def params():
    return init_vae_params(PLAIN, jax.random.PRNGKey(0))


@pytest.fixture(scope="module")
def images():
    return jnp.asarray(np.random.default_rng(1).uniform(size=(2, 64, 64, 3)), jnp.float32)


def normal(seed: int, shape: tuple[int, ...]) -> jax.Array:
    """Test inputs from numpy (an eager jax.random draw costs a slow XLA compile per shape)."""
    return jnp.asarray(np.random.default_rng(seed).normal(size=shape), jnp.float32)


def synthetic_frames(count: int, seed: int) -> np.ndarray:
    """uint8 frames (count, 64, 64, 3): a few coloured rectangles on a dark background."""
    rng = np.random.default_rng(seed)
    frames = np.full((count, 64, 64, 3), 20, np.uint8)
    for frame in frames:
        for _ in range(3):
            top, left = rng.integers(0, 48, size=2)
            frame[top : top + 16, left : left + 16] = rng.integers(60, 255, size=3)
    return frames


def tree_max_abs_diff(a, b) -> float:
    """Largest absolute difference over two same-structured pytrees (in numpy: no compiles)."""
    pairs = zip(jax.tree.leaves(jax.device_get(a)), jax.tree.leaves(jax.device_get(b)), strict=True)
    return max(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in pairs)


# ---- the network --------------------------------------------------------------------------------


def test_parameter_count_and_layout(params):
    assert sum(leaf.size for leaf in jax.tree.leaves(params)) == PARAM_COUNT
    fast_params = init_vae_params(FAST, jax.random.PRNGKey(0))
    assert jax.tree.structure(fast_params) == jax.tree.structure(params)
    assert tree_max_abs_diff(fast_params, params) == 0.0  # same init, same kernel shapes
    assert params["params"]["encoder_convs_0"]["kernel"].shape == (4, 4, 3, 32)
    assert params["params"]["decoder_deconvs_0"]["kernel"].shape == (5, 5, 1024, 128)
    assert params["params"]["decoder_deconvs_3"]["kernel"].shape == (6, 6, 32, 3)


def test_output_shapes(params, images):
    @jax.jit
    def run(params, images, key):
        mu, logvar = FAST.apply(params, images, method=VAE.encode)
        decoded = FAST.apply(params, mu, method=VAE.decode)
        return mu, logvar, decoded, FAST.apply(params, images, key)

    mu, logvar, decoded, (reconstruction, mu2, logvar2) = run(params, images, jax.random.PRNGKey(3))
    assert mu.shape == logvar.shape == (2, 32)
    assert decoded.shape == reconstruction.shape == (2, 64, 64, 3)
    assert bool(jnp.all((decoded > 0) & (decoded < 1)))
    np.testing.assert_allclose(mu2, mu, atol=1e-6)
    np.testing.assert_allclose(logvar2, logvar, atol=1e-6)


def test_unknown_formulation_is_rejected(params, images):
    with pytest.raises(ValueError, match="formulation"):
        VAE(formulation="fancy").apply(params, images, method=VAE.encode)


@pytest.mark.parametrize("size,kernel", [(31, 4), (14, 4), (9, 2)])
def test_space_to_depth_conv_equals_strided_conv(size, kernel):
    x, w = normal(size, (2, size, size + 1, 3)), normal(kernel, (kernel, kernel, 3, 5))
    expected = jax.lax.conv_general_dilated(
        x, w, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    got = jax.jit(vae_lib.conv_stride2_via_space_to_depth)(x, w)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=1e-5)


@pytest.mark.parametrize("size,kernel,channels", [(31, 4, 3), (15, 2, 12), (7, 3, 5), (2, 1, 4)])
def test_gemm_conv_equals_lax_conv(size, kernel, channels):
    x = normal(size, (3, size, size + 2, channels))
    w = normal(kernel, (kernel, kernel, channels, 7))
    expected = jax.lax.conv_general_dilated(
        x, w, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    got = jax.jit(lambda x, w: vae_lib.conv_stride1_valid(x, w, gemm=True))(x, w)
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, atol=2e-5 * kernel * kernel * channels)


@pytest.mark.parametrize("size,kernel,channels", [(17, 3, 4), (9, 2, 6)])
def test_kernel_grad_gemm_conv_equals_lax_conv_and_its_gradients(size, kernel, channels):
    x = normal(size, (3, size, size + 1, channels))
    w = normal(kernel, (kernel, kernel, channels, 5))
    out_grad = normal(size + kernel, (3, size - kernel + 1, size - kernel + 2, 5))

    def lax_conv(x, w):
        dims = ("NHWC", "HWIO", "NHWC")
        return jax.lax.conv_general_dilated(x, w, (1, 1), "VALID", dimension_numbers=dims)

    def product_conv(x, w):
        return vae_lib.conv_stride1_valid(x, w, kernel_grad_gemm=True)

    def value_and_vjp(conv):
        out, vjp = jax.vjp(conv, x, w)
        return (out, *vjp(out_grad))

    expected = jax.jit(lambda: value_and_vjp(lax_conv))()
    got = jax.jit(lambda: value_and_vjp(product_conv))()
    # the forward and the input's gradient are XLA's own ops: the same numbers
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1])
    np.testing.assert_allclose(got[2], expected[2], atol=2e-5 * got[0].size / 5)


def test_encode_frozen_equals_plain_encode(params, images):
    expected = jax.jit(lambda p, x: PLAIN.apply(p, x, method=VAE.encode))(params, images)
    frozen = jax.jit(lambda p, x: FAST.apply(p, x, method=VAE.encode_frozen))(params, images)
    assert tree_max_abs_diff(frozen, expected) <= 1e-5
    # the plain formulation has no gemm path: encode_frozen is its encode
    plain_frozen = jax.jit(lambda p, x: PLAIN.apply(p, x, method=VAE.encode_frozen))(params, images)
    assert tree_max_abs_diff(plain_frozen, expected) == 0.0


@pytest.mark.parametrize("size,kernel", [(1, 5), (5, 5), (4, 6), (3, 3)])
def test_phase_conv_transpose_equals_flax_and_lax(size, kernel):
    x, w = normal(size, (2, size, size + 1, 3)), normal(kernel, (kernel, kernel, 3, 5))
    layer = nn.ConvTranspose(5, (kernel, kernel), (2, 2), padding="VALID", use_bias=False)
    expected = layer.apply({"params": {"kernel": w}}, x)
    lax_expected = jax.lax.conv_transpose(
        x, w, (2, 2), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    np.testing.assert_allclose(expected, lax_expected, atol=1e-5)
    got = jax.jit(vae_lib.conv_transpose_stride2_via_phases)(x, w)
    assert got.shape == expected.shape == (2, 2 * size + kernel - 2, 2 * size + kernel, 5)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    if size == 1:
        pixel = x[:, :, :1]
        np.testing.assert_allclose(
            jax.jit(vae_lib.conv_transpose_of_1x1_as_dense)(pixel, w),
            layer.apply({"params": {"kernel": w}}, pixel),
            atol=1e-5,
        )


@pytest.mark.parametrize("fast", [FAST, FAST_XLA_CONV], ids=["patches", "xla_conv"])
def test_fast_equals_plain_outputs_and_gradients(params, images, fast):
    key = jax.random.PRNGKey(4)
    fast_out = jax.jit(fast.apply)(params, images, key)
    plain_out = jax.jit(PLAIN.apply)(params, images, key)
    assert tree_max_abs_diff(fast_out, plain_out) <= 1e-5

    # Gradients in float64: in float32 the two formulations' ~1e-7 rounding differences flip
    # the ReLU mask of the odd pre-activation within 1e-7 of 0, which moves encoder gradients
    # by up to a few percent and says nothing about the formulations themselves.
    with jax.enable_x64(True):
        params64 = jax.tree.map(lambda leaf: np.asarray(leaf, np.float64), params)
        images64 = np.asarray(images, np.float64)

        def grads(model):
            loss_fn = make_vae_loss(model, KL_TOLERANCE)
            return jax.device_get(
                jax.jit(jax.grad(lambda p: loss_fn(p, images64, key)[0]))(params64)
            )

        fast_grads, plain_grads = grads(fast), grads(PLAIN)
    pairs = zip(jax.tree.leaves(fast_grads), jax.tree.leaves(plain_grads), strict=True)
    for fast_leaf, plain_leaf in pairs:
        assert fast_leaf.dtype == np.float64
        scale = np.max(np.abs(plain_leaf))
        assert scale > 0
        np.testing.assert_allclose(fast_leaf, plain_leaf, rtol=1e-9, atol=1e-12 * scale)


# ---- training -----------------------------------------------------------------------------------


def test_train_step_reduces_loss_and_compiles_once():
    frames = synthetic_frames(8, seed=0)
    optimizer = optax.adam(1e-3)
    step = make_vae_train_step(FAST, optimizer, KL_TOLERANCE)
    state = training_state(FAST, init_vae_train_state(FAST, optimizer, jax.random.PRNGKey(0)))
    losses = []
    for _ in range(6):
        state, metrics = step(state, frames)
        losses.append(float(metrics["loss"]))
    assert set(metrics) == {"loss", "reconstruction", "kl"}
    assert int(state.step) == 6
    assert losses[-1] < 0.8 * losses[0], losses
    other = training_state(FAST, init_vae_train_state(FAST, optimizer, jax.random.PRNGKey(1)))
    step(other, synthetic_frames(8, seed=1))
    assert step._cache_size() == 1


def test_training_layout_gives_ha_layouts_numbers_bit_for_bit(params):
    fast = FAST_XLA_CONV  # XLA's convolutions and the custom VJP; the layout is the same in both
    moved = vae_lib.to_training_layout(params)
    assert moved["params"]["decoder_deconvs_0"]["kernel"].shape == (1024, 25 * 128)
    back = vae_lib.from_training_layout(moved)
    assert jax.tree.all(jax.tree.map(np.array_equal, back, params))
    images = synthetic_frames(4, seed=2)

    optimizer = optax.adam(1e-3)

    def reference_step(state, frames):  # Ha's layout throughout, computed here
        key, sample_key = jax.random.split(state.key)
        images = vae_lib.to_unit_float(frames)

        def loss(p):
            return chained_vae_loss(fast, KL_TOLERANCE, p, images, sample_key, 2)[0]

        grads = jax.grad(loss)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        return state._replace(
            params=optax.apply_updates(state.params, updates),
            opt_state=opt_state,
            step=state.step + 1,
            key=key,
        )

    state = init_vae_train_state(fast, optimizer, jax.random.PRNGKey(2))
    expected = jax.jit(reference_step)(jax.jit(reference_step)(state, images), images)
    step = make_vae_train_step(fast, optimizer, KL_TOLERANCE)
    got = training_state(fast, state)
    for _ in range(2):
        got, _ = step(got, images)
    got = stored_state(fast, got)
    pairs = zip(jax.tree.leaves(got), jax.tree.leaves(expected), strict=True)
    assert all(np.array_equal(a, b) for a, b in pairs)


def test_chained_loss_equals_the_mean_of_the_slices_losses(params):
    images = synthetic_frames(8, seed=3).astype(np.float32) / 255.0
    key = jax.random.PRNGKey(5)
    loss_fn = make_vae_loss(FAST, KL_TOLERANCE)

    def reference(p, chunks):  # slice i with fold_in(key, i), one vae_loss each
        parts = [
            loss_fn(p, part, jax.random.fold_in(key, i))
            for i, part in enumerate(np.split(images, chunks))
        ]
        return jax.tree.map(lambda *values: sum(values) / chunks, *parts)

    def chained(p, chunks, encoder_chunks=None):
        return chained_vae_loss(FAST, KL_TOLERANCE, p, images, key, chunks, encoder_chunks)

    def value_and_grad(loss):  # one compile each: V's whole gradient is the test's cost
        return jax.jit(jax.value_and_grad(loss, has_aux=True))(params)

    (expected, expected_aux), expected_grad = value_and_grad(lambda p: reference(p, 2))
    # two chains; two chains with the encoder in four (the same slices' ε)
    for encoder_chunks in (None, 4):
        (got, got_aux), got_grad = value_and_grad(lambda p, e=encoder_chunks: chained(p, 2, e))
        gap = tree_max_abs_diff((got, got_aux), (expected, expected_aux))
        assert gap <= 1e-5 * float(expected)
        for g, e in zip(jax.tree.leaves(got_grad), jax.tree.leaves(expected_grad), strict=True):
            np.testing.assert_allclose(g, e, atol=1e-4 * float(np.max(np.abs(e))))
    with pytest.raises(ValueError, match="encoder_chunks=3 must be a multiple of chunks=2"):
        chained(params, 2, 3)
    # 3 does not divide 8: one chain, the whole batch's own loss
    one_chain, whole = jax.jit(lambda p: (chained(p, 3), loss_fn(p, images, key)))(params)
    assert tree_max_abs_diff(one_chain, whole) == 0.0


def test_encoder_chains_of_four_images_with_xla_convolutions_only():
    chains = [_encoder_chunks(FAST_XLA_CONV, b, 2) for b in (32, 16, 24, 8, 12, 6)]
    assert chains == [8, 4, 6, 2, None, None]
    assert _encoder_chunks(FAST_XLA_CONV, 32, 1) is None  # one chain: nothing to split
    assert _encoder_chunks(FAST, 32, 2) is None  # patch products: the decoder's chains


def test_evaluate_is_deterministic_and_pads(params):
    frames = synthetic_frames(5, seed=2)
    eval_step = make_vae_eval_step(FAST, KL_TOLERANCE)
    key = jax.random.PRNGKey(5)
    whole = evaluate_vae(eval_step, params, frames, key, batch_size=8)
    again = evaluate_vae(eval_step, params, frames, key, batch_size=8)
    assert whole == again
    assert set(whole) == {"loss", "reconstruction", "kl"}
    # one padded batch of 8 scores the same mean as the unpadded batch of 5
    loss_fn = make_vae_loss(FAST, KL_TOLERANCE)
    direct, _ = jax.jit(loss_fn)(
        params, frames.astype(np.float32) / 255.0, jax.random.fold_in(key, 0)
    )
    np.testing.assert_allclose(whole["loss"], direct, rtol=1e-5)
    assert eval_step._cache_size() == 1


def test_encode_dataset_packs_rollouts(params):
    rollouts = [synthetic_frames(n, seed=n) for n in (5, 19, 0, 3)]
    encoder = make_vae_encoder(FAST)
    encoded = list(encode_dataset(params, rollouts, model=FAST, batch_size=8, encoder=encoder))
    assert len(encoded) == len(rollouts)
    for frames, (mu, logvar) in zip(rollouts, encoded, strict=True):
        assert mu.shape == logvar.shape == (len(frames), 32)
        assert mu.dtype == logvar.dtype == np.float16
        if len(frames):
            expected_mu, expected_logvar = PLAIN.apply(
                params, frames.astype(np.float32) / 255.0, method=VAE.encode
            )
            np.testing.assert_allclose(mu, expected_mu, rtol=2e-3, atol=2e-3)
            np.testing.assert_allclose(logvar, expected_logvar, rtol=2e-3, atol=2e-3)
    assert encoder._cache_size() == 1


def test_train_vae_early_stopping_and_resume(tmp_path):
    train_frames, test_frames = synthetic_frames(40, seed=3), synthetic_frames(12, seed=4)
    # min_delta so large that only the first epoch counts as an improvement
    cfg = VAEConfig(
        batch_size=8, epoch_samples=16, patience=2, min_delta=1e9, max_epochs=2,
        test_samples=8, encode_batch=8, test_batch=8,
    )  # fmt: skip
    run = dict(test_frames=test_frames, progress=False)
    interrupted = train_vae(cfg, train_frames, tmp_path / "resumed", **run)
    assert interrupted.epochs == 2 and len(interrupted.history) == 2
    longer = VAEConfig(**{**cfg.__dict__, "max_epochs": 10})
    resumed = train_vae(longer, train_frames, tmp_path / "resumed", **run)
    assert resumed.epochs == 3  # epochs 2 and 3 brought no gain: patience 2 stops it
    assert resumed.best_epoch == 1 and [h["epoch"] for h in resumed.history] == [1, 2, 3]
    assert resumed.best_test_loss == resumed.history[0]["test_loss"]

    straight = train_vae(longer, train_frames, tmp_path / "straight", **run)
    assert [h["test_loss"] for h in straight.history] == [h["test_loss"] for h in resumed.history]
    assert tree_max_abs_diff(straight.params, resumed.params) == 0.0

    finished = train_vae(longer, train_frames, tmp_path / "straight", **run)  # nothing left to do
    assert finished.epochs == 3 and finished.history == straight.history
