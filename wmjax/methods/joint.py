"""`joint`: the upper bound of the field's tables, not a continual method. M trains on every
task's real data from the first epoch on: each batch is drawn i.i.d. from the union of all
tasks' training segments, with the same steps and schedule as every other method (the exposure
order still names the epochs, but no exposure is one task's). It keeps the whole dataset.

C (with `a2c.enabled`) has no joint form here: its exposures step one game's emulators at a
time, so joint's C trains as fine-tuning's does (a multi-game A2C is another experiment).
"""

from wmjax.methods.base import Method

METHOD = Method(
    name="joint",
    summary="every task's real data from the first epoch, i.i.d. (the upper bound)",
    joint=True,
    stored_bytes=lambda sizes: sizes.dataset,
)
