import dataclasses

import pytest

from wmjax.config import (
    ALL_GAMES,
    PRESETS,
    A2CConfig,
    ConfigError,
    DataConfig,
    ExperimentConfig,
    ScheduleConfig,
    atari_games,
)
from wmjax.config.cli import parse_experiment
from wmjax.config.presets import preset
from wmjax.pipeline.experiments import load_experiment


@pytest.mark.parametrize("name", PRESETS)
def test_presets_are_valid_and_named(name):
    config = preset(name)
    assert config.preset == name
    assert config.mdn.seq_len == config.rehearsal.length


def test_paper_preset_has_spec_numbers():
    c = preset("paper")
    assert c.data.rollouts_per_game == 1000 and c.data.n_train == 900
    assert (c.data.min_len, c.data.max_len) == (100, 1000)
    assert (c.vae.batch_size, c.vae.epoch_samples, c.vae.patience, c.vae.min_delta) == (
        32,
        100_000,
        30,
        1e-4,
    )
    assert (
        c.mdn.hidden_size,
        c.mdn.n_mixtures,
        c.mdn.seq_len,
        c.rehearsal.real_per_batch,
        c.rehearsal.sim_per_batch,
        c.mdn.batches_per_epoch,
    ) == (256, 5, 32, 16, 16, 100)
    assert (c.schedule.epochs_per_task, c.schedule.exposures_per_task, c.schedule.min_epochs) == (
        30,
        3,
        3,
    )
    assert c.replications == 10 and c.rehearsal.n_rollouts == 1000
    assert (c.a2c.n_envs, c.a2c.n_steps, c.a2c.frames_per_exposure, c.a2c.distill_tau) == (
        16,
        5,
        1_000_000,
        0.01,
    )


def test_cpu_preset_keeps_the_paper_m_schedule():
    c = preset("cpu")
    assert (c.schedule.epochs_per_task, c.schedule.exposures_per_task) == (30, 3)
    assert (c.mdn.batches_per_epoch, c.rehearsal.real_per_batch) == (100, 16)
    assert c.replications == 6
    assert c.precision.compute_dtype == "auto" and c.vae.formulation == "fast"


def test_precision_per_preset():
    # smoke stays float32 (CI's digests); cpu and paper take bf16 where it is native (`auto`).
    assert preset("smoke").precision.compute_dtype == "float32"
    assert preset("paper").precision.compute_dtype == "auto"
    for experiment in ("supp1", "supp2"):  # V on 13 games: float32 on a CPU, bf16 on the GPU
        definition = load_experiment(experiment)
        assert definition.config("cpu").precision.compute_dtype == "float32"
        assert definition.config("paper").precision.compute_dtype == "auto"


def test_configs_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        preset("cpu").seed = 3


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: DataConfig(rollouts_per_game=-1), "data.rollouts_per_game"),
        (lambda: DataConfig(min_len=50, max_len=10), "data.max_len"),
        (
            lambda: ScheduleConfig(epochs_per_task=5, exposures_per_task=3, min_epochs=2),
            "schedule.min_epochs",
        ),
        (lambda: ExperimentConfig(tasks=("riverraid", "zork")), "tasks"),
        (lambda: ExperimentConfig(tasks=("pong",)), "vae_games"),
        (lambda: ExperimentConfig(preset="huge"), "preset"),
        (lambda: DataConfig(seed=-1), "data.seed"),
        (lambda: ExperimentConfig(out="runs/{preset}"), "out"),
        (lambda: ExperimentConfig(out="runs/{"), "out"),
        (lambda: ExperimentConfig(out=""), "out"),
        (lambda: A2CConfig(n_envs=4, env_groups=5), "a2c.env_groups"),
        (lambda: A2CConfig(env_groups=0), "a2c.env_groups"),
        (lambda: A2CConfig(acting="xla", env_groups=2), "a2c.env_groups"),
        (lambda: A2CConfig(acting="gpu"), "a2c.acting"),
    ],
)
def test_validation_names_the_field(make, field):
    with pytest.raises(ConfigError) as info:
        make()
    message = str(info.value)
    assert message.startswith(field + "=") and "allowed" in message and "\n" not in message


def test_game_lists():
    assert len(ALL_GAMES) == 13 and len(set(ALL_GAMES)) == 13


def test_any_ale_game_is_a_task_and_a_typo_names_close_matches():
    config = ExperimentConfig(tasks=("asterix",), vae_games=("asterix", "montezuma_revenge"))
    assert config.tasks == ("asterix",)
    assert {"asterix", "montezuma_revenge", *ALL_GAMES} <= set(atari_games())
    with pytest.raises(ConfigError) as info:
        ExperimentConfig(tasks=("riveraid",))
    message = str(info.value)
    assert message.startswith("tasks='riveraid' is invalid") and "\n" not in message
    assert "did you mean riverraid" in message


def test_the_run_directory_holds_the_seed():
    for name in PRESETS:
        config = preset(name)
        assert config.run_dir == f"runs/{name}/seed0"
        assert dataclasses.replace(config, seed=7).run_dir == f"runs/{name}/seed7"
    assert ExperimentConfig(out="/tmp/x", seed=3).run_dir == "/tmp/x"  # a literal path as is
    for experiment in ("supp1", "supp2"):
        config = load_experiment(experiment).config("cpu")
        assert dataclasses.replace(config, seed=1).run_dir == f"runs/cpu_{experiment}/seed1"


def test_every_master_seed_shares_one_dataset():
    assert parse_experiment(["--preset", "smoke", "--seed", "3"]).data.seed == 0
    assert parse_experiment(["--preset", "smoke", "--data.seed", "2"]).data.seed == 2


@pytest.mark.parametrize("name", PRESETS)
def test_methods_sweep_definition(name):
    """The λ sweep: valid at every preset, on games outside the main experiment's, M only,
    and each penalty method's default strength is one of its grid's."""
    from wmjax.config.checks import MAIN_GAMES
    from wmjax.config.methods import BaselinesConfig
    from wmjax.methods import method_strength

    sweep = load_experiment("methods_sweep")
    config = sweep.config(name)
    assert not set(config.tasks) & set(MAIN_GAMES) and config.vae_games == config.tasks
    assert not config.a2c.enabled and config.methods[:2] == ("with_rehearsal", "without_rehearsal")
    strengths = {
        base: {method_strength(m, config.baselines) for m in config.methods if m.startswith(base)}
        for base in ("ewc@", "l2_snapshot@", "si@", "mas@")
    }
    assert strengths == {
        "ewc@": set(sweep.EWC_LAMBDAS),
        "l2_snapshot@": set(sweep.L2_LAMBDAS),
        "si@": set(sweep.SI_LAMBDAS),
        "mas@": set(sweep.MAS_LAMBDAS),
    }
    defaults = BaselinesConfig()
    assert defaults.ewc_lambda in sweep.EWC_LAMBDAS and defaults.l2_lambda in sweep.L2_LAMBDAS
    assert defaults.si_lambda in sweep.SI_LAMBDAS and defaults.mas_lambda in sweep.MAS_LAMBDAS


def test_figures_can_be_switched_off_and_a_resume_may_switch_them():
    from wmjax.config.sections import FiguresConfig
    from wmjax.pipeline.rundir import LOCATION_FIELDS

    config = parse_experiment(["--preset", "smoke", "--figures.no-enabled"])
    assert not config.figures.enabled and config.figures.format == "png"
    assert parse_experiment(["--preset", "smoke"]).figures.enabled
    assert "figures.enabled" in LOCATION_FIELDS  # presentation: never changes a number
    with pytest.raises(ConfigError, match="figures.enabled"):
        FiguresConfig(enabled="yes")
