"""Collect random-policy rollouts for one or more games (design §1).

    python -m wmjax.collect --games riverraid,tutankham,crazy_climber --rollouts 1000 \\
        --out DIR --seed 0 [--min-len 100] [--max-len 1000]

Resumable: run the same command again after an interruption and it finishes the dataset, byte
for byte as an uninterrupted run would have.
"""

from __future__ import annotations

import sys

from wmjax.config.cli import fail, parse
from wmjax.data import CollectArgs, DatasetError, collect
from wmjax.infra.guards import DirectoryLocked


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
