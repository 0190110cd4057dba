"""Figures of the continual experiment (design §7): test-loss curves, percent-loss bars with SEM,
paired-difference CIs, reconstruction grids and reward curves. Every function takes plain data
(the dicts of `metrics.json`, numpy frames) and an optional path, and returns the matplotlib
`Figure`; given a path it also saves it there, in the format of the path's extension (`.png`
raster at 200 dpi, `.pdf` vector). Nothing here trains or evaluates.

Figures are made outside pyplot (`new_figure`: a `Figure` with an Agg canvas), so importing this
module never switches matplotlib's backend (a notebook keeps its inline backend and shows a
returned figure), saving works headless, and no figure stays registered (open) after a run
saves it: it is freed with its last reference.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from wmjax.analysis.scorecard import as_number
from wmjax.continual.schedule import CONDITIONS, Exposure, exposure_spans

if TYPE_CHECKING:  # matplotlib is imported where a figure is made: a run starts without it
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

TASK_COLOURS = (
    "#1f77b4",
    "#d62728",
    "#2ca02c",
    "#9467bd",
    "#ff7f0e",
    "#8c564b",
    "#e377c2",
    "#7f7f7f",
    "#bcbd22",
    "#17becf",
    "#393b79",
    "#637939",
    "#843c39",
)
DPI = 200
"""Resolution of raster figures (and of the rasterized layers of a PDF)."""

_REPRODUCIBLE = {"pdf": {"CreationDate": None}, "svg": {"Date": None}}
"""Metadata that would make two saves of the same figure differ, left out."""

PathLike = str | os.PathLike

LINE_STYLES = dict(zip(CONDITIONS, ("-", "--"), strict=True))
"""Each condition's line style: solid with rehearsal, dashed without."""


def _nums(values) -> np.ndarray:
    return np.array([as_number(v) for v in values], dtype=float)


def condition_handles() -> list[Line2D]:
    """Legend entries for the conditions' line styles, in black."""
    labels = ("with rehearsal", "without rehearsal")
    return [
        legend_line(color="k", linestyle=LINE_STYLES[c], label=label)
        for c, label in zip(CONDITIONS, labels, strict=True)
    ]


def legend_line(**style) -> Line2D:
    """A legend entry: a line with no data, drawn in `style` (color, linestyle, marker, label...)."""
    from matplotlib.lines import Line2D

    return Line2D([], [], **style)


def task_colours(tasks: Sequence[str]) -> dict[str, str]:
    return {task: TASK_COLOURS[i % len(TASK_COLOURS)] for i, task in enumerate(tasks)}


def _desaturate(colour: str, amount: float = 0.55) -> tuple:
    from matplotlib.colors import to_rgb

    rgb = np.array(to_rgb(colour))
    return tuple(rgb + (1.0 - rgb) * amount)


def new_figure(**kwargs) -> Figure:
    """A `Figure(**kwargs)` with its own Agg canvas, outside pyplot: no backend is switched and
    nothing global holds it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float], **kwargs):
    """`pyplot.subplots` on a `new_figure`: (figure, axes)."""
    fig = new_figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


def save_figure(fig: Figure, path: PathLike) -> Path:
    """Save `fig` at `path` in the format of its extension (png, pdf, svg...), atomically: to
    `<stem>.tmp<ext>` beside it, then renamed, so no half-written figure is ever at `path`."""
    path = Path(path)
    fmt = path.suffix[1:].lower()
    if not fmt:
        raise ValueError(f"{path}: a figure path needs an extension (.png or .pdf)")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp{path.suffix}")
    try:
        fig.savefig(tmp, format=fmt, dpi=DPI, bbox_inches="tight", metadata=_REPRODUCIBLE.get(fmt))
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def save_run_figure(fig: Figure, out: PathLike, stem: str, fmt: str) -> str:
    """Save `fig` as `<out>/figures/<stem>.<fmt>` (fmt: a run's `figures.format`, png | pdf);
    returns that path relative to the run directory `out` (what report.md links)."""
    path = save_figure(fig, Path(out) / "figures" / f"{stem}.{fmt}")
    return str(path.relative_to(out))


def run_figure_recorder(
    out: PathLike, fmt: str, made: list[tuple[str, str]]
) -> Callable[[str, str, Figure], None]:
    """`record(caption, stem, figure)`: save the figure with `save_run_figure` and append
    (caption, its path relative to the run directory) to `made`, the report's list."""

    def record(caption: str, stem: str, figure: Figure) -> None:
        made.append((caption, save_run_figure(figure, out, stem, fmt)))

    return record


def _finish(fig: Figure, path: PathLike | None) -> Figure:
    """`fig`, saved at `path` first when one is given."""
    if path is not None:
        save_figure(fig, path)
    return fig


def loss_curves(
    replication: dict,
    tasks: Sequence[str],
    path: PathLike | None = None,
    *,
    key: str = "test_loss",
    ylabel: str = "test loss (mean per output unit)",
) -> Figure:
    """One panel per task: its test curve over all epochs, solid = with rehearsal, dashed =
    without; each epoch's segment is coloured by the task in training; grey boxes mark the
    epochs where the panel's task trains on its own data."""
    schedule = [Exposure(e["task"], e["epochs"]) for e in replication["schedule"]]
    spans = exposure_spans(schedule)
    colours = task_colours(tasks)
    curves = {c: np.asarray(replication[key][c], dtype=float) for c in CONDITIONS}
    fig, axes = subplots(len(tasks), 1, figsize=(7.5, 2.2 * len(tasks)), sharex=True, squeeze=False)
    epochs = np.arange(1, curves[CONDITIONS[0]].shape[0] + 1)
    for j, (task, ax) in enumerate(zip(tasks, axes[:, 0], strict=True)):
        for trained, start, stop in spans:
            if trained == task:
                ax.axvspan(start + 0.5, stop + 0.5, color="0.88", zorder=0)
        for condition, style in LINE_STYLES.items():
            y = curves[condition][:, j]
            for trained, start, stop in spans:
                lo = max(start - 1, 0)  # join each exposure's segment to the previous epoch
                ax.plot(epochs[lo:stop], y[lo:stop], style, color=colours[trained], linewidth=1.6)
        ax.set_title(task, loc="left", fontsize=10)
        ax.set_ylabel(ylabel if j == len(tasks) // 2 else "")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("epoch")
    handles = [legend_line(color=colours[t], label=f"training {t}") for t in tasks]
    handles += condition_handles()
    fig.legend(
        handles=handles,
        loc="upper center",
        ncol=3,
        fontsize=8,
        bbox_to_anchor=(0.5, 1.02 + 0.02 * (len(tasks) > 3)),
    )
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _finish(fig, path)


def percent_bars(
    summary: dict, tasks: Sequence[str], path: PathLike | None = None, *, what: str = "loss"
) -> Figure:
    """Left: percent of total integrated `what` per task, with (saturated) and without
    (desaturated) rehearsal, SEM error bars. Right: paired difference (with - without) with its
    95% CI; a CI that excludes 0 is a significant difference."""
    colours = task_colours(tasks)
    fig, (left, right) = subplots(1, 2, figsize=(9, 3.2))
    x = np.arange(len(tasks))
    width = 0.38
    for offset, condition, shade in zip(
        (-width / 2, width / 2), CONDITIONS, (False, True), strict=True
    ):
        means = [as_number(summary[t][condition]["mean"]) * 100 for t in tasks]
        sems = [as_number(summary[t][condition]["sem"]) * 100 for t in tasks]
        face = [_desaturate(colours[t]) if shade else colours[t] for t in tasks]
        left.bar(
            x + offset,
            means,
            width,
            yerr=np.nan_to_num(sems),
            color=face,
            capsize=3,
            edgecolor="k",
            linewidth=0.5,
        )
    left.axhline(50, color="k", linewidth=0.6, linestyle=":")
    left.set_xticks(x, tasks, rotation=20)
    left.set_ylabel(f"% of total integrated {what}")
    left.set_title("with (saturated) vs without (pale)", fontsize=9)
    diffs = [as_number(summary[t]["paired_diff"]["mean"]) * 100 for t in tasks]
    ci = np.array([_nums(summary[t]["paired_diff"]["ci95"]) for t in tasks]).reshape(-1, 2) * 100
    lower = np.nan_to_num(np.array(diffs) - ci[:, 0])
    upper = np.nan_to_num(ci[:, 1] - np.array(diffs))
    for i, t in enumerate(tasks):
        right.errorbar(
            i, diffs[i], yerr=[[lower[i]], [upper[i]]], fmt="o", color=colours[t], capsize=4
        )
    right.axhline(0, color="k", linewidth=0.8)
    right.set_xticks(x, tasks, rotation=20)
    right.set_ylabel("paired difference (pp), 95% CI")
    right.set_title("with - without rehearsal", fontsize=9)
    fig.tight_layout()
    return _finish(fig, path)


def decomposition_plot(
    decompositions: dict, tasks: Sequence[str], path: PathLike | None = None
) -> Figure:
    """Supplement 2: paired differences (with - without, 95% CI) of percent loss integrated over
    each window: total, transfer, preservation, reconsolidation."""
    names = list(decompositions)
    colours = task_colours(tasks)
    fig, axes = subplots(1, len(names), figsize=(3.0 * len(names), 3.0), sharey=True, squeeze=False)
    for ax, name in zip(axes[0], names, strict=True):
        for i, t in enumerate(tasks):
            d = decompositions[name][t]["paired_diff"]
            mean = as_number(d["mean"]) * 100
            lo, hi = (_nums(d["ci95"]) * 100).tolist()
            if np.isfinite(mean):
                ax.errorbar(
                    i,
                    mean,
                    yerr=[[np.nan_to_num(mean - lo)], [np.nan_to_num(hi - mean)]],
                    fmt="o",
                    color=colours[t],
                    capsize=3,
                )
        ax.axhline(0, color="k", linewidth=0.8)
        ax.set_title(name, fontsize=10)
        ax.set_xticks(range(len(tasks)), tasks, rotation=60, fontsize=7)
    axes[0, 0].set_ylabel("paired difference (pp), 95% CI")
    fig.tight_layout()
    return _finish(fig, path)


def reconstruction_grid(
    without: np.ndarray,
    with_: np.ndarray,
    real: np.ndarray,
    path: PathLike | None = None,
    *,
    title: str = "",
) -> Figure:
    """Rows = time steps; left block = M's one-step predictions decoded by V after each exposure
    without rehearsal, middle block = with, far right column = the real frames.
    without, with_: (E, T, 64, 64, 3) uint8; real: (T, 64, 64, 3) uint8."""
    exposures, steps = without.shape[:2]
    gap = np.full((steps, 64, 8, 3), 255, np.uint8)

    def block(frames: np.ndarray) -> np.ndarray:  # (E, T, h, w, 3) -> (T*h, E*w, 3)
        return np.concatenate(
            [np.concatenate(list(frames[e]), axis=0) for e in range(frames.shape[0])], axis=1
        )

    image = np.concatenate(
        [
            block(without),
            np.concatenate(list(gap), axis=0),
            block(with_),
            np.concatenate(list(gap), axis=0),
            np.concatenate(list(real), axis=0),
        ],
        axis=1,
    )
    fig, ax = subplots(figsize=(image.shape[1] / 64 * 0.7, image.shape[0] / 64 * 0.7))
    ax.imshow(image, interpolation="nearest")
    ax.set_xticks(
        [32 + 64 * e for e in range(exposures)]
        + [64 * exposures + 8 + 32 + 64 * e for e in range(exposures)]
        + [2 * 64 * exposures + 16 + 32],
        [str(e + 1) for e in range(exposures)] * 2 + ["real"],
        fontsize=7,
    )
    ax.set_yticks(
        [32 + 64 * t for t in range(steps)], [str(t + 1) for t in range(steps)], fontsize=7
    )
    ax.set_xlabel("exposure (left: without rehearsal, middle: with rehearsal)")
    ax.set_ylabel("time step")
    if title:
        ax.set_title(title, fontsize=9)
    return _finish(fig, path)


def reward_curves(
    replication: dict,
    tasks: Sequence[str],
    path: PathLike | None = None,
    *,
    frames_per_exposure: int,
    field: str = "median_raw_score",
    ylabel: str = "median episode score",
) -> Figure:
    """C's reward over the run for one replication: one panel per task, the median reward of
    each window of its exposures at the window's position in the run's C frames (exposures
    side by side), solid line and filled markers = with rehearsal, dashed and open markers =
    without; grey boxes mark the task's exposures. Windows in which no episode ended are gaps."""
    colours = task_colours(tasks)
    n_exposures = len(replication["schedule"])
    fig, axes = subplots(len(tasks), 1, figsize=(7.5, 2.2 * len(tasks)), sharex=True, squeeze=False)
    for task, ax in zip(tasks, axes[:, 0], strict=True):
        _shade_task_exposures(ax, replication["schedule"], task, frames_per_exposure)
        _plot_task_rewards(
            ax, replication["reward"], task, colours[task], frames_per_exposure, field
        )
        ax.set_title(task, loc="left", fontsize=10)
        ax.set_ylabel(ylabel, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(f"C frames over the run ({n_exposures} exposures)")
    axes[-1, 0].ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
    fig.legend(
        handles=_reward_handles(),
        loc="upper center",
        ncol=2,
        fontsize=8,
        bbox_to_anchor=(0.5, 1.02),
    )
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return _finish(fig, path)


def _shade_task_exposures(
    ax, schedule: Sequence[dict], task: str, frames_per_exposure: int
) -> None:
    """Grey boxes over the C frames of `task`'s exposures."""
    for exposure, entry in enumerate(schedule):
        if entry["task"] == task:
            ax.axvspan(
                exposure * frames_per_exposure,
                (exposure + 1) * frames_per_exposure,
                color="0.88",
                zorder=0,
            )


def _plot_task_rewards(
    ax, reward: dict, task: str, colour: str, frames_per_exposure: int, field: str
) -> None:
    """`task`'s windowed reward in each condition, at each window's end in the run's C frames:
    filled markers with rehearsal, open ones without."""
    faces = dict(zip(CONDITIONS, (colour, "white"), strict=True))
    for condition, style in LINE_STYLES.items():
        for exposure, entry in enumerate(reward[condition]):
            if entry["task"] != task:
                continue
            x = exposure * frames_per_exposure + np.asarray(entry["end_frame"], float)
            y = np.asarray(entry[field], float)
            ax.plot(
                x,
                y,
                style,
                marker="o",
                markersize=5,
                markerfacecolor=faces[condition],
                color=colour,
                linewidth=1.6,
            )


def _reward_handles() -> list[Line2D]:
    """Legend entries of `reward_curves`: filled markers with rehearsal, open ones without."""
    return [
        legend_line(color="k", linestyle="-", marker="o", label="with rehearsal (distillation)"),
        legend_line(
            color="k",
            linestyle="--",
            marker="o",
            markerfacecolor="white",
            label="without rehearsal",
        ),
    ]
