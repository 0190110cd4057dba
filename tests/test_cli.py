import subprocess
import sys

import pytest

from wmjax.config.cli import parse_experiment


def test_overrides_apply_on_top_of_the_preset():
    config = parse_experiment(
        ["--preset", "smoke", "--seed", "3", "--vae.batch-size", "8", "--tasks", "riverraid"]
    )
    assert config.preset == "smoke" and config.seed == 3 and config.vae.batch_size == 8
    assert config.tasks == ("riverraid",)
    assert config.data.rollouts_per_game == 4  # the smoke preset's value is kept


def test_default_preset_is_cpu():
    assert parse_experiment([]).preset == "cpu"


@pytest.mark.parametrize(
    "argv, names",
    [
        (["--preset", "huge"], "preset"),
        (["--preset", "smoke", "--tasks", "riverraid", "zork"], "tasks"),
        (["--preset", "smoke", "--data.rollouts-per-game", "-4"], "data.rollouts_per_game"),
        (["--preset", "smoke", "--no-such-key", "1"], "--no-such-key"),
        (["--preset", "smoke", "--seed", "x"], "--seed"),
        (["--preset", "smoke", "--rehearsal.generation", "zz"], "rehearsal.generation"),
    ],
)
def test_user_errors_exit_2_with_one_line(argv, names, tmp_path):
    out = tmp_path / "run"
    result = subprocess.run(
        [sys.executable, "-m", "wmjax.run", *argv, "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error:") and names in lines[0]
    assert not out.exists()  # nothing written before the config is valid
