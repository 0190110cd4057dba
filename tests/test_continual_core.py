"""The loop's core: early stopping, member-axis selection, and the compiled programs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from wmjax.config.presets import preset
from wmjax.continual.core import (
    EarlyStopping,
    build_loop_programs,
    early_stopping_update,
    select_members,
)
from wmjax.continual.schedule import Member
from wmjax.continual.state import initial_state


def test_early_stopping_update_on_a_scripted_sequence():
    # patience 2: best 1.0, then 0.9 (better), 0.95, 0.9 (two without a decrease) -> stop
    state = EarlyStopping.fresh(1)
    history = []
    for loss in (1.0, 0.9, 0.95, 0.9, 0.5):
        active = ~np.asarray(state.stopped)
        state = early_stopping_update(state, np.array([loss]), active, patience=2)
        history.append((float(state.best[0]), int(state.bad_epochs[0]), bool(state.stopped[0])))
    assert history == [
        (1.0, 0, False),
        (pytest.approx(0.9), 0, False),
        (pytest.approx(0.9), 1, False),
        (pytest.approx(0.9), 2, True),
        (pytest.approx(0.9), 2, True),  # stopped: later epochs change nothing
    ]


def test_select_members_picks_per_member():
    new = {"a": jnp.arange(6.0).reshape(3, 2), "b": jnp.ones(3)}
    old = {"a": -jnp.arange(6.0).reshape(3, 2), "b": jnp.zeros(3)}
    out = select_members(jnp.array([True, False, True]), new, old)
    np.testing.assert_array_equal(out["a"], [[0, 1], [-2, -3], [4, 5]])
    np.testing.assert_array_equal(out["b"], [1, 0, 1])


def test_begin_epoch_freezes_and_restarts_only_the_masked_members():
    smoke = preset("smoke")
    config = dataclasses.replace(smoke, a2c=dataclasses.replace(smoke.a2c, enabled=False))
    programs = build_loop_programs(config)
    members = [Member(0, "with_rehearsal"), Member(1, "with_rehearsal")]
    state = initial_state(programs, members)
    # M has trained since M* was frozen
    moved = state.train._replace(params=jax.tree.map(lambda x: x + 1.0, state.train.params))
    stopped = EarlyStopping(jnp.zeros(2), jnp.ones(2, jnp.int32), jnp.ones(2, bool))
    state = state._replace(train=moved, stopping=stopped)
    out = programs.begin_epoch(state, jnp.array([True, False]), jnp.array([False, True]))

    def leaf(tree, i):
        return np.asarray(jax.tree.leaves(tree)[0][i])

    np.testing.assert_array_equal(leaf(out.snapshot, 0), leaf(moved.params, 0))
    np.testing.assert_array_equal(leaf(out.snapshot, 1), leaf(state.snapshot, 1))
    assert list(np.asarray(out.stopping.stopped)) == [True, False]
    assert float(out.stopping.best[1]) == np.inf
