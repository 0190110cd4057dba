"""The frames of simulated rollouts (`wmjax.analysis.rollout_gifs`): the chunked decoder and
the tiled, masked GIF."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image, ImageSequence

from wmjax.analysis.rollout_gifs import make_rollout_decoder, write_rollout_gif

L = 4


def read_gif(path) -> np.ndarray:
    """Every frame of the GIF at `path` as RGB, (T, h, w, 3) uint8."""
    with Image.open(path) as image:
        return np.stack([np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(image)])


def tiled(frames: np.ndarray, columns: int) -> np.ndarray:
    """Rollouts (N, T, h, w, 3) side by side, `columns` to a row, zeros where none is."""
    n, steps, height, width, _ = frames.shape
    rows = -(-n // columns)
    grid = np.zeros((steps, rows * height, columns * width, 3), np.uint8)
    for index in range(n):
        row, column = divmod(index, columns)
        grid[:, row * height : (row + 1) * height, column * width : (column + 1) * width] = frames[
            index
        ]
    return grid


def test_decoder_and_gif(tmp_path) -> None:
    def decode_fn(params, z):  # a stand-in for V's decoder: (n, L) -> (n, 8, 8, 3) in [0, 1]
        return jax.nn.sigmoid(z[:, :3] * params)[:, None, None, :] * jnp.ones((1, 8, 8, 1))

    z = jax.random.normal(jax.random.key(0), (5, 7, L))
    frames = make_rollout_decoder(decode_fn, chunk_size=4)(2.0, z)  # 35 latents: 9 chunks
    chex.assert_shape(frames, (5, 7, 8, 8, 3))
    assert frames.dtype == jnp.uint8
    expected = np.round(np.asarray(jax.nn.sigmoid(z[..., :3] * 2.0)) * 255).astype(np.uint8)
    np.testing.assert_allclose(frames[:, :, 0, 0].astype(int), expected.astype(int), atol=1)
    chunks = []  # the latents V's decoder is given per chunk, as traced

    def recording(params, z):
        chunks.append(z.shape[0])
        return decode_fn(params, z)

    whole = make_rollout_decoder(recording, chunk_size=256)(2.0, z)  # fewer than one chunk
    assert chunks == [35]  # one chunk of their own size: no padding decoded
    np.testing.assert_array_equal(whole, frames)
    mask = np.ones((5, 7))
    mask[0, 3:] = 0
    path = write_rollout_gif(tmp_path, 2, "riverraid", np.asarray(frames), mask)
    assert path.name == "m.2.riverraid.gif"
    gif = read_gif(path)
    assert gif.shape == (7, 16, 24, 3)  # 5 rollouts on a 2 × 3 grid
    # few colours: the palette holds each exactly; rollout 0 is black from its step 3 on
    masked = np.asarray(frames) * mask[:, :, None, None, None].astype(np.uint8)
    np.testing.assert_array_equal(gif, tiled(masked, 3))
    assert not gif[3:, :8, :8].any() and gif[:3, :8, :8].any()


def test_a_gif_of_many_colours_stays_close_to_its_frames(tmp_path) -> None:
    """Smooth frames of thousands of colours, as V decodes them: each GIF frame's 256-colour
    palette keeps every pixel near its colour."""
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:32, 0:32] / 31.0
    phase = rng.uniform(0, 2 * np.pi, size=(4, 6, 1, 1, 3))
    steps = np.arange(6)[None, :, None, None, None]
    waves = 0.5 + 0.5 * np.sin(3 * x[..., None] + 2 * y[..., None] + phase + 0.3 * steps)
    frames = np.round(waves * 255).astype(np.uint8)  # (4 rollouts, 6 steps, 32, 32, 3)
    assert len(np.unique(frames.reshape(-1, 3), axis=0)) > 1000
    gif = read_gif(write_rollout_gif(tmp_path, 3, "tutankham", frames))
    error = np.abs(gif.astype(int) - tiled(frames, 2))
    assert gif.shape == (6, 64, 64, 3)
    assert error.mean() < 4.0 and error.max() < 64, (error.mean(), error.max())
