"""The reproduction scorecard (SPEC §9, issue 14): one row per claim of the paper, with the
paper's figure or number, this run's number with its 95% CI, and a verdict computed from the
numbers alone, never written by hand.

Each experiment's analysis hook calls its claims function (`main_claims`, `supp1_claims`,
`supp2_claims`: which claims belong to which experiment lives here, the library never branches
on an experiment's name) and stores the rows as `metrics["scorecard"]`; `wmjax.report` renders
them first. A row is {claim, paper, this_run, verdict, scale, estimate, ci95, n}.

Verdicts: `reproduced`, `not reproduced`, or `inconclusive at this scale`; an inconclusive row
names the scale that falls short of the paper's (replications, frames, data: this run's value
of the paper's, e.g. "replications: 3 of the paper's 10"). "At the paper's scale" means every
scale a claim depends on reaches the paper's (`paper_scale_shortfall` is empty). The rules:

- Directional ("lower / higher with rehearsal, the paired 95% CI excludes 0"), `directional`:
  reproduced if the CI lies wholly on the claimed side of 0 (lower: upper bound < 0);
  not reproduced if it lies wholly on the other side (significantly the other way), at any
  scale; if the CI contains 0: inconclusive below the paper's scale, not reproduced at it (the
  paper's 10 replications found the difference); an undefined CI (n < 2): inconclusive.
- No difference ("no significant difference"), `no_difference`: not reproduced if the CI
  excludes 0; if it contains 0: reproduced at the paper's scale, inconclusive below it (a smaller
  run shows no difference whatever the truth); undefined CI: inconclusive.
- Absence ("~no reward": the larger condition's mean median episode score per window, averaged
  over replications, below `NO_REWARD_SCORE` points), `below_threshold`: not reproduced if the
  CI's lower bound is above the threshold; if the upper bound is below it: reproduced at the
  paper's scale, inconclusive below it (a C trained on fewer frames scores nothing anywhere);
  a CI across the threshold: inconclusive below the paper's scale, not reproduced at it.
- A value ("Spearman r = -0.58, p = 0.02"), `matches_value`: not reproduced if the paper's r
  lies outside this run's CI; reproduced if it lies inside and the CI excludes 0 on the paper's
  side (significant, as the paper's p = 0.02); inside but the CI contains 0: inconclusive below
  the paper's scale, not reproduced at it.
- A majority ("most of the 13 games keep a lower loss"), `majority`: count the games whose
  paired CI lies below 0 (significantly lower) and above 0 (significantly higher); reproduced
  if more than half are significantly lower; not reproduced if that is impossible even counting
  every undecided game as lower, or, at the paper's scale, if it is not reached; otherwise
  inconclusive.
- Presence ("the pseudo-samples are labelled with every game learned so far"), `presence`: a
  game is present in an iteration's labels when its share is >= `PRESENCE_SHARE`; reproduced
  if every learned game is present in every iteration; not reproduced if some learned game's
  share has a 95% Wilson upper bound below `PRESENCE_SHARE` (too few pseudo-samples to be
  there by chance); otherwise inconclusive below the paper's scale (pseudo-samples per
  iteration), not reproduced at it.
- Supplement 1's claims that rest on KNN labels (presence, the correlation) are inconclusive
  (data) whenever the labeller's held-out accuracy is below `TRUSTED_LABELLER_ACCURACY` or
  undefined: its labels cannot then confirm or refute anything.

M's loss differences use the paired difference of percent integrated loss (pp, the paper's
figure) where every replication has a defined share, else the integrated loss in its own units
(defined for any sign: see `wmjax.metrics`). Supplement 1's loss-rise claim pools the
(iteration, earlier game) points of its one replication (the paper's design): a Student-t CI
over points of one run, which are not independent.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from wmjax.config import ExperimentConfig, preset
from wmjax.metrics import mean_ci95, reward_curve, share_undefined_reason

REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
INCONCLUSIVE = "inconclusive at this scale"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE)

PAPER_REPLICATIONS = {"main": 10, "supp1": 1, "supp2": 10}
"""Replications of each of the paper's experiments."""
PAPER_SPEARMAN_R = -0.58
NO_REWARD_SCORE = 1.0
"""Raw game points per episode (median per window) below which a task "yields no reward"."""
PRESENCE_SHARE = 0.01
"""Share of an iteration's pseudo-samples from which a game counts as present in its labels."""
TRUSTED_LABELLER_ACCURACY = 0.9
"""Held-out accuracy of the KNN labeller below which its labels prove nothing."""
MAIN_TASKS = ("riverraid", "tutankham", "crazy_climber")
Z95 = 1.959963984540054


# ---- numbers -------------------------------------------------------------------------------


def _num(x: float | None) -> float:
    """A number of metrics.json: null (None, an undefined value) is NaN."""
    return math.nan if x is None else float(x)


def _ci(ci: Sequence[float | None]) -> tuple[float, float]:
    lo, hi = (_num(v) for v in ci)
    return lo, hi


def _defined(ci: Sequence[float | None]) -> bool:
    return all(math.isfinite(v) for v in _ci(ci))


def wilson_ci95(count: int, n: int) -> list[float]:
    """Wilson's 95% score interval of a binomial proportion count / n ([NaN, NaN] for n = 0)."""
    if n <= 0:
        return [math.nan, math.nan]
    p = count / n
    denominator = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / denominator
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n**2)) / denominator
    return [max(0.0, centre - half), min(1.0, centre + half)]


def paper_scale_shortfall(items: Sequence[tuple[str, float, float]]) -> str:
    """The scales where this run falls short of the paper's: items are (name, this run's
    value, the paper's value); '' when every one reaches the paper's."""
    return "; ".join(
        f"{name}: {run:,.0f} of the paper's {paper:,.0f}"
        for name, run, paper in items
        if not run >= paper
    )


# ---- verdict rules (see the module docstring) ----------------------------------------------


def directional(ci: Sequence[float | None], sign: int, shortfall: str) -> tuple[str, str]:
    """Claim: the difference is below 0 (sign -1) or above 0 (sign +1), its CI excluding 0.
    Returns (verdict, scale): scale names the shortfall of an inconclusive verdict, else ''."""
    if sign not in (-1, 1):
        raise ValueError(f"sign must be -1 or 1, got {sign}")
    if not _defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = sorted(sign * v for v in _ci(ci))
    if lo > 0:
        return REPRODUCED, ""
    if hi < 0:
        return NOT_REPRODUCED, ""
    return (INCONCLUSIVE, shortfall) if shortfall else (NOT_REPRODUCED, "")


def no_difference(ci: Sequence[float | None], shortfall: str) -> tuple[str, str]:
    """Claim: no significant difference (the CI contains 0)."""
    if not _defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = _ci(ci)
    if lo > 0 or hi < 0:
        return NOT_REPRODUCED, ""
    return (INCONCLUSIVE, shortfall) if shortfall else (REPRODUCED, "")


def below_threshold(
    ci: Sequence[float | None], threshold: float, shortfall: str
) -> tuple[str, str]:
    """Claim: the quantity is ~absent, below `threshold`."""
    if not _defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = _ci(ci)
    if lo > threshold:
        return NOT_REPRODUCED, ""
    if shortfall:
        return INCONCLUSIVE, shortfall
    return (REPRODUCED, "") if hi < threshold else (NOT_REPRODUCED, "")


def matches_value(ci: Sequence[float | None], value: float, shortfall: str) -> tuple[str, str]:
    """Claim: the quantity equals the paper's `value`, significantly different from 0."""
    if not _defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = _ci(ci)
    if not lo <= value <= hi:
        return NOT_REPRODUCED, ""
    if (value < 0 and hi < 0) or (value > 0 and lo > 0):
        return REPRODUCED, ""
    return (INCONCLUSIVE, shortfall) if shortfall else (NOT_REPRODUCED, "")


def majority(
    cis: Sequence[Sequence[float | None]], sign: int, shortfall: str
) -> tuple[str, str, dict]:
    """Claim: more than half of the items differ in the `sign` direction, each significantly.
    Returns (verdict, scale, counts {claimed, against, undecided, total})."""
    claimed = against = 0
    for ci in cis:
        if _defined(ci):
            lo, hi = sorted(sign * v for v in _ci(ci))
            claimed += lo > 0
            against += hi < 0
    total = len(cis)
    counts = {
        "claimed": claimed,
        "against": against,
        "undecided": total - claimed - against,
        "total": total,
    }
    need = total // 2 + 1
    if claimed >= need:
        return REPRODUCED, "", counts
    if total - against < need or not shortfall:
        return NOT_REPRODUCED, "", counts
    return INCONCLUSIVE, shortfall, counts


def presence(
    shares: Sequence[float], counts: Sequence[int], shortfall: str
) -> tuple[str, str, int]:
    """Claim: every share is >= PRESENCE_SHARE. shares: the share of each (iteration, learned
    game) cell; counts: the pseudo-samples labelled in that cell's iteration. Returns (verdict,
    scale, index of the smallest share)."""
    values = np.asarray([_num(s) for s in shares], float)
    if values.size == 0 or not np.isfinite(values).all():
        return INCONCLUSIVE, shortfall or "no labelled pseudo-samples", 0
    worst = int(np.argmin(values))
    if values.min() >= PRESENCE_SHARE:
        return REPRODUCED, "", worst
    for share, n in zip(values, counts, strict=True):
        if wilson_ci95(round(share * n), n)[1] < PRESENCE_SHARE:
            return NOT_REPRODUCED, "", worst
    if not shortfall:
        return NOT_REPRODUCED, "", worst
    return INCONCLUSIVE, shortfall, worst


# ---- rows -------------------------------------------------------------------------------------


def _row(
    claim: str,
    paper: str,
    this_run: str,
    verdict: tuple[str, str],
    *,
    estimate: float | None = None,
    ci95: Sequence[float | None] = (None, None),
    n: int | None = None,
) -> dict:
    assert verdict[0] in VERDICTS
    return {
        "claim": claim,
        "paper": paper,
        "this_run": this_run,
        "verdict": verdict[0],
        "scale": verdict[1],
        "estimate": estimate,
        "ci95": list(ci95),
        "n": n,
    }


def _signed(x: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:+.{digits}f}"


def _general(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:+.4g}"


def _unsigned(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:.3g}"


def loss_difference(metrics: dict, task: str, window_name: str = "total") -> dict:
    """M's paired difference (with - without) of one task's loss over a window: the percent
    share's (in pp) where every replication has a defined share, else the integrated loss's
    (own units). Returns {mean, ci95, n, text}."""
    summary = metrics["summary"]
    if window_name == "total":
        share = summary["percent_loss"][task]
        integrated = summary.get("integrated_loss", {}).get(task)
    else:
        share = summary["decompositions"][window_name][task]
        integrated = summary.get("integrated_loss_decompositions", {}).get(window_name, {})
        integrated = integrated.get(task)
    n = len(metrics["replications"])
    shares_defined = integrated is None or all(
        share_undefined_reason(_num(w), _num(o)) is None
        for w, o in zip(
            integrated["per_replication"]["with_rehearsal"],
            integrated["per_replication"]["without_rehearsal"],
            strict=True,
        )
    )
    if shares_defined:
        mean = 100 * _num(share["paired_diff"]["mean"])
        lo, hi = (100 * v for v in _ci(share["paired_diff"]["ci95"]))
        text = f"{_signed(mean)} pp [{_signed(lo)}, {_signed(hi)}] of percent integrated loss"
    else:
        mean = _num(integrated["paired_diff"]["mean"])
        lo, hi = _ci(integrated["paired_diff"]["ci95"])
        n = integrated["n"]
        text = (
            f"{_general(mean)} [{_general(lo)}, {_general(hi)}] integrated loss (a share is "
            "undefined: an area <= 0)"
        )
    return {"mean": mean, "ci95": [lo, hi], "n": n, "text": f"{text}, n = {n}"}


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
            _row(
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
            rows.append(_row(claim, paper_text, "C not trained", (INCONCLUSIVE, shortfall_c)))
            return
        d = reward[task]["paired_diff"]
        mean = 100 * _num(d["mean"])
        lo, hi = (100 * v for v in _ci(d["ci95"]))
        rows.append(
            _row(
                claim,
                paper_text,
                f"{_signed(mean)} pp [{_signed(lo)}, {_signed(hi)}] of percent integrated "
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
            rows.append(_row(claim, paper_text, "C not trained", (INCONCLUSIVE, shortfall_c)))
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
                _row(
                    claim,
                    paper_text,
                    f"{_unsigned(m['mean'])} [{_unsigned(lo)}, {_unsigned(hi)}] points: median "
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
    accuracy = _num(knn.get("heldout", {}).get("accuracy"))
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
        share = _num(cells[worst])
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
        _row(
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
        d = np.asarray([_num(v) for v in rise["with_rehearsal"]]) - np.asarray(
            [_num(v) for v in rise["without_rehearsal"]]
        )
        m = mean_ci95(d)
        lo, hi = m["ci95"]
        rows.append(
            _row(
                "supp1: the loss after each later game rises less with rehearsal",
                "lower % rise from the game's minimum with rehearsal (Supp. Fig. loss after each task)",
                f"{_signed(m['mean'], 1)} pp [{_signed(lo, 1)}, {_signed(hi, 1)}] (with - without, "
                f"% of the game's loss after its own training), n = {m['n']} points of 1 replication",
                directional([lo, hi], -1, paper_scale_shortfall([data_scale])),
                estimate=m["mean"],
                ci95=[lo, hi],
                n=m["n"],
            )
        )

    # Spearman r between a game's share and its loss increase, normalised by its minimum
    rho = entry["spearman"]
    paper_r = _num(entry.get("paper_spearman", {}).get("r", PAPER_SPEARMAN_R))
    r, ci = _num(rho["r"]), rho.get("ci95", [None, None])
    lo, hi = _ci(ci)
    rows.append(
        _row(
            "supp1: Spearman r(share of pseudo-samples, loss increase normalised by the game's minimum)",
            f"r = {paper_r}, p = 0.02 (Supp. 1)",
            f"r = {_signed(r)} [{_signed(lo)}, {_signed(hi)}], p = {_num(rho['p']):.3g}, "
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
            _row(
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
