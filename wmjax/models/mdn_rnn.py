"""M: an LSTM over latents with a mixture-density head (design §3).

Semantics: h_t = LSTM(z_t, h_{t-1}); the head on [h_t, one_hot(a_t)] predicts z_{t+1} (a GMM with G
components per latent dim), the reward r_t and the done logit d_t. The LSTM follows
`flax.linen.LSTMCell` exactly (carry (c, h), output h, gates i, f, g, o; tests check it), but keeps
its input kernel, recurrent kernel and bias as three fused arrays so a sequence runs one product
per step, [W_in; W_h]^T @ [x_t; h_{t-1}], with the batch as columns (`lstm_sequence`).

Entry points of `MDNRNN` (all share one params tree {"lstm": ..., "head": ...}):
  `lstm_step(carry, z_t) -> carry`, `head(h_t, a_t) -> MDNOutputs`,
  `step(carry, z_t, a_t) -> (carry, MDNOutputs)` (acting, rehearsal) and
  `__call__(z, actions, carry=None) -> (MDNOutputs, h)` over (B, T) with h = 0 at the start.

Shape legend: B batch, T time, L latent (32), G mixtures (5), A actions (6), H hidden (256).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from wmjax.models import precision

Carry = tuple[jax.Array, jax.Array]  # (c, h), each (..., H)


class MDNOutputs(NamedTuple):
    """The head's outputs; leading dims (...) are whatever the inputs had ((), (B,), (B, T))."""

    pi_logits: jax.Array  # (..., L, G) mixture logits, softmaxed over G
    mu: jax.Array  # (..., L, G)
    log_sigma: jax.Array  # (..., L, G) unclamped; losses and samplers clamp it
    reward: jax.Array  # (...)
    done_logit: jax.Array  # (...)


def zero_carry(batch_shape: tuple[int, ...], hidden_size: int, dtype=jnp.float32) -> Carry:
    """The LSTM carry (c, h) at a segment start: zeros of shape (*batch_shape, H)."""
    zeros = jnp.zeros((*batch_shape, hidden_size), dtype)
    return zeros, zeros


def _gate_activations(gates: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """(i, f, g, o) = (σ, σ, tanh, σ) of pre-activations (..., 4H), with one tanh over all four
    blocks (σ(x) = ½·tanh(½x) + ½): XLA's CPU logistic is far slower than its tanh."""
    hidden = gates.shape[-1] // 4
    half = jnp.full((hidden,), 0.5, gates.dtype)
    scale = jnp.concatenate([half, half, jnp.ones_like(half), half])
    i, f, g, o = jnp.split(jnp.tanh(gates * scale), 4, axis=-1)
    return 0.5 * i + 0.5, 0.5 * f + 0.5, g, 0.5 * o + 0.5


def _lstm_update(carry: Carry, gates: jax.Array) -> Carry:
    """The LSTMCell update from pre-activations (..., 4H) in gate order i, f, g, o."""
    c, _ = carry
    i, f, g, o = _gate_activations(gates)
    c = f * c + i * g
    return c, o * jnp.tanh(c)


# the gate block (i, f, g, o) of a (4, H, B) array; numpy, so that importing touches no backend
_BLOCK = np.arange(4).reshape(4, 1, 1)


def _lstm_forward(
    x_t: jax.Array,
    kernel_t: jax.Array,
    bias: jax.Array,
    carry: Carry,
    residuals: bool,
    compute_dtype: str = "float32",
):
    """The LSTM over time with the batch as columns: x_t (T, L, B), kernel_t = [W_in; W_h]^T
    (4H, L + H), bias (4H, 1), carry (c, h) (H, B). Each step is one product
    kernel_t @ [x_t; h_{t-1}], whose small operand is the (L + H, B) input: XLA:CPU lays out a
    product's right-hand operand at every call, 37 KB here where W_h's is 1 MB
    (docs/timings.md). With `residuals` each step also saves what the backward needs: the
    gates' derivative factors (4H, B) (blocks g·i(1−i), c_prev·f(1−f), i(1−g²), tanh_c·o(1−o)),
    o(1−tanh_c²) and f, built with selects so that no concatenate leaves YNNPACK's fusions."""
    hidden = kernel_t.shape[0] // 4
    scale = jnp.array([0.5, 0.5, 1.0, 0.5], jnp.float32)[:, None, None]
    shift = jnp.array([0.5, 0.5, 0.0, 0.5], jnp.float32)[:, None, None]

    def body(carry: Carry, x_step: jax.Array):
        c_prev, h_prev = carry
        inputs = jnp.concatenate([x_step, h_prev], axis=0)
        pre = precision.matmul(kernel_t, inputs, compute_dtype) + bias
        gates = jnp.tanh(pre.reshape(4, hidden, -1) * scale) * scale + shift  # σ(x) = ½tanh(½x)+½
        i, f, g, o = gates[0], gates[1], gates[2], gates[3]
        c = f * c_prev + i * g
        tanh_c = jnp.tanh(c)
        h = o * tanh_c
        if not residuals:
            return (c, h), h
        partner = jnp.where(
            _BLOCK == 0,
            g[None],
            jnp.where(_BLOCK == 1, c_prev[None], jnp.where(_BLOCK == 2, i[None], tanh_c[None])),
        )
        derivative = jnp.where(_BLOCK == 2, 1.0 - jnp.square(gates), gates * (1.0 - gates))
        factors = (partner * derivative).reshape(4 * hidden, -1)
        return (c, h), (h, factors, o * (1.0 - jnp.square(tanh_c)), f)

    return jax.lax.scan(body, carry, x_t)


@functools.partial(jax.custom_vjp, nondiff_argnums=(6,))
def lstm_sequence(
    x: jax.Array,
    input_kernel: jax.Array,
    recurrent_kernel: jax.Array,
    bias: jax.Array,
    c0: jax.Array,
    h0: jax.Array,
    compute_dtype: str = "float32",
) -> tuple[jax.Array, Carry]:
    """The LSTM over a time-major sequence: x (T, B, L), input_kernel (L, 4H), recurrent_kernel
    (H, 4H), bias (4H,), carry (c0, h0) (B, H) -> (h (T, B, H), final carry), as
    `nn.LSTMCell` step by step; its products take `compute_dtype` inputs
    (`wmjax.models.precision`). Inside, the batch is the minor axis (`_lstm_forward`).

    Its hand-written VJP (reverse-mode only) runs one product per step backwards
    (W_h @ dgates) and forms both kernels' gradient Σ_t [x_t; h_{t-1}] dgates_t^T as one large
    product after the loop, instead of accumulating it step by step as autodiff of `lax.scan`
    does."""
    x_t, kernel, bias_t, carry = _to_columns(x, input_kernel, recurrent_kernel, bias, c0, h0)
    (c, h), hs = _lstm_forward(x_t, kernel.T, bias_t, carry, False, compute_dtype)
    return jnp.swapaxes(hs, 1, 2), (c.T, h.T)


def _to_columns(x, input_kernel, recurrent_kernel, bias, c0, h0):
    """`lstm_sequence`'s arguments in `_lstm_forward`'s layout: x_t (T, L, B), the fused kernel
    [W_in; W_h] (L + H, 4H), the bias (4H, 1) and the carry (H, B)."""
    kernel = jnp.concatenate([input_kernel, recurrent_kernel], axis=0)
    return jnp.swapaxes(x, 1, 2), kernel, bias[:, None], (c0.T, h0.T)


def _lstm_sequence_fwd(x, input_kernel, recurrent_kernel, bias, c0, h0, compute_dtype):
    x_t, kernel, bias_t, carry = _to_columns(x, input_kernel, recurrent_kernel, bias, c0, h0)
    (c, h), saved = _lstm_forward(x_t, kernel.T, bias_t, carry, True, compute_dtype)
    hs = jnp.swapaxes(saved[0], 1, 2)  # (T, B, H), the output
    # [x_t; h_{t-1}] in rows (T, B, L + H): the kernels' gradient reads it as a (T·B, L + H)
    # matrix, with no transpose
    inputs = jnp.concatenate([x, jnp.concatenate([h0[None], hs[:-1]], axis=0)], axis=2)
    return (hs, (c.T, h.T)), (kernel, inputs, *saved[1:])


def _lstm_sequence_bwd(compute_dtype, residuals, cotangents):
    kernel, inputs, factors, c_factors, forget = residuals
    d_hs, (d_c_last, d_h_last) = cotangents
    n_steps, batch, width = inputs.shape
    hidden = kernel.shape[1] // 4
    latent = width - hidden
    recurrent_kernel = kernel[latent:]

    def body(carry: tuple, inputs_t):
        d_c_next, d_h_next, d_gates_all = carry  # what step t+1 sends back into c_t and h_t
        t, d_h_out, factor, c_factor, f = inputs_t
        d_h = d_h_out + d_h_next
        d_c = d_c_next + d_h * c_factor
        upstream = jnp.where(_BLOCK == 3, d_h[None], d_c[None]).reshape(4 * hidden, -1)
        d_gates = factor * upstream
        d_gates_all = jax.lax.dynamic_update_slice_in_dim(d_gates_all, d_gates[:, None], t, 1)
        d_h_prev = precision.matmul(recurrent_kernel, d_gates, compute_dtype)
        return (d_c * f, d_h_prev, d_gates_all), None

    # dgates go into a (4H, T, B) buffer, step t at [:, t]: as a (4H, T·B) matrix it is the
    # left operand of the kernels' gradient as it stands (docs/timings.md)
    (d_c0, d_h0, d_gates), _ = jax.lax.scan(
        body,
        (d_c_last.T, d_h_last.T, jnp.zeros((4 * hidden, n_steps, batch), d_hs.dtype)),
        (jnp.arange(n_steps), jnp.swapaxes(d_hs, 1, 2), factors, c_factors, forget),
        reverse=True,
    )
    # Σ_t dgates_t [x_t; h_{t-1}]^T, (4H, L + H); the barrier keeps XLA from folding the
    # transpose into the product, which would take it out of YNNPACK (and, in bfloat16,
    # into a dot XLA:CPU does not run)
    d_kernel_t = precision.matmul(
        d_gates.reshape(4 * hidden, -1), inputs.reshape(-1, width), compute_dtype
    )
    d_kernel = jax.lax.optimization_barrier(d_kernel_t).T
    d_x = precision.einsum("kg,gtb->tbk", kernel[:latent], d_gates, compute_dtype)
    d_bias = d_gates.sum(axis=(1, 2))
    return d_x, d_kernel[:latent], d_kernel[latent:], d_bias, d_c0.T, d_h0.T


lstm_sequence.defvjp(_lstm_sequence_fwd, _lstm_sequence_bwd)


class FusedLSTM(nn.Module):
    """`nn.LSTMCell` with fused parameters: input_kernel (L, 4H), recurrent_kernel (H, 4H) and
    bias (4H,), gate order i, f, g, o; initialisers as `nn.LSTMCell` (lecun-normal input,
    orthogonal recurrent per gate, zero bias)."""

    input_size: int
    hidden_size: int
    compute_dtype: str = "float32"

    def setup(self) -> None:
        hidden = self.hidden_size
        self.input_kernel = self.param(
            "input_kernel", nn.initializers.lecun_normal(), (self.input_size, 4 * hidden)
        )
        self.recurrent_kernel = self.param(
            "recurrent_kernel",
            lambda key, shape: jnp.concatenate(
                [
                    nn.initializers.orthogonal()(k, (hidden, hidden))
                    for k in jax.random.split(key, 4)
                ],
                axis=1,
            ),
            (hidden, 4 * hidden),
        )
        self.bias = self.param("bias", nn.initializers.zeros, (4 * hidden,))

    def __call__(self, carry: Carry, x: jax.Array) -> tuple[Carry, jax.Array]:
        """`nn.LSTMCell` interface: (carry, x (..., L)) -> (new carry, h (..., H))."""
        dtype = self.compute_dtype
        gates = (
            precision.matmul(x, self.input_kernel, dtype)
            + self.bias
            + precision.matmul(carry[1], self.recurrent_kernel, dtype)
        )
        carry = _lstm_update(carry, gates)
        return carry, carry[1]

    def sequence(self, carry: Carry, x: jax.Array) -> tuple[Carry, jax.Array]:
        """x (B, T, L) -> (final carry, h (B, T, H)): `lstm_sequence` (one `lax.scan` over
        time, one product per step)."""
        h, carry = lstm_sequence(
            jnp.swapaxes(x, 0, 1),
            self.input_kernel,
            self.recurrent_kernel,
            self.bias,
            *carry,
            self.compute_dtype,
        )
        return carry, jnp.swapaxes(h, 0, 1)


class MDNRNN(nn.Module):
    """LSTM(256) over z plus one linear MDN head over [h_t, one_hot(a_t)] -> 3·G·L + 2 units."""

    latent_dim: int = 32
    hidden_size: int = 256
    n_mixtures: int = 5
    n_actions: int = 6
    compute_dtype: str = "float32"
    """Inputs of the matmuls (`wmjax.models.precision`); everything else stays float32."""

    def setup(self) -> None:
        dtype = self.compute_dtype
        self.lstm = FusedLSTM(self.latent_dim, self.hidden_size, dtype)
        self.mdn_head = nn.Dense(
            3 * self.n_mixtures * self.latent_dim + 2, name="head", **precision.dense_kwargs(dtype)
        )

    @property
    def n_outputs(self) -> int:
        return 3 * self.n_mixtures * self.latent_dim + 2

    def initial_carry(self, batch_shape: tuple[int, ...] = ()) -> Carry:
        return zero_carry(batch_shape, self.hidden_size)

    def lstm_step(self, carry: Carry, z_t: jax.Array) -> Carry:
        """h_t = LSTM(z_t, h_{t-1}): z_t (..., L) -> new carry (c_t, h_t)."""
        return self.lstm(carry, z_t)[0]

    def head(self, h_t: jax.Array, a_t: jax.Array) -> MDNOutputs:
        """[h_t (..., H), one_hot(a_t (...) int)] -> the predictions of z_{t+1}, r_t and d_t."""
        inputs = jnp.concatenate([h_t, jax.nn.one_hot(a_t, self.n_actions, dtype=h_t.dtype)], -1)
        out = self.mdn_head(inputs)
        gl = self.n_mixtures * self.latent_dim
        shape = (*out.shape[:-1], self.latent_dim, self.n_mixtures)
        return MDNOutputs(
            pi_logits=out[..., :gl].reshape(shape),
            mu=out[..., gl : 2 * gl].reshape(shape),
            log_sigma=out[..., 2 * gl : 3 * gl].reshape(shape),
            reward=out[..., 3 * gl],
            done_logit=out[..., 3 * gl + 1],
        )

    def step(self, carry: Carry, z_t: jax.Array, a_t: jax.Array) -> tuple[Carry, MDNOutputs]:
        """One step: carry_t = LSTM(z_t, carry_{t-1}); outputs = head(h_t, a_t)."""
        carry = self.lstm_step(carry, z_t)
        return carry, self.head(carry[1], a_t)

    def __call__(
        self, z: jax.Array, actions: jax.Array, carry: Carry | None = None
    ) -> tuple[MDNOutputs, jax.Array]:
        """z (B, T, L), actions (B, T) int -> (outputs with leading (B, T), h (B, T, H)).
        The carry defaults to zeros (h = 0 at the segment start)."""
        if carry is None:
            carry = self.initial_carry(z.shape[:1])
        _, h = self.lstm.sequence(carry, z)
        return self.head(h, actions), h
