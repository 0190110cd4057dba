"""The scorecard's verdict rules (wmjax.analysis.scorecard), each fed synthetic numbers or synthetic
metrics built by `report.build_metrics`, so every claim type meets every verdict."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy import stats

from wmjax.analysis import claims, scorecard
from wmjax.analysis.report import build_metrics
from wmjax.analysis.scorecard import INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED
from wmjax.config.presets import preset
from wmjax.infra.io import json_text

SMOKE, PAPER = preset("smoke"), preset("paper")
NAN = math.nan


# ---- the rules on numbers ------------------------------------------------------------------


def test_directional():
    assert scorecard.directional([-3.0, -1.0], -1, "replications: 2") == (REPRODUCED, "")
    assert scorecard.directional([1.0, 3.0], -1, "replications: 2") == (NOT_REPRODUCED, "")
    assert scorecard.directional([1.0, 3.0], 1, "") == (REPRODUCED, "")
    assert scorecard.directional([-1.0, 2.0], -1, "replications: 2") == (
        INCONCLUSIVE,
        "replications: 2",
    )
    assert scorecard.directional([-1.0, 2.0], -1, "") == (NOT_REPRODUCED, "")
    assert scorecard.directional([NAN, NAN], -1, "") == (INCONCLUSIVE, "the CI is undefined")
    assert scorecard.directional([None, None], 1, "x")[0] == INCONCLUSIVE  # null in JSON
    with pytest.raises(ValueError):
        scorecard.directional([0.0, 1.0], 0, "")


def test_no_difference():
    assert scorecard.no_difference([-1.0, 1.0], "") == (REPRODUCED, "")
    assert scorecard.no_difference([-1.0, 1.0], "frames") == (INCONCLUSIVE, "frames")
    assert scorecard.no_difference([0.5, 1.0], "frames") == (NOT_REPRODUCED, "")
    assert scorecard.no_difference([NAN, NAN], "")[0] == INCONCLUSIVE


def test_below_threshold():
    assert scorecard.below_threshold([0.0, 0.5], 1.0, "") == (REPRODUCED, "")
    assert scorecard.below_threshold([0.0, 0.5], 1.0, "frames") == (INCONCLUSIVE, "frames")
    assert scorecard.below_threshold([2.0, 9.0], 1.0, "frames") == (NOT_REPRODUCED, "")
    assert scorecard.below_threshold([0.5, 3.0], 1.0, "frames") == (INCONCLUSIVE, "frames")
    assert scorecard.below_threshold([0.5, 3.0], 1.0, "") == (NOT_REPRODUCED, "")


def test_matches_value():
    assert scorecard.matches_value([-0.85, -0.1], -0.58, "data") == (REPRODUCED, "")
    assert scorecard.matches_value([-0.3, 0.5], -0.58, "data") == (NOT_REPRODUCED, "")
    assert scorecard.matches_value([-0.9, 0.2], -0.58, "data") == (INCONCLUSIVE, "data")
    assert scorecard.matches_value([-0.9, 0.2], -0.58, "") == (NOT_REPRODUCED, "")
    assert scorecard.matches_value([NAN, NAN], -0.58, "")[0] == INCONCLUSIVE


def test_majority():
    lower, higher, undecided = [-2.0, -1.0], [1.0, 2.0], [-1.0, 1.0]
    verdict, scale, counts = scorecard.majority([lower] * 7 + [undecided] * 6, -1, "reps")
    assert (verdict, scale) == (REPRODUCED, "")
    assert counts == {"claimed": 7, "against": 0, "undecided": 6, "total": 13}
    # 6 lower + 7 higher: a majority is out of reach even counting every undecided one
    assert scorecard.majority([lower] * 6 + [higher] * 7, -1, "reps")[0] == NOT_REPRODUCED
    assert scorecard.majority([lower] * 3 + [undecided] * 10, -1, "reps")[:2] == (
        INCONCLUSIVE,
        "reps",
    )
    assert scorecard.majority([lower] * 3 + [undecided] * 10, -1, "")[0] == NOT_REPRODUCED
    assert scorecard.majority([[NAN, NAN]] * 13, -1, "reps")[0] == INCONCLUSIVE


def test_presence_and_wilson():
    for count, n in ((0, 100), (3, 100), (50, 10_000), (10_000, 10_000)):
        reference = stats.binomtest(count, n).proportion_ci(0.95, method="wilson")
        assert scorecard.wilson_ci95(count, n) == pytest.approx([reference.low, reference.high])
    assert scorecard.presence([0.2, 0.05, 0.3], [100] * 3, "data") == (REPRODUCED, "", 1)
    # a share of 0 of 10,000 pseudo-samples is surely below 1%; of 100 it may be chance
    assert scorecard.presence([0.2, 0.0], [100, 10_000], "data")[0] == NOT_REPRODUCED
    assert scorecard.presence([0.2, 0.0], [100, 100], "data") == (INCONCLUSIVE, "data", 1)
    assert scorecard.presence([0.2, 0.0], [100, 100], "")[0] == NOT_REPRODUCED
    assert scorecard.presence([], [], "data")[0] == INCONCLUSIVE


def test_paper_scale_shortfall():
    assert scorecard.paper_scale_shortfall([("replications", 10, 10), ("data", 2_000, 1_000)]) == ""
    assert (
        scorecard.paper_scale_shortfall([("replications", 3, 10), ("frames", 6_000, 1_000_000)])
        == "replications: 3 of the paper's 10; frames: 6,000 of the paper's 1,000,000"
    )


# ---- the main experiment's claims on synthetic metrics ---------------------------------------

MAIN = ("riverraid", "tutankham", "crazy_climber")


def _main_metrics(
    n: int,
    loss_delta: float,
    *,
    base_loss: float = 2.0,
    noise: float = 0.01,
    riverraid: tuple[float, float] = (30.0, 10.0),
    tutankham: float = 0.0,
    crazy_climber_delta: float = 0.0,
) -> dict:
    """Metrics of `n` replications of the three main tasks over 6 epochs: M's loss with
    rehearsal is without + loss_delta (+ noise); C's median scores per window."""
    rng = np.random.default_rng(0)
    replications = []
    for r in range(n):
        without = base_loss + rng.uniform(0, 0.5, size=(6, 3))
        with_ = without + loss_delta + noise * rng.normal(size=(6, 3))
        swing = 5.0 if r % 2 else -5.0  # crazy_climber: with - without alternates around delta

        def entries(riverraid_score, tutankham_score, climber_score):
            return [
                {"task": "riverraid", "median_raw_score": [riverraid_score] * 2},
                {"task": "tutankham", "median_raw_score": [tutankham_score] * 2},
                {"task": "crazy_climber", "median_raw_score": [climber_score] * 2},
            ]

        replications.append(
            {
                "schedule": [{"task": t, "epochs": 2} for t in MAIN],
                "test_loss": {
                    "with_rehearsal": with_.tolist(),
                    "without_rehearsal": without.tolist(),
                },
                "reward": {
                    "with_rehearsal": entries(
                        riverraid[0] + r,
                        tutankham + 0.01 * r,  # a spread: a zero-width CI decides nothing
                        100.0 + crazy_climber_delta + swing,
                    ),
                    "without_rehearsal": entries(riverraid[1] + r, tutankham, 100.0),
                },
            }
        )
    for rep in replications:
        for condition in ("with_rehearsal", "without_rehearsal"):
            for entry in rep["reward"][condition]:
                entry["median_clipped_return"] = entry["median_raw_score"]
    return build_metrics(list(MAIN), replications)


def _verdicts(rows: list[dict]) -> list[str]:
    return [row["verdict"] for row in rows]


def test_main_claims_reproduced_at_the_paper_scale():
    rows = claims.main_claims(_main_metrics(10, -0.2), PAPER)
    assert len(rows) == 6
    assert _verdicts(rows) == [REPRODUCED] * 6, [(r["claim"], r["this_run"]) for r in rows]
    assert all(r["scale"] == "" for r in rows)
    assert "pp" in rows[0]["this_run"] and rows[0]["ci95"][1] < 0


def test_main_claims_not_reproduced():
    metrics = _main_metrics(
        10, +0.2, riverraid=(10.0, 30.0), tutankham=50.0, crazy_climber_delta=40.0
    )
    assert _verdicts(claims.main_claims(metrics, PAPER)) == [NOT_REPRODUCED] * 6
    # a significant contradiction is not reproduced at any scale (from 3 pairs: fewer decide
    # nothing)
    smoke = claims.main_claims(_main_metrics(3, +0.2, noise=0.001), SMOKE)
    assert _verdicts(smoke)[:3] == [NOT_REPRODUCED] * 3
    two = claims.main_claims(_main_metrics(2, +0.2, noise=0.001), SMOKE)
    assert _verdicts(two)[:3] == [INCONCLUSIVE] * 3 and "n = 2 pairs" in two[0]["scale"]


def test_main_claims_inconclusive_at_the_smoke_scale_name_the_scale():
    metrics = _main_metrics(2, 0.0, noise=0.05, riverraid=(20.0, 20.0))
    rows = claims.main_claims(metrics, SMOKE)
    assert _verdicts(rows) == [INCONCLUSIVE] * 6
    assert all("replications: 2 of the paper's 10" in r["scale"] for r in rows)
    assert "data (rollouts per game): 4 of the paper's 1,000" in rows[0]["scale"]
    assert "frames per exposure: 120 of the paper's 1,000,000" in rows[3]["scale"]
    # at the paper's scale the same null result is a failure to reproduce the M claims
    paper_rows = claims.main_claims(_main_metrics(10, 0.0, noise=0.05), PAPER)
    assert [r["verdict"] for r in paper_rows[:3]] == [NOT_REPRODUCED] * 3


def test_main_claims_use_the_integrated_loss_when_a_loss_is_negative():
    metrics = _main_metrics(10, -0.2, base_loss=-3.0)
    assert math.isnan(metrics["summary"]["percent_loss"]["riverraid"]["paired_diff"]["mean"])
    rows = claims.main_claims(metrics, PAPER)
    assert _verdicts(rows[:3]) == [REPRODUCED] * 3
    assert "integrated loss" in rows[0]["this_run"]
    assert rows[0]["estimate"] == pytest.approx(-0.2 * 6, abs=0.05)


def test_main_claims_survive_strict_json_and_a_run_without_c():
    metrics = json.loads(json_text(_main_metrics(2, 0.0, riverraid=(20.0, 20.0))))
    assert _verdicts(claims.main_claims(metrics, SMOKE)) == [INCONCLUSIVE] * 6
    del metrics["summary"]["percent_reward"]
    rows = claims.main_claims(metrics, SMOKE)
    assert [r["this_run"] for r in rows[3:]] == ["C not trained"] * 3
    assert _verdicts(rows[3:]) == [INCONCLUSIVE] * 3
    json.loads(json_text(rows), parse_constant=lambda c: pytest.fail(c))


# ---- supplement 1 --------------------------------------------------------------------------

GAMES = ["g0", "g1", "g2", "g3"]


def _supp1_metrics(
    *,
    smallest_share: float,
    labelled: int,
    rise_delta: float,
    r: float,
    ci: tuple[float, float],
    accuracy: float = 0.97,
    replications: int = 3,
) -> dict:
    """Supplement 1's entry for four games in sequence: label shares of the learned games
    (one of them `smallest_share`), the rise with - without at 6 points, Spearman's r, and
    the replication-level statistics the claims decide from: each of `replications`
    replications' mean rise difference (rise_delta + a spread), and the pooled r with `ci`."""
    from wmjax.analysis.metrics import mean_ci95

    rises = [rise_delta + d for d in (0.5, -0.5, 0.2, -0.2, 0.0)[:replications]]
    proportions = [
        [1.0, 0.0, 0.0, 0.0],
        [0.5, 0.5, 0.0, 0.0],
        [0.4, 0.6 - smallest_share, smallest_share, 0.0],
    ]
    rise_without = [10.0, 20.0, 15.0, 30.0, 25.0, 12.0]
    spread = [0.5, -0.5, 0.3, -0.3, 0.1, -0.1]
    return {
        "tasks": GAMES,
        "replications": [{}],
        "supp1": {
            "games": GAMES,
            "iterations": GAMES,
            "label_proportions": proportions,
            "knn": {
                "pseudo_samples_labelled": [labelled] * 3,
                "heldout": {"accuracy": accuracy},
            },
            "rise_after_training": {
                "with_rehearsal": [
                    w + rise_delta + s for w, s in zip(rise_without, spread, strict=True)
                ],
                "without_rehearsal": rise_without,
            },
            "spearman": {"r": r, "p": 0.01, "n": 15, "ci95": list(ci)},
            "paper_spearman": {"r": -0.58, "p": 0.02},
            "over_replications": {
                "rise_difference": mean_ci95(rises),
                "spearman": {
                    "r": r,
                    "p": 0.01,
                    "n": replications,
                    "ci95": list(ci) if replications > 1 else [NAN, NAN],
                },
            },
        },
    }


def test_supp1_claims_each_verdict():
    reproduced = _supp1_metrics(
        smallest_share=0.05, labelled=10_000, rise_delta=-5.0, r=-0.6, ci=(-0.85, -0.1)
    )
    rows = claims.supp1_claims(reproduced, PAPER)
    assert _verdicts(rows) == [REPRODUCED] * 3, [r["this_run"] for r in rows]
    assert "g2 in iteration 4" in rows[0]["this_run"]
    not_reproduced = _supp1_metrics(
        smallest_share=0.0, labelled=10_000, rise_delta=+5.0, r=0.5, ci=(0.1, 0.8)
    )
    assert _verdicts(claims.supp1_claims(not_reproduced, PAPER)) == [NOT_REPRODUCED] * 3
    inconclusive = _supp1_metrics(
        smallest_share=0.0, labelled=100, rise_delta=0.0, r=-0.3, ci=(-0.7, 0.2)
    )
    rows = claims.supp1_claims(inconclusive, SMOKE)
    assert _verdicts(rows) == [INCONCLUSIVE] * 3
    assert "pseudo-samples per iteration): 100 of the paper's 10,000" in rows[0]["scale"]
    assert "rollouts per game): 4 of the paper's 1,000" in rows[1]["scale"]
    assert rows[1]["needed"] is not None  # a paired CI over replications that contains 0


def test_supp1_one_replication_decides_neither_the_rise_nor_the_correlation():
    """The points of one replication are not independent: one replication's rise and
    correlation rows are inconclusive and say so, however clear their points look."""
    one = _supp1_metrics(
        smallest_share=0.05,
        labelled=10_000,
        rise_delta=-5.0,
        r=-0.6,
        ci=(-0.85, -0.1),
        replications=1,
    )
    rows = claims.supp1_claims(one, PAPER)
    assert _verdicts(rows) == [REPRODUCED, INCONCLUSIVE, INCONCLUSIVE]
    assert "1 replication" in rows[1]["scale"] and "1 replication" in rows[2]["scale"]
    assert "of 10000 rollouts" in rows[0]["this_run"]


def test_supp1_label_claims_need_a_trusted_labeller():
    metrics = _supp1_metrics(
        smallest_share=0.05,
        labelled=10_000,
        rise_delta=-5.0,
        r=-0.6,
        ci=(-0.85, -0.1),
        accuracy=0.5,
    )
    rows = claims.supp1_claims(metrics, PAPER)
    assert _verdicts(rows) == [INCONCLUSIVE, REPRODUCED, INCONCLUSIVE]
    assert "labeller" in rows[0]["scale"] and "labeller" in rows[2]["scale"]
    metrics["supp1"]["knn"]["heldout"]["accuracy"] = None  # null in metrics.json
    assert claims.supp1_claims(metrics, PAPER)[0]["verdict"] == INCONCLUSIVE


# ---- supplement 2 --------------------------------------------------------------------------

THIRTEEN = [f"game{i}" for i in range(13)]


def _supp2_metrics(n: int, deltas: list[float], noise: float = 0.01) -> dict:
    """13 games, two one-epoch exposures each; with = without + delta of the game (+ noise)."""
    rng = np.random.default_rng(1)
    replications = []
    for _ in range(n):
        order = list(rng.permutation(THIRTEEN)) * 2
        without = 2.0 + rng.uniform(0, 0.5, size=(26, 13))
        with_ = without + np.asarray(deltas) + noise * rng.normal(size=(26, 13))
        replications.append(
            {
                "schedule": [{"task": str(t), "epochs": 1} for t in order],
                "test_loss": {
                    "with_rehearsal": with_.tolist(),
                    "without_rehearsal": without.tolist(),
                },
            }
        )
    return build_metrics(THIRTEEN, replications)


def test_supp2_claims_each_verdict():
    rows = claims.supp2_claims(_supp2_metrics(10, [-0.2] * 9 + [0.2] * 4), PAPER)
    assert "preservation" in rows[0]["claim"] and "reconsolidation" in rows[1]["claim"]
    assert _verdicts(rows) == [REPRODUCED] * 2
    assert rows[0]["this_run"].startswith("significantly lower in 9 of 13 games, higher in 4")
    rows = claims.supp2_claims(_supp2_metrics(10, [-0.2] * 4 + [0.2] * 9), PAPER)
    assert _verdicts(rows) == [NOT_REPRODUCED] * 2
    rows = claims.supp2_claims(_supp2_metrics(2, [0.0] * 13, noise=0.3), SMOKE)
    assert _verdicts(rows) == [INCONCLUSIVE] * 2
    assert rows[0]["scale"].startswith("replications: 2 of the paper's 10")


# ---- degenerate CIs and what an open verdict needs -------------------------------------------


def test_a_degenerate_ci_decides_no_verdict():
    """Zero spread, or fewer than 3 pairs, leaves the row inconclusive and says why, whatever
    the rule would decide."""
    rule = scorecard.directional([1.0, 1.0], 1, "")
    assert rule == (REPRODUCED, "")  # the rule alone: a zero-width CI above 0
    row = scorecard.make_row("c", "p", "t", rule, estimate=1.0, ci95=[1.0, 1.0], n=10)
    assert row["verdict"] == INCONCLUSIVE and "zero width" in row["scale"]
    two = scorecard.make_row("c", "p", "t", (REPRODUCED, ""), estimate=1.0, ci95=[0.5, 1.5], n=2)
    assert two["verdict"] == INCONCLUSIVE and "n = 2 pairs" in two["scale"]
    three = scorecard.make_row("c", "p", "t", (REPRODUCED, ""), estimate=1.0, ci95=[0.5, 1.5], n=3)
    assert three["verdict"] == REPRODUCED and three["scale"] == ""


def test_reward_shares_of_one_and_zero_in_every_replication_are_inconclusive():
    """The issue's case: shares (1, 0) in two replications, a zero-width CI."""
    metrics = _main_metrics(10, -0.2)
    riverraid = metrics["summary"]["percent_reward"]["riverraid"]
    riverraid["paired_diff"] = {"mean": 1.0, "ci95": [1.0, 1.0], "n": 2}
    row = claims.main_claims(metrics, PAPER)[3]
    assert row["verdict"] == INCONCLUSIVE and "n = 2 pairs" in row["scale"]
    assert row["n"] == 2 and "(8 of 10 without a defined share)" in row["this_run"]


def _nct_power(effect: float, n: int) -> float:
    """The reference: P(|T| > t_0.975) for T ~ scipy's noncentral t (df n - 1, nc sqrt(n) d)."""
    df, nc = n - 1, math.sqrt(n) * effect
    c = stats.t.ppf(0.975, df)
    return float(stats.nct.sf(c, df, nc) + stats.nct.cdf(-c, df, nc))


@pytest.mark.parametrize(
    "effect,n", [(0.3, 90), (0.5, 33), (0.5, 34), (1.0, 10), (2.0, 4), (1.2, 3)]
)
def test_power_matches_scipy_noncentral_t(effect, n):
    assert scorecard.t_power(effect, n) == pytest.approx(_nct_power(effect, n), abs=1e-4)


@pytest.mark.parametrize("effect,expected", [(0.5, 34), (0.8, 15), (1.0, 10), (1.5, 6)])
def test_replications_needed_on_known_values(effect, expected):
    """statsmodels' TTestPower().solve_power(effect, alpha=0.05, power=0.8), rounded up, gives
    34, 15, 10 and 6 (33.37, 14.30, 9.94, 5.92); scipy's noncentral t agrees on both sides."""
    assert scorecard._smallest_count(effect) == expected
    assert _nct_power(effect, expected) >= 0.8 > _nct_power(effect, expected - 1)
    # the same through a row's CI: sd recovered from the t half-width over n = 6 pairs
    n, sd = 6, 2.0
    half = stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n)
    mean = effect * sd
    needed = scorecard.replications_needed(mean, [mean - half, mean + half], n)
    if mean - half > 0:
        assert needed is None  # the CI already excludes 0
    else:
        assert needed["replications"] == expected


def test_replications_needed_says_when_more_would_not_decide():
    needed = scorecard.replications_needed(0.01, [-5.0, 5.0], 6)
    assert "replications" not in needed and "would not decide" in needed["text"]
    assert scorecard.replications_needed(-3.0, [-5.0, -1.0], 6) is None  # excludes 0
    assert scorecard.replications_needed(1.0, [NAN, NAN], 1) is None


def test_loss_rows_state_what_they_need_and_cover_any_game():
    rows = claims.main_claims(_main_metrics(4, -0.01, noise=0.05), SMOKE)
    open_rows = [r for r in rows[:3] if r["verdict"] == INCONCLUSIVE]
    assert open_rows and all(r["needed"] for r in open_rows)
    metrics = _main_metrics(4, -0.2)
    metrics["tasks"] = ["pong", "riverraid", "tutankham"]
    for key in ("percent_loss", "integrated_loss"):
        summary = metrics["summary"][key]
        summary["pong"] = summary.pop("crazy_climber")
    rows = claims.main_claims(metrics, SMOKE)
    loss_rows = [r for r in rows if r["claim"].startswith("M: ")]
    assert [r["claim"].split("'")[0] for r in loss_rows] == [
        "M: pong",
        "M: riverraid",
        "M: tutankham",
    ]
    assert "applied to pong" in loss_rows[0]["paper"] and "applied" not in loss_rows[1]["paper"]
