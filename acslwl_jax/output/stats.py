"""Statistics of a batch of seeds: binomial rates with Wilson intervals, paired before/after tests.

One module for every interval and test the engine reports, built on ``scipy.stats`` (no hand-written
interval formulas): Wilson score intervals from ``binomtest(k, n).proportion_ci(method="wilson")``,
paired tests from ``scipy.stats.wilcoxon``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import stats as _st

Z95 = float(_st.norm.ppf(0.975))  # 1.959963984540054
CONFIDENCE = 0.95


def wilson_interval(successes, n, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (nan, nan) when n = 0.

    ``(p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n)`` with ``p = successes / n``, from
    ``scipy.stats.binomtest(successes, n).proportion_ci(method="wilson")``.
    """
    n, k = int(n), int(successes)
    if n <= 0:
        return (math.nan, math.nan)
    ci = _st.binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return (max(0.0, float(ci.low)), min(1.0, float(ci.high)))


def rate(mask) -> dict:
    """Proportion of True in ``mask`` with its Wilson 95 % interval: ``{rate, lo, hi, k, n}``."""
    mask = np.asarray(mask, bool)
    n, k = int(mask.size), int(mask.sum())
    lo, hi = wilson_interval(k, n)
    return {"rate": (k / n) if n else math.nan, "lo": lo, "hi": hi, "k": k, "n": n}


def mean_sem(values) -> tuple[float, float]:
    """Mean and standard error of the mean (nan, nan for no values; sem 0 for one value)."""
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return math.nan, math.nan
    sem = float(v.std(ddof=1) / math.sqrt(v.size)) if v.size > 1 else 0.0
    return float(v.mean()), sem


def mean_interval(values, confidence: float = CONFIDENCE) -> dict:
    """Mean with the normal-approximation interval ``mean -+ z sem``: ``{value, lo, hi, sem, n}``.

    Non-finite values are dropped; nan everywhere for no values.
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    m, sem = mean_sem(v)
    z = float(_st.norm.ppf(0.5 + confidence / 2))
    return {"value": m, "lo": m - z * sem, "hi": m + z * sem, "sem": sem, "n": int(v.size)}


def median_interval(values, confidence: float = CONFIDENCE) -> tuple[float, float, float]:
    """Median and its distribution-free interval from binomial order statistics.

    With the n values sorted, ``[x_(k), x_(n-k+1)]`` where ``k = binom.ppf((1 - confidence) / 2,
    n, 1/2)`` (at least 1): coverage >= ``confidence`` for any continuous distribution.
    Returns ``(median, lo, hi)``; nan for no values.
    """
    v = np.sort(np.asarray(values, dtype=np.float64))
    v = v[np.isfinite(v)]
    n = v.size
    if n == 0:
        return math.nan, math.nan, math.nan
    k = max(int(_st.binom.ppf((1 - confidence) / 2, n, 0.5)), 1)
    return float(np.median(v)), float(v[k - 1]), float(v[n - k])


def paired_test(before, after, confidence: float = CONFIDENCE) -> dict:
    """Paired before/after comparison of one per-seed statistic (SPEC §7).

    Pairs where either value is not finite are dropped. Returns ``{n, median_diff, lo, hi,
    mean_diff, p_less, p_greater}``: the median of ``after - before`` with its order-statistic
    interval (:func:`median_interval`), the mean difference, and the one-sided p-values of the
    Wilcoxon signed-rank test (``scipy.stats.wilcoxon``, zero differences dropped: ``zero_method=
    "wilcox"``) for "after < before" and "after > before". With no non-zero difference both
    p-values are 1 (no evidence either way); with no pair every number is nan.
    """
    b = np.asarray(before, dtype=np.float64)
    a = np.asarray(after, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    n = int(d.size)
    med, lo, hi = median_interval(d, confidence)
    out = {"n": n, "median_diff": med, "lo": lo, "hi": hi,
           "mean_diff": float(d.mean()) if n else math.nan, "p_less": math.nan, "p_greater": math.nan}
    if n == 0:
        return out
    if not np.any(d != 0):
        out.update(p_less=1.0, p_greater=1.0)
        return out
    out["p_less"] = float(_st.wilcoxon(d, zero_method="wilcox", alternative="less").pvalue)
    out["p_greater"] = float(_st.wilcoxon(d, zero_method="wilcox", alternative="greater").pvalue)
    return out
