"""Named random streams. Every draw of a run derives from the master seed and where it happens
(replication, exposure, epoch, step) plus the name of its stream, never from a bare integer,
so a resumed run repeats exactly what the killed one would have done and two streams never
share draws. The enum values are part of the outputs' identity: never renumber them.

- `RunStream`: numpy streams drawn once per run from the master seed.
- `ReplicationStream`: JAX keys folded into a replication's key (initial parameters).
- `EpochStream`: JAX keys of one epoch of one replication (`epoch_key`).
- `ExposureStream`: numpy seeds of one exposure of one replication (`exposure_seed`).
"""

from __future__ import annotations

import enum

import jax
import numpy as np


class RunStream(enum.IntEnum):
    """numpy streams from the master seed: `default_rng([seed, stream])`."""

    VAE_TEST_FRAMES = 2  # V's fixed test frames
    SUPP1_PSEUDO_SAMPLES = 4  # which pseudo-samples supplement 1 labels
    SUPP1_KNN_HOLDOUT = 5  # the held-out split that scores supplement 1's KNN labeller


SUPP1_TEST_LATENTS_OFFSET = 3
"""Supplement 1 draws its KNN/UMAP test latents from `default_rng(seed + 3)` (an offset seed,
kept as it was so earlier runs' numbers stay valid)."""


class ReplicationStream(enum.IntEnum):
    """JAX keys folded into `jax.random.key(replication_seed)`."""

    CONTROLLER_INIT = 2  # C's initial parameters (M's come from the unfolded key)


class EpochStream(enum.IntEnum):
    """The last value folded into an epoch's key (`epoch_key`)."""

    M_TRAIN = 0  # M's training steps: which pseudo-rollouts a batch takes, the z draws
    POOL = 1  # the pseudo-rollouts M*/C* generate (epoch = the draw: 0 when stored)


class ExposureStream(enum.IntEnum):
    """The last entropy word of an exposure's numpy seed (`exposure_seed`)."""

    CONTROLLER = 2  # C's env reset seeds, action sampling and distillation minibatches
    AGENT_DATA = 3  # the rollouts M*/C* play for data_mode 'agent'


def replication_seed(seed: int, replication: int) -> int:
    """The seed of replication r of a run with master seed `seed` (its schedule and init)."""
    return int(np.random.SeedSequence([seed, replication]).generate_state(1)[0])


def epoch_key(
    seed: int, replication: int, exposure: int, epoch_in_exposure: int, stream: EpochStream
) -> jax.Array:
    """A raw PRNG key from (seed, replication, exposure, epoch in the exposure, stream) alone."""
    key = jax.random.PRNGKey(seed)
    for value in (replication, exposure, epoch_in_exposure, int(stream)):
        key = jax.random.fold_in(key, value)
    return key


def exposure_seed(seed: int, replication: int, exposure: int, stream: ExposureStream) -> int:
    """An int seed below 2**31 from (seed, replication, exposure, stream) alone."""
    entropy = np.random.SeedSequence([seed, replication, exposure, int(stream)])
    return int(entropy.generate_state(1)[0] % 2**31)


def run_rng(seed: int, stream: RunStream) -> np.random.Generator:
    """The numpy generator of a per-run stream."""
    return np.random.default_rng([seed, int(stream)])
