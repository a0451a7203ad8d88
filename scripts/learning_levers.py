"""Bumps and reach per epoch for em.tying x agent.horizon (issue 25): what the two levers do alone and together.

Runs (unless finished: ``DONE``) one ``acslwl-run`` per combination, the default experiment otherwise::

    acslwl-run experiment.n_seeds=SEEDS em.tying=TYING agent.horizon=H output.dir=OUT/TYING_hH

and prints, per run and epoch, the mean bumps (Student-t 95 % interval) and the reach rate (Wilson
95 %) and the ``improved_share`` (seeds whose bumps in each of the last 3 epochs are below their
epoch-0 bumps), all from the run's own ``summary.json["learning_curve"]`` (SPEC §7).

Usage::

    nice -n 5 python scripts/learning_levers.py --out outputs/learning_levers --seeds 512
    python scripts/learning_levers.py --out outputs/learning_levers --seeds 32 --epochs 3   # a quick look
"""

from __future__ import annotations

import argparse
import pathlib
import sys

from acslwl_jax.output import report

TYINGS = ("none", "shared", "hierarchical")
HORIZONS = (1, 5)


def overrides(tying: str, horizon: int, seeds: int, epochs: int) -> list[str]:
    return [f"experiment.n_seeds={seeds}", f"experiment.max_epochs={epochs}", f"em.tying={tying}",
            f"agent.horizon={horizon}"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=pathlib.Path)
    p.add_argument("--seeds", type=int, default=512)
    p.add_argument("--epochs", type=int, default=10)
    args = p.parse_args(argv)
    runs = {}
    for tying in TYINGS:
        for h in HORIZONS:
            out = args.out / f"{tying}_h{h}"
            report.ensure_run(out, overrides(tying, h, args.seeds, args.epochs), log=print)
            runs[f"{tying} H={h}"] = report.read_summary(out)["learning_curve"]
    epochs = [e["epoch"] for e in next(iter(runs.values()))["epochs"]]
    print("\nmean bumps per epoch (95 % interval)")
    print("| run | " + " | ".join(f"e{e}" for e in epochs) + " | improved_share |")
    print("|---|" + "---|" * (len(epochs) + 1))
    for name, curve in runs.items():
        cells = [f"{e['bumps']['mean']:.1f} [{e['bumps']['lo']:.1f}, {e['bumps']['hi']:.1f}]" for e in curve["epochs"]]
        print(f"| {name} | " + " | ".join(cells) + f" | {report.rate_text(curve['improved_share'])} |")
    print("\nreach rate per epoch (Wilson 95 %)")
    print("| run | " + " | ".join(f"e{e}" for e in epochs) + " |")
    print("|---|" + "---|" * len(epochs))
    for name, curve in runs.items():
        print(f"| {name} | " + " | ".join(report.rate_text(e["reached"], counts=False) for e in curve["epochs"]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
