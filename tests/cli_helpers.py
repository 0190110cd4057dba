"""Running the CLI as a real process, for the end-to-end tests."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def run_cli(
    out: Path, data: Path, *extra: str, popen: bool = False, capture: bool = False
) -> subprocess.CompletedProcess | subprocess.Popen:
    """`python -m wmjax.run --preset smoke --out OUT --data-dir DATA EXTRA...`: waited for
    (output captured), or with `popen` started and returned (output discarded unless
    `capture`, then piped)."""
    argv = [
        sys.executable,
        "-m",
        "wmjax.run",
        "--preset",
        "smoke",
        "--out",
        str(out),
        "--data-dir",
        str(data),
        *extra,
    ]
    env = dict(os.environ, TQDM_DISABLE="1")
    if popen:
        pipe = subprocess.PIPE if capture else subprocess.DEVNULL
        return subprocess.Popen(argv, env=env, stdout=pipe, stderr=pipe, text=True)
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
