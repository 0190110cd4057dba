"""The host-side data of the continual loop: each epoch's real training segments and each
task's fixed test segments, assembled with numpy from the encoded dataset (`wmjax.data.latents`)."""

from __future__ import annotations

import jax
import numpy as np

from wmjax.continual.schedule import Position
from wmjax.data.latents import Latents
from wmjax.data.sampling import all_segment_starts
from wmjax.infra.rng import real_batch_entropy
from wmjax.world_model.batches import MDNBatch, exact_batch


def segment_template(seq_len: int, latent_dim: int) -> MDNBatch:
    """The shapes and dtypes of one real training segment as `real_epoch_batches` gives it (the
    dataset's: μ, log σ² float16; actions int32; the rest float32): what a reservoir stores."""

    def spec(shape: tuple, dtype) -> jax.ShapeDtypeStruct:
        return jax.ShapeDtypeStruct(shape, np.dtype(dtype))

    t, latent = (seq_len,), (seq_len, latent_dim)
    return MDNBatch(
        spec(latent, np.float16),
        spec(latent, np.float16),
        spec(t, np.int32),
        spec(t, np.float32),
        spec(t, np.float32),
        spec(t, np.float32),
    )


def fixed_test_segments(latents: Latents, n_segments: int, seq_len: int, seed: int) -> MDNBatch:
    """design §6 (choice): all `seq_len` windows of the test rollouts, or a fixed sample of
    `n_segments` of them, with one fixed z draw per frame; padded with masked windows to exactly
    `n_segments` so every task's set has one shape."""
    rng = np.random.default_rng(seed)
    rollout, start = all_segment_starts(latents.lengths, seq_len)
    if len(rollout) > n_segments:
        keep = np.sort(rng.choice(len(rollout), n_segments, replace=False))
        rollout, start = rollout[keep], start[keep]
    windows = latents.windows(rollout, start, seq_len)
    mu, logvar = windows["mu"].astype(np.float32), windows["logvar"].astype(np.float32)
    z = mu + np.exp(0.5 * logvar) * rng.standard_normal(mu.shape).astype(np.float32)
    pad = n_segments - len(rollout)

    def padded(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x, np.zeros((pad, *x.shape[1:]), x.dtype)]) if pad else x

    mask = padded(np.ones((len(rollout), seq_len), np.float32))
    actions = padded(windows["actions"].astype(np.int32))
    return exact_batch(
        padded(z), actions, padded(windows["rewards"]), padded(windows["dones"]), mask
    )


def real_epoch_batches(
    latents: Latents,
    *,
    seed: int,
    replication: int,
    position: Position,
    n_steps: int,
    batch_size: int,
    seq_len: int,
) -> MDNBatch:
    """The epoch's real segments (S, B, T, ...) for one replication: step s draws from
    rng(seed, replication, exposure, epoch, s) alone, so both conditions see the same batches."""
    batches = []
    for step in range(n_steps):
        rng = np.random.default_rng(
            real_batch_entropy(
                seed, replication, position.exposure, position.epoch_in_exposure, step
            )
        )
        batches.append(latents.sample(rng, batch_size, seq_len))
    stacked = {k: np.stack([b[k] for b in batches]) for k in batches[0]}
    return MDNBatch(
        mu=stacked["mu"],
        logvar=stacked["logvar"],
        actions=stacked["actions"],
        rewards=stacked["rewards"],
        dones=stacked["dones"],
        mask=np.ones(stacked["actions"].shape, np.float32),
    )
