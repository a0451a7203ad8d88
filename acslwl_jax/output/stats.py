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
