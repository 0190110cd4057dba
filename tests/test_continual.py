import dataclasses
import json

import numpy as np
import pytest

from wmjax.config import ScheduleConfig, preset
from wmjax.continual import (
    ContinualRunner,
    EarlyStopping,
    Position,
    early_stopping_update,
    fixed_test_segments,
    member_groups,
    position,
    real_epoch_batches,
    schedules_for,
)
from wmjax.latents import Latents


def fake_latents(rng, offset, n_rollouts=5, length=24):
    lengths = np.full(n_rollouts, length)
    frames = int(lengths.sum())
    return Latents(
        mu=(rng.standard_normal((frames, 32)) * 0.3 + offset).astype(np.float16),
        logvar=np.full((frames, 32), -3.0, np.float16),
        actions=rng.integers(0, 6, frames).astype(np.int32),
        rewards=rng.choice([0.0, 1.0], frames).astype(np.float32),
        dones=np.zeros(frames, np.float32),
        offsets=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
    )


@pytest.fixture(scope="module")
def setup():
    smoke = preset("smoke")  # M only here: C's part of the loop is tested in test_run
    config = dataclasses.replace(smoke, a2c=dataclasses.replace(smoke.a2c, enabled=False))
    rng = np.random.default_rng(0)
    train = {t: fake_latents(rng, i) for i, t in enumerate(config.tasks)}
    test = {t: fake_latents(rng, i, 2) for i, t in enumerate(config.tasks)}
    return config, train, test


@pytest.fixture(scope="module")
def reference(setup, tmp_path_factory):
    """The uninterrupted results of the smoke config, computed once for the module."""
    config, train, test = setup
    return run(config, train, test, tmp_path_factory.mktemp("reference"))


def run(config, train, test, out):
    return ContinualRunner(config, train, test, out, progress=False, log=lambda _: None).run()


def test_position_and_groups(setup):
    config, _, _ = setup
    schedule = schedules_for(config)[0]
    assert position(schedule, 0) == Position(0, 0, schedule[0].task)
    assert len(member_groups(config)) == 2 * config.replications
    vmapped = member_groups(dataclasses.replace(config, vmap_replications=True))
    assert [{m.condition for m in group} for group in vmapped] == [
        {"with_rehearsal"},
        {"without_rehearsal"},
    ]
    assert all(len(group) == config.replications for group in vmapped)


def test_real_batches_depend_only_on_indices(setup):
    config, train, _ = setup
    pos = Position(2, 1, "riverraid")
    a = real_epoch_batches(
        train["riverraid"], seed=0, replication=1, position=pos, n_steps=3, batch_size=4, seq_len=8
    )
    b = real_epoch_batches(
        train["riverraid"], seed=0, replication=1, position=pos, n_steps=3, batch_size=4, seq_len=8
    )
    c = real_epoch_batches(
        train["riverraid"], seed=0, replication=2, position=pos, n_steps=3, batch_size=4, seq_len=8
    )
    assert a.mu.shape == (3, 4, 8, 32)
    np.testing.assert_array_equal(a.mu, b.mu)
    assert not np.array_equal(a.mu, c.mu)


def test_fixed_test_segments_are_padded_and_fixed(setup):
    _, _, test = setup
    segments = fixed_test_segments(test["riverraid"], 64, 8, seed=3)
    assert segments.mu.shape == (64, 8, 32)
    n_windows = 2 * (24 - 8 + 1)
    assert segments.mask.sum() == n_windows * 8 and segments.mask[n_windows:].sum() == 0
    again = fixed_test_segments(test["riverraid"], 64, 8, seed=3)
    np.testing.assert_array_equal(segments.mu, again.mu)


def test_paired_conditions_deterministic_and_vmapped_equal(setup, reference, tmp_path):
    config, train, test = setup
    results = reference
    again = run(config, train, test, tmp_path / "a")
    vmapped = run(dataclasses.replace(config, vmap_replications=True), train, test, tmp_path / "c")
    first_epochs = schedules_for(config)[0][0].epochs
    for rep, rep_again, rep_vmapped in zip(results, again, vmapped, strict=True):
        with_curve = np.array(rep["test_loss"]["with_rehearsal"])
        without_curve = np.array(rep["test_loss"]["without_rehearsal"])
        assert with_curve.shape == (9, 3)
        # the first exposure never rehearses: both conditions are identical there
        np.testing.assert_array_equal(with_curve[:first_epochs], without_curve[:first_epochs])
        assert not np.array_equal(with_curve, without_curve)
        assert rep == rep_again
        np.testing.assert_allclose(
            np.array(rep_vmapped["test_loss"]["with_rehearsal"]), with_curve, rtol=1e-4
        )
    log_lines = (tmp_path / "a" / "log.jsonl").read_text().splitlines()
    assert len(log_lines) == 9 * 2 * config.replications
    conditions = {json.loads(line)["members"][0]["condition"] for line in log_lines}
    assert conditions == {"with_rehearsal", "without_rehearsal"}


@pytest.mark.parametrize("crash_at", [3, 8, 14])
def test_resume_after_a_crash_repeats_exactly(setup, reference, tmp_path, monkeypatch, crash_at):
    import wmjax.continual as continual

    config, train, test = setup
    real_save = continual.save_checkpoint
    calls = {"n": 0}

    def crashing_save(*args, **kwargs):
        real_save(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == crash_at:
            raise KeyboardInterrupt  # killed right after a save, mid-run

    out = tmp_path / "resumed"
    monkeypatch.setattr(continual, "save_checkpoint", crashing_save)
    with pytest.raises(KeyboardInterrupt):
        run(config, train, test, out)
    monkeypatch.setattr(continual, "save_checkpoint", real_save)
    with open(out / "log.jsonl", "a") as handle:
        handle.write('{"torn')  # a line cut by the kill
    assert run(config, train, test, out) == reference


def test_on_demand_generation_differs_and_resumes(setup, tmp_path, monkeypatch):
    import wmjax.continual as continual

    config, train, test = setup
    # exposures of 2 epochs, so that a fresh draw per epoch differs from the stored pool
    two_epoch = ScheduleConfig(epochs_per_task=6, exposures_per_task=3, min_epochs=2)
    config = dataclasses.replace(config, replications=1, schedule=two_epoch)
    stored = run(config, train, test, tmp_path / "stored")
    on_demand = dataclasses.replace(config.rehearsal, generation="on_demand")
    config = dataclasses.replace(config, rehearsal=on_demand)
    reference = run(config, train, test, tmp_path / "ref")
    assert reference != stored  # fresh pseudo-samples every epoch change the with-rehearsal curves
    real_save = continual.save_checkpoint
    calls = {"n": 0}

    def crashing_save(*args, **kwargs):
        real_save(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt

    monkeypatch.setattr(continual, "save_checkpoint", crashing_save)
    with pytest.raises(KeyboardInterrupt):
        run(config, train, test, tmp_path / "resumed")
    monkeypatch.setattr(continual, "save_checkpoint", real_save)
    assert run(config, train, test, tmp_path / "resumed") == reference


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


def test_early_stopped_epochs_train_nothing(setup, tmp_path):
    config, train, test = setup
    config = dataclasses.replace(
        config,
        replications=1,
        mdn=dataclasses.replace(config.mdn, learning_rate=0.3),  # unstable: stops early
        schedule=ScheduleConfig(
            epochs_per_task=6, exposures_per_task=1, min_epochs=1, order="given", early_stopping=1
        ),
    )
    (rep,) = run(config, train, test, tmp_path)
    stopped_somewhere = False
    start = 0
    for exposure in rep["schedule"]:
        j = config.tasks.index(exposure["task"])
        for condition in ("with_rehearsal", "without_rehearsal"):
            trained = rep["trained"][condition][start : start + exposure["epochs"]]
            losses = np.array(rep["test_loss"][condition][start : start + exposure["epochs"]])
            if all(trained):
                continue
            stopped_somewhere = True
            first = trained.index(False)
            assert first >= 2 and not any(trained[first:])  # stopped for the rest
            assert losses[first - 1, j] >= losses[: first - 1, j].min()  # no decrease: patience 1
            np.testing.assert_array_equal(
                losses[first:], np.repeat(losses[first - 1 : first], len(losses) - first, 0)
            )
        start += exposure["epochs"]
    assert stopped_somewhere, "no exposure stopped early: the test checks nothing"
