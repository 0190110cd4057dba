"""The methods harness: world-model pseudo-rehearsal against the field's baselines on the main
experiment's games (docs/methods.md).

M learns riverraid, tutankham and crazy_climber in the main experiment's 9 shuffled exposures,
once per method of `wmjax.methods.METHODS`: without rehearsal (fine-tuning), with the
paper's pseudo-rehearsal, with real replay from a memory-matched reservoir, with the noise
control (pseudo-rollouts of the untrained M*), with the penalties toward M* (online EWC, plain
L2, synaptic intelligence and memory-aware synapses), and with joint training, the upper bound.
Every method of a replication shares its schedule, initial parameters and keys, and all but
joint training share their real batches. C is off (`a2c.enabled`): the baselines are compared
on M, the paper's significant result. Analysis: the field's metrics with paired CIs (`metrics["field_metrics"]`), a verdict
per method against pseudo-rehearsal, the paired-difference figure and the loss curves per
method, and the main experiment's scorecard of its M claims.
"""

from __future__ import annotations

import dataclasses

from wmjax.analysis import claims
from wmjax.analysis.plots_methods import plot_method_curves, plot_method_differences
from wmjax.config import ExperimentConfig
from wmjax.config.presets import preset
from wmjax.methods import METHODS
from wmjax.pipeline.stages import Figures, FinishedRun, run_experiment

REPLICATIONS = {"smoke": 2, "cpu": 6, "paper": 10}
"""cpu: 6 replications, as `make experiment` (its measured time in docs/methods.md)."""


def config(preset_name: str) -> ExperimentConfig:
    """The main preset with every method, M only, in its own run directory."""
    base = preset(preset_name)
    return dataclasses.replace(
        base,
        experiment="methods",
        out=f"runs/{preset_name}_methods/seed{{seed}}",
        methods=METHODS,
        replications=REPLICATIONS[preset_name],
        a2c=dataclasses.replace(base.a2c, enabled=False),
    )


def analyze(run: FinishedRun) -> Figures:
    """The scorecard of the paper's M claims, and the methods' figures."""
    run.metrics["scorecard"] = claims.main_claims(run.metrics, run.config)

    def make() -> Figures:
        tasks, field = run.config.tasks, run.metrics["field_metrics"]
        figures = run.out / "figures"
        figures.mkdir(parents=True, exist_ok=True)
        differences = plot_method_differences(field, tasks, figures / "method_differences.png")
        curves = plot_method_curves(
            run.metrics["replications"], tasks, run.config.methods, figures / "method_curves.png"
        )
        return [
            (
                "Integrated test loss of each method minus fine-tuning's (paired, mean and "
                "95% CI over replications)",
                str(differences.relative_to(run.out)),
            ),
            (
                "Test loss per task of every method (replication 0)",
                str(curves.relative_to(run.out)),
            ),
        ]

    return run.figures(make)


def run(config: ExperimentConfig, *, log=print, progress: bool = True) -> dict:
    """Every stage, then `analyze`; returns the metrics."""
    return run_experiment(config, analyze, log=log, progress=progress)
