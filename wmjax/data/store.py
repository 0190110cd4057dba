"""The on-disk rollout dataset (design §1): its format, the writing and checking of shards, and
lazy loading.

Layout of `out_dir/<game>/`:
- `shard_00000/` ... one folder per `rollouts_per_shard` consecutive rollouts, holding
  `frames.npy` (sum T, 64, 64, 3) uint8, `actions.npy` (sum T,) int32, `rewards.npy` (sum T,)
  float32 (clipped), `dones.npy` (sum T,) float32, `offsets.npy` (R + 1,) int64 (rollout r is
  rows offsets[r]:offsets[r+1]), `scores.npy` (R,) float64 raw episode scores, and `shard.json`
  (its SHA-256, file sizes, rollout ids, lengths, seed, game), written last inside the folder.
  A shard is written under `shard_XXXXX.tmp/`, every file fsynced, then renamed.
- `manifest.json`: the settings, and every shard's name, SHA-256, rollout ids and lengths; it is
  written last (after all shards), so its presence means the game is complete.

Loading memory-maps the arrays: nothing is read until a frame is indexed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from wmjax.infra.io import fsync_dir, write_text_atomic, write_text_fsynced

FORMAT_VERSION = 1
ARRAY_FILES = ("frames", "actions", "rewards", "dones", "offsets", "scores")
MANIFEST = "manifest.json"
SHARD_META = "shard.json"


class DatasetError(RuntimeError):
    """A missing, incomplete or damaged dataset; the message names the file and the repair."""


def _meta_json(payload: dict) -> str:
    """The text of a `shard.json` or `manifest.json`."""
    return json.dumps(payload, indent=1, sort_keys=True)


# ---- writing -------------------------------------------------------------------------------------


def _hash_files(folder: Path) -> str:
    digest = hashlib.sha256()
    for name in ARRAY_FILES:
        digest.update(name.encode())
        with open(folder / f"{name}.npy", "rb") as handle:
            for block in iter(lambda: handle.read(1 << 22), b""):
                digest.update(block)
    return digest.hexdigest()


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
    write_text_fsynced(tmp / SHARD_META, _meta_json(meta))
    fsync_dir(tmp)
    final = game_dir / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    fsync_dir(game_dir)
    return meta


def _write_manifest(game_dir: Path, manifest: dict) -> None:
    """Write `game_dir/manifest.json` atomically (the last write of a collection)."""
    write_text_atomic(game_dir / MANIFEST, _meta_json(manifest))


# ---- checking ------------------------------------------------------------------------------------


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


# ---- loading -------------------------------------------------------------------------------------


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
