"""Every bar of wmjax is silenced by `enabled=False` or by TQDM_DISABLE=1 (batch jobs and logs)."""

from __future__ import annotations

import pytest

from wmjax.infra.progress import progress_bar, progress_iter


@pytest.mark.parametrize(
    "make",
    [lambda **kw: progress_bar(3, "bar", **kw), lambda **kw: progress_iter(range(3), "iter", **kw)],
)
def test_bars_are_off_when_disabled_or_by_the_environment(make, monkeypatch):
    monkeypatch.delenv("TQDM_DISABLE", raising=False)
    assert not make().disable
    assert make(enabled=False).disable
    monkeypatch.setenv("TQDM_DISABLE", "1")
    assert make().disable
    monkeypatch.setenv("TQDM_DISABLE", "0")
    assert not make().disable
