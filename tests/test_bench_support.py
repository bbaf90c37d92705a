"""The benchmarks' shared timing helpers (benchmarks/bench_support.py)."""

import os.path as osp
import sys

import pytest

sys.path.insert(0, osp.join(osp.dirname(osp.dirname(osp.abspath(__file__))), "benchmarks"))

from bench_support import interleaved_times_ms, paired_ratio_interval  # noqa: E402


def test_paired_ratio_interval_is_the_median_of_per_round_ratios_and_reproducible():
    den = [10.0, 20.0, 10.0, 40.0, 10.0]
    num = [11.0, 24.0, 13.0, 40.0, 12.5]  # ratios 1.1, 1.2, 1.3, 1.0, 1.25
    median, low, high = paired_ratio_interval(num, den)
    assert median == pytest.approx(1.2)
    assert 1.0 <= low <= median <= high <= 1.3
    assert paired_ratio_interval(num, den) == (median, low, high)  # seeded
    # a drift that slows both peers of a round alike leaves the ratio alone
    assert paired_ratio_interval([2 * x for x in num], [2 * x for x in den]) == pytest.approx((median, low, high))
    assert paired_ratio_interval([3.0] * 7, [2.0] * 7) == (1.5, 1.5, 1.5)


def test_paired_ratio_interval_checks_its_inputs():
    with pytest.raises(ValueError, match="same number"):
        paired_ratio_interval([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="same number"):
        paired_ratio_interval([], [])
    with pytest.raises(ValueError, match="level"):
        paired_ratio_interval([1.0], [1.0], level=1.0)


def test_interleaved_times_round_robin():
    calls = []
    times = interleaved_times_ms([lambda: calls.append("a"), lambda: calls.append("b")], warmup=1, repeats=3)
    assert calls == ["a", "b"] * 4
    assert [len(t) for t in times] == [3, 3] and all(t >= 0 for row in times for t in row)
