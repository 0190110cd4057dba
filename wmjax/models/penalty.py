"""The snapshot penalty of the penalty methods, pure: λ/2 · Σ F (θ − θ*)² toward a frozen anchor
θ* with its gradient, F the method's importances (`wmjax.methods.base.Penalty.weights`: EWC's
Fisher, SI's and MAS's Ω; F = 1 is the L2 penalty). M's loss (`wmjax.continual.epoch`) and C's
A2C loss (`wmjax.controller.programs`) use the same functions.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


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


def output_sq_norm(outputs: Any, mask: jax.Array) -> jax.Array:
    """‖f(x)‖² of a model's outputs (every leaf of `outputs`, summed over its dims after
    `mask`'s), averaged over the steps where `mask` is 1: the quantity whose gradient MAS's
    importances take (M's mixture head, reward and done; C's logits and value)."""
    mask = mask.astype(jnp.float32)

    def per_step(x: jax.Array) -> jax.Array:
        x = jnp.square(x.astype(jnp.float32))
        return jnp.sum(x, axis=tuple(range(mask.ndim, x.ndim)))

    total = sum(per_step(x) for x in jax.tree.leaves(outputs))
    return jnp.sum(total * mask) / jnp.maximum(jnp.sum(mask), 1.0)
