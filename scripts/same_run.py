"""Whether two run directories hold the same numbers, bit for bit.

Compares every column of ``seeds.parquet``, ``steps.parquet`` and ``control.parquet`` (whichever
exist; ``pandas.Series.equals``, so NaN equals NaN and dtypes must match), every array of
``cpts.npz`` or of a streamed run's ``cpts/`` shards (``np.array_equal``) and ``summary.json`` as a
whole. Prints one line per difference, with how many rows differ and, for float columns, arrays and
the numbers of ``summary.json``, the largest relative difference (so an intended change of the
round-off can be told from a changed decision), and exits 1 if there is any, 0 if the runs are the
same. Used to check that an engine change moved no number (docs/model-choices.md, "Determinism")::

    (cd OLD && acslwl-run experiment.n_seeds=256 output.dir=/tmp/a)
    (cd NEW && acslwl-run experiment.n_seeds=256 output.dir=/tmp/b)
    python scripts/same_run.py /tmp/a /tmp/b
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from acslwl_jax.output import stream

TABLES = ("seeds.parquet", "steps.parquet", "control.parquet")


def _relative(x, y) -> float:
    """Largest ``|x - y| / |x|`` over the entries finite in both (``|x|`` floored at 1e-30)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    both = np.isfinite(x) & np.isfinite(y)
    if not both.any():
        return 0.0
    return float(np.max(np.abs(x[both] - y[both]) / np.maximum(np.abs(x[both]), 1e-30)))


def _column(name: str, c: str, x: pd.Series, y: pd.Series) -> str:
    rows = int((~((x == y) | (x.isna() & y.isna()))).sum())
    size = f"{name}: column {c} differs ({rows} of {len(x)} rows"
    if x.dtype.kind == "f" and y.dtype.kind == "f":
        return f"{size}, max relative {_relative(x, y):.2g})"
    return size + ")"


def _numbers(x, y) -> list[tuple[float, float]]:
    """The pairs of float numbers at the same place of two JSON values of the same structure."""
    if isinstance(x, dict) and isinstance(y, dict):
        return [p for k in x.keys() & y.keys() for p in _numbers(x[k], y[k])]
    if isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
        return [p for u, v in zip(x, y, strict=True) for p in _numbers(u, v)]
    if isinstance(x, float) and isinstance(y, float):
        return [(x, y)]
    return []


def differences(a: Path, b: Path) -> list[str]:
    """One line per table, column, array or file in which run directories ``a`` and ``b`` differ."""
    out = []
    for name in TABLES:
        fa, fb = a / name, b / name
        if fa.exists() != fb.exists():
            out.append(f"{name}: in one run only")
            continue
        if not fa.exists():
            continue
        ta, tb = pd.read_parquet(fa), pd.read_parquet(fb)
        if list(ta.columns) != list(tb.columns) or len(ta) != len(tb):
            out.append(f"{name}: columns or row counts differ ({ta.shape} vs {tb.shape})")
            continue
        out += [_column(name, c, ta[c], tb[c]) for c in ta.columns if not ta[c].equals(tb[c])]
    # cpts.npz, or a streamed run's cpts/part-*.npz shards (read in global seed order)
    ca, cb = stream.read_cpts(a), stream.read_cpts(b)
    if sorted(ca) != sorted(cb):
        out.append("cpts: the arrays differ in name")
    else:
        out += [f"cpts: {k} differs (max relative {_relative(ca[k], cb[k]):.2g})" for k in ca
                if not np.array_equal(ca[k], cb[k])]
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    if sa != sb:
        keys = sorted(k for k in set(sa) | set(sb) if sa.get(k) != sb.get(k))
        pairs = [p for k in keys if k in sa and k in sb for p in _numbers(sa[k], sb[k]) if p[0] != p[1]]
        worst = _relative(*zip(*pairs, strict=True)) if pairs else 0.0
        out.append(f"summary.json differs in {', '.join(keys)} (numbers within {worst:.2g} relative)")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path)
    p.add_argument("b", type=Path)
    args = p.parse_args()
    diff = differences(args.a, args.b)
    for line in diff:
        print(line)
    print("same" if not diff else f"{len(diff)} difference(s)")
    sys.exit(1 if diff else 0)


if __name__ == "__main__":
    main()
