"""Generate docs/operating-region.md: where learning to detour emerges (issue #15).

Reads, and runs where missing (each run through ``python -m acslwl_jax.cli``, skipped when DONE):

* the search: every finished trial of the first design-space search (``multirun/detour_search/*``,
  written by the retired ``acslwl-run -m +sweep=detour_search``; ``acslwl-search search=detour_tpe``
  writes the same files under ``multirun/detour_search_tpe/trials/*``): its ``run.json`` overrides
  and ``summary.json`` claims;
* the confirmation: the SPEC defaults and ``+variant=detour`` on seeds the search never saw
  (``experiment.seed=1``; the search used ``experiment.seed=0``), ``--confirm-seeds`` seeds each;
* the calibration report: the epoch false-detection rate in the model world without latent (size),
  the detection rate with the latent (power), and the no-fence false-detection rate, each with
  ``surprise.calibration=none`` and ``=model_world``, ``--calib-seeds`` seeds, one epoch;
* the phase diagram (``scripts/phase_diagram.py`` writes ``docs/operating-region/phase_diagram.csv``).

    python scripts/operating_region.py                        # run what is missing, write the doc
    python scripts/operating_region.py --render-only          # only rewrite the doc from finished runs

Every number in the doc is read from those runs' own files by this script.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "operating-region.md"
FIG = ROOT / "docs" / "operating-region"
STUDY = ROOT / "multirun" / "detour_search"
RUNS = ROOT / "outputs" / "operating_region"
CONFIRM_SEED = 1  # experiment.seed of the confirmation runs (the search: 0)
CLAIM_SHORT = {0: "0 specificity (no fence)", 1: "1 detection", 2: "2 related = {BT, D}",
               3: "3 P(HV \\| BT, D) shape", 4: "4 BT marginal", 5: "5 surprises drop",
               6: "6 fewer bumps, sooner past", 7: "7 target reached"}


def _cli(out: pathlib.Path, overrides: list[str]) -> None:
    if (out / "DONE").exists():
        return
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    args = [sys.executable, "-m", "acslwl_jax.cli", *overrides, "output.progress=false", f"output.dir={out}"]
    print("operating_region: acslwl-run " + " ".join(overrides), flush=True)
    proc = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"operating_region: the run {out} failed:\n{proc.stderr[-3000:]}")


def confirm_runs(n_seeds: int) -> dict[str, list[str]]:
    base = [f"experiment.seed={CONFIRM_SEED}", f"experiment.n_seeds={n_seeds}", "output.trace_seeds=0"]
    return {"spec_defaults": base, "detour": ["+variant=detour", *base]}


def calibration_runs(n_seeds: int) -> dict[str, list[str]]:
    base = [f"experiment.seed={CONFIRM_SEED}", f"experiment.n_seeds={n_seeds}", "experiment.max_epochs=1",
            "output.trace_seeds=0", "experiment.control=none"]
    worlds = {"size": ["env.kind=model_world", "world.effect=0"],
              "power": ["env.kind=model_world", "world.effect=1"],
              "no_fence": ["env.barrier=false"]}
    out = {}
    for (name, world), cal in itertools.product(worlds.items(), ("none", "model_world")):
        out[f"{name}_{cal}"] = [*base, *world, f"surprise.calibration={cal}"]
    return out


def _summary(path: pathlib.Path) -> dict | None:
    f = path / "summary.json"
    return json.loads(f.read_text()) if f.exists() else None


def _fmt(v, digits=3):
    if v is None:
        return "–"
    return f"{v:.{digits}g}" if abs(v) < 1000 else f"{v:.3g}"


def _nf_rate(s: dict):
    return ((s.get("control_no_fence") or {}).get("detection_rate") or {}).get("rate")


def _claim_cell(c: dict) -> str:
    if c["verdict"] == "undetermined":
        return "undetermined"
    return f"**{c['verdict']}**: {_fmt(c['statistic'])} [{_fmt(c['lo'])}, {_fmt(c['hi'])}] (n={c['n']})"


def study_trials(study_dir: pathlib.Path) -> list[dict]:
    """Finished trials: overrides (search parameters only), claims, objective."""
    from acslwl_jax.output import objective

    trials = []
    for run in sorted([*study_dir.glob("*/run.json"), *study_dir.glob("trials/*/run.json")]):
        s = _summary(run.parent)
        if s is None or not s.get("claims"):
            continue
        info = json.loads(run.read_text())
        params = {}
        for o in info.get("overrides", []):
            k, _, v = o.partition("=")
            if k.startswith(("agent.", "utility.", "surprise.", "em.")) and k != "surprise.calibration_seeds":
                params[k] = v
        held = tuple(c["id"] for c in s["claims"] if c["verdict"] == "holds")
        trials.append({"dir": run.parent.name, "params": params, "claims": s["claims"], "held": held,
                       "value": objective.objective(s["claims"]), "mtime": run.stat().st_mtime})
    trials.sort(key=lambda t: t["mtime"])
    return trials


def pareto(sets: list[tuple[int, ...]]) -> list[tuple[int, ...]]:
    """Claim sets not strictly contained in another observed set (the Pareto front of 'holds')."""
    uniq = sorted({tuple(sorted(s)) for s in sets}, key=lambda s: (-len(s), s))
    return [s for s in uniq if not any(set(s) < set(t) for t in uniq)]


def _param_text(params: dict) -> str:
    def short(v):
        try:
            return f"{float(v):.3g}"
        except ValueError:
            return v

    return ", ".join(f"`{k}={short(v)}`" for k, v in params.items())


def render(n_confirm: int, n_calib: int, study_dir: pathlib.Path, runs: pathlib.Path) -> str:
    import pandas as pd

    lines: list[str] = []
    add = lines.append
    add("# Operating region: where does learning to detour emerge?")
    add("")
    add("Generated by `python scripts/operating_region.py` (issue #15); do not edit by hand. Every number is")
    add("read from the runs' own `summary.json` / `run.json`, and the command of each run is written next")
    add("to it. The paper's claims are those of SPEC §7, scored by `acslwl_jax/output/claims.py`")
    add("(claim 0, specificity without the fence, included), so **8 claims** in all.")
    add("")
    add("Sizes, as run on a shared 2-core CPU (every run `nice -n 5`, one at a time): the search "
        f"{len(study_trials(study_dir))} finished trials of 512 seeds (10 epochs each, plus the one-epoch no-fence")
    add(f"control); the phase diagram 1,024 seeds a point; the confirmation {n_confirm:,} seeds a")
    add(f"configuration; the calibration report {n_calib:,} seeds a run (one epoch).")
    add("")

    # ---- the short answer (learning to detour = claims 6 and 7 together)
    conf = {name: _summary(runs / name) for name in confirm_runs(n_confirm)}
    det = conf.get("detour")
    trials_all = study_trials(study_dir)
    phase_csv0 = FIG / "phase_diagram.csv"
    phase0 = pd.read_csv(phase_csv0) if phase_csv0.exists() else None
    add("## Where learning to detour emerges")
    add("")
    add("*Learning to detour* is read here as claims 6 and 7 together: fewer bumps and the fence passed")
    add("sooner after learning, and the target reached before and after.")
    add("")
    both = [t for t in trials_all if 6 in t["held"] and 7 in t["held"]]
    if trials_all:
        ps = sorted(float(t["params"].get("agent.p", "nan")) for t in both)
        add(f"- Search: {len(both)} of {len(trials_all)} trials hold both"
            + (f", with agent.p from {ps[0]:.3g} to {ps[-1]:.3g}" if ps else "")
            + f"; the trials with agent.p = 0.2 (the paper's) hold both: "
            f"{sum(1 for t in both if abs(float(t['params'].get('agent.p', -1)) - 0.2) < 1e-9)}.")
    if phase0 is not None:
        pts = [f"(p={r.p:g}, L-right={r.l_right:g})" for r in phase0.itertuples()
               if {"6", "7"} <= set(str(r.held_ids).split(","))]
        add(f"- Phase diagram (SPEC defaults otherwise): both hold at {', '.join(pts) or 'no point'} of "
            f"{len(phase0)} points.")
    if det is not None:
        held = [c["id"] for c in det["claims"] if c["verdict"] == "holds"]
        spec = conf.get("spec_defaults")
        spec_held = [c["id"] for c in spec["claims"] if c["verdict"] == "holds"] if spec else []
        add(f"- Confirmation: `+variant=detour` holds {', '.join(map(str, held))} on fresh seeds; "
            f"the SPEC defaults hold {', '.join(map(str, spec_held)) or '–'}.")
    add("")

    # ---- confirmation
    add("## Confirmation on fresh seeds")
    add("")
    if det is not None:
        n_hold = sum(c["verdict"] == "holds" for c in det["claims"])
        add(f"confirmed: {n_hold} of 8 claims hold")
        add("")
        first = det.get("claims_first") or []
        if first:
            add(f"(on the final model, `summary.json[\"claims\"]`; at the first epoch with the HV, `claims_first`, "
                f"a transient: {sum(c['verdict'] == 'holds' for c in first)} of 8)")
            add("")
    else:
        add("confirmed: not run (the `+variant=detour` confirmation run is missing)")
        add("")
    add("`+variant=detour` (conf/variant/detour.yaml, the best configuration of the search) and the SPEC")
    add(f"defaults, on {n_confirm:,} seeds with `experiment.seed={CONFIRM_SEED}` (the search used")
    add("`experiment.seed=0`: disjoint seeds). Verdict on the final model (each seed's convergence epoch or its")
    add("last), statistic, its 95 % interval and the seeds behind it; after the semicolon, the verdict at the")
    add("first epoch with the HV (`claims_first`):")
    add("")
    cols = [name for name, s in conf.items() if s is not None]
    if cols:
        add("| claim | " + " | ".join(f"`{c}`" for c in cols) + " |")
        add("|---|" + "---|" * len(cols))
        for cid in range(8):
            cells = []
            for name in cols:
                c = next((c for c in conf[name]["claims"] if c["id"] == cid), None)
                f = next((c for c in conf[name].get("claims_first") or [] if c["id"] == cid), None)
                cells.append((_claim_cell(c) if c else "–") + (f"; first: {f['verdict']}" if f else ""))
            add(f"| {CLAIM_SHORT[cid]} | " + " | ".join(cells) + " |")
        add("")
        revs = sorted({json.loads((runs / n / "run.json").read_text()).get("git_revision") or "?" for n in cols})
        add(f"Engine revision of these runs (run.json `git_revision`): {', '.join(r[:10] for r in revs)}.")
        add("")
        add("Commands:")
        add("")
        add("```bash")
        for name, ov in confirm_runs(n_confirm).items():
            add(f"acslwl-run {' '.join(ov)} output.dir=outputs/operating_region/{name}")
        add("```")
        add("")
        for name in cols:
            s = conf[name]
            b, a = (s.get("before") or {}).get("reached") or {}, (s.get("after") or {}).get("reached") or {}
            sets = sorted((s.get("structure_sets") or {}).items(), key=lambda kv: -kv[1]["k"])[:3]
            add(f"- `{name}`: reach before {_fmt(b.get('rate'))}, after {_fmt(a.get('rate'))}; final structures "
                + ", ".join(f"{k} {v['rate']:.3f}" for k, v in sets)
                + f"; no-fence detection {_fmt(_nf_rate(s))}.")
        add("")

    # ---- search
    trials = trials_all
    add("## The search")
    add("")
    add("`acslwl-run -m +sweep=detour_search` (hydra-optuna-sweeper, optuna 2.10; now retired: the same")
    add("study is `acslwl-search search=detour_tpe`, conf/search/detour_tpe.yaml, docs/sweeps.md): a seeded TPE")
    add("study (Optuna, `seed=15`, storage `multirun/detour_search/study.db`) over the prior family (`agent.*`),")
    add("the utility weights (`utility.*`) and the detection/learning switches, 512 seeds a trial")
    add("(`experiment.seed=0`) with the SPEC defaults otherwise; objective: the number of claims that hold")
    add("plus a margin tie-break (acslwl_jax/output/objective.py).")
    add("")
    add(f"Finished trials: **{len(trials)}**. The first were enqueued, in this order, by")
    add("the old scripts/seed_search.py (now removed: the points `paper`, `sidestep`, `cheap_aside`, `calibrated`)")
    add("and, while the search ran, `grouped_heading`, `grouped_heading_cheap`, then `grouped_strict`,")
    add("`grouped_calibrated`, `grouped_paper_strict` (the points are defined and motivated in")
    add("conf/search/detour_tpe.yaml; there: `acslwl-search search=detour_tpe")
    add("search.enqueue=[grouped_heading,grouped_heading_cheap]`); TPE chose the others. A pilot of 4 random")
    add("trials over wider ranges (`multirun/detour_search_pilot`, not used here) preceded it; the search was")
    add("stopped by hand after the trials listed (its last, unfinished trial stays RUNNING in the study: the")
    add("sweeper had no recovery; acslwl-search marks such a trial FAIL).")
    add("")
    if trials:
        best = sorted(trials, key=lambda t: -t["value"])
        add("| rank | objective | claims that hold | parameters |")
        add("|---|---|---|---|")
        for i, t in enumerate(best[:10]):
            add(f"| {i + 1} | {t['value']:.3f} | {', '.join(map(str, t['held'])) or 'none'} | "
                f"{_param_text(t['params'])} |")
        add("")
        counts = {cid: sum(cid in t["held"] for t in trials) for cid in range(8)}
        add("How often each claim holds over the trials: "
            + ", ".join(f"claim {cid}: {n}/{len(trials)}" for cid, n in counts.items()) + ".")
        add("")
        nf = [next(c for c in t["claims"] if c["id"] == 0)["statistic"] for t in trials]
        nf = [v for v in nf if v is not None]
        if nf:
            add(f"No-fence false-detection rate over the trials: min {min(nf):.3f}, max {max(nf):.3f}.")
            add("")

    # ---- Pareto front
    sets = [t["held"] for t in trials]
    phase_csv = FIG / "phase_diagram.csv"
    phase = pd.read_csv(phase_csv) if phase_csv.exists() else None
    if phase is not None:
        sets += [tuple(int(v) for v in str(h).split(",") if v not in ("", "nan")) for h in phase.held_ids.fillna("")]
    sets += [tuple(c["id"] for c in s["claims"] if c["verdict"] == "holds") for s in conf.values() if s]
    add("## Which claims can hold together (Pareto front)")
    add("")
    apart: list[tuple[int, int]] = []
    if sets:
        full = any(len(s) == 8 for s in sets)
        add("No measured configuration holds all 8 claims." if not full else
            "At least one measured configuration holds all 8 claims.")
        add("The maximal sets of claims that hold together in one configuration, over the search trials, the")
        add("phase-diagram points and the confirmation runs (a set is listed when no measured configuration")
        add("holds a strict superset of it):")
        add("")
        for s in pareto(sets):
            missing = [c for c in range(8) if c not in s]
            add(f"- {{{', '.join(map(str, s))}}} ({len(s)} claims; not: {', '.join(map(str, missing)) or '–'})")
        add("")
        ever = sorted({c for s in sets for c in s})
        never = [c for c in range(8) if c not in ever]
        apart = [(a, b) for a, b in itertools.combinations(ever, 2) if not any(a in s and b in s for s in sets)]
        add(f"Claims that never hold in any measured configuration: {', '.join(map(str, never)) or 'none'}. "
            f"Pairs of claims that each hold somewhere but never together: "
            f"{', '.join(f'({a}, {b})' for a, b in apart) or 'none'}.")
        add("")

    # ---- what prevents the rest
    add("## What prevents the rest")
    add("")
    if det is not None:
        for c in det["claims"]:
            if c["verdict"] != "holds":
                add(f"- claim {CLAIM_SHORT[c['id']]} ({c['verdict']} under `+variant=detour`): {_claim_cell(c)}; "
                    f"{c.get('measure', '')}.")
        add("")
    for name in cols:
        nf = conf[name].get("control_no_fence") or {}
        if nf:
            rate = (nf.get("detection_rate") or {}).get("rate")
            imp = (nf.get("n_impossible_HA") or {}).get("mean")
            reach = (nf.get("reached") or {}).get("rate")
            add(f"- `{name}`, no-fence control: detection rate {_fmt(rate)}; HA outcomes the model gives "
                f"probability 0, per seed: {_fmt(imp)}; target reached {_fmt(reach)}.")
    add("")
    add("Mechanism of the no-fence false detections of the SPEC defaults (read from the control's steps):")
    add("the appendix HA column for SF = 0 and SA = 5 is F1 = p (1 - 0) + (1 - p)(1 - 0) = 1, so the prior")
    add("says the heading bin cannot change when the agent does not step; D = 0 is (almost) absorbing, so")
    add("inside the last depth bin (D < 3.6, far wider than the reach radius) a forward step brings no")
    add("predicted gain and the MEU action becomes SF = 0, SA = 5. Its continuous side jitter (SA = 5 draws")
    add("in [-0.2, 0.2)) moves the heading bin near the target: an outcome of prior probability 0 whose")
    add("utility is below MEU, so its C_U is set by the probability floor and it is a latent event under")
    add("any threshold; calibration cannot remove it (the model world never produces an impossible")
    add("outcome). No key of the prior family changes that column (it is 1 for every p, L, C and d_up).")
    add("The trials that hold claim 0 together with claim 1 (the `grouped_*` points of the search) give")
    add("the heading change the utility of an outcome the prior thinks possible (`utility.heading =")
    add("utility.depth` and `agent.d_up > 0`: one heading bin costs what one depth bin costs, and a depth")
    add("increase is possible), so its |C_U| is moderate, and a latent-event threshold above it")
    add("(`surprise.detect_threshold = 0.999`) leaves the bumps and the touch as latent events. The same")
    add("`d_up > 0` makes the depth increases possible that relate D in the SPEC run (they are the D")
    add("rejections at latent events), so D is no longer related (claim 2) and the learned model does not")
    add("reduce the bumps (claim 6).")
    if (2, 7) in apart:
        add("Claims 2 and 7 hold together in no measured configuration. Our reading of the steps (not")
        add("a measured statistic): an agent that climbs back to the target (p high enough for a left step")
        add("to pay) meets heading changes of prior probability 0 on the way, at latent events, so HA is")
        add("related as well and the structure is not exactly {BT, D}.")
    add("")

    # ---- calibration
    add("## Calibrated detection (`surprise.calibration`)")
    add("")
    add("`model_world` sets the latent-event threshold (on C_U) and the per-variable critical values by")
    add("Monte Carlo in the model world without latent, under the agent's own initial DDN and policy")
    add("(acslwl_jax/engine/calibration.py). One epoch, " + f"{n_calib:,} seeds, `experiment.seed={CONFIRM_SEED}`;")
    add("the calibration itself uses 4,096 other seeds. Rates with Wilson 95 % intervals:")
    add("")
    add("| measure | `calibration=none` | `calibration=model_world` |")
    add("|---|---|---|")
    labels = {"size": "size: model world, no latent (epoch false-detection rate; target alpha = 0.05)",
              "power": "power: model world with the latent (`world.effect=1`, L on BT, D)",
              "no_fence": "no-fence detour world (false-detection rate)"}
    for key, label in labels.items():
        cells = []
        for cal in ("none", "model_world"):
            s = _summary(runs / f"{key}_{cal}")
            r = (s or {}).get("detection_rate_epoch0")
            cells.append("–" if r is None else f"{r['rate']:.3f} [{r['lo']:.3f}, {r['hi']:.3f}] ({r['k']}/{r['n']})")
        add(f"| {label} | " + " | ".join(cells) + " |")
    def _r(name):
        r = ((_summary(runs / name) or {}).get("detection_rate_epoch0") or {}).get("rate")
        return _fmt(r)

    add("")
    add(f"Calibration moves the model-world size from {_r('size_none')} to {_r('size_model_world')} (the")
    add("statistic is discrete: the threshold sits at the atom boundary nearest alpha), costs power")
    add(f"({_r('power_none')} to {_r('power_model_world')}) and leaves the no-fence rate at "
        f"{_r('no_fence_model_world')} (uncalibrated {_r('no_fence_none')}): the no-fence detections are")
    add("outcomes of prior probability 0, which the model world never produces (see above).")
    info = runs / "size_model_world" / "run.json"
    if info.exists():
        cal = json.loads(info.read_text()).get("calibration") or {}
        if cal:
            add("")
            add(f"Calibrated values (SPEC prior): a latent event is C_U <= -{cal['cu_critical']:.3f} (IP_HV >= "
                f"{cal['detect_threshold']:.9f}; SPEC: 1 - alpha/2 = 0.975); per-step critical values of C_S "
                f"(D, HA, BT, TVF) {', '.join(f'{v:.3f}' for v in cal['critical'])} (SPEC: 1.960); realised sizes on "
                f"the calibration seeds: epoch {cal['epoch_size']:.4f} "
                f"(uncalibrated {cal['epoch_size_uncalibrated']:.4f}),"
                f" per step {', '.join(f'{v:.4f}' for v in cal['step_size'])}.")
    add("")
    add("```bash")
    for name, ov in calibration_runs(n_calib).items():
        add(f"acslwl-run {' '.join(ov)} output.dir=outputs/operating_region/{name}")
    add("```")
    add("")

    # ---- phase diagram
    add("## Phase diagram: p x L-right")
    add("")
    meta_path = FIG / "phase_diagram.json"
    if phase is not None and meta_path.exists():
        meta = json.loads(meta_path.read_text())
        add(f"`{meta['command'].strip()}` ({', '.join(map(str, meta['seeds']))} seeds a point, SPEC defaults")
        add("otherwise). The paper's point (p = 0.2, L-right = 0.65) is starred in the figures.")
        add("")
        add("| p | L-right | reach, epoch 0 | reach, last epoch with HV | {D, BT} share | claims that hold |")
        add("|---|---|---|---|---|---|")
        for _, r in phase.iterrows():
            add(f"| {r.p:g} | {r.l_right:g} | {_fmt(r.reach_before)} | {_fmt(r.reach_after)} | "
                f"{_fmt(r.d_bt_share)} | {int(r.claims_held)} ({r.held_ids if isinstance(r.held_ids, str) else ''}) |")
        add("")
        for name in ("reach_before", "reach_after", "d_bt_share", "claims_held"):
            if (FIG / f"phase_{name}.png").exists():
                add(f"![{name}](operating-region/phase_{name}.png)")
        add("")
    else:
        add("Not run: `python scripts/phase_diagram.py` writes it.")
        add("")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--confirm-seeds", type=int, default=4096)
    parser.add_argument("--calib-seeds", type=int, default=4096)
    parser.add_argument("--render-only", action="store_true")
    parser.add_argument("--study", type=pathlib.Path, default=STUDY)
    parser.add_argument("--runs", type=pathlib.Path, default=RUNS)
    parser.add_argument("--doc", type=pathlib.Path, default=DOC)
    args = parser.parse_args(argv)
    if not args.render_only:
        for name, ov in {**confirm_runs(args.confirm_seeds), **calibration_runs(args.calib_seeds)}.items():
            _cli(args.runs / name, ov)
    text = render(args.confirm_seeds, args.calib_seeds, args.study, args.runs)
    args.doc.write_text(text)
    print(f"operating_region: wrote {args.doc}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
