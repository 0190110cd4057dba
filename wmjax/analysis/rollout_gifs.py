"""The frames of simulated rollouts, for the figures (design §7): V decodes M*'s latents
(`make_rollout_decoder`, jitted and chunked) and `write_rollout_gif` tiles up to 16 rollouts into
the animated `m.X.Y.gif` of iteration X and task Y. The generator itself is
`wmjax.world_model.rehearsal`'s."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def make_rollout_decoder(
    decode_fn: Callable[[Any, jax.Array], jax.Array], chunk_size: int = 256
) -> Callable[[Any, jax.Array], jax.Array]:
    """Jitted `decode(vae_params, z (N, T, L)) -> frames (N, T, 64, 64, 3) uint8`, where
    `decode_fn(vae_params, z (n, L)) -> images (n, 64, 64, 3)` in [0, 1] (V's decoder), run in
    chunks of at most `chunk_size` latents with `lax.map` so memory stays bounded (fewer
    latents than that are one chunk of their own size: nothing decoded is padding)."""

    def decode(vae_params: Any, z: jax.Array) -> jax.Array:
        flat = z.reshape(-1, z.shape[-1])
        n = flat.shape[0]
        size = max(1, min(chunk_size, n))
        n_chunks = -(-n // size)
        flat = jnp.pad(flat, [(0, n_chunks * size - n), (0, 0)])
        images = jax.lax.map(
            lambda chunk: decode_fn(vae_params, chunk), flat.reshape(n_chunks, size, -1)
        )
        images = images.reshape(n_chunks * size, *images.shape[2:])[:n]
        frames = jnp.round(jnp.clip(images, 0.0, 1.0) * 255.0).astype(jnp.uint8)
        return frames.reshape(*z.shape[:-1], *frames.shape[1:])

    return jax.jit(decode)


def decode_rollouts(
    decode_fn: Callable[[Any, jax.Array], jax.Array], vae_params: Any, z: jax.Array
) -> np.ndarray:
    """One-off decode of simulated latents z (N, T, L) to uint8 frames (N, T, 64, 64, 3); build
    `make_rollout_decoder` once instead when decoding repeatedly."""
    return np.asarray(make_rollout_decoder(decode_fn)(vae_params, z))


def rollout_gif_name(iteration: int, task: str | int) -> str:
    """design §7's name for the GIF of iteration X's simulated rollouts of task Y: `m.X.Y.gif`."""
    return f"m.{iteration}.{task}.gif"


def write_rollout_gif(
    directory: str | os.PathLike,
    iteration: int,
    task: str | int,
    frames: np.ndarray,
    mask: np.ndarray | None = None,
    *,
    max_rollouts: int = 16,
    fps: float = 15.0,
) -> Path:
    """Write frames (N, T, h, w, 3) uint8 of up to `max_rollouts` rollouts, tiled in a grid, as
    `directory/m.X.Y.gif`; steps masked out (after a done) are shown black. Returns the path.

    Each frame gets its own 256-colour palette from Pillow's fast octree quantizer. Pillow's
    default for an RGB frame, median cut, took 23 s for a run's 8 GIFs of 32 frames of
    256 × 256, about half the `cpu` run's figures stage; the octree takes 0.5 s, for a mean
    error of 2.5 instead of 2.1 (of 255) per channel (docs/timings.md)."""
    from PIL import Image

    frames = np.asarray(frames)[:max_rollouts]
    if mask is not None:
        frames = frames * np.asarray(mask)[: len(frames), :, None, None, None].astype(np.uint8)
    n, steps, height, width, channels = frames.shape
    columns = int(np.ceil(np.sqrt(n)))
    rows = -(-n // columns)
    grid = np.zeros((steps, rows * height, columns * width, channels), np.uint8)
    for index in range(n):
        row, column = divmod(index, columns)
        grid[:, row * height : (row + 1) * height, column * width : (column + 1) * width] = frames[
            index
        ]
    path = Path(directory) / rollout_gif_name(iteration, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")  # a kill never leaves a torn GIF under its name
    images = [Image.fromarray(frame).quantize(256, Image.Quantize.FASTOCTREE) for frame in grid]
    images[0].save(
        tmp,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=1000.0 / fps,
        loop=0,
    )
    os.replace(tmp, path)
    return path
