"""`ewc`: online EWC (Schwarz et al. 2018) toward the M* (and C*) frozen at the last boundary.

At each exposure boundary F ← γ F + F_e, where F_e is the mean squared gradient of the loss over
the exposure's own training steps (the minibatch-gradient Fisher, accumulated while training, as
EWC++ does: no extra pass); the penalty is λ/2 · Σ F (θ − θ*)². C's Fisher is of its A2C loss.
It keeps θ* and F.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from wmjax.methods.base import Method, OnlineImportancePenalty, Step


@dataclass(frozen=True)
class OnlineEWC(OnlineImportancePenalty):
    """Online EWC's penalty (module docstring) with decay γ = `decay`."""

    name: ClassVar[str] = "ewc"

    def per_step(self, step: Step) -> Any:
        return jax.tree.map(lambda g: jnp.square(g.astype(jnp.float32)), step.grads)


METHOD = Method(
    name="ewc",
    summary="online EWC toward the last snapshot (a diagonal Fisher with a decay)",
    penalty=lambda baselines: OnlineEWC(decay=baselines.ewc_decay),
    strength=lambda baselines: baselines.ewc_lambda,
    stored_bytes=lambda sizes: OnlineEWC.copies * sizes.snapshot,
)
