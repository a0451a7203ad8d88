"""How much of EM's vmapped work the block order wastes, from a finished run's iteration counts.

A vmapped ``lax.while_loop`` runs a block of seeds until its slowest seed stops, so a block of B
seeds costs ``B * max(iterations)`` lane-iterations whatever its other seeds need. From the
``em_iterations`` of every seed and epoch in ``seeds.parquet`` (the fits of that run), this
counts the lane-iterations of the fitting seeds of each epoch when they are gathered into blocks

* ``seed order``: in seed order (the engine before 2026-12-24);
* ``last fit order``: by descending iterations of the seed's previous fit, ties in seed order
  (``batching.block_order``, the engine since then);
* ``two passes, k``: every block runs at most k iterations, then the seeds that need more are
  gathered again into blocks that run the rest (not built: a proposal);
* ``oracle``: by descending iterations of this very fit (a bound no order known before the fit reaches);

for blocks of ``--lanes`` seeds (the engine's ``batching.LANES`` by default), and prints the ratio
to ``seed order`` and, per epoch, the correlation of a fit's iteration count with the seed's last
fit (how well the order the engine uses predicts). Iterations are not all of a fit (its set-up, the
distinct transitions and flat cells, does not depend on the order), so the saving in time is
smaller than in lane-iterations::

    acslwl-run experiment.n_seeds=1024 output.dir=/tmp/r1024
    python benchmarks/em_blocks.py /tmp/r1024
"""

from __future__ import annotations

import argparse
import json
import pathlib

import numpy as np
import pandas as pd


def lane_iterations(iterations: np.ndarray, lanes: int) -> int:
    """``sum over blocks of lanes * max(iterations in the block)``, blocks taken in the given order."""
    return int(sum(iterations[i:i + lanes].max() * lanes for i in range(0, len(iterations), lanes)))


def two_pass(iterations: np.ndarray, lanes: int, k: int) -> int:
    """Lane-iterations of a first pass capped at ``k`` and a second, re-gathered pass for the rest."""
    first = sum(min(k, iterations[i:i + lanes].max()) * lanes for i in range(0, len(iterations), lanes))
    rest = iterations[iterations > k] - k
    return int(first + (lane_iterations(rest, lanes) if len(rest) else 0))


def costs(seeds: pd.DataFrame, lanes: int, ks=(2, 3, 4)) -> dict:
    """Lane-iterations summed over the epochs of a seeds table, per block order."""
    fits = seeds.pivot(index="seed", columns="epoch", values="em_iterations").where(
        seeds.pivot(index="seed", columns="epoch", values="em_ran"))
    out = {"seed order": 0, "last fit order": 0, **{f"two passes, k={k}": 0 for k in ks}, "oracle": 0,
           "iterations": 0}
    corr = {}
    last = pd.Series(0, index=fits.index)
    for e in fits.columns:
        ran = fits[e].notna()
        it = fits[e][ran].to_numpy(int)
        prev = last[ran].to_numpy(int)
        if e > fits.columns[0] and it.std() > 0 and prev.std() > 0:
            corr[int(e)] = round(float(np.corrcoef(prev, it)[0, 1]), 2)
        out["seed order"] += lane_iterations(it, lanes)
        out["last fit order"] += lane_iterations(it[np.argsort(-prev, kind="stable")], lanes)
        for k in ks:
            out[f"two passes, k={k}"] += two_pass(it, lanes, k)
        out["oracle"] += lane_iterations(np.sort(it)[::-1], lanes)
        out["iterations"] += int(it.sum())
        last[ran] = it
    return {**out, "correlation_with_last_fit": corr}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("run", help="a finished run directory (its seeds.parquet)")
    p.add_argument("--lanes", type=int, default=32, help="seeds per block (default 32, batching.LANES)")
    args = p.parse_args()
    seeds = pd.read_parquet(pathlib.Path(args.run) / "seeds.parquet",
                            columns=["seed", "epoch", "em_ran", "em_iterations"])
    res = costs(seeds, args.lanes)
    base = res["seed order"]
    for name, v in res.items():
        if name == "correlation_with_last_fit":
            print(f"correlation of a fit's iterations with the seed's last fit, by epoch: {v}")
            continue
        ratio = "" if name == "iterations" else f"  ({v / base:.3f} of seed order)"
        print(f"{name:18s} {v:9d} lane-iterations{ratio}")
    print(json.dumps({"run": args.run, "lanes": args.lanes, **res}))


if __name__ == "__main__":
    main()
