"""C's training, the pure level (design §4): the containers that cross the jit boundary, the
builders of C's module, optimizer and initial state, and pure host helpers. The losses
(`nstep_returns`, `a2c_loss`, `controller_distillation_loss`) are in `wmjax.models.losses`.

Optimizer (choice) (design §4, DeepRL's Atari A2C): `optax.chain(clip_by_global_norm(5),
rmsprop(1e-4, decay=0.99, eps=1e-5, eps_in_sqrt=False))`. PyTorch's RMSprop, which DeepRL uses,
keeps v ← α·v + (1 − α)·g² from v = 0 and steps lr·g / (√v + ε); optax's default
(`eps_in_sqrt=True`) divides by √(v + ε) instead, so eps_in_sqrt=False is the faithful choice
(`initial_scale` 0 and no centering or momentum match PyTorch's defaults too). optax's clip
scales by 5/‖g‖ where PyTorch's `clip_grad_norm_` uses 5/(‖g‖ + 1e-6).

Distillation keeps its own RMSprop statistics (`ControllerState.distill_opt_state`): its
gradients are ~1/τ = 100× the A2C gradients' scale, and a shared ν would shrink the next few
hundred A2C steps.

Init (choice): C's actor and critic kernels are scaled by 1e-3 after flax's init, as DeepRL's
`layer_init(..., 1e-3)` heads, so the first policy is near-uniform and the first values near 0.

Shape legend: N envs, T rollout steps (n = 5), L latent (32), H LSTM hidden (256), A actions (6),
B simulated rollouts per minibatch (16), S simulated steps (32), K minibatches per phase.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax

from wmjax.config import A2CConfig
from wmjax.methods.base import Penalty
from wmjax.models.controller import Controller
from wmjax.models.mdn_rnn import Carry

MAX_EPISODE_STEPS = A2CConfig.max_episode_steps
"""(choice) Episode cap for C's envs, in agent steps (`A2CConfig.max_episode_steps`)."""
DISTILL_BATCH_ROLLOUTS = A2CConfig.distill_batch_rollouts
"""(choice) Simulated rollouts per distillation minibatch (`A2CConfig.distill_batch_rollouts`)."""
HEAD_INIT_SCALE = A2CConfig.head_init_scale
"""(choice) Scale of C's actor and critic kernels at init (`A2CConfig.head_init_scale`)."""


# ---- containers ------------------------------------------------------------------------------


class ControllerState(NamedTuple):
    """Everything C's training updates; a plain pytree (checkpoint it as it is)."""

    params: Any
    opt_state: Any  # RMSprop (+ clip) state of the A2C updates
    distill_opt_state: Any  # RMSprop (+ clip) state of the distillation updates
    step: jax.Array  # () int32, A2C updates so far
    penalty_state: Any = None  # a penalty method's state of C (`Penalty.init`); else None


@flax.struct.dataclass
class ControllerPenalty:
    """A penalty method's pull on C's A2C loss, λ/2 · Σ Ω (θ − θ*)² toward C*
    (`wmjax.models.penalty`): Ω from the state's `penalty_state` by `rule`
    (`wmjax.methods.base.Penalty`: the default L2 has none, Ω = 1), which every penalized update
    also accumulates into. `rule` is static: each penalty compiles its own step."""

    anchor: Any  # C*'s parameters θ*
    strength: jax.Array  # () λ
    rule: Penalty = flax.struct.field(pytree_node=False, default=Penalty())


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


# ---- builders ----------------------------------------------------------------------------------


def make_controller(
    a2c: A2CConfig, n_actions: int = 6, compute_dtype: str = "float32"
) -> Controller:
    """C of an `A2CConfig`: one hidden layer of `hidden_size` ReLU units, actor and critic heads
    (matmuls in `compute_dtype`)."""
    return Controller(n_actions=n_actions, hidden_size=a2c.hidden_size, compute_dtype=compute_dtype)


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


# ---- pure helpers ------------------------------------------------------------------------------


def distill_pool(pseudo_samples: Any) -> DistillBatch:
    """The distillation inputs of pseudo-samples (`wmjax.world_model.rehearsal.Rollouts` from M*/C*: z, h,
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


def env_seeds(entropy: int | list[int], n_envs: int) -> np.ndarray:
    """One reset seed per env from `entropy` (a seed or a list of ints; below 2**31: ALE
    takes C ints)."""
    return np.random.SeedSequence(entropy).generate_state(n_envs).astype(np.int64) % (2**31)
