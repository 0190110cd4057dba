"""The pure core of the continual loop: a member-stacked group state and the compiled programs
that advance it, each made by its `make_*` factory, all built once per run by `build_loop_programs`.

A group's state (`GroupState`) holds, with a leading member axis on every leaf, M's train state,
M* (the snapshot frozen at the last exposure boundary), C's state and C* when the controller is
enabled, and early stopping. Per epoch the shell (`wmjax.continual.shell`) calls, with the
member-axis masks of the epoch's plan (`wmjax.continual.plan`):

1. `begin_epoch(state, freezes, new_exposure, penalty)`: the group's penalty consolidates its
   state (`wmjax.methods.base.Penalty.consolidate`, M's and C's), then M*, C* := M, C for the
   members that start an exposure after the first; early stopping restarts for those that
   start any exposure;
2. `make_pools(M*, C*, keys, regenerates, pools)`: the members' pools of simulated rollouts,
   regenerated from M*/C* where the plan says so (`jax.vmap` over members of the generator,
   itself a `vmap` over rollouts of a `lax.scan` over time);
3. `train_and_score[variant](train, memory, real, pools, weights, keys, record_keys, active,
   test_segments)`: one epoch of M for every active member (`wmjax.continual.epoch`: a
   `lax.scan` over its batches; with extra rows a batch is the real segments followed by
   simulated rollouts or replayed segments, masked out where the memory's row weight is 0; a
   penalty method adds its penalty toward M* with its strength weight λ, 0 where its memory
   is not in use: `wmjax.continual.epoch.MemoryWeights`), then every member's test loss on
   every task; or
   `score(params, test_segments)` when no member trains. `variant` is the group's method at
   this epoch (`wmjax.methods.variant.Variant`); the paper's conditions are
   `Variant("pool")` and `Variant()`.

Every selection between members is a `jnp.where` over the member axis, so each program
compiles once for a group's shapes, whatever the exposure or epoch.
"""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.config import ExperimentConfig, MDNConfig, RehearsalConfig
from wmjax.continual.epoch import make_member_epoch
from wmjax.controller import ControllerTrainer, make_controller_trainer
from wmjax.infra.guards import finite_per_member
from wmjax.methods import Penalty, method_of
from wmjax.methods.replay import Reservoir, replay_rows, replay_teacher
from wmjax.methods.variant import Variant, epoch_variant
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.rehearsal import Rollouts, Snapshot, make_generate_fn, make_generator
from wmjax.world_model.train_mdn import (
    MDNTrainState,
    make_mdn_evaluator,
    make_mdn_optimizer,
)
from wmjax.world_model.train_vae import VAEPrograms, make_vae_programs


class EarlyStopping(NamedTuple):
    """Early stopping within an exposure (`schedule.early_stopping`), per member."""

    best: Any  # best test loss of the exposure's task so far in the exposure
    bad_epochs: Any  # epochs in a row without a decrease below `best`
    stopped: Any  # the exposure has stopped: its remaining epochs train nothing

    @staticmethod
    def fresh(n: int | None = None) -> EarlyStopping:
        shape = () if n is None else (n,)
        return EarlyStopping(
            jnp.full(shape, jnp.inf, jnp.float32),
            jnp.zeros(shape, jnp.int32),
            jnp.zeros(shape, bool),
        )


def early_stopping_update(
    state: EarlyStopping, loss: np.ndarray, active: np.ndarray, patience: int
) -> EarlyStopping:
    """After an epoch of the `active` members with test loss `loss` (of each member's current
    task): a decrease below the best resets the count, anything else adds one; at `patience`
    epochs in a row without a decrease the exposure stops. Inactive members are unchanged."""
    best, bad = np.asarray(state.best), np.asarray(state.bad_epochs)
    improved = loss < best
    new_best = np.where(active & improved, loss, best).astype(np.float32)
    new_bad = np.where(active, np.where(improved, 0, bad + 1), bad).astype(np.int32)
    stopped = np.asarray(state.stopped) | (active & (new_bad >= patience))
    return EarlyStopping(jnp.asarray(new_best), jnp.asarray(new_bad), jnp.asarray(stopped))


class GroupState(NamedTuple):
    """A group's checkpointed state; every leaf has a leading member axis."""

    train: MDNTrainState
    snapshot: Any  # M* parameters: the frozen copy from the last exposure boundary
    controller: Any = None  # C's ControllerState (None without the controller)
    controller_snapshot: Any = None  # C* parameters, frozen with M*
    stopping: Any = None  # EarlyStopping of every member
    reservoir: Any = None  # a replay method's Reservoir (`wmjax.methods.replay`), else None
    penalty_state: Any = None  # a penalty method's state of M (`Penalty.init`), else None


# ---- member-axis helpers -------------------------------------------------------------------


def stack_members(trees: Sequence[Any]) -> Any:
    """One pytree with a leading member axis from one pytree per member."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _member_rows(shard: Any, n: int) -> range:
    """The members (rows of the leading axis) an addressable shard holds."""
    rows = shard.index[0] if shard.index else slice(None)
    return range(*rows.indices(n))


def _is_sharded(leaf: Any) -> bool:
    return isinstance(leaf, jax.Array) and len(leaf.sharding.device_set) > 1


def member_slice(stacked: Any, index: int) -> Any:
    """Member `index` of a member-stacked pytree, on the device it lives on (a sharded leaf's
    own shard, `wmjax.continual.placement`, so C's phase runs where the member's M lives)."""

    def take(s: Any) -> Any:
        if not _is_sharded(s):
            return s[index]
        for shard in s.addressable_shards:
            rows = _member_rows(shard, s.shape[0])
            if index in rows:
                return shard.data[index - rows.start]
        raise IndexError(f"member {index} is on no device of this process")

    return jax.tree.map(take, stacked)


def set_member(stacked: Any, index: int, tree: Any) -> Any:
    """`stacked` with member `index` replaced by `tree` (host-side phases only); a sharded
    leaf keeps its sharding, only the member's own shard is rewritten."""

    def put(s: Any, x: Any) -> Any:
        if not _is_sharded(s):
            return s.at[index].set(x)
        shards = []
        for shard in s.addressable_shards:
            rows = _member_rows(shard, s.shape[0])
            data = shard.data
            if index in rows:
                data = data.at[index - rows.start].set(jax.device_put(x, shard.device))
            shards.append(data)
        return jax.make_array_from_single_device_arrays(s.shape, s.sharding, shards)

    return jax.tree.map(put, stacked, tree)


def select_members(mask: jax.Array, new: Any, old: Any) -> Any:
    """Per member, `new` where `mask` (bool, (members,)) else `old`: a `jnp.where` per leaf."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        return jnp.where(mask.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, new, old)


def slim(rollouts: Rollouts) -> Rollouts:
    """The fields M's rehearsal batches use (h and π are for C's distillation)."""
    n, t = rollouts.actions.shape[-2:]
    empty = jnp.zeros((*rollouts.actions.shape[:-2], n, t, 0), jnp.float32)
    return rollouts._replace(h=empty, policy_logits=empty)


# ---- the compiled programs -----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class LoopPrograms:
    """Every module and compiled program of the continual loop for one config; built once by
    `build_loop_programs` and passed to the shell, the figures, the analysis and the bench."""

    config: ExperimentConfig
    model: MDNRNN
    optimizer: Any
    controller: ControllerTrainer | None  # C's trainer (None without the controller)
    vae_encoder: Callable | None  # V's jitted encoder, for data_mode 'agent'
    vae_model: Any
    generate: Callable[..., Rollouts]  # one snapshot's pool (figures, analysis, C's phase)
    begin_epoch: Callable[..., GroupState]  # (state, freezes, new_exposure, penalty=None)
    make_pools: Callable[..., Rollouts]
    train_and_score: dict[Variant, Callable]  # the epoch program of each variant the run uses
    score: Callable[[Any, MDNBatch], dict]
    finite_per_member: Callable[[Any], jax.Array]  # (members,) bool: all values finite
    trace_counts: Counter  # traces of each compiled entry point so far (a retrace shows here)
    replay_teacher: Callable[..., Rollouts] | None = None  # real replay's C* targets (with C)


def build_loop_programs(
    config: ExperimentConfig, *, vae: VAEPrograms | None = None
) -> LoopPrograms:
    """Build M, its optimizer, C's trainer (when `a2c.enabled`) and every jitted program of the
    loop once; `vae` (V's programs, built here by default) gives C and the agent data V. Each
    compiled entry point counts its traces in `trace_counts` (the tests' check that nothing
    retraces across exposures, epochs or a resume)."""
    model = _make_mdn_model(config)
    optimizer = make_mdn_optimizer(config.mdn.learning_rate, config.mdn.grad_clip)
    vae = make_vae_programs(config.vae, config.precision.compute_dtype) if vae is None else vae
    controller = _make_controller(config, vae, model)
    controller_model = None if controller is None else controller.controller_model
    trace_counts: Counter = Counter()
    score_fn = _make_score_fn(model, config.mdn)
    return LoopPrograms(
        config=config,
        model=model,
        optimizer=optimizer,
        controller=controller,
        vae_encoder=vae.encoder if config.rehearsal.data_mode == "agent" else None,
        vae_model=vae.model,
        generate=make_generator(model, controller_model),
        begin_epoch=make_begin_epoch(trace_counts),
        make_pools=make_pools_program(model, controller_model, config.rehearsal, trace_counts),
        train_and_score={
            variant: make_train_and_score(model, optimizer, config, score_fn, trace_counts, variant)
            for variant in run_variants(config)
        },
        score=make_score(score_fn, trace_counts),
        finite_per_member=make_finite_per_member(trace_counts),
        trace_counts=trace_counts,
        replay_teacher=None
        if controller is None
        else make_replay_teacher(model, controller_model, config.rehearsal, trace_counts),
    )


def _make_mdn_model(config: ExperimentConfig) -> MDNRNN:
    """M of `config` (its latent size, `mdn` architecture and compute dtype)."""
    return MDNRNN(
        latent_dim=config.vae.latent_dim,
        hidden_size=config.mdn.hidden_size,
        n_mixtures=config.mdn.n_mixtures,
        compute_dtype=config.precision.compute_dtype,
    )


def _make_controller(
    config: ExperimentConfig, vae: VAEPrograms, model: MDNRNN
) -> ControllerTrainer | None:
    """C's trainer on V and M, or None when `a2c.enabled` is off."""
    if not config.a2c.enabled:
        return None
    return make_controller_trainer(
        config.a2c,
        vae.model,
        model,
        env_config=config.env,
        compute_dtype=config.precision.compute_dtype,
    )


def _traced(trace_counts: Counter, name: str, fn: Callable, static_argnums=()) -> Callable:
    """`fn`, jitted, counting in `trace_counts[name]` each time JAX traces it."""

    @functools.wraps(fn)
    def counted(*args):
        trace_counts[name] += 1
        return fn(*args)

    return jax.jit(counted, static_argnums=static_argnums)


def make_begin_epoch(trace_counts: Counter) -> Callable[..., GroupState]:
    """Jitted `begin_epoch(state, freezes, new_exposure, penalty=None)`, the penalty static (one
    trace per penalty and state structure, counted as "begin_epoch")."""
    jitted = _traced(trace_counts, "begin_epoch", begin_epoch, static_argnums=(3,))

    def call(state: GroupState, freezes, new_exposure, penalty: Penalty | None = None):
        return jitted(state, freezes, new_exposure, penalty)

    return call


def make_replay_teacher(
    model: MDNRNN, controller_model: Any, rehearsal: RehearsalConfig, trace_counts: Counter
) -> Callable[..., Rollouts]:
    """Jitted `replay_teacher(mdn_params, controller_params, reservoir, key) -> Rollouts`: what
    real replay's C distils on at the end of an exposure, one member's `rehearsal.n_rollouts`
    segments (at most the reservoir's capacity) drawn without replacement from its reservoir
    (`replay_rows`: unfilled slots masked out), with M*'s h and C*'s logits (`replay_teacher` of
    `wmjax.methods.replay`; traces counted as "replay_teacher")."""

    def teacher(
        mdn_params: Any, controller_params: Any, reservoir: Reservoir, key: jax.Array
    ) -> Rollouts:
        n_rows = min(reservoir.buffer.actions.shape[0], rehearsal.n_rollouts)
        rows = replay_rows(reservoir, key, n_rows)
        return replay_teacher(model, controller_model, mdn_params, controller_params, rows)

    return _traced(trace_counts, "replay_teacher", teacher)


def make_pools_program(
    model: MDNRNN, controller_model: Any, rehearsal: RehearsalConfig, trace_counts: Counter
) -> Callable[..., Rollouts]:
    """Jitted `make_pools(mdn_params, controller_params, keys, regenerates, pools) -> Rollouts`:
    per member (`jax.vmap`), a fresh pool of `rehearsal.n_rollouts` × `rehearsal.length` slim
    rollouts from its M* (and C*) where `regenerates`, else its old pool (traces counted as
    "make_pools")."""
    generate_fn = make_generate_fn(model, controller_model)

    def make_pools(
        mdn_params: Any, controller_params: Any, keys: jax.Array, regenerates: jax.Array, pools
    ) -> Rollouts:
        temperature = jnp.asarray(rehearsal.temperature, jnp.float32)

        def one(params: Any, c_params: Any, key: jax.Array) -> Rollouts:
            snapshot = Snapshot(params, c_params)
            return slim(
                generate_fn(
                    snapshot, key, rehearsal.n_rollouts, rehearsal.length, temperature=temperature
                )
            )

        fresh = jax.vmap(one)(mdn_params, controller_params, keys)
        return select_members(regenerates, fresh, pools)

    return _traced(trace_counts, "make_pools", make_pools)


def _make_score_fn(model: MDNRNN, mdn: MDNConfig) -> Callable[[Any, MDNBatch], dict]:
    """The pure `score(params, segments)`: every member's (`jax.vmap` over params) test loss
    on every task's segments (`jax.vmap` over the tasks' leading axis)."""
    evaluate = make_mdn_evaluator(model, chunk_size=min(128, mdn.eval_segments))

    def score(params: Any, segments: MDNBatch) -> dict:
        per_member = lambda p: jax.vmap(lambda seg: evaluate(p, seg))(segments)  # noqa: E731
        return jax.vmap(per_member)(params)

    return score


def make_score(score_fn: Callable, trace_counts: Counter) -> Callable[[Any, MDNBatch], dict]:
    """Jitted `score_fn` (`_make_score_fn`; traces counted as "score")."""
    return _traced(trace_counts, "score", score_fn)


def run_variants(config: ExperimentConfig) -> list[Variant]:
    """Every epoch variant the methods of `config` use (`wmjax.methods.variant.epoch_variant`
    before and after the first exposure)."""
    variants = []
    for method in config.methods:
        for on in (False, True):
            variant = epoch_variant([method_of(method)], np.array([on]), config.baselines)
            if variant not in variants:
                variants.append(variant)
    return variants


def variant_name(variant: Variant) -> str:
    """The trace-count name of a variant's program: what it declares, field by field."""
    penalty = "none" if variant.penalty is None else variant.penalty.name
    return (
        f"train_and_score[rows={variant.rows},penalty={penalty},"
        f"fills_reservoir={variant.fills_reservoir}]"
    )


def make_train_and_score(
    model: MDNRNN,
    optimizer: Any,
    config: ExperimentConfig,
    score_fn: Callable,
    trace_counts: Counter,
    variant: Variant,
) -> Callable:
    """Jitted `train_and_score(train, memory, real, pools, weights, keys, record_keys, active,
    segments) -> (train, memory, losses, scores)`: one epoch of `variant`
    (`wmjax.continual.epoch.make_member_epoch`) of every member, kept where `active`, then
    `score_fn` of the new parameters (traces counted as `variant_name(variant)`)."""
    rehearsal = config.rehearsal
    member_epoch = make_member_epoch(
        model,
        optimizer,
        variant,
        n_extra=rehearsal.sim_per_batch,
    )

    def train_and_score(train, memory, real, pools, weights, keys, record_keys, active, segments):
        axis = lambda x: None if x is None else 0  # noqa: E731
        in_axes = (0, 0, 0, axis(pools), 0, 0, axis(record_keys))
        epoch = jax.vmap(member_epoch, in_axes=in_axes)
        new_train, new_memory, losses = epoch(
            train, memory, real, pools, weights, keys, record_keys
        )
        new_train = select_members(active, new_train, train)
        new_memory = select_members(active, new_memory, memory)
        return new_train, new_memory, losses, score_fn(new_train.params, segments)

    return _traced(trace_counts, variant_name(variant), train_and_score)


def make_finite_per_member(trace_counts: Counter) -> Callable[[Any], jax.Array]:
    """Jitted `finite_per_member` (traces counted as "finite_per_member")."""
    return _traced(trace_counts, "finite_per_member", finite_per_member)


def begin_epoch(
    state: GroupState,
    freezes: jax.Array,
    new_exposure: jax.Array,
    penalty: Penalty | None = None,
) -> GroupState:
    """Where `freezes`: `penalty` consolidates its states of M and C over the exposure just
    ended (`Penalty.consolidate`, θ against the M*/C* frozen at its start), then M*, C* := M, C;
    restart early stopping where `new_exposure`."""
    penalty_state = _consolidated(
        penalty, state.penalty_state, state.train.params, state.snapshot, freezes
    )
    controller = state.controller
    c_snapshot = state.controller_snapshot
    if controller is not None:
        controller = controller._replace(
            penalty_state=_consolidated(
                penalty, controller.penalty_state, controller.params, c_snapshot, freezes
            )
        )
        c_snapshot = select_members(freezes, state.controller.params, c_snapshot)
    snapshot = select_members(freezes, state.train.params, state.snapshot)
    n = freezes.shape[0]
    stopping = select_members(new_exposure, EarlyStopping.fresh(n), state.stopping)
    return state._replace(
        snapshot=snapshot,
        controller=controller,
        controller_snapshot=c_snapshot,
        stopping=stopping,
        penalty_state=penalty_state,
    )


def _consolidated(
    penalty: Penalty | None, penalty_state: Any, params: Any, anchor: Any, freezes: jax.Array
) -> Any:
    """Each member's penalty state consolidated where `freezes`; None stays None."""
    if penalty is None or penalty_state is None:
        return penalty_state
    consolidated = jax.vmap(penalty.consolidate)(penalty_state, params, anchor)
    return select_members(freezes, consolidated, penalty_state)
