"""Convergence of the learning loop for every ``em.data`` x ``experiment.stop`` (issue #12, SPEC §6).

Runs (unless finished: ``DONE``) one ``acslwl-run`` per combination::

    acslwl-run experiment.n_seeds=1024 experiment.max_epochs=20 em.data=DATA experiment.stop=STOP \\
        experiment.control=none output.dir=OUT/DATA_STOP

and prints a markdown table of each run's own ``summary.json["convergence"]`` (share of seeds that
converged, Wilson 95 %, median epochs played while learning), the mean bumps and the reach rate of
the last epoch, the learning curve's ``improved_share``, and the claim verdicts on the final model
(``summary.json["claims"]``) and at the first epoch with the HV (``claims_first``); claim 0 needs the
control, so it is undetermined here. No number is computed here that the runs did not write.

Usage::

    python scripts/loop_matrix.py --out outputs/loop_matrix          # 12 runs, then the table
    python scripts/loop_matrix.py --out outputs/loop_matrix --seeds 64 --epochs 6   # a quick look
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import pandas as pd

from acslwl_jax.output import report

DATA = ("cumulative", "epoch", "posterior")
STOPS = ("stable", "visited_tv", "max_change", "policy")
SHORT = {"holds": "H", "fails": "F", "undetermined": "–"}


def overrides(data: str, stop: str, seeds: int, epochs: int) -> list[str]:
    return [f"experiment.n_seeds={seeds}", f"experiment.max_epochs={epochs}", f"em.data={data}",
            f"experiment.stop={stop}", "experiment.control=none"]


def row(data: str, stop: str, path: pathlib.Path) -> dict:
    s = report.read_summary(path)
    c = s["convergence"]["converged_share"]
    imp = (s.get("learning_curve") or {}).get("improved_share") or {}
    last = max(int(e) for e in s["per_epoch"])
    b = s["per_epoch"][str(last)]  # JSON keys are strings
    return {
        "em.data": f"`{data}`", "experiment.stop": f"`{stop}`",
        "seeds converged": report.rate_text(c, counts=False),
        "median epochs": f"{s['convergence']['median_epochs']:g}",
        f"bumps, epoch {last}": f"{b['bumps']['mean']:.2f}",
        f"reached, epoch {last}": f"{100 * b['reached']['rate']:.1f}%",
        "improved (last 3 epochs)": f"{100 * imp['rate']:.1f}%" if imp else "–",
        "claims 0-7 (final)": " ".join(SHORT[x["verdict"]] for x in s["claims"]),
        "claims 0-7 (first)": " ".join(SHORT[x["verdict"]] for x in s.get("claims_first") or []),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="outputs/loop_matrix")
    parser.add_argument("--seeds", type=int, default=1024)
    parser.add_argument("--epochs", type=int, default=20)
    args = parser.parse_args(argv)
    out = pathlib.Path(args.out)
    rows = []
    for data in DATA:
        for stop in STOPS:
            path = out / f"{data}_{stop}"
            report.ensure_run(path, overrides(data, stop, args.seeds, args.epochs),
                              log=lambda line: print("[loop_matrix]", line, file=sys.stderr))
            rows.append(row(data, stop, path))
    print(report.md_table(pd.DataFrame(rows)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
