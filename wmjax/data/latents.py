"""The encoded dataset M trains on: per game and split, V's μ and log σ² of every frame (float16,
which keeps 3 significant digits, ample for a latent that M re-samples every batch) beside the
rollouts' actions, clipped rewards and dones, all flat with rollout offsets. Small enough to keep
in memory (the paper scale is ~60 MB per game), stored as one uncompressed `.npz` per split,
written atomically.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wmjax.data import sample_segments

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


def latents_path(directory: str | os.PathLike, game: str, split: str) -> Path:
    return Path(directory).absolute() / f"{game}.{split}.npz"


def save_latents(directory: str | os.PathLike, game: str, split: str, latents: Latents) -> Path:
    """Write `latents` atomically (temporary file, fsync, rename)."""
    path = latents_path(directory, game, split)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.npz")
    with open(tmp, "wb") as handle:
        np.savez(handle, **{name: getattr(latents, name) for name in FIELDS})
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)
    return path


def load_latents(directory: str | os.PathLike, game: str, split: str) -> Latents:
    with np.load(latents_path(directory, game, split)) as stored:
        return Latents(**{name: stored[name] for name in FIELDS})


def has_latents(directory: str | os.PathLike, game: str, split: str) -> bool:
    return latents_path(directory, game, split).exists()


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
