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

import errno
import os
import shlex
import sys

from wmjax.infra.runtime import describe_devices, enable_compilation_cache, expose_host_devices

expose_host_devices()  # before anything below starts JAX: one XLA host device per core

from wmjax.analysis.supp_stats import MissingAnalysisDeps  # noqa: E402
from wmjax.config import ConfigError  # noqa: E402
from wmjax.config.cli import fail, parse_experiment, peek, preset_name  # noqa: E402
from wmjax.data import DatasetError  # noqa: E402
from wmjax.infra import distributed  # noqa: E402
from wmjax.infra.checkpoint import CheckpointCorruptError  # noqa: E402
from wmjax.infra.guards import DirectoryLocked, Diverged, StopRequested, install_stop_handlers  # noqa: E402
from wmjax.infra.io import DamagedFile  # noqa: E402
from wmjax.pipeline.experiments import load_experiment  # noqa: E402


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


def run_guarded(work, command: str) -> int:
    """`work()` with the user's errors as one line (status 2: a mistake of the user's; 1: a
    damaged or diverged run), a stop request answered with the command that resumes
    (`command`); returns the exit status."""
    cache = enable_compilation_cache()
    print(f"[run] {describe_devices()}; compilation cache: {cache or 'off'}", flush=True)
    try:
        work()
    except (ConfigError, MissingAnalysisDeps, DirectoryLocked) as error:
        fail(str(error))
    except (DatasetError, Diverged, CheckpointCorruptError, DamagedFile) as error:
        fail(str(error), status=1)
    except StopRequested as stop:
        print(f"stopped by {stop} at a safe point; resume with: {command}", file=sys.stderr)
        return stop.exit_code
    except OSError as error:
        fail(os_error_line(error), status=2 if error.errno in USER_PATH_ERRORS else 1)
    return 0


USER_PATH_ERRORS = (errno.EACCES, errno.EPERM, errno.EROFS, errno.ENOENT, errno.ENOTDIR)
"""OSErrors that name a path the user chose badly (exit 2); others (ENOSPC, EIO...) exit 1."""


def os_error_line(error: OSError) -> str:
    """One line: the path, the errno's meaning and its symbol."""
    where = error.filename or "a file of the run"
    meaning = error.strerror or os.strerror(error.errno or 0)
    symbol = errno.errorcode.get(error.errno, "") if error.errno else ""
    return f"cannot write {where}: {meaning}" + (f" ({symbol})" if symbol else "")


if __name__ == "__main__":
    sys.exit(main())
