"""Training and evaluation of M (design §3): jitted entry points built by `make_*` factories.

One batch container serves real and simulated segments: `wmjax.world_model.batches.MDNBatch`. The train step draws z = μ + exp(½ log σ²)·ε afresh inside the step (design §2);
segments whose z is given exactly (simulated rollouts, or a fixed evaluation draw) carry
mu = z and logvar = −inf (σ = 0), built by `exact_batch`. So one compiled step takes real-only
batches (B = 16) and rehearsal batches (16 real + 16 simulated, B = 32) alike, one compile per
batch shape, none across tasks or epochs.

Shape legend: B batch, T time (32), L latent (32), G mixtures (5), A actions (6), H hidden (256).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from wmjax.models.losses import MDN_TERMS, mdn_loss, mdn_loss_sums
from wmjax.models.penalty import output_sq_norm
from wmjax.world_model.batches import MDNBatch


class MDNTrainState(NamedTuple):
    params: Any
    opt_state: Any
    step: jax.Array  # () int32


def _draw_z(mu: jax.Array, logvar: jax.Array, key: jax.Array) -> jax.Array:
    mu, logvar = mu.astype(jnp.float32), logvar.astype(jnp.float32)
    return mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape, jnp.float32)


@jax.jit
def sample_z(mu: jax.Array, logvar: jax.Array, key: jax.Array) -> jax.Array:
    """z ~ N(μ, exp(log σ²)) elementwise, float32; exact (= μ) where logvar = −inf."""
    return _draw_z(mu, logvar, key)


def make_mdn_optimizer(
    learning_rate: float = 1e-3, grad_clip: float = 1.0
) -> optax.GradientTransformation:
    """Adam with a global-norm gradient clip (design §3 (choice)); build once per run."""
    return optax.chain(optax.clip_by_global_norm(grad_clip), optax.adam(learning_rate))


def init_mdn_state(
    model: Any, optimizer: optax.GradientTransformation, key: jax.Array, seq_len: int = 32
) -> MDNTrainState:
    """Fresh parameters and optimizer state for `model` (an MDNRNN)."""
    z = jnp.zeros((1, seq_len, model.latent_dim), jnp.float32)
    params = model.init(key, z, jnp.zeros((1, seq_len), jnp.int32))
    return MDNTrainState(params, optimizer.init(params), jnp.zeros((), jnp.int32))


def make_mdn_train_step(
    model: Any, optimizer: optax.GradientTransformation
) -> Callable[[MDNTrainState, MDNBatch, jax.Array], tuple[MDNTrainState, dict[str, jax.Array]]]:
    """Jitted `train_step(state, batch, key) -> (state, metrics)`: draws z from the batch's
    N(μ, σ²) with `key`, takes one clipped-Adam step on `mdn_loss`. Metrics: loss, gmm, reward,
    done (before the update) and grad_norm. The state is not donated (M* snapshots may alias
    its params)."""
    loss_fn = functools.partial(mdn_loss, model=model)

    def train_step(
        state: MDNTrainState, batch: MDNBatch, key: jax.Array
    ) -> tuple[MDNTrainState, dict[str, jax.Array]]:
        z = _draw_z(batch.mu, batch.logvar, key)

        def objective(params: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
            return loss_fn(params, z, batch.actions, batch.rewards, batch.dones, batch.mask)

        (loss, terms), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, **terms, "grad_norm": optax.tree.norm(grads)}
        return MDNTrainState(params, opt_state, state.step + 1), metrics

    return jax.jit(train_step)


def make_penalized_train_step(
    model: Any, optimizer: optax.GradientTransformation, penalty_grad: Callable[..., Any]
) -> Callable[..., tuple[MDNTrainState, dict[str, jax.Array], Any, Callable[[], Any]]]:
    """`train_step(state, batch, key, *penalty_args) -> (state, metrics, grads, output_grad)`:
    the step of `make_mdn_train_step` with `penalty_grad(params, *penalty_args)` (the gradient
    of a penalty on the parameters, e.g. EWC's) added to the loss's gradient before the clip and
    Adam. The metrics are M's loss terms alone; `grads` is the loss's own gradient (EWC's
    Fisher, SI's path integral); `output_grad()` traces, where it is called, the gradient of
    `output_sq_norm` of M's outputs on the step's inputs at the step's parameters (MAS's importances)."""
    loss_fn = functools.partial(mdn_loss, model=model)

    def train_step(state: MDNTrainState, batch: MDNBatch, key: jax.Array, *penalty_args):
        z = _draw_z(batch.mu, batch.logvar, key)

        def objective(params: Any) -> tuple[jax.Array, dict[str, jax.Array]]:
            return loss_fn(params, z, batch.actions, batch.rewards, batch.dones, batch.mask)

        def output_grad() -> Any:
            def sq_norm(params: Any) -> jax.Array:
                outputs, _ = model.apply(params, z, batch.actions)
                return output_sq_norm(outputs, batch.mask)

            return jax.grad(sq_norm)(state.params)

        (loss, terms), grads = jax.value_and_grad(objective, has_aux=True)(state.params)
        total = jax.tree.map(jnp.add, grads, penalty_grad(state.params, *penalty_args))
        updates, opt_state = optimizer.update(total, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, **terms, "grad_norm": optax.tree.norm(grads)}
        return MDNTrainState(params, opt_state, state.step + 1), metrics, grads, output_grad

    return train_step


def make_mdn_evaluator(
    model: Any, chunk_size: int = 128
) -> Callable[[Any, MDNBatch, jax.Array | None], dict[str, jax.Array]]:
    """Jitted `evaluate(params, segments, key=None) -> {"loss", "gmm", "reward", "done"}` over a
    fixed set of N test segments in one call: `lax.map` over chunks of `chunk_size` segments
    (N padded with masked segments to a multiple), masked sums added up before dividing, so
    the result equals `mdn_loss` on all N at once. Pass the fixed z as `exact_batch(z, ...)`
    (then `key` is unused), or mu/logvar with the same fixed `key` every epoch. One compile
    per N (and dtype), whatever the task."""

    def evaluate(
        params: Any, segments: MDNBatch, key: jax.Array | None = None
    ) -> dict[str, jax.Array]:
        if key is None:
            key = jax.random.key(0)
        n = segments.mu.shape[0]
        n_chunks = -(-n // chunk_size)
        pad = n_chunks * chunk_size - n

        def chunked(x: jax.Array) -> jax.Array:
            x = jnp.pad(x, [(0, pad)] + [(0, 0)] * (x.ndim - 1))
            return x.reshape(n_chunks, chunk_size, *x.shape[1:])

        chunks = jax.tree.map(chunked, segments)
        chunks = chunks._replace(mask=chunked(segments.mask.astype(jnp.float32)))

        def score(inputs: tuple[MDNBatch, jax.Array]) -> tuple[dict, dict]:
            chunk, chunk_key = inputs
            z = _draw_z(chunk.mu, chunk.logvar, chunk_key)
            outputs, _ = model.apply(params, z, chunk.actions)
            return mdn_loss_sums(outputs, z, chunk.rewards, chunk.dones, chunk.mask)

        chunk_keys = jax.random.split(key, n_chunks)
        sums, counts = jax.lax.map(score, (chunks, chunk_keys))
        terms = {
            name: jnp.sum(sums[name]) / jnp.maximum(jnp.sum(counts[name]), 1.0)
            for name in MDN_TERMS
        }
        return {"loss": sum(terms.values()) / 3.0, **terms}

    return jax.jit(evaluate)
