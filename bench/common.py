"""Timing helpers shared by the benchmark sections: medians after a warm-up."""

from __future__ import annotations

import math
import statistics
import tempfile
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


def median_interval(values: list[float], level: float = 0.95) -> tuple[float, float, float]:
    """A distribution-free confidence interval for the median of `values`: the order statistics
    (x_(k), x_(n+1-k)) with the largest k whose coverage 1 - 2·P(Bin(n, 1/2) < k) is at least
    `level`. Returns (low, high, coverage); with too few values for `level` (n ≤ 5 at 0.95),
    (min, max) and their coverage 1 - 2/2^n, below `level`."""
    ordered = sorted(values)
    n = len(ordered)
    if n == 0:
        raise ValueError("median_interval needs at least one value")

    def coverage(k: int) -> float:  # of (x_(k), x_(n+1-k)): 1 - 2·P(Bin(n, 1/2) <= k - 1)
        return 1.0 - 2.0 * sum(math.comb(n, i) for i in range(k)) / 2**n

    k = 1
    while k + 1 <= (n + 1) // 2 and coverage(k + 1) >= level:
        k += 1
    return ordered[k - 1], ordered[n - k], coverage(k)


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


class TorchChild:
    """Torch's step in a child process that times blocks of it on request, so a bench can time
    torch and JAX in turn, block by block, in one stretch: the machine's speed drifts by a
    quarter between minutes here, and two sides timed one after the other read that drift as a
    ratio. `module.factory(*args)` returns a callable running one blocking unit of torch's work.
    A child keeps torch's OpenMP threads, which spin after each op, off the cores while JAX runs;
    `block` sleeps `settle_s` after torch's block so they have stopped spinning."""

    def __init__(self, module: str, factory: str, *args: object, warmup: int = 3) -> None:
        import json
        import subprocess
        import sys
        from pathlib import Path

        code = (
            "import importlib, json, sys, time, torch\n"
            f"unit = getattr(importlib.import_module({module!r}), {factory!r})"
            "(*json.loads(sys.argv[1]))\n"
            "default = torch.get_num_threads()\n"
            f"for _ in range({warmup}):\n"
            "    unit()\n"
            "print(json.dumps({'threads': default}), flush=True)\n"
            "for line in sys.stdin:\n"
            "    threads, repeats = json.loads(line)\n"
            "    torch.set_num_threads(threads or default)\n"
            "    unit()  # one untimed unit at this thread count\n"
            "    durations = []\n"
            "    for _ in range(repeats):\n"
            "        start = time.perf_counter()\n"
            "        unit()\n"
            "        durations.append(time.perf_counter() - start)\n"
            "    print(json.dumps(durations), flush=True)\n"
        )
        root = Path(__file__).resolve().parents[1]
        self._stderr = tempfile.TemporaryFile(mode="w+")  # a file: a pipe could fill and block
        self._process = subprocess.Popen(
            [sys.executable, "-c", code, json.dumps(list(args))],
            cwd=root,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
        )
        self.threads: int = self._read()["threads"]

    def _read(self):
        import json

        line = self._process.stdout.readline()
        if not line:
            code = self._process.wait()
            self._stderr.seek(0)
            last = (self._stderr.read().strip().splitlines() or ["no message"])[-1]
            raise RuntimeError(f"torch's child process ended (exit {code}): {last}")
        return json.loads(line)

    def block(self, threads: int | None, repeats: int, settle_s: float = 0.3) -> float:
        """Median seconds of `repeats` units at `threads` (None: torch's default)."""
        import json

        self._process.stdin.write(json.dumps([threads or 0, repeats]) + "\n")
        self._process.stdin.flush()
        durations = self._read()
        time.sleep(settle_s)
        return statistics.median(durations)

    def close(self) -> None:
        self._process.stdin.close()
        self._process.wait(timeout=60)
        self._stderr.close()

    def __enter__(self) -> TorchChild:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def interleaved_against_torch(
    jax_unit: Callable[[], object], torch: TorchChild, *, rounds: int = 5, repeats: int = 5
) -> dict:
    """JAX's unit and torch's (default threads, then 1 thread), timed block by block in turn for
    `rounds` rounds of `repeats` units each. Returns the median seconds per unit of each side
    over all rounds ("jax", "torch_default", "torch_1") and "ratio": the median over rounds of
    torch's better time that round over JAX's (> 1: JAX is faster), with "ratios" (each
    round's) and "ratio_interval" (`median_interval` of them: low, high, coverage). The
    per-round ratio pairs blocks a few seconds apart, so drift between minutes cancels out of
    it."""
    times: dict[str, list[float]] = {"jax": [], "torch_default": [], "torch_1": []}
    ratios = []
    jax_unit()  # warm
    for _ in range(rounds):
        times["torch_default"].append(torch.block(None, repeats))
        times["torch_1"].append(torch.block(1, repeats))
        _, jax_median = time_call(jax_unit, repeats=repeats, warmup=1)
        times["jax"].append(jax_median)
        best_torch = min(times["torch_default"][-1], times["torch_1"][-1])
        ratios.append(best_torch / jax_median)
    medians = {name: statistics.median(values) for name, values in times.items()}
    return {
        **medians,
        "ratio": statistics.median(ratios),
        "ratios": ratios,
        "ratio_interval": median_interval(ratios),
    }


def report_ratio(report: Callable[[str, float, str], None], metric: str, timed: dict) -> None:
    """Report `interleaved_against_torch`'s ratio as `metric` and its median interval as
    `metric`_ci_low and `metric`_ci_high (the coverage is printed in a note)."""
    low, high, coverage = timed["ratio_interval"]
    report(metric, timed["ratio"], "x")
    report(f"{metric}_ci_low", low, "x")
    report(f"{metric}_ci_high", high, "x")
    print(
        f"note: {metric}: the {len(timed['ratios'])} rounds' median {timed['ratio']:.3f}, "
        f"[{low:.3f}, {high:.3f}] by order statistics ({coverage:.1%} coverage of the median)"
    )
