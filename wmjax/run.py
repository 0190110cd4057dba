"""The one command of wmjax: `python -m wmjax.run --preset {smoke,cpu,paper} --seed S --out DIR`.

Runs every stage of the chosen experiment in order, skipping what the run directory or the
dataset already holds. Any config field can be overridden (`--help` lists them all).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from wmjax.cli import fail, parse_experiment
from wmjax.config import ExperimentConfig
from wmjax.data import DatasetError, collect, is_complete


def write_json_atomic(path: Path, payload: dict) -> None:
    """Write `payload` to `path` through a temporary file, so a kill leaves the old or the new."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "w") as handle:
        json.dump(payload, handle, indent=2, sort_keys=True)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


def collect_stage(config: ExperimentConfig) -> None:
    """Collect every game V and M need, skipping games whose dataset is complete."""
    games = list(dict.fromkeys(config.vae_games + config.tasks))
    for game in games:
        expected = dict(
            n_rollouts=config.data.rollouts_per_game,
            seed=config.seed,
            min_len=config.data.min_len,
            max_len=config.data.max_len,
        )
        if is_complete(config.data_dir, game, **expected):
            print(f"[collect] {game}: complete in {config.data_dir}, skipped")
            continue
        collect(
            game,
            config.data.rollouts_per_game,
            config.data_dir,
            seed=config.seed,
            min_len=config.data.min_len,
            max_len=config.data.max_len,
            repeat_prob=config.data.repeat_prob,
            rollouts_per_shard=config.data.rollouts_per_shard,
            train_fraction=config.data.train_fraction,
            n_envs=config.data.n_envs,
            env_config=config.env,
        )


def main(argv: list[str] | None = None) -> int:
    config = parse_experiment(sys.argv[1:] if argv is None else argv)
    out = Path(config.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", config.to_dict())
    try:
        collect_stage(config)
    except DatasetError as error:
        fail(str(error), status=1)
    print(
        "[run] NOT YET THE EXPERIMENT: the dataset is collected; the next stages (V training, "
        "encoding, the continual M/C loop, metrics, figures) are not built yet."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
