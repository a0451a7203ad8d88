"""docs/testbed.md, section "A second latent cause" (issue #24 item 2): the fence and an invisible patch.

The patch (``env.patch=true``; ``env.patch_box``, ``env.patch_factor``: by default the box
[0.5, 5.5] x [3.0, 9.5] around the start, where only 30 % of a forward step is carried out) is a
second latent cause the agent cannot see; its only trace is on D and HA. Three runs of the SPEC
defaults on the same seeds, each with its no-fence control (epoch 0 without the fence, the patch
kept where it is on)::

    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 output.dir=outputs/testbed_patch/fence
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 env.patch=true output.dir=outputs/testbed_patch/fence_patch
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 env.patch=true env.patch_factor=0 \
        output.dir=outputs/testbed_patch/fence_patch_stuck      # no forward move at all in the patch

Read from each run's files: detection in epoch 0, the HV's related set (final structure), the
verdicts on the final model; from each control (``control.parquet``): the share of seeds that
"detect" a latent without the fence and the variables their epoch-0 latent events relate. The
engine adds at most one hidden variable (``em.max_hidden`` is not built: docs/testbed.md says why),
so "two HVs" is 0 by construction; what is measured is which cause the one HV is fitted to.

    python scripts/testbed_patch.py                 # 1,024 seeds a run (runs what is missing)
    python scripts/testbed_patch.py --seeds 64 --out /tmp/tp --doc /tmp/tp/testbed.md
"""

from __future__ import annotations

import pathlib

from acslwl_jax.output import report, stats

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "testbed.md"
RUNS = ROOT / "outputs" / "testbed_patch"
VARS = ("D", "HA", "BT", "TVF")


def points(n_seeds: int) -> dict[str, list[str]]:
    """name -> overrides."""
    base = [f"experiment.n_seeds={n_seeds}", "output.trace_seeds=0"]
    return {"fence": base, "fence_patch": [*base, "env.patch=true"],
            "fence_patch_stuck": [*base, "env.patch=true", "env.patch_factor=0"]}


def _sets(rows) -> dict[str, dict]:
    """Shares (Wilson 95 %) of the related sets of the rows that relate any variable, of all rows."""
    cols = [f"related_{v}" for v in VARS]
    names = rows[cols].apply(lambda r: "+".join(v for v, c in zip(VARS, cols, strict=True) if r[c]) or "none",
                             axis=1)
    return {name: stats.rate((names == name).to_numpy()) for name in names.unique()}


def table(runs: pathlib.Path, n_seeds: int):
    import pandas as pd

    rows = []
    for name, overrides in points(n_seeds).items():
        s = report.read_summary(runs / name)
        if s is None:
            continue
        control = pd.read_parquet(runs / name / "control.parquet")
        nf = (s.get("control_no_fence") or {}).get("detection_rate") or {}
        rows.append({
            "run": name, "seeds": s["n_seeds"],
            "detected_epoch0": report.rate_text(s.get("detection_rate_epoch0"), counts=False),
            "hv_added": report.rate_text(s.get("hv_added_rate"), counts=False),
            "final_structures": report.sets_text(s.get("structure_sets")),
            "claims_held": ", ".join(map(str, report.held(s.get("claims")))) or "none",
            "no_fence_detection": report.rate_text(nf, counts=False),
            "no_fence_related": report.sets_text({k: v for k, v in _sets(control).items() if k != "none"}),
            "command": report.command_text(overrides, f"outputs/testbed_patch/{name}"),
            "_nf_k": nf.get("k"), "_n": s["n_seeds"],
            "_dbt_k": ((s.get("structure_sets") or {}).get("D+BT") or {}).get("k", 0),
            "_d_k": ((s.get("structure_sets") or {}).get("D") or {}).get("k", 0),
        })
    return pd.DataFrame(rows)


def section(df, n_seeds: int) -> str:
    lines = [f"{n_seeds:,} seeds a run, SPEC defaults otherwise (10 epochs, the paper's learner), the same seeds "
             "in both runs; each run's no-fence control plays epoch 0 of the same seeds without the fence (the "
             "patch stays). `final structures`: the HV's related set at the end (share of all seeds); `no-fence "
             "related`: the sets the control's epoch-0 latent events relate (share of all seeds). Written by "
             "`python scripts/testbed_patch.py`; commands:", "", "```bash", *df.command, "```", ""]
    show = df.rename(columns={"detected_epoch0": "detected (epoch 0)", "hv_added": "HV added",
                              "final_structures": "final structures", "claims_held": "claims held (final)",
                              "no_fence_detection": "no-fence detection", "no_fence_related": "no-fence related"})
    lines.append(report.md_table(show.drop(columns=["command", *[c for c in show.columns if c.startswith("_")]])))
    lines.append("")
    base = df[df.run == "fence"]
    if len(base):
        b = base.iloc[0]
        for _, r in df[df.run != "fence"].iterrows():
            nf = stats.two_proportions(b._nf_k, b._n, r._nf_k, r._n)
            dbt = stats.two_proportions(b._dbt_k, b._n, r._dbt_k, r._n)
            lines.append(f"- `{r.run}` - `fence`: no-fence detection {100 * nf['diff']:+.1f} pp "
                         f"[{100 * nf['lo']:+.1f}, {100 * nf['hi']:+.1f}], final structure {{D, BT}} "
                         f"{100 * dbt['diff']:+.1f} pp [{100 * dbt['lo']:+.1f}, {100 * dbt['hi']:+.1f}]; an HV "
                         f"relating {{D}} alone (the patch's own set) in {int(r._d_k)} of {int(r._n)} seeds.")
        lines.append("\n(Newcombe intervals of independent samples: the runs share their seeds, so they are "
                     "conservative.)")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = report.section_parser(__doc__, RUNS, DOC).parse_args(argv)
    if not args.render_only:
        for name, overrides in points(args.seeds).items():
            report.ensure_run(args.out / name, overrides, log=print)
    df = table(args.out, args.seeds)
    print("wrote", report.publish_section(args.doc, "patch", df, section(df, args.seeds)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
