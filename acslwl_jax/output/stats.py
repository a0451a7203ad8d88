"""Statistics of a batch of seeds: binomial rates with Wilson intervals, paired before/after tests,
and the two-sample comparisons of :mod:`acslwl_jax.output.compare`.

One module for every interval and test the engine reports, built on ``scipy.stats`` and
``statsmodels`` (no hand-written interval formulas): Wilson score intervals from
``binomtest(k, n).proportion_ci(method="wilson")``, mean intervals from ``scipy.stats.t.interval``,
median intervals from binomial order statistics (``scipy.stats.binom``), paired tests from
``scipy.stats.wilcoxon``, the difference of two proportions with Newcombe's hybrid score interval
(``statsmodels.stats.proportion.confint_proportions_2indep(method="newcomb")``) and Fisher's exact
test (``scipy.stats.fisher_exact``), the difference of two means with Welch's interval and test
(``statsmodels.stats.weightstats.CompareMeans``, ``usevar="unequal"``), and Holm's step-down
correction (``statsmodels.stats.multitest.multipletests(method="holm")``).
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
    """Mean with its Student-t interval ``mean -+ t_{n-1} sem``: ``{value, lo, hi, sem, n}``.

    The interval is ``scipy.stats.t.interval(confidence, n - 1, loc=mean, scale=sem)``. Non-finite
    values are dropped; nan everywhere for no values; one value has no interval (``lo = hi = nan``);
    values that are all equal give the degenerate ``lo = hi = mean`` (a verdict on it is undetermined,
    SPEC §7).
    """
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    m, sem = mean_sem(v)
    n = int(v.size)
    if n < 2:
        lo = hi = math.nan
    elif sem == 0.0:
        lo = hi = m
    else:
        lo, hi = (float(x) for x in _st.t.interval(confidence, n - 1, loc=m, scale=sem))
    return {"value": m, "lo": lo, "hi": hi, "sem": sem, "n": n}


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


def paired_differences(before, after, tie_tol: float = 0.0) -> np.ndarray:
    """``after - before`` over the pairs where both are finite, with ``|difference| < tie_tol`` set to 0
    (float round-off counts as a tie, SPEC §7). float[n]."""
    b = np.asarray(before, dtype=np.float64)
    a = np.asarray(after, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    d = a[ok] - b[ok]
    return np.where(np.abs(d) < tie_tol, 0.0, d)


def paired_test(before, after, confidence: float = CONFIDENCE, tie_tol: float = 0.0) -> dict:
    """Paired before/after comparison of one per-seed statistic (SPEC §7).

    Pairs where either value is not finite are dropped; differences ``|after - before| < tie_tol``
    are ties (0: float round-off, :func:`paired_differences`). Returns ``{n, n_ties, median_diff, lo,
    hi, mean_diff, mean_lo, mean_hi, median_degenerate, headline, diff, diff_lo, diff_hi, before_mean,
    after_mean, p_less, p_greater}``:

    * ``median_diff`` with its order-statistic interval ``[lo, hi]`` (:func:`median_interval`) of
      ``after - before``;
    * ``mean_diff`` with its Student-t interval ``[mean_lo, mean_hi]`` (:func:`mean_interval`: the
      point itself when every difference is equal, nan for one pair);
    * ``median_degenerate``: the median's interval has no width (``lo == hi``) although the
      differences are not all equal, as when most seeds do not change (a median of 0 [0, 0] next to a
      mean of 15.4 says only that more than half the seeds tie);
    * the headline a reader needs: ``headline`` is ``"mean"`` when the median is degenerate, else
      ``"median"``, and ``diff``, ``diff_lo``, ``diff_hi`` are that statistic and its interval;
    * ``n_ties`` (differences that are 0 after ``tie_tol``), ``before_mean`` and ``after_mean`` over the
      pairs;
    * the one-sided p-values of the Wilcoxon signed-rank test (``scipy.stats.wilcoxon``, zero
      differences dropped: ``zero_method="wilcox"``) for "after < before" and "after > before". With
      no non-zero difference both p-values are 1 (no evidence either way).

    With no pair every number is nan.
    """
    b = np.asarray(before, dtype=np.float64)
    a = np.asarray(after, dtype=np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    d = paired_differences(b, a, tie_tol)
    n = int(d.size)
    med, lo, hi = median_interval(d, confidence)
    mean = mean_interval(d, confidence)
    mean_lo, mean_hi = mean["lo"], mean["hi"]
    degenerate = bool(n > 1 and lo == hi and np.ptp(d) > 0)
    head = ("mean", mean["value"], mean_lo, mean_hi) if degenerate else ("median", med, lo, hi)
    out = {"n": n, "n_ties": int(np.count_nonzero(d == 0)), "median_diff": med, "lo": lo, "hi": hi,
           "mean_diff": mean["value"], "mean_lo": mean_lo, "mean_hi": mean_hi, "median_degenerate": degenerate,
           "headline": head[0], "diff": head[1], "diff_lo": head[2], "diff_hi": head[3],
           "before_mean": float(b[ok].mean()) if n else math.nan,
           "after_mean": float(a[ok].mean()) if n else math.nan, "p_less": math.nan, "p_greater": math.nan}
    if n == 0:
        return out
    if not np.any(d != 0):
        out.update(p_less=1.0, p_greater=1.0)
        return out
    out["p_less"] = float(_st.wilcoxon(d, zero_method="wilcox", alternative="less").pvalue)
    out["p_greater"] = float(_st.wilcoxon(d, zero_method="wilcox", alternative="greater").pvalue)
    return out


# ----------------------------------------------------------------------------------------------
# Two independent samples (two runs, two configurations)


def two_proportions(k_a: int, n_a: int, k_b: int, n_b: int, confidence: float = CONFIDENCE) -> dict:
    """Difference of two independent binomial proportions, ``p_b - p_a``.

    Interval: Newcombe's hybrid score interval (his method 10, from the two Wilson intervals;
    ``statsmodels.stats.proportion.confint_proportions_2indep(method="newcomb")``). Test: Fisher's
    exact test of the 2 x 2 table ``[[k_b, n_b - k_b], [k_a, n_a - k_a]]``, two-sided
    (``scipy.stats.fisher_exact``): exact at any n, and 1 when both proportions are 0 or both 1.

    Returns:
      ``{a, b, diff, lo, hi, p, n_a, n_b}``; nan when either sample is empty.
    """
    k_a, n_a, k_b, n_b = int(k_a), int(n_a), int(k_b), int(n_b)
    out = {"a": k_a / n_a if n_a else math.nan, "b": k_b / n_b if n_b else math.nan, "n_a": n_a,
           "n_b": n_b, "diff": math.nan, "lo": math.nan, "hi": math.nan, "p": math.nan}
    if n_a <= 0 or n_b <= 0:
        return out
    from statsmodels.stats.proportion import confint_proportions_2indep

    lo, hi = confint_proportions_2indep(k_b, n_b, k_a, n_a, method="newcomb", compare="diff",
                                        alpha=1 - confidence)
    p = float(_st.fisher_exact([[k_b, n_b - k_b], [k_a, n_a - k_a]]).pvalue)
    out.update(diff=out["b"] - out["a"], lo=max(-1.0, float(lo)), hi=min(1.0, float(hi)), p=min(1.0, p))
    return out


def two_means(values_a, values_b, confidence: float = CONFIDENCE) -> dict:
    """Difference of two independent means, ``mean_b - mean_a``, with Welch's interval and t test
    (unequal variances; ``statsmodels.stats.weightstats.CompareMeans(...).tconfint_diff`` and
    ``.ttest_ind`` with ``usevar="unequal"``). Non-finite values are dropped.

    When neither sample varies the difference is known exactly: the interval is the point, and the
    p-value is 1 for equal means and 0 otherwise. Fewer than two values in a sample: nan.

    Returns:
      ``{a, b, diff, lo, hi, p, n_a, n_b}``.
    """
    va = np.asarray(values_a, np.float64)
    vb = np.asarray(values_b, np.float64)
    va, vb = va[np.isfinite(va)], vb[np.isfinite(vb)]
    out = {"a": float(va.mean()) if va.size else math.nan, "b": float(vb.mean()) if vb.size else math.nan,
           "n_a": int(va.size), "n_b": int(vb.size), "diff": math.nan, "lo": math.nan, "hi": math.nan,
           "p": math.nan}
    if va.size < 2 or vb.size < 2:
        return out
    diff = out["b"] - out["a"]
    out["diff"] = diff
    if np.ptp(va) == 0 and np.ptp(vb) == 0:
        out.update(lo=diff, hi=diff, p=1.0 if diff == 0 else 0.0)
        return out
    from statsmodels.stats.weightstats import CompareMeans, DescrStatsW

    cm = CompareMeans(DescrStatsW(vb), DescrStatsW(va))
    lo, hi = cm.tconfint_diff(alpha=1 - confidence, usevar="unequal")
    _, p, _ = cm.ttest_ind(usevar="unequal")
    out.update(lo=float(lo), hi=float(hi), p=float(p))
    return out


def two_estimates(a: float, a_lo: float, a_hi: float, b: float, b_lo: float, b_hi: float,
                  confidence: float = CONFIDENCE) -> dict:
    """Difference ``b - a`` of two independent estimates known only by their 95 % intervals (a
    claim's statistic): each standard error is the interval's width / (2 z), the difference's is
    their root sum of squares, and the p-value is the two-sided z test of ``b - a = 0``. A normal
    approximation, used where the per-seed values behind the estimates are not at hand. When both
    intervals have no width (a quantised median: lo = hi) there is no standard error to test with:
    the difference is given, its interval and p-value are nan (not "exact").

    Returns:
      ``{a, b, diff, lo, hi, p}`` (nan when an input is missing).
    """
    vals = [a, a_lo, a_hi, b, b_lo, b_hi]
    out = {"a": a, "b": b, "diff": math.nan, "lo": math.nan, "hi": math.nan, "p": math.nan}
    if any(v is None or not math.isfinite(float(v)) for v in vals):
        return out
    z = float(_st.norm.ppf(0.5 + confidence / 2))
    se = math.hypot((a_hi - a_lo) / (2 * Z95), (b_hi - b_lo) / (2 * Z95))
    diff = float(b) - float(a)
    out["diff"] = diff
    if se == 0:
        return out
    out.update(lo=diff - z * se, hi=diff + z * se, p=float(2 * _st.norm.sf(abs(diff) / se)))
    return out


def holm(pvalues) -> np.ndarray:
    """Holm's step-down adjusted p-values of a family of tests (``multipletests(method="holm")``);
    nan entries stay nan and are not counted in the family."""
    p = np.asarray(pvalues, np.float64)
    out = np.full(p.shape, math.nan)
    ok = np.isfinite(p)
    if ok.any():
        from statsmodels.stats.multitest import multipletests

        out[ok] = multipletests(p[ok], method="holm")[1]
    return out
