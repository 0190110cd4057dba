"""One member's epoch of M for every method (`wmjax.continual.methods.Variant`): a `lax.scan`
over its training steps, each batch the real segments followed by the method's extra rows
(simulated rollouts of its pool, or segments of its reservoir; masked out where its memory is
not in use), each step with the method's penalty toward M* when it has one (its λ an input, so
one program serves every strength); afterwards the
epoch's real segments are offered to the reservoir of a replay method.

`Memory` is what a method keeps besides M's train state, per member: M* (the penalty's anchor),
the reservoir and EWC's Fisher; a field is None where the group's method has none.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from wmjax.continual.methods import Reservoir, Variant, replay_rows, reservoir_add
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.penalty import Fisher, fisher_accumulate, penalty_grad
from wmjax.world_model.batches import MDNBatch, concat_rows
from wmjax.world_model.rehearsal import Rollouts, make_rehearsal_batch
from wmjax.world_model.train_mdn import (
    MDNTrainState,
    make_mdn_train_step,
    make_penalized_train_step,
)


class Memory(NamedTuple):
    """What a member's method keeps (module docstring); None fields are unused."""

    snapshot: Any = None  # M*'s parameters: the anchor of a penalty
    reservoir: Reservoir | None = None
    fisher: Fisher | None = None


def _replay_batch(real: MDNBatch, reservoir: Reservoir, key: jax.Array, n_rows: int) -> MDNBatch:
    """The real segments followed by `n_rows` replayed ones."""
    return concat_rows(real, replay_rows(reservoir, key, n_rows))


def make_member_epoch(
    model: MDNRNN,
    optimizer: Any,
    variant: Variant,
    *,
    n_real: int,
    n_extra: int,
) -> Callable:
    """`(state, memory, real, pool, weight, key, record_key) -> (state, memory, losses)` of one
    member's epoch (module docstring). `pool` is read by pool variants, `record_key` by
    recording ones (pass None otherwise). `weight` is the member's memory weight this epoch
    (`wmjax.continual.state.memory_weights`): 0 where its memory is not in use, else 1 for the
    extra rows (a mask) and λ for a penalty. The paper's two conditions are `Variant("pool")`
    and `Variant()`."""
    plain_step = make_mdn_train_step(model, optimizer)
    penalized_step = make_penalized_train_step(model, optimizer, penalty_grad)

    def batch_of(real_step: MDNBatch, memory: Memory, pool: Rollouts, weight, key) -> MDNBatch:
        if variant.rows == "none":
            return real_step
        if variant.rows == "pool":
            batch = make_rehearsal_batch(real_step, pool, key, n_sim=n_extra)
        else:
            batch = _replay_batch(real_step, memory.reservoir, key, n_extra)
        return batch._replace(mask=batch.mask.at[n_real:].multiply(weight))

    def member_epoch(state: MDNTrainState, memory: Memory, real, pool, weight, key, record_key):
        def body(carry, inputs):
            state, fisher = carry
            real_step, step_key = inputs
            pick_key, z_key = jax.random.split(step_key)
            batch = batch_of(real_step, memory, pool, weight, pick_key)
            if variant.penalty == "none":
                state, metrics = plain_step(state, batch, z_key)
                return (state, fisher), metrics["loss"]
            weights = fisher.total if variant.penalty == "ewc" else None
            state, metrics, grads = penalized_step(
                state, batch, z_key, memory.snapshot, weights, weight
            )
            if variant.penalty == "ewc":
                fisher = fisher_accumulate(fisher, grads)
            return (state, fisher), metrics["loss"]

        keys = jax.random.split(key, real.actions.shape[0])
        (state, fisher), losses = jax.lax.scan(body, (state, memory.fisher), (real, keys))
        memory = memory._replace(fisher=fisher)
        if variant.fills_reservoir:
            flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), real)
            memory = memory._replace(reservoir=reservoir_add(memory.reservoir, flat, record_key))
        return state, memory, losses

    return member_epoch
