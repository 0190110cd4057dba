"""`metrics.json` and `report.md` of a run: the numbers, then every figure, readable without Python.

`report.md` opens with the reproduction scorecard (`metrics["scorecard"]`, rows made by
`wmjax.analysis.scorecard` in the experiment's analysis hook) when the metrics have one. Values read
from metrics.json may be null where a number is undefined: every reader here treats None as NaN.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from wmjax.analysis.metrics import (
    WINDOWS,
    integrated_summary,
    method_reward_summary,
    percent_reward_summary,
    percent_summary,
    reward_areas,
    share_undefined_reason,
)
from wmjax.analysis.plots_methods import methods_report_section
from wmjax.analysis.scorecard import as_number, needed_text
from wmjax.continual.results import seconds_per_epoch
from wmjax.continual.schedule import CONDITIONS
from wmjax.infra.io import write_text_atomic

DECOMPOSITIONS = WINDOWS[1:]

Figures = list[tuple[str, str]]
"""The (caption, path relative to the run directory) of each figure a run wrote, in the order
report.md shows them."""


def build_metrics(
    tasks: Sequence[str], replications: list[dict], *, extra: dict | None = None
) -> dict:
    """The run's metrics: per-replication curves, the percent-loss summaries (design §7) and the
    integrated loss in its own units (`summary.integrated_loss`, and per decomposition window
    `summary.integrated_loss_decompositions`), defined whatever the loss's sign."""
    metrics = {
        "tasks": list(tasks),
        "conditions": list(CONDITIONS),
        "replications": replications,
        "summary": {
            "percent_loss": percent_summary(replications, tasks),
            "decompositions": {
                name: percent_summary(replications, tasks, window_name=name)
                for name in DECOMPOSITIONS
            },
            "integrated_loss": integrated_summary(replications, tasks),
            "integrated_loss_decompositions": {
                name: integrated_summary(replications, tasks, window_name=name)
                for name in DECOMPOSITIONS
            },
        },
    }
    if replications and all("reward" in rep for rep in replications):
        metrics["summary"]["percent_reward"] = percent_reward_summary(replications, tasks)
        metrics["summary"]["percent_reward_clipped"] = percent_reward_summary(
            replications, tasks, field="median_clipped_return"
        )
        if set(replications[0]["reward"]) - set(CONDITIONS):  # C's side of a baseline
            metrics["summary"]["percent_reward_methods"] = method_reward_summary(
                replications, tasks
            )
    if extra:
        metrics.update(extra)
    return metrics


def _fmt(x: float | None, scale: float = 100.0, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def _fmt_g(x: float | None) -> str:
    """A number in the loss's own units, 4 significant digits."""
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.4g}"


def _excludes_zero(ci: Sequence[float | None]) -> str:
    lo, hi = (as_number(v) for v in ci)
    return "yes" if (math.isfinite(lo) and math.isfinite(hi) and (hi < 0 or lo > 0)) else "no"


def _condition_cells(task_summary: dict, fmt: Callable[[float | None], str]) -> str:
    """The 'mean ± SEM' cells of a task's row, one per condition."""
    return " | ".join(
        f"{fmt(task_summary[c]['mean'])} ± {fmt(task_summary[c]['sem'])}" for c in CONDITIONS
    )


def summary_table(summary: dict, tasks: Sequence[str], what: str = "loss") -> str:
    """A markdown table: percent integrated `what` (mean ± SEM) and the paired difference."""
    lines = [
        f"| task | with rehearsal (% of {what}) | without (% of {what}) | paired diff (pp) | 95% CI (pp) | CI excludes 0 |",
        "|---|---|---|---|---|---|",
    ]
    for task in tasks:
        s = summary[task]
        lo, hi = (as_number(v) for v in s["paired_diff"]["ci95"])
        lines.append(
            f"| {task} | {_condition_cells(s, _fmt)} | {_fmt(s['paired_diff']['mean'])} "
            f"| [{_fmt(lo)}, {_fmt(hi)}] | {_excludes_zero([lo, hi])} |"
        )
    return "\n".join(lines)


def integrated_table(summary: dict, tasks: Sequence[str]) -> str:
    """A markdown table: integrated test loss in its own units (mean ± SEM per condition) and
    the paired difference with its 95% CI."""
    lines = [
        "| task | with rehearsal | without | paired diff | 95% CI | CI excludes 0 | n |",
        "|---|---|---|---|---|---|---|",
    ]
    for task in tasks:
        s = summary[task]
        lo, hi = s["paired_diff"]["ci95"]
        lines.append(
            f"| {task} | {_condition_cells(s, _fmt_g)} | {_fmt_g(s['paired_diff']['mean'])} "
            f"| [{_fmt_g(lo)}, {_fmt_g(hi)}] | {_excludes_zero([lo, hi])} | {s['n']} |"
        )
    return "\n".join(lines)


def share_notes(
    areas: dict[str, Sequence[Sequence[float | None]]],
    tasks: Sequence[str],
    *,
    allow_zero: bool = False,
) -> list[str]:
    """One markdown line per task whose percent share is undefined in some replication, saying
    why (`metrics.share_undefined_reason` of its (with, without) areas) and what the mean is
    over. areas: per task, the (with, without) area of each replication."""
    lines = []
    for task in tasks:
        reasons = {}
        for r, (area_with, area_without) in enumerate(areas[task]):
            reason = share_undefined_reason(
                as_number(area_with), as_number(area_without), allow_zero=allow_zero
            )
            if reason is not None:
                reasons.setdefault(reason, []).append(r)
        if not reasons:
            continue
        n_undefined = sum(len(r) for r in reasons.values())
        n = len(areas[task])
        why = "; ".join(
            f"{reason} (replication{'s' if len(reps) > 1 else ''} {', '.join(map(str, reps))})"
            for reason, reps in reasons.items()
        )
        over = (
            "no share is reported"
            if n_undefined == n
            else f"the share is the mean over the other {n - n_undefined}"
        )
        lines.append(
            f"- {task}: share undefined in {n_undefined} of {n} replications: {why}; {over}."
        )
    return lines


def _areas_of(summary: dict, tasks: Sequence[str]) -> dict[str, list[tuple]]:
    """The per-replication (with, without) areas of an `integrated_summary`."""
    return {
        task: list(zip(*(summary[task]["per_replication"][c] for c in CONDITIONS), strict=True))
        for task in tasks
    }


def _with_notes(table: str, notes: list[str]) -> list[str]:
    return [table, ""] + ([*notes, ""] if notes else [])


def scorecard_table(rows: Sequence[dict]) -> str:
    """A markdown table of the scorecard's rows (`wmjax.analysis.scorecard`)."""
    lines = [
        "| claim | paper | this run (95% CI) | verdict |",
        "|---|---|---|---|",
    ]
    for row in rows:
        verdict = f"**{row['verdict']}**"
        if row.get("scale"):
            verdict += f" ({row['scale']})"
        verdict += needed_text(row.get("needed"))
        lines.append(f"| {row['claim']} | {row['paper']} | {row['this_run']} | {verdict} |")
    return "\n".join(lines)


def _correlation_line(name: str, rho: dict, paper: dict) -> str:
    lo, hi = rho.get("ci95", [None, None])
    inside = rho.get("paper_r_in_ci95")
    verdict = (
        "undefined CI" if inside is None else ("inside the CI" if inside else "outside the CI")
    )
    return (
        f"- {name}: **r = {_fmt(rho['r'], 1, 2)}** [95% CI {_fmt(lo, 1, 2)}, {_fmt(hi, 1, 2)}], "
        f"p = {_fmt(rho['p'], 1, 3)}, n = {rho['n']}; the paper's r = {paper['r']} is {verdict}."
    )


def supp1_section(entry: dict) -> list[str]:
    """Supplement 1: the Spearman correlations with their CIs, the KNN labeller's held-out
    accuracy and the label proportions per iteration."""
    rho = entry["spearman"]
    games = entry["games"]
    paper = entry["paper_spearman"]
    lines = [
        "## Supplement 1: where the pseudo-samples fall (KNN labels, replication 0)",
        "",
        f"Spearman r between a task's share of an iteration's pseudo-samples and its test-loss "
        f"increase in that iteration (paper: r = {paper['r']}, p = {paper['p']}; 95% CI: "
        f"{entry.get('spearman_ci_method', 'Fisher z')}):",
        "",
        _correlation_line(
            "increase normalised by the task's minimum (its loss after its own training; the "
            "paper's definition)",
            rho,
            paper,
        ),
    ]
    if "spearman_raw" in entry:
        lines.append(
            _correlation_line(
                "raw increase (loss units, pooled across games)", entry["spearman_raw"], paper
            )
        )
    heldout = entry.get("knn", {}).get("heldout")
    if heldout:
        per_class = ", ".join(
            f"{g} {_fmt(a, 1, 3)}" for g, a in zip(games, heldout["per_class"], strict=False)
        )
        lines += [
            "",
            f"KNN labeller on held-out real test latents of the {len(games)} games: accuracy "
            f"**{_fmt(heldout['accuracy'], 1, 3)}** on {heldout['n_scored']} latents (fitted on "
            f"{heldout['n_fit']}; chance {_fmt(heldout['chance'], 1, 3)}); per game: {per_class}.",
        ]
    lines += [
        "",
        "| iteration (task in training) | " + " | ".join(games) + " |",
        "|---|" + "---|" * len(games),
    ]
    for k, row in enumerate(entry["label_proportions"]):
        task = entry["iterations"][k + 1]
        lines.append(f"| {k + 2} ({task}) | " + " | ".join(_fmt(x, 1, 3) for x in row) + " |")
    return lines + [""]


def write_report(
    out_dir: str | os.PathLike,
    config: dict,
    metrics: dict,
    figures: Sequence[tuple[str, str]],
    notes: Sequence[str] = (),
) -> Path:
    """`report.md` in `out_dir`: the setup, the summary tables, then each (caption, relative
    path) figure."""
    tasks = metrics["tasks"]
    summary = metrics["summary"]
    parts = [
        *_header(config, metrics),
        *_scorecard_section(metrics.get("scorecard")),
        *[f"> {note}" for note in notes],
        "",
        *_loss_sections(summary, tasks),
        *_decomposition_sections(summary, tasks),
        *_reward_sections(summary, metrics["replications"], tasks),
        *(supp1_section(metrics["supp1"]) if "supp1" in metrics else []),
        *_methods_section(out_dir, metrics),
        *_sweep_section(metrics.get("sweep")),
        *_figure_section(figures),
    ]
    path = Path(out_dir) / "report.md"
    write_text_atomic(path, "\n".join(parts))
    return path


def _methods_section(out_dir: str | os.PathLike, metrics: dict) -> list[str]:
    """With baselines among the run's methods: the field's metrics, memory, time, verdicts."""
    methods = metrics.get("methods", list(CONDITIONS))
    if len(methods) <= len(CONDITIONS) or "field_metrics" not in metrics:
        return []
    section = methods_report_section(
        metrics["field_metrics"],
        metrics["tasks"],
        methods,
        memory=metrics.get("memory", {}).get("stored_bytes"),
        seconds_per_epoch=seconds_per_epoch(out_dir) or None,
    )
    rewards = metrics["summary"].get("percent_reward_methods")
    return [section, "", *(_method_reward_table(rewards, metrics["tasks"]) if rewards else [])]


def _method_reward_table(rewards: dict, tasks: Sequence[str]) -> list[str]:
    """C's percent integrated median reward of each baseline against fine-tuning."""
    lines = [
        "### C's reward against fine-tuning",
        "",
        "Percent integrated median reward of C, the method's share against fine-tuning's "
        "(mean ± SEM), and the paired difference (method − fine-tuning, pp) with its 95% CI.",
        "",
        "| method | " + " | ".join(tasks) + " |",
        "|---|" + "---|" * len(tasks),
    ]
    for method, per_task in rewards.items():
        cells = []
        for task in tasks:
            share, diff = per_task[task]["share"], per_task[task]["paired_diff"]
            lo, hi = (as_number(v) for v in diff["ci95"])
            cells.append(
                f"{_fmt(share['mean'])} ± {_fmt(share['sem'])}; "
                f"{_fmt(diff['mean'])} [{_fmt(lo)}, {_fmt(hi)}]"
            )
        lines.append(f"| {method.replace('_', ' ')} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _sweep_section(sweep: dict | None) -> list[str]:
    """The λ sweep's table: each strength's mean integrated test loss, the best marked."""
    if not sweep:
        return []
    lines = [
        "## λ sweep of the penalty methods",
        "",
        "Mean integrated test loss over tasks and replications (lower is better); "
        + ", ".join(f"{m}: {_fmt_g(v)}" for m, v in sweep["reference"].items())
        + ".",
        "",
        "| method | λ | mean integrated loss | chosen |",
        "|---|---|---|---|",
    ]
    for method, entry in sweep.items():
        if method == "reference":
            continue
        for strength, value in entry["strengths"].items():
            chosen = "**yes**" if strength == entry["best"] else ""
            lines.append(f"| {method} | {strength} | {_fmt_g(value)} | {chosen} |")
    return [*lines, ""]


def _header(config: dict, metrics: dict) -> list[str]:
    """The title and the run's setup: experiment, preset, seed, replications, tasks."""
    return [
        "# wmjax run report",
        "",
        f"Experiment `{config['experiment']}`, preset `{config['preset']}`, seed {config['seed']}, "
        f"{len(metrics['replications'])} replications, tasks: {', '.join(metrics['tasks'])}.",
        "",
    ]


def _scorecard_section(rows: Sequence[dict] | None) -> list[str]:
    """The reproduction scorecard, first, when the experiment's analysis made one."""
    if not rows:
        return []
    return [
        "## Reproduction scorecard",
        "",
        scorecard_table(rows),
        "",
        "Verdicts are computed from the numbers by `wmjax/analysis/scorecard.py` (rules in its "
        "docstring); *inconclusive at this scale* names the scale that falls short of the "
        "paper's.",
        "",
    ]


def _loss_share_notes(integrated: dict | None, tasks: Sequence[str]) -> list[str]:
    """The notes on undefined percent shares of M's loss, from its integrated summary (none
    without one)."""
    return share_notes(_areas_of(integrated, tasks), tasks) if integrated else []


def _loss_sections(summary: dict, tasks: Sequence[str]) -> list[str]:
    """M's percent integrated test loss, then the integrated loss in its own units."""
    integrated = summary.get("integrated_loss")
    parts = ["## Percent integrated test loss of M (lower share = less loss)", ""]
    parts += _with_notes(
        summary_table(summary["percent_loss"], tasks), _loss_share_notes(integrated, tasks)
    )
    if integrated:
        parts += [
            "## Integrated test loss of M (sum over epochs, the loss's own units; any sign)",
            "",
            integrated_table(integrated, tasks),
            "",
        ]
    return parts


def _decomposition_sections(summary: dict, tasks: Sequence[str]) -> list[str]:
    """Supplement 2's windows: the paired percent-loss difference of each, then each window's
    integrated loss in its own units."""
    parts = ["## Supplement-2 decompositions (paired difference, with - without, pp)", ""]
    integrated_windows = summary.get("integrated_loss_decompositions", {})
    for name, window_summary in summary["decompositions"].items():
        parts += [f"### {name}", ""]
        parts += _with_notes(
            summary_table(window_summary, tasks),
            _loss_share_notes(integrated_windows.get(name), tasks),
        )
    if integrated_windows:
        parts += ["## Integrated test loss per decomposition window (the loss's own units)", ""]
        for name, window_integrated in integrated_windows.items():
            parts += [f"### {name}", "", integrated_table(window_integrated, tasks), ""]
    return parts


def _reward_sections(summary: dict, replications: list[dict], tasks: Sequence[str]) -> list[str]:
    """C's percent integrated median reward, raw score then clipped return, when C trained."""
    if "percent_reward" not in summary:
        return []
    parts = [
        "## Percent integrated median reward of C (higher share = more reward)",
        "",
        "Raw game score (median per window of episodes):",
        "",
    ]
    for key, field, caption in (
        ("percent_reward", "median_raw_score", None),
        ("percent_reward_clipped", "median_clipped_return", "Clipped return (what C optimises):"),
    ):
        if caption:
            parts += [caption, ""]
        parts += _with_notes(
            summary_table(summary[key], tasks, "reward"),
            share_notes(reward_areas(replications, tasks, field=field), tasks, allow_zero=True),
        )
    return parts


def _figure_section(figures: Sequence[tuple[str, str]]) -> list[str]:
    """Every figure with its caption, linked by its path relative to the run directory."""
    parts = ["## Figures", ""]
    for caption, relative in figures:
        parts += [f"**{caption}**", "", f"![{caption}]({relative})", ""]
    return parts
