"""Metrics of the continual experiment (SPEC §7): percent integrated loss (or reward) with and
without rehearsal, mean and SEM over replications, the paired difference with a Student-t 95%
CI, and the Supplement-2 decompositions (transfer, preservation, reconsolidation).

A curve is one value per epoch (loss of one task on its test segments after each epoch); its
integral over an epoch range is the sum of its values there (unit-width epochs).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from scipy import stats

from wmjax.schedule import Exposure, exposure_spans

WINDOWS = ("total", "transfer", "preservation", "reconsolidation")


def integrate(curve: Sequence[float], start: int = 0, stop: int | None = None) -> float:
    """Area under `curve` over epochs [start, stop): the sum of its values there."""
    return float(np.sum(np.asarray(curve, dtype=np.float64)[start:stop]))


def percent_shares(
    with_curve: Sequence[float],
    without_curve: Sequence[float],
    start: int = 0,
    stop: int | None = None,
) -> tuple[float, float]:
    """(with, without) shares of the summed area over [start, stop); they sum to 1 (NaN when the
    window is empty or both areas are 0)."""
    area_with, area_without = (
        integrate(with_curve, start, stop),
        integrate(without_curve, start, stop),
    )
    total = area_with + area_without
    if total == 0 or (stop is not None and stop <= start):
        return math.nan, math.nan
    return area_with / total, area_without / total


def window(schedule: Sequence[Exposure], task: str, name: str) -> tuple[int, int | None]:
    """Epoch range [start, stop) of a decomposition window for `task` (SPEC §7):
    total = all epochs; transfer = before the task's first exposure; preservation = from its
    first exposure to the end; reconsolidation = from its last exposure to the end."""
    starts = [start for t, start, _ in exposure_spans(schedule) if t == task]
    if name == "total":
        return 0, None
    if name == "transfer":
        return 0, starts[0]
    if name == "preservation":
        return starts[0], None
    if name == "reconsolidation":
        return starts[-1], None
    raise ValueError(f"window={name!r} is invalid: allowed {' | '.join(WINDOWS)}")


def mean_sem(values: Sequence[float]) -> dict:
    """Mean and standard error of the mean (ddof 1) over the finite values."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": math.nan, "sem": math.nan}
    sem = float(np.std(x, ddof=1) / np.sqrt(len(x))) if len(x) > 1 else math.nan
    return {"mean": float(np.mean(x)), "sem": sem}


def paired_difference(with_values: Sequence[float], without_values: Sequence[float]) -> dict:
    """Mean of (with - without) over replications and its two-sided 95% CI from Student's t
    with n - 1 degrees of freedom (NaN bounds for a single replication)."""
    d = np.asarray(with_values, dtype=np.float64) - np.asarray(without_values, dtype=np.float64)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        return {"mean": math.nan, "ci95": [math.nan, math.nan]}
    mean = float(np.mean(d))
    if len(d) < 2:
        return {"mean": mean, "ci95": [math.nan, math.nan]}
    half = float(stats.t.ppf(0.975, len(d) - 1) * np.std(d, ddof=1) / np.sqrt(len(d)))
    return {"mean": mean, "ci95": [mean - half, mean + half]}


def summarize_shares(shares: Sequence[tuple[float, float]]) -> dict:
    """{with_rehearsal: {mean, sem}, without_rehearsal: {mean, sem}, paired_diff: {mean, ci95}}
    from per-replication (with, without) shares."""
    with_values = [s[0] for s in shares]
    without_values = [s[1] for s in shares]
    return {
        "with_rehearsal": mean_sem(with_values),
        "without_rehearsal": mean_sem(without_values),
        "paired_diff": paired_difference(with_values, without_values),
    }


def percent_summary(
    replications: Sequence[dict],
    tasks: Sequence[str],
    *,
    key: str = "test_loss",
    window_name: str = "total",
) -> dict:
    """Per task, the summary of percent integrated `key` over replications. Each replication is
    {schedule: [{task, epochs}], key: {condition: [[value of task j after epoch i] ...]}}."""
    summary = {}
    for j, task in enumerate(tasks):
        shares = []
        for rep in replications:
            schedule = [Exposure(e["task"], e["epochs"]) for e in rep["schedule"]]
            start, stop = window(schedule, task, window_name)
            curve_with = [row[j] for row in rep[key]["with_rehearsal"]]
            curve_without = [row[j] for row in rep[key]["without_rehearsal"]]
            shares.append(percent_shares(curve_with, curve_without, start, stop))
        summary[task] = summarize_shares(shares)
    return summary


# ---- C's reward (SPEC §4, §7) ------------------------------------------------------------------

REWARD_FIELDS = ("median_raw_score", "median_clipped_return")


class RewardWindows(NamedTuple):
    """`median_reward_windows`: one entry per window of frames (length K)."""

    end_frame: np.ndarray  # int64, last frame of the window
    median_raw_score: np.ndarray  # float64, NaN where no episode ended in the window
    median_clipped_return: np.ndarray  # float64, NaN where no episode ended in the window
    n_episodes: np.ndarray  # int64


def median_reward_windows(
    episodes: Any, window: int, total_frames: int | None = None
) -> RewardWindows:
    """SPEC §4's metric: the median episode reward per window of `window` frames, from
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


def reward_curve(entries: Sequence[dict], task: str, field: str = "median_raw_score") -> np.ndarray:
    """One task's reward curve: the median-reward windows of its exposures, in exposure order
    (C only plays a task while it trains on it). A window in which no episode ended (NaN)
    takes the value of the window before it, or 0 before the task's first ended episode, so
    the curve's integral is defined and both conditions' curves have the same length."""
    values = np.concatenate(
        [np.asarray(e[field], dtype=np.float64) for e in entries if e["task"] == task] or [[]]
    )
    last = 0.0
    for i, value in enumerate(values):
        if np.isfinite(value):
            last = value
        else:
            values[i] = last
    return values


def percent_reward_summary(
    replications: Sequence[dict], tasks: Sequence[str], *, field: str = "median_raw_score"
) -> dict:
    """Per task, the summary of percent integrated median reward (same shape as
    `percent_summary`); a share is NaN where both conditions' areas are 0 (no reward at all)."""
    summary = {}
    for task in tasks:
        shares = [
            percent_shares(
                reward_curve(rep["reward"]["with_rehearsal"], task, field),
                reward_curve(rep["reward"]["without_rehearsal"], task, field),
            )
            for rep in replications
        ]
        summary[task] = summarize_shares(shares)
    return summary
