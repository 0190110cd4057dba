"""Every loss of wmjax as a pure function of arrays (and, for model-level losses, of parameter
pytrees). Each docstring gives the paper's formula, the argument shapes, and how it reduces.

Shape legend: B batch, T time, L latent dims (32), G mixtures (5), A actions (6), H hidden (256).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from wmjax.models.vae import sample_latent

# ---- V: variational auto-encoder losses --------------------------------------------------------

KL_TOLERANCE = 0.5 * 32  # Ha's floor: kl_tolerance_per_dim (0.5) · L (32)


def gaussian_kl(mu: jax.Array, logvar: jax.Array) -> jax.Array:
    """KL(N(μ, σ²) ‖ N(0, I)) = −½ Σ_l (1 + log σ²_l − μ_l² − σ²_l); (..., L) → (...), summed over L."""
    return -0.5 * jnp.sum(1.0 + logvar - jnp.square(mu) - jnp.exp(logvar), axis=-1)


def vae_loss_from_outputs(
    images: jax.Array,
    reconstruction: jax.Array,
    mu: jax.Array,
    logvar: jax.Array,
    *,
    kl_tolerance: float | None = KL_TOLERANCE,
    weights: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """V's loss from its outputs: mean_b [Σ_pixels (x_b − x̂_b)² + max(KL_b, kl_tolerance)].

    images, reconstruction: (B, H, W, C) floats in [0, 1]; mu, logvar: (B, L); KL_b is
    `gaussian_kl`. The floor is Ha's per-example KL tolerance (no floor when None). `weights`
    (B,) turns the batch mean into Σ_b w_b·ℓ_b / Σ_b w_b (0 masks a padded row). Returns
    (loss, {"reconstruction": mean error, "kl": mean unfloored KL}), all scalars.
    """
    reconstruction_b = jnp.sum(jnp.square(images - reconstruction), axis=(1, 2, 3))
    kl_b = gaussian_kl(mu, logvar)
    kl_term_b = kl_b if kl_tolerance is None else jnp.maximum(kl_b, kl_tolerance)
    if weights is None:
        weights = jnp.ones(reconstruction_b.shape, reconstruction_b.dtype)
    total_weight = jnp.sum(weights)

    def batch_mean(values: jax.Array) -> jax.Array:
        return jnp.sum(weights * values) / total_weight

    loss = batch_mean(reconstruction_b + kl_term_b)
    return loss, {"reconstruction": batch_mean(reconstruction_b), "kl": batch_mean(kl_b)}


def vae_loss(
    params: Any,
    images: jax.Array,
    key: jax.Array,
    *,
    model: Any,
    kl_tolerance: float | None = KL_TOLERANCE,
    weights: jax.Array | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`vae_loss_from_outputs` of `model.apply(params, images, key)` → (reconstruction, μ, log σ²).

    params: V's parameter pytree; images (B, 64, 64, 3) floats in [0, 1]; key draws ε of the
    reparameterisation. `model` (a `wmjax.models.vae.VAE`) and `kl_tolerance` are static: close
    over them (`make_vae_loss`) or bind them with functools.partial before `jax.jit`.
    """
    reconstruction, mu, logvar = model.apply(params, images, key)
    return vae_loss_from_outputs(
        images, reconstruction, mu, logvar, kl_tolerance=kl_tolerance, weights=weights
    )


def chained_vae_loss(
    model: Any,
    kl_tolerance: float | None,
    params: Any,
    images: jax.Array,
    key: jax.Array,
    chunks: int,
    encoder_chunks: int | None = None,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """`vae_loss`, a batch mean, as the mean over `chunks` equal slices of the batch (slice i
    draws ε from fold_in(key, i)): the same loss and gradient up to rounding. The convolutions
    run as independent chains, one per slice (XLA's CPU runtime runs them concurrently, and
    their activations stay in cache); the decoder's dense layers (`VAE.decode_dense`: 3.3 M of
    V's 4.3 M parameters) run once over the whole batch, so their kernels are read once. The
    encoder runs in `encoder_chunks` chains (None: `chunks`; it must divide the batch as
    `chunks` does, and be a multiple of `chunks`). One chain when B is not divisible by `chunks`."""
    if chunks <= 1 or images.shape[0] % chunks:
        return vae_loss(params, images, key, model=model, kl_tolerance=kl_tolerance)
    encoder_chunks = encoder_chunks or chunks
    if encoder_chunks % chunks or images.shape[0] % encoder_chunks:
        raise ValueError(
            f"encoder_chunks={encoder_chunks} must be a multiple of chunks={chunks} and divide "
            f"the batch of {images.shape[0]}"
        )
    slices = jnp.split(images, chunks)
    encoded = [
        model.apply(params, part, method="encode") for part in jnp.split(images, encoder_chunks)
    ]
    per_slice = encoder_chunks // chunks  # encoder chains in each slice, in order
    encoded = [
        tuple(jnp.concatenate(parts) for parts in zip(*encoded[i : i + per_slice], strict=True))
        for i in range(0, encoder_chunks, per_slice)
    ]
    z = jnp.concatenate(
        [
            sample_latent(jax.random.fold_in(key, index), mu, logvar)
            for index, (mu, logvar) in enumerate(encoded)
        ]
    )
    hidden = jnp.split(model.apply(params, z, method="decode_dense"), chunks)
    parts = [
        vae_loss_from_outputs(
            part,
            model.apply(params, h, method="decode_convs"),
            mu,
            logvar,
            kl_tolerance=kl_tolerance,
        )
        for part, h, (mu, logvar) in zip(slices, hidden, encoded, strict=True)
    ]
    return jax.tree.map(lambda *values: sum(values) / chunks, *parts)


def make_vae_loss(
    model: Any, kl_tolerance: float | None = KL_TOLERANCE
) -> Callable[..., tuple[jax.Array, dict[str, jax.Array]]]:
    """`vae_loss` with `model` and `kl_tolerance` closed over: `(params, images, key, weights=None)`."""

    def loss_fn(
        params: Any, images: jax.Array, key: jax.Array, weights: jax.Array | None = None
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        return vae_loss(
            params, images, key, model=model, kl_tolerance=kl_tolerance, weights=weights
        )

    return loss_fn


# ---- M: mixture-density RNN losses, C: distillation --------------------------------------------

LOG_SIGMA_MIN = -10.0
"""Lower clamp of the MDN's log σ (σ ≈ 4.5e-5) in `gmm_nll` and in rehearsal sampling. Outside
[LOG_SIGMA_MIN, LOG_SIGMA_MAX] the value is clipped (zero gradient), so in float32 the NLL and
its gradient stay finite for any log σ (|log σ| = 50 included) and any |x − μ| below ~1e14
(e.g. 40 clamped σ, or 40 units, away)."""
LOG_SIGMA_MAX = 10.0
"""Upper clamp of the MDN's log σ (σ ≈ 2.2e4); see LOG_SIGMA_MIN."""
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)  # a Python float: no JAX call at import


def clamp_log_sigma(log_sigma: jax.Array) -> jax.Array:
    """log σ clipped to [LOG_SIGMA_MIN, LOG_SIGMA_MAX]."""
    return jnp.clip(log_sigma, LOG_SIGMA_MIN, LOG_SIGMA_MAX)


def gmm_nll(pi_logits: jax.Array, mu: jax.Array, log_sigma: jax.Array, x: jax.Array) -> jax.Array:
    """Mixture NLL per latent dim, averaged over L (design §3):

        (1/L) Σ_l −log Σ_g softmax(Π_l)_g N(x_l; μ_lg, σ_lg),   σ = exp(clamp(log σ))

    computed as −logsumexp_g(log_softmax(Π)_g + log N). pi_logits, mu, log_sigma (..., L, G);
    x (..., L) -> (...)."""
    log_sigma = clamp_log_sigma(log_sigma)
    standardized = (x[..., None] - mu) * jnp.exp(-log_sigma)
    log_normal = -0.5 * jnp.square(standardized) - log_sigma - _LOG_SQRT_2PI
    log_mixture = jax.nn.logsumexp(jax.nn.log_softmax(pi_logits, axis=-1) + log_normal, axis=-1)
    return -jnp.mean(log_mixture, axis=-1)


def bce_with_logits(logits: jax.Array, targets: jax.Array) -> jax.Array:
    """Elementwise binary cross-entropy −[y log σ(x) + (1 − y) log(1 − σ(x))] from logits x,
    soft targets y ∈ [0, 1] allowed, in the stable form max(x, 0) − x·y + log1p(exp(−|x|))."""
    return jnp.maximum(logits, 0.0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))


def distillation_loss(
    student_logits: jax.Array, teacher_logits: jax.Array, tau: float = 0.01
) -> jax.Array:
    """Policy distillation from C* (design §4), returned in KL form:

        KL(p_T ‖ p_S) = Σ_a p_T,a (log p_T,a − log p_S,a),  p_T = softmax(π*/τ), p_S = softmax(π/τ)

    which equals the cross-entropy −Σ p_T log p_S minus the teacher's entropy (a constant of
    the student), so it has the cross-entropy's gradient (p_S − p_T)/τ but is 0 at p_S = p_T.
    Gradients stop at the teacher. (..., A) logits -> (...)."""
    teacher_log_probs = jax.nn.log_softmax(jax.lax.stop_gradient(teacher_logits) / tau, axis=-1)
    student_log_probs = jax.nn.log_softmax(student_logits / tau, axis=-1)
    return jnp.sum(jnp.exp(teacher_log_probs) * (teacher_log_probs - student_log_probs), axis=-1)


MDN_TERMS = ("gmm", "reward", "done")


def mdn_loss_from_outputs(
    outputs: Any, z: jax.Array, rewards: jax.Array, dones: jax.Array, mask: jax.Array
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """M's loss over segments from the head's outputs over every step (design §3).

    Alignment over a segment of T steps (outputs[t] = head([h_t, one_hot(a_t)]), h_t after z_t):
      gmm    : outputs[t] vs z[t+1] for t = 0..T−2 (T−1 predictions), valid iff mask[t+1];
      reward : MSE of outputs.reward[t] vs rewards[t] for t = 0..T−1, valid iff mask[t];
      done   : BCE of outputs.done_logit[t] vs dones[t] (soft) for t = 0..T−1, valid iff mask[t].
    Reward and done use every step so a rollout's final done (the last step of its last window)
    is a target. Masks are prefixes (1 then 0); each term is averaged over its valid steps of the
    whole batch, and the total is the mean of the three terms (also the evaluation metric).

    outputs: MDNOutputs with leading (B, T); z (B, T, L); rewards, dones, mask (B, T).
    Returns (total, {"gmm", "reward", "done"})."""
    sums, counts = mdn_loss_sums(outputs, z, rewards, dones, mask)
    terms = {name: sums[name] / jnp.maximum(counts[name], 1.0) for name in MDN_TERMS}
    return (terms["gmm"] + terms["reward"] + terms["done"]) / 3.0, terms


def mdn_loss_sums(
    outputs: Any, z: jax.Array, rewards: jax.Array, dones: jax.Array, mask: jax.Array
) -> tuple[dict[str, jax.Array], dict[str, jax.Array]]:
    """The masked sums and valid-step counts behind `mdn_loss_from_outputs` (same alignment),
    so chunked evaluation can add them up before dividing."""
    mask = mask.astype(jnp.float32)
    nll = gmm_nll(
        outputs.pi_logits[:, :-1], outputs.mu[:, :-1], outputs.log_sigma[:, :-1], z[:, 1:]
    )
    reward_error = jnp.square(outputs.reward - rewards.astype(jnp.float32))
    done_error = bce_with_logits(outputs.done_logit, dones.astype(jnp.float32))
    sums = {
        "gmm": jnp.sum(nll * mask[:, 1:]),
        "reward": jnp.sum(reward_error * mask),
        "done": jnp.sum(done_error * mask),
    }
    counts = {"gmm": jnp.sum(mask[:, 1:]), "reward": jnp.sum(mask), "done": jnp.sum(mask)}
    return sums, counts


def mdn_loss(
    params: Any,
    z: jax.Array,
    actions: jax.Array,
    rewards: jax.Array,
    dones: jax.Array,
    mask: jax.Array,
    *,
    model: Any,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """M's loss on segments: run `model` (an MDNRNN, h = 0 at the segment start) over all T
    steps of z (B, T, L) and actions (B, T), then `mdn_loss_from_outputs` (see its alignment).
    Returns (total, {"gmm", "reward", "done"}); bind `model` with functools.partial to jit."""
    outputs, _ = model.apply(params, z, actions)
    return mdn_loss_from_outputs(outputs, z, rewards, dones, mask)


# ---- C: actor-critic controller (A2C) and its masked distillation -----------------------------


def nstep_returns(
    rewards: jax.Array, dones: jax.Array, bootstrap_value: jax.Array, gamma: float | jax.Array
) -> jax.Array:
    """A2C's n-step returns, cut at episode ends (design §4), by a reverse `lax.scan` over time:

        G_T = V(s_T),   G_t = r_t + γ·(1 − d_t)·G_{t+1},   t = T−1, …, 0

    rewards, dones (T, N): the (clipped) reward of step t and 1 where the episode ended at step t
    (nothing after that step is credited to it); bootstrap_value (N,): the critic's value of the
    state after the last step (gradients stop there). Returns G (T, N) float32."""
    rewards = rewards.astype(jnp.float32)
    continues = 1.0 - dones.astype(jnp.float32)

    def backward(next_return: jax.Array, step: tuple[jax.Array, jax.Array]):
        reward_t, continue_t = step
        return_t = reward_t + gamma * continue_t * next_return
        return return_t, return_t

    bootstrap = jax.lax.stop_gradient(bootstrap_value.astype(jnp.float32))
    _, returns = jax.lax.scan(backward, bootstrap, (rewards, continues), reverse=True)
    return returns


def _masked_mean(values: jax.Array, mask: jax.Array) -> jax.Array:
    """Σ mask·values / max(Σ mask, 1): the mean over valid entries (0 when none is valid)."""
    mask = mask.astype(values.dtype)
    return jnp.sum(values * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def a2c_loss(
    params: Any,
    batch: Any,
    *,
    model: Any,
    value_weight: float = 0.5,
    entropy_weight: float = 0.01,
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The synchronous advantage actor-critic loss over a batch of n-step rollouts (design §4):

        (π, V) = C([z, h]),  A = sg(G − V)
        policy  = −mean[log π(a | z, h) · A]
        value   =  mean[(G − V)²]
        entropy =  mean[−Σ_a π_a log π_a]
        loss    =  policy + value_weight·value − entropy_weight·entropy

    means over the valid steps (mask 1); sg is stop_gradient (the returns are targets too).
    With value_weight 0.5 this is DeepRL's objective (it writes ½·MSE with weight 1).

    batch: any container with z (..., L), h (..., H), actions (...) int, returns (...) and
    mask (...) (1 = a real transition, 0 = e.g. an autoreset step whose action was ignored);
    `model` is a `wmjax.models.controller.Controller` (static: bind it before `jax.jit`).
    Leading dims are free ((T, N) rollouts or a flat (B,) batch). Returns (loss, {"policy",
    "value", "entropy"}), scalars."""
    outputs = model.apply(params, batch.z, batch.h)
    log_probs = jax.nn.log_softmax(outputs.logits, axis=-1)
    actions = batch.actions.astype(jnp.int32)
    log_prob_taken = jnp.take_along_axis(log_probs, actions[..., None], axis=-1)[..., 0]
    returns = jax.lax.stop_gradient(batch.returns.astype(jnp.float32))
    advantage = jax.lax.stop_gradient(returns - outputs.value)
    entropy_t = -jnp.sum(jnp.exp(log_probs) * log_probs, axis=-1)

    policy = -_masked_mean(log_prob_taken * advantage, batch.mask)
    value = _masked_mean(jnp.square(returns - outputs.value), batch.mask)
    entropy = _masked_mean(entropy_t, batch.mask)
    loss = policy + value_weight * value - entropy_weight * entropy
    return loss, {"policy": policy, "value": value, "entropy": entropy}


def controller_distillation_loss(
    params: Any, batch: Any, *, model: Any, tau: float = 0.01
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """C's distillation from C* on simulated steps (design §4), masked:

        loss = Σ mask · KL(softmax(π*/τ) ‖ softmax(C([z, h])/τ)) / Σ mask

    with the KL of `distillation_loss` (the cross-entropy's gradient, 0 at a perfect student).
    batch: any container with z (..., L), h (..., H), teacher_logits (..., A) (π* stored in the
    pseudo-samples) and mask (...) (0 after a sampled done). Returns (loss, {"distillation"})."""
    logits = model.apply(params, batch.z, batch.h).logits
    loss = _masked_mean(distillation_loss(logits, batch.teacher_logits, tau), batch.mask)
    return loss, {"distillation": loss}
