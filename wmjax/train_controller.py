"""C's training (SPEC §4): A2C on world-model features, and distillation from C*.

Compiled entry points, each made once by a factory that closes over the modules and the optimizer
(only arrays cross the jit boundary, so new tasks, exposures and M parameters reuse the compiles):

- `make_act_fn`: one agent step of N envs, end to end. uint8 frames (N, 64, 64, 3) → V's encoder
  → z_t = μ (the posterior mean, not a draw of N(μ, σ²): the same frame always gives C the
  same, noise-free features, for acting and learning alike) → (c, h) reset to 0 where an episode
  starts → (c_t, h_t) = LSTM(z_t, (c_{t−1}, h_{t−1})) (M's `lstm_step`, M's training semantics)
  → C([z_t, h_t]) → logits π_t, value v_t → a_t ~ softmax(π_t). V and M are frozen
  (`stop_gradient`); it returns the features z_t, h_t with the action.
- `make_a2c_step`: one A2C update from one n-step rollout. Acting stores the features [z_t, h_t]
  of each of the n steps, so the update needs only C (it never re-runs V or M, whose parameters
  it does not even receive): n-step returns (`nstep_returns`), `a2c_loss`, clip, RMSprop.
- `make_policy_fn`: C and the action draw alone, on features `act` already computed.
- `make_distill_step`: one distillation phase, `lax.scan` over minibatches of simulated steps.

Real env semantics (`wmjax.envs.VectorAtari`, next-step autoreset): the step after an episode
end only resets that env (its action is ignored). Such steps are stored with mask 0 and are in
no loss; the frame they return starts the new episode, so the LSTM carry is zeroed before it.
An episode ends at game over (SPEC §1) or at `max_episode_steps`; both cut the returns (no
bootstrap at a time limit, as in the DeepRL reference). The bootstrap value V(s_n) of a rollout
comes from one more `act` call on the frame after its last step, with the same (pre-update)
parameters; its carry is kept and its features [z_n, h_n] become the next rollout's first step,
where `make_policy_fn` (C and the action draw only) samples a_n with the updated parameters. So
every frame goes through V and M exactly once and the rollouts stay exactly on-policy (DeepRL,
baselines and purejaxrl instead re-run the whole network on s_n, here +20% of V's work).

Frames: a frame is one agent step of one env (SPEC §4), reset steps included; an exposure runs
ceil(frames / (N·n)) rollouts of N envs × n steps. Frame indices in the episode log count from
the exposure's start.

Optimizer [decision] (SPEC §4, DeepRL's Atari A2C): `optax.chain(clip_by_global_norm(5),
rmsprop(1e-4, decay=0.99, eps=1e-5, eps_in_sqrt=False))`. PyTorch's RMSprop, which DeepRL uses,
keeps v ← α·v + (1 − α)·g² from v = 0 and steps lr·g / (√v + ε); optax's default
(`eps_in_sqrt=True`) divides by √(v + ε) instead, so eps_in_sqrt=False is the faithful choice
(`initial_scale` 0 and no centering or momentum match PyTorch's defaults too). optax's clip
scales by 5/‖g‖ where PyTorch's `clip_grad_norm_` uses 5/(‖g‖ + 1e-6).

Distillation [decision]: for every `distill_every` real frames, after the rollout that completes
them, one phase of ≈ `distill_frames` simulated frames: round(distill_frames / (B·S))
minibatches (at least 1) of B = 16 pseudo-rollouts × S steps (16 × 32 = 512 frames, the
simulated half of M's rehearsal batch, SPEC §5), each drawn uniformly without replacement from
the exposure's pool; the loss is `controller_distillation_loss` (masked KL to softmax(π*/τ)).
Distillation keeps its own RMSprop statistics (`ControllerState.distill_opt_state`): its
gradients are ~1/τ = 100× the A2C gradients' scale, and a shared ν would shrink the next few
hundred A2C steps.

Init [decision]: C's actor and critic kernels are scaled by 1e-3 after flax's init, as DeepRL's
`layer_init(..., 1e-3)` heads, so the first policy is near-uniform and the first values near 0.

Shape legend: N envs, T rollout steps (n = 5), L latent (32), H LSTM hidden (256), A actions (6),
B simulated rollouts per minibatch (16), S simulated steps (32), K minibatches per phase.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm.auto import tqdm

from wmjax.config import A2CConfig, EnvConfig, ExperimentConfig
from wmjax.envs import StepResult, VectorAtari, random_policy_actions
from wmjax.losses import a2c_loss, controller_distillation_loss, nstep_returns
from wmjax.models.controller import Controller
from wmjax.models.mdn_rnn import MDNRNN, Carry, zero_carry
from wmjax.models.vae import VAE

MAX_EPISODE_STEPS = A2CConfig.max_episode_steps
"""[decision] Episode cap for C's envs, in agent steps (`A2CConfig.max_episode_steps`)."""
DISTILL_BATCH_ROLLOUTS = A2CConfig.distill_batch_rollouts
"""[decision] Simulated rollouts per distillation minibatch (`A2CConfig.distill_batch_rollouts`)."""
HEAD_INIT_SCALE = A2CConfig.head_init_scale
"""[decision] Scale of C's actor and critic kernels at init (`A2CConfig.head_init_scale`)."""
_PROGRESS_EVERY = 25  # rollouts between progress-bar refreshes


# ---- containers ------------------------------------------------------------------------------


class ControllerState(NamedTuple):
    """Everything C's training updates; a plain pytree (checkpoint it as it is)."""

    params: Any
    opt_state: Any  # RMSprop (+ clip) state of the A2C updates
    distill_opt_state: Any  # RMSprop (+ clip) state of the distillation updates
    step: jax.Array  # () int32, A2C updates so far


class ActorCarry(NamedTuple):
    """The env-side recurrent state of acting: M's LSTM carry per env and the sampling key."""

    lstm: Carry  # (c, h), each (N, H)
    key: jax.Array  # typed PRNG key, split once per act call


class ActOutputs(NamedTuple):
    actions: jax.Array  # (N,) int32, a_t ~ softmax(π_t)
    logits: jax.Array  # (N, A) π_t
    value: jax.Array  # (N,) v_t
    z: jax.Array  # (N, L) V's μ of the frame
    h: jax.Array  # (N, H) LSTM output after z_t


class A2CRollout(NamedTuple):
    """One n-step rollout of N envs, as the A2C step takes it."""

    z: jax.Array  # (T, N, L)
    h: jax.Array  # (T, N, H)
    actions: jax.Array  # (T, N) int32
    rewards: jax.Array  # (T, N) clipped rewards
    dones: jax.Array  # (T, N) 1 where an episode ended at step t (game over or time limit)
    mask: jax.Array  # (T, N) 0 at autoreset steps (action ignored, no transition)
    bootstrap_value: jax.Array  # (N,) v of the frame after the last step


class A2CBatch(NamedTuple):
    """The inputs of `a2c_loss`: features, actions, returns G and the valid-step mask."""

    z: jax.Array  # (..., L)
    h: jax.Array  # (..., H)
    actions: jax.Array  # (...)
    returns: jax.Array  # (...)
    mask: jax.Array  # (...)


class DistillBatch(NamedTuple):
    """Simulated steps for `controller_distillation_loss` (a pool (P, S, ...) or a minibatch)."""

    z: jax.Array  # (..., S, L)
    h: jax.Array  # (..., S, H)
    teacher_logits: jax.Array  # (..., S, A) π* of C*
    mask: jax.Array  # (..., S)


class EpisodeLog(NamedTuple):
    """Finished episodes of one exposure, in the order they ended (numpy arrays, length E)."""

    frame: np.ndarray  # int64, frames of the exposure done when the episode ended
    raw_score: np.ndarray  # float64, the game's unclipped score
    clipped_return: np.ndarray  # float64, sum of sign-clipped rewards (what C optimises)
    length: np.ndarray  # int64, agent steps of the episode

    def to_dict(self) -> dict[str, list]:
        """JSON-ready lists."""
        return {name: values.tolist() for name, values in self._asdict().items()}


class RewardWindows(NamedTuple):
    """`median_reward_windows`: one entry per window of frames (length K)."""

    end_frame: np.ndarray  # int64, last frame of the window
    median_raw_score: np.ndarray  # float64, NaN where no episode ended in the window
    median_clipped_return: np.ndarray  # float64, NaN where no episode ended in the window
    n_episodes: np.ndarray  # int64


# ---- builders ----------------------------------------------------------------------------------


def make_controller(a2c: A2CConfig, n_actions: int = 6) -> Controller:
    """C of an `A2CConfig`: one hidden layer of `hidden_size` ReLU units, actor and critic heads."""
    return Controller(n_actions=n_actions, hidden_size=a2c.hidden_size)


def make_controller_optimizer(a2c: A2CConfig) -> optax.GradientTransformation:
    """Global-norm clip, then PyTorch-style RMSprop (eps outside the square root); see the module
    docstring for the comparison with PyTorch. Build once per run."""
    return optax.chain(
        optax.clip_by_global_norm(a2c.grad_clip),
        optax.rmsprop(a2c.learning_rate, decay=a2c.rms_decay, eps=a2c.rms_eps, eps_in_sqrt=False),
    )


def init_controller_state(
    model: Controller,
    optimizer: optax.GradientTransformation,
    key: jax.Array,
    *,
    latent_dim: int,
    hidden_size: int,
    head_init_scale: float = HEAD_INIT_SCALE,
) -> ControllerState:
    """Fresh C parameters for inputs z (L = latent_dim) and h (H = hidden_size), with the head
    kernels scaled by `head_init_scale`, and both optimizer states."""
    params = model.init(key, jnp.zeros((1, latent_dim)), jnp.zeros((1, hidden_size)))
    heads = ("actor", "critic")
    params = jax.tree_util.tree_map_with_path(
        lambda path, x: (
            x * head_init_scale if path[-2].key in heads and path[-1].key == "kernel" else x
        ),
        params,
    )
    return ControllerState(
        params, optimizer.init(params), optimizer.init(params), jnp.zeros((), jnp.int32)
    )


def _to_unit_float(frames: jax.Array) -> jax.Array:
    return frames.astype(jnp.float32) / 255.0 if frames.dtype == jnp.uint8 else frames


def _sample_policy(
    controller_model: Controller, controller_params: Any, z: jax.Array, h: jax.Array, key: jax.Array
) -> tuple[ActOutputs, jax.Array]:
    """C([z, h]) and a ~ softmax(π) with a split of `key`; returns (outputs, the next key)."""
    outputs = controller_model.apply(controller_params, z, h)
    key, sample_key = jax.random.split(key)
    actions = jax.random.categorical(sample_key, outputs.logits).astype(jnp.int32)
    return ActOutputs(actions, outputs.logits, outputs.value, z, h), key


def make_act_fn(
    vae_model: VAE, mdn_model: MDNRNN, controller_model: Controller
) -> Callable[..., tuple[ActOutputs, ActorCarry]]:
    """Jitted `act(controller_params, vae_params, mdn_params, carry, frames, episode_start) ->
    (ActOutputs, carry)`: frames (N, 64, 64, 3) uint8, episode_start (N,) bool (True where the
    frame is an episode's first, zeroing that env's LSTM carry first); carry an `ActorCarry`.
    See the module docstring for the pipeline. V and M parameters are stop-gradiented."""

    def act(
        controller_params: Any,
        vae_params: Any,
        mdn_params: Any,
        carry: ActorCarry,
        frames: jax.Array,
        episode_start: jax.Array,
    ) -> tuple[ActOutputs, ActorCarry]:
        vae_params = jax.lax.stop_gradient(vae_params)
        mdn_params = jax.lax.stop_gradient(mdn_params)
        z, _ = vae_model.apply(vae_params, _to_unit_float(frames), method=VAE.encode)
        starts = jnp.asarray(episode_start, bool)[:, None]
        lstm = jax.tree.map(lambda x: jnp.where(starts, 0.0, x), carry.lstm)
        lstm = mdn_model.apply(mdn_params, lstm, z, method=MDNRNN.lstm_step)
        outputs, key = _sample_policy(controller_model, controller_params, z, lstm[1], carry.key)
        return outputs, ActorCarry(lstm, key)

    return jax.jit(act)


def make_policy_fn(
    controller_model: Controller,
) -> Callable[..., tuple[ActOutputs, ActorCarry]]:
    """Jitted `policy(controller_params, z, h, carry) -> (ActOutputs, carry)`: `act`'s last stage
    alone, on features z (N, L), h (N, H) that `act` already computed (carry.lstm unchanged,
    carry.key split)."""

    def policy(
        controller_params: Any, z: jax.Array, h: jax.Array, carry: ActorCarry
    ) -> tuple[ActOutputs, ActorCarry]:
        outputs, key = _sample_policy(controller_model, controller_params, z, h, carry.key)
        return outputs, carry._replace(key=key)

    return jax.jit(policy)


def make_a2c_step(
    model: Controller,
    optimizer: optax.GradientTransformation,
    *,
    gamma: float,
    value_weight: float,
    entropy_weight: float,
) -> Callable[[ControllerState, A2CRollout], tuple[ControllerState, dict[str, jax.Array]]]:
    """Jitted `a2c_step(state, rollout) -> (state, metrics)`: G = `nstep_returns(rewards, dones,
    bootstrap_value, γ)`, one clipped-RMSprop step on `a2c_loss` over the rollout's T·N steps.
    Metrics (before the update): loss, policy, value, entropy, grad_norm."""
    loss_fn = functools.partial(
        a2c_loss, model=model, value_weight=value_weight, entropy_weight=entropy_weight
    )

    def a2c_step(
        state: ControllerState, rollout: A2CRollout
    ) -> tuple[ControllerState, dict[str, jax.Array]]:
        returns = nstep_returns(rollout.rewards, rollout.dones, rollout.bootstrap_value, gamma)
        batch = A2CBatch(rollout.z, rollout.h, rollout.actions, returns, rollout.mask)
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = {"loss": loss, **terms, "grad_norm": optax.tree.norm(grads)}
        return state._replace(params=params, opt_state=opt_state, step=state.step + 1), metrics

    return jax.jit(a2c_step)


def make_distill_step(
    model: Controller,
    optimizer: optax.GradientTransformation,
    *,
    tau: float,
    batch_rollouts: int = DISTILL_BATCH_ROLLOUTS,
) -> Callable[[ControllerState, DistillBatch, jax.Array], tuple[ControllerState, dict]]:
    """Jitted `distill(state, pool, keys) -> (state, metrics)`: one phase, a `lax.scan` over the
    K keys (K, the phase's minibatch count, is the keys' leading dim); each draws
    min(batch_rollouts, P) pool rollouts without replacement and takes one clipped-RMSprop step
    (on `distill_opt_state`) on `controller_distillation_loss`. pool: a DistillBatch of P
    rollouts (P, S, ...). Metrics: loss (K,) per minibatch, before its update."""
    loss_fn = functools.partial(controller_distillation_loss, model=model, tau=tau)

    def distill(
        state: ControllerState, pool: DistillBatch, keys: jax.Array
    ) -> tuple[ControllerState, dict[str, jax.Array]]:
        n_pool = pool.z.shape[0]
        n_batch = min(batch_rollouts, n_pool)

        def minibatch_step(carry, key):
            params, opt_state = carry
            index = jax.random.choice(key, n_pool, (n_batch,), replace=False)
            batch = jax.tree.map(lambda x: x[index], pool)
            (loss, _), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
            updates, opt_state = optimizer.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = jax.lax.scan(
            minibatch_step, (state.params, state.distill_opt_state), keys
        )
        return state._replace(params=params, distill_opt_state=opt_state), {"loss": losses}

    return jax.jit(distill)


def distill_pool(pseudo_samples: Any) -> DistillBatch:
    """The distillation inputs of pseudo-samples (`wmjax.rehearsal.Rollouts` from M*/C*: z, h,
    policy_logits, mask, each (P, S, ...)), as float32 device arrays."""
    return DistillBatch(
        *(
            jnp.asarray(x, jnp.float32)
            for x in (
                pseudo_samples.z,
                pseudo_samples.h,
                pseudo_samples.policy_logits,
                pseudo_samples.mask,
            )
        )
    )


# ---- episodes and the reward metric ------------------------------------------------------------


class _EpisodeTracker:
    """Host-side running sums per env; records an episode at game over or time limit."""

    def __init__(self, n_envs: int) -> None:
        self.raw = np.zeros(n_envs)
        self.clipped = np.zeros(n_envs)
        self.length = np.zeros(n_envs, np.int64)
        self.records: list[tuple[int, float, float, int]] = []

    def update(self, result: StepResult, frame: int) -> None:
        self.raw += result.raw_reward  # 0 at reset steps
        self.clipped += result.reward
        self.length += ~result.is_reset_step
        for env in np.flatnonzero(result.terminated | result.truncated):
            self.records.append(
                (frame, float(self.raw[env]), float(self.clipped[env]), int(self.length[env]))
            )
            self.raw[env] = self.clipped[env] = 0.0
            self.length[env] = 0

    def log(self) -> EpisodeLog:
        columns = list(zip(*self.records, strict=True)) if self.records else [(), (), (), ()]
        dtypes = (np.int64, np.float64, np.float64, np.int64)
        return EpisodeLog(*(np.asarray(c, d) for c, d in zip(columns, dtypes, strict=True)))

    def recent_median(self, since_frame: int) -> float:
        """Median raw score of the episodes ending after `since_frame` (NaN if none)."""
        scores = [raw for frame, raw, _, _ in self.records if frame > since_frame]
        return float(np.median(scores)) if scores else float("nan")


def median_reward_windows(
    episodes: EpisodeLog, window: int, total_frames: int | None = None
) -> RewardWindows:
    """SPEC §4's metric: the median episode reward per window of `window` frames.

    Window k holds the episodes that ended at frames k·window < frame ≤ (k+1)·window (by their
    end frame; an episode belongs to exactly one window). There are ceil(total_frames / window)
    windows (default: up to the last episode's end). A window where no episode ended has NaN
    medians and n_episodes 0 (no reward is defined there; `np.nanmedian` etc. skip it)."""
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    frames = np.asarray(episodes.frame, np.int64)
    if total_frames is None:
        total_frames = int(frames.max()) if frames.size else 0
    n_windows = math.ceil(total_frames / window)
    index = (frames - 1) // window
    raw = np.full(n_windows, np.nan)
    clipped = np.full(n_windows, np.nan)
    counts = np.zeros(n_windows, np.int64)
    for k in range(n_windows):
        chosen = index == k
        counts[k] = int(chosen.sum())
        if counts[k]:
            raw[k] = np.median(np.asarray(episodes.raw_score)[chosen])
            clipped[k] = np.median(np.asarray(episodes.clipped_return)[chosen])
    end_frame = np.minimum((np.arange(n_windows, dtype=np.int64) + 1) * window, total_frames)
    return RewardWindows(end_frame, raw, clipped, counts)


# ---- the trainer -------------------------------------------------------------------------------


def env_seeds(entropy: int | list[int], n_envs: int) -> np.ndarray:
    """One reset seed per env from `entropy` (a seed or a list of ints; below 2**31: ALE
    takes C ints)."""
    return np.random.SeedSequence(entropy).generate_state(n_envs).astype(np.int64) % (2**31)


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerTrainer:
    """C's modules, optimizer and compiled entry points for one run; build it once
    (`make_controller_trainer`) and call `train_exposure` for every exposure and task."""

    a2c: A2CConfig
    env_config: EnvConfig
    vae_model: VAE
    mdn_model: MDNRNN
    controller_model: Controller
    optimizer: optax.GradientTransformation
    act: Callable[..., tuple[ActOutputs, ActorCarry]]
    policy: Callable[..., tuple[ActOutputs, ActorCarry]]
    a2c_step: Callable[[ControllerState, A2CRollout], tuple[ControllerState, dict]]
    distill_step: Callable[[ControllerState, DistillBatch, jax.Array], tuple[ControllerState, dict]]
    max_episode_steps: int = MAX_EPISODE_STEPS
    distill_batch_rollouts: int = DISTILL_BATCH_ROLLOUTS
    head_init_scale: float = HEAD_INIT_SCALE

    def init(self, key: jax.Array) -> ControllerState:
        """Fresh C parameters and optimizer states from `key`."""
        return init_controller_state(
            self.controller_model,
            self.optimizer,
            key,
            latent_dim=self.vae_model.latent_dim,
            hidden_size=self.mdn_model.hidden_size,
            head_init_scale=self.head_init_scale,
        )

    def distill_minibatches(self, rollout_length: int) -> int:
        """K: minibatches per distillation phase for pseudo-rollouts of `rollout_length` steps."""
        frames = self.distill_batch_rollouts * rollout_length
        return max(1, round(self.a2c.distill_frames / frames))

    def train_exposure(
        self,
        state: ControllerState,
        task: str,
        vae_params: Any,
        mdn_params: Any,
        *,
        seed: int,
        pseudo_samples: Any | None = None,
        frames: int | None = None,
        progress: bool = True,
    ) -> tuple[ControllerState, EpisodeLog]:
        """Train C on `task` for `frames` (default a2c.frames_per_exposure); see
        `train_controller`."""
        return train_controller(
            self,
            state,
            task,
            vae_params,
            mdn_params,
            seed=seed,
            pseudo_samples=pseudo_samples,
            frames=frames,
            progress=progress,
        )


def make_controller_trainer(
    config: ExperimentConfig | A2CConfig,
    vae_model: VAE,
    mdn_model: MDNRNN,
    *,
    env_config: EnvConfig | None = None,
    max_episode_steps: int | None = None,
    distill_batch_rollouts: int | None = None,
    head_init_scale: float | None = None,
) -> ControllerTrainer:
    """Build C (from `config.a2c`, or an `A2CConfig`), its optimizer and the three jitted entry
    points once. `env_config` defaults to `config.env` (or `EnvConfig()` for an A2CConfig); the
    other keyword arguments override the A2CConfig fields of the same name."""
    if isinstance(config, ExperimentConfig):
        a2c = config.a2c
        env_config = env_config or config.env
    else:
        a2c = config
        env_config = env_config or EnvConfig()
    max_episode_steps = a2c.max_episode_steps if max_episode_steps is None else max_episode_steps
    if distill_batch_rollouts is None:
        distill_batch_rollouts = a2c.distill_batch_rollouts
    head_init_scale = a2c.head_init_scale if head_init_scale is None else head_init_scale
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    controller_model = make_controller(a2c, env_config.n_actions)
    optimizer = make_controller_optimizer(a2c)
    return ControllerTrainer(
        a2c=a2c,
        env_config=env_config,
        vae_model=vae_model,
        mdn_model=mdn_model,
        controller_model=controller_model,
        optimizer=optimizer,
        act=make_act_fn(vae_model, mdn_model, controller_model),
        policy=make_policy_fn(controller_model),
        a2c_step=make_a2c_step(
            controller_model,
            optimizer,
            gamma=a2c.gamma,
            value_weight=a2c.value_weight,
            entropy_weight=a2c.entropy_weight,
        ),
        distill_step=make_distill_step(
            controller_model, optimizer, tau=a2c.distill_tau, batch_rollouts=distill_batch_rollouts
        ),
        max_episode_steps=max_episode_steps,
        distill_batch_rollouts=distill_batch_rollouts,
        head_init_scale=head_init_scale,
    )


def train_controller(
    trainer: ControllerTrainer,
    state: ControllerState,
    task: str,
    vae_params: Any,
    mdn_params: Any,
    *,
    seed: int,
    pseudo_samples: Any | None = None,
    frames: int | None = None,
    progress: bool = True,
) -> tuple[ControllerState, EpisodeLog]:
    """One exposure of C to `task`: A2C over `a2c.n_envs` fresh `VectorAtari` envs for
    ceil(frames / (N·n)) rollouts of n = a2c.n_steps steps, with V (`vae_params`) and M
    (`mdn_params`) frozen. With `pseudo_samples` (Rollouts of M*/C*), a distillation phase
    follows every `a2c.distill_every` real frames (module docstring); they must come from a
    snapshot with C* (without one their policy_logits are zeros, a uniform teacher).

    `seed` fixes everything random here: the envs' reset seeds, action sampling and
    distillation minibatches (same state and seed → the same episode log). Returns the new
    state and the exposure's `EpisodeLog`. The progress bar shows frames, frames/s and the
    median raw score of the episodes that ended in the last `a2c.reward_window` frames."""
    a2c = trainer.a2c
    n_envs, n_steps = a2c.n_envs, a2c.n_steps
    frames = a2c.frames_per_exposure if frames is None else frames
    rollout_frames = n_envs * n_steps
    n_rollouts = max(1, math.ceil(frames / rollout_frames))

    act_key, distill_key = jax.random.split(jax.random.key(seed))
    pool = distill_pool(pseudo_samples) if pseudo_samples is not None else None
    if pool is not None:
        n_minibatches = trainer.distill_minibatches(pool.z.shape[1])

    tracker = _EpisodeTracker(n_envs)
    bar = tqdm(
        total=n_rollouts * rollout_frames,
        desc=f"C {task}",
        unit="frame",
        unit_scale=True,
        disable=not progress,
        leave=False,
    )
    frame = frames_since_distill = distill_phases = 0
    carry = ActorCarry(zero_carry((n_envs,), trainer.mdn_model.hidden_size), act_key)
    with VectorAtari(
        task, n_envs, env_config=trainer.env_config, max_steps=trainer.max_episode_steps
    ) as env:
        obs = env.reset(env_seeds(seed, n_envs))
        episode_start = np.ones(n_envs, bool)
        rewards = np.zeros((n_steps, n_envs), np.float32)
        dones = np.zeros((n_steps, n_envs), np.float32)
        mask = np.zeros((n_steps, n_envs), np.float32)
        observed: ActOutputs | None = None
        for rollout_index in range(n_rollouts):
            # ---- act for n steps, storing [z_t, h_t] of each step
            features_z, features_h, actions = [], [], []
            for t in range(n_steps):
                if t == 0 and observed is not None:  # s_0 went through V and M as a bootstrap
                    outputs, carry = trainer.policy(state.params, observed.z, observed.h, carry)
                else:
                    outputs, carry = trainer.act(
                        state.params, vae_params, mdn_params, carry, obs, episode_start
                    )
                result = env.step(np.asarray(outputs.actions))
                frame += n_envs
                tracker.update(result, frame)
                features_z.append(outputs.z)
                features_h.append(outputs.h)
                actions.append(outputs.actions)
                rewards[t] = result.reward
                dones[t] = result.terminated | result.truncated
                mask[t] = ~result.is_reset_step
                obs, episode_start = result.obs, result.is_reset_step
            # ---- bootstrap V(s_n) with the same parameters; s_n's features start the next rollout
            bootstrap, carry = trainer.act(
                state.params, vae_params, mdn_params, carry, obs, episode_start
            )
            observed = bootstrap
            rollout = A2CRollout(
                jnp.stack(features_z),
                jnp.stack(features_h),
                jnp.stack(actions),
                rewards.copy(),
                dones.copy(),
                mask.copy(),
                bootstrap.value,
            )
            state, _ = trainer.a2c_step(state, rollout)

            # ---- distillation from C* every distill_every real frames
            frames_since_distill += rollout_frames
            if pool is not None and frames_since_distill >= a2c.distill_every:
                frames_since_distill -= a2c.distill_every
                keys = jax.random.split(
                    jax.random.fold_in(distill_key, distill_phases), n_minibatches
                )
                state, _ = trainer.distill_step(state, pool, keys)
                distill_phases += 1

            if progress and (
                (rollout_index + 1) % _PROGRESS_EVERY == 0 or rollout_index + 1 == n_rollouts
            ):
                bar.set_postfix(
                    median_score=f"{tracker.recent_median(frame - a2c.reward_window):.0f}",
                    episodes=len(tracker.records),
                )
                bar.update(frame - bar.n)
    bar.close()
    return state, tracker.log()


# ---- baseline ----------------------------------------------------------------------------------


def random_policy_episodes(
    task: str,
    frames: int,
    *,
    n_envs: int,
    seed: int,
    repeat_prob: float = 0.5,
    env_config: EnvConfig = EnvConfig(),
    max_episode_steps: int = MAX_EPISODE_STEPS,
) -> EpisodeLog:
    """The episode log of SPEC §1's random data policy on `n_envs` envs of `task` for
    ceil(frames / n_envs) vector steps, counted as C's training counts frames (the yardstick
    of C's learning: same envs, same frames)."""
    rng = np.random.default_rng(seed)
    tracker = _EpisodeTracker(n_envs)
    previous = np.full(n_envs, -1, np.int32)
    with VectorAtari(task, n_envs, env_config=env_config, max_steps=max_episode_steps) as env:
        env.reset(env_seeds(seed, n_envs))
        for step in range(math.ceil(frames / n_envs)):
            actions = random_policy_actions(rng, previous, repeat_prob, env_config.n_actions)
            result = env.step(actions)
            tracker.update(result, (step + 1) * n_envs)
            previous = np.where(result.is_reset_step, -1, actions).astype(np.int32)
    return tracker.log()
