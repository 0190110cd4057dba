"""Running the CLI as a real process, for the end-to-end tests."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

LOOP_OUTPUTS = ("checkpoints", "exposure_params", "exposure_controller", "figures", "tensorboard")
LOOP_FILES = (
    "log.jsonl",
    "rewards.jsonl",
    "metrics.json",
    "metrics.csv",
    "report.md",
    "timings.json",
    "layout.json",
)


def before_the_loop(smoke_run: Path, out: Path) -> Path:
    """A copy of the reference run with data, V and latents, and nothing of the loop."""
    shutil.copytree(smoke_run / "run", out)
    for name in LOOP_OUTPUTS:
        shutil.rmtree(out / name, ignore_errors=True)
    for name in (*LOOP_FILES, ".lock"):  # the reference's lock file names its (dead) holder
        (out / name).unlink(missing_ok=True)
    return out


def run_cli(
    out: Path,
    data: Path,
    *extra: str,
    popen: bool = False,
    capture: bool = False,
    env: dict | None = None,
    figures: bool = True,
) -> subprocess.CompletedProcess | subprocess.Popen:
    """`python -m wmjax.run --preset smoke --out OUT --data-dir DATA EXTRA...`: waited for
    (output captured), or with `popen` started and returned (output discarded unless
    `capture`, then piped); `env` adds environment variables. `figures=False` adds
    `--figures.no-enabled`, for the tests that compare metrics only (the figures are about a
    fifth of a smoke run)."""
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
        *(() if figures else ("--figures.no-enabled",)),
    ]
    env = dict(os.environ, TQDM_DISABLE="1", **(env or {}))
    if popen:
        pipe = subprocess.PIPE if capture else subprocess.DEVNULL
        return subprocess.Popen(argv, env=env, stdout=pipe, stderr=pipe, text=True)
    return subprocess.run(argv, env=env, capture_output=True, text=True, timeout=600)
