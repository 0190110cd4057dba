"""The frames of simulated rollouts (`wmjax.analysis.rollout_gifs`): the chunked decoder and
the tiled, masked GIF."""

from __future__ import annotations

import chex
import imageio.v3 as iio
import jax
import jax.numpy as jnp
import numpy as np

from wmjax.analysis.rollout_gifs import make_rollout_decoder, write_rollout_gif

L = 4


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
    gif = iio.imread(path, index=None)
    assert gif.shape[0] == 7 and gif.shape[1:3] == (16, 24)  # 5 rollouts on a 2 × 3 grid
