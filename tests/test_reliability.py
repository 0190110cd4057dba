"""Reliability with real processes and real files: one writer per run directory, divergence as
an error, SIGTERM at a safe point, a damaged newest checkpoint, unwritable paths, a full disk,
and a chaos test that SIGKILLs a run in every stage and resumes it each time."""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import before_the_loop, run_cli


def reference_metrics(smoke_run: Path) -> dict:
    return json.loads((smoke_run / "run" / "metrics.json").read_text())


def error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def wait_for(condition, process: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and process.poll() is None and not condition():
        time.sleep(0.05)
    assert process.poll() is None, "the run ended before the moment the test waits for"


def epochs_logged(out: Path) -> int:
    log = out / "log.jsonl"
    return len(log.read_text().splitlines()) if log.exists() else 0


def test_divergence_stops_the_run_with_one_line(smoke_run, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    for name in ("vae", "latents"):  # V and the latents as trained: only M diverges
        shutil.copytree(smoke_run / "run" / name, out / name)
    result = run_cli(
        out, smoke_run / "data", "--mdn.learning-rate", "1e6", "--mdn.grad-clip", "1e9"
    )
    assert result.returncode == 1
    lines = [line for line in error_lines(result.stderr) if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in result.stderr
    assert "M diverged: member rep0.with_rehearsal" in lines[0] and "epoch 1" in lines[0]
    assert not (out / "metrics.json").exists() and not (out / "report.md").exists()
    assert not list((out / "checkpoints" / "group0").glob("*.integrity.json"))


def newest_checkpoint_file(out: Path) -> Path:
    groups = sorted(
        (p for p in (out / "checkpoints").iterdir() if list(p.glob("*.integrity.json"))),
        key=lambda p: int(p.name.removeprefix("group")),
    )
    directory = groups[-1]
    step = max(int(p.name.split(".")[0]) for p in directory.glob("*.integrity.json"))
    files = [p for p in (directory / str(step)).rglob("*") if p.is_file()]
    return max(files, key=lambda p: p.stat().st_size)


def test_one_writer_sigterm_at_a_safe_point_and_a_damaged_checkpoint_passed_over(
    smoke_run, tmp_path
):
    """One run, three failures around it (each a real process): a second run started into the
    same directory is refused; SIGTERM stops the first at a safe point; one byte flipped in
    the newest checkpoint is passed over on resume. The metrics equal an uninterrupted run's."""
    out = before_the_loop(smoke_run, tmp_path / "run")
    data = smoke_run / "data"
    process = run_cli(out, data, popen=True, capture=True, figures=False)
    lock = out / ".lock"
    wait_for(lambda: lock.exists() and lock.read_text().strip() == str(process.pid), process)
    second = run_cli(out, data, figures=False)
    assert second.returncode == 2
    (line,) = error_lines(second.stderr)
    assert line.startswith("error:") and str(out) in line and f"PID {process.pid}" in line

    wait_for(lambda: epochs_logged(out) >= 4, process)
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=300)
    assert process.returncode == 143, stderr[-2000:]
    (stopped,) = [line for line in error_lines(stderr) if "stopped by" in line]
    assert "stopped by SIGTERM" in stopped and "resume with: python -m wmjax.run" in stopped
    assert "Traceback" not in stderr

    damaged = newest_checkpoint_file(out)  # of the group that was training
    data_bytes = bytearray(damaged.read_bytes())
    data_bytes[len(data_bytes) // 2] ^= 0xFF
    damaged.write_bytes(bytes(data_bytes))
    result = run_cli(out, data, figures=False)
    assert result.returncode == 0, result.stderr[-3000:]
    output = (result.stdout + result.stderr).splitlines()
    warnings = [line for line in output if "warning:" in line]
    assert len(warnings) == 1 and "moved step" in warnings[0], warnings
    assert list((out / "checkpoints").glob("*.damaged/*"))  # kept for inspection
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["replications"] == reference_metrics(smoke_run)["replications"]


def test_unwritable_out_is_one_line(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("not a folder")
    places = [a_file / "run"]
    if os.geteuid() != 0:  # root writes through permission bits
        locked = tmp_path / "read_only"
        locked.mkdir(mode=0o555)
        places.append(locked / "run")
    elif Path("/sys").is_dir():
        places.append(Path("/sys/wmjax-test/run"))  # a read-only file system for root too
    for out in places:
        result = run_cli(out, tmp_path / "data")
        assert result.returncode == 2, (out, result.stderr[-2000:])
        (line,) = error_lines(result.stderr)
        assert line.startswith("error: cannot write") and "Traceback" not in result.stderr


def test_a_full_disk_is_one_line(tmp_path):
    """ENOSPC cannot be made on this disk: an experiment whose run raises it from a write."""
    experiment = tmp_path / "full_disk.py"
    experiment.write_text(
        "import dataclasses, errno, os\n"
        "from wmjax.config.presets import preset\n"
        "def config(name):\n"
        "    return dataclasses.replace(preset(name), experiment=__file__)\n"
        "def run(config, **_):\n"
        "    path = os.path.join(config.run_dir, 'metrics.json')\n"
        "    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)\n"
    )
    result = subprocess.run(
        [sys.executable, "-m", "wmjax.run", "--experiment", str(experiment), "--preset", "smoke"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 1
    (line,) = error_lines(result.stderr)
    assert "metrics.json" in line and "No space left on device" in line and "ENOSPC" in line


# ---- chaos ---------------------------------------------------------------------------------

STAGES = ("collect", "V", "encode", "M", "C", "figures")


def progress_of(out: Path, data: Path, since: float) -> dict[str, int]:
    """How far each stage has come, from the files it writes: counts that only grow (finished
    files only, never temporary ones), and for the figures, which a resumed run rewrites, the
    figures written since `since`."""

    def lines(path: Path) -> int:
        return len(path.read_text().splitlines()) if path.exists() else 0

    def final(paths) -> list[Path]:
        return [p for p in paths if ".tmp" not in str(p)]

    vae_steps = [int(p.name.split(".")[0]) for p in (out / "vae").glob("*.integrity.json")]
    figures = final((out / "figures").rglob("*.png")) + final((out / "figures").rglob("*.gif"))
    return {
        "collect": len(final(data.glob("*/shard_*/shard.json"))),
        "V": max(vae_steps, default=0),
        "encode": len(final((out / "latents").glob("*.npz"))),
        "M": lines(out / "log.jsonl"),
        "C": lines(out / "rewards.jsonl"),
        "figures": sum(1 for p in figures if p.exists() and p.stat().st_mtime >= since),
    }


@pytest.mark.chaos
def test_chaos_sigkill_in_every_stage_then_resume(smoke_run, tmp_path):
    """SIGKILL the smoke run (fresh dataset) WMJAX_CHAOS_KILLS times (default 6: once in each
    stage, in order; more spread over the stages in order), each at a random moment after the
    stage made progress, resuming each time: the final metrics equal an uninterrupted run's
    bit for bit (this is also the suite's check that a run SIGKILLed in the loop resumes
    bit-identically)."""
    kills = int(os.environ.get("WMJAX_CHAOS_KILLS", "6"))
    rng = random.Random(kills)
    out, data = tmp_path / "run", tmp_path / "data"
    killed_in: list[str] = []
    for attempt in range(kills + 1):
        started = time.time()
        before = progress_of(out, data, started)
        process = run_cli(out, data, popen=True)
        if attempt == kills:
            break
        # kill k lands in stage k * 6 // kills (one per stage for 6 kills), or in a later one
        # when that stage has nothing left to do
        stages = list(STAGES[attempt * len(STAGES) // kills :])

        def moved(stages=stages, before=before, started=started) -> list[str]:
            now = progress_of(out, data, started)
            return [s for s in stages if now[s] > before[s]]

        deadline = time.time() + 300
        while process.poll() is None and not moved() and time.time() < deadline:
            time.sleep(0.02)
        if process.poll() is not None:
            break  # the run finished before this kill: nothing left to interrupt
        progressed = moved()
        assert progressed, f"no progress in {stages} within 300 s"
        stage = progressed[0]
        time.sleep(rng.uniform(0.0, 0.4))
        process.send_signal(signal.SIGKILL)
        process.wait()
        killed_in.append(stage)
        if stage in ("M", "C"):  # killed in the loop: nothing of the finished run yet
            assert not (out / "metrics.json").exists()
    assert process.wait(timeout=600) == 0
    print(f"chaos: {len(killed_in)} kills, in {killed_in}")
    assert len(killed_in) == kills, killed_in  # every kill landed before the run could finish
    assert set(STAGES) <= set(killed_in) or kills < len(STAGES), killed_in
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["replications"] == reference_metrics(smoke_run)["replications"]
    assert metrics["summary"] == reference_metrics(smoke_run)["summary"]
