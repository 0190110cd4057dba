"""The continual-learning methods a run compares (design §5 and the methods harness), and the
settings of the baselines among them.

A *method* is a way to keep earlier tasks while M learns the current one. Every method of a
replication shares its schedule, real batches, initial parameters and keys, so any two are
paired. The paper's two conditions are the first two; the others are the field's baselines:

- `with_rehearsal`: the paper's pseudo-rehearsal, simulated rollouts of the frozen M*/C*;
- `without_rehearsal`: plain fine-tuning, the lower bound;
- `real_replay`: a task-agnostic reservoir of real training segments (memory-matched);
- `noise_rehearsal`: the same generator run from the untrained initial M*/C* (the control:
  does the effect need a learned world model, or any extra sequences?);
- `ewc`: online EWC toward M* (diagonal Fisher accumulated with a decay);
- `l2_snapshot`: the same penalty with F = 1.

A penalty method may name its own λ, `ewc@1000` or `l2_snapshot@0.1` (else `baselines` gives
it), so one run can hold several strengths side by side (the λ sweep, docs/methods.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from wmjax.config.checks import _check

PAPER_METHODS = ("with_rehearsal", "without_rehearsal")
"""The paper's paired conditions: every run has both (every metric pairs against them)."""

METHODS = PAPER_METHODS + ("real_replay", "noise_rehearsal", "ewc", "l2_snapshot")
"""Every method wmjax knows, in the order reports list them."""


PENALTY_METHODS = ("ewc", "l2_snapshot")
"""The methods whose strength λ a name may set (`ewc@λ`)."""


def method_base(name: str) -> str:
    """The method a name stands for: `ewc@1000` is `ewc`."""
    return name.split("@", 1)[0]


def method_strength(name: str, baselines: BaselinesConfig) -> float:
    """λ of a penalty method's name (its `@λ`, else the `baselines` default); 0 for others."""
    base, _, value = name.partition("@")
    if value:
        return float(value)
    return {"ewc": baselines.ewc_lambda, "l2_snapshot": baselines.l2_lambda}.get(base, 0.0)


def _known(name: str) -> bool:
    base, at, value = name.partition("@")
    if not at:
        return base in METHODS
    try:
        return base in PENALTY_METHODS and float(value) >= 0
    except ValueError:
        return False


def check_methods(methods: tuple[str, ...]) -> None:
    """`methods` must name known methods, each once, both of the paper's among them."""
    unknown = [m for m in methods if not _known(m)]
    _check(
        not unknown,
        "methods",
        f"names among {' | '.join(METHODS)} (a penalty method also as ewc@λ, l2_snapshot@λ)",
        methods,
    )
    _check(len(set(methods)) == len(methods), "methods", "each method at most once", methods)
    missing = [m for m in PAPER_METHODS if m not in methods]
    _check(
        not missing,
        "methods",
        f"a list that includes {' and '.join(PAPER_METHODS)} (every metric pairs against them)",
        methods,
    )


@dataclass(frozen=True)
class BaselinesConfig:
    """Settings of the baseline methods (`methods`); unused by the paper's two."""

    replay_segments: int = 0
    """Capacity of real_replay's reservoir in segments; 0 = memory-matched: as many bytes of
    stored segments as the M*/C* snapshot pseudo-rehearsal keeps (or `replay_bytes`)."""
    replay_bytes: int = 0
    """With replay_segments 0: the reservoir's size in bytes instead of the snapshot's (0 = the
    snapshot's)."""
    replay_unbounded: bool = False
    """Keep every real segment trained on (the ceiling of replay; overrides the two above)."""
    ewc_lambda: float = 1e6
    """λ of EWC's penalty λ/2 · Σ F (θ − θ*)²: the best of the sweep in docs/methods.md."""
    ewc_decay: float = 0.9
    """γ of online EWC: F ← γ F + F_exposure at each exposure boundary."""
    l2_lambda: float = 0.01
    """λ of l2_snapshot's penalty λ/2 · Σ (θ − θ*)²: the best of the same sweep's first run
    (its second could not tell 0.001 from it)."""

    def __post_init__(self) -> None:
        for name in ("replay_segments", "replay_bytes"):
            value = getattr(self, name)
            _check(value >= 0, f"baselines.{name}", "an integer >= 0 (0: memory-matched)", value)
        for name in ("ewc_lambda", "l2_lambda"):
            value = getattr(self, name)
            _check(value >= 0, f"baselines.{name}", "a number >= 0", value)
        _check(
            0.0 <= self.ewc_decay <= 1.0,
            "baselines.ewc_decay",
            "a number in [0, 1]",
            self.ewc_decay,
        )
