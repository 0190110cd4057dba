"""Every random stream a run uses, enumerated for one master seed from the functions of
`wmjax.infra.rng` that the run calls, over every replication, exposure, epoch and step of the
experiment's `cpu` preset: no two numpy streams start from the same SeedSequence state and no
two JAX keys are equal (two equal streams would share draws)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from wmjax.continual.schedule import schedules_for
from wmjax.infra import rng
from wmjax.pipeline.experiments import load_experiment

SEED = 0


def numpy_streams(config) -> dict[tuple, list[int]]:
    """(name, indices) -> SeedSequence entropy of every numpy stream (and every parent
    sequence whose output seeds one) of a run of `config`."""
    streams: dict[tuple, list[int]] = {}
    seed = config.seed
    for game in config.vae_games:
        for attempt in range(2 * config.data.rollouts_per_game):
            streams["collection", game, attempt] = rng.collection_entropy(
                config.data.seed, game, attempt
            )
    s = config.schedule
    streams["first exposure"] = rng.first_exposure_entropy(
        config.tasks, s.epochs_per_task, s.exposures_per_task, s.min_epochs
    )
    for j in range(len(config.tasks)):
        streams["test segments", j] = [rng.test_segments_seed(config.mdn.eval_seed, j)]
    for stream in rng.VaeStream:
        if stream not in (rng.VaeStream.INIT, rng.VaeStream.TEST_NOISE):
            epochs = config.vae.max_epochs + 1 if stream == rng.VaeStream.EPOCH_BATCHES else 1
            for epoch in range(epochs):
                streams["V", stream.name, epoch] = rng.named_entropy(
                    seed, rng.Domain.VAE, stream, epoch
                )
    for stream in rng.Supp1Stream:
        streams["supp1", stream.name] = rng.named_entropy(seed, rng.Domain.SUPP1, stream)
    for r, schedule in enumerate(schedules_for(config)):
        streams["replication", r] = [seed, r]
        streams["schedule", r] = [rng.replication_seed(seed, r)]
        for e, exposure in enumerate(schedule):
            for stream in rng.ExposureStream:
                streams["exposure", r, e, stream.name] = [seed, r, e, int(stream)]
            x_controller = rng.exposure_seed(seed, r, e, rng.ExposureStream.CONTROLLER)
            x_agent = rng.exposure_seed(seed, r, e, rng.ExposureStream.AGENT_DATA)
            streams["C envs", r, e] = [x_controller]
            streams["agent envs", r, e] = [x_agent, rng.AGENT_ENV_WORD]
            for epoch in range(exposure.epochs):
                for step in range(config.mdn.batches_per_epoch):
                    streams["real batch", r, e, epoch, step] = rng.real_batch_entropy(
                        seed, r, e, epoch, step
                    )
    return streams


def jax_keys(config) -> dict[tuple, jax.Array]:
    keys = {
        ("V", s.name): rng.named_key(config.seed, rng.Domain.VAE, s)
        for s in (rng.VaeStream.INIT, rng.VaeStream.TEST_NOISE)
    }
    fold = jax.jit(rng.epoch_key, static_argnums=(4,))
    for r, schedule in enumerate(schedules_for(config)):
        m_init = jax.random.key(rng.replication_seed(config.seed, r))
        keys["M init", r] = jax.random.key_data(m_init)
        keys["C init", r] = jax.random.key_data(
            jax.random.fold_in(m_init, rng.ReplicationStream.CONTROLLER_INIT)
        )
        for e, exposure in enumerate(schedule):
            for stream in rng.ExposureStream:
                x = rng.exposure_seed(config.seed, r, e, stream)
                keys["exposure key", r, e, stream.name] = jax.random.PRNGKey(x)
            for epoch in range(exposure.epochs):
                for stream in rng.EpochStream:
                    keys["epoch", r, e, epoch, stream.name] = fold(config.seed, r, e, epoch, stream)
    return keys


def assert_unique(states: dict[tuple, tuple]) -> None:
    seen: dict[tuple, tuple] = {}
    for name, state in states.items():
        assert state not in seen, f"streams {seen[state]} and {name} are equal"
        seen[state] = name


@pytest.mark.parametrize("experiment", ["main", "supp1", "supp2"])
def test_no_two_streams_of_a_run_are_equal(experiment: str) -> None:
    config = load_experiment(experiment).config("cpu")
    streams = numpy_streams(config)
    assert_unique(
        {k: tuple(np.random.SeedSequence(v).generate_state(4)) for k, v in streams.items()}
    )
    assert_unique({k: tuple(np.asarray(v).tolist()) for k, v in jax_keys(config).items()})
    assert len(streams) > 10_000  # every step of every epoch was enumerated


def test_the_old_layout_collided() -> None:
    """The reason for the V domain: V's epoch-2 shuffle used to be `default_rng((seed, 2))`,
    the same SeedSequence as replication 2's seed; the checker sees that."""
    with pytest.raises(AssertionError, match="equal"):
        assert_unique(
            {
                name: tuple(np.random.SeedSequence(e).generate_state(4))
                for name, e in {"old V epoch 2": [SEED, 2], "replication 2": [SEED, 2]}.items()
            }
        )
