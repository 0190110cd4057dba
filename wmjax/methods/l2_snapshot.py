"""`l2_snapshot`: the penalty λ/2 · Σ (θ − θ*)² toward the M* (and C*) frozen at the last
boundary, from the second exposure on (`Penalty`, whose Ω is 1). It keeps θ*."""

from wmjax.methods.base import Method, Penalty

METHOD = Method(
    name="l2_snapshot",
    summary="an L2 pull toward the last snapshot",
    penalty=lambda baselines: Penalty(),
    strength=lambda baselines: baselines.l2_lambda,
    stored_bytes=lambda sizes: Penalty.copies * sizes.snapshot,
)
