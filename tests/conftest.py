"""Shared fixtures: a tiny dataset collected once per test session; one persistent JAX
compilation cache per session, so the CLI runs of the end-to-end tests (each a fresh process)
reuse each other's compiles instead of repeating them (the cache starts empty every session)."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile

import pytest

_CACHE = tempfile.mkdtemp(prefix="wmjax-jax-cache-")
atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # inherited by the CLI subprocesses
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)  # in case jax was imported earlier
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

from wmjax.data import collect  # noqa: E402

TINY = dict(seed=0, min_len=20, max_len=40, rollouts_per_shard=2, n_envs=2, progress=False)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Five rollouts of riverraid and tutankham (4 train, 1 test each), 20..40 steps."""
    out = tmp_path_factory.mktemp("dataset")
    for game in ("riverraid", "tutankham"):
        collect(game, 5, out, **TINY)
    return out
