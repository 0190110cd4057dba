"""`with_rehearsal`: the paper's pseudo-rehearsal. After each exposure M and C are frozen as
M*/C*, whose simulated rollouts (`wmjax.world_model.rehearsal`) fill the extra rows of M's
batches in the next exposures, and which C distils from. It keeps M*'s (and C*'s) parameters."""

from wmjax.methods.base import Method

METHOD = Method(
    name="with_rehearsal",
    summary="the paper's pseudo-rehearsal: simulated rollouts of the frozen M*/C*",
    rows="pool",
    stored_bytes=lambda sizes: sizes.snapshot,
)
