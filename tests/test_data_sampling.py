"""Sampling (wmjax.data.sampling): segment windows and the frame index."""

import numpy as np

from wmjax.data.sampling import FrameIndex, all_segment_starts, gather_windows, sample_segments
from wmjax.data.store import load_split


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
