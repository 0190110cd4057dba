"""Supplementary analysis (wmjax.analysis.supp_stats) and its figures (wmjax.analysis.plots_supp), checked against
hand counts, hand-computed rank correlations and scripted loss tables."""

from __future__ import annotations

import math
import sys

import numpy as np
import pytest

from wmjax.analysis import plots_supp
from wmjax.analysis import supp_stats as analysis
from wmjax.continual.schedule import Exposure, exposure_spans

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _clusters(n_per_class: int, n_classes: int = 4, dim: int = 8, seed: int = 0):
    """Well-separated Gaussian clusters: centres 10 apart on the axes, unit-half spread."""
    rng = np.random.default_rng(seed)
    labels = np.repeat(np.arange(n_classes), n_per_class)
    centres = 10.0 * np.eye(dim)[:n_classes]
    return centres[labels] + 0.5 * rng.normal(size=(len(labels), dim)), labels


# KNN ------------------------------------------------------------------------------------------


def test_knn_recovers_separated_clusters():
    train, train_labels = _clusters(100, seed=0)
    test, test_labels = _clusters(50, seed=1)
    classifier = analysis.fit_knn(train, train_labels, n_neighbors=5)
    predicted = analysis.knn_label(classifier, test)
    assert predicted.shape == (200,) and predicted.dtype == np.int64
    np.testing.assert_array_equal(predicted, test_labels)


def test_knn_holdout_accuracy_on_separable_clusters_is_one():
    latents, labels = _clusters(100, seed=2)
    result = analysis.knn_holdout_accuracy(latents, labels, n_neighbors=5, seed=0)
    assert result["n_scored"] == 100 and result["n_fit"] == 300  # 25 held out per class
    assert result["accuracy"] == 1.0 and result["per_class"] == [1.0] * 4
    assert result["chance"] == pytest.approx(0.25)
    again = analysis.knn_holdout_accuracy(latents, labels, n_neighbors=5, seed=0)
    assert again == result  # a fixed seed: the same split


def test_knn_holdout_accuracy_on_shuffled_labels_is_chance():
    latents, labels = _clusters(250, seed=3)
    shuffled = np.random.default_rng(4).permutation(labels)
    result = analysis.knn_holdout_accuracy(latents, shuffled, n_neighbors=5, seed=1)
    assert result["n_scored"] == 248  # round(0.25 * count) of each class
    # chance is 1/4; 248 scored points give a binomial sd of ~0.027
    assert abs(result["accuracy"] - 0.25) < 0.1
    tiny = analysis.knn_holdout_accuracy(np.zeros((2, 1)), np.array([0, 1]))
    assert tiny["n_scored"] == 0 and math.isnan(tiny["accuracy"])


def test_knn_clips_neighbours_to_the_sample_count():
    classifier = analysis.fit_knn(np.array([[0.0], [1.0], [10.0]]), np.array([0, 0, 1]), 5)
    assert classifier.n_neighbors == 3
    assert analysis.knn_label(classifier, np.zeros((0, 1))).shape == (0,)


def test_missing_dependency_names_the_module(monkeypatch):
    monkeypatch.setitem(sys.modules, "sklearn.neighbors", None)
    with pytest.raises(analysis.MissingAnalysisDeps) as raised:
        analysis.fit_knn(np.zeros((3, 2)), np.zeros(3, int))
    message = str(raised.value)
    assert isinstance(raised.value, RuntimeError)
    assert message.startswith("sklearn.neighbors")
    assert "\n" not in message
    assert message.endswith(
        "the supplementary analysis needs the 'analysis' extra: "
        ".venv/bin/pip install -e '.[analysis]'"
    )


# Proportions ----------------------------------------------------------------------------------


def test_label_proportions_match_a_hand_count():
    proportions = analysis.label_proportions(np.array([0, 0, 2, 2, 2, 3]), 5)
    np.testing.assert_allclose(proportions, [2 / 6, 0, 3 / 6, 1 / 6, 0])
    with pytest.raises(ValueError):
        analysis.label_proportions(np.array([0, 5]), 5)


def test_proportion_table_rows_sum_to_one_and_none_is_nan():
    rng = np.random.default_rng(0)
    labels = [rng.integers(0, 4, size=n) for n in (10, 37, 1)]
    table = analysis.proportion_table([None, *labels], 6)
    assert table.shape == (4, 6)
    assert np.isnan(table[0]).all()
    np.testing.assert_allclose(table[1:].sum(axis=1), 1.0)
    for row, lab in zip(table[1:], labels, strict=True):
        hand = [sum(int(x == c) for x in lab) / len(lab) for c in range(6)]
        np.testing.assert_allclose(row, hand)


# Spearman -------------------------------------------------------------------------------------


def _ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 1..n of distinct values."""
    ranks = np.empty(len(x))
    ranks[np.argsort(x)] = np.arange(1, len(x) + 1)
    return ranks


def test_spearman_matches_a_hand_computed_case():
    x = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    y = np.array([2.0, 1.0, 4.0, 3.0, 5.0])
    result = analysis.spearman(x, y)
    d = _ranks(x) - _ranks(y)
    n = len(x)
    hand = 1 - 6 * np.sum(d**2) / (n * (n**2 - 1))
    assert hand == pytest.approx(0.8)
    assert result["n"] == 5
    assert result["r"] == pytest.approx(hand)
    assert result["r"] == pytest.approx(np.corrcoef(_ranks(x), _ranks(y))[0, 1])
    # two-sided p of the t approximation, t = r sqrt((n - 2) / (1 - r^2)) with n - 2 dof
    from scipy.stats import t as student_t

    t = hand * math.sqrt((n - 2) / (1 - hand**2))
    assert result["p"] == pytest.approx(2 * student_t.sf(abs(t), n - 2))


def test_spearman_p_matches_pearson_on_ranks():
    from scipy.stats import pearsonr

    rng = np.random.default_rng(3)
    x = rng.normal(size=15)
    y = -0.6 * x + rng.normal(size=15)
    result = analysis.spearman(x, y)
    reference = pearsonr(_ranks(x), _ranks(y))
    assert result["r"] == pytest.approx(reference.statistic)
    assert result["p"] == pytest.approx(reference.pvalue)


def test_spearman_monotone_drops_non_finite_and_degenerate_cases():
    x = np.array([0.1, 0.5, 0.7, 2.0, 3.0, np.nan, 4.0])
    y = np.array([np.exp(v) if np.isfinite(v) else 0.0 for v in x])
    y[-1] = np.inf
    result = analysis.spearman(x, y)
    assert result["n"] == 5
    assert result["r"] == pytest.approx(1.0)
    assert analysis.spearman(x, -y)["r"] == pytest.approx(-1.0)
    few = analysis.spearman([1.0, 2.0], [2.0, 1.0])
    assert few["n"] == 2 and math.isnan(few["r"]) and math.isnan(few["p"])
    constant = analysis.spearman([1.0, 2.0, 3.0], [5.0, 5.0, 5.0])
    assert math.isnan(constant["r"])


def test_correlation_ci95_matches_a_hand_computation():
    r, n = -0.58, 15
    # Fisher z with Fieller's variance for Spearman: atanh(r) +- 1.96 sqrt(1.06 / 12)
    z = 0.5 * math.log((1 + r) / (1 - r))
    half = 1.959963984540054 * math.sqrt(1.06 / (n - 3))
    hand = [
        (math.exp(2 * (z - half)) - 1) / (math.exp(2 * (z - half)) + 1),
        (math.exp(2 * (z + half)) - 1) / (math.exp(2 * (z + half)) + 1),
    ]
    ci = analysis.correlation_ci95(r, n)
    assert ci == pytest.approx(hand)
    assert ci[0] == pytest.approx(-0.85, abs=0.01) and ci[1] == pytest.approx(-0.08, abs=0.01)
    assert ci[0] < r < ci[1]
    assert all(math.isnan(v) for v in analysis.correlation_ci95(0.5, 3))
    assert all(math.isnan(v) for v in analysis.correlation_ci95(math.nan, 20))
    assert analysis.correlation_ci95(1.0, 10) == [1.0, 1.0]


def test_spearman_with_ci_says_whether_the_paper_r_is_inside():
    x = np.arange(15.0)
    noise = np.random.default_rng(0).normal(size=15)
    strong = analysis.spearman_with_ci(x, -x + 0.1 * noise, -0.58)
    assert strong["r"] < -0.9 and strong["paper_r_in_ci95"] is False
    assert strong["ci95"] == pytest.approx(analysis.correlation_ci95(strong["r"], 15))
    moderate = analysis.spearman_with_ci(x, -x + 8 * noise, -0.58)
    lo, hi = moderate["ci95"]
    assert moderate["paper_r_in_ci95"] is (lo <= -0.58 <= hi)
    assert analysis.spearman_with_ci([1.0, 2.0], [2.0, 1.0], -0.58)["paper_r_in_ci95"] is None


# Loss increase table --------------------------------------------------------------------------


LOSSES = np.array(
    [
        [1.0, 5.0, 6.0],  # after iteration 0 (trains task 0)
        [1.5, -2.0, 6.0],  # after iteration 1 (trains task 1)
        [1.2, -1.5, 3.0],  # after iteration 2 (trains task 2)
    ]
)


def test_loss_increase_table_scripted_three_iterations():
    proportions = np.array([[np.nan] * 3, [1.0, 0.0, 0.0], [0.7, 0.3, 0.0]])
    table = analysis.loss_increase_table(LOSSES, proportions, [0, 1, 2])
    # iteration 1 rehearses task 0; iteration 2 rehearses tasks 0 and 1
    np.testing.assert_array_equal(table["iteration"], [1, 2, 2])
    np.testing.assert_array_equal(table["task"], [0, 0, 1])
    np.testing.assert_allclose(table["share"], [1.0, 0.7, 0.3])
    np.testing.assert_allclose(table["loss_increase"], [0.5, -0.3, 0.5])
    # relative to |the task's loss after its own training|: task 0 after iteration 0 (1.0),
    # task 1 after iteration 1 (-2.0): 0.5 / 1.0, -0.3 / 1.0, 0.5 / |-2.0|
    np.testing.assert_allclose(table["task_minimum"], [1.0, 1.0, -2.0])
    np.testing.assert_allclose(table["percent_increase"], [50.0, -30.0, 25.0])


def test_loss_increase_table_maps_tasks_to_classes_and_skips_the_task_in_training():
    proportions = np.full((3, 5), np.nan)
    proportions[1] = [0.0, 0.0, 0.0, 1.0, 0.0]
    proportions[2] = [0.1, 0.0, 0.0, 0.6, 0.3]
    # tasks 0 and 1 are KNN classes 3 and 4; task 0 comes back in iteration 2
    table = analysis.loss_increase_table(LOSSES, proportions, [0, 1, 0], label_of_task=[3, 4, 0])
    np.testing.assert_array_equal(table["iteration"], [1, 2])
    np.testing.assert_array_equal(table["task"], [0, 1])
    np.testing.assert_allclose(table["share"], [1.0, 0.3])
    np.testing.assert_allclose(table["loss_increase"], [0.5, 0.5])


def test_normalised_increase_on_a_hand_made_table():
    # four tasks of different scales in sequence; the paper divides each task's increase by
    # its loss after its own training ("the minimum loss achieved for each respective task")
    losses = np.array(
        [
            [2.0, 50.0, 9.0, 9.0],  # iteration 0 trains task 0
            [3.0, 10.0, 9.0, 9.0],  # iteration 1 trains task 1
            [4.0, 15.0, -0.5, 9.0],  # iteration 2 trains task 2 (a negative loss)
            [3.0, 30.0, -0.25, 0.0],  # iteration 3 trains task 3
        ]
    )
    proportions = np.full((4, 4), np.nan)
    proportions[1:] = [[1.0, 0, 0, 0], [0.5, 0.5, 0, 0], [0.2, 0.3, 0.5, 0]]
    table = analysis.loss_increase_table(losses, proportions, [0, 1, 2, 3])
    np.testing.assert_array_equal(table["iteration"], [1, 2, 2, 3, 3, 3])
    np.testing.assert_array_equal(table["task"], [0, 0, 1, 0, 1, 2])
    np.testing.assert_allclose(table["loss_increase"], [1.0, 1.0, 5.0, -1.0, 15.0, 0.25])
    np.testing.assert_allclose(table["task_minimum"], [2.0, 2.0, 10.0, 2.0, 10.0, -0.5])
    hand = [100 * 1 / 2, 100 * 1 / 2, 100 * 5 / 10, 100 * -1 / 2, 100 * 15 / 10, 100 * 0.25 / 0.5]
    np.testing.assert_allclose(table["percent_increase"], hand)
    np.testing.assert_allclose(analysis.task_minimum_losses(losses, [0, 1, 2, 3]), [2, 10, -0.5, 0])
    # a minimum of 0 has no scale: NaN, as in percent_from_min
    zero = losses.copy()
    zero[0, 0] = 0.0
    table = analysis.loss_increase_table(zero, proportions, [0, 1, 2, 3])
    assert np.isnan(table["percent_increase"][[0, 1, 3]]).all()


def test_rise_after_training_by_hand():
    losses = np.array([[2.0, 9.0], [3.0, -4.0], [2.5, -3.0]])
    rise = analysis.rise_after_training(losses, [0, 1, 0])
    # (iteration 1, task 0), (iteration 2, task 0), (iteration 2, task 1)
    np.testing.assert_array_equal(rise["iteration"], [1, 2, 2])
    np.testing.assert_array_equal(rise["task"], [0, 0, 1])
    np.testing.assert_allclose(rise["percent_rise"], [50.0, 25.0, 25.0])


def test_loss_increase_table_rejects_proportions_without_the_iteration_zero_row():
    with pytest.raises(ValueError, match="one row per iteration"):
        analysis.loss_increase_table(LOSSES, np.ones((2, 3)) / 3, [0, 1, 2])


# Loss after each task -------------------------------------------------------------------------


def test_percent_from_min_with_a_negative_minimum():
    curve = np.array([-2.0, -1.0, -2.5, 0.5, np.nan])
    # min = -2.5: 100 * (v + 2.5) / 2.5
    np.testing.assert_allclose(
        analysis.percent_from_min(curve), [20.0, 60.0, 0.0, 120.0, np.nan], equal_nan=True
    )
    np.testing.assert_allclose(analysis.percent_from_min(np.array([2.0, 3.0])), [0.0, 50.0])
    assert np.isnan(analysis.percent_from_min(np.array([0.0, 1.0]))).all()


def test_losses_after_each_task_picks_the_last_epoch_of_each_exposure():
    curves = np.arange(30, dtype=float).reshape(10, 3)
    spans = exposure_spans([Exposure("a", 3), Exposure("b", 5), Exposure("c", 2)])
    after = analysis.losses_after_each_task(curves, [stop - 1 for _, _, stop in spans])
    np.testing.assert_array_equal(after, curves[[2, 7, 9]])
    with pytest.raises(ValueError):
        analysis.losses_after_each_task(curves, [10])


# UMAP -----------------------------------------------------------------------------------------


def test_umap_is_finite_and_reproducible():
    pytest.importorskip("umap")
    latents, _ = _clusters(50)
    from wmjax.analysis.umap_cache import umap_dispatchers

    before = {(m, n) for m, n, d in umap_dispatchers() if d.overloads}
    reducer, embedding = analysis.umap_embed(latents, seed=0)
    # what the fit compiled (not what umap's import compiled eagerly) is cached on disk, so the
    # next process loads it instead of compiling it again
    compiled = {(m, n): d for m, n, d in umap_dispatchers() if d.overloads and (m, n) not in before}
    assert compiled and all(d.stats.cache_path for d in compiled.values()), [
        k for k, d in compiled.items() if not d.stats.cache_path
    ]
    _, again = analysis.umap_embed(latents, seed=0)
    assert embedding.shape == (200, 2) and np.isfinite(embedding).all()
    np.testing.assert_allclose(embedding, again)
    projected = analysis.umap_project(reducer, latents[:7] + 0.01)
    assert projected.shape == (7, 2) and np.isfinite(projected).all()
    _, tiny = analysis.umap_embed(latents[:6], seed=0)  # n_neighbors 15 clipped to 5
    assert tiny.shape == (6, 2) and np.isfinite(tiny).all()


# Figures --------------------------------------------------------------------------------------


GAMES = ["riverraid", "tutankham", "crazy_climber"]


def _assert_png(path):
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == PNG_MAGIC
    assert not [p.name for p in path.parent.iterdir() if ".tmp" in p.name]


def test_label_heatmap_writes_a_png(tmp_path):
    proportions = np.array([[1.0, 0.0, 0.0], [0.6, 0.398, 0.002]])
    plots_supp.label_heatmap(proportions, GAMES, tmp_path / "heatmap.png", trained_tasks=GAMES[1:])
    _assert_png(tmp_path / "heatmap.png")


def test_umap_figure_writes_a_png(tmp_path):
    rng = np.random.default_rng(0)
    test = rng.normal(size=(30, 2))
    labels = np.repeat(np.arange(3), 10)
    pseudo = [rng.normal(size=(5, 2)), rng.normal(size=(4, 2)), rng.normal(size=(6, 2))]
    plots_supp.umap_figure(test, labels, GAMES, pseudo, tmp_path / "umap.png")
    _assert_png(tmp_path / "umap.png")
    pseudo_labels = [rng.integers(0, 3, size=len(p)) for p in pseudo]
    plots_supp.umap_figure(
        test, labels, GAMES, pseudo, tmp_path / "umap_labelled.png", pseudo_labels=pseudo_labels
    )
    _assert_png(tmp_path / "umap_labelled.png")


def test_loss_increase_scatter_writes_a_png(tmp_path):
    proportions = np.array([[np.nan] * 3, [1.0, 0.0, 0.0], [0.7, 0.3, 0.0]])
    table = analysis.loss_increase_table(LOSSES, proportions, [0, 1, 2])
    result = analysis.spearman(table["share"], table["loss_increase"])
    plots_supp.loss_increase_scatter(table, result, GAMES, tmp_path / "scatter.png")
    _assert_png(tmp_path / "scatter.png")


def test_loss_after_each_task_writes_a_png(tmp_path):
    with_ = np.array([[1.0, 5.0, 6.0], [1.1, 2.0, 6.0], [1.2, 2.1, 3.0]])
    without = np.array([[1.0, 5.0, 6.0], [3.0, 2.0, 6.0], [4.0, 5.0, 3.0]])
    plots_supp.loss_after_each_task(with_, without, GAMES, [0, 1, 2], tmp_path / "after.png")
    _assert_png(tmp_path / "after.png")


def test_task_panels_writes_a_png(tmp_path):
    spans = exposure_spans([Exposure("riverraid", 2), Exposure("tutankham", 3)])
    spans.append((2, 5, 7))  # an index also names a game
    rng = np.random.default_rng(0)
    with_, without = rng.random((7, 3)), rng.random((7, 3))
    plots_supp.task_panels(with_, without, GAMES, spans, tmp_path / "panels.png", columns=2)
    _assert_png(tmp_path / "panels.png")


# Supplement 1 over replications, and the labeller scored by rollout -------------------------


def test_pooled_correlation_is_fisher_z_over_replications():
    """The pooled r is tanh of the mean atanh(r_i); its CI a Student-t CI of the z_i over the
    replications (scipy's t quantile, recomputed by hand), and p the one-sample t test."""
    from scipy import stats

    rs = [-0.6, -0.2, -0.45, -0.7]
    z = np.arctanh(rs)
    half = stats.t.ppf(0.975, 3) * z.std(ddof=1) / 2.0
    pooled = analysis.pooled_correlation(rs)
    assert pooled["n"] == 4 and pooled["r"] == pytest.approx(math.tanh(z.mean()))
    np.testing.assert_allclose(pooled["ci95"], np.tanh([z.mean() - half, z.mean() + half]))
    assert pooled["p"] == pytest.approx(stats.ttest_1samp(z, 0.0).pvalue)
    one = analysis.pooled_correlation([0.3, math.nan])  # one finite replication
    assert one["n"] == 1 and one["r"] == pytest.approx(0.3) and math.isnan(one["ci95"][0])


def test_percent_from_initial_is_the_papers_normalisation():
    np.testing.assert_allclose(
        analysis.percent_from_initial(np.array([2.0, 3.0, 1.0])), [0.0, 50.0, -50.0]
    )
    np.testing.assert_allclose(
        analysis.percent_from_initial(np.array([-2.0, -1.0])), [0.0, 50.0]
    )  # |initial| keeps the sign right for a negative loss
    assert np.isnan(analysis.percent_from_initial(np.array([0.0, 1.0]))).all()


def test_knn_holdout_by_rollout_keeps_a_rollout_on_one_side_and_scores_what_it_is_given():
    """Rollouts of near-identical frames: split by frame, a held-out frame's twin is in the fit
    (accuracy 1 on shuffled rollout labels); split by rollout, it is not (chance). Scoring
    other points than the fitted ones (sampled z) is honoured."""
    rng = np.random.default_rng(0)
    n_rollouts, frames = 40, 10
    centres = rng.normal(size=(n_rollouts, 8)) * 5
    rollout = np.repeat(np.arange(n_rollouts), frames)
    latents = centres[rollout] + 0.01 * rng.normal(size=(len(rollout), 8))
    labels = rng.permutation(np.repeat(np.arange(4), n_rollouts // 4))[rollout]
    by_frame = analysis.knn_holdout_accuracy(latents, labels, n_neighbors=3, seed=0)
    by_rollout = analysis.knn_holdout_accuracy(
        latents, labels, n_neighbors=3, seed=0, groups=rollout
    )
    assert by_frame["accuracy"] == 1.0
    assert by_rollout["accuracy"] < 0.6 and by_rollout["n_scored"] % frames == 0
    # every held-out point scored as one and the same vector gets one label: its accuracy is
    # that class's share of the held-out points, 2 rollouts of each class's 10 (0.25)
    constant = np.broadcast_to(rng.normal(size=8), latents.shape)
    same = analysis.knn_holdout_accuracy(
        latents, labels, n_neighbors=3, seed=0, groups=rollout, scored=constant
    )
    assert same["n_scored"] == 8 * frames and same["accuracy"] == pytest.approx(0.25)
