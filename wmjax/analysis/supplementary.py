"""The supplementary experiments' analysis and figures (design §8), after the continual M loop.

Both supplements run the main experiment's stages with their own config (`experiments/supp1.py`,
`experiments/supp2.py`: V on 13 games, M only, early stopping within exposures). What differs
is read off the finished run directory and the loop's programs:

- Supplement 1 (the six games in sequence, every replication whose M* after each exposure the
  run kept, `analysis.exposure_params`): a KNN classifier fitted on V's μ of test frames
  labelled by game assigns a game to `analysis.pseudo_samples` simulated z's of every
  iteration after the first, per replication. Those are drawn from the very rollouts the `with_rehearsal` member
  rehearsed on (the pool is regenerated from M*'s saved parameters with the same key; with
  `on_demand` generation, the pool of the iteration's first epoch). Then: the
  label-proportion heatmap, a UMAP of the test latents with each iteration's pseudo-samples
  projected into it, the loss-increase analysis (a task's share of an iteration's pseudo-samples
  against its test-loss increase in that iteration, Spearman's r with a 95% CI) and the loss
  after each task. The correlation follows the paper: the increase normalised by the task's
  minimum, "the loss after initial training within a given task" (percent_increase); the raw
  increase's correlation is kept beside it. The labeller's accuracy is measured on held-out
  test latents (`analysis.knn_holdout_accuracy` on the labeller's own sample: fitted on the
  μ's of 75% of its rollouts, scored on z's sampled from V's posterior of the other 25%'s
  frames, as the labeller labels M's sampled z's; whole rollouts on one side). The figures and the `supp1` entry show the run's first
  replication; `over_replications` holds each replication's correlation and rise, pooled over
  the replications (Fisher's z for r, a Student-t CI for the rise), which the scorecard
  decides from: the points within one replication are not independent.
- Both: the test-loss curves with one panel per game, the percent-loss bars and the four
  paired-difference plots (total, transfer, preservation, reconsolidation; `metrics.json` holds
  them as summary.percent_loss and summary.decompositions).

Every figure is written in `config.figures.format` (png | pdf) under `<run>/figures/`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from wmjax.analysis import plots, plots_supp
from wmjax.analysis import supp_stats as analysis
from wmjax.analysis.claims import PAPER_SPEARMAN
from wmjax.analysis.metrics import mean_ci95
from wmjax.analysis.report import Figures
from wmjax.config import ExperimentConfig
from wmjax.continual import LoopPrograms, param_template, pseudo_samples
from wmjax.continual.results import exposure_params_dir
from wmjax.continual.schedule import CONDITIONS, Exposure, exposure_spans, schedules_for
from wmjax.data.latents import Latents, load_latents
from wmjax.infra.checkpoint import restore_checkpoint
from wmjax.infra.progress import Log
from wmjax.infra.rng import Domain, Supp1Stream, named_entropy, named_rng

KNN_HOLDOUT_FRACTION = 0.25
"""Share of the sampled test latents held out to score the KNN labeller (`Supp1Stream.KNN_HOLDOUT`)."""


def check_dependencies() -> None:
    """Fail before any work when supp1's analysis libraries are missing (MissingAnalysisDeps)."""
    for module in ("sklearn.neighbors", "scipy.stats", "umap"):
        analysis._require(module)


class _TestSample(NamedTuple):
    """Supplement 1's fixed draw of test frames: V's μ, a z sampled from V's posterior, the
    task and the rollout (unique over tasks) of each frame."""

    mu: np.ndarray
    z: np.ndarray
    task: np.ndarray
    rollout: np.ndarray


def _sample_test_latents(
    latents: dict[str, Latents], tasks: list[str], per_task: int, seed: list[int], z_seed: list[int]
) -> _TestSample:
    """Up to `per_task` test frames of every task (a fixed draw): their μ, a z ~ N(μ, σ²)
    (`z_seed`), task indices and rollouts."""
    rng, z_rng = np.random.default_rng(seed), np.random.default_rng(z_seed)
    parts: list[tuple] = []
    first_rollout = 0
    for j, task in enumerate(tasks):
        encoded = latents[task]
        mu = encoded.mu
        pick = np.sort(rng.choice(len(mu), min(per_task, len(mu)), replace=False))
        rollout = np.searchsorted(encoded.offsets, pick, side="right") - 1 + first_rollout
        first_rollout += len(encoded.offsets) - 1
        m = mu[pick].astype(np.float32)
        sigma = np.exp(0.5 * encoded.logvar[pick].astype(np.float32))
        z = m + sigma * z_rng.standard_normal(m.shape).astype(np.float32)
        parts.append((m, z, np.full(len(pick), j, np.int64), rollout.astype(np.int64)))
    return _TestSample(*(np.concatenate(column) for column in zip(*parts, strict=True)))


def _pseudo_z(pool: Any, n: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Up to `n` valid (unmasked) simulated z's of a pool (rollouts, T, L), drawn uniformly,
    and the number of rollouts they come from (the independent units: a rollout's steps are
    one draw of M*)."""
    valid = np.asarray(pool.mask) > 0
    z = np.asarray(pool.z, np.float32)[valid]
    rollout = np.nonzero(valid)[0]
    pick = np.sort(rng.choice(len(z), min(n, len(z)), replace=False))
    return z[pick], int(len(np.unique(rollout[pick])))


class _Labeller(NamedTuple):
    """Supplement 1's KNN labeller of the game in V's latent space."""

    x: np.ndarray
    """The sampled test latents it is fitted on, (N, L)."""
    y: np.ndarray
    """Their games' indices, (N,)."""
    classifier: Any
    accuracy: dict
    """`supp_stats.knn_holdout_accuracy` on the same sample."""


class _LossIncrease(NamedTuple):
    """Supplement 1's losses after each iteration and what is computed from them."""

    after: dict[str, np.ndarray]
    """Per condition, (I, K): each task's test loss at the end of each iteration."""
    order: list[int]
    """The task index trained at each iteration."""
    table: dict
    """`supp_stats.loss_increase_table` with rehearsal."""
    spearman: dict
    """Share against the increase normalised by the task's minimum (the paper's)."""
    spearman_raw: dict
    """Share against the raw increase."""
    rise: dict
    """Per condition, `supp_stats.rise_after_training`."""


def supp1_analysis(
    config: ExperimentConfig,
    out: Path,
    programs: LoopPrograms,
    metrics: dict,
    log: Log = print,
) -> tuple[dict, Figures]:
    """Supplement 1's labelling, loss-increase analysis and figures; returns the `supp1` entry
    of metrics.json and the (caption, relative path) figures."""
    tasks = list(config.tasks)
    schedules = schedules_for(config)
    labeller = _fit_labeller(config, out, tasks, log)
    analysed = []
    for position, r in enumerate(config.replication_ids):
        if position and not _has_exposure_params(out, r, len(schedules[r])):
            log(f"[supp1] replication {r}: no parameters after each exposure, not labelled")
            continue
        pseudo, rollouts, labels = _label_pseudo_samples(
            config, out, programs, r, len(schedules[r]), labeller.classifier
        )
        proportions = analysis.proportion_table(labels, len(tasks))
        losses = _loss_increase(
            metrics["replications"][position], schedules[r], tasks, proportions, log
        )
        analysed.append(_Replication(r, pseudo, rollouts, labels, proportions, losses))
    first = analysed[0]  # the figures show the run's first replication
    schedule = schedules[first.replication]
    made: Figures = []
    if config.figures.enabled:
        add = plots.run_figure_recorder(out, config.figures.format, made)
        _label_figures(
            add, config, schedule, labeller, first.pseudo, first.labels, first.proportions
        )
        _loss_figures(add, tasks, first.losses)
    entry = _supp1_entry(config, schedule, labeller, first)
    entry["over_replications"] = _over_replications(analysed)
    return entry, made


class _Replication(NamedTuple):
    """One replication's labelled pseudo-samples and loss-increase analysis."""

    replication: int
    pseudo: list[np.ndarray]
    rollouts: list[int]
    """Per iteration after the first, the rehearsal rollouts its labelled z's come from."""
    labels: list[np.ndarray | None]
    proportions: np.ndarray
    losses: _LossIncrease


def _has_exposure_params(out: Path, replication: int, n_exposures: int) -> bool:
    folder = exposure_params_dir(out, replication, CONDITIONS[0], "exposure_params")
    return all((folder / str(e)).exists() for e in range(n_exposures - 1))


def _over_replications(analysed: Sequence[_Replication]) -> dict:
    """The replication-level statistics the scorecard decides from: each replication's
    Spearman r (normalised and raw increase), pooled with Fisher's z over replications
    (`supp_stats.pooled_correlation`), and each replication's mean paired rise (with -
    without, pp), with its Student-t CI over replications."""
    rise = []
    for a in analysed:
        both = [np.asarray(a.losses.rise[c]["percent_rise"], float) for c in CONDITIONS]
        difference = both[0] - both[1]
        rise.append(float(np.nanmean(difference)) if np.isfinite(difference).any() else math.nan)
    return {
        "replications": [a.replication for a in analysed],
        "spearman": analysis.pooled_correlation([a.losses.spearman["r"] for a in analysed]),
        "spearman_raw": analysis.pooled_correlation([a.losses.spearman_raw["r"] for a in analysed]),
        "rise_difference": {**mean_ci95(rise), "per_replication": rise},
        "pseudo_rollouts_labelled": [a.rollouts for a in analysed],
    }


def _fit_labeller(config: ExperimentConfig, out: Path, tasks: list[str], log: Log) -> _Labeller:
    """A KNN classifier of the game, fitted on a fixed sample of V's test latents of every
    game, and its accuracy on held-out latents of that sample (logged): how far its labels of
    the pseudo-samples can be trusted."""
    settings = config.analysis
    test = {t: load_latents(out / "latents", t, "test") for t in tasks}
    sample = _sample_test_latents(
        test,
        tasks,
        settings.samples_per_task,
        named_entropy(config.seed, Domain.SUPP1, Supp1Stream.TEST_LATENTS),
        named_entropy(config.seed, Domain.SUPP1, Supp1Stream.KNN_SAMPLED_Z),
    )
    classifier = analysis.fit_knn(sample.mu, sample.task, settings.knn_neighbors)
    accuracy = analysis.knn_holdout_accuracy(
        sample.mu,
        sample.task,
        n_neighbors=settings.knn_neighbors,
        holdout_fraction=KNN_HOLDOUT_FRACTION,
        seed=named_entropy(config.seed, Domain.SUPP1, Supp1Stream.KNN_HOLDOUT),
        groups=sample.rollout,
        scored=sample.z,
    )
    log(
        f"[supp1] KNN labeller: held-out accuracy {accuracy['accuracy']:.3f} on "
        f"{accuracy['n_scored']} z sampled from V of held-out test rollouts (chance "
        f"{accuracy['chance']:.3f})"
    )
    return _Labeller(sample.mu, sample.task, classifier, accuracy)


def _label_pseudo_samples(
    config: ExperimentConfig,
    out: Path,
    programs: LoopPrograms,
    replication: int,
    n_iterations: int,
    classifier,
) -> tuple[list[np.ndarray], list[int], list[np.ndarray | None]]:
    """Each iteration's pseudo-samples after the first, drawn from the pool the with-rehearsal
    member of `replication` rehearsed on (regenerated from its M*'s saved parameters), the
    number of rollouts they come from, and their KNN labels; iteration 0 has no rehearsal, so
    its labels are None."""
    template = param_template(programs)
    rng = named_rng(config.seed, Domain.SUPP1, Supp1Stream.PSEUDO_SAMPLES, replication)
    labels: list[np.ndarray | None] = [None]
    pseudo: list[np.ndarray] = []
    rollouts: list[int] = []
    folder = exposure_params_dir(out, replication, CONDITIONS[0], "exposure_params")
    for exposure in range(1, n_iterations):
        restored = restore_checkpoint(folder, template, step=exposure - 1)
        if restored is None:
            raise RuntimeError(f"M*'s parameters of iteration {exposure} are missing in {folder}")
        pool = pseudo_samples(programs, restored[1], replication, exposure)
        z, n_rollouts = _pseudo_z(pool, config.analysis.pseudo_samples, rng)
        pseudo.append(z)
        rollouts.append(n_rollouts)
        labels.append(analysis.knn_label(classifier, z))
    return pseudo, rollouts, labels


def _loss_increase(
    replication: dict,
    schedule: list[Exposure],
    tasks: list[str],
    proportions: np.ndarray,
    log: Log,
) -> _LossIncrease:
    """Each task's loss at the end of each iteration, a task's share of the pseudo-samples
    against its loss increase in that iteration (Spearman r, normalised and raw, logged) and
    each task's rise above its loss after its own training."""
    ends = [stop - 1 for _, _, stop in exposure_spans(schedule)]
    after = {
        c: analysis.losses_after_each_task(np.asarray(replication["test_loss"][c], float), ends)
        for c in CONDITIONS
    }
    order = [tasks.index(e.task) for e in schedule]
    table = analysis.loss_increase_table(after[CONDITIONS[0]], proportions, order)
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
            f"(paper: r = {PAPER_SPEARMAN['r']}, p = {PAPER_SPEARMAN['p']})"
        )
    rise = {c: analysis.rise_after_training(a, order) for c, a in after.items()}
    return _LossIncrease(after, order, table, correlation, correlation_raw, rise)


def _label_figures(
    add: Callable,
    config: ExperimentConfig,
    schedule: list[Exposure],
    labeller: _Labeller,
    pseudo: list[np.ndarray],
    labels: list[np.ndarray | None],
    proportions: np.ndarray,
) -> None:
    """Where the pseudo-samples fall: the heatmap of their label proportions per iteration and
    the UMAP of V's test latents with each iteration's pseudo-samples projected into it."""
    tasks = list(config.tasks)
    settings = config.analysis
    reducer, embedding = analysis.umap_embed(
        labeller.x,
        seed=config.seed,
        n_neighbors=settings.umap_neighbors,
        min_dist=settings.umap_min_dist,
    )
    projected = [analysis.umap_project(reducer, z[: settings.umap_points]) for z in pseudo]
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
            labeller.y,
            tasks,
            projected,
            pseudo_labels=[lab[: settings.umap_points] for lab in labels[1:]],
            titles=[f"iter {k + 1}: {schedule[k].task}" for k in range(1, len(schedule))],
        ),
    )


def _loss_figures(add: Callable, tasks: list[str], losses: _LossIncrease) -> None:
    """The share-vs-loss-increase scatter and the loss after each task in both conditions."""
    add(
        "Supplement 1: a task's share of an iteration's pseudo-samples against its test-loss increase in that iteration, in % of the task's minimum (its loss after its own training)",
        "supp1_loss_increase",
        plots_supp.loss_increase_scatter(
            losses.table,
            losses.spearman,
            tasks,
            key="percent_increase",
        ),
    )
    add(
        "Supplement 1: test loss after each task, % change from the task's own minimum (solid: with rehearsal, dashed: without)",
        "supp1_loss_after_each_task",
        plots_supp.loss_after_each_task(
            *(losses.after[c] for c in CONDITIONS),
            tasks,
            losses.order,
        ),
    )


def _supp1_entry(
    config: ExperimentConfig, schedule: list[Exposure], labeller: _Labeller, first: _Replication
) -> dict:
    """The `supp1` entry of metrics.json, of the run's first replication: label proportions,
    the loss-increase table and its correlations, the losses after each iteration, and how the
    labeller was fitted and scored (`over_replications` joins it in `supp1_analysis`)."""
    pseudo, proportions, losses = first.pseudo, first.proportions, first.losses
    rise = losses.rise
    return {
        "games": list(config.tasks),
        "iterations": [e.task for e in schedule],
        "label_proportions": proportions[1:].tolist(),
        "loss_increase": {k: np.asarray(v).tolist() for k, v in losses.table.items()},
        "spearman": losses.spearman,
        "spearman_raw": losses.spearman_raw,
        "spearman_ci_method": "Fisher z with Fieller's variance 1.06 / (n - 3)",
        "paper_spearman": PAPER_SPEARMAN,
        "loss_after_each_iteration": {c: a.tolist() for c, a in losses.after.items()},
        "rise_after_training": {
            "iteration": rise[CONDITIONS[0]]["iteration"].tolist(),
            "task": rise[CONDITIONS[0]]["task"].tolist(),
            **{c: r["percent_rise"].tolist() for c, r in rise.items()},
        },
        "knn": {
            "train_points": len(labeller.y),
            "pseudo_samples_per_iteration": config.analysis.pseudo_samples,
            "pseudo_samples_labelled": [len(z) for z in pseudo],
            "pseudo_rollouts_labelled": first.rollouts,
            "heldout": {
                **labeller.accuracy,
                "holdout_fraction": KNN_HOLDOUT_FRACTION,
                "split": "by rollout",
                "scored_on": "z sampled from V's posterior",
            },
        },
    }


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
                *(np.asarray(replication["test_loss"][c], float) for c in CONDITIONS),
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
