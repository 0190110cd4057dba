"""Timing helpers shared by the benchmark sections: medians after a warm-up."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable


def time_call(
    fn: Callable[[], object], *, repeats: int = 5, warmup: int = 1
) -> tuple[float, float]:
    """Run `fn` `warmup` times (the first run's duration is returned as the compile/warm-up time),
    then `repeats` times; returns (first_call_seconds, median_seconds). `fn` must block until its
    result is ready (call `jax.block_until_ready` inside)."""
    start = time.perf_counter()
    fn()
    first = time.perf_counter() - start
    for _ in range(warmup - 1):
        fn()
    durations = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        durations.append(time.perf_counter() - start)
    return first, statistics.median(durations)
