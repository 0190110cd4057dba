"""Shared fixtures: a tiny dataset collected once per test session; one persistent JAX
compilation cache per session, so the CLI runs of the end-to-end tests (each a fresh process)
reuse each other's compiles instead of repeating them (the cache starts empty every session).
The tests (and their CLI subprocesses) see two XLA host devices, as the entry point gives this
2-core machine, so the groups' members train sharded (`wmjax.continual.placement`)."""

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
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)  # in case jax was imported earlier
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

import numpy as np  # noqa: E402
from cli_helpers import run_cli  # noqa: E402

from wmjax.data import collect  # noqa: E402
from wmjax.data.latents import Latents  # noqa: E402

TINY = dict(seed=0, min_len=20, max_len=40, rollouts_per_shard=2, n_envs=2, progress=False)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Five rollouts of riverraid and tutankham (4 train, 1 test each), 20..40 steps."""
    out = tmp_path_factory.mktemp("dataset")
    for game in ("riverraid", "tutankham"):
        collect(game, 5, out, **TINY)
    return out


def _fake_latents(rng, offset, n_rollouts=5, length=24):
    """`n_rollouts` encoded rollouts of `length` steps whose μ cluster around `offset`."""
    lengths = np.full(n_rollouts, length)
    frames = int(lengths.sum())
    return Latents(
        mu=(rng.standard_normal((frames, 32)) * 0.3 + offset).astype(np.float16),
        logvar=np.full((frames, 32), -3.0, np.float16),
        actions=rng.integers(0, 6, frames).astype(np.int32),
        rewards=rng.choice([0.0, 1.0], frames).astype(np.float32),
        dones=np.zeros(frames, np.float32),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )


@pytest.fixture(scope="session")
def fake_latents():
    """A maker of synthetic encoded datasets: fake_latents(rng, offset, n_rollouts=5, length=24)."""
    return _fake_latents


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """One uninterrupted CLI run of the smoke preset (`root/run`, dataset in `root/data`): the
    reference of every end-to-end test."""
    root = tmp_path_factory.mktemp("smoke")
    result = run_cli(root / "run", root / "data")
    assert result.returncode == 0, result.stderr[-3000:]
    return root
