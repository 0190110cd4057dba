"""Shared fixtures: a tiny dataset collected once per test session."""

from __future__ import annotations

import pytest

from wmjax.data import collect

TINY = dict(seed=0, min_len=20, max_len=40, rollouts_per_shard=2, n_envs=2, progress=False)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Five rollouts of riverraid and tutankham (4 train, 1 test each), 20..40 steps."""
    out = tmp_path_factory.mktemp("dataset")
    for game in ("riverraid", "tutankham"):
        collect(game, 5, out, **TINY)
    return out
