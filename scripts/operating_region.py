"""Generate docs/operating-region.md: where does learning to detour emerge? (issues #20, #25).

Reads, and runs where missing (each run through ``python -m acslwl_jax.cli``, skipped when DONE):

* the second design-space search (``acslwl-search``, conf/search/detour.yaml: NSGA-II over the
  final-model claims, 512 seeds a trial, ``experiment.seed=0``): every finished trial's overrides,
  objectives and claims (``claims``, and ``claims_last`` rescored from the trial's own tables where a
  trial predates it), with its stop-epoch selection check (``convergence["stop_selection"]``);
* the confirmation on seeds the search never saw (``experiment.seed=1``, ``--confirm-seeds`` seeds):
  the SPEC defaults and the named variants of :data:`CONFIRM`.

    python scripts/operating_region.py --study multirun/detour_search      # run what is missing, write the doc
    python scripts/operating_region.py --render-only                       # only rewrite the doc

*Learning to detour* is claims 6 and 7 holding at the final model (SPEC §7), read in both ``claims``
(after = each seed's convergence epoch, or its last) and ``claims_last`` (after = every seed's last
epoch: the stop rule does not pick it; docs/model-choices.md). Every number in the doc is read from
the runs' own files (``report.read_summary``, verified against each run's ``DONE``); the formatting is
acslwl_jax/output/report.py's.
"""

from __future__ import annotations

import argparse
import json
import pathlib

from acslwl_jax.output import report

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "operating-region.md"
FIG = ROOT / "docs" / "operating-region"
STUDY = ROOT / "multirun" / "detour_search"
RUNS = ROOT / "outputs" / "operating_region"
CONFIRM_SEED = 1  # experiment.seed of the confirmation runs (the search: 0)
CONFIRM = {"spec_defaults": [], "detour_tied": ["+variant=detour_tied"],
           "detour_refit": ["+variant=detour_refit"]}  # name -> overrides
#: The parity check of a learner whose policy alternates between epochs: the same fresh seeds with an
#: eleventh epoch, so that the run's last epoch falls on the other phase (name -> overrides, seeds).
PARITY = {"detour_refit_11_epochs": (["+variant=detour_refit", "experiment.max_epochs=11"], 1024)}
OBJECTIVES = (("claims_held", 1), ("detour_margin", 1), ("false_detection", -1))  # (name, +1 max / -1 min)
SHOWN = ("em.tying", "em.refit_every", "agent.horizon", "agent.gamma", "em.data", "agent.p", "surprise.alpha",
         "agent.zero_mass", "em.kappa")
CLAIM_SHORT = {0: "0 specificity (no fence)", 1: "1 detection", 2: "2 related = {BT, D}",
               3: "3 P(HV | BT, D) shape", 4: "4 BT marginal", 5: "5 surprises drop",
               6: "6 fewer bumps, sooner past", 7: "7 target reached"}


def confirm_runs(n_seeds: int) -> dict[str, list[str]]:
    """name -> overrides of the confirmation runs (fresh seeds, no trace)."""
    base = [f"experiment.seed={CONFIRM_SEED}", f"experiment.n_seeds={n_seeds}", "output.trace_seeds=0"]
    return {name: [*extra, *base] for name, extra in CONFIRM.items()}


def parity_runs() -> dict[str, list[str]]:
    """name -> overrides of the parity checks (:data:`PARITY`; fresh seeds, no trace)."""
    return {name: [*extra, f"experiment.seed={CONFIRM_SEED}", f"experiment.n_seeds={n}", "output.trace_seeds=0"]
            for name, (extra, n) in PARITY.items()}


def detours(claims) -> bool:
    """Learning to detour on one claim list: claims 6 and 7 hold."""
    return {6, 7} <= set(report.held(claims))


def study_trials(study_dir: pathlib.Path) -> list[dict]:
    """The finished trials of a study directory (``trials/*``), in trial order: the search parameters,
    the objectives, the claims on the final model and at every seed's last epoch, the stop selection."""
    from acslwl_jax.output import claims as claims_lib
    from acslwl_jax.output import objective

    trials = []
    for run in sorted(study_dir.glob("trials/*/run.json")):
        s = report.read_summary(run.parent)
        if s is None or not s.get("claims"):
            continue
        info = json.loads(run.read_text())
        params = {}
        for o in info.get("overrides", []):
            k, _, v = o.partition("=")
            if k.startswith(("agent.", "utility.", "surprise.", "em.")) and k != "surprise.calibration_seeds":
                params[k] = v
        last = s.get("claims_last")
        if last is None:  # a trial that predates claims_last: rescored from its own tables
            last = claims_lib.as_records(claims_lib.evaluate_run(run.parent, after=claims_lib.LAST))
        sel = (s.get("convergence") or {}).get("stop_selection")
        if sel is None and "stop_selection" not in (s.get("convergence") or {}):
            import pandas as pd

            sel = claims_lib.stop_selection(pd.read_parquet(run.parent / "seeds.parquet"))
        names = [n for n, _ in OBJECTIVES]
        values = dict(zip(names, objective.values(names, s["claims"]), strict=True))
        trials.append({"trial": int(run.parent.name), "params": params, "claims": s["claims"], "last": last,
                       "values": values, "selection": sel, "summary": s})
    return trials


def pareto_front(trials: list[dict]) -> list[dict]:
    """The trials no other trial dominates on :data:`OBJECTIVES` (at least as good on all, better on one)."""
    def key(t):
        return [sign * t["values"][name] for name, sign in OBJECTIVES]

    def dominates(a, b):
        return all(x >= y for x, y in zip(a, b, strict=True)) and any(x > y for x, y in zip(a, b, strict=True))

    return [t for t in trials if not any(dominates(key(u), key(t)) for u in trials if u is not t)]


def _short(v: str) -> str:
    try:
        return f"{float(v):.3g}"
    except ValueError:
        return v


def what_was_learned(s: dict) -> str:
    """One sentence on what a run's verdicts rest on: who added a hidden variable and what it relates,
    and how often the target is reached before any learning."""
    sets = sorted((s.get("structure_sets") or {}).items(), key=lambda kv: -kv[1]["k"])
    top = ", ".join(f"{{{k.replace('+', ', ')}}} {100 * v['rate']:.1f} %" if k != "none" else
                    f"no HV {100 * v['rate']:.1f} %" for k, v in sets[:3])
    reach0 = ((s.get("before") or {}).get("reached") or {}).get("rate")
    c6 = report.by_id(s.get("claims")).get(6) or {}
    return (f"The hidden variable is added on {report.rate_text(s.get('hv_added_rate'), counts=False)} of the "
            f"seeds (final structures: {top}); claims 5-7 pair the {c6.get('n', 0):,} seeds with an HV in their "
            f"final epoch; the target is reached in epoch 0, before any learning, by "
            f"{'–' if reach0 is None else f'{100 * reach0:.1f} %'} of the seeds.")


def trial_row(t: dict) -> dict:
    """One row of the trials table."""
    sel = t["selection"]
    gap = "–" if not sel else report.signed_interval(sel['bumps'])
    row = {"trial": t["trial"]}
    row.update({k.split(".")[1]: _short(t["params"].get(k, "–")) for k in SHOWN})
    row.update({"claims held": t["values"]["claims_held"], "detour margin": f"{t['values']['detour_margin']:.3g}",
                "no-fence detection": f"{t['values']['false_detection']:.3g}",
                "holds (final)": ", ".join(map(str, report.held(t["claims"]))) or "–",
                "holds (last epoch)": ", ".join(map(str, report.held(t["last"]))) or "–",
                "stop selection: bumps, replays - stop epoch": gap,
                "bumps: epoch 0; the last two": _curve_text(t["summary"]),
                "reach: epoch 0 → last": _reach_text(t["summary"])})
    return row


def _curve_points(s: dict) -> list[dict]:
    return (s.get("learning_curve") or {}).get("epochs") or []


def _curve_text(s: dict) -> str:
    """Mean bumps of epoch 0 and of the last two epochs (an alternation between two policies shows as
    a large gap between the last two: a verdict on the last epoch alone then depends on its parity)."""
    e = _curve_points(s)
    if len(e) < 3:
        return "–"
    return f"{e[0]['bumps']['mean']:.1f}; {e[-2]['bumps']['mean']:.1f}, {e[-1]['bumps']['mean']:.1f}"


def _reach_text(s: dict) -> str:
    e = _curve_points(s)
    return "–" if not e else f"{100 * e[0]['reached']['rate']:.0f}% → {100 * e[-1]['reached']['rate']:.0f}%"


def learning_curves_figure(curves: dict[str, dict], out: pathlib.Path) -> pathlib.Path:
    """Bumps and reach per epoch (95 % intervals) of several runs' ``summary["learning_curve"]``."""
    import numpy as np

    from acslwl_jax.output import plots

    fig = plots.figure(6.4, 5.6)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    for name, summary in curves.items():
        c = plots.learning_curve(summary)
        e, m, r = c.epoch.to_numpy(), c.bumps_mean.to_numpy(np.float64), c.reached_rate.to_numpy(np.float64)
        ax1.errorbar(e, m, yerr=np.clip([m - c.bumps_lo, c.bumps_hi - m], 0, None), fmt="o-", capsize=3, ms=4,
                     label=f"{name} ({int(c.n.max())} seeds)")
        ax2.errorbar(e, r, yerr=np.clip([r - c.reached_lo, c.reached_hi - r], 0, None), fmt="o-", capsize=3, ms=4,
                     label=name)
    ax1.set_ylabel("bumps per epoch\n(mean, 95 %)")
    ax1.legend(fontsize=8)
    ax2.set_ylabel("target reached\n(Wilson 95 %)")
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_xlabel("epoch")
    fig.suptitle("learning curves on fresh seeds (experiment.seed=1)")
    return plots.save_png(fig, out)



PHASES = {  # name -> (title, what it asks); the grids of scripts/phase_diagram.py
    "tying_horizon": ("`em.tying` x `agent.horizon`",
                      "the two levers of SPEC §5 on the paper's learner (SPEC defaults otherwise)"),
    "refit_tying": ("`em.refit_every` x `em.tying`",
                    "refits within an epoch (K = 25 of t_max = 100 steps) with and without tying, horizon 1"),
    "refit_horizon": ("`em.refit_every` x `agent.horizon`",
                      "refits within an epoch (K = 25) with the one-step and the five-step planner, no tying"),
}


def phase_section(name: str, fig_dir: pathlib.Path = FIG) -> list[str]:
    """The markdown of one phase diagram (``scripts/phase_diagram.py --name NAME``), [] when it has not run."""
    import pandas as pd

    csv, meta_path = fig_dir / name / "phase_diagram.csv", fig_dir / name / "phase_diagram.json"
    if not csv.exists() or not meta_path.exists():
        return []
    df, meta = pd.read_csv(csv, dtype=str), json.loads(meta_path.read_text())
    title, asks = PHASES.get(name, (name, ""))
    out = [f"## Phase diagram: {title}", "",
           f"{asks[:1].upper() + asks[1:]}; {', '.join(f'{n:,}' for n in map(int, meta['seeds']))} seeds a point, "
           "`experiment.seed=0`. Command:", "", "```bash", meta["command"], "```", ""]
    f = lambda v, d=2: "–" if v in (None, "", "nan") else f"{float(v):.{d}f}"  # noqa: E731
    rows = []
    for _, r in df.iterrows():
        rows.append({meta["x"]: r[meta["x"]], meta["y"]: r[meta["y"]],
                     "reach epoch 0": f"{100 * float(r.reach_before):.1f}%",
                     "reach last epoch": f"{100 * float(r.reach_last):.1f}% [{100 * float(r.reach_last_lo):.1f}, "
                                         f"{100 * float(r.reach_last_hi):.1f}]",
                     "bumps epoch 0 → last": f"{f(r.bumps_before)} → {f(r.bumps_last)}",
                     "claim 6: bumps after - before": f"{f(r.claim6_diff)} [{f(r.claim6_lo)}, {f(r.claim6_hi)}]",
                     "{D, BT}": f"{100 * float(r.d_bt_share):.1f}%",
                     "holds (final)": (r.held_ids if isinstance(r.held_ids, str) else "") or "–",
                     "holds (last epoch)": (r.held_ids_last if isinstance(r.held_ids_last, str) else "") or "–",
                     "learns to detour": "**yes**" if r.learns_to_detour == "True" else "no",
                     "wall s": f(r.wall_s, 0)})
    out += [report.md_table(pd.DataFrame(rows)), ""]
    num = lambda c: pd.to_numeric(df[c])  # noqa: E731
    label = lambda r: f"{meta['x']}={r[meta['x']]}, {meta['y']}={r[meta['y']]}"  # noqa: E731
    yes = [label(r) for _, r in df.iterrows() if r.learns_to_detour == "True"]
    best = df.loc[num("reach_last").idxmax()]
    fell = df[num("reach_last_hi") < num("reach_before")]
    out += ["- Learning to detour (claims 6 and 7 in `claims` and `claims_last`): "
            + (", ".join(yes) if yes else "at no point of the grid") + ".",
            f"- Highest reach in the last epoch: {100 * float(best.reach_last):.1f}% at {label(best)} (epoch 0: "
            f"{100 * float(best.reach_before):.1f}%).",
            f"- Points whose last-epoch reach lies below their epoch-0 reach (upper bound below it): {len(fell)} of "
            f"{len(df)}" + (f" ({'; '.join(label(r) for _, r in fell.iterrows())}): the learning undoes a detour the "
                            "planner found before it" if len(fell) else "") + ".", ""]
    for fig in ("reach_last", "claim6_diff"):
        if (fig_dir / name / f"phase_{fig}.png").exists():
            out.append(f"![{fig}](operating-region/{name}/phase_{fig}.png)")
    return out + [""]


def render(study_dir: pathlib.Path, runs: pathlib.Path, n_confirm: int, n_trials_goal: int) -> str:
    import pandas as pd

    trials = study_trials(study_dir)
    front = pareto_front(trials)
    conf = {name: report.read_summary(runs / name) for name in confirm_runs(n_confirm)}
    conf = {k: v for k, v in conf.items() if v is not None}
    lines: list[str] = []
    add = lines.append
    add("# Operating region: where does learning to detour emerge?")
    add("")
    add("Generated by `python scripts/operating_region.py` (issues #20, #25); do not edit by hand. Every")
    add("number is read from the runs' own `summary.json` / `run.json` / tables, and the command of each run")
    add("is written next to it. The claims are SPEC §7's, scored by `acslwl_jax/output/claims.py`, **8** in")
    add("all. *Learning to detour* = claims 6 and 7 hold at the final model. Because the stop rule picks the")
    add("convergence epoch (it fires after an episode that left the policy unchanged), every result is read")
    add("twice: `claims` (after = each seed's convergence epoch, or its last) and `claims_last` (after = every")
    add("seed's last epoch, where a converged seed replays its frozen final model on fresh keys);")
    add("docs/model-choices.md, \"claims_last\".")
    add("")

    # ---- the short answer
    both = [t for t in trials if detours(t["claims"]) and detours(t["last"])]
    only_final = [t for t in trials if detours(t["claims"]) and not detours(t["last"])]
    add("## The answer")
    add("")
    add(f"- Search (acslwl-search, conf/search/detour.yaml, 512 seeds a trial, `experiment.seed=0`): "
        f"{len(trials)} finished trials of the {n_trials_goal} the study asks for. Claims 6 and 7 hold in "
        f"`claims` and in `claims_last` in {len(both)} of them"
        + (f" (trials {', '.join(str(t['trial']) for t in both)})" if both else "")
        + f"; in `claims` alone in {len(only_final)} more"
        + (f" (trials {', '.join(str(t['trial']) for t in only_final)}: the stop rule's selection, see the "
           "table's last column)" if only_final else "") + ".")
    for name, s in conf.items():
        fin, last = detours(s.get("claims")), detours(s.get("claims_last"))
        add(f"- Confirmation of `{name}` on {s['n_seeds']:,} fresh seeds (`experiment.seed={CONFIRM_SEED}`): "
            f"learning to detour {'**holds**' if fin and last else '**does not hold**'} "
            f"(claims 6 and 7 on the final model: {'both hold' if fin else 'not both'}; at the last epoch: "
            f"{'both hold' if last else 'not both'}). " + what_was_learned(s))
    for name, (extra, _) in PARITY.items():
        s11 = report.read_summary(runs / name)
        if s11 is not None:
            ok = detours(s11.get("claims")) and detours(s11.get("claims_last"))
            add(f"- Parity check of `{extra[0].split('=', 1)[1]}` (the same fresh seeds, {s11['n_seeds']:,} of them, "
                f"with an eleventh epoch): learning to detour {'**holds**' if ok else '**does not hold**'}; see "
                "\"Parity check\" below.")
    add("")

    # ---- confirmation
    best = conf.get("detour_tied")
    if best is not None:
        add("## Confirmation on fresh seeds")
        add("")
        add(f"confirmed: {len(report.held(best.get('claims')))} of 8 claims hold")
        add("")
        add(f"`+variant=detour_tied` (conf/variant/detour_tied.yaml; `+variant=detour` names it since this "
            f"confirmation, conf/variant/detour.yaml) on {best['n_seeds']:,} seeds with "
            f"`experiment.seed={CONFIRM_SEED}` (the search used `experiment.seed=0`: disjoint seeds); the count "
            "above is of the final-model verdicts (`claims`) only. The SPEC defaults on the same seeds beside "
            "it. Verdict, statistic, 95 % interval and seeds:")
        add("")
        rows = []
        for cid, label in CLAIM_SHORT.items():
            row = {"claim": label}
            for name, s in conf.items():
                fin, first, last = (report.by_id(s.get(k)) for k in ("claims", "claims_first", "claims_last"))
                row[f"`{name}` final"] = report.claim_cell(fin.get(cid))
                row[f"`{name}` last epoch"] = report.claim_cell(last.get(cid))
                row[f"`{name}` first HV epoch"] = (first.get(cid) or {}).get("verdict", "–")
            rows.append(row)
        add(report.md_table(pd.DataFrame(rows)))
        add("")
        for name, s in conf.items():
            conv, curve = s.get("convergence") or {}, s.get("learning_curve") or {}
            sel = conv.get("stop_selection")
            add(f"- `{name}`: converged {report.rate_text(conv.get('converged_share'))}; improved_share "
                f"{report.rate_text(curve.get('improved_share'))}"
                + (f"; stop selection over {sel['n']:,} seeds with replays: bumps "
                   f"{report.signed_interval(sel['bumps'])}, reach {100 * sel['reached']['value']:+.1f} pp"
                   if sel else "")
                + f"; no-fence detection {report.rate_text((s.get('control_no_fence') or {}).get('detection_rate'))}.")
        add("")
        add("Commands:")
        add("")
        add("```bash")
        for name, overrides in confirm_runs(best["n_seeds"]).items():
            if name in conf:
                add(report.command_text(overrides, f"outputs/operating_region/{name}"))
        add("```")
        add("")
        FIG.mkdir(parents=True, exist_ok=True)
        learning_curves_figure(conf, FIG / "learning_curves.png")
        add("![learning curves](operating-region/learning_curves.png)")
        add("")
        for name, s in conf.items():
            add(f"Learning curve of `{name}` (`summary[\"learning_curve\"]`):")
            add("")
            add(report.md_table(report.learning_curve_table(s.get("learning_curve") or {})))
            add("")

    # ---- the parity check
    parity = {name: report.read_summary(runs / name) for name in PARITY}
    parity = {k: v for k, v in parity.items() if v is not None}
    for name, s11 in parity.items():
        base_name = PARITY[name][0][0].split("=", 1)[1]
        s10 = conf.get(base_name)
        add(f"## Parity check: `{base_name}` with an eleventh epoch")
        add("")
        add(f"`{base_name}`'s policy alternates from epoch to epoch, so a verdict on the run's last epoch may hang "
            "on which phase that epoch falls. The same fresh seeds with `experiment.max_epochs=11` move the last "
            f"epoch to the other phase ({s11['n_seeds']:,} seeds):")
        add("")
        add("```bash")
        add(report.command_text(parity_runs()[name], f"outputs/operating_region/{name}"))
        add("```")
        add("")
        rows = []
        for cid, label in CLAIM_SHORT.items():
            row = {"claim": label}
            if s10 is not None:
                cell = report.claim_cell(report.by_id(s10.get("claims")).get(cid))
                row[f"10 epochs ({s10['n_seeds']:,} seeds), final"] = cell
            row["11 epochs, final"] = report.claim_cell(report.by_id(s11.get("claims")).get(cid))
            row["11 epochs, last epoch"] = report.claim_cell(report.by_id(s11.get("claims_last")).get(cid))
            rows.append(row)
        add(report.md_table(pd.DataFrame(rows)))
        add("")
        fin, last = detours(s11.get("claims")), detours(s11.get("claims_last"))
        add(f"- Learning to detour with 11 epochs: {'**holds**' if fin and last else '**does not hold**'} "
            f"(final model: {'both hold' if fin else 'not both'}; last epoch: {'both hold' if last else 'not both'}).")
        bumps = ", ".join(f"{e['bumps']['mean']:.1f}" for e in _curve_points(s11))
        add(f"- Bumps per epoch (11 epochs): {bumps}.")
        add("")

    # ---- the phase diagrams
    for name in PHASES:
        lines.extend(phase_section(name))

    # ---- the search
    add("## The search")
    add("")
    add("```bash")
    add("acslwl-search search.dir=multirun/detour_search                     # 64 trials; resumable")
    add("acslwl-search search.dir=multirun/detour_search search.n_trials=72  # 8 more, em.refit_every in the space")
    add("```")
    add("")
    add(f"{len(trials)} finished trials (the journal: `multirun/detour_search/journal.log`; the study asks for "
        f"{n_trials_goal}). The first five are the enqueued points (the paper's learner and the first search's "
        "best, each alone and with `em.tying` + `agent.horizon=5`); then NSGA-II. The space adds `em.tying`, "
        "`em.tie_l2`, `agent.horizon`, `agent.gamma` and `agent.zero_mass` to the first search's; "
        "`em.refit_every` (choices 0 and 25) joined the space after trial 67, when it entered the engine: the "
        "earlier trials ran with 0, the default, and the study was resumed (`search.n_trials=72`).")
    add("")
    add("Pareto front (objectives: claims that hold on the final model, max; detour margin of claims 6 "
        "and 7, max; no-fence false detection, min): trials "
        + ", ".join(str(t["trial"]) for t in front) + ".")
    add("")
    add(report.md_table(pd.DataFrame([trial_row(t) for t in trials])))
    add("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--study", type=pathlib.Path, default=STUDY, help="the acslwl-search study directory")
    parser.add_argument("--runs", type=pathlib.Path, default=RUNS, help="directory of the confirmation runs")
    parser.add_argument("--confirm-seeds", type=int, default=4096)
    parser.add_argument("--n-trials", type=int, default=72, help="the trials the study asks for (for the text)")
    parser.add_argument("--render-only", action="store_true", help="run nothing; write the doc from finished runs")
    parser.add_argument("--doc", type=pathlib.Path, default=DOC)
    args = parser.parse_args(argv)
    if not args.render_only:
        for name, overrides in {**confirm_runs(args.confirm_seeds), **parity_runs()}.items():
            report.ensure_run(args.runs / name, overrides, log=print)
    text = render(args.study, args.runs, args.confirm_seeds, args.n_trials)
    args.doc.write_text(text)
    print(f"wrote {args.doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
