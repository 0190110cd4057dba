"""The field's continual-learning metrics for several methods of one run, beside the paper's
percent integrated loss: final loss, forgetting, backward and forward transfer, integrated loss,
the share and difference against no rehearsal, and the gap closed towards real replay and
towards joint training (the upper bound), where the run has them.

A *method* is a named condition of the run ("with_rehearsal", "without_rehearsal", and others
such as "real_replay", "ewc"); each replication records one test-loss curve per method,
L[e][j] = loss of task j after epoch e, and the untrained initial M's loss U[j] per task.
Everything is in loss units (lower is better), so the signs of the accuracy-based metrics of the
field flip: a positive backward transfer here means the task got worse after its last exposure.

Over replications, a summary is the mean and Student-t 95% CI of the replications where the
metric is defined (NaN values are left out and `n` counts the rest: backward transfer of the
task trained last, forgetting of a task with no earlier task end), except gap closed, whose
summary is the ratio of the means of its numerator and denominator (`ratio_of_means`).

Pure numpy (scipy for the t quantile): plain dicts in, a JSON-ready dict (lists and floats, NaN
allowed) out.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from wmjax.analysis.metrics import integrate, mean_ci95, share_undefined_reason, t_975
from wmjax.analysis.scorecard import degenerate, replications_needed
from wmjax.continual.schedule import CONDITIONS, Exposure, exposure_spans

WITH, WITHOUT = CONDITIONS
REAL_REPLAY = "real_replay"
JOINT = "joint"
GAPS = {"gap_closed": REAL_REPLAY, "gap_closed_joint": JOINT}
"""Each gap-closed metric and the method whose integrated loss closes its gap (1 = as good)."""

TASK_METRICS = (
    "final_loss",
    "forgetting",
    "backward_transfer",
    "forward_transfer",
    "integrated_loss",
    "percent_integrated_loss",
    "integrated_loss_difference",
)
"""Metrics with one value per task; `gap_closed` joins them when real replay was run, and
`gap_closed_joint` when joint training was."""

DEFINITIONS = {
    "final_loss": "L[E-1][j]: the task's test loss after the last epoch",
    "forgetting": (
        "L[E-1][j] - min_k L[end_jk - 1][j] over task j's exposures k with end_jk < E: final "
        "minus the best loss at the end of one of the task's own exposures, the final epoch "
        "excluded; negative = better now than at any earlier task end; NaN where no exposure of "
        "the task ends before the last epoch (Chaudhry et al. 2018 (forgetting), in loss units)"
    ),
    "backward_transfer": (
        "L[E-1][j] - L[end_j - 1][j]: final minus the loss at the end of the task's last "
        "exposure; positive = worse since; NaN for the task whose last exposure ends the run "
        "(end_j = E: 0 by construction), so means over replications leave it out (n drops) "
        "(Lopez-Paz & Ranzato 2017 (GEM: BWT/FWT); their accuracy-based BWT has the opposite "
        "sign)"
    ),
    "forward_transfer": (
        "U[j] - L[s_j - 1][j]: the untrained loss minus the loss just before the task's first "
        "exposure; positive = earlier tasks helped it; NaN for the task trained first "
        "(Lopez-Paz & Ranzato 2017 (GEM: BWT/FWT), in loss units)"
    ),
    "integrated_loss": "I = sum_e L[e][j]: the area under the test-loss curve (Ketz et al. 2019)",
    "percent_integrated_loss": (
        "100 * I_m / (I_m + I_without) of the same replication; NaN where an area is <= 0 "
        "(Ketz et al. 2019 (percent integrated loss))"
    ),
    "integrated_loss_difference": "I_m - I_without of the same replication, in loss units",
    "gap_closed": (
        "per replication (per_member): (I_without - I_m) / (I_without - I_real_replay), NaN "
        "where the denominator is 0; summary: the ratio of the means over replications, "
        "mean(I_without - I_m) / mean(I_without - I_real_replay), 95% CI by the delta method "
        "(R +- t_{0.975, n-1} * sd(N_r - R * D_r) / (sqrt(n) * |mean(D)|)), NaN (with "
        "`undefined`) where the denominator's Student-t 95% CI contains 0; vs_with / vs_without: "
        "the same with numerator I_reference - I_m; 0 = no rehearsal, 1 = real replay (gap "
        "closed: this project's)"
    ),
    "gap_closed_joint": (
        "gap_closed with joint training (every task's data from the first epoch: the upper "
        "bound) in place of real replay: (I_without - I_m) / (I_without - I_joint); 1 = as "
        "good as joint training"
    ),
    "final_mean_loss": "mean over tasks of final_loss",
}


# ---- one member: a method's curve in one replication ----------------------------------------


def task_epochs(
    schedule: Sequence[dict], tasks: Sequence[str], n_epochs: int
) -> tuple[list[int | None], list[int | None]]:
    """Per task, (s_j, end_j): the first epoch of its first exposure and the end epoch
    (exclusive, clipped to the curve's `n_epochs`) of its last one; None where the task has no
    exposure within the curve."""
    spans = exposure_spans([Exposure(e["task"], int(e["epochs"])) for e in schedule])
    starts, ends = [], []
    for task in tasks:
        own = [(start, end) for t, start, end in spans if t == task and start < n_epochs]
        starts.append(own[0][0] if own else None)
        ends.append(min(own[-1][1], n_epochs) if own else None)
    return starts, ends


def exposure_ends(schedule: Sequence[dict], tasks: Sequence[str], n_epochs: int) -> list[list[int]]:
    """Per task, the end epoch (exclusive, clipped to the curve's `n_epochs`) of each of its
    exposures that starts within the curve, in schedule order; [] where it has none."""
    spans = exposure_spans([Exposure(e["task"], int(e["epochs"])) for e in schedule])
    return [
        [min(end, n_epochs) for t, start, end in spans if t == task and start < n_epochs]
        for task in tasks
    ]


def forgetting(column: np.ndarray, ends: Sequence[int]) -> float:
    """Chaudhry et al. (2018) in loss units, of one task's curve (E,): L[E-1] - min over the
    task's exposure ends end_k < E of L[end_k - 1] (its task-end checkpoints before the final
    one); negative where the final loss is better; NaN where there is no such checkpoint."""
    earlier = [column[end - 1] for end in ends if end < len(column)]
    return float(column[-1] - min(earlier)) if earlier else math.nan


def backward_transfer(column: np.ndarray, ends: Sequence[int]) -> float:
    """L[E-1] - L[end - 1] of one task's curve (E,), `end` the end of its last exposure; NaN
    where that exposure ends the curve (end = E: 0 by construction, not a measurement) or the
    task has no exposure."""
    if not ends or ends[-1] >= len(column):
        return math.nan
    return float(column[-1] - column[ends[-1] - 1])


def curve_metrics(
    curve: np.ndarray,
    untrained: Sequence[float] | None,
    starts: Sequence[int | None],
    ends: Sequence[Sequence[int]],
) -> dict[str, list[float]]:
    """The per-task metrics of one member that need only its own curve (E, tasks): final loss,
    `forgetting`, `backward_transfer`, forward transfer U[j] - L[s_j - 1][j] and integrated
    loss. `starts`: per task its first epoch s_j (None: never trained); `ends`: per task the
    end epochs of its exposures (`exposure_ends`). NaN where a task never trained, where
    forgetting or backward transfer is undefined (their docstrings), and for forward transfer
    where the task trained first or there is no untrained loss."""
    final = curve[-1]
    out: dict[str, list[float]] = {k: [] for k in TASK_METRICS[:5]}
    for j, (start, task_ends) in enumerate(zip(starts, ends, strict=True)):
        trained = start is not None
        out["final_loss"].append(float(final[j]))
        out["forgetting"].append(forgetting(curve[:, j], task_ends) if trained else math.nan)
        out["backward_transfer"].append(
            backward_transfer(curve[:, j], task_ends) if trained else math.nan
        )
        before = untrained is not None and trained and start > 0
        out["forward_transfer"].append(
            float(untrained[j] - curve[start - 1, j]) if before else math.nan
        )
        out["integrated_loss"].append(integrate(curve[:, j]))
    return out


def _share(area: float, area_without: float) -> float:
    if share_undefined_reason(area, area_without) is not None:
        return math.nan
    return 100.0 * area / (area + area_without)


def _gap(area: float, area_without: float, area_upper: float) -> float:
    denominator = area_without - area_upper
    return math.nan if denominator == 0 else (area_without - area) / denominator


def paired_metrics(areas: dict[str, list[float]]) -> dict[str, dict[str, list[float]]]:
    """Per method, the per-task metrics paired with the same replication's other methods from
    their integrated losses {method: [I per task]}: percent share and difference against
    without_rehearsal, and the gap closed towards real replay and joint training where they
    were run (`GAPS`)."""
    without = areas[WITHOUT]
    out = {}
    for method, area in areas.items():
        pairs = list(zip(area, without, strict=True))
        out[method] = {
            "percent_integrated_loss": [_share(a, w) for a, w in pairs],
            "integrated_loss_difference": [float(a - w) for a, w in pairs],
        }
        for name, upper in GAPS.items():
            if upper in areas:
                triples = zip(area, without, areas[upper], strict=True)
                out[method][name] = [_gap(a, w, u) for a, w, u in triples]
    return out


def replication_metrics(
    rep: dict, tasks: Sequence[str], methods: Sequence[str]
) -> dict[str, dict[str, list[float] | float]]:
    """{method: {metric: [value per task], final_mean_loss: value}} of one replication."""
    untrained = rep.get("untrained_loss")
    out = {}
    for m in methods:
        curve = _curve(rep, m, len(tasks))
        starts, _ = task_epochs(rep["schedule"], tasks, curve.shape[0])
        ends = exposure_ends(rep["schedule"], tasks, curve.shape[0])
        out[m] = curve_metrics(curve, untrained, starts, ends)
    paired = paired_metrics({m: out[m]["integrated_loss"] for m in methods})
    for m in methods:
        out[m].update(paired[m])
        out[m]["final_mean_loss"] = float(np.mean(out[m]["final_loss"]))
    return out


def _curve(rep: dict, method: str, n_tasks: int) -> np.ndarray:
    curve = np.asarray(rep["test_loss"].get(method, []), dtype=np.float64)
    if curve.ndim != 2 or curve.shape[0] == 0 or curve.shape[1] != n_tasks:
        raise ValueError(
            f"method {method!r} has no test-loss curve of shape (epochs, {n_tasks}) "
            f"in a replication (got shape {curve.shape})"
        )
    return curve


# ---- over replications ------------------------------------------------------------------------


def _check(replications: Sequence[dict], tasks: Sequence[str], methods: Sequence[str]) -> None:
    missing = [m for m in CONDITIONS if m not in methods]
    if missing:
        raise ValueError(f"methods={list(methods)!r} is invalid: allowed lists with {missing[0]!r}")
    if not replications or not tasks:
        raise ValueError("field_metrics needs at least one replication and one task")
    for r, rep in enumerate(replications):
        absent = [m for m in methods if m not in rep.get("test_loss", {})]
        if absent:
            raise ValueError(f"replication {r}: method {absent[0]!r} has no test-loss curve")


def metric_names(methods: Sequence[str]) -> tuple[str, ...]:
    """The per-task metrics reported for these methods (a gap closed only with its upper
    method, `GAPS`)."""
    return TASK_METRICS + tuple(name for name, upper in GAPS.items() if upper in methods)


def _per_member(replications, tasks, methods) -> dict:
    """{method: {metric: [[value per task] per replication], final_mean_loss: [per rep]}}."""
    reps = [replication_metrics(rep, tasks, methods) for rep in replications]
    names = (*metric_names(methods), "final_mean_loss")
    return {m: {k: [rep[m][k] for rep in reps] for k in names} for m in methods}


def _summarize(values: list, tasks: Sequence[str]) -> dict:
    """mean_ci95 per task of [[value per task] per replication], or of [value per rep]."""
    if values and isinstance(values[0], list):
        columns = np.asarray(values, dtype=np.float64).T
        return {task: mean_ci95(column) for task, column in zip(tasks, columns, strict=True)}
    return mean_ci95(values)


def ratio_undefined_reason(denominator: dict) -> str | None:
    """Why a ratio of means has no value, from its denominator's `mean_ci95`, or None: no
    pair, a denominator mean of 0, or a Student-t 95% CI of the denominator that contains 0
    (the denominator is not distinguishable from 0, so the ratio is unbounded; one pair has no
    CI, and only a mean of 0 makes it undefined)."""
    lo, hi = denominator["ci95"]
    if denominator["n"] == 0:
        return "no replication with both areas"
    if denominator["mean"] == 0:
        return "the denominator's mean is 0"
    if lo <= 0 <= hi:
        return "the denominator's 95% CI contains 0"
    return None


def ratio_of_means(numerators: Sequence[float], denominators: Sequence[float]) -> dict:
    """R = mean_r(N_r) / mean_r(D_r) over the replications r where both are finite, and its
    two-sided 95% CI by the delta method with Student's t, n - 1 degrees of freedom:
    R +- t_{0.975, n-1} * sd(N_r - R * D_r) / (sqrt(n) * |mean(D)|) (sd with ddof 1; NaN
    bounds for n < 2). {mean, ci95, n, numerator, denominator (their mean_ci95)}, plus
    `undefined` (why) with NaN mean and bounds where `ratio_undefined_reason` says so."""
    num = np.asarray(numerators, dtype=np.float64)
    den = np.asarray(denominators, dtype=np.float64)
    keep = np.isfinite(num) & np.isfinite(den)
    num, den = num[keep], den[keep]
    out = {"mean": math.nan, "ci95": [math.nan, math.nan], "n": int(keep.sum())}
    out |= {"numerator": mean_ci95(num), "denominator": mean_ci95(den)}
    reason = ratio_undefined_reason(out["denominator"])
    if reason is not None:
        return out | {"undefined": reason}
    ratio = float(np.mean(num) / np.mean(den))
    out["mean"] = ratio
    if len(num) > 1:
        spread = np.std(num - ratio * den, ddof=1) / (np.sqrt(len(num)) * abs(np.mean(den)))
        half = t_975(len(num) - 1) * float(spread)
        out["ci95"] = [ratio - half, ratio + half]
    return out


def gap_closed_summary(
    per_member: dict,
    tasks: Sequence[str],
    method: str,
    reference: str | None = None,
    upper: str = REAL_REPLAY,
) -> dict:
    """Per task, `ratio_of_means` over replications of the gap closed by `method`:
    N_r = I_without - I_m, D_r = I_without - I_upper (same replication; real replay, or joint
    training for `gap_closed_joint`). With a `reference`, of the paired difference
    gap(method) - gap(reference), whose numerator is N_r = I_reference - I_m over the same D_r."""

    def areas(m: str) -> np.ndarray:
        return np.asarray(per_member[m]["integrated_loss"], dtype=np.float64)

    base = areas(WITHOUT if reference is None else reference)
    numerators = base - areas(method)
    denominators = areas(WITHOUT) - areas(upper)
    return {
        task: ratio_of_means(numerators[:, j], denominators[:, j]) for j, task in enumerate(tasks)
    }


def _summaries(per_member: dict, tasks: Sequence[str], method: str) -> dict:
    """{metric: summary} of one method: mean_ci95 per task over replications (NaN values left
    out, n reduced), gap closed as `gap_closed_summary`'s ratio of means."""
    out = {k: _summarize(v, tasks) for k, v in per_member[method].items()}
    for name, upper in GAPS.items():
        if name in out:
            out[name] = gap_closed_summary(per_member, tasks, method, upper=upper)
    return out


def _versus(per_member: dict, tasks: Sequence[str], reference: str) -> dict:
    """{method: {metric: summary of the paired difference method - reference}} for every
    method but the reference (gap closed: the ratio of means of the difference of the
    numerators, `gap_closed_summary`)."""
    out = {}
    base = per_member[reference]
    for method, metrics in per_member.items():
        if method == reference:
            continue
        out[method] = {}
        for name, values in metrics.items():
            diff = np.asarray(values, dtype=np.float64) - np.asarray(base[name], dtype=np.float64)
            out[method][name] = _summarize(diff.tolist(), tasks)
        for gap, upper in GAPS.items():
            if gap in metrics:
                out[method][gap] = gap_closed_summary(per_member, tasks, method, reference, upper)
    return out


def verdict(method: str, areas: list, areas_with: list) -> dict:
    """Whether `method` beats pseudo-rehearsal: the 95% CI over replications of the mean over
    tasks of its integrated loss minus with_rehearsal's, in the same replication (fewer than 3
    replications or a zero-width CI tell nothing, `scorecard.degenerate`), and, where the CI
    contains 0, the replications that would decide it (`scorecard.replications_needed`)."""
    diff = np.asarray(areas, dtype=np.float64) - np.asarray(areas_with, dtype=np.float64)
    difference = mean_ci95(diff.mean(axis=1))
    lo, hi = difference["ci95"]
    why = degenerate(difference["ci95"], difference["n"])
    needed = None
    if method == WITH:
        text = "the reference (the paper's pseudo-rehearsal)"
    elif difference["n"] < 2 or why:
        text = f"too few replications to tell ({why or 'one replication'})"
    elif hi < 0:
        text = "significantly better than pseudo-rehearsal"
    elif lo > 0:
        text = "significantly worse than pseudo-rehearsal"
    else:
        text = "no difference from pseudo-rehearsal at this scale"
    if method != WITH:  # what an open verdict needs (None where the CI excludes 0)
        needed = replications_needed(difference["mean"], difference["ci95"], difference["n"])
    measure = "mean over tasks of the integrated loss"
    out = {"verdict": text, "against": WITH, "measure": measure, "difference": difference}
    return out | ({"needed": needed} if needed is not None else {})


def field_metrics(
    replications: Sequence[dict], tasks: Sequence[str], methods: Sequence[str]
) -> dict:
    """The field's metrics of every method, for a report and a figure.

    `replications`: the run's records, {schedule: [{task, epochs}], test_loss: {method:
    [[loss per task] per epoch]}, untrained_loss: [loss per task]} (other keys ignored).
    Returns {definitions: {metric: formula and source},
    per_member: {method: {metric: [[value per task] per rep], final_mean_loss: [per rep]}},
    summary: {method: {metric: {task: mean_ci95 over the replications where it is defined},
    final_mean_loss: mean_ci95}}, gap_closed's instead `ratio_of_means` per task,
    vs_without / vs_with: {method: the same summaries of the paired difference method -
    reference, per replication}, for every method but the reference,
    verdicts: {method: {verdict, against, measure, difference: mean_ci95}}}.
    ValueError if with_rehearsal or without_rehearsal is missing or a method has no curve."""
    tasks, methods = list(tasks), list(methods)
    _check(replications, tasks, methods)
    per_member = _per_member(replications, tasks, methods)
    areas_with = per_member[WITH]["integrated_loss"]
    names = (*metric_names(methods), "final_mean_loss")
    return {
        "definitions": {name: DEFINITIONS[name] for name in names},
        "per_member": per_member,
        "summary": {m: _summaries(per_member, tasks, m) for m in methods},
        "vs_without": _versus(per_member, tasks, WITHOUT),
        "vs_with": _versus(per_member, tasks, WITH),
        "verdicts": {m: verdict(m, per_member[m]["integrated_loss"], areas_with) for m in methods},
    }


def best_strengths(field: dict) -> dict:
    """The λ sweep's choice: per penalty method named with strengths (`ewc@λ`), every
    strength's mean integrated test loss (over tasks and replications) and the strength with
    the lowest, beside fine-tuning's and pseudo-rehearsal's means for scale."""

    def mean_area(method: str) -> float:
        values = np.asarray(field["per_member"][method]["integrated_loss"], dtype=float)
        return float(np.nanmean(values))

    sweep: dict = {"reference": {m: mean_area(m) for m in (WITH, WITHOUT)}}
    for method in field["per_member"]:
        base, at, value = method.partition("@")
        if at:
            sweep.setdefault(base, {"strengths": {}})["strengths"][value] = mean_area(method)
    for base, entry in sweep.items():
        if base != "reference":
            entry["best"] = min(entry["strengths"], key=entry["strengths"].get)
    return sweep
