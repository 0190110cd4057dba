import dataclasses
import subprocess
import sys

import pytest

from wmjax.config.cli import flag_of, parse_experiment
from wmjax.pipeline.stages import DATASET_FIELDS, RUN_DATA_FLAGS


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


DATASET_VALUES = {
    "seed": 3,
    "n_rollouts": 6,
    "min_len": 10,
    "max_len": 50,
    "repeat_prob": 0.25,
    "rollouts_per_shard": 3,
    "train_fraction": 0.5,
    "frameskip": 2,
    "repeat_action_probability": 0.25,
}
"""A valid value other than the smoke preset's for every dataset setting."""


def test_each_dataset_flag_sets_its_field_in_the_run_cli():
    """The flag a dataset error names (`RUN_DATA_FLAGS`) is accepted by `python -m wmjax.run`'s
    parser and, given a value, changes the setting's config field and nothing else."""
    assert set(RUN_DATA_FLAGS) == set(DATASET_VALUES)
    base = parse_experiment(["--preset", "smoke"])
    for setting, flag in RUN_DATA_FLAGS.items():
        value = DATASET_VALUES[setting]
        config = parse_experiment(["--preset", "smoke", flag, str(value)])
        section, name = DATASET_FIELDS[setting].split(".")
        changed = dataclasses.replace(getattr(base, section), **{name: value})
        assert config == dataclasses.replace(base, **{section: changed}), setting


def test_flag_of_names_tyros_flag_and_refuses_a_missing_field():
    assert flag_of("data.rollouts_per_game") == "--data.rollouts-per-game"
    assert flag_of("data_dir") == "--data-dir"
    for field in ("data.no_such_field", "no_section.seed", "seed.value", ""):
        with pytest.raises(ValueError, match="is not a field of ExperimentConfig"):
            flag_of(field)
