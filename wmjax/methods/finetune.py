"""`without_rehearsal`: plain fine-tuning on each task's real data, the lower bound. It keeps
nothing."""

from wmjax.methods.base import Method

METHOD = Method(
    name="without_rehearsal",
    summary="plain fine-tuning, the lower bound",
)
