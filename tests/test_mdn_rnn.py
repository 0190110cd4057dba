"""M and C modules: shapes, equality with flax's LSTMCell, step loop == sequence."""

from __future__ import annotations

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wmjax.models.controller import Controller
from wmjax.models.mdn_rnn import MDNRNN, FusedLSTM, lstm_sequence, zero_carry


def test_fused_lstm_equals_linen_lstm_cell() -> None:
    cell = nn.LSTMCell(features=8)
    x = jax.random.normal(jax.random.key(0), (3, 5))
    carry = (
        jax.random.normal(jax.random.key(1), (3, 8)),
        jax.random.normal(jax.random.key(2), (3, 8)),
    )
    linen = cell.init(jax.random.key(3), carry, x)["params"]
    fused = {
        "input_kernel": jnp.concatenate([linen[f"i{g}"]["kernel"] for g in "ifgo"], axis=1),
        "recurrent_kernel": jnp.concatenate([linen[f"h{g}"]["kernel"] for g in "ifgo"], axis=1),
        "bias": jnp.concatenate([linen[f"h{g}"]["bias"] for g in "ifgo"]),
    }
    (c_ref, h_ref), out_ref = cell.apply({"params": linen}, carry, x)
    (c, h), out = FusedLSTM(5, 8).apply({"params": fused}, carry, x)
    np.testing.assert_allclose(c, c_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h, h_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out, out_ref, rtol=1e-5, atol=1e-6)


def test_default_sizes_and_shapes() -> None:
    model = MDNRNN()
    z = jnp.zeros((2, 4, 32))
    actions = jnp.zeros((2, 4), jnp.int32)
    params = model.init(jax.random.key(0), z, actions)
    assert params["params"]["head"]["kernel"].shape == (256 + 6, 482)
    outputs, h = model.apply(params, z, actions)
    for name in ("pi_logits", "mu", "log_sigma"):
        chex.assert_shape(getattr(outputs, name), (2, 4, 32, 5))
    chex.assert_shape([outputs.reward, outputs.done_logit], (2, 4))
    chex.assert_shape(h, (2, 4, 256))


def test_step_loop_equals_sequence() -> None:
    model = MDNRNN(latent_dim=4, hidden_size=16, n_mixtures=3)
    z = jax.random.normal(jax.random.key(0), (3, 7, 4))
    actions = jax.random.randint(jax.random.key(1), (3, 7), 0, 6)
    params = model.init(jax.random.key(2), z, actions)
    sequence_outputs, sequence_h = model.apply(params, z, actions)
    step = jax.jit(lambda c, z_t, a_t: model.apply(params, c, z_t, a_t, method=MDNRNN.step))
    carry = zero_carry((3,), 16)
    for t in range(7):
        carry, outputs = step(carry, z[:, t], actions[:, t])
        np.testing.assert_allclose(carry[1], sequence_h[:, t], rtol=1e-5, atol=1e-6)
        for got, want in zip(outputs, sequence_outputs, strict=True):
            np.testing.assert_allclose(got, want[:, t], rtol=1e-5, atol=1e-6)
    # the separate lstm_step / head entry points compose to the same step
    carry = model.apply(params, zero_carry((3,), 16), z[:, 0], method=MDNRNN.lstm_step)
    head = model.apply(params, carry[1], actions[:, 0], method=MDNRNN.head)
    np.testing.assert_allclose(head.mu, sequence_outputs.mu[:, 0], rtol=1e-5, atol=1e-6)


def test_head_reads_the_action() -> None:
    model = MDNRNN(latent_dim=4, hidden_size=8, n_mixtures=2)
    z = jnp.ones((1, 2, 4))
    params = model.init(jax.random.key(0), z, jnp.zeros((1, 2), jnp.int32))
    a0, _ = model.apply(params, z, jnp.zeros((1, 2), jnp.int32))
    a1, _ = model.apply(params, z, jnp.ones((1, 2), jnp.int32))
    assert not np.allclose(a0.mu, a1.mu)


def test_controller_shapes() -> None:
    controller = Controller()
    z, h = jnp.zeros((5, 32)), jnp.zeros((5, 256))
    params = controller.init(jax.random.key(0), z, h)
    assert params["params"]["hidden"]["kernel"].shape == (288, 512)
    outputs = controller.apply(params, z, h)
    chex.assert_shape(outputs.logits, (5, 6))
    chex.assert_shape(outputs.value, (5,))
    unbatched = controller.apply(params, z[0], h[0])
    chex.assert_shape([unbatched.logits, unbatched.value], [(6,), ()])


def test_lstm_sequence_gradient_equals_autodiff_of_scan_under_jit() -> None:
    """The hand-written VJP of `lstm_sequence` against JAX's autodiff of a plain scan of the
    flax LSTMCell equations, under `jax.jit`, for every input and both carry outputs, and a
    numpy recomputation of the kernels' gradient Σ_t [x_t; h_{t-1}] ⊗ dgates_t."""
    T, B, L, H = 5, 3, 2, 4
    keys = jax.random.split(jax.random.key(0), 7)
    x = jax.random.normal(keys[0], (T, B, L))
    input_kernel = jax.random.normal(keys[1], (L, 4 * H))
    kernel = jax.random.normal(keys[2], (H, 4 * H))
    bias = jax.random.normal(keys[3], (4 * H,))
    c0, h0 = jax.random.normal(keys[4], (B, H)), jax.random.normal(keys[5], (B, H))
    weights = jax.random.normal(keys[6], (T, B, H))

    def reference(x, input_kernel, kernel, bias, c0, h0):
        def body(carry, x_t):
            c, h = carry
            gates = x_t @ input_kernel + bias + h @ kernel
            i, f, g, o = jnp.split(gates, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (c, h), h

        (c, h), hs = jax.lax.scan(body, (c0, h0), x)
        return hs, (c, h)

    def objective(fn):
        def scalar(*args):
            hs, (c, h) = fn(*args)
            return jnp.sum(hs * weights) + jnp.sum(jnp.sin(c)) + jnp.sum(h**2)

        return scalar

    args = (x, input_kernel, kernel, bias, c0, h0)
    ours = jax.jit(lstm_sequence)(*args)
    chex.assert_trees_all_close(ours, reference(*args), rtol=1e-5, atol=1e-6)
    argnums = (0, 1, 2, 3, 4, 5)
    grads = jax.jit(jax.grad(objective(lstm_sequence), argnums=argnums))(*args)
    expected = jax.grad(objective(reference), argnums=argnums)(*args)
    chex.assert_trees_all_close(grads, expected, rtol=1e-4, atol=1e-5)

    # the kernels' gradient from the pre-activations' gradient, recomputed in numpy
    def through_gates(gates_delta):
        def body(carry, inputs):
            c, h = carry
            x_t, delta = inputs
            gates = x_t @ input_kernel + bias + h @ kernel + delta
            i, f, g, o = jnp.split(gates, 4, axis=-1)
            c = jax.nn.sigmoid(f) * c + jax.nn.sigmoid(i) * jnp.tanh(g)
            h = jax.nn.sigmoid(o) * jnp.tanh(c)
            return (c, h), h

        (c, h), hs = jax.lax.scan(body, (c0, h0), (x, gates_delta))
        return jnp.sum(hs * weights) + jnp.sum(jnp.sin(c)) + jnp.sum(h**2)

    d_gates = np.asarray(jax.grad(through_gates)(jnp.zeros((T, B, 4 * H))), np.float64)
    hs = np.asarray(reference(*args)[0], np.float64)
    h_prev = np.concatenate([np.asarray(h0, np.float64)[None], hs[:-1]])
    inputs = np.concatenate([np.asarray(x, np.float64), h_prev], axis=-1)
    d_kernels = np.einsum("tbk,tbg->kg", inputs, d_gates)
    np.testing.assert_allclose(grads[1], d_kernels[:L], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(grads[2], d_kernels[L:], rtol=1e-4, atol=1e-5)
