"""numba's on-disk cache for UMAP: umap-learn and pynndescent jit many functions without
`cache=True`, so every process that fits a UMAP compiled them again. `cache_umap_compiles`
turns the cache on for them before their first compile."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from typing import Any

PACKAGES = ("umap", "pynndescent")


def umap_dispatchers() -> Iterator[tuple[str, str, Any]]:
    """(module, name, dispatcher) of every numba-jitted function the imported modules of
    `PACKAGES` hold (a function imported into several modules comes once per module)."""
    from numba.core.registry import CPUDispatcher

    for module_name, module in list(sys.modules.items()):
        if module is None or module_name.partition(".")[0] not in PACKAGES:
            continue
        for name, value in list(vars(module).items()):
            if isinstance(value, CPUDispatcher):
                yield module_name, name, value


def cache_umap_compiles() -> int:
    """Turn on numba's on-disk cache for umap-learn's and pynndescent's jitted functions that
    do not ask for it (`cache=True`) and are not compiled yet; returns how many. Uncached, a
    UMAP fit compiles them in every process: a 200-point fit and transform took 19 s on a
    2-core AMD EPYC (Zen 3, AVX2) in float32, and 0.6 s in a process that found them cached
    (the same embedding; 2026-12-24). The cache files sit where numba puts those of `cache=True`
    functions (beside the package's sources, or under NUMBA_CACHE_DIR); numba keys them on
    the source file, so an upgraded umap-learn compiles afresh."""
    turned_on = 0
    for _, _, dispatcher in umap_dispatchers():
        if dispatcher.stats.cache_path is not None or dispatcher.overloads:
            continue  # cached already (also when met again in another module), or compiled
        try:
            dispatcher.enable_caching()
        except RuntimeError:  # numba finds no writable place for this file's cache
            continue
        turned_on += 1
    return turned_on
