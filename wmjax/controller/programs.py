"""C's compiled programs (design §4): A2C on world-model features, and distillation from C*.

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
  `penalized=True` adds the EWC / L2 baselines' penalty toward C* (`ControllerPenalty`).
- `make_policy_fn`: C and the action draw alone, on features `act` already computed.
- `make_distill_step`: one distillation phase, `lax.scan` over minibatches of simulated steps.
- `make_xla_rollout_fn` (`a2c.acting = "xla"`): a whole rollout in one program: n steps of
  C's action draw, the env step as an XLA call into ale-py's C++ vector env (`xla_env_step`)
  and V + M on the new frame, in a `lax.scan`, then the bootstrap value and `a2c_step`. The
  host only reads each step's rewards and episode ends back for the episode log.

`make_controller_trainer` builds them all once per run, in a `ControllerTrainer`; the env loop
that drives them is `wmjax.controller.loop`.

Shape legend: N envs, T rollout steps (n = 5), L latent (32), H LSTM hidden (256), A actions (6),
B simulated rollouts per minibatch (16), S simulated steps (32), K minibatches per phase.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from wmjax.config import A2CConfig, EnvConfig, ExperimentConfig
from wmjax.controller.a2c import (
    DISTILL_BATCH_ROLLOUTS,
    HEAD_INIT_SCALE,
    MAX_EPISODE_STEPS,
    A2CBatch,
    A2CRollout,
    ActorCarry,
    ActOutputs,
    ControllerPenalty,
    ControllerState,
    DistillBatch,
    init_controller_state,
    make_controller,
    make_controller_optimizer,
)
from wmjax.data.envs import EnvPool, xla_env_step
from wmjax.methods.base import Step
from wmjax.models.controller import Controller
from wmjax.models.losses import a2c_loss, controller_distillation_loss, nstep_returns
from wmjax.models.mdn_rnn import MDNRNN, Carry, zero_carry
from wmjax.models.penalty import output_sq_norm, penalty_grad
from wmjax.models.vae import VAE, to_unit_float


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
        z, _ = vae_model.apply(vae_params, to_unit_float(frames), method=VAE.encode_frozen)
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
    penalized: bool = False,
) -> Callable[..., tuple[ControllerState, dict[str, jax.Array]]]:
    """Jitted `a2c_step(state, rollout) -> (state, metrics)`: G = `nstep_returns(rewards, dones,
    bootstrap_value, γ)`, one clipped-RMSprop step on `a2c_loss` over the rollout's T·N steps.
    Metrics (before the update): loss, policy, value, entropy, grad_norm (of the loss alone).

    `penalized`: `a2c_step(state, rollout, penalty: ControllerPenalty)`, the penalty's gradient
    added to the loss's before the clip and RMSprop (as M's `make_penalized_train_step`); the
    penalty's rule then accumulates the step into the state's `penalty_state` (EWC: the loss's
    own squared gradient; SI: −g·Δθ; MAS: |∂‖C(z, h)‖²/∂θ| on the rollout)."""
    loss_fn = functools.partial(
        a2c_loss, model=model, value_weight=value_weight, entropy_weight=entropy_weight
    )

    def a2c_step(
        state: ControllerState, rollout: A2CRollout, penalty: ControllerPenalty | None = None
    ) -> tuple[ControllerState, dict[str, jax.Array]]:
        returns = nstep_returns(rollout.rewards, rollout.dones, rollout.bootstrap_value, gamma)
        batch = A2CBatch(rollout.z, rollout.h, rollout.actions, returns, rollout.mask)
        (loss, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, batch)
        total, penalty_state = grads, state.penalty_state
        if penalty is not None:
            weights = penalty.rule.weights(penalty_state)
            pull = penalty_grad(state.params, penalty.anchor, weights, penalty.strength)
            total = jax.tree.map(jnp.add, grads, pull)
        updates, opt_state = optimizer.update(total, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        if penalty is not None:

            def output_grad() -> Any:
                def sq_norm(p: Any) -> jax.Array:
                    return output_sq_norm(model.apply(p, batch.z, batch.h), batch.mask)

                return jax.grad(sq_norm)(state.params)

            step = Step(grads, state.params, params, output_grad)
            penalty_state = penalty.rule.accumulate(penalty_state, step)
        metrics = {"loss": loss, **terms, "grad_norm": optax.tree.norm(grads)}
        state = state._replace(params=params, opt_state=opt_state, step=state.step + 1)
        return state._replace(penalty_state=penalty_state), metrics

    if penalized:
        return jax.jit(a2c_step)
    return jax.jit(lambda state, rollout: a2c_step(state, rollout))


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


# ---- acting inside XLA ----------------------------------------------------------------------


class ActingState(NamedTuple):
    """What one jitted rollout hands the next (`make_xla_rollout_fn`): the envs and C's view."""

    handle: jax.Array  # (8,) uint8: ale-py's vector env (`VectorAtari.xla_handle`)
    lstm: Carry  # M's LSTM carry per env, after the current frame
    key: jax.Array  # typed PRNG key of the action draws
    z: jax.Array  # (N, L) the current frame's features: V's z ...
    h: jax.Array  # (N, H) ... and M's h, so each frame goes through V and M once
    was_done: jax.Array  # (N,) bool: the last step ended an episode (the next only resets)


class StepLog(NamedTuple):
    """Per step of a rollout (T, N), what the host's episode log needs."""

    raw_reward: jax.Array  # float32, 0 at reset steps
    terminated: jax.Array  # bool
    truncated: jax.Array  # bool
    is_reset_step: jax.Array  # bool


def _make_observe(vae_model: VAE, mdn_model: MDNRNN) -> Callable[..., tuple[jax.Array, Carry]]:
    """`observe(vae_params, mdn_params, lstm, frames, starts) -> (z, lstm)`: frames (N, 64, 64,
    3) uint8 through V (z = μ) and M's LSTM step, the carry zeroed first where `starts` (N,);
    V and M are stop-gradiented."""

    def observe(vae_params, mdn_params, lstm, frames, starts):
        vae_params = jax.lax.stop_gradient(vae_params)
        mdn_params = jax.lax.stop_gradient(mdn_params)
        z, _ = vae_model.apply(vae_params, to_unit_float(frames), method=VAE.encode_frozen)
        lstm = jax.tree.map(lambda x: jnp.where(starts[:, None], 0.0, x), lstm)
        return z, mdn_model.apply(mdn_params, lstm, z, method=MDNRNN.lstm_step)

    return observe


def _scanned_rollout(outputs: ActOutputs, log: StepLog, bootstrap: jax.Array) -> A2CRollout:
    """The `A2CRollout` of a scan's per-step (T, N) outputs and log: rewards clipped to their
    sign, dones at game over or time limit, reset steps masked out."""
    return A2CRollout(
        outputs.z,
        outputs.h,
        outputs.actions,
        jnp.sign(log.raw_reward),
        (log.terminated | log.truncated).astype(jnp.float32),
        (~log.is_reset_step).astype(jnp.float32),
        bootstrap,
    )


def make_xla_rollout_fn(
    vae_model: VAE,
    mdn_model: MDNRNN,
    controller_model: Controller,
    a2c_step: Callable[..., tuple[ControllerState, dict]],
    *,
    n_steps: int,
    obs_size: int,
) -> tuple[Callable[..., ActingState], Callable[..., tuple[Any, ...]]]:
    """Jitted `(start, rollout)` of acting inside XLA:

    - `start(vae_params, mdn_params, handle, frames, key) -> ActingState`: the exposure's
      first frames (N, 64, 64, 3) through V and M (LSTM from zero).
    - `rollout(state, vae_params, mdn_params, acting, *update_args) -> (state, acting, rollout,
      StepLog)` (`rollout`: the `A2CRollout` the update trained on; `update_args` go to
      `a2c_step` after the rollout, e.g. a `ControllerPenalty`): n steps
      of a_t ~ C([z_t, h_t]), the env step and [z_{t+1}, h_{t+1}] of the frame it returns (the
      LSTM carry zeroed first where that frame starts an episode), then the bootstrap value
      C's v(z_n, h_n) with the same parameters and one `a2c_step` on the rollout. Rewards are
      clipped to their sign, dones are game over or time limit, reset steps are masked: the
      rollout `a2c_step` gets is the host loop's, computed in another order."""

    observe = _make_observe(vae_model, mdn_model)

    def start(vae_params, mdn_params, handle, frames, key) -> ActingState:
        n = frames.shape[0]
        lstm = zero_carry((n,), mdn_model.hidden_size)
        z, lstm = observe(vae_params, mdn_params, lstm, frames, jnp.ones(n, bool))
        return ActingState(handle, lstm, key, z, lstm[1], jnp.zeros(n, bool))

    def rollout(state, vae_params, mdn_params, acting: ActingState, *update_args):
        def step(acting: ActingState, _):
            outputs, key = _sample_policy(
                controller_model, state.params, acting.z, acting.h, acting.key
            )
            handle, result = xla_env_step(
                acting.handle, outputs.actions, acting.was_done, obs_size=obs_size
            )
            z, lstm = observe(vae_params, mdn_params, acting.lstm, result.obs, result.is_reset_step)
            ended = result.terminated | result.truncated
            logged = StepLog(
                result.raw_reward, result.terminated, result.truncated, result.is_reset_step
            )
            return ActingState(handle, lstm, key, z, lstm[1], ended), (outputs, logged)

        acting, (outputs, log) = jax.lax.scan(step, acting, None, length=n_steps)
        bootstrap = controller_model.apply(state.params, acting.z, acting.h).value
        rollout = _scanned_rollout(outputs, log, bootstrap)
        state, _ = a2c_step(state, rollout, *update_args)
        return state, acting, rollout, log

    return jax.jit(start), jax.jit(rollout)


# ---- the trainer -------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class ControllerTrainer:
    """C's modules, optimizer and compiled entry points for one run; build it once
    (`make_controller_trainer`) and pass it to `wmjax.controller.loop.train_controller` for
    every exposure and task."""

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
    xla_start: Callable[..., ActingState]
    xla_rollout: Callable[..., tuple[ControllerState, ActingState, A2CRollout, StepLog]]
    penalized_a2c_step: Callable[..., tuple[ControllerState, dict]]  # with a ControllerPenalty
    xla_rollout_penalized: Callable[..., tuple[ControllerState, ActingState, A2CRollout, StepLog]]
    max_episode_steps: int = MAX_EPISODE_STEPS
    distill_batch_rollouts: int = DISTILL_BATCH_ROLLOUTS
    head_init_scale: float = HEAD_INIT_SCALE
    envs: EnvPool = dataclasses.field(default_factory=EnvPool)  # C's emulators, reused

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


def _a2c_and_env(
    config: ExperimentConfig | A2CConfig, env_config: EnvConfig | None
) -> tuple[A2CConfig, EnvConfig]:
    """C's config and the env config: `env_config`, else the experiment's (`EnvConfig()` for
    an A2CConfig)."""
    if isinstance(config, ExperimentConfig):
        return config.a2c, env_config or config.env
    return config, env_config or EnvConfig()


def _overridden(
    a2c: A2CConfig,
    max_episode_steps: int | None,
    distill_batch_rollouts: int | None,
    head_init_scale: float | None,
) -> tuple[int, int, float]:
    """These three A2CConfig fields, each overridden where given (not None); ValueError when
    max_episode_steps < 1."""
    max_episode_steps = a2c.max_episode_steps if max_episode_steps is None else max_episode_steps
    if distill_batch_rollouts is None:
        distill_batch_rollouts = a2c.distill_batch_rollouts
    head_init_scale = a2c.head_init_scale if head_init_scale is None else head_init_scale
    if max_episode_steps < 1:
        raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
    return max_episode_steps, distill_batch_rollouts, head_init_scale


def _a2c_step_of(
    a2c: A2CConfig, model: Controller, optimizer: optax.GradientTransformation, penalized: bool
) -> Callable[..., tuple[ControllerState, dict]]:
    """`make_a2c_step` with `a2c`'s γ and loss weights."""
    return make_a2c_step(
        model,
        optimizer,
        gamma=a2c.gamma,
        value_weight=a2c.value_weight,
        entropy_weight=a2c.entropy_weight,
        penalized=penalized,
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
    compute_dtype: str = "float32",
) -> ControllerTrainer:
    """Build C (from `config.a2c`, or an `A2CConfig`), its optimizer and the jitted entry
    points once. `env_config` defaults to `config.env` (or `EnvConfig()` for an A2CConfig); the
    other keyword arguments override the A2CConfig fields of the same name; C computes in
    `compute_dtype` (`precision.compute_dtype`)."""
    a2c, env_config = _a2c_and_env(config, env_config)
    max_episode_steps, distill_batch_rollouts, head_init_scale = _overridden(
        a2c, max_episode_steps, distill_batch_rollouts, head_init_scale
    )
    controller_model = make_controller(a2c, env_config.n_actions, compute_dtype)
    optimizer = make_controller_optimizer(a2c)
    a2c_step, penalized_a2c_step = (
        _a2c_step_of(a2c, controller_model, optimizer, penalized) for penalized in (False, True)
    )
    rollout_fn = functools.partial(
        make_xla_rollout_fn,
        vae_model,
        mdn_model,
        controller_model,
        n_steps=a2c.n_steps,
        obs_size=env_config.obs_size,
    )
    xla_start, xla_rollout = rollout_fn(a2c_step)
    _, xla_rollout_penalized = rollout_fn(penalized_a2c_step)
    return ControllerTrainer(
        a2c=a2c,
        env_config=env_config,
        vae_model=vae_model,
        mdn_model=mdn_model,
        controller_model=controller_model,
        optimizer=optimizer,
        act=make_act_fn(vae_model, mdn_model, controller_model),
        policy=make_policy_fn(controller_model),
        a2c_step=a2c_step,
        distill_step=make_distill_step(
            controller_model, optimizer, tau=a2c.distill_tau, batch_rollouts=distill_batch_rollouts
        ),
        xla_start=xla_start,
        penalized_a2c_step=penalized_a2c_step,
        xla_rollout_penalized=xla_rollout_penalized,
        xla_rollout=xla_rollout,
        max_episode_steps=max_episode_steps,
        distill_batch_rollouts=distill_batch_rollouts,
        head_init_scale=head_init_scale,
    )
