"""The one progress helper: every long loop of wmjax shows a tqdm bar made here, so bars look
alike and `progress=False` (or the environment variable TQDM_DISABLE=1, for batch jobs and
logs) silences them all."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

from tqdm.auto import tqdm

Log = Callable[[str], None]
"""Where a stage's progress lines go: `print`, `progress_write` or a notebook's logger."""


def progress_bar(
    total: int | float | None,
    desc: str,
    *,
    enabled: bool = True,
    unit: str = "it",
    initial: int = 0,
    leave: bool = True,
    unit_scale: bool = False,
) -> tqdm:
    """A bar over `total` steps of `unit`, disabled (a no-op with the same methods) unless
    `enabled` (and TQDM_DISABLE is unset)."""
    return tqdm(
        total=total,
        initial=initial,
        desc=desc,
        unit=unit,
        unit_scale=unit_scale,
        leave=leave,
        disable=not _shown(enabled),
        dynamic_ncols=True,
    )


def progress_iter(
    iterable: Any, desc: str, *, enabled: bool = True, unit: str = "it", leave: bool = False
):
    """`iterable` wrapped in a bar (see `progress_bar`)."""
    return tqdm(
        iterable, desc=desc, unit=unit, leave=leave, disable=not _shown(enabled), dynamic_ncols=True
    )


def _shown(enabled: bool) -> bool:
    return enabled and os.environ.get("TQDM_DISABLE", "") in ("", "0")


def progress_write(message: str) -> None:
    """Print a line without breaking the bars on screen."""
    tqdm.write(message)
