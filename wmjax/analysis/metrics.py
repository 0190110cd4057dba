"""Metrics of the continual experiment (design §7): percent integrated loss (or reward) with and
without rehearsal, mean and SEM over replications, the paired difference with a Student-t 95%
CI, and the Supplement-2 decompositions (transfer, preservation, reconsolidation).

A curve is one value per epoch (loss of one task on its test segments after each epoch); its
integral over an epoch range is the sum of its values there (unit-width epochs).

A percent share is a ratio of two areas and means "a part of the whole" only where both areas
are positive: M's loss contains a GMM negative log-likelihood of a continuous density, which
goes below zero as σ shrinks, and with a negative area a lower loss would get a higher share.
So a loss share is undefined (NaN; null in metrics.json) unless both areas are > 0, and
`integrated_summary` gives, beside it, the paired difference of the areas themselves, in the
loss's own units, defined for any sign. A reward share also admits an area of exactly 0 (a
condition that never scored has 0% of the reward), never a negative one. A reward window in
which no episode ended is missing (design §4): filled only from the window before it in the
same exposure, and otherwise left out of both conditions' areas (`paired_windows`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from wmjax.continual.schedule import CONDITIONS, Exposure, exposure_spans
from wmjax.controller.reward import RewardWindows, median_reward_windows  # noqa: F401 (re-exported)

WINDOWS = ("total", "transfer", "preservation", "reconsolidation")
WITH, WITHOUT = CONDITIONS


def integrate(curve: Sequence[float], start: int = 0, stop: int | None = None) -> float:
    """Area under `curve` over epochs [start, stop): the sum of its values there."""
    return float(np.sum(np.asarray(curve, dtype=np.float64)[start:stop]))


def share_undefined_reason(
    area_with: float, area_without: float, *, allow_zero: bool = False
) -> str | None:
    """Why (with, without) areas give no percent share, or None where they do: a share needs
    both areas finite and > 0 (with `allow_zero`, for rewards: >= 0 and not both 0; both NaN
    there means no window was paired, `reward_areas`)."""
    areas = (area_with, area_without)
    if all(math.isnan(a) for a in areas) and allow_zero:
        return "no reward window is defined in both conditions (no episode ended in them)"
    if all(math.isnan(a) for a in areas):
        return "the window is empty (the task's first exposure starts it)"
    if not all(math.isfinite(a) for a in areas):
        return "an area is undefined (a non-finite loss)"
    if allow_zero:
        if min(areas) < 0:
            return "an area is negative"
        if max(areas) == 0:
            return "both areas are 0"
        return None
    if min(areas) <= 0:
        return "an area is <= 0 (a loss below zero)"
    return None


def percent_shares(
    with_curve: Sequence[float],
    without_curve: Sequence[float],
    start: int = 0,
    stop: int | None = None,
    *,
    allow_zero: bool = False,
) -> tuple[float, float]:
    """(with, without) shares of the summed area over [start, stop); they sum to 1. Undefined
    (NaN, NaN) when the window is empty or an area is <= 0 (`share_undefined_reason`; with
    `allow_zero`, an area of 0 is allowed unless both are 0: for rewards)."""
    if stop is not None and stop <= start:
        return math.nan, math.nan
    area_with, area_without = (
        integrate(with_curve, start, stop),
        integrate(without_curve, start, stop),
    )
    if share_undefined_reason(area_with, area_without, allow_zero=allow_zero) is not None:
        return math.nan, math.nan
    total = area_with + area_without
    return area_with / total, area_without / total


def window(schedule: Sequence[Exposure], task: str, name: str) -> tuple[int, int | None]:
    """Epoch range [start, stop) of a decomposition window for `task` (design §7):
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


def t_975(df: int) -> float:
    """Student's t quantile 0.975 with `df` degrees of freedom: a two-sided 95% CI's half-width
    in standard errors (scipy is imported here, not when a run starts)."""
    from scipy import stats

    return float(stats.t.ppf(0.975, df))


def mean_ci95(values: Sequence[float]) -> dict:
    """Mean of the finite values and its two-sided 95% CI from Student's t with n - 1 degrees
    of freedom: {mean, ci95: [lo, hi], n} (NaN bounds for n < 2, NaN mean for n = 0)."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {"mean": math.nan, "ci95": [math.nan, math.nan], "n": 0}
    mean = float(np.mean(x))
    if len(x) < 2:
        return {"mean": mean, "ci95": [math.nan, math.nan], "n": 1}
    half = float(t_975(len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))
    return {"mean": mean, "ci95": [mean - half, mean + half], "n": int(len(x))}


def paired_difference(with_values: Sequence[float], without_values: Sequence[float]) -> dict:
    """Mean of (with - without) over replications and its two-sided 95% CI from Student's t
    with n - 1 degrees of freedom (NaN bounds for a single replication), and n, the pairs that
    entered it: pairs with a non-finite side are left out."""
    d = np.asarray(with_values, dtype=np.float64) - np.asarray(without_values, dtype=np.float64)
    result = mean_ci95(d)
    return {"mean": result["mean"], "ci95": result["ci95"], "n": result["n"]}


def summarize_shares(shares: Sequence[tuple[float, float]]) -> dict:
    """{with_rehearsal: {mean, sem}, without_rehearsal: {mean, sem}, paired_diff: {mean, ci95}}
    from per-replication (with, without) shares."""
    with_values = [s[0] for s in shares]
    without_values = [s[1] for s in shares]
    return {
        WITH: mean_sem(with_values),
        WITHOUT: mean_sem(without_values),
        "paired_diff": paired_difference(with_values, without_values),
    }


def _window_curves(
    rep: dict, j: int, task: str, key: str, window_name: str
) -> tuple[list[float], list[float], int, int | None]:
    schedule = [Exposure(e["task"], e["epochs"]) for e in rep["schedule"]]
    start, stop = window(schedule, task, window_name)
    curve_with = [row[j] for row in rep[key][WITH]]
    curve_without = [row[j] for row in rep[key][WITHOUT]]
    return curve_with, curve_without, start, stop


def window_areas(
    replications: Sequence[dict],
    tasks: Sequence[str],
    *,
    key: str = "test_loss",
    window_name: str = "total",
) -> dict[str, list[tuple[float, float]]]:
    """Per task, the (with, without) integrated `key` of each replication over the window;
    (NaN, NaN) for an empty window (e.g. the transfer window of the task trained first)."""
    areas: dict[str, list[tuple[float, float]]] = {}
    for j, task in enumerate(tasks):
        areas[task] = []
        for rep in replications:
            curve_with, curve_without, start, stop = _window_curves(rep, j, task, key, window_name)
            if stop is not None and stop <= start:
                areas[task].append((math.nan, math.nan))
            else:
                areas[task].append(
                    (integrate(curve_with, start, stop), integrate(curve_without, start, stop))
                )
    return areas


def percent_summary(
    replications: Sequence[dict],
    tasks: Sequence[str],
    *,
    key: str = "test_loss",
    window_name: str = "total",
) -> dict:
    """Per task, the summary of percent integrated `key` over replications. Each replication is
    {schedule: [{task, epochs}], key: {condition: [[value of task j after epoch i] ...]}}. A
    replication whose share is undefined (an area <= 0, an empty window) is left out."""
    summary = {}
    for j, task in enumerate(tasks):
        shares = []
        for rep in replications:
            curve_with, curve_without, start, stop = _window_curves(rep, j, task, key, window_name)
            shares.append(percent_shares(curve_with, curve_without, start, stop))
        summary[task] = summarize_shares(shares)
    return summary


def integrated_summary(
    replications: Sequence[dict],
    tasks: Sequence[str],
    *,
    key: str = "test_loss",
    window_name: str = "total",
) -> dict:
    """Per task, the integrated `key` over the window in its own units (defined for any sign):
    {with_rehearsal: {mean, sem}, without_rehearsal: {mean, sem}, paired_diff: {mean, ci95}
    (with - without, Student-t 95% CI), n: replications with a defined area,
    per_replication: {with_rehearsal: [area], without_rehearsal: [area]}}."""
    summary = {}
    for task, areas in window_areas(replications, tasks, key=key, window_name=window_name).items():
        with_areas = [a[0] for a in areas]
        without_areas = [a[1] for a in areas]
        summary[task] = {
            WITH: mean_sem(with_areas),
            WITHOUT: mean_sem(without_areas),
            "paired_diff": paired_difference(with_areas, without_areas),
            "n": int(sum(math.isfinite(w) and math.isfinite(o) for w, o in areas)),
            "per_replication": {WITH: with_areas, WITHOUT: without_areas},
        }
    return summary


# ---- C's reward (design §4, §7) ------------------------------------------------------------------

REWARD_FIELDS = ("median_raw_score", "median_clipped_return")


def reward_curve(entries: Sequence[dict], task: str, field: str = "median_raw_score") -> np.ndarray:
    """One task's reward curve: the median-reward windows of its exposures, in exposure order
    (C only plays a task while it trains on it). A window in which no episode ended (NaN) is
    missing: it takes the value of the previous window *of the same exposure*, and stays NaN
    where its exposure has no earlier finished window (never filled from another exposure, nor
    with 0). Integrate two conditions' curves over `paired_windows`."""
    curves = [
        _fill_within_exposure(np.asarray(e[field], dtype=np.float64))
        for e in entries
        if e["task"] == task
    ]
    return np.concatenate(curves) if curves else np.zeros(0)


def _fill_within_exposure(windows: np.ndarray) -> np.ndarray:
    """Each NaN window of one exposure takes the last finite window before it (NaN if none)."""
    filled = windows.copy()
    for i in range(1, len(filled)):
        if not np.isfinite(filled[i]):
            filled[i] = filled[i - 1]
    return filled


def paired_windows(
    curve_a: Sequence[float], curve_b: Sequence[float]
) -> tuple[np.ndarray, np.ndarray, int]:
    """The windows of two conditions' reward curves defined (finite) in both, window by
    window (a shorter curve counts as missing beyond its end), and how many windows were left
    out: (a[kept], b[kept], n_missing)."""
    a, b = (np.asarray(c, dtype=np.float64) for c in (curve_a, curve_b))
    n = max(len(a), len(b))
    a, b = (np.pad(c, (0, n - len(c)), constant_values=np.nan) for c in (a, b))
    kept = np.isfinite(a) & np.isfinite(b)
    return a[kept], b[kept], int(n - kept.sum())


def _paired_reward(
    rep: dict, task: str, method: str, field: str
) -> tuple[np.ndarray, np.ndarray, int, int]:
    """(method's windows, fine-tuning's windows, windows missing, windows in all) of `task` in
    one replication, over the windows defined in both (`paired_windows`)."""
    curve = reward_curve(rep["reward"][method], task, field)
    curve_without = reward_curve(rep["reward"][WITHOUT], task, field)
    kept, kept_without, missing = paired_windows(curve, curve_without)
    return kept, kept_without, missing, max(len(curve), len(curve_without))


def reward_areas(
    replications: Sequence[dict], tasks: Sequence[str], *, field: str = "median_raw_score"
) -> dict[str, list[tuple[float, float]]]:
    """Per task, the (with, without) integrated median reward of each replication over the
    windows defined in both conditions (`paired_windows`); (NaN, NaN) where there is none."""
    areas: dict[str, list[tuple[float, float]]] = {}
    for task in tasks:
        areas[task] = []
        for rep in replications:
            kept, kept_without, _, _ = _paired_reward(rep, task, WITH, field)
            defined = len(kept) > 0
            areas[task].append(
                (integrate(kept), integrate(kept_without)) if defined else (math.nan, math.nan)
            )
    return areas


def _reward_share_summary(replications: Sequence[dict], task: str, method: str, field: str) -> dict:
    """`summarize_shares` of the per-replication (method, fine-tuning) shares of `task`'s
    integrated reward over the paired windows, with `missing_windows` (windows left out,
    summed over replications) and `windows` (all windows, the same sum)."""
    shares, missing, windows = [], 0, 0
    for rep in replications:
        kept, kept_without, n_missing, n_windows = _paired_reward(rep, task, method, field)
        shares.append(percent_shares(kept, kept_without, allow_zero=True))
        missing, windows = missing + n_missing, windows + n_windows
    return summarize_shares(shares) | {"missing_windows": missing, "windows": windows}


def percent_reward_summary(
    replications: Sequence[dict], tasks: Sequence[str], *, field: str = "median_raw_score"
) -> dict:
    """Per task, the summary of percent integrated median reward (same shape as
    `percent_summary`, plus `missing_windows` and `windows`): each replication's areas are
    sums over the windows defined in both conditions (`paired_windows`); a share is NaN where
    both conditions' areas are 0 (no reward at all), one is negative or no window is paired."""
    return {task: _reward_share_summary(replications, task, WITH, field) for task in tasks}


def method_reward_summary(
    replications: Sequence[dict], tasks: Sequence[str], *, field: str = "median_raw_score"
) -> dict:
    """C's side of the baselines (`a2c.enabled`): per method beyond the paper's two whose
    rewards the run recorded, and per task, its percent integrated median reward against
    fine-tuning, {"share": {mean, sem}, "paired_diff": {mean, ci95}, missing_windows,
    windows} (its share minus fine-tuning's, paired over the replications; shares and window
    counts as in `percent_reward_summary`, over the windows defined in both it and
    fine-tuning)."""
    methods = [m for m in replications[0]["reward"] if m not in CONDITIONS]
    summary = {}
    for method in methods:
        summary[method] = {}
        for task in tasks:
            both = _reward_share_summary(replications, task, method, field)
            summary[method][task] = {"share": both[WITH], "paired_diff": both["paired_diff"]}
            summary[method][task] |= {k: both[k] for k in ("missing_windows", "windows")}
    return summary
