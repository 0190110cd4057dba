"""The batch container M trains and is scored on, for real and simulated segments alike.

`MDNBatch(mu, logvar, actions, rewards, dones, mask)`: a segment whose z is given exactly
(simulated rollouts, or a fixed evaluation draw) carries mu = z and logvar = −inf (σ = 0),
built by `exact_batch`, so M's train step draws z = μ + exp(½ log σ²)·ε for both kinds.

Shape legend: B batch, T time, L latent.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

EXACT_LOGVAR = -jnp.inf
"""log σ² of a latent given exactly: the step's draw μ + 0·ε returns μ."""


class MDNBatch(NamedTuple):
    """Segments for M. mu, logvar (B, T, L) (float16 or float32); actions (B, T) int (uint8 ok);
    rewards (B, T) clipped; dones (B, T) in [0, 1] (soft for simulated); mask (B, T) 1 = valid."""

    mu: jax.Array
    logvar: jax.Array
    actions: jax.Array
    rewards: jax.Array
    dones: jax.Array
    mask: jax.Array


def exact_batch(
    z: jax.Array, actions: jax.Array, rewards: jax.Array, dones: jax.Array, mask: jax.Array
) -> MDNBatch:
    """A batch whose latents are exactly z (B, T, L): mu = z, logvar = −inf."""
    z = jnp.asarray(z, jnp.float32)
    return MDNBatch(z, jnp.full_like(z, EXACT_LOGVAR), actions, rewards, dones, mask)


BATCH_DTYPES = MDNBatch(*(jnp.float32,) * 2, jnp.int32, *(jnp.float32,) * 3)
"""The dtypes of every field of a training batch: one train-step compile serves them all."""


def concat_rows(first: MDNBatch, second: MDNBatch) -> MDNBatch:
    """One batch: `first`'s rows, then `second`'s (real segments, then the extra rows of a
    method), in `BATCH_DTYPES`."""
    return jax.tree.map(
        lambda a, b, dtype: jnp.concatenate([a.astype(dtype), b.astype(dtype)]),
        first,
        second,
        BATCH_DTYPES,
    )
