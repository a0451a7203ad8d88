"""Two configurations side by side: per metric the difference, its 95 % interval and a test.

:func:`compare_samples` compares runs given as :class:`Sample` (a seeds table, the run summary and the
no-fence control; :func:`acslwl_jax.api.compare` builds them from RunResults, run directories or sweep
rows). For each comparison of a sample B with the baseline A, one row per metric:

* **proportions** over seeds (independent samples): detection in epoch 0 and in any epoch, the HV
  added (and the second HV added when both runs have ``em.max_hidden=2``), each related-variable
  set of epoch 0, each final structure set, the target reached per
  epoch, learning stopped (``stop_epoch >= 0``) and the no-fence control's detection. Difference
  ``p_B - p_A`` with Newcombe's hybrid score interval and Fisher's exact test
  (:func:`acslwl_jax.output.stats.two_proportions`);
* **means** over seeds: bumps per epoch (and steps left of the fence per epoch). Difference
  ``mean_B - mean_A`` with Welch's interval and t test (:func:`~acslwl_jax.output.stats.two_means`);
* **claims** (SPEC §7, ``summary["claims"]``): both verdicts, and the difference of the two statistics.
  A claim whose statistic is a share (its measure says Wilson) is compared as a proportion
  (``k = round(statistic * n)``); any other (a paired difference) by the normal approximation from
  the two 95 % intervals (:func:`~acslwl_jax.output.stats.two_estimates`).

``p_holm`` is Holm's step-down correction over every p-value of the table (all metrics of all
comparisons: the family a reader scans; :func:`~acslwl_jax.output.stats.holm`). The seeds of A and B
are different draws (different configurations, or different root seeds), so every test is of two
independent samples; two runs with the same ``experiment.seed`` share their keys, which makes the
tests conservative, not wrong.

:func:`format_comparison` renders the table as text (what ``acslwl-compare`` prints).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import pandas as pd

from acslwl_jax.output import stats

#: The comparison table's columns, in order.
COLUMNS = ("a_label", "b_label", "metric", "kind", "epoch", "a", "a_lo", "a_hi", "b", "b_lo", "b_hi",
           "n_a", "n_b", "diff", "diff_lo", "diff_hi", "test", "p", "p_holm", "verdict_a", "verdict_b")
FISHER = "Fisher exact"
WELCH = "Welch t"
NORMAL = "z (from 95 % CIs)"


class Sample(NamedTuple):
    """One run to compare: its label, seeds table (one row per seed and epoch, ``seeds.parquet``
    columns), its ``summary.json`` (None: no claims) and its no-fence control rows (or None)."""

    label: str
    seeds: pd.DataFrame
    summary: dict | None = None
    control: pd.DataFrame | None = None


def _first(seeds: pd.DataFrame) -> pd.DataFrame:
    return seeds[seeds["epoch"].to_numpy() == seeds["epoch"].min()]


def _per_seed(seeds: pd.DataFrame, column: str) -> np.ndarray:
    """A per-seed column (repeated on every row) once per seed, in seed order."""
    first = _first(seeds)
    return first.sort_values("seed", kind="stable")[column].to_numpy()


def _proportion_row(metric: str, mask_a, mask_b, epoch=None) -> dict:
    ma, mb = np.asarray(mask_a, bool), np.asarray(mask_b, bool)
    r = stats.two_proportions(int(ma.sum()), ma.size, int(mb.sum()), mb.size)
    lo_a, hi_a = stats.wilson_interval(int(ma.sum()), ma.size)
    lo_b, hi_b = stats.wilson_interval(int(mb.sum()), mb.size)
    return {"metric": metric, "kind": "proportion", "epoch": epoch, "a": r["a"], "a_lo": lo_a, "a_hi": hi_a,
            "b": r["b"], "b_lo": lo_b, "b_hi": hi_b, "n_a": r["n_a"], "n_b": r["n_b"], "diff": r["diff"],
            "diff_lo": r["lo"], "diff_hi": r["hi"], "test": FISHER, "p": r["p"]}


def _mean_row(metric: str, values_a, values_b, epoch=None) -> dict:
    r = stats.two_means(values_a, values_b)
    ia, ib = stats.mean_interval(values_a), stats.mean_interval(values_b)
    return {"metric": metric, "kind": "mean", "epoch": epoch, "a": r["a"], "a_lo": ia["lo"], "a_hi": ia["hi"],
            "b": r["b"], "b_lo": ib["lo"], "b_hi": ib["hi"], "n_a": r["n_a"], "n_b": r["n_b"], "diff": r["diff"],
            "diff_lo": r["lo"], "diff_hi": r["hi"], "test": WELCH, "p": r["p"]}


def _claim_rows(a: Sample, b: Sample) -> list[dict]:
    ca = {c["id"]: c for c in ((a.summary or {}).get("claims") or [])}
    cb = {c["id"]: c for c in ((b.summary or {}).get("claims") or [])}
    rows = []
    for cid in sorted(set(ca) & set(cb)):
        x, y = ca[cid], cb[cid]
        name = str(x.get("name", ""))
        name = name if len(name) <= 44 else name[:43].rstrip() + "…"
        base = {"metric": f"claim {cid}: {name}", "kind": "claim", "epoch": None,
                "verdict_a": x.get("verdict"), "verdict_b": y.get("verdict"),
                "n_a": int(x.get("n") or 0), "n_b": int(y.get("n") or 0)}
        share = "wilson" in str(x.get("measure", "")).lower() and "wilson" in str(y.get("measure", "")).lower()
        sa, sb = x.get("statistic"), y.get("statistic")
        if share and sa is not None and sb is not None and base["n_a"] and base["n_b"]:
            r = stats.two_proportions(round(sa * base["n_a"]), base["n_a"], round(sb * base["n_b"]), base["n_b"])
            test = FISHER
        else:
            r = stats.two_estimates(*(_num(c.get(k)) for c in (x, y) for k in ("statistic", "lo", "hi")))
            test = NORMAL
        rows.append({**base, "a": _num(sa), "a_lo": _num(x.get("lo")), "a_hi": _num(x.get("hi")),
                     "b": _num(sb), "b_lo": _num(y.get("lo")), "b_hi": _num(y.get("hi")),
                     "diff": r["diff"], "diff_lo": r["lo"], "diff_hi": r["hi"],
                     "test": test if math.isfinite(r["lo"]) else "-", "p": r["p"]})
    return rows


def _num(v) -> float:
    return math.nan if v is None else float(v)


def _check(sample: Sample) -> None:
    missing = [c for c in ("seed", "epoch", "detected", "related_set", "structure_set", "bumps", "reached")
               if c not in sample.seeds.columns]
    if missing:
        raise ValueError(f"{sample.label}: the seeds table lacks {', '.join(missing)}")
    if len(sample.seeds) == 0:
        raise ValueError(f"{sample.label}: the seeds table has no rows")


def compare_pair(a: Sample, b: Sample, epochs: Sequence[int] | None = None) -> pd.DataFrame:
    """Every metric of B against the baseline A (see the module docstring), without ``p_holm``.

    Args:
      a, b: the two samples.
      epochs: the epochs whose per-epoch metrics (bumps, reach) are compared; default every epoch
        both runs have.

    Returns:
      a DataFrame with :data:`COLUMNS` (``p_holm`` nan).
    """
    _check(a)
    _check(b)
    sa, sb = a.seeds, b.seeds
    fa, fb = _first(sa), _first(sb)
    rows = [
        _proportion_row("detected, epoch 0", fa.detected, fb.detected, 0),
        _proportion_row("detected, any epoch", sa.groupby("seed").detected.any(),
                        sb.groupby("seed").detected.any()),
        _proportion_row("HV added", _per_seed(sa, "structure_set") != "none",
                        _per_seed(sb, "structure_set") != "none"),
    ]
    rel_a, rel_b = fa.related_set.astype(str).to_numpy(), fb.related_set.astype(str).to_numpy()
    for s in sorted(set(rel_a) | set(rel_b)):
        rows.append(_proportion_row(f"related set = {s}, epoch 0", rel_a == s, rel_b == s, 0))
    st_a, st_b = _per_seed(sa, "structure_set").astype(str), _per_seed(sb, "structure_set").astype(str)
    for s in sorted(set(st_a) | set(st_b)):
        rows.append(_proportion_row(f"final structure = {s}", st_a == s, st_b == s))
    if "stop_epoch" in sa.columns and "stop_epoch" in sb.columns:
        rows.append(_proportion_row("converged (experiment.stop; stop_epoch >= 0)", _per_seed(sa, "stop_epoch") >= 0,
                                    _per_seed(sb, "stop_epoch") >= 0))
    two_a, two_b = ((x.summary or {}).get("second_hv") for x in (a, b))
    if two_a and two_b:  # em.max_hidden = 2 in both runs: the share of seeds that end with a second HV
        ka, kb = two_a["added_rate"], two_b["added_rate"]
        rows.append(_proportion_row("second HV added (em.max_hidden=2)", np.arange(ka["n"]) < ka["k"],
                                    np.arange(kb["n"]) < kb["k"]))
    if a.control is not None and b.control is not None and len(a.control) and len(b.control):
        rows.append(_proportion_row("no-fence control: detected", a.control.detected, b.control.detected, 0))
    common = sorted(set(sa.epoch.unique()) & set(sb.epoch.unique()))
    for e in (common if epochs is None else [e for e in epochs if e in common]):
        ea, eb = sa[sa.epoch == e], sb[sb.epoch == e]
        rows.append(_mean_row(f"bumps, epoch {e}", ea.bumps, eb.bumps, int(e)))
        rows.append(_proportion_row(f"reached, epoch {e}", ea.reached, eb.reached, int(e)))
    rows += _claim_rows(a, b)
    df = pd.DataFrame(rows)
    df.insert(0, "b_label", b.label)
    df.insert(0, "a_label", a.label)
    for col in COLUMNS:
        if col not in df.columns:
            df[col] = None if col.startswith("verdict") else math.nan
    df["epoch"] = df["epoch"].astype("Int64")
    return df[list(COLUMNS)]


def compare_samples(baseline: Sample, others: Sequence[Sample], epochs: Sequence[int] | None = None
                    ) -> pd.DataFrame:
    """Each of ``others`` against ``baseline`` (:func:`compare_pair`), with Holm's correction over
    every p-value of the whole table in ``p_holm``.

    Returns:
      one DataFrame (:data:`COLUMNS`); ``df.attrs["labels"]`` holds the baseline's label and the others'.
    """
    if not others:
        raise ValueError("compare needs at least two runs")
    labels = [baseline.label, *(o.label for o in others)]
    if len(set(labels)) != len(labels):
        raise ValueError(f"the runs to compare need distinct labels, got {labels}")
    df = pd.concat([compare_pair(baseline, o, epochs) for o in others], ignore_index=True)
    df["p_holm"] = stats.holm(df["p"].to_numpy(np.float64))
    df.attrs["labels"] = labels
    return df


def _fmt(kind: str, v: float, signed: bool = False) -> str:
    if v is None or not math.isfinite(v):
        return "-"
    if kind == "proportion":
        return f"{100 * v:+.1f}" if signed else f"{100 * v:.1f}"
    return f"{v:+.3g}" if signed else f"{v:.4g}"


def _p(p: float) -> str:
    if p is None or not math.isfinite(p):
        return "-"
    return "<1e-4" if p < 1e-4 else f"{p:.4f}"


def format_comparison(df: pd.DataFrame, significant_only: bool = False) -> str:
    """The comparison table as text: per comparison, one line per metric with A, B, the difference
    B - A and its 95 % interval (proportions in percentage points), the test, p and Holm's p; claims
    with both verdicts. ``significant_only`` keeps the rows with ``p_holm < 0.05`` (and every claim
    whose verdict changes)."""
    if len(df) == 0:
        return "(no comparison)"
    out = []
    for (la, lb), g in df.groupby(["a_label", "b_label"], sort=False):
        if significant_only:
            g = g[(g.p_holm < 0.05) | (g.verdict_a.notna() & (g.verdict_a != g.verdict_b))]
        # a claim whose statistic is a share reads as one (%, percentage points), any other as a mean
        kinds = np.where((g.kind == "claim") & (g.test == FISHER), "proportion",
                         np.where(g.kind == "claim", "mean", g.kind))
        claim = (g.kind == "claim").to_numpy()
        view = pd.DataFrame({
            "metric": g.metric.to_numpy(),
            "A": [f"{_fmt(k, v)} {va}" if c else _fmt(k, v) for k, v, va, c in
                  zip(kinds, g.a, g.verdict_a, claim, strict=True)],
            "B": [f"{_fmt(k, v)} {vb}" if c else _fmt(k, v) for k, v, vb, c in
                  zip(kinds, g.b, g.verdict_b, claim, strict=True)],
            "B - A": [_fmt(k, v, True) for k, v in zip(kinds, g["diff"], strict=True)],
            "95 % interval": [f"[{_fmt(k, lo, True)}, {_fmt(k, hi, True)}]" if math.isfinite(lo) else "-"
                              for k, lo, hi in zip(kinds, g.diff_lo, g.diff_hi, strict=True)],
            "test": g.test.to_numpy(),
            "p": [_p(p) for p in g.p],
            "p (Holm)": [_p(p) for p in g.p_holm],
        })
        n_a, n_b = int(df[df.a_label == la].n_a.max()), int(df[df.b_label == lb].n_b.max())
        out.append(f"A = {la} ({n_a} seeds)\nB = {lb} ({n_b} seeds)\n"
                   "proportions in %, their differences in percentage points; means in their unit; "
                   "claims: statistic and verdict; Holm's correction over all "
                   f"{int(np.isfinite(df.p.to_numpy(np.float64)).sum())} tests")
        width = int(view.metric.str.len().max()) if len(view) else 0
        view["metric"] = view.metric.str.ljust(width)
        view = view.rename(columns={"metric": "metric".ljust(width)})
        out.append(view.to_string(index=False) if len(view) else "(no row with p (Holm) < 0.05)")
    return "\n\n".join(out)
