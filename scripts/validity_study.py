"""Validity study of the latent-variable detection in the model world (docs/validity.md).

(a) Size. World = agent model = the paper prior (no latent): how often the per-step tests reject,
    how often a step is a latent event, how often an epoch has a detection and a (false) related
    variable, per-step vs pooled test, alpha in {0.01, 0.05, 0.1, 0.2}. Realised rates are set
    against the exact levels obtained by enumerating each visited step's outcome distribution.
(b) Power and accuracy. Injected latent L with effect in {0, 0.25, 0.5, 0.75, 1} and parent =
    child sets {BT, D}, {BT}, {D, HA}, for both L = 1 column rules ("least_likely", the default,
    and the detour-inspired "blocked"), at alpha = 0.05: detection rate, exact recovery of the
    related set, related rate per variable, micro precision / recall, and the mean absolute error
    of the HV = 1 children CPTs learned by hard EM (true structure) against the true L = 1 CPTs
    (and of the gradient method on a subset of points).

One epoch of t_max = 100 steps per seed and point (the agent is the paper prior, fixed during the
epoch), then one EM fit on that epoch; every point uses the same seed keys
``fold_in(PRNGKey(seed), i)`` (common random numbers). Public API only (no Hydra). Writes
``docs/validity/{size.csv, power.csv, tables.md, validity.png}``.

Usage::

    python scripts/validity_study.py                 # the documented run (~6 min on 2 CPU cores)
    python scripts/validity_study.py --seeds 200 --size-seeds 400 --gradient-effects ""  # smoke
"""

from __future__ import annotations

import argparse
import functools
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np
import pandas as pd

from acslwl_jax.engine import batching, epoch, rollout
from acslwl_jax.engine.worlds import model_world as W
from acslwl_jax.model import ddn, detection, em, env, surprise
from acslwl_jax.output import stats

OBS = ddn.OBS_NAMES
ALPHAS = (0.01, 0.05, 0.1, 0.2)
EFFECTS = (0.0, 0.25, 0.5, 0.75, 1.0)
SETS = (("BT", "D"), ("BT",), ("D", "HA"))
SWITCHES = ("least_likely", "blocked")


def mask_of(names) -> np.ndarray:
    return np.array([v in names for v in OBS])


def set_label(names) -> str:
    return "{" + ", ".join(names) + "}"


def ci(k: int, n: int) -> dict:
    lo, hi = stats.wilson_interval(k, n)
    return {"rate": k / n if n else float("nan"), "lo": lo, "hi": hi, "k": int(k), "n": int(n)}


def fmt(r: dict, digits: int = 3) -> str:
    return f"{r['rate']:.{digits}f} [{r['lo']:.{digits}f}, {r['hi']:.{digits}f}]"


# ---------------------------------------------------------------------------------- compiled


@functools.cache
def rollout_fn(t_max: int, episodic: bool = True):
    """jit(vmap over seeds): (keys, model, world, rollout params) -> (trace, latent_L)."""

    def one(key, model, world, params):
        trace = rollout.rollout(key, W.ModelWorld(episodic=episodic), world, model, params, t_max)
        return trace, trace.world_latent

    return jax.jit(jax.vmap(one, in_axes=(0, None, None, None)))


@jax.jit
def exact_levels(model, x, action, meu, alphas, p_floor, v_floor):
    """Exact levels at every visited step: rejection float[n, T, A, 4], latent float[n, T, A]."""

    def step(x, a, m):
        rej = jax.vmap(lambda al: W.exact_rejection_probability(model, x, a, al, p_floor, v_floor))(
            alphas)
        lat = jax.vmap(lambda al: W.exact_latent_probability(model, x, a, m, 1.0 - al / 2.0,
                                                             p_floor, v_floor))(alphas)
        return rej, lat

    return jax.vmap(jax.vmap(step))(x, action, meu)


@functools.cache
def em_fn(method: str):
    """jit(vmap over seeds) of em.fit on one trace each; prior and masks are arguments."""

    def one(key, prior, trace, mask, params):
        data = epoch.trace_transitions(trace)
        return em.fit(key, prior, data, mask, mask, params, method=method)[0]

    return jax.jit(jax.vmap(one, in_axes=(0, None, 0, None, None)))


@jax.jit
def cpt_errors(learned, prior, truth, mask, trace):
    """MAE of learned (per seed) and of the prior against the truth's L = 1 columns: [n], [n]."""
    err = jax.vmap(W.child_cpt_error, in_axes=(0, None, None, 0, 0, 0, None))
    err0 = jax.vmap(W.child_cpt_error, in_axes=(None, None, None, 0, 0, 0, None))
    return (err(learned, truth, mask, trace.x, trace.action, trace.active, 1),
            err0(prior, truth, mask, trace.x, trace.action, trace.active, 0))


def related_sets(trace, alpha: float) -> dict:
    """Related variables per seed (bool[n, 4]) for both test modes."""
    out = {}
    for test in ("per_step", "pooled"):
        fn = functools.partial(detection.related_variables, alpha=alpha, test=test)
        out[test] = np.asarray(jax.vmap(fn)(trace.reject, trace.s, trace.latent))
    return out


# ------------------------------------------------------------------------------------ (a) size


def size_study(args, prior, keys) -> pd.DataFrame:
    params = rollout.make_rollout_params(env.EnvParams())
    world = W.world_from_settings(0.0)
    trace, _ = rollout_fn(args.t_max)(keys, prior, world, params)
    fixed, _ = rollout_fn(args.t_max, False)(keys, prior, world, params)
    alphas = jnp.asarray(ALPHAS, float)
    lv_rej, lv_lat = exact_levels(prior, trace.x, trace.action, trace.meu, alphas,
                                  params.p_floor, params.v_floor)
    act = np.asarray(trace.active)
    n_seeds, n_steps = act.shape[0], int(act.sum())
    c_s, c_u, ip = np.asarray(trace.c_s), np.asarray(trace.c_u), np.asarray(trace.ip_hv)
    s = np.asarray(trace.s)
    z_active = np.asarray(jax.vmap(detection.pooled_statistics)(trace.s, trace.active))
    z_fixed = np.asarray(jax.vmap(detection.pooled_statistics)(fixed.s, fixed.active))
    rows = []
    for i, alpha in enumerate(ALPHAS):
        z = float(surprise.z_critical(alpha))
        latent = (c_u < 0) & (ip >= 1.0 - alpha / 2.0) & act
        reject = (c_s >= z) & act[..., None]
        row = {"alpha": alpha, "seeds": n_seeds, "active_steps": n_steps,
               "mean_steps": n_steps / n_seeds}
        r = ci(int(latent.sum()), n_steps)
        row.update(latent_step_rate=r["rate"], latent_step_lo=r["lo"], latent_step_hi=r["hi"],
                   latent_step_exact=float(np.asarray(lv_lat)[..., i][act].mean()),
                   latent_step_nominal=alpha / 2)
        for k, v in enumerate(OBS):
            r = ci(int(reject[..., k].sum()), n_steps)
            row[f"reject_step_{v}"] = r["rate"]
            row[f"reject_step_{v}_lo"], row[f"reject_step_{v}_hi"] = r["lo"], r["hi"]
            row[f"reject_step_{v}_exact"] = float(np.asarray(lv_rej)[..., i, k][act].mean())
        det = latent.any(axis=1)
        r = ci(int(det.sum()), n_seeds)
        row.update(detect_epoch=r["rate"], detect_epoch_lo=r["lo"], detect_epoch_hi=r["hi"])
        # Related variables at the epoch's latent events (what turns the HV on), both tests.
        per_step = (reject & latent[..., None]).any(axis=1)
        n_ev = latent.sum(axis=1)
        z_lat = (np.where(latent[..., None], s, 0.0).sum(axis=1)
                 / np.sqrt(np.maximum(n_ev, 1))[:, None])
        pooled = (np.abs(z_lat) >= z) & (n_ev > 0)[:, None]
        for name, rel in (("per_step", per_step), ("pooled", pooled)):
            r = ci(int(rel.any(axis=1).sum()), n_seeds)
            row[f"related_any_{name}"] = r["rate"]
            row[f"related_any_{name}_lo"], row[f"related_any_{name}_hi"] = r["lo"], r["hi"]
            for k, v in enumerate(OBS):
                row[f"related_{name}_{v}"] = float(rel[:, k].mean())
        # The pooled test on its own (events = every active step / a fixed number of steps).
        for name, zz in (("pooled_active", z_active), ("pooled_fixed", z_fixed)):
            for k, v in enumerate(OBS):
                r = ci(int((np.abs(zz[:, k]) >= z).sum()), n_seeds)
                row[f"{name}_{v}"] = r["rate"]
                row[f"{name}_{v}_lo"], row[f"{name}_{v}_hi"] = r["lo"], r["hi"]
        rows.append(row)
    for k, v in enumerate(OBS):
        print(f"  H0 pooled over active steps, {v}: mean {z_active[:, k].mean():+.3f} "
              f"var {z_active[:, k].var():.3f}; over {args.t_max} fixed steps: "
              f"mean {z_fixed[:, k].mean():+.3f} var {z_fixed[:, k].var():.3f}")
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------- (b) power/accuracy


def power_study(args, prior, keys) -> pd.DataFrame:
    alpha = 0.05
    params = rollout.make_rollout_params(env.EnvParams(), alpha=alpha)
    emp = em.EMParams(jnp.asarray(1.0, float), jnp.asarray(1e-6, float))
    em_keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(keys)
    n = keys.shape[0]
    grad_effects = {float(e) for e in args.gradient_effects.split(",") if e.strip()}
    cache = {}
    rows = []
    for switch in SWITCHES:
        for names in SETS:
            mask = mask_of(names)
            for effect in EFFECTS:
                t0 = time.perf_counter()
                world = W.world_from_settings(effect, names, names, switch=switch)
                # Equal truths give equal traces (common keys): effect 0 is the prior everywhere,
                # and for BT alone both switches put all mass on BT' = 1.
                cache_key = b"".join(np.asarray(t).tobytes() for t in jax.tree.leaves(world.truth))
                if cache_key not in cache:
                    cache[cache_key] = rollout_fn(args.t_max)(keys, prior, world, params)
                trace, latent_l = cache[cache_key]
                rel = related_sets(trace, alpha)
                truth_set = mask if effect > 0 else np.zeros(4, bool)
                act = np.asarray(trace.active)
                row = {"switch": switch, "set": set_label(names), "effect": effect, "seeds": n,
                       "mean_steps": float(act.sum(axis=1).mean()),
                       "latent_L_steps": float(np.asarray(latent_l).sum(axis=1).mean()),
                       "latent_events": float(np.asarray(trace.latent).sum(axis=1).mean())}
                det = np.asarray(trace.latent).any(axis=1)
                r = ci(int(det.sum()), n)
                row.update(detect=r["rate"], detect_lo=r["lo"], detect_hi=r["hi"])
                for test, rs in rel.items():
                    exact = (rs == truth_set).all(axis=1)
                    r = ci(int(exact.sum()), n)
                    row[f"exact_{test}"] = r["rate"]
                    row[f"exact_{test}_lo"], row[f"exact_{test}_hi"] = r["lo"], r["hi"]
                    tp = int((rs & truth_set).sum())
                    n_rel, n_true = int(rs.sum()), int(truth_set.sum()) * n
                    row[f"precision_{test}"] = tp / n_rel if n_rel else float("nan")
                    row[f"recall_{test}"] = tp / n_true if n_true else float("nan")
                    for k, v in enumerate(OBS):
                        row[f"related_{test}_{v}"] = float(rs[:, k].mean())
                methods = ["hard"] + (["gradient"] if (switch == SWITCHES[0] and names == SETS[0]
                                                       and effect in grad_effects) else [])
                for method in methods:
                    learned = em_fn(method)(em_keys, prior, trace, jnp.asarray(mask), emp)
                    e1, e0 = (np.asarray(a, np.float64) for a in
                              cpt_errors(learned, prior, world.truth, jnp.asarray(mask), trace))
                    row[f"mae_{method}"] = float(e1.mean())
                    row[f"mae_{method}_se"] = float(e1.std() / np.sqrt(n))
                    row[f"closer_{method}"] = float((e1 < e0).mean())
                    row["mae_prior"] = float(e0.mean())
                rows.append(row)
                print(f"  {switch:12s} {set_label(names):9s} effect {effect:.2f}: "
                      f"detect {row['detect']:.3f} exact per-step {row['exact_per_step']:.3f} "
                      f"pooled {row['exact_pooled']:.3f} MAE hard {row['mae_hard']:.3f} "
                      f"prior {row['mae_prior']:.3f} ({time.perf_counter() - t0:.1f} s)")
    return pd.DataFrame(rows)


# ------------------------------------------------------------------------------------ output


def size_markdown(df: pd.DataFrame) -> str:
    lines = ["### (a) Size: no latent, world = model (the paper prior)", "",
             f"{int(df.seeds[0])} seeds x 1 epoch, t_max = 100; {int(df.active_steps[0])} active "
             f"steps ({df.mean_steps[0]:.1f} per epoch). Rates with Wilson 95 % intervals; "
             "'exact' = the mean over the visited steps of the exact level of that step.", "",
             "Per step:", "",
             "| alpha | latent events / step (exact; nominal alpha/2) | "
             + " | ".join(f"reject {v} / step (exact)" for v in OBS) + " |",
             "|---|---|" + "---|" * 4]
    for _, r in df.iterrows():
        lat = (f"{r.latent_step_rate:.4f} [{r.latent_step_lo:.4f}, {r.latent_step_hi:.4f}] "
               f"({r.latent_step_exact:.4f}; {r.latent_step_nominal:.3f})")
        rej = " | ".join(f"{r[f'reject_step_{v}']:.4f} ({r[f'reject_step_{v}_exact']:.4f})"
                         for v in OBS)
        lines.append(f"| {r.alpha:g} | {lat} | {rej} |")
    lines += ["", "Per epoch (false detections):", "",
              "| alpha | epochs with a latent event | a related variable, per-step test | "
              "a related variable, pooled test | pooled test over all active steps, "
              "reject D / HA / BT / TVF | pooled test over 100 fixed steps, D / HA / BT / TVF |",
              "|---|---|---|---|---|---|"]
    for _, r in df.iterrows():
        det = f"{r.detect_epoch:.3f} [{r.detect_epoch_lo:.3f}, {r.detect_epoch_hi:.3f}]"
        ps = (f"{r.related_any_per_step:.3f} [{r.related_any_per_step_lo:.3f}, "
              f"{r.related_any_per_step_hi:.3f}]")
        po = (f"{r.related_any_pooled:.3f} [{r.related_any_pooled_lo:.3f}, "
              f"{r.related_any_pooled_hi:.3f}]")
        pa = " / ".join(f"{r[f'pooled_active_{v}']:.3f}" for v in OBS)
        pf = " / ".join(f"{r[f'pooled_fixed_{v}']:.3f}" for v in OBS)
        lines.append(f"| {r.alpha:g} | {det} | {ps} | {po} | {pa} | {pf} |")
    return "\n".join(lines)


def power_markdown(df: pd.DataFrame) -> str:
    lines = ["### (b) Power and accuracy (alpha = 0.05, latent_rate = 0.5)", "",
             f"{int(df.seeds.iloc[0])} seeds per point, 1 epoch, t_max = 100. 'exact' = related "
             "set equal to the true child set (the empty set at effect 0); related rates per "
             "variable are per-step / pooled; P/R = micro precision / recall over (seed, "
             "variable); MAE = mean absolute difference of the HV = 1 child columns visited in "
             "the epoch against the true L = 1 columns (hard EM with the true structure; "
             "'prior' = the unlearned h = 0 columns).", "",
             "| switch | set | effect | steps | detect | exact per-step | exact pooled | "
             "related D / HA / BT / TVF (per-step; pooled) | P/R per-step | P/R pooled | "
             "MAE hard (prior) | EM closer | MAE gradient |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def pr(r, test):
        p, q = r[f"precision_{test}"], r[f"recall_{test}"]
        return f"{p:.2f} / {q:.2f}" if not np.isnan(q) else (f"{p:.2f} / -" if not np.isnan(p)
                                                               else "- / -")

    for _, r in df.iterrows():
        det = f"{r.detect:.3f} [{r.detect_lo:.3f}, {r.detect_hi:.3f}]"
        ex = {t: f"{r[f'exact_{t}']:.3f} [{r[f'exact_{t}_lo']:.3f}, {r[f'exact_{t}_hi']:.3f}]"
              for t in ("per_step", "pooled")}
        rel = (" / ".join(f"{r[f'related_per_step_{v}']:.2f}" for v in OBS) + "; "
               + " / ".join(f"{r[f'related_pooled_{v}']:.2f}" for v in OBS))
        grad = (f"{r.mae_gradient:.3f} (closer {r.closer_gradient:.2f})"
                if "mae_gradient" in r and not np.isnan(r.mae_gradient) else "")
        lines.append(
            f"| {r.switch} | {r.set} | {r.effect:.2f} | {r.mean_steps:.1f} | {det} | "
            f"{ex['per_step']} | {ex['pooled']} | {rel} | {pr(r, 'per_step')} | "
            f"{pr(r, 'pooled')} | {r.mae_hard:.3f} ({r.mae_prior:.3f}) | {r.closer_hard:.2f} | "
            f"{grad} |")
    return "\n".join(lines)


def yerr(df: pd.DataFrame, col: str, prefix: str | None = None) -> np.ndarray:
    """Asymmetric error bars [2, n] from the Wilson columns ``{prefix}_lo`` / ``{prefix}_hi``."""
    prefix = col if prefix is None else prefix
    v = df[col].to_numpy()
    return np.clip(np.stack([v - df[f"{prefix}_lo"].to_numpy(), df[f"{prefix}_hi"].to_numpy() - v]),
                   0.0, None)


def figure(size: pd.DataFrame, power: pd.DataFrame, path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(20, 4.5))
    a = size.alpha.to_numpy()
    ax = axes[0]
    ax.plot(a, a, "k:", label="alpha")
    ax.plot(a, a / 2, "k--", lw=0.8, label="alpha / 2 (nominal, latent event)")
    ax.errorbar(a, size.latent_step_rate, yerr=yerr(size, "latent_step_rate", "latent_step"),
                marker="o", label="latent event / step")
    for v in OBS:
        ax.plot(a, size[f"reject_step_{v}"], marker=".", label=f"per-step test rejects {v}")
    ax.set(xlabel="alpha", ylabel="rate per step", title="(a) size per step, world = model")
    ax.legend(fontsize=7)
    ax = axes[1]
    ax.plot(a, a, "k:", label="alpha")
    ax.errorbar(a, size.detect_epoch, yerr=yerr(size, "detect_epoch"), marker="o",
                label="epoch with a latent event (= with a related variable, both tests)")
    for v, m in (("BT", "s"), ("TVF", "^")):
        for name, ls in (("pooled_active", "-"), ("pooled_fixed", "--")):
            what = "all active steps" if name == "pooled_active" else "100 fixed steps"
            ax.errorbar(a, size[f"{name}_{v}"], yerr=yerr(size, f"{name}_{v}"), marker=m, ls=ls,
                        label=f"pooled test on {v}, {what}")
    ax.set(xlabel="alpha", ylabel="rate per epoch", title="(a) size per epoch, world = model")
    ax.legend(fontsize=7)
    pos = power[power.effect > 0]
    h0 = power[power.effect == 0].iloc[0]
    for ax, cols, title in (
            (axes[2], (("detect", "-", "o"),), "(b) power: epochs with a latent event"),
            (axes[3], (("exact_per_step", "-", "o"), ("exact_pooled", ":", "s")),
             "(b) exact recovery (per-step -, pooled :)")):
        for i, ((switch, name), g) in enumerate(pos.groupby(["switch", "set"], sort=False)):
            if switch != SWITCHES[0] and name == "{BT}":
                continue  # identical to least_likely {BT} (both rules give BT' = 1)
            color = f"C{i}"
            for col, ls, m in cols:
                ax.errorbar(g.effect, g[col], yerr=yerr(g, col), ls=ls, marker=m, color=color,
                            label=f"{switch} {name}" if col == cols[0][0] else None)
        if cols[0][0] == "detect":
            ax.axhline(h0.detect, color="k", ls=":", lw=0.8, label="effect 0 (size)")
        ax.set(xlabel="effect", ylabel="rate per epoch", title=title, ylim=(-0.02, 1.02))
        ax.legend(fontsize=7)
    fig.suptitle("Model world, paper-prior agent, 1 epoch of t_max = 100 steps; Wilson 95 % bars "
                 "(alpha = 0.05 in (b))", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=1000, help="seeds per power point")
    ap.add_argument("--size-seeds", type=int, default=4000, help="seeds of the size study")
    ap.add_argument("--t-max", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="root PRNG seed")
    ap.add_argument("--gradient-effects", default="0.5,1.0",
                    help="effects (comma list) at which the gradient EM also runs, {BT, D}, "
                         "least_likely; empty for none")
    ap.add_argument("--out", default="docs/validity")
    ap.add_argument("--from-csv", action="store_true",
                    help="only rebuild tables.md and the figure from the CSVs in --out")
    args = ap.parse_args(argv)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.from_csv:
        size, power = pd.read_csv(out / "size.csv"), pd.read_csv(out / "power.csv")
        figure(size, power, out / "validity.png")
        print("\n\n".join([size_markdown(size), power_markdown(power)]))
        return
    prior = ddn.paper_prior(0.2)
    t0 = time.perf_counter()
    print(f"(a) size: {args.size_seeds} seeds")
    size = size_study(args, prior, batching.seed_keys(args.seed, 0, args.size_seeds))
    print(f"    {time.perf_counter() - t0:.1f} s")
    print(f"(b) power: {args.seeds} seeds per point")
    power = power_study(args, prior, batching.seed_keys(args.seed, 0, args.seeds))
    total = time.perf_counter() - t0
    size.to_csv(out / "size.csv", index=False)
    power.to_csv(out / "power.csv", index=False)
    text = "\n\n".join([size_markdown(size), power_markdown(power)])
    text += (f"\n\nGenerated by `python scripts/validity_study.py --seeds {args.seeds} "
             f"--size-seeds {args.size_seeds} --t-max {args.t_max} --seed {args.seed} "
             f"--gradient-effects '{args.gradient_effects}'` in {total:.0f} s "
             f"(jax {jax.__version__}, {jax.devices()[0].platform}).\n")
    (out / "tables.md").write_text(text)
    figure(size, power, out / "validity.png")
    print(text)


if __name__ == "__main__":
    main()
