"""The JAX runtime of a run, set up once by the entry point before anything compiles: the
persistent compilation cache (so a resumed or repeated run loads its programs instead of
compiling them again) and a one-line description of the devices the run uses."""

from __future__ import annotations

import os
from pathlib import Path

import jax

CACHE_ENV = "JAX_COMPILATION_CACHE_DIR"
"""JAX's own variable: where set, the run uses that directory as is."""


def default_cache_dir() -> Path:
    """`$XDG_CACHE_HOME/wmjax/jax-compilation` (`~/.cache/wmjax/jax-compilation` by default)."""
    root = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(root) / "wmjax" / "jax-compilation"


def enable_compilation_cache() -> str | None:
    """Point JAX's persistent compilation cache at `$JAX_COMPILATION_CACHE_DIR` or
    `default_cache_dir()`; returns the directory (None where it cannot be created: the run
    then compiles as usual)."""
    directory = os.environ.get(CACHE_ENV) or str(default_cache_dir())
    try:
        Path(directory).mkdir(parents=True, exist_ok=True)
    except OSError:
        return None
    jax.config.update("jax_compilation_cache_dir", directory)
    return directory


def describe_devices() -> str:
    """e.g. `JAX 0.10.2, backend cpu: 1 device (TFRT_CPU_0)`, or the GPUs' kinds."""
    devices = jax.devices()
    kinds = sorted({d.device_kind for d in devices})
    return (
        f"JAX {jax.__version__}, backend {jax.default_backend()}: {len(devices)} device"
        f"{'s' if len(devices) != 1 else ''} ({', '.join(kinds)}), "
        f"{jax.process_count()} process{'es' if jax.process_count() != 1 else ''}"
    )
