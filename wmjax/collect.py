"""Collect random-policy rollouts for one or more games (design §1).

    python -m wmjax.collect --games riverraid,tutankham,crazy_climber --rollouts 1000 \\
        --out DIR --seed 0 [--min-len 100] [--max-len 1000]

Resumable: run the same command again after an interruption and it finishes the dataset, byte
for byte as an uninterrupted run would have.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

from wmjax.config import ConfigError, DataConfig, check_games
from wmjax.config.cli import fail, parse
from wmjax.data import DatasetError, collect
from wmjax.infra.guards import DirectoryLocked


@dataclass(frozen=True)
class CollectArgs:
    """Collect random-policy Atari rollouts into a memory-mappable, verifiable dataset."""

    out: str
    """Dataset directory (one folder per game)."""
    games: str = "riverraid,tutankham,crazy_climber"
    """Comma-separated games: snake_case ROM ids of ale-py (any of its games, e.g. asterix)."""
    rollouts: int = 1000
    """Rollouts per game (the first 90% train, the rest test)."""
    seed: int = 0
    """Seed: the same seed gives the same bytes."""
    min_len: int = 100
    """Shorter rollouts are dropped and replaced."""
    max_len: int = 1000
    """Rollouts are truncated at this many steps."""
    n_envs: int = 8
    """Emulators stepped in parallel."""
    rollouts_per_shard: int = 50
    """Rollouts per shard file set (the unit of resume)."""

    def __post_init__(self) -> None:
        check_games("games", tuple(self.game_list))
        if self.seed < 0:
            raise ConfigError(f"seed={self.seed} is invalid: allowed an integer >= 0")
        DataConfig(
            rollouts_per_game=self.rollouts,
            min_len=self.min_len,
            max_len=self.max_len,
            n_envs=self.n_envs,
            rollouts_per_shard=self.rollouts_per_shard,
        )

    @property
    def game_list(self) -> list[str]:
        return [g.strip() for g in self.games.split(",") if g.strip()]


def main(argv: list[str] | None = None) -> int:
    args = parse(
        CollectArgs,
        sys.argv[1:] if argv is None else argv,
        prog="python -m wmjax.collect",
        description=__doc__,
    )
    for game in args.game_list:
        try:
            path = collect(
                game,
                args.rollouts,
                args.out,
                seed=args.seed,
                min_len=args.min_len,
                max_len=args.max_len,
                n_envs=args.n_envs,
                rollouts_per_shard=args.rollouts_per_shard,
            )
        except DatasetError as error:
            fail(str(error), status=1)
        except DirectoryLocked as error:
            fail(str(error))
        print(f"{game}: {args.rollouts} rollouts in {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
