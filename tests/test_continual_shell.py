"""The loop's shell end to end on synthetic latents (M only; C's phase is tested in test_run):
paired conditions, determinism, vmapped groups, resume after a crash, on-demand generation,
early stopping, and that no compiled entry point retraces across exposures."""

import dataclasses
import hashlib
import json
import shutil

import jax
import numpy as np
import pytest

import wmjax.continual.shell as shell
from wmjax.config import PAPER_METHODS, ConfigError, ScheduleConfig
from wmjax.config.presets import preset
from wmjax.continual import build_loop_programs, run_continual
from wmjax.continual.core import run_variants, variant_name
from wmjax.continual.schedule import schedules_for
from wmjax.infra import distributed
from wmjax.methods import METHODS


def total_epochs(config) -> int:
    return config.schedule.epochs_per_task * len(config.tasks)


@pytest.fixture(scope="module")
def setup(fake_latents):
    smoke = preset("smoke")  # M only here: C's part of the loop is tested in test_run
    config = dataclasses.replace(smoke, a2c=dataclasses.replace(smoke.a2c, enabled=False))
    rng = np.random.default_rng(0)
    train = {t: fake_latents(rng, i) for i, t in enumerate(config.tasks)}
    test = {t: fake_latents(rng, i, 2) for i, t in enumerate(config.tasks)}
    return config, train, test


@pytest.fixture(scope="module")
def programs_for():
    """One builder per config for the module (the way a run shares its compiled programs)."""
    built = {}

    def get(config):
        if config not in built:
            built[config] = build_loop_programs(config)
        return built[config]

    return get


@pytest.fixture(scope="module")
def run(setup, programs_for):
    _, train, test = setup

    def run_config(config, out):
        return run_continual(
            programs_for(config), train, test, out, progress=False, log=lambda _: None
        )

    return run_config


@pytest.fixture(scope="module")
def reference_run(setup, run, tmp_path_factory):
    """(run directory, results) of the smoke config, uninterrupted, once for the module."""
    out = tmp_path_factory.mktemp("reference")
    return out, run(setup[0], out)


@pytest.fixture(scope="module")
def reference(reference_run):
    """The uninterrupted results of the smoke config (2 replications)."""
    return reference_run[1]


@pytest.fixture(scope="module")
def three(setup, run, tmp_path_factory):
    """The results of a fresh 3-replication run (its last group of each condition padded)."""
    out = tmp_path_factory.mktemp("three")
    return out, run(dataclasses.replace(setup[0], replications=3), out)


def test_paired_conditions_deterministic_and_vmapped_equal(setup, run, reference, tmp_path):
    config = setup[0]
    again = run(config, tmp_path / "a")
    vmapped = run(dataclasses.replace(config, vmap_replications=True), tmp_path / "c")
    first_epochs = schedules_for(config)[0][0].epochs
    for rep, rep_again, rep_vmapped in zip(reference, again, vmapped, strict=True):
        with_curve = np.array(rep["test_loss"]["with_rehearsal"])
        without_curve = np.array(rep["test_loss"]["without_rehearsal"])
        assert with_curve.shape == (total_epochs(config), 3)
        # the first exposure never rehearses: both conditions are identical there
        np.testing.assert_array_equal(with_curve[:first_epochs], without_curve[:first_epochs])
        assert not np.array_equal(with_curve, without_curve)
        assert rep == rep_again
        np.testing.assert_allclose(
            np.array(rep_vmapped["test_loss"]["with_rehearsal"]), with_curve, rtol=1e-4
        )
    rows = [
        row
        for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()
        for row in json.loads(line)["members"]
    ]
    assert len(rows) == total_epochs(config) * 2 * config.replications
    assert {row["condition"] for row in rows} == {"with_rehearsal", "without_rehearsal"}


def test_sharded_members_equal_sequential_members_bit_for_bit(
    setup, run, reference, three, tmp_path
):
    """Two XLA host devices (conftest): each group's members train on both devices at once;
    `devices=1` trains them one after another on one. Same numbers, to the bit. With 3
    replications the last group of each condition is padded with a masked member, and the
    first two replications are those of the 2-replication reference (padding changes no one)."""
    assert len(jax.local_devices()) == 2
    config = dataclasses.replace(setup[0], replications=3)
    sharded_out, sharded = three
    sequential = run(dataclasses.replace(config, devices=1), tmp_path / "sequential")
    assert sharded == sequential
    assert sharded[:2] == reference
    layout = json.loads((sharded_out / "layout.json").read_text())
    assert layout["devices"] == 2
    assert layout["groups"][2] == ["rep2.with_rehearsal", "rep2.with_rehearsal.padding"]
    rows = [json.loads(line) for line in (sharded_out / "log.jsonl").read_text().splitlines()]
    # padding is never logged: each real member once per epoch
    assert sorted(len(r["members"]) for r in rows if r["epoch"] == 0) == [1, 1, 2, 2]
    layout = json.loads((tmp_path / "sequential" / "layout.json").read_text())
    assert layout["devices"] == 1 and len(layout["groups"]) == 6


def _digests(folder):
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def test_a_run_grows_in_place_to_a_fresh_runs_numbers(setup, run, reference_run, three, tmp_path):
    """The 2-replication run grown to 3 trains replication 2 alone, keeps every file of the
    finished groups as it was, and gives a fresh 3-replication run's results, every number."""
    out = tmp_path / "grown"
    shutil.copytree(reference_run[0], out)
    before = {g: _digests(out / "checkpoints" / g) for g in ("group0", "group1")}
    log_before = (out / "log.jsonl").read_text()
    grown = run(dataclasses.replace(setup[0], replications=3), out)
    assert grown == three[1]
    assert {g: _digests(out / "checkpoints" / g) for g in before} == before
    log = (out / "log.jsonl").read_text()
    assert log.startswith(log_before)
    new = [json.loads(line) for line in log.removeprefix(log_before).splitlines()]
    assert {m["replication"] for record in new for m in record["members"]} == {2}
    groups = json.loads((out / "layout.json").read_text())["groups"]
    assert groups == json.loads((three[0] / "layout.json").read_text())["groups"]


def test_slices_of_a_run_give_its_replications(setup, run, reference_run, three, tmp_path):
    """`replication_range` trains its replications alone, each exactly as in the whole run; a
    run that already holds its range trains nothing."""
    config = dataclasses.replace(setup[0], replications=3)
    last = run(dataclasses.replace(config, replication_range="2"), tmp_path / "last")
    assert last == three[1][2:]
    out = tmp_path / "first"
    shutil.copytree(reference_run[0], out)
    first = run(dataclasses.replace(config, replication_range="0:2"), out)
    assert first == reference_run[1] == three[1][:2]
    assert (out / "log.jsonl").read_text() == (reference_run[0] / "log.jsonl").read_text()


def test_a_run_keeps_its_layout_or_refuses_in_one_line(setup, tmp_path):
    config = setup[0]
    devices = jax.local_devices()
    processes = distributed.Processes()
    placement, groups = shell.member_layout(tmp_path, config, devices, processes)
    assert placement.size == 2 and len(groups) == 2
    # the recorded layout wins over a later devices setting...
    again, _ = shell.member_layout(
        tmp_path, dataclasses.replace(config, devices=1), devices, processes
    )
    assert again.size == 2
    # ...and a process with fewer devices, or another process count, is refused
    with pytest.raises(ConfigError, match=r"laid out over 2 device\(s\) per process"):
        shell.member_layout(tmp_path, config, devices[:1], processes)
    with pytest.raises(ConfigError, match="1 process"):
        shell.member_layout(tmp_path, config, devices, distributed.Processes(0, 2))
    with pytest.raises(ConfigError, match="devices=3 is invalid"):
        shell.member_layout(
            tmp_path / "new", dataclasses.replace(config, devices=3), devices, processes
        )
    # checkpoints from before layout.json: one member per group on one device
    (tmp_path / "old" / "checkpoints").mkdir(parents=True)
    old, old_groups = shell.member_layout(tmp_path / "old", config, devices, processes)
    assert old.size == 1 and len(old_groups) == 2 * config.replications


def crash_after_saves(monkeypatch, n):
    """Make the shell's n-th checkpoint save raise right after writing (a kill mid-run)."""
    real_save = shell.save_checkpoint
    calls = {"n": 0}

    def crashing_save(*args, **kwargs):
        real_save(*args, **kwargs)
        calls["n"] += 1
        if calls["n"] == n:
            raise KeyboardInterrupt

    monkeypatch.setattr(shell, "save_checkpoint", crashing_save)
    return lambda: monkeypatch.setattr(shell, "save_checkpoint", real_save)


@pytest.mark.parametrize("crash_at", [3, 8, 14])
def test_resume_after_a_crash_repeats_exactly(
    setup, run, reference, tmp_path, monkeypatch, crash_at
):
    config = setup[0]
    out = tmp_path / "resumed"
    restore = crash_after_saves(monkeypatch, crash_at)
    with pytest.raises(KeyboardInterrupt):
        run(config, out)
    restore()
    with open(out / "log.jsonl", "a") as handle:
        handle.write('{"torn')  # a line cut by the kill
    assert run(config, out) == reference


def test_on_demand_generation_differs_and_resumes(setup, run, tmp_path, monkeypatch):
    config = setup[0]
    # exposures of 2 epochs, so that a fresh draw per epoch differs from the stored pool
    two_epoch = ScheduleConfig(epochs_per_task=6, exposures_per_task=3, min_epochs=2)
    config = dataclasses.replace(config, replications=1, schedule=two_epoch)
    stored = run(config, tmp_path / "stored")
    on_demand = dataclasses.replace(config.rehearsal, generation="on_demand")
    config = dataclasses.replace(config, rehearsal=on_demand)
    reference = run(config, tmp_path / "ref")
    assert reference != stored  # fresh pseudo-samples every epoch change the with-rehearsal curves
    restore = crash_after_saves(monkeypatch, 6)
    with pytest.raises(KeyboardInterrupt):
        run(config, tmp_path / "resumed")
    restore()
    assert run(config, tmp_path / "resumed") == reference


def test_early_stopped_epochs_train_nothing(setup, run, tmp_path):
    config = setup[0]
    config = dataclasses.replace(
        config,
        replications=1,
        mdn=dataclasses.replace(config.mdn, learning_rate=0.3),  # unstable: stops early
        schedule=ScheduleConfig(
            epochs_per_task=6, exposures_per_task=1, min_epochs=1, order="given", early_stopping=1
        ),
    )
    (rep,) = run(config, tmp_path)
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


@pytest.mark.parametrize("methods", [PAPER_METHODS, METHODS], ids=["paper", "every_method"])
def test_entry_points_trace_once_across_exposures(setup, tmp_path, monkeypatch, methods):
    """Every exposure (two per task in the smoke preset) of every group, killed and resumed
    from the checkpoint on disk: every compiled entry point of the loop (each method's epoch
    train-and-score, evaluation, pool generation, freeze) is traced once; the baselines'
    reservoir and Fisher resume from the checkpoint too."""
    config, train, test = setup
    config = dataclasses.replace(config, replications=1, methods=methods)
    programs = build_loop_programs(config)

    def run_once():
        return run_continual(programs, train, test, tmp_path, progress=False, log=lambda _: None)

    restore = crash_after_saves(monkeypatch, 5)
    with pytest.raises(KeyboardInterrupt):
        run_once()
    restore()
    results = run_once()
    assert len(results[0]["schedule"]) == config.schedule.exposures_per_task * len(config.tasks)
    counts = dict(programs.trace_counts)
    once = ("make_pools", "train_and_score[rows=pool,penalty=none,fills_reservoir=False]")
    assert {name: counts.get(name) for name in once} == dict.fromkeys(once, 1)
    # one freeze program per state structure and penalty: plain, with a reservoir, and each
    # of the four penalties (EWC, L2, SI, MAS)
    assert counts["begin_epoch"] == (1 if methods == PAPER_METHODS else 6)
    # without rehearsal (and in the first exposure): one trace, whatever the group's pools
    assert counts["train_and_score[rows=none,penalty=none,fills_reservoir=False]"] == 1
    epochs = {name for name in counts if name.startswith("train_and_score")}
    assert epochs == {variant_name(v) for v in run_variants(config)}
    assert all(counts[name] == 1 for name in epochs), counts
    assert counts.get("score", 0) <= 1  # only traced when early stopping leaves no member
