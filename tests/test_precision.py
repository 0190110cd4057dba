"""`precision.compute_dtype` (wmjax.models.precision): float32 is the plain op bit for bit;
bfloat16 changes every loss of V, M and C, their gradients and one training step by a bounded
amount (bf16 inputs carry 8 bits of mantissa, ~0.4 % per rounding; float32 accumulation)."""

from __future__ import annotations

import functools
import types

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmjax.config import ConfigError, ExperimentConfig, PrecisionConfig, VAEConfig
from wmjax.models import precision
from wmjax.models.controller import Controller
from wmjax.models.losses import a2c_loss, controller_distillation_loss, mdn_loss
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.vae import VAE
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.train_mdn import init_mdn_state, make_mdn_optimizer, make_mdn_train_step
from wmjax.world_model.train_vae import (
    init_vae_train_state,
    make_vae_optimizer,
    make_vae_train_step,
    stored_state,
    training_state,
)

KEY = jax.random.key(0)


def _relative(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12))


def _cosine(a, b) -> float:
    """Cosine between two pytrees, as flat vectors."""
    flat = [
        np.concatenate([np.ravel(x) for x in jax.tree.leaves(t)]).astype(np.float64) for t in (a, b)
    ]
    return float(flat[0] @ flat[1] / (np.linalg.norm(flat[0]) * np.linalg.norm(flat[1])))


def test_float32_helpers_are_the_plain_ops_bit_for_bit() -> None:
    rng = np.random.default_rng(0)
    x, w = rng.normal(size=(5, 7)).astype(np.float32), rng.normal(size=(7, 3)).astype(np.float32)
    chex.assert_trees_all_equal(jax.jit(precision.matmul)(x, w), jax.jit(jnp.matmul)(x, w))
    images = rng.normal(size=(2, 8, 8, 3)).astype(np.float32)
    kernel = rng.normal(size=(2, 2, 3, 4)).astype(np.float32)
    kwargs = dict(
        window_strides=(1, 1), padding="VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    chex.assert_trees_all_equal(
        jax.jit(lambda a, b: precision.conv(a, b, **kwargs))(images, kernel),
        jax.jit(lambda a, b: jax.lax.conv_general_dilated(a, b, **kwargs))(images, kernel),
    )
    assert precision.dense_kwargs("float32") == {}


def test_bfloat16_matmul_rounds_the_inputs_and_accumulates_in_float32() -> None:
    rng = np.random.default_rng(1)
    x, w = (
        rng.normal(size=(4, 256)).astype(np.float32),
        rng.normal(size=(256, 5)).astype(np.float32),
    )
    ours = jax.jit(lambda a, b: precision.matmul(a, b, "bfloat16"))(x, w)
    assert ours.dtype == jnp.float32
    rounded = [
        np.asarray(jnp.asarray(v, jnp.bfloat16).astype(jnp.float32), np.float64) for v in (x, w)
    ]
    np.testing.assert_allclose(np.asarray(ours), rounded[0] @ rounded[1], rtol=1e-5, atol=1e-4)
    assert _relative(x.astype(np.float64) @ w, ours) > 1e-4  # it is not float32


@pytest.mark.parametrize(
    "make",
    [
        lambda: PrecisionConfig(compute_dtype="float16"),
        lambda: ExperimentConfig(
            precision=PrecisionConfig("bfloat16"), vae=VAEConfig(formulation="plain")
        ),
    ],
)
def test_the_config_names_the_field(make) -> None:
    with pytest.raises(ConfigError, match=r"^precision\.compute_dtype="):
        make()


def _mdn_batch(seed: int = 0, b: int = 4, t: int = 16, latent: int = 32):
    rng = np.random.default_rng(seed)
    return MDNBatch(
        mu=rng.normal(size=(b, t, latent)).astype(np.float32),
        logvar=np.full((b, t, latent), -4.0, np.float32),
        actions=rng.integers(0, 6, (b, t)).astype(np.int32),
        rewards=rng.integers(-1, 2, (b, t)).astype(np.float32),
        dones=(rng.random((b, t)) < 0.05).astype(np.float32),
        mask=np.ones((b, t), np.float32),
    )


def test_mdn_loss_gradient_and_train_step_in_bfloat16_stay_close() -> None:
    batch = _mdn_batch()
    optimizer = make_mdn_optimizer()
    state = init_mdn_state(MDNRNN(), optimizer, KEY, seq_len=16)
    losses, grads, steps = {}, {}, {}
    for dtype in ("float32", "bfloat16"):
        model = MDNRNN(compute_dtype=dtype)
        loss_fn = functools.partial(mdn_loss, model=model)
        args = (batch.mu, batch.actions, batch.rewards, batch.dones, batch.mask)
        loss_and_grad = jax.value_and_grad(lambda p, f=loss_fn, a=args: f(p, *a)[0])
        losses[dtype], grads[dtype] = jax.jit(loss_and_grad)(state.params)  # one compile
        steps[dtype] = make_mdn_train_step(model, optimizer)(state, batch, KEY)[0].params
    assert _relative(losses["float32"], losses["bfloat16"]) < 5e-3
    # the gradient of the recurrent kernel goes through the hand-written VJP's bf16 matmuls
    for path in (("lstm", "recurrent_kernel"), ("lstm", "input_kernel"), ("head", "kernel")):
        g32, g16 = (
            functools.reduce(dict.get, path, g["params"])
            for g in (grads["float32"], grads["bfloat16"])
        )
        assert _relative(g32, g16) < 5e-2, path
    # one Adam step (its first: about lr·sign(g), so any near-zero gradient may flip)
    update32 = optax.tree.sub(steps["float32"], state.params)
    update16 = optax.tree.sub(steps["bfloat16"], state.params)
    assert _cosine(update32, update16) > 0.95


def test_vae_loss_and_train_step_in_bfloat16_stay_close() -> None:
    """V's loss (reported by the step, before its update) and one Adam step."""
    frames = np.asarray(jax.random.randint(KEY, (4, 64, 64, 3), 0, 256), np.uint8)
    optimizer = make_vae_optimizer()
    updates, losses = {}, {}
    for dtype in ("float32", "bfloat16"):
        model = VAE(compute_dtype=dtype)
        state = init_vae_train_state(model, optimizer, jax.random.PRNGKey(3))
        initial = jax.tree.map(np.array, state.params)
        step = make_vae_train_step(model, optimizer, 16.0)
        new, metrics = step(training_state(model, state), frames)
        updates[dtype] = optax.tree.sub(stored_state(model, new).params, initial)
        losses[dtype] = metrics["loss"]
    assert _relative(losses["float32"], losses["bfloat16"]) < 5e-3
    # Adam's first step is about lr·sign(g): near-zero gradients may flip, most agree
    assert _cosine(updates["float32"], updates["bfloat16"]) > 0.9


def test_controller_losses_in_bfloat16_stay_close() -> None:
    rng = np.random.default_rng(2)
    z = rng.normal(size=(5, 8, 32)).astype(np.float32)
    h = rng.uniform(-1, 1, size=(5, 8, 256)).astype(np.float32)

    batch = types.SimpleNamespace(
        z=z,
        h=h,
        actions=rng.integers(0, 6, (5, 8)).astype(np.int32),
        returns=rng.normal(size=(5, 8)).astype(np.float32),
        mask=np.ones((5, 8), np.float32),
        teacher_logits=(3 * rng.normal(size=(5, 8, 6))).astype(np.float32),
    )
    params = Controller().init(KEY, z[0], h[0])
    values = {}
    for dtype in ("float32", "bfloat16"):
        model = Controller(compute_dtype=dtype)
        a2c = jax.jit(
            lambda p, m=model: a2c_loss(p, batch, model=m, value_weight=0.5, entropy_weight=0.01)[0]
        )
        distill = jax.jit(lambda p, m=model: controller_distillation_loss(p, batch, model=m)[0])
        values[dtype] = (a2c(params), distill(params))
    for f32, bf16 in zip(values["float32"], values["bfloat16"], strict=True):
        assert _relative(f32, bf16) < 1e-2


# ---- bfloat16 is really used: the ops take bf16 inputs and the outputs move ----------------------

BF16_FLOOR = 1e-4
"""Least max-relative change of each output of V and M from its float32 twin in bfloat16: one
bf16 rounding of an input is up to 2⁻⁹ ≈ 2e-3, and the outputs below move by 7e-4 to 5e-3; a
model that ignored `compute_dtype` would be its float32 twin, bit for bit (the float32 helpers
are the plain ops: `test_float32_helpers_are_the_plain_ops_bit_for_bit`), and move by 0."""


def _equations(jaxpr):
    """Every equation of `jaxpr` and of the jaxprs nested in it (pjit, scan, custom_vjp)."""
    for eqn in jaxpr.eqns:
        yield eqn
        for value in eqn.params.values():
            for sub in value if isinstance(value, tuple | list) else (value,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    yield from _equations(inner)


def _contraction_dtypes(fn, *args) -> list[tuple[tuple[str, ...], str]]:
    """(input dtypes, output dtype) of every dot_general and convolution `fn` traces to."""
    return [
        (tuple(str(v.aval.dtype) for v in eqn.invars), str(eqn.outvars[0].aval.dtype))
        for eqn in _equations(jax.make_jaxpr(fn)(*args).jaxpr)
        if eqn.primitive.name in ("dot_general", "conv_general_dilated")
    ]


def _random_params(shapes, seed: int, scale: float = 0.3):
    """Normal(0, scale²) leaves of the shapes of `shapes` (an `eval_shape` of an init): no init
    to compile, and no zero biases that would hide a rounding."""
    rng = np.random.default_rng(seed)
    return jax.tree.map(lambda s: scale * rng.standard_normal(s.shape, np.float32), shapes)


def _assert_contractions_in(dtypes, compute: str) -> None:
    assert dtypes, "no dot_general or convolution traced"
    for inputs, output in dtypes:
        assert inputs == (compute, compute) and output == "float32", (inputs, output)


def test_bfloat16_mdn_rnn_multiplies_in_bfloat16_and_its_outputs_move() -> None:
    """M in bfloat16: every matmul of its forward (input projection, recurrence, head) takes
    bf16 inputs and returns float32, and every output (Π, μ, log σ, reward, done, h) differs
    from the float32 twin's by more than BF16_FLOOR."""
    size = dict(latent_dim=4, hidden_size=8, n_mixtures=2)
    rng = np.random.default_rng(5)
    z = rng.normal(size=(2, 6, 4)).astype(np.float32)
    actions = rng.integers(0, 6, (2, 6)).astype(np.int32)
    params = _random_params(jax.eval_shape(MDNRNN(**size).init, KEY, z, actions), seed=6)
    outputs, dtypes = {}, {}
    for dtype in ("float32", "bfloat16"):
        model = MDNRNN(**size, compute_dtype=dtype)
        dtypes[dtype] = _contraction_dtypes(model.apply, params, z, actions)
        outputs[dtype] = jax.tree.leaves(jax.jit(model.apply)(params, z, actions))
    _assert_contractions_in(dtypes["float32"], "float32")
    _assert_contractions_in(dtypes["bfloat16"], "bfloat16")
    assert len(dtypes["bfloat16"]) == len(dtypes["float32"])  # every one of them, none left out
    assert len(outputs["float32"]) == 6
    for f32, bf16 in zip(outputs["float32"], outputs["bfloat16"], strict=True):
        assert bf16.dtype == jnp.float32
        assert _relative(f32, bf16) > BF16_FLOOR


def test_bfloat16_vae_convolves_in_bfloat16_and_its_latents_move() -> None:
    """V in bfloat16 (the fast formulation): every convolution and matmul of encode + decode
    takes bf16 inputs and returns float32; the encoder's μ and log σ² differ from the float32
    twin's by more than BF16_FLOOR."""
    rng = np.random.default_rng(7)
    images = rng.uniform(size=(2, 64, 64, 3)).astype(np.float32)
    shapes = jax.eval_shape(VAE(latent_dim=4).init, KEY, images, KEY)
    params = _random_params(shapes, seed=8, scale=0.05)
    latents, dtypes = {}, {}
    for dtype in ("float32", "bfloat16"):
        model = VAE(latent_dim=4, compute_dtype=dtype)
        dtypes[dtype] = _contraction_dtypes(model.apply, params, images, KEY)
        encode = jax.jit(functools.partial(model.apply, method=VAE.encode))
        latents[dtype] = encode(params, images)
    _assert_contractions_in(dtypes["float32"], "float32")
    _assert_contractions_in(dtypes["bfloat16"], "bfloat16")
    assert len(dtypes["bfloat16"]) == len(dtypes["float32"]) == 11  # 7 convs, 4 dense
    for f32, bf16 in zip(latents["float32"], latents["bfloat16"], strict=True):
        assert bf16.dtype == jnp.float32
        assert _relative(f32, bf16) > BF16_FLOOR
