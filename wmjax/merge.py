"""`python -m wmjax.merge OUT RUN [RUN ...]`: join run directories that each trained a slice
of one experiment's replications (`python -m wmjax.run ... --replication-range a:b`, one per
machine or job-array task) into the new run directory OUT, then analyse it as one run:
metrics.json, metrics.csv, figures, report.md and its scorecard, as if one machine had trained
every replication (`wmjax.pipeline.merge`). The runs must be one experiment (the same config
apart from the slice, the same code, the same datasets, every replication once); anything else
is refused in one line. The analysis needs the dataset at the config's `data_dir` (relative to
where this runs): it is collected there if missing, and must match the one the runs trained on.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

from wmjax.infra.runtime import expose_host_devices

expose_host_devices()  # before anything below starts JAX: one XLA host device per core

from wmjax.config import ConfigError  # noqa: E402
from wmjax.config.cli import fail  # noqa: E402
from wmjax.infra.guards import install_stop_handlers  # noqa: E402
from wmjax.pipeline import provenance  # noqa: E402
from wmjax.pipeline.experiments import load_experiment  # noqa: E402
from wmjax.pipeline.guarded import run_guarded  # noqa: E402
from wmjax.pipeline.merge import merge_runs  # noqa: E402
from wmjax.pipeline.stages import collect_stage  # noqa: E402

USAGE = "usage: python -m wmjax.merge OUT RUN [RUN ...] [--data-dir DIR] [--no-progress]"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-h", "--help"):
        print(__doc__.strip() + "\n\n" + USAGE)
        return 0
    progress = "--no-progress" not in argv
    paths = [a for a in argv if a != "--no-progress"]
    data_dir = None
    if "--data-dir" in paths:
        at = paths.index("--data-dir")
        if at + 1 >= len(paths):
            fail(f"--data-dir needs a path; {USAGE}")
        data_dir = Path(paths.pop(at + 1))
        paths.pop(at)
    unknown = [a for a in paths if a.startswith("-")]
    if unknown or len(paths) < 2:
        fail(f"{unknown[0]} is not an option; {USAGE}" if unknown else USAGE)
    out, runs = Path(paths[0]), [Path(p) for p in paths[1:]]
    install_stop_handlers()
    command = " ".join(["python -m wmjax.merge", *map(shlex.quote, argv)])

    def work() -> None:
        import jax

        config = merge_runs(out, runs, data_dir=data_dir, local_devices=len(jax.local_devices()))
        experiment = load_experiment(config.experiment)
        collect_stage(config, progress=progress)
        recorded = provenance.read(out)
        for game, digest in provenance.dataset_digests(config).items():
            if recorded is not None and recorded["datasets"].get(game) != digest:
                raise ConfigError(
                    f"the dataset of {game} in data_dir={config.data_dir!r} is not the one the "
                    "runs trained on (its manifest's SHA-256 differs): point --data-dir at theirs"
                )
        experiment.run(config, progress=progress)

    return run_guarded(work, command)


if __name__ == "__main__":
    sys.exit(main())
