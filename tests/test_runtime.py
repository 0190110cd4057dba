"""The runtime's compilation cache: a program that runs on both host devices compiles once
(`wmjax.infra.runtime.share_compiles_across_host_devices`), checked in fresh processes with
caches of their own, against the same program without the sharing; and the run caches small
programs too (`enable_compilation_cache`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

from wmjax.infra.runtime import CACHE_ENV, MIN_COMPILE_TIME_ENV

PROBE = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
if sys.argv[2] == "share":
    from wmjax.infra.runtime import share_compiles_across_host_devices
    share_compiles_across_host_devices()
    share_compiles_across_host_devices()  # idempotent: wraps once
f = jax.jit(lambda x: jnp.tanh(x @ x.T).sum(0))
x = np.linspace(-1, 1, 64 * 48, dtype=np.float32).reshape(64, 48)
outs = [f(jax.device_put(x, d)) for d in jax.devices()[:2]]
print(json.dumps({
    "devices": [next(iter(o.devices())).id for o in outs],
    "equal": bool(np.array_equal(np.asarray(outs[0]), np.asarray(outs[1]))),
    "reference": np.tanh(x.astype(np.float64) @ x.T.astype(np.float64)).sum(0).tolist(),
    "out": np.asarray(outs[1]).tolist(),
}))
"""


def _probe(cache, mode: str) -> tuple[dict, list]:
    """The probe in a fresh process (two host devices, from conftest's XLA_FLAGS); its report
    and the cache's entries."""
    result = subprocess.run(
        [sys.executable, "-c", PROBE, str(cache), mode], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout), _entries(cache)


def _entries(cache) -> list[str]:
    """The compiled programs a cache directory holds."""
    return sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache"))


def test_a_program_on_two_host_devices_compiles_once_and_runs_on_each(tmp_path):
    shared, shared_entries = _probe(tmp_path / "shared", "share")
    apart, apart_entries = _probe(tmp_path / "apart", "none")
    assert len(apart_entries) == 2  # JAX's own keys: one executable per device
    assert len(shared_entries) == 1  # one, loaded by the second device
    for report in (shared, apart):
        assert report["devices"] == [0, 1]  # each result where its input was
        assert report["equal"]
    assert shared["out"] == apart["out"]  # the loaded executable computes the same numbers
    error = max(abs(a - b) for a, b in zip(shared["out"], shared["reference"], strict=True))
    assert error < 1e-4


SMALL = """
import jax, jax.numpy as jnp, numpy as np
from wmjax.infra.runtime import enable_compilation_cache
enable_compilation_cache()
print(jax.config.jax_persistent_cache_min_compile_time_secs)
jax.jit(jnp.sin)(np.arange(3, dtype=np.float32)).block_until_ready()  # one program, ms to compile
"""


def _small_program_entries(cache, **env: str) -> tuple[str, int]:
    """SMALL in a fresh process with `cache` as the run's cache and JAX's min-compile-time
    variable only where `env` sets it; its printed setting and the cache's entries."""
    child = {k: v for k, v in os.environ.items() if k != MIN_COMPILE_TIME_ENV}
    child |= {CACHE_ENV: str(cache), **env}
    result = subprocess.run(
        [sys.executable, "-c", SMALL], capture_output=True, text=True, env=child
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return result.stdout.strip(), len(_entries(cache))


def test_the_run_caches_small_programs_unless_jax_is_told_otherwise(tmp_path):
    setting, entries = _small_program_entries(tmp_path / "default")
    assert (setting, entries) == ("0.0", 1)
    setting, entries = _small_program_entries(tmp_path / "told", **{MIN_COMPILE_TIME_ENV: "10"})
    assert (setting, entries) == ("10.0", 0)  # JAX's variable wins: nothing is that slow
