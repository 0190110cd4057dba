"""The paper's claims (SPEC §9), each stated with a verdict rule of `wmjax.analysis.scorecard`: one
function per experiment of the paper, called by that experiment's analysis hook
(`experiments/*.py`), returning the scorecard's rows."""

from __future__ import annotations

import math

import numpy as np

from wmjax.analysis.metrics import mean_ci95, reward_curve
from wmjax.analysis.scorecard import (
    INCONCLUSIVE,
    NO_REWARD_SCORE,
    PRESENCE_SHARE,
    TRUSTED_LABELLER_ACCURACY,
    as_number,
    below_threshold,
    ci_bounds,
    directional,
    fmt_signed,
    fmt_unsigned,
    loss_difference,
    majority,
    make_row,
    matches_value,
    no_difference,
    paper_scale_shortfall,
    presence,
    wilson_ci95,
)
from wmjax.config import ExperimentConfig
from wmjax.config.presets import preset

PAPER_REPLICATIONS = {"main": 10, "supp1": 1, "supp2": 10}
"""Replications of each of the paper's experiments."""
PAPER_SPEARMAN_R = -0.58
MAIN_TASKS = ("riverraid", "tutankham", "crazy_climber")


def _paper_config() -> ExperimentConfig:
    return preset("paper")


def main_claims(metrics: dict, config: ExperimentConfig) -> list[dict]:
    """The main experiment's claims (SPEC §9): M's percent integrated loss lower with rehearsal
    for each main task; C's riverraid reward higher with rehearsal, tutankham ~no reward,
    crazy_climber no significant difference."""
    paper = _paper_config()
    replications = len(metrics["replications"])
    shortfall_m = paper_scale_shortfall(
        [
            ("replications", replications, PAPER_REPLICATIONS["main"]),
            (
                "data (rollouts per game)",
                config.data.rollouts_per_game,
                paper.data.rollouts_per_game,
            ),
        ]
    )
    rows = []
    tasks = [t for t in MAIN_TASKS if t in metrics["tasks"]]
    for task in tasks:
        d = loss_difference(metrics, task)
        rows.append(
            make_row(
                f"M: {task}'s test loss integrated over all epochs is lower with rehearsal "
                "(paired 95% CI excludes 0)",
                "lower with rehearsal for every task, CI excludes 0 (Fig. cmb_loss, 10 replications)",
                d["text"],
                directional(d["ci95"], -1, shortfall_m),
                estimate=d["mean"],
                ci95=d["ci95"],
                n=d["n"],
            )
        )
    summary = metrics["summary"]
    frames = config.a2c.frames_per_exposure if config.a2c.enabled else 0
    shortfall_c = paper_scale_shortfall(
        [
            ("replications", replications, PAPER_REPLICATIONS["main"]),
            ("frames per exposure", frames, paper.a2c.frames_per_exposure),
        ]
    )
    reward = summary.get("percent_reward")

    def share_row(task: str, claim: str, paper_text: str, rule) -> None:
        if task not in metrics["tasks"]:
            return
        if reward is None:
            rows.append(make_row(claim, paper_text, "C not trained", (INCONCLUSIVE, shortfall_c)))
            return
        d = reward[task]["paired_diff"]
        mean = 100 * as_number(d["mean"])
        lo, hi = (100 * v for v in ci_bounds(d["ci95"]))
        rows.append(
            make_row(
                claim,
                paper_text,
                f"{fmt_signed(mean)} pp [{fmt_signed(lo)}, {fmt_signed(hi)}] of percent integrated "
                f"median reward, n = {replications}",
                rule((lo, hi)),
                estimate=mean,
                ci95=[lo, hi],
                n=replications,
            )
        )

    share_row(
        "riverraid",
        "C: riverraid's percent integrated reward is higher with rehearsal",
        "higher with rehearsal (Fig. cmb_reward)",
        lambda ci: directional(ci, 1, shortfall_c),
    )
    if "tutankham" in metrics["tasks"]:
        claim = "C: tutankham yields ~no reward"
        paper_text = "~no reward in either condition (Fig. cmb_reward)"
        if reward is None:
            rows.append(make_row(claim, paper_text, "C not trained", (INCONCLUSIVE, shortfall_c)))
        else:
            per_replication = [
                max(
                    float(np.mean(curve)) if len(curve) else math.nan
                    for curve in (
                        reward_curve(rep["reward"][c], "tutankham")
                        for c in ("with_rehearsal", "without_rehearsal")
                    )
                )
                for rep in metrics["replications"]
            ]
            m = mean_ci95(per_replication)
            lo, hi = m["ci95"]
            rows.append(
                make_row(
                    claim,
                    paper_text,
                    f"{fmt_unsigned(m['mean'])} [{fmt_unsigned(lo)}, {fmt_unsigned(hi)}] points: median "
                    f"episode score per window, larger condition, n = {m['n']} "
                    f"(threshold {NO_REWARD_SCORE:g})",
                    below_threshold([lo, hi], NO_REWARD_SCORE, shortfall_c),
                    estimate=m["mean"],
                    ci95=[lo, hi],
                    n=m["n"],
                )
            )
    share_row(
        "crazy_climber",
        "C: crazy_climber's reward shows no significant difference with rehearsal",
        "no significant difference (Fig. cmb_reward)",
        lambda ci: no_difference(ci, shortfall_c),
    )
    return rows


def supp1_claims(metrics: dict, config: ExperimentConfig) -> list[dict]:
    """Supplement 1's claims: the pseudo-samples of each iteration are labelled with every game
    learned so far; the loss after each later game rises less with rehearsal; Spearman
    r = -0.58, p = 0.02 between a game's share and its (normalised) loss increase."""
    paper = _paper_config()
    entry = metrics["supp1"]
    games, iterations = entry["games"], entry["iterations"]
    data_scale = (
        "data (rollouts per game)",
        config.data.rollouts_per_game,
        paper.data.rollouts_per_game,
    )
    knn = entry.get("knn", {})
    labelled = knn.get(
        "pseudo_samples_labelled",
        [knn.get("pseudo_samples_per_iteration", config.analysis.pseudo_samples)]
        * len(entry["label_proportions"]),
    )
    labels_shortfall = paper_scale_shortfall(
        [
            data_scale,
            (
                "data (pseudo-samples per iteration)",
                min(labelled, default=0),
                paper.analysis.pseudo_samples,
            ),
        ]
    )
    accuracy = as_number(knn.get("heldout", {}).get("accuracy"))
    untrusted = (
        ""
        if accuracy >= TRUSTED_LABELLER_ACCURACY
        else f"data: the KNN labeller's held-out accuracy {accuracy:.2f} is below "
        f"{TRUSTED_LABELLER_ACCURACY:g}"
    )
    rows = []

    # presence of every learned game in every iteration's labels
    cells, cell_counts, cell_names = [], [], []
    for k, row in enumerate(entry["label_proportions"]):
        for game in dict.fromkeys(iterations[: k + 1]):
            cells.append(row[games.index(game)])
            cell_counts.append(int(labelled[k]))
            cell_names.append(f"{game} in iteration {k + 2}")
    verdict = presence(cells, cell_counts, labels_shortfall)
    worst = verdict[2]
    if cells:
        share = as_number(cells[worst])
        lo, hi = (
            wilson_ci95(round(share * cell_counts[worst]), cell_counts[worst])
            if math.isfinite(share)
            else (math.nan, math.nan)
        )
        text = (
            f"smallest share of a learned game {100 * share:.1f}% ({cell_names[worst]}; Wilson CI "
            f"[{100 * lo:.1f}, {100 * hi:.1f}]% of {cell_counts[worst]}); labeller accuracy "
            f"{accuracy:.2f}"
        )
    else:
        share, lo, hi, text = math.nan, math.nan, math.nan, "no iteration with rehearsal"
    rows.append(
        make_row(
            "supp1: each iteration's pseudo-samples are labelled with every game learned so far "
            f"(share >= {100 * PRESENCE_SHARE:g}%)",
            "every learned game present in every iteration (Supp. Fig. 1 heatmap)",
            text,
            (INCONCLUSIVE, untrusted) if untrusted else verdict[:2],
            estimate=share,
            ci95=[lo, hi],
            n=cell_counts[worst] if cells else 0,
        )
    )

    # the loss after each later game rises less with rehearsal
    rise = entry.get("rise_after_training")
    if rise is not None:
        d = np.asarray([as_number(v) for v in rise["with_rehearsal"]]) - np.asarray(
            [as_number(v) for v in rise["without_rehearsal"]]
        )
        m = mean_ci95(d)
        lo, hi = m["ci95"]
        rows.append(
            make_row(
                "supp1: the loss after each later game rises less with rehearsal",
                "lower % rise from the game's minimum with rehearsal (Supp. Fig. loss after each task)",
                f"{fmt_signed(m['mean'], 1)} pp [{fmt_signed(lo, 1)}, {fmt_signed(hi, 1)}] (with - without, "
                f"% of the game's loss after its own training), n = {m['n']} points of 1 replication",
                directional([lo, hi], -1, paper_scale_shortfall([data_scale])),
                estimate=m["mean"],
                ci95=[lo, hi],
                n=m["n"],
            )
        )

    # Spearman r between a game's share and its loss increase, normalised by its minimum
    rho = entry["spearman"]
    paper_r = as_number(entry.get("paper_spearman", {}).get("r", PAPER_SPEARMAN_R))
    r, ci = as_number(rho["r"]), rho.get("ci95", [None, None])
    lo, hi = ci_bounds(ci)
    rows.append(
        make_row(
            "supp1: Spearman r(share of pseudo-samples, loss increase normalised by the game's minimum)",
            f"r = {paper_r}, p = 0.02 (Supp. 1)",
            f"r = {fmt_signed(r)} [{fmt_signed(lo)}, {fmt_signed(hi)}], p = {as_number(rho['p']):.3g}, "
            f"n = {rho['n']}",
            (INCONCLUSIVE, untrusted)
            if untrusted
            else matches_value([lo, hi], paper_r, labels_shortfall),
            estimate=r,
            ci95=[lo, hi],
            n=rho["n"],
        )
    )
    return rows


def supp2_claims(metrics: dict, config: ExperimentConfig) -> list[dict]:
    """Supplement 2's claim: with rehearsal most of the games keep a significantly lower
    preservation and reconsolidation loss (one row per window)."""
    paper = _paper_config()
    shortfall = paper_scale_shortfall(
        [
            ("replications", len(metrics["replications"]), PAPER_REPLICATIONS["supp2"]),
            (
                "data (rollouts per game)",
                config.data.rollouts_per_game,
                paper.data.rollouts_per_game,
            ),
        ]
    )
    tasks = metrics["tasks"]
    rows = []
    for window_name in ("preservation", "reconsolidation"):
        diffs = [loss_difference(metrics, task, window_name) for task in tasks]
        verdict, scale, counts = majority([d["ci95"] for d in diffs], -1, shortfall)
        lower_mean = sum(math.isfinite(d["mean"]) and d["mean"] < 0 for d in diffs)
        rows.append(
            make_row(
                f"supp2: with rehearsal most games keep a lower {window_name} loss "
                "(paired 95% CI below 0)",
                f"lower {window_name} loss with rehearsal for most of the 13 games (Supp. Fig. 2)",
                f"significantly lower in {counts['claimed']} of {counts['total']} games, higher "
                f"in {counts['against']}, undecided {counts['undecided']} (mean lower in "
                f"{lower_mean}), n = {len(metrics['replications'])}",
                (verdict, scale),
                estimate=float(counts["claimed"]),
                n=len(metrics["replications"]),
            )
        )
    return rows
