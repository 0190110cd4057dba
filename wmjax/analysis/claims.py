"""The paper's claims (design §9), each stated with a verdict rule of `wmjax.analysis.scorecard`: one
function per experiment of the paper, called by that experiment's analysis hook
(`experiments/*.py`), returning the scorecard's rows."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from wmjax.analysis.metrics import mean_ci95, paired_windows, reward_curve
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
from wmjax.config import MAIN_GAMES, ExperimentConfig
from wmjax.config.presets import preset
from wmjax.continual.schedule import CONDITIONS

PAPER_REPLICATIONS = {"main": 10, "supp1": 1, "supp2": 10}
"""Replications of each of the paper's experiments."""
PAPER_SPEARMAN = {"r": -0.58, "p": 0.02}
"""Supplement 1's loss-increase correlation as the paper reports it."""


def _paper_config() -> ExperimentConfig:
    return preset("paper")


def _rollouts_scale(config: ExperimentConfig, paper: ExperimentConfig) -> tuple[str, int, int]:
    """The data scale every claim depends on: rollouts per game, this run's and the paper's."""
    return ("data (rollouts per game)", config.data.rollouts_per_game, paper.data.rollouts_per_game)


def main_claims(metrics: dict, config: ExperimentConfig) -> list[dict]:
    """The main experiment's claims (design §9): M's percent integrated loss lower with rehearsal
    for each main task; C's riverraid reward higher with rehearsal, tutankham ~no reward,
    crazy_climber no significant difference."""
    paper = _paper_config()
    replications = len(metrics["replications"])
    rows = _loss_rows(metrics, config, paper)
    frames = config.a2c.frames_per_exposure if config.a2c.enabled else 0
    shortfall = paper_scale_shortfall(
        [
            ("replications", replications, PAPER_REPLICATIONS["main"]),
            ("frames per exposure", frames, paper.a2c.frames_per_exposure),
        ]
    )
    reward = metrics["summary"].get("percent_reward")
    tasks = metrics["tasks"]
    if "riverraid" in tasks:
        rows.append(
            _reward_share_row(
                reward,
                "riverraid",
                "C: riverraid's percent integrated reward is higher with rehearsal",
                "higher with rehearsal (Fig. cmb_reward)",
                lambda ci: directional(ci, 1, shortfall),
                shortfall,
                replications,
            )
        )
    if "tutankham" in tasks:
        rows.append(_no_reward_row(metrics, reward is not None, "tutankham", shortfall))
    if "crazy_climber" in tasks:
        rows.append(
            _reward_share_row(
                reward,
                "crazy_climber",
                "C: crazy_climber's reward shows no significant difference with rehearsal",
                "no significant difference (Fig. cmb_reward)",
                lambda ci: no_difference(ci, shortfall),
                shortfall,
                replications,
            )
        )
    return rows


def _loss_rows(metrics: dict, config: ExperimentConfig, paper: ExperimentConfig) -> list[dict]:
    """One row per task of the run: M's integrated test loss lower with rehearsal. The paper
    claims it for its three games; a run on other games states the same claim for each of its
    own, marked as the paper's claim applied to them."""
    shortfall = paper_scale_shortfall(
        [
            ("replications", len(metrics["replications"]), PAPER_REPLICATIONS["main"]),
            _rollouts_scale(config, paper),
        ]
    )
    rows = []
    for task in metrics["tasks"]:
        d = loss_difference(metrics, task)
        paper_text = (
            "lower with rehearsal for every task, CI excludes 0 (Fig. cmb_loss, 10 replications)"
        )
        if task not in MAIN_GAMES:
            paper_text = f"the paper's M claim for its three games, applied to {task}: {paper_text}"
        rows.append(
            make_row(
                f"M: {task}'s test loss integrated over all epochs is lower with rehearsal "
                "(paired 95% CI excludes 0)",
                paper_text,
                d["text"],
                directional(d["ci95"], -1, shortfall),
                estimate=d["mean"],
                ci95=d["ci95"],
                n=d["n"],
                paired=True,
            )
        )
    return rows


def _untrained_row(claim: str, paper_text: str, shortfall: str) -> dict:
    """A claim on C's reward in a run where C did not train: inconclusive."""
    return make_row(claim, paper_text, "C not trained", (INCONCLUSIVE, shortfall))


def _reward_share_row(
    reward: dict | None,
    task: str,
    claim: str,
    paper_text: str,
    rule: Callable[[tuple[float, float]], tuple],
    shortfall: str,
    replications: int,
) -> dict:
    """A claim on the paired difference of `task`'s percent integrated median reward (in pp),
    its verdict `rule` of the difference's 95% CI."""
    if reward is None:
        return _untrained_row(claim, paper_text, shortfall)
    d = reward[task]["paired_diff"]
    mean = 100 * as_number(d["mean"])
    lo, hi = (100 * v for v in ci_bounds(d["ci95"]))
    n = int(d.get("n", replications))  # the pairs with both shares defined
    left_out = (
        f" ({replications - n} of {replications} without a defined share)"
        if n < replications
        else ""
    )
    return make_row(
        claim,
        paper_text,
        f"{fmt_signed(mean)} pp [{fmt_signed(lo)}, {fmt_signed(hi)}] of percent integrated "
        f"median reward, n = {n}{left_out}",
        rule((lo, hi)),
        estimate=mean,
        ci95=[lo, hi],
        n=n,
        paired=True,
    )


def _no_reward_row(metrics: dict, trained: bool, task: str, shortfall: str) -> dict:
    """The claim that `task` yields ~no reward: the larger condition's mean median episode
    score, per replication, below `NO_REWARD_SCORE`."""
    claim = f"C: {task} yields ~no reward"
    paper_text = "~no reward in either condition (Fig. cmb_reward)"
    if not trained:
        return _untrained_row(claim, paper_text, shortfall)
    m = mean_ci95(_larger_mean_scores(metrics, task))
    lo, hi = m["ci95"]
    return make_row(
        claim,
        paper_text,
        f"{fmt_unsigned(m['mean'])} [{fmt_unsigned(lo)}, {fmt_unsigned(hi)}] points: median "
        f"episode score per window, larger condition, n = {m['n']} "
        f"(threshold {NO_REWARD_SCORE:g})",
        below_threshold([lo, hi], NO_REWARD_SCORE, shortfall),
        estimate=m["mean"],
        ci95=[lo, hi],
        n=m["n"],
    )


def _larger_mean_scores(metrics: dict, task: str) -> list[float]:
    """Per replication, the larger of the conditions' mean median episode score of `task`, over
    the windows defined in both conditions (`paired_windows`; NaN where there is none)."""
    scores = []
    for rep in metrics["replications"]:
        kept = paired_windows(*(reward_curve(rep["reward"][c], task) for c in CONDITIONS))[:2]
        scores.append(max(float(np.mean(k)) for k in kept) if len(kept[0]) else math.nan)
    return scores


def supp1_claims(metrics: dict, config: ExperimentConfig) -> list[dict]:
    """Supplement 1's claims: the pseudo-samples of each iteration are labelled with every game
    learned so far; the loss after each later game rises less with rehearsal; Spearman
    r = -0.58, p = 0.02 between a game's share and its (normalised) loss increase."""
    paper = _paper_config()
    entry = metrics["supp1"]
    data_scale = _rollouts_scale(config, paper)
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
    rollouts = knn.get("pseudo_rollouts_labelled", labelled)  # older runs: frames
    rows = [_presence_row(entry, rollouts, accuracy, untrusted, labels_shortfall)]
    pooled = entry.get("over_replications")
    if pooled is not None:
        rows.append(_rise_row(pooled, paper_scale_shortfall([data_scale])))
    rows.append(_spearman_row(entry, pooled, untrusted, labels_shortfall))
    return rows


def _learned_game_cells(entry: dict, labelled: list) -> tuple[list, list[int], list[str]]:
    """Every (iteration, game learned so far) cell of the label proportions: its share, the
    number of independent units labelled in that iteration (`labelled`: the rehearsal rollouts
    the pseudo-samples come from), and its name."""
    games, iterations = entry["games"], entry["iterations"]
    cells, counts, names = [], [], []
    for k, row in enumerate(entry["label_proportions"]):
        for game in dict.fromkeys(iterations[: k + 1]):
            cells.append(row[games.index(game)])
            counts.append(int(labelled[k]))
            names.append(f"{game} in iteration {k + 2}")
    return cells, counts, names


def _presence_row(
    entry: dict, labelled: list, accuracy: float, untrusted: str, shortfall: str
) -> dict:
    """The claim that each iteration's pseudo-samples are labelled with every game learned so
    far, stated by its smallest share with a Wilson CI over the rollouts the pseudo-samples
    come from (`labelled`: a rollout's steps are not independent draws), inconclusive with an
    untrusted labeller."""
    cells, counts, names = _learned_game_cells(entry, labelled)
    verdict = presence(cells, counts, shortfall)
    worst = verdict[2]
    if cells:
        share = as_number(cells[worst])
        lo, hi = (
            wilson_ci95(round(share * counts[worst]), counts[worst])
            if math.isfinite(share)
            else (math.nan, math.nan)
        )
        text = (
            f"smallest share of a learned game {100 * share:.1f}% ({names[worst]}; Wilson CI "
            f"[{100 * lo:.1f}, {100 * hi:.1f}]% of {counts[worst]} rollouts); labeller accuracy "
            f"{accuracy:.2f}"
        )
    else:
        share, lo, hi, text = math.nan, math.nan, math.nan, "no iteration with rehearsal"
    return make_row(
        "supp1: each iteration's pseudo-samples are labelled with every game learned so far "
        f"(share >= {100 * PRESENCE_SHARE:g}%)",
        "every learned game present in every iteration (Supp. Fig. 1 heatmap)",
        text,
        (INCONCLUSIVE, untrusted) if untrusted else verdict[:2],
        estimate=share,
        ci95=[lo, hi],
        n=counts[worst] if cells else 0,
    )


def _one_replication(n: int) -> str:
    """Why a replication-level CI decides nothing ('' from 2 replications)."""
    return "" if n >= 2 else f"{n} replication: a CI over replications needs 2 or more"


def _rise_row(pooled: dict, shortfall: str) -> dict:
    """The claim that the loss after each later game rises less with rehearsal: each
    replication's mean paired difference of the rises above each game's loss after its own
    training, with a Student-t CI over the replications (the points of one replication are
    cumulative, not independent)."""
    m = pooled["rise_difference"]
    lo, hi = ci_bounds(m["ci95"])
    one = _one_replication(m["n"])
    return make_row(
        "supp1: the loss after each later game rises less with rehearsal",
        "lower % rise from the game's minimum with rehearsal (Supp. Fig. loss after each task)",
        f"{fmt_signed(as_number(m['mean']), 1)} pp [{fmt_signed(lo, 1)}, {fmt_signed(hi, 1)}] "
        "(with - without, % of the game's loss after its own training, mean per replication), "
        f"n = {m['n']} replications",
        (INCONCLUSIVE, one) if one else directional([lo, hi], -1, shortfall),
        estimate=as_number(m["mean"]),
        ci95=[lo, hi],
        n=m["n"],
        paired=True,
    )


def _spearman_row(entry: dict, pooled: dict | None, untrusted: str, shortfall: str) -> dict:
    """The claim that Spearman's r between a game's share and its loss increase, normalised by
    the loss after its initial training, matches the paper's: each replication's r pooled with
    Fisher's z over the replications (`supp_stats.pooled_correlation`; the 15 points of one
    replication are not independent), inconclusive with one replication or an untrusted
    labeller."""
    paper_r = as_number(entry.get("paper_spearman", {}).get("r", PAPER_SPEARMAN["r"]))
    rho = pooled["spearman"] if pooled is not None else {**entry["spearman"], "n": 1}
    r, (lo, hi) = as_number(rho["r"]), ci_bounds(rho.get("ci95", [None, None]))
    one = _one_replication(rho["n"]) if pooled is not None else "one replication's points"
    if untrusted:
        verdict = (INCONCLUSIVE, untrusted)
    elif one:
        verdict = (INCONCLUSIVE, one)
    else:
        verdict = matches_value([lo, hi], paper_r, shortfall)
    return make_row(
        "supp1: Spearman r(share of pseudo-samples, loss increase normalised by the game's loss "
        "after its own training), pooled over replications",
        f"r = {paper_r}, p = {PAPER_SPEARMAN['p']} (Supp. 1)",
        f"r = {fmt_signed(r)} [{fmt_signed(lo)}, {fmt_signed(hi)}], p = {as_number(rho['p']):.3g}, "
        f"n = {rho['n']} replications (Fisher z over replications)",
        verdict,
        estimate=r,
        ci95=[lo, hi],
        n=rho["n"],
    )


def supp2_claims(metrics: dict, config: ExperimentConfig) -> list[dict]:
    """Supplement 2's claim: with rehearsal most of the games keep a significantly lower
    preservation and reconsolidation loss (one row per window)."""
    paper = _paper_config()
    shortfall = paper_scale_shortfall(
        [
            ("replications", len(metrics["replications"]), PAPER_REPLICATIONS["supp2"]),
            _rollouts_scale(config, paper),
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
