"""The smoke run's numbers against the golden file (`tests/golden_smoke.py`): every other
end-to-end check compares runs of one test session, so a deterministic change to the numbers
would pass them all; this one fails it."""

from __future__ import annotations

import json

import numpy as np
from golden_smoke import ATOL, GOLDEN, RTOL, pinned

REGENERATE = 'make golden WHY="..."'


def _close(got, want, where: str) -> list[str]:
    """Where `got` differs from `want` beyond the tolerance (None = NaN in strict JSON)."""
    if isinstance(want, dict):
        return [d for k in want for d in _close(got.get(k), want[k], f"{where}.{k}")]
    if isinstance(want, list):
        if not isinstance(got, list) or len(got) != len(want):
            return [f"{where}: {got!r} against {want!r}"]
        return [
            d
            for i, (g, w) in enumerate(zip(got, want, strict=True))
            for d in _close(g, w, f"{where}[{i}]")
        ]
    if isinstance(want, str) or want is None or got is None:
        return [] if got == want else [f"{where}: {got!r} against {want!r}"]
    if np.isclose(got, want, rtol=RTOL, atol=ATOL):
        return []
    return [f"{where}: {got!r} against {want!r}"]


def test_the_smoke_run_gives_the_golden_numbers(smoke_run):
    golden = json.loads(GOLDEN.read_text())
    metrics = json.loads((smoke_run / "run" / "metrics.json").read_text())
    differences = _close(pinned(metrics), {k: v for k, v in golden.items() if k != "why"}, "")
    assert not differences, (
        f"{len(differences)} numbers moved from {GOLDEN.name} (first: {differences[:3]}); if the "
        f"change is meant, regenerate it with `{REGENERATE}` and commit it saying why"
    )


def test_the_golden_check_fails_on_a_change_in_the_sixth_digit():
    """The tolerance lets the CPUs' 5e-7 through and stops a real change."""
    golden = json.loads(GOLDEN.read_text())
    loss = golden["test_loss"][0]["with_rehearsal"][-1][0]
    assert _close(loss * (1 + 5e-7), loss, "") == []
    assert _close(loss * (1 + 1e-4), loss, "") != []
