"""The one command of wmjax: `python -m wmjax.run --preset {smoke,cpu,paper} --seed S --out DIR`,
with `--experiment {main,supp1,supp2}` for the paper's main experiment or a supplement.

Runs every stage of the chosen experiment in order (collect, V, encode, the continual loop,
metrics, figures, report), skipping what the run directory or the dataset already holds, so the
same command resumes a killed run. Any config field can be overridden (`--help` lists them).
"""

from __future__ import annotations

import sys

from wmjax.cli import fail, parse_experiment
from wmjax.config import ConfigError
from wmjax.data import DatasetError


def main(argv: list[str] | None = None) -> int:
    config = parse_experiment(sys.argv[1:] if argv is None else argv)
    from wmjax.analysis import MissingAnalysisDeps
    from wmjax.pipeline import run_main

    try:
        run_main(config)
    except (ConfigError, MissingAnalysisDeps) as error:
        fail(str(error))
    except DatasetError as error:
        fail(str(error), status=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
