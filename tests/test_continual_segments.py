"""Host-side segments of the loop: real epoch batches and fixed test segments."""

import numpy as np

from wmjax.continual.schedule import Position
from wmjax.continual.segments import fixed_test_segments, real_epoch_batches


def test_real_batches_depend_only_on_indices(fake_latents):
    latents = fake_latents(np.random.default_rng(0), 0)
    pos = Position(2, 1, "riverraid")
    kwargs = dict(seed=0, position=pos, n_steps=3, batch_size=4, seq_len=8)
    a = real_epoch_batches(latents, replication=1, **kwargs)
    b = real_epoch_batches(latents, replication=1, **kwargs)
    c = real_epoch_batches(latents, replication=2, **kwargs)
    assert a.mu.shape == (3, 4, 8, 32)
    np.testing.assert_array_equal(a.mu, b.mu)
    assert not np.array_equal(a.mu, c.mu)


def test_fixed_test_segments_are_padded_and_fixed(fake_latents):
    test = fake_latents(np.random.default_rng(0), 0, 2)
    segments = fixed_test_segments(test, 64, 8, seed=3)
    assert segments.mu.shape == (64, 8, 32)
    n_windows = 2 * (24 - 8 + 1)
    assert segments.mask.sum() == n_windows * 8 and segments.mask[n_windows:].sum() == 0
    again = fixed_test_segments(test, 64, 8, seed=3)
    np.testing.assert_array_equal(segments.mu, again.mu)
