"""docs/testbed.md, section "Noisy sensors and actuators" (issue #24 item 1): detection against noise.

For every noise level (``env.sensor_noise`` in bins of D and HA, ``env.actuator_noise`` in distance
units; one of them at a time, the other 0) and both calibrations (``surprise.calibration=none``, the
SPEC default threshold, and ``=model_world``, the threshold calibrated in the model world without a
latent), one run of epoch 0 with the fence and its no-fence control on the same seeds::

    acslwl-run experiment.n_seeds=1024 experiment.max_epochs=1 output.trace_seeds=0 \\
        env.sensor_noise=S surprise.calibration=C output.dir=outputs/testbed_noise/sensor_S_C

It reads each run's ``summary.json`` (``detection_rate_epoch0``: the fence detected in epoch 0;
``control_no_fence.detection_rate``: a latent "detected" without the fence, claim 0's false
detection), writes the table between ``<!-- BEGIN GENERATED: noise -->`` markers of docs/testbed.md,
the numbers to ``docs/testbed/noise.csv`` and the figure ``docs/testbed/noise.png``::

    python scripts/testbed_noise.py                 # 1,024 seeds a point (runs what is missing)
    python scripts/testbed_noise.py --seeds 64 --out /tmp/tn --doc /tmp/tn/testbed.md
"""

from __future__ import annotations

import pathlib

from acslwl_jax.output import report

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "testbed.md"
RUNS = ROOT / "outputs" / "testbed_noise"
LEVELS = {"sensor": (0.0, 0.25, 0.5, 1.0), "actuator": (0.25, 0.5, 1.0)}
CALIBRATIONS = ("none", "model_world")


def points(n_seeds: int) -> list[dict]:
    """One dict per run: kind, level, calibration, name, overrides."""
    out = []
    for kind, levels in LEVELS.items():
        for level in levels:
            for cal in CALIBRATIONS:
                out.append({"kind": kind, "level": level, "calibration": cal, "name": f"{kind}_{level:g}_{cal}",
                            "overrides": [f"experiment.n_seeds={n_seeds}", "experiment.max_epochs=1",
                                          "output.trace_seeds=0", f"env.{kind}_noise={level:g}",
                                          f"surprise.calibration={cal}"]})
    return out


def table(runs: pathlib.Path, n_seeds: int):
    """The measured rates of every finished point (a DataFrame)."""
    import pandas as pd

    rows = []
    for p in points(n_seeds):
        s = report.read_summary(runs / p["name"])
        if s is None:
            continue
        det = s.get("detection_rate_epoch0") or {}
        control = pd.read_parquet(runs / p["name"] / "control.parquet")  # the run is DONE (read_summary)
        impossible = control[[f"n_impossible_{v}" for v in ("D", "HA", "BT", "TVF")]].sum(axis=1) > 0
        nf = (s.get("control_no_fence") or {}).get("detection_rate") or {}
        rows.append({"noise": p["kind"], "level": p["level"], "calibration": p["calibration"],
                     "seeds": s["n_seeds"], "fence_detection": det.get("rate"), "fence_lo": det.get("lo"),
                     "fence_hi": det.get("hi"), "false_detection": nf.get("rate"), "false_lo": nf.get("lo"),
                     "false_hi": nf.get("hi"),
                     "false_with_impossible": int((control.detected & impossible).sum()),
                     "false_detected": int(control.detected.sum()),
                     "command": report.command_text(p["overrides"], f"outputs/testbed_noise/{p['name']}")})
    return pd.DataFrame(rows)


def figure(df, out: pathlib.Path) -> pathlib.Path:
    import numpy as np

    from acslwl_jax.output import plots

    fig = plots.figure(7.2, 3.8)
    axes = fig.subplots(1, 2, sharey=True)
    for ax, kind in zip(axes, LEVELS, strict=True):
        for cal, style in zip(CALIBRATIONS, ("-", "--"), strict=True):
            zero = df[(df.noise == "sensor") & (df.level == 0) & (df.calibration == cal)].assign(noise=kind)
            sub = pd_concat(zero, df[(df.noise == kind) & (df.calibration == cal)]).sort_values("level")
            x = sub.level.to_numpy(float)
            for col, lo, hi, color, label in (("fence_detection", "fence_lo", "fence_hi", "tab:blue", "fence detected"),
                                              ("false_detection", "false_lo", "false_hi", "tab:red",
                                               "no-fence false detection")):
                y = sub[col].to_numpy(float)
                err = np.clip([y - sub[lo].to_numpy(float), sub[hi].to_numpy(float) - y], 0, None)
                ax.errorbar(x, y, yerr=err, fmt="o" + style, color=color, capsize=3, ms=4,
                            label=f"{label}, calibration={cal}")
        ax.set_xlabel(f"env.{kind}_noise" + (" (bins of D, HA)" if kind == "sensor" else " (distance units)"))
        ax.set_ylim(-0.02, 1.02)
    axes[0].set_ylabel("share of seeds, epoch 0 (Wilson 95 %)")
    axes[1].legend(fontsize=7, loc="center right")
    fig.suptitle("detection against noise")
    return plots.save_png(fig, out)


def pd_concat(*frames):
    import pandas as pd

    return pd.concat(frames, ignore_index=True)


def section(df, n_seeds: int) -> str:
    """The markdown of the generated block."""
    lines = [f"Epoch 0 of {n_seeds:,} seeds a point (SPEC defaults otherwise), with the fence and its no-fence "
             "control on the same seeds; one noise at a time. `fence detected`: a latent event in epoch 0 "
             "(claim 1's rate); `no-fence false detection`: the control's rate (claim 0: holds when the Wilson "
             "upper bound is <= 0.10). Written by `python scripts/testbed_noise.py`; each row's command is in "
             "`docs/testbed/noise.csv`, e.g.", "", "```bash",
             df.command.iloc[1] if len(df) > 1 else "", "```", "",
             "![detection against noise](testbed/noise.png)", "",
             "`with an impossible outcome`: of the no-fence seeds that \"detect\" a latent variable, those whose "
             "epoch 0 observed an outcome the prior gives probability 0 (`n_impossible_X > 0` for X in D, HA, BT, "
             "TVF; SPEC §8). No threshold, calibrated or not, can absorb such a surprise.", ""]
    show = df.assign(
        **{"fence detected": [report.rate_text({"rate": r, "lo": lo, "hi": hi}, counts=False)
                              for r, lo, hi in zip(df.fence_detection, df.fence_lo, df.fence_hi, strict=True)],
           "no-fence false detection": [report.rate_text({"rate": r, "lo": lo, "hi": hi}, counts=False)
                                        for r, lo, hi in zip(df.false_detection, df.false_lo, df.false_hi,
                                                             strict=True)]})
    pairs = zip(df.false_with_impossible, df.false_detected, strict=True)
    show = show.assign(**{"with an impossible outcome": [f"{k} of {n}" for k, n in pairs]})
    lines.append(report.md_table(show[["noise", "level", "calibration", "seeds", "fence detected",
                                       "no-fence false detection", "with an impossible outcome"]]))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = report.section_parser(__doc__, RUNS, DOC).parse_args(argv)
    if not args.render_only:
        for p in points(args.seeds):
            report.ensure_run(args.out / p["name"], p["overrides"], log=print)
    df = table(args.out, args.seeds)
    (args.doc.parent / "testbed").mkdir(parents=True, exist_ok=True)
    figure(df, args.doc.parent / "testbed" / "noise.png")
    print("wrote", report.publish_section(args.doc, "noise", df, section(df, args.seeds)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
