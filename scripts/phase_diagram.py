"""Phase diagram of learning to detour over two config keys (issues #15, #25 item 7).

For every point of the grid ``--x KEY=V1,V2,..`` x ``--y KEY=W1,W2,..`` one run of the engine with
the SPEC defaults otherwise (plus ``extra`` overrides for every point) and its no-fence control,
then per point, read from the run's own ``summary.json``:

* reach before learning (epoch 0) and in the last epoch (``learning_curve``), bumps likewise;
* claim 6's paired bump difference on the final model (after - before, negative = fewer bumps);
* the share of seeds whose final structure is exactly {D, BT}, and the HV-added rate;
* the claims that hold on the final model (``claims``; after = each seed's convergence epoch or its
  last) and at every seed's last epoch (``claims_last``); *learning to detour* is claims 6 and 7 in both.

Heatmaps go to ``docs/operating-region/<name>/phase_*.png``, the numbers to ``phase_diagram.csv``
and the command to ``phase_diagram.json`` there; ``scripts/operating_region.py`` puts the table in
docs/operating-region.md.

    python scripts/phase_diagram.py                      # em.tying x agent.horizon, 1,024 seeds a point
    python scripts/phase_diagram.py --name prior --x agent.p=0.2,0.45,0.65,0.8 --y agent.l_right=0.3,0.5,0.65,0.9
    python scripts/phase_diagram.py --plot-only          # redraw from finished runs

Each point is ``python -m acslwl_jax.cli X=x Y=y experiment.n_seeds=N output.trace_seeds=0
output.dir=outputs/phase_diagram/<name>/<x>_<y>`` (the same code path as ``acslwl-run``); a point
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
DEFAULT_NAME = "tying_horizon"
DEFAULT_X = "agent.horizon=1,3,5"
DEFAULT_Y = "em.tying=none,shared,hierarchical"
#: The paper's value of the keys a grid may vary (marked in the heatmaps).
PAPER = {"agent.p": "0.2", "agent.l_right": "0.65", "agent.horizon": "1", "em.tying": "none"}


def axis(text: str) -> tuple[str, list[str]]:
    """``KEY=V1,V2`` -> ``(KEY, [V1, V2])`` (values kept as the override text)."""
    key, sep, values = text.partition("=")
    if not sep or not key or not values:
        raise argparse.ArgumentTypeError(f"an axis is KEY=V1,V2,..., got {text!r}")
    return key, values.split(",")


def point_dir(runs: pathlib.Path, x: tuple[str, str], y: tuple[str, str]) -> pathlib.Path:
    """The run directory of the point ``x = (key, value)``, ``y = (key, value)``."""
    leaf = lambda k, v: f"{k.split('.')[-1]}{v}"  # noqa: E731
    return runs / f"{leaf(*x)}_{leaf(*y)}"


def run_point(runs: pathlib.Path, x, y, n_seeds: int, extra: list[str]) -> float:
    """Run one grid point through the CLI (skipped when finished); returns its wall time in seconds."""
    overrides = [f"{x[0]}={x[1]}", f"{y[0]}={y[1]}", f"experiment.n_seeds={n_seeds}", "output.trace_seeds=0", *extra]
    t0 = time.perf_counter()
    report.ensure_run(point_dir(runs, x, y), overrides, cwd=ROOT)
    return time.perf_counter() - t0


def _rate(r: dict | None, prefix: str) -> dict:
    r = r or {}
    return {prefix: r.get("rate"), f"{prefix}_lo": r.get("lo"), f"{prefix}_hi": r.get("hi")}


def point_row(runs: pathlib.Path, x, y) -> dict | None:
    """The numbers of one finished point (None when its run is missing or unfinished)."""
    s = report.read_summary(point_dir(runs, x, y))
    if s is None:
        return None
    held, held_last = report.held(s.get("claims")), report.held(s.get("claims_last"))
    epochs = (s.get("learning_curve") or {}).get("epochs") or [{}]
    first, last = epochs[0], epochs[-1]
    c6 = report.by_id(s.get("claims")).get(6) or {}
    row = {x[0]: x[1], y[0]: y[1], "n_seeds": s.get("n_seeds")}
    row |= _rate(first.get("reached"), "reach_before") | _rate(last.get("reached"), "reach_last")
    row |= {"bumps_before": (first.get("bumps") or {}).get("mean"), "bumps_last": (last.get("bumps") or {}).get("mean"),
            "claim6_diff": c6.get("statistic"), "claim6_lo": c6.get("lo"), "claim6_hi": c6.get("hi")}
    row |= _rate((s.get("structure_sets") or {}).get("D+BT", {"rate": 0.0, "lo": 0.0, "hi": 0.0}), "d_bt_share")
    row |= _rate(s.get("hv_added_rate"), "hv_added")
    run_json = point_dir(runs, x, y) / "run.json"
    info = json.loads(run_json.read_text()) if run_json.exists() else {}
    row |= {"wall_s": info.get("wall_time_s"), "git_revision": info.get("git_revision")}
    row |= {"claims_held": len(held), "held_ids": ",".join(map(str, held)),
            "held_ids_last": ",".join(map(str, held_last)),
            "learns_to_detour": {6, 7} <= set(held) and {6, 7} <= set(held_last)}
    return row


def collect(runs: pathlib.Path, xs: tuple[str, list[str]], ys: tuple[str, list[str]]):
    import pandas as pd

    rows = [r for xv in xs[1] for yv in ys[1] if (r := point_row(runs, (xs[0], xv), (ys[0], yv))) is not None]
    return pd.DataFrame(rows)


MEASURES = [("reach_before", "reach rate before learning (epoch 0)", (0, 1)),
            ("reach_last", "reach rate in the last epoch", (0, 1)),
            ("claim6_diff", "claim 6: bumps after - before (final model)", None),
            ("d_bt_share", "share of seeds with structure exactly {D, BT}", (0, 1)),
            ("claims_held", "claims that hold on the final model (of 8)", (0, 8))]


def heatmaps(table, xs, ys, out: pathlib.Path) -> list[pathlib.Path]:
    """One heatmap per measure of :data:`MEASURES` over the grid, the paper's point marked with a star."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for col, title, limits in MEASURES:
        grid = np.full((len(ys[1]), len(xs[1])), np.nan)
        for _, r in table.iterrows():
            if r[col] is not None and not (isinstance(r[col], float) and np.isnan(r[col])):
                grid[ys[1].index(str(r[ys[0]])), xs[1].index(str(r[xs[0]]))] = float(r[col])
        lo, hi = limits if limits else (-np.nanmax(np.abs(grid)), np.nanmax(np.abs(grid)))
        fig, ax = plt.subplots(figsize=(5.2, 4.2), constrained_layout=True)
        im = ax.imshow(grid, origin="lower", vmin=lo, vmax=hi, aspect="auto",
                       cmap="viridis" if limits else "coolwarm")
        ax.set_xticks(range(len(xs[1])), xs[1])
        ax.set_yticks(range(len(ys[1])), ys[1])
        ax.set_xlabel(xs[0])
        ax.set_ylabel(ys[0])
        ax.set_title(title, fontsize=9)
        for i in range(len(ys[1])):
            for j in range(len(xs[1])):
                if not np.isnan(grid[i, j]):
                    text = f"{grid[i, j]:.0f}" if col == "claims_held" else f"{grid[i, j]:.2f}"
                    ax.text(j, i, text, ha="center", va="center", color="k" if not limits else "w", fontsize=8)
        px, py = PAPER.get(xs[0]), PAPER.get(ys[0])
        if px in xs[1] and py in ys[1]:
            ax.plot(xs[1].index(px), ys[1].index(py), marker="*", ms=18, mfc="none", mec="red", mew=2,
                    label="the paper's setting")
            ax.legend(loc="upper left", fontsize=7, framealpha=0.6)
        fig.colorbar(im, ax=ax)
        path = out / f"phase_{col}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--name", default=DEFAULT_NAME, help="the grid's name (run and figure folders)")
    parser.add_argument("--x", type=axis, default=axis(DEFAULT_X), help="KEY=V1,V2,... (columns)")
    parser.add_argument("--y", type=axis, default=axis(DEFAULT_Y), help="KEY=V1,V2,... (rows)")
    parser.add_argument("--seeds", type=int, default=1024)
    parser.add_argument("--runs", type=pathlib.Path, default=RUNS)
    parser.add_argument("--out", type=pathlib.Path, default=OUT)
    parser.add_argument("--plot-only", action="store_true", help="only redraw from finished runs")
    parser.add_argument("extra", nargs="*", help="more overrides for every point (key=value)")
    args = parser.parse_args(argv)
    runs, out = args.runs / args.name, args.out / args.name
    if not args.plot_only:
        for xv in args.x[1]:
            for yv in args.y[1]:
                x, y = (args.x[0], xv), (args.y[0], yv)
                wall = run_point(runs, x, y, args.seeds, args.extra)
                print(f"phase_diagram: {x[0]}={xv} {y[0]}={yv}: {wall:.0f} s", flush=True)
    table = collect(runs, args.x, args.y)
    if table.empty:
        print("phase_diagram: no finished point", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    table.to_csv(out / "phase_diagram.csv", index=False)
    meta_path = out / "phase_diagram.json"
    command = " ".join(["python scripts/phase_diagram.py", f"--name {args.name}",
                        f"--x {args.x[0]}={','.join(args.x[1])}", f"--y {args.y[0]}={','.join(args.y[1])}",
                        f"--seeds {args.seeds}", *args.extra])
    meta = {"name": args.name, "x": args.x[0], "x_values": args.x[1], "y": args.y[0], "y_values": args.y[1],
            "seeds": sorted(set(int(v) for v in table.n_seeds)), "extra": args.extra, "command": command}
    meta_path.write_text(json.dumps(meta, indent=1) + "\n")
    for path in heatmaps(table, args.x, args.y, out):
        print(f"phase_diagram: {path.relative_to(ROOT) if path.is_relative_to(ROOT) else path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
