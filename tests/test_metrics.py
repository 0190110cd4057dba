import math

import numpy as np
import pytest
from scipy import stats

from wmjax.controller import EpisodeLog
from wmjax.metrics import (
    integrate,
    median_reward_windows,
    paired_difference,
    percent_reward_summary,
    percent_shares,
    percent_summary,
    reward_curve,
    window,
)
from wmjax.schedule import Exposure


def test_integral_and_shares_by_hand():
    assert integrate([1.0, 2.0, 3.0]) == 6.0
    assert integrate([1.0, 2.0, 3.0], 1) == 5.0
    share_with, share_without = percent_shares([1.0, 1.0], [2.0, 4.0])
    assert share_with == pytest.approx(2 / 8) and share_without == pytest.approx(6 / 8)
    assert share_with + share_without == pytest.approx(1.0)
    assert all(math.isnan(v) for v in percent_shares([1.0], [1.0], 0, 0))


def test_paired_ci_by_hand():
    with_values = [0.40, 0.45, 0.35, 0.42]
    without_values = [0.60, 0.55, 0.65, 0.58]
    d = np.array(with_values) - np.array(without_values)  # -0.2, -0.1, -0.3, -0.16
    mean = d.mean()
    sd = math.sqrt(sum((x - mean) ** 2 for x in d) / 3)
    half = 3.182446305284263 * sd / 2  # t(0.975, 3) = 3.1824...
    result = paired_difference(with_values, without_values)
    assert result["mean"] == pytest.approx(-0.19)
    assert result["ci95"] == pytest.approx([mean - half, mean + half])
    assert stats.t.ppf(0.975, 3) == pytest.approx(3.182446305284263)


def test_windows():
    schedule = [Exposure("a", 3), Exposure("b", 2), Exposure("a", 4), Exposure("b", 1)]
    assert window(schedule, "b", "total") == (0, None)
    assert window(schedule, "b", "transfer") == (0, 3)
    assert window(schedule, "b", "preservation") == (3, None)
    assert window(schedule, "b", "reconsolidation") == (9, None)
    assert window(schedule, "a", "transfer") == (0, 0)


def test_percent_summary_structure_and_sum_to_one():
    rng = np.random.default_rng(0)
    reps = []
    for _ in range(3):
        curves = {
            c: rng.uniform(1, 2, size=(10, 2)).tolist()
            for c in ("with_rehearsal", "without_rehearsal")
        }
        reps.append(
            {
                "schedule": [{"task": "a", "epochs": 5}, {"task": "b", "epochs": 5}],
                "test_loss": curves,
            }
        )
    summary = percent_summary(reps, ["a", "b"])
    for task in ("a", "b"):
        s = summary[task]
        assert s["with_rehearsal"]["mean"] + s["without_rehearsal"]["mean"] == pytest.approx(1.0)
        assert (
            s["paired_diff"]["ci95"][0] <= s["paired_diff"]["mean"] <= s["paired_diff"]["ci95"][1]
        )


def test_reward_curve_concatenates_a_tasks_windows_and_fills_gaps():
    nan = float("nan")
    entries = [
        {"task": "a", "median_raw_score": [nan, 4.0]},
        {"task": "b", "median_raw_score": [9.0, 9.0]},
        {"task": "a", "median_raw_score": [nan, 2.0, nan]},
    ]
    # NaN before the first ended episode is 0; later gaps carry the previous window
    np.testing.assert_array_equal(reward_curve(entries, "a"), [0.0, 4.0, 4.0, 2.0, 2.0])
    np.testing.assert_array_equal(reward_curve(entries, "b"), [9.0, 9.0])
    assert reward_curve(entries, "c").shape == (0,)


def test_percent_reward_summary_by_hand():
    def rep(with_scores, without_scores):
        return {
            "reward": {
                "with_rehearsal": [{"task": "a", "median_raw_score": with_scores}],
                "without_rehearsal": [{"task": "a", "median_raw_score": without_scores}],
            }
        }

    reps = [rep([3.0, 3.0], [1.0, 1.0]), rep([1.0, 1.0], [1.0, 1.0]), rep([0.0], [0.0])]
    summary = percent_reward_summary(reps, ["a"])["a"]
    # shares with: 6/8 and 2/4; the all-zero replication has no share (NaN) and is left out
    assert summary["with_rehearsal"]["mean"] == pytest.approx((0.75 + 0.5) / 2)
    assert summary["paired_diff"]["mean"] == pytest.approx(((0.75 - 0.25) + 0.0) / 2)


def test_median_reward_windows_on_a_hand_made_log() -> None:
    log = EpisodeLog(
        frame=np.array([10, 30, 100, 101, 150, 350]),
        raw_score=np.array([100.0, 300.0, 200.0, 50.0, 70.0, 900.0]),
        clipped_return=np.array([1.0, 3.0, 2.0, 5.0, 7.0, 9.0]),
        length=np.array([10, 20, 70, 80, 40, 200]),
    )
    windows = median_reward_windows(log, 100, total_frames=400)
    np.testing.assert_array_equal(windows.end_frame, [100, 200, 300, 400])
    np.testing.assert_array_equal(windows.n_episodes, [3, 2, 0, 1])
    np.testing.assert_allclose(windows.median_raw_score, [200.0, 60.0, np.nan, 900.0])
    np.testing.assert_allclose(windows.median_clipped_return, [2.0, 6.0, np.nan, 9.0])
    # default: windows up to the last episode; an empty log has no windows
    assert len(median_reward_windows(log, 100).end_frame) == 4
    empty = EpisodeLog(*(np.zeros(0, dtype) for dtype in (np.int64, float, float, np.int64)))
    assert median_reward_windows(empty, 100).end_frame.shape == (0,)
    with pytest.raises(ValueError):
        median_reward_windows(log, 0)
