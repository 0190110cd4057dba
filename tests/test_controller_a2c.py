"""C's pure level (wmjax.controller.a2c) and its losses: n-step returns, the A2C and
distillation losses against independent references (with and without jit), and the optimizer
(RMSprop) against PyTorch's."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from controller_helpers import (
    CONTROLLER,
    A,
    controller_params,
    distill_pool,
    features,
)
from scipy import special

from wmjax.config import A2CConfig
from wmjax.controller import A2CBatch, make_controller_optimizer
from wmjax.models.losses import a2c_loss, controller_distillation_loss, nstep_returns

# ---- n-step returns -----------------------------------------------------------------------------


def _python_returns(rewards, dones, bootstrap, gamma):
    steps, envs = rewards.shape
    returns = np.zeros((steps, envs))
    for env in range(envs):
        running = bootstrap[env]
        for t in reversed(range(steps)):
            running = rewards[t, env] + gamma * (1.0 - dones[t, env]) * running
            returns[t, env] = running
    return returns


class NStepReturnsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_equals_a_python_loop_with_episode_ends(self) -> None:
        rng = np.random.default_rng(0)
        rewards = rng.choice([-1.0, 0.0, 1.0], size=(5, 4)).astype(np.float32)
        dones = np.zeros((5, 4), np.float32)
        dones[2, 0] = dones[0, 1] = dones[4, 2] = dones[1, 3] = dones[3, 3] = 1.0
        bootstrap = rng.normal(size=4).astype(np.float32)
        returns = self.variant(functools.partial(nstep_returns, gamma=0.99))(
            rewards, dones, bootstrap
        )
        chex.assert_shape(returns, (5, 4))
        expected = _python_returns(rewards, dones, bootstrap, 0.99)
        np.testing.assert_allclose(returns, expected, rtol=1e-6, atol=1e-6)
        # an episode end cuts the bootstrap: env 2 ended at the last step
        np.testing.assert_allclose(returns[4, 2], rewards[4, 2])

    def test_no_gradient_through_the_bootstrap(self) -> None:
        grad = jax.grad(
            lambda v: jnp.sum(nstep_returns(jnp.ones((3, 2)), jnp.zeros((3, 2)), v, 0.9))
        )
        np.testing.assert_array_equal(grad(jnp.ones(2)), 0.0)


# ---- the A2C loss -------------------------------------------------------------------------------


def _a2c_batch(params, seed: int = 1, shape=(5, 3), zero_advantage: bool = False) -> A2CBatch:
    rng = np.random.default_rng(seed)
    z, h = features(seed, shape)
    actions = rng.integers(0, A, size=shape).astype(np.int32)
    mask = (rng.uniform(size=shape) > 0.2).astype(np.float32)
    if zero_advantage:
        returns = np.asarray(CONTROLLER.apply(params, z, h).value)
    else:
        returns = rng.normal(size=shape).astype(np.float32)
    return A2CBatch(z, h, actions, returns, mask)


def _numpy_entropy(logits, mask) -> float:
    log_p = special.log_softmax(np.asarray(logits, np.float64), axis=-1)
    entropy = -np.sum(np.exp(log_p) * log_p, -1)
    return float(np.sum(entropy * mask) / np.sum(mask))


class A2CLossTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_zero_advantage_leaves_value_and_entropy_terms(self) -> None:
        params = controller_params()
        batch = _a2c_batch(params, zero_advantage=True)
        loss_fn = functools.partial(a2c_loss, model=CONTROLLER)
        loss, terms = self.variant(loss_fn)(params, batch)
        np.testing.assert_allclose(terms["policy"], 0.0, atol=1e-7)
        np.testing.assert_allclose(terms["value"], 0.0, atol=1e-10)
        np.testing.assert_allclose(
            loss, 0.5 * terms["value"] - 0.01 * terms["entropy"], rtol=1e-6, atol=1e-7
        )
        # the gradient is the entropy bonus's alone (A = 0 and G = V kill the other two)
        grads = jax.grad(lambda p: loss_fn(p, batch)[0])(params)

        def entropy_objective(p):
            logits = CONTROLLER.apply(p, batch.z, batch.h).logits
            log_p = jax.nn.log_softmax(logits)
            entropy = -jnp.sum(jnp.exp(log_p) * log_p, -1)
            return -0.01 * jnp.sum(entropy * batch.mask) / jnp.sum(batch.mask)

        expected = jax.grad(entropy_objective)(params)
        chex.assert_trees_all_close(grads, expected, rtol=1e-5, atol=1e-8)

    @chex.variants(with_jit=True, without_jit=True)
    def test_terms_match_numpy(self) -> None:
        params = controller_params(3)
        batch = _a2c_batch(params, seed=4)
        loss, terms = self.variant(functools.partial(a2c_loss, model=CONTROLLER))(params, batch)
        outputs = CONTROLLER.apply(params, batch.z, batch.h)
        logits, values = np.asarray(outputs.logits, np.float64), np.asarray(outputs.value)
        mask = batch.mask
        entropy = _numpy_entropy(logits, mask)
        log_p = special.log_softmax(logits, axis=-1)
        log_p_taken = np.take_along_axis(log_p, batch.actions[..., None], -1)[..., 0]
        advantage = batch.returns - values
        policy = -np.sum(log_p_taken * advantage * mask) / mask.sum()
        value = np.sum(np.square(batch.returns - values) * mask) / mask.sum()
        np.testing.assert_allclose(terms["entropy"], entropy, rtol=1e-5)
        np.testing.assert_allclose(terms["policy"], policy, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(terms["value"], value, rtol=1e-5)
        np.testing.assert_allclose(loss, policy + 0.5 * value - 0.01 * entropy, rtol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_entropy_closed_form_of_uniform_policy(self) -> None:
        params = jax.tree.map(jnp.zeros_like, controller_params())  # logits all 0: uniform
        batch = _a2c_batch(params, seed=5)
        _, terms = self.variant(functools.partial(a2c_loss, model=CONTROLLER))(params, batch)
        np.testing.assert_allclose(terms["entropy"], np.log(A), rtol=1e-6)


# ---- distillation -------------------------------------------------------------------------------


class DistillationLossTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_identical_teacher_gives_zero(self) -> None:
        params = controller_params()
        pool = distill_pool(0)
        teacher = CONTROLLER.apply(params, pool.z, pool.h).logits
        loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=0.01)
        loss, _ = self.variant(loss_fn)(params, pool._replace(teacher_logits=teacher))
        np.testing.assert_allclose(loss, 0.0, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_mask_drops_steps(self) -> None:
        params = controller_params()
        pool = distill_pool(1)
        loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=1.0)
        garbage = pool.teacher_logits.copy()
        garbage[0, 3:] = 1e3  # masked steps: changing them changes nothing
        loss, _ = self.variant(loss_fn)(params, pool)
        loss_garbage, _ = self.variant(loss_fn)(params, pool._replace(teacher_logits=garbage))
        np.testing.assert_allclose(loss, loss_garbage, rtol=1e-6)


# ---- optimizer ---------------------------------------------------------------------------------


def test_rmsprop_matches_pytorch() -> None:
    """optax.rmsprop(eps_in_sqrt=False) with global-norm clip == torch RMSprop + clip_grad_norm_."""
    torch = pytest.importorskip("torch")
    a2c = A2CConfig(learning_rate=1e-2)
    optimizer = make_controller_optimizer(a2c)
    rng = np.random.default_rng(0)
    param = rng.normal(size=(4, 3)).astype(np.float32)
    grads = [rng.normal(scale=s, size=(4, 3)).astype(np.float32) for s in (0.1, 10.0, 1.0)]
    state, value = optimizer.init(param), jnp.asarray(param)
    torch_param = torch.nn.Parameter(torch.from_numpy(param.copy()))
    torch_optimizer = torch.optim.RMSprop([torch_param], lr=1e-2, alpha=0.99, eps=1e-5)
    for grad in grads:
        updates, state = optimizer.update(jnp.asarray(grad), state, value)
        value = optax.apply_updates(value, updates)
        torch_param.grad = torch.from_numpy(grad.copy())
        torch.nn.utils.clip_grad_norm_([torch_param], a2c.grad_clip)
        torch_optimizer.step()
    np.testing.assert_allclose(value, torch_param.detach().numpy(), rtol=1e-5, atol=1e-6)


def _numpy_clipped_rmsprop(params, grads_per_step, *, lr, decay, eps, max_norm):
    """PyTorch-style RMSprop after a global-norm clip, in float64 numpy over a dict of arrays:
    g ← g·max_norm/‖g‖ where ‖g‖ (over every leaf) ≥ max_norm; ν ← decay·ν + (1 − decay)·g²
    from ν = 0; θ ← θ − lr·g / (√ν + eps). Not centered, no momentum."""
    params = {k: np.asarray(v, np.float64) for k, v in params.items()}
    nu = {k: np.zeros_like(v) for k, v in params.items()}
    for grads in grads_per_step:
        grads = {k: np.asarray(v, np.float64) for k, v in grads.items()}
        norm = np.sqrt(sum(np.sum(g**2) for g in grads.values()))
        if norm >= max_norm:
            grads = {k: g * (max_norm / norm) for k, g in grads.items()}
        for k, g in grads.items():
            nu[k] = decay * nu[k] + (1.0 - decay) * g**2
            params[k] = params[k] - lr * g / (np.sqrt(nu[k]) + eps)
    return params


def test_controller_optimizer_matches_a_numpy_rmsprop() -> None:
    """`make_controller_optimizer` over 6 steps on a two-leaf pytree equals a numpy RMSprop
    (eps outside √ν, ν from 0, global-norm clip first). The gradients' scales put some steps
    under the clip and some over it, and make ν's eps placement matter (ν ~ eps² for the tiny
    ones). No torch needed (the PyTorch comparison above is skipped without it)."""
    a2c = A2CConfig(learning_rate=3e-3, rms_decay=0.9, rms_eps=1e-3, grad_clip=2.0)
    optimizer = make_controller_optimizer(a2c)
    rng = np.random.default_rng(7)
    params = {
        "kernel": rng.normal(size=(3, 2)).astype(np.float32),
        "bias": rng.normal(size=(2,)).astype(np.float32),
    }
    scales = (0.2, 5.0, 1e-4, 1.0, 20.0, 0.05)
    grads_per_step = [
        {k: (s * rng.normal(size=v.shape)).astype(np.float32) for k, v in params.items()}
        for s in scales
    ]
    norms = [
        np.sqrt(sum(np.sum(g.astype(np.float64) ** 2) for g in gs.values()))
        for gs in grads_per_step
    ]
    assert min(norms) < a2c.grad_clip < max(norms)  # both branches of the clip are taken

    @jax.jit
    def step(value, state, grads):
        updates, state = optimizer.update(grads, state, value)
        return optax.apply_updates(value, updates), state

    value = jax.tree.map(jnp.asarray, params)
    state = optimizer.init(value)
    for grads in grads_per_step:
        value, state = step(value, state, grads)
    expected = _numpy_clipped_rmsprop(
        params,
        grads_per_step,
        lr=a2c.learning_rate,
        decay=a2c.rms_decay,
        eps=a2c.rms_eps,
        max_norm=a2c.grad_clip,
    )
    chex.assert_trees_all_close(value, expected, rtol=1e-5, atol=1e-6)
    # the steps moved the parameters by far more than the tolerance
    assert min(np.abs(expected[k] - params[k]).min() for k in params) > 1e-3
