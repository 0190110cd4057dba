"""The reproduction scorecard (design §9): one row per claim of the paper, with the
paper's figure or number, this run's number with its 95% CI, and a verdict computed from the
numbers alone, never written by hand.

This module holds the verdict rules and the rows; `wmjax.analysis.claims` states the paper's claims
with them. Each experiment's analysis hook calls its claims function (`claims.main_claims`,
`supp1_claims`, `supp2_claims`: the library never branches on an experiment's name) and stores
the rows as `metrics["scorecard"]`; `wmjax.analysis.report` renders them first. A row is {claim, paper, this_run, verdict, scale, estimate, ci95, n}.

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
  share has a 95% Wilson upper bound below `PRESENCE_SHARE`, the interval counting the
  rehearsal rollouts the pseudo-samples come from (a rollout's steps are one draw of M*, not
  independent samples); otherwise inconclusive below the paper's scale (pseudo-samples per
  iteration), not reproduced at it.
- Supplement 1's claims that rest on KNN labels (presence, the correlation) are inconclusive
  (data) whenever the labeller's held-out accuracy is below `TRUSTED_LABELLER_ACCURACY` or
  undefined: its labels cannot then confirm or refute anything.

No verdict rests on a degenerate CI: a row whose CI has zero width (no spread over its pairs)
or rests on fewer than `MIN_PAIRS` pairs is inconclusive, and says why (`degenerate`); a row's
n is the number of pairs (or points) that entered its CI.

What an open verdict needs (`replications_needed`): a row whose paired 95% CI contains 0 states
the replications n' that would make that CI exclude 0 with probability `TARGET_POWER`, if the
observed mean difference d and standard deviation s of the n pairs were the truth. The CI
excludes 0 exactly when the paired t statistic T = d' sqrt(n') / s' passes the two-sided 95%
critical value c = t_{0.975, n'-1}; under that truth T follows the noncentral t with n' - 1
degrees of freedom and noncentrality delta = sqrt(n') d / s, so

    power(n') = P(|T| > c) = E_S[ Phi(delta - c S) + Phi(-delta - c S) ],
    S = sqrt(V / (n' - 1)), V ~ chi-square with n' - 1 degrees of freedom,

(T = (Z + delta) / S with Z standard normal), computed by averaging over `_CHI2_NODES` equal-
probability quantiles of V; n' is the smallest count from `MIN_PAIRS` with power(n') >=
`TARGET_POWER`. s comes from the row's CI: s = (hi - lo) sqrt(n) / (2 t_{0.975, n-1}). Where no
n' up to `MAX_REPLICATIONS` reaches it (|d| / s below 0.28: the observed effect is about zero
against its spread), more replications would not decide the question, and the row says so.

M's loss differences use the paired difference of percent integrated loss (pp, the paper's
figure) where every replication has a defined share, else the integrated loss in its own units
(defined for any sign: see `wmjax.analysis.metrics`). Supplement 1's loss-rise and correlation
claims decide from replication-level statistics (each replication's mean rise difference and
Spearman r, pooled over the replications): the (iteration, game) points of one replication are
cumulative and not independent, so with one replication (the paper's design) both rows are
inconclusive and say so.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from wmjax.analysis.metrics import share_undefined_reason, t_975

REPRODUCED = "reproduced"
NOT_REPRODUCED = "not reproduced"
INCONCLUSIVE = "inconclusive at this scale"
VERDICTS = (REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE)

NO_REWARD_SCORE = 1.0
"""Raw game points per episode (median per window) below which a task "yields no reward"."""
PRESENCE_SHARE = 0.01
"""Share of an iteration's pseudo-samples from which a game counts as present in its labels."""
TRUSTED_LABELLER_ACCURACY = 0.9
"""Held-out accuracy of the KNN labeller below which its labels prove nothing."""
Z95 = 1.959963984540054
MIN_PAIRS = 3
"""Fewest pairs a CI may decide a verdict from (fewer: inconclusive, `degenerate`)."""
TARGET_POWER = 0.8
"""Probability with which the replications a row needs make its CI exclude 0."""
MAX_REPLICATIONS = 100
"""Ten times the paper's replications: where even this many would not make a CI exclude 0, the
observed effect is about zero and more replications would not decide (`replications_needed`)."""
_CHI2_NODES = 4096


# ---- numbers -------------------------------------------------------------------------------


def as_number(x: float | None) -> float:
    """A number of metrics.json: null (None, an undefined value) is NaN."""
    return math.nan if x is None else float(x)


def ci_bounds(ci: Sequence[float | None]) -> tuple[float, float]:
    lo, hi = (as_number(v) for v in ci)
    return lo, hi


def ci_defined(ci: Sequence[float | None]) -> bool:
    return all(math.isfinite(v) for v in ci_bounds(ci))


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


def degenerate(ci: Sequence[float | None], n: int | None) -> str:
    """Why a defined CI over `n` pairs cannot decide a verdict ('' where it can): fewer than
    `MIN_PAIRS` pairs, or zero width (no spread)."""
    if n is None or not ci_defined(ci):
        return ""
    if n < MIN_PAIRS:
        return f"n = {n} pairs, fewer than {MIN_PAIRS}: no CI decides"
    lo, hi = ci_bounds(ci)
    if hi - lo <= 0:
        return f"the CI has zero width (no spread over the {n} pairs)"
    return ""


def t_power(effect: float, n: int) -> float:
    """The probability that a two-sided 95% paired t CI over `n` pairs excludes 0 when the
    pairs' differences have mean/sd `effect` (the module docstring's power(n))."""
    from scipy import stats

    df = n - 1
    c = float(stats.t.ppf(0.975, df))
    delta = math.sqrt(n) * effect
    v = stats.chi2.ppf((np.arange(_CHI2_NODES) + 0.5) / _CHI2_NODES, df)
    s = np.sqrt(v / df)
    return float(np.mean(stats.norm.cdf(delta - c * s) + stats.norm.cdf(-delta - c * s)))


def replications_needed(mean: float, ci: Sequence[float | None], n: int | None) -> dict | None:
    """For a paired CI over `n` pairs that contains 0: {replications: n', text}, without
    `replications` where no n' up to `MAX_REPLICATIONS` does (the text says why); None where
    the CI excludes 0 or is undefined. See the module docstring for the formula."""
    if n is None or n < 2 or not ci_defined(ci) or not math.isfinite(mean):
        return None
    lo, hi = ci_bounds(ci)
    if lo > 0 or hi < 0:
        return None
    sd = (hi - lo) * math.sqrt(n) / (2 * t_975(n - 1))
    if sd <= 0:
        return {"text": "no spread: the replications needed are undefined"}
    effect = abs(mean) / sd
    count = _smallest_count(effect)
    if count is None:
        return {
            "text": f"the observed effect is about zero ({effect:.2g} sd of its spread): even "
            f"{MAX_REPLICATIONS} replications would not exclude 0 with {TARGET_POWER:.0%} "
            "probability, so more would not decide it",
        }
    return {
        "replications": count,
        "text": f"{count} replications would exclude 0 with {TARGET_POWER:.0%} probability "
        f"if the observed mean and spread ({effect:.2g} sd) are the truth",
    }


def needed_text(needed: dict | None) -> str:
    """What an open verdict needs (`replications_needed`), as the report shows it beside the
    verdict, with the command that grows the run there where the run added it
    (`wmjax.pipeline.stages.annotate_needs`); '' where the CI excludes 0."""
    if not needed:
        return ""
    text = f"; {needed['text']}"
    if needed.get("command"):
        text += f": `{needed['command']}`"
    return text


def _smallest_count(effect: float) -> int | None:
    """The smallest n >= MIN_PAIRS with t_power(effect, n) >= TARGET_POWER (power grows with n:
    doubling, then bisection), None beyond MAX_REPLICATIONS."""
    low, high = MIN_PAIRS - 1, MIN_PAIRS
    while t_power(effect, high) < TARGET_POWER:
        if high >= MAX_REPLICATIONS:
            return None
        low, high = high, min(2 * high, MAX_REPLICATIONS)
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (low, middle) if t_power(effect, middle) >= TARGET_POWER else (middle, high)
    return high


# ---- verdict rules (see the module docstring) ----------------------------------------------


def directional(ci: Sequence[float | None], sign: int, shortfall: str) -> tuple[str, str]:
    """Claim: the difference is below 0 (sign -1) or above 0 (sign +1), its CI excluding 0.
    Returns (verdict, scale): scale names the shortfall of an inconclusive verdict, else ''."""
    if sign not in (-1, 1):
        raise ValueError(f"sign must be -1 or 1, got {sign}")
    if not ci_defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = sorted(sign * v for v in ci_bounds(ci))
    if lo > 0:
        return REPRODUCED, ""
    if hi < 0:
        return NOT_REPRODUCED, ""
    return (INCONCLUSIVE, shortfall) if shortfall else (NOT_REPRODUCED, "")


def no_difference(ci: Sequence[float | None], shortfall: str) -> tuple[str, str]:
    """Claim: no significant difference (the CI contains 0)."""
    if not ci_defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = ci_bounds(ci)
    if lo > 0 or hi < 0:
        return NOT_REPRODUCED, ""
    return (INCONCLUSIVE, shortfall) if shortfall else (REPRODUCED, "")


def below_threshold(
    ci: Sequence[float | None], threshold: float, shortfall: str
) -> tuple[str, str]:
    """Claim: the quantity is ~absent, below `threshold`."""
    if not ci_defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = ci_bounds(ci)
    if lo > threshold:
        return NOT_REPRODUCED, ""
    if shortfall:
        return INCONCLUSIVE, shortfall
    return (REPRODUCED, "") if hi < threshold else (NOT_REPRODUCED, "")


def matches_value(ci: Sequence[float | None], value: float, shortfall: str) -> tuple[str, str]:
    """Claim: the quantity equals the paper's `value`, significantly different from 0."""
    if not ci_defined(ci):
        return INCONCLUSIVE, shortfall or "the CI is undefined"
    lo, hi = ci_bounds(ci)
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
        if ci_defined(ci):
            lo, hi = sorted(sign * v for v in ci_bounds(ci))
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
    values = np.asarray([as_number(s) for s in shares], float)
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


def make_row(
    claim: str,
    paper: str,
    this_run: str,
    verdict: tuple[str, str],
    *,
    estimate: float | None = None,
    ci95: Sequence[float | None] = (None, None),
    n: int | None = None,
    paired: bool = False,
) -> dict:
    """A scorecard row. A CI over fewer than `MIN_PAIRS` pairs or of zero width turns the
    verdict inconclusive (`degenerate`); a `paired` row (a paired-t CI over n replications)
    whose CI contains 0 also states the replications it needs (`replications_needed`)."""
    assert verdict[0] in VERDICTS
    why = degenerate(ci95, n)
    if why:
        verdict = (INCONCLUSIVE, "; ".join(x for x in (verdict[1], why) if x))
    row = {
        "claim": claim,
        "paper": paper,
        "this_run": this_run,
        "verdict": verdict[0],
        "scale": verdict[1],
        "estimate": estimate,
        "ci95": list(ci95),
        "n": n,
    }
    if paired:
        row["needed"] = replications_needed(as_number(estimate), ci95, n)
    return row


def fmt_signed(x: float, digits: int = 2) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:+.{digits}f}"


def fmt_general(x: float) -> str:
    return "n/a" if not math.isfinite(x) else f"{x:+.4g}"


def fmt_unsigned(x: float) -> str:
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
    n = share["paired_diff"].get("n", len(metrics["replications"]))
    shares_defined = integrated is None or all(
        share_undefined_reason(as_number(w), as_number(o)) is None
        for w, o in zip(
            integrated["per_replication"]["with_rehearsal"],
            integrated["per_replication"]["without_rehearsal"],
            strict=True,
        )
    )
    if shares_defined:
        mean = 100 * as_number(share["paired_diff"]["mean"])
        lo, hi = (100 * v for v in ci_bounds(share["paired_diff"]["ci95"]))
        text = (
            f"{fmt_signed(mean)} pp [{fmt_signed(lo)}, {fmt_signed(hi)}] of percent integrated loss"
        )
    else:
        mean = as_number(integrated["paired_diff"]["mean"])
        lo, hi = ci_bounds(integrated["paired_diff"]["ci95"])
        n = integrated["n"]
        text = (
            f"{fmt_general(mean)} [{fmt_general(lo)}, {fmt_general(hi)}] integrated loss (a share is "
            "undefined: an area <= 0)"
        )
    return {"mean": mean, "ci95": [lo, hi], "n": n, "text": f"{text}, n = {n}"}
