"""The data the figures of wmjax.analysis.plots draw, read back from the returned Figure and
checked against a numpy recomputation from the run's test-loss curves (metrics.json's input):
the percent-loss bars, their SEM whiskers and the paired-difference CIs, and the loss curves."""

from __future__ import annotations

import json

import matplotlib.colors as mcolors
import numpy as np

from wmjax.analysis import plots
from wmjax.analysis.report import build_metrics
from wmjax.continual.schedule import CONDITIONS

TASKS = ("riverraid", "tutankham", "crazy_climber")
SCHEDULES = (
    [("riverraid", 3), ("tutankham", 2), ("crazy_climber", 3), ("riverraid", 2)],
    [("riverraid", 3), ("crazy_climber", 4), ("tutankham", 1), ("riverraid", 2)],
    [("riverraid", 3), ("tutankham", 4), ("riverraid", 1), ("crazy_climber", 2)],
    [("riverraid", 3), ("riverraid", 1), ("crazy_climber", 3), ("tutankham", 3)],
)
T_975_DF3 = 3.182446305284263
"""Student's t quantile 0.975 with 3 degrees of freedom (4 replications), from a table."""


def _replications() -> list[dict]:
    """Four replications of 10 epochs: positive test-loss curves (epoch, task), the condition
    with rehearsal lower on average, so shares and differences are all away from 0 and 50 %."""
    rng = np.random.default_rng(0)
    replications = []
    for schedule in SCHEDULES:
        base = rng.uniform(0.5, 2.0, size=(10, len(TASKS)))
        curves = {
            CONDITIONS[0]: base * rng.uniform(0.6, 1.0, size=base.shape),
            CONDITIONS[1]: base * rng.uniform(0.9, 1.3, size=base.shape),
        }
        replications.append(
            {
                "schedule": [{"task": t, "epochs": e} for t, e in schedule],
                "test_loss": {c: curve.tolist() for c, curve in curves.items()},
            }
        )
    return replications


def _metrics_json() -> dict:
    """metrics.json as a run writes it and the figure stage reads it back."""
    return json.loads(json.dumps(build_metrics(TASKS, _replications())))


def _numpy_percent_loss(replications: list[dict]) -> dict[str, np.ndarray]:
    """Per task (axis 0): the share with rehearsal of each replication's summed loss, then mean
    and SEM (ddof 1) of both conditions' shares in %, and the paired difference with its t CI."""
    with_loss = np.array([r["test_loss"][CONDITIONS[0]] for r in replications])  # (R, E, J)
    without_loss = np.array([r["test_loss"][CONDITIONS[1]] for r in replications])
    area_with, area_without = with_loss.sum(1).T, without_loss.sum(1).T  # (J, R)
    shares = {
        CONDITIONS[0]: 100 * area_with / (area_with + area_without),
        CONDITIONS[1]: 100 * area_without / (area_with + area_without),
    }
    n = len(replications)
    diff = shares[CONDITIONS[0]] - shares[CONDITIONS[1]]
    half = T_975_DF3 * diff.std(1, ddof=1) / np.sqrt(n)
    return {
        **{f"mean {c}": s.mean(1) for c, s in shares.items()},
        **{f"sem {c}": s.std(1, ddof=1) / np.sqrt(n) for c, s in shares.items()},
        "diff": diff.mean(1),
        "lo": diff.mean(1) - half,
        "hi": diff.mean(1) + half,
    }


def test_percent_bars_draw_the_shares_of_the_loss_curves():
    """Bar heights and x, SEM whiskers, paired-difference points and CI bars of the figure
    equal the numpy recomputation from the curves (4 replications, 3 tasks)."""
    assert len(SCHEDULES) == 4  # T_975_DF3
    metrics = _metrics_json()
    expected = _numpy_percent_loss(metrics["replications"])
    fig = plots.percent_bars(metrics["summary"]["percent_loss"], TASKS)
    left, right = fig.axes
    x = np.arange(len(TASKS))
    bars = [c for c in left.containers if c.__class__.__name__ == "BarContainer"]
    assert len(bars) == 2  # with, then without rehearsal
    for container, condition, offset in zip(bars, CONDITIONS, (-0.19, 0.19), strict=True):
        heights = np.array([p.get_height() for p in container.patches])
        centres = np.array([p.get_x() + p.get_width() / 2 for p in container.patches])
        np.testing.assert_allclose(heights, expected[f"mean {condition}"], rtol=1e-12)
        np.testing.assert_allclose(centres, x + offset, atol=1e-12)
        assert np.all([p.get_y() == 0 for p in container.patches])
        # the whisker of bar i spans mean ± SEM
        whiskers = np.array(container.errorbar.lines[2][0].get_segments())  # (J, 2, 2)
        np.testing.assert_allclose(whiskers[:, :, 0], np.stack([centres] * 2, 1), atol=1e-12)
        sem = expected[f"sem {condition}"]
        np.testing.assert_allclose(whiskers[:, 0, 1], heights - sem, rtol=1e-10)
        np.testing.assert_allclose(whiskers[:, 1, 1], heights + sem, rtol=1e-10)
    # each task's colour: saturated with rehearsal, the same hue paler without
    colours = plots.task_colours(TASKS)
    for patch, task in zip(bars[0].patches, TASKS, strict=True):
        assert mcolors.to_hex(patch.get_facecolor()) == colours[task]
    # right panel: one errorbar per task at x = i, the point the mean difference, the bar its CI
    points = right.containers
    assert len(points) == len(TASKS)
    for i, container in enumerate(points):
        line, _, (ci_bar,) = container.lines
        np.testing.assert_allclose(np.asarray(line.get_xdata(), float), [i])
        np.testing.assert_allclose(
            np.asarray(line.get_ydata(), float), [expected["diff"][i]], rtol=1e-10
        )
        (segment,) = ci_bar.get_segments()
        np.testing.assert_allclose(segment[:, 0], [i, i])
        np.testing.assert_allclose(
            segment[:, 1], [expected["lo"][i], expected["hi"][i]], rtol=1e-10
        )
    assert expected["diff"].max() < 0  # the data: rehearsal lowers every task's share


def test_loss_curves_draw_each_tasks_curve_in_exposure_segments():
    """Each panel's lines, joined, are the task's test-loss curve per condition over epochs
    1..E: one segment per exposure, [start − 1, stop) epochs (joined to the previous one),
    in the colour of the task then training and the condition's line style; the grey boxes
    are the epochs the panel's task trains."""
    replication = _metrics_json()["replications"][1]
    fig = plots.loss_curves(replication, TASKS)
    schedule = [(e["task"], e["epochs"]) for e in replication["schedule"]]
    stops = np.cumsum([epochs for _, epochs in schedule])
    starts = stops - [epochs for _, epochs in schedule]
    colours = plots.task_colours(TASKS)
    assert len(fig.axes) == len(TASKS)
    for j, (task, ax) in enumerate(zip(TASKS, fig.axes, strict=True)):
        assert ax.get_title(loc="left") == task
        lines = ax.get_lines()
        assert len(lines) == len(CONDITIONS) * len(schedule)
        for c, condition in enumerate(CONDITIONS):
            curve = np.array(replication["test_loss"][condition])[:, j]
            drawn = {}  # epoch -> value over all the condition's segments
            for k, (trained, _) in enumerate(schedule):
                line = lines[c * len(schedule) + k]
                for epoch, value in zip(line.get_xdata(), line.get_ydata(), strict=True):
                    assert drawn.setdefault(int(epoch), value) == value
                lo = max(starts[k] - 1, 0)
                np.testing.assert_array_equal(line.get_xdata(), np.arange(lo, stops[k]) + 1)
                np.testing.assert_array_equal(line.get_ydata(), curve[lo : stops[k]])
                assert mcolors.to_hex(line.get_color()) == colours[trained]
                assert line.get_linestyle() == plots.LINE_STYLES[condition]
            assert sorted(drawn) == list(range(1, len(curve) + 1))  # every epoch, once
            np.testing.assert_array_equal([drawn[e] for e in sorted(drawn)], curve)
        boxes = [p.get_x() for p in ax.patches], [p.get_width() for p in ax.patches]
        trains = [k for k, (trained, _) in enumerate(schedule) if trained == task]
        np.testing.assert_allclose(boxes[0], starts[trains] + 0.5)
        np.testing.assert_allclose(boxes[1], stops[trains] - starts[trains])
