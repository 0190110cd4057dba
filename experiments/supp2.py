"""Supplementary experiment 2 (design §7, §8): transfer, preservation and reconsolidation.

V on the 13 games; M only (no C) learns all 13 in a random order, two exposures per game (30
epochs per game in total) with early stopping (patience 5), over 10 replications at paper scale
(2 on the cpu preset, 1 on smoke). Analysis: the loss curves with one panel per game, the
percent-loss bars and the four paired-difference plots (total, transfer, preservation,
reconsolidation; `summary.decompositions` of metrics.json), and the scorecard of its claim
(`wmjax.analysis.claims.supp2_claims`).
"""

from __future__ import annotations

import dataclasses

from wmjax.analysis import claims, supplementary
from wmjax.config import ALL_GAMES, ExperimentConfig, PrecisionConfig
from wmjax.config.presets import preset
from wmjax.pipeline.stages import Figures, FinishedRun, run_experiment

REPLICATIONS = {"smoke": 1, "cpu": 2, "paper": 10}


def config(preset_name: str) -> ExperimentConfig:
    """The main preset with V and M on the 13 games (M only), two shuffled exposures per game
    with early stopping."""
    base = preset(preset_name)
    small = preset_name == "smoke"
    schedule = dataclasses.replace(
        base.schedule, exposures_per_task=2, min_epochs=1 if small else 3
    )
    return dataclasses.replace(
        base,
        experiment="supp2",
        out=f"runs/{preset_name}_supp2/seed{{seed}}",
        tasks=ALL_GAMES,
        vae_games=ALL_GAMES,
        replications=REPLICATIONS[preset_name],
        # On a CPU the supplements compute in float32: V on 13 games is their larger cost, and
        # XLA:CPU runs bf16 convolutions slower than float32 ones (docs/timings.md).
        precision=base.precision if preset_name == "paper" else PrecisionConfig(),
        a2c=dataclasses.replace(base.a2c, enabled=False),
        schedule=dataclasses.replace(schedule, early_stopping=1 if small else 5),
    )


def analyze(run: FinishedRun) -> Figures:
    """The supplements' figures (the decompositions are in the metrics already) and the
    scorecard (`metrics["scorecard"]`)."""
    run.metrics["scorecard"] = claims.supp2_claims(run.metrics, run.config)
    return run.figures(lambda: supplementary.supp_figures(run.config, run.out, run.metrics))


def run(config: ExperimentConfig, *, log=print, progress: bool = True) -> dict:
    """Every stage, then `analyze`; returns the metrics."""
    return run_experiment(config, analyze, log=log, progress=progress)
