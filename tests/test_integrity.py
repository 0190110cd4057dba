"""What a damaged file of a run gets, unit by unit: JSONL records checked by their CRC, latents
by their SHA-256 digest, a checkpoint library's write error as the OSError it stands for, and
a collection's lock that another process waits for."""

from __future__ import annotations

import errno
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from wmjax.data.latents import (
    Latents,
    digest_path,
    latents_path,
    latents_problem,
    load_latents,
    save_latents,
)
from wmjax.data.store import DatasetError
from wmjax.infra.checkpoint import as_os_error
from wmjax.infra.guards import DirectoryLocked, exclusive
from wmjax.infra.io import DamagedFile, append_jsonl, read_jsonl, repair_jsonl


def test_jsonl_records_round_trip_and_a_changed_digit_is_caught(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    records = [{"epoch": e, "loss": 0.5 + e / 7, "nan": float("nan")} for e in range(3)]
    for record in records:
        append_jsonl(path, record)
    read = list(read_jsonl(path))
    assert [r["epoch"] for r in read] == [0, 1, 2] and all("_crc32" not in r for r in read)
    assert read[1]["loss"] == records[1]["loss"] and np.isnan(read[2]["nan"])
    text = path.read_text()
    digit = text.index('"loss": 0.6') + len('"loss": 0.6')  # a digit of record 1's loss
    path.write_text(text[:digit] + str((int(text[digit]) + 1) % 10) + text[digit + 1 :])
    with pytest.raises(DamagedFile, match=r"log.jsonl line 2 is damaged"):
        list(read_jsonl(path))


def test_a_torn_last_line_is_skipped_and_repaired_and_old_lines_are_read(tmp_path: Path) -> None:
    path = tmp_path / "log.jsonl"
    path.write_text(json.dumps({"epoch": 0}) + "\n")  # written before records had a CRC
    append_jsonl(path, {"epoch": 1})
    with open(path, "a") as handle:
        handle.write('{"epoch": 2, "lo')  # a kill during the append
    assert [r["epoch"] for r in read_jsonl(path)] == [0, 1]
    repair_jsonl(path)
    assert path.read_text().endswith("\n")
    with open(path, "a") as handle:
        handle.write("not json\n")
    with pytest.raises(DamagedFile, match="line 3"):
        list(read_jsonl(path))


def _latents(n: int = 10) -> Latents:
    rng = np.random.default_rng(0)
    return Latents(
        mu=rng.standard_normal((n, 4)).astype(np.float16),
        logvar=np.zeros((n, 4), np.float16),
        actions=np.zeros(n, np.int32),
        rewards=np.zeros(n, np.float32),
        dones=np.zeros(n, np.float32),
        offsets=np.array([0, n], np.int64),
    )


def test_latents_carry_a_digest_and_every_damage_is_named(tmp_path: Path) -> None:
    assert latents_problem(tmp_path, "pong", "train") == "is missing"
    save_latents(tmp_path, "pong", "train", _latents())
    assert latents_problem(tmp_path, "pong", "train") is None
    np.testing.assert_array_equal(load_latents(tmp_path, "pong", "train").mu, _latents().mu)
    path = latents_path(tmp_path, "pong", "train")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    assert "does not match its SHA-256 digest" in latents_problem(tmp_path, "pong", "train")
    with pytest.raises(DatasetError, match="re-encode"):
        load_latents(tmp_path, "pong", "train")
    digest_path(tmp_path, "pong", "train").unlink()
    assert "has no SHA-256 digest" in latents_problem(tmp_path, "pong", "train")


@pytest.mark.parametrize(
    ("message", "number"),
    [
        ('RESOURCE_EXHAUSTED: Error writing "x" in OCDBT database: No space left', errno.ENOSPC),
        ("PERMISSION_DENIED: Error opening file", errno.EACCES),
        ("something else went wrong\nsecond line", errno.EIO),
    ],
)
def test_a_checkpoint_library_error_becomes_its_os_error(message: str, number: int) -> None:
    error = as_os_error(ValueError(message), Path("/runs/x/vae/1"))
    assert error.errno == number and error.filename == "/runs/x/vae/1"
    assert "\n" not in error.strerror
    kept = OSError(errno.EROFS, "Read-only file system")
    assert as_os_error(kept, Path("/p")).filename == "/p"


HOLD = """
import sys, time
from wmjax.infra.guards import exclusive
with exclusive(sys.argv[1], what="a collection"):
    print("held", flush=True)
    time.sleep(float(sys.argv[2]))
"""


def test_a_waiting_lock_says_so_once_and_gets_the_lock_when_the_holder_ends(tmp_path) -> None:
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLD, str(tmp_path), "1.5"], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(DirectoryLocked, match=f"PID {holder.pid}"):
        with exclusive(tmp_path, what="a collection"):
            pass
    said: list[str] = []
    started = time.perf_counter()
    with exclusive(tmp_path, what="a collection", wait=said.append):
        waited = time.perf_counter() - started
    holder.wait(timeout=30)
    assert len(said) == 1 and f"(PID {holder.pid}): waiting for it" in said[0]
    assert waited > 0.3  # it blocked until the holder let go
