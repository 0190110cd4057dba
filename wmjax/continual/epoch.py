"""One member's epoch of M for every method (`wmjax.methods.variant.Variant`, derived from the
method's declarations): a `lax.scan` over its training steps, each batch the real segments followed by
the method's extra rows (simulated rollouts of its pool, or segments of its reservoir; masked out
where its memory is not in use), each step with the method's penalty toward M* when it has one
(its λ an input, so one program serves every strength) and the penalty state's update;
afterwards the epoch's real segments are offered to the reservoir of a replay method.

`Memory` is what a method keeps besides M's train state, per member: M* (the penalty's anchor),
the reservoir and the penalty's state (EWC's Fisher, SI's path integrals, MAS's importances); a
field is None where the group's method has none.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from wmjax.methods import Step
from wmjax.methods.replay import Reservoir, reservoir_add
from wmjax.methods.variant import Variant, with_extra_rows
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.penalty import penalty_grad
from wmjax.world_model.train_mdn import (
    MDNTrainState,
    make_mdn_train_step,
    make_penalized_train_step,
)


class Memory(NamedTuple):
    """What a member's method keeps (module docstring); None fields are unused."""

    snapshot: Any = None  # M*'s parameters: the anchor of a penalty
    reservoir: Reservoir | None = None
    penalty_state: Any = None  # the penalty's state (`Penalty.init`)


class MemoryWeights(NamedTuple):
    """How much of its memory a member uses in an epoch (`wmjax.continual.state.memory_weights`):
    the mask of its extra rows (1, or 0 where the memory is not in use yet) and its penalty's
    strength λ (0 likewise, and for a method without a penalty). Leaves: () per member."""

    rows: Any
    strength: Any


def make_member_epoch(
    model: MDNRNN,
    optimizer: Any,
    variant: Variant,
    *,
    n_extra: int,
) -> Callable:
    """`(state, memory, real, pool, weights, key, record_key) -> (state, memory, losses)` of one
    member's epoch (module docstring). `pool` is read by pool variants, `record_key` by
    recording ones (pass None otherwise). `weights` are the member's `MemoryWeights` this
    epoch: the extra rows' mask and the penalty's λ. The paper's two conditions are
    `Variant("pool")` and `Variant()`."""
    plain_step = make_mdn_train_step(model, optimizer)
    penalized_step = make_penalized_train_step(model, optimizer, penalty_grad)

    def member_epoch(
        state: MDNTrainState, memory: Memory, real, pool, weights: MemoryWeights, key, record_key
    ):
        penalty = variant.penalty

        def body(carry, inputs):
            state, penalty_state = carry
            real_step, step_key = inputs
            pick_key, z_key = jax.random.split(step_key)
            batch = with_extra_rows(
                variant, real_step, pool, memory.reservoir, pick_key, n_extra, weights.rows
            )
            if penalty is None:
                state, metrics = plain_step(state, batch, z_key)
                return (state, penalty_state), metrics["loss"]
            importances = penalty.weights(penalty_state)
            new_state, metrics, grads, output_grad = penalized_step(
                state, batch, z_key, memory.snapshot, importances, weights.strength
            )
            step = Step(grads, state.params, new_state.params, output_grad)
            return (new_state, penalty.accumulate(penalty_state, step)), metrics["loss"]

        keys = jax.random.split(key, real.actions.shape[0])
        carry = (state, memory.penalty_state)
        (state, penalty_state), losses = jax.lax.scan(body, carry, (real, keys))
        memory = memory._replace(penalty_state=penalty_state)
        if variant.fills_reservoir:
            flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), real)
            memory = memory._replace(reservoir=reservoir_add(memory.reservoir, flat, record_key))
        return state, memory, losses

    return member_epoch
