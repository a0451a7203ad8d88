"""docs/testbed.md, section "A hidden variable of three values" (issue #24 item 2, ``em.hv_card``).

Four runs of the SPEC defaults on the same 1,024 seeds: the fence alone and the fence with the
invisible patch (``env.patch=true``, docs/testbed.md section 2), each with the paper's binary HV
(``em.hv_card=2``) and with an HV of three values (``em.hv_card=3``; docs/model-choices.md, "An HV
of cardinality 3")::

    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 output.dir=outputs/testbed_card/fence2
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 em.hv_card=3 output.dir=outputs/testbed_card/fence3
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 env.patch=true output.dir=outputs/testbed_card/patch2
    acslwl-run experiment.n_seeds=1024 output.trace_seeds=0 env.patch=true em.hv_card=3 \\
        output.dir=outputs/testbed_card/patch3

Read from each run: the verdicts on the final model and the behaviour (bumps and reach at epoch 0
and at each seed's final epoch); from the K = 3 runs' ``cpts.npz``: how the fits share the active
mass between the two non-zero values (``m_k``, :func:`acslwl_jax.output.stream.binary_bt`) and where
each value lives in the learned ``P(HV = k | BT_t, D_t)`` of the {D, BT} seeds.

    python scripts/testbed_card.py                  # 1,024 seeds a run (runs what is missing)
    python scripts/testbed_card.py --seeds 64 --out /tmp/tc --doc /tmp/tc/testbed.md
"""

from __future__ import annotations

import pathlib

import numpy as np

from acslwl_jax.output import report, stats

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "testbed.md"
RUNS = ROOT / "outputs" / "testbed_card"
IN_USE = 0.1  # a non-zero value is "in use" when it holds at least this share of the fit's active mass


def points(n_seeds: int) -> dict[str, list[str]]:
    """name -> overrides."""
    base = [f"experiment.n_seeds={n_seeds}", "output.trace_seeds=0"]
    return {"fence2": base, "fence3": [*base, "em.hv_card=3"],
            "patch2": [*base, "env.patch=true"], "patch3": [*base, "env.patch=true", "em.hv_card=3"]}


def value_shares(cpts: dict) -> np.ndarray:
    """``m_k`` per seed, float[n, K - 1]: the share of the fit's active mass held by value k
    (``sum_x n(x) P(HV=k | x) / sum_x n(x) P(HV != 0 | x)``; NaN where the fit saw no active mass)."""
    used = (np.asarray(cpts["hv_visits"], np.float64)[..., None] * cpts["hv_values"]).sum(axis=(1, 2, 3, 4))
    total = used.sum(axis=-1, keepdims=True)
    return np.where(total > 0, used / np.where(total > 0, total, 1.0), np.nan)


def table(runs: pathlib.Path, n_seeds: int):
    import pandas as pd

    from acslwl_jax.output import stream

    rows, where = [], {}
    for name, overrides in points(n_seeds).items():
        s = report.read_summary(runs / name)
        if s is None:
            continue
        row = {
            "run": name, "HV values": 3 if name.endswith("3") else 2, "seeds": s["n_seeds"],
            "HV added": report.rate_text(s.get("hv_added_rate"), counts=False),
            "final structures": report.sets_text(s.get("structure_sets")),
            "claims held (final)": ", ".join(map(str, report.held(s.get("claims")))) or "none",
            "bumps: epoch 0 / final": f"{s['before']['bumps']['mean']:.1f} / {s['after']['bumps']['mean']:.1f}",
            "reach: final": report.rate_text(s["after"].get("reached"), counts=False),
            "both values in use": "",
            "command": report.command_text(overrides, f"outputs/testbed_card/{name}"),
        }
        if row["HV values"] == 3:
            cpts = stream.read_cpts(runs / name, keys=("hv_values", "hv_visits", "structure"))
            m = value_shares(cpts)
            seen = ~np.isnan(m[:, 0])
            both = seen & np.all(np.nan_to_num(m) >= IN_USE, axis=1)
            row["both values in use"] = report.rate_text(stats.rate(both[seen]), counts=True)
            st = cpts["structure"]
            exact = st[:, 0] & st[:, 2] & ~st[:, 1] & ~st[:, 3]  # the structure {D, BT}
            hv = np.asarray(cpts["hv_values"], np.float64)[exact][:, :, 0, :, 0, :]  # [k, d, bt, value - 1]
            where[name] = (hv.mean(axis=0), int(exact.sum()))
        rows.append(row)
    return pd.DataFrame(rows), where


COMPARED = ("bumps, epoch 9", "reached, epoch 9", "converged (experiment.stop; stop_epoch >= 0)")


def differences(runs: pathlib.Path) -> list[str]:
    """Three values minus two, fence and patch, by :func:`acslwl_jax.compare` (Welch / Newcombe, Holm)."""
    import acslwl_jax as ax

    lines = []
    for a, b in (("fence2", "fence3"), ("patch2", "patch3")):
        if not all(report.read_summary(runs / n) is not None for n in (a, b)):
            continue
        lines += report.difference_lines(ax.compare(runs / a, runs / b, labels=[a, b], epochs=[9]), COMPARED)
    return lines


def section(df, where: dict, n_seeds: int, diffs: list[str] = ()) -> str:
    lines = [f"{n_seeds:,} seeds a run, SPEC defaults otherwise (10 epochs, the paper's learner), the same seeds in "
             "every run. `both values in use`: among the seeds whose final fit saw active mass, the share where each "
             f"non-zero value holds at least {100 * IN_USE:g} % of it (`m_k`, docs/model-choices.md). Claim 3 with "
             "three values asks for P(HV != 0 | BT=1, D=d) above its uniform-prior value 2/3. Written by "
             "`python scripts/testbed_card.py`; commands:", "", "```bash", *df.command, "```", ""]
    lines.append(report.md_table(df.drop(columns=["command"])))
    if diffs:
        lines += ["", "Three values against two on the same seeds (`acslwl_jax.compare`; epoch 9 is the last "
                  "epoch; Holm's correction within each pair's table):", "", *diffs]
    for name, (mean, k) in where.items():
        lines += ["", f"`{name}`: the learned P(HV = k | BT_t, D_t), mean over its {k} {{D, BT}} seeds "
                  "(rows k = 1, 2 and BT_t; columns D_t = 0..4):", "",
                  "| k | BT_t | D=0 | D=1 | D=2 | D=3 | D=4 |", "|---|---|---|---|---|---|---|"]
        for value in range(mean.shape[-1]):
            for bt in range(2):
                cells = " | ".join(f"{mean[d, bt, value]:.3f}" for d in range(mean.shape[0]))
                lines.append(f"| {value + 1} | {bt} | {cells} |")
    return "\n".join(lines) + "\n"


def figure(where: dict, out: pathlib.Path) -> pathlib.Path | None:
    """Heat maps of the learned P(HV = k | BT_t, D_t), mean over each K = 3 run's {D, BT} seeds: one row
    of panels per run, one panel per value k."""
    from acslwl_jax.output import plots

    if not where:
        return None
    fig = plots.figure(7.2, 1.9 * len(where) + 0.6)
    axes = fig.subplots(len(where), 2, squeeze=False)
    for row, (name, (mean, k)) in zip(axes, where.items(), strict=True):
        for ax, value in zip(row, range(mean.shape[-1]), strict=True):
            im = ax.imshow(mean[..., value].T, vmin=0.0, vmax=1.0, cmap="viridis", origin="lower", aspect="auto")
            ax.set_xticks(range(mean.shape[0]))
            ax.set_yticks([0, 1])
            ax.set_xlabel("D_t")
            ax.set_ylabel("BT_t")
            ax.set_title(f"{name}: P(HV = {value + 1} | BT_t, D_t), {k} seeds", fontsize=8)
            for d in range(mean.shape[0]):
                for bt in range(2):
                    ax.text(d, bt, f"{mean[d, bt, value]:.2f}", ha="center", va="center", fontsize=7,
                            color="white" if mean[d, bt, value] < 0.6 else "black")
    fig.colorbar(im, ax=axes, shrink=0.8)
    return plots.save_png(fig, out)


def main(argv=None) -> int:
    args = report.section_parser(__doc__, RUNS, DOC).parse_args(argv)
    if not args.render_only:
        for name, overrides in points(args.seeds).items():
            report.ensure_run(args.out / name, overrides, log=print)
    df, where = table(args.out, args.seeds)
    (args.doc.parent / "testbed").mkdir(parents=True, exist_ok=True)
    figure(where, args.doc.parent / "testbed" / "hv_card.png")
    text = section(df, where, args.seeds, differences(args.out))
    print("wrote", report.publish_section(args.doc, "hv_card", df, text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
