"""wmjax: continual learning with world models for pseudo-rehearsal (Ketz et al., 2019), in JAX.
The design (every number, every choice the paper leaves open) is docs/design.md, which the
docstrings cite as "design §n".

`import wmjax` is light (JAX starts only when something needs it): `wmjax.load_run(path)` reads
a run directory back (`wmjax.api.Run`), and `wmjax.api`, `wmjax.plots` (`wmjax.analysis.plots`)
and `wmjax.plots_supp` (`wmjax.analysis.plots_supp`) are imported on first use. The package's
levels, top to bottom, are listed in `wmjax.levels` (docs/layout.md).
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY_NAMES = {"load_run": "wmjax.api", "Run": "wmjax.api"}
_LAZY_MODULES = {
    "api": "wmjax.api",
    "plots": "wmjax.analysis.plots",
    "plots_supp": "wmjax.analysis.plots_supp",
}
__all__ = ["__version__", *_LAZY_NAMES, *_LAZY_MODULES]


def __getattr__(name: str) -> Any:
    if name in _LAZY_NAMES:
        return getattr(importlib.import_module(_LAZY_NAMES[name]), name)
    if name in _LAZY_MODULES:
        return importlib.import_module(_LAZY_MODULES[name])
    raise AttributeError(f"module 'wmjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
