"""C's compiled programs (wmjax.controller.programs): the distillation step, the penalised A2C
step of the EWC and L2 baselines, acting shapes and carry resets."""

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
    N_ENVS,
    A,
    H,
    L,
    controller_params,
    distill_pool,
    features,
    tiny_world,
)

from wmjax.controller import (
    A2CBatch,
    A2CRollout,
    ActorCarry,
    ControllerPenalty,
    ControllerState,
    make_a2c_step,
    make_distill_step,
)
from wmjax.methods.base import empty_importance
from wmjax.methods.ewc import OnlineEWC
from wmjax.methods.si import SynapticIntelligence
from wmjax.models.losses import a2c_loss, controller_distillation_loss, nstep_returns
from wmjax.models.mdn_rnn import zero_carry
from wmjax.models.vae import VAE

# ---- distillation -------------------------------------------------------------------------------


def test_distillation_toward_a_fixed_teacher_reduces_the_loss() -> None:
    optimizer = optax.chain(optax.clip_by_global_norm(5.0), optax.rmsprop(1e-3, 0.99, 1e-5))
    distill = make_distill_step(CONTROLLER, optimizer, tau=0.01, batch_rollouts=4)
    params = controller_params()
    state = ControllerState(params, (), optimizer.init(params), jnp.zeros((), jnp.int32))
    pool = distill_pool(2)
    loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=0.01)
    before, _ = loss_fn(state.params, pool)
    for phase in range(3):
        state, metrics = distill(state, pool, jax.random.split(jax.random.key(phase), 10))
    after, _ = loss_fn(state.params, pool)
    chex.assert_shape(metrics["loss"], (10,))
    assert float(after) < 0.5 * float(before), (float(before), float(after))
    assert distill._cache_size() == 1


# ---- the penalty toward C* (EWC, L2 with C) ---------------------------------------------------


def _rollout(seed: int, t: int = 5) -> A2CRollout:
    rng = np.random.default_rng(seed)
    z, h = features(seed, (t, N_ENVS))
    return A2CRollout(
        z,
        h,
        rng.integers(0, A, (t, N_ENVS)).astype(np.int32),
        rng.choice([-1.0, 0.0, 1.0], (t, N_ENVS)).astype(np.float32),
        (rng.uniform(size=(t, N_ENVS)) < 0.2).astype(np.float32),
        np.ones((t, N_ENVS), np.float32),
        rng.normal(size=N_ENVS).astype(np.float32),
    )


def test_penalized_a2c_step_is_the_plain_step_at_zero_strength_pulls_toward_c_star_and_sums_the_fisher():
    """λ = 0 gives the plain step's parameters bit for bit; a large λ keeps C at C*; EWC's
    exposure sum grows by the square of the loss's own gradient (numpy), not the penalty's."""
    optimizer = optax.chain(optax.clip_by_global_norm(5.0), optax.rmsprop(1e-3, 0.99, 1e-5))
    kw = dict(gamma=0.99, value_weight=0.5, entropy_weight=0.01)
    plain = make_a2c_step(CONTROLLER, optimizer, **kw)
    penalized = make_a2c_step(CONTROLLER, optimizer, **kw, penalized=True)
    params, anchor = controller_params(0), controller_params(1)
    state = ControllerState(params, optimizer.init(params), (), jnp.zeros((), jnp.int32))
    rollout = _rollout(0)

    expected, _ = plain(state, rollout)
    zero, _ = penalized(state, rollout, ControllerPenalty(anchor, jnp.float32(0.0)))
    chex.assert_trees_all_equal(expected.params, zero.params)

    pulled = state
    for seed in range(20):  # L2 (no Fisher) at a large λ: C moves toward C*
        pulled, _ = penalized(pulled, _rollout(seed), ControllerPenalty(anchor, jnp.float32(1e3)))
    free = state
    for seed in range(20):
        free, _ = plain(free, _rollout(seed))

    def distance(p):
        leaves = jax.tree.leaves(jax.tree.map(lambda a, b: jnp.sum((a - b) ** 2), p, anchor))
        return float(sum(leaves))

    assert distance(pulled.params) < 0.9 * distance(state.params) < distance(free.params)

    fisher = empty_importance(params)
    fisher = fisher._replace(total=jax.tree.map(lambda x: jnp.full_like(x, 2.0), params))
    ewc_state = state._replace(penalty_state=fisher)
    ewc = ControllerPenalty(anchor, jnp.float32(0.5), OnlineEWC())
    after, _ = penalized(ewc_state, rollout, ewc)
    returns = nstep_returns(rollout.rewards, rollout.dones, rollout.bootstrap_value, 0.99)
    batch = A2CBatch(rollout.z, rollout.h, rollout.actions, returns, rollout.mask)
    loss_fn = functools.partial(a2c_loss, model=CONTROLLER, value_weight=0.5, entropy_weight=0.01)
    grads = jax.grad(lambda p: loss_fn(p, batch)[0])(params)
    for summed, g in zip(
        jax.tree.leaves(after.penalty_state.exposure_sum), jax.tree.leaves(grads), strict=True
    ):
        np.testing.assert_allclose(summed, np.square(np.asarray(g)), rtol=1e-4, atol=1e-9)
    assert float(after.penalty_state.steps) == 1.0
    chex.assert_trees_all_equal(after.penalty_state.total, fisher.total)  # at the boundaries
    assert plain._cache_size() == 1


# ---- acting ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    return tiny_world()


def test_act_shapes_and_carry_reset(world) -> None:
    trainer, vae_params, mdn_params = world
    state = trainer.init(jax.random.key(0))
    frames = np.random.default_rng(0).integers(0, 256, (N_ENVS, 64, 64, 3), dtype=np.uint8)
    rng = np.random.default_rng(1)
    lstm = tuple(jnp.asarray(rng.normal(size=(N_ENVS, H)), jnp.float32) for _ in range(2))
    carry = ActorCarry(lstm, jax.random.key(2))
    outputs, new_carry = trainer.act(
        state.params, vae_params, mdn_params, carry, frames, np.array([True, False])
    )
    chex.assert_shape(outputs.actions, (N_ENVS,))
    chex.assert_shape(outputs.logits, (N_ENVS, A))
    chex.assert_shape(outputs.value, (N_ENVS,))
    chex.assert_shape(outputs.z, (N_ENVS, L))
    chex.assert_shape(outputs.h, (N_ENVS, H))
    chex.assert_shape(new_carry.lstm, ((N_ENVS, H), (N_ENVS, H)))
    assert outputs.actions.dtype == jnp.int32
    assert np.all((np.asarray(outputs.actions) >= 0) & (np.asarray(outputs.actions) < A))
    # env 0 started an episode: its h is LSTM(z, 0); env 1 kept its carry
    fresh = ActorCarry(zero_carry((N_ENVS,), H), jax.random.key(2))
    from_zero, _ = trainer.act(
        state.params, vae_params, mdn_params, fresh, frames, np.array([True, True])
    )
    np.testing.assert_allclose(outputs.h[0], from_zero.h[0], rtol=1e-6, atol=1e-6)
    assert not np.allclose(outputs.h[1], from_zero.h[1])
    # z is V's posterior mean μ
    mu, _ = trainer.vae_model.apply(vae_params, frames / 255.0, method=VAE.encode)
    np.testing.assert_allclose(outputs.z, mu, rtol=1e-4, atol=1e-5)
    # `policy` on act's features is act's last stage
    again, _ = trainer.policy(state.params, outputs.z, outputs.h, carry)
    np.testing.assert_allclose(again.logits, outputs.logits, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(again.actions, outputs.actions)


def _flat_tree(tree) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(tree)])


def test_penalized_a2c_step_with_si_accumulates_the_path_integral_of_c():
    """C's side: one penalized A2C step with SI's rule adds −g · Δθ to C's ω, g the A2C loss's
    own gradient (numpy), and leaves Ω for the boundary."""
    optimizer = optax.chain(optax.clip_by_global_norm(5.0), optax.rmsprop(1e-3, 0.99, 1e-5))
    kw = dict(gamma=0.99, value_weight=0.5, entropy_weight=0.01)
    penalized = make_a2c_step(CONTROLLER, optimizer, **kw, penalized=True)
    params, anchor = controller_params(0), controller_params(1)
    si = SynapticIntelligence()
    state = ControllerState(
        params, optimizer.init(params), (), jnp.zeros((), jnp.int32), si.init(params)
    )
    rollout = _rollout(0)
    after, _ = penalized(state, rollout, ControllerPenalty(anchor, jnp.float32(0.5), si))
    returns = nstep_returns(rollout.rewards, rollout.dones, rollout.bootstrap_value, 0.99)
    batch = A2CBatch(rollout.z, rollout.h, rollout.actions, returns, rollout.mask)
    loss_fn = functools.partial(a2c_loss, model=CONTROLLER, value_weight=0.5, entropy_weight=0.01)
    grads = jax.grad(lambda p: loss_fn(p, batch)[0])(params)
    expected = -_flat_tree(grads) * (_flat_tree(after.params) - _flat_tree(params))
    np.testing.assert_allclose(
        _flat_tree(after.penalty_state.omega), expected, rtol=1e-4, atol=1e-10
    )
    np.testing.assert_array_equal(_flat_tree(after.penalty_state.big_omega), 0.0)
