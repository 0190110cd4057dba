"""Reliability with real processes and real files: a real full disk (a small tmpfs) during V,
two collections of one game started together, and a share of the damage sweep
(`tests/damage_sweep.py`, whose `main` runs every case)."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import run_cli
from damage_sweep import KINDS, metrics_digest, run_case

ROOT = Path(__file__).resolve().parents[1]


def _mount_tmpfs(where: Path, megabytes: int) -> str | None:
    """Mount a tmpfs of `megabytes` at `where`; the reason it cannot be, or None."""
    if os.geteuid() != 0:
        return "mounting a tmpfs needs root"
    where.mkdir(parents=True, exist_ok=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={megabytes}m", "tmpfs", str(where)],
        capture_output=True,
        text=True,
    )
    return None if done.returncode == 0 else f"mount failed: {done.stderr.strip()}"


def test_a_full_disk_ends_with_one_line_and_resumes_once_it_grows(smoke_run, tmp_path) -> None:
    """The run directory on a 40 MB tmpfs fills during V's first checkpoint (orbax and
    tensorstore raise it from their threads): one line naming the path and ENOSPC, exit 1;
    the tmpfs grows, and the same command ends with the uninterrupted run's metrics."""
    disk = tmp_path / "disk"
    reason = _mount_tmpfs(disk, 40)
    if reason is not None:
        print(f"skipped: {reason}")
        pytest.skip(reason)
    try:
        full = run_cli(disk / "run", smoke_run / "data", figures=False)
        lines = [line for line in full.stderr.splitlines() if line.strip()]
        assert full.returncode == 1, full.stderr[-2000:]
        assert len(lines) == 1, full.stderr[-3000:]
        assert lines[0].startswith(f"error: cannot write {disk / 'run'}")
        assert "No space left on device (ENOSPC)" in lines[0]
        subprocess.run(["mount", "-o", "remount,size=400m", str(disk)], check=True)
        resumed = run_cli(disk / "run", smoke_run / "data", figures=False)
        assert resumed.returncode == 0, resumed.stderr[-2000:]
        assert metrics_digest(disk / "run") == metrics_digest(smoke_run / "run")
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


COLLECT_ONE = """
import sys
from wmjax.data import collect
collect("riverraid", 5, sys.argv[1], seed=3, min_len=20, max_len=40, rollouts_per_shard=2,
        n_envs=2, progress=False)
"""


def _digest_tree(folder: Path) -> str:
    digest = hashlib.sha256()
    for path in sorted(p for p in folder.rglob("*") if p.is_file() and p.name != ".lock"):
        digest.update(path.relative_to(folder).as_posix().encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def test_two_collections_of_one_game_wait_for_each_other(tmp_path) -> None:
    """Two processes collecting the same game into one new dataset: one collects, the other
    says in one line that it waits (with the holder's PID), then finds the dataset complete;
    both exit 0 and the dataset equals one collected alone."""
    shared, alone = tmp_path / "shared", tmp_path / "alone"
    env = dict(os.environ, TQDM_DISABLE="1", PYTHONPATH=str(ROOT))
    argv = [sys.executable, "-c", COLLECT_ONE, str(shared)]
    first, second = (
        subprocess.Popen(argv, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    )
    outputs = [p.communicate(timeout=300) for p in (first, second)]
    assert [p.returncode for p in (first, second)] == [0, 0], outputs
    waited = [
        line for out, err in outputs for line in (out + err).splitlines() if "waiting" in line
    ]
    assert len(waited) <= 1 and all("(PID " in line for line in waited), outputs
    subprocess.run([sys.executable, "-c", COLLECT_ONE, str(alone)], env=env, check=True)
    assert _digest_tree(shared / "riverraid") == _digest_tree(alone / "riverraid")


BY_NAME = {kind.name: kind for kind in KINDS}
SUITE_CASES = [
    ("latents", "truncate"),  # regenerated from V and the dataset
    ("log.jsonl", "flip"),  # one line: a record that no longer matches its CRC
    ("config.json", "truncate"),  # one line: the run's options cannot be read
    ("M/C checkpoint", "flip"),  # the step before is restored and the epoch retrained
]
"""The share of the sweep in `make test` (every case: `python tests/damage_sweep.py`)."""


@pytest.mark.parametrize(("kind", "how"), SUITE_CASES, ids=[f"{k}-{h}" for k, h in SUITE_CASES])
def test_a_damaged_file_gives_the_same_metrics_or_one_line(smoke_run, tmp_path, kind, how) -> None:
    outcome = run_case(
        smoke_run,
        tmp_path / "case",
        BY_NAME[kind],
        how,
        metrics_digest(smoke_run / "run"),
        figures=False,  # none of these cases is a figure's
    )
    assert outcome.ok, (outcome.result, outcome.detail)
