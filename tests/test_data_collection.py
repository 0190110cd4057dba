"""Collection (wmjax.data.collection): determinism, resume after a kill, repair of damaged
shards, refusal of other settings, and the collect CLI's errors."""

import dataclasses
import hashlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY

from wmjax import collect as collect_cli
from wmjax.config.cli import parse
from wmjax.data.collection import COLLECT_FIELDS, COLLECT_FLAGS, collect
from wmjax.data.envs import VectorAtari
from wmjax.data.store import DatasetError, load_split
from wmjax.infra.guards import LOCK_FILE, exclusive


def tree_digest(root: Path) -> dict[str, str]:
    """The digest of every file of the dataset folder `root`, but its lock file, which holds the
    PID of whichever process collected last (the session's `tiny_dataset` may come from the
    other xdist worker)."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name != LOCK_FILE
    }


def test_no_autoreset_transition_is_recorded(tiny_dataset):
    # ALE games are deterministic at reset (no noop starts, no sticky actions), so the first
    # recorded frame of every rollout must be the reset frame, never a terminal frame.
    with VectorAtari("riverraid", 1, max_steps=40) as env:
        reset_frame = env.reset(np.array([0]))[0]
    for rollout in load_split(tiny_dataset, "riverraid", "all"):
        np.testing.assert_array_equal(rollout.frames[0], reset_frame)


def test_same_seed_same_bytes_and_other_seed_differs(tiny_dataset, tmp_path):
    collect("riverraid", 5, tmp_path / "again", **TINY)
    assert tree_digest(tiny_dataset / "riverraid") == tree_digest(tmp_path / "again" / "riverraid")
    other = dict(TINY, seed=1)
    collect("riverraid", 5, tmp_path / "other", **other)
    a = load_split(tiny_dataset, "riverraid", "all")
    b = load_split(tmp_path / "other", "riverraid", "all")
    assert any(
        not np.array_equal(x.actions[:20], y.actions[:20]) for x, y in zip(a, b, strict=True)
    )


def test_refuses_a_folder_collected_with_other_settings(tiny_dataset):
    with pytest.raises(DatasetError, match="other settings") as info:
        collect("riverraid", 5, tiny_dataset, **dict(TINY, seed=7))
    message = str(info.value)  # the collector CLI's flags
    assert "seed 0 (asked 7)" in message and "--out" in message and "(--seed 0)" in message


def test_collect_cli_collects_any_ale_game(tmp_path):
    common = ["--out", str(tmp_path), "--rollouts", "2", "--min-len", "5", "--max-len", "20"]
    argv = [sys.executable, "-m", "wmjax.collect", *common, "--n-envs", "2"]
    env = dict(os.environ, TQDM_DISABLE="1")
    result = subprocess.run(
        [*argv, "--games", "asterix"], capture_output=True, text=True, timeout=120, env=env
    )
    assert result.returncode == 0, result.stderr
    assert "asterix: 2 rollouts" in result.stdout
    rollouts = load_split(tmp_path, "asterix", "all")
    assert len(rollouts) == 2 and all(5 <= len(r) <= 20 for r in rollouts)
    typo = subprocess.run(
        [*argv, "--games", "riveraid"], capture_output=True, text=True, timeout=60, env=env
    )
    (line,) = [line for line in typo.stderr.splitlines() if line.strip()]
    assert typo.returncode == 2 and "did you mean riverraid" in line, typo.stderr


def test_each_collect_flag_sets_its_field_in_the_collector_cli():
    """The flags an OtherSettings message names (`COLLECT_FLAGS`) are accepted by the parser of
    `python -m wmjax.collect` and, given a value, each sets its setting's field and no other."""
    values = {"seed": 3, "n_rollouts": 6, "min_len": 10, "max_len": 500, "rollouts_per_shard": 3}
    assert set(COLLECT_FLAGS) == set(values)

    def parse_collect(*argv: str):
        return parse(collect_cli.CollectArgs, ["--out", "d", *argv], prog="collect", description="")

    base = parse_collect()
    for setting, flag in COLLECT_FLAGS.items():
        args = parse_collect(flag, str(values[setting]))
        assert args == dataclasses.replace(base, **{COLLECT_FIELDS[setting]: values[setting]})


def test_resume_after_kill_is_byte_identical(tiny_dataset, tmp_path):
    out = tmp_path / "killed"
    code = (
        "from wmjax.data.collection import collect; "
        f"collect('riverraid', 5, {str(out)!r}, seed=0, min_len=20, max_len=40, "
        "rollouts_per_shard=1, n_envs=2, progress=False)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.DEVNULL)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "riverraid" / "shard_00001").exists():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "riverraid" / "manifest.json").exists()
    collect("riverraid", 5, out, **dict(TINY, rollouts_per_shard=1))
    reference = tmp_path / "reference"
    collect("riverraid", 5, reference, **dict(TINY, rollouts_per_shard=1))
    assert tree_digest(out / "riverraid") == tree_digest(reference / "riverraid")


def test_bytes_do_not_depend_on_the_number_of_envs(tiny_dataset, tmp_path):
    collect("riverraid", 5, tmp_path, **dict(TINY, n_envs=3))
    assert tree_digest(tiny_dataset / "riverraid") == tree_digest(tmp_path / "riverraid")


def _copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src / "tutankham", dst / "tutankham")
    return dst


@pytest.mark.parametrize("damage", ["bitflip", "truncate", "no_shard_meta", "no_manifest"])
def test_corruption_is_detected_and_repaired(tiny_dataset, tmp_path, damage):
    out = _copy_dataset(tiny_dataset, tmp_path)
    before = tree_digest(out / "tutankham")
    shard = out / "tutankham" / "shard_00001"
    if damage == "bitflip":
        path = shard / "frames.npy"
        data = bytearray(path.read_bytes())
        data[len(data) // 2] ^= 0x01
        path.write_bytes(bytes(data))
    elif damage == "truncate":
        path = shard / "actions.npy"
        path.write_bytes(path.read_bytes()[:-3])
    elif damage == "no_shard_meta":
        (shard / "shard.json").unlink()
    else:
        (out / "tutankham" / "manifest.json").unlink()
    with pytest.raises(DatasetError) as info:
        load_split(out, "tutankham", "train")
    message = str(info.value)
    assert "tutankham" in message and "re-run" in message
    if damage != "no_manifest":
        assert "shard_00001" in message
    collect("tutankham", 5, out, **TINY)  # regenerates exactly the damaged shard
    assert tree_digest(out / "tutankham") == before
    assert len(load_split(out, "tutankham", "train")) == 4


def test_collect_cli_errors_are_one_line():
    for argv in (
        ["--out", "/tmp/x", "--games", "riverraid,zork"],
        ["--out", "/tmp/x", "--rollouts", "-5"],
        ["--out", "/tmp/x", "--bogus", "1"],
        ["--out", "/tmp/x", "--rollouts", "abc"],
    ):
        result = subprocess.run(
            [sys.executable, "-m", "wmjax.collect", *argv],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert result.returncode == 2, (argv, result.stderr)
        lines = [line for line in result.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), (argv, result.stderr)
        assert "Traceback" not in result.stderr
    assert not Path("/tmp/x").exists()


def test_a_second_collector_of_a_game_waits_for_the_first(tmp_path):
    """While one process holds a game's dataset folder, `python -m wmjax.collect` into it says
    so in one line naming the folder and the holder's PID, collects nothing while it waits, and
    collects once the holder lets go (two collections of one game never run at once)."""
    argv = [sys.executable, "-m", "wmjax.collect", "--games", "pong", "--out", str(tmp_path)]
    argv += ["--rollouts", "2", "--min-len", "5", "--max-len", "10", "--n-envs", "1"]
    env = dict(os.environ, TQDM_DISABLE="1")
    with exclusive(tmp_path / "pong", what="a collection"):
        waiting = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        line = waiting.stdout.readline()
        assert str(tmp_path / "pong") in line and f"(PID {os.getpid()}): waiting" in line
        time.sleep(0.5)
        assert waiting.poll() is None and not list((tmp_path / "pong").glob("shard_*"))
    rest, _ = waiting.communicate(timeout=120)
    assert waiting.returncode == 0, rest
    assert (tmp_path / "pong" / "manifest.json").exists()
