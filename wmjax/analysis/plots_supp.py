"""Figures of the supplementary experiments (design §8): the heatmap of pseudo-sample
label proportions per iteration, the UMAP of V's latent space with each iteration's
pseudo-samples, the share-vs-loss-increase scatter with its Spearman correlation, the loss after
each task as percent change from the task's minimum (Exp 1), and the per-task loss panels of
Exp 2. Every function takes numpy arrays or the dicts of `wmjax.analysis.supp_stats` and an optional path,
and returns the matplotlib `Figure`, saved at the path (format from its extension) when given
one, made outside pyplot as in `wmjax.analysis.plots`; nothing here trains or evaluates. Shapes as in
`wmjax.analysis.supp_stats`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

from wmjax.analysis.plots import (
    PathLike,
    _finish,
    condition_handles,
    legend_line,
    new_figure,
    subplots,
    task_colours,
)
from wmjax.analysis.supp_stats import percent_from_initial

if TYPE_CHECKING:  # matplotlib is imported where a figure is made (`wmjax.analysis.plots`)
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

GREY = "0.82"


def _game_colours(games: Sequence[str]) -> list[str]:
    colours = task_colours(games)
    return [colours[g] for g in games]


def label_heatmap(
    proportions: np.ndarray,
    games: Sequence[str],
    path: PathLike | None = None,
    *,
    trained_tasks: Sequence[str] | None = None,
    iterations: Sequence[int] | None = None,
    threshold: float = 0.004,
) -> Figure:
    """Rows = iterations, columns = KNN classes (games), cell colour = the share of that
    iteration's pseudo-samples labelled with the game; cells below `threshold` (or NaN) are left
    white. Shares are written in the cells when there are at most 13 columns.
    proportions: (R, C), rows summing to 1, e.g. rows 1..I-1 of the iteration-indexed table of
    `analysis.proportion_table`; games: (C,) names; trained_tasks: (R,) name of the task
    trained in each row's iteration (added to the row labels); iterations: (R,) iteration number
    of each row, default 1..R."""
    proportions = np.asarray(proportions, dtype=float)
    rows, columns = proportions.shape
    if len(games) != columns:
        raise ValueError(f"{columns} columns but {len(games)} games")
    iterations = list(range(1, rows + 1)) if iterations is None else list(iterations)
    labels = [f"iter {k}" for k in iterations]
    if trained_tasks is not None:
        labels = [f"{label} ({t})" for label, t in zip(labels, trained_tasks, strict=True)]
    masked = np.ma.masked_where(~np.isfinite(proportions) | (proportions < threshold), proportions)
    import matplotlib

    cmap = matplotlib.colormaps["viridis"].with_extremes(bad="white")

    fig, ax = subplots(figsize=(max(4.0, 0.62 * columns + 2.5), max(2.0, 0.5 * rows + 1.4)))
    image = ax.imshow(masked, cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
    if columns <= 13:
        for r in range(rows):
            for c in range(columns):
                if not np.ma.getmaskarray(masked)[r, c]:
                    value = proportions[r, c]
                    ax.text(
                        c,
                        r,
                        f"{value:.2f}",
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="white" if value < 0.6 else "black",
                    )
    ax.set_xticks(range(columns), list(games), rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(rows), labels, fontsize=8)
    ax.set_xlabel("KNN label of pseudo-samples (game)")
    ax.set_ylabel("iteration (task in training)" if trained_tasks is not None else "iteration")
    fig.colorbar(image, ax=ax, label="share of pseudo-samples", fraction=0.04, pad=0.02)
    ax.set_title(f"white: share < {threshold:g}", fontsize=8, loc="right")
    fig.tight_layout()
    return _finish(fig, path)


def umap_figure(
    test_embedding: np.ndarray,
    test_labels: np.ndarray,
    games: Sequence[str],
    pseudo_embeddings: Sequence[np.ndarray],
    path: PathLike | None = None,
    *,
    pseudo_labels: Sequence[np.ndarray] | None = None,
    titles: Sequence[str] | None = None,
) -> Figure:
    """Left: the UMAP of test latents, coloured by game. Right: one small panel per iteration,
    the test latents in light grey and that iteration's pseudo-samples on top, coloured by their
    KNN label when `pseudo_labels` is given, else black.
    test_embedding: (N, 2); test_labels: (N,) int index into games; pseudo_embeddings: one
    (M_i, 2) per iteration; pseudo_labels: one (M_i,) int per iteration; titles: one per panel
    (default "iter 1", "iter 2", ...)."""
    test_embedding = np.asarray(test_embedding, dtype=float)
    test_labels = np.asarray(test_labels)
    colours = np.array(_game_colours(games))
    n_panels = len(pseudo_embeddings)
    if pseudo_labels is not None and len(pseudo_labels) != n_panels:
        raise ValueError(f"{n_panels} pseudo-sample panels but {len(pseudo_labels)} label sets")
    titles = [f"iter {i + 1}" for i in range(n_panels)] if titles is None else list(titles)
    small_columns = math.ceil(n_panels / 2)
    point = max(0.5, min(6.0, 3000.0 / max(len(test_embedding), 1)))

    fig = new_figure(figsize=(5.0 + 2.4 * small_columns, 5.0))
    grid = fig.add_gridspec(2, 2 + small_columns)
    main = fig.add_subplot(grid[:, :2])
    for g, game in enumerate(games):
        here = test_labels == g
        if here.any():
            main.scatter(
                *test_embedding[here].T, s=point, color=colours[g], label=game, rasterized=True
            )
    main.set_title("test latents (UMAP)", fontsize=10)
    main.set_xlabel("UMAP 1")
    main.set_ylabel("UMAP 2")
    main.legend(fontsize=7, markerscale=max(1.0, 4.0 / point), loc="best", framealpha=0.8)

    for i, pseudo in enumerate(pseudo_embeddings):
        row, column = divmod(i, small_columns)  # row-major: iterations read left to right
        ax = fig.add_subplot(grid[row, 2 + column], sharex=main, sharey=main)
        ax.scatter(*test_embedding.T, s=point, color=GREY, rasterized=True)
        pseudo = np.asarray(pseudo, dtype=float).reshape(-1, 2)
        colour = "k" if pseudo_labels is None else colours[np.asarray(pseudo_labels[i], int)]
        ax.scatter(*pseudo.T, s=max(1.0, point), c=colour, rasterized=True)
        ax.set_title(titles[i], fontsize=9)
        ax.tick_params(labelsize=7, labelleft=False, labelbottom=False)
    fig.tight_layout()
    return _finish(fig, path)


def loss_increase_scatter(
    table: dict,
    spearman_result: dict,
    games: Sequence[str],
    path: PathLike | None = None,
    *,
    key: str = "loss_increase",
) -> Figure:
    """Each point is a (iteration, earlier task): the share of that iteration's pseudo-samples
    labelled with the task (percent) against the task's loss increase during the iteration
    (`key`: "loss_increase" or "percent_increase"), coloured by task; the title gives the
    Spearman r, p and n. table: the dict of `analysis.loss_increase_table` (task = index into
    games); spearman_result: the dict of `analysis.spearman`."""
    colours = _game_colours(games)
    tasks = np.asarray(table["task"], int)
    share = 100.0 * np.asarray(table["share"], dtype=float)
    increase = np.asarray(table[key], dtype=float)
    fig, ax = subplots(figsize=(5.0, 3.8))
    for j in np.unique(tasks):
        here = tasks == j
        ax.scatter(share[here], increase[here], color=colours[j], label=games[j], s=28)
    ax.axhline(0, color="k", linewidth=0.6)
    ax.set_xlabel("share of the iteration's pseudo-samples (%)")
    ax.set_ylabel("loss increase in the iteration" + (" (%)" if "percent" in key else ""))
    r, p, n = (spearman_result[k] for k in ("r", "p", "n"))
    r, p = (np.nan if v is None else v for v in (r, p))  # null in metrics.json: undefined
    ax.set_title(f"Spearman r = {r:.2f}, p = {p:.3g} (n = {n})", fontsize=10)
    ax.legend(fontsize=7, title="task", title_fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return _finish(fig, path)


def loss_after_each_task(
    after_with: np.ndarray,
    after_without: np.ndarray,
    games: Sequence[str],
    trained_order: Sequence[int],
    path: PathLike | None = None,
    *,
    linthresh: float = 1.0,
) -> Figure:
    """Exp 1: the test loss of each task at the end of each iteration, as percent change from
    the task's loss after its initial training (`analysis.percent_from_initial`: the paper's
    "loss after initial training within a given task", the normalisation supplement 1's
    statistics use), solid = with rehearsal, dashed = without. A task's curve starts at the
    iteration it is first trained, at 0; earlier iterations are not drawn. The y axis is
    symmetric-log with a linear range of +-`linthresh` percent around 0.
    after_with, after_without: (I, K) from `analysis.losses_after_each_task` (K = len(games));
    trained_order: (I,) index into games of the task trained at each iteration."""
    colours = _game_colours(games)
    order = [int(t) for t in trained_order]
    after = {"with": np.asarray(after_with, float), "without": np.asarray(after_without, float)}
    n_iterations = after["with"].shape[0]
    if len(order) != n_iterations:
        raise ValueError(f"{n_iterations} iterations but {len(order)} trained tasks")
    fig, ax = subplots(figsize=(max(4.5, 0.9 * n_iterations + 1.5), 3.8))
    x = np.arange(n_iterations)
    for j in dict.fromkeys(order):
        first = order.index(j)
        for condition, style in (("with", "-"), ("without", "--")):
            y = percent_from_initial(after[condition][first:, j])
            ax.plot(x[first:], y, style, marker="o", markersize=3, color=colours[j], linewidth=1.5)
    ax.set_yscale("symlog", linthresh=linthresh)
    ax.set_xticks(x, [f"{k}: {games[t]}" for k, t in enumerate(order)], rotation=45, ha="right")
    ax.tick_params(labelsize=8)
    ax.set_xlabel("after training task")
    ax.set_ylabel("% change from the loss after the task's training")
    handles = [legend_line(color=colours[j], label=games[j]) for j in dict.fromkeys(order)]
    handles += condition_handles()
    ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    return _finish(fig, path)


def task_panels(
    curves_with: np.ndarray,
    curves_without: np.ndarray,
    games: Sequence[str],
    spans: Sequence[tuple[str | int, int, int]],
    path: PathLike | None = None,
    *,
    columns: int = 4,
    ylabel: str = "test loss",
) -> Figure:
    """Exp 2: one panel per game (a grid of `columns` columns), its test loss over all epochs,
    solid = with rehearsal, dashed = without, each exposure's segment coloured by the task in
    training, grey boxes where the panel's game trains on its own data.
    curves_with, curves_without: (E, K), row e = loss after epoch e + 1 (K = len(games));
    spans: (task, first epoch, end epoch) per exposure, epochs counted from 0 over the run with
    an exclusive end, as `schedule.exposure_spans` gives; task is a game name or an index."""
    colours = _game_colours(games)
    curves = {"-": np.asarray(curves_with, float), "--": np.asarray(curves_without, float)}
    spans = [(t if isinstance(t, str) else games[int(t)], a, b) for t, a, b in spans]
    colour_of = dict(zip(games, colours, strict=True))
    rows = math.ceil(len(games) / columns)
    fig, axes = subplots(
        rows, columns, figsize=(3.2 * columns, 2.3 * rows), sharex=True, squeeze=False
    )
    for j, game in enumerate(games):
        ax = axes[j // columns, j % columns]
        _game_panel(ax, curves, j, game, spans, colour_of)
        if j + columns >= len(games):  # nothing below: this panel carries the epoch axis
            ax.set_xlabel("epoch", fontsize=8)
            ax.xaxis.set_tick_params(labelbottom=True)
        if j % columns == 0:
            ax.set_ylabel(ylabel, fontsize=8)
    for j in range(len(games), rows * columns):
        axes[j // columns, j % columns].axis("off")
    handles = [
        legend_line(color=c, label=f"training {g}") for g, c in zip(games, colours, strict=True)
    ]
    _legend_above(fig, handles + condition_handles())
    return _finish(fig, path)


def _game_panel(
    ax,
    curves: dict[str, np.ndarray],
    j: int,
    game: str,
    spans: Sequence[tuple[str, int, int]],
    colour_of: dict[str, str],
) -> None:
    """Game `j`'s panel of `task_panels`: its loss curve per line style, each exposure's segment
    coloured by the game in training, grey boxes where the game itself trains."""
    epochs = np.arange(1, curves["-"].shape[0] + 1)
    for trained, start, stop in spans:
        if trained == game:
            ax.axvspan(start + 0.5, stop + 0.5, color="0.88", zorder=0)
    for style, curve in curves.items():
        for trained, start, stop in spans:
            lo = max(start - 1, 0)  # join each exposure's segment to the previous epoch
            ax.plot(
                epochs[lo:stop],
                curve[lo:stop, j],
                style,
                color=colour_of[trained],
                linewidth=1.3,
            )
    ax.set_title(game, fontsize=9, loc="left")
    ax.tick_params(labelsize=7)
    ax.grid(alpha=0.3)


def _legend_above(fig: Figure, handles: list[Line2D]) -> None:
    """A legend of up to 5 columns above the panels, and the layout leaving room for it."""
    legend_columns = min(5, len(handles))
    fig.legend(handles=handles, loc="upper center", ncol=legend_columns, fontsize=7)
    legend_inches = 0.2 + 0.17 * math.ceil(len(handles) / legend_columns)
    fig.tight_layout(rect=(0, 0, 1, 1 - legend_inches / fig.get_figheight()))
