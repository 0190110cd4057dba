"""`noise_rehearsal`: the control of pseudo-rehearsal. The same generator fills the same extra
rows, run from the untrained initial M*/C*, which it never updates (`freezes=False`): does the
effect need a learned world model, or any extra sequences?"""

from wmjax.methods.base import Method

METHOD = Method(
    name="noise_rehearsal",
    summary="the same generator from the untrained M*/C* (the control)",
    rows="pool",
    freezes=False,
    stored_bytes=lambda sizes: sizes.snapshot,
)
