"""The methods a run compares (`methods`: names of `wmjax.methods`, one module per method) and
the settings of the baselines among them (`BaselinesConfig`).

A penalty method may name its own λ, `ewc@1000` or `l2_snapshot@0.1` (else `baselines` gives
it), so one run can hold several strengths side by side (the λ sweep, docs/methods.md).
"""

from __future__ import annotations

from dataclasses import dataclass

from wmjax.config.checks import _check

PAPER_METHODS = ("with_rehearsal", "without_rehearsal")
"""The paper's paired conditions: every run has both (every metric pairs against them)."""


BUILTIN_METHODS: dict[str, bool] = {
    "with_rehearsal": False,
    "without_rehearsal": False,
    "real_replay": False,
    "noise_rehearsal": False,
    "ewc": True,
    "l2_snapshot": True,
    "si": True,
    "mas": True,
    "joint": False,
}
"""Every built-in method of `wmjax.methods` (one module each, in the order reports list them)
and whether it has a penalty, so a name may set its strength (`ewc@λ`); `wmjax.methods` checks
that its registry holds exactly these."""

_REGISTERED: dict[str, bool] = {}
"""Methods defined outside `wmjax.methods` (`wmjax.methods.register` adds them)."""


def declare_method(name: str, has_penalty: bool) -> None:
    """Make a method of one's own known to configs (`wmjax.methods.register` calls it)."""
    _REGISTERED[name] = has_penalty


def known_methods() -> dict[str, bool]:
    """Every method a config may name, and whether it has a penalty."""
    return BUILTIN_METHODS | _REGISTERED


def is_known(name: str) -> bool:
    """`name` is a known method's, or a penalty method's with a strength λ >= 0 (`ewc@1000`)."""
    known = known_methods()
    base, at, value = name.partition("@")
    if not at:
        return base in known
    try:
        return known.get(base, False) and float(value) >= 0
    except ValueError:
        return False


def check_methods(methods: tuple[str, ...]) -> None:
    """`methods` must name known methods (`known_methods`), each once, both of the paper's
    among them."""
    known = known_methods()
    penalties = [name for name, has_penalty in known.items() if has_penalty]
    _check(
        all(is_known(m) for m in methods),
        "methods",
        f"names among {' | '.join(known)} (a penalty method also as "
        f"{', '.join(f'{m}@λ' for m in penalties)})",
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
    si_lambda: float = 1.0
    """λ of synaptic intelligence's penalty λ/2 · Σ Ω (θ − θ*)²: the best of the SI and MAS
    sweep in docs/methods.md."""
    si_damping: float = 1e-3
    """ξ of SI's Ω ← Ω + ω / ((Δθ)² + ξ) (Zenke et al.'s 1e-3)."""
    mas_lambda: float = 0.1
    """λ of MAS's penalty λ/2 · Σ Ω (θ − θ*)²: the best of the same sweep."""
    mas_decay: float = 0.9
    """γ of MAS's online importances: Ω ← γ Ω + Ω_exposure (as EWC's)."""

    def __post_init__(self) -> None:
        for name in ("replay_segments", "replay_bytes"):
            value = getattr(self, name)
            _check(value >= 0, f"baselines.{name}", "an integer >= 0 (0: memory-matched)", value)
        for name in ("ewc_lambda", "l2_lambda", "si_lambda", "mas_lambda"):
            value = getattr(self, name)
            _check(value >= 0, f"baselines.{name}", "a number >= 0", value)
        for name in ("ewc_decay", "mas_decay"):
            value = getattr(self, name)
            _check(0.0 <= value <= 1.0, f"baselines.{name}", "a number in [0, 1]", value)
        _check(self.si_damping > 0, "baselines.si_damping", "a number > 0", self.si_damping)
