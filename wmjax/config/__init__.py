"""One config system for wmjax: frozen dataclasses with validation, and the three presets.

Every number of docs/design.md is a field default of the `paper` preset; every choice it marks is a field.
Derived sizes are properties, never mutations. `wmjax.config.presets.preset(name)` returns a complete
`ExperimentConfig` of the main experiment (smoke | cpu | paper); an experiment definition
(`experiments/*.py`) starts from it and changes what makes it that experiment; the CLI
(`wmjax.config.cli`) overrides any field.
"""

from wmjax.config.checks import (
    ALL_GAMES,
    MAIN_GAMES,
    PRESETS,
    SUPP1_GAMES,
    ConfigError,
    ale_env_id,
    atari_games,
    check_game,
    check_games,
)
from wmjax.config.experiment import ExperimentConfig, upgrade_recorded
from wmjax.config.methods import PAPER_METHODS, BaselinesConfig
from wmjax.config.sections import (
    ACTING,
    A2CConfig,
    AnalysisConfig,
    DataConfig,
    DistributedConfig,
    EnvConfig,
    FiguresConfig,
    MDNConfig,
    PrecisionConfig,
    RehearsalConfig,
    ScheduleConfig,
    VAEConfig,
)

__all__ = [
    "ACTING",
    "ALL_GAMES",
    "MAIN_GAMES",
    "PAPER_METHODS",
    "PRESETS",
    "SUPP1_GAMES",
    "A2CConfig",
    "AnalysisConfig",
    "BaselinesConfig",
    "ConfigError",
    "DataConfig",
    "DistributedConfig",
    "EnvConfig",
    "ExperimentConfig",
    "FiguresConfig",
    "MDNConfig",
    "PrecisionConfig",
    "RehearsalConfig",
    "ScheduleConfig",
    "VAEConfig",
    "ale_env_id",
    "atari_games",
    "check_game",
    "check_games",
    "upgrade_recorded",
]
