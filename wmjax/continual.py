"""The continual-learning loop for M (SPEC §5, §6): exposures, paired conditions, replications.

A *member* is one (replication, condition) pair. Members train in lockstep over the run's global
epochs: every replication has the same number of epochs, so any set of members can run as one
`jax.vmap`-ed program over stacked parameters (`vmap_replications`: one group per condition over
all replications; otherwise one group per member). Per global epoch and member:

1. At the start of an exposure after the first, freeze the current parameters as M* and, for
   the `with_rehearsal` member, generate the exposure's simulated rollouts from M*.
2. Train `batches_per_epoch` steps (one jitted `lax.scan`). With rehearsal a batch holds the
   task's real segments followed by simulated rollouts; without (and in the first exposure,
   which never rehearses) the real segments alone. Both conditions see the same real batches,
   z draws and initial parameters.
3. Score M on the fixed test segments of every task.
4. Append the epoch's metrics to `log.jsonl`.
5. With the controller enabled (`a2c.enabled`), for every member whose exposure ends with this
   epoch: train C on the exposure's task in real envs (`wmjax.train_controller`), acting on V's
   z and the just-trained M's h; with rehearsal (after the first exposure) C also distills from
   C* on the exposure's pseudo-samples, which M*/C* generated (the very rollouts M rehearsed
   on: the same key regenerates them, so the pool is never stored twice). The exposure's
   episodes and median-reward windows go to `rewards.jsonl`.
6. Checkpoint the group (M and C parameters, optimizer states, M*/C* snapshots, epoch index).
   Every random draw derives from (seed, replication, exposure, epoch, step), so a resumed run
   repeats exactly what the killed one would have done; a kill during C's training resumes
   from the epoch before (M's last epoch of the exposure is recomputed identically).

At an exposure boundary M and C are frozen together as M*, C*; from then on the simulated
rollouts carry C*'s actions and logits (without C, the random data policy's actions).
Both conditions of a replication start from the same M and C parameters and C sees the same
env seeds in every exposure, so the conditions stay paired.
"""

from __future__ import annotations

import functools
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from wmjax.checkpoint import restore_checkpoint, save_checkpoint
from wmjax.config import A2CConfig, EnvConfig, ExperimentConfig, VAEConfig
from wmjax.latents import Latents
from wmjax.metrics import CONDITIONS
from wmjax.models.mdn_rnn import MDNRNN
from wmjax.rehearsal import Rollouts, Snapshot, make_generator, make_rehearsal_batch
from wmjax.schedule import Exposure, default_first, given_schedule, make_schedule
from wmjax.train_mdn import (
    MDNBatch,
    MDNTrainState,
    exact_batch,
    init_mdn_state,
    make_mdn_evaluator,
    make_mdn_optimizer,
    make_mdn_train_step,
)


@dataclass(frozen=True)
class Member:
    """One (replication, condition) of the experiment."""

    replication: int
    condition: str

    @property
    def rehearses(self) -> bool:
        return self.condition == "with_rehearsal"

    @property
    def name(self) -> str:
        return f"rep{self.replication}.{self.condition}"


class Position(NamedTuple):
    """Where a global epoch falls in a schedule."""

    exposure: int
    epoch_in_exposure: int
    task: str


def replication_seed(seed: int, replication: int) -> int:
    """The seed of replication r of a run with master seed `seed` (its schedule and init)."""
    return int(np.random.SeedSequence([seed, replication]).generate_state(1)[0])


def schedules_for(config: ExperimentConfig) -> list[list[Exposure]]:
    """Every replication's exposure order; the first exposure is shared by all of them."""
    sizes = dict(
        epochs_per_task=config.schedule.epochs_per_task,
        exposures_per_task=config.schedule.exposures_per_task,
        min_epochs=config.schedule.min_epochs,
    )
    if config.schedule.order == "given":
        return [
            given_schedule(config.tasks, seed=replication_seed(config.seed, r), **sizes)
            for r in range(config.replications)
        ]
    first = default_first(config.tasks, **sizes)
    return [
        make_schedule(config.tasks, seed=replication_seed(config.seed, r), first=first, **sizes)
        for r in range(config.replications)
    ]


def position(schedule: Sequence[Exposure], epoch: int) -> Position:
    start = 0
    for index, (task, epochs) in enumerate(schedule):
        if epoch < start + epochs:
            return Position(index, epoch - start, task)
        start += epochs
    raise IndexError(f"epoch {epoch} is past the schedule's {start} epochs")


def member_groups(config: ExperimentConfig) -> list[list[Member]]:
    """Members that train together as one vmapped program: with `vmap_replications` one group
    per condition (all replications), else one group per member. A group never mixes
    conditions, so the group without rehearsal trains on its real batches alone (no masked
    simulated half to compute)."""
    if config.vmap_replications:
        return [[Member(r, c) for r in range(config.replications)] for c in CONDITIONS]
    return [[Member(r, c)] for r in range(config.replications) for c in CONDITIONS]


def fixed_test_segments(latents: Latents, n_segments: int, seq_len: int, seed: int) -> MDNBatch:
    """SPEC §6 [decision]: all `seq_len` windows of the test rollouts, or a fixed sample of
    `n_segments` of them, with one fixed z draw per frame; padded with masked windows to exactly
    `n_segments` so every task's set has one shape."""
    from wmjax.data import all_segment_starts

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
            [seed, replication, position.exposure, position.epoch_in_exposure, step]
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


def epoch_key(seed: int, replication: int, position: Position, purpose: int) -> jax.Array:
    """A raw PRNG key from (seed, replication, exposure, epoch, purpose) alone."""
    key = jax.random.PRNGKey(seed)
    for value in (replication, position.exposure, position.epoch_in_exposure, purpose):
        key = jax.random.fold_in(key, value)
    return key


def _slim(rollouts: Rollouts) -> Rollouts:
    """The fields M's rehearsal batches use (h and π are for C's distillation)."""
    n, t = rollouts.actions.shape
    empty = jnp.zeros((n, t, 0), jnp.float32)
    return rollouts._replace(h=empty, policy_logits=empty)


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _set_member(stacked: Any, index: int, tree: Any) -> Any:
    return jax.tree.map(lambda s, x: s.at[index].set(x), stacked, tree)


def _member(stacked: Any, index: int) -> Any:
    return jax.tree.map(lambda s: s[index], stacked)


class Programs(NamedTuple):
    """The modules, optimizer and compiled entry points of the loop, built once per setting."""

    model: MDNRNN
    optimizer: Any
    generate: Callable[..., Rollouts]
    epoch_fns: dict[bool, Callable]
    eval_fn: Callable


@functools.lru_cache(maxsize=8)
def compiled_programs(
    *,
    latent_dim: int,
    hidden_size: int,
    n_mixtures: int,
    learning_rate: float,
    grad_clip: float,
    n_real: int,
    n_sim: int,
    eval_chunk: int,
    controller_hidden: int | None = None,
) -> Programs:
    """Build M, its optimizer and the jitted programs once per process for each setting, so
    runners of the same sizes (replications, resumed runs, tests) share their compiles. With
    `controller_hidden`, the generator acts with C* (a Controller of that hidden size)."""
    from wmjax.models.controller import Controller

    model = MDNRNN(latent_dim=latent_dim, hidden_size=hidden_size, n_mixtures=n_mixtures)
    controller = (
        None
        if controller_hidden is None
        else Controller(n_actions=model.n_actions, hidden_size=controller_hidden)
    )
    optimizer = make_mdn_optimizer(learning_rate, grad_clip)
    epoch_fns = {
        with_sim: _make_epoch_fn(model, optimizer, n_real, n_sim, with_sim)
        for with_sim in (True, False)
    }
    return Programs(
        model,
        optimizer,
        make_generator(model, controller),
        epoch_fns,
        _make_eval_fn(model, eval_chunk),
    )


@functools.lru_cache(maxsize=4)
def compiled_controller(a2c: A2CConfig, env: EnvConfig, vae: VAEConfig, mdn_model: MDNRNN):
    """C's trainer (modules, optimizer, jitted act/update/distill) once per process per setting."""
    from wmjax.train_controller import make_controller_trainer
    from wmjax.train_vae import make_vae

    return make_controller_trainer(a2c, make_vae(vae), mdn_model, env_config=env)


def _make_epoch_fn(model: MDNRNN, optimizer: Any, n_real: int, n_sim: int, with_sim: bool):
    """Jitted `(states, real, pools, use_sim, keys) -> (states, losses)` over stacked members:
    one epoch as a `lax.scan` over its steps. With `with_sim`, each batch is the real segments
    followed by `n_sim` rollouts from the member's pool (masked out where use_sim is 0);
    without, the real segments alone (pools and use_sim unused)."""
    train_step = make_mdn_train_step(model, optimizer)

    def member_epoch(
        state: MDNTrainState, real: MDNBatch, pool: Rollouts, use_sim: jax.Array, key: jax.Array
    ):
        def body(state, inputs):
            real_step, step_key = inputs
            pick_key, z_key = jax.random.split(step_key)
            if with_sim:
                batch = make_rehearsal_batch(real_step, pool, pick_key, n_sim=n_sim)
                batch = batch._replace(mask=batch.mask.at[n_real:].multiply(use_sim))
            else:
                batch = real_step
            state, metrics = train_step(state, batch, z_key)
            return state, metrics["loss"]

        keys = jax.random.split(key, real.actions.shape[0])
        return jax.lax.scan(body, state, (real, keys))

    return jax.jit(jax.vmap(member_epoch))


def _make_eval_fn(model: MDNRNN, chunk_size: int):
    """Jitted `(stacked params, stacked task segments) -> {loss, gmm, reward, done}` shaped
    (members, tasks)."""
    evaluate = make_mdn_evaluator(model, chunk_size=chunk_size)

    def per_member(params, segments):
        return jax.vmap(lambda seg: evaluate(params, seg))(segments)

    return jax.jit(jax.vmap(per_member, in_axes=(0, None)))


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


class ContinualRunner:
    """Builds the jitted programs once and runs member groups through the whole schedule."""

    def __init__(
        self,
        config: ExperimentConfig,
        train_latents: dict[str, Latents],
        test_latents: dict[str, Latents],
        out_dir: str | os.PathLike,
        *,
        vae_params: Any = None,
        progress: bool = True,
        log: Callable[[str], None] = print,
    ) -> None:
        """`vae_params` (V's trained parameters) are needed when the controller is enabled: C
        acts on V's encoding of the real frames."""
        if config.a2c.enabled and vae_params is None:
            raise ValueError("a2c.enabled needs vae_params: C acts on V's latents of real frames")
        self.config = config
        self.vae_params = vae_params
        self.out = Path(out_dir).absolute()
        self.train_latents = train_latents
        self.progress = progress
        self.log = log
        self.schedules = schedules_for(config)
        self.total_epochs = sum(e.epochs for e in self.schedules[0])
        mdn = config.mdn
        programs = compiled_programs(
            latent_dim=config.vae.latent_dim,
            hidden_size=mdn.hidden_size,
            n_mixtures=mdn.n_mixtures,
            learning_rate=mdn.learning_rate,
            grad_clip=mdn.grad_clip,
            n_real=config.rehearsal.real_per_batch,
            n_sim=config.rehearsal.sim_per_batch,
            eval_chunk=min(128, mdn.eval_segments),
            controller_hidden=config.a2c.hidden_size if config.a2c.enabled else None,
        )
        self.model, self.optimizer = programs.model, programs.optimizer
        self.generate, self._epoch_fns, self._eval_fn = (
            programs.generate,
            programs.epoch_fns,
            programs.eval_fn,
        )
        self._agent_cache: dict[tuple[str, int], Latents] = {}
        self._encoder = None
        self.controller_trainer = (
            compiled_controller(config.a2c, config.env, config.vae, self.model)
            if config.a2c.enabled
            else None
        )
        self.test_segments = _stack(
            [
                fixed_test_segments(
                    test_latents[t], mdn.eval_segments, mdn.seq_len, mdn.eval_seed + j
                )
                for j, t in enumerate(config.tasks)
            ]
        )

    # ---- pieces ----

    def _initial_state(self, members: Sequence[Member]) -> GroupState:
        states = []
        for member in members:  # both conditions of a replication start from the same params
            key = jax.random.PRNGKey(replication_seed(self.config.seed, member.replication))
            states.append(init_mdn_state(self.model, self.optimizer, key, self.config.mdn.seq_len))
        train = _stack(states)
        stopping = EarlyStopping.fresh(len(members))
        if self.controller_trainer is None:
            return GroupState(train=train, snapshot=train.params, stopping=stopping)
        controller = _stack(
            [
                self.controller_trainer.init(
                    jax.random.fold_in(
                        jax.random.key(replication_seed(self.config.seed, m.replication)), 2
                    )
                )
                for m in members
            ]
        )
        return GroupState(train, train.params, controller, controller.params, stopping)

    def param_template(self) -> Any:
        """A pytree shaped like one member's M parameters (to restore saved parameters into)."""
        return init_mdn_state(
            self.model, self.optimizer, jax.random.PRNGKey(0), self.config.mdn.seq_len
        ).params

    def controller_template(self) -> Any:
        """A pytree shaped like one member's C parameters (None without the controller)."""
        if self.controller_trainer is None:
            return None
        return self.controller_trainer.init(jax.random.key(0)).params

    def _empty_pool(self, n: int | None = None) -> Rollouts:
        n, t, latent = (
            n or self.config.rehearsal.n_rollouts,
            self.config.rehearsal.length,
            self.config.vae.latent_dim,
        )
        zeros = jnp.zeros((n, t), jnp.float32)
        return Rollouts(
            z=jnp.zeros((n, t, latent), jnp.float32),
            actions=jnp.zeros((n, t), jnp.int32),
            rewards=zeros,
            dones=zeros,
            policy_logits=jnp.zeros((n, t, 0), jnp.float32),
            h=jnp.zeros((n, t, 0), jnp.float32),
            mask=zeros,
        )

    def pseudo_samples(
        self,
        snapshot_params: Any,
        replication: int,
        exposure: int,
        draw: int = 0,
        controller_params: Any = None,
    ) -> Rollouts:
        """The simulated rollouts M* (acting with C* when `controller_params` are given, else
        the random data policy) generates for `exposure`: once at its start (`stored`
        generation, draw 0), or afresh for every epoch (`on_demand`, draw = epoch in the
        exposure). Deterministic in (seed, replication, exposure, draw)."""
        key = epoch_key(self.config.seed, replication, Position(exposure, draw, ""), purpose=1)
        rehearsal = self.config.rehearsal
        return self.generate(
            Snapshot(snapshot_params, controller_params),
            key,
            rehearsal.n_rollouts,
            rehearsal.length,
            temperature=rehearsal.temperature,
        )

    def _positions(self, members: Sequence[Member], epoch: int) -> list[Position]:
        return [position(self.schedules[m.replication], epoch) for m in members]

    # ---- the loop ----

    def run_group(self, group_index: int, members: Sequence[Member]) -> None:
        """Train `members` through every epoch, resuming from the group's last checkpoint."""
        from tqdm.auto import tqdm

        ckpt_dir = self.out / "checkpoints" / f"group{group_index}"
        state = self._initial_state(members)
        start_epoch = 0
        restored = restore_checkpoint(ckpt_dir, state)  # None when there is no checkpoint
        if restored is not None:
            start_epoch, state, _ = restored
        if start_epoch >= self.total_epochs:
            return

        rehearses = any(m.rehearses for m in members)
        pools = _stack([self._empty_pool(None if rehearses else 1) for _ in members])
        on_demand = self.config.rehearsal.generation == "on_demand"

        bar = tqdm(
            total=self.total_epochs,
            initial=start_epoch,
            desc=f"M group {group_index + 1}/{len(member_groups(self.config))}",
            unit="epoch",
            disable=not self.progress,
            dynamic_ncols=True,
        )
        for epoch in range(start_epoch, self.total_epochs):
            positions = self._positions(members, epoch)
            snapshot, train = state.snapshot, state.train
            c_snapshot = state.controller_snapshot
            for i, (member, pos) in enumerate(zip(members, positions, strict=True)):
                if pos.epoch_in_exposure == 0 and pos.exposure >= 1:  # freeze M* (and C*)
                    params = _member(train.params, i)
                    snapshot = _set_member(snapshot, i, params)
                    c_params = None
                    if c_snapshot is not None:
                        c_params = _member(state.controller.params, i)
                        c_snapshot = _set_member(c_snapshot, i, c_params)
                    self._save_exposure_params(member, pos.exposure - 1, params, c_params)
                fresh = pos.epoch_in_exposure == 0 or epoch == start_epoch or on_demand
                if member.rehearses and pos.exposure >= 1 and fresh:  # (re)build from M*/C*
                    draw = pos.epoch_in_exposure if on_demand else 0
                    pool = self.pseudo_samples(
                        _member(snapshot, i),
                        member.replication,
                        pos.exposure,
                        draw,
                        None if c_snapshot is None else _member(c_snapshot, i),
                    )
                    pools = _set_member(pools, i, _slim(pool))
            stopping = jax.tree.map(jnp.asarray, state.stopping)
            for i, pos in enumerate(positions):  # a new exposure: early stopping starts afresh
                if pos.epoch_in_exposure == 0:
                    stopping = _set_member(stopping, i, EarlyStopping.fresh())
            active = ~np.asarray(stopping.stopped)
            sources = [
                self._real_latents(member, pos, snapshot, c_snapshot, i)
                for i, (member, pos) in enumerate(zip(members, positions, strict=True))
            ]
            train, train_losses = self._train_epoch(
                members, positions, train, pools, active, sources
            )
            scores = jax.device_get(self._eval_fn(train.params, self.test_segments))
            if self.config.schedule.early_stopping:
                current = np.array(
                    [
                        scores["loss"][i][self.config.tasks.index(p.task)]
                        for i, p in enumerate(positions)
                    ]
                )
                stopping = early_stopping_update(
                    stopping, current, active, self.config.schedule.early_stopping
                )
            state = GroupState(train, snapshot, state.controller, c_snapshot, stopping)

            record = {
                "group": group_index,
                "epoch": epoch,
                "members": [
                    {
                        "replication": m.replication,
                        "condition": m.condition,
                        "task": p.task,
                        "exposure": p.exposure,
                        "trained": bool(active[i]),
                        "train_loss": (
                            float(np.mean(np.asarray(train_losses[i]))) if active[i] else None
                        ),
                        "test_loss": [float(x) for x in scores["loss"][i]],
                        "test_terms": {
                            k: [float(x) for x in scores[k][i]] for k in ("gmm", "reward", "done")
                        },
                    }
                    for i, (m, p) in enumerate(zip(members, positions, strict=True))
                ],
            }
            self._append_log(record)
            if self.controller_trainer is not None:
                state = self._train_controllers(members, positions, state)
            save_checkpoint(
                ckpt_dir,
                epoch + 1,
                state,
                {"epoch": epoch + 1, "members": [m.name for m in members]},
                max_to_keep=2,
            )
            bar.update(1)
            shown = record["members"][0]["train_loss"]
            bar.set_postfix(loss="stopped" if shown is None else f"{shown:.3f}")
            self._summarize_exposure(members, positions, epoch, record)
        bar.close()
        for i, member in enumerate(members):  # the final parameters, for the figures
            self._save_exposure_params(
                member,
                len(self.schedules[member.replication]) - 1,
                _member(state.train.params, i),
                None if state.controller is None else _member(state.controller.params, i),
            )

    def _real_latents(
        self, member: Member, pos: Position, snapshot: Any, c_snapshot: Any, index: int
    ) -> Latents:
        """The real data M trains on in this epoch: the task's stored random rollouts, or
        (data_mode 'agent', after the first exposure) rollouts M*/C* play in the task,
        collected once per exposure and member (`wmjax.agent_data`)."""
        if self.config.rehearsal.data_mode != "agent" or pos.exposure == 0:
            return self.train_latents[pos.task]
        key = (member.name, pos.exposure)
        if key not in self._agent_cache:
            from wmjax.agent_data import collect_agent_latents

            # one exposure's data per member at a time
            self._agent_cache = {k: v for k, v in self._agent_cache.items() if k[0] != member.name}
            seed = np.random.SeedSequence([self.config.seed, member.replication, pos.exposure, 3])
            self._agent_cache[key] = collect_agent_latents(
                self.controller_trainer,
                pos.task,
                controller_params=_member(c_snapshot, index),
                vae_params=self.vae_params,
                mdn_params=_member(snapshot, index),
                encode=self._encode_frames,
                n_rollouts=self.config.rehearsal.agent_rollouts,
                min_len=max(self.config.data.min_len, self.config.mdn.seq_len),
                max_len=self.config.data.max_len,
                seed=int(seed.generate_state(1)[0] % 2**31),
                n_envs=self.config.a2c.n_envs,
            )
            self.log(
                f"[data] {member.name} exposure {pos.exposure + 1} {pos.task}: "
                f"{self.config.rehearsal.agent_rollouts} rollouts played by M*/C*"
            )
        return self._agent_cache[key]

    def _encode_frames(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from wmjax.train_vae import encode_dataset, make_vae, make_vae_encoder

        if self._encoder is None:
            model = make_vae(self.config.vae)
            self._encoder = (model, make_vae_encoder(model))
        model, encoder = self._encoder
        batch = min(self.config.vae.encode_batch, 256)
        return next(
            encode_dataset(
                self.vae_params, [frames], model=model, batch_size=batch, encoder=encoder
            )
        )

    def _train_epoch(
        self,
        members: Sequence[Member],
        positions: Sequence[Position],
        train: MDNTrainState,
        pools: Rollouts,
        active: np.ndarray,
        sources: Sequence[Latents],
    ) -> tuple[MDNTrainState, Any]:
        """One epoch of M for the group's `active` members (the others, early-stopped, keep
        their state); returns the new state and the per-step train losses (None if none ran)."""
        if not active.any():
            return train, None
        mdn, rehearsal = self.config.mdn, self.config.rehearsal
        # the conditions of a replication share their real batches, except on agent data
        agent = self.config.rehearsal.data_mode == "agent"
        real_by_rep: dict[Any, MDNBatch] = {}
        for member, pos, source in zip(members, positions, sources, strict=True):
            key = (member.replication, member.condition if agent else None)
            if key not in real_by_rep:
                real_by_rep[key] = real_epoch_batches(
                    source,
                    seed=self.config.seed,
                    replication=member.replication,
                    position=pos,
                    n_steps=mdn.batches_per_epoch,
                    batch_size=rehearsal.real_per_batch,
                    seq_len=mdn.seq_len,
                )
        real = _stack(
            [real_by_rep[(m.replication, m.condition if agent else None)] for m in members]
        )
        use_sim = jnp.array(
            [
                float(m.rehearses and p.exposure >= 1)
                for m, p in zip(members, positions, strict=True)
            ]
        )
        keys = jnp.stack(
            [
                epoch_key(self.config.seed, m.replication, p, purpose=0)
                for m, p in zip(members, positions, strict=True)
            ]
        )
        epoch_fn = self._epoch_fns[bool(np.any(np.asarray(use_sim) > 0))]
        new_train, losses = epoch_fn(train, real, pools, use_sim, keys)
        if active.all():
            return new_train, losses
        keep = jnp.asarray(active)
        return jax.tree.map(
            lambda new, old: jnp.where(keep.reshape((-1,) + (1,) * (new.ndim - 1)), new, old),
            new_train,
            train,
        ), losses

    def _train_controllers(
        self, members: Sequence[Member], positions: Sequence[Position], state: GroupState
    ) -> GroupState:
        """C's part of every exposure that ends with this epoch (module docstring, step 5)."""
        controller = state.controller
        for i, (member, pos) in enumerate(zip(members, positions, strict=True)):
            schedule = self.schedules[member.replication]
            if pos.epoch_in_exposure != schedule[pos.exposure].epochs - 1:
                continue
            mdn_params = _member(state.train.params, i)
            pseudo = None
            if member.rehearses and pos.exposure >= 1:  # M*/C*'s rollouts of this exposure
                pseudo = self.pseudo_samples(
                    _member(state.snapshot, i),
                    member.replication,
                    pos.exposure,
                    0,
                    _member(state.controller_snapshot, i),
                )
            # env seeds and action draws: from (seed, replication, exposure) alone (paired)
            c_seed = np.random.SeedSequence([self.config.seed, member.replication, pos.exposure, 2])
            c_state, episodes = self.controller_trainer.train_exposure(
                _member(controller, i),
                pos.task,
                self.vae_params,
                mdn_params,
                seed=int(c_seed.generate_state(1)[0] % 2**31),
                pseudo_samples=pseudo,
                progress=self.progress,
            )
            controller = _set_member(controller, i, c_state)
            entry = self._reward_entry(member, pos, episodes)
            self._append_rewards(entry)
            medians = np.asarray(entry["median_raw_score"], float)
            shown = f"{np.nanmedian(medians):.0f}" if np.isfinite(medians).any() else "n/a"
            self.log(
                f"[C] {member.name} exposure {pos.exposure + 1}/{len(schedule)} {pos.task}: "
                f"{self.config.a2c.frames_per_exposure:,} frames, {len(episodes.frame)} episodes, "
                f"median raw score {shown}" + (" (distilled from C*)" if pseudo is not None else "")
            )
        return state._replace(controller=controller)

    def _reward_entry(self, member: Member, pos: Position, episodes) -> dict:
        from wmjax.train_controller import median_reward_windows

        a2c = self.config.a2c
        windows = median_reward_windows(episodes, a2c.reward_window, a2c.frames_per_exposure)
        return {
            "replication": member.replication,
            "condition": member.condition,
            "exposure": pos.exposure,
            "task": pos.task,
            "end_frame": windows.end_frame.tolist(),
            "median_raw_score": windows.median_raw_score.tolist(),
            "median_clipped_return": windows.median_clipped_return.tolist(),
            "n_episodes": windows.n_episodes.tolist(),
            "episodes": episodes.to_dict(),
        }

    def _summarize_exposure(self, members, positions, epoch, record) -> None:
        """One line per member whose exposure ended with this epoch: every task's test loss."""
        for member, pos, row in zip(members, positions, record["members"], strict=True):
            schedule = self.schedules[member.replication]
            if pos.epoch_in_exposure != schedule[pos.exposure].epochs - 1:
                continue
            losses = ", ".join(
                f"{t} {x:.3f}" for t, x in zip(self.config.tasks, row["test_loss"], strict=True)
            )
            self.log(
                f"[M] {member.name} exposure {pos.exposure + 1}/{len(schedule)} {pos.task} "
                f"({schedule[pos.exposure].epochs} epochs, to epoch {epoch + 1}"
                + (", stopped early" if not row["trained"] else "")
                + f"): test loss {losses}"
            )

    def _save_exposure_params(
        self, member: Member, exposure: int, params: Any, controller_params: Any = None
    ) -> None:
        """M's (and C's) parameters at the end of each exposure (for the reconstruction grids
        and GIFs); only replication 0 is kept."""
        if member.replication != 0:
            return
        saved = [("exposure_params", params), ("exposure_controller", controller_params)]
        for folder, tree in saved:
            if tree is None:
                continue
            try:
                save_checkpoint(
                    self.out / folder / member.condition, exposure, tree, {"exposure": exposure}
                )
            except FileExistsError:  # saved before the run was interrupted
                pass

    def _append_log(self, record: dict) -> None:
        _append_jsonl(self.out / "log.jsonl", record)

    def _append_rewards(self, entry: dict) -> None:
        _append_jsonl(self.out / "rewards.jsonl", entry)

    def _repair_log(self) -> None:
        """Drop a last line torn by a kill, so the next record starts on a line of its own."""
        for name in ("log.jsonl", "rewards.jsonl"):
            path = self.out / name
            if not path.exists():
                continue
            data = path.read_bytes()
            if data and not data.endswith(b"\n"):
                with open(path, "r+b") as handle:
                    handle.truncate(data.rfind(b"\n") + 1)
                    handle.flush()
                    os.fsync(handle.fileno())

    def run(self) -> list[dict]:
        """Run every group; returns the per-replication results (see `collect_results`)."""
        self.out.mkdir(parents=True, exist_ok=True)
        self._repair_log()
        for index, members in enumerate(member_groups(self.config)):
            self.run_group(index, members)
        return collect_results(self.out, self.config, self.schedules)


def _append_jsonl(path: Path, record: dict) -> None:
    with open(path, "a") as handle:
        handle.write(json.dumps(record, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def _read_jsonl(path: Path, fields: Sequence[str]) -> dict[tuple, dict]:
    """The records of an append-only JSONL file keyed by their `fields`; a line repeated by a
    resumed run (identical by construction) counts once, a torn last line is ignored."""
    records = {}
    if not path.exists():
        return records
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        records[tuple(record[f] for f in fields)] = record
    return records


def read_rewards(out_dir: str | os.PathLike) -> dict[tuple[int, str, int], dict]:
    """C's per-exposure entries keyed by (replication, condition, exposure)."""
    return _read_jsonl(Path(out_dir) / "rewards.jsonl", ("replication", "condition", "exposure"))


def read_log(out_dir: str | os.PathLike) -> dict[tuple[int, int], dict]:
    """M's per-epoch metrics keyed by (group, epoch)."""
    return _read_jsonl(Path(out_dir) / "log.jsonl", ("group", "epoch"))


def collect_results(
    out_dir: str | os.PathLike, config: ExperimentConfig, schedules: Sequence[Sequence[Exposure]]
) -> list[dict]:
    """Per replication: {seed, schedule, test_loss: {condition: [[loss of task j after epoch i]]}}."""
    records = read_log(out_dir)
    rewards = read_rewards(out_dir) if config.a2c.enabled else {}
    total = sum(e.epochs for e in schedules[0])
    replications = []
    for r, schedule in enumerate(schedules):
        curves: dict[str, list] = {c: [None] * total for c in CONDITIONS}
        terms: dict[str, list] = {c: [None] * total for c in CONDITIONS}
        trained: dict[str, list] = {c: [True] * total for c in CONDITIONS}
        for (_, epoch), record in records.items():
            for row in record["members"]:
                if row["replication"] == r and epoch < total:
                    curves[row["condition"]][epoch] = row["test_loss"]
                    terms[row["condition"]][epoch] = row["test_terms"]
                    trained[row["condition"]][epoch] = row.get("trained", True)
        missing = [c for c in CONDITIONS if any(v is None for v in curves[c])]
        if missing:
            raise RuntimeError(
                f"replication {r} has no logged epochs for {missing}; the run is incomplete"
            )
        result = {
            "seed": replication_seed(config.seed, r),
            "schedule": [{"task": e.task, "epochs": e.epochs} for e in schedule],
            "test_loss": curves,
            "test_terms": terms,
            "trained": trained,  # False for the epochs early stopping skipped
        }
        if config.a2c.enabled:
            result["reward"] = {}
            for c in CONDITIONS:
                entries = [rewards.get((r, c, e)) for e in range(len(schedule))]
                if any(x is None for x in entries):
                    raise RuntimeError(
                        f"replication {r} ({c}) lacks C's reward for some exposures; the run is incomplete"
                    )
                result["reward"][c] = [
                    {k: v for k, v in x.items() if k not in ("replication", "condition")}
                    for x in entries
                ]
        replications.append(result)
    return replications
