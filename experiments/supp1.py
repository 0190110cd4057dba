"""Supplementary experiment 1 (design §8): do the pseudo-samples cover every game learned so far,
without task labels?

V on the 13 games; M only (no C: pseudo-samples act with the random data policy) learns the six
games of design §8 in sequence, each once for 30 epochs with early stopping (patience 5), one
replication as in the paper (`--replications N` for more: every replication's M* is kept and
analysed). Analysis: a KNN classifier on V's test latents labels each iteration's
pseudo-samples by game (heatmap), a UMAP of the latents with the pseudo-samples projected in,
the Spearman correlation of a game's share of the pseudo-samples with its loss increase (paper:
r = -0.58, p = 0.02) per replication, pooled with Fisher's z over replications, the loss after
each game, the loss curves with one panel per game, and the scorecard of its claims
(`wmjax.analysis.claims.supp1_claims`), which decides from the replication-level statistics.
"""

from __future__ import annotations

import dataclasses

from wmjax.analysis import claims, supplementary
from wmjax.config import ALL_GAMES, SUPP1_GAMES, ExperimentConfig, PrecisionConfig
from wmjax.config.presets import preset
from wmjax.pipeline.stages import Figures, FinishedRun, run_experiment

ANALYSIS_SIZES = {
    "smoke": dict(samples_per_task=60, pseudo_samples=100, umap_points=50),
    "cpu": dict(samples_per_task=2_000, pseudo_samples=5_000, umap_points=500),
    "paper": {},  # design §8's 10,000 latents per game and 10,000 pseudo-samples
}


def config(preset_name: str) -> ExperimentConfig:
    """The main preset with V on 13 games, M only on the six games in the given order, one
    exposure each with early stopping, one replication."""
    base = preset(preset_name)
    small = preset_name == "smoke"
    return dataclasses.replace(
        base,
        experiment="supp1",
        out=f"runs/{preset_name}_supp1/seed{{seed}}",
        tasks=SUPP1_GAMES,
        vae_games=ALL_GAMES,
        replications=1,
        # On a CPU the supplements compute in float32: V on 13 games is their larger cost, and
        # XLA:CPU runs bf16 convolutions slower than float32 ones (docs/timings.md).
        precision=base.precision if preset_name == "paper" else PrecisionConfig(),
        a2c=dataclasses.replace(base.a2c, enabled=False),
        schedule=dataclasses.replace(
            base.schedule,
            exposures_per_task=1,
            min_epochs=1 if small else 3,
            order="given",
            early_stopping=1 if small else 5,
        ),
        analysis=dataclasses.replace(
            base.analysis, exposure_params="every", **ANALYSIS_SIZES[preset_name]
        ),
    )


def analyze(run: FinishedRun) -> Figures:
    """The supplements' figures, then supplement 1's labelling and correlation (added to the
    metrics as `supp1`) and the scorecard (`scorecard`)."""
    made = run.figures(lambda: supplementary.supp_figures(run.config, run.out, run.metrics))
    entry, analysis_figures = run.timed(
        "analysis",
        lambda: supplementary.supp1_analysis(
            run.config, run.out, run.programs, run.metrics, run.log
        ),
    )
    run.metrics["supp1"] = entry
    run.metrics["scorecard"] = claims.supp1_claims(run.metrics, run.config)
    return made + analysis_figures


def run(config: ExperimentConfig, *, log=print, progress: bool = True) -> dict:
    """Check the analysis libraries before any work, then every stage and `analyze`."""
    supplementary.check_dependencies()
    return run_experiment(config, analyze, log=log, progress=progress)
