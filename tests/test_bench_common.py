"""`bench.common.median_interval`: the order-statistic interval of a median against the
binomial's closed form, and `interleaved_against_torch`'s rounds with a stand-in torch child."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import common
from bench.common import median_interval


def _coverage(n: int, k: int) -> float:
    """P(x_(k) <= median <= x_(n+1-k)) for a continuous distribution: 1 - 2·P(Bin(n, 1/2) < k)."""
    return 1.0 - 2.0 * sum(math.comb(n, i) for i in range(k)) / 2**n


@pytest.mark.parametrize(
    ("n", "k"),
    [(11, 2), (9, 2), (20, 6), (100, 40)],  # the ranks from a binomial table at 95%
)
def test_the_interval_is_the_largest_k_reaching_95_percent(n: int, k: int) -> None:
    values = list(np.random.default_rng(n).permutation(np.arange(n, dtype=float)))
    low, high, coverage = median_interval(values)
    assert (low, high) == (float(k - 1), float(n - k))  # x_(k), x_(n+1-k) of 0..n-1
    assert coverage == pytest.approx(_coverage(n, k))
    assert coverage >= 0.95 > _coverage(n, k + 1)


def test_five_values_give_min_and_max_below_the_level() -> None:
    low, high, coverage = median_interval([0.9, 1.1, 0.8, 1.0, 1.2])
    assert (low, high) == (0.8, 1.2)
    assert coverage == pytest.approx(1 - 2 / 32)  # 0.9375 < 0.95


def test_covers_the_true_median_as_often_as_it_says() -> None:
    rng = np.random.default_rng(0)
    draws = rng.lognormal(size=(4000, 11))  # true median 1
    hits = [low <= 1.0 <= high for low, high, _ in map(median_interval, draws)]
    _, _, coverage = median_interval(draws[0])
    assert np.mean(hits) == pytest.approx(coverage, abs=0.01)


def test_no_values_is_an_error() -> None:
    with pytest.raises(ValueError, match="at least one"):
        median_interval([])


class _FakeTorch:
    """A `TorchChild` stand-in: each block's seconds per unit from a list, per thread setting."""

    def __init__(self, default: list[float], one: list[float]) -> None:
        self.times = {None: iter(default), 1: iter(one)}

    def block(self, threads: int | None, repeats: int) -> float:
        return next(self.times[threads])


def test_interleaved_ratio_is_the_median_of_rounds_with_its_interval(monkeypatch) -> None:
    jax_seconds = [1.0, 2.0, 1.0, 1.0, 4.0, 1.0, 1.0, 1.0, 2.0, 1.0, 1.0]
    jax_times = iter(jax_seconds)
    monkeypatch.setattr(common, "time_call", lambda fn, repeats, warmup: (0.0, next(jax_times)))
    default = [1.0, 1.0, 3.0, 1.2, 1.0, 1.0, 0.9, 1.1, 1.0, 1.0, 1.3]
    one = [2.0, 1.5, 1.0, 1.1, 2.0, 2.0, 2.0, 2.0, 2.0, 0.8, 2.0]
    timed = common.interleaved_against_torch(lambda: None, _FakeTorch(default, one), rounds=11)
    expected = [min(d, o) / j for d, o, j in zip(default, one, jax_seconds, strict=True)]
    assert timed["ratios"] == pytest.approx(expected)
    assert timed["ratio"] == pytest.approx(float(np.median(expected)))
    low, high, coverage = timed["ratio_interval"]
    assert (low, high) == pytest.approx(tuple(sorted(expected)[1:10:8]))  # 2nd and 10th of 11
    assert coverage == pytest.approx(1 - 2 * 12 / 2048)
    assert timed["torch_default"] == pytest.approx(float(np.median(default)))
