"""Synaptic intelligence and MAS (`wmjax.methods.si`, `wmjax.methods.mas`) against numpy
recomputations: their state updates on made-up trees (jitted and not), one epoch of each on the
smoke M re-derived step by step, and the output norm MAS differentiates (C's penalized A2C step
with SI: tests/test_controller_programs.py)."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
from epoch_helpers import smoke_epoch

from wmjax.methods import Step
from wmjax.methods.mas import MemoryAwareSynapses
from wmjax.methods.si import SynapticIntelligence
from wmjax.models.losses import mdn_loss
from wmjax.models.penalty import output_sq_norm


def _tree(rng: np.random.Generator) -> dict:
    return {"a": rng.standard_normal((3, 4)), "b": {"c": rng.standard_normal(5)}}


def _flat(tree) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(tree)])


class SynapticIntelligenceTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_path_integral_and_consolidation_against_numpy(self) -> None:
        """Exposure 1: steps θ0→θ1→θ2 with gradients g0, g1; ω = −g0·(θ1−θ0) − g1·(θ2−θ1);
        Ω = ω / ((θ2 − θ0)² + ξ); ω restarts; a second exposure adds to Ω."""
        si = SynapticIntelligence(damping=0.25)
        rng = np.random.default_rng(0)
        thetas = [_tree(rng) for _ in range(5)]
        grads = [_tree(rng) for _ in range(4)]
        accumulate = self.variant(si.accumulate)
        consolidate = self.variant(si.consolidate)
        state = si.init(thetas[0])
        for s in (0, 1):
            state = accumulate(state, Step(grads[s], thetas[s], thetas[s + 1], None))
        t = [_flat(x) for x in thetas]
        g = [_flat(x) for x in grads]
        omega = -g[0] * (t[1] - t[0]) - g[1] * (t[2] - t[1])
        np.testing.assert_allclose(_flat(state.omega), omega, rtol=1e-5, atol=1e-6)
        state = consolidate(state, thetas[2], thetas[0])
        big = omega / ((t[2] - t[0]) ** 2 + 0.25)
        np.testing.assert_allclose(_flat(state.big_omega), big, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(_flat(state.omega), 0.0)
        for s in (2, 3):
            state = accumulate(state, Step(grads[s], thetas[s], thetas[s + 1], None))
        state = consolidate(state, thetas[4], thetas[2])
        omega2 = -g[2] * (t[3] - t[2]) - g[3] * (t[4] - t[3])
        expected = big + omega2 / ((t[4] - t[2]) ** 2 + 0.25)
        np.testing.assert_allclose(_flat(state.big_omega), expected, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(_flat(si.weights(state)), expected, rtol=1e-5, atol=1e-6)


class MemoryAwareSynapsesTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_online_importances_against_numpy(self) -> None:
        """Exposure 1: output gradients o1, o2; exposure 2: o3. Ω = γ · mean(|o1|, |o2|) + |o3|;
        the loss gradient plays no part."""
        mas = MemoryAwareSynapses(decay=0.6)
        rng = np.random.default_rng(1)
        outs = [_tree(rng) for _ in range(3)]
        loss_grads = _tree(rng)
        accumulate = self.variant(lambda state, o: mas.accumulate(state, _step(loss_grads, o)))
        state = mas.init(outs[0])
        state = accumulate(accumulate(state, outs[0]), outs[1])
        state = self.variant(mas.consolidate)(state, outs[0], outs[1])
        state = mas.consolidate(accumulate(state, outs[2]), None, None)
        o = [np.abs(_flat(x)) for x in outs]
        np.testing.assert_allclose(
            _flat(state.total), 0.6 * (o[0] + o[1]) / 2 + o[2], rtol=1e-5, atol=1e-7
        )
        np.testing.assert_array_equal(_flat(state.exposure_sum), 0.0)
        np.testing.assert_allclose(_flat(mas.weights(state)), _flat(state.total))


def _step(loss_grads, output_grads) -> Step:
    return Step(loss_grads, None, None, lambda: output_grads)


def test_output_sq_norm_against_numpy():
    """The masked mean over steps of the sum of squares of every output leaf."""
    rng = np.random.default_rng(2)
    outputs = (rng.standard_normal((2, 3, 4, 5)), rng.standard_normal((2, 3)))
    mask = np.array([[1, 1, 0], [1, 0, 0]], np.float32)
    per_step = np.sum(outputs[0] ** 2, axis=(2, 3)) + outputs[1] ** 2
    expected = np.sum(per_step * mask) / 3.0
    got = jax.jit(output_sq_norm)(outputs, mask)
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_si_epoch_accumulates_minus_gradient_times_step_of_its_own_steps():
    """ω after an SI epoch = Σ_s −g_s · (θ_{s+1} − θ_s), g_s the loss gradient at θ_s,
    re-derived with the plain step and jax.grad and summed in numpy; the boundary's Ω follows."""
    si = SynapticIntelligence(damping=1e-3)
    model, start, after, memory, trajectory = smoke_epoch(si)
    loss = functools.partial(mdn_loss, model=model)
    expected = 0.0
    for old, new, step, z in trajectory:
        grads = jax.grad(
            lambda p, st=step, z=z: loss(p, z, st.actions, st.rewards, st.dones, st.mask)[0]
        )(old)
        expected = expected - _flat(grads) * (_flat(new) - _flat(old))
    np.testing.assert_allclose(_flat(after.params), _flat(trajectory[-1][1]), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(_flat(memory.penalty_state.omega), expected, rtol=2e-3, atol=1e-9)
    assert expected.sum() > 0  # the loss fell: the path integral credits the parameters
    consolidated = si.consolidate(memory.penalty_state, after.params, start.params)
    change = _flat(after.params) - _flat(start.params)
    np.testing.assert_allclose(
        _flat(consolidated.big_omega),
        _flat(memory.penalty_state.omega) / (change**2 + 1e-3),
        rtol=1e-5,
        atol=1e-6,
    )


def test_mas_epoch_accumulates_the_output_sensitivity_of_its_own_steps():
    """MAS's exposure sum after an epoch = Σ_s |∂ ‖M(z_s)‖² / ∂θ| at θ_s, the squared norm
    written here over the flattened outputs (every head output, masked mean over steps)."""
    mas = MemoryAwareSynapses(decay=0.9)
    model, _, _, memory, trajectory = smoke_epoch(mas)

    def sq_norm(params, step, z):
        outputs, _ = model.apply(params, z, step.actions)
        flat = jnp.concatenate(
            [x.reshape(*step.mask.shape, -1) for x in jax.tree.leaves(outputs)], axis=-1
        )
        per_step = jnp.sum(jnp.square(flat.astype(jnp.float32)), axis=-1)
        return jnp.sum(per_step * step.mask) / jnp.sum(step.mask)

    expected = 0.0
    for old, _, step, z in trajectory:
        expected = expected + np.abs(_flat(jax.grad(sq_norm)(old, step, z)))
    np.testing.assert_allclose(
        _flat(memory.penalty_state.exposure_sum), expected, rtol=2e-4, atol=1e-9
    )
    assert float(memory.penalty_state.steps) == len(trajectory)
