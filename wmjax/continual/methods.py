"""How each method (`wmjax.config.methods`) keeps earlier tasks, as data the loop reads, and the
pure parts of the baselines: the reservoir of real segments and the snapshot penalty.

A method either fills the extra rows of M's batches (`rows`: simulated rollouts of a pool, or
real segments of a reservoir), or adds a penalty toward M* to M's loss (`penalty`), or neither
(fine-tuning). Every method is inactive during the first exposure: there is nothing to keep yet.

- Pool methods (`with_rehearsal`, `noise_rehearsal`) share the generator; `noise_rehearsal`
  never updates its M*/C* (`freezes`), so they stay the untrained initial parameters.
- `real_replay`: reservoir sampling (Vitter's algorithm R) over every real segment M trained
  on, task-agnostic. The i-th segment of the stream (from 0) takes slot i while the reservoir
  fills, then a uniform slot of [0, i] (dropped when that is >= K): each segment seen stays with
  probability K / n. `reservoir_add` does a whole epoch's segments in one vectorised step: the
  slots are drawn independently of the contents, so the last writer of a slot is what the
  sequential algorithm would have left there.
- `ewc`: online EWC (Schwarz et al. 2018): at each exposure boundary F ← γ F + F_e, where F_e is
  the mean squared gradient of M's loss over the exposure's own training steps (the
  minibatch-gradient Fisher, accumulated while training, as EWC++ does: no extra pass); the
  penalty is λ/2 · Σ F (θ − θ*)² toward the M* frozen at that boundary. `l2_snapshot`: F = 1.

With C (`a2c.enabled`), real replay's C distils from C* on segments of the reservoir as the
pool methods' C does on simulated rollouts: `replay_teacher` gives them M*'s h and C*'s logits.
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import ConfigError, ExperimentConfig
from wmjax.config.methods import METHODS
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.rehearsal import Rollouts


class MethodSpec(NamedTuple):
    """What a method does after the first exposure (module docstring)."""

    rows: str  # "none" | "pool" | "replay": what fills a batch's extra rows
    penalty: str  # "none" | "ewc" | "l2": a penalty toward M* on M's loss
    freezes: bool  # M*/C* := M/C at each exposure boundary


SPECS = {
    "with_rehearsal": MethodSpec("pool", "none", True),
    "without_rehearsal": MethodSpec("none", "none", True),
    "real_replay": MethodSpec("replay", "none", True),
    "noise_rehearsal": MethodSpec("pool", "none", False),
    "ewc": MethodSpec("none", "ewc", True),
    "l2_snapshot": MethodSpec("none", "l2", True),
}
assert tuple(SPECS) == METHODS, "every configurable method has a spec"


class Variant(NamedTuple):
    """Which compiled epoch program a device runs: the extra rows it builds, the penalty it
    adds, and whether it offers the epoch's real segments to a reservoir (`fills_reservoir`;
    the log records are `wmjax.continual.records`'s)."""

    rows: str = "none"
    penalty: str = "none"
    fills_reservoir: bool = False


def epoch_variant(specs: list[MethodSpec], remembers: np.ndarray) -> Variant:
    """The variant for members of `specs` (one method; padding copies share it) whose memory is
    in use where `remembers`: rows and the l2 penalty only once memory is in use; EWC always
    (its Fisher accumulates from the first exposure on); a reservoir always records."""
    if len(set(specs)) != 1:
        raise ValueError(f"members of one device follow one method, got {sorted(set(specs))}")
    spec, on = specs[0], bool(np.any(remembers))
    return Variant(
        rows=spec.rows if on else "none",
        penalty="ewc" if spec.penalty == "ewc" else (spec.penalty if on else "none"),
        fills_reservoir=spec.rows == "replay",
    )


# ---- memory sizes ----------------------------------------------------------------------------


def tree_bytes(tree: Any) -> int:
    """Bytes of every array leaf of `tree` (shapes and dtypes only)."""
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))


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
