"""Pseudo-rehearsal (design §5): simulated rollouts from frozen snapshots M*, C*.

The generator is ONE jitted function, `jax.vmap` over rollouts of a `lax.scan` over time, built
once by `make_generator`; a new snapshot of the same shapes reuses its compile. One rollout:

    seed:  z_s ~ N(0, I), a_s ~ U{0..A−1}, carry = (0, 0)
           carry_s = LSTM(z_s, 0);  z_0 ~ MDN([h_s, a_s]);  carry_0 = LSTM(z_0, carry_s)
    t = 0..T−1:
           π_t = C*([z_t, h_t]),  a_t ~ softmax(π_t)     (random data policy without C*)
           MDN([h_t, a_t]) -> z_{t+1} ~ mixture at `temperature`, r_t, d_t = sigmoid(done logit)
           h_{t+1} = LSTM(z_{t+1}, h_t)
    stored: (z_t, a_t, r_t, d_t, π_t, h_t) and mask_t.

That is, the seed step plays the part of a step −1, after which the recurrence is exactly M's
training semantics (h_t = LSTM(z_t, h_{t−1}); the head on [h_t, a_t] predicts z_{t+1}, r_t, d_t).

Sampling at temperature τ (as Ha & Schmidhuber's world models): per latent dim pick a mixture g
from softmax(Π/τ), then z = μ_g + σ_g·sqrt(τ)·ε, σ = exp(clamp(log σ)) with the clamp of
`wmjax.models.losses.gmm_nll`. τ = 1 samples the model's own mixture. τ must be > 0. Categorical draws
(mixtures, C*'s actions) invert the CDF at one uniform each, and all of a rollout's step noise is
drawn before its scan (`StepNoise`): cheaper than splitting keys and drawing Gumbel noise at every
step, for the same distributions (docs/timings.md).

Dones: d_t is stored as a soft target. A done drawn from Bernoulli(d_t) ends the rollout: the step
with the done stays valid (mask 1) and every later step is masked (mask 0). Rewards r_t are the
raw reward unit (an estimate of the clipped reward, not re-clipped).

Without C* (no controller model, or a snapshot without controller params), actions follow the
random data policy of design §1 — repeat the previous action (the seed action at t = 0) with
probability 1/2, else draw one of the A uniformly (which may repeat it too, so
P(a_t = a_{t−1}) = 1/2 + 1/(2A) = 7/12 for A = 6) — and policy_logits are zeros (a uniform
softmax; they are only meaningful for distillation, which needs C*).

Shape legend: N rollouts, T time, L latent (32), G mixtures (5), A actions (6), H hidden (256).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp

from wmjax.models.losses import clamp_log_sigma
from wmjax.models.mdn_rnn import MDNRNN, MDNOutputs, zero_carry
from wmjax.world_model.batches import EXACT_LOGVAR, MDNBatch, concat_rows


@flax.struct.dataclass
class Snapshot:
    """Frozen parameter pytrees of M* and (optionally) C*; never handed to an optimizer."""

    mdn_params: Any
    controller_params: Any = None


class Rollouts(NamedTuple):
    """Simulated rollouts; step t holds (z_t, a_t, r_t, d_t, π_t, h_t)."""

    z: jax.Array  # (N, T, L) float32
    actions: jax.Array  # (N, T) int32
    rewards: jax.Array  # (N, T) float32
    dones: jax.Array  # (N, T) float32 done probabilities d_t (soft targets)
    policy_logits: jax.Array  # (N, T, A) C*'s logits π_t; zeros without C*
    h: jax.Array  # (N, T, H) LSTM output after z_t
    mask: jax.Array  # (N, T) float32, 1 up to and including the first sampled done


def _inverse_cdf(logits: jax.Array, u: jax.Array) -> jax.Array:
    """A draw from softmax(logits) over the last axis by inverting its CDF at u ~ U[0, 1) (one
    uniform per draw, where the Gumbel trick needs one per category): the number of the first
    K − 1 cumulative probabilities that are ≤ u, so rounding can never give index K."""
    cdf = jnp.cumsum(jax.nn.softmax(logits, axis=-1), axis=-1)[..., :-1]
    return jnp.sum(cdf <= u[..., None], axis=-1, dtype=jnp.int32)


def mixture_from_noise(
    outputs: MDNOutputs, u: jax.Array, eps: jax.Array, temperature: float | jax.Array
) -> jax.Array:
    """z from the MDN's mixture at `temperature` given the noise: u ~ U[0, 1) (..., L) picks the
    mixture per latent dim (inverse CDF of softmax(Π/τ)), eps ~ N(0, 1) (..., L) the Gaussian:
    z = μ_g + σ_g·sqrt(τ)·eps. (..., L, G) outputs -> (..., L)."""
    component = _inverse_cdf(outputs.pi_logits / temperature, u)[..., None]

    def pick(x: jax.Array) -> jax.Array:
        return jnp.take_along_axis(x, component, axis=-1)[..., 0]

    sigma = jnp.exp(clamp_log_sigma(pick(outputs.log_sigma))) * jnp.sqrt(temperature)
    return pick(outputs.mu) + sigma * eps


def sample_mixture(
    key: jax.Array, outputs: MDNOutputs, temperature: float | jax.Array
) -> jax.Array:
    """One z from the MDN's mixture per latent dim at `temperature`: (..., L, G) -> (..., L)."""
    u_key, eps_key = jax.random.split(key)
    shape = outputs.mu.shape[:-1]
    u = jax.random.uniform(u_key, shape, outputs.mu.dtype)
    return mixture_from_noise(
        outputs, u, jax.random.normal(eps_key, shape, outputs.mu.dtype), temperature
    )


class StepNoise(NamedTuple):
    """The randomness of one rollout, drawn before its scan in one batched call per field (cheaper
    on the CPU than splitting keys at every step); leading axis T."""

    component: jax.Array  # (T, L) U[0, 1): the mixture of each latent dim
    eps: jax.Array  # (T, L) N(0, 1): the Gaussian draw
    action: jax.Array  # (T,) U[0, 1): C*'s action (inverse CDF), or the fresh random action
    repeat: jax.Array  # (T,) U[0, 1): the random policy repeats its action when < 1/2
    done: jax.Array  # (T,) U[0, 1): the rollout ends when < d_t


def draw_step_noise(key: jax.Array, length: int, latent_dim: int) -> StepNoise:
    """Independent noise for `length` steps of one rollout."""
    keys = jax.random.split(key, 5)
    uniform = functools.partial(jax.random.uniform, dtype=jnp.float32)
    return StepNoise(
        component=uniform(keys[0], (length, latent_dim)),
        eps=jax.random.normal(keys[1], (length, latent_dim), jnp.float32),
        action=uniform(keys[2], (length,)),
        repeat=uniform(keys[3], (length,)),
        done=uniform(keys[4], (length,)),
    )


def random_policy_action(
    u_repeat: jax.Array, u_action: jax.Array, previous_action: jax.Array, n_actions: int
) -> jax.Array:
    """design §1's data policy from two uniforms: the previous action when u_repeat < 1/2, else
    action ⌊u_action·A⌋ (uniform over A)."""
    fresh = jnp.minimum((u_action * n_actions).astype(jnp.int32), n_actions - 1)
    return jnp.where(u_repeat < 0.5, previous_action, fresh)


def make_generate_fn(
    mdn_model: MDNRNN, controller_model: Any | None = None
) -> Callable[..., Rollouts]:
    """The pure generator `generate(snapshot, key, n_rollouts, length, *, temperature=1.0) ->
    Rollouts` (not jitted: `make_generator` jits it; the continual loop vmaps it over members
    first). Without `controller_model`, or for a snapshot whose controller_params is None,
    actions follow the random data policy."""
    n_actions = mdn_model.n_actions
    latent_dim = mdn_model.latent_dim

    def generate(
        snapshot: Snapshot,
        key: jax.Array,
        n_rollouts: int,
        length: int,
        *,
        temperature: float | jax.Array = 1.0,
    ) -> Rollouts:
        mdn_params = jax.lax.stop_gradient(snapshot.mdn_params)
        use_controller = controller_model is not None and snapshot.controller_params is not None
        controller_params = jax.lax.stop_gradient(snapshot.controller_params)

        lstm_step = functools.partial(mdn_model.apply, mdn_params, method=MDNRNN.lstm_step)
        head = functools.partial(mdn_model.apply, mdn_params, method=MDNRNN.head)

        def act(noise: StepNoise, z_t: jax.Array, h_t: jax.Array, previous: jax.Array):
            if use_controller:
                logits = controller_model.apply(controller_params, z_t, h_t).logits
                return _inverse_cdf(logits, noise.action), logits
            zeros = jnp.zeros((n_actions,), jnp.float32)
            return random_policy_action(noise.repeat, noise.action, previous, n_actions), zeros

        def rollout(key: jax.Array) -> Rollouts:
            seed_z_key, seed_action_key, first_z_key, steps_key = jax.random.split(key, 4)
            seed_z = jax.random.normal(seed_z_key, (latent_dim,), jnp.float32)
            seed_action = jax.random.randint(seed_action_key, (), 0, n_actions, jnp.int32)
            carry = lstm_step(zero_carry((), mdn_model.hidden_size), seed_z)
            z_0 = sample_mixture(first_z_key, head(carry[1], seed_action), temperature)
            carry = lstm_step(carry, z_0)

            def step(state, noise: StepNoise):
                carry, z_t, previous_action, alive = state
                h_t = carry[1]
                a_t, logits = act(noise, z_t, h_t, previous_action)
                outputs = head(h_t, a_t)
                z_next = mixture_from_noise(outputs, noise.component, noise.eps, temperature)
                d_t = jax.nn.sigmoid(outputs.done_logit)
                done = (noise.done < d_t).astype(jnp.float32)
                next_state = (lstm_step(carry, z_next), z_next, a_t, alive * (1.0 - done))
                return next_state, Rollouts(z_t, a_t, outputs.reward, d_t, logits, h_t, alive)

            initial = (carry, z_0, seed_action, jnp.ones((), jnp.float32))
            noise = draw_step_noise(steps_key, length, latent_dim)
            _, steps = jax.lax.scan(step, initial, noise)
            return steps

        return jax.vmap(rollout)(jax.random.split(key, n_rollouts))

    return generate


def make_generator(
    mdn_model: MDNRNN, controller_model: Any | None = None
) -> Callable[..., Rollouts]:
    """Build `generate(snapshot, key, n_rollouts, length, *, temperature=1.0) -> Rollouts`, one
    jitted function (n_rollouts and length static, temperature traced) for this M (and C)
    architecture (`make_generate_fn`)."""
    compiled = jax.jit(
        make_generate_fn(mdn_model, controller_model), static_argnames=("n_rollouts", "length")
    )

    def generate_rollouts(
        snapshot: Snapshot,
        key: jax.Array,
        n_rollouts: int,
        length: int,
        *,
        temperature: float | jax.Array = 1.0,
    ) -> Rollouts:
        temperature = jnp.asarray(temperature, jnp.float32)  # always traced: no recompiles
        return compiled(snapshot, key, n_rollouts, length, temperature=temperature)

    generate_rollouts.compiled = compiled  # the jitted function (for compile counting)
    return generate_rollouts


# ---- mixing simulated rollouts into M's batches ------------------------------------------------


@functools.partial(jax.jit, static_argnames=("n_sim",))
def make_rehearsal_batch(
    real_batch: MDNBatch, sim: Rollouts, key: jax.Array, *, n_sim: int | None = None
) -> MDNBatch:
    """M's rehearsal batch: the real segments (B_real, T) followed by `n_sim` simulated rollouts
    (default B_real: design §5's 1:1, 16 + 16) drawn without replacement from the pool `sim`
    (length T, as the real segments). Simulated latents are exact (logvar = −inf), dones soft,
    masks as generated. Everything is float32 (actions int32), so one train-step compile
    serves every rehearsal batch."""
    n_sim = real_batch.mu.shape[0] if n_sim is None else n_sim
    index = jax.random.choice(key, sim.z.shape[0], (n_sim,), replace=False)
    z = sim.z[index].astype(jnp.float32)
    simulated = MDNBatch(
        mu=z,
        logvar=jnp.full_like(z, EXACT_LOGVAR),
        actions=sim.actions[index],
        rewards=sim.rewards[index],
        dones=sim.dones[index],
        mask=sim.mask[index],
    )
    return concat_rows(real_batch, simulated)
