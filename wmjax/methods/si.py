"""`si`: synaptic intelligence (Zenke, Poole and Ganguli 2017) toward the M* (and C*) frozen at
the last boundary.

Over an exposure, each parameter's path integral ω accumulates −g · Δθ after every step, where
g is the gradient of the loss alone (not of the penalty, as in the paper's code) and Δθ the
step's change of θ. At the boundary Ω ← Ω + ω / ((θ − θ*)² + ξ), with θ − θ* the change over
the whole exposure, and ω restarts at 0. The penalty is λ/2 · Σ Ω (θ − θ*)² (the paper's c is
λ/2 here, as for EWC). It keeps θ* and Ω.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp

from wmjax.methods.base import Method, Penalty, Step


class SIState(NamedTuple):
    """ω, the current exposure's path integral, and Ω, the consolidated importances."""

    omega: Any
    big_omega: Any


@dataclass(frozen=True)
class SynapticIntelligence(Penalty):
    """SI's penalty (module docstring) with damping ξ = `damping`."""

    name: ClassVar[str] = "si"
    accumulates_from_start: ClassVar[bool] = True
    copies: ClassVar[int] = 2
    damping: float = 1e-3

    def init(self, params: Any) -> SIState:
        zeros = jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params)
        return SIState(zeros, zeros)

    def weights(self, state: SIState) -> Any:
        return state.big_omega

    def accumulate(self, state: SIState, step: Step) -> SIState:
        def add(w, g, old, new):
            delta = new.astype(jnp.float32) - old.astype(jnp.float32)
            return w - g.astype(jnp.float32) * delta

        omega = jax.tree.map(add, state.omega, step.grads, step.params, step.new_params)
        return state._replace(omega=omega)

    def consolidate(self, state: SIState, params: Any, anchor: Any) -> SIState:
        def add(big, w, p, a):
            change = p.astype(jnp.float32) - a.astype(jnp.float32)
            return big + w / (jnp.square(change) + self.damping)

        big_omega = jax.tree.map(add, state.big_omega, state.omega, params, anchor)
        return SIState(jax.tree.map(jnp.zeros_like, state.omega), big_omega)


METHOD = Method(
    name="si",
    summary="synaptic intelligence: path-integral importances toward the last snapshot",
    penalty=lambda baselines: SynapticIntelligence(damping=baselines.si_damping),
    strength=lambda baselines: baselines.si_lambda,
    stored_bytes=lambda sizes: SynapticIntelligence.copies * sizes.snapshot,
)
