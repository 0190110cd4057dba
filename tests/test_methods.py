"""The baselines of the methods harness (`wmjax.methods`, `wmjax.continual.epoch`):
reservoir sampling against algorithm R and its inclusion probability, the memory matching's
arithmetic, the penalty and the online Fisher against numpy, the epoch variants, and the
config's refusals."""

from __future__ import annotations

import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from wmjax.config import BaselinesConfig, ConfigError, ExperimentConfig
from wmjax.config.presets import preset
from wmjax.continual.core import build_loop_programs
from wmjax.continual.plan import plan_member
from wmjax.continual.schedule import Exposure, Member
from wmjax.continual.state import memory_sizes
from wmjax.methods import METHODS, REGISTRY, Penalty, Step
from wmjax.methods.ewc import OnlineEWC
from wmjax.methods.mas import MemoryAwareSynapses
from wmjax.methods.replay import empty_reservoir, replay_rows, reservoir_add
from wmjax.methods.si import SynapticIntelligence
from wmjax.methods.variant import Variant, epoch_variant
from wmjax.models.penalty import penalty_grad, penalty_value
from wmjax.world_model.batches import MDNBatch
from wmjax.world_model.train_mdn import init_mdn_state


def _segments(ids: np.ndarray, t: int = 3) -> MDNBatch:
    """Segments whose every field carries the segment's id (so a slot's content is readable)."""
    n = len(ids)
    f = np.repeat(ids[:, None], t, 1).astype(np.float32)
    return MDNBatch(
        mu=np.repeat(f[..., None], 2, -1).astype(np.float16),
        logvar=np.zeros((n, t, 2), np.float16),
        actions=f.astype(np.int32),
        rewards=f,
        dones=np.zeros((n, t), np.float32),
        mask=np.ones((n, t), np.float32),
    )


def _algorithm_r(capacity: int, chunks: list[np.ndarray], draws: list[np.ndarray]) -> list[int]:
    """Vitter's algorithm R item by item, with the given uniform draws in [0, t] per item."""
    slots, t = [-1] * capacity, 0
    for chunk, drawn in zip(chunks, draws, strict=True):
        for item, j in zip(chunk, drawn, strict=True):
            if t < capacity:
                slots[t] = int(item)
            elif j < capacity:
                slots[j] = int(item)
            t += 1
    return slots


def test_reservoir_add_equals_algorithm_r_item_by_item():
    capacity, chunks = 5, [np.arange(0, 4), np.arange(4, 11), np.arange(11, 19)]
    reservoir = empty_reservoir(jax.tree.map(lambda x: x[0], _segments(np.zeros(1))), capacity)
    draws, seen = [], 0
    for i, chunk in enumerate(chunks):
        key = jax.random.key(i)
        t = seen + np.arange(len(chunk))
        draws.append(np.asarray(jax.random.randint(key, (len(chunk),), 0, jnp.asarray(t) + 1)))
        reservoir = jax.jit(reservoir_add)(reservoir, _segments(chunk), key)
        seen += len(chunk)
    expected = _algorithm_r(capacity, chunks, draws)
    assert np.asarray(reservoir.buffer.actions[:, 0]).tolist() == expected
    assert int(reservoir.seen) == 19
    assert np.asarray(reservoir.buffer.mu[:, 0, 0]).tolist() == expected  # every field moves


def test_reservoir_keeps_every_segment_seen_with_equal_probability():
    """4,000 seeded streams of 24 segments in three epochs into 6 slots: each segment is kept
    with probability 6/24; a chi-square test of the counts against that (and the fill phase:
    while filling, segment i sits in slot i)."""
    capacity, n, runs = 6, 24, 4000
    chunks = [np.arange(0, 8), np.arange(8, 16), np.arange(16, 24)]
    template = jax.tree.map(lambda x: x[0], _segments(np.zeros(1)))

    def stream(key):
        reservoir = empty_reservoir(template, capacity)
        for i, chunk in enumerate(chunks):
            reservoir = reservoir_add(reservoir, _segments(chunk), jax.random.fold_in(key, i))
        return reservoir.buffer.actions[:, 0]

    kept = np.asarray(jax.jit(jax.vmap(stream))(jax.random.split(jax.random.key(7), runs)))
    assert all(len(set(row)) == capacity for row in kept)  # no segment twice
    counts = np.bincount(kept.ravel(), minlength=n)
    expected = runs * capacity / n
    assert stats.chisquare(counts, np.full(n, expected)).pvalue > 1e-3
    assert np.all(np.abs(counts / runs - capacity / n) < 0.04)

    first = empty_reservoir(template, capacity)
    first = reservoir_add(first, _segments(np.arange(4)), jax.random.key(0))
    assert np.asarray(first.buffer.actions[:4, 0]).tolist() == [0, 1, 2, 3]


def test_replay_rows_draw_filled_segments_without_replacement():
    template = jax.tree.map(lambda x: x[0], _segments(np.zeros(1)))
    reservoir = reservoir_add(
        empty_reservoir(template, 10), _segments(np.arange(100, 106)), jax.random.key(0)
    )
    for seed in range(20):
        rows = replay_rows(reservoir, jax.random.key(seed), 4)
        ids = np.asarray(rows.actions[:, 0])
        assert len(set(ids)) == 4 and set(ids) <= set(range(100, 106))
        assert rows.mu.dtype == jnp.float16 or rows.mu.dtype == jnp.float32
    short = replay_rows(reservoir, jax.random.key(1), 8)  # 6 filled: the last 2 rows masked
    assert np.asarray(short.mask).sum(axis=1).tolist() == [3.0] * 6 + [0.0] * 2


def test_memory_matching_arithmetic():
    config = preset("smoke")
    programs = build_loop_programs(config)
    params = programs.model.init(
        jax.random.key(0),
        jnp.zeros((1, config.mdn.seq_len, config.vae.latent_dim)),
        jnp.zeros((1, config.mdn.seq_len), jnp.int32),
    )
    m_bytes = sum(np.asarray(x).nbytes for x in jax.tree.leaves(params))
    c_bytes = sum(
        np.asarray(x).nbytes
        for x in jax.tree.leaves(programs.controller.init(jax.random.key(0)).params)
    )
    t, latent = config.mdn.seq_len, config.vae.latent_dim
    segment = 2 * t * latent * 2 + 4 * t * 4  # μ, log σ² float16; actions, rewards, dones, mask
    sizes = memory_sizes(programs)
    assert sizes["snapshot_bytes"] == m_bytes + c_bytes  # M* and C*
    assert sizes["segment_bytes"] == segment
    assert sizes["replay_capacity"] == (m_bytes + c_bytes) // segment
    offered = 3 * config.schedule.epochs_per_task * config.mdn.batches_per_epoch * 4
    assert sizes["segments_offered"] == offered

    def sized(**changes):
        changed = dataclasses.replace(
            config, baselines=dataclasses.replace(config.baselines, **changes)
        )
        return memory_sizes(build_loop_programs(changed))

    assert sized(replay_bytes=10 * segment + 1)["replay_capacity"] == 10
    assert sized(replay_segments=7)["replay_capacity"] == 7
    assert sized(replay_unbounded=True)["replay_capacity"] == offered
    with pytest.raises(ConfigError, match="baselines.replay_bytes"):
        sized(replay_bytes=segment - 1)
    m_only = dataclasses.replace(config, a2c=dataclasses.replace(config.a2c, enabled=False))
    m_sizes = memory_sizes(build_loop_programs(m_only))
    assert m_sizes["snapshot_bytes"] == m_bytes
    assert m_sizes["stored_bytes"] == {"with_rehearsal": m_bytes, "without_rehearsal": 0}
    for c_on, snapshot in ((False, m_bytes), (True, m_bytes + c_bytes)):  # M's (and C's) θ*, F
        every = dataclasses.replace(config if c_on else m_only, methods=METHODS)
        stored = memory_sizes(build_loop_programs(every))["stored_bytes"]
        assert stored["ewc"] == 2 * snapshot and stored["l2_snapshot"] == snapshot
        assert stored["si"] == stored["mas"] == 2 * snapshot  # θ* and Ω
        assert stored["noise_rehearsal"] == stored["with_rehearsal"] == snapshot


def _tree(rng, scale=1.0):
    return {"a": rng.standard_normal((3, 4)) * scale, "b": {"c": rng.standard_normal(5) * scale}}


class PenaltyTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_value_and_grad_against_numpy(self) -> None:
        rng = np.random.default_rng(0)
        params, anchor, fisher = _tree(rng), _tree(rng), jax.tree.map(np.abs, _tree(rng))
        leaves = lambda t: [t["a"].ravel(), t["b"]["c"]]  # noqa: E731
        p, a, f = (np.concatenate(leaves(t)) for t in (params, anchor, fisher))
        value = self.variant(penalty_value)(params, anchor, fisher, 3.0)
        np.testing.assert_allclose(value, 0.5 * 3.0 * np.sum(f * (p - a) ** 2), rtol=1e-5)
        l2 = self.variant(lambda x, y, s: penalty_value(x, y, None, s))(params, anchor, 3.0)
        np.testing.assert_allclose(l2, 0.5 * 3.0 * np.sum((p - a) ** 2), rtol=1e-5)
        grad = self.variant(penalty_grad)(params, anchor, fisher, 3.0)
        np.testing.assert_allclose(np.concatenate(leaves(grad)), 3.0 * f * (p - a), rtol=1e-5)
        autodiff = jax.grad(penalty_value)(params, anchor, fisher, 3.0)
        for x, y in zip(jax.tree.leaves(grad), jax.tree.leaves(autodiff), strict=True):
            np.testing.assert_allclose(x, y, rtol=1e-5)
        # the anchor is a constant: no gradient reaches it
        to_anchor = jax.grad(penalty_value, argnums=1)(params, anchor, fisher, 3.0)
        assert all(np.all(np.asarray(x) == 0) for x in jax.tree.leaves(to_anchor))


def test_online_fisher_against_numpy():
    """Exposure 1: grads g1, g2; exposure 2: g3. F = γ · mean(g1², g2²) + g3² after two
    consolidations; the exposure's sum restarts at each."""
    rng = np.random.default_rng(1)
    grads = [_tree(rng) for _ in range(3)]
    ewc = OnlineEWC(decay=0.7)
    gamma = ewc.decay

    def step(g):
        return Step(g, None, None, None)

    fisher = ewc.init(grads[0])
    fisher = ewc.accumulate(ewc.accumulate(fisher, step(grads[0])), step(grads[1]))
    fisher = jax.jit(ewc.consolidate)(fisher, grads[0], grads[0])
    assert float(fisher.steps) == 0.0
    fisher = ewc.consolidate(ewc.accumulate(fisher, step(grads[2])), None, None)
    for path in (("a",), ("b", "c")):

        def leaf(t, path=path):
            for k in path:
                t = t[k]
            return np.asarray(t)

        first = (leaf(grads[0]) ** 2 + leaf(grads[1]) ** 2) / 2
        np.testing.assert_allclose(
            leaf(fisher.total), gamma * first + leaf(grads[2]) ** 2, rtol=1e-5
        )
        np.testing.assert_allclose(leaf(fisher.exposure_sum), 0.0)


def test_variants_and_plans_of_each_method():
    off, on = np.array([False]), np.array([True])
    baselines = BaselinesConfig(ewc_decay=0.8, si_damping=0.5, mas_decay=0.6)
    ewc, si = OnlineEWC(decay=0.8), SynapticIntelligence(damping=0.5)
    mas = MemoryAwareSynapses(decay=0.6)
    expected = {
        "with_rehearsal": (Variant(), Variant("pool")),
        "without_rehearsal": (Variant(), Variant()),
        "real_replay": (Variant(fills_reservoir=True), Variant("replay", fills_reservoir=True)),
        "noise_rehearsal": (Variant(), Variant("pool")),
        "ewc": (Variant(penalty=ewc), Variant(penalty=ewc)),
        "l2_snapshot": (Variant(), Variant(penalty=Penalty())),
        "si": (Variant(penalty=si), Variant(penalty=si)),
        "mas": (Variant(penalty=mas), Variant(penalty=mas)),
        "joint": (Variant(), Variant()),  # its difference is its data (`Method.joint`)
    }
    assert set(expected) == set(METHODS) <= set(REGISTRY)  # (a test may register its own)
    for method, (before, after) in expected.items():
        spec = REGISTRY[method]
        assert epoch_variant([spec], off, baselines) == before, method
        assert epoch_variant([spec, spec], np.array([False, True]), baselines) == after, method
    assert Variant(penalty=ewc) != Variant(penalty=mas)  # one program each
    with pytest.raises(ValueError, match="one method"):
        epoch_variant([REGISTRY["ewc"], REGISTRY["real_replay"]], on, baselines)
    schedule = [Exposure("a", 2), Exposure("b", 2)]
    kw = dict(first_epoch=0, on_demand=False)
    noise = plan_member(schedule, Member(0, "noise_rehearsal"), 2, **kw)
    assert (noise.freezes, noise.rehearses, noise.regenerates, noise.remembers) == (0, 1, 1, 1)
    replay = plan_member(schedule, Member(0, "real_replay"), 2, **kw)
    assert (replay.freezes, replay.rehearses, replay.regenerates) == (1, 1, 0)
    ewc = plan_member(schedule, Member(0, "ewc"), 2, **kw)
    assert (ewc.freezes, ewc.rehearses, ewc.remembers) == (1, 0, 1)
    first = plan_member(schedule, Member(0, "ewc"), 0, **kw)
    assert not first.remembers


def test_config_refuses_unknown_methods_and_takes_every_method_with_c():
    base = preset("smoke")
    for methods, match in [
        (("with_rehearsal", "without_rehearsal", "magic"), "names among"),
        (("with_rehearsal", "real_replay"), "includes with_rehearsal and without_rehearsal"),
        (("with_rehearsal", "without_rehearsal", "ewc", "ewc"), "at most once"),
    ]:
        with pytest.raises(ConfigError, match=match):
            dataclasses.replace(base, methods=methods)
    with_c = dataclasses.replace(base, methods=METHODS)  # C takes part in every method
    assert with_c.a2c.enabled
    m_only = dataclasses.replace(base.a2c, enabled=False)
    with pytest.raises(ConfigError, match="grouping"):
        dataclasses.replace(base, methods=METHODS, a2c=m_only, grouping="replication")
    assert isinstance(dataclasses.replace(base, methods=METHODS, a2c=m_only), ExperimentConfig)


def test_penalized_step_at_zero_strength_is_the_plain_step_and_pulls_toward_the_anchor():
    from wmjax.world_model.batches import exact_batch
    from wmjax.world_model.train_mdn import (
        init_mdn_state,
        make_mdn_optimizer,
        make_mdn_train_step,
        make_penalized_train_step,
    )

    config = preset("smoke")
    model = build_loop_programs(config).model
    optimizer = make_mdn_optimizer(1e-2, 1.0)
    state = init_mdn_state(model, optimizer, jax.random.key(0), 8)
    rng = np.random.default_rng(0)
    batch = exact_batch(
        rng.standard_normal((4, 8, config.vae.latent_dim)).astype(np.float32),
        rng.integers(0, 6, (4, 8)).astype(np.int32),
        np.zeros((4, 8), np.float32),
        np.zeros((4, 8), np.float32),
        np.ones((4, 8), np.float32),
    )
    plain, _ = make_mdn_train_step(model, optimizer)(state, batch, jax.random.key(1))
    penalized = make_penalized_train_step(model, optimizer, penalty_grad)
    step = jax.jit(lambda *args: penalized(*args)[:3])
    anchor = jax.tree.map(lambda x: x + 1.0, state.params)
    zero, _, grads = step(state, batch, jax.random.key(1), anchor, None, 0.0)
    for x, y in zip(jax.tree.leaves(plain.params), jax.tree.leaves(zero.params), strict=True):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-7)
    assert jax.tree.structure(grads) == jax.tree.structure(state.params)
    strong, _, _ = step(state, batch, jax.random.key(1), anchor, None, 1e6)
    moved = jax.tree.map(
        lambda new, old, a: np.sign(new - old) == np.sign(a - old),
        strong.params,
        state.params,
        anchor,
    )
    assert all(np.all(m) for m in jax.tree.leaves(moved))  # every parameter steps toward θ*


def test_a_penalty_method_may_name_its_strength():
    from wmjax.continual.state import memory_weights
    from wmjax.methods import method_base, method_strength

    base = preset("smoke")
    m_only = dataclasses.replace(base.a2c, enabled=False)
    methods = ("with_rehearsal", "without_rehearsal", "ewc@1000", "l2_snapshot@0.5", "ewc")
    config = dataclasses.replace(base, methods=methods, a2c=m_only)
    assert [method_base(m) for m in methods][2:] == ["ewc", "l2_snapshot", "ewc"]
    assert method_strength("ewc@1000", config.baselines) == 1000.0
    assert method_strength("ewc", config.baselines) == config.baselines.ewc_lambda
    assert method_strength("with_rehearsal", config.baselines) == 0.0
    for bad in ("with_rehearsal@1", "ewc@lots", "ewc@-1"):
        with pytest.raises(ConfigError, match="ewc@λ"):
            dataclasses.replace(base, methods=(*methods[:2], bad), a2c=m_only)
    schedule = [Exposure("a", 2), Exposure("b", 2)]
    members = [Member(0, m) for m in methods]
    default = config.baselines.ewc_lambda
    for epoch, rows, strength in (
        (1, [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]),  # the first exposure keeps nothing yet
        (2, [1, 0, 1, 1, 1], [0, 0, 1000, 0.5, default]),
    ):
        plans = [plan_member(schedule, m, epoch, first_epoch=0, on_demand=False) for m in members]
        weights = memory_weights(config, members, plans)
        assert np.asarray(weights.rows).tolist() == rows
        assert np.asarray(weights.strength).tolist() == pytest.approx(strength)


def test_seconds_per_epoch_is_the_median_and_survives_a_damaged_file(tmp_path):
    from wmjax.continual.results import seconds_per_epoch

    (tmp_path / "epoch_seconds0.json").write_text('{"ewc": [9.0, 1.0, 2.0], "l2_snapshot": [3]}')
    (tmp_path / "epoch_seconds1.json").write_text('{"ewc": [4.0, 5.0]}')
    (tmp_path / "epoch_seconds2.json").write_text('{"ewc": [1.0, ')  # torn
    (tmp_path / "epoch_seconds3.json").write_text('{"ewc": "fast"}')  # not numbers
    assert seconds_per_epoch(tmp_path) == {"ewc": 4.0, "l2_snapshot": 3.0}
    assert seconds_per_epoch(tmp_path / "nothing") == {}


def test_controller_seconds_are_summed_and_survive_a_damaged_file(tmp_path):
    from wmjax.continual.results import controller_seconds

    (tmp_path / "controller_seconds0.json").write_text('{"ewc": [0.0, 7.5, 0.0], "joint": [2]}')
    (tmp_path / "controller_seconds1.json").write_text('{"ewc": [0.5]}')
    (tmp_path / "controller_seconds2.json").write_text('{"ewc": [1.0, ')  # torn
    (tmp_path / "epoch_seconds0.json").write_text('{"ewc": [100.0]}')  # the epochs, not C
    assert controller_seconds(tmp_path) == {"ewc": 8.0, "joint": 2.0}
    assert controller_seconds(tmp_path / "nothing") == {}


def test_ewc_epoch_accumulates_the_squared_gradients_of_its_own_steps():
    """One EWC epoch of the smoke M (memory weight 0: the first exposure): the Fisher's
    exposure sum equals Σ_s g_s² with g_s the loss gradient at step s, re-derived here step by
    step with the plain train step and jax.grad, summed in numpy."""
    import functools

    from epoch_helpers import smoke_epoch

    from wmjax.models.losses import mdn_loss

    model, _, _, memory, trajectory = smoke_epoch(OnlineEWC())
    loss = functools.partial(mdn_loss, model=model)
    expected = None
    for old, _, step, z in trajectory:
        grads = jax.grad(
            lambda p, st=step, z=z: loss(p, z, st.actions, st.rewards, st.dones, st.mask)[0]
        )(old)
        squares = [np.square(np.asarray(g, np.float64)) for g in jax.tree.leaves(grads)]
        expected = (
            squares if expected is None else [a + b for a, b in zip(expected, squares, strict=True)]
        )
    got = jax.tree.leaves(memory.penalty_state.exposure_sum)
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(np.asarray(g), e, rtol=2e-4, atol=1e-12)
    assert float(memory.penalty_state.steps) == len(trajectory)


def test_replay_teachers_targets_are_m_star_h_and_c_star_logits_on_stored_segments():
    """Real replay's C distils on reservoir segments: only filled slots count (the rest masked
    out), h is M*'s LSTM stepped over the stored μ from h = 0, the logits are C*'s on [z, h]."""
    config = preset("smoke")
    programs = build_loop_programs(config)
    t, latent = config.mdn.seq_len, config.vae.latent_dim
    rng = np.random.default_rng(0)
    segments = MDNBatch(
        mu=rng.normal(size=(3, t, latent)).astype(np.float16),
        logvar=np.zeros((3, t, latent), np.float16),
        actions=rng.integers(0, 6, (3, t)).astype(np.uint8),
        rewards=rng.normal(size=(3, t)).astype(np.float32),
        dones=np.zeros((3, t), np.float32),
        mask=np.ones((3, t), np.float32),
    )
    template = jax.tree.map(lambda x: x[0], segments)
    reservoir = reservoir_add(empty_reservoir(template, 5), segments, jax.random.PRNGKey(1))
    m_params = init_mdn_state(programs.model, programs.optimizer, jax.random.PRNGKey(2), t).params
    c_params = programs.controller.init(jax.random.key(3)).params
    out = programs.replay_teacher(m_params, c_params, reservoir, jax.random.PRNGKey(4))

    n_rows = min(5, config.rehearsal.n_rollouts)
    assert out.z.shape == (n_rows, t, latent) and out.h.shape == (n_rows, t, config.mdn.hidden_size)
    valid = np.asarray(out.mask).max(axis=1) > 0
    assert valid.sum() == 3  # the three stored segments, each once; the empty slots masked out
    stored = {segments.mu[i].astype(np.float32).tobytes(): i for i in range(3)}
    drawn = sorted(stored[np.asarray(z).tobytes()] for z in np.asarray(out.z)[valid])
    assert drawn == [0, 1, 2]

    model, c_model = programs.model, programs.controller.controller_model
    for z, h, logits in zip(out.z, out.h, out.policy_logits, strict=True):
        carry = (jnp.zeros((config.mdn.hidden_size,)), jnp.zeros((config.mdn.hidden_size,)))
        hs = []
        for step in range(t):
            carry = model.apply(m_params, carry, z[step], method=model.lstm_step)
            hs.append(carry[1])
        np.testing.assert_allclose(h, np.stack(hs), rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(
            logits, c_model.apply(c_params, z, jnp.stack(hs)).logits, rtol=1e-4, atol=1e-5
        )
    assert programs.trace_counts["replay_teacher"] == 1


def test_joint_training_draws_every_task_from_the_first_epoch(fake_latents):
    """The joint method's real data is the union of every task's (concat_latents: each rollout
    intact), so the first epoch's batches already hold segments of all three tasks, in about
    equal shares, where fine-tuning's hold the first task's alone."""
    from wmjax.continual.phases import RealData
    from wmjax.continual.segments import real_epoch_batches
    from wmjax.data.latents import concat_latents, latents_bytes

    base = preset("smoke")
    config = dataclasses.replace(
        base,
        methods=("with_rehearsal", "without_rehearsal", "joint"),
        a2c=dataclasses.replace(base.a2c, enabled=False),
    )
    rng = np.random.default_rng(0)
    train = {t: fake_latents(rng, 10 * i, n_rollouts=4 + i) for i, t in enumerate(config.tasks)}
    union = concat_latents([train[t] for t in config.tasks])
    assert union.n_rollouts == sum(x.n_rollouts for x in train.values())
    last = train[config.tasks[-1]]
    np.testing.assert_array_equal(union.mu[-len(last.mu) :], last.mu)  # rollouts intact
    assert latents_bytes(union) == sum(latents_bytes(x) for x in train.values())

    programs = build_loop_programs(config)
    members = [Member(0, "joint"), Member(0, "without_rehearsal")]
    schedule = [Exposure(config.tasks[0], 2), Exposure(config.tasks[1], 2)]
    plans = [plan_member(schedule, m, 0, first_epoch=0, on_demand=False) for m in members]
    sources = RealData(programs, train, None, print).sources(members, plans, None)
    shares = []
    for source, plan in zip(sources, plans, strict=True):
        batches = real_epoch_batches(
            source,
            seed=config.seed,
            replication=0,
            position=plan.position,
            n_steps=30,
            batch_size=4,
            seq_len=config.mdn.seq_len,
        )
        task = np.rint(np.asarray(batches.mu, np.float32).mean(axis=(2, 3)) / 10).ravel()
        shares.append(np.bincount(task.astype(int), minlength=3) / task.size)
    joint, fine_tuning = shares
    assert np.all(joint > 0.15), joint  # every task, from the first epoch
    assert fine_tuning.tolist() == [1.0, 0.0, 0.0]
    stored = memory_sizes(programs, train)["stored_bytes"]
    assert (
        stored["joint"] == latents_bytes(union)
        and memory_sizes(programs)["stored_bytes"]["joint"] == 0
    )
