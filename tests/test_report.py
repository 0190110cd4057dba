"""report.md and metrics.json (wmjax.analysis.report): the scorecard first, undefined shares explained,
strict JSON whose nulls every reader (report, plots) takes as NaN."""

from __future__ import annotations

import json

import numpy as np

from wmjax.analysis import claims, plots
from wmjax.analysis.report import build_metrics, share_notes, write_report
from wmjax.config.presets import preset
from wmjax.infra.io import json_text

TASKS = ["riverraid", "tutankham"]
CONFIG = {"experiment": "main", "preset": "smoke", "seed": 0}


def _metrics(offset_tutankham: float) -> dict:
    """Two replications of two tasks; tutankham's loss is shifted by `offset_tutankham`."""
    rng = np.random.default_rng(0)
    replications = []
    for _ in range(2):
        curves = {}
        for condition in ("with_rehearsal", "without_rehearsal"):
            loss = 1.0 + rng.uniform(0, 0.2, size=(4, 2))
            loss[:, 1] += offset_tutankham
            curves[condition] = loss.tolist()
        replications.append(
            {
                "schedule": [
                    {"task": "riverraid", "epochs": 2},
                    {"task": "tutankham", "epochs": 2},
                ],
                "test_loss": curves,
            }
        )
    return build_metrics(TASKS, replications)


def _strict(metrics: dict) -> dict:
    def refuse(constant):
        raise ValueError(constant)

    return json.loads(json_text(metrics), parse_constant=refuse)


def test_report_opens_with_the_scorecard_and_explains_undefined_shares(tmp_path):
    metrics = _metrics(offset_tutankham=-5.0)  # tutankham's loss is negative: no share
    metrics["scorecard"] = claims.main_claims(metrics, preset("smoke"))
    assert [r["claim"].split("'")[0].split(" yields")[0] for r in metrics["scorecard"]] == [
        "M: riverraid",
        "M: tutankham",
        "C: riverraid",
        "C: tutankham",
    ]
    text = write_report(tmp_path, CONFIG, _strict(metrics), []).read_text()
    headings = [line for line in text.splitlines() if line.startswith("## ")]
    assert headings[0] == "## Reproduction scorecard"
    assert text.index("| claim | paper |") < text.index("| task |")
    assert "**inconclusive at this scale** (replications: 2 of the paper's 10" in text
    assert "n = 2 pairs, fewer than 3: no CI decides" in text
    assert (
        "- tutankham: share undefined in 2 of 2 replications: an area is <= 0 (a loss below "
        "zero) (replications 0, 1); no share is reported." in text
    )
    assert "## Integrated test loss of M" in text
    assert "- riverraid: share undefined in 2 of 2 replications: the window is empty" in text


def test_report_without_a_scorecard_and_with_positive_losses(tmp_path):
    metrics = _metrics(offset_tutankham=0.0)
    text = write_report(tmp_path, CONFIG, _strict(metrics), []).read_text()
    assert "Reproduction scorecard" not in text
    percent = text.split("## Percent integrated test loss")[1].split("## Integrated")[0]
    assert "share undefined" not in percent


def test_share_notes_for_part_of_the_replications():
    notes = share_notes(
        {"a": [(1.0, 2.0), (-1.0, 2.0), (None, None)], "b": [(1.0, 1.0)]}, ["a", "b"]
    )
    assert notes == [
        "- a: share undefined in 2 of 3 replications: an area is <= 0 (a loss below zero) "
        "(replication 1); the window is empty (the task's first exposure starts it) "
        "(replication 2); the share is the mean over the other 1."
    ]
    rewards = share_notes({"a": [(0.0, 0.0), (0.0, 3.0)]}, ["a"], allow_zero=True)
    assert rewards == [
        "- a: share undefined in 1 of 2 replications: both areas are 0 (replication 0); "
        "the share is the mean over the other 1."
    ]


def test_metrics_have_the_integrated_loss_per_window_and_strict_json(tmp_path):
    metrics = _metrics(offset_tutankham=-5.0)
    summary = metrics["summary"]
    assert set(summary["integrated_loss_decompositions"]) == {
        "transfer",
        "preservation",
        "reconsolidation",
    }
    tutankham = summary["integrated_loss"]["tutankham"]
    assert np.isclose(
        tutankham["paired_diff"]["mean"],
        tutankham["with_rehearsal"]["mean"] - tutankham["without_rehearsal"]["mean"],
    )
    assert tutankham["with_rehearsal"]["mean"] < 0 and tutankham["n"] == 2
    strict = _strict(metrics)
    assert strict["summary"]["percent_loss"]["tutankham"]["with_rehearsal"]["mean"] is None
    # the plots read nulls as NaN
    plots.percent_bars(strict["summary"]["percent_loss"], TASKS, tmp_path / "bars.png")
    plots.decomposition_plot(
        {"total": strict["summary"]["percent_loss"], **strict["summary"]["decompositions"]},
        TASKS,
        tmp_path / "decompositions.png",
    )
    for name in ("bars.png", "decompositions.png"):
        assert (tmp_path / name).stat().st_size > 1000
