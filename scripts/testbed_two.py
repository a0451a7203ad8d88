"""docs/testbed.md, section "Two hidden variables" (issue #24 item 2, ``em.max_hidden``).

Eight runs of the SPEC defaults on the same 1,024 seeds: the fence alone and the fence with the
invisible patch (``env.patch=true``), each with the paper's one HV (``em.max_hidden=1``) and with up
to two (``em.max_hidden=2``): under the default rules, with the stricter rule for adding the second
(``em.hv2_rule=new_variable``), and with the second HV started on every influenced transition
(``em.hv2_init=influenced``; docs/model-choices.md, "Two hidden variables")::

    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 output.dir=outputs/testbed_two/fence_one
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 em.max_hidden=2 output.dir=outputs/testbed_two/fence_two
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 em.max_hidden=2 em.hv2_rule=new_variable \\
        output.dir=outputs/testbed_two/fence_new
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 em.max_hidden=2 em.hv2_init=influenced \\
        output.dir=outputs/testbed_two/fence_inf
    (the same four with env.patch=true: patch_one, patch_two, patch_new, patch_inf)

and, on seeds no other run used (``experiment.seed=1``), ``patch_one_seed1`` and ``patch_inf_seed1``:
the confirmation of what ``patch_inf`` showed on the first seeds.

Read from each run: the verdicts on the final model (they read HV1, the paper's HV) and the behaviour;
from the ``em.max_hidden=2`` runs' ``cpts.npz``: how often a second HV is added, when, and the related
sets of the two HVs (the issue's ideal: {BT, D} for the fence and {D} for the patch). The fence-alone
run is the control: there is no second cause in it, so every second HV it adds is a false one.

    python scripts/testbed_two.py                  # 1,024 seeds a run (runs what is missing)
    python scripts/testbed_two.py --seeds 64 --out /tmp/tt --doc /tmp/tt/testbed.md
"""

from __future__ import annotations

import collections
import pathlib

import numpy as np

from acslwl_jax.output import report, stats
from acslwl_jax.vocab import OBS_NAMES

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "testbed.md"
RUNS = ROOT / "outputs" / "testbed_two"


def points(n_seeds: int) -> dict[str, list[str]]:
    """name -> overrides."""
    base = [f"experiment.n_seeds={n_seeds}", "output.trace_seeds=0"]
    two, new = ["em.max_hidden=2"], ["em.max_hidden=2", "em.hv2_rule=new_variable"]
    inf = ["em.max_hidden=2", "em.hv2_init=influenced"]
    return {"fence_one": base, "fence_two": [*base, *two], "fence_new": [*base, *new], "fence_inf": [*base, *inf],
            "patch_one": [*base, "env.patch=true"], "patch_two": [*base, "env.patch=true", *two],
            "patch_new": [*base, "env.patch=true", *new], "patch_inf": [*base, "env.patch=true", *inf],
            # seeds no other run used (experiment.seed=1): the confirmation of patch_inf's reach
            "patch_one_seed1": [*base, "env.patch=true", "experiment.seed=1"],
            "patch_inf_seed1": [*base, "env.patch=true", *inf, "experiment.seed=1"]}


def set_names(structure: np.ndarray) -> np.ndarray:
    """``D+BT``-style names of bool[n, 4] sets (``none`` for the empty set)."""
    return np.array(["+".join(np.asarray(OBS_NAMES)[row]) or "none" for row in np.asarray(structure, bool)])


def second_hv(cpts: dict) -> dict:
    """The second HV of an ``em.max_hidden=2`` run: ``added`` (bool[n]), ``epoch`` (int[n], -1: none),
    ``first`` and ``second`` (set names of HV1 and HV2 per seed), ``holds_d`` (bool[n], D is in HV2's set)
    and ``new`` (bool[n], HV2's set holds a variable HV1's does not); with ``hv``, ``hv2`` and ``hv_visits``
    also ``active1``, ``active2`` (float[n]): ``sum_x n(x) P(HVk = 1 | x) / sum_x n(x)``, the HV's mean
    activity over the transitions of the last fit."""
    d2 = np.asarray(cpts["detect2_epoch"])
    s1, s2 = np.asarray(cpts["structure"], bool), np.asarray(cpts["structure2"], bool)
    out = {"added": d2 >= 0, "epoch": d2, "first": set_names(s1), "second": set_names(s2),
           "holds_d": s2[:, 0], "new": np.any(s2 & ~s1, axis=1)}
    if "hv_visits" in cpts:  # each HV's activity over the states its last fit saw
        n = np.asarray(cpts["hv_visits"], np.float64)
        total = np.maximum(n.sum(axis=(1, 2, 3, 4)), 1.0)
        for key, hv in (("active1", cpts["hv"]), ("active2", cpts["hv2"])):
            out[key] = (n * np.asarray(hv, np.float64)).sum(axis=(1, 2, 3, 4)) / total
    return out


def pair_shares(two: dict, most: int = 4) -> str:
    """The most common (HV1, HV2) set pairs among the seeds with two HVs, with Wilson intervals."""
    added = two["added"]
    pairs = np.array([f"{{{a.replace('+', ', ')}}} + {{{b.replace('+', ', ')}}}"
                      for a, b in zip(two["first"][added], two["second"][added], strict=True)])
    if len(pairs) == 0:
        return "–"
    common = collections.Counter(pairs.tolist()).most_common(most)
    return ", ".join(f"{p} {report.rate_text(stats.rate(pairs == p), counts=False)}" for p, _ in common)


def table(runs: pathlib.Path, n_seeds: int):
    import pandas as pd

    from acslwl_jax.output import stream

    rows = []
    for name, overrides in points(n_seeds).items():
        s = report.read_summary(runs / name)
        if s is None:
            continue
        row = {
            "run": name, "max HVs": 2 if "em.max_hidden=2" in overrides else 1,
            "HV2 rule": "new_variable" if "em.hv2_rule=new_variable" in overrides else
                        "differs" if "em.max_hidden=2" in overrides else "",
            "HV2 start": "influenced" if "em.hv2_init=influenced" in overrides else
                         "residual" if "em.max_hidden=2" in overrides else "", "seeds": s["n_seeds"],
            "HV1 added": report.rate_text(s.get("hv_added_rate"), counts=False),
            "HV1 final sets": report.sets_text(s.get("structure_sets"), most=3),
            "HV2 added": "", "HV2 added in epoch (median)": "", "(HV1, HV2) sets, seeds with two HVs": "",
            "HV1 {D, BT} and HV2 {D}": "", "HV2 holds D": "", "HV2 holds a variable HV1 does not": "",
            "P(HV1 = 1) / P(HV2 = 1) on the fit's data": "",
            "claims held (final)": ", ".join(map(str, report.held(s.get("claims")))) or "none",
            "bumps: epoch 0 / final": f"{s['before']['bumps']['mean']:.1f} / {s['after']['bumps']['mean']:.1f}",
            "reach: final": report.rate_text(s["after"].get("reached"), counts=False),
            "command": report.command_text(overrides, f"outputs/testbed_two/{name}"),
        }
        if row["max HVs"] == 2:
            two = second_hv(stream.read_cpts(runs / name, keys=("structure", "structure2", "detect2_epoch", "hv",
                                                                  "hv2", "hv_visits")))
            row["HV2 added"] = report.rate_text(stats.rate(two["added"]), counts=True)
            if two["added"].any():
                row["HV2 added in epoch (median)"] = f"{np.median(two['epoch'][two['added']]):g}"
            row["(HV1, HV2) sets, seeds with two HVs"] = pair_shares(two)
            ideal = two["added"] & (two["first"] == "D+BT") & (two["second"] == "D")
            row["HV1 {D, BT} and HV2 {D}"] = report.rate_text(stats.rate(ideal), counts=True)
            row["HV2 holds D"] = report.rate_text(stats.rate(two["holds_d"]), counts=True)
            row["HV2 holds a variable HV1 does not"] = report.rate_text(stats.rate(two["new"]), counts=True)
            a = two["added"]
            if a.any():
                row["P(HV1 = 1) / P(HV2 = 1) on the fit's data"] = (f"{two['active1'][a].mean():.3f} / "
                                                                     f"{two['active2'][a].mean():.4f}")
        rows.append(row)
    return pd.DataFrame(rows)


COMPARED = ("bumps, epoch 9", "reached, epoch 9", "converged (experiment.stop; stop_epoch >= 0)")


def differences(runs: pathlib.Path) -> list[str]:
    """Two HVs minus one, fence and patch, by :func:`acslwl_jax.compare` (Welch / Newcombe, Holm)."""
    import acslwl_jax as ax

    lines = []
    for a, b in (("fence_one", "fence_two"), ("fence_one", "fence_new"), ("fence_one", "fence_inf"),
                 ("patch_one", "patch_two"), ("patch_one", "patch_new"), ("patch_one", "patch_inf"),
                 ("patch_one_seed1", "patch_inf_seed1")):
        if not all(report.read_summary(runs / n) is not None for n in (a, b)):
            continue
        lines += report.difference_lines(ax.compare(runs / a, runs / b, labels=[a, b], epochs=[9]), COMPARED)
    return lines


def section(df, n_seeds: int, diffs: list[str] = ()) -> str:
    lines = [f"{n_seeds:,} seeds a run, SPEC defaults otherwise (10 epochs, the paper's learner), the same seeds in "
             "every run. A second HV is added at the end of an epoch played with HV1 whose latent events relate a "
             "non-empty set that differs from HV1's (`em.hv2_rule=differs`, the default) or that holds a variable "
             "HV1's does not (`new_variable`). HV2 starts on the influenced transitions HV1's fit leaves (`em.hv2_init="
             "residual`, the default) or on all of them (`influenced`; docs/model-choices.md, \"Two hidden "
             "variables\"). The claims read "
             "HV1. `P(HVk = 1) on the fit's data`: the HV's activity averaged over the transitions of each seed's "
             "last fit (`sum_x n(x) P(HVk = 1 | x) / sum_x n(x)`), mean over the seeds with two HVs. "
             "The `fence_*` runs are the control: the fence is the only latent cause there, so every second "
             "HV they add is a false one. Written by "
             "`python scripts/testbed_two.py`; commands:", "", "```bash", *df.command, "```", ""]
    lines.append(report.md_table(df.drop(columns=["command"])))
    if diffs:
        lines += ["", "Two HVs against one on the same seeds (`acslwl_jax.compare`; epoch 9 is the last epoch; "
                  "Holm's correction within each pair's table):", "", *diffs]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    args = report.section_parser(__doc__, RUNS, DOC).parse_args(argv)
    if not args.render_only:
        for name, overrides in points(args.seeds).items():
            report.ensure_run(args.out / name, overrides, log=print)
    df = table(args.out, args.seeds)
    text = section(df, args.seeds, differences(args.out))
    print("wrote", report.publish_section(args.doc, "two_hv", df, text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
