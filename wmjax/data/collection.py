"""Collection of the rollout dataset (design §1) with the random policy, resumable shard by shard
(the on-disk format is `wmjax.data.store`'s).

Rollout attempt j of a game follows an action plan drawn from (seed, game, j) alone and starts
from the game's reset state (the ALE is deterministic here: no sticky actions, no noop starts);
rollout i is the i-th attempt that reaches min_len. So the bytes depend on neither the number of
parallel envs nor timing, and a collection killed at any point continues from the last intact
shard's recorded attempt and ends byte-identical to an uninterrupted one.

`CollectArgs` is the collector CLI's options (`python -m wmjax.collect` parses them), so the
flags this module's errors name (`COLLECT_FLAGS`) come from the same fields.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wmjax.config import ConfigError, DataConfig, EnvConfig, check_game, check_games
from wmjax.config.cli import flag_of
from wmjax.data.envs import VectorAtari, random_policy_actions
from wmjax.data.store import (
    FORMAT_VERSION,
    MANIFEST,
    SHARD_META,
    DatasetError,
    _shard_arrays,
    _shard_problem,
    _write_manifest,
    _write_shard,
)
from wmjax.infra.guards import check_stop, exclusive
from wmjax.infra.progress import progress_bar, progress_write
from wmjax.infra.rng import collection_entropy


@dataclass(frozen=True)
class CollectSettings:
    """What determines a game's dataset bytes (recorded in every manifest)."""

    game: str
    n_rollouts: int
    seed: int
    min_len: int
    max_len: int
    repeat_prob: float
    rollouts_per_shard: int
    train_fraction: float
    frameskip: int
    repeat_action_probability: float

    @property
    def n_shards(self) -> int:
        return -(-self.n_rollouts // self.rollouts_per_shard)

    def shard_ids(self, shard: int) -> range:
        start = shard * self.rollouts_per_shard
        return range(start, min(start + self.rollouts_per_shard, self.n_rollouts))

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass(frozen=True)
class CollectArgs:
    """Collect random-policy Atari rollouts into a memory-mappable, verifiable dataset (the
    options of `python -m wmjax.collect`, whose command line tyro builds from these fields)."""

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


COLLECT_FIELDS = {
    "seed": "seed",
    "n_rollouts": "rollouts",
    "min_len": "min_len",
    "max_len": "max_len",
    "rollouts_per_shard": "rollouts_per_shard",
}
"""The `CollectArgs` field of each setting the collector CLI lets a user set."""

COLLECT_FLAGS = {setting: flag_of(field, CollectArgs) for setting, field in COLLECT_FIELDS.items()}
"""The collector CLI's (`python -m wmjax.collect`) flag of each setting it lets a user set,
derived from its `CollectArgs` field (a field renamed there fails here, at import)."""


class OtherSettings(DatasetError):
    """A game's dataset folder holds rollouts collected with other settings than requested. Its
    message names the collector CLI's flags; `message` words it for another command's flags."""

    def __init__(self, path: Path, game_dir: Path, differences: dict[str, tuple]) -> None:
        self.path, self.game_dir, self.differences = path, game_dir, differences
        super().__init__(self.message(flag_of("out", CollectArgs), COLLECT_FLAGS))

    def message(self, directory_flag: str, setting_flags: Mapping[str, str]) -> str:
        """One line: what differs (recorded there, asked), and the command's ways out: another
        dataset directory (`directory_flag`), the recorded settings (`setting_flags` names the
        flag of each setting), or deleting the folder."""
        differs = ", ".join(
            f"{k} {old!r} (asked {new!r})" for k, (old, new) in self.differences.items()
        )
        recorded = " ".join(
            f"{setting_flags.get(k, k)} {old}" for k, (old, _) in self.differences.items()
        )
        return (
            f"{self.path} was collected with other settings: {differs}; use another "
            f"{directory_flag}, or the recorded settings ({recorded}), or delete {self.game_dir}"
        )


def attempt_actions(settings: CollectSettings, attempt: int) -> np.ndarray:
    """The random data policy's actions for rollout attempt `attempt` of a game: (max_len,) int32,
    a function of (seed, game, attempt) alone (crc32 of the name: Python salts str hashes)."""
    seed = np.random.SeedSequence(collection_entropy(settings.seed, settings.game, attempt))
    rng = np.random.default_rng(seed)
    actions = np.empty(settings.max_len, dtype=np.int32)
    previous = np.full(1, -1, dtype=np.int32)
    for t in range(settings.max_len):
        previous = random_policy_actions(rng, previous, settings.repeat_prob)
        actions[t] = previous[0]
    return actions


def _accepted_rollouts(env: VectorAtari, settings: CollectSettings, first_attempt: int, progress):
    """Yield (attempt, rollout arrays) for every attempt >= first_attempt that reaches min_len
    steps, in attempt order. Each attempt starts from the game's reset state and follows its own
    action plan, so what is yielded does not depend on the number of envs or on timing; an env
    that ends an episode takes the next attempt (the ALE resets it on the following step)."""
    n_envs, max_len = env.n_envs, settings.max_len
    rows_all = np.arange(n_envs)
    obs = env.reset(rows_all)
    attempt = np.arange(first_attempt, first_attempt + n_envs)
    next_attempt = first_attempt + n_envs
    plans = np.stack([attempt_actions(settings, a) for a in attempt])
    # one fresh frame buffer per attempt: a finished rollout hands over a view of it, no copy
    frame_shape = obs.shape[1:]
    frames_buf = [np.empty((max_len, *frame_shape), dtype=np.uint8) for _ in range(n_envs)]
    rewards_buf = np.empty((n_envs, max_len), dtype=np.float32)
    dones_buf = np.zeros((n_envs, max_len), dtype=np.float32)
    score = np.zeros(n_envs, dtype=np.float64)
    length = np.zeros(n_envs, dtype=np.int64)
    finished: dict[int, tuple | None] = {}
    cursor, rejected = first_attempt, 0
    while True:
        actions = plans[rows_all, np.minimum(length, max_len - 1)]
        step = env.step(actions)
        rows = np.nonzero(~step.is_reset_step)[0]
        t = length[rows]
        for row, step_index in zip(rows.tolist(), t.tolist(), strict=True):
            frames_buf[row][step_index] = obs[row]
        rewards_buf[rows, t] = step.reward[rows]
        dones_buf[rows, t] = step.terminated[rows]
        score[rows] += step.raw_reward[rows]
        length[rows] += 1
        progress.update_frames(len(rows))
        for i in np.nonzero(~step.is_reset_step & (step.terminated | step.truncated))[0]:
            n = int(length[i])
            if n >= settings.min_len:
                finished[int(attempt[i])] = (
                    frames_buf[i][:n],
                    plans[i, :n].copy(),
                    rewards_buf[i, :n].copy(),
                    dones_buf[i, :n].copy(),
                    float(score[i]),
                )
            else:
                finished[int(attempt[i])] = None
                rejected += 1
                if rejected > 50 * settings.n_rollouts + 100:
                    raise DatasetError(
                        f"{settings.game}: {rejected} random rollouts ended before min_len={settings.min_len} steps; lower --min-len"
                    )
            attempt[i], next_attempt = next_attempt, next_attempt + 1
            plans[i] = attempt_actions(settings, int(attempt[i]))
            length[i], score[i], dones_buf[i] = 0, 0.0, 0.0
            frames_buf[i] = np.empty((max_len, *frame_shape), dtype=np.uint8)
        obs = step.obs
        while cursor in finished:
            rollout = finished.pop(cursor)
            if rollout is not None:
                progress.update_rollouts(1)
                yield cursor, rollout
            cursor += 1


# ---- progress ------------------------------------------------------------------------------------


class _NoProgress:
    def update_frames(self, n: int) -> None:
        pass

    def update_rollouts(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


class _TqdmProgress:
    """One bar over rollouts, with frames and frames/s in its postfix."""

    def __init__(self, game: str, total: int, done: int) -> None:
        self._time = time.perf_counter
        self._bar = progress_bar(total, f"collect {game}", unit="rollout", initial=done)
        self._frames = 0
        self._start = self._time()

    def update_frames(self, n: int) -> None:
        self._frames += n
        if self._frames % 2048 < n:
            rate = self._frames / max(self._time() - self._start, 1e-9)
            self._bar.set_postfix(frames=self._frames, fps=f"{rate:,.0f}", refresh=True)

    def update_rollouts(self, n: int) -> None:
        self._bar.update(n)

    def close(self) -> None:
        self._bar.close()


def collect(
    game: str,
    n_rollouts: int,
    out_dir: str | os.PathLike,
    *,
    seed: int,
    min_len: int = 100,
    max_len: int = 1000,
    repeat_prob: float = 0.5,
    rollouts_per_shard: int = 50,
    train_fraction: float = 0.9,
    n_envs: int = 8,
    env_config: EnvConfig = EnvConfig(),
    progress: bool = True,
) -> Path:
    """Collect `n_rollouts` random-policy rollouts of `game` under `out_dir/<game>/` and return
    that folder. Resumable: intact shards are kept, damaged or missing ones are (re)generated,
    and the manifest is written last. Refuses a folder collected with other settings."""
    check_game(game)
    if n_rollouts < 2 or min_len < 1 or max_len < min_len:
        raise DatasetError(
            f"need n_rollouts >= 2 and 1 <= min_len <= max_len (got {n_rollouts}, {min_len}, {max_len})"
        )
    settings = CollectSettings(
        game=game,
        n_rollouts=n_rollouts,
        seed=seed,
        min_len=min_len,
        max_len=max_len,
        repeat_prob=repeat_prob,
        rollouts_per_shard=rollouts_per_shard,
        train_fraction=train_fraction,
        frameskip=env_config.frameskip,
        repeat_action_probability=env_config.repeat_action_probability,
    )
    # another process collecting the same game (a seed started beside this one): wait for it,
    # then find its shards complete
    folder = Path(out_dir).absolute() / game
    with exclusive(folder, what="a collection", wait=progress_write) as game_dir:
        return _collect_into(
            game_dir, settings, n_envs=n_envs, env_config=env_config, progress=progress
        )


def _collect_into(
    game_dir: Path, settings: CollectSettings, *, n_envs: int, env_config: EnvConfig, progress: bool
) -> Path:
    """`collect`'s work, in the game folder it holds the lock of."""
    game, n_rollouts, max_len = settings.game, settings.n_rollouts, settings.max_len
    _refuse_other_settings(game_dir, settings)
    for stale in game_dir.glob("*.tmp"):
        shutil.rmtree(stale) if stale.is_dir() else stale.unlink()

    shard_names = [f"shard_{k:05d}" for k in range(settings.n_shards)]
    todo = [k for k, name in enumerate(shard_names) if _shard_problem(game_dir / name) is not None]
    done_rollouts = n_rollouts - sum(len(settings.shard_ids(k)) for k in todo)
    bar = _TqdmProgress(game, n_rollouts, done_rollouts) if progress and todo else _NoProgress()
    env = (
        VectorAtari(game, max(1, min(n_envs, n_rollouts)), env_config=env_config, max_steps=max_len)
        if todo
        else None
    )
    try:
        _write_missing_shards(game_dir, settings, shard_names, set(todo), env, bar)
    finally:
        bar.close()
        if env is not None:
            env.close()
    _write_manifest(game_dir, _manifest(game_dir, settings, shard_names))
    return game_dir


def _write_missing_shards(
    game_dir: Path,
    settings: CollectSettings,
    shard_names: list[str],
    todo: set[int],
    env: VectorAtari | None,
    bar: _NoProgress | _TqdmProgress,
) -> None:
    """Write the shards in `todo` (indices into `shard_names`), each from the attempts after
    the shard before it. Shards are written by one background thread while the emulators step
    on (numpy's writes and hashlib release the GIL); at most one write is pending, so memory
    stays at two shards."""
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wmjax-shard-writer")
    pending = None
    try:
        stream, first_attempt = None, 0
        for k, name in enumerate(shard_names):
            if k not in todo:  # intact: the next shard starts after its last attempt
                meta = json.loads((game_dir / name / SHARD_META).read_text())
                first_attempt, stream = meta["attempts"][1], None
                continue
            if stream is None:
                stream = _accepted_rollouts(env, settings, first_attempt, bar)
            ids = settings.shard_ids(k)
            taken = [next(stream) for _ in ids]
            arrays = _shard_arrays([rollout for _, rollout in taken])
            meta = _shard_meta(settings, k, ids, first_attempt, taken)
            if pending is not None:
                pending.result()  # re-raises a failed write here
            pending = writer.submit(_write_shard, game_dir, name, arrays, meta)
            first_attempt = taken[-1][0] + 1
            check_stop()  # a safe point: every shard is written atomically
        if pending is not None:
            pending.result()
    finally:
        writer.shutdown(wait=True)


def _shard_meta(
    settings: CollectSettings, k: int, ids: range, first_attempt: int, taken: list[tuple]
) -> dict:
    """The recorded metadata of shard `k`: its rollouts and the attempts they came from."""
    return {
        "format_version": FORMAT_VERSION,
        "settings": settings.as_dict(),
        "shard": k,
        "rollout_ids": [ids.start, ids.stop],
        "attempts": [first_attempt, taken[-1][0] + 1],
        "lengths": [len(rollout[1]) for _, rollout in taken],
    }


def _manifest(game_dir: Path, settings: CollectSettings, shard_names: list[str]) -> dict:
    """The game's manifest, from every shard's recorded metadata."""
    shards = []
    for name in shard_names:
        meta = json.loads((game_dir / name / SHARD_META).read_text())
        shards.append(
            {
                "name": name,
                "sha256": meta["sha256"],
                "rollout_ids": meta["rollout_ids"],
                "lengths": meta["lengths"],
            }
        )
    return {"format_version": FORMAT_VERSION, "settings": settings.as_dict(), "shards": shards}


def _refuse_other_settings(game_dir: Path, settings: CollectSettings) -> None:
    candidates = [game_dir / MANIFEST] + sorted(game_dir.glob(f"shard_*/{SHARD_META}"))
    for path in candidates:
        if not path.exists():
            continue
        try:
            recorded = json.loads(path.read_text()).get("settings")
        except json.JSONDecodeError:
            continue  # a damaged shard is regenerated below
        if recorded != settings.as_dict():
            diff = {
                k: (recorded.get(k), v)
                for k, v in settings.as_dict().items()
                if recorded and recorded.get(k) != v
            }
            raise OtherSettings(path, game_dir, diff)
        return
