"""What a continual-learning method declares (`Method`), and the interface of a penalty toward
M* and C* (`Penalty`), which the loop calls without knowing which method it runs.

A method keeps earlier tasks while M (and C) learn the current one, in up to two ways:

- **extra rows** of M's batches (`Method.rows`), from one of the loop's two sources: `"pool"`,
  simulated rollouts that the frozen M*/C* generate (`wmjax.world_model.rehearsal`), or
  `"replay"`, real segments of a reservoir (`wmjax.methods.replay`); `"none"` adds no rows;
- a **penalty** toward the snapshot θ* frozen at the last exposure boundary (`Method.penalty`):
  λ/2 · Σ Ω (θ − θ*)², where Ω are the method's importances (1 for L2). The same penalty, with
  its own state, applies to C's A2C loss when the controller is enabled.

At each exposure boundary after the first, a method that `freezes` sets M*, C* := M, C; its
penalty consolidates what it accumulated over the exposure just ended (`Penalty.consolidate`)
before the freeze. Every method is inactive during the first exposure (nothing to keep yet),
except that a penalty with `accumulates_from_start` gathers its importances from the first step.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

ROWS = ("none", "pool", "replay")
"""The sources of a batch's extra rows that the loop provides (`Method.rows`)."""


class Step(NamedTuple):
    """One training step, as a penalty's `accumulate` sees it (inside the compiled step)."""

    grads: Any  # the gradient of the loss alone (no penalty) at `params`
    params: Any  # θ before the step
    new_params: Any  # θ after the step
    output_grad: Callable[[], Any]  # ∂ mean ‖f(x)‖² / ∂θ on the step's inputs (f: the model's
    # outputs); computed only where a penalty calls it


@dataclass(frozen=True)
class Penalty:
    """λ/2 · Σ Ω (θ − θ*)² toward the snapshot, with Ω from the penalty's state (`weights`).

    The base class is the L2 penalty: no state, Ω = 1, in use once the snapshot is a trained M.
    A subclass keeps a state pytree per model (`init`), adds to it after every training step
    (`accumulate`) and consolidates it at an exposure boundary (`consolidate`, before θ* := θ).
    Instances are static (hashable): each distinct penalty compiles its own programs."""

    name: ClassVar[str] = "l2"
    accumulates_from_start: ClassVar[bool] = False
    """True where the state gathers from the first exposure on (the penalty term is then in the
    program from the start, at strength 0 until there is a snapshot to keep)."""
    copies: ClassVar[int] = 1
    """Parameter-sized arrays kept between exposures (θ*, and Ω where it has one)."""

    def init(self, params: Any) -> Any:
        """The state before the first step (None: the penalty keeps none)."""
        return None

    def weights(self, state: Any) -> Any:
        """Ω of the penalty, shaped like the parameters (None: Ω = 1)."""
        return None

    def accumulate(self, state: Any, step: Step) -> Any:
        """The state after one more training step."""
        return state

    def consolidate(self, state: Any, params: Any, anchor: Any) -> Any:
        """The state at an exposure boundary: `params` are θ at the end of the exposure,
        `anchor` the θ* frozen at its start (the initial θ for the first exposure)."""
        return state


@dataclass(frozen=True)
class Sizes:
    """What a method's stored bytes are made of (`Method.stored_bytes`)."""

    snapshot: int  # M*'s parameters (and C*'s with the controller)
    segment: int  # one real segment of the reservoir
    capacity: int  # the reservoir's segments
    dataset: int = 0  # every task's encoded training data (what joint training keeps)


@dataclass(frozen=True, eq=False)
class Method:
    """A continual-learning method: what it adds to M's batches, the penalty it adds to the
    losses, whether it freezes M*/C* at each boundary, the bytes it keeps between tasks, and
    whether M's real data is every task's at once (`joint`, not a continual method: the upper
    bound) (module docstring). One module of `wmjax.methods` defines one."""

    name: str
    summary: str  # one line, as reports and docs list it
    rows: str = "none"
    freezes: bool = True
    penalty: Callable[[Any], Penalty] | None = None  # from `BaselinesConfig`
    strength: Callable[[Any], float] | None = None  # the default λ, from `BaselinesConfig`
    stored_bytes: Callable[[Sizes], int] = lambda sizes: 0
    joint: bool = False  # M trains on every task's real data at every epoch (the upper bound)

    def __post_init__(self) -> None:
        if self.rows not in ROWS:
            raise ValueError(f"Method.rows={self.rows!r} is invalid: allowed {' | '.join(ROWS)}")
        if (self.penalty is None) != (self.strength is None):
            raise ValueError(f"method {self.name}: a penalty needs a strength, and only one")

    def penalty_for(self, baselines: Any) -> Penalty | None:
        """Its penalty with the settings of `baselines` (`BaselinesConfig`), None without one."""
        return None if self.penalty is None else self.penalty(baselines)

    @property
    def rehearses(self) -> bool:
        """Its batches get extra rows after the first exposure."""
        return self.rows != "none"

    @property
    def has_pool(self) -> bool:
        """Its extra rows are simulated rollouts of M*/C*."""
        return self.rows == "pool"

    @property
    def has_reservoir(self) -> bool:
        """Its extra rows are real segments of a reservoir, which every epoch's real segments
        are offered to."""
        return self.rows == "replay"

    @property
    def remembers(self) -> bool:
        """It keeps earlier tasks after the first exposure (extra rows or a penalty)."""
        return self.rehearses or self.penalty is not None


# ---- helpers of penalties --------------------------------------------------------------------


class OnlineImportance(NamedTuple):
    """Importances consolidated at each boundary with a decay (online EWC's Fisher, MAS's Ω):
    `total` (Ω), the current exposure's sum of per-step importances, and its `steps`."""

    total: Any
    exposure_sum: Any
    steps: jax.Array


def empty_importance(params: Any) -> OnlineImportance:
    zeros = jax.tree.map(jnp.zeros_like, params)
    return OnlineImportance(zeros, zeros, jnp.zeros((), jnp.float32))


def importance_add(state: OnlineImportance, per_step: Any) -> OnlineImportance:
    """The exposure's sum after one more step whose importance is `per_step`."""
    summed = jax.tree.map(lambda s, x: s + x.astype(jnp.float32), state.exposure_sum, per_step)
    return state._replace(exposure_sum=summed, steps=state.steps + 1)


def importance_consolidate(state: OnlineImportance, decay: float) -> OnlineImportance:
    """At a boundary: Ω ← γ Ω + (the exposure's mean per-step importance); the sum restarts."""
    mean = jax.tree.map(lambda s: s / jnp.maximum(state.steps, 1.0), state.exposure_sum)
    total = jax.tree.map(lambda f, m: decay * f + m, state.total, mean)
    zeros = jax.tree.map(jnp.zeros_like, state.exposure_sum)
    return OnlineImportance(total, zeros, jnp.zeros((), jnp.float32))


@dataclass(frozen=True)
class OnlineImportancePenalty(Penalty):
    """A penalty whose Ω is online importances (`OnlineImportance`) with decay γ = `decay`: a
    subclass says what one step contributes (`per_step`), as EWC's squared gradient or MAS's
    output sensitivity."""

    accumulates_from_start: ClassVar[bool] = True
    copies: ClassVar[int] = 2  # θ* and Ω
    decay: float = 1.0

    def per_step(self, step: Step) -> Any:
        """One step's importance of each parameter (a pytree shaped like θ)."""
        raise NotImplementedError

    def init(self, params: Any) -> OnlineImportance:
        return empty_importance(params)

    def weights(self, state: OnlineImportance) -> Any:
        return state.total

    def accumulate(self, state: OnlineImportance, step: Step) -> OnlineImportance:
        return importance_add(state, self.per_step(step))

    def consolidate(self, state: OnlineImportance, params: Any, anchor: Any) -> OnlineImportance:
        return importance_consolidate(state, self.decay)


def tree_bytes(tree: Any) -> int:
    """Bytes of every array leaf of `tree` (shapes and dtypes only)."""
    return int(sum(np.prod(x.shape) * np.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree)))
