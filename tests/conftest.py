"""Shared fixtures: a tiny dataset collected once per test session; one persistent JAX
compilation cache per session, so the CLI runs of the end-to-end tests (each a fresh process)
reuse each other's compiles instead of repeating them (the cache starts empty every session).
The tests (and their CLI subprocesses) see two XLA host devices, as the entry point gives this
2-core machine, so the groups' members train sharded (`wmjax.continual.placement`).

`make test` runs the suite in two pytest-xdist workers (`-n 2`, whole files to a worker): the
session's cache and its session fixtures (the dataset, the reference smoke run) are made once,
by whichever worker asks first, and shared with the other (`_made_once`)."""

from __future__ import annotations

import atexit
import fcntl
import os
import shutil
import tempfile
from pathlib import Path

import pytest

_CACHE_OF_SESSION = "WMJAX_TEST_JAX_CACHE"
if _CACHE_OF_SESSION in os.environ:  # an xdist worker: the controller made the session's cache
    _CACHE = os.environ[_CACHE_OF_SESSION]
else:
    _CACHE = tempfile.mkdtemp(prefix="wmjax-jax-cache-")
    os.environ[_CACHE_OF_SESSION] = _CACHE  # inherited by the xdist workers
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    atexit.register(shutil.rmtree, f"{_CACHE}-O0", ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE  # inherited by the CLI subprocesses
os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
_FLAGS = os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
# This process's own programs compile at LLVM's -O0: the in-process tests' programs are small
# and run for seconds, so compiling them is most of their time (-O0 took a sixth off five of
# these files on the AMD Zen 3). The CLI subprocesses keep the production flags, and
# with them the golden numbers, which -O0 moves in the fifth digit. The backend reads
# XLA_FLAGS once, when it starts (here); the compilation cache keys on XLA_FLAGS as it reads
# them later, so this process's executables go to a cache of their own.
os.environ["XLA_FLAGS"] = f"{_FLAGS} --xla_backend_optimization_level=0"

import jax  # noqa: E402

from wmjax.infra.runtime import share_compiles_across_host_devices  # noqa: E402

jax.devices()
os.environ["XLA_FLAGS"] = _FLAGS  # what the CLI subprocesses inherit
os.makedirs(f"{_CACHE}-O0", exist_ok=True)
jax.config.update("jax_compilation_cache_dir", f"{_CACHE}-O0")
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
share_compiles_across_host_devices()  # as the CLI runs do: one compile for both host devices

import numpy as np  # noqa: E402
from cli_helpers import run_cli  # noqa: E402

from wmjax.data import collect  # noqa: E402
from wmjax.data.latents import Latents  # noqa: E402

TINY = dict(seed=0, min_len=20, max_len=40, rollouts_per_shard=2, n_envs=2, progress=False)


def _made_once(tmp_path_factory, name: str, make) -> Path:
    """`make(path)` for a fresh folder `name` of the session, once over every xdist worker:
    the first to ask makes it under a lock, the others wait for it and get the same folder
    (marked complete only when `make` returned, so a failed make is retried)."""
    root = tmp_path_factory.getbasetemp()
    if "PYTEST_XDIST_WORKER" in os.environ:  # the workers' basetemps share one parent
        root = root.parent
    path, done = root / name, root / f"{name}.done"
    with open(root / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            shutil.rmtree(path, ignore_errors=True)
            path.mkdir()
            make(path)
            done.touch()
    return path


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Five rollouts of riverraid and tutankham (4 train, 1 test each), 20..40 steps."""

    def make(out):
        for game in ("riverraid", "tutankham"):
            collect(game, 5, out, **TINY)

    return _made_once(tmp_path_factory, "dataset", make)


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

    def make(root):
        result = run_cli(root / "run", root / "data")
        assert result.returncode == 0, result.stderr[-3000:]

    return _made_once(tmp_path_factory, "smoke", make)


LONG_FILES = (
    "test_reliability.py",  # builds the reference smoke run, then kills and resumes runs
    "test_continual_shell.py",  # needs no smoke run: the other worker's first file
    "test_methods_run.py",
    "test_supp.py",
    "test_damage.py",
    "test_grow_merge.py",  # grows the reference run, merges two slices
    "test_distributed.py",
    "test_vae.py",
    "test_run.py",
    "test_tracking.py",
    "test_methods.py",
    "test_precision.py",
    "test_controller_loop.py",
    "test_analysis.py",
    "test_rehearsal.py",
    "test_docs_examples.py",
    "test_losses_mdn.py",
    "test_api.py",
    "test_data_collection.py",
    "test_mdn_rnn.py",
    "test_controller_programs.py",
    "test_agent_data.py",
    "test_train_mdn.py",
)
"""The files of 14 s or more, longest first (each file's sum of one `make test`'s `--durations`
on the AMD CPU); the shorter ones follow in name order. With two workers and whole files to
a worker, a long file started last leaves one worker running it alone: xdist's own order
(files by their number of tests, `loadscope-reorder`) started the few-test end-to-end files
last, and with only those first, the 70 s of test_vae.py, last in name order, ended one worker
58 s after the other. So `make test` passes `--no-loadscope-reorder` and this hook puts the
long files first and the short ones last, where they even out the two workers' ends. The
first two alternate: one builds the smoke run every end-to-end file waits for, the other
starts on a long file that does not need it."""


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.path.name, len(LONG_FILES)))  # stable otherwise
