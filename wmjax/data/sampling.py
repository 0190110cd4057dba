"""Sampling from the rollout dataset by index: random or all `seq_len` windows of rollouts,
their gathering from memory-mapped arrays, and uniform access to single frames (`FrameIndex`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from wmjax.data.store import DatasetError, Rollout, RolloutSequence


def sample_segments(
    rng: np.random.Generator, lengths: np.ndarray, batch_size: int, seq_len: int
) -> tuple[np.ndarray, np.ndarray]:
    """(rollout index, start) of `batch_size` windows of `seq_len` steps: a uniformly random
    rollout among those at least `seq_len` long, then a uniformly random start in it."""
    eligible = np.nonzero(lengths >= seq_len)[0]
    if len(eligible) == 0:
        raise DatasetError(f"no rollout has {seq_len} steps (longest: {int(lengths.max())})")
    rollout = eligible[rng.integers(0, len(eligible), size=batch_size)]
    start = rng.integers(0, lengths[rollout] - seq_len + 1)
    return rollout, start


def all_segment_starts(lengths: np.ndarray, seq_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (rollout index, start) of a `seq_len` window in rollouts of `lengths`."""
    rollouts, starts = [], []
    for r, n in enumerate(lengths):
        if n >= seq_len:
            s = np.arange(n - seq_len + 1)
            rollouts.append(np.full(len(s), r))
            starts.append(s)
    if not rollouts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rollouts), np.concatenate(starts)


def gather_windows(
    arrays: Sequence[np.ndarray], rollout: np.ndarray, start: np.ndarray, seq_len: int
) -> np.ndarray:
    """Stack arrays[r][s : s + seq_len] for each (r, s): (B, seq_len, ...). Reads only the
    windows from memory-mapped arrays."""
    return np.stack(
        [np.asarray(arrays[r][s : s + seq_len]) for r, s in zip(rollout, start, strict=True)]
    )


class FrameIndex:
    """Uniform access to every frame of several rollout sequences (e.g. all games' train
    splits, fully interleaved for V): frames are numbered 0..n_frames-1 across all rollouts."""

    def __init__(self, sequences: Sequence[RolloutSequence]) -> None:
        self._rollouts: list[Rollout] = [r for seq in sequences for r in seq]
        lengths = np.array([len(r) for r in self._rollouts], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(lengths)])
        self.n_frames = int(self._starts[-1])

    def __len__(self) -> int:
        return self.n_frames

    def get(self, indices: np.ndarray) -> np.ndarray:
        """Frames at flat `indices`: (B, 64, 64, 3) uint8."""
        indices = np.asarray(indices)
        rollout = np.searchsorted(self._starts, indices, side="right") - 1
        offset = indices - self._starts[rollout]
        out = np.empty((len(indices), 64, 64, 3), dtype=np.uint8)
        for k, (r, t) in enumerate(zip(rollout, offset, strict=True)):
            out[k] = self._rollouts[r].frames[t]
        return out

    __getitem__ = get  # the frame-source protocol of V's trainer

    def sample(self, rng: np.random.Generator, batch_size: int) -> np.ndarray:
        """A batch of uniformly drawn frames: (B, 64, 64, 3) uint8."""
        return self.get(rng.integers(0, self.n_frames, size=batch_size))
