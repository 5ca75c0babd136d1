"""Rates and intervals of rsajax.evaluation.stats against closed forms, hand values and scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rsajax.evaluation import stats


def test_normal_quantile_95():
    assert stats.normal_quantile(0.95) == pytest.approx(1.959963984540054, abs=1e-12)


@pytest.mark.parametrize(
    ("k", "n", "low", "high"),
    [
        # Hand-computed from the Wilson formula with z = 1.959964 (see the docstring):
        # k=0, n=10: centre = (z^2/20)/(1+z^2/10) = 0.1610, half = 0.1610 -> [0, 0.2775].
        (0, 10, 0.0, 0.27753),
        # k=5, n=10: centre 0.5, half = z/(1.38415) * sqrt(0.025 + 0.009604) = 0.26338.
        (5, 10, 0.23659, 0.76341),
        # k=500, n=1000 (the spec's "standard error about 0.016" case).
        (500, 1000, 0.46907, 0.53093),
        (1000, 1000, 0.99617, 1.0),
    ],
)
def test_wilson_hand_values(k, n, low, high):
    lo, hi = stats.wilson_interval(k, n)
    assert lo == pytest.approx(low, abs=2e-5)
    assert hi == pytest.approx(high, abs=2e-5)


def test_wilson_matches_closed_form_everywhere():
    z = 1.959963984540054
    for n in (1, 7, 100, 1000):
        for k in range(0, n + 1, max(1, n // 13)):
            p = k / n
            centre = (p + z * z / (2 * n)) / (1 + z * z / n)
            half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
            lo, hi = stats.wilson_interval(k, n)
            assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12)
            assert hi == pytest.approx(min(1.0, centre + half), abs=1e-12)
            assert lo <= p <= hi


def test_intervals_against_scipy():
    scipy_stats = pytest.importorskip("scipy.stats")
    for k, n in [(0, 1000), (3, 1000), (389, 1000), (996, 1000), (1000, 1000), (2, 7)]:
        res = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
        lo, hi = stats.wilson_interval(k, n)
        assert (lo, hi) == pytest.approx((res.low, res.high), abs=1e-9)
        res = scipy_stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="exact")
        lo, hi = stats.clopper_pearson_interval(k, n)
        assert (lo, hi) == pytest.approx((res.low, res.high), abs=1e-9)


def test_clopper_pearson_closed_form_at_zero():
    # k = 0: the upper bound solves (1-p)^n = alpha/2, i.e. p = 1 - 0.025^(1/n).
    lo, hi = stats.clopper_pearson_interval(0, 50)
    assert lo == 0.0
    assert hi == pytest.approx(1 - 0.025 ** (1 / 50), abs=1e-12)
    # and symmetrically at k = n.
    lo, hi = stats.clopper_pearson_interval(50, 50)
    assert hi == 1.0
    assert lo == pytest.approx(0.025 ** (1 / 50), abs=1e-12)


def test_clopper_pearson_contains_wilson_at_moderate_n():
    # The exact interval is the conservative one: wider than Wilson at p = 0.5.
    w = stats.wilson_interval(50, 100)
    cp = stats.clopper_pearson_interval(50, 100)
    assert cp[0] < w[0] and cp[1] > w[1]


def test_rate_standard_error():
    assert stats.rate_standard_error(500, 1000) == pytest.approx(math.sqrt(0.25 / 1000))
    assert stats.rate_standard_error(500, 1000) == pytest.approx(0.0158, abs=1e-4)


def test_mean_and_standard_error_against_numpy():
    values = np.array([1.0, 4.0, -2.0, 7.5, 0.25])
    mean, se = stats.mean_and_standard_error(values)
    assert mean == pytest.approx(values.mean())
    assert se == pytest.approx(np.std(values, ddof=1) / np.sqrt(5))
    mean, se = stats.mean_and_standard_error([3.0])
    assert mean == 3.0 and math.isnan(se)


@pytest.mark.parametrize(("k", "n"), [(-1, 10), (11, 10), (0, 0)])
def test_bad_counts_refused(k, n):
    with pytest.raises(ValueError):
        stats.wilson_interval(k, n)
    with pytest.raises(ValueError):
        stats.clopper_pearson_interval(k, n)


def test_bad_values_refused():
    with pytest.raises(ValueError, match="non-finite"):
        stats.mean_and_standard_error([1.0, float("nan")])
    with pytest.raises(ValueError, match="0/1"):
        stats.rate_summary([0, 1, 2])
    with pytest.raises(ValueError, match="confidence"):
        stats.wilson_interval(1, 2, confidence=1.5)


class _Outcomes:
    """Stands for an EvalResult with known per-episode outcomes."""

    def __init__(self):
        # 10 episodes: 4 successes, 3 crashes, 2 timeouts, 1 with no flag.
        self.success = np.array([1, 1, 1, 1, 0, 0, 0, 0, 0, 0], bool)
        self.crash = np.array([0, 0, 0, 0, 1, 1, 1, 0, 0, 0], bool)
        self.timeout = np.array([0, 0, 0, 0, 0, 0, 0, 1, 1, 0], bool)
        self.goal_return = np.arange(10, dtype=np.float32)
        self.length = np.full(10, 7, np.int32)
        self.residual_norm = np.full(10, 0.5, np.float32)


def test_summarize_counts_and_keys():
    summary = stats.summarize(_Outcomes())
    assert summary["episodes"] == 10
    assert summary["success_rate"] == pytest.approx(0.4)
    assert summary["crash_rate"] == pytest.approx(0.3)
    assert summary["timeout_rate"] == pytest.approx(0.2)
    assert summary["other_rate"] == pytest.approx(0.1)
    assert summary["mean_return"] == pytest.approx(4.5)
    assert summary["return_se"] == pytest.approx(np.std(np.arange(10), ddof=1) / np.sqrt(10))
    assert summary["mean_length"] == 7 and summary["length_se"] == 0
    assert summary["mean_residual_norm"] == pytest.approx(0.5)
    assert summary["intervals"]["success_rate"]["wilson"] == pytest.approx(
        list(stats.wilson_interval(4, 10))
    )
    lo, hi = summary["intervals"]["mean_return"]["normal"]
    assert (lo + hi) / 2 == pytest.approx(4.5)
    assert (hi - lo) / 2 == pytest.approx(1.959964 * summary["return_se"], rel=1e-5)
