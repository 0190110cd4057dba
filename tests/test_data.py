import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY

from wmjax.data import (
    DatasetError,
    FrameIndex,
    all_segment_starts,
    collect,
    gather_windows,
    load_split,
    sample_segments,
)
from wmjax.envs import VectorAtari


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_split_sizes_lengths_and_fields(tiny_dataset):
    train = load_split(tiny_dataset, "riverraid", "train")
    test = load_split(tiny_dataset, "riverraid", "test")
    assert (len(train), len(test)) == (4, 1)
    assert [r.id for r in train] == [0, 1, 2, 3] and test[0].id == 4
    for rollout in list(train) + list(test):
        n = len(rollout)
        assert 20 <= n <= 40
        assert rollout.frames.shape == (n, 64, 64, 3) and rollout.frames.dtype == np.uint8
        assert isinstance(rollout.frames, np.memmap) or isinstance(rollout.frames.base, np.memmap)
        assert (
            rollout.actions.shape == (n,)
            and rollout.actions.min() >= 0
            and rollout.actions.max() <= 5
        )
        assert set(np.unique(rollout.rewards)) <= {-1.0, 0.0, 1.0}
        # at most one done, and only on the last step (truncated rollouts end with done 0)
        assert rollout.dones[:-1].sum() == 0 and rollout.dones[-1] in (0.0, 1.0)
        assert (rollout.dones[-1] == 1.0) or n == 40
        assert np.isfinite(rollout.score)


def test_no_autoreset_transition_is_recorded(tiny_dataset):
    # ALE games are deterministic at reset (no noop starts, no sticky actions), so the first
    # recorded frame of every rollout must be the reset frame, never a terminal frame.
    with VectorAtari("riverraid", 1, max_steps=40) as env:
        reset_frame = env.reset(np.array([0]))[0]
    for rollout in load_split(tiny_dataset, "riverraid", "all"):
        np.testing.assert_array_equal(rollout.frames[0], reset_frame)


def test_same_seed_same_bytes_and_other_seed_differs(tiny_dataset, tmp_path):
    collect("riverraid", 5, tmp_path / "again", **TINY)
    assert tree_digest(tiny_dataset / "riverraid") == tree_digest(tmp_path / "again" / "riverraid")
    other = dict(TINY, seed=1)
    collect("riverraid", 5, tmp_path / "other", **other)
    a = load_split(tiny_dataset, "riverraid", "all")
    b = load_split(tmp_path / "other", "riverraid", "all")
    assert any(
        not np.array_equal(x.actions[:20], y.actions[:20]) for x, y in zip(a, b, strict=True)
    )


def test_refuses_a_folder_collected_with_other_settings(tiny_dataset):
    with pytest.raises(DatasetError, match="other settings"):
        collect("riverraid", 5, tiny_dataset, **dict(TINY, seed=7))


def test_resume_after_kill_is_byte_identical(tiny_dataset, tmp_path):
    out = tmp_path / "killed"
    code = (
        "from wmjax.data import collect; "
        f"collect('riverraid', 5, {str(out)!r}, seed=0, min_len=20, max_len=40, "
        "rollouts_per_shard=1, n_envs=2, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "riverraid" / "shard_00001").exists():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "riverraid" / "manifest.json").exists()
    collect("riverraid", 5, out, **dict(TINY, rollouts_per_shard=1))
    reference = tmp_path / "reference"
    collect("riverraid", 5, reference, **dict(TINY, rollouts_per_shard=1))
    assert tree_digest(out / "riverraid") == tree_digest(reference / "riverraid")


def _copy_dataset(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src / "tutankham", dst / "tutankham")
    return dst


@pytest.mark.parametrize("damage", ["bitflip", "truncate", "no_shard_meta", "no_manifest"])
def test_corruption_is_detected_and_repaired(tiny_dataset, tmp_path, damage):
    out = _copy_dataset(tiny_dataset, tmp_path)
    before = tree_digest(out / "tutankham")
    shard = out / "tutankham" / "shard_00001"
    if damage == "bitflip":
        path = shard / "frames.npy"
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
    elif damage == "truncate":
        path = shard / "actions.npy"
        path.write_bytes(path.read_bytes()[:-3])
    elif damage == "no_shard_meta":
        (shard / "shard.json").unlink()
    else:
        (out / "tutankham" / "manifest.json").unlink()
    with pytest.raises(DatasetError) as info:
        load_split(out, "tutankham", "train")
    message = str(info.value)
    assert "tutankham" in message and "re-run" in message
    if damage != "no_manifest":
        assert "shard_00001" in message
    collect("tutankham", 5, out, **TINY)  # regenerates exactly the damaged shard
    assert tree_digest(out / "tutankham") == before
    assert len(load_split(out, "tutankham", "train")) == 4


def test_segment_sampling_reads_windows(tiny_dataset):
    train = load_split(tiny_dataset, "tutankham", "train")
    rng = np.random.default_rng(0)
    rollout, start = sample_segments(rng, train.lengths, 8, 16)
    assert rollout.shape == start.shape == (8,)
    assert np.all(start + 16 <= train.lengths[rollout])
    frames = gather_windows([r.frames for r in train], rollout, start, 16)
    actions = gather_windows([r.actions for r in train], rollout, start, 16)
    assert frames.shape == (8, 16, 64, 64, 3) and actions.shape == (8, 16)
    np.testing.assert_array_equal(actions[3], train[rollout[3]].actions[start[3] : start[3] + 16])
    r_all, s_all = all_segment_starts(train.lengths, 16)
    assert len(r_all) == int(np.sum(train.lengths - 15))


def test_frame_index_interleaves_games(tiny_dataset):
    seqs = [load_split(tiny_dataset, g, "train") for g in ("riverraid", "tutankham")]
    index = FrameIndex(seqs)
    assert index.n_frames == sum(int(s.lengths.sum()) for s in seqs)
    last = index.get(np.array([index.n_frames - 1]))[0]
    np.testing.assert_array_equal(last, seqs[1][-1].frames[-1])
    batch = index.sample(np.random.default_rng(0), 32)
    assert batch.shape == (32, 64, 64, 3) and batch.dtype == np.uint8


def test_manifest_records_ids_lengths_seed_game(tiny_dataset):
    manifest = json.loads((tiny_dataset / "riverraid" / "manifest.json").read_text())
    assert manifest["settings"]["game"] == "riverraid" and manifest["settings"]["seed"] == 0
    assert [s["rollout_ids"] for s in manifest["shards"]] == [[0, 2], [2, 4], [4, 5]]
    assert all(len(s["sha256"]) == 64 and len(s["lengths"]) for s in manifest["shards"])


def test_collect_cli_errors_are_one_line():
    for argv in (
        ["--out", "/tmp/x", "--games", "riverraid,zork"],
        ["--out", "/tmp/x", "--rollouts", "-5"],
        ["--out", "/tmp/x", "--bogus", "1"],
        ["--out", "/tmp/x", "--rollouts", "abc"],
    ):
        result = subprocess.run(
            [sys.executable, "-m", "wmjax.collect", *argv],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert result.returncode == 2, (argv, result.stderr)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), (argv, result.stderr)
        assert "Traceback" not in result.stderr
    assert not Path("/tmp/x").exists()


def test_bytes_do_not_depend_on_the_number_of_envs(tiny_dataset, tmp_path):
    collect("riverraid", 5, tmp_path, **dict(TINY, n_envs=3))
    assert tree_digest(tiny_dataset / "riverraid") == tree_digest(tmp_path / "riverraid")


def test_streamed_shard_arrays_are_the_bytes_np_save_writes(tmp_path):
    """Shards are written piece by piece; the file must equal np.save of the concatenation, so
    datasets collected either way hash and load alike."""
    from wmjax.data import _Pieces, _save_npy

    rng = np.random.default_rng(0)
    cases = {
        "frames": (
            [rng.integers(0, 256, (n, 4, 4, 3), dtype=np.uint8) for n in (3, 1, 5)],
            np.uint8,
        ),
        "rewards": ([rng.normal(size=n).astype(np.float32) for n in (2, 7)], np.float32),
        "offsets": ([np.array([0, 2, 9])], np.int64),
    }
    for name, (pieces, dtype) in cases.items():
        streamed, reference = tmp_path / f"{name}.npy", tmp_path / f"{name}_ref.npy"
        with open(streamed, "wb") as handle:
            _save_npy(handle, _Pieces(pieces, dtype))
        np.save(reference, np.concatenate(pieces).astype(dtype), allow_pickle=False)
        assert streamed.read_bytes() == reference.read_bytes(), name
        np.testing.assert_array_equal(np.load(streamed, mmap_mode="r"), np.concatenate(pieces))
