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
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import ConfigError, ExperimentConfig
from wmjax.config.methods import METHODS
from wmjax.world_model.batches import MDNBatch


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
    adds, and whether it offers the epoch's real segments to a reservoir."""

    rows: str = "none"
    penalty: str = "none"
    records: bool = False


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
        records=spec.rows == "replay",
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


# ---- the penalty -----------------------------------------------------------------------------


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
