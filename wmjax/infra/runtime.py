"""The JAX runtime of a run, set up once by the entry point before anything compiles: one XLA
host device per core on a CPU (`host_devices_flag`, so the members of a group train on
separate cores), the persistent compilation cache (so a resumed or repeated run loads its
programs instead of compiling them again, and a program compiles once for all host devices,
`share_compiles_across_host_devices`) and a one-line description of the devices. JAX is
imported only inside the functions: the entry point imports this module before JAX starts."""

from __future__ import annotations

import os
from pathlib import Path

HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def expose_host_devices(environ: dict | None = None) -> int | None:
    """Set `XLA_FLAGS` to one XLA host (CPU) device per core this process may run on, unless
    the user set `XLA_FLAGS` (their flags win, unchanged); returns the count set, or None.
    Must run before JAX starts its backend; it changes nothing on a GPU, whose devices are
    the GPUs."""
    environ = os.environ if environ is None else environ
    if "XLA_FLAGS" in environ:
        return None
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    environ["XLA_FLAGS"] = f"{HOST_DEVICES_FLAG}={cores}"
    return cores


CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
"""JAX's own variable: where set, the run uses that directory as is."""

MIN_COMPILE_TIME_ENV = "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"
"""JAX's own variable: where set, the run keeps its value; else every program is cached."""


def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME/wmjax/jax-compilation` (`~/.cache/wmjax/jax-compilation` by default)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "wmjax" / "jax-compilation"


def enable_compilation_cache() -> str | None:
    """Point JAX's persistent compilation cache at `$JAX_COMPILATION_CACHE_DIR` or
    `default_cache_dir()`; returns the directory (None where it cannot be created: the run
    then compiles as usual).

    Every program is cached, the small ones too (JAX's default keeps only those that took a
    second or more to compile; `$JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS` still sets it).
    A smoke run compiles about 190 small programs (the shell's slices, stacks and casts on
    device arrays), 7-8 s of a warm run on the AMD Zen 3 (docs/timings.md)."""
    directory = os.environ.get(CACHE_ENV) or str(default_cache_dir())
    try:
        Path(directory).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    import jax

    jax.config.update("jax_compilation_cache_dir", directory)
    if MIN_COMPILE_TIME_ENV not in os.environ:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    share_compiles_across_host_devices()
    return directory


def share_compiles_across_host_devices() -> None:
    """Key the persistent cache's CPU programs without their device assignment, as JAX does
    for GPUs: a group's members run the same program on each host device
    (`wmjax.continual.placement`), which JAX otherwise compiles once per device. The second
    device then loads the first one's executable, deserialised for its own device (JAX passes
    the current compile options to the load). A CPU executable does not depend on which host
    device runs it: the smoke run's metrics.json is the same bit for bit either way. Idempotent;
    other platforms keep JAX's keys. This wraps `jax._src.cache_key.get`, a private function
    (JAX is pinned in constraints.txt; `tests/test_runtime.py` fails if the wrap stops
    working)."""
    import copy

    import numpy as np
    from jax._src import cache_key
    from jax._src.lib import xla_client

    if getattr(cache_key.get, "shares_host_devices", False):
        return
    keyed = cache_key.get

    def get(module, devices, compile_options, backend, *args, **kwargs):
        assignment = compile_options.device_assignment
        if backend.platform == "cpu" and assignment is not None:
            shape = (assignment.replica_count(), assignment.computation_count())
            compile_options = copy.deepcopy(compile_options)
            canonical = np.arange(shape[0] * shape[1]).reshape(shape)
            compile_options.device_assignment = xla_client.DeviceAssignment.create(canonical)
        return keyed(module, devices, compile_options, backend, *args, **kwargs)

    get.shares_host_devices = True
    cache_key.get = get


def describe_devices() -> str:
    """e.g. `JAX 0.10.2, backend cpu: 1 device (TFRT_CPU_0)`, or the GPUs' kinds."""
    import jax

    devices = jax.local_devices()
    kinds = sorted({d.device_kind for d in devices})
    return (
        f"JAX {jax.__version__}, backend {jax.default_backend()}: {len(devices)} device"
        f"{'s' if len(devices) != 1 else ''} per process ({', '.join(kinds)}), "
        f"{jax.process_count()} process{'es' if jax.process_count() != 1 else ''}"
    )
