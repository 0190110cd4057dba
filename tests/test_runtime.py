"""The runtime's compilation cache: a program that runs on both host devices compiles once
(`wmjax.infra.runtime.share_compiles_across_host_devices`), checked in fresh processes with
caches of their own, against the same program without the sharing."""

from __future__ import annotations

import json
import subprocess
import sys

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
    entries = sorted(p.name for p in cache.iterdir() if p.name.endswith("-cache"))
    return json.loads(result.stdout), entries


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
