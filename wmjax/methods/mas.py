"""`mas`: memory-aware synapses (Aljundi et al. 2018) toward the M* (and C*) frozen at the last
boundary.

A parameter's importance is the mean of |∂ ‖f(x)‖² / ∂θ| over the exposure's inputs, where f is
the model's output (M: every output of its mixture head, reward and done; C: its policy logits
and value) and ‖f(x)‖² is averaged over the step's unmasked time steps: the minibatch estimate,
taken after every training step on that step's batch (no extra pass), as EWC's Fisher is. It
accumulates online as EWC does: Ω ← γ Ω + (the exposure's mean). The penalty is
λ/2 · Σ Ω (θ − θ*)². Unlike EWC it needs no labels or loss: only the outputs' sensitivity.
It keeps θ* and Ω.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from wmjax.methods.base import Method, OnlineImportancePenalty, Step


@dataclass(frozen=True)
class MemoryAwareSynapses(OnlineImportancePenalty):
    """MAS's penalty (module docstring) with decay γ = `decay`."""

    name: ClassVar[str] = "mas"

    def per_step(self, step: Step) -> Any:
        return jax.tree.map(lambda g: jnp.abs(g.astype(jnp.float32)), step.output_grad())


METHOD = Method(
    name="mas",
    summary="memory-aware synapses: output-sensitivity importances toward the last snapshot",
    penalty=lambda baselines: MemoryAwareSynapses(decay=baselines.mas_decay),
    strength=lambda baselines: baselines.mas_lambda,
    stored_bytes=lambda sizes: MemoryAwareSynapses.copies * sizes.snapshot,
)
