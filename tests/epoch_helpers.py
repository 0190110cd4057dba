"""One member's epoch of a penalty method on the smoke M, with its step-by-step reference
(shared by the tests of EWC, SI and MAS)."""

from __future__ import annotations

import jax
import numpy as np

from wmjax.config.presets import preset
from wmjax.continual.core import build_loop_programs
from wmjax.continual.epoch import Memory, MemoryWeights, make_member_epoch
from wmjax.methods.variant import Variant
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.train_mdn import init_mdn_state, make_mdn_train_step, sample_z


def smoke_epoch(penalty):
    """One epoch of 3 steps of `penalty`'s variant on the smoke M at memory weight 0 (the
    first exposure: the penalty's pull is 0, so the steps are the plain ones), with the step
    by step reference inputs."""
    config = preset("smoke")
    programs = build_loop_programs(config)
    model, optimizer = programs.model, programs.optimizer
    state = init_mdn_state(model, optimizer, jax.random.key(0), config.mdn.seq_len)
    rng = np.random.default_rng(0)
    steps, batch, t, latent = 3, 4, config.mdn.seq_len, config.vae.latent_dim
    real = MDNBatch(
        mu=rng.standard_normal((steps, batch, t, latent)).astype(np.float16),
        logvar=np.full((steps, batch, t, latent), -2.0, np.float16),
        actions=rng.integers(0, 6, (steps, batch, t)).astype(np.int32),
        rewards=rng.choice([0.0, 1.0], (steps, batch, t)).astype(np.float32),
        dones=np.zeros((steps, batch, t), np.float32),
        mask=np.ones((steps, batch, t), np.float32),
    )
    epoch = make_member_epoch(model, optimizer, Variant(penalty=penalty), n_extra=4)
    memory = Memory(snapshot=state.params, penalty_state=penalty.init(state.params))
    key = jax.random.key(5)
    weights = MemoryWeights(rows=0.0, strength=0.0)
    after, memory, _ = jax.jit(epoch)(state, memory, real, None, weights, key, None)

    plain = make_mdn_train_step(model, optimizer)
    trajectory, current = [], state
    for s, step_key in enumerate(jax.random.split(key, steps)):
        _, z_key = jax.random.split(step_key)
        step = jax.tree.map(lambda x, s=s: x[s], real)
        z = sample_z(step.mu, step.logvar, z_key)
        new, _ = plain(current, step, z_key)
        trajectory.append((current.params, new.params, step, z))
        current = new
    return model, state, after, memory, trajectory
