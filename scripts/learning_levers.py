"""Bumps and reach per epoch for em.tying x agent.horizon (issue 25): what the two levers do alone and together.

Runs (unless finished: ``DONE``) one ``acslwl-run`` per combination, the default experiment otherwise::

    acslwl-run experiment.n_seeds=SEEDS em.tying=TYING agent.horizon=H output.dir=OUT/TYING_hH

and prints, per run and epoch, the mean bumps (95 % interval, 1.96 sem) and the reach rate (Wilson
95 %) from the run's ``summary.json["per_epoch"]``, and from its ``seeds.parquet`` the share of seeds
whose bumps in each of their last 3 epochs are below their epoch-0 bumps (SPEC §7 learning curve).

Usage::

    nice -n 5 python scripts/learning_levers.py --out outputs/learning_levers --seeds 512
    python scripts/learning_levers.py --out outputs/learning_levers --seeds 32 --epochs 3   # a quick look
"""

from __future__ import annotations

import argparse
import json
import pathlib
import subprocess
import sys

import numpy as np
import pandas as pd

TYINGS = ("none", "shared", "hierarchical")
HORIZONS = (1, 5)


def command(tying: str, horizon: int, seeds: int, epochs: int, out: pathlib.Path) -> list[str]:
    return ["acslwl-run", f"experiment.n_seeds={seeds}", f"experiment.max_epochs={epochs}", f"em.tying={tying}",
            f"agent.horizon={horizon}", "output.progress=false", f"output.dir={out}"]


def curve(path: pathlib.Path) -> pd.DataFrame:
    s = json.loads((path / "summary.json").read_text())
    rows = []
    for e, b in sorted(s["per_epoch"].items(), key=lambda kv: int(kv[0])):
        m, sem = b["bumps"]["mean"], b["bumps"]["sem"]
        r = b["reached"]
        rows.append({"epoch": int(e), "bumps": m, "bumps_lo": m - 1.96 * sem, "bumps_hi": m + 1.96 * sem,
                     "reach": r["rate"], "reach_lo": r["lo"], "reach_hi": r["hi"]})
    return pd.DataFrame(rows)


def below_epoch0_last3(path: pathlib.Path) -> float:
    seeds = pd.read_parquet(path / "seeds.parquet", columns=["seed", "epoch", "bumps"])
    wide = seeds.pivot(index="seed", columns="epoch", values="bumps").sort_index(axis=1)
    b = wide.to_numpy()
    return float(np.mean(np.all(b[:, -3:] < b[:, :1], axis=1)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--seeds", type=int, default=512)
    p.add_argument("--epochs", type=int, default=10)
    args = p.parse_args(argv)
    tables = []
    for tying in TYINGS:
        for h in HORIZONS:
            out = args.out / f"{tying}_h{h}"
            if not (out / "DONE").exists():
                cmd = command(tying, h, args.seeds, args.epochs, out)
                print(" ".join(cmd), flush=True)
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
            c = curve(out)
            c.insert(0, "run", f"{tying} H={h}")
            tables.append((f"{tying} H={h}", c, below_epoch0_last3(out)))
    epochs = sorted(tables[0][1].epoch)
    print("\nmean bumps per epoch (95 % interval)")
    print("| run | " + " | ".join(f"e{e}" for e in epochs) + " | below e0 in last 3 |")
    print("|---|" + "---|" * (len(epochs) + 1))
    for name, c, share in tables:
        cells = [f"{r.bumps:.1f} [{r.bumps_lo:.1f}, {r.bumps_hi:.1f}]" for r in c.itertuples()]
        print(f"| {name} | " + " | ".join(cells) + f" | {100 * share:.1f} % |")
    print("\nreach rate per epoch, % (Wilson 95 %)")
    print("| run | " + " | ".join(f"e{e}" for e in epochs) + " |")
    print("|---|" + "---|" * len(epochs))
    for name, c, _ in tables:
        cells = [f"{100 * r.reach:.1f} [{100 * r.reach_lo:.0f}, {100 * r.reach_hi:.0f}]" for r in c.itertuples()]
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
