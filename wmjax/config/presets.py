"""The three presets of the main experiment; every other experiment starts from one of them.

- `smoke`: CI-sized, tiny data and networks; shows the plumbing works.
- `cpu`: the default; the paper's M schedule at reduced data size and 6 replications, sized
  for an hour's run on 2 cores.
- `paper`: the numbers of docs/design.md exactly, for a GPU (the dataclasses' defaults).

`cpu` and `paper` compute in `auto` precision: bfloat16 where the device computes it natively
(a GPU; a CPU with AMX-BF16 or AVX512-BF16), float32 elsewhere (`wmjax.infra.hardware`).
"""

from __future__ import annotations

import dataclasses

from wmjax.config import PRESETS, ConfigError, ExperimentConfig, PrecisionConfig

# V, M, C and the generator compute their matmuls in bfloat16 where it is native (float32
# parameters, optimizer state and losses): the same percent-loss results, in less time.
AUTO_PRECISION = PrecisionConfig(compute_dtype="auto")


def _replace(config, **changes):
    return dataclasses.replace(config, **changes)


def _paper() -> ExperimentConfig:
    """The numbers of docs/design.md: the dataclasses' defaults."""
    return ExperimentConfig(
        preset="paper", out="runs/paper/seed{seed}", data_dir="data/paper", precision=AUTO_PRECISION
    )


def _cpu() -> ExperimentConfig:
    """The paper's M schedule at reduced data size, sized for a 2-core CPU."""
    base = ExperimentConfig()
    return _replace(
        base,
        preset="cpu",
        out="runs/cpu/seed{seed}",
        data_dir="data/cpu",
        # as many of the paper's 10 replications as fit the hour's budget here
        replications=6,
        precision=AUTO_PRECISION,
        data=_replace(
            base.data, rollouts_per_game=100, min_len=100, max_len=400, rollouts_per_shard=25
        ),
        vae=_replace(
            base.vae,
            epoch_samples=10_000,
            patience=3,
            max_epochs=8,
            test_samples=2_000,
            encode_batch=32,  # forward only: 3× faster than 256 on the AMD CPU (docs/timings.md)
        ),
        mdn=_replace(base.mdn, eval_segments=256),
        rehearsal=_replace(base.rehearsal, agent_rollouts=90),
        # C at the budget that fits the hour: 6,000 frames per exposure, 8 envs, episodes
        # capped at 500 steps so every game (crazy_climber too) ends episodes.
        a2c=_replace(
            base.a2c,
            n_envs=8,
            frames_per_exposure=6_000,
            distill_every=3_000,
            distill_frames=3_000,
            reward_window=3_000,
            max_episode_steps=500,
        ),
    )


def _smoke() -> ExperimentConfig:
    """CI-sized: tiny data and networks, enough to exercise every stage."""
    base = ExperimentConfig()
    return _replace(
        base,
        preset="smoke",
        out="runs/smoke/seed{seed}",
        data_dir="data/smoke",
        replications=2,
        data=_replace(
            base.data,
            rollouts_per_game=4,
            min_len=20,
            max_len=40,
            n_envs=2,
            rollouts_per_shard=2,
        ),
        vae=_replace(
            base.vae,
            epoch_samples=64,
            patience=1,
            max_epochs=2,
            test_samples=32,
            encode_batch=64,
            test_batch=64,
            patch_products=True,  # one form on every CPU: the golden numbers are this one's
        ),
        mdn=_replace(
            base.mdn,
            hidden_size=32,
            n_mixtures=2,
            seq_len=8,
            batches_per_epoch=2,
            eval_segments=8,
        ),
        a2c=_replace(
            base.a2c,
            hidden_size=32,
            n_envs=2,
            # two distillation phases and two reward windows per exposure, each window long
            # enough for every env to end an episode
            frames_per_exposure=120,
            distill_every=60,
            distill_frames=60,
            reward_window=60,
            max_episode_steps=30,
            distill_batch_rollouts=4,
        ),
        rehearsal=_replace(
            base.rehearsal,
            n_rollouts=8,
            length=8,
            real_per_batch=4,
            sim_per_batch=4,
            agent_rollouts=3,
        ),
        # two exposures per task (6 in all) still rehearse, revisit every task and forget
        schedule=_replace(base.schedule, epochs_per_task=2, exposures_per_task=2, min_epochs=1),
    )


_BUILDERS = {"paper": _paper, "cpu": _cpu, "smoke": _smoke}


def preset(name: str) -> ExperimentConfig:
    """The complete config of preset `name` (smoke | cpu | paper) of the main experiment."""
    if name not in _BUILDERS:
        raise ConfigError(f"preset={name!r} is invalid: allowed {' | '.join(PRESETS)}")
    return _BUILDERS[name]()
