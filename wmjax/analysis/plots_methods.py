"""Figures and the report section of the methods comparison (`field_metrics`): the paired
difference of each method's integrated loss against no rehearsal, each method's test-loss
curves in one replication, and a markdown section of tables and verdicts.

Figures are drawn and saved with the helpers of `plots` (outside pyplot, atomically, in the
format of the path's extension). Inputs may come from metrics.json, where NaN is null.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from wmjax.analysis.field_metrics import GAPS, WITH, WITHOUT
from wmjax.analysis.plots import PathLike, legend_line, save_figure, subplots, task_colours
from wmjax.analysis.scorecard import as_number, needed_text
from wmjax.continual.schedule import Exposure, exposure_spans

METHOD_STYLES = {WITH: "-", WITHOUT: "--"}
"""Line styles of the paper's two conditions (as in `plots.loss_curves`); others are solid."""


def method_label(method: str) -> str:
    """A method's name for a figure or a table: underscores as spaces."""
    return method.replace("_", " ")


def method_colours(methods: Sequence[str]) -> dict[str, str]:
    """A fixed colour per method: the paper's two conditions first, so they keep theirs."""
    return task_colours(list(dict.fromkeys([WITH, WITHOUT, *methods])))


def _interval(summary: dict) -> tuple[float, float, float]:
    """(mean, lower, upper) of a mean_ci95 dict, NaN where undefined."""
    lo, hi = (as_number(v) for v in summary["ci95"])
    return as_number(summary["mean"]), lo, hi


def plot_method_differences(field: dict, tasks: Sequence[str], path: PathLike) -> Path:
    """One panel per task: each method's mean paired difference of the integrated loss against
    without_rehearsal (same replication) with its 95% CI; below the zero line it forgot less."""
    methods = list(field["vs_without"])
    colours = method_colours(methods)
    width = max(3.0, 0.55 * len(methods) + 1.2)
    fig, axes = subplots(
        1, len(tasks), figsize=(width * len(tasks), 3.4), sharey=True, squeeze=False
    )
    for task, ax in zip(tasks, axes[0], strict=True):
        for i, method in enumerate(methods):
            mean, lo, hi = _interval(field["vs_without"][method]["integrated_loss"][task])
            if not math.isfinite(mean):
                continue
            error = [[np.nan_to_num(mean - lo)], [np.nan_to_num(hi - mean)]]
            ax.errorbar(i, mean, yerr=error, fmt="o", color=colours[method], capsize=4)
        ax.axhline(0, color="k", linewidth=0.8)
        ax.set_xticks(range(len(methods)), [method_label(m) for m in methods], rotation=35)
        ax.set_xlim(-0.6, len(methods) - 0.4)
        ax.set_title(task, fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].set_ylabel("integrated loss − without rehearsal\n(paired mean, 95% CI)")
    fig.tight_layout()
    return save_figure(fig, path)


def plot_method_curves(
    replications: Sequence[dict],
    tasks: Sequence[str],
    methods: Sequence[str],
    path: PathLike,
    replication: int = 0,
) -> Path:
    """One panel per task: the test loss after each epoch (1..E) of every method in one
    replication; grey boxes mark the epochs where the panel's task trains on its own data."""
    rep = replications[replication]
    spans = exposure_spans([Exposure(e["task"], int(e["epochs"])) for e in rep["schedule"]])
    colours = method_colours(methods)
    fig, axes = subplots(len(tasks), 1, figsize=(7.5, 2.2 * len(tasks)), sharex=True, squeeze=False)
    for j, (task, ax) in enumerate(zip(tasks, axes[:, 0], strict=True)):
        for trained, start, stop in spans:
            if trained == task:
                ax.axvspan(start + 0.5, stop + 0.5, color="0.88", zorder=0)
        for method in methods:
            curve = np.asarray(rep["test_loss"][method], dtype=float)[:, j]
            style = METHOD_STYLES.get(method, "-")
            epochs = np.arange(1, len(curve) + 1)
            ax.plot(epochs, curve, style, color=colours[method], linewidth=1.5)
        ax.set_title(task, loc="left", fontsize=10)
        ax.set_ylabel("test loss" if j == len(tasks) // 2 else "")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(f"epoch (replication {replication}; grey: the task trains)")
    handles = [
        legend_line(color=colours[m], linestyle=METHOD_STYLES.get(m, "-"), label=method_label(m))
        for m in methods
    ]
    columns = min(len(methods), 4)
    legend_rows = -(-len(methods) // columns)
    fig.legend(handles=handles, loc="upper center", ncol=columns, fontsize=8)
    height = fig.get_figheight()
    fig.tight_layout(rect=(0, 0, 1, 1 - (0.1 + 0.2 * legend_rows) / height))
    return save_figure(fig, path)


# ---- the report section ----------------------------------------------------------------------


def _number(x: float | None) -> str:
    x = as_number(x)
    return "n/a" if not math.isfinite(x) else f"{x:.4g}"


def format_interval(summary: dict) -> str:
    """`mean [lo, hi]` of a mean_ci95 dict (n/a where undefined)."""
    mean, lo, hi = _interval(summary)
    if not math.isfinite(mean):
        return "n/a"
    return f"{_number(mean)} [{_number(lo)}, {_number(hi)}]"


def format_bytes(n: int | None) -> str:
    """A byte count in binary units (n/a where unknown)."""
    if n is None:
        return "n/a"
    value, unit = float(n), "B"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(value) < 1024 or unit == "TiB":
            break
        value /= 1024
    return f"{int(value)} B" if unit == "B" else f"{value:.1f} {unit}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _task_table(block: dict, methods: Sequence[str], tasks: Sequence[str], metric: str) -> list:
    rows = [
        [method_label(m)] + [format_interval(block[m][metric][t]) for t in tasks]
        for m in methods
        if m in block
    ]
    return _table(["method", *tasks], rows)


def _cost_table(field: dict, methods: Sequence[str], memory, seconds_per_epoch) -> list[str]:
    header = ["method", "final mean loss (mean [95% CI])"]
    header += ["stored"] * (memory is not None) + ["s / epoch"] * (seconds_per_epoch is not None)
    rows = []
    for m in methods:
        row = [method_label(m), format_interval(field["summary"][m]["final_mean_loss"])]
        if memory is not None:
            row.append(format_bytes(memory.get(m)))
        if seconds_per_epoch is not None:
            row.append(_number(seconds_per_epoch.get(m)))
        rows.append(row)
    return _table(header, rows)


def methods_report_section(
    field: dict,
    tasks: Sequence[str],
    methods: Sequence[str],
    memory: dict[str, int] | None = None,
    seconds_per_epoch: dict[str, float] | None = None,
) -> str:
    """Markdown of the methods comparison: the integrated-loss difference against
    without_rehearsal and the forgetting per method and task (mean [95% CI] over
    replications), the gap closed toward real replay and joint training where they ran, the
    final mean loss with what each method stores and its time per epoch
    where given, and one verdict per method against pseudo-rehearsal."""
    others = [m for m in methods if m != WITHOUT]
    lines = ["## Methods compared", ""]
    lines += [
        "Integrated test loss, paired difference method − without rehearsal "
        "(mean [95% CI] over replications; negative = less loss):",
        "",
    ]
    lines += _task_table(field["vs_without"], others, tasks, "integrated_loss") + [""]
    lines += [
        "Forgetting (final loss − best loss at the task's earlier exposure ends; mean [95% CI]):",
        "",
    ]
    lines += _task_table(field["summary"], methods, tasks, "forgetting") + [""]
    for gap, upper in GAPS.items():
        if upper in methods:
            lines += [
                f"Gap closed toward {method_label(upper)} (ratio of the means over replications "
                f"[95% CI]: 0 = without rehearsal, 1 = as good as {method_label(upper)}):",
                "",
            ]
            lines += _task_table(field["summary"], others, tasks, gap) + [""]
    lines += ["Final mean loss over tasks (mean [95% CI]), and each method's cost where given:", ""]
    lines += _cost_table(field, methods, memory, seconds_per_epoch) + [""]
    lines += ["Verdicts against pseudo-rehearsal (95% CI over replications):", ""]
    for m in methods:
        v = field["verdicts"][m]
        if m == v["against"]:
            lines.append(f"- **{method_label(m)}**: {v['verdict']}")
            continue
        detail = f"{v['measure']}, {method_label(m)} − {method_label(v['against'])}"
        lines.append(
            f"- **{method_label(m)}**: {v['verdict']} ({detail}: "
            f"{format_interval(v['difference'])}, n = {v['difference']['n']})"
            + needed_text(v.get("needed"))
        )
    return "\n".join(lines) + "\n"
