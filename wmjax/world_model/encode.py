"""Encoding rollouts by V: each rollout's uint8 frames (T, 64, 64, 3) to (μ, log σ²), each
(T, L) float16, through one jitted encoder fed batches of a fixed size (so it compiles once).
Shape legend: B batch, T time (frames of one rollout), L latent dims.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.models.vae import IMAGE_SHAPE, VAE, to_unit_float


def make_vae_encoder(model: VAE) -> Callable[[Any, jax.Array], tuple[jax.Array, jax.Array]]:
    """`jax.jit`ted `(params, frames (B, 64, 64, 3) uint8) -> (μ, log σ²)`, each (B, L)
    float16."""

    def encode(params: Any, frames: jax.Array) -> tuple[jax.Array, jax.Array]:
        mu, logvar = model.apply(params, to_unit_float(frames), method=VAE.encode_frozen)
        return mu.astype(jnp.float16), logvar.astype(jnp.float16)

    return jax.jit(encode)


@dataclass
class _Unfinished:
    """A rollout whose latents are not all back yet: its frames still to encode and the
    (μ, log σ²) rows received so far."""

    left: int
    mus: list[np.ndarray] = field(default_factory=list)
    logvars: list[np.ndarray] = field(default_factory=list)


class _BatchPacker:
    """Packs the frames of consecutive rollouts into batches of exactly `batch_size` for the
    encoder and hands each batch's rows back to the rollouts they came from, oldest first."""

    def __init__(self, encode: Callable, params: Any, batch_size: int, latent_dim: int) -> None:
        self.encode, self.params = encode, params
        self.batch_size, self.latent_dim = batch_size, latent_dim
        self.pending_frames: list[np.ndarray] = []  # frames waiting for a full batch
        self.pending_count = 0
        self.unfinished: list[_Unfinished] = []

    def add(self, frames: np.ndarray) -> None:
        """Queue one rollout's frames and encode every full batch now available."""
        self.unfinished.append(_Unfinished(len(frames)))
        self.pending_frames.append(frames)
        self.pending_count += len(frames)
        if self.pending_count >= self.batch_size:
            joined = np.concatenate(self.pending_frames)
            start = 0
            while self.pending_count - start >= self.batch_size:
                self._run_batch(joined[start : start + self.batch_size])
                start += self.batch_size
            self.pending_frames = [joined[start:]]
            self.pending_count -= start

    def flush(self) -> None:
        """Encode what is left, as one zero-padded batch."""
        if self.pending_count:
            self._run_batch(np.concatenate(self.pending_frames))

    def finished(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(μ, log σ²) of each leading rollout whose frames are all encoded, in order."""
        while self.unfinished and self.unfinished[0].left == 0:
            done = self.unfinished.pop(0)
            latent = (0, self.latent_dim)
            yield (
                np.concatenate(done.mus) if done.mus else np.zeros(latent, np.float16),
                np.concatenate(done.logvars) if done.logvars else np.zeros(latent, np.float16),
            )

    def _run_batch(self, frames: np.ndarray) -> None:
        valid = len(frames)
        if valid < self.batch_size:
            padding = np.zeros((self.batch_size - valid, *frames.shape[1:]), np.uint8)
            frames = np.concatenate([frames, padding])
        mu, logvar = jax.device_get(self.encode(self.params, frames))
        offset = 0
        for owner in self.unfinished:
            if offset == valid:
                break
            take = min(owner.left, valid - offset)
            if take:
                owner.mus.append(mu[offset : offset + take])
                owner.logvars.append(logvar[offset : offset + take])
                owner.left -= take
                offset += take


def _checked_frames(frames: np.ndarray) -> np.ndarray:
    """`frames` as a numpy array; ValueError unless uint8 (T, 64, 64, 3)."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[1:] != IMAGE_SHAPE or frames.dtype != np.uint8:
        raise ValueError(f"expected uint8 frames (T, 64, 64, 3), got {frames.dtype} {frames.shape}")
    return frames


def encode_dataset(
    params: Any,
    rollout_frames: Iterable[np.ndarray],
    *,
    model: VAE,
    batch_size: int = 256,
    encoder: Callable | None = None,
) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Encode each rollout's uint8 frames (T, 64, 64, 3) to (μ, log σ²), each (T, L) float16.

    A generator, one result per input rollout, in order. Frames of consecutive rollouts are
    packed into batches of exactly `batch_size` (the last one zero-padded), so the jitted
    encoder compiles once and memory stays bounded by a few batches plus one rollout.
    Pass `encoder` (from `make_vae_encoder`) to reuse a compiled encoder across calls.
    Values are stored as float16 (about 3 significant digits, ample for sampling z).
    """
    encode = encoder if encoder is not None else make_vae_encoder(model)
    packer = _BatchPacker(encode, params, batch_size, model.latent_dim)
    for frames in rollout_frames:
        packer.add(_checked_frames(frames))
        yield from packer.finished()
    packer.flush()
    yield from packer.finished()
