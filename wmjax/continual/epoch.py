"""One member's epoch of M for every method (`Variant`, derived from the method's declarations,
`wmjax.methods`): a `lax.scan` over its training steps, each batch the real segments followed by
the method's extra rows (simulated rollouts of its pool, or segments of its reservoir; masked out
where its memory is not in use), each step with the method's penalty toward M* when it has one
(its λ an input, so one program serves every strength) and the penalty state's update;
afterwards the epoch's real segments are offered to the reservoir of a replay method.

`Memory` is what a method keeps besides M's train state, per member: M* (the penalty's anchor),
the reservoir and the penalty's state (EWC's Fisher, SI's path integrals, MAS's importances); a
field is None where the group's method has none.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from wmjax.methods import Method, Penalty, Step
from wmjax.methods.replay import Reservoir, replay_rows, reservoir_add
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.models.penalty import penalty_grad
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
    penalty_state: Any = None  # the penalty's state (`Penalty.init`)


class Variant(NamedTuple):
    """Which compiled epoch program a device runs: the extra rows it builds (`Method.rows`),
    the penalty it adds (None: none), and whether it offers the epoch's real segments to a
    reservoir (`fills_reservoir`; the log records are `wmjax.continual.records`'s)."""

    rows: str = "none"
    penalty: Penalty | None = None
    fills_reservoir: bool = False


def epoch_variant(methods: Sequence[Method], remembers: np.ndarray, baselines: Any) -> Variant:
    """The variant for members of `methods` (one method; padding copies share it) whose memory
    is in use where `remembers`: rows only once memory is in use; a penalty then too, or from
    the first exposure where it `accumulates_from_start` (EWC's Fisher, SI's path integral); a
    reservoir always records."""
    if len({m.name for m in methods}) != 1:
        raise ValueError(
            f"members of one device follow one method, got {sorted({m.name for m in methods})}"
        )
    method, on = methods[0], bool(np.any(remembers))
    penalty = None if method.penalty is None else method.penalty(baselines)
    if penalty is not None and not (on or penalty.accumulates_from_start):
        penalty = None
    return Variant(
        rows=method.rows if on else "none",
        penalty=penalty,
        fills_reservoir=method.has_reservoir,
    )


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
        penalty = variant.penalty

        def body(carry, inputs):
            state, penalty_state = carry
            real_step, step_key = inputs
            pick_key, z_key = jax.random.split(step_key)
            batch = batch_of(real_step, memory, pool, weight, pick_key)
            if penalty is None:
                state, metrics = plain_step(state, batch, z_key)
                return (state, penalty_state), metrics["loss"]
            weights = penalty.weights(penalty_state)
            new_state, metrics, grads, output_grad = penalized_step(
                state, batch, z_key, memory.snapshot, weights, weight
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
