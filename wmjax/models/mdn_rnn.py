"""M: an LSTM over latents with a mixture-density head (design §3).

Semantics: h_t = LSTM(z_t, h_{t-1}); the head on [h_t, one_hot(a_t)] predicts z_{t+1} (a GMM with G
components per latent dim), the reward r_t and the done logit d_t. The LSTM follows
`flax.linen.LSTMCell` exactly (carry (c, h), output h, gates i, f, g, o; tests check it), but keeps
its input kernel, recurrent kernel and bias as three fused arrays so a sequence projects all inputs
in one matmul and only the recurrent matmul stays inside the `lax.scan`.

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


def _lstm_forward(
    projected: jax.Array,
    recurrent_kernel: jax.Array,
    carry: Carry,
    residuals: bool,
    compute_dtype: str = "float32",
):
    def body(carry: Carry, projected_t: jax.Array):
        c_prev, h_prev = carry
        recurrent = precision.matmul(h_prev, recurrent_kernel, compute_dtype)
        i, f, g, o = _gate_activations(projected_t + recurrent)
        c = f * c_prev + i * g
        tanh_c = jnp.tanh(c)
        h = o * tanh_c
        return (c, h), ((h, i, f, g, o, c_prev, tanh_c) if residuals else h)

    return jax.lax.scan(body, carry, projected)


@functools.partial(jax.custom_vjp, nondiff_argnums=(4,))
def lstm_recurrence(
    projected: jax.Array,
    recurrent_kernel: jax.Array,
    c0: jax.Array,
    h0: jax.Array,
    compute_dtype: str = "float32",
) -> tuple[jax.Array, Carry]:
    """The LSTM over time from projected inputs: projected (T, B, 4H) (= x_t W_in + b),
    recurrent_kernel (H, 4H), carry (c0, h0) (B, H) -> (h (T, B, H), final carry); its
    matmuls (forward and backward) take `compute_dtype` inputs (`wmjax.models.precision`).

    Its hand-written VJP (reverse-mode only) runs one matmul per step backwards (dgates W^T) and
    forms the recurrent kernel's gradient Σ_t h_{t-1}^T dgates_t as one large matmul after the
    loop, instead of accumulating it step by step as autodiff of `lax.scan` does."""
    (c, h), hs = _lstm_forward(
        projected, recurrent_kernel, (c0, h0), residuals=False, compute_dtype=compute_dtype
    )
    return hs, (c, h)


def _lstm_recurrence_fwd(projected, recurrent_kernel, c0, h0, compute_dtype):
    (c, h), saved = _lstm_forward(
        projected, recurrent_kernel, (c0, h0), residuals=True, compute_dtype=compute_dtype
    )
    hs = saved[0]
    h_prev = jnp.concatenate([h0[None], hs[:-1]], axis=0)
    return (hs, (c, h)), (recurrent_kernel, h_prev, *saved[1:])


def _lstm_recurrence_bwd(compute_dtype, residuals, cotangents):
    recurrent_kernel, h_prev, *saved = residuals
    d_hs, (d_c_last, d_h_last) = cotangents
    kernel_t = recurrent_kernel.T  # transposed once, outside the loop

    def body(carry: Carry, inputs):
        d_c_next, d_h_next = carry  # what step t+1 sends back into c_t and h_t
        d_h_out, i, f, g, o, c_prev, tanh_c = inputs
        d_h = d_h_out + d_h_next
        d_c = d_c_next + d_h * o * (1.0 - jnp.square(tanh_c))
        d_gates = jnp.concatenate(
            [
                d_c * g * i * (1.0 - i),
                d_c * c_prev * f * (1.0 - f),
                d_c * i * (1.0 - jnp.square(g)),
                d_h * tanh_c * o * (1.0 - o),
            ],
            axis=-1,
        )
        return (d_c * f, precision.matmul(d_gates, kernel_t, compute_dtype)), d_gates

    (d_c0, d_h0), d_gates = jax.lax.scan(body, (d_c_last, d_h_last), (d_hs, *saved), reverse=True)
    d_kernel = precision.einsum("tbh,tbg->hg", h_prev, d_gates, compute_dtype)
    return d_gates, d_kernel, d_c0, d_h0


lstm_recurrence.defvjp(_lstm_recurrence_fwd, _lstm_recurrence_bwd)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _project(x, kernel, bias, compute_dtype="float32"):
    """The LSTM's input projection, x (T, B, L) @ kernel (L, 4H) + bias -> (T, B, 4H), with a
    hand-written VJP: autodiff's kernel gradient reached XLA:CPU as a dot with transposed
    operands, outside YNNPACK (8.8 GFLOP/s on an AMD Zen 3 core); the einsum below contracts
    (t, b) as the recurrent kernel's gradient does, which YNNPACK runs (docs/timings.md)."""
    return precision.matmul(x, kernel, compute_dtype) + bias


def _project_fwd(x, kernel, bias, compute_dtype):
    return _project(x, kernel, bias, compute_dtype), (x, kernel)


def _project_bwd(compute_dtype, residuals, d_out):
    x, kernel = residuals
    d_kernel = precision.einsum("tbl,tbg->lg", x, d_out, compute_dtype)
    d_x = precision.matmul(d_out, kernel.T, compute_dtype)
    return d_x, d_kernel, d_out.sum(axis=(0, 1))


_project.defvjp(_project_fwd, _project_bwd)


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
        """x (B, T, L) -> (final carry, h (B, T, H)): every input projected in one matmul, then
        `lstm_recurrence` (one `lax.scan` over time) for the recurrent part."""
        projected = _project(
            jnp.swapaxes(x, 0, 1), self.input_kernel, self.bias, self.compute_dtype
        )
        h, carry = lstm_recurrence(projected, self.recurrent_kernel, *carry, self.compute_dtype)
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
