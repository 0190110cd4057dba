"""The on-disk rollout dataset (SPEC §1): collection with the random policy, lazy loading, and
segment / frame sampling by index.

Layout of `out_dir/<game>/`:
- `shard_00000/` ... one folder per `rollouts_per_shard` consecutive rollouts, holding
  `frames.npy` (sum T, 64, 64, 3) uint8, `actions.npy` (sum T,) int32, `rewards.npy` (sum T,)
  float32 (clipped), `dones.npy` (sum T,) float32, `offsets.npy` (R + 1,) int64 (rollout r is
  rows offsets[r]:offsets[r+1]), `scores.npy` (R,) float64 raw episode scores, and `shard.json`
  (its SHA-256, file sizes, rollout ids, lengths, seed, game), written last inside the folder.
  A shard is written under `shard_XXXXX.tmp/`, every file fsynced, then renamed.
- `manifest.json`: the settings, and every shard's name, SHA-256, rollout ids and lengths; it is
  written last (after all shards), so its presence means the game is complete.

Rollout attempt j of a game follows an action plan drawn from (seed, game, j) alone and starts
from the game's reset state (the ALE is deterministic here: no sticky actions, no noop starts);
rollout i is the i-th attempt that reaches min_len. So the bytes depend on neither the number of
parallel envs nor timing, and a collection killed at any point continues from the last intact
shard's recorded attempt and ends byte-identical to an uninterrupted one.
Loading memory-maps the arrays: nothing is read until a frame is indexed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zlib
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from wmjax.config import EnvConfig
from wmjax.envs import VectorAtari, check_game, random_policy_actions

FORMAT_VERSION = 1
ARRAY_FILES = ("frames", "actions", "rewards", "dones", "offsets", "scores")
MANIFEST = "manifest.json"
SHARD_META = "shard.json"


class DatasetError(RuntimeError):
    """A missing, incomplete or damaged dataset; the message names the file and the repair."""


# ---- collection --------------------------------------------------------------------------------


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


def attempt_actions(settings: CollectSettings, attempt: int) -> np.ndarray:
    """The random data policy's actions for rollout attempt `attempt` of a game: (max_len,) int32,
    a function of (seed, game, attempt) alone (crc32 of the name: Python salts str hashes)."""
    seed = np.random.SeedSequence([settings.seed, zlib.crc32(settings.game.encode()), attempt])
    rng = np.random.default_rng(seed)
    actions = np.empty(settings.max_len, dtype=np.int32)
    previous = np.full(1, -1, dtype=np.int32)
    for t in range(settings.max_len):
        previous = random_policy_actions(rng, previous, settings.repeat_prob)
        actions[t] = previous[0]
    return actions


def _fsync_write_json(path: Path, payload: dict) -> None:
    with open(path, "w") as handle:
        json.dump(payload, handle, indent=1, sort_keys=True)
        handle.flush()
        os.fsync(handle.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _hash_files(folder: Path) -> str:
    digest = hashlib.sha256()
    for name in ARRAY_FILES:
        digest.update(name.encode())
        with open(folder / f"{name}.npy", "rb") as handle:
            for block in iter(lambda: handle.read(1 << 22), b""):
                digest.update(block)
    return digest.hexdigest()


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


class _Pieces:
    """An array kept as the pieces it concatenates along axis 0, written without joining them."""

    def __init__(self, pieces: Sequence[np.ndarray], dtype) -> None:
        self.pieces = [np.ascontiguousarray(p, dtype=dtype) for p in pieces]
        self.dtype = np.dtype(dtype)
        rest = self.pieces[0].shape[1:]
        self.shape = (sum(len(p) for p in self.pieces), *rest)


def _shard_arrays(rollouts: list[tuple]) -> dict[str, _Pieces]:
    lengths = np.array([len(r[1]) for r in rollouts], dtype=np.int64)
    return {
        "frames": _Pieces([r[0] for r in rollouts], np.uint8),
        "actions": _Pieces([r[1] for r in rollouts], np.int32),
        "rewards": _Pieces([r[2] for r in rollouts], np.float32),
        "dones": _Pieces([r[3] for r in rollouts], np.float32),
        "offsets": _Pieces([np.concatenate([[0], np.cumsum(lengths)])], np.int64),
        "scores": _Pieces([np.array([r[4] for r in rollouts])], np.float64),
    }


def _save_npy(handle, array: _Pieces) -> None:
    """The bytes `np.save` writes for the concatenation of the pieces (format 1.0 header, C
    order), streamed piece by piece, so a shard's frames are never joined in memory."""
    header = {
        "descr": np.lib.format.dtype_to_descr(array.dtype),
        "fortran_order": False,
        "shape": array.shape,
    }
    np.lib.format.write_array_header_1_0(handle, header)
    for piece in array.pieces:
        handle.write(memoryview(piece).cast("B"))


def _write_shard(game_dir: Path, name: str, arrays: dict[str, _Pieces], meta: dict) -> dict:
    tmp = game_dir / f"{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    for key in ARRAY_FILES:
        with open(tmp / f"{key}.npy", "wb") as handle:
            _save_npy(handle, arrays[key])
            handle.flush()
            os.fsync(handle.fileno())
    meta = dict(meta)
    meta["sha256"] = _hash_files(tmp)
    meta["sizes"] = {key: (tmp / f"{key}.npy").stat().st_size for key in ARRAY_FILES}
    _fsync_write_json(tmp / SHARD_META, meta)
    _fsync_dir(tmp)
    final = game_dir / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    _fsync_dir(game_dir)
    return meta


def _shard_problem(
    folder: Path, expected: dict | None = None, *, verify_hash: bool = True
) -> str | None:
    """Why the shard in `folder` is unusable, or None when it is intact."""
    meta_path = folder / SHARD_META
    if not meta_path.exists():
        return f"{folder} has no {SHARD_META} (an interrupted write)"
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError:
        return f"{meta_path} is not valid JSON"
    if expected is not None and meta.get("sha256") != expected.get("sha256"):
        return f"{meta_path} does not match the manifest's SHA-256 for this shard"
    for key in ARRAY_FILES:
        path = folder / f"{key}.npy"
        if not path.exists():
            return f"{path} is missing"
        if path.stat().st_size != meta["sizes"][key]:
            return f"{path} is truncated or extended ({path.stat().st_size} bytes, expected {meta['sizes'][key]})"
    if verify_hash and _hash_files(folder) != meta["sha256"]:
        return f"{folder} fails its SHA-256 check (a changed byte)"
    return None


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
        import time

        from tqdm.auto import tqdm

        self._time = time.perf_counter
        self._bar = tqdm(
            total=total, initial=done, desc=f"collect {game}", unit="rollout", dynamic_ncols=True
        )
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
    game_dir = Path(out_dir).absolute() / game
    game_dir.mkdir(parents=True, exist_ok=True)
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
    # Shards are written by one background thread while the emulators step on (numpy's writes
    # and hashlib release the GIL); at most one write is pending, so memory stays at two shards.
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wmjax-shard-writer")
    pending = None
    try:
        stream, first_attempt = None, 0
        for k, name in enumerate(shard_names):
            if k not in todo:  # intact: the next shard starts after its last attempt
                first_attempt = json.loads((game_dir / name / SHARD_META).read_text())["attempts"][
                    1
                ]
                stream = None
                continue
            if stream is None:
                stream = _accepted_rollouts(env, settings, first_attempt, bar)
            ids = settings.shard_ids(k)
            taken = [next(stream) for _ in ids]
            arrays = _shard_arrays([rollout for _, rollout in taken])
            meta = {
                "format_version": FORMAT_VERSION,
                "settings": settings.as_dict(),
                "shard": k,
                "rollout_ids": [ids.start, ids.stop],
                "attempts": [first_attempt, taken[-1][0] + 1],
                "lengths": [len(rollout[1]) for _, rollout in taken],
            }
            if pending is not None:
                pending.result()  # re-raises a failed write here
            pending = writer.submit(_write_shard, game_dir, name, arrays, meta)
            first_attempt = taken[-1][0] + 1
        if pending is not None:
            pending.result()
    finally:
        writer.shutdown(wait=True)
        bar.close()
        if env is not None:
            env.close()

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
    manifest = {"format_version": FORMAT_VERSION, "settings": settings.as_dict(), "shards": shards}
    tmp = game_dir / f"{MANIFEST}.tmp"
    _fsync_write_json(tmp, manifest)
    os.replace(tmp, game_dir / MANIFEST)
    _fsync_dir(game_dir)
    return game_dir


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
            raise DatasetError(
                f"{path} was collected with other settings {diff} (recorded, requested); "
                f"use another --out or delete {game_dir}"
            )
        return


def is_complete(out_dir: str | os.PathLike, game: str, **expected) -> bool:
    """True when `out_dir/<game>/manifest.json` exists and records the `expected` settings."""
    path = Path(out_dir) / game / MANIFEST
    if not path.exists():
        return False
    try:
        recorded = json.loads(path.read_text())["settings"]
    except (json.JSONDecodeError, KeyError):
        return False
    return all(recorded.get(k) == v for k, v in expected.items())


# ---- loading ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rollout:
    """One rollout; arrays are memory-mapped views (no copy until used)."""

    id: int
    frames: np.ndarray  # (T, 64, 64, 3) uint8
    actions: np.ndarray  # (T,) int32
    rewards: np.ndarray  # (T,) float32, clipped
    dones: np.ndarray  # (T,) float32
    score: float  # raw episode score

    def __len__(self) -> int:
        return len(self.actions)


class RolloutSequence(Sequence):
    """The rollouts of one game's split, loaded lazily from memory-mapped shards."""

    def __init__(
        self, game_dir: Path, shards: list[dict], ids: range, mmaps: dict[str, dict]
    ) -> None:
        self.game_dir = game_dir
        self.ids = ids
        self._mmaps = mmaps
        self._where: list[tuple[str, int]] = []  # id -> (shard name, index within shard)
        for shard in shards:
            first, stop = shard["rollout_ids"]
            for rollout_id in range(first, stop):
                if rollout_id in ids:
                    self._where.append((shard["name"], rollout_id - first))
        by_name = {shard["name"]: shard for shard in shards}
        self.lengths = np.array(
            [by_name[name]["lengths"][i] for name, i in self._where], dtype=np.int64
        )

    def __len__(self) -> int:
        return len(self._where)

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self[i] for i in range(*index.indices(len(self)))]
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(index)
        name, i = self._where[index]
        arrays = self._mmaps[name]
        lo, hi = int(arrays["offsets"][i]), int(arrays["offsets"][i + 1])
        return Rollout(
            id=self.ids.start + index,
            frames=arrays["frames"][lo:hi],
            actions=arrays["actions"][lo:hi],
            rewards=arrays["rewards"][lo:hi],
            dones=arrays["dones"][lo:hi],
            score=float(arrays["scores"][i]),
        )


def read_manifest(out_dir: str | os.PathLike, game: str) -> dict:
    """The game's manifest; a clear DatasetError when the dataset is missing or incomplete."""
    game_dir = Path(out_dir).absolute() / game
    path = game_dir / MANIFEST
    if not path.exists():
        what = "incomplete (no manifest)" if game_dir.exists() else "missing"
        raise DatasetError(
            f"{path}: the {game} dataset is {what}; re-run `python -m wmjax.collect --games {game} "
            f"--out {out_dir}` with the same settings to finish it"
        )
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise DatasetError(f"{path} is damaged ({error}); re-run collect to rewrite it") from error


def load_split(
    out_dir: str | os.PathLike,
    game: str,
    split: Literal["train", "test", "all"],
    *,
    verify: bool = True,
) -> RolloutSequence:
    """The rollouts of `game`'s `split` (first train_fraction of ids = train, the rest = test).

    Every shard is checked first: file sizes always, SHA-256 when `verify` (reads each file
    once). A damaged shard raises DatasetError naming the file; re-running collect with the same
    settings regenerates exactly the damaged shards."""
    if split not in ("train", "test", "all"):
        raise ValueError(f"split={split!r} is invalid: allowed train | test | all")
    manifest = read_manifest(out_dir, game)
    game_dir = Path(out_dir).absolute() / game
    settings = manifest["settings"]
    n_train = int(settings["n_rollouts"] * settings["train_fraction"] + 1e-9)
    ids = {
        "train": range(0, n_train),
        "test": range(n_train, settings["n_rollouts"]),
        "all": range(0, settings["n_rollouts"]),
    }[split]
    mmaps: dict[str, dict] = {}
    for shard in manifest["shards"]:
        first, stop = shard["rollout_ids"]
        if stop <= ids.start or first >= ids.stop:
            continue
        folder = game_dir / shard["name"]
        problem = _shard_problem(folder, shard, verify_hash=verify)
        if problem is not None:
            raise DatasetError(
                f"{problem}; re-run `python -m wmjax.collect --games {game} --out {out_dir}` with "
                f"the same settings to regenerate the damaged shards"
            )
        mmaps[shard["name"]] = {
            key: np.load(folder / f"{key}.npy", mmap_mode="r") for key in ARRAY_FILES
        }
    return RolloutSequence(game_dir, manifest["shards"], ids, mmaps)


# ---- sampling ---------------------------------------------------------------------------------


def sample_segments(
    rng: np.random.Generator, lengths: np.ndarray, batch_size: int, seq_len: int
) -> tuple[np.ndarray, np.ndarray]:
    """(rollout index, start) of `batch_size` windows of `seq_len` steps: a uniformly random
    rollout among those at least `seq_len` long, then a uniformly random start in it."""
    eligible = np.nonzero(lengths >= seq_len)[0]
    if len(eligible) == 0:
        raise DatasetError(f"no rollout has {seq_len} steps (longest: {int(lengths.max())})")
    rollout = eligible[rng.integers(0, len(eligible), size=batch_size)]
    start = rng.integers(0, lengths[rollout] - seq_len + 1)
    return rollout, start


def all_segment_starts(lengths: np.ndarray, seq_len: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (rollout index, start) of a `seq_len` window in rollouts of `lengths`."""
    rollouts, starts = [], []
    for r, n in enumerate(lengths):
        if n >= seq_len:
            s = np.arange(n - seq_len + 1)
            rollouts.append(np.full(len(s), r))
            starts.append(s)
    if not rollouts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(rollouts), np.concatenate(starts)


def gather_windows(
    arrays: Sequence[np.ndarray], rollout: np.ndarray, start: np.ndarray, seq_len: int
) -> np.ndarray:
    """Stack arrays[r][s : s + seq_len] for each (r, s): (B, seq_len, ...). Reads only the
    windows from memory-mapped arrays."""
    return np.stack(
        [np.asarray(arrays[r][s : s + seq_len]) for r, s in zip(rollout, start, strict=True)]
    )


class FrameIndex:
    """Uniform access to every frame of several rollout sequences (e.g. all games' train
    splits, fully interleaved for V): frames are numbered 0..n_frames-1 across all rollouts."""

    def __init__(self, sequences: Sequence[RolloutSequence]) -> None:
        self._rollouts: list[Rollout] = [r for seq in sequences for r in seq]
        lengths = np.array([len(r) for r in self._rollouts], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(lengths)])
        self.n_frames = int(self._starts[-1])

    def __len__(self) -> int:
        return self.n_frames

    def get(self, indices: np.ndarray) -> np.ndarray:
        """Frames at flat `indices`: (B, 64, 64, 3) uint8."""
        indices = np.asarray(indices)
        rollout = np.searchsorted(self._starts, indices, side="right") - 1
        offset = indices - self._starts[rollout]
        out = np.empty((len(indices), 64, 64, 3), dtype=np.uint8)
        for k, (r, t) in enumerate(zip(rollout, offset, strict=True)):
            out[k] = self._rollouts[r].frames[t]
        return out

    __getitem__ = get  # the frame-source protocol of V's trainer

    def sample(self, rng: np.random.Generator, batch_size: int) -> np.ndarray:
        """A batch of uniformly drawn frames: (B, 64, 64, 3) uint8."""
        return self.get(rng.integers(0, self.n_frames, size=batch_size))
