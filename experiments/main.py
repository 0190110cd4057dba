"""The paper's main experiment (Ketz et al. 2019, Fig. cmb_loss and cmb_reward; design §6, §7).

V on the three main games; M and C learn riverraid, tutankham and crazy_climber in 9 shuffled
exposures (the first fixed), with and without pseudo-rehearsal from M*/C*, paired, over the
preset's replications. Analysis: every figure of design §7 (loss curves, percent-loss bars and
paired CIs, decompositions, C's reward curves and bars, reconstruction grids, GIFs), and the
scorecard of design §9's claims (`wmjax.analysis.claims.main_claims`).
"""

from __future__ import annotations

import dataclasses

from wmjax.analysis import claims, figures
from wmjax.config import ExperimentConfig
from wmjax.config.presets import preset
from wmjax.pipeline.stages import Figures, FinishedRun, run_experiment


def config(preset_name: str) -> ExperimentConfig:
    """The preset `preset_name` as it stands: the library's presets are the main experiment's."""
    return dataclasses.replace(preset(preset_name), experiment="main")


def analyze(run: FinishedRun) -> Figures:
    """design §7's figures of the finished run, and the scorecard (`metrics["scorecard"]`)."""
    run.metrics["scorecard"] = claims.main_claims(run.metrics, run.config)

    def make() -> Figures:
        made = figures.summary_figures(run.config, run.out, run.metrics)
        return made + figures.model_figures(
            run.config, run.out, run.programs, run.vae_params, run.log
        )

    return run.figures(make)


def run(config: ExperimentConfig, *, log=print, progress: bool = True) -> dict:
    """Every stage, then `analyze`; returns the metrics."""
    return run_experiment(config, analyze, log=log, progress=progress)
