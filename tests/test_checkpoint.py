"""Checkpoint round trips, latest step, retention, corruption detection and killed saves."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from wmjax.infra.checkpoint import (
    CheckpointCorruptError,
    latest_step,
    restore_checkpoint,
    restore_latest_verified,
    save_checkpoint,
)


def _state(seed: int = 0) -> dict:
    params = {
        "dense": {
            "kernel": jax.random.normal(jax.random.key(seed), (64, 32)),
            "bias": jnp.arange(32, dtype=jnp.float32),
        },
    }
    opt_state = optax.adam(1e-3).init(params)
    _, opt_state = optax.adam(1e-3).update(params, opt_state, params)
    return {
        "params": params,
        "opt_state": opt_state,
        "step": jnp.asarray(7 + seed, jnp.int32),
        "half": jnp.ones((3,), jnp.float16) * seed,
        "key": jax.random.key(seed + 1),
        "raw_key": jax.random.PRNGKey(seed + 2),
    }


def _assert_trees_equal(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            assert jnp.issubdtype(y.dtype, jax.dtypes.prng_key)
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_round_trip(tmp_path: Path) -> None:
    state = _state()
    save_checkpoint(tmp_path / "ckpt", 3, state, {"epoch": 2, "task": "riverraid"})
    restored = restore_checkpoint(tmp_path / "ckpt", _state(seed=5))
    assert restored is not None
    step, restored_state, metadata = restored
    assert step == 3
    assert metadata == {"epoch": 2, "task": "riverraid"}
    _assert_trees_equal(state, restored_state)
    # the restored typed key still works as a key
    jax.random.normal(restored_state["key"], (2,))


def test_latest_step_and_explicit_step(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    assert latest_step(directory) is None
    for step in (1, 10, 5):
        save_checkpoint(directory, step, _state(step), {"step": step})
    assert latest_step(directory) == 10
    step, state, metadata = restore_checkpoint(directory, _state())
    assert step == 10 and metadata == {"step": 10}
    _assert_trees_equal(state, _state(10))
    step, state, _ = restore_checkpoint(directory, _state(), step=5)
    assert step == 5
    _assert_trees_equal(state, _state(5))
    with pytest.raises(FileExistsError):
        save_checkpoint(directory, 5, _state())


def test_max_to_keep(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    for step in range(4):
        save_checkpoint(directory, step, _state(), max_to_keep=2)
    assert sorted(p.name for p in directory.iterdir() if p.is_dir()) == ["2", "3"]
    assert restore_checkpoint(directory, _state(), step=1) is None
    assert latest_step(directory) == 3


def test_missing_directory_gives_none(tmp_path: Path) -> None:
    assert restore_checkpoint(tmp_path / "nothing-here", _state()) is None
    assert latest_step(tmp_path / "nothing-here") is None


def _largest_array_file(step_dir: Path) -> Path:
    files = [p for p in (step_dir / "state").rglob("*") if p.is_file() and "ocdbt" in str(p)]
    return max(files, key=lambda p: p.stat().st_size)


def _flip_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))


def test_flipped_byte_is_detected_and_file_named(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    save_checkpoint(directory, 1, _state())
    target = _largest_array_file(directory / "1")
    _flip_byte(target)
    with pytest.raises(CheckpointCorruptError, match=str(target.name)):
        restore_checkpoint(directory, _state())


def test_flipped_byte_is_detected_by_leaf_digest(tmp_path: Path) -> None:
    """Even when the per-file digests are made to agree, the leaf SHA-256 catches the change."""
    directory = tmp_path / "ckpt"
    save_checkpoint(directory, 1, _state())
    target = _largest_array_file(directory / "1")
    _flip_byte(target)
    manifest_path = directory / "1.integrity.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["files"] = {}
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(CheckpointCorruptError):
        restore_checkpoint(directory, _state())


def test_tampered_metadata_is_detected(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    save_checkpoint(directory, 1, _state(), {"epoch": 1})
    manifest_path = directory / "1.integrity.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["metadata_sha256"] = "0" * 64
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(CheckpointCorruptError, match="metadata"):
        restore_checkpoint(directory, _state())


def test_step_without_manifest_is_incomplete(tmp_path: Path) -> None:
    """A save killed after orbax finished but before the manifest landed is not a step."""
    directory = tmp_path / "ckpt"
    save_checkpoint(directory, 1, _state(1))
    save_checkpoint(directory, 2, _state(2))
    (directory / "2.integrity.json").unlink()
    assert latest_step(directory) == 1
    step, state, _ = restore_checkpoint(directory, _state())
    assert step == 1
    _assert_trees_equal(state, _state(1))
    # the leftover is replaced by the next save of that step
    save_checkpoint(directory, 2, _state(3))
    step, state, _ = restore_checkpoint(directory, _state())
    assert step == 2
    _assert_trees_equal(state, _state(3))


_SAVER = """
import sys
import numpy as np
from wmjax.infra.checkpoint import save_checkpoint
state = {"w": np.zeros((1024, 1024), np.float32)}
for step in range(1, 1000):
    state["w"][:] = step
    save_checkpoint(sys.argv[1], step, state, {"step": step}, max_to_keep=3)
    print(step, flush=True)
"""


def test_kill_during_save_leaves_only_complete_steps(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    process = subprocess.Popen(
        [sys.executable, "-c", _SAVER, str(directory)],
        stdout=subprocess.PIPE,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    try:
        for _ in range(2):
            process.stdout.readline()
        time.sleep(0.37)
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    template = {"w": np.zeros((1024, 1024), np.float32)}
    step = latest_step(directory)
    assert step is not None and step >= 2
    restored_step, state, metadata = restore_checkpoint(directory, template)
    assert restored_step == step and metadata == {"step": step}
    assert np.all(state["w"] == step)
    # a resumed run saves on top of whatever the killed save left behind
    leftovers = sorted(p.name for p in directory.iterdir())
    save_checkpoint(directory, step + 1, {"w": np.full((1024, 1024), -1.0, np.float32)})
    assert latest_step(directory) == step + 1, leftovers
    assert np.all(restore_checkpoint(directory, template)[1]["w"] == -1.0)


def test_restore_falls_back_past_a_damaged_newest_step(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    save_checkpoint(directory, 1, _state(1))
    save_checkpoint(directory, 2, _state(2))
    _flip_byte(_largest_array_file(directory / "2"))
    warnings: list[str] = []
    step, restored, _ = restore_latest_verified(directory, _state(), warn=warnings.append)
    assert step == 1
    _assert_trees_equal(restored, _state(1))
    assert len(warnings) == 1 and "moved step 2" in warnings[0] and "\n" not in warnings[0]
    assert latest_step(directory) == 1  # the damaged step is out of the way, kept beside it
    assert (tmp_path / "ckpt.damaged" / "2").is_dir()
    assert (tmp_path / "ckpt.damaged" / "2.integrity.json").is_file()
    save_checkpoint(directory, 2, _state(2))  # a resumed run can write step 2 again


def test_restore_fails_in_one_line_when_no_step_verifies(tmp_path: Path) -> None:
    directory = tmp_path / "ckpt"
    save_checkpoint(directory, 1, _state(1))
    _flip_byte(_largest_array_file(directory / "1"))
    with pytest.raises(CheckpointCorruptError, match="no checkpoint .* verifies.*delete"):
        restore_latest_verified(directory, _state(), warn=lambda _: None)
    assert restore_latest_verified(tmp_path / "missing", _state()) is None


def test_a_process_of_several_saves_its_own_steps_and_they_verify(tmp_path, monkeypatch):
    """In a run of several processes a step is `state.npz` + `metadata.json` under the same
    manifest: it restores bit-identically (typed keys included), resumes retention, and a
    flipped byte is caught like an orbax step's."""
    from wmjax.infra import distributed

    monkeypatch.setattr(distributed, "_STARTED", distributed.Processes(1, 2))
    state = dict(_state(), key=jax.random.key(3))
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, state, {"epoch": step}, max_to_keep=2)
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["2", "3"]
    assert {p.name for p in (tmp_path / "3").iterdir()} == {"state.npz", "metadata.json"}
    step, restored, metadata = restore_checkpoint(tmp_path, state)
    assert (step, metadata) == (3, {"epoch": 3})
    for a, b in zip(jax.tree.leaves(state), jax.tree.leaves(restored), strict=True):
        if jnp.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    blob = bytearray((tmp_path / "3" / "state.npz").read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    (tmp_path / "3" / "state.npz").write_bytes(bytes(blob))
    with pytest.raises(CheckpointCorruptError, match="does not match its SHA-256"):
        restore_checkpoint(tmp_path, state, 3)
    step, _, _ = restore_latest_verified(tmp_path, state, warn=lambda _: None)
    assert step == 2
