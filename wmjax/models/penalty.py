"""The snapshot penalty of the EWC and L2 baselines, pure: online EWC's diagonal Fisher and the
penalty λ/2 · Σ F (θ − θ*)² toward a frozen anchor θ* with its gradient. M's loss
(`wmjax.continual.epoch`) and C's A2C loss (`wmjax.controller.programs`) use the same functions
(`wmjax.continual.methods` says which method uses what).

Online EWC (Schwarz et al. 2018): at each exposure boundary F ← γ F + F_e, where F_e is the mean
squared gradient of the loss over the exposure's own training steps (the minibatch-gradient
Fisher, accumulated while training, as EWC++ does: no extra pass); F = 1 gives the L2 penalty.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp


class Fisher(NamedTuple):
    """One member's online-EWC Fisher: `total` (F, consolidated at the boundaries), and the
    current exposure's sum of squared gradients over `steps` training steps."""

    total: Any
    exposure_sum: Any
    steps: jax.Array


def empty_fisher(params: Any) -> Fisher:
    zeros = jax.tree.map(jnp.zeros_like, params)
    return Fisher(zeros, zeros, jnp.zeros((), jnp.float32))


def fisher_accumulate(fisher: Fisher, grads: Any) -> Fisher:
    """The exposure's sum after one more training step with gradient `grads`."""
    summed = jax.tree.map(
        lambda s, g: s + jnp.square(g.astype(jnp.float32)), fisher.exposure_sum, grads
    )
    return fisher._replace(exposure_sum=summed, steps=fisher.steps + 1)


def fisher_consolidate(fisher: Fisher, decay: float) -> Fisher:
    """At an exposure boundary: F ← γ F + (the exposure's mean squared gradient); the exposure's
    sum restarts."""
    mean = jax.tree.map(lambda s: s / jnp.maximum(fisher.steps, 1.0), fisher.exposure_sum)
    total = jax.tree.map(lambda f, m: decay * f + m, fisher.total, mean)
    zeros = jax.tree.map(jnp.zeros_like, fisher.exposure_sum)
    return Fisher(total, zeros, jnp.zeros((), jnp.float32))


def penalty_value(params: Any, anchor: Any, weights: Any, strength: jax.Array) -> jax.Array:
    """λ/2 · Σ F (θ − θ*)² (`weights` F; None for F = 1), with λ = `strength`; the anchor θ*
    and F are constants (`stop_gradient`): only θ learns."""
    anchor, weights = jax.lax.stop_gradient((anchor, weights))
    if weights is None:
        weights = jax.tree.map(lambda _: 1.0, params)
    terms = jax.tree.map(lambda p, a, f: jnp.sum(f * jnp.square(p - a)), params, anchor, weights)
    return 0.5 * strength * sum(jax.tree.leaves(terms))


def penalty_grad(params: Any, anchor: Any, weights: Any, strength: jax.Array) -> Any:
    """The gradient of `penalty_value` in θ: λ F (θ − θ*)."""
    if weights is None:
        return jax.tree.map(lambda p, a: strength * (p - a), params, anchor)
    return jax.tree.map(lambda p, a, f: strength * f * (p - a), params, anchor, weights)
