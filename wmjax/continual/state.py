"""A group's initial state, the keys and pools of each epoch, and the memory sizes of the
methods: the parts of the continual core that build inputs rather than compile programs
(`wmjax.continual.core`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import ExperimentConfig
from wmjax.continual.core import EarlyStopping, GroupState, LoopPrograms, stack_members
from wmjax.continual.epoch import Memory, MemoryWeights
from wmjax.continual.plan import MemberPlan
from wmjax.continual.schedule import Member
from wmjax.continual.segments import segment_template
from wmjax.data.latents import latents_bytes
from wmjax.infra.checkpoint import restore_template
from wmjax.infra.rng import (
    EpochStream,
    ExposureStream,
    ReplicationStream,
    epoch_key,
    exposure_seed,
    replication_seed,
)
from wmjax.methods import Sizes, method_of, method_strength
from wmjax.methods.base import tree_bytes
from wmjax.methods.replay import empty_reservoir, replay_capacity, segment_bytes
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.rehearsal import Rollouts, Snapshot
from wmjax.world_model.train_mdn import init_mdn_state


def initial_state(programs: LoopPrograms, members: Sequence[Member]) -> GroupState:
    """The group's state before its first epoch: both conditions of a replication start from
    the same M (and C) parameters, drawn from the replication's seed."""
    config = programs.config
    train = _initial_train(programs, [m.replication for m in members])
    stopping = EarlyStopping.fresh(len(members))
    memory = _initial_memory(programs, members, train.params)
    if programs.controller is None:
        return GroupState(
            train=train,
            snapshot=train.params,
            stopping=stopping,
            reservoir=memory.reservoir,
            penalty_state=memory.penalty_state,
        )
    controller = stack_members(
        [
            programs.controller.init(
                jax.random.fold_in(
                    jax.random.key(replication_seed(config.seed, m.replication)),
                    ReplicationStream.CONTROLLER_INIT,
                )
            )
            for m in members
        ]
    )
    penalty = _group_penalty(programs, members)
    if penalty is not None:  # C keeps a state of the penalty on its A2C loss too
        c_state = jax.vmap(penalty.init)(controller.params)
        controller = controller._replace(penalty_state=c_state)
    return GroupState(
        train,
        train.params,
        controller,
        controller.params,
        stopping,
        memory.reservoir,
        memory.penalty_state,
    )


def _initial_train(programs: LoopPrograms, replications: Sequence[int]) -> Any:
    """M's initial train state of each replication (member-stacked), from its seed alone."""
    config = programs.config
    keys = [jax.random.PRNGKey(replication_seed(config.seed, r)) for r in replications]
    return stack_members(
        [init_mdn_state(programs.model, programs.optimizer, k, config.mdn.seq_len) for k in keys]
    )


def _group_penalty(programs: LoopPrograms, members: Sequence[Member]) -> Any:
    """The penalty of the group's method, None where it has none (a group of several methods,
    `grouping = "replication"`, holds the paper's two alone: `ExperimentConfig` checks it)."""
    methods = {m.spec.name: m.spec for m in members if m.spec.penalty is not None}
    if len(methods) > 1:
        raise ValueError(f"a group holds one penalty method, got {sorted(methods)}")
    if not methods:
        return None
    (method,) = methods.values()
    return method.penalty_for(programs.config.baselines)


def _initial_memory(programs: LoopPrograms, members: Sequence[Member], params: Any) -> Memory:
    """The group method's empty reservoir and its penalty's initial state (None fields where it
    has none)."""
    reservoir = penalty_state = None
    if any(m.spec.has_reservoir for m in members):
        config = programs.config
        template = segment_template(config.mdn.seq_len, config.vae.latent_dim)
        capacity = memory_sizes(programs)["replay_capacity"]
        one = empty_reservoir(template, capacity)
        reservoir = stack_members([one] * len(members))
    penalty = _group_penalty(programs, members)
    if penalty is not None:
        penalty_state = jax.vmap(penalty.init)(params)
    return Memory(reservoir=reservoir, penalty_state=penalty_state)


def memory_sizes(programs: LoopPrograms, train_latents: dict | None = None) -> dict[str, int]:
    """The bytes each method keeps between tasks, and the reservoir's size: `snapshot_bytes`
    (M*, and C* with the controller: what pseudo-rehearsal stores), `segment_bytes` (one real
    segment), `replay_capacity` (segments; memory-matched unless `baselines` says otherwise),
    `segments_offered` (every real segment a member trains on over the run) and
    `stored_bytes` per method (`Method.stored_bytes`; with C, the penalty methods keep C*'s
    parameters too, and their importances of C; joint training the whole of `train_latents`,
    every task's encoded training data: 0 where they are not given)."""
    config = programs.config
    m_bytes = tree_bytes(param_template(programs))
    c_params = controller_template(programs)
    snapshot = m_bytes + (0 if c_params is None else tree_bytes(c_params))
    one = segment_bytes(segment_template(config.mdn.seq_len, config.vae.latent_dim))
    offered = (
        config.schedule.epochs_per_task
        * len(config.tasks)
        * config.mdn.batches_per_epoch
        * config.rehearsal.real_per_batch
    )
    capacity = replay_capacity(config, snapshot, one, offered)
    dataset = sum(latents_bytes(x) for x in (train_latents or {}).values())
    sizes = Sizes(snapshot=snapshot, segment=one, capacity=capacity, dataset=dataset)
    return {
        "snapshot_bytes": snapshot,
        "segment_bytes": one,
        "replay_capacity": capacity,
        "segments_offered": offered,
        "stored_bytes": {m: int(method_of(m).stored_bytes(sizes)) for m in config.methods},
    }


def untrained_losses(programs: LoopPrograms, test_segments: MDNBatch) -> list[list[float]]:
    """Per replication of `config.replication_ids`, every task's test loss of M's initial
    parameters (shared by all its methods): the reference of forward transfer."""
    params = _initial_train(programs, list(programs.config.replication_ids)).params
    losses = np.asarray(programs.score(params, test_segments)["loss"])
    return [[float(x) for x in row] for row in losses]


def param_template(programs: LoopPrograms) -> Any:
    """A pytree shaped like one member's M parameters (to restore saved parameters into)."""
    key = jax.random.PRNGKey(0)
    seq_len = programs.config.mdn.seq_len
    return restore_template(
        lambda: init_mdn_state(programs.model, programs.optimizer, key, seq_len).params
    )


def controller_template(programs: LoopPrograms) -> Any:
    """A pytree shaped like one member's C parameters (None without the controller)."""
    if programs.controller is None:
        return None
    return restore_template(lambda: programs.controller.init(jax.random.key(0)).params)


def pool_key(config: ExperimentConfig, replication: int, exposure: int, draw: int) -> jax.Array:
    """The key of the pool M*/C* generate for `exposure` of `replication` (draw 0 when stored,
    the epoch in the exposure with on-demand generation)."""
    return epoch_key(config.seed, replication, exposure, draw, EpochStream.POOL)


def pseudo_samples(
    programs: LoopPrograms,
    snapshot_params: Any,
    replication: int,
    exposure: int,
    draw: int = 0,
    controller_params: Any = None,
) -> Rollouts:
    """The simulated rollouts (all fields) M* (acting with C* when `controller_params` are
    given, else the random data policy) generates for `exposure`: exactly the pool the
    with-rehearsal member trained on, as the same key regenerates it."""
    rehearsal = programs.config.rehearsal
    return programs.generate(
        Snapshot(snapshot_params, controller_params),
        pool_key(programs.config, replication, exposure, draw),
        rehearsal.n_rollouts,
        rehearsal.length,
        temperature=rehearsal.temperature,
    )


def replayed_samples(
    programs: LoopPrograms,
    reservoir: Any,
    snapshot_params: Any,
    controller_params: Any,
    replication: int,
    exposure: int,
) -> Rollouts:
    """What real replay's C distils from C* on at the end of `exposure`: segments of the
    member's reservoir (as it stands then) with M*'s h and C*'s logits (`make_replay_teacher`),
    drawn with a key of (seed, replication, exposure) alone."""
    seed = exposure_seed(programs.config.seed, replication, exposure, ExposureStream.REPLAY_DISTILL)
    return programs.replay_teacher(
        snapshot_params, controller_params, reservoir, jax.random.PRNGKey(seed)
    )


def empty_pools(config: ExperimentConfig, members: Sequence[Member]) -> Rollouts:
    """Zero pools for a group (one rollout each where no member's method has a pool: never
    read)."""
    n = config.rehearsal.n_rollouts if any(m.spec.has_pool for m in members) else 1
    t, latent = config.rehearsal.length, config.vae.latent_dim
    zeros = jnp.zeros((len(members), n, t), jnp.float32)
    empty = jnp.zeros((len(members), n, t, 0), jnp.float32)
    return Rollouts(
        z=jnp.zeros((len(members), n, t, latent), jnp.float32),
        actions=jnp.zeros((len(members), n, t), jnp.int32),
        rewards=zeros,
        dones=zeros,
        policy_logits=empty,
        h=empty,
        mask=zeros,
    )


def pool_keys(
    config: ExperimentConfig, members: Sequence[Member], plans: Sequence[MemberPlan]
) -> jax.Array:
    """Every member's pool key for this epoch (member axis first)."""
    return jnp.stack(
        [
            pool_key(config, m.replication, p.position.exposure, p.draw)
            for m, p in zip(members, plans, strict=True)
        ]
    )


def train_keys(
    config: ExperimentConfig,
    members: Sequence[Member],
    plans: Sequence[MemberPlan],
    stream: EpochStream = EpochStream.M_TRAIN,
) -> jax.Array:
    """Every member's key for M's training steps this epoch (member axis first), or of another
    epoch `stream` (the reservoir's)."""
    return jnp.stack(
        [
            epoch_key(
                config.seed,
                m.replication,
                p.position.exposure,
                p.position.epoch_in_exposure,
                stream,
            )
            for m, p in zip(members, plans, strict=True)
        ]
    )


def memory_weights(
    config: ExperimentConfig, members: Sequence[Member], plans: Sequence[MemberPlan]
) -> MemoryWeights:
    """Every member's `MemoryWeights` this epoch (member axis first): the extra rows' mask, 1
    where its method's memory is in use (`plan.remembers`) else 0, and its penalty's λ
    (`method_strength`) where that memory is in use, else 0 (and 0 without a penalty)."""
    rows = [float(p.remembers) for p in plans]
    strength = [
        (method_strength(m.method, config.baselines) if m.spec.penalty is not None else 0.0)
        * p.remembers
        for m, p in zip(members, plans, strict=True)
    ]
    return MemoryWeights(jnp.asarray(rows, jnp.float32), jnp.asarray(strength, jnp.float32))
