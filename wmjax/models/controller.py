"""C: the actor-critic controller (design §4): [z_t, h_t] -> dense 512 ReLU -> 6 logits and a value.

Shape legend: B batch, T time, L latent (32), A actions (6), H hidden (256).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from wmjax.models import precision


class ControllerOutputs(NamedTuple):
    logits: jax.Array  # (..., A) actor logits π_t
    value: jax.Array  # (...) critic value


class Controller(nn.Module):
    """One hidden layer shared by the actor and the critic head."""

    n_actions: int = 6
    hidden_size: int = 512
    compute_dtype: str = "float32"
    """Inputs of the matmuls (`wmjax.models.precision`); everything else stays float32."""

    @nn.compact
    def __call__(self, z: jax.Array, h: jax.Array) -> ControllerOutputs:
        """z (..., L), h (..., H) -> ControllerOutputs(logits (..., A), value (...))."""
        dense = precision.dense_kwargs(self.compute_dtype)
        features = jnp.concatenate([z, h], axis=-1)
        x = nn.relu(nn.Dense(self.hidden_size, name="hidden", **dense)(features))
        logits = nn.Dense(self.n_actions, name="actor", **dense)(x)
        value = nn.Dense(1, name="critic", **dense)(x)[..., 0]
        return ControllerOutputs(logits, value)
