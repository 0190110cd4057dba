"""The encoded dataset M trains on: per game and split, V's μ and log σ² of every frame (float16,
which keeps 3 significant digits, ample for a latent that M re-samples every batch) beside the
rollouts' actions, clipped rewards and dones, all flat with rollout offsets. Small enough to keep
in memory, stored as one uncompressed `.npz` per split, written atomically, with its SHA-256
digest beside it (`<game>.<split>.sha256`, written after the npz): a damaged, truncated or
undigested file is re-encoded from V and the dataset by the encode stage (`latents_problem`),
and `load_latents` refuses one that fails its digest.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wmjax.data import sample_segments
from wmjax.data.store import DatasetError
from wmjax.infra.io import file_sha256, write_text_atomic

FIELDS = ("mu", "logvar", "actions", "rewards", "dones", "offsets")


@dataclass(frozen=True)
class Latents:
    """One game's split: mu, logvar (F, L) float16; actions (F,) int32; rewards, dones (F,)
    float32; offsets (R + 1,) int64 (rollout r is rows offsets[r]:offsets[r + 1])."""

    mu: np.ndarray
    logvar: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    offsets: np.ndarray

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    @property
    def n_rollouts(self) -> int:
        return len(self.offsets) - 1

    def windows(
        self, rollout: np.ndarray, start: np.ndarray, seq_len: int
    ) -> dict[str, np.ndarray]:
        """The (B, seq_len, ...) windows at (rollout, start) of every per-frame field."""
        rows = self.offsets[rollout][:, None] + start[:, None] + np.arange(seq_len)[None, :]
        return {name: getattr(self, name)[rows] for name in FIELDS[:-1]}

    def sample(
        self, rng: np.random.Generator, batch_size: int, seq_len: int
    ) -> dict[str, np.ndarray]:
        """`batch_size` uniformly drawn windows (see `wmjax.data.sample_segments`)."""
        rollout, start = sample_segments(rng, self.lengths, batch_size, seq_len)
        return self.windows(rollout, start, seq_len)


def concat_latents(parts: list[Latents]) -> Latents:
    """One Latents holding every rollout of `parts`, in order (joint training's union of the
    tasks: a window drawn from it is a uniform draw over all their windows)."""
    lengths = np.concatenate([p.lengths for p in parts]).astype(np.int64)
    fields = {name: np.concatenate([getattr(p, name) for p in parts]) for name in FIELDS[:-1]}
    return Latents(**fields, offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64))


def latents_bytes(latents: Latents) -> int:
    """Bytes of every per-frame field (what a method keeping the data would store)."""
    return int(sum(getattr(latents, name).nbytes for name in FIELDS[:-1]))


def latents_path(directory: str | os.PathLike, game: str, split: str) -> Path:
    return Path(directory).absolute() / f"{game}.{split}.npz"


def digest_path(directory: str | os.PathLike, game: str, split: str) -> Path:
    return latents_path(directory, game, split).with_suffix(".sha256")


def latents_problem(directory: str | os.PathLike, game: str, split: str) -> str | None:
    """What is wrong with the stored latents of (game, split), or None where they are intact."""
    path, digest = latents_path(directory, game, split), digest_path(directory, game, split)
    if not path.exists():
        return "is missing"
    if not digest.exists():
        return f"has no SHA-256 digest ({digest.name} is missing)"
    try:
        expected = digest.read_text().strip()
    except (OSError, UnicodeDecodeError):
        expected = ""
    if file_sha256(path) != expected:
        return f"does not match its SHA-256 digest ({digest.name}): damaged or truncated"
    return None


def save_latents(directory: str | os.PathLike, game: str, split: str, latents: Latents) -> Path:
    """Write `latents` atomically (temporary file, fsync, rename), then its digest."""
    path = latents_path(directory, game, split)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    with open(tmp, "wb") as handle:
        np.savez(handle, **{name: getattr(latents, name) for name in FIELDS})
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    write_text_atomic(digest_path(directory, game, split), file_sha256(path) + "\n")
    return path


def load_latents(directory: str | os.PathLike, game: str, split: str) -> Latents:
    """The latents of (game, split); a DatasetError naming the file where it fails its digest."""
    problem = latents_problem(directory, game, split)
    if problem is not None:
        raise DatasetError(
            f"{latents_path(directory, game, split)} {problem}; run the same command again to "
            "re-encode it from V and the dataset"
        )
    with np.load(latents_path(directory, game, split)) as stored:
        return Latents(**{name: stored[name] for name in FIELDS})


def has_latents(directory: str | os.PathLike, game: str, split: str) -> bool:
    """Stored and intact (`latents_problem` is None)."""
    return latents_problem(directory, game, split) is None


def from_rollouts(rollouts, mu_logvar) -> Latents:
    """Assemble Latents from a rollout sequence and, per rollout, its (mu, logvar) (T, L)."""
    lengths = np.array([len(r) for r in rollouts], dtype=np.int64)
    mus, logvars = zip(*mu_logvar, strict=True) if len(lengths) else ((), ())
    return Latents(
        mu=np.concatenate(mus).astype(np.float16),
        logvar=np.concatenate(logvars).astype(np.float16),
        actions=np.concatenate([np.asarray(r.actions) for r in rollouts]).astype(np.int32),
        rewards=np.concatenate([np.asarray(r.rewards) for r in rollouts]).astype(np.float32),
        dones=np.concatenate([np.asarray(r.dones) for r in rollouts]).astype(np.float32),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )
