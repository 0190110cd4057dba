"""The supplementary experiments' analysis and figures (SPEC §8), after the continual M loop.

Both supplements run the main experiment's stages with their own config (`experiments/supp1.py`,
`experiments/supp2.py`: V on 13 games, M only, early stopping within exposures). What differs
is read off the finished run directory and the loop's programs:

- Supplement 1 (replication 0, the six games in sequence): a KNN classifier fitted on V's μ of
  test frames labelled by game assigns a game to `analysis.pseudo_samples` simulated z's of every
  iteration after the first. Those are drawn from the very rollouts the `with_rehearsal` member
  rehearsed on (the pool is regenerated from M*'s saved parameters with the same key; with
  `on_demand` generation, the pool of the iteration's first epoch). Then: the
  label-proportion heatmap, a UMAP of the test latents with each iteration's pseudo-samples
  projected into it, the loss-increase analysis (a task's share of an iteration's pseudo-samples
  against its test-loss increase in that iteration, Spearman's r with a 95% CI) and the loss
  after each task. The correlation follows the paper: the increase normalised by the task's
  minimum, "the loss after initial training within a given task" (percent_increase); the raw
  increase's correlation is kept beside it. The labeller's accuracy is measured on held-out
  test latents (`analysis.knn_holdout_accuracy` on the labeller's own sample: fitted on 75%,
  scored on the other 25%).
- Both: the test-loss curves with one panel per game, the percent-loss bars and the four
  paired-difference plots (total, transfer, preservation, reconsolidation; `metrics.json` holds
  them as summary.percent_loss and summary.decompositions).

Every figure is written in `config.figures.format` (png | pdf) under `<run>/figures/`.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from wmjax.analysis import plots, plots_supp
from wmjax.analysis import supp_stats as analysis
from wmjax.config import ExperimentConfig
from wmjax.continual import LoopPrograms, param_template, pseudo_samples
from wmjax.continual.schedule import Exposure, exposure_spans, schedules_for
from wmjax.data.latents import Latents, load_latents
from wmjax.infra.checkpoint import restore_checkpoint
from wmjax.infra.rng import Domain, Supp1Stream, named_entropy, named_rng

PAPER_SPEARMAN = {"r": -0.58, "p": 0.02}
"""Supplement 1's loss-increase correlation as the paper reports it."""

Figures = list[tuple[str, str]]

KNN_HOLDOUT_FRACTION = 0.25
"""Share of the sampled test latents held out to score the KNN labeller (`Supp1Stream.KNN_HOLDOUT`)."""


def check_dependencies() -> None:
    """Fail before any work when supp1's analysis libraries are missing (MissingAnalysisDeps)."""
    for module in ("sklearn.neighbors", "scipy.stats", "umap"):
        analysis._require(module)


def _sample_test_latents(
    latents: dict[str, Latents], tasks: list[str], per_task: int, seed: list[int]
) -> tuple[np.ndarray, np.ndarray]:
    """Up to `per_task` test-frame μ's of every task (a fixed draw) and their task indices."""
    rng = np.random.default_rng(seed)
    xs, ys = [], []
    for j, task in enumerate(tasks):
        mu = latents[task].mu
        pick = np.sort(rng.choice(len(mu), min(per_task, len(mu)), replace=False))
        xs.append(mu[pick].astype(np.float32))
        ys.append(np.full(len(pick), j, np.int64))
    return np.concatenate(xs), np.concatenate(ys)


def _pseudo_z(pool: Any, n: int, rng: np.random.Generator) -> np.ndarray:
    """Up to `n` valid (unmasked) simulated z's of a pool, drawn uniformly."""
    z = np.asarray(pool.z, np.float32)[np.asarray(pool.mask) > 0]
    return z[np.sort(rng.choice(len(z), min(n, len(z)), replace=False))]


def supp1_analysis(
    config: ExperimentConfig,
    out: Path,
    programs: LoopPrograms,
    metrics: dict,
    log: Callable[[str], None] = print,
) -> tuple[dict, Figures]:
    """Supplement 1's labelling, loss-increase analysis and figures; returns the `supp1` entry
    of metrics.json and the (caption, relative path) figures."""
    tasks = list(config.tasks)
    settings = config.analysis
    schedule = schedules_for(config)[0]
    replication = metrics["replications"][0]
    test = {t: load_latents(out / "latents", t, "test") for t in tasks}
    x_test, y_test = _sample_test_latents(
        test,
        tasks,
        settings.samples_per_task,
        named_entropy(config.seed, Domain.SUPP1, Supp1Stream.TEST_LATENTS),
    )
    classifier = analysis.fit_knn(x_test, y_test, settings.knn_neighbors)
    accuracy = analysis.knn_holdout_accuracy(
        x_test,
        y_test,
        n_neighbors=settings.knn_neighbors,
        holdout_fraction=KNN_HOLDOUT_FRACTION,
        seed=named_entropy(config.seed, Domain.SUPP1, Supp1Stream.KNN_HOLDOUT),
    )
    log(
        f"[supp1] KNN labeller: held-out accuracy {accuracy['accuracy']:.3f} on "
        f"{accuracy['n_scored']} test latents (chance {accuracy['chance']:.3f})"
    )

    template = param_template(programs)
    rng = named_rng(config.seed, Domain.SUPP1, Supp1Stream.PSEUDO_SAMPLES)
    labels: list[np.ndarray | None] = [None]
    pseudo: list[np.ndarray] = []
    for exposure in range(1, len(schedule)):
        restored = restore_checkpoint(
            out / "exposure_params" / "with_rehearsal", template, step=exposure - 1
        )
        if restored is None:
            raise RuntimeError(f"M*'s parameters of iteration {exposure} are missing in {out}")
        pool = pseudo_samples(programs, restored[1], 0, exposure)
        z = _pseudo_z(pool, settings.pseudo_samples, rng)
        pseudo.append(z)
        labels.append(analysis.knn_label(classifier, z))
    proportions = analysis.proportion_table(labels, len(tasks))

    ends = [stop - 1 for _, _, stop in exposure_spans(schedule)]
    after = {
        c: analysis.losses_after_each_task(np.asarray(replication["test_loss"][c], float), ends)
        for c in ("with_rehearsal", "without_rehearsal")
    }
    order = [tasks.index(e.task) for e in schedule]
    table = analysis.loss_increase_table(after["with_rehearsal"], proportions, order)
    correlation = analysis.spearman_with_ci(
        table["share"], table["percent_increase"], PAPER_SPEARMAN["r"]
    )
    correlation_raw = analysis.spearman_with_ci(
        table["share"], table["loss_increase"], PAPER_SPEARMAN["r"]
    )
    for name, result in (("normalised", correlation), ("raw", correlation_raw)):
        lo, hi = result["ci95"]
        log(
            f"[supp1] Spearman r(share of pseudo-samples, {name} loss increase) = "
            f"{result['r']:.2f} [{lo:.2f}, {hi:.2f}], p = {result['p']:.3f}, n = {result['n']} "
            f"(paper: r = -0.58, p = 0.02)"
        )
    rise = {c: analysis.rise_after_training(a, order) for c, a in after.items()}

    reducer, embedding = analysis.umap_embed(
        x_test,
        seed=config.seed,
        n_neighbors=settings.umap_neighbors,
        min_dist=settings.umap_min_dist,
    )
    shown = [z[: settings.umap_points] for z in pseudo]
    projected = [analysis.umap_project(reducer, z) for z in shown]

    iterations = [f"iter {k + 1}: {schedule[k].task}" for k in range(1, len(schedule))]
    made: Figures = []
    add = plots.run_figure_recorder(out, config.figures.format, made)

    add(
        "Supplement 1: KNN labels of the pseudo-samples per iteration (share of each game; cells below 0.004 white)",
        "supp1_label_heatmap",
        plots_supp.label_heatmap(
            proportions[1:],
            tasks,
            trained_tasks=[e.task for e in schedule[1:]],
            iterations=list(range(2, len(schedule) + 1)),
        ),
    )
    add(
        "Supplement 1: UMAP of V's test latents by game, and each iteration's pseudo-samples projected into it",
        "supp1_umap",
        plots_supp.umap_figure(
            embedding,
            y_test,
            tasks,
            projected,
            pseudo_labels=[lab[: settings.umap_points] for lab in labels[1:]],
            titles=iterations,
        ),
    )
    add(
        "Supplement 1: a task's share of an iteration's pseudo-samples against its test-loss increase in that iteration, in % of the task's minimum (its loss after its own training)",
        "supp1_loss_increase",
        plots_supp.loss_increase_scatter(
            table,
            correlation,
            tasks,
            key="percent_increase",
        ),
    )
    add(
        "Supplement 1: test loss after each task, % change from the task's own minimum (solid: with rehearsal, dashed: without)",
        "supp1_loss_after_each_task",
        plots_supp.loss_after_each_task(
            after["with_rehearsal"],
            after["without_rehearsal"],
            tasks,
            order,
        ),
    )
    entry = {
        "games": tasks,
        "iterations": [e.task for e in schedule],
        "label_proportions": proportions[1:].tolist(),
        "loss_increase": {k: np.asarray(v).tolist() for k, v in table.items()},
        "spearman": correlation,
        "spearman_raw": correlation_raw,
        "spearman_ci_method": "Fisher z with Fieller's variance 1.06 / (n - 3)",
        "paper_spearman": PAPER_SPEARMAN,
        "loss_after_each_iteration": {c: a.tolist() for c, a in after.items()},
        "rise_after_training": {
            "iteration": rise["with_rehearsal"]["iteration"].tolist(),
            "task": rise["with_rehearsal"]["task"].tolist(),
            **{c: r["percent_rise"].tolist() for c, r in rise.items()},
        },
        "knn": {
            "train_points": len(y_test),
            "pseudo_samples_per_iteration": settings.pseudo_samples,
            "pseudo_samples_labelled": [len(z) for z in pseudo],
            "heldout": {**accuracy, "holdout_fraction": KNN_HOLDOUT_FRACTION},
        },
    }
    return entry, made


def supp_figures(config: ExperimentConfig, out: Path, metrics: dict) -> Figures:
    """Both supplements: loss curves with one panel per game (every replication), percent-loss
    bars and the four paired-difference plots."""
    tasks = list(config.tasks)
    made: Figures = []
    add = plots.run_figure_recorder(out, config.figures.format, made)

    for r, replication in enumerate(metrics["replications"]):
        schedule = [Exposure(e["task"], e["epochs"]) for e in replication["schedule"]]
        add(
            f"Test loss of M per game, replication {r} (solid: with rehearsal, dashed: without; shaded: the game trains)",
            f"task_panels_rep{r}",
            plots_supp.task_panels(
                np.asarray(replication["test_loss"]["with_rehearsal"], float),
                np.asarray(replication["test_loss"]["without_rehearsal"], float),
                tasks,
                exposure_spans(schedule),
            ),
        )
    summary = metrics["summary"]
    add(
        "Percent of total integrated test loss (mean ± SEM) and the paired difference with its 95% CI",
        "percent_loss",
        plots.percent_bars(summary["percent_loss"], tasks),
    )
    windows = {"total": summary["percent_loss"], **summary["decompositions"]}
    add(
        "Paired differences (with - without, 95% CI) of percent loss: total, transfer, preservation, reconsolidation",
        "decompositions",
        plots.decomposition_plot(windows, tasks),
    )
    return made
