"""Named random streams. Every draw of a run derives from the master seed and where it happens
(replication, exposure, epoch, step) plus the name of its stream, never from a bare integer,
so a resumed run repeats exactly what the killed one would have done and no two streams share
draws (`tests/test_rng.py` enumerates every stream of a run and checks that no two are equal).
The enum values are part of the outputs' identity: never renumber them.

- `Domain` × `VaeStream` / `Supp1Stream`: numpy streams and JAX keys of V and of supplement 1's
  analysis (`named_rng`, `named_key`), entropy `[seed, domain, stream, index]`.
- `ReplicationStream`: JAX keys folded into a replication's key (initial parameters).
- `EpochStream`: JAX keys of one epoch of one replication (`epoch_key`).
- `ExposureStream`: numpy seeds of one exposure of one replication (`exposure_seed`).
- the entropy of the dataset's rollouts (`collection_entropy`), of M's real batches
  (`real_batch_entropy`) and of the fixed test segments (`test_segments_seed`).
"""

from __future__ import annotations

import enum
import zlib

import jax
import numpy as np


class Domain(enum.IntEnum):
    """The second entropy word of a named stream: above 2**31, so never a replication index
    (the second word of `replication_seed`, `exposure_seed` and `real_batch_entropy`)."""

    VAE = 2**31 + 1
    SUPP1 = 2**31 + 2


class VaeStream(enum.IntEnum):
    """V's streams (`Domain.VAE`)."""

    TEST_FRAMES = 0  # which dataset test frames V is scored on (numpy)
    TEST_SUBSET = 1  # the subset of those kept when there are more than vae.test_samples (numpy)
    EPOCH_BATCHES = 2  # the frames of every batch of epoch `index` (numpy)
    INIT = 3  # V's initial parameters (JAX)
    TEST_NOISE = 4  # the fixed ε of V's test loss (JAX)


class Supp1Stream(enum.IntEnum):
    """Supplement 1's analysis streams (`Domain.SUPP1`, numpy)."""

    TEST_LATENTS = 0  # which test latents the KNN labeller and UMAP see
    PSEUDO_SAMPLES = 1  # which pseudo-samples are labelled
    KNN_HOLDOUT = 2  # the held-out split that scores the labeller
    KNN_SAMPLED_Z = 3  # the z ~ N(mu, sigma^2) of held-out test frames the labeller is scored on


def named_entropy(seed: int, domain: Domain, stream: enum.IntEnum, index: int = 0) -> list[int]:
    """The SeedSequence entropy of stream `stream` of `domain`, draw `index` (e.g. an epoch)."""
    return [seed, int(domain), int(stream), index]


def named_rng(
    seed: int, domain: Domain, stream: enum.IntEnum, index: int = 0
) -> np.random.Generator:
    """The numpy generator of `named_entropy(seed, domain, stream, index)`."""
    return np.random.default_rng(named_entropy(seed, domain, stream, index))


def named_key(seed: int, domain: Domain, stream: enum.IntEnum) -> jax.Array:
    """A raw PRNG key: `PRNGKey(seed)` folded with the domain, then the stream (two folds; an
    `epoch_key` has four)."""
    key = jax.random.fold_in(jax.random.PRNGKey(seed), int(domain))
    return jax.random.fold_in(key, int(stream))


def collection_entropy(seed: int, game: str, attempt: int) -> list[int]:
    """Rollout attempt `attempt` of `game` in a dataset of seed `seed` (crc32 of the name:
    Python salts str hashes)."""
    return [seed, zlib.crc32(game.encode()), attempt]


def real_batch_entropy(
    seed: int, replication: int, exposure: int, epoch: int, step: int
) -> list[int]:
    """M's real segments of step `step` of an epoch: the same for every condition."""
    return [seed, replication, exposure, epoch, step]


def test_segments_seed(eval_seed: int, task_index: int) -> int:
    """The fixed test segments (and their z draw) of the `task_index`-th task."""
    return eval_seed + task_index


def first_exposure_entropy(
    tasks: tuple[str, ...] | list[str],
    epochs_per_task: int,
    exposures_per_task: int,
    min_epochs: int,
) -> list[int]:
    """The duration of the fixed first exposure: the tasks and schedule sizes alone, never a
    seed, so every replication shares it."""
    return [zlib.crc32(",".join(tasks).encode()), epochs_per_task, exposures_per_task, min_epochs]


AGENT_ENV_WORD = 7
"""`[exposure_seed(AGENT_DATA), 7]`: the reset seeds of the envs M*/C* play (not C's)."""


class ReplicationStream(enum.IntEnum):
    """JAX keys folded into `jax.random.key(replication_seed)`."""

    CONTROLLER_INIT = 2  # C's initial parameters (M's come from the unfolded key)


class EpochStream(enum.IntEnum):
    """The last value folded into an epoch's key (`epoch_key`)."""

    M_TRAIN = 0  # M's training steps: which pseudo-rollouts a batch takes, the z draws
    POOL = 1  # the pseudo-rollouts M*/C* generate (epoch = the draw: 0 when stored)
    RESERVOIR = 2  # real_replay: the reservoir slots of the epoch's real segments


class ExposureStream(enum.IntEnum):
    """The last entropy word of an exposure's numpy seed (`exposure_seed`)."""

    CONTROLLER = 2  # C's env reset seeds, action sampling and distillation minibatches
    AGENT_DATA = 3  # the rollouts M*/C* play for data_mode 'agent'
    REPLAY_DISTILL = 4  # the reservoir segments real replay's C distils on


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
