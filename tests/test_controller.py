"""C: n-step returns, the A2C and distillation losses against independent references (with and
without jit), RMSprop against PyTorch's, acting shapes and carry resets, the reward-window metric,
and the training loop (one compile across tasks, same seed → same episodes, checkpoints)."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import special

from wmjax.checkpoint import restore_checkpoint, save_checkpoint
from wmjax.config import A2CConfig
from wmjax.losses import a2c_loss, controller_distillation_loss, nstep_returns
from wmjax.models.controller import Controller
from wmjax.models.mdn_rnn import MDNRNN, zero_carry
from wmjax.models.vae import VAE, init_vae_params
from wmjax.rehearsal import Rollouts
from wmjax.train_controller import (
    A2CBatch,
    ActorCarry,
    ControllerState,
    DistillBatch,
    EpisodeLog,
    make_controller_optimizer,
    make_controller_trainer,
    make_distill_step,
    median_reward_windows,
)

L, H, A, HIDDEN = 32, 32, 6, 32  # latent, M's LSTM, actions, C's hidden layer (tiny)
N_ENVS = 2
CONTROLLER = Controller(n_actions=A, hidden_size=HIDDEN)


def _controller_params(seed: int = 0):
    return CONTROLLER.init(jax.random.key(seed), jnp.zeros((1, L)), jnp.zeros((1, H)))


def _features(seed: int, shape: tuple[int, ...]):
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(*shape, L)).astype(np.float32)
    h = rng.uniform(-1, 1, size=(*shape, H)).astype(np.float32)
    return z, h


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
    z, h = _features(seed, shape)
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
        params = _controller_params()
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
        params = _controller_params(3)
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
        params = jax.tree.map(jnp.zeros_like, _controller_params())  # logits all 0: uniform
        batch = _a2c_batch(params, seed=5)
        _, terms = self.variant(functools.partial(a2c_loss, model=CONTROLLER))(params, batch)
        np.testing.assert_allclose(terms["entropy"], np.log(A), rtol=1e-6)


# ---- distillation -------------------------------------------------------------------------------


def _distill_pool(seed: int, n: int = 8, steps: int = 6) -> DistillBatch:
    rng = np.random.default_rng(seed)
    z, h = _features(seed, (n, steps))
    teacher = (3.0 * rng.normal(size=(n, steps, A))).astype(np.float32)
    mask = np.ones((n, steps), np.float32)
    mask[0, 3:] = 0.0
    return DistillBatch(z, h, teacher, mask)


class DistillationLossTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_identical_teacher_gives_zero(self) -> None:
        params = _controller_params()
        pool = _distill_pool(0)
        teacher = CONTROLLER.apply(params, pool.z, pool.h).logits
        loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=0.01)
        loss, _ = self.variant(loss_fn)(params, pool._replace(teacher_logits=teacher))
        np.testing.assert_allclose(loss, 0.0, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_mask_drops_steps(self) -> None:
        params = _controller_params()
        pool = _distill_pool(1)
        loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=1.0)
        garbage = pool.teacher_logits.copy()
        garbage[0, 3:] = 1e3  # masked steps: changing them changes nothing
        loss, _ = self.variant(loss_fn)(params, pool)
        loss_garbage, _ = self.variant(loss_fn)(params, pool._replace(teacher_logits=garbage))
        np.testing.assert_allclose(loss, loss_garbage, rtol=1e-6)

    def test_distillation_toward_a_fixed_teacher_reduces_the_loss(self) -> None:
        optimizer = optax.chain(optax.clip_by_global_norm(5.0), optax.rmsprop(1e-3, 0.99, 1e-5))
        distill = make_distill_step(CONTROLLER, optimizer, tau=0.01, batch_rollouts=4)
        params = _controller_params()
        state = ControllerState(params, (), optimizer.init(params), jnp.zeros((), jnp.int32))
        pool = _distill_pool(2)
        loss_fn = functools.partial(controller_distillation_loss, model=CONTROLLER, tau=0.01)
        before, _ = loss_fn(state.params, pool)
        for phase in range(3):
            state, metrics = distill(state, pool, jax.random.split(jax.random.key(phase), 10))
        after, _ = loss_fn(state.params, pool)
        chex.assert_shape(metrics["loss"], (10,))
        assert float(after) < 0.5 * float(before), (float(before), float(after))
        assert distill._cache_size() == 1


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


# ---- acting ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def world():
    """A tiny trainer (C and M with 32 units, 2 envs, 5-step rollouts) and frozen V, M params."""
    a2c = A2CConfig(
        hidden_size=HIDDEN,
        n_envs=N_ENVS,
        frames_per_exposure=300,
        distill_every=100,
        distill_frames=64,
        reward_window=100,
    )
    vae = VAE(latent_dim=L)
    mdn = MDNRNN(latent_dim=L, hidden_size=H, n_mixtures=2)
    vae_params = init_vae_params(vae, jax.random.PRNGKey(0))
    mdn_params = mdn.init(jax.random.key(1), jnp.zeros((1, 2, L)), jnp.zeros((1, 2), jnp.int32))
    trainer = make_controller_trainer(a2c, vae, mdn, max_episode_steps=40, distill_batch_rollouts=4)
    return trainer, vae_params, mdn_params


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


def _pseudo_samples(n: int = 6, steps: int = 8) -> Rollouts:
    rng = np.random.default_rng(7)
    z, h = _features(7, (n, steps))
    return Rollouts(
        z=z,
        actions=rng.integers(0, A, (n, steps)).astype(np.int32),
        rewards=np.zeros((n, steps), np.float32),
        dones=np.zeros((n, steps), np.float32),
        policy_logits=rng.normal(size=(n, steps, A)).astype(np.float32),
        h=h,
        mask=np.ones((n, steps), np.float32),
    )


@pytest.fixture(scope="module")
def exposures(world):
    """Three exposures from the same initial state: riverraid (seed 0), tutankham with
    distillation (seed 1), riverraid (seed 0) again; with the compile counts after each."""
    trainer, vae_params, mdn_params = world
    initial = trainer.init(jax.random.key(0))
    runs, caches = [], []
    for task, seed, pseudo in (
        ("riverraid", 0, None),
        ("tutankham", 1, _pseudo_samples()),
        ("riverraid", 0, None),
    ):
        runs.append(
            trainer.train_exposure(
                initial,
                task,
                vae_params,
                mdn_params,
                seed=seed,
                pseudo_samples=pseudo,
                progress=False,
            )
        )
        caches.append(
            {
                name: getattr(trainer, name)._cache_size()
                for name in ("act", "policy", "a2c_step", "distill_step")
            }
        )
    return initial, runs, caches


def test_no_recompilation_across_tasks(exposures) -> None:
    _, runs, caches = exposures
    assert caches[0] == {"act": 1, "policy": 1, "a2c_step": 1, "distill_step": 0}
    assert caches[1] == {"act": 1, "policy": 1, "a2c_step": 1, "distill_step": 1}
    assert caches[2] == caches[1]
    state, _ = runs[1]
    assert int(state.step) == 30  # 300 frames / (2 envs · 5 steps)


def test_episode_log_and_determinism(exposures) -> None:
    initial, runs, _ = exposures
    (state_a, log_a), (state_b, log_b), (state_c, log_c) = runs
    assert len(log_a.frame) >= 2  # episodes truncated at 40 steps
    assert np.all(np.diff(log_a.frame) >= 0) and np.all(log_a.frame <= 300)
    assert np.all(log_a.length <= 40) and np.all(log_a.length >= 1)
    for field in EpisodeLog._fields:  # same seed and state: the same numbers
        np.testing.assert_array_equal(getattr(log_a, field), getattr(log_c, field))
    chex.assert_trees_all_equal(state_a.params, state_c.params)
    assert not jax.tree.all(jax.tree.map(np.array_equal, state_a.params, initial.params))
    assert isinstance(log_a.to_dict()["raw_score"], list)


def test_controller_state_checkpoint_round_trip(exposures, tmp_path) -> None:
    _, runs, _ = exposures
    state, _ = runs[1]
    save_checkpoint(tmp_path / "controller", 1, state, {"task": "tutankham"})
    step, restored, metadata = restore_checkpoint(tmp_path / "controller", state)
    assert step == 1 and metadata == {"task": "tutankham"}
    chex.assert_trees_all_equal(jax.device_get(restored), jax.device_get(state))


# ---- the reward metric -------------------------------------------------------------------------


def test_median_reward_windows_on_a_hand_made_log() -> None:
    log = EpisodeLog(
        frame=np.array([10, 30, 100, 101, 150, 350]),
        raw_score=np.array([100.0, 300.0, 200.0, 50.0, 70.0, 900.0]),
        clipped_return=np.array([1.0, 3.0, 2.0, 5.0, 7.0, 9.0]),
        length=np.array([10, 20, 70, 80, 40, 200]),
    )
    windows = median_reward_windows(log, 100, total_frames=400)
    np.testing.assert_array_equal(windows.end_frame, [100, 200, 300, 400])
    np.testing.assert_array_equal(windows.n_episodes, [3, 2, 0, 1])
    np.testing.assert_allclose(windows.median_raw_score, [200.0, 60.0, np.nan, 900.0])
    np.testing.assert_allclose(windows.median_clipped_return, [2.0, 6.0, np.nan, 9.0])
    # default: windows up to the last episode; an empty log has no windows
    assert len(median_reward_windows(log, 100).end_frame) == 4
    empty = EpisodeLog(*(np.zeros(0, dtype) for dtype in (np.int64, float, float, np.int64)))
    assert median_reward_windows(empty, 100).end_frame.shape == (0,)
    with pytest.raises(ValueError):
        median_reward_windows(log, 0)
