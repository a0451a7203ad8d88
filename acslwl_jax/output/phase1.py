"""Phase-1 tables: the learned edges (``phase1_edges.parquet``) and the report (``phase1.json``).

Host-side pandas/NumPy summaries of :class:`~acslwl_jax.model.discovery.SeedDiscovery` arrays
(docs/phase1.md); the discovery itself is :mod:`acslwl_jax.model.discovery`, its host loop
:mod:`acslwl_jax.engine.phase1`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from acslwl_jax.model import ddn as ddn_lib
from acslwl_jax.model.discovery import CANDIDATE_NAMES, PAIRS, SeedDiscovery
from acslwl_jax.vocab import OBS_NAMES

EDGE_COLUMNS = ("seed", "kind", "source", "target", "score", "p_value", "oriented", "rank")


def edges_table(raw: SeedDiscovery, seed_start: int = 0) -> pd.DataFrame:
    """Tidy table of learned edges: one row per (seed, edge), columns :data:`EDGE_COLUMNS`
    (docs/phase1.md); ``seed`` is the global index (``seed_start`` + row)."""

    rows = []
    n = raw.parents.shape[0]
    intra = raw.intra
    for s in range(n):
        for k, (i, j) in enumerate(PAIRS):
            if not intra.dependent[s, k]:
                continue
            d = int(intra.direction[s, k])
            src, dst = (i, j) if d >= 0 else (j, i)
            rows.append(dict(seed=s + seed_start, kind="intratemporal", source=OBS_NAMES[src],
                             target=OBS_NAMES[dst], score=float(d if d else 1) * float(
                                 intra.coef[s, k]),
                             p_value=float(intra.p_value[s, k]), oriented=d != 0, rank=-1))
        for t in range(4):
            for c in range(len(CANDIDATE_NAMES)):
                if raw.parents[s, t, c]:
                    rows.append(dict(seed=s + seed_start, kind="intertemporal", source=CANDIDATE_NAMES[c],
                                     target=OBS_NAMES[t], score=float(raw.gain[s, t, c]),
                                     p_value=float("nan"), oriented=True,
                                     rank=int(raw.rank[s, t, c])))
    table = pd.DataFrame(rows, columns=list(EDGE_COLUMNS))
    return table.astype({"seed": "int64", "score": "float64", "p_value": "float64",
                         "oriented": "bool", "rank": "int64"})


def _quantiles(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "q05": float(np.quantile(v, 0.05)),
            "q95": float(np.quantile(v, 0.95))}


def report(raw: SeedDiscovery, settings: dict, reference: ddn_lib.DDN) -> dict:
    """JSON-able summary over seeds (edge frequencies, CPT differences, G-tests).

    Args:
      raw: per-seed phase-1 arrays (leading seed axis).
      settings: the phase-1 settings to record (:func:`acslwl_jax.params.phase1_settings`: steps,
        t_max, estimator, parents, prior_count, alpha_dep, alpha_c, min_gain).
      reference: the DDN the learned CPTs are compared with (the appendix prior with ``agent.p``).
    """
    n = raw.parents.shape[0]
    intra = raw.intra
    prior = reference
    pairs = {}
    for k, (i, j) in enumerate(PAIRS):
        d = intra.direction[:, k]
        pairs[f"{OBS_NAMES[i]}-{OBS_NAMES[j]}"] = {
            "dependent": float(np.mean(intra.dependent[:, k])),
            f"{OBS_NAMES[i]}->{OBS_NAMES[j]}": float(np.mean(d == 1)),
            f"{OBS_NAMES[j]}->{OBS_NAMES[i]}": float(np.mean(d == -1)),
            "undetermined": float(np.mean(intra.dependent[:, k] & (d == 0))),
            "coef_mean": float(np.mean(intra.coef[:, k])),
            "p_value_median": float(np.median(intra.p_value[:, k])),
            "p_value_max": float(np.max(intra.p_value[:, k])),
            "g_median": float(np.median(intra.g[:, k])),
            "dof": float(intra.dof[0, k]),
            "rejected": float(np.mean(intra.p_value[:, k] < settings["alpha_dep"])),
        }
    inter = {}
    for t, name in enumerate(OBS_NAMES):
        inter[name] = {
            "parents": {cname: float(np.mean(raw.parents[:, t, c]))
                        for c, cname in enumerate(CANDIDATE_NAMES)},
            "h_next_mean": float(np.mean(raw.h_next[:, t])),
            "h_base_mean": float(np.mean(raw.h_base[:, t])),
            "norm_t": _quantiles(raw.norm_t[:, t]),
        }
        inter[name]["mean_gain_when_selected"] = {
            cname: (float(np.mean(raw.gain[raw.parents[:, t, c], t, c]))
                    if raw.parents[:, t, c].any() else None)
            for c, cname in enumerate(CANDIDATE_NAMES)}
    parent_sets = {}
    for t, name in enumerate(OBS_NAMES):
        labels = ["+".join(c for k, c in enumerate(CANDIDATE_NAMES) if raw.parents[s, t, k])
                  for s in range(n)]
        values, counts = np.unique(labels, return_counts=True)
        parent_sets[name] = {str(v): int(c) for v, c in zip(values, counts, strict=True)}
    cpt_diff = {}
    for t, name in enumerate(OBS_NAMES):
        learned = np.asarray(raw.cpts[t], np.float64)  # (n, X', X, 5, 11)
        paper = np.asarray(prior.cpts[t][..., 0], np.float64)[None]
        diff = np.abs(learned - paper)
        per_col = diff.mean(axis=1)  # (n, X, 5, 11)
        visited = raw.col_counts[t] > 0
        vis_mean = np.array([per_col[s][visited[s]].mean() if visited[s].any() else np.nan
                             for s in range(n)])
        cpt_diff[name] = {
            "all_columns": _quantiles(diff.reshape(n, -1).mean(axis=1)),
            "visited_columns": _quantiles(vis_mean[np.isfinite(vis_mean)])
            if np.isfinite(vis_mean).any() else None,
            "visited_share": _quantiles(visited.reshape(n, -1).mean(axis=1)),
            "max_abs_diff": float(diff.max()),
        }
    return {
        "n_seeds": int(n),
        "steps": int(settings["steps"]),
        "t_max": int(settings["t_max"]),
        "estimator": str(settings["estimator"]),
        "parents": str(settings.get("parents", "discovered")),
        "prior_count": float(settings["prior_count"]),
        "alpha_dep": float(settings["alpha_dep"]),
        "alpha_c": float(settings["alpha_c"]),
        "min_gain": float(settings["min_gain"]),
        "barrier": False,
        "n_valid_mean": float(np.mean(raw.n_valid)),
        "entropy_mean": {name: float(np.mean(intra.entropy[:, i]))
                         for i, name in enumerate(OBS_NAMES)},
        "norm_entropy_mean": {name: float(np.mean(intra.norm_entropy[:, i]))
                              for i, name in enumerate(OBS_NAMES)},
        "intratemporal": pairs,
        "intertemporal": inter,
        "parent_sets": parent_sets,
        "cpt_mean_abs_diff_vs_paper": cpt_diff,
    }


def format_report(report: dict) -> str:
    """Markdown tables of a phase-1 report: edge frequencies over seeds and CPT differences."""
    lines = [f"n_seeds = {report['n_seeds']}, steps = {report['steps']}, "
             f"t_max = {report['t_max']}, estimator = {report['estimator']}, "
             f"prior_count = {report['prior_count']:g}, alpha_dep = {report['alpha_dep']:g}, "
             f"alpha_c = {report['alpha_c']:g}, min_gain = {report['min_gain']:g}", ""]
    h, hn = report["entropy_mean"], report["norm_entropy_mean"]
    lines += ["| variable | mean H(X) | mean H(X)/log|X| |", "|---|---|---|"]
    lines += [f"| {v} | {h[v]:.4f} | {hn[v]:.4f} |" for v in OBS_NAMES]
    lines += ["", "Intratemporal pairs (share of seeds):", "",
              "| pair | dependent | X->Y | Y->X | undetermined | mean C(X,Y) | median p | dof |",
              "|---|---|---|---|---|---|---|---|"]
    for pair, r in report["intratemporal"].items():
        a, b = pair.split("-")
        lines.append(f"| {a}, {b} | {r['dependent']:.3f} | {r[f'{a}->{b}']:.3f} | "
                     f"{r[f'{b}->{a}']:.3f} | {r['undetermined']:.3f} | {r['coef_mean']:+.4f} | "
                     f"{r['p_value_median']:.3g} | {r['dof']:g} |")
    lines += ["", "Intertemporal parents of X_{t+1} (share of seeds; mean gain when selected):",
              "", "| target | " + " | ".join(f"{c}_t" for c in CANDIDATE_NAMES)
              + " | mean NormT [q05, q95] |", "|---" * (len(CANDIDATE_NAMES) + 2) + "|"]
    for name, r in report["intertemporal"].items():
        cells = []
        for c in CANDIDATE_NAMES:
            g = r["mean_gain_when_selected"][c]
            cells.append(f"{r['parents'][c]:.3f}" + (f" ({g:.3f})" if g is not None else ""))
        q = r["norm_t"]
        lines.append(f"| {name}_t+1 | " + " | ".join(cells)
                     + f" | {q['mean']:.3f} [{q['q05']:.3f}, {q['q95']:.3f}] |")
    lines += ["", "Learned CPT vs the appendix CPT (paper_prior), mean |difference| per seed, "
              "mean over seeds [q05, q95]:", "",
              "| CPT | all columns | visited columns | share of columns visited |",
              "|---|---|---|---|"]
    for name, r in report["cpt_mean_abs_diff_vs_paper"].items():
        def fmt(q):
            return "n/a" if q is None else f"{q['mean']:.4f} [{q['q05']:.4f}, {q['q95']:.4f}]"
        lines.append(f"| T_{name} | {fmt(r['all_columns'])} | {fmt(r['visited_columns'])} | "
                     f"{fmt(r['visited_share'])} |")
    return "\n".join(lines)
