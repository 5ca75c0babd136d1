"""Rates, confidence intervals and standard errors for scored episodes.

The functions here run on the host after the jitted rollout and give the numbers the
tables print. The intervals are scipy's (`scipy.stats.binomtest(k, n).proportion_ci`).

- `wilson_interval(k, n)`: the Wilson score interval of a binomial rate, the default
  interval of the reports (good coverage near 0 and 1, where Tables I and II have rates
  such as 0.003).
- `clopper_pearson_interval(k, n)`: the exact (conservative) interval.
- `mean_and_standard_error(values)`: the sample mean and its standard error (ddof 1).
- `summarize(result)`: the dictionary `python -m rsajax.evaluate --json` writes.
"""

from __future__ import annotations

import math
from statistics import NormalDist
from typing import Any

import numpy as np
from scipy.stats import binomtest

__all__ = [
    "normal_quantile",
    "wilson_interval",
    "clopper_pearson_interval",
    "rate_standard_error",
    "mean_and_standard_error",
    "rate_summary",
    "summarize",
]


def normal_quantile(confidence: float) -> float:
    """The two-sided standard-normal quantile z, e.g. 1.95996 for confidence 0.95."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return NormalDist().inv_cdf(0.5 + confidence / 2.0)


def _check_counts(successes: int, trials: int) -> None:
    if trials <= 0:
        raise ValueError(f"need at least one trial, got trials={trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")


def _proportion_ci(
    successes: int, trials: int, confidence: float, method: str
) -> tuple[float, float]:

    _check_counts(successes, trials)
    ci = binomtest(int(successes), int(trials)).proportion_ci(confidence, method=method)
    # at k = 0 or k = n the bound is exactly 0 or 1; rounding must not move it
    low = 0.0 if successes == 0 else max(0.0, float(ci.low))
    high = 1.0 if successes == trials else min(1.0, float(ci.high))
    return low, high


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion k/n:
    centre = (p + z^2/(2n)) / (1 + z^2/n), half = z / (1 + z^2/n) sqrt(p(1-p)/n + z^2/(4n^2))."""
    return _proportion_ci(successes, trials, confidence, "wilson")


def clopper_pearson_interval(
    successes: int, trials: int, confidence: float = 0.95
) -> tuple[float, float]:
    """Exact binomial interval: the p where a tail of the observed count has mass alpha/2
    (0 below when k = 0, 1 above when k = n), i.e. Beta(alpha/2; k, n-k+1) and
    Beta(1-alpha/2; k+1, n-k)."""
    return _proportion_ci(successes, trials, confidence, "exact")


def rate_standard_error(successes: int, trials: int) -> float:
    """sqrt(p(1-p)/n): the usual standard error of a rate (0.016 at p = 0.5, n = 1000)."""
    _check_counts(successes, trials)
    p = successes / trials
    return math.sqrt(p * (1.0 - p) / trials)


def mean_and_standard_error(values: Any) -> tuple[float, float]:
    """Sample mean and its standard error std(ddof=1)/sqrt(n); the error is nan for n = 1."""
    array = np.asarray(values, dtype=np.float64).reshape(-1)
    if array.size == 0:
        raise ValueError("need at least one value")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"values hold {int((~np.isfinite(array)).sum())} non-finite entries")
    mean = float(array.mean())
    if array.size == 1:
        return mean, math.nan
    return mean, float(array.std(ddof=1) / math.sqrt(array.size))


def rate_summary(flags: Any, confidence: float = 0.95) -> dict[str, Any]:
    """Rate of 0/1 flags with Wilson and Clopper-Pearson intervals and standard error."""
    array = np.asarray(flags).reshape(-1)
    if array.size == 0:
        raise ValueError("need at least one flag")
    if not np.all((array == 0) | (array == 1)):
        raise ValueError("flags must be 0/1 (or booleans)")
    k, n = int(array.sum()), int(array.size)
    return {
        "rate": k / n,
        "count": k,
        "wilson": list(wilson_interval(k, n, confidence)),
        "clopper_pearson": list(clopper_pearson_interval(k, n, confidence)),
        "se": rate_standard_error(k, n),
    }


def summarize(result: Any, confidence: float = 0.95) -> dict[str, Any]:
    """The scores of an `EvalResult` (or anything with its per-episode fields).

    Keys: success_rate, crash_rate, timeout_rate, other_rate (ended with neither flag,
    e.g. came to rest off the pad), mean_return, return_se, mean_length, length_se,
    mean_residual_norm, episodes, confidence, and `intervals`: for each rate its Wilson
    and Clopper-Pearson intervals and standard error, for the return and length
    mean +- z * se.
    """
    success = np.asarray(result.success).astype(bool)
    crash = np.asarray(result.crash).astype(bool)
    timeout = np.asarray(result.timeout).astype(bool)
    other = ~(success | crash | timeout)
    episodes = int(success.size)
    z = normal_quantile(confidence)
    mean_return, return_se = mean_and_standard_error(result.goal_return)
    mean_length, length_se = mean_and_standard_error(result.length)
    mean_residual, residual_se = mean_and_standard_error(result.residual_norm)
    rates = {
        "success": rate_summary(success, confidence),
        "crash": rate_summary(crash, confidence),
        "timeout": rate_summary(timeout, confidence),
        "other": rate_summary(other, confidence),
    }
    intervals: dict[str, Any] = {}
    for name, summary in rates.items():
        intervals[f"{name}_rate"] = {
            "wilson": summary["wilson"],
            "clopper_pearson": summary["clopper_pearson"],
            "se": summary["se"],
        }
    for name, (mean, se) in {
        "mean_return": (mean_return, return_se),
        "mean_length": (mean_length, length_se),
        "mean_residual_norm": (mean_residual, residual_se),
    }.items():
        half = z * se if math.isfinite(se) else math.nan
        intervals[name] = {"normal": [mean - half, mean + half], "se": se}
    return {
        "episodes": episodes,
        "confidence": confidence,
        "success_rate": rates["success"]["rate"],
        "crash_rate": rates["crash"]["rate"],
        "timeout_rate": rates["timeout"]["rate"],
        "other_rate": rates["other"]["rate"],
        "mean_return": mean_return,
        "return_se": return_se,
        "mean_length": mean_length,
        "length_se": length_se,
        "mean_residual_norm": mean_residual,
        "intervals": intervals,
    }
