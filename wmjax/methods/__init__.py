"""The continual-learning methods a run can compare, one module per method (design §5 and the
methods harness; docs/methods.md: "Add a method").

Each module defines `METHOD`, a `wmjax.methods.base.Method`: what fills M's extra rows, the
penalty it adds to M's and C's losses (with its own state), whether it freezes M*/C* at each
exposure boundary, and the bytes it keeps. The loop (`wmjax.continual`, `wmjax.controller`)
reads only those declarations; it never compares a method's name.

Every method of a replication shares its schedule, real batches, initial parameters and keys,
so any two are paired. The paper's two conditions come first; the others are the field's:

- `with_rehearsal`, `without_rehearsal`: the paper's pseudo-rehearsal and plain fine-tuning;
- `real_replay`: a task-agnostic reservoir of real segments (memory-matched);
- `noise_rehearsal`: the generator run from the untrained M*/C* (the control);
- `ewc`, `l2_snapshot`, `si`, `mas`: penalties toward M* (online EWC, L2, synaptic
  intelligence, memory-aware synapses);
- `joint`: every task's real data from the first epoch, the upper bound (not continual).

A penalty method may name its own λ, `ewc@1000` (else `baselines` gives it), so one run can
hold several strengths side by side (the λ sweep, docs/methods.md).
"""

from __future__ import annotations

from wmjax.config.methods import BUILTIN_METHODS, declare_method, is_known
from wmjax.methods import (
    ewc,
    finetune,
    joint,
    l2_snapshot,
    mas,
    noise_rehearsal,
    pseudo_rehearsal,
    replay,
    si,
)
from wmjax.methods.base import Method, Penalty, Sizes, Step

REGISTRY: dict[str, Method] = {
    module.METHOD.name: module.METHOD
    for module in (
        pseudo_rehearsal,
        finetune,
        replay,
        noise_rehearsal,
        ewc,
        l2_snapshot,
        si,
        mas,
        joint,
    )
}
"""Every method wmjax knows, by name, in the order reports list them."""

if {name: m.penalty is not None for name, m in REGISTRY.items()} != BUILTIN_METHODS:
    raise ImportError("wmjax.config.methods.BUILTIN_METHODS must list every method module here")

METHODS = tuple(REGISTRY)
"""Every built-in method's name, in the order reports list them (`make methods` runs them all)."""

PENALTY_METHODS = tuple(name for name, m in REGISTRY.items() if m.penalty is not None)
"""The built-in methods whose strength λ a name may set (`ewc@λ`)."""


def register(method: Method) -> Method:
    """Make `method` (defined outside this package) known to configs and runs under its name,
    and return it; registering a name again replaces the earlier one, a built-in's name is
    refused. A run that uses it must import its module first (an experiment definition does:
    docs/methods.md, "Add a method")."""
    if method.name in METHODS:
        raise ValueError(f"method name {method.name!r} is a built-in method's: choose another")
    if not method.name.isidentifier():
        raise ValueError(f"method name {method.name!r} is invalid: allowed a Python identifier")
    REGISTRY[method.name] = method
    declare_method(method.name, method.penalty is not None)
    return method


def method_base(name: str) -> str:
    """The method a name stands for: `ewc@1000` is `ewc`."""
    return name.split("@", 1)[0]


def method_of(name: str) -> Method:
    """The `Method` of a name (`ewc@1000` is EWC's)."""
    return REGISTRY[method_base(name)]


def method_strength(name: str, baselines) -> float:
    """λ of a penalty method's name (its `@λ`, else its `baselines` default); 0 for others."""
    base, _, value = name.partition("@")
    if value:
        return float(value)
    method = REGISTRY[base]
    return 0.0 if method.strength is None else float(method.strength(baselines))


__all__ = [
    "METHODS",
    "PENALTY_METHODS",
    "REGISTRY",
    "Method",
    "Penalty",
    "Sizes",
    "Step",
    "is_known",
    "method_base",
    "method_of",
    "method_strength",
    "register",
]
