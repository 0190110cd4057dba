"""The on-disk store (wmjax.data.store): splits and their fields, the manifest, and the
streamed .npy bytes."""

import json

import numpy as np

from wmjax.data.store import _Pieces, _save_npy, load_split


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


def test_manifest_records_ids_lengths_seed_game(tiny_dataset):
    manifest = json.loads((tiny_dataset / "riverraid" / "manifest.json").read_text())
    assert manifest["settings"]["game"] == "riverraid" and manifest["settings"]["seed"] == 0
    assert [s["rollout_ids"] for s in manifest["shards"]] == [[0, 2], [2, 4], [4, 5]]
    assert all(len(s["sha256"]) == 64 and len(s["lengths"]) for s in manifest["shards"])


def test_streamed_shard_arrays_are_the_bytes_np_save_writes(tmp_path):
    """Shards are written piece by piece; the file must equal np.save of the concatenation, so
    datasets collected either way hash and load alike."""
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
