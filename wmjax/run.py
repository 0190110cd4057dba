"""The one command of wmjax: `python -m wmjax.run --experiment {main,supp1,supp2}
--preset {smoke,cpu,paper} --seed S --out DIR`.

An experiment is a Python file of `experiments/` (or any path to one) that defines
`config(preset_name) -> ExperimentConfig` (what makes it that experiment) and
`run(config, *, log, progress) -> metrics` (its stages, analysis and figures); this entry loads
it by path, builds the config from its preset with every other flag overriding one field
(`--help` lists them), and runs it. Each stage skips what the run directory or the dataset
already holds, so the same command resumes a killed run.
"""

from __future__ import annotations

import shlex
import sys

from wmjax.infra.runtime import expose_host_devices

expose_host_devices()  # before anything below starts JAX: one XLA host device per core

from wmjax.config import ConfigError  # noqa: E402
from wmjax.config.cli import fail, parse_experiment, peek, preset_name  # noqa: E402
from wmjax.infra import distributed  # noqa: E402
from wmjax.infra.guards import install_stop_handlers  # noqa: E402
from wmjax.pipeline.experiments import load_experiment  # noqa: E402
from wmjax.pipeline.guarded import run_guarded  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    preset = preset_name(argv)
    try:
        experiment = load_experiment(peek(argv, "experiment", "main"))
    except ConfigError as error:
        fail(str(error))
    config = parse_experiment(argv, default=experiment.config(preset))
    install_stop_handlers()
    try:
        d = config.distributed
        distributed.initialize(d.coordinator, d.num_processes, d.process_id)
    except ConfigError as error:
        fail(str(error))
    command = " ".join(["python -m wmjax.run", *map(shlex.quote, argv)])
    return run_guarded(lambda: experiment.run(config), command)


if __name__ == "__main__":
    sys.exit(main())
