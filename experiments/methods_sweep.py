"""The λ sweep of the penalty baselines (docs/methods.md): online EWC, the L2 penalty toward M*,
synaptic intelligence and MAS, each at several strengths side by side in one run, on three games that are not the main
experiment's, so the strengths the methods harness uses are not tuned on its own test data.

M only, the main experiment's schedule at the preset's data size, 2 replications on the cpu
preset. The strength with the lowest mean integrated test loss (mean over tasks and
replications, `metrics["sweep"]`) becomes each method's default
(`wmjax.config.methods.BaselinesConfig`) unless the run cannot tell it from the default it
would replace (docs/methods.md); the report's methods table and `metrics["field_metrics"]`
give every strength's numbers.
"""

from __future__ import annotations

import dataclasses

from wmjax.analysis.field_metrics import best_strengths
from wmjax.config import ExperimentConfig
from wmjax.config.presets import preset
from wmjax.pipeline.stages import Figures, FinishedRun, run_experiment

GAMES = ("space_invaders", "ms_pacman", "seaquest")
"""Three of the 13 games, none of the main experiment's."""

EWC_LAMBDAS = (1e2, 1e3, 1e4, 1e5, 1e6, 1e7, 1e8)
L2_LAMBDAS = (0.001, 0.01, 0.1, 1.0, 10.0)
"""The grids (docs/methods.md): the first sweep's (EWC 1e2..1e6, L2 0.01..10) chose each
method's smallest or largest strength, so each grid goes two decades (EWC) or one (L2) past
that edge; those edges were measured in a run of the sweep's methods at 1e5..1e8 and
0.001, 0.01 (`--methods`)."""
SI_LAMBDAS = (0.01, 0.1, 1.0, 10.0, 100.0)
MAS_LAMBDAS = (0.01, 0.1, 1.0, 10.0, 100.0)
"""Four decades around their papers' λ = 1 (SI's c, MAS's λ); their run is in docs/methods.md."""
REPLICATIONS = {"smoke": 1, "cpu": 2, "paper": 5}


def sweep_methods() -> tuple[str, ...]:
    """The paper's two conditions, then every strength of each penalty method (`ewc@λ`)."""
    return (
        "with_rehearsal",
        "without_rehearsal",
        *(f"ewc@{lam:g}" for lam in EWC_LAMBDAS),
        *(f"l2_snapshot@{lam:g}" for lam in L2_LAMBDAS),
        *(f"si@{lam:g}" for lam in SI_LAMBDAS),
        *(f"mas@{lam:g}" for lam in MAS_LAMBDAS),
    )


def config(preset_name: str) -> ExperimentConfig:
    """The main preset on GAMES (V too), M only, every strength of the sweep."""
    base = preset(preset_name)
    return dataclasses.replace(
        base,
        experiment="methods_sweep",
        out=f"runs/{preset_name}_methods_sweep/seed{{seed}}",
        tasks=GAMES,
        vae_games=GAMES,
        methods=sweep_methods(),
        replications=REPLICATIONS[preset_name],
        a2c=dataclasses.replace(base.a2c, enabled=False),
    )


def analyze(run: FinishedRun) -> Figures:
    """The best strength of each penalty method (`metrics["sweep"]`); no figures."""
    run.metrics["sweep"] = best_strengths(run.metrics["field_metrics"])
    return []


def run(config: ExperimentConfig, *, log=print, progress: bool = True) -> dict:
    """Every stage, then `analyze`; returns the metrics."""
    return run_experiment(config, analyze, log=log, progress=progress)
