"""End-to-end: `--experiment methods --preset smoke` (every method, M only) from the reference
run's data, V and latents; its field metrics recomputed from the recorded per-epoch test losses
(metrics.csv) by this file's own code."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
from cli_helpers import before_the_loop, run_cli
from scipy import stats

from wmjax.analysis import field_metrics
from wmjax.methods import METHODS

TASK_METRICS = (*field_metrics.TASK_METRICS, "gap_closed")


def _unchanged(a, b) -> bool:
    """Whether a parameter leaf of the run equals the one this process initialises, to the
    rounding of the compiler's level: the run's programs compile at XLA's default level, this
    process's at -O0 (conftest.py), and the two inits differ in the last bits (6e-8 seen). A
    trained leaf moves by far more than 1e-6."""
    return np.allclose(np.asarray(a), np.asarray(b), rtol=0.0, atol=1e-6)


@pytest.fixture(scope="module")
def methods_run(smoke_run, tmp_path_factory):
    """The methods experiment on the reference run's data and V, with C on (`--a2c.enabled`;
    the experiment's own default is M only, `test_the_methods_experiment_is_m_only`), so that
    one run shows both sides of every method and compares, key by key, with the reference run
    of the paper's two conditions (C on). Its stdout is kept as `stdout.txt`."""
    out = before_the_loop(smoke_run, tmp_path_factory.mktemp("methods") / "run")
    (out / "config.json").unlink()  # another experiment in the same folder: a new config
    result = run_cli(out, smoke_run / "data", "--experiment", "methods", "--a2c.enabled")
    assert result.returncode == 0, result.stderr[-3000:]
    (out / "stdout.txt").write_text(result.stdout)
    return out


def test_the_methods_experiment_is_m_only():
    from wmjax.pipeline.experiments import load_experiment

    for name in ("smoke", "cpu", "paper"):
        config = load_experiment("methods").config(name)
        assert config.methods == METHODS and not config.a2c.enabled


def _differences(old, new, path=""):
    """The paths where `old`'s leaves are missing from `new` or differ (extra keys of `new`
    are allowed)."""
    if isinstance(old, dict):
        if not isinstance(new, dict):
            return [path]
        return [d for k in old for d in _differences(old[k], new.get(k, KeyError), f"{path}/{k}")]
    if isinstance(old, list):
        if not isinstance(new, list) or len(old) != len(new):
            return [path]
        return [
            d
            for i, (a, b) in enumerate(zip(old, new, strict=True))
            for d in _differences(a, b, f"{path}[{i}]")
        ]
    return [] if old == new else [f"{path}: {old!r} != {new!r}"]


def test_the_paper_conditions_numbers_do_not_change_beside_the_baselines(smoke_run, methods_run):
    """Every value of the reference (main, smoke) run's metrics.json, M's and C's, is the same,
    key by key, in the run that adds the four baselines (members train independently; only the
    list of methods and the memory of the new ones are new)."""
    main = json.loads((smoke_run / "run" / "metrics.json").read_text())
    methods = json.loads((methods_run / "metrics.json").read_text())
    main.pop("methods")
    assert _differences(main, methods) == []


def _curves(out):
    """{(replication, method): (epochs, tasks) array} and per replication the epoch → trained
    task list, read from metrics.csv alone."""
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    curves, trained = {}, {}
    for r in rows:
        key = (int(r["replication"]), r["condition"])
        curves.setdefault(key, {})[(int(r["epoch"]), tasks.index(r["task"]))] = float(
            r["test_loss"]
        )
        trained.setdefault(int(r["replication"]), {})[int(r["epoch"])] = r["trained_task"]
    arrays = {}
    for key, values in curves.items():
        n = max(e for e, _ in values) + 1
        arrays[key] = np.array([[values[(e, j)] for j in range(len(tasks))] for e in range(n)])
    order = {rep: [t for _, t in sorted(d.items())] for rep, d in trained.items()}
    return tasks, arrays, order


def _expected(curve, order, task, untrained, schedule):
    """This test's own reading of the definitions (docs/methods.md)."""
    epochs = [e for e, t in enumerate(order) if t == task]
    first = epochs[0]
    last_end = epochs[-1] + 1
    final = curve[-1]
    ends = np.cumsum([e["epochs"] for e in schedule])
    ends = [end for e, end in zip(schedule, ends, strict=True) if e["task"] == task]
    checkpoints = [curve[end - 1] for end in ends if end < len(curve)]
    return {
        "final_loss": final,
        "forgetting": final - min(checkpoints) if checkpoints else math.nan,
        "backward_transfer": final - curve[last_end - 1] if last_end < len(curve) else math.nan,
        "forward_transfer": untrained - curve[first - 1] if first > 0 else math.nan,
        "integrated_loss": curve.sum(),
    }


def _ci(values):
    x = np.asarray(values, float)
    x = x[np.isfinite(x)]
    half = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / np.sqrt(len(x))
    return x.mean(), x.mean() - half, x.mean() + half


def _check_ratio_of_means(summary, per_rep, upper="replay_area"):
    """Gap closed over replications: mean(I_without - I_m) / mean(I_without - I_upper) (real
    replay's area, or joint training's), or undefined where the denominator's Student-t 95% CI
    contains 0."""
    numerators = [p["without_area"] - p["integrated_loss"] for p in per_rep]
    denominators = [p["without_area"] - p[upper] for p in per_rep]
    _, lo, hi = _ci(denominators)
    if lo <= 0 <= hi:
        assert summary["mean"] is None and "undefined" in summary
    else:
        ratio = np.mean(numerators) / np.mean(denominators)
        assert summary["mean"] == pytest.approx(ratio, rel=1e-6, abs=1e-9)


def test_every_method_and_metric_recomputed_from_the_recorded_losses(methods_run):
    metrics = json.loads((methods_run / "metrics.json").read_text())
    field = metrics["field_metrics"]
    tasks, curves, order = _curves(methods_run)
    assert metrics["methods"] == list(METHODS)
    reps = sorted(order)
    assert len(reps) == 2
    for method in METHODS:
        for j, task in enumerate(tasks):
            per_rep = []
            for r in reps:
                untrained = metrics["replications"][r]["untrained_loss"][j]
                schedule = metrics["replications"][r]["schedule"]
                mine = _expected(curves[(r, method)][:, j], order[r], task, untrained, schedule)
                base = curves[(r, "without_rehearsal")][:, j].sum()
                replay = curves[(r, "real_replay")][:, j].sum()
                joint = curves[(r, "joint")][:, j].sum()
                area = mine["integrated_loss"]
                mine["integrated_loss_difference"] = area - base
                mine["percent_integrated_loss"] = 100 * area / (area + base)
                mine["gap_closed"] = (base - area) / (base - replay) if base != replay else math.nan
                mine["gap_closed_joint"] = (
                    (base - area) / (base - joint) if base != joint else math.nan
                )
                areas = {"without_area": base, "replay_area": replay, "joint_area": joint}
                per_rep.append(mine | areas)
                for name in mine:
                    got = field["per_member"][method][name][r][j]
                    got = math.nan if got is None else got
                    assert got == pytest.approx(mine[name], rel=1e-6, abs=1e-9, nan_ok=True), (
                        method,
                        task,
                        name,
                    )
            joint_summary = field["summary"][method]["gap_closed_joint"][task]
            _check_ratio_of_means(joint_summary, per_rep, upper="joint_area")
            for name in TASK_METRICS:
                summary = field["summary"][method][name][task]
                values = [p[name] for p in per_rep]
                if name == "gap_closed":
                    _check_ratio_of_means(summary, per_rep)
                    continue
                if not all(math.isfinite(v) for v in values):
                    continue
                mean, lo, hi = _ci(values)
                assert summary["mean"] == pytest.approx(mean, rel=1e-6, abs=1e-9)
                assert summary["ci95"] == pytest.approx([lo, hi], rel=1e-6, abs=1e-9)
    for method in METHODS:
        if method != "without_rehearsal":
            d = field["vs_without"][method]["integrated_loss"]
            assert set(d) == set(tasks) and all("ci95" in d[t] for t in tasks)
        assert field["verdicts"][method]["verdict"]


def test_methods_share_data_and_start_but_differ_after_the_first_exposure(methods_run):
    _, curves, order = _curves(methods_run)
    metrics = json.loads((methods_run / "metrics.json").read_text())
    for r in order:
        first_exposure = metrics["replications"][r]["schedule"][0]["epochs"]
        reference = curves[(r, "without_rehearsal")]
        for method in METHODS:
            if method == "joint":  # every task's data from the first epoch: differs at once
                joint = curves[(r, method)][:first_exposure]
                assert not np.allclose(joint, reference[:first_exposure], rtol=0, atol=0)
                continue
            # the first exposure keeps nothing yet: every method is fine-tuning there (EWC's
            # penalty is 0 until its first M*)
            np.testing.assert_allclose(
                curves[(r, method)][:first_exposure],
                reference[:first_exposure],
                rtol=1e-6,
                err_msg=method,
            )
        for method in METHODS:
            if method == "without_rehearsal":
                continue
            assert not np.allclose(curves[(r, method)], reference, rtol=0, atol=0), method


def test_memory_is_matched_and_reported(methods_run):
    metrics = json.loads((methods_run / "metrics.json").read_text())
    memory = metrics["memory"]
    stored = memory["stored_bytes"]
    assert (
        stored["real_replay"]
        <= stored["with_rehearsal"]
        < stored["real_replay"] + memory["segment_bytes"]
    )
    assert stored["without_rehearsal"] == 0
    frame = 2 * 32 * 2 + 3 * 4  # μ, log σ² float16 (L = 32); action, reward, done
    train_frames = sum(
        int(np.load(path)["offsets"][-1]) for path in (methods_run / "latents").glob("*.train.npz")
    )
    assert stored["joint"] == train_frames * frame  # the whole encoded training data
    timings = json.loads((methods_run / "timings.json").read_text())
    assert set(timings["seconds_per_group_epoch"]) == set(METHODS)
    # C's phases are part of the group-epochs: each epoch's within its epoch's time
    epochs = json.loads((methods_run / "epoch_seconds0.json").read_text())
    phases = json.loads((methods_run / "controller_seconds0.json").read_text())
    assert set(phases) == set(timings["controller_seconds"]) == set(METHODS)
    for method in METHODS:
        assert len(phases[method]) == len(epochs[method])
        assert all(0 <= c <= e for c, e in zip(phases[method], epochs[method], strict=True))
        assert 0 < timings["controller_seconds"][method] == pytest.approx(sum(phases[method]))
    assert sum(timings["controller_seconds"].values()) < timings["continual"]
    report = (methods_run / "report.md").read_text()
    assert "## Methods compared" in report and "Verdicts against pseudo-rehearsal" in report
    assert "of the continual stage, C's phases" in report
    for name in ("method_differences.png", "method_curves.png"):
        assert (methods_run / "figures" / name).stat().st_size > 1000


def test_each_group_kept_what_its_method_says(methods_run):
    """From the run's last checkpoints: the reservoir saw every real segment trained on and
    holds real segments of every task (each found, exactly, in one task's encoded training
    data), without labels; the noise control's M* is still the initial M; EWC's Fisher is
    positive; the paper's M* moved."""
    import jax

    from wmjax.config import ExperimentConfig
    from wmjax.continual import build_loop_programs
    from wmjax.continual.schedule import member_groups
    from wmjax.continual.state import initial_state
    from wmjax.infra.checkpoint import restore_latest_verified
    from wmjax.pipeline.stages import load_task_latents

    config = ExperimentConfig.from_dict(json.loads((methods_run / "config.json").read_text()))
    programs = build_loop_programs(config)
    layout = json.loads((methods_run / "layout.json").read_text())
    final = {}
    for index, members in enumerate(
        member_groups(config, layout["devices"] * layout["per_device"])
    ):
        template = initial_state(programs, members)
        found = restore_latest_verified(methods_run / "checkpoints" / f"group{index}", template)
        final[members[0].method] = (template, found[1])
    epochs = config.schedule.epochs_per_task * len(config.tasks)
    offered = epochs * config.mdn.batches_per_epoch * config.rehearsal.real_per_batch

    replay = final["real_replay"][1].reservoir
    assert np.asarray(replay.seen).tolist()[: config.replications] == [offered] * 2
    owner = {}
    for task, latents in load_task_latents(methods_run, config.tasks, "train").items():
        owner.update({row.tobytes(): task for row in np.asarray(latents.mu)})
    stored = np.asarray(replay.buffer.mu)[0]  # replication 0: (K, T, L) float16
    stored = stored[: min(offered, len(stored))]  # slot i holds segment i while it fills
    tasks = {owner.get(segment[0].tobytes()) for segment in stored}
    assert tasks == set(config.tasks)  # real segments of every task, and nothing else

    start, noise = final["noise_rehearsal"]
    for a, b in zip(jax.tree.leaves(start.snapshot), jax.tree.leaves(noise.snapshot), strict=True):
        assert _unchanged(a, b)  # M* never left the untrained initial M
    for method, importances in [
        ("ewc", final["ewc"][1].penalty_state.total),  # the Fisher
        ("mas", final["mas"][1].penalty_state.total),  # the output sensitivities
        ("si", final["si"][1].penalty_state.big_omega),  # Ω (>= 0 only where the loss fell)
    ]:
        total = np.concatenate([np.ravel(x) for x in jax.tree.leaves(importances)])
        assert np.all(np.isfinite(total)) and total.max() > 0, method
        assert method == "si" or np.all(total >= 0), method
    start, paper = final["with_rehearsal"]
    pairs = zip(jax.tree.leaves(start.snapshot), jax.tree.leaves(paper.snapshot), strict=True)
    assert not all(_unchanged(a, b) for a, b in pairs)


def test_every_method_with_c_keeps_c_star_its_own_way(methods_run):
    """Every baseline beside the paper's two with C on (`smoke`): the noise control's and real
    replay's C distil from C* after the first exposure (the noise pools; the reservoir's
    segments), EWC's and L2's C take a penalty toward C* instead, and EWC's C accumulates a
    Fisher; the noise control's C* stays the untrained C, the others' follow C; every method's
    rewards are summarised against fine-tuning."""
    import jax

    from wmjax.config import ExperimentConfig
    from wmjax.continual import build_loop_programs
    from wmjax.continual.schedule import member_groups
    from wmjax.continual.state import initial_state
    from wmjax.infra.checkpoint import restore_latest_verified

    out = methods_run
    config = ExperimentConfig.from_dict(json.loads((out / "config.json").read_text()))
    stdout = (out / "stdout.txt").read_text()
    c_lines = [line for line in stdout.splitlines() if line.startswith("[C] ")]
    with_lines = [line for line in c_lines if ".with_rehearsal exposure" in line]
    for method, mark in [
        ("with_rehearsal", "(distilled from C*)"),
        ("noise_rehearsal", "(distilled from C*)"),
        ("real_replay", "(distilled from C*)"),
        ("ewc", "(penalty toward C*)"),
        ("l2_snapshot", "(penalty toward C*)"),
        ("si", "(penalty toward C*)"),
        ("mas", "(penalty toward C*)"),
        ("joint", None),  # its C trains as fine-tuning's (docs/methods.md)
        ("without_rehearsal", None),
    ]:
        lines = [line for line in c_lines if f".{method} exposure" in line]
        assert len(lines) == len(with_lines) > 1
        marked = [line for line in lines if mark is not None and mark in line]
        assert len(marked) == (len(lines) - config.replications if mark else 0)  # not the 1st
        assert not any(f".{method} exposure 1/" in line for line in marked)

    metrics = json.loads((out / "metrics.json").read_text())
    assert all(set(rep["reward"]) == set(METHODS) for rep in metrics["replications"])
    rewards = metrics["summary"]["percent_reward_methods"]
    assert set(rewards) == set(METHODS) - {"with_rehearsal", "without_rehearsal"}
    assert all(set(rewards[m]) == set(config.tasks) for m in rewards)
    assert "C's reward against fine-tuning" in (out / "report.md").read_text()

    programs = build_loop_programs(config)
    layout = json.loads((out / "layout.json").read_text())
    groups = member_groups(config, layout["devices"] * layout["per_device"])
    for index, members in enumerate(groups):
        if members[0].method in ("with_rehearsal", "without_rehearsal"):
            continue
        template = initial_state(programs, members)
        _, final, _ = restore_latest_verified(out / "checkpoints" / f"group{index}", template)
        pairs = zip(
            jax.tree.leaves(template.controller_snapshot),
            jax.tree.leaves(final.controller_snapshot),
            strict=True,
        )
        same = [_unchanged(a, b) for a, b in pairs]
        if members[0].method == "noise_rehearsal":
            assert all(same)  # C* never left the untrained initial C
        else:
            assert not all(same)  # C* is frozen from C at each boundary
        moved = zip(
            jax.tree.leaves(template.controller.params),
            jax.tree.leaves(final.controller.params),
            strict=True,
        )
        assert not all(_unchanged(a, b) for a, b in moved)  # C trained
        kept = final.controller.penalty_state
        if members[0].method in ("ewc", "mas"):  # C's own importances, consolidated, >= 0
            total = np.concatenate([np.ravel(x) for x in jax.tree.leaves(kept.total)])
            assert np.all(np.isfinite(total)) and np.all(total >= 0) and total.max() > 0
        elif members[0].method == "si":
            total = np.concatenate([np.ravel(x) for x in jax.tree.leaves(kept.big_omega)])
            assert np.all(np.isfinite(total)) and np.any(total != 0)
        else:
            assert kept is None
