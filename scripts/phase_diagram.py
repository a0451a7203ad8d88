"""Phase diagram of learning to detour over the prior's p x L-right (issue #15).

For every point of the grid ``agent.p`` x ``agent.l_right`` (the HA balance of the appendix prior
and ``L = P(BT'=0 | BT=1)`` of a right Step Aside) one run of the engine with the SPEC defaults
otherwise (and its no-fence control), then per point: the reach rate before (epoch 0) and after
learning (summary.json "after": the last epoch played with the hidden variable), the share of
seeds whose final structure is exactly {D, BT}, and the claims that hold on the final model
(``summary.json["claims"]``; "after" is each seed's final epoch, as ``summary["after"]``), with those that
hold at the first epoch with the HV (``claims_first``) beside them.
Heatmaps with the paper's point (p = 0.2, L-right = 0.65) marked go to
``docs/operating-region/phase_*.png``, the numbers to ``docs/operating-region/phase_diagram.csv``.

    python scripts/phase_diagram.py                                   # 4 x 4 grid, 1,024 seeds a point
    python scripts/phase_diagram.py --seeds 256 --p 0.2,0.65 --l-right 0.3,0.65   # smaller
    python scripts/phase_diagram.py --plot-only                       # redraw from finished runs

Each point is ``python -m acslwl_jax.cli agent.p=P agent.l_right=L experiment.n_seeds=N
output.dir=outputs/phase_diagram/pP_lrightL`` (the same code path as ``acslwl-run``); a point
whose run is finished (``DONE``) is not re-run.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

from acslwl_jax.output import report

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "operating-region"
RUNS = ROOT / "outputs" / "phase_diagram"
PAPER_POINT = (0.2, 0.65)
DEFAULT_P = (0.2, 0.4, 0.65, 0.8)
DEFAULT_L_RIGHT = (0.2, 0.4, 0.65, 0.9)


def _floats(text: str) -> tuple[float, ...]:
    return tuple(float(v) for v in text.split(","))


def point_dir(runs: pathlib.Path, p: float, l_right: float) -> pathlib.Path:
    return runs / f"p{p:g}_lright{l_right:g}"


def run_point(runs: pathlib.Path, p: float, l_right: float, n_seeds: int, extra: list[str]) -> float:
    """Run one grid point through the CLI (skipped when finished); returns its wall time in seconds."""
    overrides = [f"agent.p={p:g}", f"agent.l_right={l_right:g}", f"experiment.n_seeds={n_seeds}",
                 "output.trace_seeds=0", *extra]
    t0 = time.perf_counter()
    report.ensure_run(point_dir(runs, p, l_right), overrides, cwd=ROOT)
    return time.perf_counter() - t0


def point_row(runs: pathlib.Path, p: float, l_right: float) -> dict | None:
    """The numbers of one finished point (None when its run is missing)."""
    s = report.read_summary(point_dir(runs, p, l_right))
    if s is None:
        return None
    held = report.held(s.get("claims"))
    dbt = (s.get("structure_sets") or {}).get("D+BT", {"rate": 0.0, "lo": 0.0, "hi": 0.0})
    before = (s.get("before") or {}).get("reached") or {}
    after = (s.get("after") or {}).get("reached") or {}
    return {
        "p": p, "l_right": l_right, "n_seeds": s.get("n_seeds"),
        "reach_before": before.get("rate"), "reach_before_lo": before.get("lo"), "reach_before_hi": before.get("hi"),
        "reach_after": after.get("rate"), "reach_after_lo": after.get("lo"), "reach_after_hi": after.get("hi"),
        "d_bt_share": dbt.get("rate"), "d_bt_lo": dbt.get("lo"), "d_bt_hi": dbt.get("hi"),
        "claims_held": len(held), "held_ids": ",".join(map(str, held)),
        "held_ids_first": ",".join(map(str, report.held(s.get("claims_first")))),
    }


def collect(runs: pathlib.Path, ps, lrs):
    import pandas as pd

    rows = [r for p in ps for lr in lrs if (r := point_row(runs, p, lr)) is not None]
    return pd.DataFrame(rows)


def heatmaps(table, ps, lrs, out: pathlib.Path) -> list[pathlib.Path]:
    """One heatmap per measure over (p, L-right), the paper's point marked with a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    measures = [("reach_before", "reach rate before learning (epoch 0)", (0, 1)),
                ("reach_after", "reach rate in the last epoch with the HV", (0, 1)),
                ("d_bt_share", "share of seeds with structure exactly {D, BT}", (0, 1)),
                ("claims_held", "claims that hold (of 8)", (0, 8))]
    for col, title, (lo, hi) in measures:
        grid = np.full((len(lrs), len(ps)), np.nan)
        for _, r in table.iterrows():
            if r[col] is not None and not (isinstance(r[col], float) and np.isnan(r[col])):
                grid[lrs.index(r["l_right"]), ps.index(r["p"])] = float(r[col])
        fig, ax = plt.subplots(figsize=(5.2, 4.2), constrained_layout=True)
        im = ax.imshow(grid, origin="lower", vmin=lo, vmax=hi, cmap="viridis", aspect="auto")
        ax.set_xticks(range(len(ps)), [f"{v:g}" for v in ps])
        ax.set_yticks(range(len(lrs)), [f"{v:g}" for v in lrs])
        ax.set_xlabel("agent.p (HA balance of SA vs SF)")
        ax.set_ylabel("agent.l_right (L for SA > 5)")
        ax.set_title(title, fontsize=9)
        for i in range(len(lrs)):
            for j in range(len(ps)):
                if not np.isnan(grid[i, j]):
                    text = f"{grid[i, j]:.0f}" if col == "claims_held" else f"{grid[i, j]:.2f}"
                    ax.text(j, i, text, ha="center", va="center", color="w", fontsize=8)
        if PAPER_POINT[0] in ps and PAPER_POINT[1] in lrs:
            ax.plot(ps.index(PAPER_POINT[0]), lrs.index(PAPER_POINT[1]), marker="*", ms=18,
                    mfc="none", mec="red", mew=2, label="the paper's prior")
            ax.legend(loc="upper left", fontsize=7, framealpha=0.6)
        fig.colorbar(im, ax=ax)
        path = out / f"phase_{col}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--p", type=_floats, default=DEFAULT_P)
    parser.add_argument("--l-right", type=_floats, default=DEFAULT_L_RIGHT)
    parser.add_argument("--seeds", type=int, default=1024)
    parser.add_argument("--runs", type=pathlib.Path, default=RUNS)
    parser.add_argument("--out", type=pathlib.Path, default=OUT)
    parser.add_argument("--plot-only", action="store_true", help="only redraw from finished runs")
    parser.add_argument("extra", nargs="*", help="more overrides for every point (key=value)")
    args = parser.parse_args(argv)
    ps, lrs = list(args.p), list(args.l_right)
    if not args.plot_only:
        for p in ps:
            for lr in lrs:
                wall = run_point(args.runs, p, lr, args.seeds, args.extra)
                print(f"phase_diagram: p={p:g} l_right={lr:g}: {wall:.0f} s", flush=True)
    table = collect(args.runs, ps, lrs)
    if table.empty:
        print("phase_diagram: no finished point", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "phase_diagram.csv", index=False)
    meta = {"seeds": sorted(set(int(v) for v in table.n_seeds)), "p": ps, "l_right": lrs, "extra": args.extra,
            "command": "python scripts/phase_diagram.py "
            + " ".join(a for a in (argv if argv is not None else sys.argv[1:]) if a != "--plot-only")}
    (args.out / "phase_diagram.json").write_text(json.dumps(meta, indent=1) + "\n")
    for path in heatmaps(table, ps, lrs, args.out):
        print(f"phase_diagram: {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
