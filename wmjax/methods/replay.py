"""`real_replay`: a task-agnostic reservoir of the real training segments M trained on, whose
segments fill the extra rows of M's batches (memory-matched: as many bytes as M*/C* by default).

Reservoir sampling (Vitter's algorithm R) over every real segment M trained on: the i-th segment
of the stream (from 0) takes slot i while the reservoir fills, then a uniform slot of [0, i]
(dropped when that is >= K): each segment seen stays with probability K / n. `reservoir_add`
does a whole epoch's segments in one vectorised step: the slots are drawn independently of the
contents, so the last writer of a slot is what the sequential algorithm would have left there.

With C (`a2c.enabled`), real replay's C distils from C* on segments of the reservoir as the pool
methods' C does on simulated rollouts: `replay_teacher` gives them M*'s h and C*'s logits.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from wmjax.config import ConfigError, ExperimentConfig
from wmjax.methods.base import Method, tree_bytes
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.rehearsal import Rollouts

METHOD = Method(
    name="real_replay",
    summary="a task-agnostic reservoir of real training segments (memory-matched)",
    rows="replay",
    stored_bytes=lambda sizes: sizes.capacity * sizes.segment,
)


def segment_bytes(segment: MDNBatch) -> int:
    """Bytes one stored real segment takes in the reservoir (a (T, ...) MDNBatch)."""
    return tree_bytes(segment)


def replay_capacity(
    config: ExperimentConfig, snapshot_bytes: int, one_segment_bytes: int, segments_seen: int
) -> int:
    """The reservoir's size in segments (`baselines`): unbounded = every segment the run will
    offer (`segments_seen`); else `replay_segments`; else as many segments as fit in
    `replay_bytes` or, by default, in the snapshot's bytes (memory-matched)."""
    b = config.baselines
    if b.replay_unbounded:
        return segments_seen
    if b.replay_segments:
        return b.replay_segments
    budget = b.replay_bytes or snapshot_bytes
    capacity = budget // one_segment_bytes
    if capacity < 1:
        raise ConfigError(
            f"baselines.replay_bytes={budget} is invalid: allowed at least one segment "
            f"({one_segment_bytes} bytes)"
        )
    return int(capacity)


# ---- the reservoir ---------------------------------------------------------------------------


class Reservoir(NamedTuple):
    """One member's reservoir: `buffer` (K, T, ...) real segments, `seen` () int32."""

    buffer: MDNBatch
    seen: jax.Array


def empty_reservoir(template: MDNBatch, capacity: int) -> Reservoir:
    """An empty reservoir of `capacity` segments shaped and typed like `template` (T, ...)."""
    buffer = jax.tree.map(lambda x: jnp.zeros((capacity, *x.shape), x.dtype), template)
    return Reservoir(buffer, jnp.zeros((), jnp.int32))


def reservoir_add(reservoir: Reservoir, segments: MDNBatch, key: jax.Array) -> Reservoir:
    """`reservoir` after offering it `segments` (N, T, ...) in order (algorithm R, module
    docstring)."""
    capacity = reservoir.buffer.actions.shape[0]
    n = segments.actions.shape[0]
    t = reservoir.seen + jnp.arange(n, dtype=jnp.int32)  # each segment's place in the stream
    drawn = jax.random.randint(key, (n,), 0, t + 1)
    slot = jnp.where(t < capacity, t, drawn)
    slot = jnp.where(slot < capacity, slot, capacity)  # capacity: dropped
    writer = jnp.full((capacity + 1,), -1, jnp.int32).at[slot].max(jnp.arange(n, dtype=jnp.int32))
    writer = writer[:capacity]
    taken = writer >= 0
    source = jnp.maximum(writer, 0)

    def put(old: jax.Array, new: jax.Array) -> jax.Array:
        keep = taken.reshape((-1,) + (1,) * (old.ndim - 1))
        return jnp.where(keep, jnp.asarray(new)[source].astype(old.dtype), old)

    buffer = jax.tree.map(put, reservoir.buffer, segments)
    return Reservoir(buffer, reservoir.seen + n)


def replay_rows(reservoir: Reservoir, key: jax.Array, n_rows: int) -> MDNBatch:
    """`n_rows` segments drawn without replacement from the filled part of `reservoir`, as
    float32 rows of a batch; rows beyond what it holds are masked out."""
    capacity = reservoir.buffer.actions.shape[0]
    filled = jnp.minimum(reservoir.seen, capacity)
    u = jax.random.uniform(key, (capacity,))
    u = jnp.where(jnp.arange(capacity) < filled, u, 2.0)  # empty slots sort last
    _, index = jax.lax.top_k(-u, n_rows)
    rows = jax.tree.map(lambda x: x[index], reservoir.buffer)
    valid = (jnp.arange(n_rows) < filled).astype(jnp.float32)
    return rows._replace(mask=rows.mask.astype(jnp.float32) * valid[:, None])


def replay_teacher(
    mdn_model: Any, controller_model: Any, mdn_params: Any, controller_params: Any, rows: MDNBatch
) -> Rollouts:
    """C*'s targets on replayed real segments (`rows` (N, T, ...)), in the fields of simulated
    rollouts, so C distils from C* on them as it does on a pool (`distill_pool`): z = the stored
    μ (what C acts on for a real frame), h = M*'s LSTM over z from h = 0 at the segment start
    (M's training semantics), policy_logits = C*([z, h]); actions, rewards, dones and mask as
    stored (float32)."""
    z = rows.mu.astype(jnp.float32)
    actions = rows.actions.astype(jnp.int32)
    _, h = mdn_model.apply(mdn_params, z, actions)
    h = h.astype(jnp.float32)
    logits = controller_model.apply(controller_params, z, h).logits.astype(jnp.float32)
    as_float = functools.partial(jnp.asarray, dtype=jnp.float32)
    return Rollouts(
        z=z,
        actions=actions,
        rewards=as_float(rows.rewards),
        dones=as_float(rows.dones),
        policy_logits=logits,
        h=h,
        mask=as_float(rows.mask),
    )
