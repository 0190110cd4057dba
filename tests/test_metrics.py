import json
import math

import numpy as np
import pytest
from scipy import stats

from wmjax.analysis.metrics import (
    integrate,
    integrated_summary,
    mean_ci95,
    median_reward_windows,
    method_reward_summary,
    paired_difference,
    paired_windows,
    percent_reward_summary,
    percent_shares,
    percent_summary,
    reward_areas,
    reward_curve,
    share_undefined_reason,
    window,
    window_areas,
)
from wmjax.continual.schedule import Exposure
from wmjax.controller import EpisodeLog
from wmjax.infra.io import json_text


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


def test_reward_curve_fills_a_missing_window_only_within_its_exposure():
    nan = float("nan")
    entries = [
        {"task": "a", "median_raw_score": [nan, 4.0, nan]},
        {"task": "b", "median_raw_score": [9.0, 9.0]},
        {"task": "a", "median_raw_score": [nan, 2.0, nan]},
    ]
    # a missing window takes the previous window of its own exposure (4.0 -> 4.0, 2.0 -> 2.0);
    # one with no earlier window in its exposure stays missing: not 0 before the first ended
    # episode, and the re-exposure's empty first window does not inherit 4.0 from the first
    np.testing.assert_array_equal(reward_curve(entries, "a"), [nan, 4.0, 4.0, nan, 2.0, 2.0])
    np.testing.assert_array_equal(reward_curve(entries, "b"), [9.0, 9.0])
    assert reward_curve(entries, "c").shape == (0,)
    assert math.isnan(entries[0]["median_raw_score"][2])  # the record is not filled in place


def test_paired_windows_keep_the_windows_defined_in_both_conditions():
    nan = float("nan")
    kept_a, kept_b, missing = paired_windows([nan, 4.0, 4.0, nan, 2.0], [1.0, nan, 3.0, 5.0])
    np.testing.assert_array_equal(kept_a, [4.0])  # window 4 is beyond b's end: missing too
    np.testing.assert_array_equal(kept_b, [3.0])
    assert missing == 4
    kept_a, kept_b, missing = paired_windows([1.0, 2.0], [3.0, 4.0])
    assert kept_a.tolist() == [1.0, 2.0] and kept_b.tolist() == [3.0, 4.0] and missing == 0


def test_reward_integrals_and_shares_are_over_the_paired_windows():
    """With rehearsal's re-exposure starts with an empty window, fine-tuning's first exposure
    does: those windows leave both conditions' integrals, and the summary counts them."""
    nan = float("nan")

    def rep(with_windows, without_windows):
        return {
            "reward": {
                c: [{"task": "a", "median_raw_score": w} for w in windows]
                for c, windows in (
                    ("with_rehearsal", with_windows),
                    ("without_rehearsal", without_windows),
                )
            }
        }

    reps = [
        rep([[3.0, 3.0], [nan, 1.0]], [[nan, 1.0], [2.0, 2.0]]),  # pairs: (3, 1), (1, 2)
        rep([[1.0, 1.0], [1.0, 1.0]], [[3.0, 3.0], [3.0, 3.0]]),  # nothing missing
        rep([[nan, nan]], [[nan, nan]]),  # no window paired: no share
    ]
    areas = reward_areas(reps, ["a"])["a"]
    assert areas[:2] == [(4.0, 3.0), (4.0, 12.0)]
    assert all(math.isnan(x) for x in areas[2])
    why = share_undefined_reason(*areas[2], allow_zero=True)
    assert why == "no reward window is defined in both conditions (no episode ended in them)"
    summary = percent_reward_summary(reps, ["a"])["a"]
    assert summary["with_rehearsal"]["mean"] == pytest.approx((4 / 7 + 4 / 16) / 2)
    assert summary["paired_diff"]["mean"] == pytest.approx(((4 - 3) / 7 + (4 - 12) / 16) / 2)
    assert summary["missing_windows"] == 2 + 0 + 2 and summary["windows"] == 4 + 4 + 2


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


def test_method_reward_summary_by_hand():
    """C's reward of a baseline against fine-tuning: the method's share and the paired
    difference of the shares; the paper's two conditions get no entry of their own."""

    def rep(noise_scores, without_scores):
        return {
            "reward": {
                "noise_rehearsal": [{"task": "a", "median_raw_score": noise_scores}],
                "with_rehearsal": [{"task": "a", "median_raw_score": [5.0, 5.0]}],
                "without_rehearsal": [{"task": "a", "median_raw_score": without_scores}],
            }
        }

    reps = [rep([1.0, 1.0], [3.0, 3.0]), rep([2.0, 2.0], [2.0, 2.0]), rep([0.0], [0.0])]
    summary = method_reward_summary(reps, ["a"])
    assert list(summary) == ["noise_rehearsal"]
    a = summary["noise_rehearsal"]["a"]
    # shares of the noise control: 2/8 and 4/8; the all-zero replication has none
    assert a["share"]["mean"] == pytest.approx((0.25 + 0.5) / 2)
    assert a["share"]["sem"] == pytest.approx(np.std([0.25, 0.5], ddof=1) / np.sqrt(2))
    assert a["paired_diff"]["mean"] == pytest.approx(((0.25 - 0.75) + 0.0) / 2)
    assert a["missing_windows"] == 0 and a["windows"] == 2 + 2 + 1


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


# ---- shares that refuse non-positive areas, the integrated loss, strict JSON ------------------


def _is_undefined(shares) -> bool:
    return all(math.isnan(v) for v in shares)


def test_shares_are_undefined_for_non_positive_and_mixed_sign_areas():
    assert _is_undefined(percent_shares([-1.0, -2.0], [1.0, 1.5]))  # was 6.0 / -5.0
    assert _is_undefined(percent_shares([-1.0, -2.0], [-1.0, -1.5]))  # both negative
    assert _is_undefined(percent_shares([1.0, -1.0], [2.0, 2.0]))  # an area of exactly 0
    assert _is_undefined(percent_shares([2.0, -3.0], [1.0, 1.0]))  # a negative area
    # a curve that dips below 0 but keeps a positive area still has a share
    share_with, share_without = percent_shares([3.0, -1.0], [1.0, 1.0])
    assert share_with == pytest.approx(0.5) and share_without == pytest.approx(0.5)
    # rewards: an area of 0 is a share of 0, but not both, and never a negative one
    assert percent_shares([0.0, 0.0], [1.0, 3.0], allow_zero=True) == (0.0, 1.0)
    assert _is_undefined(percent_shares([0.0], [0.0], allow_zero=True))
    assert _is_undefined(percent_shares([-1.0], [2.0], allow_zero=True))


def test_share_undefined_reason_says_why():
    assert share_undefined_reason(1.0, 2.0) is None
    assert "<= 0" in share_undefined_reason(-1.0, 2.0)
    assert "<= 0" in share_undefined_reason(0.0, 2.0)
    assert "empty" in share_undefined_reason(math.nan, math.nan)
    assert share_undefined_reason(0.0, 2.0, allow_zero=True) is None
    assert "both areas are 0" in share_undefined_reason(0.0, 0.0, allow_zero=True)
    assert "negative" in share_undefined_reason(-0.5, 2.0, allow_zero=True)


def _replications(curves_with, curves_without, schedule):
    """Replications of one task: curves (R, E) per condition."""
    return [
        {
            "schedule": [{"task": t, "epochs": e} for t, e in schedule],
            "test_loss": {
                "with_rehearsal": [[v] for v in w],
                "without_rehearsal": [[v] for v in o],
            },
        }
        for w, o in zip(curves_with, curves_without, strict=True)
    ]


def test_percent_summary_leaves_out_a_mixed_sign_replication():
    reps = _replications(
        [[1.0, 1.0], [1.0, 3.0], [-2.0, -1.0]], [[3.0, 3.0], [1.0, 3.0], [1.0, 1.0]], [("a", 2)]
    )
    summary = percent_summary(reps, ["a"])["a"]
    # shares with: 2/8 and 4/8; the third (areas -3 and 2) is undefined and left out
    assert summary["with_rehearsal"]["mean"] == pytest.approx((0.25 + 0.5) / 2)
    assert summary["paired_diff"]["mean"] == pytest.approx(((0.25 - 0.75) + 0.0) / 2)


def test_integrated_summary_matches_a_scipy_recomputation_with_negative_losses():
    rng = np.random.default_rng(7)
    curves_with = rng.normal(-2.0, 1.0, size=(5, 6))  # a GMM NLL below zero
    curves_without = rng.normal(0.5, 1.0, size=(5, 6))  # mixed sign
    reps = _replications(curves_with.tolist(), curves_without.tolist(), [("a", 6)])
    summary = integrated_summary(reps, ["a"])["a"]
    areas_with = curves_with.sum(axis=1)
    areas_without = curves_without.sum(axis=1)
    assert summary["n"] == 5
    np.testing.assert_allclose(summary["per_replication"]["with_rehearsal"], areas_with)
    assert summary["with_rehearsal"]["mean"] == pytest.approx(areas_with.mean())
    assert summary["with_rehearsal"]["sem"] == pytest.approx(stats.sem(areas_with))
    assert summary["without_rehearsal"]["sem"] == pytest.approx(stats.sem(areas_without))
    d = areas_with - areas_without
    assert summary["paired_diff"]["mean"] == pytest.approx(d.mean())
    reference = stats.ttest_rel(areas_with, areas_without).confidence_interval(0.95)
    assert summary["paired_diff"]["ci95"] == pytest.approx([reference.low, reference.high])
    assert summary["paired_diff"]["ci95"][1] < 0  # lower with, in the loss's own units


def test_integrated_summary_of_a_window_and_an_empty_one():
    reps = _replications([[1.0, -2.0, 3.0], [0.0, -1.0, 2.0]], [[1.0, 2.0, 5.0]] * 2, [("a", 3)])
    reps[0]["schedule"] = reps[1]["schedule"] = [
        {"task": "a", "epochs": 1},
        {"task": "b", "epochs": 1},
        {"task": "a", "epochs": 1},
    ]
    for rep in reps:
        for condition in ("with_rehearsal", "without_rehearsal"):
            rep["test_loss"][condition] = [row + [0.0] for row in rep["test_loss"][condition]]
    summary = integrated_summary(reps, ["a", "b"], window_name="preservation")
    # task a: first exposure at epoch 0, so preservation = all epochs
    np.testing.assert_allclose(summary["a"]["per_replication"]["with_rehearsal"], [2.0, 1.0])
    assert summary["a"]["paired_diff"]["mean"] == pytest.approx(((2.0 - 8.0) + (1.0 - 8.0)) / 2)
    transfer = integrated_summary(reps, ["a"], window_name="transfer")["a"]
    assert transfer["n"] == 0 and math.isnan(transfer["paired_diff"]["mean"])
    areas = window_areas(reps, ["a"], window_name="reconsolidation")["a"]
    assert areas == [(3.0, 5.0), (2.0, 5.0)]


def test_mean_ci95_against_scipy():
    values = [0.3, -1.2, 0.8, 2.0, np.nan]
    result = mean_ci95(values)
    finite = np.array(values[:4])
    reference = stats.ttest_1samp(finite, 0.0).confidence_interval(0.95)
    assert result["n"] == 4 and result["mean"] == pytest.approx(finite.mean())
    assert result["ci95"] == pytest.approx([reference.low, reference.high])
    assert mean_ci95([1.0])["n"] == 1 and math.isnan(mean_ci95([1.0])["ci95"][0])


def _refuse(constant: str):
    raise ValueError(f"non-strict JSON constant {constant}")


def test_json_text_is_strict_json():
    payload = {
        "nan": math.nan,
        "inf": [math.inf, -math.inf, 1.5],
        "numpy": {"f32": np.float32(np.nan), "f64": np.float64(np.inf), "i": np.int64(3)},
        "tuple": (1, 2.5, None, True),
    }
    text = json_text(payload)
    parsed = json.loads(text, parse_constant=_refuse)
    assert parsed["nan"] is None and parsed["inf"] == [None, None, 1.5]
    assert parsed["numpy"] == {"f32": None, "f64": None, "i": 3.0}
    assert parsed["tuple"] == [1, 2.5, None, True]
    assert "NaN" not in text and "Infinity" not in text


def test_json_text_of_finite_values_is_unchanged():
    payload = {
        "b": [0.1, 1e-17, 123456789.123, np.float32(0.5), np.float64(2 / 3), np.int64(4)],
        "a": {"z": 1, "y": [True, None, "text"]},
    }
    assert json_text(payload) == json.dumps(payload, indent=2, sort_keys=True, default=float)
