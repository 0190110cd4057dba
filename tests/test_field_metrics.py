"""The field's metrics of several methods (`wmjax.analysis.field_metrics`) against numbers worked
out by hand and an independent numpy recomputation, the verdict rules on constructed methods,
NaN handling, JSON, and the figures and report section of `plots_methods`."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from wmjax.analysis.field_metrics import best_strengths, field_metrics
from wmjax.analysis.plots_methods import (
    format_bytes,
    methods_report_section,
    plot_method_curves,
    plot_method_differences,
)
from wmjax.infra.io import json_text

TASKS = ["A", "B"]
SCHEDULE = [{"task": t, "epochs": 2} for t in "ABAB"]  # A: [0,2) [4,6); B: [2,4) [6,8)
HAND_CURVES = {  # per method, (task A's curve, task B's curve) over 8 epochs
    "with_rehearsal": ([5, 3, 3.5, 4, 2, 1.5, 2, 2.5], [6, 0.5, 4, 3, 3.5, 4, 2, 1]),
    "without_rehearsal": ([5, 3, 4, 5, 2, 1.5, 3, 4], [6, 6, 4, 3, 4, 5, 2, 1]),
    "real_replay": ([5, 3, 3, 3, 2, 1.5, 1.5, 1.5], [6, 6, 4, 3, 3, 3, 2, 1]),
}
METHODS = list(HAND_CURVES)


def record(schedule, curves: dict, untrained) -> dict:
    """A replication as the run records it, from per-method (E, tasks) arrays."""
    return {
        "schedule": schedule,
        "test_loss": {m: np.asarray(c, dtype=float).tolist() for m, c in curves.items()},
        "untrained_loss": list(untrained),
        "other_key": "ignored",
    }


def hand_replication() -> dict:
    curves = {m: np.array(c, dtype=float).T for m, c in HAND_CURVES.items()}
    return record(SCHEDULE, curves, [6.0, 7.0])


def test_hand_case_every_metric():
    field = field_metrics([hand_replication()], TASKS, METHODS)
    with_ = {k: v[0] for k, v in field["per_member"]["with_rehearsal"].items()}
    assert with_["final_loss"] == [2.5, 1.0]
    # Forgetting from the task-end checkpoints before the last epoch: A's L[1] = 3 and L[5] =
    # 1.5, so 2.5 - 1.5; B's L[3] = 3 only (its exposure ending at epoch 7 is the final one),
    # so 1 - 3 = -2 (better than at its earlier task end; the old min over every epoch gave 0).
    assert with_["forgetting"] == [1.0, -2.0]
    assert with_["backward_transfer"][0] == 1.0  # A: 2.5 - L[5]
    assert math.isnan(with_["backward_transfer"][1])  # B's last exposure ends the run
    assert math.isnan(with_["forward_transfer"][0]) and with_["forward_transfer"][1] == 6.5
    assert with_["integrated_loss"] == [23.5, 24.0]
    assert with_["final_mean_loss"] == 1.75
    assert with_["percent_integrated_loss"] == pytest.approx([100 * 23.5 / 51, 100 * 24 / 55])
    assert with_["integrated_loss_difference"] == [-4.0, -7.0]
    assert with_["gap_closed"] == pytest.approx([4 / 7, 7 / 3])
    per = field["per_member"]
    assert per["real_replay"]["gap_closed"] == [[1.0, 1.0]]
    assert per["without_rehearsal"]["gap_closed"] == [[0.0, 0.0]]
    assert per["without_rehearsal"]["percent_integrated_loss"] == [[50.0, 50.0]]
    assert per["without_rehearsal"]["forgetting"] == [[2.5, -2.0]]  # A: 4 - 1.5; B: 1 - 3
    assert per["real_replay"]["backward_transfer"][0][0] == 0.0
    assert math.isnan(per["real_replay"]["backward_transfer"][0][1])
    assert field["summary"]["with_rehearsal"]["backward_transfer"]["B"]["n"] == 0
    # One replication: means without a CI, and too few replications for a verdict.
    summary = field["summary"]["with_rehearsal"]["integrated_loss"]["A"]
    assert summary["mean"] == 23.5 and summary["n"] == 1 and all(map(math.isnan, summary["ci95"]))
    assert field["verdicts"]["real_replay"]["verdict"].startswith("too few replications to tell")
    assert field["vs_without"]["with_rehearsal"]["integrated_loss"]["B"]["mean"] == -7.0


def test_forgetting_uses_the_task_end_checkpoints_before_the_final_epoch():
    """A: exposures [0,2) [3,5) [7,8), task ends after epochs 1, 4 and 7 = E - 1 (the final
    one, excluded); B: [2,3) [5,7), task ends after epochs 2 and 6; C never trains."""
    schedule = [{"task": t, "epochs": n} for t, n in [("A", 2), ("B", 1), ("A", 2), ("B", 2)]]
    schedule.append({"task": "A", "epochs": 1})
    curve_a = [9, 4.0, 5, 6, 2.0, 3, 3, 2.5]  # final 2.5, task ends 4 and 2: 2.5 - 2 = 0.5
    curve_b = [9, 9, 3.0, 4, 4, 4, 1.5, 1.0]  # final 1, task ends 3 and 1.5: 1 - 1.5 = -0.5
    curves = np.array([curve_a, curve_b, [1.0] * 8]).T
    methods = ["with_rehearsal", "without_rehearsal"]
    rep = record(schedule, {m: curves for m in methods}, [9] * 3)
    member = field_metrics([rep], ["A", "B", "C"], methods)["per_member"]["with_rehearsal"]
    assert member["forgetting"][0][:2] == [0.5, -0.5]
    assert math.isnan(member["forgetting"][0][2])  # C never trained

    one_exposure = record(
        [{"task": "A", "epochs": 3}], {m: [[1.0], [2.0], [3.0]] for m in methods}, [9.0]
    )
    alone = field_metrics([one_exposure], ["A"], methods)
    member = alone["per_member"]["with_rehearsal"]
    assert math.isnan(member["forgetting"][0][0])  # its only exposure ends at the last epoch
    assert math.isnan(member["backward_transfer"][0][0])
    assert alone["summary"]["with_rehearsal"]["forgetting"]["A"]["n"] == 0


def test_pure_noise_is_not_read_as_forgetting():
    """A flat loss of 1 plus 1% Gaussian noise over 10 replications: the forgetting CI over
    replications contains 0, where the old final - min over every epoch since s_j (final
    included, >= 0 by construction) reads the noise as forgetting."""
    rng = np.random.default_rng(7)
    schedule = [{"task": t, "epochs": 3} for t in "ABA"]  # A ends after 2 (and 8), B after 5
    methods = ["with_rehearsal", "without_rehearsal"]
    reps = [
        record(schedule, {m: 1.0 + 0.01 * rng.standard_normal((9, 2)) for m in methods}, [2, 2])
        for _ in range(10)
    ]
    field = field_metrics(reps, TASKS, methods)
    for m in methods:
        for j, task in enumerate(TASKS):
            summary = field["summary"][m]["forgetting"][task]
            lo, hi = summary["ci95"]
            assert summary["n"] == 10 and lo < 0 < hi, (m, task, summary)
            first = 0 if task == "A" else 3
            old = [np.array(r["test_loss"][m])[:, j] for r in reps]
            old = [c[-1] - c[first:].min() for c in old]
            old_lo, _ = stats.t.interval(0.95, 9, loc=np.mean(old), scale=stats.sem(old))
            assert old_lo > 0  # the old definition: "significant forgetting" of pure noise


def test_backward_transfer_leaves_out_the_task_trained_last():
    """The task whose last exposure ends the run has no backward transfer (NaN, not the
    structural 0); the summary's mean and n are over the other replications."""
    curves = np.array([[3.0, 5.0], [2.0, 4.0], [2.5, 3.0], [4.0, 3.5]])  # (4 epochs, A B)
    methods = ["with_rehearsal", "without_rehearsal"]
    orders = ["ABAB", "ABBA", "BAAB"]  # B last, A last, B last
    reps = [
        record(
            [{"task": t, "epochs": 1} for t in order],
            {m: curves + r for m in methods},
            [9.0, 9.0],
        )
        for r, order in enumerate(orders)
    ]
    field = field_metrics(reps, TASKS, methods)
    bwt = np.array(field["per_member"]["with_rehearsal"]["backward_transfer"])
    # A's last exposure ends after epoch 2 where B ends the run: 4 - 2.5; B's in ABBA: 3.5 - 3
    np.testing.assert_array_equal(bwt, [[1.5, np.nan], [np.nan, 0.5], [1.5, np.nan]])
    summary = field["summary"]["with_rehearsal"]["backward_transfer"]
    assert summary["A"]["n"] == 2 and summary["A"]["mean"] == 1.5
    assert summary["B"]["n"] == 1 and summary["B"]["mean"] == 0.5
    assert field["vs_without"]["with_rehearsal"]["backward_transfer"]["A"]["n"] == 2


def gap_replications(numerators, denominators) -> list[dict]:
    """One-task, one-epoch replications with I_without = 30, I_m = 30 - N, I_real = 30 - D."""
    return [
        record(
            [{"task": "A", "epochs": 1}],
            {
                "with_rehearsal": [[30.0 - n]],
                "without_rehearsal": [[30.0]],
                "real_replay": [[30.0 - d]],
            },
            [40.0],
        )
        for n, d in zip(numerators, denominators, strict=True)
    ]


def test_gap_closed_summary_is_the_ratio_of_the_means():
    """Per-replication ratios 0.5, 5, -5, 0.4 (mean 0.225); the ratio of the means (of the
    sums) is 13 / 13 = 1. The CI is the delta method's, recomputed here from the sample
    covariance of (N, D)."""
    numerators, denominators = [1.0, 20.0, -10.0, 2.0], [2.0, 4.0, 2.0, 5.0]
    field = field_metrics(gap_replications(numerators, denominators), ["A"], METHODS)
    per_rep = np.array(field["per_member"]["with_rehearsal"]["gap_closed"])[:, 0]
    np.testing.assert_allclose(per_rep, [0.5, 5.0, -5.0, 0.4])
    assert per_rep.mean() == pytest.approx(0.225)
    got = field["summary"]["with_rehearsal"]["gap_closed"]["A"]
    assert got["mean"] == pytest.approx(1.0) and got["n"] == 4 and "undefined" not in got
    cov = np.cov(numerators, denominators)  # ddof 1
    ratio, d_mean = 1.0, np.mean(denominators)
    variance = (cov[0, 0] - 2 * ratio * cov[0, 1] + ratio**2 * cov[1, 1]) / (4 * d_mean**2)
    half = stats.t.ppf(0.975, 3) * math.sqrt(variance)
    assert got["ci95"] == pytest.approx([ratio - half, ratio + half])
    assert got["numerator"]["mean"] == pytest.approx(13 / 4)
    assert got["denominator"]["mean"] == pytest.approx(13 / 4)
    # no rehearsal closes none of the gap, real replay all of it, without spread
    assert field["summary"]["without_rehearsal"]["gap_closed"]["A"]["ci95"] == [0.0, 0.0]
    assert field["summary"]["real_replay"]["gap_closed"]["A"]["mean"] == pytest.approx(1.0)
    # against a reference: the ratio of means of I_ref - I_m over the same denominators
    vs_with = field["vs_with"]["real_replay"]["gap_closed"]["A"]
    assert vs_with["mean"] == pytest.approx(np.mean(np.subtract(denominators, numerators)) / d_mean)
    vs_without = field["vs_without"]["with_rehearsal"]["gap_closed"]["A"]
    assert vs_without["mean"] == pytest.approx(got["mean"])


def test_gap_closed_toward_joint_training_beside_real_replay():
    """With a `joint` curve the gap closed is also measured against joint training: per
    replication (I_without - I_m) / (I_without - I_joint), its summary the ratio of the means;
    without one, the metric is absent."""
    from wmjax.analysis.plots_methods import methods_report_section

    numerators, denominators = [1.0, 20.0, -10.0, 2.0], [2.0, 4.0, 2.0, 5.0]
    joint_gain = [4.0, 8.0, 6.0, 10.0]  # I_without - I_joint per replication
    reps = gap_replications(numerators, denominators)
    for rep, gain in zip(reps, joint_gain, strict=True):
        rep["test_loss"]["joint"] = [[30.0 - gain]]
    methods = [*METHODS, "joint"]
    field = field_metrics(reps, ["A"], methods)
    per_rep = np.array(field["per_member"]["with_rehearsal"]["gap_closed_joint"])[:, 0]
    np.testing.assert_allclose(per_rep, np.divide(numerators, joint_gain))
    got = field["summary"]["with_rehearsal"]["gap_closed_joint"]["A"]
    assert got["mean"] == pytest.approx(np.mean(numerators) / np.mean(joint_gain))
    replay = field["summary"]["real_replay"]["gap_closed_joint"]["A"]
    assert replay["mean"] == pytest.approx(np.mean(denominators) / np.mean(joint_gain))
    assert field["summary"]["joint"]["gap_closed_joint"]["A"]["mean"] == pytest.approx(1.0)
    assert "gap_closed_joint" not in field_metrics(reps, ["A"], METHODS)["summary"]["real_replay"]
    section = methods_report_section(field, ["A"], methods)
    assert "Gap closed toward real replay" in section and "Gap closed toward joint" in section


def test_gap_closed_is_undefined_where_the_denominators_ci_contains_zero():
    numerators, denominators = [1.0, 2.0, 1.5, 0.5], [2.0, -1.0, 3.0, -0.5]
    field = field_metrics(gap_replications(numerators, denominators), ["A"], METHODS)
    got = field["summary"]["with_rehearsal"]["gap_closed"]["A"]
    lo, hi = got["denominator"]["ci95"]
    assert lo < 0 < hi and got["n"] == 4
    assert math.isnan(got["mean"]) and all(map(math.isnan, got["ci95"]))
    assert got["undefined"] == "the denominator's 95% CI contains 0"
    per_rep = field["per_member"]["with_rehearsal"]["gap_closed"]
    assert [r[0] for r in per_rep] == [0.5, -2.0, 0.5, -1.0]  # kept, per replication


def test_gap_closed_only_with_real_replay():
    rep = hand_replication()
    field = field_metrics([rep], TASKS, ["with_rehearsal", "without_rehearsal"])
    assert "gap_closed" not in field["per_member"]["with_rehearsal"]
    assert "gap_closed" not in field["definitions"]
    assert set(field["vs_with"]) == {"without_rehearsal"}
    assert set(field["vs_without"]) == {"with_rehearsal"}


def random_replications(rng, n_reps=5, n_tasks=3, methods=("with_rehearsal", "without_rehearsal")):
    """Replications of `n_tasks` tasks, two exposures each in a shuffled order (the first task
    first), random curves and untrained losses."""
    tasks = [f"t{j}" for j in range(n_tasks)]
    reps = []
    for _ in range(n_reps):
        order = [tasks[0]] + list(rng.permutation([*tasks[1:], *tasks]))
        schedule = [{"task": str(t), "epochs": int(rng.integers(1, 4))} for t in order]
        n_epochs = sum(e["epochs"] for e in schedule)
        curves = {m: rng.uniform(0.5, 3.0, (n_epochs, n_tasks)) for m in methods}
        reps.append(record(schedule, curves, rng.uniform(3, 4, n_tasks)))
    return tasks, reps


def expected_member(rep: dict, method: str, tasks) -> dict:
    """The metrics by their definitions, from an epoch-by-epoch list of the task in training
    and the cumulative sums of the exposures' durations (their end epochs)."""
    curve = np.array(rep["test_loss"][method])
    n_epochs = len(curve)
    training = np.concatenate([[e["task"]] * e["epochs"] for e in rep["schedule"]])
    end_epochs = np.cumsum([e["epochs"] for e in rep["schedule"]])
    out = {k: [] for k in ("final_loss", "forgetting", "backward_transfer", "forward_transfer")}
    for j, task in enumerate(tasks):
        epochs = np.flatnonzero(training == task)
        first, last = epochs[0], epochs[-1]
        ends = [
            end for e, end in zip(rep["schedule"], end_epochs, strict=True) if e["task"] == task
        ]
        checkpoints = [curve[end - 1, j] for end in ends if end - 1 < n_epochs - 1]
        out["final_loss"].append(curve[-1, j])
        out["forgetting"].append(curve[-1, j] - min(checkpoints) if checkpoints else np.nan)
        out["backward_transfer"].append(
            curve[-1, j] - curve[last, j] if last < n_epochs - 1 else np.nan
        )
        out["forward_transfer"].append(
            rep["untrained_loss"][j] - curve[first - 1, j] if first else np.nan
        )
    out["integrated_loss"] = curve.sum(axis=0)
    return out


def test_random_case_against_numpy():
    rng = np.random.default_rng(3)
    methods = ["with_rehearsal", "without_rehearsal", "real_replay", "ewc"]
    tasks, reps = random_replications(rng, methods=methods)
    field = field_metrics(reps, tasks, methods)
    for r, rep in enumerate(reps):
        expected = {m: expected_member(rep, m, tasks) for m in methods}
        area = {m: np.asarray(expected[m]["integrated_loss"]) for m in methods}
        for m in methods:
            got = {k: v[r] for k, v in field["per_member"][m].items()}
            for name, values in expected[m].items():
                np.testing.assert_allclose(got[name], values, err_msg=f"{m} {name}")
            np.testing.assert_allclose(got["final_mean_loss"], np.mean(expected[m]["final_loss"]))
            without = area["without_rehearsal"]
            share = 100 * area[m] / (area[m] + without)
            np.testing.assert_allclose(got["percent_integrated_loss"], share)
            np.testing.assert_allclose(got["integrated_loss_difference"], area[m] - without)
            gap = (without - area[m]) / (without - area["real_replay"])
            np.testing.assert_allclose(got["gap_closed"], gap)


def test_summaries_are_student_t_intervals():
    rng = np.random.default_rng(4)
    methods = ["with_rehearsal", "without_rehearsal", "ewc"]
    tasks, reps = random_replications(rng, n_reps=6, methods=methods)
    field = field_metrics(reps, tasks, methods)
    per = field["per_member"]
    for m in methods:
        for j, task in enumerate(tasks):
            x = np.array(per[m]["forgetting"])[:, j]
            lo, hi = stats.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=stats.sem(x))
            got = field["summary"][m]["forgetting"][task]
            assert got["n"] == 6 and got["mean"] == pytest.approx(x.mean())
            assert got["ci95"] == pytest.approx([lo, hi])
    d = np.array(per["ewc"]["integrated_loss"]) - np.array(per["with_rehearsal"]["integrated_loss"])
    lo, hi = stats.t.interval(0.95, 5, loc=d[:, 1].mean(), scale=stats.sem(d[:, 1]))
    assert field["vs_with"]["ewc"]["integrated_loss"]["t1"]["ci95"] == pytest.approx([lo, hi])
    f = np.array(per["ewc"]["final_mean_loss"]) - np.array(
        per["without_rehearsal"]["final_mean_loss"]
    )
    assert field["vs_without"]["ewc"]["final_mean_loss"]["mean"] == pytest.approx(f.mean())
    verdict = field["verdicts"]["ewc"]["difference"]
    assert verdict["mean"] == pytest.approx(d.mean(axis=1).mean())


def test_verdicts_of_constructed_methods():
    rng = np.random.default_rng(5)
    tasks, reps = random_replications(rng, n_reps=6)
    offsets = {"better": -1.0, "worse": 1.0}
    for r, rep in enumerate(reps):
        base = np.array(rep["test_loss"]["with_rehearsal"])
        noise = rng.normal(0, 0.01, base.shape)
        for name, offset in offsets.items():
            rep["test_loss"][name] = (base + offset + noise).tolist()
        sign = 1.0 if r % 2 else -1.0  # area differences of +-0.5 per task: a mean of 0
        rep["test_loss"]["same"] = (base + sign * 0.5 / len(base)).tolist()
    methods = ["with_rehearsal", "without_rehearsal", "better", "worse", "same"]
    verdicts = field_metrics(reps, tasks, methods)["verdicts"]
    assert verdicts["better"]["verdict"] == "significantly better than pseudo-rehearsal"
    assert verdicts["worse"]["verdict"] == "significantly worse than pseudo-rehearsal"
    assert verdicts["same"]["verdict"] == "no difference from pseudo-rehearsal at this scale"
    assert "would not decide" in verdicts["same"]["needed"]["text"]  # an effect of 0
    assert "needed" not in verdicts["better"]  # its CI excludes 0
    assert verdicts["with_rehearsal"]["verdict"] == "the reference (the paper's pseudo-rehearsal)"
    assert verdicts["better"]["against"] == "with_rehearsal"
    assert verdicts["better"]["measure"] == "mean over tasks of the integrated loss"
    n_epochs = [len(rep["test_loss"]["better"]) for rep in reps]
    assert verdicts["better"]["difference"]["mean"] == pytest.approx(-np.mean(n_epochs), abs=0.1)
    assert verdicts["same"]["difference"]["mean"] == pytest.approx(0.0, abs=1e-12)


def test_negative_area_gives_no_share_but_a_difference():
    rep = hand_replication()
    rep["test_loss"]["negative"] = (-np.array(HAND_CURVES["with_rehearsal"]).T).tolist()
    field = field_metrics([rep], TASKS, [*METHODS, "negative"])
    negative = field["per_member"]["negative"]
    assert all(math.isnan(v) for v in negative["percent_integrated_loss"][0])
    assert negative["integrated_loss_difference"] == [[-23.5 - 27.5, -24.0 - 31.0]]
    assert math.isnan(field["summary"]["negative"]["percent_integrated_loss"]["A"]["mean"])


def test_zero_gap_denominator_is_nan():
    rep = hand_replication()
    rep["test_loss"]["real_replay"] = rep["test_loss"]["without_rehearsal"]
    field = field_metrics([rep], TASKS, METHODS)
    gaps = field["per_member"]["with_rehearsal"]["gap_closed"]
    assert all(math.isnan(v) for v in gaps[0])
    summary = field["summary"]["with_rehearsal"]["gap_closed"]["A"]
    assert math.isnan(summary["mean"]) and summary["undefined"] == "the denominator's mean is 0"


@pytest.mark.parametrize(
    ("methods", "drop", "message"),
    [
        (["with_rehearsal", "real_replay"], None, "'without_rehearsal'"),
        (["without_rehearsal"], None, "'with_rehearsal'"),
        (METHODS, "real_replay", "'real_replay' has no test-loss curve"),
    ],
)
def test_missing_methods_raise(methods, drop, message):
    rep = hand_replication()
    if drop:
        del rep["test_loss"][drop]
    with pytest.raises(ValueError, match=message):
        field_metrics([rep], TASKS, methods)


def plain(value) -> bool:
    """Only dicts with str keys, lists, str, bool, int and float (no numpy scalar types)."""
    if isinstance(value, dict):
        return all(isinstance(k, str) and plain(v) for k, v in value.items())
    if isinstance(value, list):
        return all(plain(v) for v in value)
    return type(value) in (str, bool, int, float)


def test_output_is_json_ready():
    rng = np.random.default_rng(6)
    methods = ["with_rehearsal", "without_rehearsal", "real_replay"]
    tasks, reps = random_replications(rng, n_reps=3, methods=methods)
    field = field_metrics(reps, tasks, methods)
    assert set(field) == {
        "definitions",
        "per_member",
        "summary",
        "vs_without",
        "vs_with",
        "verdicts",
    }
    assert plain(field)
    assert json.loads(json.dumps(field, allow_nan=True))["verdicts"].keys() == set(methods)
    assert "Chaudhry" in field["definitions"]["forgetting"]


def test_figures_and_report(tmp_path):
    rep = hand_replication()
    rep["test_loss"]["ewc"] = (np.array(rep["test_loss"]["with_rehearsal"]) + 0.2).tolist()
    reps = [rep] + [hand_replication() | {"test_loss": dict(rep["test_loss"])} for _ in range(2)]
    for k in (1, 2):  # three replications: fewer decide no verdict
        reps[k]["test_loss"]["ewc"] = (np.array(rep["test_loss"]["ewc"]) + 0.01 * k).tolist()
    methods = [*METHODS, "ewc"]
    field = json.loads(json_text(field_metrics(reps, TASKS, methods)))  # NaN as null
    for name in ("differences.png", "differences.pdf"):
        assert plot_method_differences(field, TASKS, tmp_path / name).stat().st_size > 0
    assert plot_method_curves(reps, TASKS, methods, tmp_path / "curves.png").stat().st_size > 0
    section = methods_report_section(
        field, TASKS, methods, memory={"real_replay": 3 * 2**20}, seconds_per_epoch={"ewc": 1.5}
    )
    assert "| real replay | -7 [-7, -7] | -3 [-3, -3] |" in section  # identical replications
    assert "3.0 MiB" in section and "| 1.5 |" in section and "n/a" in section
    assert section.count("\n- **") == len(methods)
    assert "**ewc**: significantly worse than pseudo-rehearsal" in section
    assert format_bytes(512) == "512 B" and format_bytes(None) == "n/a"


def test_sweep_choice_is_the_lowest_mean_integrated_loss():
    """`best_strengths` (the λ sweep's choice) on a hand-made replication: each strength's
    mean integrated loss over tasks, the lowest one chosen per method, the references beside."""
    base = {m: np.array(c, dtype=float).T for m, c in HAND_CURVES.items()}
    curves = {
        "with_rehearsal": base["with_rehearsal"],  # areas A 23.5, B 24.0: mean 23.75
        "without_rehearsal": base["without_rehearsal"],  # 27.5, 31.0: 29.25
        "ewc@10": base["without_rehearsal"],
        "ewc@1e+07": base["real_replay"],  # 20.5, 28.0: 24.25
        "l2_snapshot@0.01": base["with_rehearsal"] + 1.0,  # every loss + 1: areas + 8 each
    }
    field = field_metrics([record(SCHEDULE, curves, [6.0, 7.0])], TASKS, list(curves))
    sweep = best_strengths(field)
    assert sweep["reference"] == {"with_rehearsal": 23.75, "without_rehearsal": 29.25}
    assert sweep["ewc"] == {"strengths": {"10": 29.25, "1e+07": 24.25}, "best": "1e+07"}
    assert sweep["l2_snapshot"] == {"strengths": {"0.01": 31.75}, "best": "0.01"}
