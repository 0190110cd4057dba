"""`metrics.json` and `report.md` of a run: the numbers, then every figure, readable without Python."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

from wmjax.metrics import percent_reward_summary, percent_summary
from wmjax.schedule import CONDITIONS


def build_metrics(
    tasks: Sequence[str], replications: list[dict], *, extra: dict | None = None
) -> dict:
    """The run's metrics: per-replication curves and the percent-loss summaries (SPEC §7)."""
    decompositions = {
        name: percent_summary(replications, tasks, window_name=name)
        for name in ("transfer", "preservation", "reconsolidation")
    }
    metrics = {
        "tasks": list(tasks),
        "conditions": list(CONDITIONS),
        "replications": replications,
        "summary": {
            "percent_loss": percent_summary(replications, tasks),
            "decompositions": decompositions,
        },
    }
    if replications and all("reward" in rep for rep in replications):
        metrics["summary"]["percent_reward"] = percent_reward_summary(replications, tasks)
        metrics["summary"]["percent_reward_clipped"] = percent_reward_summary(
            replications, tasks, field="median_clipped_return"
        )
    if extra:
        metrics.update(extra)
    return metrics


def _fmt(x: float, scale: float = 100.0, digits: int = 1) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x * scale:.{digits}f}"


def summary_table(summary: dict, tasks: Sequence[str], what: str = "loss") -> str:
    """A markdown table: percent integrated `what` (mean ± SEM) and the paired difference."""
    lines = [
        f"| task | with rehearsal (% of {what}) | without (% of {what}) | paired diff (pp) | 95% CI (pp) | CI excludes 0 |",
        "|---|---|---|---|---|---|",
    ]
    for task in tasks:
        s = summary[task]
        lo, hi = s["paired_diff"]["ci95"]
        excludes = (
            "yes" if (math.isfinite(lo) and math.isfinite(hi) and (hi < 0 or lo > 0)) else "no"
        )
        lines.append(
            f"| {task} | {_fmt(s['with_rehearsal']['mean'])} ± {_fmt(s['with_rehearsal']['sem'])} "
            f"| {_fmt(s['without_rehearsal']['mean'])} ± {_fmt(s['without_rehearsal']['sem'])} "
            f"| {_fmt(s['paired_diff']['mean'])} | [{_fmt(lo)}, {_fmt(hi)}] | {excludes} |"
        )
    return "\n".join(lines)


def supp1_section(entry: dict) -> list[str]:
    """Supplement 1: the Spearman correlation and the label proportions per iteration."""
    rho = entry["spearman"]
    games = entry["games"]
    lines = [
        "## Supplement 1: where the pseudo-samples fall (KNN labels, replication 0)",
        "",
        f"Spearman r between a task's share of an iteration's pseudo-samples and its test-loss "
        f"increase in that iteration: **r = {_fmt(rho['r'], 1, 2)}, p = {_fmt(rho['p'], 1, 3)}**, "
        f"n = {rho['n']} (paper: r = {entry['paper_spearman']['r']}, p = {entry['paper_spearman']['p']}).",
        "",
        "| iteration (task in training) | " + " | ".join(games) + " |",
        "|---|" + "---|" * len(games),
    ]
    for k, row in enumerate(entry["label_proportions"]):
        task = entry["iterations"][k + 1]
        lines.append(f"| {k + 2} ({task}) | " + " | ".join(f"{x:.3f}" for x in row) + " |")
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
    out = Path(out_dir)
    tasks = metrics["tasks"]
    parts = [
        "# wmjax run report",
        "",
        f"Experiment `{config['experiment']}`, preset `{config['preset']}`, seed {config['seed']}, "
        f"{len(metrics['replications'])} replications, tasks: {', '.join(tasks)}.",
        "",
        *[f"> {note}" for note in notes],
        "",
        "## Percent integrated test loss of M (lower share = less loss)",
        "",
        summary_table(metrics["summary"]["percent_loss"], tasks),
        "",
        "## Supplement-2 decompositions (paired difference, with - without, pp)",
        "",
    ]
    for name, summary in metrics["summary"]["decompositions"].items():
        parts += [f"### {name}", "", summary_table(summary, tasks), ""]
    if "percent_reward" in metrics.get("summary", {}):
        parts += [
            "## Percent integrated median reward of C (higher share = more reward)",
            "",
            "Raw game score (median per window of episodes):",
            "",
            summary_table(metrics["summary"]["percent_reward"], tasks, "reward"),
            "",
            "Clipped return (what C optimises):",
            "",
            summary_table(metrics["summary"]["percent_reward_clipped"], tasks, "reward"),
            "",
        ]
    if "supp1" in metrics:
        parts += supp1_section(metrics["supp1"])
    parts += ["## Figures", ""]
    for caption, relative in figures:
        parts += [f"**{caption}**", "", f"![{caption}]({relative})", ""]
    path = out / "report.md"
    tmp = path.with_suffix(".md.tmp")
    tmp.write_text("\n".join(parts))
    os.replace(tmp, path)
    return path
