"""Which compiled epoch program a group of members runs (`Variant`), derived from its method's
declarations, and the extra rows it adds to a batch of real segments (`with_extra_rows`): the
only place where the kinds of rows (`Method.rows`) are told apart."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import jax
import numpy as np

from wmjax.methods.base import Method, Penalty
from wmjax.methods.replay import Reservoir, replay_rows
from wmjax.world_model.batches import MDNBatch, concat_rows
from wmjax.world_model.rehearsal import Rollouts, make_rehearsal_batch


class Variant(NamedTuple):
    """Which compiled epoch program a device runs: the extra rows it builds (`Method.rows`),
    the penalty it adds (None: none), and whether it offers the epoch's real segments to a
    reservoir (`fills_reservoir`; the log records are `wmjax.continual.records`'s)."""

    rows: str = "none"
    penalty: Penalty | None = None
    fills_reservoir: bool = False

    @property
    def reads_pool(self) -> bool:
        """Its extra rows come from the members' pools of simulated rollouts."""
        return self.rows == "pool"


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
    penalty = method.penalty_for(baselines)
    if penalty is not None and not (on or penalty.accumulates_from_start):
        penalty = None
    return Variant(
        rows=method.rows if on else "none",
        penalty=penalty,
        fills_reservoir=method.has_reservoir,
    )


def with_extra_rows(
    variant: Variant,
    real: MDNBatch,
    pool: Rollouts | None,
    reservoir: Reservoir | None,
    key: jax.Array,
    n_extra: int,
    row_weight: Any,
) -> MDNBatch:
    """The batch of one step: the real segments `real` (B, T, ...) followed by `n_extra` rows of
    the variant's kind (rollouts drawn from `pool`, or segments drawn from `reservoir`), whose
    mask is multiplied by `row_weight` (0 where the memory is not in use yet); `real` alone
    for a variant without rows."""
    if variant.rows == "none":
        return real
    if variant.rows == "pool":
        batch = make_rehearsal_batch(real, pool, key, n_sim=n_extra)
    else:
        batch = concat_rows(real, replay_rows(reservoir, key, n_extra))
    n_real = real.actions.shape[0]
    return batch._replace(mask=batch.mask.at[n_real:].multiply(row_weight))
