"""The entry points' shell around a run: the user's mistakes and a damaged run as one line on
stderr (no traceback), a stop request answered with the command that resumes."""

from __future__ import annotations

import errno
import os
import sys
from collections.abc import Callable

from wmjax.analysis.supp_stats import MissingAnalysisDeps
from wmjax.config import ConfigError
from wmjax.config.cli import fail
from wmjax.data import DatasetError
from wmjax.infra.checkpoint import CheckpointCorruptError
from wmjax.infra.guards import DirectoryLocked, Diverged, StopRequested
from wmjax.infra.io import DamagedFile
from wmjax.infra.runtime import describe_devices, enable_compilation_cache


def run_guarded(work: Callable[[], object], command: str) -> int:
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
