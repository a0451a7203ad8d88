"""Whether two run directories hold the same numbers, bit for bit.

Compares every column of ``seeds.parquet``, ``steps.parquet`` and ``control.parquet`` (whichever
exist; ``pandas.Series.equals``, so NaN equals NaN and dtypes must match), every array of
``cpts.npz`` or of a streamed run's ``cpts/`` shards (``np.array_equal``) and ``summary.json`` as a
whole. Prints one line per difference and exits 1 if there is any, 0 if the runs are the same. Used
to check that an engine change moved no number (docs/model-choices.md, "Determinism")::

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
        out += [f"{name}: column {c} differs" for c in ta.columns if not ta[c].equals(tb[c])]
    # cpts.npz, or a streamed run's cpts/part-*.npz shards (read in global seed order)
    ca, cb = stream.read_cpts(a), stream.read_cpts(b)
    if sorted(ca) != sorted(cb):
        out.append("cpts: the arrays differ in name")
    else:
        out += [f"cpts: {k} differs" for k in ca if not np.array_equal(ca[k], cb[k])]
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (a, b))
    if sa != sb:
        keys = sorted(k for k in set(sa) | set(sb) if sa.get(k) != sb.get(k))
        out.append(f"summary.json differs in {', '.join(keys)}")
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
