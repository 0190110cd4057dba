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


def torch_available() -> bool:
    """Whether the PyTorch reference can run (it is the `bench` extra, not a dependency)."""
    import importlib.util

    return importlib.util.find_spec("torch") is not None


def torch_rates_in_subprocess(module: str, function: str, *args: object) -> dict:
    """Call `module.function(threads, *args)` -> rate in a child process, once with torch's
    default thread count and once with 1 thread; returns {"threads": n, "default": rate,
    "1": rate}. A child keeps torch's OpenMP threads, which spin after each op, from stealing
    the cores while JAX is timed, and the better of the two thread settings is the fair
    reference: under background load torch's 2 OpenMP threads can collapse."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import importlib, json, sys, torch\n"
        f"fn = getattr(importlib.import_module({module!r}), {function!r})\n"
        f"args = json.loads(sys.argv[1])\n"
        "threads = torch.get_num_threads()\n"
        "out = {'threads': threads, 'default': fn(None, *args), '1': fn(1, *args)}\n"
        "print(json.dumps(out))\n"
    )
    root = Path(__file__).resolve().parents[1]
    result = subprocess.run(
        [sys.executable, "-c", code, json.dumps(list(args))],
        cwd=root,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(result.stdout.strip().splitlines()[-1])
