"""C's reward metric: the median episode reward per window of frames (clipped and raw)."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np


class RewardWindows(NamedTuple):
    """`median_reward_windows`: one entry per window of frames (length K)."""

    end_frame: np.ndarray  # int64, last frame of the window
    median_raw_score: np.ndarray  # float64, NaN where no episode ended in the window
    median_clipped_return: np.ndarray  # float64, NaN where no episode ended in the window
    n_episodes: np.ndarray  # int64


def median_reward_windows(
    episodes: Any, window: int, total_frames: int | None = None
) -> RewardWindows:
    """design §4's metric: the median episode reward per window of `window` frames, from
    `episodes`, finished episodes with arrays `.frame` (end frame), `.raw_score` and
    `.clipped_return` (e.g. a `wmjax.controller.EpisodeLog`).

    Window k holds the episodes that ended at frames k·window < frame ≤ (k+1)·window (by their
    end frame; an episode belongs to exactly one window). There are ceil(total_frames / window)
    windows (default: up to the last episode's end). A window where no episode ended has NaN
    medians and n_episodes 0 (no reward is defined there; `np.nanmedian` etc. skip it)."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    frames = np.asarray(episodes.frame, np.int64)
    if total_frames is None:
        total_frames = int(frames.max()) if frames.size else 0
    n_windows = math.ceil(total_frames / window)
    index = (frames - 1) // window
    raw = np.full(n_windows, np.nan)
    clipped = np.full(n_windows, np.nan)
    counts = np.zeros(n_windows, np.int64)
    for k in range(n_windows):
        chosen = index == k
        counts[k] = int(chosen.sum())
        if counts[k]:
            raw[k] = np.median(np.asarray(episodes.raw_score)[chosen])
            clipped[k] = np.median(np.asarray(episodes.clipped_return)[chosen])
    end_frame = np.minimum((np.arange(n_windows, dtype=np.int64) + 1) * window, total_frames)
    return RewardWindows(end_frame, raw, clipped, counts)
